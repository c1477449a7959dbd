#!/usr/bin/env python3
"""Benchmark of writing a simulated run's MCAP log (``elsync_rt.sim.simlog.write``) alone.

    PYTHONPATH=. python tools/bench/bench_simlog.py                 # configs/ch3_sim.yaml, best of 5
    PYTHONPATH=. python tools/bench/bench_simlog.py configs/ch5_sim.yaml --repeat 3

``elsync bench sim`` times simulate + write; this simulates once and times the write
(best of ``--repeat``, pinned to one core like ``elsync bench sim``), then the part of it
that no change to the Python side can remove: zstd level 1 and CRC-32 over the same
uncompressed chunks, and orjson over the logged arrays.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np
import orjson

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from elsync_rt.bench import _pin_one_core  # noqa: E402
from elsync_rt.config import load  # noqa: E402
from elsync_rt.control import registry  # noqa: E402
from elsync_rt.log import writer as log_writer  # noqa: E402
from elsync_rt.paths import default_config  # noqa: E402
from elsync_rt.sim import simlog  # noqa: E402
from elsync_rt.sim.engine import simulate  # noqa: E402


def _chunks(result, path) -> list:
    """The uncompressed chunks of the log (taken from the writer's compressor on one extra write)."""
    got = []
    make = log_writer._make_compressor

    def recording(*args):
        inner = make(*args)
        return log_writer._Named(lambda data: (got.append(bytes(data)), inner.compress(data))[1], inner.name)

    log_writer._make_compressor = recording
    try:
        simlog.write(result, path)
    finally:
        log_writer._make_compressor = make
    return got


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(default_config("ch3_sim.yaml")))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    repeat = max(1, args.repeat)
    pinned = _pin_one_core()
    result = simulate(load(args.config))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        n = simlog.write(result, path)  # warm-up
        t_write = _best(lambda: simlog.write(result, path), repeat)
        size = path.stat().st_size
        chunks = _chunks(result, path)
    zstd = log_writer._make_compressor("zstd", 1)
    t_zstd = _best(lambda: [zstd.compress(c) for c in chunks], repeat)
    t_crc = _best(lambda: [zlib.crc32(c) for c in chunks], repeat)
    rf = result.rf if registry.get(result.scenario.law).has_rf else None  # logged only by laws with r_f
    arrays = [a for a in (result.t, result.q, result.e, result.ef, rf, result.tau, result.x, result.force,
                          result.theta_hat, result.b_hat, result.peer, result.delay_requested, result.delay_realized)
              if a is not None]
    t_json = _best(lambda: [orjson.dumps(np.ascontiguousarray(a), option=orjson.OPT_SERIALIZE_NUMPY)
                            for a in arrays], repeat)
    raw = sum(map(len, chunks))
    print(f"bench simlog: {args.config} ({pinned}), {n} messages, {raw / 1e6:.1f} MB raw, {size / 1e6:.1f} MB file")
    print(f"  write: best {t_write:.3f} s = {1e6 * t_write / n:.2f} us per message")
    print(f"  of it in C: zstd-1 {t_zstd:.3f} s, crc32 {t_crc:.3f} s, orjson of the arrays ~{t_json:.3f} s "
          f"(rest, Python + file I/O: {t_write - t_zstd - t_crc - t_json:.3f} s)")


if __name__ == "__main__":
    main()
