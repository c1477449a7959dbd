"""Peak memory of a large sweep: ``elsync sweep`` of N variants in a child process, its max RSS.

    python tools/bench/sweep_memory.py [--variants 100000] [--duration 0.2] [--config configs/ch3_sim.yaml]

The variants sweep gains.k3 (N values) over a short run each, so the sweep's bookkeeping (variant
lists, chunk files, results.csv) is what grows with N, while a chunk's arrays stay bounded by
``sweep.CHUNK_AGENT_TICKS``. Prints the child's peak resident set (``ru_maxrss``) and its rate.
"""
from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=100_000)
    ap.add_argument("--duration", type=float, default=0.2, help="s of each variant's run")
    ap.add_argument("--config", default="configs/ch3_sim.yaml")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "elsync_rt.cli", "sweep", args.config, "--set",
               f"gains.k3=10:200:{args.variants}", "--duration", str(args.duration), "--out", out]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        rows = sum(1 for _ in open(f"{out}/results.csv")) - 1
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"sweep memory: {rows} variants of {args.duration:g} s ({args.config}) in {wall:.0f} s: "
          f"peak RSS {peak_mib:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
