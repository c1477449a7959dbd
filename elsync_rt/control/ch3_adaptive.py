"""Chapter 3: adaptive output-feedback synchronization in joint space, law (3.12).

    tau = Y_d th^ - b^ - gamma (k1+1) e_f + gamma k2 e + sync terms

with the velocity-free update laws (3.13) (initial values made explicit, docs/thesis.md):

    th^(t) = th^(0) + G1 [Y_d' e - Y_d'(0) e(0) - int (dY_d/dw)' e + int Y_d' (e_f + e)]
    b^(t)  = b^(0)  - G2 [e - e(0) + int (e_f + e)]

Integrals: trapezoid rule on the tick samples. The accumulators start at
``-dt/2 f(0)`` so that ``acc + dt/2 f(t_k)`` is the trapezoid integral up to
``t_k`` without a first-tick special case.

The kernels follow ``control.law``: ``y = q`` (n,) in rad; state ``xf,
e0, ye0 = Y_d(0)' e(0), acc_th, acc_s``; outputs ``e, ef, rf, theta_hat,
b_hat`` and the command ``tau`` (N m).
"""
from __future__ import annotations


from .. import models
from ..models.smallmat import matvec_into, tmatvec_into
from ..models.signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import GAMMA, GAMMA_B, K1, K2
from .law import JOINT, TORQUE, Equation, LawSpec

from ..jit import kernel


@kernel(inline=True)
def _desired_regressors(t, kind, des_offset, des_terms, s):
    """The desired trajectory at ``t`` into ``s.des``, ``Y_d`` into ``s.reg[0]`` and ``dY_d/dt`` into ``s.reg[1]``."""
    des = s.des
    eval_signal(t, des_offset, des_terms, des)
    models.regressor_into(kind, des[0], des[1], des[2], s.reg[0])
    models.regressor_dot_into(kind, des[0], des[1], des[2], des[3], s.reg[1])


@kernel(inline=True)
def init(t, y, h, p, s):
    """First tick: ``e(0)``, ``p(0) = (k1+1) e(0)`` and the update laws' start, from ``y = q`` (rad).

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        The nominal tick ``dt`` (s): the first trapezoid weight.
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Set in place.
    """
    _desired_regressors(t, p.kind, p.des_offset, p.des_terms, s)
    des, yd, yd_dot = s.des, s.reg[0], s.reg[1]
    n = y.shape[0]
    n_par = s.ye0.shape[0]
    for a in range(n):
        s.e0[a] = des[0, a] - y[a]
    filter_init(s.e0, p.gains[K1], s.xf)  # e_f(0) = 0
    ye, ye_dot = s.vec[0, :n_par], s.vec[1, :n_par]
    tmatvec_into(yd, s.e0, ye)
    tmatvec_into(yd_dot, s.e0, ye_dot)
    for k in range(n_par):
        f_th = ye[k] - ye_dot[k]  # Y_d'(e_f + e) - dY_d' e at t0, e_f = 0
        s.ye0[k] = ye[k]
        s.acc_th[k] = -0.5 * h * f_th
    for a in range(n):
        s.acc_s[a] = -0.5 * h * s.e0[a]


@kernel(inline=True)
def _adaptive_tau(yd, th, b, e, ef, peers, gains, s, tau):
    """The torque of (3.12) into ``tau``; ``s.vec`` rows 2 and 3 are its scratch."""
    n = e.shape[0]
    sync, ydth = s.vec[2, :n], s.vec[3, :n]
    sync_terms(e, ef, peers.e, peers.ef, peers.delta, peers.k3, peers.k4, gains[K1], sync)
    matvec_into(yd, th, ydth)
    for a in range(n):
        k = gains[K1, a] + 1.0
        tau[a] = (ydth[a] - b[a] - gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                  + sync[a])


@kernel(inline=True)
def desired(t, p, s):
    """The part of a tick that depends on ``t`` and the trajectory only: ``q_d`` and its derivatives into
    ``s.des``, ``Y_d`` and ``dY_d/dt`` into ``s.reg`` (``LawSpec.desired``: a simulator computes it once per
    tick for agents that share the trajectory)."""
    _desired_regressors(t, p.kind, p.des_offset, p.des_terms, s)


@kernel(inline=True)
def step(t, y, h, peers, p, s, o):
    """One tick of law (3.12) with the velocity-free update laws (3.13). Advances the filter.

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
        Written: ``e, ef, rf`` (n,), ``theta_hat`` (P,), ``b_hat`` (n,) and the torque ``tau`` (n,, N m).
    """
    desired(t, p, s)
    step_given_desired(t, y, h, peers, p, s, o)


@kernel(inline=True)
def step_given_desired(t, y, h, peers, p, s, o):
    """``step`` after ``desired(t, p, s)``: reads ``s.des`` and ``s.reg``, writes neither."""
    des, yd, yd_dot = s.des, s.reg[0], s.reg[1]
    n = y.shape[0]
    e, th, b = o.e, o.theta_hat, o.b_hat
    n_par = th.shape[0]
    for a in range(n):
        e[a] = des[0, a] - y[a]
    filter_output(e, p.gains[K1], s.xf, o.ef, o.rf)
    sv = s.vec[2, :n]
    for a in range(n):
        sv[a] = o.ef[a] + e[a]
    ysv, ye_dot, ye = s.vec[0, :n_par], s.vec[1, :n_par], s.vec[3, :n_par]
    tmatvec_into(yd, sv, ysv)
    tmatvec_into(yd_dot, e, ye_dot)
    tmatvec_into(yd, e, ye)
    for k in range(n_par):
        f_th = ysv[k] - ye_dot[k]
        th[k] = p.theta_hat0[k] + p.gamma_theta[k] * (ye[k] - s.ye0[k] + s.acc_th[k] + 0.5 * h * f_th)
        s.acc_th[k] += h * f_th
    for a in range(n):
        b[a] = p.b_hat0[a] - p.gains[GAMMA_B, a] * (e[a] - s.e0[a] + s.acc_s[a] + 0.5 * h * sv[a])
        s.acc_s[a] += h * sv[a]
    _adaptive_tau(yd, th, b, e, o.ef, peers, p.gains, s, o.tau)
    filter_advance(e, p.phi, p.gam, s.xf)


@kernel(inline=True)
def init_velocity_form(t, y, h, p, s):
    """Initial state for the velocity form; ``y = [q, q']`` (2n,): a simulator's cross-check only.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (2n,) float
        ``[q, q']`` (rad, rad/s): the true velocity, a simulator's cross-check only.
    h : float
        The nominal tick ``dt`` (s): the first trapezoid weight.
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Set in place.
    """
    n = y.shape[0] // 2
    q, qdot = y[:n], y[n:]
    _desired_regressors(t, p.kind, p.des_offset, p.des_terms, s)
    des, yd = s.des, s.reg[0]
    for a in range(n):
        s.e0[a] = des[0, a] - q[a]
    filter_init(s.e0, p.gains[K1], s.xf)
    eta, f = s.vec[2, :n], s.vec[0, :s.acc_th.shape[0]]
    for a in range(n):
        eta[a] = des[1, a] - qdot[a] + s.e0[a]  # e_f(0) = 0
    tmatvec_into(yd, eta, f)
    for k in range(f.shape[0]):
        s.acc_th[k] = -0.5 * h * f[k]
    for a in range(n):
        s.acc_s[a] = -0.5 * h * eta[a]


@kernel(inline=True)
def step_velocity_form(t, y, h, peers, p, s, o):
    """The same law with ``th^' = G1 Y_d' eta``, ``b^' = -G2 eta``, ``eta = e' + e_f + e`` (3.5, 3.14).

    Only a simulator can run this (``y = [q, q']``: it needs velocity); it
    exists to check the velocity-free form against it. Same trapezoid rule and filter.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (2n,) float
        ``[q, q']`` (rad, rad/s): the true velocity, a simulator's cross-check only.
    h : float
        Interval since the previous tick (s): the quadrature weight.
    peers : PeerInputs
        The in-neighbours' delayed ``e_j``, ``e_fj`` (n_in, m), ``delta`` (n_in,), ``k3``, ``k4`` (n_in, m).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Advanced in place (filter, accumulators).
    o : LawOutput
        Written: ``e, ef, rf`` (n,), ``theta_hat`` (P,), ``b_hat`` (n,) and the torque ``tau`` (n,, N m).
    """
    desired(t, p, s)
    step_velocity_form_given_desired(t, y, h, peers, p, s, o)


@kernel(inline=True)
def step_velocity_form_given_desired(t, y, h, peers, p, s, o):
    """``step_velocity_form`` after ``desired(t, p, s)``: reads ``s.des`` and ``s.reg``, writes neither."""
    n = y.shape[0] // 2
    q, qdot = y[:n], y[n:]
    des, yd = s.des, s.reg[0]
    e, th, b = o.e, o.theta_hat, o.b_hat
    for a in range(n):
        e[a] = des[0, a] - q[a]
    filter_output(e, p.gains[K1], s.xf, o.ef, o.rf)
    eta, f = s.vec[2, :n], s.vec[0, :th.shape[0]]
    for a in range(n):
        eta[a] = des[1, a] - qdot[a] + o.ef[a] + e[a]
    tmatvec_into(yd, eta, f)
    for k in range(th.shape[0]):
        th[k] = p.theta_hat0[k] + p.gamma_theta[k] * (s.acc_th[k] + 0.5 * h * f[k])
        s.acc_th[k] += h * f[k]
    for a in range(n):
        b[a] = p.b_hat0[a] - p.gains[GAMMA_B, a] * (s.acc_s[a] + 0.5 * h * eta[a])
        s.acc_s[a] += h * eta[a]
    _adaptive_tau(yd, th, b, e, o.ef, peers, p.gains, s, o.tau)
    filter_advance(e, p.phi, p.gam, s.xf)


_ME = "elsync_rt.control.ch3_adaptive"
_COMMON = dict(
    chapter="3", space=JOINT, measures="q", command=TORQUE,
    gains=("k1", "k2", "gamma", "gamma_b", "k3", "k4"), param_gains=("gamma_theta",), has_rf=False,
    estimates=("theta_hat", "b_hat"), theta_hat_source="initial", theorem="Theorem 3.1",
    unchecked_conditions=("k1 lower bound", "k2 equality", "gamma equality", "k6, k7 inequalities"),
)
SPEC = LawSpec(
    name="adaptive", law_id=0, init=init, step=step, desired=desired, step_given_desired=step_given_desired,
    desired_writes=("des", "reg"),
    summary="adaptive output feedback in joint space: law (3.12), velocity-free update laws (3.13)",
    equations=(Equation("(3.12)", "adaptive control law tau = Y_d th^ - b^ - ... + sync terms", f"{_ME}:step"),
               Equation("(3.13)", "velocity-free update laws of th^ and b^", f"{_ME}:step"),
               Equation("(3.14)", "velocity form of the update laws (cross-check)", f"{_ME}:step_velocity_form")),
    velocity_form=LawSpec(name="adaptive (velocity form)", law_id=1, init=init_velocity_form,
                          step=step_velocity_form, desired=desired,
                          step_given_desired=step_velocity_form_given_desired, desired_writes=("des", "reg"),
                          summary="law (3.12) with the velocity form (3.14): "
                          "a simulator's cross-check, it needs velocity", **_COMMON),
    **_COMMON)
