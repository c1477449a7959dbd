"""``elsync reproduce``: the thesis's five scenarios, sync on and off, figures and a metrics table.

Each shipped scenario (configs/ch3_sim ... ch5_sim) is simulated twice, with
every delta_ij = 1 and = 0, straight into arrays (no MCAP round trip unless
``logs=True``); the figures of :mod:`elsync_rt.plot` go to
``out_dir/<scenario>/`` with the two runs side by side, and
``out_dir/RESULTS.md`` gets one table row per scenario and sync setting
(10 rows) with links to the figures. The markdown holds no timings or dates,
so re-running on the same code gives the same file.

Metrics (``elsync_rt.metrics``, as ``elsync sim`` prints them): RMS and max
of ``|e_i|`` over the last 5 s, max over agents; the mean synchronization
error (mean over time and agents of the mean over in-neighbours of
``|y_i - y_j|``); the early spread (mean over the first 10 s of the range of
positions across agents: smaller when the agents meet before they reach the
trajectory); the peak ``|tau|`` over agents and joints. Deg (joint space) or
mm (task space), N m.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import metrics

#: (config stem, thesis section, the thesis's figures for it, what the scenario is)
SCENARIOS = (
    ("ch3_sim", "3.6", "Figs 3.3-3.10", "adaptive law (3.12), 5 planar 2-link arms"),
    ("ch3_exp", "3.7", "Figs 3.13-3.20", "adaptive law, 3 simulated Touch devices (joints 1-2)"),
    ("ch4_sim", "4.6", "Figs 4.2-4.8", "robust model-free law (4.13), 5 planar 2-link arms"),
    ("ch4_exp", "4.7", "Figs 4.10-4.15", "robust law in task space, 3 simulated Touch devices"),
    ("ch5_sim", "5.6", "Figs 5.1-5.8", "redundant task-space law (5.16), 3 planar 3-link arms"),
)

FIGURE_ORDER = ("positions", "path", "joints", "errors", "sync_errors", "theta_hat", "b_hat", "control", "force")


@dataclass(frozen=True)
class Row:
    """One table row: a scenario with sync on or off."""

    stem: str
    name: str
    section: str
    sync: bool
    unit: str
    duration: float
    rms_tail: float  # max over agents
    max_tail: float  # max over agents
    sync_mean: float  # mean over agents
    early_spread: float
    peak_torque: float  # N m, max over agents


def metrics_of(result) -> metrics.RunMetrics:
    """The run metrics of a simulator result (as ``elsync sim`` prints them)."""
    scen = result.scenario
    index = {a.id: i for i, a in enumerate(scen.agents)}
    y = result.x if result.x is not None else result.q
    links = [(index[l.sender], index[l.receiver]) for l in scen.links]
    return metrics.compute(result.t, [a.id for a in scen.agents], y, result.e, result.tau, links, scen.task_space)


def row_of(stem: str, section: str, result) -> Row:
    m = metrics_of(result)
    scen = result.scenario
    syncs = [a.sync_mean for a in m.agents if np.isfinite(a.sync_mean)]
    return Row(stem, scen.name, section, bool(scen.sync), m.unit, float(scen.duration),
               max(a.rms_tail for a in m.agents), max(a.max_tail for a in m.agents),
               float(np.mean(syncs)) if syncs else float("nan"), m.early_spread,
               max(a.peak_torque for a in m.agents))


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"


def markdown_table(rows: Sequence[Row], figures: dict[str, list[Path]] | None = None, base: Path | None = None) -> str:
    """The metrics table; with ``figures`` (stem -> PNG paths) a column links each scenario's figures.

    Links are relative to ``base`` (the directory of the markdown file).
    """
    head = ("| scenario | thesis | sync | unit | RMS \\|e\\| last 5 s | max \\|e\\| last 5 s | mean sync error "
            "| early spread (first 10 s) | peak \\|τ\\| [N m] |" + (" figures |" if figures else ""))
    sep = "|" + "---|" * (9 + (1 if figures else 0))
    lines = [head, sep]
    for r in rows:
        cells = [f"`{r.stem}`", r.section, "on (δij = 1)" if r.sync else "off (δij = 0)", r.unit,
                 _fmt(r.rms_tail), _fmt(r.max_tail), _fmt(r.sync_mean), _fmt(r.early_spread), _fmt(r.peak_torque)]
        if figures:
            figs = figures.get(r.stem, [])
            pick = [p for p in figs if p.stem in ("positions", "errors")]
            cells.append(" · ".join(f"[{p.stem}]({_rel(p, base)})" for p in pick) or "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _rel(p: Path, base: Path | None) -> str:
    if base is None:
        return p.as_posix()
    try:
        return p.resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return p.resolve().as_posix()


def _markdown(rows: list[Row], figures: dict[str, list[Path]], base: Path, duration: float | None,
              logs: dict[str, list[Path]]) -> str:
    by_stem = {}
    for r in rows:
        by_stem.setdefault(r.stem, {})[r.sync] = r
    out = ["# Reproducing the thesis's simulations and experiments", "",
           "Generated by `elsync reproduce`: each of the five scenarios of E. Çiçek's thesis (ch. 3-5) simulated "
           "with synchronization on (every δij = 1) and off (every δij = 0), the same compiled control code as the "
           "live agents, Heun at 1 kHz. The Touch experiments (3.7, 4.7) run on the simulated Touch models."
           + (f" Run length overridden to {duration:g} s." if duration is not None else ""), "",
           "Columns: RMS and max of the tracking error norm |e_i| over the last 5 s (max over agents); mean "
           "synchronization error (mean over time and agents of the mean over in-neighbours j of |y_i - y_j|); "
           "early spread (mean over the first 10 s of the range of positions across agents, smaller when the "
           "agents meet before they reach the trajectory); peak |τ| over agents and joints. Errors in deg "
           "(joint space) or mm (task space).", "",
           markdown_table(rows, figures, base), ""]
    out += ["## What sync changes", ""]
    for stem, pair in by_stem.items():
        on, off = pair.get(True), pair.get(False)
        if on is None or off is None:
            continue
        change = (1.0 - on.early_spread / off.early_spread) * 100 if off.early_spread > 0 else float("nan")
        if not np.isfinite(change):
            verdict = "no spread to compare"
        elif change > 0:
            verdict = f"{change:.0f} % smaller with sync: the agents meet before they reach the trajectory"
        else:
            verdict = f"{-change:.0f} % larger with sync"
        out.append(f"- `{stem}` ({on.name}): early spread {_fmt(on.early_spread)} {on.unit} with sync vs "
                   f"{_fmt(off.early_spread)} {off.unit} without ({verdict}); "
                   f"mean sync error {_fmt(on.sync_mean)} vs {_fmt(off.sync_mean)} {on.unit}.")
    out += ["", "## Figures", "",
            "Each figure has the sync-on run on the left and the sync-off run on the right, one line per robot, "
            "the desired trajectory dashed, disturbance pulses shaded.", ""]
    for stem, section, thesis_figs, what in SCENARIOS:
        figs = figures.get(stem)
        if not figs:
            continue
        name = by_stem.get(stem, {}).get(True) or by_stem.get(stem, {}).get(False)
        out.append(f"### `{stem}` ({name.name if name else stem}): thesis {section}, {thesis_figs}")
        out.append("")
        out.append(f"{what}.")
        out.append("")
        out.append(" · ".join(f"[{p.stem}]({_rel(p, base)})" for p in figs))
        if stem in logs:
            out.append("")
            out.append("Logs: " + ", ".join(f"[{p.name}]({_rel(p, base)})" for p in logs[stem]))
        pos = [p for p in figs if p.stem == "positions"]
        if pos:
            out += ["", f"![{stem} positions]({_rel(pos[0], base)})"]
        out.append("")
    return "\n".join(out)


def reproduce(out_dir: str | Path = "reproduce", *, duration: float | None = None,
              scenarios: Sequence[str] | None = None, logs: bool = False,
              progress: Callable[[str], None] | None = None) -> Path:
    """Run the thesis scenarios with sync on and off, write figures and ``RESULTS.md``; return its path.

    ``duration`` overrides every run's length (for quick checks and tests);
    ``scenarios`` picks config stems (default all five); ``logs`` also
    writes each run's MCAP log to ``out_dir/logs/`` (about 1.5 s per 40 s run).
    Raises :class:`elsync_rt.plot.PlotUnavailable` without matplotlib (before
    simulating anything).
    """
    from . import config, plot
    from .paths import default_config
    from .simulator import simulate

    plot._mpl()  # fail fast, before minutes of work
    say = progress or (lambda s: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    known = {s[0]: s for s in SCENARIOS}
    stems = list(scenarios) if scenarios is not None else [s[0] for s in SCENARIOS]
    for s in stems:
        if s not in known:
            raise ValueError(f"unknown scenario {s!r} (expected one of {', '.join(known)})")
    rows: list[Row] = []
    figures: dict[str, list[Path]] = {}
    log_paths: dict[str, list[Path]] = {}
    t_all = time.perf_counter()
    for stem in stems:
        _, section, _, _ = known[stem]
        t0 = time.perf_counter()
        base = config.load(default_config(f"{stem}.yaml"))
        runs = []
        for sync in (True, False):
            scen = base.with_overrides(sync=sync, duration=duration)
            result = simulate(scen)
            rows.append(row_of(stem, section, result))
            runs.append(plot.from_result(result))
            if logs:
                from . import simlog

                lp = out / "logs" / f"{stem}-{'sync' if sync else 'nosync'}.mcap"
                lp.parent.mkdir(parents=True, exist_ok=True)
                simlog.write(result, lp)
                log_paths.setdefault(stem, []).append(lp)
        t_sim = time.perf_counter() - t0
        figs = plot.plot_runs(runs, out / stem, title=f"{base.name} (thesis {section})")
        order = {n: k for k, n in enumerate(FIGURE_ORDER)}
        figures[stem] = sorted(figs, key=lambda p: order.get(p.stem, len(order)))
        say(f"{stem}: simulated{' and logged' if logs else ''} in {t_sim:.1f} s, "
            f"{len(figs)} figures in {time.perf_counter() - t0 - t_sim:.1f} s -> {out / stem}")
    md = out / "RESULTS.md"
    md.write_text(_markdown(rows, figures, out, duration, log_paths), encoding="utf-8")
    say(f"wrote {md} ({len(rows)} rows) in {time.perf_counter() - t_all:.1f} s")
    return md
