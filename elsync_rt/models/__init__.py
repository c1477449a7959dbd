"""Plant models ``M(q) q'' + C(q, q') q' + F_d q' + G(q) = tau`` (SPEC.md "Plant").

One module per model -- ``planar2``, ``touch2``, ``planar3``, ``touch3`` --
each with the same njit-compiled, pure functions (``mass``,
``mass_partials``, ``coriolis``, ``friction``, ``gravity``, ``regressor``,
``regressor_dot`` and, for task-space models, ``fk``, ``jacobian``,
``jacobian_dir``) and constants (``N_DOF``, ``N_PARAMS``, ``PARAM_NAMES``,
``N_TASK``, ``GEOMETRY_NAMES``, ``DEFAULT_PARAMS``, ``DEFAULT_GEOMETRY``).

This package adds

- ``KIND`` / ``MODELS``: the registry (Python level, for configuration);
- njit dispatchers taking the integer ``kind`` first, so compiled control
  code can call any model without closures (closures defeat numba's
  on-disk cache). Kinds without kinematics (``N_TASK == 0``) still compile
  for ``fk`` / ``jacobian`` / ``jacobian_dir``: they return a (0,) / (0, n)
  array. An unknown kind raises ``ValueError``;
- ``forward_dynamics`` (``M qdd = tau - C qd - F_d qd - G``, solved in
  closed form for n <= 3, by Gaussian elimination otherwise: numba's
  ``np.linalg`` needs SciPy, which is not a dependency), ``mass_partials``,
  ``inverse_dynamics`` and the generic ``christoffel_coriolis(dM, qd)``.

Numba caveat: ``cache=True`` on its own invalidates a cached function only
when *its own* source file changes, so the dispatchers here (and control
laws elsewhere) would keep stale copies of an edited model.
``elsync_rt.jit.install()``, run on import of the ``elsync_rt`` package,
makes every cached function in the tree depend on the numba-using sources
it may call (see that module).
"""

from dataclasses import dataclass

import numpy as np
import numba

from . import planar2, touch2, planar3, touch3

__all__ = [
    "KIND", "MODELS", "ModelInfo", "planar2", "touch2", "planar3", "touch3",
    "mass", "mass_partials", "coriolis", "friction", "gravity", "regressor",
    "regressor_dot", "fk", "jacobian", "jacobian_dir", "forward_dynamics",
    "inverse_dynamics", "christoffel_coriolis",
]

KIND = {"planar2": 0, "touch2": 1, "planar3": 2, "touch3": 3}


@dataclass(frozen=True)
class ModelInfo:
    """What configuration code needs to know about one model."""

    name: str
    kind: int
    n_dof: int
    n_params: int
    param_names: tuple
    n_task: int
    geometry_names: tuple
    default_params: tuple
    default_geometry: tuple


_MODULES = {"planar2": planar2, "touch2": touch2, "planar3": planar3, "touch3": touch3}

MODELS = {
    name: ModelInfo(
        name=name,
        kind=KIND[name],
        n_dof=mod.N_DOF,
        n_params=mod.N_PARAMS,
        param_names=tuple(mod.PARAM_NAMES),
        n_task=mod.N_TASK,
        geometry_names=tuple(mod.GEOMETRY_NAMES),
        default_params=tuple(float(v) for v in mod.DEFAULT_PARAMS),
        default_geometry=tuple(float(v) for v in mod.DEFAULT_GEOMETRY),
    )
    for name, mod in _MODULES.items()
}


# --------------------------------------------------------------------------
# dispatchers (kind: 0 planar2, 1 touch2, 2 planar3, 3 touch3)

@numba.njit(cache=True)
def mass(kind, q, th):
    """M(q), (n, n)."""
    if kind == 0:
        return planar2.mass(q, th)
    elif kind == 1:
        return touch2.mass(q, th)
    elif kind == 2:
        return planar3.mass(q, th)
    elif kind == 3:
        return touch3.mass(q, th)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def mass_partials(kind, q, th):
    """dM/dq_k, (n, n, n)."""
    if kind == 0:
        return planar2.mass_partials(q, th)
    elif kind == 1:
        return touch2.mass_partials(q, th)
    elif kind == 2:
        return planar3.mass_partials(q, th)
    elif kind == 3:
        return touch3.mass_partials(q, th)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def coriolis(kind, q, qd, th):
    """C(q, q'), (n, n)."""
    if kind == 0:
        return planar2.coriolis(q, qd, th)
    elif kind == 1:
        return touch2.coriolis(q, qd, th)
    elif kind == 2:
        return planar3.coriolis(q, qd, th)
    elif kind == 3:
        return touch3.coriolis(q, qd, th)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def friction(kind, th):
    """Diagonal of F_d, (n,)."""
    if kind == 0:
        return planar2.friction(th)
    elif kind == 1:
        return touch2.friction(th)
    elif kind == 2:
        return planar3.friction(th)
    elif kind == 3:
        return touch3.friction(th)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def gravity(kind, q, th):
    """G(q), (n,)."""
    if kind == 0:
        return planar2.gravity(q, th)
    elif kind == 1:
        return touch2.gravity(q, th)
    elif kind == 2:
        return planar3.gravity(q, th)
    elif kind == 3:
        return touch3.gravity(q, th)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def regressor(kind, q, qd, qdd):
    """Y(q, q', q''), (n, P)."""
    if kind == 0:
        return planar2.regressor(q, qd, qdd)
    elif kind == 1:
        return touch2.regressor(q, qd, qdd)
    elif kind == 2:
        return planar3.regressor(q, qd, qdd)
    elif kind == 3:
        return touch3.regressor(q, qd, qdd)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def regressor_dot(kind, q, qd, qdd, qddd):
    """d/dt Y along a trajectory, (n, P)."""
    if kind == 0:
        return planar2.regressor_dot(q, qd, qdd, qddd)
    elif kind == 1:
        return touch2.regressor_dot(q, qd, qdd, qddd)
    elif kind == 2:
        return planar3.regressor_dot(q, qd, qdd, qddd)
    elif kind == 3:
        return touch3.regressor_dot(q, qd, qdd, qddd)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def fk(kind, q, geo):
    """Task-space position f(q), (m,); (0,) for joint-space-only models."""
    if kind == 0 or kind == 1:
        return np.zeros(0)
    elif kind == 2:
        return planar3.fk(q, geo)
    elif kind == 3:
        return touch3.fk(q, geo)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def jacobian(kind, q, geo):
    """J(q), (m, n); (0, n) for joint-space-only models."""
    if kind == 0 or kind == 1:
        return np.zeros((0, q.shape[0]))
    elif kind == 2:
        return planar3.jacobian(q, geo)
    elif kind == 3:
        return touch3.jacobian(q, geo)
    raise ValueError("unknown model kind")


@numba.njit(cache=True)
def jacobian_dir(kind, q, v, geo):
    """sum_k dJ/dq_k v_k, (m, n); (0, n) for joint-space-only models."""
    if kind == 0 or kind == 1:
        return np.zeros((0, q.shape[0]))
    elif kind == 2:
        return planar3.jacobian_dir(q, v, geo)
    elif kind == 3:
        return touch3.jacobian_dir(q, v, geo)
    raise ValueError("unknown model kind")


# --------------------------------------------------------------------------
# generic helpers

@numba.njit(cache=True)
def christoffel_coriolis(dM, qd):
    """C from dM/dq (``dM[i]`` = dM/dq_i) by Christoffel symbols of the first kind.

    ``C_kj = sum_i (dM[i][k, j] + dM[j][k, i] - dM[k][i, j]) qd_i / 2``.
    """
    n = qd.shape[0]
    C = np.zeros((n, n))
    for k in range(n):
        for j in range(n):
            acc = 0.0
            for i in range(n):
                acc += (dM[i, k, j] + dM[j, k, i] - dM[k, i, j]) * qd[i]
            C[k, j] = 0.5 * acc
    return C


@numba.njit(cache=True)
def _solve_gauss(M, b):
    """Solve M x = b by Gaussian elimination with partial pivoting.

    (numba's ``np.linalg`` needs SciPy's LAPACK bindings, which are not a
    dependency of this project.)
    """
    n = b.shape[0]
    A = M.copy()
    x = b.copy()
    for col in range(n):
        piv = col
        big = abs(A[col, col])
        for r in range(col + 1, n):
            if abs(A[r, col]) > big:
                big = abs(A[r, col])
                piv = r
        if piv != col:
            for c in range(n):
                tmp = A[col, c]
                A[col, c] = A[piv, c]
                A[piv, c] = tmp
            tmp = x[col]
            x[col] = x[piv]
            x[piv] = tmp
        for r in range(col + 1, n):
            f = A[r, col] / A[col, col]
            for c in range(col, n):
                A[r, c] -= f * A[col, c]
            x[r] -= f * x[col]
    for r in range(n - 1, -1, -1):
        acc = x[r]
        for c in range(r + 1, n):
            acc -= A[r, c] * x[c]
        x[r] = acc / A[r, r]
    return x


@numba.njit(cache=True)
def _solve_spd_small(M, b):
    """Solve M x = b; closed form for n <= 3 (M symmetric), elimination otherwise."""
    n = b.shape[0]
    x = np.empty(n)
    if n == 1:
        x[0] = b[0] / M[0, 0]
    elif n == 2:
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        x[0] = (M[1, 1] * b[0] - M[0, 1] * b[1]) / det
        x[1] = (M[0, 0] * b[1] - M[1, 0] * b[0]) / det
    elif n == 3:
        # adjugate of a symmetric 3x3
        a, bb, c = M[0, 0], M[0, 1], M[0, 2]
        d, e, f = M[1, 1], M[1, 2], M[2, 2]
        A00 = d * f - e * e
        A01 = c * e - bb * f
        A02 = bb * e - c * d
        A11 = a * f - c * c
        A12 = bb * c - a * e
        A22 = a * d - bb * bb
        det = a * A00 + bb * A01 + c * A02
        x[0] = (A00 * b[0] + A01 * b[1] + A02 * b[2]) / det
        x[1] = (A01 * b[0] + A11 * b[1] + A12 * b[2]) / det
        x[2] = (A02 * b[0] + A12 * b[1] + A22 * b[2]) / det
    else:
        x[:] = _solve_gauss(M, b)
    return x


@numba.njit(cache=True)
def forward_dynamics(kind, q, qd, tau, th):
    """q'' solving ``M(q) q'' = tau - C(q, q') q' - F_d q' - G(q)``, (n,)."""
    M = mass(kind, q, th)
    C = coriolis(kind, q, qd, th)
    fd = friction(kind, th)
    G = gravity(kind, q, th)
    n = q.shape[0]
    rhs = np.empty(n)
    for k in range(n):
        acc = tau[k] - fd[k] * qd[k] - G[k]
        for j in range(n):
            acc -= C[k, j] * qd[j]
        rhs[k] = acc
    return _solve_spd_small(M, rhs)


@numba.njit(cache=True)
def inverse_dynamics(kind, q, qd, qdd, th):
    """tau = M(q) q'' + C(q, q') q' + F_d q' + G(q), (n,)."""
    M = mass(kind, q, th)
    C = coriolis(kind, q, qd, th)
    fd = friction(kind, th)
    G = gravity(kind, q, th)
    n = q.shape[0]
    tau = np.empty(n)
    for k in range(n):
        acc = fd[k] * qd[k] + G[k]
        for j in range(n):
            acc += M[k, j] * qdd[j] + C[k, j] * qd[j]
        tau[k] = acc
    return tau
