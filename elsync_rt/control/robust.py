"""Chapter 4: robust, model-free output-feedback synchronization, law (4.13).

    u = -gamma (k1+1) e_f + gamma k2 e + beta tanh(e + k_f r_f) - b^ + sync terms
    b^(t) = b^(0) - Gamma [e - e(0) + int (e_f + e)]          (4.14-4.15, SPEC fix)

The law lives in the error space: joint space (``y = q``, ``u`` a joint
torque) or task space (4.7: ``y = x = f(q)``, ``u`` a Cartesian force that
the caller applies as ``tau = J(q)' u`` or sends to a force-controlled
device). The caller supplies the measured output ``y``.

State of one agent: xf (m,2) filter [p, r_f]; e0 (m,); acc_s (m,); b0 (m,).
Outputs: e, ef, rf, b, u (m,).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..signals import eval_signal
from .filters import filter_advance, filter_init, filter_output, sync_terms
from .gains import BETA, GAMMA, GAMMA_B, K1, K2, KF


@njit(cache=True)
def robust_init(t, y, des_offset, des_terms, gains, dt, xf, e0, acc_s):
    des = np.empty((4, des_offset.shape[0]))
    eval_signal(t, des_offset, des_terms, des)
    for a in range(y.shape[0]):
        e0[a] = des[0, a] - y[a]
        acc_s[a] = -0.5 * dt * e0[a]  # trapezoid start, e_f(0) = 0
    filter_init(e0, gains[K1], xf)


@njit(cache=True)
def robust_step(t, y, des_offset, des_terms, peer_e, peer_ef, delta, k3, k4, gains, phi, gam, dt, b0, e0,
                xf, acc_s, e, ef, rf, b, u):
    """One tick of law (4.13). Advances the filter."""
    des = np.empty((4, des_offset.shape[0]))
    eval_signal(t, des_offset, des_terms, des)
    m = y.shape[0]
    for a in range(m):
        e[a] = des[0, a] - y[a]
    filter_output(e, gains[K1], xf, ef, rf)
    sync = np.empty(m)
    sync_terms(e, ef, peer_e, peer_ef, delta, k3, k4, gains[K1], sync)
    for a in range(m):
        s = ef[a] + e[a]
        b[a] = b0[a] - gains[GAMMA_B, a] * (e[a] - e0[a] + acc_s[a] + 0.5 * dt * s)
        acc_s[a] += dt * s
        k = gains[K1, a] + 1.0
        u[a] = (-gains[GAMMA, a] * k * ef[a] + gains[GAMMA, a] * gains[K2, a] * e[a]
                + gains[BETA, a] * np.tanh(e[a] + gains[KF, a] * rf[a]) - b[a] + sync[a])
    filter_advance(e, phi, gam, xf)
