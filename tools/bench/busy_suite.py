"""Run the whole test suite on a busy machine: another process keeps one core at 100 %.

    python tools/bench/busy_suite.py [--runs N] [--core C] [--ref REV] [--workdir DIR]

Each run clones the repository at ``--ref`` (default HEAD) into a fresh directory and runs
``.ci/run`` there (a fresh virtual environment, the README's test command, cold numba caches:
what CI does), while a busy loop pinned to core ``C`` (default: the last core) spins for the
whole run. Prints one line per run (passed/failed counts, the failed tests, wall time) and a
summary; the exit code is 1 if any run failed. The point: the live tests' thresholds must
tell such a machine from a broken agent.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _busy(core: int) -> subprocess.Popen:
    code = f"import os\nos.sched_setaffinity(0, {{{core}}})\nwhile True:\n    pass\n"
    return subprocess.Popen([sys.executable, "-c", code])


def _run_once(ref: str, workdir: str, core: int, log_path: str) -> tuple[bool, str, float]:
    clone = tempfile.mkdtemp(prefix="busy-suite-", dir=workdir)
    subprocess.run(["git", "clone", "-q", REPO, clone], check=True)
    subprocess.run(["git", "-C", clone, "checkout", "-q", ref], check=True)
    busy = _busy(core)
    t0 = time.monotonic()
    try:
        with open(log_path, "w") as log:
            rc = subprocess.run(["bash", ".ci/run"], cwd=clone, stdout=log, stderr=subprocess.STDOUT).returncode
    finally:
        busy.kill()
        busy.wait()
    wall = time.monotonic() - t0
    text = open(log_path, errors="replace").read()
    tail = [ln for ln in text.splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    failed = sorted(set(re.findall(r"^FAILED (\S+)", text, re.M)))
    summary = (tail[-1].strip("= ") if tail else f"no pytest summary (exit {rc})")
    if failed:
        summary += "; failed: " + ", ".join(failed)
    subprocess.run(["rm", "-rf", clone])
    return rc == 0, summary, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--core", type=int, default=(os.cpu_count() or 1) - 1, help="the core kept busy")
    ap.add_argument("--ref", default="HEAD", help="the commit to test (default HEAD)")
    ap.add_argument("--workdir", default=tempfile.gettempdir(), help="where the clones go")
    args = ap.parse_args(argv)
    if args.runs < 1 or not 0 <= args.core < (os.cpu_count() or 1):
        ap.error("--runs must be >= 1 and --core one of this machine's cores")
    ref = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", args.ref], check=True,
                         capture_output=True, text=True).stdout.strip()
    os.makedirs(args.workdir, exist_ok=True)
    results = []
    for r in range(args.runs):
        log_path = os.path.join(args.workdir, f"busy-suite-{ref}-{r + 1}.log")
        ok, summary, wall = _run_once(ref, args.workdir, args.core, log_path)
        results.append(ok)
        print(f"run {r + 1}/{args.runs} at {ref}, core {args.core} busy: {'PASS' if ok else 'FAIL'} in "
              f"{wall / 60:.1f} min: {summary} (log {log_path})", flush=True)
    print(f"{sum(results)} of {len(results)} runs passed with one core busy")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
