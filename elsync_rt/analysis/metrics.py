"""Run metrics and the summary table, from arrays (simulated runs, live logs, replays alike).

Tracking error: ``||e_i(t)||``; synchronization error of agent i: the mean
over its in-neighbours j of ``||y_i(t) - y_j(t)||`` (positions at the same
instant, ``y = q`` or ``x``); early spread: the mean over the first 10 s of
the mean per-axis range of positions across agents (smaller when the agents
meet before they reach the trajectory, the thesis's effect of sync).
Displayed in deg (joint space) or mm (task space).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TAIL_S = 5.0
EARLY_S = 10.0


@dataclass(frozen=True)
class AgentMetrics:
    id: int
    rms_tail: float
    max_tail: float
    sync_mean: float
    sync_max_tail: float
    peak_torque: float


@dataclass(frozen=True)
class RunMetrics:
    unit: str
    agents: tuple[AgentMetrics, ...]
    early_spread: float
    final_time: float


def _row_norms(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=1)`` of a (T, m) array, the same sums in the same order, column by column
    (numpy's reduction along a short strided axis is ~10x slower)."""
    acc = x[:, 0] * x[:, 0]
    for k in range(1, x.shape[1]):
        acc += x[:, k] * x[:, k]
    return np.sqrt(acc)


def compute(t: np.ndarray, ids, y: np.ndarray, e: np.ndarray, tau: np.ndarray, links, task: bool) -> RunMetrics:
    """``y``, ``e``: (N, T, m); ``tau``: (N, T, n); ``links``: (sender index, receiver index) pairs."""
    scale, unit = (1e3, "mm") if task else (180.0 / np.pi, "deg")
    tail = t >= t[-1] - TAIL_S
    early = t <= EARLY_S
    out = []
    for i, aid in enumerate(ids):
        en = _row_norms(e[i]) * scale
        peers = [s for s, r in links if r == i]
        if peers:
            sync = np.mean([_row_norms(y[i] - y[s]) for s in peers], axis=0) * scale
            sync_mean, sync_max = float(sync.mean()), float(sync[tail].max())
        else:
            sync_mean = sync_max = float("nan")
        out.append(AgentMetrics(aid, float(np.sqrt(np.mean(en[tail] ** 2))), float(en[tail].max()), sync_mean,
                                sync_max, float(np.abs(tau[i]).max())))
    spread = float(np.mean(y[:, early].max(axis=0) - y[:, early].min(axis=0)) * scale) if len(ids) > 1 else 0.0
    return RunMetrics(unit, tuple(out), spread, float(t[-1]))


def of_result(result) -> RunMetrics:
    """The run metrics of a simulator result (``simulator.SimResult``), as ``elsync sim`` prints them."""
    scen = result.scenario
    index = {a.id: i for i, a in enumerate(scen.agents)}
    y = result.x if result.x is not None else result.q
    links = [(index[l.sender], index[l.receiver]) for l in scen.links]
    return compute(result.t, [a.id for a in scen.agents], y, result.e, result.tau, links, scen.task_space)


def table(m: RunMetrics, title: str = "") -> str:
    u = m.unit
    head = (f"{'agent':>5}  {'rms |e| last 5s':>16}  {'max |e| last 5s':>16}  {'mean sync err':>14}  "
            f"{'max sync last 5s':>16}  {'peak |tau|':>10}")
    units = f"{'':>5}  {u:>16}  {u:>16}  {u:>14}  {u:>16}  {'N m':>10}"
    rows = [f"{a.id:>5}  {a.rms_tail:>16.4f}  {a.max_tail:>16.4f}  {a.sync_mean:>14.4f}  "
            f"{a.sync_max_tail:>16.4f}  {a.peak_torque:>10.4g}" for a in m.agents]
    foot = f"early spread (mean over the first {EARLY_S:g} s of the range across agents): {m.early_spread:.4f} {u}"
    return "\n".join(([title] if title else []) + [head, units] + rows + [foot])
