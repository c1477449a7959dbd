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

State of one agent: xf (m,2), e0 (m,) (kept for the log), th_hat (P,).
Outputs: x, e, ef, rf (m,), force (m,) the bracket applied through J', tau (n,).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .. import models
from ..smallmat import inv_small, matmul, matvec, tmatvec
from ..signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import GAMMA, GAMMA_Y, K1, K2


@njit(cache=True)
def redundant_init(t, q, kind, geo, des_offset, des_terms, gains, xf, e0):
    des = np.empty((4, des_offset.shape[0]))
    eval_signal(t, des_offset, des_terms, des)
    x = models.fk(kind, q, geo)
    for a in range(x.shape[0]):
        e0[a] = des[0, a] - x[a]
    filter_init(e0, gains[K1], xf)


@njit(cache=True)
def redundant_regressor(q, kind, geo, des, e, ef, rf, gains, alpha, subtask):
    """``Y`` of (5.15)-(5.16) at the current state; returns (Y, J)."""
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
def redundant_step(t, q, kind, geo, des_offset, des_terms, peer_e, peer_ef, delta, k3, k4, gains, alpha,
                   subtask, th_hat, phi, gam, xf, x, e, ef, rf, force, tau):
    """One tick of law (5.16). Advances the filter."""
    des = np.empty((4, des_offset.shape[0]))
    eval_signal(t, des_offset, des_terms, des)
    xm = models.fk(kind, q, geo)
    m = xm.shape[0]
    for a in range(m):
        x[a] = xm[a]
        e[a] = des[0, a] - xm[a]
    filter_output(e, gains[K1], xf, ef, rf)
    y, jac = redundant_regressor(q, kind, geo, des, e, ef, rf, gains, alpha, subtask)
    norm2 = 0.0
    for i in range(y.shape[0]):
        for k in range(y.shape[1]):
            norm2 += y[i, k] * y[i, k]
    sync = np.empty(m)
    sync_terms(e, ef, peer_e, peer_ef, delta, k3, k4, gains[K1], sync)
    for a in range(m):
        k = gains[K1, a] + 1.0
        force[a] = (-gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                    + gains[GAMMA_Y, a] * norm2 * (ef[a] + e[a]) + sync[a])
    ytheta = matvec(y, th_hat)
    jtf = tmatvec(jac, force)
    for j in range(q.shape[0]):
        tau[j] = ytheta[j] + jtf[j]
    filter_advance(e, phi, gam, xf)
