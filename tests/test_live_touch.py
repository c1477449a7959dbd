"""The real Touch driver path (ctypes over the HD API) in live agents, against the C stand-in library."""
from __future__ import annotations

import csv
import os
import subprocess

import numpy as np
import pytest

from elsync_rt.analysis import livesummary
from elsync_rt.log.reader import read_log
from livehelpers import MIN_TICK_SHARE, agent_cmd, events, scenario_file




@pytest.mark.parametrize("name,mode,clock", [("ch3_exp", "joint", "device"), ("ch4_exp", "cartesian", "device"),
                                             ("ch3_exp", "joint", "timer")])
def test_agents_drive_the_standin_touch(tmp_path, standin, name, mode, clock):
    """Agent 1 on the stand-in Touch through the HD API, its compiled loop calling the servo library
    (runtime.touchkernel), on the device's clock or the timer."""
    dur = 6.0
    device = {"type": "touch", "library": str(standin), "name": "Default Device", "mode": mode, "clock": clock,
              "stall_timeout": 0.1}  # shared CI machines: a starved (non-real-time) stand-in thread is not a stall
    if mode == "joint":
        device["torque_limit"] = [0.2, 0.35]
    else:
        # y below the law's start-up peak (~1.4 N; ~0.9 N after 1 s) so the limit binds; x, z the nominal 3.3 N
        device["force_limit"] = [3.3, 1.2, 3.3]
    cfg = scenario_file(tmp_path, name, device=device)
    # each stand-in writes what it was commanded, frame by frame (HD_STANDIN_TRACE), to check the limits
    env = dict(os.environ)
    procs = {i: subprocess.Popen(agent_cmd(cfg, i, tmp_path / f"a{i}.mcap", dur), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True,
                                 env={**env, "HD_STANDIN_TRACE": str(tmp_path / f"trace{i}.csv")})
             for i in (1, 2, 3)}
    for i, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"agent {i}: {err}"
    for i in (1, 2, 3):
        log = read_log(tmp_path / f"a{i}.mcap")
        kinds = [e["kind"] for e in events(log, i)]
        assert "fault" not in kinds and kinds[-1] == "stop"
        assert next(e for e in events(log, i) if e["kind"] == "start")["detail"]["loop"] == "compiled"
        lg = livesummary.load_agent_log(str(tmp_path / f"a{i}.mcap"))
        assert len(lg.tick) > MIN_TICK_SHARE * dur * 1000
        err = np.linalg.norm(lg.e, axis=1)
        assert np.all(np.isfinite(err))
        # the law drives the simulated Touch toward the trajectory
        assert err[-500:].mean() < 0.5 * err[:50].mean() or err[-500:].max() < (0.02 if mode == "cartesian" else 0.05)
        # what reached the device (the stand-in's per-frame trace) stays within the configured limits, and the
        # law did command something (not a vacuous bound)
        rows = list(csv.DictReader((tmp_path / f"trace{i}.csv").open()))
        if mode == "cartesian":
            # positions come from HD_CURRENT_POSITION (mm) converted to m (mm would be ~100x larger)
            state = log.topics[f"/agent/{i}/state"]
            x = np.array([m["x"] for m in state.messages])
            assert np.abs(x).max() < 0.3
            f = np.array([[float(r[f"req_f{j}_N"]) for j in (1, 2, 3)] for r in rows])
            lim = np.array(device["force_limit"])
            assert np.all(np.abs(f).max(axis=0) <= lim * (1 + 1e-12)), np.abs(f).max(axis=0)
            # the law asked for more than 1.2 N on y (its command is logged before the clamp) and the device
            # got exactly the limit there: the clamp acted, the bound is not vacuous
            cmd = np.array([m["force"] for m in state.messages])
            assert np.abs(cmd[:, 1]).max() > lim[1]
            assert np.abs(f[:, 1]).max() == pytest.approx(lim[1], rel=1e-9)
        else:
            tau = np.array([[float(r[f"req_tau{j}_mNm"]) for j in (1, 2, 3)] for r in rows]) * 1e-3  # N m
            assert np.all(np.abs(tau).max(axis=0) <= np.array([0.2, 0.35, 0.35]) * (1 + 1e-12)), \
                np.abs(tau).max(axis=0)
            assert np.abs(tau).max() > 1e-3


def run_with_touch_agent1(tmp_path, standin, duration, network=None, disturbances=None, **env1):
    """ch3_exp on loopback: agent 1 on the stand-in Touch (device clock) with ``env1`` in its environment,
    agents 2-3 simulated, ``network`` merged into the config's, ``disturbances`` (if given) the config's;
    every agent must exit 0."""
    import os
    import subprocess

    import yaml

    from livehelpers import agent_cmd

    cfg = scenario_file(tmp_path, "ch3_exp")
    data = yaml.safe_load(cfg.read_text())
    # a stall timeout for shared CI machines: a starved stand-in thread is not a stalled servo
    data["agents"][0]["device"] = {"type": "touch", "library": str(standin), "stall_timeout": 0.1}
    data["network"] = {**data.get("network", {}), **(network or {})}
    if disturbances is not None:
        data["disturbances"] = disturbances
    cfg.write_text(yaml.safe_dump(data))
    procs = {i: subprocess.Popen(agent_cmd(cfg, i, tmp_path / f"a{i}.mcap", duration), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env={**os.environ, **(env1 if i == 1 else {})})
             for i in (1, 2, 3)}
    for i, p in procs.items():
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"agent {i}: {err}"


def test_a_disturbance_window_pushes_the_touchs_command(tmp_path, standin):
    """A push of 50 mN m on agent 1's waist (a stand-in Touch, device clock) from 2.0 to 2.6 s: the command the
    device got (its trace) and the logged tau step by the push at the window's edges (``loop._disturb``)."""
    amp, start, stop = 0.05, 2.0, 2.6
    trace = tmp_path / "trace.csv"
    env = {"HD_STANDIN_TRACE": str(trace)}
    # config axes count from 1: the waist
    run_with_touch_agent1(tmp_path, standin, 3.5, disturbances=[{"agent": 1, "axis": 1, "start": start,
                                                               "stop": stop, "amplitude": amp}], **env)
    log = read_log(tmp_path / "a1.mcap")
    assert next(e for e in events(log, 1) if e["kind"] == "start")["detail"]["loop"] == "compiled"
    state = log.topics["/agent/1/state"]
    t = np.array([m["t"] for m in state.messages])
    tau = np.array([m["tau"] for m in state.messages])
    dtau = np.diff(tau[:, 0])
    inside = (t >= start) & (t < stop)
    k_on, k_off = int(np.argmax(inside)), int(np.argmax(t >= stop))
    assert t[k_on - 1] < start and t[k_off - 1] < stop
    # the law's own command changes by far less per frame after 1 s: the steps are the push
    # (over one frame: after a frame a busy machine made the loop skip, the law's step spans two; a fifth of
    # the push: on a loaded machine a servo frame that came late moved the stand-in's arm further, and the
    # law's command by up to 6 mN m in one frame)
    calm = (t[1:] > 1.0) & (np.abs(t[1:] - start) > 0.01) & (np.abs(t[1:] - stop) > 0.01) & (np.diff(t) < 1.5e-3)
    assert np.abs(dtau[calm]).max() < 0.2 * amp
    assert dtau[k_on - 1] == pytest.approx(amp, abs=0.1 * amp)
    assert dtau[k_off - 1] == pytest.approx(-amp, abs=0.1 * amp)
    # the device got it: its per-frame trace steps by the push (mN m) at the same edges
    rows = list(csv.DictReader(trace.open()))
    tt = np.array([float(r["t_s"]) for r in rows])
    req = np.array([float(r["req_tau1_mNm"]) for r in rows]) * 1e-3
    commanded = np.nonzero(req)[0]
    first, end = int(commanded[0]), int(commanded[-1]) + 1  # the frames the agent commanded: from its t = 0 (no
    tt, req = tt[:end], req[:end]                           # command before) to its stop (zero output after)
    dreq = np.diff(req)
    # 1 s past the run's start (the device's frames begin earlier, at its start, by a time a busy machine
    # lengthens), between frames the loop commanded: a frame the device zeroed for a stale command (a busy
    # machine can hold a non-real-time loop for over the 3 ms command_timeout) is a step of the whole command
    late = (tt[1:] > tt[first] + 1.0) & (req[:-1] != 0.0) & (req[1:] != 0.0)
    assert np.abs(dreq[late]).max() == pytest.approx(amp, abs=0.1 * amp)
    assert np.sum(np.abs(dreq[late]) > 0.5 * amp) == 2  # one step up, one down


def test_a_stalled_loop_is_zeroed_by_the_device_side_watchdog(tmp_path, standin):
    """The loop of agent 1 (stand-in Touch, device clock) stalls for 50 ms at t = 2 s (test hook). The
    native servo callback must output zero within command_timeout (3 ms) of the last fresh command, by
    itself, and normal output must return after the stall; the agent logs the episode."""
    import csv

    trace = tmp_path / "trace.csv"
    run_with_touch_agent1(tmp_path, standin, 3.5, ELSYNC_TEST_STALL="2.0:0.05", HD_STANDIN_TRACE=str(trace))
    log = read_log(tmp_path / "a1.mcap")
    stale = [e["detail"] for e in events(log, 1) if e["kind"] == "command_stale"]
    longest = max(stale, key=lambda d: d["duration"])
    assert 0.03 < longest["duration"] < 0.5, stale          # ~47 ms: the 50 ms stall less the 3 ms timeout
    rows = list(csv.DictReader(trace.open()))
    t = np.array([float(r["t_s"]) for r in rows])
    req = np.array([[float(r[f"req_tau{j}_mNm"]) for j in (1, 2, 3)] for r in rows])
    zero = np.all(req == 0.0, axis=1)
    # the stall: the longest run of zero-request frames after the loop started commanding
    first_cmd = int(np.argmax(~zero))
    runs, start = [], None
    for k in range(first_cmd, len(zero)):
        if zero[k] and start is None:
            start = k
        elif not zero[k] and start is not None:
            runs.append((start, k))
            start = None
    a, b = max(runs, key=lambda r: t[r[1]] - t[r[0]])
    assert 0.03 < t[b] - t[a] < 0.5
    # before it, the last command repeated (the loop wrote nothing new) for at most the 3 ms timeout
    k = a - 1
    while k > 0 and np.array_equal(req[k - 1], req[a - 1]):
        k -= 1
    # (measured over the frames that output it: the VM can hold the servo thread itself for tens of ms --
    # a CI run saw a 21 ms gap between the last repeat and the first zero frame, which then came at once)
    assert t[a - 1] - t[k] <= 0.003 + 0.0015, (t[a - 1] - t[k])
    # and after it, normal (changing, non-zero) output again: at once, and on nearly every frame after (a busy
    # machine can hold the non-real-time loop past the 3 ms timeout again, for a frame or two, as a busy-core
    # suite run saw 42 frames after the stall; an agent whose output did not come back fails either way)
    after = req[b:b + 200]
    live = np.any(after != 0.0, axis=1)
    assert live[0] and live[:50].mean() >= 0.9 and len(np.unique(after[:, 1])) > 20, np.flatnonzero(~live[:50])


def test_a_jittering_servo_rate_drives_the_loop_and_the_delays_stay_exact(tmp_path, standin):
    """The real scheduler's rate varies (700-1000 Hz here): agent 1's law runs once per servo frame at the
    frame's own time (device_period follows the device), it still tracks, and its out-neighbour still reads
    it at exactly t - T (agent 1 sends a sample for every 1 ms grid tick, interpolated between frames)."""
    import subprocess
    import sys

    dur = 5.0
    run_with_touch_agent1(tmp_path, standin, dur, None, HD_STANDIN_RATE="700-1000:7")
    log1 = read_log(tmp_path / "a1.mcap")
    start = next(e for e in events(log1, 1) if e["kind"] == "start")
    assert start["detail"]["loop"] == "compiled"
    period = np.array([m["device_period"] for m in log1.topics["/agent/1/timing"].messages])
    assert 1.05e-3 < np.median(period) < 1.43e-3            # the device's rate, not an assumed 1 ms
    lg = livesummary.load_agent_log(str(tmp_path / "a1.mcap"))
    err = np.linalg.norm(lg.e, axis=1)
    assert np.all(np.isfinite(err)) and err[-300:].mean() < 0.5 * err[:30].mean()
    peer = read_log(tmp_path / "a3.mcap").topics["/agent/3/peer/1"].messages
    t = np.array([m["t"] for m in peer])
    req = np.array([m["delay_requested"] for m in peer])
    real = np.array([m["delay_realized"] for m in peer])
    late = np.array([m["late"] for m in peer])
    settled = (t > req + 0.01) & ~late
    assert settled.sum() > 0.8 * dur * 1000 * 0.9
    assert np.abs(real - req)[settled].max() < 1e-6         # exactly the requested delay, on agent 3's grid
    # and the law is re-run from the log bit for bit, over the measured periods
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "replay", str(tmp_path / "a1.mcap"), "--rerun"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "bit for bit" in r.stdout, r.stdout + r.stderr


def test_signals_zero_the_touch_at_once_and_the_teardown_completes(tmp_path, standin):
    """SIGINT to agent 1 (stand-in Touch, compiled loop), then three more signals 1 ms apart while it stops: the
    device outputs zero from the frame after the first signal (the servo's own handler: the compiled loop runs
    up to 100 ticks before Python sees the signal), and the teardown runs whole despite the others (the
    stand-in writes its trace and report at hdDisableDevice)."""
    import json
    import signal
    import time

    import yaml

    from livehelpers import wait_started

    cfg = scenario_file(tmp_path, "ch3_exp")
    data = yaml.safe_load(cfg.read_text())
    data["agents"][0]["device"] = {"type": "touch", "library": str(standin), "stall_timeout": 0.1}
    cfg.write_text(yaml.safe_dump(data))
    trace, report = tmp_path / "trace.csv", tmp_path / "report.json"
    env = {"HD_STANDIN_TRACE": str(trace), "HD_STANDIN_REPORT": str(report)}
    procs = {i: subprocess.Popen(agent_cmd(cfg, i, tmp_path / f"a{i}.mcap", 30.0), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env={**os.environ, **(env if i == 1 else {})})
             for i in (1, 2, 3)}
    try:
        wait_started([tmp_path / f"a{i}.mcap" for i in (1, 2, 3)])
        time.sleep(1.5)
        t_signal = time.monotonic()
        for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM, signal.SIGINT):
            procs[1].send_signal(sig)
            time.sleep(0.001)
        _, err = procs[1].communicate(timeout=60)
        assert procs[1].returncode == 0, err
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            p.communicate(timeout=60)
    rep = json.loads(report.read_text())                     # hdDisableDevice ran
    assert rep["app_thread_queries"] == 0, rep.get("first_app_thread_query")
    rows = list(csv.DictReader(trace.open()))
    t = np.array([float(r["t_s"]) for r in rows])
    req = np.array([[float(r[f"req_tau{j}_mNm"]) for j in (1, 2, 3)] for r in rows])
    before = (t > t_signal - 0.5) & (t < t_signal - 0.01)
    assert np.any(req[before] != 0.0)                        # the law was commanding the device
    after = t > t_signal + 0.003                              # a frame under way when the signal came, and one
    assert after.sum() >= 2 and np.all(req[after] == 0.0), t[after][np.any(req[after] != 0.0, axis=1)] - t_signal
    log = read_log(tmp_path / "a1.mcap")
    assert events(log, 1)[-1]["kind"] == "stop"
