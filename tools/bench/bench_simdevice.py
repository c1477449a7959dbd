"""Cost of SimDevice.read and .write per call (us): the stepper path and the fast path.

Usage::

    PYTHONPATH=. python tools/bench/bench_simdevice.py [--n 20000] [--rounds 5]

Two devices on the same plant (``plant_model`` of a shipped scenario's first agent): ``stepper`` (the
device without ``kernels``: the generic path, any plant given as Python functions) and ``fast`` (with
devicefactory's ``SimKernels``). Each is driven as in a 1 kHz tick, on
the real clock: ``read`` then ``write`` back to back, so each call integrates one Heun substep (the read over
the loop's time, the write over the microseconds since the read). Every call is timed on its own
(``perf_counter_ns``); the rounds interleave the devices so that a slow spell of the VM hits all of them.
Reported: p50 and mean per call over all rounds.

Before timing, ``--check`` (default on) drives the two with one fake clock through a random script
(commands beyond the limits, gaps beyond ``max_gap``, disturbances) and asserts that their readings and
states agree bit for bit.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from devices.sim import SimDevice  # noqa: E402
from elsync_rt import config  # noqa: E402
from elsync_rt.runtime.devicefactory import plant_model  # noqa: E402

CASES = (("joint, touch2", "configs/ch3_exp.yaml", "joint"),
         ("cartesian, touch3", "configs/ch4_exp.yaml", "cartesian"))


def make(cls, scen, agent, mode, clock, fast):
    plant = plant_model(scen, agent)
    kw = {"kernels": plant.sim_kernels} if fast else {}
    lim = agent.device.force_limit if mode == "cartesian" else agent.device.torque_limit
    lim = np.where(np.isfinite(lim), lim, 1e6)
    return cls(plant.dynamics, agent.q0, limits=lim, mode=mode,
               fk=plant.fk if mode == "cartesian" else None,
               jacobian=plant.jacobian if mode == "cartesian" else None,
               clock=clock, stepper=plant.stepper, **kw)


def check(devs, clk, n, seed=1):
    """Same script on every device (one fake clock): identical codes, readings, states."""
    rng = np.random.default_rng(seed)
    outs = [np.zeros(n) for _ in devs]
    for d in devs:
        d.start()
    for i in range(3000):
        clk[0] += rng.choice([0.0, 1e-3, 0.7e-3, 0.05, 1.5], p=[0.05, 0.6, 0.3, 0.04, 0.01])
        if i % 2:
            codes = [d.read(o) for d, o in zip(devs, outs)]
            for o in outs[1:]:
                assert np.array_equal(o, outs[0]), "readings differ"
        else:
            cmd = rng.normal(size=n) * (0.1 if devs[0].mode == "joint" else 1.0)
            codes = [d.write(cmd) for d in devs]
        if i % 97 == 0:
            dist = rng.normal(size=devs[0].n_q) * 0.02
            for d in devs:
                d.set_disturbance(dist)
        assert len(set(codes)) == 1, f"codes differ: {codes}"
        states = [d.true_state() for d in devs]
        for q, qd in states[1:]:
            assert np.array_equal(q, states[0][0], equal_nan=True) and \
                np.array_equal(qd, states[0][1], equal_nan=True), "states differ"
        assert len({d.last_error for d in devs}) == 1, "faults differ"
        if codes[0]:                                 # a fault latched alike: start again
            for d in devs:
                d.stop()
                d.start()
    assert len({(d.substeps, d.time_dropped, d.clamped) for d in devs}) == 1, "counters differ"
    return devs[0].substeps


def bench(dev, n_calls, cmd):
    out = np.zeros(dev.n)
    tr, tw = np.empty(n_calls, dtype=np.int64), np.empty(n_calls, dtype=np.int64)
    pc = time.perf_counter_ns
    read, write = dev.read, dev.write
    for i in range(n_calls):
        t0 = pc()
        read(out)
        t1 = pc()
        write(cmd)
        t2 = pc()
        tr[i] = t1 - t0
        tw[i] = t2 - t1
    return tr, tw


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per device per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--no-check", action="store_true", help="skip the bitwise check")
    args = ap.parse_args(argv)
    variants = [("stepper path", SimDevice, False), ("fast path", SimDevice, True)]
    for title, path, mode in CASES:
        scen = config.load(os.path.join(ROOT, path))
        agent = scen.agents[0]
        n = len(agent.device.force_limit) if mode == "cartesian" else len(agent.q0)
        if not args.no_check:
            clk = [64.0]
            devs = [make(cls, scen, agent, mode, lambda: clk[0], fast) for _, cls, fast in variants]
            subs = check(devs, clk, n)
            print(f"{title}: the two agree bit for bit ({subs} substeps of a random script)")
        devs = [make(cls, scen, agent, mode, time.monotonic, fast) for _, cls, fast in variants]
        for d in devs:
            d.start()
        cmd = np.full(n, 0.01)
        res = {name: ([], []) for name, _, _ in variants}
        for d in devs:
            bench(d, 2000, cmd)                      # warm up (compiles, caches)
        for _ in range(args.rounds):
            for (name, _, _), d in zip(variants, devs):
                tr, tw = bench(d, args.n, cmd)
                res[name][0].append(tr)
                res[name][1].append(tw)
        print(f"{title}: us per call, p50 (mean) over {args.rounds} x {args.n} calls")
        for name, (tr, tw) in res.items():
            tr, tw = np.concatenate(tr) / 1e3, np.concatenate(tw) / 1e3
            print(f"  {name:16s} read {np.median(tr):6.2f} ({tr.mean():6.2f})   "
                  f"write {np.median(tw):6.2f} ({tw.mean():6.2f})   "
                  f"read+write {np.median(tr + tw):6.2f}")
        for d in devs:
            d.stop()


if __name__ == "__main__":
    main()
