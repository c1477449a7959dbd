"""Closed-loop behaviour of the five thesis scenarios in the simulator, delays, disturbances."""
import numpy as np
import pytest

from conftest import CONFIGS, SCENARIOS, simulated
from elsync_rt import config
from elsync_rt.metrics import of_result as run_metrics


def early_spread(res):
    y = res.x if res.x is not None else res.q
    early = res.t <= 10.0
    return float(np.mean(y[:, early].max(axis=0) - y[:, early].min(axis=0)))


@pytest.mark.parametrize("name", SCENARIOS)
def test_sync_shrinks_the_early_spread(name):
    on, off = simulated(name, True), simulated(name, False)
    assert early_spread(on) < early_spread(off)


@pytest.mark.parametrize("name,bound", [("ch3_sim", 1.0), ("ch3_exp", 1.0)])
def test_adaptive_errors_converge(name, bound):
    """Chapter 3: tracking errors decay (asymptotic convergence), sync on and off; bound in deg."""
    for sync in (True, False):
        res = simulated(name, sync)
        en = np.degrees(np.linalg.norm(res.e, axis=2))  # (agents, ticks)
        first, last = en[:, :1000].max(), en[:, -5000:].max()
        assert last < bound and last < first / 20
        # still decreasing: the last 5 s are smaller than the 5 s before them and than the 5 s up to the end
        # of the disturbance window
        assert np.all(np.isfinite(res.tau))
        t_end = res.t[-1]
        stop = max(d["stop"] for d in res.scenario.raw["disturbances"])
        before = en[:, (res.t > t_end - 10.0) & (res.t <= t_end - 5.0)].max()
        at_disturbance = en[:, (res.t > stop - 5.0) & (res.t <= stop)].max()
        assert last < before and last < at_disturbance, (last, before, at_disturbance)


def test_ch3_sim_errors_keep_decreasing_after_the_disturbance():
    res = simulated("ch3_sim", True, 80.0)
    en = np.degrees(np.abs(res.e)).max(axis=(0, 2))
    windows = [en[k * 10000:(k + 1) * 10000].max() for k in range(3, 8)]  # 30-40 s, ..., 70-80 s
    assert all(b < a for a, b in zip(windows, windows[1:]))


@pytest.mark.parametrize("name,ball", [("ch4_sim", np.radians(0.6)), ("ch4_exp", 3e-3)])
def test_robust_errors_reach_a_small_ball(name, ball):
    for sync in (True, False):
        res = simulated(name, sync)
        en = np.linalg.norm(res.e, axis=2)
        assert en[:, -5000:].max() < ball
        assert en[:, -5000:].max() < en[:, 0].max() / 10


def test_ch5_errors_stay_bounded():
    for sync in (True, False):
        res = simulated("ch5_sim", sync)
        en = np.linalg.norm(res.e, axis=2)
        assert np.all(np.isfinite(en))
        # uniformly ultimately bounded: after the transient the error stays in a ball far below the start
        assert en[:, 5000:].max() < 0.02  # m
        assert en[:, 5000:].max() < en[:, 0].min() / 10


def test_sync_reduces_the_disturbed_agents_error_ch3():
    """Thesis 3.6: with sync the disturbance on robot 4 affects it less."""
    on, off = simulated("ch3_sim", True), simulated("ch3_sim", False)
    win = (on.t >= 25.0) & (on.t < 30.0)
    i = config.load(CONFIGS / "ch3_sim.yaml").agent_index(4)
    assert np.abs(on.e[i, win]).max() < np.abs(off.e[i, win]).max()


def test_disturbance_applied_on_the_configured_joint_and_window():
    scen = config.load(CONFIGS / "ch3_sim.yaml")
    base = simulated("ch3_sim", True)
    no_dist = config.parse({**scen.raw, "disturbances": []}, "nodist")
    from elsync_rt.sim.engine import simulate
    clean = simulate(no_dist)
    diff = np.abs(base.q - clean.q).max(axis=2)  # (agents, ticks)
    before = base.t < 25.0
    assert diff[:, before].max() == 0.0  # nothing before the pulse
    i4 = scen.agent_index(4)
    k = int(np.searchsorted(base.t, 25.5))
    assert diff[i4, k] > 0  # robot 4 moves first...
    i1 = scen.agent_index(1)
    # ...and its neighbours only after the delayed samples arrive (1->4 link carries 1's data to 4,
    # 4->2 carries 4's to 2: agent 2 feels it no earlier than T24(25 s))
    i2 = scen.agent_index(2)
    t24 = 0.15 + 0.14 * np.sin(0.3 * 25.0)
    first = base.t[np.argmax(diff[i2] > 0)]
    assert first >= 25.0 + t24 - 0.01
    assert diff[i1, k] == 0.0  # agent 1 only hears from 3, not yet


@pytest.mark.parametrize("name", ["ch3_sim", "ch5_sim"])
def test_delays_realized_exactly_as_requested(name):
    res = simulated(name, True)
    scen = res.scenario
    for l, link in enumerate(scen.links):
        t = res.t
        req = link.delay.offset[0] + sum(a * np.sin(w * t + ph) for _, a, w, ph, _ in link.delay.terms)
        np.testing.assert_allclose(res.delay_requested[l], req, atol=1e-12)
        settled = t > req + 2 * scen.dt  # before that, the value at t = 0 stands in
        np.testing.assert_allclose(res.delay_realized[l, settled], req[settled], atol=1e-9)
        assert not res.late[l].any()
        # before the start: peers hold their initial value
        hold = t < req
        assert np.all(res.delay_realized[l, hold] <= req[hold] + 1e-12)


@pytest.mark.parametrize("sync", [False, True])
def test_no_sync_decouples_the_agents(sync):
    """Without sync no agent hears another: the disturbance on robot 4 changes robot 4's trajectory only, the
    others' are bit for bit those of the run without it. With sync (the control) it reaches the others."""
    scen = config.load(CONFIGS / "ch3_sim.yaml")
    from elsync_rt.sim.engine import simulate
    base = simulated("ch3_sim", sync)
    clean = simulate(config.parse({**scen.raw, "disturbances": []}, "nodist").with_overrides(sync=sync))
    diff = np.abs(base.q - clean.q).max(axis=(1, 2))  # per agent, over the whole run
    i4 = scen.agent_index(4)
    assert diff[i4] > 1e-3
    others = np.delete(diff, i4)
    if sync:
        assert np.all(others > 0.0), diff
    else:
        assert np.all(others == 0.0), diff


def test_metrics_table_columns():
    m = run_metrics(simulated("ch3_sim", True))
    assert [a.id for a in m.agents] == [1, 2, 3, 4, 5]
    assert m.unit == "deg"
    # the columns are what the table says, recomputed here from the simulator's arrays: |e| over the last 5 s
    # in deg, and the peak |tau| over the run
    res = simulated("ch3_sim", True)
    tail = res.t >= res.t[-1] - 5.0
    for i, a in enumerate(m.agents):
        en = np.degrees(np.linalg.norm(res.e[i, tail], axis=1))
        assert a.max_tail == pytest.approx(en.max(), rel=1e-12)
        assert a.rms_tail == pytest.approx(np.sqrt(np.mean(en ** 2)), rel=1e-12)
        assert a.peak_torque == pytest.approx(np.abs(res.tau[i]).max(), rel=1e-12)
        assert 0.0 < a.max_tail < 1.0  # converged (test_adaptive_errors_converge's bound)


# --------------------------------------------------------------------------
# the batched engine

def _variant(name, duration, **changes):
    import yaml

    raw = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    raw["duration"] = duration
    for key, value in changes.items():
        if key == "delay_terms":  # three sinusoids on link 0: more terms than the others (zero-padded)
            raw["links"][0]["delay"] = {"offset": 0.1, "terms": value}
        else:
            raw["gains"][key] = value
    return config.parse(raw, name)


@pytest.mark.parametrize("name", ["ch3_sim", "ch4_exp", "ch5_sim"])
def test_a_batch_gives_every_variant_exactly_what_it_gives_alone(name):
    """Variants in one batch, in parallel, with padded delay terms, give the same bits as each run alone
    (one law per chapter: joint torque, task force, redundant arm)."""
    from elsync_rt.sim.engine import simulate, simulate_batch

    terms = [{"amp": 0.03, "freq": 1.1, "phase": 0.3}, {"amp": 0.02, "freq": 0.7}, {"amp": 0.01, "freq": 2.0}]
    k3 = [3.0 * float(x) for x in config.load(CONFIGS / f"{name}.yaml").links[0].k3]
    scens = [_variant(name, 1.5), _variant(name, 1.5, delay_terms=terms), _variant(name, 1.5, k3=k3)]
    batch = simulate_batch(scens, record_all=True, threads=2)
    for scen, got in zip(scens, batch):
        want = simulate(scen)
        for field in ("q", "x", "e", "ef", "rf", "tau", "force", "theta_hat", "b_hat", "peer", "delay_requested",
                      "delay_realized", "late"):
            a, b = getattr(got, field), getattr(want, field)
            assert (a is None) == (b is None), field
            if a is not None:
                assert a.shape == b.shape and np.array_equal(a, b), field
    assert not np.array_equal(batch[0].e, batch[1].e) and not np.array_equal(batch[0].e, batch[2].e)


def test_a_sweep_batch_records_only_what_the_metrics_need():
    from elsync_rt.sim.engine import simulate, simulate_batch

    scen = _variant("ch3_sim", 1.0)
    lean, full = simulate_batch([scen, scen])[0], simulate(scen)
    assert lean.ef.shape[1] == 0 and lean.peer.shape[1] == 0
    assert np.array_equal(lean.e, full.e) and np.array_equal(lean.q, full.q) and np.array_equal(lean.tau, full.tau)
    assert run_metrics(lean) == run_metrics(full)


# the two levels of sharing: ch. 3's q_d and Y_d (2), ch. 5's x_d (1); that each law's desired then
# step_given_desired is its step, bit for bit, test_law_registry checks law by law on the kernels
@pytest.mark.parametrize("name, velocity_form", [("ch3_sim", False), ("ch5_sim", False)])
def test_the_trajectory_once_per_tick_gives_the_bits_of_once_per_agent(name, velocity_form):
    """The engine evaluates the desired trajectory (and ch. 3's Y_d) once per tick for all agents of a variant
    (``LawSpec.desired``): every recorded array equals a run that evaluates it in every agent's own step."""
    from elsync_rt.control import registry
    from elsync_rt.sim.engine import simulate_batch

    scen = _variant(name, 1.0)
    spec = registry.get(scen.law)
    assert spec.shared_desired > 0
    shared, own = (simulate_batch([scen], record_all=True, velocity_form=velocity_form, share_desired=share)[0]
                   for share in (True, False))
    for field in ("q", "e", "ef", "rf", "tau", "peer"):
        assert np.array_equal(getattr(shared, field), getattr(own, field)), field
    assert np.abs(shared.e).max() > 0


@pytest.mark.parametrize("name", ["ch3_sim", "ch4_sim", "ch4_exp", "ch5_sim"])
def test_blocks_of_ticks_give_the_bits_of_tick_by_tick(name):
    """Each agent runs a block of ticks (up to the shortest delay) before the next agent: every recorded
    array equals the tick-by-tick loop's, and so does a run that diverges inside a block."""
    from elsync_rt.sim.engine import _block_ticks, pack, simulate_batch, _spec_of

    scen = _variant(name, 1.0)
    assert _block_ticks(pack(scen, _spec_of(scen, False))[1], scen.dt) > 1
    blocks, ticks = (simulate_batch([scen], record_all=True, block_ticks=b)[0] for b in (None, 1))
    for field in ("q", "e", "ef", "rf", "tau", "peer", "delay_requested", "delay_realized", "late"):
        assert np.array_equal(getattr(blocks, field), getattr(ticks, field)), field
    assert blocks.diverged_at is None


def test_a_diverging_run_stops_at_the_same_tick_in_blocks():
    from elsync_rt.sim.engine import simulate_batch

    scen = _variant("ch3_sim", 3.0, k3=[6000.0, 6000.0])  # far past the theorem's bound: the loop blows up
    blocks, ticks = (simulate_batch([scen], record_all=True, block_ticks=b)[0] for b in (None, 1))
    assert blocks.diverged_at is not None and blocks.diverged_at == ticks.diverged_at
    assert np.array_equal(blocks.e, ticks.e, equal_nan=True) and np.array_equal(blocks.q, ticks.q, equal_nan=True)
