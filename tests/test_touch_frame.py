"""touch3's Cartesian frame and joint ranges against the public sources.

The OpenHaptics device frame: x to the user's right, y up, z toward the user
(OpenHaptics API reference, table A-1, HD_CURRENT_POSITION: "facing the device
base. Right is +x, up is +y, toward user is +z"). Joint signs: the same table,
HD_CURRENT_JOINT_ANGLES "For PHANTOM devices: Turet Left +, Thigh Up +, Shin Up +"
(danepowell/openhaptics, usr/share/3DTouch/doc/OpenHaptics_Ref.pdf). The arm
reaches from the base toward the user (the URDFs' arm reaches along the base's
+Y, which Carrot404/Touch_ROS_Drivers_Applications maps to the device's +z).

Each direction is pinned by a joint motion whose meaning those sources give,
not by reading touch3.fk's formula back.
"""
import math

import numpy as np
import pytest

from elsync_rt.models import touch3

GEO = np.array(touch3.DEFAULT_GEOMETRY)
QC = np.array(touch3.CENTER_POSTURE)
D = 0.05  # rad, a small joint motion


def fk(q):
    return touch3.fk(np.asarray(q, dtype=float), GEO)


# ---------------------------------------------------------------- directions

def test_retracting_the_arm_away_from_the_user_lowers_z():
    """Waist at 0, links mirror images (the centre posture): thigh up by d and shin down by d
    ("Thigh Up +", "Shin Up +") folds the elbow symmetrically, so the gimbal moves straight
    back toward the base along the arm, i.e. away from the user: z falls, x and y stay."""
    assert QC[0] == 0.0
    dx = fk(QC + [0.0, D, -D]) - fk(QC)
    assert dx[2] < -5e-3                                  # > 5 mm away from the user
    assert abs(dx[0]) < 1e-12 and abs(dx[1]) < 1e-12
    # and the opposite motion (unfolding, the arm reaching out toward the user) raises z
    assert (fk(QC + [0.0, -D, D]) - fk(QC))[2] > 5e-3
    # the arm is in front of the shoulder, on the user's side: the gimbal's z exceeds the shoulder's
    assert fk(QC)[2] - GEO[3] > 0.1


def test_raising_the_stylus_raises_y():
    """Waist at 0: thigh up and shin up by the same angle (elbow q3 - q2 fixed) turn the whole
    arm upwards about the shoulder; at the centre posture the gimbal is level with the shoulder,
    so it rises straight up: y grows, x and z (to first order) do not change."""
    dx = fk(QC + [0.0, D, D]) - fk(QC)
    assert dx[1] > 5e-3
    assert abs(dx[0]) < 1e-12 and abs(dx[2]) < 0.1 * dx[1]
    # each of the two "up" joints alone raises the stylus too
    assert (fk(QC + [0.0, D, 0.0]) - fk(QC))[1] > 0
    assert (fk(QC + [0.0, 0.0, D]) - fk(QC))[1] > 0


def test_turning_the_waist_to_the_right_raises_x():
    """"Turet Left +": turning the turret to the user's right is q1 < 0, and it moves the
    gimbal to the right (+x); left moves it to -x. The height does not change."""
    right = fk(QC + [-D, 0.0, 0.0]) - fk(QC)
    left = fk(QC + [D, 0.0, 0.0]) - fk(QC)
    assert right[0] > 5e-3 and left[0] < -5e-3
    assert abs(right[1]) < 1e-12 and abs(left[1]) < 1e-12


def test_jacobian_signs_at_the_centre():
    """The same facts as signs of J at the centre posture (waist at 0)."""
    J = touch3.jacobian(QC, GEO)
    assert J[0, 0] < 0                          # q1 up (left) -> x down
    assert J[1, 1] > 0 and J[1, 2] > 0          # thigh up, shin up -> y up
    assert J[2, 1] < 0 and J[2, 2] > 0          # thigh up pulls back, shin up swings out (toward user)


# ------------------------------------------------------------- against a URDF

def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rpy(r, p, y):
    return _rot("z", y) @ _rot("y", p) @ _rot("x", r)


def carrot404_device_position(q):
    """The gimbal centre in the device frame from Carrot404/Touch_ROS_Drivers_Applications'
    touch_description/urdf/touch.urdf (joint origins and axes as written there), with their
    driver's joint map (GeomagicProxy.cpp: waist = -q1, shoulder = q2, elbow = q3 - q2) and
    their device frame base_ref (origin (0, 0.157, 0.090), rpy (1.5708, 0, 3.1416) in base,
    the same map as their cartPose = (-p_x, p_z, p_y))."""
    chain = [  # (origin xyz, origin rpy, axis, joint angle)
        ((0, 0, 0.09), (0, 0, 0), "z", -q[0]),                 # joint1_waist
        ((-0.0075, 0, 0.035), (0, 0, 0), "x", q[1]),           # joint2_shoulder
        ((0.0075, 0.134, 0), (-1.5, 0, 0), "x", q[2] - q[1]),  # joint3_elbow
    ]
    R, p = np.eye(3), np.zeros(3)
    for xyz, rpy, axis, ang in chain:
        p = p + R @ np.array(xyz, dtype=float)
        R = R @ _rpy(*rpy) @ _rot(axis, ang)
    p = p + R @ np.array([0, 0.1325, 0.0])                     # eef_fixed: the gimbal centre
    R_ref = _rpy(1.5708, 0, 3.1416)
    return R_ref.T @ (p - np.array([0, 0.157, 0.090]))


def test_fk_is_the_urdf_chain_in_the_device_frame():
    """touch3.fk with the URDF's own numbers (l1 = 0.134, l2 = 0.1325, shoulder at y0 = 0.035,
    z0 = -0.157 in base_ref, and the elbow joint's -1.5 rad where touch3 has -pi/2, an
    absolute-elbow zero offset of pi/2 - 1.5 = 0.071 rad) *is* the URDF chain: same axes,
    same signs. (base_ref's rpy is rounded to 1e-5 rad: 3e-6 m at most.)"""
    geo_urdf = np.array([0.134, 0.1325, 0.035, -0.157])
    off = math.pi / 2 - 1.5
    rng = np.random.default_rng(5)
    for _ in range(50):
        c = rng.uniform([-0.95, 0.02, -0.78], [0.95, 1.73, 1.22])   # inside the ranges
        q = np.array([c[0], c[1], c[2] + c[1]])
        x_urdf = carrot404_device_position(q)
        np.testing.assert_allclose(touch3.fk(q + [0, 0, off], geo_urdf), x_urdf, rtol=0, atol=5e-6)
        # and with touch3's own geometry the displacements agree in sign and roughly in size
        dq = rng.normal(0, 0.05, 3)
        d_model = fk(q + dq) - fk(q)
        d_urdf = carrot404_device_position(q + dq) - x_urdf
        assert np.dot(d_model, d_urdf) > 0.9 * np.linalg.norm(d_model) * np.linalg.norm(d_urdf)


def test_bharatm11_pose_is_the_urdf_turned_half_a_turn():
    """bharatm11/Geomagic_Touch_ROS_Drivers publishes the position as (p_x, -p_z, p_y)
    next to the same URDF (omni_state.cpp). Read back through that map, the URDF's arm would
    reach toward -z and turn right for q1 > 0: both contradict the vendor's frame and
    "Turet Left +", which is why touch3 follows Carrot404's map (above), not that pose."""
    q = QC + [0.2, 0.0, 0.0]
    p_ros = np.array([0.0, 0.157, 0.090]) + _rpy(1.5708, 0, 3.1416) @ carrot404_device_position(q)
    x_bh = np.array([p_ros[0], p_ros[2], -p_ros[1]])        # invert (p_x, -p_z, p_y)
    x_mod = fk(q)
    assert np.sign(x_bh[0]) != np.sign(x_mod[0])              # x flipped
    assert x_bh[2] < 0 < x_mod[2] - GEO[3]                     # reach toward -z there, +z here


# ------------------------------------------------------------------- ranges

def test_joint_ranges_bound_the_relative_elbow():
    """JOINT_RANGES bound (q1, q2, q3 - q2): the URDFs' elbow joint is q3 - q2."""
    assert touch3.JOINT_RANGES == ((-0.98, 0.98), (0.0, 1.75), (-0.81, 1.25))
    assert touch3.JOINT_RANGE_NAMES[2] == "elbow q3 - q2"
    L = np.array(touch3.LIMIT_MAP)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-2, 2, 3)
        np.testing.assert_array_equal(touch3.limit_coords(q), [q[0], q[1], q[2] - q[1]])
        np.testing.assert_allclose(L @ q, touch3.limit_coords(q), rtol=0, atol=1e-15)
    # absolute q3 = 1.4 is above 1.25, but the elbow's opening q3 - q2 = 0.9 is fine
    assert touch3.in_range(np.array([0.0, 0.5, 1.4]))
    # absolute q3 = 0.2 is inside -0.81..1.25, but the elbow is folded past its stop
    q = np.array([0.0, 1.5, 0.2])
    assert not touch3.in_range(q)
    assert touch3.range_margin(q)[2] == pytest.approx(-0.49)
    np.testing.assert_allclose(touch3.range_margin(np.array([0.5, 0.2, 0.1])), [0.48, 0.2, 0.71])
    assert not touch3.in_range(np.array([1.0, 0.5, 0.5]))        # waist
    assert not touch3.in_range(np.array([0.0, -0.1, 0.0]))       # shoulder
    assert touch3.in_range(QC, 0.3) and not touch3.in_range(QC, 0.35)


def test_elbow_range_is_a_reach_band():
    """q3 - q2 in -0.81..1.25 is a shoulder-to-gimbal distance of 0.100..0.267 m (l1 = l2)."""
    for rel, dist in ((-0.81, 0.1003), (1.25, 0.2666)):
        q = np.array([0.0, 0.7, 0.7 + rel])
        x = fk(q)
        d = math.hypot(x[1] - GEO[2], x[2] - GEO[3])
        assert d == pytest.approx(dist, abs=2e-4)


# ------------------------------------------- the Touch scenarios within the vendor limits

def test_sustained_force_definition():
    """Sustained |F| = the larger of the 1 s moving RMS (zero before the start) and the 1 s
    exponential RMS (the Touch driver's limiter) of |F|."""
    from devices import touchspec as ts

    dt = 1e-3
    F = np.zeros((4000, 3))
    F[:, 1] = 0.5
    F[1000:1200, 0] = 3.0                                     # a 0.2 s burst of 3 N
    mr, er = ts.moving_rms(F, dt), ts.exponential_rms(F, dt)
    assert mr[499] == pytest.approx(0.5 * math.sqrt(0.5))     # half a window of 0.5 N
    assert mr[1999] == pytest.approx(math.sqrt(0.25 + 0.2 * 9.0))
    assert mr.max() == pytest.approx(math.sqrt(0.25 + 0.2 * 9.0))
    assert er.max() < mr.max() and 0.5 < er[-1] < 0.62           # the burst decays with tau = 1 s
    assert ts.sustained_force_n(F, dt) == pytest.approx(mr.max())
    np.testing.assert_allclose(ts.moving_rms(np.linalg.norm(F, axis=1), dt), mr)


@pytest.mark.parametrize("sync", [True, False])
def test_touch_scenarios_stay_within_the_vendor_limits(sync):
    """ch3_exp and ch4_exp command (before any clamp) less than the per-joint torque clamp,
    and ch4_exp's force stays under the peak force and its sustained value under the
    continuous force; ch4_exp's postures stay inside the joint ranges (elbow on q3 - q2)."""
    from conftest import simulated
    from devices.touchspec import (TOUCH_EXAMPLE_TORQUE_CLAMP_NM, TOUCH_CONTINUOUS_FORCE_N,
                                   TOUCH_PEAK_FORCE_N, sustained_force_n)

    r3 = simulated("ch3_exp", sync)
    assert np.all(np.abs(r3.tau).max(axis=(0, 1)) < 0.9 * np.array(TOUCH_EXAMPLE_TORQUE_CLAMP_NM[:2]))
    r4 = simulated("ch4_exp", sync)
    assert np.all(np.abs(r4.tau).max(axis=(0, 1)) < 0.6 * np.array(TOUCH_EXAMPLE_TORQUE_CLAMP_NM))
    assert np.linalg.norm(r4.force, axis=2).max() < 0.5 * TOUCH_PEAK_FORCE_N
    sustained = max(sustained_force_n(r4.force[i], r4.scenario.dt) for i in range(r4.force.shape[0]))
    assert sustained < 0.9 * TOUCH_CONTINUOUS_FORCE_N, sustained
    assert min(touch3.range_margin(q).min() for qs in r4.q for q in qs[::50]) > 0.15
