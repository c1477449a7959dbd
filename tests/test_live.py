"""Live agents as real processes with real UDP sockets on loopback."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from elsync_rt import config
from elsync_rt.analysis import livesummary
from elsync_rt.log.reader import read_log
from elsync_rt.sim.engine import simulate
from livehelpers import assert_ticked, events, scenario_file, start_agent, wait_started

DURATION = 12.0
SPREAD_TICKS = 10_000  # the early spread of sync on against off: the first 10 s (the sync-off run's length)


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """ch3_exp launched as three processes, sync on (12 s) and off (10 s: only its early spread is compared)."""
    tmp = tmp_path_factory.mktemp("launch")
    cfg = scenario_file(tmp)
    runs = {}
    for sync in (True, False):
        out = tmp / ("on" if sync else "off")
        cmd = [sys.executable, "-m", "elsync_rt.cli", "launch", str(cfg),
               "--duration", str(DURATION if sync else SPREAD_TICKS * 1e-3),
               "--out", str(out), "--no-realtime"] + ([] if sync else ["--no-sync"])
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
        runs[sync] = (r, sorted(out.glob("*.mcap")), cfg)
    return runs


def test_launch_prints_summary_and_exits_0(launched):
    r, logs, _ = launched[True]
    assert r.returncode == 0, r.stderr
    assert len(logs) == 3
    for words in ("rms |e| last 5s", "late p50", "compute p50", "received", "|real-req| p99"):
        assert words in r.stdout


def test_three_agents_converge_and_follow_the_simulator(launched):
    _, logs, cfg = launched[True]
    scen = config.load(cfg).with_overrides(duration=DURATION)
    sim = simulate(scen)
    for path in logs:
        lg = livesummary.load_agent_log(str(path))
        i = scen.agent_index(lg.id)
        err = np.degrees(np.linalg.norm(lg.e, axis=1))
        assert err[-2000:].max() < 2.0  # deg: converged (the simulator gives ~1 deg at 12 s)
        assert err[-2000:].max() < err[:200].max() / 5
        # the same control code and plant as the simulator: the joint trajectories agree closely
        ticks = lg.tick[(lg.tick >= 0) & (lg.tick < len(sim.t))]
        rows = np.searchsorted(lg.tick, ticks)
        diff = np.degrees(np.abs(lg.q[rows] - sim.q[i, ticks]))
        # Measured here (2 cores, ch3_exp 12 s, --no-realtime, 15 launches, max / p99 / median of |q_live - q_sim|
        # per agent, deg; 2026-12-15): idle 0.12-0.70 / 0.03-0.21 / 0.007-0.013; with one `python -c 'while 1:
        # pass'` 0.67-3.11 / 0.22-1.15 / 0.037-0.054 (the 3.11 with a numba-compiling test run beside it);
        # with two 0.60-2.77 / 0.20-0.97 / 0.026-0.047. A starved agent skips ticks and its plant integrates
        # over the gap at the held torque, so the worst tick grows with the load (the former 2 deg bound on
        # the max failed in 3 of the 10 busy runs); the bulk of the run does not. Bounds, with their margin
        # over the worst busy run: median 0.25 deg (4.6x; 20x over idle), p99 2.0 deg (1.7x), max 5.0 deg
        # (1.6x). A different plant or law gives degrees over the whole run, which the median catches.
        med, p99 = np.median(diff), np.percentile(diff, 99)
        msg = f"agent {lg.id}: live vs simulated q: median {med:.3f}, p99 {p99:.3f}, max {diff.max():.3f} deg"
        assert med < 0.25 and p99 < 2.0 and diff.max() < 5.0, msg


def test_sync_shrinks_the_early_spread_live(launched):
    def spread(logs):
        ls = [livesummary.load_agent_log(str(p)) for p in logs]
        common = ls[0].tick
        for lg in ls[1:]:
            common = np.intersect1d(common, lg.tick)
        common = common[common <= SPREAD_TICKS]
        q = np.array([lg.q[np.searchsorted(lg.tick, common)] for lg in ls])
        return float(np.mean(q.max(axis=0) - q.min(axis=0)))

    assert spread(launched[True][1]) < spread(launched[False][1])


def test_realized_delays_match_the_requested(launched):
    _, logs, _ = launched[True]
    for path in logs:
        lg = livesummary.load_agent_log(str(path))
        for j, p in lg.peers.items():
            settled = (p["t"] > p["delay_requested"] + 0.01) & p["in_sync"]
            dev = np.abs(p["delay_realized"] - p["delay_requested"])[settled & ~p["late"]]
            assert len(dev) > 0.8 * settled.sum()
            # interpolated at exactly t - T on the sender's tick grid
            assert np.percentile(dev, 99) < 1e-6
            assert p["late"][settled].mean() < 0.01  # requested 60-150 ms >> loopback latency


def test_killed_agent_is_dropped_and_a_restarted_one_rejoins(tmp_path):
    cfg = scenario_file(tmp_path)
    dur = 14.0
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", dur) for i in (1, 2, 3)}
    wait_started([tmp_path / f"a{i}.mcap" for i in (1, 2, 3)])
    time.sleep(2.0)  # ~2000 ticks in sync, then agent 3 dies
    procs[3].send_signal(signal.SIGKILL)
    procs[3].wait(timeout=10)
    time.sleep(1.5)
    again = start_agent(cfg, 3, tmp_path / "a3-again.mcap", dur)
    for i in (1, 2):
        out, err = procs[i].communicate(timeout=120)
        assert procs[i].returncode == 0, err
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0, err
    # agent 2 listens to 3 (ring 3 -> 2): it dropped 3 from the sums and took it back
    log2 = read_log(tmp_path / "a2.mcap")
    kinds = [(e["kind"], e["detail"].get("peer")) for e in events(log2, 2)]
    down = kinds.index(("peer_down", 3))
    assert ("peer_up", 3) in kinds[down:]
    t_down = events(log2, 2)[down]["t"]
    peer = log2.topics["/agent/2/peer/3"]
    t = np.array([m["t"] for m in peer.messages])
    in_sync = np.array([m["in_sync"] for m in peer.messages])
    assert in_sync[t < t_down - 0.5].all()  # before the kill: in the sums
    gap = (t > t_down) & (t < t_down + 1.0)
    assert gap.any() and not in_sync[gap].any()  # dropped while silent
    assert in_sync[t > t.max() - 2.0].all()  # back in at the end
    # the survivors never stopped ticking
    assert_ticked(log2, 2, dur)
    # the restarted agent joined the running experiment on its grid, at a tick after its first self was
    # found dead (it was started 1.5 s after the kill), not at tick 0; how much later is its start-up's time
    log3 = read_log(tmp_path / "a3-again.mcap")
    start = next(e for e in events(log3, 3) if e["kind"] == "start")
    assert start["detail"]["first_tick"] > t_down / 1e-3, (start["detail"]["first_tick"], t_down)
    # the SIGKILLed agent's log is readable (its writer process finished or left complete chunks)
    dead = read_log(tmp_path / "a3.mcap")
    assert len(dead.topics["/agent/3/state"].log_time_ns) > 1000


def test_sigterm_zeroes_output_and_closes_the_log(tmp_path):
    cfg = scenario_file(tmp_path)
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", 30.0) for i in (1, 2, 3)}
    wait_started([tmp_path / f"a{i}.mcap" for i in (1, 2, 3)])
    time.sleep(1.0)
    for p in procs.values():
        p.send_signal(signal.SIGTERM)
    for i, p in procs.items():
        p.communicate(timeout=60)
        assert p.returncode == 0
        log = read_log(tmp_path / f"a{i}.mcap")
        assert not log.truncated  # finished properly: summary and footer written
        stop = [e for e in events(log, i) if e["kind"] == "stop"]
        assert len(stop) == 1 and stop[0]["detail"]["reason"] == "SIGTERM"
        assert stop[0]["detail"]["log_dropped"] == 0
        assert stop[0]["detail"]["lost"] == 0  # nothing lost on loopback
        assert 500 < len(log.topics[f"/agent/{i}/state"].log_time_ns) < 10000


def test_injected_loss_duplication_reordering(tmp_path):
    """Faults on the wire: the law keeps the last valid samples around the gaps and the log says so."""
    cfg = scenario_file(tmp_path, network={"inject": {"loss": 0.05, "duplicate": 0.05, "reorder": 0.05, "seed": 3}})
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", 8.0) for i in (1, 2, 3)}
    for i, p in procs.items():
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    for i in (1, 2, 3):
        log = read_log(tmp_path / f"a{i}.mcap")
        evs = events(log, i)
        stop = evs[-1]["detail"]
        inj = stop["injected"]
        assert inj["dropped"] > 100 and inj["duplicated"] > 100 and inj["reordered"] > 100
        (peer, counts), = stop["peers"].items()
        assert counts["lost"] > 0 and counts["duplicates"] > 0 and counts["out_of_order"] > 0
        assert any(e["kind"] == "link" and e["detail"]["lost_total"] > 0 for e in evs)
        # every tick still had a usable, bridged sample: the peer stayed in the sums after the start
        pt = log.topics[f"/agent/{i}/peer/{peer}"]
        t = np.array([m["t"] for m in pt.messages])
        in_sync = np.array([m["in_sync"] for m in pt.messages])
        assert in_sync[t > 0.5].mean() > 0.99
        lg = livesummary.load_agent_log(str(tmp_path / f"a{i}.mcap"))
        assert np.degrees(np.linalg.norm(lg.e[-1000:], axis=1)).max() < 3.0
    # and the re-run still reproduces every command from what the log holds
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "replay", *map(str, sorted(tmp_path.glob("a*.mcap"))),
                        "--rerun"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.count("bit for bit") == 3, r.stdout + r.stderr
