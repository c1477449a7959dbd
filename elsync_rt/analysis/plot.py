"""Figures in the style of the thesis, from logs or straight from simulator arrays.

One internal representation, :class:`RunData` (per agent ``t``, ``q``, ``y``,
``e``, ``tau``, ... arrays plus the parsed scenario), is built either from a
:class:`~elsync_rt.sim.engine.SimResult` (:func:`from_result`, no MCAP
round trip) or from MCAP logs (:func:`from_logs`): a simulation log holds
every agent, a live run one file per agent, and per-agent files of one run
are merged (aligned by tick ``= round(log_time / dt)``). :func:`plot_runs`
draws one or more runs of a scenario as columns side by side (sync on left,
"with synchronization delta_ij = 1", then sync off, as the thesis's Figs
3.3/3.4), one figure per quantity:

==================  ==========================================================  ==============
file                what                                                        thesis
==================  ==========================================================  ==============
positions.png       joint angles (deg) or end-effector axes (mm) + desired      3.3/3.4, 4.10/4.11
path.png            task space only: end-effector path in the x-y plane (mm)    5.1/5.2
joints.png          task space only: joint angles (deg)                         5.7/5.8
errors.png          tracking errors e per axis (deg or mm)                      3.5/3.6, 5.3/5.4
sync_errors.png     y_i - y_j for every link j -> i (deg or mm)                 3.7, 4.6, 5.5
theta_hat.png       adaptive law: parameter estimates                           3.8
b_hat.png           disturbance estimates (N m or N)                            3.9, 4.7, 4.14
control.png         joint torques tau (N m)                                     3.10, 4.8, 5.6
force.png           task-space robust law: Cartesian force F (N)                4.15
==================  ==========================================================  ==============

The desired trajectory is recomputed from the scenario (``/config`` of a
log, parsed with :func:`elsync_rt.config.parse`; sync and duration as
logged) with :func:`elsync_rt.models.signals.evaluate`. Disturbance windows are
shaded. matplotlib is optional (extra ``plot``); without it every entry
point raises :class:`PlotUnavailable` saying how to install it. Only the Agg
canvas is used (no pyplot, no global backend state).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..control import registry

INSTALL_HINT = ("plotting needs matplotlib: pip install 'elsync-rt[plot]' "
                "(or pip install -e '.[plot]' from a checkout)")

#: One series is drawn with at most about this many (min/max) points.
MAX_POINTS = 2500

SYNC_ON_TITLE = r"with synchronization $\delta_{ij} = 1$"
SYNC_OFF_TITLE = r"without synchronization $\delta_{ij} = 0$"

DEG = 180.0 / math.pi


class PlotUnavailable(RuntimeError):
    """matplotlib cannot be imported; the message says how to install it."""

    def __init__(self, message: str = INSTALL_HINT):
        super().__init__(message)


def _mpl():
    """(Figure, FigureCanvasAgg), or PlotUnavailable."""
    try:
        import matplotlib  # noqa: F401  (raises if missing, also when sys.modules['matplotlib'] is None)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise PlotUnavailable(f"{INSTALL_HINT} [{exc}]") from None
    return Figure, FigureCanvasAgg


# ----------------------------------------------------------------------------------------------
# the common representation

@dataclass
class AgentSeries:
    """One agent's arrays; index [tick] or [tick, axis]. SI units (rad, m, N m, N)."""

    id: int
    tick: np.ndarray  # (T,) int64, t = tick * dt
    t: np.ndarray  # (T,) s
    q: np.ndarray  # (T, n) joint positions
    y: np.ndarray  # (T, m) the law's output: q (joint space) or x (task space)
    e: np.ndarray  # (T, m)
    tau: np.ndarray  # (T, n)
    ef: np.ndarray | None = None
    force: np.ndarray | None = None  # (T, m) robust task-space law
    theta_hat: np.ndarray | None = None  # (T, P)
    b_hat: np.ndarray | None = None  # (T, m)


@dataclass
class RunData:
    """One run (all its agents) of one scenario."""

    scenario: object  # elsync_rt.config.Scenario
    agents: list[AgentSeries]
    source: str = ""
    label: str | None = None
    links: list[tuple[int, int]] = field(default_factory=list)  # (sender id, receiver id), agents present

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def sync(self) -> bool:
        return bool(self.scenario.sync)

    @property
    def task(self) -> bool:
        return bool(self.scenario.task_space)

    @property
    def law(self) -> str:
        return self.scenario.law

    @property
    def spec(self):
        return registry.get(self.scenario.law)

    def agent(self, aid: int) -> AgentSeries:
        for a in self.agents:
            if a.id == aid:
                return a
        raise KeyError(aid)

    def title(self) -> str:
        return self.label or (SYNC_ON_TITLE if self.sync else SYNC_OFF_TITLE)


def _links_present(scen, ids) -> list[tuple[int, int]]:
    have = set(ids)
    return [(l.sender, l.receiver) for l in scen.links if l.sender in have and l.receiver in have]


def from_result(result, *, label: str | None = None) -> RunData:
    """A :class:`RunData` straight from a simulator result (no log)."""
    scen = result.scenario
    ticks = np.arange(len(result.t), dtype=np.int64)
    agents = []
    for i, a in enumerate(scen.agents):
        agents.append(AgentSeries(
            id=a.id, tick=ticks, t=result.t, q=result.q[i],
            y=result.x[i] if result.x is not None else result.q[i], e=result.e[i], tau=result.tau[i],
            ef=result.ef[i],
            force=None if result.force is None else result.force[i],
            theta_hat=None if result.theta_hat is None else result.theta_hat[i],
            b_hat=None if result.b_hat is None else result.b_hat[i]))
    return RunData(scen, agents, source="simulation", label=label,
                   links=_links_present(scen, [a.id for a in scen.agents]))


def _scenario_of(cfg: dict | None, path: str):
    from ..config import ConfigError, parse_logged

    try:
        return parse_logged(cfg, path)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None


def _log_units(path: str) -> tuple[object, str, list[AgentSeries]]:
    """(scenario, source kind, agents) of one log file."""
    from ..log.reader import LogReadError, read_log

    try:
        log = read_log(path)
    except (OSError, LogReadError) as exc:
        raise ValueError(f"{path}: cannot read the log: {exc}") from None
    scen = _scenario_of(log.config, path)
    kind = str((log.config.get("_source") or {}).get("kind", "?"))
    dt = scen.dt
    agents = []
    for aid in log.state_agent_ids():
        topic = f"/agent/{aid}/state"
        st = log.topics[topic]
        if not len(st):
            continue
        tick = np.rint(np.asarray(st.log_time_ns, dtype=np.int64) / (dt * 1e9)).astype(np.int64)
        first = st.messages[0]

        def col(name, required=False):
            if name not in first:
                if required:
                    raise ValueError(f"{path}: {topic} has no field {name!r}")
                return None
            v = st.field(name)[1]
            if len(v) != len(tick):
                raise ValueError(f"{path}: {topic}: field {name!r} is missing from some messages")
            return v

        q = col("q", True)
        x = col("x")
        agents.append(AgentSeries(
            id=aid, tick=tick, t=tick * dt, q=q, y=x if x is not None else q, e=col("e", True),
            tau=col("tau", True), ef=col("ef"), force=col("force"), theta_hat=col("theta_hat"),
            b_hat=col("b_hat")))
    if not agents:
        raise ValueError(f"{path}: no /agent/<id>/state messages")
    return scen, kind, agents


def from_logs(paths: Sequence[str | Path]) -> list[RunData]:
    """Read logs into runs: per-agent logs of one run are merged.

    Logs belong to the same run when their /config has the same scenario
    name, sync flag and source kind (simulation / live) and their agents do
    not overlap; so a sync-on and a sync-off set of logs give two runs.
    Runs are returned in the order they first appear in ``paths``.
    """
    groups: list[dict] = []
    for p in paths:
        p = str(p)
        scen, kind, agents = _log_units(p)
        key = (scen.name, bool(scen.sync), kind)
        ids = {a.id for a in agents}
        for g in groups:
            if g["key"] == key and not (g["ids"] & ids):
                g["agents"].extend(agents)
                g["ids"] |= ids
                g["paths"].append(p)
                break
        else:
            groups.append(dict(key=key, scen=scen, agents=list(agents), ids=set(ids), paths=[p]))
    runs = []
    for g in groups:
        scen = g["scen"]
        order = {a.id: k for k, a in enumerate(scen.agents)}
        agents = sorted(g["agents"], key=lambda a: (order.get(a.id, 1 << 30), a.id))
        src = g["paths"][0] if len(g["paths"]) == 1 else f"{len(g['paths'])} logs"
        runs.append(RunData(scen, agents, source=src, links=_links_present(scen, [a.id for a in agents])))
    return runs


# ----------------------------------------------------------------------------------------------
# drawing helpers

def _decimate(t: np.ndarray, v: np.ndarray, n: int = MAX_POINTS // 2):
    """Keep the min and max of each of ``n`` buckets (in time order): spikes and envelopes survive."""
    T = len(t)
    if T <= 2 * n + 2:
        return t, v
    b = T // n
    T2 = b * n
    vv = v[:T2].reshape(n, b)
    with np.errstate(invalid="ignore"):
        imin = np.nanargmin(np.where(np.isnan(vv), np.inf, vv), axis=1)
        imax = np.nanargmax(np.where(np.isnan(vv), -np.inf, vv), axis=1)
    base = np.arange(n) * b
    idx = np.stack([np.minimum(imin, imax), np.maximum(imin, imax)], axis=1) + base[:, None]
    idx = np.concatenate([[0], idx.ravel(), np.arange(T2, T)])
    return t[idx], v[idx]


def _space(run: RunData) -> tuple[float, str, list[str]]:
    """(scale from SI, unit, axis names) of the law's output space."""
    if run.task:
        m = run.scenario.error_dim
        return 1e3, "mm", ["x", "y", "z"][:m]
    n = run.scenario.model_info.n_dof
    return DEG, "deg", [f"q{k + 1}" for k in range(n)]


def _param_unit(model: str, name: str) -> str:
    if name.startswith("fd"):
        return "N m s"
    if (model == "touch2" and name == "p4") or (model == "touch3" and name.startswith("g")):
        return "N m"
    return "kg m$^2$"


def _param_symbol(name: str) -> str:
    """p1 -> $\\hat{p}_{1}$, fd2 -> $\\hat{f}_{d2}$, beta3 -> $\\hat{\\beta}_{3}$."""
    import re

    m = re.fullmatch(r"([A-Za-z]+?)(d?)(\d*)", name)
    base, sub_d, idx = m.groups() if m else (name, "", "")
    if base == "f" and sub_d:
        return f"$\\hat{{f}}_{{d{idx}}}$"
    base = base + sub_d
    sym = f"\\{base}" if base in ("beta", "alpha", "gamma", "theta") else base
    return f"$\\hat{{{sym}}}_{{{idx}}}$" if idx else f"$\\hat{{{sym}}}$"


def _desired(run: RunData, t: np.ndarray) -> np.ndarray:
    """q_d or x_d (SI) at ``t``, from the scenario."""
    from ..models.signals import evaluate

    d = run.scenario.desired
    return evaluate(d.offset, d.terms, np.asarray(t, dtype=float))[:, 0, :]


def _time_grid(run: RunData, n: int = 1200) -> np.ndarray:
    return np.linspace(0.0, _t_end(run), n)


def _colors(k: int):
    cycle = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
             "tab:gray", "tab:olive", "tab:cyan"]
    return cycle[k % len(cycle)]


def _agent_color(run: RunData, aid: int) -> str:
    ids = [a.id for a in run.scenario.agents]
    return _colors(ids.index(aid) if aid in ids else aid)


def _t_end(run: RunData) -> float:
    return max((float(a.t[-1]) for a in run.agents if len(a.t)), default=0.0)


def _windows(run: RunData) -> list[tuple[float, float]]:
    """Disturbance pulses inside the run's time range."""
    end = _t_end(run)
    return [(d.start, min(d.stop, end)) for d in run.scenario.disturbances if d.start < end]


def _shade_disturbances(ax, run: RunData) -> None:
    for a, b in _windows(run):
        ax.axvspan(a, b, color="0.85", alpha=0.6, lw=0, zorder=0)


@dataclass
class _Line:
    t: np.ndarray
    v: np.ndarray
    label: str
    color: str | None = None
    style: str = "-"
    width: float = 1.1
    marker: str | None = None


#: the figures' margins (inches): room for the y label and tick labels on the left, the suptitle and the axes'
#: titles on top, the x label and tick labels below; between columns with their own y labels, room for them
MARGIN_LEFT_IN, MARGIN_RIGHT_IN, MARGIN_TOP_IN, MARGIN_BOTTOM_IN = 0.85, 0.2, 0.75, 0.55
GAP_ROWS_IN, GAP_COLUMNS_IN, GAP_COLUMNS_LABELLED_IN = 0.3, 0.3, 0.9


def _fixed_margins(fig, width_in: float, height_in: float, nr: int, nc: int, own_ylabels: bool) -> None:
    """Place the grid of axes with margins fixed in inches, wide enough for these figures' labels (a few
    digits at 8 pt). Matplotlib's constrained layout measures every tick label of every axes at each draw,
    which doubled the time to write a figure (``elsync reproduce`` writes 32)."""
    gap_w = GAP_COLUMNS_LABELLED_IN if own_ylabels else GAP_COLUMNS_IN
    axes_w = (width_in - MARGIN_LEFT_IN - MARGIN_RIGHT_IN - (nc - 1) * gap_w) / nc
    axes_h = (height_in - MARGIN_TOP_IN - MARGIN_BOTTOM_IN - (nr - 1) * GAP_ROWS_IN) / nr
    fig.subplots_adjust(left=MARGIN_LEFT_IN / width_in, right=1 - MARGIN_RIGHT_IN / width_in,
                        bottom=MARGIN_BOTTOM_IN / height_in, top=1 - MARGIN_TOP_IN / height_in,
                        wspace=gap_w / axes_w, hspace=GAP_ROWS_IN / axes_h)


def _figure(runs: list[RunData], rows: list[str], lines_of, title: str, path: Path, *,
            xlabel: str = "time [s]", shade: bool = True, height: float = 2.1, equal: bool = False,
            sharey: bool = True) -> Path:
    """A grid: one row per quantity (``rows`` = y labels), one column per run.

    ``lines_of(run, row_index)`` returns the :class:`_Line` s of one axes.
    """
    Figure, Canvas = _mpl()
    nr, nc = len(rows), len(runs)
    width_in, height_in = 5.6 * nc + 0.6, height * nr + 1.0
    fig = Figure(figsize=(width_in, height_in), dpi=100)
    Canvas(fig)
    axes = fig.subplots(nr, nc, squeeze=False, sharex=not equal, sharey="row" if sharey and nc > 1 else False)
    _fixed_margins(fig, width_in, height_in, nr, nc, own_ylabels=nc > 1 and not (sharey and nc > 1))
    for c, run in enumerate(runs):
        for r, ylabel in enumerate(rows):
            ax = axes[r][c]
            for ln in lines_of(run, r):
                tt, vv = (ln.t, ln.v) if equal else _decimate(ln.t, ln.v)
                ax.plot(tt, vv, ln.style, color=ln.color, lw=ln.width, label=ln.label, marker=ln.marker,
                        ms=5)
            if shade and not equal:
                _shade_disturbances(ax, run)
            ax.grid(True, lw=0.4, alpha=0.6)
            ax.tick_params(labelsize=8)
            if c == 0 or not sharey:
                ax.set_ylabel(ylabel, fontsize=9)
            if r == nr - 1:
                ax.set_xlabel(xlabel, fontsize=9)
            if r == 0:
                ax.set_title(run.title(), fontsize=10)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=7, ncol=3, loc="best", framealpha=0.8)
            if equal:
                ax.set_aspect("equal", adjustable="datalim")
    if shade and not equal and any(_windows(run) for run in runs):
        title += "   (grey: disturbance pulse)"
    fig.suptitle(title, fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


# ----------------------------------------------------------------------------------------------
# the figures

def _fig_positions(runs, out: Path, name: str, caption: str) -> Path:
    scale, unit, axes = _space(runs[0])

    def lines(run, r):
        tg = _time_grid(run)
        out_ = [_Line(a.t, a.y[:, r] * scale, f"robot {a.id}", _agent_color(run, a.id)) for a in run.agents]
        out_.append(_Line(tg, _desired(run, tg)[:, r] * scale, "desired", "k", "--", 1.3))
        return out_

    what = "end-effector positions" if runs[0].task else "link positions"
    sym = "x" if runs[0].task else "q"
    rows = [f"{ax} [{unit}]" if runs[0].task else f"{sym}$_{{{r + 1}}}$ [{unit}]" for r, ax in enumerate(axes)]
    return _figure(runs, rows, lines, f"{caption}: {what}", out / name)


def _fig_path(runs, out: Path, caption: str) -> Path:
    scale, unit, _ = _space(runs[0])

    def lines(run, _r):
        res = []
        for a in run.agents:
            col = _agent_color(run, a.id)
            res.append(_Line(*_decimate_xy(a.y[:, 0] * scale, a.y[:, 1] * scale), f"robot {a.id}", col))
            res.append(_Line(a.y[:1, 0] * scale, a.y[:1, 1] * scale, "_nolegend_", col, "", marker="o"))
        tg = _time_grid(run, 2000)
        xd = _desired(run, tg) * scale
        res.append(_Line(xd[:, 0], xd[:, 1], "desired", "k", "--", 1.3))
        return res

    path = _figure(runs, [f"y [{unit}]"], lines, f"{caption}: end-effector trajectories (x-y plane; o = start)",
                   out / "path.png", xlabel=f"x [{unit}]", equal=True, height=4.6, sharey=False)
    return path


def _decimate_xy(x: np.ndarray, y: np.ndarray, n: int = 4000):
    step = max(1, len(x) // n)
    return x[::step], y[::step]


def _fig_joints(runs, out: Path, caption: str) -> Path:
    n = runs[0].scenario.model_info.n_dof

    def lines(run, r):
        return [_Line(a.t, a.q[:, r] * DEG, f"robot {a.id}", _agent_color(run, a.id)) for a in run.agents]

    return _figure(runs, [f"q$_{{{r + 1}}}$ [deg]" for r in range(n)], lines, f"{caption}: joint positions",
                   out / "joints.png")


def _fig_errors(runs, out: Path, caption: str) -> Path:
    scale, unit, axes = _space(runs[0])

    def lines(run, r):
        return [_Line(a.t, a.e[:, r] * scale, f"robot {a.id}", _agent_color(run, a.id)) for a in run.agents]

    rows = [f"e$_{{{ax}}}$ [{unit}]" if runs[0].task else f"e$_{{{r + 1}}}$ [{unit}]" for r, ax in enumerate(axes)]
    return _figure(runs, rows, lines, f"{caption}: position (tracking) errors", out / "errors.png")


def _sync_pairs(run: RunData):
    """[(receiver id, sender id, t, y_i - y_j)] on the ticks both logged."""
    res = []
    for s, r in run.links:
        ai, aj = run.agent(r), run.agent(s)
        if ai.tick is aj.tick or (len(ai.tick) == len(aj.tick) and np.array_equal(ai.tick, aj.tick)):
            res.append((r, s, ai.t, ai.y - aj.y))
            continue
        _, ii, jj = np.intersect1d(ai.tick, aj.tick, return_indices=True)
        res.append((r, s, ai.t[ii], ai.y[ii] - aj.y[jj]))
    return res


def _fig_sync(runs, out: Path, caption: str) -> Path:
    scale, unit, axes = _space(runs[0])
    cache = {id(run): _sync_pairs(run) for run in runs}

    def lines(run, r):
        return [_Line(t, d[:, r] * scale, f"robot {i} $-$ robot {j}", _agent_color(run, i))
                for i, j, t, d in cache[id(run)]]

    sym = "x" if runs[0].task else "q"
    rows = [f"{sym}$_{{{ax if runs[0].task else r + 1},i}} - {sym}_{{{ax if runs[0].task else r + 1},j}}$ [{unit}]"
            for r, ax in enumerate(axes)]
    return _figure(runs, rows, lines, f"{caption}: position synchronization errors (link j $\\to$ i)",
                   out / "sync_errors.png")


def _fig_theta(runs, out: Path, caption: str) -> Path:
    info = runs[0].scenario.model_info
    names = list(info.param_names)

    def lines(run, r):
        res = []
        for a in run.agents:
            if a.theta_hat is not None:
                res.append(_Line(a.t, a.theta_hat[:, r], f"robot {a.id}", _agent_color(run, a.id)))
        return res

    rows = [f"{_param_symbol(nm)} [{_param_unit(info.name, nm)}]" for nm in names]
    return _figure(runs, rows, lines, f"{caption}: parameter estimates $\\hat{{\\theta}}$", out / "theta_hat.png",
                   height=1.7)


def _fig_bhat(runs, out: Path, caption: str) -> Path:
    _, _, axes = _space(runs[0])
    unit = "N" if runs[0].task else "N m"

    def lines(run, r):
        return [_Line(a.t, a.b_hat[:, r], f"robot {a.id}", _agent_color(run, a.id))
                for a in run.agents if a.b_hat is not None]

    rows = [f"$\\hat{{b}}_{{{ax if runs[0].task else r + 1}}}$ [{unit}]" for r, ax in enumerate(axes)]
    return _figure(runs, rows, lines, f"{caption}: disturbance estimates $\\hat{{b}}$", out / "b_hat.png")


def _fig_control(runs, out: Path, caption: str) -> Path:
    n = runs[0].scenario.model_info.n_dof

    def lines(run, r):
        return [_Line(a.t, a.tau[:, r], f"robot {a.id}", _agent_color(run, a.id)) for a in run.agents]

    return _figure(runs, [f"$\\tau_{{{r + 1}}}$ [N m]" for r in range(n)], lines,
                   f"{caption}: control inputs (joint torque commands)", out / "control.png")


def _fig_force(runs, out: Path, caption: str) -> Path:
    _, _, axes = _space(runs[0])

    def lines(run, r):
        return [_Line(a.t, a.force[:, r], f"robot {a.id}", _agent_color(run, a.id))
                for a in run.agents if a.force is not None]

    what = ("Cartesian force commands F" if runs[0].spec.commands_force
            else "task-space force F of $\\tau = Y\\hat{\\theta} + J^T F$")
    return _figure(runs, [f"F$_{{{ax}}}$ [N]" for ax in axes], lines, f"{caption}: control inputs ({what})",
                   out / "force.png")


def _order(runs: list[RunData]) -> list[RunData]:
    """Sync on first (left column), then sync off; otherwise as given."""
    return sorted(runs, key=lambda r: not r.sync)


def plot_runs(runs: Sequence[RunData], out_dir: str | Path, *, title: str | None = None) -> list[Path]:
    """Draw runs of ONE scenario side by side (one column each); return the PNG paths written.

    Columns are ordered sync on, then sync off (stable otherwise). Figures
    that need a quantity only some runs have (e.g. theta_hat) are drawn when
    every run has it.
    """
    _mpl()
    runs = _order(list(runs))
    if not runs:
        raise ValueError("nothing to plot")
    names = {r.name for r in runs}
    if len(names) > 1:
        raise ValueError(f"plot_runs draws one scenario at a time, got {sorted(names)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    caption = title or runs[0].name
    first = runs[0]
    written = [_fig_positions(runs, out, "positions.png", caption)]
    if first.task:
        if first.scenario.error_dim >= 2:
            written.append(_fig_path(runs, out, caption))
        written.append(_fig_joints(runs, out, caption))
    written.append(_fig_errors(runs, out, caption))
    if any(r.links for r in runs):
        written.append(_fig_sync(runs, out, caption))
    if first.spec.theta_hat_source == "initial" and all(a.theta_hat is not None for r in runs for a in r.agents):
        # a constant best guess (chapter 5) is not an estimate: not drawn
        written.append(_fig_theta(runs, out, caption))
    if all(a.b_hat is not None for r in runs for a in r.agents):
        written.append(_fig_bhat(runs, out, caption))
    written.append(_fig_control(runs, out, caption))
    if all(a.force is not None for r in runs for a in r.agents):
        written.append(_fig_force(runs, out, caption))
    return written


def plot_logs(paths: Sequence[str | Path], out_dir: str | Path, *, labels: Sequence[str] | None = None) -> list[Path]:
    """Write thesis-style PNG figures of one or more logs into ``out_dir``; return their paths.

    ``paths``: a simulation log (every agent) or per-agent live logs, or
    both a sync-on and a sync-off set (drawn side by side, sync on left).
    ``labels``: column titles, one per run in the order the runs first
    appear in ``paths`` (default "with / without synchronization").
    Logs of several scenarios go to ``out_dir/<scenario name>/``.
    Raises :class:`PlotUnavailable` without matplotlib and ``ValueError``
    for a log that cannot be plotted (no /config, no state messages).
    """
    _mpl()
    if not paths:
        raise ValueError("no log given")
    runs = from_logs(paths)
    if labels is not None:
        labels = list(labels)
        if len(labels) != len(runs):
            names = ", ".join(f"{r.name} sync {'on' if r.sync else 'off'}" for r in runs)
            raise ValueError(f"{len(labels)} labels for {len(runs)} runs ({names})")
        for r, lb in zip(runs, labels):
            r.label = lb
    _dedupe_titles(runs)
    by_name: dict[str, list[RunData]] = {}
    for r in runs:
        by_name.setdefault(r.name, []).append(r)
    out = Path(out_dir)
    written: list[Path] = []
    for name, group in by_name.items():
        written += plot_runs(group, out if len(by_name) == 1 else out / name)
    return written


def _dedupe_titles(runs: list[RunData]) -> None:
    """Two unlabelled runs with the same sync flag would get the same title: add their source."""
    seen: dict[tuple, int] = {}
    for r in runs:
        if r.label is None:
            seen[(r.name, r.sync)] = seen.get((r.name, r.sync), 0) + 1
    for r in runs:
        if r.label is None and seen[(r.name, r.sync)] > 1:
            r.label = f"{SYNC_ON_TITLE if r.sync else SYNC_OFF_TITLE} ({Path(r.source).name})"
