"""What the compiled loop pays per tick for a device step: its compiled kernels, or the device's Python methods.

Usage::

    PYTHONPATH=. python tools/bench/bench_device_call.py [--ticks 20000] [--rounds 5]

One simulated device (``configs/ch3_exp.yaml``'s first agent, the fast path of ``devices.sim``) is driven
from compiled code, a read then a write per tick, as ``runtime.loop`` drives it, through two records of
``runtime.devicekernels``:

- ``compiled``: ``SimRecord``, the device's own kernels (what the loop runs for the shipped devices);
- ``python``: ``PythonRecord``, the device's ``read``/``write`` through numba's object mode (what the loop
  runs for a device type that registers no ``LoopKernels``).

Each round times ``--ticks`` ticks back to back (no sleep between them) per record; the rounds alternate the
two. Reported: the per-tick cost, the median over rounds, and the difference: the object mode's price.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from numba import njit

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from elsync_rt import config  # noqa: E402
from elsync_rt.net.fastsock import now_ns  # noqa: E402
from elsync_rt.runtime.devicefactory import build_device  # noqa: E402
from elsync_rt.runtime.devicekernels import device_read, device_write, python_record  # noqa: E402
from elsync_rt.runtime.loop import device_record  # noqa: E402


@njit
def drive(dev, ticks, out, cmd, ts):
    """``ticks`` device steps as the loop takes them; the ns they took."""
    t0 = now_ns(ts)
    for k in range(ticks):
        device_read(dev, now_ns(ts), out)
        device_write(dev, cmd, k, now_ns(ts))
    return now_ns(ts) - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    scen = config.load(os.path.join(ROOT, "configs", "ch3_exp.yaml"))
    dev = build_device(scen, scen.agents[0])
    dev.start()
    records = {"compiled": device_record(dev), "python": python_record(dev)}
    out, cmd, ts = np.zeros(dev.n), np.zeros(dev.n), np.zeros(2, dtype=np.int64)
    for rec in records.values():  # compile
        drive(rec, 10, out, cmd, ts)
    per_tick = {name: [] for name in records}
    for _ in range(a.rounds):
        for name, rec in records.items():
            per_tick[name].append(drive(rec, a.ticks, out, cmd, ts) / a.ticks / 1000.0)
    dev.stop()
    med = {name: float(np.median(v)) for name, v in per_tick.items()}
    print(f"device step (read + write) per tick, {a.ticks} ticks x {a.rounds} rounds, {time.strftime('%Y-%m-%d')}")
    for name, v in per_tick.items():
        print(f"  {name:9s} median {med[name]:6.2f} us   rounds " + " ".join(f"{x:.2f}" for x in v))
    print(f"  object mode's price: {med['python'] - med['compiled']:.2f} us per tick (two calls)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
