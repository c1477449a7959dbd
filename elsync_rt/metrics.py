"""Run metrics and the summary table, from arrays (simulated runs, live logs, replays alike).

Tracking error: ``||e_i(t)||``; synchronization error of agent i: the mean
over its in-neighbours j of ``||y_i(t) - y_j(t)||`` (positions at the same
instant, ``y = q`` or ``x``); early spread: the mean over the first 10 s of
the mean per-axis range of positions across agents (smaller when the agents
meet before they reach the trajectory, the thesis's effect of sync).
Displayed in deg (joint space) or mm (task space).

It imports nothing of the package: the sweep (``sim.sweep``, a row per variant), the
analysis and the CLI all read it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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


def unit(task_space: bool) -> str:
    """The unit the metrics report positions and errors in: mm in task space, deg in joint space."""
    return "mm" if task_space else "deg"


def compute(t: np.ndarray, ids, y: np.ndarray, e: np.ndarray, tau: np.ndarray, links, task: bool) -> RunMetrics:
    """``y``, ``e``: (N, T, m); ``tau``: (N, T, n); ``links``: (sender index, receiver index) pairs."""
    scale = 1e3 if task else 180.0 / np.pi
    n = len(ids)
    senders = np.array([s for s, _ in links], dtype=np.int64).reshape(-1)
    receivers = np.array([r for _, r in links], dtype=np.int64).reshape(-1)
    c = np.ascontiguousarray
    per_agent = np.empty((n, 5))
    spread = _metrics_kernel(c(t, dtype=float), c(y, dtype=float), c(e, dtype=float), c(tau, dtype=float),
                             senders, receivers, scale, TAIL_S, EARLY_S, per_agent)
    out = tuple(AgentMetrics(aid, *(float(v) for v in per_agent[i])) for i, aid in enumerate(ids))
    return RunMetrics(unit(task), out, float(spread) if n > 1 else 0.0, float(t[-1]))


@njit(cache=True, nogil=True)
def _metrics_kernel(t, y, e, tau, senders, receivers, scale, tail_s, early_s, per_agent):
    """``compute``'s numbers in one pass per agent (numpy's took ~12 ms per ch3_sim run, a fifth of a sweep's
    time); returns the early spread, fills ``per_agent[i] = rms_tail, max_tail, sync_mean, sync_max_tail,
    peak_torque``. A NaN anywhere in what a number covers makes it NaN, as numpy's max and mean do."""
    n_ticks, m = y.shape[1], y.shape[2]
    t_tail = t[n_ticks - 1] - tail_s
    for i in range(y.shape[0]):
        sq, n_tail, mx = 0.0, 0, -np.inf
        sync_sum, sync_mx, n_peers = 0.0, -np.inf, 0
        for l in range(receivers.shape[0]):
            if receivers[l] == i:
                n_peers += 1
        for k in range(n_ticks):
            tail = t[k] >= t_tail
            if tail:
                acc = e[i, k, 0] * e[i, k, 0]
                for a in range(1, m):
                    acc += e[i, k, a] * e[i, k, a]
                en = np.sqrt(acc) * scale
                sq += en * en
                n_tail += 1
                mx = _nan_max(mx, en)
            if n_peers:
                sync = 0.0
                for l in range(receivers.shape[0]):
                    if receivers[l] == i:
                        s = senders[l]
                        d = y[i, k, 0] - y[s, k, 0]
                        acc = d * d
                        for a in range(1, m):
                            d = y[i, k, a] - y[s, k, a]
                            acc += d * d
                        sync += np.sqrt(acc)
                sync = sync / n_peers * scale
                sync_sum += sync
                if tail:
                    sync_mx = _nan_max(sync_mx, sync)
        peak = -np.inf
        for k in range(n_ticks):
            for j in range(tau.shape[2]):
                peak = _nan_max(peak, abs(tau[i, k, j]))
        per_agent[i, 0] = np.sqrt(sq / n_tail)
        per_agent[i, 1] = mx
        per_agent[i, 2] = sync_sum / n_ticks if n_peers else np.nan
        per_agent[i, 3] = sync_mx if n_peers else np.nan
        per_agent[i, 4] = peak
    total, count = 0.0, 0
    for k in range(n_ticks):
        if t[k] <= early_s:
            for a in range(m):
                lo, hi = y[0, k, a], y[0, k, a]
                for i in range(1, y.shape[0]):
                    lo = _nan_min(lo, y[i, k, a])
                    hi = _nan_max(hi, y[i, k, a])
                total += hi - lo
                count += 1
    return total / count * scale


@njit(cache=True, inline="always")
def _nan_max(a, b):
    return a if (a != a or a >= b) else b


@njit(cache=True, inline="always")
def _nan_min(a, b):
    return a if (a != a or a <= b) else b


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
