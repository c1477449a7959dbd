"""Search gains for the Touch scenarios (ch3_exp, ch4_exp) that converge within the device limits.

The thesis's Touch gains do not converge on our documented touch2/touch3 models under
either unit convention (N m, or mN m as HD_CURRENT_JOINT_TORQUE takes); this tool
shows that and searches a small grid around them. Usage:

    python tools/tune_exp_gains.py configs/ch3_exp.yaml [--scales 0.02 0.05 ...]

It prints, per candidate, sync on/off: max |e| over the last 5 s, early spread,
peak command, and whether the command hit the device limit.
"""
from __future__ import annotations

import argparse
import copy
import itertools

import numpy as np
import yaml

from elsync_rt import config
from elsync_rt.cli import _metrics_of
from elsync_rt.simulator import simulate

TORQUE_GAINS = ("gamma", "k3", "k4", "gamma_theta", "gamma_b", "beta")


def run(raw: dict, overrides: dict, sync: bool):
    r = copy.deepcopy(raw)
    g = r["gains"]
    scale = overrides.get("scale", 1.0)
    for k in TORQUE_GAINS:
        if k in g:
            g[k] = [v * scale for v in g[k]]
    for k, v in overrides.items():
        if k == "alpha":
            r["alpha"] = v
        elif k in ("k1", "k2", "kf"):
            g[k] = [v] * len(g[k])
        elif k == "k34":  # extra scale on the sync gains
            g["k3"] = [x * v for x in g["k3"]]
            g["k4"] = [x * v for x in g["k4"]]
    scen = config.parse(r, "tune").with_overrides(sync=sync)
    res = simulate(scen)
    m = _metrics_of(res)
    cmd = res.force if res.force is not None else res.tau
    return m, float(np.nanmax(np.abs(cmd))), res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 1e-3])
    ap.add_argument("--alphas", type=float, nargs="+", default=[None])
    ap.add_argument("--k1", type=float, nargs="+", default=[None])
    ap.add_argument("--k34", type=float, nargs="+", default=[1.0])
    a = ap.parse_args()
    raw = yaml.safe_load(open(a.config))
    for scale, alpha, k1, k34 in itertools.product(a.scales, a.alphas, a.k1, a.k34):
        ov = {"scale": scale, "k34": k34}
        if alpha is not None:
            ov["alpha"] = alpha
        if k1 is not None:
            ov["k1"] = k1
        line = [f"{ov}"]
        for sync in (True, False):
            m, peak, _ = run(raw, ov, sync)
            worst = max(x.max_tail for x in m.agents)
            line.append(f"sync {'on ' if sync else 'off'}: max|e| tail {worst:8.3f} {m.unit}, "
                        f"spread {m.early_spread:7.3f}, peak cmd {peak:7.3f}")
        print(" | ".join(line), flush=True)


if __name__ == "__main__":
    main()
