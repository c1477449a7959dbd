"""Measure a live run: ``elsync launch`` of a scenario, then the numbers issue 3 asks for, per agent.

    python tools/bench_live.py [configs/ch3_exp.yaml] [--duration 30] [--out runs/bench-live] [--no-realtime]

Prints tick lateness p50/p99/p99.9, ticks over 200 us and over 1 ms, per-tick compute p50/p99,
datagrams sent/received/lost, late samples, |realized - requested delay| p99, and the largest
difference between the live joint trajectories and ``elsync sim`` of the same config.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from elsync_rt import config
from elsync_rt.analysis import livesummary
from elsync_rt.control import registry
from elsync_rt.sim.engine import simulate


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default="configs/ch3_exp.yaml")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", default="runs/bench-live")
    ap.add_argument("--no-realtime", action="store_true")
    a = ap.parse_args()
    out = Path(a.out)
    for old in out.glob("*.mcap"):
        old.unlink()
    cmd = [sys.executable, "-m", "elsync_rt.cli", "launch", a.config, "--duration", str(a.duration), "--out", str(out)]
    if a.no_realtime:
        cmd.append("--no-realtime")
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stdout, r.stderr)
        return 1
    scen = config.load(a.config).with_overrides(duration=a.duration)
    sim = simulate(scen)
    logs = sorted((livesummary.load_agent_log(str(p)) for p in out.glob("*.mcap")), key=lambda lg: lg.id)
    unit, scale = ("mm", 1e3) if scen.task_space else ("deg", 180 / np.pi)
    print(f"{scen.name}: {len(logs)} agents, {a.duration:g} s, realtime {'off' if a.no_realtime else 'on'}")
    head = (f"{'agent':>5} {'late p50':>8} {'p99':>7} {'p99.9':>7} {'>200us':>7} {'>1ms':>6} {'%>1ms':>6} "
            f"{'comp p50':>8} {'p99':>7} {'sent':>6} {'recv':>6} {'lost':>5} {'late':>5} {'|dT| p99 ms':>11} "
            f"{'live-sim max':>12}")
    print(head)
    for lg in logs:
        i = scen.agent_index(lg.id)
        late = lg.timing["lateness"] * 1e6
        comp = lg.timing["compute"] * 1e6
        stop = next((e["detail"] for e in reversed(lg.events) if e["kind"] == "stop"), {})
        dev = []
        n_late = 0
        for p in lg.peers.values():
            settled = (p["t"] > p["delay_requested"] + 0.005) & ~p["late"] & p["in_sync"]
            dev.append(np.abs(p["delay_realized"] - p["delay_requested"])[settled])
            n_late += int(p["late"].sum())
        d = np.concatenate(dev) * 1e3
        ok = lg.tick < len(sim.t)
        ticks = lg.tick[ok]
        y_live = lg.y[ok]
        y_sim = (sim.x if registry.get(scen.law).measures == "x" else sim.q)[i, ticks]
        diff = np.abs(y_live - y_sim).max() * scale
        p = np.percentile(late, [50, 99, 99.9])
        c = np.percentile(comp, [50, 99])
        print(f"{lg.id:>5} {p[0]:>8.1f} {p[1]:>7.1f} {p[2]:>7.1f} {int((late > 200).sum()):>7} "
              f"{int((late > 1000).sum()):>6} {100 * (late > 1000).mean():>6.2f} {c[0]:>8.1f} {c[1]:>7.1f} "
              f"{stop.get('sent', 0):>6} {stop.get('received', 0):>6} {stop.get('lost', 0):>5} {n_late:>5} "
              f"{np.percentile(d, 99):>11.4f} {diff:>9.3f} {unit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
