"""``elsync bench``: measured numbers, never assertions.

- ``sim``: a scenario (default ch3_sim: 5 agents, 40 s at 1 kHz) simulated
  with the full MCAP log and with no log, pinned to one core, as simulated
  time over wall time (best of ``--repeat``; compilation excluded by a warm-up).
- ``tick``: one agent's control step as the live loop calls it (Python ->
  compiled kernel, buffers preallocated, plus the delayed-sample reads of its
  in-links): p50 / p99 / p99.9 in a tight loop and paced at 1 kHz.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from .paths import default_config


def _pin_one_core() -> str:
    try:
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned"


def bench_sim(config: str, repeat: int) -> None:
    from .sim import simlog
    from .config import load
    from .sim.engine import simulate

    scen = load(config)
    pinned = _pin_one_core()
    simulate(scen.with_overrides(duration=1.0))  # compile / load the cache
    no_log, full = [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        for _ in range(repeat):
            t0 = time.perf_counter()
            r = simulate(scen)
            no_log.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = simulate(scen)
            n = simlog.write(r, out)
            full.append(time.perf_counter() - t0)
        size = out.stat().st_size
    print(f"bench sim: {scen.name}, {len(scen.agents)} agents, {scen.duration:g} s at {1 / scen.dt:g} Hz ({pinned})")
    print(f"  no log:   best {min(no_log):.3f} s wall -> {scen.duration / min(no_log):.1f}x real time")
    print(f"  full log: best {min(full):.3f} s wall -> {scen.duration / min(full):.1f}x real time "
          f"({n} messages, {size / 1e6:.1f} MB, {1e6 * (min(full) - min(no_log)) / n:.2f} us per message)")


def bench_tick(config: str, repeat: int) -> None:
    from .config import load
    from .runtime.controller import AgentController
    from .net.delay import sample_delayed

    scen = load(config)
    pinned = _pin_one_core()
    agent = scen.agents[0]
    ctl = AgentController(scen, agent.id)
    m = scen.error_dim
    y = np.zeros(m) if ctl.spec.measures == "x" else agent.q0.copy()
    ring = 1024
    hist = [np.zeros((ring, 2 * m)) for _ in range(ctl.n_in)]
    ticks = [np.arange(ring, dtype=np.int64) for _ in range(ctl.n_in)]
    peer_e = np.zeros((ctl.n_in, m))
    peer_ef = np.zeros((ctl.n_in, m))
    delta = np.ones(ctl.n_in)
    buf = np.zeros(2 * m)
    ctl.init(0.0, y)

    def one(k):
        t = k * scen.dt
        for s in range(ctl.n_in):
            sample_delayed(hist[s], ticks[s], ring - 1, ring - 100.5, buf)
            peer_e[s] = buf[:m]
            peer_ef[s] = buf[m:]
        ctl.step(t, y, peer_e, peer_ef, delta)

    one(0)
    n = 20000
    tight = np.empty(n)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        one(k)
        tight[k] = clock() - t0
    paced = np.empty(3000)
    nxt = time.perf_counter() + 1e-3
    for k in range(len(paced)):
        while time.perf_counter() < nxt:
            time.sleep(max(0.0, nxt - time.perf_counter() - 2e-4))
        nxt += 1e-3
        t0 = clock()
        one(k)
        paced[k] = clock() - t0
    print(f"bench tick: {scen.name} agent {agent.id} ({scen.law}, {scen.model}, {ctl.n_in} in-links; {pinned})")
    for name, arr in (("tight loop", tight), ("paced 1 kHz", paced)):
        p50, p99, p999 = np.percentile(arr, [50, 99, 99.9]) / 1e3
        print(f"  {name:<12} p50 {p50:6.2f} us   p99 {p99:6.2f} us   p99.9 {p999:6.2f} us   (n={len(arr)})")


def bench_sweep(config: str, repeat: int) -> None:
    """ch3_sim variants (k3 over 8 x cores values, in chunks of 4 x cores) through the sweep machinery
    on every core: config parsing, the batched engine and the metrics, as ``elsync sweep`` runs them."""
    from .sim.sweep import sweep

    cores = os.cpu_count() or 1
    best = None
    with tempfile.TemporaryDirectory() as tmp:  # compile (or load the cache) outside the timing
        sweep(config, ["gains.k3=30"], duration=0.1, out_dir=tmp, quiet=True, plot=False)
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            s = sweep(config, [f"gains.k3=30:120:{8 * cores}"], out_dir=tmp, quiet=True, chunk=4 * cores, plot=False)
        best = s if best is None or s.rate > best.rate else best
    print(f"bench sweep: {best.variants} variants of {config} on {cores} cores in {best.wall_s:.2f} s: "
          f"{best.rate / 1e6:.2f} M agent-ticks/s")


def main(args) -> int:
    config = args.config or str(default_config("ch3_sim.yaml"))
    {"sim": bench_sim, "tick": bench_tick, "sweep": bench_sweep}[args.what](config, max(1, args.repeat))
    return 0
