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
    "TOUCH_BASE_TORQUE_LIMIT_NM",
    "TOUCH_GIMBAL_TORQUE_LIMIT_NM",
    "TOUCH_PEAK_FORCE_N",
    "TOUCH_CONTINUOUS_FORCE_N",
    "JOINT_TORQUE_HD_PER_NM",
    "POSITION_M_PER_HD",
    "TOUCH_SUSTAINED_WINDOW_S",
    "moving_rms",
    "exponential_rms",
    "sustained_force_n",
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
