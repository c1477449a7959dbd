"""A variant's figures against the device limits, before any clamp, and its metric row for a trial.

The engine records each agent's command ``tau`` before the device clamp (a joint law's output; for a
force-commanding law ``J(q)' F`` of the force the device was sent) and, with ``record_all``, the law's
force ``F`` before the device's force clamp. From them, per variant:

- ``use_tau``: the largest ``|tau_j| / torque_limit_j`` over agents, ticks and joints with a finite limit;
- ``use_force``: the largest ``|F_a| / force_limit_a`` (force-commanding laws with a force limit);
- ``sustained_n``: on a Touch model (touch2, touch3), the largest sustained tip force over the agents
  (the larger of the 1 s moving and exponential RMS, ``devices.touchspec.sustained_force_n``): of the
  commanded force ``F`` for a force-commanding law, else of the equivalent tip force ``J(q)^-T tau``
  (``touchspec.equivalent_tip_force``, what the Touch driver holds in joint mode). touch2 has no elbow
  angle: the uncommanded elbow hangs (``q3 = max(0, q2 - 0.81)`` rad, the stop on ``q3 - q2``), as
  tools/bench/tune_exp_gains.py takes it.

A ratio above 1 is a command the device would clamp or limit: the trial is infeasible.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from devices.touchspec import (TOUCH_CONTINUOUS_FORCE_N, TOUCH_SUSTAINED_WINDOW_S,  # noqa: F401
                               equivalent_tip_force)

from .keys import metric_row

TOUCH_MODELS = ("touch2", "touch3")


@njit(cache=True, nogil=True)
def _sustained(sq, n, a):
    """sqrt of the largest trailing ``n``-sample mean (zeros before the start) or exponential mean
    (``ms = (1 - a) ms + a x``, from 0) of ``sq``: ``touchspec.sustained_force_n`` on squared magnitudes."""
    run = 0.0
    ms = 0.0
    best = 0.0
    for k in range(sq.size):
        run += sq[k]
        if k >= n:
            run -= sq[k - n]
        ms = (1.0 - a) * ms + a * sq[k]
        m = run / n
        if ms > m:
            m = ms
        if m > best:
            best = m
    return math.sqrt(max(best, 0.0))


def sustained_force(force: np.ndarray, dt: float, window_s: float = TOUCH_SUSTAINED_WINDOW_S) -> float:
    """The sustained force (N) of ``force`` (T, 3): ``touchspec.sustained_force_n``, compiled."""
    f = np.asarray(force, dtype=float)
    sq = np.ascontiguousarray((f * f).sum(axis=1))
    return float(_sustained(sq, max(1, int(round(window_s / dt))), min(1.0, dt / window_s)))


def touch_angles(q: np.ndarray) -> np.ndarray:
    """The Touch's three joint angles (T, 3) of a run's (T, n): touch3's as they are, touch2's with the
    elbow hanging (``q3 = max(0, q2 - 0.81)``)."""
    if q.shape[1] >= 3:
        return q[:, :3]
    from ..models import touch3

    return np.column_stack([q[:, 0], q[:, 1], np.maximum(0.0, q[:, 1] + touch3.JOINT_RANGES[2][0])])


def _ratio(x: np.ndarray, limits: np.ndarray) -> float:
    """max |x| / limit over the axes with a finite limit (nan: no finite limit; inf: a non-finite x)."""
    fin = np.isfinite(limits)
    if not fin.any():
        return math.nan
    if x.size == 0:
        return 0.0
    peak = np.abs(x[:, fin]).max(axis=0)
    if not np.all(np.isfinite(peak)):
        return math.inf
    return float((peak / limits[fin]).max())


def limit_row(result) -> dict:
    """``use_tau``, ``use_force``, ``sustained_n`` of one variant (nan where the scenario has no such
    limit)."""
    scen = result.scenario
    use_tau = use_force = sustained = math.nan
    tau_r, f_r = [], []
    for i, ag in enumerate(scen.agents):
        tau_r.append(_ratio(result.tau[i], np.asarray(ag.device.torque_limit, dtype=float)))
        if result.force is not None and result.force.shape[1] == result.tau.shape[1]:
            f_r.append(_ratio(result.force[i], np.asarray(ag.device.force_limit, dtype=float)))
    if tau_r and not all(math.isnan(v) for v in tau_r):
        use_tau = max(v for v in tau_r if not math.isnan(v))
    if f_r and not all(math.isnan(v) for v in f_r):
        use_force = max(v for v in f_r if not math.isnan(v))
    if scen.model in TOUCH_MODELS and result.tau.shape[1] > 0:
        vals = []
        for i in range(len(scen.agents)):
            if result.force is not None and result.force.shape[1] == result.tau.shape[1]:
                f = result.force[i]
            else:
                f = equivalent_tip_force(touch_angles(result.q[i]), result.tau[i])
            vals.append(sustained_force(f, scen.dt) if np.all(np.isfinite(f)) else math.inf)
        sustained = max(vals)
    return {"use_tau": use_tau, "use_force": use_force, "sustained_n": sustained}


def trial_row(result) -> dict:
    """The sweep's metric row of a variant plus its limit figures: the engine's ``reduce`` of a trial."""
    row = metric_row(result)
    row.update(limit_row(result))
    return row
