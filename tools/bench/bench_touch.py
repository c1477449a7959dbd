"""Measure the Touch's servo path live: ch3_exp with agent 1 on the stand-in Touch through the HD API
(native servo callback, the loop driven by the device's frames) and agents 2-3 simulated, on loopback.

    python tools/bench/bench_touch.py [configs/ch3_exp.yaml] [--duration 30] [--out runs/bench-touch]
                                [--no-realtime] [--rate 700-1000] [--clock device|timer]

Prints, for agent 1: the servo period p50 / p99 / max as the native callback measured it (its own
histogram, every frame), the frames it output as zero because the loop's command was stale
(and the stale episodes from the log), the loop's device_period, lateness and compute (which loop
ran: the start event's; ``ELSYNC_PYTHON_LOOP=1`` forces the Python one), and the HD error codes seen.
The issue's target: servo period p99 <= 1.05 ms and max <= 2 ms (with the old Python callback: p99
5.8 ms, max 16 ms).  Agents share the machine, one process each, their ticks staggered as
`elsync launch` staggers them.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

import devices
from elsync_rt.analysis import livesummary


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default="configs/ch3_exp.yaml")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", default="runs/bench-touch")
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--rate", default=None, help="stand-in rate jitter, e.g. 700-1000 (HD_STANDIN_RATE)")
    ap.add_argument("--clock", choices=("device", "timer"), default="device", help="what drives agent 1's loop")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.mcap"):
        old.unlink()
    lib = devices.build_standin(out / "hd")
    data = yaml.safe_load(Path(a.config).read_text())
    first = data["agents"][0]
    first["device"] = {**(data.get("device") or {}), **first.get("device", {}), "type": "touch", "library": str(lib),
                       "clock": a.clock}
    first["device"].pop("encoder_resolution", None)
    cfg = out / "bench_touch.yaml"
    cfg.write_text(yaml.safe_dump(data))
    env = dict(os.environ)
    if a.rate:
        env["HD_STANDIN_RATE"] = a.rate
    # one process per agent, as `elsync launch` starts them (which refuses real devices), phases staggered
    procs = []
    n = len(data["agents"])
    for idx, ag in enumerate(data["agents"]):
        cmd = [sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg), "--id", str(ag["id"]),
               "--out", str(out / f"agent{ag['id']}.mcap"), "--duration", str(a.duration),
               "--phase-us", str(int(1e6 * data.get("dt", 0.001) * idx / n))]
        if a.no_realtime:
            cmd.append("--no-realtime")
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    for p in procs:
        o, e = p.communicate(timeout=a.duration + 120)
        if p.returncode != 0:
            print(o, e)
            return 1
    aid = first["id"]
    lg = next(livesummary.load_agent_log(str(p)) for p in out.glob("*.mcap")
              if livesummary.load_agent_log(str(p)).id == aid)
    stop = next((e["detail"] for e in reversed(lg.events) if e["kind"] == "stop"), {})
    dev = stop.get("device", {})
    sp = dev.get("servo_period", {})
    stale = [e["detail"] for e in lg.events if e["kind"] == "command_stale"]
    dur = np.array([s["duration"] for s in stale]) * 1e3 if stale else np.zeros(0)
    from elsync_rt.log.reader import read_log
    timing = read_log(str(out / f"agent{aid}.mcap")).topics[f"/agent/{aid}/timing"].messages
    dp = np.array([m.get("device_period", np.nan) for m in timing])
    late = np.array([m["lateness"] for m in timing]) * 1e3
    compute = np.array([m["compute"] for m in timing]) * 1e6
    start = next((e["detail"] for e in lg.events if e["kind"] == "start"), {})
    print(f"{data.get('name', cfg.stem)}: agent {aid} on the stand-in Touch (native servo callback, {a.clock} clock, "
          f"{start.get('loop', '?')} loop), "
          f"{a.duration:g} s, realtime {'off' if a.no_realtime else 'on'}" + (f", rate {a.rate} Hz" if a.rate else ""))
    if sp:
        print(f"servo period (t >= 0) p50 {sp['p50'] * 1e3:.3f} ms, p99 {sp['p99'] * 1e3:.3f} ms, max {sp['max'] * 1e3:.3f} ms "
              f"over {sp['frames']} frames (target p99 <= 1.05 ms, max <= 2 ms)")
        if "duty_max" in sp:
            print(f"servo callback duty (hdGetSchedulerTimeStamp at its end) p50 {sp['duty_p50'] * 1e6:.1f} us, "
                  f"p99 {sp['duty_p99'] * 1e6:.1f} us, max {sp['duty_max'] * 1e6:.1f} us")
    print(f"frames {dev.get('frames')}, output zero for a stale command {dev.get('stale_frames')} "
          f"({100 * dev.get('stale_frames', 0) / max(dev.get('frames', 1), 1):.2f} %), in {len(stale)} episodes"
          + (f" (longest {dur.max():.2f} ms, p50 {np.median(dur):.2f} ms)" if len(dur) else ""))
    if dp is not None:
        dp = dp[np.isfinite(dp)] * 1e3
        print(f"loop: device_period p50 {np.median(dp):.3f} ms, p99 {np.percentile(dp, 99):.3f} ms, "
              f"max {dp.max():.3f} ms; lateness after the frame p50 {np.median(late):.3f} ms, "
              f"p99 {np.percentile(late, 99):.3f} ms; ticks {len(lg.tick)}, overruns {stop.get('overruns')}, "
              f"skipped frames {stop.get('skipped_ticks')}")
    print(f"loop: compute p50 {np.median(compute):.1f} us, p99 {np.percentile(compute, 99):.1f} us")
    print(f"HD codes seen: {dev.get('codes', {}) or 'none'}; warm/force-error/device-fault zero frames: "
          f"{dev.get('warm_frames')}/{dev.get('force_error_frames')}/{dev.get('device_fault_frames')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
