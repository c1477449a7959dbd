"""Chapter 4: robust, model-free output-feedback synchronization, law (4.13).

    u = -gamma (k1+1) e_f + gamma k2 e + beta tanh(e + k_f r_f) - b^ + sync terms
    b^(t) = b^(0) - Gamma [e - e(0) + int (e_f + e)]          (4.14-4.15, misprint fixed)

The law lives in the error space: joint space (``y = q``, ``u`` a joint
torque) or task space (4.7: ``y = x = f(q)``, ``u`` a Cartesian force that
the caller applies as ``tau = J(q)' u`` or sends to a force-controlled
device). The caller supplies the measured output ``y``.

Two registered laws share the kernel: ``robust`` (joint space, ``u`` into
``o.tau``) and ``robust_task`` (``y = x``, ``u`` into ``o.force``). State
``xf, e0, acc_s``; outputs ``e, ef, rf, b_hat`` and the command.
"""
from __future__ import annotations

import numpy as np

from ..models.signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import BETA, GAMMA, GAMMA_B, K1, K2, KF
from .law import FORCE, JOINT, TASK, TORQUE, Equation, LawSpec

from ..jit import kernel


@kernel(inline=True)
def init(t, y, h, p, s):
    """First tick from ``y`` (q in rad, or x in m): ``e(0)``, the filter and the trapezoid start.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (m,) float
        ``q`` (rad) in joint space, ``x`` (m) in task space.
    h : float
        The nominal tick ``dt`` (s): the first trapezoid weight.
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Set in place.
    """
    des = s.des
    eval_signal(t, p.des_offset, p.des_terms, des)
    for a in range(y.shape[0]):
        s.e0[a] = des[0, a] - y[a]
        s.acc_s[a] = -0.5 * h * s.e0[a]  # trapezoid start, e_f(0) = 0
    filter_init(s.e0, p.gains[K1], s.xf)


@kernel(inline=True)
def desired(t, p, s):
    """The part of a tick that depends on ``t`` and the trajectory only: ``x_d`` (or ``q_d``) and its
    derivatives into ``s.des`` (``LawSpec.desired``)."""
    eval_signal(t, p.des_offset, p.des_terms, s.des)


@kernel(inline=True)
def robust_law(t, y, h, peers, p, s, o, u):
    """One tick of law (4.13) with the update (4.14)-(4.15), the command into ``u`` (m,), after
    ``desired(t, p, s)``. Advances the filter."""
    des = s.des
    m = y.shape[0]
    e, ef, rf, b, gains = o.e, o.ef, o.rf, o.b_hat, p.gains
    for a in range(m):
        e[a] = des[0, a] - y[a]
    filter_output(e, gains[K1], s.xf, ef, rf)
    sync = s.vec[0, :m]
    sync_terms(e, ef, peers.e, peers.ef, peers.delta, peers.k3, peers.k4, gains[K1], sync)
    for a in range(m):
        sa = ef[a] + e[a]
        b[a] = p.b_hat0[a] - gains[GAMMA_B, a] * (e[a] - s.e0[a] + s.acc_s[a] + 0.5 * h * sa)
        s.acc_s[a] += h * sa
        k = gains[K1, a] + 1.0
        u[a] = (-gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                + gains[BETA, a] * np.tanh(e[a] + gains[KF, a] * rf[a]) - b[a] + sync[a])
    filter_advance(e, p.phi, p.gam, s.xf)


@kernel(inline=True)
def step(t, y, h, peers, p, s, o):
    """Law (4.13) in joint space: ``y = q``, the torque into ``o.tau``.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        Interval since the previous tick (s): the quadrature weight.
    peers : PeerInputs
        The in-neighbours' delayed ``e_j``, ``e_fj`` (n_in, m), ``delta`` (n_in,), ``k3``, ``k4`` (n_in, m).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Advanced in place (filter, accumulators).
    o : LawOutput
        Written: ``e, ef, rf, b_hat`` (n,) and the torque ``tau`` (n,, N m).
    """
    desired(t, p, s)
    robust_law(t, y, h, peers, p, s, o, o.tau)


@kernel(inline=True)
def step_given_desired(t, y, h, peers, p, s, o):
    """``step`` after ``desired(t, p, s)``: reads ``s.des``, writes it not."""
    robust_law(t, y, h, peers, p, s, o, o.tau)


@kernel(inline=True)
def step_task(t, y, h, peers, p, s, o):
    """Law (4.13) in task space (4.7): ``y = x = f(q)``, the Cartesian force into ``o.force``.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (m,) float
        Task position ``x = f(q)`` (m).
    h : float
        Interval since the previous tick (s): the quadrature weight.
    peers : PeerInputs
        The in-neighbours' delayed ``e_j``, ``e_fj`` (n_in, m), ``delta`` (n_in,), ``k3``, ``k4`` (n_in, m).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Advanced in place (filter, accumulators).
    o : LawOutput
        Written: ``e, ef, rf, b_hat`` (m,) and the force ``force`` (m,, N).
    """
    desired(t, p, s)
    robust_law(t, y, h, peers, p, s, o, o.force)


@kernel(inline=True)
def step_task_given_desired(t, y, h, peers, p, s, o):
    """``step_task`` after ``desired(t, p, s)``: reads ``s.des``, writes it not."""
    robust_law(t, y, h, peers, p, s, o, o.force)


_ME = "elsync_rt.control.ch4_robust"
_COMMON = dict(chapter="4", gains=("k1", "k2", "kf", "gamma", "beta", "gamma_b", "k3", "k4"), estimates=("b_hat",),
               theorem="Theorem 4.2", init=init, desired=desired, desired_writes=("des",),
               unchecked_conditions=("k1 lower bound", "gamma equality", "k2 equality", "k_f equality",
                                     "k6, k7, k8 inequalities"))
_LAW = (Equation("(4.13)", "robust model-free control law", f"{_ME}:robust_law"),
        Equation("(4.14)-(4.15)", "disturbance estimate b^ (misprint fixed: integrated form, initial value explicit)", f"{_ME}:robust_law"))
SPEC = LawSpec(name="robust", law_id=2, space=JOINT, measures="q", command=TORQUE, step=step,
               step_given_desired=step_given_desired,
               summary="robust model-free output feedback in joint space: law (4.13), update (4.14)-(4.15)",
               equations=_LAW, **_COMMON)
SPEC_TASK = LawSpec(name="robust_task", law_id=3, space=TASK, measures="x", command=FORCE, step=step_task,
                    step_given_desired=step_task_given_desired,
                    summary="law (4.13) in task space (4.7): a Cartesian force from the task position",
                    equations=_LAW + (Equation("(4.7)", "task-space error e = x_d - f(q), force command",
                                               f"{_ME}:step_task"),), **_COMMON)
