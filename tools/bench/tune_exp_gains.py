"""Evidence and gain search for the Touch scenarios (ch3_exp, ch4_exp) within the device limits.

The thesis's Touch gains do not converge on our documented touch2/touch3 models under
either unit convention (N m, or mN m as HD_CURRENT_JOINT_TORQUE takes); this tool
shows that, prints the evidence the configs quote, and searches for gains.

    python tools/bench/tune_exp_gains.py configs/ch3_exp.yaml              # evidence, sync on and off
    python tools/bench/tune_exp_gains.py configs/ch4_exp.yaml --thesis     # the thesis's gains (N, m / N, mm)
    python tools/bench/tune_exp_gains.py configs/ch3_exp.yaml --scales 1 0.5 --k1 8 10   # a grid
    python tools/bench/tune_exp_gains.py configs/ch4_exp.yaml --search 200 --seed 1      # random search
    python tools/bench/tune_exp_gains.py configs/ch4_exp.yaml --model touch.yaml         # an identified plant

Limits (devices/touchspec.py, vendor material): the per-joint torque clamp
TOUCH_EXAMPLE_TORQUE_CLAMP_NM = (0.200, 0.350, 0.200) N m (the clamp of the vendor's
CommandJointTorque example, not a device rating), peak force TOUCH_PEAK_FORCE_N = 3.3 N,
continuous force TOUCH_CONTINUOUS_FORCE_N = 0.88 N (the only continuous rating: a tip
force). "Sustained" force = the larger of the 1 s moving RMS and the 1 s exponential RMS of
|F| (touchspec.sustained_force_n); in joint space F is the equivalent tip force of the
joint torques, J(q)^-T tau with the Touch driver's damped inverse
(touchspec.equivalent_tip_force), which the driver's joint-mode sustained limit holds at
0.88 N. Commands are taken before any clamp (the simulator's ``tau`` is the command J'F or
the joint-law output; a disturbance is not in it), so "within the limits" means no clamp
or limiter ever acts.

Per run it prints: max |e| over the last 5 s (the convergence ball), max |e| over the
first second (the start), early spread (mean over the first 10 s of the range across
agents), peak |tau| per joint and its use of the limit, in task space peak |F| and
sustained |F|, the sustained equivalent tip force of the joint torques per agent, and
(touch3) the smallest joint-range margin (touch3.range_margin, elbow on q3 - q2) over the
run. A touch2 run (ch3_exp) has no elbow angle: the elbow, never commanded, is taken to
hang under gravity (q3 = 0, link 2 straight down, or the elbow's stop q3 = q2 - 0.81 rad
when that is higher; --elbow sets another fixed q3).
"""
from __future__ import annotations

import argparse
import copy
import itertools
import sys
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from devices.touchspec import (TOUCH_CONTINUOUS_FORCE_N, TOUCH_EXAMPLE_TORQUE_CLAMP_NM,  # noqa: E402
                               TOUCH_PEAK_FORCE_N, equivalent_tip_force, sustained_force_n)
from elsync_rt import config  # noqa: E402
from elsync_rt.metrics import of_result as run_metrics  # noqa: E402
from elsync_rt.models import touch3  # noqa: E402
from elsync_rt.sim.engine import simulate  # noqa: E402

TORQUE_GAINS = ("gamma", "k3", "k4", "gamma_theta", "gamma_b", "beta")
THESIS_GAINS = {
    "ch3-exp": dict(alpha=100, gains=dict(k1=[3, 3], k2=[12, 10], k3=[3, 5], k4=[0.1, 0.1], gamma=[0.5, 0.8],
                                          gamma_theta=[70, 1, 1, 1], gamma_b=[0.5, 3])),
    "ch4-exp": dict(alpha=100, gains=dict(k1=[4, 4, 4], k2=[7, 6, 6], kf=[500] * 3, k3=[190] * 3,
                                          k4=[0.5, 0.5, 0.1], gamma=[20] * 3, beta=[100] * 3,
                                          gamma_b=[100] * 3)),
}


def apply(raw: dict, overrides: dict) -> dict:
    """A copy of the raw config with gain overrides: ``scale`` multiplies every torque gain,
    ``k34`` the sync gains, ``alpha``/``k1``/``k2``/``kf`` set a value, ``gains`` sets whole lists."""
    r = copy.deepcopy(raw)
    g = r["gains"]
    for k, v in overrides.get("gains", {}).items():
        g[k] = list(v)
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
    return r


def run(raw: dict, overrides: dict, sync: bool, duration: float | None = None):
    r = apply(raw, overrides)
    scen = config.parse(r, "tune").with_overrides(sync=sync, duration=duration)
    res = simulate(scen)
    return evidence(res), res


def evidence(res) -> dict:
    """The numbers the configs quote, from one simulated run."""
    scen = res.scenario
    m = run_metrics(res)
    task = res.force is not None
    scale = 1e3 if task else np.degrees(1.0)
    en = np.linalg.norm(res.e, axis=2) * scale                       # (agents, ticks), mm or deg
    dt = scen.dt
    n_first = int(round(1.0 / dt))
    tau = res.tau                                                     # command before any clamp
    n = tau.shape[2]
    lim = np.array(TOUCH_EXAMPLE_TORQUE_CLAMP_NM[:n])
    out = dict(
        unit=m.unit,
        tail_max=max(a.max_tail for a in m.agents),
        tail_rms=max(a.rms_tail for a in m.agents),
        first_max=float(en[:, :n_first].max()),
        spread=m.early_spread,
        peak_tau=np.abs(tau).max(axis=(0, 1)),
        tau_use=float((np.abs(tau).max(axis=(0, 1)) / lim).max()),
        finite=bool(np.all(np.isfinite(tau))),
    )
    if task:
        F = res.force
        Fn = np.linalg.norm(F, axis=2)
        out["peak_F"] = float(Fn.max())
        out["peak_F_axis"] = float(np.abs(F).max())
        out["sustained_F"] = max(sustained_force_n(F[i], dt) for i in range(F.shape[0]))
        if scen.model == "touch3":
            out["range_margin"] = float(min(touch3.range_margin(q).min()
                                            for i in range(res.q.shape[0]) for q in res.q[i, ::10]))
    if scen.model in ("touch2", "touch3"):
        out["sustained_tip"] = [sustained_force_n(equivalent_tip_force(touch_angles(res.q[i]), tau[i]), dt)
                                for i in range(tau.shape[0])]
        out["sustained_tip_sigma_min"] = min(float(np.linalg.svd(touch3.jacobian(q, np.array(touch3.DEFAULT_GEOMETRY)),
                                                                 compute_uv=False)[-1])
                                             for i in range(res.q.shape[0]) for q in touch_angles(res.q[i])[::50])
    return out


#: ``--elbow``: a fixed elbow angle (rad) for a touch2 run, None: hanging (see the module docstring)
ELBOW = {"q3": None}


def touch_angles(q: np.ndarray) -> np.ndarray:
    """The Touch's three joint angles (T, 3) of a run's (T, n) angles: touch3's as they are; touch2's with the
    elbow hanging (q3 = max(0, q2 - 0.81), the stop on q3 - q2) or at ``--elbow``."""
    if q.shape[1] >= 3:
        return q[:, :3]
    q3 = (np.maximum(0.0, q[:, 1] + touch3.JOINT_RANGES[2][0]) if ELBOW["q3"] is None
          else np.full(q.shape[0], ELBOW["q3"]))
    return np.column_stack([q[:, 0], q[:, 1], q3])


def within_limits(ev: dict, use: float = 1.0) -> bool:
    """Every command at most ``use`` times its limit (1.0: no clamp ever acts)."""
    ok = ev["finite"] and ev["tau_use"] <= use
    if "sustained_tip" in ev:
        ok = ok and max(ev["sustained_tip"]) <= use * TOUCH_CONTINUOUS_FORCE_N
    if "peak_F" in ev:
        ok = ok and ev["peak_F"] <= use * TOUCH_PEAK_FORCE_N and ev["sustained_F"] <= use * TOUCH_CONTINUOUS_FORCE_N
    return ok


def line(ev: dict) -> str:
    u = ev["unit"]
    s = (f"max|e| last 5 s {ev['tail_max']:8.3f} {u} (first 1 s {ev['first_max']:7.2f}), "
         f"spread {ev['spread']:6.3f} {u}, peak|tau| [{', '.join(f'{v:.3f}' for v in ev['peak_tau'])}] N m "
         f"({100 * ev['tau_use']:.0f} % of limit)")
    if "peak_F" in ev:
        s += (f", peak|F| {ev['peak_F']:.3f} N, sustained|F| {ev['sustained_F']:.3f} N"
              f" ({100 * ev['sustained_F'] / TOUCH_CONTINUOUS_FORCE_N:.0f} % of {TOUCH_CONTINUOUS_FORCE_N} N)")
        if "range_margin" in ev:
            s += f", joint-range margin {ev['range_margin']:.3f} rad"
    if "sustained_tip" in ev:
        s += (f", sustained J^-T tau per agent [{', '.join(f'{v:.3f}' for v in ev['sustained_tip'])}] N"
              f" ({100 * max(ev['sustained_tip']) / TOUCH_CONTINUOUS_FORCE_N:.0f} % of {TOUCH_CONTINUOUS_FORCE_N} N;"
              f" sigma_min(J) >= {1e3 * ev['sustained_tip_sigma_min']:.0f} mm)")
    return s


def report(raw: dict, ov: dict, label: str = "") -> tuple[dict, dict]:
    on, _ = run(raw, ov, True)
    off, _ = run(raw, ov, False)
    print(f"{label}sync on : {line(on)}")
    print(f"{label}sync off: {line(off)}")
    print(f"{label}early spread on/off {on['spread']:.3f}/{off['spread']:.3f} {on['unit']} "
          f"({100 * (1 - on['spread'] / off['spread']):.0f} % smaller with sync); "
          f"within limits: {within_limits(on) and within_limits(off)}", flush=True)
    return on, off


def thesis(raw: dict) -> None:
    """The thesis's gains under both unit readings. Joint space (ch3): N m, or mN m (every torque
    gain x 1e-3, the command read as HD_CURRENT_JOINT_TORQUE's mN m). Task space (ch4): N and m,
    or N and mm (errors 1000x larger: the gains that multiply e, e_f -- gamma, k3, k4, Gamma --
    x 1e3; beta tanh(.) is left on m, which understates the mm reading, where tanh saturates)."""
    name = raw["name"]
    th = THESIS_GAINS[name]
    if raw.get("law") == "robust_task":
        milli = {k: [v * 1e3 for v in th["gains"][k]] for k in ("gamma", "k3", "k4", "gamma_b")}
        variants = (("thesis gains as N, m: ", dict(alpha=th["alpha"], gains=th["gains"])),
                    ("thesis gains as N, mm (linear gains x 1e3): ",
                     dict(alpha=th["alpha"], gains={**th["gains"], **milli})))
    else:
        variants = (("thesis gains as N m: ", dict(alpha=th["alpha"], gains=th["gains"])),
                    ("thesis gains as mN m (torque gains x 1e-3): ",
                     dict(alpha=th["alpha"], gains=th["gains"], scale=1e-3)))
    for label, ov in variants:
        try:
            report(raw, ov, label)
        except Exception as exc:  # noqa: BLE001 -- a diverging run may fail a check
            print(f"{label}failed: {exc}")


def search(raw: dict, count: int, seed: int, ch4: bool, use: float, per_joint: bool, factor: float,
           keys: list[str] | None, best: int) -> None:
    """Random search around the configured gains: every gain in ``keys`` times a log-uniform
    factor in [1/factor, factor] (one per gain, or one per gain and joint with ``per_joint``).
    Admissible: sync on and off converge (max |e| over the last 5 s under 3 mm / 1 deg and
    under a twentieth of the first second's), every command within ``use`` of its limit, and
    sync shrinks the early spread. Prints the ``best`` admissible candidates by how much sync
    shrinks the spread."""
    rng = np.random.default_rng(seed)
    base = raw["gains"]
    keys = keys or [k for k in ("k1", "k2", "k3", "k4", "gamma", "beta", "gamma_b") if k in base]
    bound = 3.0 if ch4 else 1.0
    found = []
    for it in range(count):
        g = {}
        for k in keys:
            v = np.asarray(base[k], dtype=float)
            size = v.size if per_joint else 1
            f = np.exp(rng.uniform(-np.log(factor), np.log(factor), size))
            g[k] = [float(x) for x in np.round(v * f, 4)]
        ov = dict(gains=g)
        try:
            on, _ = run(raw, ov, True)
            if not within_limits(on, use) or on["tail_max"] > min(bound, on["first_max"] / 20):
                continue
            off, _ = run(raw, ov, False)
        except Exception:  # noqa: BLE001 -- a candidate may fail a check
            continue
        if not within_limits(off, use) or off["tail_max"] > min(bound, off["first_max"] / 20):
            continue
        gain = 1.0 - on["spread"] / off["spread"]
        if gain <= 0:
            continue
        found.append((gain, it, g, on, off))
        print(f"[{it}] spread {100 * gain:.1f} % smaller: {g}", flush=True)
    found.sort(key=lambda x: -x[0])
    for gain, it, g, on, off in found[:best]:
        print(f"\n[{it}] {g}\n   on : {line(on)}\n   off: {line(off)}\n   spread {100 * gain:.1f} % smaller",
              flush=True)


def use_model_file(raw: dict, path: str) -> None:
    """Every agent's ``params`` (the simulated plant) from an ``elsync identify`` model file (in place)."""
    from elsync_rt.modelfile import ModelFileError, read
    from elsync_rt.models import MODELS

    try:
        doc = read(path)
    except ModelFileError as exc:
        sys.exit(f"--model: {exc}")
    model = raw.get("model")
    p = doc["params"]
    if doc["model"] == model:
        values = [float(p[k]) for k in MODELS[model].param_names]
    elif doc["model"] == "touch3" and model == "touch2":
        values = [float(p["a2"]), float(p["a1"]), float(p["a2"]), float(p["g1"])]
    else:
        sys.exit(f"--model: {path} holds parameters of {doc['model']}, the scenario's model is {model}")
    for agent in raw["agents"]:
        agent["params"] = list(values)
    print(f"plant of every agent from {path} ({doc['model']}): "
          + ", ".join(f"{k} = {v:.4g}" for k, v in zip(MODELS[model].param_names, values)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--thesis", action="store_true", help="run the thesis's gains under both unit conventions")
    ap.add_argument("--scales", type=float, nargs="+", default=None)
    ap.add_argument("--alphas", type=float, nargs="+", default=[None])
    ap.add_argument("--k1", type=float, nargs="+", default=[None])
    ap.add_argument("--k34", type=float, nargs="+", default=[1.0])
    ap.add_argument("--search", type=int, default=0, metavar="N", help="random search with N candidates")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--use", type=float, default=1.0, help="search: max fraction of every limit a command may use")
    ap.add_argument("--per-joint", action="store_true", help="search: a factor per gain and joint")
    ap.add_argument("--factor", type=float, default=2.0, help="search: factors in [1/F, F]")
    ap.add_argument("--keys", nargs="+", default=None, help="search: the gains to vary")
    ap.add_argument("--best", type=int, default=5, help="search: how many to print at the end")
    ap.add_argument("--model", metavar="FILE", default=None,
                    help="a model file of elsync identify: every agent's simulated plant (params) takes its "
                         "parameters (a touch3 file for a touch2 scenario: p1 = a2, p2 = a1, p3 = a2, p4 = g1, "
                         "as touch2's defaults are made from touch3's)")
    ap.add_argument("--elbow", type=float, default=None,
                    help="touch2 runs: a fixed elbow angle q3 (rad) for the tip force (default: hanging)")
    a = ap.parse_args()
    ELBOW["q3"] = a.elbow
    raw = yaml.safe_load(open(a.config))
    if a.model:
        use_model_file(raw, a.model)
    if a.thesis:
        thesis(raw)
        return
    if a.search:
        search(raw, a.search, a.seed, raw.get("law") == "robust_task", a.use, a.per_joint, a.factor, a.keys,
               a.best)
        return
    if a.scales is None and a.alphas == [None] and a.k1 == [None] and a.k34 == [1.0]:
        report(raw, {})
        return
    for scale, alpha, k1, k34 in itertools.product(a.scales or [1.0], a.alphas, a.k1, a.k34):
        ov = {"scale": scale, "k34": k34}
        if alpha is not None:
            ov["alpha"] = alpha
        if k1 is not None:
            ov["k1"] = k1
        report(raw, ov, f"{ov}: ")


if __name__ == "__main__":
    main()
