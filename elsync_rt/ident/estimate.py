"""Parameter estimation from recorded joint angles and applied torques: pure math (numpy, scipy).

The models are linear in their parameters, ``tau = Y(q, q', q'') theta``, so a recorded motion gives the
overdetermined linear system ``W theta = tau`` (the stacked regressor, :func:`design.stack_regressor`).

Velocities and accelerations: zero-phase filtering offline
----------------------------------------------------------
The devices measure angles only (quantized encoders), so q' and q'' are computed after the run:
``q`` is low-pass filtered forward and backward (``scipy.signal.filtfilt``, a Butterworth filter of
order 4: a known, sharp cut-off above the excitation's highest harmonic, and zero phase, so that q'' is
not delayed against the torque) and then differentiated by central differences (``numpy.gradient``).
The torque goes through the same filter, so both sides of ``W theta = tau`` see the same frequency
response (the usual "parallel filtering" of identification). The first and last ``trim`` seconds of
each log, where the filter has no data on one side, are dropped, and the samples are decimated to
about 20 samples per period of the cut-off (consecutive samples of a filtered signal carry little new
information). Samples within a device event that changed the torque behind the log's back (a Touch's stale command,
warm motors, a force error's ramp, a device fault: the events ``elsync excite`` logs) are left out, with
a margin for the filter. A log whose samples are not evenly spaced (a device's servo rate varies) is first
interpolated onto an even grid.

Torque timing
-------------
A logged torque is the command written after reading that tick's angles; the device holds it until the
next command (zero-order hold), so it acts on average half a tick later (a simulated device) or, on a
Touch, from the next servo frame on, 1.5 frames later. At 1 kHz that is 0.5-1.5 ms, small, but the
torque's derivative then leaks into the velocity's column: uncorrected, a Touch's friction came out
several per cent off. The log records the delay (``torque_delay``) and the torque is shifted back by it
before filtering.

Estimation: weighted least squares with physical consistency
------------------------------------------------------------
1. Ordinary least squares with ``fd_i >= 0`` (``scipy.optimize.lsq_linear``, bounds on the friction
   parameters only); the residual's standard deviation ``sigma_j`` per joint;
2. the same with joint ``j``'s rows divided by ``sigma_j`` (weighted least squares, Gautier's
   weighting), which is the estimate;
3. ``M(q)`` is checked positive definite on a grid over the joint ranges; if it is not, the estimate is
   the least-squares one subject to ``lambda_min(M(q_g)) >= eps`` at every grid posture (SLSQP,
   started from the unconstrained estimate), and the fit says so (``constrained``).

Standard errors are the usual ``sqrt(diag(s^2 (A^T A)^-1))`` of the weighted system: they assume
independent residuals, which filtered samples are not quite, so they are indicative.

The excitation is checked first: the condition number of the scaled stacked regressor
(:func:`design.condition_number`'s scaling) above ``max_cond`` raises :class:`PoorExcitation`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import models
from .design import Bounds, model_bounds, scaled_regressor, stack_regressor

__all__ = ["Segment", "Fit", "PoorExcitation", "derivatives", "identify", "mass_min_eigenvalue", "posture_grid",
           "DEFAULT_CUTOFF_HZ", "DEFAULT_MAX_COND"]

DEFAULT_CUTOFF_HZ = 10.0
#: the worst condition number ``identify`` accepts (an optimized design reaches 2-15 on the shipped models)
DEFAULT_MAX_COND = 100.0
FILTER_ORDER = 4


class PoorExcitation(ValueError):
    """The recorded motion does not determine the parameters (``cond`` is the condition number)."""

    def __init__(self, cond: float, limit: float):
        self.cond, self.limit = cond, limit
        super().__init__(f"the excitation is too poor: condition number {cond:.3g} of the scaled regressor "
                         f"(at most {limit:g} accepted; record one with elsync excite)")


@dataclass(frozen=True)
class Segment:
    """One recorded motion: times (T,) s, joint angles (T, n) rad, applied torques (T, n) N m."""

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    source: str = ""
    tau_delay: float | None = None   # s; None: identify()'s
    exclude: tuple = ()              # (t_begin, t_end) windows in which the logged torque did not act


@dataclass
class Fit:
    model: str
    names: tuple
    theta: np.ndarray
    stderr: np.ndarray
    rms: np.ndarray                 # per joint, training samples (N m)
    rel_error: np.ndarray           # per joint ||tau - Y theta|| / ||tau||, training samples
    rel_error_all: float            # all joints stacked, training samples
    holdout_rel_error: np.ndarray | None
    holdout_rel_error_all: float | None
    holdout_rms: np.ndarray | None
    cond: float
    samples: int
    holdout_samples: int
    sigma: np.ndarray               # residual std per joint of the first pass (the weights' inverse)
    mass_pd: bool                   # M(q) positive definite on the grid (the estimate given)
    min_eig: float                  # smallest eigenvalue of M on the grid (kg m^2)
    unconstrained_min_eig: float    # ... of the unconstrained estimate
    constrained: bool               # the PD constraint was needed
    cutoff_hz: float
    notes: dict = field(default_factory=dict)


def derivatives(t, q, tau, cutoff_hz: float = DEFAULT_CUTOFF_HZ, trim: float | None = None,
                decimate: int | None = None, tau_delay: float = 0.0):
    """Zero-phase filtered ``q``, ``q'``, ``q''`` and ``tau`` (module docstring): ``(t, q, qd, qdd, tau)``.
    ``tau_delay`` (s): how much later than its sample's time a logged torque acts on the plant (module
    docstring, "Torque timing"); the torque is interpolated back by that much."""
    from scipy.signal import butter, filtfilt

    t = np.asarray(t, float)
    q = np.asarray(q, float)
    tau = np.asarray(tau, float)
    if t.size < 16:
        raise ValueError(f"too few samples ({t.size})")
    dts = np.diff(t)
    if not np.all(dts > 0):
        raise ValueError("the sample times are not increasing")
    dt = float(np.median(dts))
    if np.max(np.abs(dts - dt)) > 0.01 * dt:   # uneven: onto an even grid
        tu = t[0] + dt * np.arange(int(math.floor((t[-1] - t[0]) / dt)) + 1)
        q = np.column_stack([np.interp(tu, t, q[:, j]) for j in range(q.shape[1])])
        tau = np.column_stack([np.interp(tu, t, tau[:, j]) for j in range(tau.shape[1])])
        t = tu
    if tau_delay:
        tau = np.column_stack([np.interp(t - tau_delay, t, tau[:, j]) for j in range(tau.shape[1])])
    fs = 1.0 / dt
    fc = min(float(cutoff_hz), 0.4 * fs)
    b, a = butter(FILTER_ORDER, fc, fs=fs)
    qf = filtfilt(b, a, q, axis=0)
    tf = filtfilt(b, a, tau, axis=0)
    qd = np.gradient(qf, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    trim = max(0.2, 5.0 / fc) if trim is None else float(trim)
    k = max(1, int(fs / (20.0 * fc))) if decimate is None else int(decimate)
    keep = np.flatnonzero((t >= t[0] + trim) & (t <= t[-1] - trim))[::k]
    return t[keep], qf[keep], qd[keep], qdd[keep], tf[keep]


def posture_grid(bounds: Bounds, per_axis: int = 7) -> np.ndarray:
    """Postures on an even grid over the joint ranges, (per_axis^m, n)."""
    axes = [np.linspace(lo, hi, per_axis) for lo, hi in zip(bounds.range_lo, bounds.range_hi)]
    C = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    return np.linalg.solve(bounds.limit_map, C.T).T


def mass_min_eigenvalue(model: str, theta, grid: np.ndarray) -> np.ndarray:
    """The smallest eigenvalue of M(q) at each grid posture."""
    kind = models.KIND[model]
    th = np.asarray(theta, float)
    return np.array([np.linalg.eigvalsh(models.mass(kind, np.ascontiguousarray(q), th))[0] for q in grid])


def _rel(err: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.linalg.norm(err, axis=0) / np.maximum(np.linalg.norm(ref, axis=0), 1e-300)


def identify(model: str, segments, *, theta_nominal=None, tau_delay: float = 0.0, bounds: Bounds | None = None, holdout: float = 0.0,
             cutoff_hz: float = DEFAULT_CUTOFF_HZ, max_cond: float = DEFAULT_MAX_COND, grid_per_axis: int = 7) -> Fit:
    """Estimate ``model``'s parameters from ``segments`` (module docstring).

    ``holdout``: the last fraction of every segment (in time) is kept out of the fit and used to report
    the prediction error; ``theta_nominal`` and ``bounds`` give the condition number's scaling (default the
    model's defaults and :func:`design.model_bounds`). Raises :class:`PoorExcitation`, or ValueError for
    segments that do not fit the model.
    """
    from scipy.optimize import lsq_linear, minimize

    info = models.MODELS[model]
    kind, n, P = info.kind, info.n_dof, info.n_params
    th_nom = np.asarray(info.default_params if theta_nominal is None else theta_nominal, float)
    bd = bounds or model_bounds(model)
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout: expected a fraction in [0, 1), got {holdout}")
    fit_parts, hold_parts = [], []
    for seg in segments:
        if seg.q.ndim != 2 or seg.q.shape[1] != n or seg.tau.shape != seg.q.shape:
            raise ValueError(f"{seg.source or 'a log'}: q and tau of shape {seg.q.shape} / {seg.tau.shape} "
                             f"do not fit model {model} ({n} joints)")
        delay = tau_delay if seg.tau_delay is None else seg.tau_delay
        t, q, qd, qdd, tau = derivatives(seg.t, seg.q, seg.tau, cutoff_hz, tau_delay=delay)
        split = t[0] + (1.0 - holdout) * (t[-1] - t[0])
        valid = np.ones(t.size, bool)
        pad = max(0.3, 3.0 / cutoff_hz)   # the filter spreads a torque step over a few of its periods
        for b, e in seg.exclude:
            valid &= ~((t >= b - pad) & (t <= (t[-1] if e is None else e) + pad))
        for part, sel in ((fit_parts, (t <= split) & valid), (hold_parts, (t > split) & valid)):
            if np.any(sel):
                W = stack_regressor(kind, np.ascontiguousarray(q[sel]), np.ascontiguousarray(qd[sel]),
                                    np.ascontiguousarray(qdd[sel]))
                part.append((W, tau[sel].ravel()))
    if not fit_parts:
        raise ValueError("no samples to fit")
    W = np.vstack([w for w, _ in fit_parts])
    y = np.concatenate([v for _, v in fit_parts])
    N = y.size // n
    s = np.linalg.svd(scaled_regressor(W, n, bd.tau_max, th_nom), compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if not cond <= max_cond:
        raise PoorExcitation(cond, max_cond)

    friction = np.array([name.startswith("fd") for name in info.param_names])
    lb = np.where(friction, 0.0, -np.inf)
    ub = np.full(P, np.inf)
    col = np.where(np.abs(th_nom) > 0, np.abs(th_nom), 1.0)   # solve for theta / theta_nominal: well scaled

    def solve(rw):
        A = W * rw[:, None] * col[None, :]
        r = lsq_linear(A, y * rw, bounds=(lb / col, ub), method="bvls", lsmr_tol="auto")
        return r.x * col, A

    th0, _ = solve(np.ones(y.size))
    res0 = (y - W @ th0).reshape(N, n)
    sigma = np.maximum(res0.std(axis=0), 1e-12)
    rw = np.tile(1.0 / sigma, N)
    theta, A = solve(rw)

    grid = posture_grid(bd, grid_per_axis)
    eig0 = mass_min_eigenvalue(model, theta, grid).min()
    constrained = False
    if eig0 <= 0:
        constrained = True
        eps = 1e-3 * float(mass_min_eigenvalue(model, th_nom, grid).min() if
                           mass_min_eigenvalue(model, th_nom, grid).min() > 0 else 1e-9)
        b = y * rw
        x0 = theta / col

        def obj(x):
            r = A @ x - b
            return float(r @ r), 2.0 * (A.T @ r)

        cons = {"type": "ineq", "fun": lambda x: mass_min_eigenvalue(model, x * col, grid) - eps}
        r = minimize(obj, x0, jac=True, method="SLSQP", constraints=[cons],
                     bounds=[(lo / c if np.isfinite(lo) else None, None) for lo, c in zip(lb, col)],
                     options={"maxiter": 200})
        theta = r.x * col
    eig = mass_min_eigenvalue(model, theta, grid).min()

    resid = (y - W @ theta).reshape(N, n)
    Y = y.reshape(N, n)
    # standard errors of the weighted system
    Aw = W * rw[:, None]
    rss = float(np.sum((resid.ravel() * rw) ** 2))
    dof = max(y.size - P, 1)
    try:
        cov = rss / dof * np.linalg.inv(Aw.T @ Aw)
        stderr = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        stderr = np.full(P, math.inf)

    h_rel = h_all = h_rms = None
    h_n = 0
    if hold_parts:
        Wh = np.vstack([w for w, _ in hold_parts])
        yh = np.concatenate([v for _, v in hold_parts])
        h_n = yh.size // n
        eh = (yh - Wh @ theta).reshape(h_n, n)
        Yh = yh.reshape(h_n, n)
        h_rel = _rel(eh, Yh)
        h_all = float(np.linalg.norm(eh) / max(np.linalg.norm(Yh), 1e-300))
        h_rms = np.sqrt(np.mean(eh ** 2, axis=0))
    return Fit(model, tuple(info.param_names), theta, stderr, np.sqrt(np.mean(resid ** 2, axis=0)),
               _rel(resid, Y), float(np.linalg.norm(resid) / max(np.linalg.norm(Y), 1e-300)), h_rel, h_all, h_rms,
               cond, N, h_n, sigma, bool(eig > 0), float(eig), float(eig0), constrained, float(cutoff_hz))
