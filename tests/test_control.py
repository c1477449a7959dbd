"""Filters and control laws: discretization, initial conditions, live/sim equivalence, velocity forms."""
import numpy as np
import pytest

from conftest import CONFIGS, simulated
from elsync_rt import config
from elsync_rt.control.filters import expm, filter_init, filter_matrices, filter_output, sync_terms
from elsync_rt.runtime.controller import AgentController
from elsync_rt.sim.engine import simulate


def test_expm_against_series_and_known_cases():
    a = np.array([[0.0, 1.0], [-4.0, 0.0]])  # harmonic oscillator, w = 2
    t = 0.3
    e = expm(a * t)
    np.testing.assert_allclose(e, [[np.cos(0.6), np.sin(0.6) / 2], [-2 * np.sin(0.6), np.cos(0.6)]], atol=1e-14)
    big = np.array([[-500.0, 0.0], [0.0, -104.0]]) * 0.001
    np.testing.assert_allclose(expm(big), np.diag(np.exp(np.diag(big))), rtol=1e-13)


@pytest.mark.parametrize("kf", [None, np.array([500.0, 50.0])])
def test_zoh_filter_matches_fine_integration(kf):
    """phi/gam are the exact ZOH discretization of the continuous filter (4.2)-(4.4)/(3.2)-(3.3)."""
    k1, k2, alpha, dt = np.array([4.0, 12.0]), np.array([7.0, 5.0]), 100.0, 1e-3
    phi, gam = filter_matrices(k1, k2, kf, alpha, dt)
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(2, 2))
    if kf is None:
        x0[:, 1] = 0.0
    e = rng.normal(size=2)
    # continuous right-hand side with e held, RK4 with 1e-6 steps
    def rhs(x):
        out = np.empty_like(x)
        for a in range(2):
            k = k1[a] + 1
            drive = k * k - k + alpha * k + k2[a]
            p, r = x[a]
            c = 0.0 if kf is None else 1.0
            ef = p - k * e[a]
            out[a, 0] = -(k + alpha) * p + drive * e[a] - c * r
            out[a, 1] = c * (-(0.0 if kf is None else kf[a]) * r + ef)
        return out
    x = x0.copy()
    h = dt / 1000
    for _ in range(1000):
        s1 = rhs(x); s2 = rhs(x + h / 2 * s1); s3 = rhs(x + h / 2 * s2); s4 = rhs(x + h * s3)
        x = x + h / 6 * (s1 + 2 * s2 + 2 * s3 + s4)
    zoh = np.einsum("aij,aj->ai", phi, x0) + gam * e[:, None]
    np.testing.assert_allclose(zoh, x, rtol=1e-9, atol=1e-12)


def test_filter_starts_with_zero_output():
    e0 = np.array([0.3, -0.2, 0.1])
    k1 = np.array([4.0, 4.0, 4.0])
    xf = np.zeros((3, 2))
    filter_init(e0, k1, xf)
    ef, rf = np.empty(3), np.empty(3)
    filter_output(e0, k1, xf, ef, rf)
    np.testing.assert_array_equal(ef, 0.0)
    np.testing.assert_array_equal(rf, 0.0)


def test_sync_terms_formula_and_delta():
    e, ef = np.array([1.0, 2.0]), np.array([0.5, -0.5])
    pe, pef = np.array([[0.0, 1.0], [2.0, 2.0]]), np.array([[0.5, 0.5], [0.0, 0.0]])
    k3, k4, k1 = np.array([[2.0, 3.0], [5.0, 7.0]]), np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([1.0, 2.0])
    out = np.empty(2)
    sync_terms(e, ef, pe, pef, np.array([1.0, 1.0]), k3, k4, k1, out)
    expect = (k3[0] * (e - pe[0]) + k3[1] * (e - pe[1])) - (k1 + 1) * (k4[0] * (ef - pef[0]) + k4[1] * (ef - pef[1]))
    np.testing.assert_allclose(out, expect)
    sync_terms(e, ef, pe, pef, np.array([0.0, 1.0]), k3, k4, k1, out)  # a dropped peer has no term
    np.testing.assert_allclose(out, k3[1] * (e - pe[1]) - (k1 + 1) * k4[1] * (ef - pef[1]))


@pytest.mark.parametrize("name", ["ch3_sim", "ch4_sim", "ch4_exp", "ch5_sim"])
def test_live_controller_reproduces_simulator_bit_for_bit(name):
    """The live agent's controller, fed the simulator's per-tick inputs, computes the same commands."""
    scen = config.load(CONFIGS / f"{name}.yaml").with_overrides(duration=2.0)
    res = simulate(scen)
    m = scen.error_dim
    for i, agent in enumerate(scen.agents):
        ctl = AgentController(scen, agent.id)
        links = ctl.in_links
        y_series = res.x if scen.law == "robust_task" else res.q
        ctl.init(0.0, y_series[i, 0])
        delta = np.ones(len(links))
        for k in range(len(res.t)):
            pe = np.array([res.peer[l, k, :m] for l in links]).reshape(len(links), m)
            pef = np.array([res.peer[l, k, m:] for l in links]).reshape(len(links), m)
            cmd = ctl.step(res.t[k], y_series[i, k], pe, pef, delta)
            expect = res.force[i, k] if scen.law == "robust_task" else res.tau[i, k]
            if not np.array_equal(cmd, expect):
                pytest.fail(f"{name} agent {agent.id} tick {k}: {cmd} != {expect}")
        np.testing.assert_array_equal(ctl.e, res.e[i, -1])


def test_velocity_free_updates_match_velocity_form():
    """(3.13) integrated by parts equals th^' = G1 Y_d' eta, b^' = -G2 eta, to integration error."""
    scen = config.load(CONFIGS / "ch3_sim.yaml").with_overrides(duration=20.0)
    free = simulate(scen)
    vel = simulate(scen, velocity_form=True)
    assert np.abs(free.q - vel.q).max() < 1e-5  # rad
    assert np.abs(free.theta_hat - vel.theta_hat).max() < 1e-2 * np.abs(free.theta_hat).max()
    assert np.abs(free.b_hat - vel.b_hat).max() < 1e-3 * (1 + np.abs(free.b_hat).max())
    # and the estimates are not trivially equal: they moved
    assert np.abs(free.theta_hat[:, -1]).max() > 0.5


def test_velocity_form_error_shrinks_with_the_step():
    """The two forms differ by integration error only: halving dt cuts the gap ~4x (trapezoid rule)."""
    gaps = []
    for dt in (2e-3, 1e-3):
        raw = dict(config.load(CONFIGS / "ch3_sim.yaml").raw)
        raw = {**raw, "dt": dt, "duration": 5.0}
        scen = config.parse(raw, "ch3")
        gaps.append(np.abs(simulate(scen).theta_hat[:, -1] - simulate(scen, velocity_form=True).theta_hat[:, -1]).max())
    assert gaps[1] < gaps[0] / 2.5


def test_adaptive_estimates_start_at_configured_values():
    res = simulated("ch3_sim", True, 1.0)
    np.testing.assert_allclose(res.theta_hat[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(res.b_hat[:, 0], 0.0, atol=1e-12)
    np.testing.assert_array_equal(res.ef[:, 0], 0.0)


@pytest.mark.parametrize("kf", [None, np.array([500.0, 50.0])])
@pytest.mark.parametrize("dt", [1e-4, 7e-4, 1.0e-3, 1.43e-3, 2.5e-3, 0.05])
def test_compiled_per_period_filter_matrices_equal_the_setup_ones(kf, dt):
    from elsync_rt.control.filters import filter_matrices_into
    k1, k2, alpha = np.array([4.0, 12.0]), np.array([7.0, 5.0]), 100.0
    phi, gam = filter_matrices(k1, k2, kf, alpha, dt)
    p2, g2 = np.empty_like(phi), np.empty_like(gam)
    filter_matrices_into(k1, k2, kf if kf is not None else np.zeros(2), 0.0 if kf is None else 1.0, alpha, dt,
                         p2, g2)
    np.testing.assert_allclose(p2, phi, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(g2, gam, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("name", ["ch3_exp", "ch4_sim"])
def test_controller_over_a_varying_period_is_the_exact_hold(name):
    """A device-driven loop steps at the frames' own (jittered) times. With the error held constant (constant
    q_d and q) the filter's state after any sequence of periods must equal one exact hold over their sum: the
    controller re-advances each hold over the measured interval. On the nominal grid it is the plain kernel."""
    import yaml
    data = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    data["desired"] = [{"offset": float(d["offset"]) if isinstance(d, dict) else float(d)} for d in data["desired"]]
    data["disturbances"] = []
    path = CONFIGS.parent / "tests" / "_build"
    path.mkdir(exist_ok=True)
    cfg = path / f"const_{name}.yaml"
    cfg.write_text(yaml.safe_dump(data))
    scen = config.load(cfg)
    aid = scen.agents[0].id
    q = scen.agents[0].q0 + 0.05
    n_in = len(scen.in_links(aid))
    m = scen.error_dim
    zeros = (np.zeros((n_in, m)), np.zeros((n_in, m)), np.zeros(n_in))
    rng = np.random.default_rng(1)
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.7e-3, 1.4e-3, 400))])
    ctl = AgentController(scen, aid)
    ctl.init(0.0, q)
    for t in times:
        ctl.step(t, q, *zeros)
    jittered = ctl.ef.copy()
    # the same span in one hold: a controller whose only two ticks are 0 and times[-1]
    one = AgentController(scen, aid)
    one.init(0.0, q)
    one.step(0.0, q, *zeros)
    one.step(times[-1], q, *zeros)
    np.testing.assert_allclose(jittered, one.ef, rtol=1e-9, atol=1e-12)
    assert np.abs(jittered).max() > 1e-6  # the filter did move
