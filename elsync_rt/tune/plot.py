"""The figure of a study (extra ``plot``): the optimization history and the objective against each key.

Top: every finished trial's objective (feasible dots, infeasible crosses at the top edge) and the best
feasible so far. Below, one panel per key: the objective of each trial against the key's value (log axis
for a log range), the best trial ringed.
"""
from __future__ import annotations

import math
from pathlib import Path

from ..analysis.plot import _mpl


def plot_study(study, path: Path, bounds, objective: str, unit: str) -> Path:
    """Write the figure to ``path`` (PNG); ImportError (PlotUnavailable) without matplotlib."""
    from optuna.trial import TrialState

    from ..analysis.plot import PlotUnavailable

    try:
        Figure, Canvas = _mpl()
    except PlotUnavailable as exc:
        raise ImportError(str(exc)) from None
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    feas = [t for t in trials if t.user_attrs.get("feasible")]
    infeas = [t for t in trials if not t.user_attrs.get("feasible")]
    ys = [t.value for t in feas if math.isfinite(t.value)]
    top = (max(ys) * 1.15 if ys else 1.0)
    lo = min(ys) if ys else 0.0
    log_y = bool(ys) and lo > 0 and max(ys) / lo > 30
    n = len(bounds)
    cols = min(3, n)
    rows = 1 + math.ceil(n / cols)
    fig = Figure(figsize=(4.2 * cols, 3.2 * rows), layout="constrained")
    Canvas(fig)
    gs = fig.add_gridspec(rows, cols)
    ax = fig.add_subplot(gs[0, :])
    ax.plot([t.number for t in feas], [t.value for t in feas], "o", ms=3, color="C0", label="feasible")
    ax.plot([t.number for t in infeas], [top] * len(infeas), "x", ms=4, color="C3",
            label="infeasible (diverged or over the limits)")
    best, xs, bs = math.inf, [], []
    for t in sorted(trials, key=lambda t: t.number):
        if t.user_attrs.get("feasible") and t.value < best:
            best = t.value
        if math.isfinite(best):
            xs.append(t.number)
            bs.append(best)
    ax.step(xs, bs, where="post", color="k", lw=1.2, label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel(f"{objective} ({unit})")
    if log_y:
        ax.set_yscale("log")
    ax.set_title(f"optimization history: {len(trials)} trials, {len(feas)} feasible")
    ax.legend(fontsize=8, loc="upper right")
    b_trial = min(feas, key=lambda t: t.value) if feas else None
    for k, b in enumerate(bounds):
        a = fig.add_subplot(gs[1 + k // cols, k % cols])
        a.plot([t.params[b.key] for t in feas], [t.value for t in feas], "o", ms=3, color="C0")
        a.plot([t.params[b.key] for t in infeas], [top] * len(infeas), "x", ms=4, color="C3")
        if b_trial is not None:
            a.plot([b_trial.params[b.key]], [b_trial.value], "o", ms=9, mfc="none", mec="k")
        if b.log:
            a.set_xscale("log")
        if log_y:
            a.set_yscale("log")
        a.set_xlim(b.lo, b.hi)
        a.set_xlabel(b.key)
        a.set_ylabel(objective)
    fig.savefig(path, dpi=110)
    return path
