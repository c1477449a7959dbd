"""Two-link planar arm of the thesis's chapter 3/4 simulations, eq. (3.35).

    M(q) q'' + C(q, q') q' + F_d q' = tau        (no gravity: horizontal plane)

    M = [[p1 + 2 p3 c2, p2 + p3 c2],
         [p2 + p3 c2,   p2        ]]
    C = [[-p3 s2 q2', -p3 s2 (q1' + q2')],
         [ p3 s2 q1',  0               ]]
    F_d = diag(fd1, fd2)

with ``c2 = cos(q2)``, ``s2 = sin(q2)`` and the parameter vector (3.36)
``th = [p1 p2 p3 fd1 fd2]`` (kg m^2, kg m^2, kg m^2, N m s, N m s).
The printed C is the Christoffel C of the printed M (the tests check it).

``TABLE_3_1`` holds the five robots of Table 3.1; ``DEFAULT_PARAMS`` is
Robot 1. No task-space kinematics (``N_TASK = 0``).

All functions are ``numba.njit(cache=True)``, pure, take float64 1-D arrays
and return new float64 arrays (each ``<name>_into`` twin writes into a given
array instead, for loops that allocate nothing per tick); angles in rad, torques in N m.
"""

import numpy as np
import numba

from ..jit import kernel

N_DOF = 2
N_PARAMS = 5
PARAM_NAMES = ("p1", "p2", "p3", "fd1", "fd2")
N_TASK = 0
GEOMETRY_NAMES = ()

#: Table 3.1 "Actual Robot Parameters": ``[p1 p2 p3 fd1 fd2]`` of Robots 1..5.
TABLE_3_1 = (
    (2.355, 0.2095, 0.195, 5.3, 1.1),
    (3.473, 0.193, 0.242, 4.2, 1.5),
    (3.105, 0.3012, 0.241, 4.9, 1.24),
    (2.734, 0.412, 0.322, 4.73, 1.62),
    (3.207, 0.212, 0.293, 4.89, 1.23),
)
DEFAULT_PARAMS = TABLE_3_1[0]
DEFAULT_GEOMETRY = ()


@numba.njit(cache=True)
def mass(q, th):
    """Inertia matrix M(q), (2, 2)."""
    M = np.empty((2, 2))
    mass_into(q, th, M)
    return M


@kernel
def mass_into(q, th, M):
    """``mass`` into ``M`` (2, 2): no allocation."""
    c2 = np.cos(q[1])
    p1, p2, p3 = th[0], th[1], th[2]
    M[0, 0] = p1 + 2.0 * p3 * c2
    M[0, 1] = p2 + p3 * c2
    M[1, 0] = M[0, 1]
    M[1, 1] = p2


@numba.njit(cache=True)
def mass_partials(q, th):
    """dM/dq_k, (2, 2, 2); ``[k]`` is the partial derivative along q_k."""
    dM = np.empty((2, 2, 2))
    mass_partials_into(q, th, dM)
    return dM


@kernel
def mass_partials_into(q, th, dM):
    """``mass_partials`` into ``dM`` (2, 2, 2): no allocation."""
    s2 = np.sin(q[1])
    p3 = th[2]
    dM[:] = 0.0
    dM[1, 0, 0] = -2.0 * p3 * s2
    dM[1, 0, 1] = -p3 * s2
    dM[1, 1, 0] = -p3 * s2


@numba.njit(cache=True)
def coriolis(q, qd, th):
    """Coriolis/centripetal matrix C(q, q') as printed in (3.35), (2, 2)."""
    C = np.empty((2, 2))
    coriolis_into(q, qd, th, C)
    return C


@kernel
def coriolis_into(q, qd, th, C):
    """``coriolis`` into ``C`` (2, 2): no allocation."""
    a = th[2] * np.sin(q[1])
    C[0, 0] = -a * qd[1]
    C[0, 1] = -a * (qd[0] + qd[1])
    C[1, 0] = a * qd[0]
    C[1, 1] = 0.0


@numba.njit(cache=True)
def friction(th):
    """Diagonal of the viscous friction matrix F_d, (2,)."""
    f = np.empty(2)
    friction_into(th, f)
    return f


@kernel
def friction_into(th, f):
    """``friction`` into ``f`` (2,): no allocation."""
    f[0] = th[3]
    f[1] = th[4]


@numba.njit(cache=True)
def gravity(q, th):
    """Gravity torque G(q): zero (the arm moves in a horizontal plane), (2,)."""
    return np.zeros(2)


@kernel
def gravity_into(q, th, G):
    """``gravity`` into ``G`` (2,): no allocation."""
    G[0] = 0.0
    G[1] = 0.0


@numba.njit(cache=True)
def regressor(q, qd, qdd):
    """Y(q, q', q''), (2, 5), with ``Y @ th == M qdd + C qd + F_d qd``."""
    Y = np.empty((2, 5))
    regressor_into(q, qd, qdd, Y)
    return Y


@kernel
def regressor_into(q, qd, qdd, Y):
    """``regressor`` into ``Y`` (2, 5): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    v1, v2 = qd[0], qd[1]
    a1, a2 = qdd[0], qdd[1]
    Y[:] = 0.0
    Y[0, 0] = a1
    Y[0, 1] = a2
    Y[0, 2] = c2 * (2.0 * a1 + a2) - s2 * (2.0 * v1 * v2 + v2 * v2)
    Y[0, 3] = v1
    Y[1, 1] = a1 + a2
    Y[1, 2] = c2 * a1 + s2 * v1 * v1
    Y[1, 4] = v2


@numba.njit(cache=True)
def regressor_dot(q, qd, qdd, qddd):
    """d/dt Y(q(t), q'(t), q''(t)) along a trajectory, (2, 5)."""
    Yd = np.empty((2, 5))
    regressor_dot_into(q, qd, qdd, qddd, Yd)
    return Yd


@kernel
def regressor_dot_into(q, qd, qdd, qddd, Yd):
    """``regressor_dot`` into ``Yd`` (2, 5): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    v1, v2 = qd[0], qd[1]
    a1, a2 = qdd[0], qdd[1]
    j1, j2 = qddd[0], qddd[1]
    Yd[:] = 0.0
    Yd[0, 0] = j1
    Yd[0, 1] = j2
    Yd[0, 2] = (-s2 * v2 * (2.0 * a1 + a2) + c2 * (2.0 * j1 + j2)
                - c2 * v2 * (2.0 * v1 * v2 + v2 * v2)
                - s2 * (2.0 * a1 * v2 + 2.0 * v1 * a2 + 2.0 * v2 * a2))
    Yd[0, 3] = a1
    Yd[1, 1] = j1 + j2
    Yd[1, 2] = -s2 * v2 * a1 + c2 * j1 + c2 * v2 * v1 * v1 + 2.0 * s2 * v1 * a1
    Yd[1, 4] = a2


@kernel(inline=True)
def forward_dynamics_into(q, qd, tau, th, out):
    """q'' = M^-1 (tau - C q' - F_d q') into ``out`` (2,), in scalars: the same operations in the same order
    as ``models.forward_dynamics_into``'s general path (bit for bit), with one sin and one cos of q2 and no
    scratch arrays (the simulator's plant: twice per Heun step)."""
    c2 = np.cos(q[1])
    s2 = np.sin(q[1])
    p1, p2, p3 = th[0], th[1], th[2]
    v1, v2 = qd[0], qd[1]
    m00 = p1 + 2.0 * p3 * c2
    m01 = p2 + p3 * c2
    m11 = p2
    a = p3 * s2
    # C = [[-a v2, -a (v1 + v2)], [a v1, 0]], F_d = diag(fd1, fd2), G = 0
    r0 = tau[0] - th[3] * v1 - 0.0
    r0 -= (-a * v2) * v1
    r0 -= (-a * (v1 + v2)) * v2
    r1 = tau[1] - th[4] * v2 - 0.0
    r1 -= (a * v1) * v1
    r1 -= 0.0 * v2
    det = m00 * m11 - m01 * m01
    out[0] = (m11 * r0 - m01 * r1) / det
    out[1] = (m00 * r1 - m01 * r0) / det
