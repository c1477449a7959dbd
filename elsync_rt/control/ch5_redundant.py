"""Chapter 5: task-space synchronization of redundant arms (n joints > m task axes), law (5.16).

    e = x_d - f(q), filter as chapter 4 in R^m,
    J+ = J' (J J')^-1,  N = I - J+ J,
    vartheta = J+ (e_f + e + x_d') + N g(q)                                   (5.9)
    tau = Y th^ + J' (-gamma (k1+1) e_f + gamma k2 e + Gamma ||Y||^2 (e_f + e) + sync terms)

with ``th^`` constant best-guess parameters and, by (5.15),

    Y th = C(q, vartheta) vartheta + F_d vartheta + G + M (J+ a_ref + w)
    a_ref = -(alpha+1) e_f + (k2-1) e - r_f + x_d''
    w = (D_v J+)(e_f + e + x_d') + (D_v N) g + N (D_v g),  v = vartheta

(``W(q) vartheta = M w``, the SPEC's repair of (5.13)). That is the model's
regressor evaluated at ``(q, vartheta, J+ a_ref + w)``, so ``Y`` comes from
``models.regressor`` and ``||Y||`` is its Frobenius norm.

Sub-task (5.29) generalised: ``g(q) = -(w_g . q) v_g`` with
``subtask[0] = w_g`` and ``subtask[1] = v_g`` (the thesis: w_g = [0.5, -1, 1],
v_g = 2 [1, -1, 1]); zeros switch it off.

The kernels follow ``control.law``: ``y = q`` (n,) in rad; state ``xf, e0``;
outputs ``x, e, ef, rf`` (m,), ``force`` (m,, N) the bracket applied
through ``J'``, ``theta_hat`` (the constant best guess) and the command ``tau``.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .. import models
from ..models.smallmat import inv_small, matmul, matvec, tmatvec
from ..models.signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import GAMMA, GAMMA_Y, K1, K2
from .law import TASK, TORQUE, Equation, LawSpec


@njit(cache=True)
def init(t, y, h, p, s):
    """First tick from ``y = q`` (rad): ``e(0) = x_d(0) - f(q(0))`` and the filter.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        Unused (no quadrature in this law).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Set in place.
    """
    des = np.empty((4, p.des_offset.shape[0]))
    eval_signal(t, p.des_offset, p.des_terms, des)
    x = models.fk(p.kind, y, p.geometry)
    for a in range(x.shape[0]):
        s.e0[a] = des[0, a] - x[a]
    filter_init(s.e0, p.gains[K1], s.xf)


@njit(cache=True)
def redundant_regressor(q, kind, geo, des, e, ef, rf, gains, alpha, subtask):
    """``Y`` of (5.15)-(5.16) at the current state, with vartheta of (5.9) and the sub-task (5.29); (Y, J).

    ``g(q) = -(w_g . q) v_g`` is the sub-task (5.29) with ``subtask = [w_g, v_g]``.
    """
    m = e.shape[0]
    n = q.shape[0]
    jac = models.jacobian(kind, q, geo)
    a_inv = inv_small(matmul(jac, jac.T))
    jp = matmul(jac.T, a_inv)
    null = np.eye(n) - matmul(jp, jac)
    wq = 0.0
    for j in range(n):
        wq += subtask[0, j] * q[j]
    g = -wq * subtask[1]
    v0 = np.empty(m)
    a_ref = np.empty(m)
    for a in range(m):
        v0[a] = ef[a] + e[a] + des[1, a]
        a_ref[a] = -(alpha + 1.0) * ef[a] + (gains[K2, a] - 1.0) * e[a] - rf[a] + des[2, a]
    vth = matvec(jp, v0) + matvec(null, g)
    djac = models.jacobian_dir(kind, q, vth, geo)
    djp = matmul(djac.T, a_inv) - matmul(matmul(jp, matmul(djac, jac.T) + matmul(jac, djac.T)), a_inv)
    dnull = -(matmul(djp, jac) + matmul(jp, djac))
    wv = 0.0
    for j in range(n):
        wv += subtask[0, j] * vth[j]
    dg = -wv * subtask[1]
    w = matvec(djp, v0) + matvec(dnull, g) + matvec(null, dg)
    y = models.regressor(kind, q, vth, matvec(jp, a_ref) + w)
    return y, jac


@njit(cache=True)
def step(t, y, h, peers, p, s, o):
    """One tick of law (5.16) from ``y = q``: ``tau = Y th^ + J' force``. Advances the filter.

    Parameters
    ----------
    t : float
        Experiment time (s).
    y : (n,) float
        Joint angles ``q`` (rad).
    h : float
        Unused (no quadrature in this law).
    peers : PeerInputs
        The in-neighbours' delayed ``e_j``, ``e_fj`` (n_in, m), ``delta`` (n_in,), ``k3``, ``k4`` (n_in, m).
    p : LawParams
        The agent's constants (``control.law``).
    s : LawState
        Advanced in place (filter, accumulators).
    o : LawOutput
        Written: ``x, e, ef, rf`` (m,), ``force`` (m,, N) the bracket, ``theta_hat`` (P,) the constant guess and ``tau`` (n,, N m).
    """
    des = np.empty((4, p.des_offset.shape[0]))
    eval_signal(t, p.des_offset, p.des_terms, des)
    q, gains = y, p.gains
    xm = models.fk(p.kind, q, p.geometry)
    m = xm.shape[0]
    e, ef, rf, force = o.e, o.ef, o.rf, o.force
    for a in range(m):
        o.x[a] = xm[a]
        e[a] = des[0, a] - xm[a]
    filter_output(e, gains[K1], s.xf, ef, rf)
    yr, jac = redundant_regressor(q, p.kind, p.geometry, des, e, ef, rf, gains, p.alpha, p.subtask)
    norm2 = 0.0
    for i in range(yr.shape[0]):
        for k in range(yr.shape[1]):
            norm2 += yr[i, k] * yr[i, k]
    sync = np.empty(m)
    sync_terms(e, ef, peers.e, peers.ef, peers.delta, peers.k3, peers.k4, gains[K1], sync)
    for a in range(m):
        k = gains[K1, a] + 1.0
        force[a] = (-gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                    + gains[GAMMA_Y, a] * norm2 * (ef[a] + e[a]) + sync[a])
    ytheta = matvec(yr, p.theta_hat0)
    jtf = tmatvec(jac, force)
    for j in range(q.shape[0]):
        o.tau[j] = ytheta[j] + jtf[j]
    for j in range(p.theta_hat0.shape[0]):
        o.theta_hat[j] = p.theta_hat0[j]  # constant: logged as the estimate it is
    filter_advance(e, p.phi, p.gam, s.xf)


_ME = "elsync_rt.control.ch5_redundant"
SPEC = LawSpec(
    name="redundant", law_id=4, chapter="5", space=TASK, measures="q", command=TORQUE, init=init, step=step,
    summary="task-space synchronization of redundant arms: law (5.16), constant best-guess parameters",
    gains=("k1", "k2", "kf", "gamma", "gamma_y", "k3", "k4"), estimates=("theta_hat",),
    theta_hat_source="best_guess", subtask=True, needs_redundancy=True, theorem="Theorem 5.1",
    unchecked_conditions=("k1 lower bound", "gamma equality", "k2 equality", "k_f equality",
                          "k6, k7, k8 inequalities"),
    equations=(Equation("(5.9)", "reference velocity vartheta = J+ (e_f + e + x_d') + N g(q)",
                        f"{_ME}:redundant_regressor"),
               Equation("(5.15)", "regressor Y th = C vartheta + F vartheta + G + M (J+ a_ref + w)",
                        f"{_ME}:redundant_regressor"),
               Equation("(5.16)", "control law tau = Y th^ + J' (... + Gamma ||Y||^2 (e_f + e) + sync terms)",
                        f"{_ME}:step"),
               Equation("(5.29)", "sub-task g(q) = -(w_g . q) v_g in the null space", f"{_ME}:redundant_regressor")),
)
