"""``elsync bench``: measured numbers, never assertions.

- ``sim``: a scenario (default ch3_sim: 5 agents, 40 s at 1 kHz) simulated
  with no log (pinned to one core) and with the full MCAP log (on every core:
  the writer compresses on a second one), as simulated time over wall time
  (best of ``--repeat``; compilation excluded by a warm-up).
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
    simulate(scen.with_overrides(duration=1.0))  # compile / load the cache
    no_log, full = [], []
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        for _ in range(repeat):
            pinned = _pin_one_core()  # the loop runs on one core
            t0 = time.perf_counter()
            r = simulate(scen, record_all=False)  # as elsync sim --no-log
            no_log.append(time.perf_counter() - t0)
            if cpus:  # the log compresses its chunks on a second core
                os.sched_setaffinity(0, cpus)
            t0 = time.perf_counter()
            r = simulate(scen)
            n = simlog.write(r, out)
            full.append(time.perf_counter() - t0)
        size = out.stat().st_size
    print(f"bench sim: {scen.name}, {len(scen.agents)} agents, {scen.duration:g} s at {1 / scen.dt:g} Hz")
    print(f"  no log ({pinned}):   best {min(no_log):.3f} s wall -> {scen.duration / min(no_log):.1f}x real time")
    print(f"  full log ({len(cpus) if cpus else 'all'} cores): best {min(full):.3f} s wall -> "
          f"{scen.duration / min(full):.1f}x real time ({n} messages, {size / 1e6:.1f} MB)")


def bench_tick(config: str, repeat: int) -> None:
    """The live loop's compiled core (``runtime.tick``: peer reads, law, command, log rows, sample encoding)
    of agent 1 with samples in its peers' rings, tight and paced at 1 kHz; and the controller's own entry
    (``AgentController.step``, what the loop called before the core) for comparison."""
    from .config import load
    from .net.peers import PeerInbox, new_store
    from .net.wire import Codec, Sample
    from .runtime.controller import AgentController
    from .runtime.tick import TickCore

    scen = load(config)
    pinned = _pin_one_core()
    agent = scen.agents[0]
    ctl, ref = AgentController(scen, agent.id), AgentController(scen, agent.id)
    m, n = scen.error_dim, scen.model_info.n_dof
    links = [scen.links[l] for l in ctl.in_links]
    senders = sorted({l.sender for l in links})
    width = (3 if ctl.spec.has_rf else 2) * m
    ring = 1024
    store = new_store(len(senders), ring, width)
    for r, j in enumerate(senders):  # a full ring of samples from each in-neighbour
        ib = PeerInbox(j, m, ctl.spec.has_rf, 1_000_000, ring, store=(store, r))
        for k in range(ring):
            ib.put(Sample(j, 7, k, 1, k * 1_000_000, k, np.full(width, 1e-3 * k), m), 0)
    joint_map = bool(ctl.spec.commands_force)
    core = TickCore(ctl, links, store, [senders.index(l.sender) for l in links], sync=True, y=np.zeros(m),
                    q_buf=np.asarray(agent.q0, float).copy(), law_reads_q=bool(ctl.spec.task_space and
                                                                              ctl.spec.measures == "q"),
                    n_cmd=n if joint_map else ctl.command.shape[0], joint_map=joint_map, timeout_ns=10**18,
                    dt_ns=1_000_000)
    codec = Codec(b"", m, ctl.spec.has_rf, [0], self_id=agent.id, epoch=1)
    dests = [l.receiver for l in scen.links if l.sender == agent.id]
    codec.bind_seq(dests)
    core.send_samples(codec, b"", dests)  # encoded, not sent (no socket)
    core.y[:] = core.q[:m]
    ctl.init(0.0, core.q if core.law_reads_q else core.y)
    core.started()
    yin = (core.q if core.law_reads_q else core.y).copy()
    ref.init(0.0, yin)
    pe, pef, delta = np.zeros((len(links), m)), np.zeros((len(links), m)), np.ones(len(links))
    base = ring - 200  # t such that t - T lands inside the ring

    def one(k):
        t_ns = (base + k % 150) * 1_000_000
        core.run(t_ns / 1e9, t_ns, 0, t_ns)

    def controller(k):
        ref.step((base + k % 150) * 1e-3, yin, pe, pef, delta)

    clock = time.perf_counter_ns
    print(f"bench tick: {scen.name} agent {agent.id} ({scen.law}, {scen.model}, {len(links)} in-links, "
          f"{len(dests)} out-links; {pinned})")
    for label, fn in (("core", one), ("controller step", controller)):
        fn(0)
        tight = np.empty(20000)
        for k in range(len(tight)):
            t0 = clock()
            fn(k)
            tight[k] = clock() - t0
        paced = np.empty(3000)
        nxt = time.perf_counter() + 1e-3
        for k in range(len(paced)):
            while time.perf_counter() < nxt:
                time.sleep(max(0.0, nxt - time.perf_counter() - 2e-4))
            nxt += 1e-3
            t0 = clock()
            fn(k)
            paced[k] = clock() - t0
        for name, arr in (("tight loop", tight), ("paced 1 kHz", paced)):
            p50, p99, p999 = np.percentile(arr, [50, 99, 99.9]) / 1e3
            print(f"  {label:<15} {name:<12} p50 {p50:6.2f} us   p99 {p99:6.2f} us   p99.9 {p999:6.2f} us   "
                  f"(n={len(arr)})")


def bench_sweep(config: str, repeat: int) -> None:
    """ch3_sim variants (k3 over 8 x cores values, in chunks of 4 x cores) through the sweep machinery
    on every core: config parsing, the batched engine and the metrics, as ``elsync sweep`` runs them."""
    from .sim.sweep import sweep

    cores = os.cpu_count() or 1
    best = None
    with tempfile.TemporaryDirectory() as tmp:  # compile (or load the cache) outside the timing
        sweep(config, ["gains.k3=30"], duration=0.1, out_dir=tmp, quiet=True)
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            s = sweep(config, [f"gains.k3=30:120:{8 * cores}"], out_dir=tmp, quiet=True, chunk=4 * cores)
        best = s if best is None or s.rate > best.rate else best
    print(f"bench sweep: {best.variants} variants of {config} on {cores} cores in {best.wall_s:.2f} s: "
          f"{best.rate / 1e6:.2f} M agent-ticks/s")


def main(args) -> int:
    config = args.config or str(default_config("ch3_sim.yaml"))
    {"sim": bench_sim, "tick": bench_tick, "sweep": bench_sweep}[args.what](config, max(1, args.repeat))
    return 0
