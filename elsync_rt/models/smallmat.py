"""Small dense matrix helpers for compiled code.

numba lowers ``@`` and ``np.linalg`` to BLAS/LAPACK through scipy, which the
project does not depend on; for the 2x2..3x9 matrices of these laws plain
loops are faster anyway.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..jit import kernel


@njit(cache=True)
def matvec(a, x):
    """``a @ x``."""
    out = np.zeros(a.shape[0])
    matvec_into(a, x, out)
    return out


@kernel
def matvec_into(a, x, out):
    """``out <- a @ x`` (no allocation)."""
    for i in range(a.shape[0]):
        s = 0.0
        for j in range(a.shape[1]):
            s += a[i, j] * x[j]
        out[i] = s


@njit(cache=True)
def tmatvec(a, x):
    """``a.T @ x``."""
    out = np.zeros(a.shape[1])
    tmatvec_into(a, x, out)
    return out


@kernel
def tmatvec_into(a, x, out):
    """``out <- a.T @ x`` (no allocation; the same sums in the same order as ``tmatvec``).

    Each sum is kept in a local: accumulating in ``out`` made the compiler reload and store it per term
    (``out`` may alias ``a`` or ``x``), five times slower for the 2x5 regressors."""
    for j in range(a.shape[1]):
        s = 0.0
        for i in range(a.shape[0]):
            s += a[i, j] * x[i]
        out[j] = s


@njit(cache=True)
def matmul(a, b):
    """``a @ b``."""
    out = np.zeros((a.shape[0], b.shape[1]))
    matmul_into(a, b, out)
    return out


@kernel
def matmul_into(a, b, out):
    """``out <- a @ b`` (no allocation; the same sums in the same order as ``matmul``)."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[k, j]
            out[i, j] = s


@njit(cache=True)
def inv_small(a):
    """Inverse of a 1x1, 2x2 or 3x3 matrix by cofactors; Gauss-Jordan beyond."""
    n = a.shape[0]
    out = np.empty((n, n))
    inv_small_into(a, out, np.empty((n, n)) if n > 3 else np.empty((0, 0)))
    return out


@kernel
def inv_small_into(a, out, work):
    """``inv_small`` into ``out`` (n, n); ``work`` (n, n) is the Gauss-Jordan scratch beyond n = 3 (else unused)."""
    n = a.shape[0]
    if n == 1:
        out[0, 0] = 1.0 / a[0, 0]
    elif n == 2:
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        out[0, 0] = a[1, 1] / det
        out[0, 1] = -a[0, 1] / det
        out[1, 0] = -a[1, 0] / det
        out[1, 1] = a[0, 0] / det
    elif n == 3:
        c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
        c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
        c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
        det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
        out[0, 0] = c00 / det
        out[1, 0] = c01 / det
        out[2, 0] = c02 / det
        out[0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) / det
        out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) / det
        out[2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) / det
        out[0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) / det
        out[1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) / det
        out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) / det
    else:
        w = work
        for i in range(n):
            for j in range(n):
                w[i, j] = a[i, j]
        for i in range(n):
            for j in range(n):
                out[i, j] = 1.0 if i == j else 0.0
        for c in range(n):
            p = c
            for r in range(c + 1, n):
                if abs(w[r, c]) > abs(w[p, c]):
                    p = r
            for j in range(n):
                w[c, j], w[p, j] = w[p, j], w[c, j]
                out[c, j], out[p, j] = out[p, j], out[c, j]
            piv = w[c, c]
            for j in range(n):
                w[c, j] /= piv
                out[c, j] /= piv
            for r in range(n):
                if r != c:
                    f = w[r, c]
                    for j in range(n):
                        w[r, j] -= f * w[c, j]
                        out[r, j] -= f * out[c, j]


@kernel
def copy_head(src, dst):
    """``dst[:] = src[:len(dst)]`` (or ``dst[:len(src)] = src`` when ``src`` is the shorter), no slicing."""
    for i in range(min(src.shape[0], dst.shape[0])):
        dst[i] = src[i]


@kernel
def split_row(buf, m, first, second, row):
    """``first[row] = buf[:m]``, ``second[row] = buf[m:2m]`` (a peer sample into the law's arrays)."""
    for a in range(m):
        first[row, a] = buf[a]
        second[row, a] = buf[m + a]


@kernel
def lerp_into(a, b, frac, out):
    """``out <- a + frac (b - a)`` (small vectors, no allocation)."""
    for i in range(out.shape[0]):
        out[i] = a[i] + frac * (b[i] - a[i])
