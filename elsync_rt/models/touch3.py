"""First three joints of a Touch (Phantom Omni): a model we document ourselves.

No identified dynamic parameters of the Touch are public, and the thesis
gives none; this model and its defaults are the project's assumptions.

Joints (OpenHaptics ``HD_CURRENT_JOINT_ANGLES``, rad)
----------------------------------------------------
Signs are the vendor's: the OpenHaptics API reference, table A-1
(``usr/share/3DTouch/doc/OpenHaptics_Ref.pdf`` in danepowell/openhaptics),
describes HD_CURRENT_JOINT_ANGLES as "For PHANTOM devices: Turet Left +,
Thigh Up +, Shin Up +", left and right as seen by the user facing the
device (the same table: HD_CURRENT_POSITION "facing the device base. Right
is +x, up is +y, toward user is +z").

- q1: waist (turret) yaw about the vertical axis, positive turning the arm
  to the user's *left*; so turning it to the user's right is q1 < 0;
- q2: shoulder ("thigh"): elevation of link 1 (length l1) above the
  horizontal, positive up;
- q3: elbow ("shin") angle of link 2 (length l2) measured *absolutely* as
  OpenHaptics reports it (not relative to link 1): q3 = 0 is link 2 hanging
  straight down, q3 > 0 swings its end forwards and up ("Shin Up +").

Both ROS drivers convert these to their URDF joints as waist = -q1,
shoulder = q2, elbow = q3 - q2 (bharatm11/Geomagic_Touch_ROS_Drivers,
omni_common/src/omni_state.cpp: ``t = {0, joints[0], joints[1],
joints[2] - joints[1], ...}`` and ``waist = -thetas[1]``;
Carrot404/Touch_ROS_Drivers_Applications,
touch_driver/src/touch_driver/GeomagicProxy.cpp: ``jointPosition[0] =
-PosAngles[0]``, ``jointPosition[2] = PosAngles[2] - PosAngles[1]``).

Joint ranges (``JOINT_RANGES``, rad) are the URDFs' (omni_description/
urdf/omni.urdf and touch_description/urdf/touch.urdf): waist -0.98..0.98,
shoulder 0..1.75, and elbow -0.81..1.25 *on the URDF's elbow joint, which
is the relative angle q3 - q2*, not on OpenHaptics' absolute q3 (Carrot404's
touch.urdf lowers the upper value to 1.2, and its touch_driver/README.md
notes that the elbow "is physically correlated to" the shoulder). So the third range bounds
``q3 - q2``: ``limit_coords(q) = (q1, q2, q3 - q2)`` are the coordinates the
ranges bound (``LIMIT_MAP``), ``range_margin(q)`` the signed distance to the
nearest stop of each and ``in_range(q)`` whether a posture is inside all
three. q3 - q2 is the elbow's opening beyond a right angle: link 1's
direction (cos q2, sin q2) and link 2's (sin q3, -cos q3) have dot product
sin(q3 - q2), so the range is an interior elbow angle of 43.6..161.6 deg
and a shoulder-to-gimbal distance of 0.100..0.267 m.

In the vertical plane through the yaw axis the wrist point (the gimbal
centre) is at horizontal reach and height (relative to the shoulder)

    rho = l1 cos q2 + l2 sin q3,   h = l1 sin q2 - l2 cos q3,

the planar part of the published Phantom Omni kinematics (Silva, Lopes
et al., "Phantom Omni haptic device: kinematic and manipulability", 2009,
in its own axes: ``x = -sin q1 (l1 cos q2 + l2 sin q3)``,
``y = l4 + cos q1 (l1 cos q2 + l2 sin q3)``, ``z = l3 - l2 cos q3 + l1 sin q2``)
and of both URDFs (link 1 along the torso's +Y at q2 = 0, link 2 hanging
down at relative elbow 0 through the joint's ``rpy="-1.5 0 0"``, i.e.
-pi/2 to within 0.07 rad).

Dynamics
--------
Links are thin uniform rods of mass m1, m2 (moment of inertia about their
own axis neglected) and the turret has yaw inertia I0. A point of a rod at
cylindrical coordinates (r, q1, z) has speed^2 = r'^2 + z'^2 + r^2 q1'^2;
integrating over both rods gives the kinetic energy ``q'^T M q' / 2`` with

    M11 = a1 + a2 c2^2 + a3 c2 s3 + a4 s3^2
    M22 = a2,  M33 = a4,  M23 = M32 = (a3 / 2) sin(q3 - q2),  M12 = M13 = 0
    a1 = I0,  a2 = (m1/3 + m2) l1^2,  a3 = m2 l1 l2,  a4 = m2 l2^2 / 3

(link 2's points are at r = l1 c2 + s s3, z = l1 s2 - s c3, s in [0, l2];
the cross term of r'^2 + z'^2 is 2 l1 s sin(q3 - q2) q2' q3'). The
potential energy ``g (m1 l1 s2 / 2 + m2 (l1 s2 - l2 c3 / 2))`` gives

    G = [0, g1 c2, g2 s3],  g1 = (m1/2 + m2) g l1,  g2 = m2 g l2 / 2.

These are the formulas of the design brief; the derivation checks out.
Viscous friction F_d = diag(fd1, fd2, fd3). C is built from M by Christoffel
symbols (analytic ``mass_partials``); with ``m2 = dM11/dq2``,
``m3 = dM11/dq3`` and ``w = (a3/2) cos(q3 - q2)``:

    C = [[(m2 q2' + m3 q3')/2,  m2 q1'/2,  m3 q1'/2],
         [-m2 q1'/2,            0,         w q3'   ],
         [-m3 q1'/2,           -w q2',     0       ]].

``th = [a1 a2 a3 a4 g1 g2 fd1 fd2 fd3]`` (kg m^2 x4, N m x2, N m s x3).

Defaults (assumptions, documented here and in ``ASSUMED_PHYSICAL``):
l1 = l2 = 0.135 m (published link lengths), m1 = m2 = 0.05 kg (within the
0.035-0.1 kg range assumed for the Touch's links), I0 = 1.0e-3 kg m^2
(turret and motors about the yaw axis), g = 9.81 m/s^2, fd1 = fd2 = fd3 =
2e-3 N m s. They give a1 = 1.0e-3, a2 = 1.215e-3, a3 = 9.11e-4,
a4 = 3.04e-4 kg m^2 (inertias of order 1e-3 kg m^2) and g1 = 0.0993,
g2 = 0.0331 N m (gravity torque of order 0.1 N m), as the notes expect.
``params_from_physical`` recomputes th for other masses and lengths.

Kinematics (task space, N_TASK = 3)
-----------------------------------
The gimbal centre in the OpenHaptics device frame (x to the user's right,
y up, z toward the user; OpenHaptics_Ref.pdf table A-1 and the Programmer's
Guide, "PHANTOM Cartesian Space"), in metres (SI; the device layer converts
OpenHaptics' mm):

    x = -sin(q1) rho,   y = y0 + h,   z = z0 + cos(q1) rho,

``geo = [l1, l2, y0, z0]``, (0, y0, z0) the shoulder (where the waist and
shoulder axes meet) in the device frame. The arm reaches from the base
*toward the user*: at q1 = 0 more reach (rho) is more z, and turning the
turret left (q1 > 0, the vendor's sign) moves the gimbal to -x. Sources:

- Carrot404/Touch_ROS_Drivers_Applications converts HD_CURRENT_TRANSFORM's
  position p (device frame) to its URDF base as (-p_x, p_z, p_y)
  (touch_driver/src/touch_driver/GeomagicProxy.cpp, ``cartPose``), and
  touch_description/urdf/touch.urdf places the device frame ``base_ref`` at
  ``rpy="1.5708 0 3.1416"`` in ``base`` (the same map): the URDF's arm
  reaches along the base's +Y, which is +z of the device. With the URDF
  chain (waist = -q1 about +Z, link 1 along +Y) this gives exactly
  x = -sin q1 rho, z = const + cos q1 rho, y = const + h.
- The vendor's joint signs (above) and frame agree: "Turet Left +" with
  the arm toward the user is x = -sin q1 rho.
- bharatm11/Geomagic_Touch_ROS_Drivers publishes the position as
  (p_x, -p_z, p_y) (omni_state.cpp, "inverting the Z-position value and
  changing Y <---> Z") next to the same URDF: that pose is the device
  frame turned 180 deg about the vertical relative to its own URDF (both x
  and z flipped), so its pose and its URDF disagree; its joint-angle map
  and joint limits are the ones used here, its Cartesian pose is not.
- Silva et al.'s formula has the same rho and h and the same structure
  (x = -sin q1 rho, horizontal reach cos q1 rho); its axes are its own
  (y the horizontal reach, z the height, handedness not stated), so its
  signs are no evidence about the device frame and are not used as such.

Before this correction the module had z = z0 - cos(q1) rho (z0 = 0.14):
its arm reached *away* from the user (more reach, less z), the mirror
image (z -> -z) of the device. x and y were right. A Cartesian force
computed in that frame and sent as HD_CURRENT_FORCE would have pushed the
wrong way along z, and the elbow range was applied to the absolute q3.

The offsets put the frame origin at a workspace-centre posture:
``DEFAULT_GEOMETRY = (0.135, 0.135, 0.0, -0.14)`` (the shoulder 140 mm
behind the origin, at its height; z0 was +0.14 with the old sign, the same
posture), so fk(q) = 0 at q = (0, q2c, q3c) with q3c = pi/2 - q2c (the two
links mirror images about the horizontal, h = 0) and
cos q2c = 0.14 / (2 * 0.135), i.e. q_c = (0, 1.0257, 0.5451) rad
(``CENTER_POSTURE``, unchanged; q3c - q2c = -0.481, inside -0.81..1.25).
This origin is the project's choice, not the device's: OpenHaptics does not
document where its origin is, and Carrot404's ``base_ref`` (their
approximation) would put the shoulder at y0 = +0.035, z0 = -0.157 m.
Per-agent ``geometry`` in a config sets other offsets; compare ``fk`` with
HD_CURRENT_POSITION once on hardware.

The thesis's task-space path (4.39), ``x_d = [40 cos(0.1 pi t),
-20 - 30 sin(0.2 pi t), -20] mm``, is in the device frame, so its numbers
keep their meaning unchanged in the corrected frame: a figure eight in the
frontal (x, y) plane, 20 mm behind the origin (away from the user). Over
the path q1 spans +-0.32, q2 0.67..1.18 and q3 0.13..0.56 rad, the
relative elbow q3 - q2 stays in -0.65..-0.54 (0.16 rad above its -0.81 stop,
the tightest margin; the waist and shoulder keep 0.57 rad or more) and
cond(J) <= 2.0. (In the old, mirrored frame the same numbers put the path
40 mm further out, at reach 0.16 m; on a real Touch, with Carrot404's
approximate origin, the thesis's path would be at reach about 0.137 m:
the corrected frame with the literal numbers, reach 0.12 m, is the closer
of the two.) tests/test_models.py solves the IK along the path and checks
this.

All functions are ``numba.njit(cache=True)``, pure, take float64 1-D arrays
and return new float64 arrays (``in_range`` a bool). Each model function ``f``
(mass ... jacobian_dir) has a twin ``f_into(..., out)`` that writes every
element of a preallocated ``out`` of the same shape instead, allocates
nothing and gives the same bits.
"""

import math

import numpy as np
import numba

from ..jit import kernel

N_DOF = 3
N_PARAMS = 9
PARAM_NAMES = ("a1", "a2", "a3", "a4", "g1", "g2", "fd1", "fd2", "fd3")
N_TASK = 3
GEOMETRY_NAMES = ("l1", "l2", "y0", "z0")

#: The assumed physical values behind DEFAULT_PARAMS (SI units).
ASSUMED_PHYSICAL = {
    "l1": 0.135, "l2": 0.135,   # m, published link lengths
    "m1": 0.05, "m2": 0.05,     # kg, assumed uniform rods
    "I0": 1.0e-3,               # kg m^2, assumed turret yaw inertia
    "g": 9.81,                  # m/s^2
    "fd": 2.0e-3,               # N m s, assumed viscous friction, each joint
}


def params_from_physical(l1, l2, m1, m2, I0, g=9.81, fd=(2.0e-3, 2.0e-3, 2.0e-3)):
    """th = (a1 a2 a3 a4 g1 g2 fd1 fd2 fd3) of two uniform rods and a turret (SI)."""
    return (
        float(I0),
        float((m1 / 3.0 + m2) * l1 * l1),
        float(m2 * l1 * l2),
        float(m2 * l2 * l2 / 3.0),
        float((m1 / 2.0 + m2) * g * l1),
        float(m2 * g * l2 / 2.0),
        float(fd[0]), float(fd[1]), float(fd[2]),
    )


DEFAULT_PARAMS = params_from_physical(
    ASSUMED_PHYSICAL["l1"], ASSUMED_PHYSICAL["l2"],
    ASSUMED_PHYSICAL["m1"], ASSUMED_PHYSICAL["m2"],
    ASSUMED_PHYSICAL["I0"], ASSUMED_PHYSICAL["g"],
    (ASSUMED_PHYSICAL["fd"],) * 3,
)
DEFAULT_GEOMETRY = (0.135, 0.135, 0.0, -0.14)

#: Joint ranges (rad), (low, high), from the URDFs (bharatm11/Geomagic_Touch_ROS_Drivers
#: omni_description/urdf/omni.urdf; Carrot404/Touch_ROS_Drivers_Applications
#: touch_description/urdf/touch.urdf): waist, shoulder, and the elbow *relative* angle
#: q3 - q2 (the URDF's elbow joint). They bound ``limit_coords(q)``, not q itself.
JOINT_RANGES = ((-0.98, 0.98), (0.0, 1.75), (-0.81, 1.25))
#: What each range bounds.
JOINT_RANGE_NAMES = ("waist q1", "shoulder q2", "elbow q3 - q2")
#: ``limit_coords(q) = LIMIT_MAP @ q``: the coordinates JOINT_RANGES bound (rows).
LIMIT_MAP = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 1.0))

_RANGE_LO = np.array([r[0] for r in JOINT_RANGES])
_RANGE_HI = np.array([r[1] for r in JOINT_RANGES])

#: The posture that DEFAULT_GEOMETRY maps to the origin (rad).
CENTER_POSTURE = (0.0, math.acos(0.14 / 0.27), math.pi / 2 - math.acos(0.14 / 0.27))


@numba.njit(cache=True)
def limit_coords(q):
    """(q1, q2, q3 - q2): the coordinates JOINT_RANGES bound, (3,)."""
    c = np.empty(3)
    c[0] = q[0]
    c[1] = q[1]
    c[2] = q[2] - q[1]
    return c


@numba.njit(cache=True)
def range_margin(q):
    """Signed distance (rad) of each of ``limit_coords(q)`` to its nearer stop, (3,); < 0 outside."""
    c = limit_coords(q)
    m = np.empty(3)
    for k in range(3):
        m[k] = min(c[k] - _RANGE_LO[k], _RANGE_HI[k] - c[k])
    return m


@numba.njit(cache=True)
def in_range(q, margin=0.0):
    """True if the posture is inside every joint range with ``margin`` (rad) to spare."""
    return range_margin(q).min() >= margin


@kernel
def mass_into(q, th, out):
    """``mass`` into ``out`` (3, 3): no allocation."""
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    a1, a2, a3, a4 = th[0], th[1], th[2], th[3]
    out[:] = 0.0
    out[0, 0] = a1 + a2 * c2 * c2 + a3 * c2 * s3 + a4 * s3 * s3
    out[1, 1] = a2
    out[2, 2] = a4
    out[1, 2] = 0.5 * a3 * np.sin(q[2] - q[1])
    out[2, 1] = out[1, 2]


@numba.njit(cache=True)
def mass(q, th):
    """Inertia matrix M(q), (3, 3)."""
    out = np.empty((3, 3))
    mass_into(q, th, out)
    return out


@kernel
def mass_partials_into(q, th, out):
    """``mass_partials`` into ``out`` (3, 3, 3): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    a2, a3, a4 = th[1], th[2], th[3]
    w = 0.5 * a3 * np.cos(q[2] - q[1])
    out[:] = 0.0
    out[1, 0, 0] = -2.0 * a2 * c2 * s2 - a3 * s2 * s3
    out[1, 1, 2] = -w
    out[1, 2, 1] = -w
    out[2, 0, 0] = a3 * c2 * c3 + 2.0 * a4 * s3 * c3
    out[2, 1, 2] = w
    out[2, 2, 1] = w


@numba.njit(cache=True)
def mass_partials(q, th):
    """dM/dq_k, (3, 3, 3); ``[0]`` is zero."""
    out = np.empty((3, 3, 3))
    mass_partials_into(q, th, out)
    return out


@kernel
def coriolis_into(q, qd, th, out):
    """``coriolis`` into ``out`` (3, 3): no allocation."""
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    a2, a3, a4 = th[1], th[2], th[3]
    m2 = -2.0 * a2 * c2 * s2 - a3 * s2 * s3   # dM11/dq2
    m3 = a3 * c2 * c3 + 2.0 * a4 * s3 * c3    # dM11/dq3
    w = 0.5 * a3 * np.cos(q[2] - q[1])        # dM23/dq3 = -dM23/dq2
    out[:] = 0.0
    out[0, 0] = 0.5 * (m2 * qd[1] + m3 * qd[2])
    out[0, 1] = 0.5 * m2 * qd[0]
    out[0, 2] = 0.5 * m3 * qd[0]
    out[1, 0] = -0.5 * m2 * qd[0]
    out[1, 2] = w * qd[2]
    out[2, 0] = -0.5 * m3 * qd[0]
    out[2, 1] = -w * qd[1]


@numba.njit(cache=True)
def coriolis(q, qd, th):
    """Christoffel C(q, q') of M, (3, 3)."""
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
    out[0] = 0.0
    out[1] = th[4] * np.cos(q[1])
    out[2] = th[5] * np.sin(q[2])


@numba.njit(cache=True)
def gravity(q, th):
    """G(q) = [0, g1 c2, g2 s3], (3,)."""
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
    S = np.sin(q[2] - q[1])
    K = np.cos(q[2] - q[1])
    v1, v2, v3 = qd[0], qd[1], qd[2]
    a1, a2, a3 = qdd[0], qdd[1], qdd[2]
    out[:] = 0.0
    out[0, 0] = a1
    out[0, 1] = c2 * c2 * a1 - 2.0 * c2 * s2 * v1 * v2
    out[0, 2] = c2 * s3 * a1 - s2 * s3 * v1 * v2 + c2 * c3 * v1 * v3
    out[0, 3] = s3 * s3 * a1 + 2.0 * s3 * c3 * v1 * v3
    out[0, 6] = v1
    out[1, 1] = a2 + c2 * s2 * v1 * v1
    out[1, 2] = 0.5 * (S * a3 + s2 * s3 * v1 * v1 + K * v3 * v3)
    out[1, 4] = c2
    out[1, 7] = v2
    out[2, 2] = 0.5 * (S * a2 - c2 * c3 * v1 * v1 - K * v2 * v2)
    out[2, 3] = a3 - s3 * c3 * v1 * v1
    out[2, 5] = s3
    out[2, 8] = v3


@numba.njit(cache=True)
def regressor(q, qd, qdd):
    """Y(q, q', q''), (3, 9), with ``Y @ th == M qdd + C qd + F_d qd + G``."""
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
    S = np.sin(q[2] - q[1])
    K = np.cos(q[2] - q[1])
    v1, v2, v3 = qd[0], qd[1], qd[2]
    a1, a2, a3 = qdd[0], qdd[1], qdd[2]
    j1, j2, j3 = qddd[0], qddd[1], qddd[2]
    v32 = v3 - v2
    # time derivatives of the trigonometric products
    c2s2 = c2 * s2
    c2s2_d = (c2 * c2 - s2 * s2) * v2
    c2c2_d = -2.0 * c2s2 * v2
    s3c3 = s3 * c3
    s3c3_d = (c3 * c3 - s3 * s3) * v3
    s3s3_d = 2.0 * s3c3 * v3
    c2s3_d = -s2 * s3 * v2 + c2 * c3 * v3
    s2s3_d = c2 * s3 * v2 + s2 * c3 * v3
    c2c3_d = -s2 * c3 * v2 - c2 * s3 * v3
    S_d = K * v32
    K_d = -S * v32
    out[:] = 0.0
    out[0, 0] = j1
    out[0, 1] = (c2c2_d * a1 + c2 * c2 * j1
                 - 2.0 * (c2s2_d * v1 * v2 + c2s2 * (a1 * v2 + v1 * a2)))
    out[0, 2] = (c2s3_d * a1 + c2 * s3 * j1
                 - s2s3_d * v1 * v2 - s2 * s3 * (a1 * v2 + v1 * a2)
                 + c2c3_d * v1 * v3 + c2 * c3 * (a1 * v3 + v1 * a3))
    out[0, 3] = (s3s3_d * a1 + s3 * s3 * j1
                 + 2.0 * (s3c3_d * v1 * v3 + s3c3 * (a1 * v3 + v1 * a3)))
    out[0, 6] = a1
    out[1, 1] = j2 + c2s2_d * v1 * v1 + 2.0 * c2s2 * v1 * a1
    out[1, 2] = 0.5 * (S_d * a3 + S * j3
                       + s2s3_d * v1 * v1 + 2.0 * s2 * s3 * v1 * a1
                       + K_d * v3 * v3 + 2.0 * K * v3 * a3)
    out[1, 4] = -s2 * v2
    out[1, 7] = a2
    out[2, 2] = 0.5 * (S_d * a2 + S * j2
                       - c2c3_d * v1 * v1 - 2.0 * c2 * c3 * v1 * a1
                       - K_d * v2 * v2 - 2.0 * K * v2 * a2)
    out[2, 3] = j3 - s3c3_d * v1 * v1 - 2.0 * s3c3 * v1 * a1
    out[2, 5] = c3 * v3
    out[2, 8] = a3


@numba.njit(cache=True)
def regressor_dot(q, qd, qdd, qddd):
    """d/dt Y(q(t), q'(t), q''(t)) along a trajectory, (3, 9)."""
    out = np.empty((3, 9))
    regressor_dot_into(q, qd, qdd, qddd, out)
    return out


@kernel
def fk_into(q, geo, out):
    """``fk`` into ``out`` (3,): no allocation."""
    l1, l2, y0, z0 = geo[0], geo[1], geo[2], geo[3]
    rho = l1 * np.cos(q[1]) + l2 * np.sin(q[2])
    h = l1 * np.sin(q[1]) - l2 * np.cos(q[2])
    out[0] = -np.sin(q[0]) * rho
    out[1] = y0 + h
    out[2] = z0 + np.cos(q[0]) * rho


@numba.njit(cache=True)
def fk(q, geo):
    """Gimbal-centre position in the OpenHaptics device frame (x right, y up, z toward the user), (3,), m."""
    out = np.empty(3)
    fk_into(q, geo, out)
    return out


@kernel
def jacobian_into(q, geo, out):
    """``jacobian`` into ``out`` (3, 3): no allocation."""
    l1, l2 = geo[0], geo[1]
    s1 = np.sin(q[0])
    c1 = np.cos(q[0])
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    rho = l1 * c2 + l2 * s3
    out[0, 0] = -c1 * rho
    out[0, 1] = s1 * l1 * s2
    out[0, 2] = -s1 * l2 * c3
    out[1, 0] = 0.0
    out[1, 1] = l1 * c2
    out[1, 2] = l2 * s3
    out[2, 0] = -s1 * rho
    out[2, 1] = -c1 * l1 * s2
    out[2, 2] = c1 * l2 * c3


@numba.njit(cache=True)
def jacobian(q, geo):
    """J(q) = df/dq, (3, 3)."""
    out = np.empty((3, 3))
    jacobian_into(q, geo, out)
    return out


@kernel
def jacobian_dir_into(q, v, geo, out):
    """``jacobian_dir`` into ``out`` (3, 3): no allocation."""
    l1, l2 = geo[0], geo[1]
    s1 = np.sin(q[0])
    c1 = np.cos(q[0])
    s2 = np.sin(q[1])
    c2 = np.cos(q[1])
    s3 = np.sin(q[2])
    c3 = np.cos(q[2])
    rho = l1 * c2 + l2 * s3
    rv = -l1 * s2 * v[1] + l2 * c3 * v[2]   # d(rho) along v
    out[0, 0] = s1 * v[0] * rho - c1 * rv
    out[0, 1] = l1 * (c1 * v[0] * s2 + s1 * c2 * v[1])
    out[0, 2] = l2 * (-c1 * v[0] * c3 + s1 * s3 * v[2])
    out[1, 0] = 0.0
    out[1, 1] = -l1 * s2 * v[1]
    out[1, 2] = l2 * c3 * v[2]
    out[2, 0] = -c1 * v[0] * rho - s1 * rv
    out[2, 1] = l1 * (s1 * v[0] * s2 - c1 * c2 * v[1])
    out[2, 2] = -l2 * (s1 * v[0] * c3 + c1 * s3 * v[2])


@numba.njit(cache=True)
def jacobian_dir(q, v, geo):
    """sum_k dJ/dq_k v_k, the derivative of J along v (dJ/dt for v = q'), (3, 3)."""
    out = np.empty((3, 3))
    jacobian_dir_into(q, v, geo, out)
    return out
