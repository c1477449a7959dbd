"""Device and law faults in live agents: zero output, a clear event, a closed log, exit 1; the peers go on.

Real agent processes on loopback (ch3_exp: ring 2 -> 1, 3 -> 2, 1 -> 3). The victim drives a Touch through
devices/touch.py against the C stand-in HD library; the fault is injected from the environment
(``HD_STANDIN_INJECT``, see hd_standin.h), so no Python of the agent is touched. What the stand-in was told
comes from the stand-in itself: ``HD_STANDIN_REPORT`` makes ``hdDisableDevice`` write, in C, the largest
command the application requested before the injection, in the frame right after it, and in every frame
after that (see hd_standin.h), so "output zeroed" is checked at the device, not in the agent's own log.
Peers run simulated devices (less CPU: four Python 1 kHz loops on a small machine would overrun).
"""
from __future__ import annotations

import csv
import ctypes
import json
import math
import os
import subprocess
import time

import numpy as np
import pytest
import yaml

import devices
from devices import DEV_NONFINITE_STATE, HD_COMM_ERROR, HD_DEVICE_FAULT, HD_EXCEEDED_MAX_FORCE, HD_INVALID_VALUE
from elsync_rt import config as cfgmod
from elsync_rt.log.reader import read_log
from livehelpers import BLOWUP, agent_cmd, events, overflow_tick, overflows, scenario_file

DURATION = 3.5       # s of experiment per run
INJECT_TICK = 2500   # servo ticks after hdInitDevice; t = 0 comes ~1 s after it, so the fault is at t ~ 1.5 s
PEER_TIMEOUT = 0.25  # network.peer_timeout (the default)
OBSERVER = {1: 3, 2: 1, 3: 2}  # who listens to whom in the ring: the victim's out-neighbour sees it go




# the vendor example's torque clamp; a stall timeout for shared CI machines, where the stand-in's servo thread
# runs without real-time priority (a starved thread is not a stalled servo)
TOUCH = {"type": "touch", "name": "Default Device", "mode": "joint", "torque_limit": [0.2, 0.35], "stall_timeout": 0.1}
DEVICE_FAULT_CLEAR_TICKS = 500  # device.device_fault_clear (0.5 s): a device fault that does not clear latches


def run_group(tmp_path, standin, victim: int, inject: str | None, victim_over: dict | None = None,
              duration: float = DURATION, device_over: dict | None = None):
    """Three agents; the victim on the stand-in Touch with ``HD_STANDIN_INJECT=inject``."""
    cfg = scenario_file(tmp_path, "ch3_exp", network={"peer_timeout": PEER_TIMEOUT})
    data = yaml.safe_load(cfg.read_text())
    for a in data["agents"]:
        if a["id"] == victim:
            a["device"] = {**TOUCH, "library": str(standin), **(device_over or {})}
            a.update(victim_over or {})
    cfg.write_text(yaml.safe_dump(data))
    report = tmp_path / f"standin-{victim}.json"
    procs = {}
    for i in (1, 2, 3):
        env = dict(os.environ)
        env.pop("HD_STANDIN_INJECT", None)
        if i == victim:
            env["HD_STANDIN_REPORT"] = str(report)
            env["HD_STANDIN_TRACE"] = str(tmp_path / f"trace-{victim}.csv")  # what it was commanded, frame by frame
            if inject:
                env["HD_STANDIN_INJECT"] = inject
        procs[i] = subprocess.Popen(agent_cmd(cfg, i, tmp_path / f"a{i}.mcap", duration), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env)
    out = {}
    for i, p in procs.items():
        _, err = p.communicate(timeout=120)
        out[i] = (p.returncode, err)
    logs = {i: read_log(tmp_path / f"a{i}.mcap") for i in (1, 2, 3)}
    rep = json.loads(report.read_text()) if report.exists() else None
    return cfg, out, logs, rep


def run_group_into_the_run(tmp_path, standin, victim: int, inject: str):
    """``run_group`` with a fault injected ``INJECT_TICK`` servo ticks after the device's start; again (at most
    twice) when the victim had not run 0.2 s yet when it came: the agents' start (each loading its compiled loop,
    then the peers' handshake) took longer than that, as on a loaded machine, which is not the agent's fault."""
    for attempt in range(3):
        where = tmp_path / f"attempt{attempt}"
        where.mkdir()
        res = run_group(where, standin, victim, inject)
        t_state = res[2][victim].topics[f"/agent/{victim}/state"].field("t")[1]
        if len(t_state) and t_state.max() > 0.2:
            break
    return res


def check_victim_stopped(victim, out, logs, source):
    """Exit 1, one fault event then the stop event, nothing logged after, the log closed."""
    code, err = out[victim]
    assert code == 1, f"agent {victim} exited {code}: {err}"
    log = logs[victim]
    assert not log.truncated, "the victim's log was not closed (summary/footer missing)"
    ev = events(log, victim)
    kinds = [e["kind"] for e in ev]
    assert kinds.count("fault") == 1 and kinds[-1] == "stop" and kinds[-2] == "fault", kinds
    fault, stop = ev[-2], ev[-1]
    assert fault["detail"]["source"] == source
    assert stop["t"] == fault["t"]
    assert stop["detail"]["log_dropped"] == 0
    t_state = log.topics[f"/agent/{victim}/state"].field("t")[1]
    assert t_state.max() < fault["t"] + 1e-9  # the faulting tick is not logged as a normal one
    return fault, stop, err


def check_peers_go_on(victim, out, logs, t_fault):
    for i in (1, 2, 3):
        if i == victim:
            continue
        code, err = out[i]
        assert code == 0, f"peer {i} exited {code}: {err}"
        log = logs[i]
        assert not log.truncated
        ev = events(log, i)
        assert "fault" not in [e["kind"] for e in ev] and ev[-1]["detail"]["reason"] == "end of run"
        t_state = log.topics[f"/agent/{i}/state"].field("t")[1]
        # ran to the end, and kept ticking after the fault (a loaded test machine may skip some ticks)
        assert t_state.max() >= DURATION - 0.005
        assert (t_state > t_fault).sum() > 0.5 * (DURATION - t_fault) * 1000
    obs = OBSERVER[victim]
    ev = events(logs[obs], obs)
    down = [e for e in ev if e["kind"] == "peer_down" and e["detail"].get("peer") == victim]
    assert len(down) == 1, f"agent {obs} did not drop agent {victim}: {[e['kind'] for e in ev]}"
    t_down = down[0]["t"]
    # dropped when it said BYE, at the latest after the timeout (plus the loop's slack on a loaded machine)
    assert t_fault - 0.01 <= t_down <= t_fault + PEER_TIMEOUT + 0.15, (t_fault, t_down)
    peer = logs[obs].topics[f"/agent/{obs}/peer/{victim}"]
    t = np.array([m["t"] for m in peer.messages])
    in_sync = np.array([m["in_sync"] for m in peer.messages])
    # in the sums while it ran (a tick whose sample came late on a loaded machine is left out by design)
    assert in_sync[(t > 0.3) & (t < t_fault - 0.05)].mean() > 0.8
    assert not in_sync[t >= t_down].any()                     # out of them once dropped
    assert not [e for e in ev if e["kind"] == "peer_up" and e["t"] > t_down]


def check_zero_output(rep, *, event: bool, nan_reading: bool = False, latch_after: int = 0):
    """What the stand-in says it was asked for (see hd_standin.h, hdStandinWriteReport)."""
    assert rep is not None, "no stand-in report: hdDisableDevice was not called (device not stopped)"
    assert rep["before"]["max_abs_torque_mNm"] > 1.0  # the law did command torque before the fault
    if event:
        assert rep["event_frame"] >= 0, "the injection never fired"
        # from the frame after the one in which the error was reported, the driver requested exactly zero
        assert rep["after"]["frames"] >= 2 and rep["after"]["max_abs_torque_mNm"] == 0.0, rep
        assert rep["after"]["max_abs_force_N"] == 0.0
        if nan_reading:  # a non-finite reading is seen in the frame that reads it: zero in that frame already
            assert rep["event"]["max_abs_torque_mNm"] == 0.0, rep
        # the agent stopped the device promptly (within 50 servo ticks of the latch)
        assert rep["after"]["frames"] < 50 + latch_after, rep
    assert rep["trailing_zero_frames"] >= 2
    assert rep["last_requested_torque_mNm"] == [0.0, 0.0, 0.0]
    assert rep["last_committed_torque_mNm"] == [0.0, 0.0, 0.0]
    assert rep["nonfinite_rejected"] == 0  # nothing non-finite was ever sent to the device
    assert rep["force_output_enabled"] is False  # the driver disabled the output before hdDisableDevice


DEVICE_CASES = [
    # (victim, HD_STANDIN_INJECT, what the stand-in fired, the agent's fault code and name); the victims
    # cover the reference agent (1) and the others, the specs the spellings of hd_standin.h
    pytest.param(1, f"HD_DEVICE_FAULT@{INJECT_TICK}", "HD_DEVICE_FAULT", HD_DEVICE_FAULT, "HD_DEVICE_FAULT",
                 id="device-fault-0x300"),
    pytest.param(2, f"0x0302@{INJECT_TICK}", "HD_COMM_ERROR", HD_COMM_ERROR, "HD_COMM_ERROR", id="comm-error-0x302"),
    # force errors latch only after force_error_limit (10) of them within force_error_window (1 s)
    pytest.param(3, ",".join(f"513@{INJECT_TICK + k}" for k in range(10)), "HD_EXCEEDED_MAX_FORCE",
                 HD_EXCEEDED_MAX_FORCE, "HD_EXCEEDED_MAX_FORCE", id="max-force-0x201-x10"),
    pytest.param(2, f"nan2@{INJECT_TICK}", "nan2", DEV_NONFINITE_STATE, "DEV_NONFINITE_STATE",
                 id="nan-joint-reading"),
]


@pytest.mark.parametrize("victim,inject,what,code,name", DEVICE_CASES)
def test_device_fault_zeroes_output_stops_and_peers_drop_it(tmp_path, standin, victim, inject, what, code, name):
    _, out, logs, rep = run_group_into_the_run(tmp_path, standin, victim, inject)
    fault, stop, err = check_victim_stopped(victim, out, logs, "device")
    assert fault["detail"]["code"] == code
    assert fault["detail"]["error"][:2] == [code, name]
    assert name in stop["detail"]["reason"] and name in err
    assert fault["t"] > 0.2, f"the fault came at t = {fault['t']} s, not mid-run (start barrier too slow?)"
    check_zero_output(rep, event=True, nan_reading=name == "DEV_NONFINITE_STATE",
                      latch_after=DEVICE_FAULT_CLEAR_TICKS if code == HD_DEVICE_FAULT else 10)
    assert set(e["what"] for e in rep["events"] if e["what"] != "watchdog") == {what}
    assert stop["detail"]["device"]["codes"].get(name, 0) >= (1 if code < 0x1000 else 0)
    check_peers_go_on(victim, out, logs, fault["t"])


def test_law_nonfinite_command_zeroes_output_and_stops(tmp_path, standin):
    """A config-only law blow-up. The plant cannot do it: the device clamps the torque, and a simulated plant
    that diverges is caught by SimDevice itself (DEV_NONFINITE_STATE, a device fault). The estimates can:
    theta_hat(p2) = 1e308 multiplies q_d1'' in Y_d th^ and b_hat = 1.7e308 is subtracted; with the adaptation
    gains at zero both stay put, and tau_1 = 1e308 q_d1''(t) - 1.7e308 overflows to -inf at the first tick
    where q_d1'' < -0.097 rad/s^2 (t ~ 1.8 s). Before that tau_1 is huge but finite: the device clamps it."""
    victim = 3
    over = BLOWUP
    # the clamped torque swings the light simulated arm past the device's velocity limit before the law
    # overflows: here those recoverable errors must not latch (64 within 1 ms never happen)
    cfg, out, logs, rep = run_group(tmp_path, standin, victim, None, over,
                                    device_over={"force_error_limit": 64, "force_error_window": 0.001})
    # the tick where it must happen, from the trajectory alone (the other terms are far below one ulp)
    scen = cfgmod.load(cfg)
    k_pred = overflow_tick(scen, int(DURATION * 1000))
    assert k_pred is not None and k_pred * scen.dt > 0.5
    fault, stop, err = check_victim_stopped(victim, out, logs, "law")
    assert "non-finite command" in stop["detail"]["reason"] and "non-finite command" in err
    # the victim's loop runs on its Touch's servo frames, at their own times (off the 1 ms grid): the fault
    # is at the first frame past the overflow, which lies between grid ticks k_pred - 1 and k_pred
    t_pred = k_pred * scen.dt
    t_state = logs[victim].topics[f"/agent/{victim}/state"].field("t")[1]
    assert t_pred - scen.dt - 1e-9 <= fault["t"] < t_pred + 0.1, (fault["t"], t_pred)
    assert overflows(scen, fault["t"]) and not overflows(scen, t_state.max())  # every tick before gave a finite command
    assert t_state.max() < fault["t"]
    assert fault["detail"]["command"][0] is None  # -inf, written as null
    check_zero_output(rep, event=False)
    # clamped: tau_1 (~1e308) reached the waist exactly at its limit, and no joint got more than its own
    # (the shoulder's torque swings with the arm, which the clamped push throws around: it may or may not
    # reach its 350 mN m limit before the overflow)
    with open(tmp_path / f"trace-{victim}.csv") as f:
        tau = np.array([[float(r[f"req_tau{j}_mNm"]) for j in (1, 2, 3)] for r in csv.DictReader(f)])
    assert np.abs(tau[:, 0]).max() == pytest.approx(200.0, rel=1e-12)
    assert np.all(np.abs(tau).max(axis=0) <= np.array([200.0, 350.0, 350.0]) * (1 + 1e-12))
    assert rep["before"]["max_abs_torque_mNm"] <= 350.0 * (1 + 1e-12)
    check_peers_go_on(victim, out, logs, fault["t"])


# ------------------------------------------------------------------ the injection controls themselves

@pytest.fixture
def hdlib(standin):
    lib = ctypes.CDLL(str(standin))
    lib.hdStandinInjectSpec.restype = ctypes.c_int
    lib.hdStandinInjectSpec.argtypes = [ctypes.c_char_p]
    lib.hdStandinSpecError.restype = ctypes.c_char_p
    lib.hdStandinWriteReport.argtypes = [ctypes.c_char_p]
    assert lib.hdStandinReset() == 1
    yield lib
    lib.hdStandinReset()


@pytest.mark.parametrize("spec,n", [("0x0302@2000", 1), ("nan@2000", 1), ("HD_COMM_ERROR@1, comm_error@2", 2),
                                    ("inf3@0 -inf1@5;770@9", 3), ("", 0), ("  ", 0)])
def test_inject_spec_accepted(hdlib, spec, n):
    assert hdlib.hdStandinInjectSpec(spec.encode()) == n


@pytest.mark.parametrize("spec,words", [("0x0302", "WHAT@TICKS"), ("0x9999@1", "HD error code"),
                                        ("nan4@1", "joint 1-3"), ("770@x", "servo ticks"),
                                        ("0302@1", "HD error code"),  # decimal 302: not a code (no octal)
                                        ("HD_COMM_ERROR@-1", "servo ticks"), ("+nan@1", "nan/inf"),
                                        (",".join(["nan@1"] * 17), "pending")])
def test_inject_spec_refused_whole(hdlib, spec, words):
    assert hdlib.hdStandinInjectSpec(spec.encode()) == -1
    assert words in hdlib.hdStandinSpecError().decode()


def test_malformed_env_spec_fails_the_start_loudly(standin, hdlib, monkeypatch, capfd):
    monkeypatch.setenv("HD_STANDIN_INJECT", "0x0302@soon")
    d = devices.TouchDevice(library_path=str(standin))
    with pytest.raises(devices.DeviceError) as exc:
        d.start()
    assert exc.value.code == HD_INVALID_VALUE
    assert "HD_STANDIN_INJECT=0x0302@soon" in capfd.readouterr().err
    assert not hdlib.hdStandinIsInitialized()


def test_env_nan_reading_in_process_and_report(standin, hdlib, monkeypatch, tmp_path):
    report = tmp_path / "r.json"
    hdlib.hdStandinSetParams(None, None, ctypes.c_double(0.0), ctypes.c_double(0.0))  # no gravity: the arm
    # would fall faster than the device's velocity limit (HD_EXCEEDED_MAX_VELOCITY, ten of them latch)
    monkeypatch.setenv("HD_STANDIN_INJECT", "inf1@150")
    monkeypatch.setenv("HD_STANDIN_REPORT", str(report))
    # the injection counts servo ticks from hdStartScheduler: the torque goes out before tick 150 only
    # because the first write does not stall (start() loads its compiled limits before the device opens)
    d = devices.TouchDevice(library_path=str(standin))
    d.start()
    try:
        q = np.zeros(3)
        for _ in range(2000):
            status = d.read(q)
            if status:
                break
            # a read that says "ok" must never hand out inf (the contract). Known race: TouchDevice's servo
            # publishes a sample before it checks it, so a read between the two can (rare at 1 kHz polling)
            assert np.all(np.isfinite(q)), q
            d.write(np.array([0.05, 0.0, 0.0]))
            time.sleep(0.001)
        assert status == DEV_NONFINITE_STATE
        assert d.last_error[1] == "DEV_NONFINITE_STATE"
    finally:
        d.stop()
    rep = json.loads(report.read_text())
    # the device's own watchdog may trip too when a loaded machine holds the servo thread past the
    # budget before its first tick ends; the injection is the one event this test asks for
    injected = [e for e in rep["events"] if e["what"] != "watchdog"]
    assert injected == [{"what": "inf1", "tick": 150, "frame": rep["event_frame"]}]
    assert rep["event"]["max_abs_torque_mNm"] == 0.0 and rep["after"]["max_abs_torque_mNm"] == 0.0
    assert rep["before"]["max_abs_torque_mNm"] == pytest.approx(50.0)
    assert rep["nonfinite_reading"] is True and rep["fault"] is None
    # the plant itself is fine: only the reading is broken
    q3 = (ctypes.c_double * 3)()
    hdlib.hdStandinGetJoints(q3)
    assert all(math.isfinite(v) for v in q3)


def test_one_force_error_is_recovered_not_fatal(tmp_path, standin):
    """A single HD_EXCEEDED_MAX_FORCE (a kick) zeroes a frame and is counted; the run goes on (the vendor:
    device errors "are typically recovered automatically by HDAPI")."""
    victim = 3
    _, out, logs, rep = run_group(tmp_path, standin, victim, f"513@{INJECT_TICK}")
    code, err = out[victim]
    assert code == 0, err
    ev = events(logs[victim], victim)
    kinds = [e["kind"] for e in ev]
    assert "fault" not in kinds and kinds[-1] == "stop"
    # (the stand-in arm may also trip the velocity limit as it drops before the start: not counted here)
    fe = [e for e in ev if e["kind"] == "force_error" and e["detail"]["error"] == "HD_EXCEEDED_MAX_FORCE"]
    assert len(fe) == 1
    assert ev[-1]["detail"]["device"]["codes"]["HD_EXCEEDED_MAX_FORCE"] == 1
    assert rep["after"]["max_abs_torque_mNm"] > 1.0   # the law kept commanding after it
