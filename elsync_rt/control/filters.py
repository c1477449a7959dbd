"""The velocity-free linear filter of chapters 3-5 and its discretization.

Per axis the filter state is ``x = [p, r_f]``:

    e_f  = p - (k1+1) e                                  (3.2) / (4.2)
    p'   = -(k1+1+alpha) p + ((k1+1)^2 - (k1+1) + alpha (k1+1) + k2) e - c r_f      (3.3) / (4.3)
    r_f' = c (-k_f r_f + e_f)                            (4.4), c = 1 for ch.4/5, 0 for ch.3

so chapter 3's filter (no ``r_f``) is the same system with ``c = 0``.

Integration scheme (documented, used identically live and in the simulator):
exact zero-order-hold discretization at the tick period ``dt``. The measured
error ``e`` is a sample held over the tick, and the filter is linear, so
``x[k+1] = Phi x[k] + Gam e[k]`` with ``Phi = expm(A dt)`` and
``Gam = int_0^dt expm(A s) ds b``, both computed once before the loop. This
is exact for a held input and stable for any gains (``alpha = 100`` and
``k_f = 500`` make Heun or Euler at 1 kHz marginal).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..jit import kernel


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices, setup only)."""
    norm = np.max(np.sum(np.abs(a), axis=1)) if a.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    x = a / (2.0 ** squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ x / k
        result = result + term
        if np.max(np.abs(term)) < 1e-18:
            break
    for _ in range(squarings):
        result = result @ result
    return result


def filter_matrices(k1: np.ndarray, k2: np.ndarray, kf: np.ndarray | None, alpha: float, dt: float):
    """Discrete filter per axis: ``phi`` (n, 2, 2) and ``gam`` (n, 2). ``kf=None``: chapter 3 (no r_f)."""
    n = len(k1)
    phi = np.empty((n, 2, 2))
    gam = np.empty((n, 2))
    for a in range(n):
        k = k1[a] + 1.0
        drive = k * k - k + alpha * k + k2[a]
        c = 0.0 if kf is None else 1.0
        kfa = 0.0 if kf is None else kf[a]
        # augmented [[A, b], [0, 0]] gives Phi and Gam in one exponential
        aug = np.zeros((3, 3))
        aug[0, 0] = -(k + alpha)
        aug[0, 1] = -c
        aug[0, 2] = drive
        aug[1, 0] = c
        aug[1, 1] = -c * kfa
        aug[1, 2] = -c * k
        ex = expm(aug * dt)
        phi[a] = ex[:2, :2]
        gam[a] = ex[:2, 2]
    return phi, gam


@kernel(inline=True)
def filter_init(e0, k1, xf):
    """``p(0) = (k1+1) e(0)`` so that ``e_f(0) = 0``; ``r_f(0) = 0``."""
    for a in range(e0.shape[0]):
        xf[a, 0] = (k1[a] + 1.0) * e0[a]
        xf[a, 1] = 0.0


@kernel(inline=True)
def filter_output(e, k1, xf, ef, rf):
    """``e_f = p - (k1+1) e`` and ``r_f`` from the filter state."""
    for a in range(e.shape[0]):
        ef[a] = xf[a, 0] - (k1[a] + 1.0) * e[a]
        rf[a] = xf[a, 1]


@kernel(inline=True)
def filter_advance(e, phi, gam, xf):
    """One tick of the exact ZOH discretization, in place."""
    for a in range(e.shape[0]):
        p = xf[a, 0]
        r = xf[a, 1]
        xf[a, 0] = phi[a, 0, 0] * p + phi[a, 0, 1] * r + gam[a, 0] * e[a]
        xf[a, 1] = phi[a, 1, 0] * p + phi[a, 1, 1] * r + gam[a, 1] * e[a]


@kernel(inline=True)
def sync_terms(e, ef, peer_e, peer_ef, delta, k3, k4, k1, out):
    """The two synchronization sums of (3.12)/(4.13)/(5.16), into ``out``.

    ``sum_j delta_ij k3_ij (e_i - e_j(t-T)) - (k1+1) sum_j delta_ij k4_ij (e_fi - e_fj(t-T))``;
    row ``l`` of ``peer_e``/``peer_ef``/``k3``/``k4`` is in-link ``l``.
    """
    for a in range(e.shape[0]):
        s3 = 0.0
        s4 = 0.0
        for l in range(peer_e.shape[0]):
            if delta[l] != 0.0:
                s3 += delta[l] * k3[l, a] * (e[a] - peer_e[l, a])
                s4 += delta[l] * k4[l, a] * (ef[a] - peer_ef[l, a])
        out[a] = s3 - (k1[a] + 1.0) * s4


@njit(cache=True)
def _mm3(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True)
def _expm3(a, out, x, term, tmp):
    """``out <- expm(a)`` for a 3x3 matrix: scaling and squaring with a Taylor series, on scratch arrays
    ``x, term, tmp`` (3x3), no allocation (per-tick use)."""
    norm = 0.0
    for i in range(3):
        r = abs(a[i, 0]) + abs(a[i, 1]) + abs(a[i, 2])
        if r > norm:
            norm = r
    squarings = 0
    while norm > 0.5:
        norm *= 0.5
        squarings += 1
    scale = 1.0 / (2.0 ** squarings)
    for i in range(3):
        for j in range(3):
            x[i, j] = a[i, j] * scale
            term[i, j] = 1.0 if i == j else 0.0
            out[i, j] = term[i, j]
    for k in range(1, 20):
        _mm3(term, x, tmp)
        for i in range(3):
            for j in range(3):
                term[i, j] = tmp[i, j] / k
                out[i, j] += term[i, j]
    for _ in range(squarings):
        _mm3(out, out, tmp)
        for i in range(3):
            for j in range(3):
                out[i, j] = tmp[i, j]


@njit(cache=True)
def filter_matrices_into(k1, k2, kf, c, alpha, dt, phi, gam):
    """:func:`filter_matrices` for one period ``dt``, in place and compiled, for a loop whose period varies
    (a device-driven loop: each tick's hold lasts until the next device frame). ``kf`` is ignored when
    ``c`` is 0 (chapter 3)."""
    aug = np.zeros((3, 3))
    ex = np.empty((3, 3))
    x = np.empty((3, 3))
    term = np.empty((3, 3))
    tmp = np.empty((3, 3))
    for a in range(k1.shape[0]):
        k = k1[a] + 1.0
        drive = k * k - k + alpha * k + k2[a]
        kfa = kf[a] if c != 0.0 else 0.0
        aug[0, 0] = -(k + alpha) * dt
        aug[0, 1] = -c * dt
        aug[0, 2] = drive * dt
        aug[1, 0] = c * dt
        aug[1, 1] = -c * kfa * dt
        aug[1, 2] = -c * k * dt
        _expm3(aug, ex, x, term, tmp)
        phi[a, 0, 0] = ex[0, 0]
        phi[a, 0, 1] = ex[0, 1]
        phi[a, 1, 0] = ex[1, 0]
        phi[a, 1, 1] = ex[1, 1]
        gam[a, 0] = ex[0, 2]
        gam[a, 1] = ex[1, 2]
