"""Chapter 3: adaptive output-feedback synchronization in joint space, law (3.12).

    tau = Y_d th^ - b^ - gamma (k1+1) e_f + gamma k2 e + sync terms

with the velocity-free update laws (3.13) (SPEC, initial values explicit):

    th^(t) = th^(0) + G1 [Y_d' e - Y_d'(0) e(0) - int (dY_d/dw)' e + int Y_d' (e_f + e)]
    b^(t)  = b^(0)  - G2 [e - e(0) + int (e_f + e)]

Integrals: trapezoid rule on the tick samples. The accumulators start at
``-dt/2 f(0)`` so that ``acc + dt/2 f(t_k)`` is the trapezoid integral up to
``t_k`` without a first-tick special case.

State of one agent (all float64, allocated once by the caller):
  xf (n,2) filter [p, r_f]; e0 (n,); ye0 (P,) = Y_d(0)' e(0);
  acc_th (P,), acc_s (n,) accumulators; th0 (P,), b0 (n,) initial estimates.
Outputs: e, ef, rf (n,), th (P,), b (n,), tau (n,).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .. import models
from ..smallmat import matvec, tmatvec
from ..signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import GAMMA, GAMMA_B, K1, K2


@njit(cache=True)
def _desired_regressors(t, kind, des_offset, des_terms):
    des = np.empty((4, des_offset.shape[0]))
    eval_signal(t, des_offset, des_terms, des)
    yd = models.regressor(kind, des[0], des[1], des[2])
    yd_dot = models.regressor_dot(kind, des[0], des[1], des[2], des[3])
    return des, yd, yd_dot


@njit(cache=True)
def adaptive_init(t, q, kind, des_offset, des_terms, gains, dt, xf, e0, ye0, acc_th, acc_s):
    """Set the state at the first tick from the first measured position."""
    des, yd, yd_dot = _desired_regressors(t, kind, des_offset, des_terms)
    n = q.shape[0]
    for a in range(n):
        e0[a] = des[0, a] - q[a]
    filter_init(e0, gains[K1], xf)  # e_f(0) = 0
    ye = tmatvec(yd, e0)
    f_th = ye - tmatvec(yd_dot, e0)  # Y_d'(e_f + e) - dY_d' e at t0, e_f = 0
    for k in range(ye.shape[0]):
        ye0[k] = ye[k]
        acc_th[k] = -0.5 * dt * f_th[k]
    for a in range(n):
        acc_s[a] = -0.5 * dt * e0[a]


@njit(cache=True)
def _adaptive_tau(yd, th, b, e, ef, peer_e, peer_ef, delta, k3, k4, gains, tau):
    sync = np.empty(e.shape[0])
    sync_terms(e, ef, peer_e, peer_ef, delta, k3, k4, gains[K1], sync)
    ydth = matvec(yd, th)
    for a in range(e.shape[0]):
        k = gains[K1, a] + 1.0
        tau[a] = (ydth[a] - b[a] - gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                  + sync[a])


@njit(cache=True)
def adaptive_step(t, q, kind, des_offset, des_terms, peer_e, peer_ef, delta, k3, k4, gains, g_theta,
                  phi, gam, dt, th0, b0, e0, ye0, xf, acc_th, acc_s, e, ef, rf, th, b, tau):
    """One tick of law (3.12) with the velocity-free updates (3.13). Advances the filter."""
    des, yd, yd_dot = _desired_regressors(t, kind, des_offset, des_terms)
    n = q.shape[0]
    for a in range(n):
        e[a] = des[0, a] - q[a]
    filter_output(e, gains[K1], xf, ef, rf)
    s = ef + e
    f_th = tmatvec(yd, s) - tmatvec(yd_dot, e)
    ye = tmatvec(yd, e)
    for k in range(th.shape[0]):
        th[k] = th0[k] + g_theta[k] * (ye[k] - ye0[k] + acc_th[k] + 0.5 * dt * f_th[k])
        acc_th[k] += dt * f_th[k]
    for a in range(n):
        b[a] = b0[a] - gains[GAMMA_B, a] * (e[a] - e0[a] + acc_s[a] + 0.5 * dt * s[a])
        acc_s[a] += dt * s[a]
    _adaptive_tau(yd, th, b, e, ef, peer_e, peer_ef, delta, k3, k4, gains, tau)
    filter_advance(e, phi, gam, xf)


@njit(cache=True)
def adaptive_init_velocity_form(t, q, qdot, kind, des_offset, des_terms, gains, dt, xf, e0, acc_th, acc_s):
    """Initial state for the velocity form (cross-check only: needs the true velocity)."""
    des, yd, yd_dot = _desired_regressors(t, kind, des_offset, des_terms)
    for a in range(q.shape[0]):
        e0[a] = des[0, a] - q[a]
    filter_init(e0, gains[K1], xf)
    eta = des[1] - qdot + e0  # e_f(0) = 0
    f = tmatvec(yd, eta)
    for k in range(f.shape[0]):
        acc_th[k] = -0.5 * dt * f[k]
    for a in range(q.shape[0]):
        acc_s[a] = -0.5 * dt * eta[a]


@njit(cache=True)
def adaptive_step_velocity_form(t, q, qdot, kind, des_offset, des_terms, peer_e, peer_ef, delta, k3, k4,
                                gains, g_theta, phi, gam, dt, th0, b0, xf, acc_th, acc_s, e, ef, rf, th,
                                b, tau):
    """The same law with ``th^' = G1 Y_d' eta``, ``b^' = -G2 eta``, ``eta = e' + e_f + e`` (3.5, 3.14).

    Only a simulator can run this (it needs velocity); it exists to check the
    velocity-free form against it. Same trapezoid rule and filter.
    """
    des, yd, yd_dot = _desired_regressors(t, kind, des_offset, des_terms)
    n = q.shape[0]
    for a in range(n):
        e[a] = des[0, a] - q[a]
    filter_output(e, gains[K1], xf, ef, rf)
    eta = des[1] - qdot + ef + e
    f = tmatvec(yd, eta)
    for k in range(th.shape[0]):
        th[k] = th0[k] + g_theta[k] * (acc_th[k] + 0.5 * dt * f[k])
        acc_th[k] += dt * f[k]
    for a in range(n):
        b[a] = b0[a] - gains[GAMMA_B, a] * (acc_s[a] + 0.5 * dt * eta[a])
        acc_s[a] += dt * eta[a]
    _adaptive_tau(yd, th, b, e, ef, peer_e, peer_ef, delta, k3, k4, gains, tau)
    filter_advance(e, phi, gam, xf)
