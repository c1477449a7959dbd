"""Figures of a sweep (extra ``plot``): a map over two swept axes, lines over one.

The map shows the mean synchronization error (log colour scale) over the
grid, diverged variants marked, and -- where check-gains can decide it --
the boundary of Theorem 3.1/4.2/5.1's per-link sufficient condition on
``lambda_min(k3)``: the cells right of the line satisfy it on every link.
Seeds (random delay realizations) are averaged; the worst seed decides
divergence.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from .. import config
from ..sim.sweep import read_results
from . import gaincheck
from .plot import PlotUnavailable, _mpl

K3_CONDITION = "lambda_min(k3)"


def _grid(rows: list[dict], keys: list[str]):
    """Axis values (as floats, in grid order) and the rows of each cell."""
    values = [sorted({float(r[k]) for r in rows}) for k in keys]
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault(tuple(float(r[k]) for k in keys), []).append(r)
    return values, cells


def _mean(cell: list[dict], column: str) -> float:
    vals = [float(r[column]) for r in cell if r[column] not in ("", "nan") and r["diverged"] == "false"]
    return float(np.mean(vals)) if vals else math.nan


def _condition_holds(base: dict, source: str, axes, combo, duration) -> bool | None:
    """Whether check-gains' k3 condition holds on every link for this variant (None: not decidable)."""
    raw = copy.deepcopy(base)
    for axis, value in zip(axes, combo):
        config.set_key(raw, axis.key, axis.path, value)
    if duration is not None:
        raw["duration"] = duration
    conds = [c for c in gaincheck.check(config.parse(raw, source)) if K3_CONDITION in c.name]
    if not conds or any(c.status == "not checkable" for c in conds):
        return None
    return all(c.status == "holds" for c in conds)


def plot_summary(summary) -> tuple[Path, ...]:
    """The figures of a finished sweep (a ``sim.sweep.SweepSummary``) in its directory; none without the
    'plot' extra (results.csv is the result)."""
    try:
        return tuple(plot_sweep(summary.out_dir, read_results(summary.results), summary.axes, summary.base,
                                summary.source, summary.duration))
    except PlotUnavailable:
        return ()


def plot_sweep(out_dir: str | Path, rows: list[dict], axes, base: dict, source: str,
               duration: float | None) -> list[Path]:
    """``map.png`` for two numeric swept axes, ``lines.png`` for one; returns the files written."""
    Figure, Canvas = _mpl()
    out = Path(out_dir)
    numeric = [a for a in axes if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a.values)]
    written = []
    if len(axes) == 1 and numeric:
        key = axes[0].key
        (xs,), cells = _grid(rows, [key])
        fig = Figure(figsize=(6.4, 4.2))
        Canvas(fig)
        ax = fig.add_subplot(1, 1, 1)
        for column, label in (("mean_sync_err", "mean sync error"), ("rms_e_last5s", "rms |e| last 5 s")):
            ax.plot(xs, [_mean(cells[(x,)], column) for x in xs], marker="o", label=label)
        bad = [x for x in xs if any(r["diverged"] == "true" for r in cells[(x,)])]
        if bad:
            ax.plot(bad, [0.0] * len(bad), "x", color="red", label="diverged")
        ax.set_xlabel(key)
        ax.set_ylabel("deg or mm")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        written.append(out / "lines.png")
        fig.savefig(written[-1], dpi=120)
    elif len(axes) == 2 and len(numeric) == 2:
        kx, ky = axes[0].key, axes[1].key
        (xs, ys), cells = _grid(rows, [kx, ky])
        z = np.array([[_mean(cells[(x, y)], "mean_sync_err") for x in xs] for y in ys])
        diverged = np.array([[any(r["diverged"] == "true" for r in cells[(x, y)]) for x in xs] for y in ys])
        fig = Figure(figsize=(7.0, 5.0))
        Canvas(fig)
        ax = fig.add_subplot(1, 1, 1)
        from matplotlib.colors import LogNorm

        finite = z[np.isfinite(z) & (z > 0)]
        norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size else None
        mesh = ax.pcolormesh(_edges(xs), _edges(ys), np.ma.masked_invalid(z), norm=norm, cmap="viridis",
                             shading="flat")
        fig.colorbar(mesh, ax=ax, label="mean sync error (deg or mm)")
        yy, xx = np.nonzero(diverged)
        if len(xx):
            ax.plot(np.array(xs)[xx], np.array(ys)[yy], "x", color="red", ms=8, mew=2, label="diverged")
        holds = np.array([[_condition_holds(base, source, axes, (x, y), duration) for x in xs] for y in ys],
                         dtype=object)
        if all(h is not None for h in holds.ravel()) and len({bool(h) for h in holds.ravel()}) == 2:
            ax.contour(xs, ys, holds.astype(float), levels=[0.5], colors="white", linewidths=2)
            ax.plot([], [], color="white", lw=2, label="sufficient k3 bound (check-gains)")
        ax.set_xscale("log" if _geometric(xs) else "linear")
        ax.set_yscale("log" if _geometric(ys) else "linear")
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", facecolor="0.3", labelcolor="white", framealpha=0.8)
        fig.tight_layout()
        written.append(out / "map.png")
        fig.savefig(written[-1], dpi=120)
    return written


def _geometric(v: list[float]) -> bool:
    v = np.asarray(v)
    return len(v) > 2 and np.all(v > 0) and np.allclose(np.diff(np.log(v)), np.log(v[1] / v[0]), rtol=1e-6)


def _edges(v: list[float]) -> np.ndarray:
    """Cell edges around sorted centres (geometric midpoints on a log axis)."""
    v = np.asarray(v, dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    if _geometric(list(v)):
        lv = np.log(v)
        mid = (lv[1:] + lv[:-1]) / 2
        return np.exp(np.concatenate([[lv[0] - (mid[0] - lv[0])], mid, [lv[-1] + (lv[-1] - mid[-1])]]))
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
