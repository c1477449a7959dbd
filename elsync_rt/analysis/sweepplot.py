"""Figures of a sweep (extra ``plot``): a map over two swept axes, lines over one.

Per cell of the grid (seeds averaged; the worst seed decides the outcome):

- the colour (lines: the curves): the mean synchronization error of the runs that did
  not diverge, log scale, in the metrics' unit (deg in joint space, mm in task space);
- a marker for the outcome (``sim.sweep.outcome``): diverged (the engine stopped the
  run), above the sweep's error bound (it ran to the end, but its RMS error over the last
  5 s exceeds the bound), or converged (within it);
- the theorem's checkable gain conditions, evaluated per variant by ``gaincheck.checkable``
  (what ``elsync check-gains`` prints). A condition holds in a cell when it holds on every
  link for every seed. One that holds in part of the grid gets its boundary (along the
  cell edges) and a mark per cell; one that holds, or fails, in the whole grid is named
  under the figure with its numbers; the cells where all of them hold are hatched, and
  the figure says so when there is none. The conditions are sufficient, not necessary:
  the legend says so, since a cell outside them says nothing about stability.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import config, metrics
from ..sim.sweep import (ABOVE_BOUND, CONVERGED, DEFAULT_ERROR_BOUND, DIVERGED, OUTCOME_COLUMN, Variant, outcome,
                         read_results, variant_raw)
from . import gaincheck
from .plot import PlotUnavailable, _mpl

#: worst first: a cell's outcome is its worst seed's
OUTCOME_ORDER = (DIVERGED, ABOVE_BOUND, CONVERGED)
OUTCOME_STYLE = {  # marker, colour, filled
    DIVERGED: ("x", "red", True),
    ABOVE_BOUND: ("o", "orange", False),
    CONVERGED: (".", "white", True),
}
#: the boundary colour of each per-link condition that holds in part of the grid
CONDITION_COLOURS = {"k3": "white", "k5": "magenta", "d": "cyan"}
#: the short name of each condition on the figure, and of its left side
CONDITION_LABELS = {"d": "d", "k3": "k3", "k5": "k5"}
CONDITION_LHS = {"d": "d", "k3": "lambda_min(k3)", "k5": "k5"}


@dataclass(frozen=True)
class ConditionGrid:
    """The checkable conditions over a sweep's cells (``grid_conditions``)."""
    theorem: str | None
    kinds: tuple[str, ...]  # the per-link conditions, in gaincheck.LINK_CONDITIONS order
    holds: dict  # cell -> {kind: holds on every link for every seed of the cell}
    lhs: dict  # kind -> (min, max) of the condition's left side over the grid
    rhs: dict  # kind -> (min, max) of its right side
    less: dict  # kind -> the condition reads lhs < rhs (else lhs > rhs)
    unchecked: int  # conditions of the theorem a configuration cannot decide

    def all_hold(self, cell) -> bool:
        return bool(self.kinds) and all(self.holds[cell].values())

    def cells_holding(self, kind: str) -> int:
        return sum(h[kind] for h in self.holds.values())

    def everywhere(self, kind: str) -> str | None:
        """"holds" / "fails" when the condition does so in every cell, else None."""
        n = self.cells_holding(kind)
        return "holds" if n == len(self.holds) else "fails" if n == 0 else None


def _cell(row: dict, keys: list[str]) -> tuple:
    return tuple(float(row[k]) for k in keys)


def grid_conditions(rows: list[dict], axes, base: dict, source: str, duration: float | None) -> ConditionGrid:
    """Each row's variant (its axis values and seed on the base config) through ``gaincheck.check``, per cell."""
    keys = [a.key for a in axes]
    by_float = [{float(v): v for v in a.values} for a in axes]
    holds: dict = {}
    lhs: dict = {}
    rhs: dict = {}
    less: dict = {}
    theorem, unchecked, kinds = None, 0, []
    for row in rows:
        cell = _cell(row, keys)
        values = tuple(m[x] for m, x in zip(by_float, cell))
        seed = int(row["seed"]) if str(row.get("seed", "")) != "" else None
        scen = config.parse(variant_raw(base, list(axes), Variant(0, values, seed), duration), source)
        theorem = scen.spec.theorem
        conds = gaincheck.check(scen)
        unchecked = sum(c.status == "not checkable" for c in conds)
        cell_holds = holds.setdefault(cell, {})
        for c in conds:
            if c.status == "not checkable":
                continue
            if c.kind not in kinds:
                kinds.append(c.kind)
                less[c.kind] = c.less
            cell_holds[c.kind] = cell_holds.get(c.kind, True) and c.status == "holds"
            for side, v in ((lhs, c.lhs_value), (rhs, c.rhs_value)):
                lo, hi = side.get(c.kind, (math.inf, -math.inf))
                side[c.kind] = (min(lo, v), max(hi, v))
    order = [k for k in gaincheck.LINK_CONDITIONS if k in kinds]
    return ConditionGrid(theorem, tuple(order), holds, lhs, rhs, less, unchecked)


def cell_outcomes(rows: list[dict], keys: list[str], error_bound: float) -> dict:
    """Cell -> its worst seed's outcome (results.csv's column, or ``outcome`` for a table without it)."""
    out: dict = {}
    for row in rows:
        o = row.get(OUTCOME_COLUMN) or outcome(row, error_bound)
        cell = _cell(row, keys)
        out[cell] = min(out.get(cell, CONVERGED), o, key=OUTCOME_ORDER.index)
    return out


def conditions_text(grid: ConditionGrid) -> list[str]:
    """The lines under a figure: each condition over the grid, with its numbers where it never changes."""
    if grid.theorem is None:
        return ["the law states no gain conditions"]
    if not grid.kinds:
        return [f"{grid.theorem}: no gain condition that this configuration decides"]
    n = len(grid.holds)
    lines = [f"{grid.theorem}'s checkable conditions on every link (sufficient, not necessary; "
             f"{grid.unchecked} more need the model bounds zeta, rho, m1, m2 and are not checked):"]
    for kind in grid.kinds:
        where = grid.everywhere(kind)
        statement = gaincheck.LINK_CONDITIONS[kind]
        if where is None:
            label = CONDITION_LABELS[kind]
            lines.append(f"  {statement}: holds in {grid.cells_holding(kind)} of {n} cells "
                         f"(the line; {label}+ / {label}- per cell)")
        else:
            less = grid.less[kind]
            op = ("<" if less else ">") if where == "holds" else (">=" if less else "<=")
            lines.append(f"  {statement}: {where.upper()} in every cell ({CONDITION_LHS.get(kind, 'lhs')} = "
                         f"{_range(grid.lhs[kind])} {op} {_range(grid.rhs[kind])})")
    holding = sum(grid.all_hold(c) for c in grid.holds)
    lines.append(f"all of them hold in {holding} of {n} cells (hatched)" if holding else
                 f"all of them hold in NO cell of this grid: {grid.theorem} guarantees none of these runs")
    return lines


def _range(lo_hi: tuple[float, float]) -> str:
    lo, hi = lo_hi
    return f"{lo:.4g}" if math.isclose(lo, hi, rel_tol=1e-9) else f"{lo:.4g} .. {hi:.4g}"


def axis_label(key: str, base: dict) -> str:
    """A swept key with the unit the configuration gives it in (none for gains and other pure numbers)."""
    parts = [p for p in config.parse_key(key) if isinstance(p, str) and p != "*"]
    units = base.get("units", {}) if isinstance(base.get("units"), dict) else {}
    unit = None
    if "delay" in parts or parts[-1] in ("dt", "duration"):
        unit = "rad/s" if parts[-1] == "freq" else "s"
    elif parts[-1] == "q0":
        unit = units.get("angle", "rad")
    elif parts[0] == "desired" and parts[-1] in ("amp", "offset"):
        unit = units.get("length", "m") if config.parse(copy.deepcopy(base), "axis").task_space else \
            units.get("angle", "rad")
    elif parts[-1] == "freq":
        unit = "rad/s"
    return f"{key} ({unit})" if unit else key


def _title(base: dict, source: str, duration: float | None, unit: str, error_bound: float, shown: str) -> str:
    scen = config.parse(copy.deepcopy(base), source)
    dur = duration if duration is not None else scen.duration
    law = f"law {scen.law}" + (f" ({scen.spec.theorem})" if scen.spec.theorem else "")
    return (f"{scen.name} ({os.path.normpath(source)}), {law}, {dur:g} s per run\n"
            f"{shown}; outcome: rms |e| over the last 5 s against {error_bound:g} {unit}")


def plot_summary(summary) -> tuple[Path, ...]:
    """The figures of a finished sweep (a ``sim.sweep.SweepSummary``) in its directory; none without the
    'plot' extra (results.csv is the result)."""
    try:
        return tuple(plot_sweep(summary.out_dir, read_results(summary.results), summary.axes, summary.base,
                                summary.source, summary.duration, summary.error_bound, summary.unit))
    except PlotUnavailable:
        return ()


def _grid(rows: list[dict], keys: list[str]):
    """Axis values (as floats, in grid order) and the rows of each cell."""
    values = [sorted({float(r[k]) for r in rows}) for k in keys]
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault(_cell(r, keys), []).append(r)
    return values, cells


def _mean(cell: list[dict], column: str) -> float:
    vals = [float(r[column]) for r in cell if r[column] not in ("", "nan") and r["diverged"] == "false"]
    return float(np.mean(vals)) if vals else math.nan


def _outcome_style(o: str, on_white: bool) -> tuple[str, str, bool]:
    marker, colour, filled = OUTCOME_STYLE[o]
    return marker, "green" if on_white and colour == "white" else colour, filled


def _outcome_legend(ax, unit: str, error_bound: float, on_white: bool) -> None:
    labels = {DIVERGED: "diverged (the engine stopped the run)",
              ABOVE_BOUND: f"ran to the end, rms |e| last 5 s > {error_bound:g} {unit}",
              CONVERGED: f"converged: rms |e| last 5 s <= {error_bound:g} {unit}"}
    for o in OUTCOME_ORDER:
        marker, colour, filled = _outcome_style(o, on_white)
        ax.plot([], [], marker, color=colour, mfc=colour if filled else "none", ms=8, mew=2, ls="none",
                label=labels[o])


def _mark_outcomes(ax, points: dict, outcomes: dict, on_white: bool) -> None:
    """``points``: cell -> (x, y) of its marker."""
    for o in OUTCOME_ORDER:
        marker, colour, filled = _outcome_style(o, on_white)
        xy = [points[c] for c, oc in outcomes.items() if oc == o and c in points]
        if xy:
            ax.plot(*zip(*xy), marker, color=colour, mfc=colour if filled else "none", ms=8, mew=2, ls="none")


def _cell_marks(grid: ConditionGrid, cell) -> str:
    """The per-cell mark of the conditions that hold in part of the grid: k3+ (holds) / k3- (fails)."""
    mixed = [k for k in grid.kinds if grid.everywhere(k) is None]
    return " ".join(CONDITION_LABELS[k] + ("+" if grid.holds[cell][k] else "-") for k in mixed)


def plot_sweep(out_dir: str | Path, rows: list[dict], axes, base: dict, source: str, duration: float | None,
               error_bound: float = DEFAULT_ERROR_BOUND, unit: str | None = None) -> list[Path]:
    """``map.png`` for two numeric swept axes, ``lines.png`` for one; returns the files written."""
    drawn = sweep_figure(rows, axes, base, source, duration, error_bound, unit)
    if drawn is None:
        return []
    fig, name = drawn
    path = Path(out_dir) / name
    fig.savefig(path, dpi=120)
    return [path]


def sweep_figure(rows: list[dict], axes, base: dict, source: str, duration: float | None,
                 error_bound: float = DEFAULT_ERROR_BOUND, unit: str | None = None):
    """(the figure, its file name: map.png for two numeric axes, lines.png for one), or None for other grids."""
    Figure, Canvas = _mpl()
    unit = unit or metrics.unit(config.parse(copy.deepcopy(base), source).task_space)
    numeric = [a for a in axes if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a.values)]
    if not ((len(axes) == 1 and numeric) or (len(axes) == 2 and len(numeric) == 2)):
        return None
    keys = [a.key for a in axes]
    values, cells = _grid(rows, keys)
    outcomes = cell_outcomes(rows, keys, error_bound)
    grid = grid_conditions(rows, axes, base, source, duration)
    text = conditions_text(grid)
    fig = Figure(figsize=(11.0, 7.2))
    Canvas(fig)
    bottom = 0.1 + 0.026 * len(text)  # room for the conditions' lines under the axes
    ax = fig.add_axes([0.07, bottom, 0.55, 0.86 - bottom])
    ax.set_facecolor("white" if len(axes) == 1 else "0.55")  # a diverged cell has no colour: grey on the map
    _outcome_legend(ax, unit, error_bound, on_white=len(axes) == 1)
    if len(axes) == 1:
        _draw_lines(ax, values[0], cells, outcomes, grid, unit)
        name = "lines.png"
    else:
        _draw_map(fig, ax, values, cells, outcomes, grid, unit, bottom)
        ax.set_ylabel(axis_label(keys[1], base))
        name = "map.png"
    from matplotlib.patches import Patch

    holding = sum(grid.all_hold(c) for c in grid.holds)
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(facecolor="0.55", hatch="//", edgecolor="white"))
    labels.append("all checkable conditions hold" + ("" if holding else " (no cell)"))
    legend = fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.715, 0.86), fontsize=8,
                        facecolor="0.35", labelcolor="white", framealpha=1.0,  # white marks show on grey
                        title="gain conditions: sufficient, not necessary", title_fontsize=8)
    legend.get_title().set_color("white")
    _cell_ticks(ax.xaxis, values[0])
    ax.set_xlabel(axis_label(keys[0], base))
    shown = (f"colour: mean sync error ({unit})" if len(axes) == 2 else
             f"curves: mean sync error and rms |e| over the last 5 s ({unit})")
    fig.suptitle(_title(base, source, duration, unit, error_bound, shown), fontsize=10, y=0.985)
    fig.text(0.01, 0.015, "\n".join(text), fontsize=7.5, family="monospace", va="bottom")
    return fig, name


def _draw_lines(ax, xs, cells, outcomes, grid: ConditionGrid, unit: str) -> None:
    """One swept axis: the two errors against it, each value's outcome on the rms curve."""
    for column, label in (("mean_sync_err", f"mean sync error ({unit})"),
                          ("rms_e_last5s", f"rms |e| last 5 s ({unit})")):
        ax.plot(xs, [_mean(cells[(x,)], column) for x in xs], marker="o", ms=3, label=label)
    rms = {(x,): _mean(cells[(x,)], "rms_e_last5s") for x in xs}
    # a diverged cell has no rms to sit on: its marker goes on the lowest one
    floor = np.nanmin([v for v in rms.values() if v > 0] or [1.0])
    points = {c: (c[0], v if np.isfinite(v) and v > 0 else floor) for c, v in rms.items()}
    _mark_outcomes(ax, points, outcomes, on_white=True)
    for (x,), (px, py) in points.items():
        if marks := _cell_marks(grid, (x,)):
            ax.annotate(marks, (px, py), xytext=(0, 8), textcoords="offset points", ha="center", fontsize=7)
    edges = _edges(xs)
    for i, x in enumerate(xs):
        if grid.all_hold((x,)):
            ax.axvspan(edges[i], edges[i + 1], facecolor="none", hatch="//", edgecolor="0.4", lw=0)
    for kind in grid.kinds:
        if grid.everywhere(kind) is None:
            colour = CONDITION_COLOURS.get(kind, "grey")
            colour = "black" if colour == "white" else colour  # white vanishes on the white axes
            for i in range(len(xs) - 1):
                if grid.holds[(xs[i],)][kind] != grid.holds[(xs[i + 1],)][kind]:
                    ax.axvline(edges[i + 1], color=colour, lw=2)
            ax.plot([], [], color=colour, lw=2, label=f"{CONDITION_LABELS[kind]} condition: edge of where it "
                    "holds")
    ax.set_xscale("log" if _geometric(xs) else "linear")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_minor_formatter(_minor_label)
    ax.set_ylabel(unit)
    ax.grid(True, alpha=0.3)


def _draw_map(fig, ax, values, cells, outcomes, grid: ConditionGrid, unit: str, bottom: float) -> None:
    """Two swept axes: the mean sync error per cell, its outcome, the conditions' boundaries and marks."""
    xs, ys = values
    z = np.array([[_mean(cells[(x, y)], "mean_sync_err") for x in xs] for y in ys])
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter

    finite = z[np.isfinite(z) & (z > 0)]
    norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size else None
    ex, ey = _edges(xs), _edges(ys)
    mesh = ax.pcolormesh(ex, ey, np.ma.masked_invalid(z), norm=norm, cmap="viridis", shading="flat")
    cax = fig.add_axes([0.635, bottom, 0.015, 0.86 - bottom])
    bar = fig.colorbar(mesh, cax=cax, label=f"mean sync error ({unit}; runs that did not diverge)")
    bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    bar.ax.yaxis.set_minor_formatter(FuncFormatter(_minor_label))
    _mark_outcomes(ax, {c: c for c in outcomes}, outcomes, on_white=False)
    for (x, y) in cells:
        if marks := _cell_marks(grid, (x, y)):
            ax.annotate(marks, (x, y), xytext=(0, -11), textcoords="offset points", ha="center", fontsize=7,
                        color="white")
    from matplotlib.patches import Rectangle

    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            if grid.all_hold((x, y)):
                ax.add_patch(Rectangle((ex[i], ey[j]), ex[i + 1] - ex[i], ey[j + 1] - ey[j], fill=False,
                                       hatch="//", edgecolor="white", lw=0))
    for kind in grid.kinds:
        if grid.everywhere(kind) is None:
            _draw_boundary(ax, xs, ys, ex, ey, {c: h[kind] for c, h in grid.holds.items()},
                           CONDITION_COLOURS.get(kind, "grey"))
            ax.plot([], [], color=CONDITION_COLOURS.get(kind, "grey"), lw=2,
                    label=f"{CONDITION_LABELS[kind]} condition: edge of the cells where it holds")
    ax.set_xscale("log" if _geometric(xs) else "linear")
    ax.set_yscale("log" if _geometric(ys) else "linear")
    ax.set_xlim(ex[0], ex[-1])
    ax.set_ylim(ey[0], ey[-1])
    _cell_ticks(ax.yaxis, ys)


def _minor_label(v: float, _pos) -> str:
    """2 and 5 times a power of ten, as plain numbers (every minor tick labelled crowds the bar)."""
    mantissa = v / 10 ** math.floor(math.log10(v)) if v > 0 else 0.0
    return f"{v:g}" if any(math.isclose(mantissa, m, rel_tol=1e-6) for m in (2.0, 5.0)) else ""


def _cell_ticks(axis, centres) -> None:
    """Ticks at the swept values, as numbers (not powers of ten): a reader finds a cell's value."""
    from matplotlib.ticker import FixedLocator, NullLocator

    axis.set_major_locator(FixedLocator(centres))
    axis.set_minor_locator(NullLocator())
    axis.set_major_formatter(lambda v, _: f"{v:.3g}")


def _draw_boundary(ax, xs, ys, ex, ey, holds: dict, colour: str) -> None:
    """The edges between cells where a condition holds and cells where it does not."""
    from matplotlib.collections import LineCollection

    segments = []
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            if i + 1 < len(xs) and holds[(x, y)] != holds[(xs[i + 1], y)]:
                segments.append([(ex[i + 1], ey[j]), (ex[i + 1], ey[j + 1])])
            if j + 1 < len(ys) and holds[(x, y)] != holds[(x, ys[j + 1])]:
                segments.append([(ex[i], ey[j + 1]), (ex[i + 1], ey[j + 1])])
    ax.add_collection(LineCollection(segments, colors=colour, linewidths=2.5))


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
