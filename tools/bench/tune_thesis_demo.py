"""elsync tune on the thesis's own problem: ch3_exp and ch4_exp from the thesis's Touch gains.

The thesis's Touch gains do not work on our touch2/touch3 models within the device's limits (the
comments of configs/ch3_exp.yaml and ch4_exp.yaml). This tool shows that, then tunes the gains with
``elsync tune`` from the thesis's values with bounds a user would guess (one decade each side of the
thesis's values, per gain: ``[min / 10, max * 10]`` over the joints), and compares the result with the
hand-tuned gains shipped in the configs on delay variants the study never saw:

    python tools/bench/tune_thesis_demo.py ch3_exp                 # the budget of docs/tuning.md (~3 min)
    python tools/bench/tune_thesis_demo.py ch4_exp --timeout 170
    python tools/bench/tune_thesis_demo.py ch3_exp --trials 4 --seeds 1 --duration 6   # a smoke run

Exit 0 when the tuned gains are within the limits and at least as good as the shipped ones on the
held-out variants, 1 otherwise.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from elsync_rt.tune.study import (HOLDOUT_SEED0, _unit, constraint_names, evaluate, summary_lines,  # noqa: E402
                                  tune)
from elsync_rt import config  # noqa: E402

#: the thesis's Touch gains (the configs' comments): the keys tuned and their published values per joint
THESIS = {
    "ch3_exp": {"k1": [3, 3], "k2": [12, 10], "k3": [3, 5], "k4": [0.1, 0.1], "gamma": [0.5, 0.8]},
    "ch4_exp": {"k1": [4, 4, 4], "k2": [7, 6, 6], "k3": [190] * 3, "k4": [0.5, 0.5, 0.1], "gamma": [20] * 3,
                "beta": [100] * 3, "gamma_b": [100] * 3},
}
#: the gains a ch4_exp study tunes (kf stays the thesis's 500, as in the shipped config)
TUNED = {"ch3_exp": ("k1", "k2", "k3", "k4", "gamma"), "ch4_exp": ("k1", "k2", "k3", "k4", "gamma", "beta",
                                                                    "gamma_b")}


#: lower bounds widened past the decade, and why: a first study within the decade (k3 >= 0.3) found no
#: feasible trial, its closest ones all at k3 = 0.3 with the waist 2 % over its clamp at t = 0 (k3 times
#: the agents' 35 deg initial waist differences; the same bound as the shipped gains' comment)
#: ch4_exp likewise: within the decade (k3 >= 19 N/m) none was feasible, the closest at k3 = 19.6 with a
#: joint 3.6 % over its clamp; the shipped k3 is 1.6
WIDER_LO = {"ch3_exp": {"k3": 0.03}, "ch4_exp": {"k3": 0.19}}


def bounds_and_start(name: str) -> tuple[list[str], list[str]]:
    """A decade each side of the thesis's values (one scalar per gain, on every axis) and the thesis's
    values as the first trial (the geometric mean over the joints)."""
    sets, start = [], []
    for k in TUNED[name]:
        v = THESIS[name][k]
        lo, hi = WIDER_LO.get(name, {}).get(k, min(v) / 10), max(v) * 10
        mid = float(f"{(min(v) * max(v)) ** 0.5:.4g}")
        sets.append(f"gains.{k}={lo:g}:{hi:g}:log")
        start.append(f"gains.{k}={mid:g}")
    return sets, start


def _line(label: str, r: dict, objective: str, unit: str) -> str:
    cons = ", ".join(f"{k} {v:+.3f}" for k, v in r["constraints"].items())
    return (f"{label}: {objective} {r['metrics'][objective]:.4g} {unit} "
            f"({'feasible' if r['feasible'] else 'infeasible'}; constraints {cons})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", choices=sorted(THESIS))
    ap.add_argument("--trials", type=int, default=5000, help="trial budget (default: the --timeout decides)")
    ap.add_argument("--timeout", type=float, default=170.0, help="seconds of search (default 170)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--holdout", type=int, default=16)
    ap.add_argument("--seed", type=int, default=1, help="the sampler's seed")
    ap.add_argument("--workers", type=int, default=None, help="a local Dask cluster of N processes")
    ap.add_argument("--out", default="runs/tune-demo")
    a = ap.parse_args()

    name = a.scenario
    cfg = ROOT / "configs" / f"{name}.yaml"
    raw = yaml.safe_load(cfg.read_text())
    scen = config.parse(raw, str(cfg))
    unit, objective = _unit(scen), "rms_e_last5s"
    cons = constraint_names(scen)
    thesis_raw = yaml.safe_load(cfg.read_text())
    thesis_raw["gains"].update({k: list(v) for k, v in THESIS[name].items()})
    seeds = list(range(a.seeds))
    th = evaluate(thesis_raw, str(cfg), [], {}, seeds, a.duration, objective, cons)
    print(_line("thesis gains", th, objective, unit), flush=True)
    sets, start = bounds_and_start(name)
    print("bounds: " + " ".join(f"--set {s}" for s in sets), flush=True)
    print("start:  " + " ".join(f"--start {s}" for s in start), flush=True)
    out = Path(a.out) / name
    if (out / "study.journal").exists():
        (out / "study.journal").unlink()
    t0 = time.perf_counter()
    res = tune(str(cfg), sets, trials=a.trials, seeds=a.seeds, duration=a.duration, timeout=a.timeout,
               out_dir=str(out), seed=a.seed, workers=a.workers, start=start, holdout=a.holdout,
               progress=lambda s: print(s, flush=True))
    took = time.perf_counter() - t0
    for line in summary_lines(res, objective, unit):
        print(line)
    print(f"budget: {res.run} trials x {a.seeds} delay variants of {a.duration or scen.duration:g} s, "
          f"search {res.wall_s:.0f} s, with held-out checks and check-gains {took:.0f} s")
    n = a.holdout
    held = list(range(HOLDOUT_SEED0, HOLDOUT_SEED0 + n))
    if res.best is None:
        hc = evaluate(raw, str(cfg), [], {}, held, a.duration, objective, cons)
        print("no feasible trial within the bounds")
        print(_line(f"shipped hand-tuned gains ({cfg.name}), {n} held-out variants", hc, objective, unit))
        return 1
    hb, hc = res.holdout["best"], res.holdout["config"]
    print(_line(f"tuned (best.yaml), {n} held-out variants (seeds {HOLDOUT_SEED0}..)", hb, objective, unit))
    print(_line(f"shipped hand-tuned gains ({cfg.name}), the same variants", hc, objective, unit))
    worse = [(rb, rc) for rb, rc in zip(hb["rows"], hc["rows"]) if rb[objective] > rc[objective]]
    ok = hb["feasible"] and hb["metrics"][objective] <= hc["metrics"][objective]
    print(f"tuned {'<=' if ok else '>'} shipped on the mean over the held-out variants; tuned worse on "
          f"{len(worse)} of {n} variants; tuned within the limits: {hb['feasible']}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
