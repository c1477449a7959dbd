"""Plant models ``M(q) q'' + C(q, q') q' + F_d q' + G(q) = tau`` (thesis eq. (2.3); docs/thesis.md).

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
``elsync_rt.jit.install()``, run once numba is imported (the ``elsync_rt``
package arranges it), makes every cached function in the tree depend on the numba-using sources
it may call (see that module).
"""

from dataclasses import dataclass

import numpy as np
import numba

from . import planar2, touch2, planar3, touch3

from ..jit import kernel

__all__ = [
    "KIND", "MODELS", "ModelInfo", "planar2", "touch2", "planar3", "touch3",
    "mass", "mass_partials", "coriolis", "friction", "gravity", "regressor",
    "regressor_dot", "fk", "jacobian", "jacobian_dir", "forward_dynamics",
    "inverse_dynamics", "christoffel_coriolis", "forward_dynamics_into",
    "mass_into", "mass_partials_into", "coriolis_into", "friction_into", "gravity_into", "regressor_into",
    "regressor_dot_into", "fk_into", "jacobian_into", "jacobian_dir_into",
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

#: per kind: joints, model parameters and task axes (the shapes the allocating dispatchers return)
_N_DOF = tuple(_MODULES[name].N_DOF for name in sorted(KIND, key=KIND.get))
_N_PARAMS = tuple(_MODULES[name].N_PARAMS for name in sorted(KIND, key=KIND.get))
_N_TASK = tuple(_MODULES[name].N_TASK for name in sorted(KIND, key=KIND.get))


@numba.njit(cache=True)
def _check_kind(kind):
    if kind < 0 or kind >= len(_N_DOF):
        raise ValueError("unknown model kind")


@numba.njit(cache=True)
def mass(kind, q, th):
    """M(q), (n, n)."""
    out = np.empty((q.shape[0], q.shape[0]))
    mass_into(kind, q, th, out)
    return out


@numba.njit(cache=True)
def mass_partials(kind, q, th):
    """dM/dq_k, (n, n, n)."""
    n = q.shape[0]
    out = np.empty((n, n, n))
    mass_partials_into(kind, q, th, out)
    return out


@numba.njit(cache=True)
def coriolis(kind, q, qd, th):
    """C(q, q'), (n, n)."""
    out = np.empty((q.shape[0], q.shape[0]))
    coriolis_into(kind, q, qd, th, out)
    return out


@numba.njit(cache=True)
def friction(kind, th):
    """Diagonal of F_d, (n,)."""
    _check_kind(kind)
    out = np.empty(_N_DOF[kind])
    friction_into(kind, th, out)
    return out


@numba.njit(cache=True)
def gravity(kind, q, th):
    """G(q), (n,)."""
    out = np.empty(q.shape[0])
    gravity_into(kind, q, th, out)
    return out


@numba.njit(cache=True)
def regressor(kind, q, qd, qdd):
    """Y(q, q', q''), (n, P)."""
    _check_kind(kind)
    out = np.empty((q.shape[0], _N_PARAMS[kind]))
    regressor_into(kind, q, qd, qdd, out)
    return out


@numba.njit(cache=True)
def regressor_dot(kind, q, qd, qdd, qddd):
    """d/dt Y along a trajectory, (n, P)."""
    _check_kind(kind)
    out = np.empty((q.shape[0], _N_PARAMS[kind]))
    regressor_dot_into(kind, q, qd, qdd, qddd, out)
    return out


@numba.njit(cache=True)
def fk(kind, q, geo):
    """Task-space position f(q), (m,); (0,) for joint-space-only models."""
    _check_kind(kind)
    out = np.zeros(_N_TASK[kind])
    fk_into(kind, q, geo, out)
    return out


@numba.njit(cache=True)
def jacobian(kind, q, geo):
    """J(q), (m, n); (0, n) for joint-space-only models."""
    _check_kind(kind)
    out = np.zeros((_N_TASK[kind], q.shape[0]))
    jacobian_into(kind, q, geo, out)
    return out


@numba.njit(cache=True)
def jacobian_dir(kind, q, v, geo):
    """sum_k dJ/dq_k v_k, (m, n); (0, n) for joint-space-only models."""
    _check_kind(kind)
    out = np.zeros((_N_TASK[kind], q.shape[0]))
    jacobian_dir_into(kind, q, v, geo, out)
    return out


# --------------------------------------------------------------------------
# the same dispatchers writing into a given array (loops that allocate nothing per tick)
@kernel(inline=True)  # forward_dynamics_into's: a call passed every array by value
def mass_into(kind, q, th, out):
    """M(q) into ``out`` (n, n)."""
    if kind == 0:
        planar2.mass_into(q, th, out)
    elif kind == 1:
        touch2.mass_into(q, th, out)
    elif kind == 2:
        planar3.mass_into(q, th, out)
    elif kind == 3:
        touch3.mass_into(q, th, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def mass_partials_into(kind, q, th, out):
    """dM/dq_k into ``out`` (n, n, n)."""
    if kind == 0:
        planar2.mass_partials_into(q, th, out)
    elif kind == 1:
        touch2.mass_partials_into(q, th, out)
    elif kind == 2:
        planar3.mass_partials_into(q, th, out)
    elif kind == 3:
        touch3.mass_partials_into(q, th, out)
    else:
        raise ValueError("unknown model kind")


@kernel(inline=True)  # forward_dynamics_into's: a call passed every array by value
def coriolis_into(kind, q, qd, th, out):
    """C(q, q') into ``out`` (n, n)."""
    if kind == 0:
        planar2.coriolis_into(q, qd, th, out)
    elif kind == 1:
        touch2.coriolis_into(q, qd, th, out)
    elif kind == 2:
        planar3.coriolis_into(q, qd, th, out)
    elif kind == 3:
        touch3.coriolis_into(q, qd, th, out)
    else:
        raise ValueError("unknown model kind")


@kernel(inline=True)  # forward_dynamics_into's: a call passed every array by value
def friction_into(kind, th, out):
    """Diagonal of F_d into ``out`` (n,)."""
    if kind == 0:
        planar2.friction_into(th, out)
    elif kind == 1:
        touch2.friction_into(th, out)
    elif kind == 2:
        planar3.friction_into(th, out)
    elif kind == 3:
        touch3.friction_into(th, out)
    else:
        raise ValueError("unknown model kind")


@kernel(inline=True)  # forward_dynamics_into's: a call passed every array by value
def gravity_into(kind, q, th, out):
    """G(q) into ``out`` (n,)."""
    if kind == 0:
        planar2.gravity_into(q, th, out)
    elif kind == 1:
        touch2.gravity_into(q, th, out)
    elif kind == 2:
        planar3.gravity_into(q, th, out)
    elif kind == 3:
        touch3.gravity_into(q, th, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def regressor_into(kind, q, qd, qdd, out):
    """Y(q, q', q'') into ``out`` (n, P)."""
    if kind == 0:
        planar2.regressor_into(q, qd, qdd, out)
    elif kind == 1:
        touch2.regressor_into(q, qd, qdd, out)
    elif kind == 2:
        planar3.regressor_into(q, qd, qdd, out)
    elif kind == 3:
        touch3.regressor_into(q, qd, qdd, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def regressor_dot_into(kind, q, qd, qdd, qddd, out):
    """d/dt Y along a trajectory into ``out`` (n, P)."""
    if kind == 0:
        planar2.regressor_dot_into(q, qd, qdd, qddd, out)
    elif kind == 1:
        touch2.regressor_dot_into(q, qd, qdd, qddd, out)
    elif kind == 2:
        planar3.regressor_dot_into(q, qd, qdd, qddd, out)
    elif kind == 3:
        touch3.regressor_dot_into(q, qd, qdd, qddd, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def fk_into(kind, q, geo, out):
    """f(q) into ``out`` (m,); nothing for joint-space-only models."""
    if kind == 0 or kind == 1:
        return
    elif kind == 2:
        planar3.fk_into(q, geo, out)
    elif kind == 3:
        touch3.fk_into(q, geo, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def jacobian_into(kind, q, geo, out):
    """J(q) into ``out`` (m, n); nothing for joint-space-only models."""
    if kind == 0 or kind == 1:
        return
    elif kind == 2:
        planar3.jacobian_into(q, geo, out)
    elif kind == 3:
        touch3.jacobian_into(q, geo, out)
    else:
        raise ValueError("unknown model kind")


@kernel
def jacobian_dir_into(kind, q, v, geo, out):
    """sum_k dJ/dq_k v_k into ``out`` (m, n); nothing for joint-space-only models."""
    if kind == 0 or kind == 1:
        return
    elif kind == 2:
        planar3.jacobian_dir_into(q, v, geo, out)
    elif kind == 3:
        touch3.jacobian_dir_into(q, v, geo, out)
    else:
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
    A = M.copy()
    x = b.copy()
    _gauss_in_place(A, x)
    return x


@kernel
def _gauss_in_place(A, x):
    """``_solve_gauss`` on ``A`` and ``x`` themselves: ``x`` <- ``A^-1 x``, ``A`` is lost."""
    n = x.shape[0]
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


@numba.njit(cache=True)
def _solve_spd_small(M, b):
    """Solve M x = b; closed form for n <= 3 (M symmetric), elimination otherwise."""
    x = np.empty(b.shape[0])
    _solve_spd_small_into(M.copy() if b.shape[0] > 3 else M, b, x)  # beyond 3 it eliminates on M itself
    return x


@kernel(inline=True)  # forward_dynamics_into's: a call passed every array by value
def _solve_spd_small_into(M, b, x):
    """``_solve_spd_small`` into ``x`` (n,); beyond n = 3 it eliminates in place on ``M`` and ``x`` (``M`` is lost)."""
    n = b.shape[0]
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
        for k in range(n):
            x[k] = b[k]
        _gauss_in_place(M, x)


@numba.njit(cache=True)
def forward_dynamics(kind, q, qd, tau, th):
    """q'' solving ``M(q) q'' = tau - C(q, q') q' - F_d q' - G(q)``, (n,)."""
    n = q.shape[0]
    out = np.empty(n)
    forward_dynamics_into(kind, q, qd, tau, th, np.empty((2, n, n)), np.empty((3, n)), out)
    return out


@kernel
def forward_dynamics_into(kind, q, qd, tau, th, mats, vecs, out):
    """``forward_dynamics`` into ``out`` (n,), with scratch ``mats`` (2, n, n) and ``vecs`` (3, n): no allocation."""
    if kind == 0:  # closed form, the same numbers (planar2.forward_dynamics_into)
        planar2.forward_dynamics_into(q, qd, tau, th, out)
    else:
        forward_dynamics_general_into(kind, q, qd, tau, th, mats, vecs, out)


@kernel
def forward_dynamics_general_into(kind, q, qd, tau, th, mats, vecs, out):
    """``forward_dynamics_into`` through ``M``, ``C``, ``F_d`` and ``G`` for any model (a model's closed form is
    checked against it)."""
    M, C = mats[0], mats[1]
    fd, G, rhs = vecs[0], vecs[1], vecs[2]
    mass_into(kind, q, th, M)
    coriolis_into(kind, q, qd, th, C)
    friction_into(kind, th, fd)
    gravity_into(kind, q, th, G)
    n = q.shape[0]
    for k in range(n):
        acc = tau[k] - fd[k] * qd[k] - G[k]
        for j in range(n):
            acc -= C[k, j] * qd[j]
        rhs[k] = acc
    _solve_spd_small_into(M, rhs, out)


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
