"""The agent's compiled loop (runtime.loop) against the simulator.

Real agent processes on loopback, as in test_live. The compiled loop runs every tick and returns to Python
between ticks; here a disturbance's start and end, the clock's pings and pongs (a drain left to Python after
the tick) and the reports between ticks all happen in a short run, and the closed loop must still follow
the simulator.
"""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import yaml

from elsync_rt import config
from elsync_rt.analysis import livesummary
from elsync_rt.log.async_writer import AsyncLogWriter
from elsync_rt.log.reader import read_log
from elsync_rt.log.rows import register_row_topic, timing_layout
from elsync_rt.log.schema import timing_topic
from elsync_rt.runtime.loop import frame_into
from elsync_rt.sim.engine import simulate
from livehelpers import BLOWUP, MIN_TICK_SHARE, assert_ticked, events, overflow_tick, scenario_file, start_agent

DURATION = 4.0
# agent 2 pushed on its second joint (axes count from 1) from 1 s to 2.5 s, as ch3_exp is at 15-17 s, past this run
DISTURBANCE = [{"agent": 2, "axis": 2, "start": 1.0, "stop": 2.5, "amplitude": 0.1}]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("loop")
    cfg = scenario_file(tmp, disturbances=DISTURBANCE)
    out = tmp / "run"
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "launch", str(cfg), "--duration", str(DURATION),
                        "--out", str(out), "--no-realtime"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    return cfg, sorted(out.glob("*.mcap"))


def test_the_start_event_names_the_loop(run):
    _, logs = run
    assert len(logs) == 3
    for path in logs:
        lg = read_log(path)
        aid = int(path.stem.rsplit("agent", 1)[1])
        start = [m for m in events(lg, aid) if m["kind"] == "start"]
        assert start and start[0]["detail"]["loop"] == "compiled"


def test_the_loop_follows_the_simulator_through_a_disturbance(run):
    cfg, logs = run
    scen = config.load(cfg).with_overrides(duration=DURATION)
    sim = simulate(scen)
    for path in logs:
        lg = livesummary.load_agent_log(str(path))
        i = scen.agent_index(lg.id)
        ticks = lg.tick[(lg.tick >= 0) & (lg.tick < len(sim.t))]
        # every tick logged but those a loaded machine skips (up to a tenth with a core kept busy)
        assert len(ticks) >= MIN_TICK_SHARE * DURATION / scen.dt
        rows = np.searchsorted(lg.tick, ticks)
        diff = np.degrees(np.abs(lg.q[rows] - sim.q[i, ticks]))
        # test_live's bound for a loaded 2-core machine (its comment has the figures)
        assert np.median(diff) < 0.25, (lg.id, float(np.median(diff)))
        if lg.id == 2:  # the disturbance acted on the live plant as on the simulated one
            on = (ticks >= 1500) & (ticks < 2500)
            calm = simulate(dataclasses.replace(scen, disturbances=()))
            push = np.degrees(np.abs(sim.q[i, ticks[on]] - calm.q[i, ticks[on]])).max()
            assert push > 1.0  # deg: the push moves the joint far more than the live-sim bound
            assert diff[on].max() < push / 3


def test_every_tick_has_its_state_timing_and_peer_rows(run):
    """Each tick the loop ran wrote its state row, its timing row and a row per in-link in use, in one frame:
    the topics hold the same ticks."""
    _, logs = run
    for path in logs:
        lg = read_log(path)
        aid = int(path.stem.rsplit("agent", 1)[1])
        state = [m["t"] for m in lg.topics[f"/agent/{aid}/state"].messages]
        timing = [m["t"] for m in lg.topics[timing_topic(aid)].messages]
        assert state == timing
        assert_ticked(lg, aid, DURATION)
        assert events(lg, aid)[-1]["detail"]["log_dropped"] == 0
        peers = [t for t in lg.topics if t.startswith(f"/agent/{aid}/peer/")]
        assert peers
        for topic in peers:  # a peer's row once its history reaches back to t - T: every tick from then on
            t_peer = [m["t"] for m in lg.topics[topic].messages]
            assert t_peer == [t for t in state if t >= t_peer[0]]


def test_the_compiled_frame_is_the_bytes_put_rows_queues(tmp_path):
    """``frame_into`` writes the ``K_ROWS`` frame ``AsyncLogWriter.put_rows`` queues for the same block."""
    w = AsyncLogWriter(str(tmp_path / "x.mcap"))
    try:
        layout = timing_layout()
        ch = register_row_topic(w, "/agent/1/timing", layout)
        rng = np.random.default_rng(3)
        for k in (1, 2, 4):
            rows = np.ascontiguousarray(rng.normal(size=(k, layout.width)))
            row_ch = np.full(k, ch, dtype=np.int64)
            row_t = np.arange(k, dtype=np.int64) * 1_000_000 + 7
            w.end_tick()
            assert w.put_rows(row_ch, row_t, rows, k) == k
            queued = bytes(w._buf[:w._pos])
            buf = np.zeros(len(queued) + 64, dtype=np.uint8)
            n = frame_into(buf, rows.reshape(-1).view(np.uint8), row_ch.view(np.uint8), row_t.view(np.uint8), k,
                       layout.width)
            assert bytes(buf[:n]) == queued
    finally:
        w.close()


def test_a_non_finite_command_on_the_compiled_loop_stops_the_agent_at_its_tick(tmp_path):
    """The compiled loop hands the tick whose command is not finite to Python (``X_CORE``), which zeroes the
    output, logs the fault and stops: at exactly the tick the trajectory predicts (test_faults' blow-up:
    theta_hat(p2) = 1e308 and b_hat = 1.7e308 held, tau_1 overflows where q_d1'' < -0.097 rad/s^2)."""
    victim = 3
    cfg = scenario_file(tmp_path)
    data = yaml.safe_load(cfg.read_text())
    for a in data["agents"]:
        if a["id"] == victim:
            a.update(BLOWUP)
    cfg.write_text(yaml.safe_dump(data))
    scen = config.load(cfg)
    k_pred = overflow_tick(scen, int(DURATION * 1000))
    assert k_pred is not None and 0.5 < k_pred * scen.dt < DURATION - 1.0
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", DURATION) for i in (1, 2, 3)}
    out = {i: p.communicate(timeout=180) for i, p in procs.items()}
    assert procs[victim].returncode == 1, out[victim][1]
    assert "non-finite command" in out[victim][1]
    log = read_log(tmp_path / f"a{victim}.mcap")
    ev = events(log, victim)
    assert next(e for e in ev if e["kind"] == "start")["detail"]["loop"] == "compiled"
    fault = [e for e in ev if e["kind"] == "fault"]
    assert len(fault) == 1 and fault[0]["detail"]["source"] == "law"
    # at the predicted tick, or, if a busy machine made the loop skip it (whole periods missed are skipped),
    # at the first tick the loop ran after it: no tick ran from the predicted one to the fault's
    t_pred, t_fault = k_pred * scen.dt, fault[0]["t"]
    ran = [m["t"] for m in log.topics[timing_topic(victim)].messages]
    assert t_fault >= t_pred - 1e-9 and max(ran) < t_pred - 1e-9, (t_pred, t_fault, max(ran))
    assert t_fault - max(ran) < 0.1  # the ticks between were skipped, not run
    if t_fault > t_pred + 1e-9:  # skipped ticks are counted
        assert ev[-1]["detail"]["skipped_ticks"] >= 1
    assert ev[-1]["kind"] == "stop" and "non-finite command" in ev[-1]["detail"]["reason"]


@pytest.mark.parametrize("kind,task_space", [(0, False), (3, True)])
def test_the_disturbance_is_the_windows_summed_through_the_jacobian(kind, task_space):
    """``disturbance_at`` (the loop's disturbance, on a simulated plant or a real device's command): overlapping
    windows summed per axis, only those holding ``t``, in joint space through ``J(q)'`` for a task-space law
    (kind 3: the 3-joint Touch, 3 task axes)."""
    from elsync_rt import models
    from elsync_rt.models import touch3
    from elsync_rt.runtime.loop import Disturbance, disturbance_at

    m = 3 if task_space else 2
    n = 3 if task_space else m
    q = np.array([0.3, -0.2, 0.4])[:n]
    geo = np.array(touch3.DEFAULT_GEOMETRY)
    dist = Disturbance(np.array([1.0, 1.5, 3.0]), np.array([2.0, 2.5, 4.0]), np.array([0, 0, 1], dtype=np.int64),
                       np.array([0.05, -0.02, 0.3]), np.zeros(m), np.zeros((m, n)), np.zeros(n), 0, task_space)
    for t, want_d, on in [(0.5, [0.0, 0.0], False), (1.2, [0.05, 0.0], True), (1.7, [0.03, 0.0], True),
                          (2.0, [-0.02, 0.0], True), (3.5, [0.0, 0.3], True), (4.0, [0.0, 0.0], False)]:
        d_want = np.zeros(m)
        d_want[:2] = want_d
        assert disturbance_at(dist, t, kind, q, geo) == on
        np.testing.assert_allclose(dist.push, d_want, rtol=0, atol=1e-15)
        torque = models.jacobian(kind, q, geo).T @ d_want if task_space else d_want
        np.testing.assert_allclose(dist.torque, torque, rtol=0, atol=1e-15)
        if task_space and t == 3.5:
            assert np.abs(torque).max() > 0.01  # the Jacobian mapped a push: not a vacuous comparison
