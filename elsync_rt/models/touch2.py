"""First two joints of a Touch (Phantom Omni), thesis eqs. (3.39)-(3.40).

Used by the chapter-3 experiment; the third joint's torque is held at zero.

    M = diag(p1 cos^2(q2) + p2, p3)
    C = [[-c q2', -c q1'],
         [ c q1',  0    ]],   c = p1 sin(q2) cos(q2)
    G = [0, p4 cos(q2)]

``th = [p1 p2 p3 p4]``; no friction term (``friction`` returns zeros).
The thesis's (3.40) prints ``m11 = p1 cos(q2) + p2``; docs/thesis.md fixes it to
``cos^2`` -- only then is the printed C the Christoffel C of M and
``dM/dt - 2C`` skew symmetric (the tests check both).

q1 is the base yaw, q2 the shoulder elevation of link 1 (OpenHaptics joint
angles 0 and 1, rad). The thesis gives no values for p1..p4. The defaults
are those of ``touch3`` (same documented, assumed rods and masses) with
link 2 ignored, i.e. with touch3's link-2 terms a3, a4, g2 dropped: the
touch3 kinetic energy restricted to q1, q2 is then
``(a1 + a2 c2^2) q1'^2 / 2 + a2 q2'^2 / 2`` and its potential gives
``g1 c2``, so

    p1 = a2,  p2 = a1,  p3 = a2,  p4 = g1

(see ``touch3`` for a1, a2, g1 and the assumptions behind them). Note that
a2 and g1 still contain m2: link 2's mass is kept, lumped at the elbow;
only its extent and its angle q3 are ignored. The tests check that touch2
equals touch3's first two rows with a3 = a4 = g2 = 0, for any q3.
No task-space kinematics (``N_TASK = 0``).

Each model function ``f`` has a twin ``f_into(..., out)`` that writes every
element of a preallocated ``out`` of the same shape, allocates nothing and
gives the same bits as ``f``.
"""

import numpy as np
import numba

from . import touch3 as _touch3

from ..jit import kernel

N_DOF = 2
N_PARAMS = 4
PARAM_NAMES = ("p1", "p2", "p3", "p4")
N_TASK = 0
GEOMETRY_NAMES = ()

DEFAULT_PARAMS = (
    _touch3.DEFAULT_PARAMS[1],  # p1 = a2
    _touch3.DEFAULT_PARAMS[0],  # p2 = a1
    _touch3.DEFAULT_PARAMS[1],  # p3 = a2
    _touch3.DEFAULT_PARAMS[4],  # p4 = g1
)
DEFAULT_GEOMETRY = ()


@kernel
def mass_into(q, th, out):
    """``mass`` into ``out`` (2, 2): no allocation."""
    c2 = np.cos(q[1])
    out[:] = 0.0
    out[0, 0] = th[0] * c2 * c2 + th[1]
    out[1, 1] = th[2]


@numba.njit(cache=True)
def mass(q, th):
    """Inertia matrix M(q), (2, 2)."""
    out = np.empty((2, 2))
    mass_into(q, th, out)
    return out


@kernel
def mass_partials_into(q, th, out):
    """``mass_partials`` into ``out`` (2, 2, 2): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    out[:] = 0.0
    out[1, 0, 0] = -2.0 * th[0] * s2 * c2


@numba.njit(cache=True)
def mass_partials(q, th):
    """dM/dq_k, (2, 2, 2)."""
    out = np.empty((2, 2, 2))
    mass_partials_into(q, th, out)
    return out


@kernel
def coriolis_into(q, qd, th, out):
    """``coriolis`` into ``out`` (2, 2): no allocation."""
    c = th[0] * np.sin(q[1]) * np.cos(q[1])
    out[0, 0] = -c * qd[1]
    out[0, 1] = -c * qd[0]
    out[1, 0] = c * qd[0]
    out[1, 1] = 0.0


@numba.njit(cache=True)
def coriolis(q, qd, th):
    """C(q, q') as printed in (3.39), (2, 2)."""
    out = np.empty((2, 2))
    coriolis_into(q, qd, th, out)
    return out


@kernel
def friction_into(th, out):
    """``friction`` into ``out`` (2,): no allocation."""
    out[:] = 0.0


@numba.njit(cache=True)
def friction(th):
    """Diagonal of F_d: zeros (the model has no friction parameters), (2,)."""
    out = np.empty(2)
    friction_into(th, out)
    return out


@kernel
def gravity_into(q, th, out):
    """``gravity`` into ``out`` (2,): no allocation."""
    out[:] = 0.0
    out[1] = th[3] * np.cos(q[1])


@numba.njit(cache=True)
def gravity(q, th):
    """G(q) = [0, p4 cos(q2)], (2,)."""
    out = np.empty(2)
    gravity_into(q, th, out)
    return out


@kernel
def regressor_into(q, qd, qdd, out):
    """``regressor`` into ``out`` (2, 4): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    sc = s2 * c2
    v1, v2 = qd[0], qd[1]
    out[:] = 0.0
    out[0, 0] = c2 * c2 * qdd[0] - 2.0 * sc * v1 * v2
    out[0, 1] = qdd[0]
    out[1, 0] = sc * v1 * v1
    out[1, 2] = qdd[1]
    out[1, 3] = c2


@numba.njit(cache=True)
def regressor(q, qd, qdd):
    """Y(q, q', q''), (2, 4), with ``Y @ th == M qdd + C qd + G``."""
    out = np.empty((2, 4))
    regressor_into(q, qd, qdd, out)
    return out


@kernel
def regressor_dot_into(q, qd, qdd, qddd, out):
    """``regressor_dot`` into ``out`` (2, 4): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    sc = s2 * c2
    c2x = c2 * c2 - s2 * s2  # cos(2 q2) = d(sc)/dq2
    v1, v2 = qd[0], qd[1]
    a1, a2 = qdd[0], qdd[1]
    out[:] = 0.0
    out[0, 0] = (-2.0 * sc * v2 * a1 + c2 * c2 * qddd[0]
                 - 2.0 * (c2x * v2 * v1 * v2 + sc * (a1 * v2 + v1 * a2)))
    out[0, 1] = qddd[0]
    out[1, 0] = c2x * v2 * v1 * v1 + 2.0 * sc * v1 * a1
    out[1, 2] = qddd[1]
    out[1, 3] = -s2 * v2


@numba.njit(cache=True)
def regressor_dot(q, qd, qdd, qddd):
    """d/dt Y(q(t), q'(t), q''(t)) along a trajectory, (2, 4)."""
    out = np.empty((2, 4))
    regressor_dot_into(q, qd, qdd, qddd, out)
    return out
