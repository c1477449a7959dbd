"""Three-link planar arm of the thesis's chapter-5 simulation (section 5.6).

    M(q) q'' + C(q, q') q' + F_d q' = tau        (no gravity: horizontal plane)

with ``c2 = cos q2``, ``c23 = cos(q2 + q3)``, ``s23 = sin(q2 + q3)`` etc.:

    M11 = b1 + 2 p1 c2 + 2 p2 c23 + 2 p3 c3
    M12 = b2 +   p1 c2 +   p2 c23 + 2 p3 c3
    M13 = b3 +             p2 c23 +   p3 c3
    M22 = b2 + 2 p3 c3
    M23 = b3 +   p3 c3
    M33 = b3
    F_d = diag(fd1, fd2, fd3)

and ``th = [p1 p2 p3 b1 b2 b3 fd1 fd2 fd3]`` (``b`` = the thesis's beta;
kg m^2 and N m s), the layout docs/thesis.md fixes for chapter 5. The link lengths
are not dynamic parameters: they are the geometry ``geo = [l1 l2 l3]`` (m)
of the task-space map

    x = [l1 c1 + l2 c12 + l3 c123,  l1 s1 + l2 s12 + l3 s123].

Coriolis matrix: printed C versus Christoffel C
-----------------------------------------------
``coriolis`` is the Christoffel-symbol C of the printed M,
``C_kj = sum_i (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) q_i' / 2``. With
``A = p1 s2 + p2 s23``, ``B = p2 s23 + p3 s3``, ``D = p3 s3`` it reads

    C11 = -A q2' - B q3'          C12 = -A (q1' + q2') - B q3'
    C13 = -B (q1' + q2' + q3')    C21 =  A q1' - D q3'
    C22 = -D q3'                  C23 = -D (q1' + q2' + q3')
    C31 =  B q1' + D q2'          C32 =  D (q1' + q2')        C33 = 0

which is, entry by entry, the C printed in section 5.6 of the OCR text:
**no printed entry disagrees** with M. The printed C therefore gives the
same Coriolis vector ``C q'`` and the same skew-symmetric ``dM/dt - 2C``
(tests/test_models.py pins this: the printed C, typed in separately, equals
the Christoffel C for random states and all three Table-5.1 robots).

The printed M is symmetric by construction. For the three robots of
Table 5.1 it is positive definite for every (q2, q3) (M does not depend on
q1; the thesis gives no joint limits, so the whole torus is checked): its
smallest eigenvalue is 2.49e-3, 1.61e-3 and 2.96e-3 kg m^2 (Robots 1, 2,
3), at the stretched posture q2 = q3 = 0, where the largest is 3.25, 2.19
and 3.99 kg m^2 -- condition numbers of about 1300, so M is well defined
but stiff near the stretched posture (checked on a grid by the tests).

``TABLE_5_1`` holds ``(th, geo)`` pairs of Robots 1..3; ``DEFAULT_PARAMS`` /
``DEFAULT_GEOMETRY`` are Robot 1. The reaches ``l1 + l2 + l3`` are 0.70,
0.90 and 0.85 m.

All functions are ``numba.njit(cache=True)``, pure, take float64 1-D arrays
and return new float64 arrays. Each model function ``f`` (mass ... jacobian_dir) has
a twin ``f_into(..., out)`` that writes every element of a preallocated
``out`` of the same shape instead, allocates nothing and gives the same bits.
"""

import numpy as np
import numba

from ..jit import kernel

N_DOF = 3
N_PARAMS = 9
PARAM_NAMES = ("p1", "p2", "p3", "beta1", "beta2", "beta3", "fd1", "fd2", "fd3")
N_TASK = 2
GEOMETRY_NAMES = ("l1", "l2", "l3")

#: Table 5.1 "Actual Robot Parameters": ``(th, geo)`` of Robots 1..3 with
#: ``th = (p1 p2 p3 beta1 beta2 beta3 fd1 fd2 fd3)`` and ``geo = (l1 l2 l3)``.
TABLE_5_1 = (
    ((0.4752, 0.12, 0.108, 1.2684, 0.3884, 0.045, 5.3, 2.4, 1.1),
     (0.2, 0.25, 0.25)),
    ((0.32, 0.0819, 0.0725, 0.8528, 0.2587, 0.0304, 4.6, 1.9, 0.8),
     (0.3, 0.3, 0.3)),
    ((0.5666, 0.1594, 0.1442, 1.4993, 0.485, 0.0626, 4.8, 1.6, 1.2),
     (0.25, 0.35, 0.25)),
)
DEFAULT_PARAMS = TABLE_5_1[0][0]
DEFAULT_GEOMETRY = TABLE_5_1[0][1]


@kernel
def mass_into(q, th, out):
    """``mass`` into ``out`` (3, 3): no allocation."""
    c2 = np.cos(q[1])
    c3 = np.cos(q[2])
    c23 = np.cos(q[1] + q[2])
    p1, p2, p3, b1, b2, b3 = th[0], th[1], th[2], th[3], th[4], th[5]
    out[0, 0] = b1 + 2.0 * p1 * c2 + 2.0 * p2 * c23 + 2.0 * p3 * c3
    out[0, 1] = b2 + p1 * c2 + p2 * c23 + 2.0 * p3 * c3
    out[0, 2] = b3 + p2 * c23 + p3 * c3
    out[1, 1] = b2 + 2.0 * p3 * c3
    out[1, 2] = b3 + p3 * c3
    out[2, 2] = b3
    out[1, 0] = out[0, 1]
    out[2, 0] = out[0, 2]
    out[2, 1] = out[1, 2]


@numba.njit(cache=True)
def mass(q, th):
    """Inertia matrix M(q) as printed in 5.6, (3, 3)."""
    out = np.empty((3, 3))
    mass_into(q, th, out)
    return out


@kernel
def mass_partials_into(q, th, out):
    """``mass_partials`` into ``out`` (3, 3, 3): no allocation."""
    s3 = np.sin(q[2])
    s23 = np.sin(q[1] + q[2])
    p1, p2, p3 = th[0], th[1], th[2]
    A = p1 * np.sin(q[1]) + p2 * s23
    B = p2 * s23 + p3 * s3
    D = p3 * s3
    out[:] = 0.0
    # d/dq2
    out[1, 0, 0] = -2.0 * A
    out[1, 0, 1] = -A
    out[1, 1, 0] = -A
    out[1, 0, 2] = -p2 * s23
    out[1, 2, 0] = -p2 * s23
    # d/dq3
    out[2, 0, 0] = -2.0 * B
    out[2, 0, 1] = -(B + D)
    out[2, 1, 0] = -(B + D)
    out[2, 0, 2] = -B
    out[2, 2, 0] = -B
    out[2, 1, 1] = -2.0 * D
    out[2, 1, 2] = -D
    out[2, 2, 1] = -D


@numba.njit(cache=True)
def mass_partials(q, th):
    """dM/dq_k, (3, 3, 3); ``[0]`` is zero (M does not depend on q1)."""
    out = np.empty((3, 3, 3))
    mass_partials_into(q, th, out)
    return out


@kernel
def coriolis_into(q, qd, th, out):
    """``coriolis`` into ``out`` (3, 3): no allocation."""
    s23 = np.sin(q[1] + q[2])
    s3 = np.sin(q[2])
    p1, p2, p3 = th[0], th[1], th[2]
    A = p1 * np.sin(q[1]) + p2 * s23
    B = p2 * s23 + p3 * s3
    D = p3 * s3
    v1, v2, v3 = qd[0], qd[1], qd[2]
    out[0, 0] = -A * v2 - B * v3
    out[0, 1] = -A * (v1 + v2) - B * v3
    out[0, 2] = -B * (v1 + v2 + v3)
    out[1, 0] = A * v1 - D * v3
    out[1, 1] = -D * v3
    out[1, 2] = -D * (v1 + v2 + v3)
    out[2, 0] = B * v1 + D * v2
    out[2, 1] = D * (v1 + v2)
    out[2, 2] = 0.0


@numba.njit(cache=True)
def coriolis(q, qd, th):
    """Christoffel C(q, q') of M (equal to the printed C), (3, 3)."""
    out = np.empty((3, 3))
    coriolis_into(q, qd, th, out)
    return out


@kernel
def friction_into(th, out):
    """``friction`` into ``out`` (3,): no allocation."""
    out[0] = th[6]
    out[1] = th[7]
    out[2] = th[8]


@numba.njit(cache=True)
def friction(th):
    """Diagonal of F_d, (3,)."""
    out = np.empty(3)
    friction_into(th, out)
    return out


@kernel
def gravity_into(q, th, out):
    """``gravity`` into ``out`` (3,): no allocation."""
    out[:] = 0.0


@numba.njit(cache=True)
def gravity(q, th):
    """G(q): zero (horizontal plane), (3,)."""
    out = np.empty(3)
    gravity_into(q, th, out)
    return out


@kernel
def regressor_into(q, qd, qdd, out):
    """``regressor`` into ``out`` (3, 9): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    s23 = np.sin(q[1] + q[2])
    c23 = np.cos(q[1] + q[2])
    v1 = qd[0]
    v12 = qd[0] + qd[1]
    v123 = v12 + qd[2]
    a1 = qdd[0]
    a12 = qdd[0] + qdd[1]
    a123 = a12 + qdd[2]
    u = v12 * v12 - v1 * v1        # 2 q1' q2' + q2'^2
    w = v123 * v123 - v12 * v12    # 2 q1' q3' + 2 q2' q3' + q3'^2
    L3 = a12 + a123                # 2 qdd1 + 2 qdd2 + qdd3
    out[:] = 0.0
    out[0, 0] = c2 * (a1 + a12) - s2 * u
    out[0, 1] = c23 * (a1 + a123) - s23 * (u + w)
    out[0, 2] = c3 * L3 - s3 * w
    out[0, 3] = qdd[0]
    out[0, 4] = qdd[1]
    out[0, 5] = qdd[2]
    out[0, 6] = qd[0]
    out[1, 0] = c2 * a1 + s2 * v1 * v1
    out[1, 1] = c23 * a1 + s23 * v1 * v1
    out[1, 2] = out[0, 2]
    out[1, 4] = a12
    out[1, 5] = qdd[2]
    out[1, 7] = qd[1]
    out[2, 1] = out[1, 1]
    out[2, 2] = c3 * a12 + s3 * v12 * v12
    out[2, 5] = a123
    out[2, 8] = qd[2]


@numba.njit(cache=True)
def regressor(q, qd, qdd):
    """Y(q, q', q''), (3, 9), with ``Y @ th == M qdd + C qd + F_d qd``."""
    out = np.empty((3, 9))
    regressor_into(q, qd, qdd, out)
    return out


@kernel
def regressor_dot_into(q, qd, qdd, qddd, out):
    """``regressor_dot`` into ``out`` (3, 9): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    s23 = np.sin(q[1] + q[2])
    c23 = np.cos(q[1] + q[2])
    r2 = qd[1]              # d(q2)/dt
    r3 = qd[2]              # d(q3)/dt
    r23 = qd[1] + qd[2]     # d(q2 + q3)/dt
    v1 = qd[0]
    v12 = qd[0] + qd[1]
    v123 = v12 + qd[2]
    a1 = qdd[0]
    a12 = qdd[0] + qdd[1]
    a123 = a12 + qdd[2]
    j1 = qddd[0]
    j12 = qddd[0] + qddd[1]
    j123 = j12 + qddd[2]
    u = v12 * v12 - v1 * v1
    w = v123 * v123 - v12 * v12
    ud = 2.0 * (v12 * a12 - v1 * a1)
    wd = 2.0 * (v123 * a123 - v12 * a12)
    L3 = a12 + a123
    L3d = j12 + j123
    out[:] = 0.0
    out[0, 0] = (-s2 * r2 * (a1 + a12) + c2 * (j1 + j12)
                 - c2 * r2 * u - s2 * ud)
    out[0, 1] = (-s23 * r23 * (a1 + a123) + c23 * (j1 + j123)
                 - c23 * r23 * (u + w) - s23 * (ud + wd))
    out[0, 2] = -s3 * r3 * L3 + c3 * L3d - c3 * r3 * w - s3 * wd
    out[0, 3] = qddd[0]
    out[0, 4] = qddd[1]
    out[0, 5] = qddd[2]
    out[0, 6] = qdd[0]
    out[1, 0] = -s2 * r2 * a1 + c2 * j1 + c2 * r2 * v1 * v1 + 2.0 * s2 * v1 * a1
    out[1, 1] = (-s23 * r23 * a1 + c23 * j1 + c23 * r23 * v1 * v1
                 + 2.0 * s23 * v1 * a1)
    out[1, 2] = out[0, 2]
    out[1, 4] = j12
    out[1, 5] = qddd[2]
    out[1, 7] = qdd[1]
    out[2, 1] = out[1, 1]
    out[2, 2] = (-s3 * r3 * a12 + c3 * j12 + c3 * r3 * v12 * v12
                 + 2.0 * s3 * v12 * a12)
    out[2, 5] = j123
    out[2, 8] = qdd[2]


@numba.njit(cache=True)
def regressor_dot(q, qd, qdd, qddd):
    """d/dt Y(q(t), q'(t), q''(t)) along a trajectory, (3, 9)."""
    out = np.empty((3, 9))
    regressor_dot_into(q, qd, qdd, qddd, out)
    return out


@kernel
def fk_into(q, geo, out):
    """``fk`` into ``out`` (2,): no allocation."""
    l1, l2, l3 = geo[0], geo[1], geo[2]
    t1 = q[0]
    t12 = q[0] + q[1]
    t123 = t12 + q[2]
    out[0] = l1 * np.cos(t1) + l2 * np.cos(t12) + l3 * np.cos(t123)
    out[1] = l1 * np.sin(t1) + l2 * np.sin(t12) + l3 * np.sin(t123)


@numba.njit(cache=True)
def fk(q, geo):
    """End-effector position x = f(q) in the plane, (2,), m."""
    out = np.empty(2)
    fk_into(q, geo, out)
    return out


@kernel
def jacobian_into(q, geo, out):
    """``jacobian`` into ``out`` (2, 3): no allocation."""
    l1, l2, l3 = geo[0], geo[1], geo[2]
    t1 = q[0]
    t12 = q[0] + q[1]
    t123 = t12 + q[2]
    a3 = l3 * np.sin(t123)
    a2 = l2 * np.sin(t12) + a3
    a1 = l1 * np.sin(t1) + a2
    b3 = l3 * np.cos(t123)
    b2 = l2 * np.cos(t12) + b3
    b1 = l1 * np.cos(t1) + b2
    out[0, 0] = -a1
    out[0, 1] = -a2
    out[0, 2] = -a3
    out[1, 0] = b1
    out[1, 1] = b2
    out[1, 2] = b3


@numba.njit(cache=True)
def jacobian(q, geo):
    """J(q) = df/dq, (2, 3)."""
    out = np.empty((2, 3))
    jacobian_into(q, geo, out)
    return out


@kernel
def jacobian_dir_into(q, v, geo, out):
    """``jacobian_dir`` into ``out`` (2, 3): no allocation."""
    l1, l2, l3 = geo[0], geo[1], geo[2]
    t1 = q[0]
    t12 = q[0] + q[1]
    t123 = t12 + q[2]
    w1 = v[0]
    w12 = v[0] + v[1]
    w123 = w12 + v[2]
    a3 = l3 * np.cos(t123) * w123
    a2 = l2 * np.cos(t12) * w12 + a3
    a1 = l1 * np.cos(t1) * w1 + a2
    b3 = l3 * np.sin(t123) * w123
    b2 = l2 * np.sin(t12) * w12 + b3
    b1 = l1 * np.sin(t1) * w1 + b2
    out[0, 0] = -a1
    out[0, 1] = -a2
    out[0, 2] = -a3
    out[1, 0] = -b1
    out[1, 1] = -b2
    out[1, 2] = -b3


@numba.njit(cache=True)
def jacobian_dir(q, v, geo):
    """sum_k dJ/dq_k v_k, the derivative of J along v (dJ/dt for v = q'), (2, 3)."""
    out = np.empty((2, 3))
    jacobian_dir_into(q, v, geo, out)
    return out
