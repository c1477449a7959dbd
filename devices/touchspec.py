"""What the 3D Systems Touch (Phantom Omni) is, in one place: its limits and units.

Everything here comes from public vendor material; the source is named on
each constant.  The Touch driver (:mod:`devices.touch`), the simulated Touch
(:mod:`devices.sim`), the configuration checks and ``elsync device check``
read these, so a limit is written once.

Sources (public):
- OpenHaptics 3.x examples and headers as vendored in the GitHub repository
  danepowell/openhaptics: usr/include/HD/hdDefines.h,
  usr/share/3DTouch/examples/HD/console/CommandJointTorque/CommandJointTorque.cpp,
  .../ErrorHandling/ErrorHandling.c, .../Calibration/Calibration.c.
- The Touch data sheet (3D Systems): peak force 3.3 N, continuous 0.88 N.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "TOUCH_EXAMPLE_TORQUE_CLAMP_NM",
    "TOUCH_EXAMPLE_GIMBAL_TORQUE_CLAMP_NM",
    "TOUCH_LINK_LENGTHS_M",
    "TOUCH_TIP_FORCE_DAMPING_M",
    "TOUCH_PEAK_FORCE_N",
    "TOUCH_CONTINUOUS_FORCE_N",
    "JOINT_TORQUE_HD_PER_NM",
    "POSITION_M_PER_HD",
    "TOUCH_SUSTAINED_WINDOW_S",
    "moving_rms",
    "exponential_rms",
    "sustained_force_n",
    "equivalent_tip_force",
]

#: Per-joint torque clamp (waist, shoulder, elbow), N m: the clamp of the vendor's
#: CommandJointTorque example, not a device rating.  The example clamps
#: HD_CURRENT_JOINT_TORQUE to its ``nominalBaseTorque(200.0,350.0,200.0); //mNm``
#: ("// Clamp the base torques to the nominal values."), and its help text calls the
#: figures "Max Base Torque Commanded by this Demo = {200.0,350.0,200.0}mNm"
#: (danepowell/openhaptics, usr/share/3DTouch/examples/HD/console/CommandJointTorque/
#: CommandJointTorque.cpp).  No public vendor document rates the Touch's joint torques:
#: its force ratings are HD_NOMINAL_MAX_FORCE (peak) and HD_NOMINAL_MAX_CONTINUOUS_FORCE
#: (continuous), both at the tip; the Touch driver holds the equivalent tip force of a
#: joint command, J(q)^-T tau, to the continuous one (devices.touch.limit_sustained_joint).
#: The project clamps joint commands to these figures as a conservative per-joint bound.
TOUCH_EXAMPLE_TORQUE_CLAMP_NM = (0.200, 0.350, 0.200)
#: Gimbal torque clamp of the same example, N m: ``maxGimbalTorque(188.0,188.0,48.0); //mNm``,
#: "Max Gimbal Torque Commanded by this Demo".  The gimbal is not actuated on a Touch; kept
#: for completeness.
TOUCH_EXAMPLE_GIMBAL_TORQUE_CLAMP_NM = (0.188, 0.188, 0.048)
#: Link lengths l1, l2 (m) of the Jacobian the joint-mode sustained limit uses: the published
#: 0.135 m of elsync_rt/models/touch3.py (``DEFAULT_GEOMETRY[:2]``; devices/ does not import
#: elsync_rt, tests/test_touch_sustained.py checks they agree).
TOUCH_LINK_LENGTHS_M = (0.135, 0.135)
#: Damping lambda (m) of the equivalent tip force of a joint torque,
#: ``F = (J J^T + lambda^2 I)^-1 J tau`` (damped least squares; lambda = 0 is J^-T tau).
#: 1 mm, small against the Jacobian's singular values: with J = U S V^T the damped force is
#: the exact one with each component scaled by s^2 / (s^2 + lambda^2), so it is within
#: 0.11 % of J^-T tau wherever the smallest singular value is >= 30 mm (the whole joint range
#: except the arm raised over the waist axis, reach rho < 30 mm; the postures of ch3_exp and
#: ch4_exp have >= 73 mm: under 0.02 %).  Near a singular posture (rho -> 0, or the elbow at +-90 deg from
#: link 1, outside its range) J^-T tau blows up; the damped force stays finite, at most
#: |tau| / (2 lambda) = 500 N per N m (a distance lambda from it), so the limiter there scales
#: the command down hard (the safe side), and it is continuous in q (no switch between two
#: formulas).  Exactly at the singular posture the damped force has no part along the singular
#: direction (no tip force balances a waist torque with the wrist on the waist axis): a 0.2 N m
#: waist torque reads under 0.88 N only within 4.4 um of the axis, far below the Touch's 55 um
#: resolution at the tip; the per-joint clamp bounds it there as everywhere.
TOUCH_TIP_FORCE_DAMPING_M = 1e-3
#: Peak force (N), used when the library does not report HD_NOMINAL_MAX_FORCE.
TOUCH_PEAK_FORCE_N = 3.3
#: Continuous force (N), used when the library does not report
#: HD_NOMINAL_MAX_CONTINUOUS_FORCE.
TOUCH_CONTINUOUS_FORCE_N = 0.88
#: HD_CURRENT_JOINT_TORQUE units per N m: the vendor's CommandJointTorque example
#: commands joint torques in mN m.
JOINT_TORQUE_HD_PER_NM = 1000.0
#: metres per HD_CURRENT_POSITION unit (mm, hdDefines.h).
POSITION_M_PER_HD = 1e-3

#: Window (s) of the "sustained" force: the continuous-force rating is compared
#: with the RMS of |F| over this window.  The data sheet gives no window; 1 s is
#: the project's choice (a thousand servo periods, short against the motors'
#: thermal time constants, so it is conservative: every 1 s stretch must respect
#: the continuous rating, not only the whole run's average).  The Touch driver's
#: limiter (devices.touch.limit_sustained) uses the exponential form with this
#: time constant; the configs' evidence reports both forms and the larger.
TOUCH_SUSTAINED_WINDOW_S = 1.0


def moving_rms(signal, dt: float, window_s: float = TOUCH_SUSTAINED_WINDOW_S) -> np.ndarray:
    """Trailing moving RMS of a sampled signal over ``window_s`` (s), sample period ``dt``.

    ``signal``: shape (T,) (a magnitude) or (T, k) (a vector per sample: its
    Euclidean norm is taken).  Returns (T,).  Before the first sample the signal
    is taken as zero (no force before the start), so every value is an RMS over a
    full window, as the exponential form below starts from zero.
    """
    x = np.asarray(signal, dtype=float)
    sq = (x * x).sum(axis=1) if x.ndim == 2 else x * x
    n = max(1, int(round(window_s / dt)))
    c = np.concatenate([[0.0], np.cumsum(sq)])
    idx = np.arange(1, sq.size + 1)
    lo = np.maximum(idx - n, 0)
    return np.sqrt(np.maximum(c[idx] - c[lo], 0.0) / n)


def exponential_rms(signal, dt: float, tau_s: float = TOUCH_SUSTAINED_WINDOW_S) -> np.ndarray:
    """Exponential RMS, ``ms_k = (1 - a) ms_(k-1) + a |x_k|^2`` with ``a = dt / tau_s`` from
    ``ms = 0``: the mean the Touch driver's sustained-force limiter keeps.  Shapes as
    :func:`moving_rms`."""
    x = np.asarray(signal, dtype=float)
    sq = (x * x).sum(axis=1) if x.ndim == 2 else x * x
    a = min(1.0, dt / tau_s)
    out = np.empty(sq.size)
    ms = 0.0
    for k, v in enumerate(sq):
        ms = (1.0 - a) * ms + a * v
        out[k] = ms
    return np.sqrt(out)


def sustained_force_n(force, dt: float, window_s: float = TOUCH_SUSTAINED_WINDOW_S) -> float:
    """The sustained force of a run (N): the largest ``window_s`` moving RMS of |F| or
    exponential RMS with that time constant, whichever is larger -- the figure to compare
    with :data:`TOUCH_CONTINUOUS_FORCE_N`.  ``force``: (T, 3) Cartesian force samples (N)."""
    return float(max(moving_rms(force, dt, window_s).max(), exponential_rms(force, dt, window_s).max()))


def equivalent_tip_force(q, tau, links=TOUCH_LINK_LENGTHS_M,
                         damping_m: float = TOUCH_TIP_FORCE_DAMPING_M) -> np.ndarray:
    """The tip force (N) equivalent to joint torques ``tau`` (N m) at joint angles ``q`` (rad,
    OpenHaptics' HD_CURRENT_JOINT_ANGLES: waist, shoulder, absolute elbow), in the device frame:
    ``F = (J J^T + lambda^2 I)^-1 J tau`` with J = elsync_rt.models.touch3's Jacobian and lambda =
    ``damping_m`` (:data:`TOUCH_TIP_FORCE_DAMPING_M`; 0 gives J^-T tau).  The figure the Touch
    driver's joint-mode sustained limit holds at HD_NOMINAL_MAX_CONTINUOUS_FORCE, for analysis:
    ``q``, ``tau`` of shape (3,) or (T, 3) (a shorter ``tau``, e.g. a two-joint model's, is
    padded with zero torque).  numpy; the driver's compiled twin is
    devices.touch.joint_tip_force."""
    q = np.asarray(q, dtype=float)
    tau = np.asarray(tau, dtype=float)
    one = q.ndim == 1
    q, tau = np.atleast_2d(q), np.atleast_2d(tau)
    if tau.shape[1] < 3:
        tau = np.concatenate([tau, np.zeros((tau.shape[0], 3 - tau.shape[1]))], axis=1)
    l1, l2 = links
    s1, c1 = np.sin(q[:, 0]), np.cos(q[:, 0])
    s2, c2 = np.sin(q[:, 1]), np.cos(q[:, 1])
    s3, c3 = np.sin(q[:, 2]), np.cos(q[:, 2])
    rho = l1 * c2 + l2 * s3
    J = np.zeros((q.shape[0], 3, 3))
    J[:, 0, 0] = -c1 * rho
    J[:, 0, 1] = s1 * l1 * s2
    J[:, 0, 2] = -s1 * l2 * c3
    J[:, 1, 1] = l1 * c2
    J[:, 1, 2] = l2 * s3
    J[:, 2, 0] = -s1 * rho
    J[:, 2, 1] = -c1 * l1 * s2
    J[:, 2, 2] = c1 * l2 * c3
    M = J @ J.transpose(0, 2, 1) + damping_m * damping_m * np.eye(3)
    F = np.linalg.solve(M, (J @ tau[:, :, None]))[:, :, 0]
    return F[0] if one else F
