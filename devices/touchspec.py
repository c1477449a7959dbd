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

__all__ = [
    "TOUCH_BASE_TORQUE_LIMIT_NM",
    "TOUCH_GIMBAL_TORQUE_LIMIT_NM",
    "TOUCH_PEAK_FORCE_N",
    "TOUCH_CONTINUOUS_FORCE_N",
    "JOINT_TORQUE_HD_PER_NM",
    "POSITION_M_PER_HD",
]

#: Base joint torque limits (waist, shoulder, elbow), N m.  CommandJointTorque.cpp
#: clamps HD_CURRENT_JOINT_TORQUE to (200, 350, 200) mN m, its "nominal base
#: torque" (danepowell/openhaptics, usr/share/3DTouch/examples/HD/console/
#: CommandJointTorque/CommandJointTorque.cpp).
TOUCH_BASE_TORQUE_LIMIT_NM = (0.200, 0.350, 0.200)
#: Gimbal torque limits, N m (same example: (188, 188, 48) mN m).  The gimbal is
#: not actuated on a Touch; kept for completeness.
TOUCH_GIMBAL_TORQUE_LIMIT_NM = (0.188, 0.188, 0.048)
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
