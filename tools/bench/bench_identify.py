"""Measure identification: the time to identify from a 60 s log, and the condition number the design reaches
against a naive single sine of the same amplitudes (and peak speed).

    python tools/bench/bench_identify.py                 # touch3 and planar2
    python tools/bench/bench_identify.py --model touch3 --repeat 3

Per model: the design's time and condition number, the single sine's, then a 60 s excitation (12 periods of
5 s, plus the 3 s ramps) of a simulated plant whose parameters differ from the defaults, with the Touch's
encoder quantization and noise (tests/test_identify.py's), on simulated time; then the time of
``elsync_rt.ident.estimate.identify`` on it (best of --repeat) and the largest parameter error.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from devices.sim import TOUCH_JOINT_QUANTUM_RAD  # noqa: E402
from elsync_rt import models  # noqa: E402
from elsync_rt.ident import design as D  # noqa: E402
from elsync_rt.ident import estimate as E  # noqa: E402
from elsync_rt.ident import excite as X  # noqa: E402

SCALES = {"touch3": (1.25, 0.8, 1.15, 0.9, 1.1, 0.85, 1.3, 0.7, 1.2), "planar2": (1.25, 0.8, 1.15, 1.3, 0.7)}
NOISE = {"touch3": (1e-4, 2e-3), "planar2": (1e-4, 0.2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", nargs="+", default=["touch3", "planar2"])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    for model in a.model:
        D.design(model, maxiter=2, starts=1)  # compile
        t0 = time.perf_counter()
        d = D.design(model, period=5.0, harmonics=5)
        t_design = time.perf_counter() - t0
        naive = D.single_sine(d)
        th = np.array(models.MODELS[model].default_params) * np.array(SCALES[model])
        bd = d.bounds
        q0 = bd.posture(0.5 * (bd.range_lo + bd.range_hi)) + 0.05
        clk = X.FakeClock()
        dev = X.simulated_device(model, th, q0, limits=bd.tau_max, clock=clk.now, quantum_rad=TOUCH_JOINT_QUANTUM_RAD,
                                 noise=(*NOISE[model], 1))
        res = X.run(dev, X.Plan(d, q0, periods=12, ramp=3.0), clk)
        seg = [E.Segment(res.t, res.q, res.tau)]
        best = np.inf
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            fit = E.identify(model, seg, holdout=0.2, tau_delay=0.5e-3)
            best = min(best, time.perf_counter() - t0)
        err = np.abs(fit.theta / th - 1)
        print(f"{model}: design {t_design:.1f} s, condition number {d.cond:.3g} vs single sine {naive.cond:.3g} "
              f"({naive.notes['frequency_hz']:g} Hz); log {res.t[-1]:.0f} s ({len(res.t)} samples, "
              f"{res.t[-1] - 6:.0f} s of excitation): identify {best:.2f} s (best of {a.repeat}), "
              f"condition number of the log {fit.cond:.3g}, largest parameter error {100 * err.max():.2f} % "
              f"({fit.names[int(np.argmax(err))]}), held-out torque error {100 * fit.holdout_rel_error_all:.2f} %")


if __name__ == "__main__":
    main()
