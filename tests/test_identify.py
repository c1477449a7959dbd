"""Identification against known truth: the excitation design, the estimate, the model file, the CLI and the
config's ``params: FILE``.

The runs drive a simulated plant whose parameters differ from the model's defaults (the loop's feed-forward
uses the defaults) through the excitation loop of ``elsync excite`` on simulated time, so no process starts.
"""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from elsync_rt import cli, models
from elsync_rt.ident import design as D
from elsync_rt.ident import estimate as E
from elsync_rt.ident import excite as X
from elsync_rt import modelfile

#: the true plant: each default parameter scaled by these (inertias, gravity and friction all moved)
SCALES = {"touch3": (1.25, 0.8, 1.15, 0.9, 1.1, 0.85, 1.3, 0.7, 1.2), "planar2": (1.25, 0.8, 1.15, 1.3, 0.7)}
#: the Touch's encoder quantum (devices.sim.TOUCH_JOINT_QUANTUM_RAD) plus this much Gaussian noise on the
#: readings, and Gaussian noise on the torque that acts (what the log calls the applied torque is the nominal
#: command): about 1 % of the Touch's per-joint limits, 1 % of the planar arm's torques
NOISE = {"touch3": (1e-4, 2e-3), "planar2": (1e-4, 0.2)}
PERIODS = 4          # of 5 s: 20 s of excitation (the noisy fits err below 1 %, their bounds are 5 and 15 %)
TORQUE_DELAY = 0.5e-3   # a simulated device: the command acts from its write until the next tick


def true_params(model):
    return np.array(models.MODELS[model].default_params) * np.array(SCALES[model])


@pytest.fixture(scope="module")
def designs():
    return {m: D.design(m, period=5.0, harmonics=5, starts=1) for m in ("touch3", "planar2")}


def excite(dsg, th, *, noisy, periods=PERIODS, seed=1, log=None):
    model = dsg.model
    bd = dsg.bounds
    q0 = bd.posture(0.5 * (bd.range_lo + bd.range_hi)) + 0.05
    clk = X.FakeClock()
    from devices.sim import TOUCH_JOINT_QUANTUM_RAD

    dev = X.simulated_device(model, th, q0, limits=bd.tau_max, clock=clk.now,
                             quantum_rad=TOUCH_JOINT_QUANTUM_RAD if noisy else 0.0,
                             noise=(*NOISE[model], seed) if noisy else None)
    res = X.run(dev, X.Plan(dsg, q0, periods=periods, ramp=3.0), clk, log=log)
    assert res.stopped is None, res.stopped
    return res


@pytest.fixture(scope="module")
def runs(designs):
    out = {}
    for model, dsg in designs.items():
        for noisy in (False, True):  # without noise one period determines the parameters
            out[model, noisy] = excite(dsg, true_params(model), noisy=noisy, periods=PERIODS if noisy else 1)
    return out


def fit_of(model, res, holdout=0.0):
    return E.identify(model, [E.Segment(res.t, res.q, res.tau)], holdout=holdout, tau_delay=TORQUE_DELAY)


# ------------------------------------------------------------------ design

@pytest.mark.parametrize("model", ["touch3", "planar2"])
def test_design_respects_limits_and_beats_a_single_sine(designs, model):
    """Over a fine grid of one period: every bounded coordinate (touch3: q1, q2, q3 - q2) stays the margin
    inside its stops, the speed within its limit, the nominal torque within 60 % of the limit; and the
    condition number is well below a single sine's of the same amplitudes and peak speed."""
    d = designs[model]
    t = np.linspace(0, d.traj.period, 4001)
    q, qd, qdd = d.traj.eval(t)
    assert d.bounds.margins(q).min() >= 0.15 - 0.01
    assert np.all(np.abs(qd).max(axis=0) <= d.bounds.qd_max * 1.01)
    W = D.stack_regressor(models.KIND[model], q, qd, qdd)
    tau = (W @ d.theta_nominal).reshape(len(t), -1)
    assert np.all(np.abs(tau).max(axis=0) <= 0.6 * d.bounds.tau_max * 1.01)
    naive = D.single_sine(d)
    assert d.cond < 20 and naive.cond > 2 * d.cond, (d.cond, naive.cond)
    # the periodic trajectory's closed-form derivatives
    dt = t[1] - t[0]
    assert np.allclose(np.gradient(q, dt, axis=0)[5:-5], qd[5:-5], atol=1e-3)


def test_plan_ramps_from_the_start_posture_smoothly(designs):
    d = designs["touch3"]
    q_s = np.array([0.1, 0.3, 0.0])
    plan = X.Plan(d, q_s, periods=2, ramp=2.0)
    q, qd, qdd = plan.desired(0.0)
    assert np.allclose(q, q_s) and np.allclose(qd, 0) and np.allclose(qdd, 0)
    q, qd, _ = plan.desired(plan.duration)
    assert np.allclose(q, q_s) and np.allclose(qd, 0)
    ts = np.linspace(0, plan.duration, 3001)
    Q = np.array([plan.desired(t)[0] for t in ts])
    assert d.bounds.margins(Q).min() > 0
    at = plan.desired(2.0)
    assert np.allclose(at[0], d.traj.eval(0.0)[0])


# ------------------------------------------------------------------ truth

@pytest.mark.parametrize("model", ["touch3", "planar2"])
def test_noise_free_every_parameter_within_1_percent(runs, model):
    fit = fit_of(model, runs[model, False])
    rel = np.abs(fit.theta / true_params(model) - 1)
    assert rel.max() < 0.01, dict(zip(fit.names, rel))
    assert fit.mass_pd and not fit.constrained


@pytest.mark.parametrize("model", ["touch3", "planar2"])
def test_noisy_inertia_gravity_5_percent_friction_15_percent_holdout_5_percent(runs, model):
    """The Touch's encoder quantization, noise on the readings and on the acting torque."""
    fit = fit_of(model, runs[model, True], holdout=0.25)
    rel = np.abs(fit.theta / true_params(model) - 1)
    friction = np.array([n.startswith("fd") for n in fit.names])
    assert rel[~friction].max() < 0.05, dict(zip(fit.names, rel))
    assert rel[friction].max() < 0.15, dict(zip(fit.names, rel))
    assert fit.holdout_rel_error_all < 0.05, fit.holdout_rel_error
    assert fit.mass_pd
    # the standard errors are of the size of the actual errors (not zero, not huge)
    err = np.abs(fit.theta - true_params(model))
    assert np.all(fit.stderr > 0) and np.all(err < 20 * fit.stderr + 1e-3 * np.abs(fit.theta))


def test_torque_timing_matters_for_friction(runs):
    """Without shifting the torque by the device's half tick, touch3's shoulder friction is off by several %:
    the reason the log carries the torque delay."""
    res = runs["touch3", False]
    shifted = fit_of("touch3", res)
    raw = E.identify("touch3", [E.Segment(res.t, res.q, res.tau)], tau_delay=0.0)
    k = raw.names.index("fd2")
    th = true_params("touch3")
    assert abs(shifted.theta[k] / th[k] - 1) < 0.001 < 0.02 < abs(raw.theta[k] / th[k] - 1)


def test_constrained_fit_keeps_mass_positive_definite():
    """Data that pull a4 (touch3's elbow inertia) negative: friction stays >= 0 and M(q) is made positive
    definite over the joint ranges by the constrained fit, which says so."""
    rng = np.random.default_rng(3)
    th = np.array(models.MODELS["touch3"].default_params)
    th_bad = th.copy()
    th_bad[3] = -0.5 * th[3]      # a plant no physical arm has
    th_bad[7] = -th[7]            # negative shoulder friction
    T = 4000
    t = np.arange(T) * 1e-3
    q = np.column_stack([0.4 * np.sin(2 * np.pi * 0.7 * t), 0.9 + 0.4 * np.sin(2 * np.pi * 0.9 * t + 1),
                         0.5 + 0.4 * np.sin(2 * np.pi * 1.3 * t + 2)])
    qd = np.gradient(q, 1e-3, axis=0)
    qdd = np.gradient(qd, 1e-3, axis=0)
    W = D.stack_regressor(3, q, qd, qdd)
    tau = (W @ th_bad).reshape(T, 3) + rng.normal(0, 1e-5, (T, 3))
    fit = E.identify("touch3", [E.Segment(t, q, tau)], max_cond=1e6)
    assert fit.constrained and fit.unconstrained_min_eig <= 0
    assert fit.mass_pd and fit.min_eig > 0
    assert fit.theta[7] >= 0


def test_poor_excitation_is_refused_with_the_condition_number():
    t = np.arange(20000) * 1e-3
    q = np.column_stack([0.2 * np.sin(2 * np.pi * 0.2 * t), np.full_like(t, 0.9), np.full_like(t, 0.5)])
    tau = np.zeros_like(q)
    with pytest.raises(E.PoorExcitation) as exc:
        E.identify("touch3", [E.Segment(t, q, tau)])
    assert exc.value.cond > 100 and "condition number" in str(exc.value)


def test_a_segment_of_another_model_is_refused():
    t = np.arange(2000) * 1e-3
    with pytest.raises(ValueError, match="do not fit model touch3"):
        E.identify("touch3", [E.Segment(t, np.zeros((2000, 2)), np.zeros((2000, 2)))])


# ------------------------------------------------------------------ log, CLI, model file, config

@pytest.fixture(scope="module")
def excite_log(designs, tmp_path_factory):
    """A touch3 excitation log as elsync excite writes it (noisy plant, simulated time)."""
    path = tmp_path_factory.mktemp("ident") / "touch3-excite.mcap"
    d = designs["touch3"]
    cfg = {"name": "ident-test", "law": "ch4", "model": "touch3", "_source": {"kind": "excite", "agent": 1},
           "_excitation": {**d.summary(), "torque_delay": TORQUE_DELAY}}
    log = X.ExciteLog(str(path), 1, cfg)
    try:
        excite(d, true_params("touch3"), noisy=True, periods=6, seed=5, log=log)
    finally:
        log.close()
    return path


def test_identify_cli_table_and_model_file(excite_log, tmp_path, capsys):
    out = tmp_path / "touch3.yaml"
    assert cli.main(["identify", str(excite_log), "--holdout", "0.2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "a1" in text and "fd3" in text and "held out" in text and "condition number" in text
    doc = yaml.safe_load(out.read_text())
    assert doc["model"] == "touch3" and set(doc["params"]) == set(models.MODELS["touch3"].param_names)
    assert set(doc["std_errors"]) == set(doc["params"])
    assert doc["logs"][0]["path"] == str(excite_log) and doc["logs"][0]["agent"] == 1
    assert doc["elsync_rt"] and doc["fit"]["holdout"]["relative_torque_error_all"] < 0.05
    assert doc["fit"]["condition_number"] < 100 and doc["fit"]["mass_positive_definite"] is True
    th = np.array([doc["params"][k] for k in models.MODELS["touch3"].param_names])
    rel = np.abs(th / true_params("touch3") - 1)
    assert rel[:6].max() < 0.05 and rel[6:].max() < 0.15
    assert modelfile.params_vector(out, "touch3") == pytest.approx(list(th))


def _one_line_exit_2(capsys, argv, *needles):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_identify_bad_input_one_line_exit_2(excite_log, tmp_path, capsys):
    from elsync_rt.log.schema import CONFIG_TOPIC, register_topic, state_topic
    from elsync_rt.log.writer import McapLogWriter
    from elsync_rt.log.encode import encode

    # a log without the joints or torque
    bare = tmp_path / "bare.mcap"
    with McapLogWriter(str(bare)) as w:
        c = register_topic(w, CONFIG_TOPIC)
        w.write(c, 0, encode({"model": "touch3"}))
        s = register_topic(w, state_topic(1))
        for k in range(200):
            w.write(s, k * 1_000_000, encode({"t": k * 1e-3, "q": [0.0, 0.9, 0.5]}))
    _one_line_exit_2(capsys, ["identify", str(bare)], "no torque tau")
    # too poor an excitation: the device held still
    still = tmp_path / "still.mcap"
    with McapLogWriter(str(still)) as w:
        c = register_topic(w, CONFIG_TOPIC)
        w.write(c, 0, encode({"model": "touch3"}))
        s = register_topic(w, state_topic(1))
        for k in range(5000):
            w.write(s, k * 1_000_000, encode({"t": k * 1e-3, "q": [0.0, 0.9, 0.5], "tau": [0.0, 0.05, 0.02]}))
    err = _one_line_exit_2(capsys, ["identify", str(still)], "too poor", "condition number")
    # a model that does not match
    _one_line_exit_2(capsys, ["identify", str(excite_log), "--model", "planar2"], "does not match")
    _one_line_exit_2(capsys, ["identify", str(excite_log), "--model", "nosuch"], "unknown model")
    _one_line_exit_2(capsys, ["identify", str(tmp_path / "missing.mcap")], "no such log")
    assert "inf" in err or any(ch.isdigit() for ch in err)


def test_config_params_from_a_model_file(excite_log, tmp_path, configs_dir):
    """``params: FILE`` and ``params_hat: FILE`` in a config: the file's numbers (relative to the config),
    and the resolved numbers in the scenario's raw config (what the /config topic logs)."""
    from elsync_rt import config

    model_file = tmp_path / "touch.yaml"
    assert cli.main(["identify", str(excite_log), "--out", str(model_file)]) == 0
    doc = modelfile.read(model_file)
    raw = yaml.safe_load((configs_dir / "ch4_exp.yaml").read_text())
    raw["agents"][0]["params"] = "touch.yaml"
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(raw))
    scen = config.load(tmp_path / "cfg.yaml")
    names = models.MODELS["touch3"].param_names
    assert scen.agents[0].params == pytest.approx([doc["params"][k] for k in names])
    assert isinstance(scen.raw["agents"][0]["params"], dict)
    # a file of another model, a missing file: one ConfigError naming the key
    other = tmp_path / "planar.yaml"
    other.write_text(yaml.safe_dump({"model": "planar2", "params": dict(zip(models.MODELS["planar2"].param_names,
                                                                             [1.0] * 5))}))
    raw["agents"][0]["params"] = str(other)
    (tmp_path / "cfg2.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(config.ConfigError, match=r"agents\[0\].*params.*planar2, not touch3"):
        config.load(tmp_path / "cfg2.yaml")
    raw["agents"][0]["params"] = "nosuch.yaml"
    (tmp_path / "cfg3.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(config.ConfigError, match="cannot read model file"):
        config.load(tmp_path / "cfg3.yaml")


def test_config_params_hat_from_a_model_file(tmp_path, configs_dir):
    """``params_hat: FILE`` for a law with a constant best guess (ch5_sim: planar3)."""
    from elsync_rt import config

    names = models.MODELS["planar3"].param_names
    values = [0.5 + 0.1 * k for k in range(len(names))]
    (tmp_path / "p3.yaml").write_text(yaml.safe_dump({"model": "planar3", "params": dict(zip(names, values))}))
    raw = yaml.safe_load((configs_dir / "ch5_sim.yaml").read_text())
    raw["agents"][1]["params_hat"] = "p3.yaml"
    raw["agents"][1].pop("params_hat_scale", None)
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(raw))
    scen = config.load(tmp_path / "cfg.yaml")
    assert scen.agents[1].theta_hat0 == pytest.approx(values)


# ------------------------------------------------------------------ end to end

STANDIN_SCALES = (1.2, 0.85, 1.1, 0.9, 1.15, 0.8, 1.4, 0.75, 1.25)


def _touch_config(tmp_path, configs_dir, device):
    raw = yaml.safe_load((configs_dir / "ch4_exp.yaml").read_text())
    raw["device"] = device
    path = tmp_path / "touch.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


#: a stale-command episode at least this long means the machine held the excite loop (it runs in the test
#: process, not in real time); a loop that runs writes every servo frame (1 ms)
HELD_S = 0.010


def _held_before_a_guard_stop(log) -> bool:
    """Whether ``elsync excite`` stopped on a motion guard (speed, tracking error) within 0.5 s after the
    device zeroed its output because the machine held a thread: the excite loop (a stale command of
    ``HELD_S`` or more), or the stand-in's servo thread (its watchdog's HD_DEVICE_FAULT, a gap over its
    10 ms budget; nothing else raises it in this run). The arm moved unpowered, and the guard caught the
    motion that followed. Any other stop is the test's failure."""
    from elsync_rt.log.reader import read_log

    ev = list(read_log(log).topics["/agent/1/events"].messages)
    stop = next((e for e in ev if e["kind"] == "stop"), None)
    if stop is None or not str(stop["detail"].get("reason", "")).startswith(("speed:", "tracking error:")):
        return False
    held = [e["t"] for e in ev if (e["kind"] == "command_stale" and (e["detail"].get("duration") or 0) >= HELD_S)
            or (e["kind"] == "device_fault" and e["detail"].get("error") == "HD_DEVICE_FAULT")]
    return any(0.0 <= stop["t"] - t <= 0.5 for t in held)


# a real-time loop in this process (excite, driving the stand-in's servo frames) runs in the live tests' worker,
# one test at a time: never beside live agents, whose real-time threads a loaded machine runs before it (with a
# core kept busy besides, three runs in a row were held until the arm swung past the speed guard)
@pytest.mark.xdist_group("live")
def test_standin_touch_excite_then_identify(tmp_path, configs_dir, standin, capsys):
    """Through the HD API end to end, in this process: the C stand-in's plant set to parameters that are not
    the defaults (hdStandinSetModel), ``elsync excite`` on it (the device's servo frames drive the loop),
    then ``elsync identify`` against the stand-in's own parameters (hdStandinGetModel)."""
    import ctypes

    lib = ctypes.CDLL(str(standin))
    lib.hdStandinSetModel.restype = ctypes.c_int
    th = np.array(models.MODELS["touch3"].default_params) * np.array(STANDIN_SCALES)

    def fresh_standin():  # the stand-in as a new process finds it, with the plant's parameters set to th
        assert lib.hdStandinReset() == 1
        assert lib.hdStandinSetModel((ctypes.c_double * 9)(*th), None) == 1

    fresh_standin()
    try:
        got, geo = (ctypes.c_double * 9)(), (ctypes.c_double * 4)()
        lib.hdStandinGetModel(got, geo)
        truth = np.array(got[:])
        # stall_timeout 0.1 s: the stand-in's servo thread is not real-time here, and on a busy test machine (the
        # other pytest worker compiling) it can miss the 5 ms default; a dead servo still stops the run.
        # command_timeout 20 ms: excite is a Python loop in this process, which a busy machine holds for a few
        # ms dozens of times a run; at the 3 ms default each hold zeroes the output, and identify leaves 0.6 s
        # around each such episode out of the fit (62 of them left too little: condition number 2.4e3)
        cfg = _touch_config(tmp_path, configs_dir, {"type": "touch", "library": str(standin), "name": "Default Device",
                                                    "mode": "joint", "clock": "device", "stall_timeout": 0.1,
                                                    "command_timeout": 0.02, "torque_limit": [0.2, 0.35, 0.2]})
        log = tmp_path / "standin-excite.mcap"
        argv = ["excite", str(cfg), "--id", "1", "--duration", "5", "--periods", "1", "--out", str(log)]
        code = cli.main(argv)
        for _ in range(2):  # a busy machine, not a broken excite: again, at most twice
            if code == 0 or not _held_before_a_guard_stop(log):
                break
            fresh_standin()
            code = cli.main(argv)
        assert code == 0, capsys.readouterr().out
        out = capsys.readouterr().out
        assert "condition number" in out and "predicted peak torque" in out and "excite: done" in out
        model_file = tmp_path / "standin.yaml"
        assert cli.main(["identify", str(log), "--holdout", "0.2", "--out", str(model_file)]) == 0
    finally:
        lib.hdStandinReset()
    doc = modelfile.read(model_file)
    est = np.array([doc["params"][k] for k in models.MODELS["touch3"].param_names])
    rel = np.abs(est / truth - 1)
    assert rel[:6].max() < 0.05, rel
    assert rel[6:].max() < 0.15, rel
    hold = doc["fit"].get("holdout")
    if hold is None:  # a loaded machine: the servo's zeroing episodes, left out of the fit, covered the held-out tail
        assert doc["logs"][0]["device_events_left_out"] > 0, doc["logs"]
    else:
        assert hold["relative_torque_error_all"] < 0.05


@pytest.mark.live
def test_excite_cli_on_a_simulated_device_process(tmp_path, configs_dir):
    """``elsync excite`` as a process on a simulated Touch (real time, a short run): exit 0, a log that
    ``elsync replay`` and ``elsync identify`` read (in this process); SIGINT-free. Then a start posture outside
    the ranges: one line, exit 2, no motion."""
    import subprocess
    import sys

    from clirun import run_cli

    raw = yaml.safe_load((configs_dir / "ch4_exp.yaml").read_text())
    raw["device"] = {"type": "sim", "mode": "joint", "torque_limit": [0.2, 0.35, 0.2]}
    raw["agents"][0]["params"] = [float(v) for v in true_params("touch3")]
    raw["agents"][0]["q0"] = [0.0, 0.6, 0.2]
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    log = tmp_path / "sim-excite.mcap"
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "excite", str(cfg), "--id", "1", "--duration", "5",
                        "--periods", "1", "--out", str(log)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "condition number" in r.stdout
    r = run_cli("replay", log)
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_cli("identify", log, "--max-cond", "1000")
    assert r.returncode == 0, r.stdout + r.stderr
    raw["agents"][0]["q0"] = [0.0, 1.74, 1.0]     # the shoulder at its stop
    cfg.write_text(yaml.safe_dump(raw))
    r = run_cli("excite", cfg, "--id", "1", "--duration", "5", "--periods", "1", "--out", tmp_path / "x.mcap")
    assert r.returncode == 2 and "outside the excitation's joint ranges" in r.stdout, r.stdout + r.stderr
