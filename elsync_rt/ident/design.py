"""Excitation design: a periodic Fourier trajectory whose stacked regressor is well conditioned.

Pure math (numpy, scipy.optimize); no device, no clock, no I/O.

The trajectory of joint ``i`` (Swevers, Ganseman, Tukel, De Schutter and Van Brussel, "Optimal
robot excitation and identification", IEEE T-RA 13(5), 1997) is a finite Fourier series of base
frequency ``w = 2 pi / period`` with ``L`` harmonics:

    q_i(t)   = o_i + sum_l ( a_il / (w l) sin(w l t) - b_il / (w l) cos(w l t) )
    q_i'(t)  =       sum_l ( a_il cos(w l t) + b_il sin(w l t) )
    q_i''(t) =       sum_l w l ( -a_il sin(w l t) + b_il cos(w l t) )

The coefficients ``a, b`` and the offsets ``o`` minimize the condition number of the stacked
regressor ``W = [Y(q(t_k), q'(t_k), q''(t_k))]_k`` over one period, in the scaling

    W_s = diag(1 / tau_max) W diag(theta_nominal)

(each row divided by its joint's torque limit, each column multiplied by the parameter's nominal
value, so that a column is that parameter's share of the torque in units of the limit and the
condition number bounds the *relative* error of every parameter alike). The constraints, at every
sample of the period: the coordinates the joint ranges bound (touch3: ``q1, q2, q3 - q2``) at least
``margin`` inside their stops, ``|q_i'| <= qd_max_i`` and the nominal model's torque
``|Y theta_nominal| <= torque_fraction * tau_max`` (the rest is left to the feedback loop).
``scipy.optimize.minimize`` (SLSQP, a few seeded starts) solves it.

:func:`condition_number` is the same figure for any recorded or designed motion, so the design,
the naive single-sine comparison (:func:`single_sine`) and ``elsync identify``'s check of a log
report one number.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numba

from .. import models
from ..models import touch3

__all__ = ["Bounds", "Fourier", "Design", "model_bounds", "design", "single_sine", "condition_number",
           "stack_regressor", "scaled_regressor"]


@dataclass(frozen=True)
class Bounds:
    """What an excitation must respect: ``range_lo <= limit_map @ q <= range_hi`` (rad), ``|q'| <= qd_max``
    (rad/s), ``|tau| <= tau_max`` (N m)."""

    range_lo: np.ndarray
    range_hi: np.ndarray
    limit_map: np.ndarray
    range_names: tuple
    qd_max: np.ndarray
    tau_max: np.ndarray

    def coords(self, q: np.ndarray) -> np.ndarray:
        """The bounded coordinates of postures ``q`` (..., n)."""
        return np.asarray(q) @ self.limit_map.T

    def margins(self, q: np.ndarray) -> np.ndarray:
        """Signed distance of each bounded coordinate to its nearer stop (..., m); < 0 outside."""
        c = self.coords(q)
        return np.minimum(c - self.range_lo, self.range_hi - c)

    def posture(self, c: np.ndarray) -> np.ndarray:
        """The posture whose bounded coordinates are ``c`` (the map is square and invertible)."""
        return np.linalg.solve(self.limit_map, np.asarray(c, dtype=float))


#: sharpness of the design's smooth minimum over the samples (per unit of each constraint's scale)
SHARP = 200.0
#: joint ranges of the models that document none (the thesis's planar arms): the project's assumption
PLANAR_RANGE_RAD = 1.5
#: joint speed limits (rad/s) of the excitation: the project's choice, well below what a Touch reports as a
#: velocity error, and slow enough for a 1 kHz loop to track
TOUCH_QD_MAX = 2.5
PLANAR_QD_MAX = 2.0


def model_bounds(model: str, tau_max=None, qd_max=None) -> Bounds:
    """The joint ranges, speed and torque limits of ``model``'s excitation (``tau_max`` per joint: the device's
    command limits; default the Touch's per-joint clamp for the Touch models, 20 N m for the planar arms)."""
    info = models.MODELS[model]
    n = info.n_dof
    if model == "touch3":
        lo = np.array([r[0] for r in touch3.JOINT_RANGES])
        hi = np.array([r[1] for r in touch3.JOINT_RANGES])
        lmap = np.array(touch3.LIMIT_MAP, dtype=float)
        names = touch3.JOINT_RANGE_NAMES
    elif model == "touch2":
        lo = np.array([r[0] for r in touch3.JOINT_RANGES[:2]])
        hi = np.array([r[1] for r in touch3.JOINT_RANGES[:2]])
        lmap = np.eye(2)
        names = touch3.JOINT_RANGE_NAMES[:2]
    else:
        lo, hi = np.full(n, -PLANAR_RANGE_RAD), np.full(n, PLANAR_RANGE_RAD)
        lmap = np.eye(n)
        names = tuple(f"q{i + 1}" for i in range(n))
    touch = model in ("touch2", "touch3")
    if tau_max is None:
        from devices.touchspec import TOUCH_EXAMPLE_TORQUE_CLAMP_NM
        tau_max = TOUCH_EXAMPLE_TORQUE_CLAMP_NM[:n] if touch else (20.0,) * n
    if qd_max is None:
        qd_max = (TOUCH_QD_MAX if touch else PLANAR_QD_MAX,) * n
    return Bounds(lo, hi, lmap, tuple(names), _vec(qd_max, n), _vec(tau_max, n))


def _vec(v, n) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    return np.full(n, float(a[0])) if a.size == 1 else a[:n].copy()


@dataclass(frozen=True)
class Fourier:
    """A periodic joint trajectory (module docstring): ``offset`` (n,), ``a``, ``b`` (n, L), ``period`` (s)."""

    period: float
    offset: np.ndarray
    a: np.ndarray
    b: np.ndarray

    @property
    def n(self) -> int:
        return self.offset.size

    @property
    def harmonics(self) -> int:
        return self.a.shape[1]

    def __post_init__(self):
        # the coefficient matrices of q, q', q'' on [sin, cos] of the harmonics, (2L, n) each: eval is three
        # products (excite evaluates it every tick, in a Python loop at 1 kHz)
        wl = 2.0 * math.pi / self.period * np.arange(1, self.harmonics + 1)   # (L,) rad/s
        object.__setattr__(self, "_wl", wl)
        object.__setattr__(self, "_coef", tuple(np.ascontiguousarray(m) for m in (
            np.vstack([(self.a / wl).T, -(self.b / wl).T]),
            np.vstack([self.b.T, self.a.T]),
            np.vstack([-(self.a * wl).T, (self.b * wl).T]))))

    def eval(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, q', q'' at times ``t`` (scalar or (T,)): each (T, n) (or (n,) for a scalar)."""
        phase = np.multiply.outer(np.asarray(t, dtype=float), self._wl)    # (L,) or (T, L)
        sc = np.concatenate([np.sin(phase), np.cos(phase)], axis=-1)      # (2L,) or (T, 2L)
        cq, cqd, cqdd = self._coef
        return self.offset + sc @ cq, sc @ cqd, sc @ cqdd

    def to_dict(self) -> dict:
        return {"period": self.period, "offset": self.offset.tolist(), "a": self.a.tolist(), "b": self.b.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Fourier":
        return cls(float(d["period"]), np.asarray(d["offset"], float), np.asarray(d["a"], float),
                   np.asarray(d["b"], float))


@dataclass(frozen=True)
class Design:
    """An optimized excitation and what it promises (nominal model)."""

    model: str
    traj: Fourier
    cond: float                   # condition number of the scaled stacked regressor over one period
    peak_tau: np.ndarray          # max |Y theta_nominal| per joint over the period (N m)
    peak_qd: np.ndarray           # max |q'| per joint (rad/s)
    min_margin: np.ndarray        # smallest distance to each range's stops (rad)
    theta_nominal: np.ndarray
    bounds: Bounds
    iterations: int = 0
    notes: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The design as plain data (the log's ``info`` event, the CLI's printout)."""
        return {"model": self.model, "trajectory": self.traj.to_dict(), "condition_number": self.cond,
                "predicted_peak_torque": self.peak_tau.tolist(), "torque_limit": self.bounds.tau_max.tolist(),
                "peak_speed": self.peak_qd.tolist(), "min_range_margin": self.min_margin.tolist(),
                "range_names": list(self.bounds.range_names), "theta_nominal": self.theta_nominal.tolist(),
                **self.notes}


@numba.njit(cache=True)
def stack_regressor(kind, Q, QD, QDD):
    """The stacked regressor ``[Y(q_k, q_k', q_k'')]_k``, (T * n, P): rows ``k * n + i`` are sample k, joint i."""
    T, n = Q.shape
    P = models.regressor(kind, Q[0], QD[0], QDD[0]).shape[1]
    W = np.empty((T * n, P))
    Y = np.empty((n, P))
    for k in range(T):
        models.regressor_into(kind, Q[k], QD[k], QDD[k], Y)
        W[k * n:(k + 1) * n, :] = Y
    return W


def scaled_regressor(W: np.ndarray, n: int, tau_max: np.ndarray, theta_nominal: np.ndarray) -> np.ndarray:
    """``diag(1 / tau_max) W diag(theta_nominal)`` (rows of joint i divided by tau_max_i)."""
    row = np.tile(1.0 / np.asarray(tau_max, float), W.shape[0] // n)
    col = np.where(np.abs(theta_nominal) > 0, np.abs(theta_nominal), 1.0)
    return W * row[:, None] * col[None, :]


def condition_number(model: str, q, qd, qdd, tau_max, theta_nominal) -> float:
    """The condition number (2-norm) of the scaled stacked regressor of a motion (module docstring)."""
    kind = models.KIND[model]
    W = stack_regressor(kind, np.ascontiguousarray(q, float), np.ascontiguousarray(qd, float),
                        np.ascontiguousarray(qdd, float))
    s = np.linalg.svd(scaled_regressor(W, np.shape(q)[1], tau_max, theta_nominal), compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def _unpack(x, n, L):
    a = x[:n * L].reshape(n, L)
    b = x[n * L:2 * n * L].reshape(n, L)
    return a, b, x[2 * n * L:]


def design(model: str, theta_nominal=None, *, period: float = 5.0, harmonics: int = 5, bounds: Bounds | None = None,
           margin: float = 0.15, torque_fraction: float = 0.6, samples: int | None = None, starts: int = 2,
           seed: int = 0, maxiter: int = 100, center=None) -> Design:
    """An optimized excitation for ``model`` (module docstring).

    ``theta_nominal``: the parameters the torque constraint and the scaling use (default the model's
    defaults); ``margin`` (rad) inside every joint range; ``torque_fraction`` of the torque limit for the
    nominal model's torque; ``center``: the posture the offsets start from (default the middle of the
    ranges). Raises ValueError if no start gives a trajectory within every constraint.
    """
    from scipy.optimize import minimize

    info = models.MODELS[model]
    kind, n, L = info.kind, info.n_dof, int(harmonics)
    th = np.asarray(info.default_params if theta_nominal is None else theta_nominal, dtype=float)
    bd = bounds or model_bounds(model)
    if not (period > 0 and L >= 1):
        raise ValueError("period must be > 0 and harmonics >= 1")
    if np.any(bd.range_hi - bd.range_lo <= 2 * margin):
        raise ValueError(f"margin {margin} rad leaves no room in the joint ranges")
    N = int(samples or max(64, 24 * L))
    t = np.arange(N) * (period / N)
    w = 2.0 * math.pi / period
    wl = w * np.arange(1, L + 1)
    S, C = np.sin(np.outer(t, wl)), np.cos(np.outer(t, wl))   # (N, L)
    lo, hi = bd.range_lo + margin, bd.range_hi - margin
    span = bd.range_hi - bd.range_lo
    tau_cap = torque_fraction * bd.tau_max
    row = np.tile(1.0 / bd.tau_max, N)
    col = np.where(np.abs(th) > 0, np.abs(th), 1.0)

    def motion(x):
        a, b, o = _unpack(x, n, L)
        q = o + S @ (a / wl).T - C @ (b / wl).T
        qd = C @ a.T + S @ b.T
        qdd = -S @ (a * wl).T + C @ (b * wl).T
        return q, qd, qdd

    cache = {}

    def regress(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            q, qd, qdd = motion(x)
            W = stack_regressor(kind, np.ascontiguousarray(q), np.ascontiguousarray(qd), np.ascontiguousarray(qdd))
            cache[key] = (q, qd, W)
        return cache[key]

    def objective(x):
        _, _, W = regress(x)
        s = np.linalg.svd(W * row[:, None] * col[None, :], compute_uv=False)
        return math.log(s[0] / max(s[-1], 1e-300))

    def exact(x):
        """Every constraint at every sample, scaled (>= 0 inside)."""
        q, qd, W = regress(x)
        c = bd.coords(q)
        tau = (W @ th).reshape(N, n)
        return np.concatenate([((c - lo) / span).ravel(), ((hi - c) / span).ravel(),
                               ((bd.qd_max - qd) / bd.qd_max).ravel(), ((bd.qd_max + qd) / bd.qd_max).ravel(),
                               ((tau_cap - tau) / bd.tau_max).ravel(), ((tau_cap + tau) / bd.tau_max).ravel()])

    def smooth(x):
        """The same as one smooth minimum per constraint and channel (log-sum-exp: a few dozen constraints
        instead of thousands keep SLSQP's subproblem small; it is conservative by at most log(N) / SHARP)."""
        g = exact(x).reshape(-1, N, n if bd.limit_map.shape[0] == n else n)
        z = -SHARP * g
        m = z.max(axis=1, keepdims=True)
        lse = (m[:, 0, :] + np.log(np.exp(z - m).sum(axis=1))) / SHARP
        return -lse.ravel()

    c_mid = 0.5 * (bd.range_lo + bd.range_hi)
    o0 = bd.posture(c_mid) if center is None else np.asarray(center, float)
    rng = np.random.default_rng(seed)
    best = None
    iterations = 0
    for _ in range(max(1, starts)):
        a0 = rng.normal(size=(n, L)) / np.arange(1, L + 1)
        b0 = rng.normal(size=(n, L)) / np.arange(1, L + 1)
        x0 = np.concatenate([a0.ravel(), b0.ravel(), o0])
        # scale the start into the constraints (smaller motion is always feasible around the middle)
        for _shrink in range(40):
            if exact(x0).min() >= 0:
                break
            x0[:2 * n * L] *= 0.7
        res = minimize(objective, x0, method="SLSQP", constraints=[{"type": "ineq", "fun": smooth}],
                       options={"maxiter": maxiter, "ftol": 1e-7})
        iterations += int(res.nit)
        x = res.x
        if exact(x).min() < -1e-6:  # SLSQP may stop outside: fall back on its feasible start
            x = x0 if exact(x0).min() >= 0 else None
        if x is None:
            continue
        f = objective(x)
        if best is None or f < best[0]:
            best = (f, x.copy())
    if best is None:
        raise ValueError(f"no excitation of {model} fits the joint ranges, speed and torque limits")
    a, b, o = _unpack(best[1], n, L)
    traj = Fourier(float(period), o.copy(), a.copy(), b.copy())
    return _describe(model, traj, th, bd, iterations, N)


def _describe(model, traj, th, bd, iterations, N, notes=None) -> Design:
    kind = models.KIND[model]
    n = traj.n
    t = np.arange(N) * (traj.period / N)
    q, qd, qdd = traj.eval(t)
    W = stack_regressor(kind, q, qd, qdd)
    tau = (W @ th).reshape(N, n)
    s = np.linalg.svd(scaled_regressor(W, n, bd.tau_max, th), compute_uv=False)
    return Design(model, traj, float(s[0] / s[-1]), np.abs(tau).max(axis=0), np.abs(qd).max(axis=0),
                  bd.margins(q).min(axis=0), th, bd, iterations, dict(notes or {}))


def single_sine(d: Design, samples: int = 512) -> Design:
    """The naive comparison: every joint ``o_i + A_i sin(w t)`` with the design's offsets and amplitudes
    (half the range each joint covers) and one frequency, the highest at which no joint is faster than
    the design's peak speed."""
    N = samples
    t = np.arange(N) * (d.traj.period / N)
    q, qd, _ = d.traj.eval(t)
    amp = 0.5 * (q.max(axis=0) - q.min(axis=0))
    mid = 0.5 * (q.max(axis=0) + q.min(axis=0))
    w = float(np.min(d.peak_qd / np.maximum(amp, 1e-9)))
    # a period of the sine that is an integer fraction of the design's, so one design period holds whole cycles
    cycles = max(1, int(math.floor(w * d.traj.period / (2 * math.pi))))
    w = 2 * math.pi * cycles / d.traj.period
    L = cycles
    a = np.zeros((d.traj.n, L))
    b = np.zeros((d.traj.n, L))
    a[:, L - 1] = amp * w           # q = mid + A sin(w t): the velocity coefficient of harmonic `cycles`
    traj = Fourier(d.traj.period, mid.copy(), a, b)
    return _describe(d.model, traj, d.theta_nominal, d.bounds, 0, N, {"kind": "single sine",
                                                                      "frequency_hz": w / (2 * math.pi)})
