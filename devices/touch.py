"""3D Systems Touch (Phantom Omni) through the OpenHaptics HD API, with a native servo callback.

:class:`TouchDevice` implements the :class:`~devices.base.Device` protocol.
It loads ``libHD.so`` (or any library exporting the same functions, e.g. the
stand-in built by :func:`devices.hdbuild.build_standin`) with ``ctypes.CDLL``
and declares ``argtypes``/``restype`` for every function it calls.

The servo path never waits for Python
-------------------------------------
The callback registered with ``hdScheduleAsynchronous`` is C
(``hd_servo.c``, built with the system compiler on first use and cached, see
:func:`devices.hdbuild.build_servo`); it takes no GIL and no lock.  It trades
data with the Python loop through a lock-free shared block: each frame's
sample (joint angles, gimbal angles, position, frame count, the frame's
CLOCK_MONOTONIC time and the previous frame's hdGetSchedulerTimeStamp) under
a seqlock, and the loop's latest command, stamped with the loop tick that
wrote it and the time of the write.  :meth:`TouchDevice.wait_frame` sleeps in
C (GIL released) until the callback publishes the next frame, so a loop can be
driven by the device's own scheduler.

Device-side watchdog and errors by class (see ``hd_servo.c`` for the vendor
sources): the callback outputs zero whenever the command is older than
``command_timeout_s`` (default 3 ms) and resumes by itself on a fresh one;
HD_WARM_MOTORS turns forces off until the device stops reporting it; force
and velocity errors zero the next frame, then the output ramps back over
``force_error_ramp_s`` (50 ms), and they latch only after
``force_error_limit`` of them within ``force_error_window_s``; a device fault
(the hardware watchdog cutting forces) zeroes the output until it clears and
latches if it does not clear within ``device_fault_clear_s``; scheduler-class
errors (comm, comm config, timer, priority, scheduler full), any other HD
error and a non-finite reading latch.  Every HD code seen is counted
(:meth:`counters`), and what happened is reported as events
(:meth:`poll_events`).  Servo liveness: a frame count that stops advancing for
more than ``stall_timeout_s`` (confirmed once more a period later, so a pause
of the whole machine is not taken for a stalled servo) latches
``DEV_STALLED``.

Lifecycle (the vendor's order: Calibration.c, ErrorHandling.c in the OpenHaptics examples)
--------------------------------------------------------------------------------------
``start()``: ``hdInitDevice(name)`` -> ``hdMakeCurrentDevice`` -> every state
query (model, nominal max and continuous force, ``HD_CALIBRATION_STYLE``):
from the application thread they are safe only while the scheduler is not
running -> ``hdEnable(HD_FORCE_OUTPUT)`` -> ``hdSetSchedulerRate`` ->
``hdStartScheduler`` -> calibration as Calibration.c does it, one frame per
tick: ``hdCheckCalibration`` inside a frame in one synchronous callback; on
NEEDS_UPDATE ``hdUpdateCalibration`` (the preferred supported style: auto over
inkwell over encoder reset) in a callback of its own, without a frame, and the
state read again in a later tick; NEEDS_MANUAL_INPUT: refuse with
``DEV_NOT_CALIBRATED`` (put the stylus in the inkwell) -> the first sample
(synchronous) -> schedule the native servo callback -> arm its SIGINT/SIGTERM
handler -> wait for its first frames.  Every step is checked with
``hdGetError``; a failure tears down what was set up and raises
:class:`~devices.base.DeviceError` with the HD code and name.

One error stack (OpenHaptics_ProgGuide.pdf, "Error Handling"): errors the
servo callback finds on the stack before its own first call of a tick are not
its own; an application-thread call's error is handed back and reported by the
call's check (never latching the servo), and a device-class error the
application pops is handed to the servo callback.  The device's transients
(warm motors, force and velocity errors, a device fault) never fail start().

One Touch per process: OpenHaptics has one scheduler per process and this
driver's servo callback serves one device; a second ``start()`` in the process
is refused with ``DEV_SCHEDULER_BUSY``.  Run one agent process per device.

``stop()``: zero the output and wait for a frame that sends it ->
``hdStopScheduler`` -> ``hdUnschedule`` -> ``hdMakeCurrentDevice`` ->
``hdDisable(HD_FORCE_OUTPUT)`` -> ``hdDisableDevice``.  Idempotent; safe after
errors and after a failed start; SIGINT/SIGTERM during it are held until it is
done.  The first SIGINT or SIGTERM after start() already zeroes the output at
the next servo frame (a native handler in front of Python's).

Units, frame, limits
--------------------
Joint mode: ``q`` = HD_CURRENT_JOINT_ANGLES (rad; waist, shoulder, elbow, the
elbow measured absolutely); commands in N m, sent as HD_CURRENT_JOINT_TORQUE
in mN m.  Cartesian mode: HD_CURRENT_POSITION in m (from mm) in OpenHaptics'
device frame (x right, y up, z toward the user); commands in N
(HD_CURRENT_FORCE).  Limits (:mod:`devices.touchspec`): joint torques at most
(0.200, 0.350, 0.200) N m per joint, the clamp of the vendor's CommandJointTorque
example (not a rating of the device); Cartesian force per axis and in norm at
most HD_NOMINAL_MAX_FORCE; and in both modes the sustained tip force (the 1 s
exponential RMS of ``|F|``; in joint mode F is the command's equivalent tip
force J(q)^-T tau) at most HD_NOMINAL_MAX_CONTINUOUS_FORCE, the device's only
continuous rating.
User ``limits`` may be lower, never higher (they are capped).

Registered as device type ``touch`` (:mod:`devices.registry`), a
:class:`~devices.base.ServoDriven` device: its settings are the config keys
``library``, ``name``, the watchdog and error settings and ``calibrate``
(:data:`TOUCH_SETTINGS`); its vendor limits :data:`TOUCH_LIMITS`.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import math
import signal
import threading
import time
import weakref
from ctypes import (CFUNCTYPE, POINTER, Structure, byref, c_char_p, c_double, c_int, c_int32, c_int64,
                    c_uint, c_uint32, c_uint64, c_ulong, c_ushort, c_void_p)

import numpy as np
from numba import njit

from .base import (
    DEV_LIBRARY_INVALID,
    DEV_LIBRARY_NOT_FOUND,
    DEV_NOT_CALIBRATED,
    DEV_NOT_STARTED,
    DEV_SCHEDULER_BUSY,
    DEV_SERVO_UNAVAILABLE,
    DEV_STALLED,
    DEV_TIMEOUT,
    HD_COMM_CONFIG_ERROR,
    HD_COMM_ERROR,
    HD_DEVICE_FAULT,
    HD_EXCEEDED_MAX_FORCE,
    HD_EXCEEDED_MAX_FORCE_IMPULSE,
    HD_EXCEEDED_MAX_VELOCITY,
    HD_FORCE_ERROR,
    HD_INVALID_PRIORITY,
    HD_INVALID_VALUE,
    HD_SCHEDULER_FULL,
    HD_TIMER_ERROR,
    HD_WARM_MOTORS,
    HD_SUCCESS,
    Clamp,
    Device,
    DeviceError,
    ServoDriven,
    as_limits,
    error_name,
)
from .registry import DeviceSetup, DeviceType, Setting, VendorLimits, register
from .touchspec import (JOINT_TORQUE_HD_PER_NM, POSITION_M_PER_HD, TOUCH_CONTINUOUS_FORCE_N,
                        TOUCH_EXAMPLE_TORQUE_CLAMP_NM, TOUCH_LINK_LENGTHS_M, TOUCH_PEAK_FORCE_N,
                        TOUCH_TIP_FORCE_DAMPING_M)

__all__ = [
    "TouchDevice",
    "TOUCH",
    "TOUCH_SETTINGS",
    "TOUCH_LIMITS",
    "HDErrorInfo",
    "HDCallback",
    "load_hd_library",
    "JOINT_TORQUE_HD_PER_NM",
    "POSITION_M_PER_HD",
    "TOUCH_PEAK_FORCE_N",
    "EVENT_NAMES",
    "CALIBRATION_STATE_NAMES",
    "calibration_style_names",
]

# --- HD constants (hdDefines.h, hdScheduler.h) --------------------------------
HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_INKWELL_SWITCH = 0x2002
HD_CURRENT_POSITION = 0x2050            # mm
HD_CURRENT_JOINT_ANGLES = 0x2100        # rad
HD_CURRENT_GIMBAL_ANGLES = 0x2150       # rad
HD_DEVICE_MODEL_TYPE = 0x2501
HD_DEVICE_SERIAL_NUMBER = 0x2504
HD_CALIBRATION_STYLE = 0x2555
HD_UPDATE_RATE = 0x2600
HD_INSTANTANEOUS_UPDATE_RATE = 0x2601
HD_NOMINAL_MAX_FORCE = 0x2603           # N
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604  # N
HD_CURRENT_FORCE = 0x2700               # N
HD_CURRENT_JOINT_TORQUE = 0x2703        # mN m
HD_FORCE_OUTPUT = 0x4000
HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
HD_CALIBRATION_ENCODER_RESET = 1 << 0
HD_CALIBRATION_AUTO = 1 << 1
HD_CALIBRATION_INKWELL = 1 << 2
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 65535
HD_DEFAULT_SCHEDULER_PRIORITY = 32767
HD_WAIT_CHECK_STATUS = 0

CALIBRATION_STATE_NAMES = {HD_CALIBRATION_OK: "OK", HD_CALIBRATION_NEEDS_UPDATE: "NEEDS_UPDATE",
                           HD_CALIBRATION_NEEDS_MANUAL_INPUT: "NEEDS_MANUAL_INPUT"}
_STYLE_NAMES = ((HD_CALIBRATION_AUTO, "AUTO"), (HD_CALIBRATION_INKWELL, "INKWELL"),
                (HD_CALIBRATION_ENCODER_RESET, "ENCODER_RESET"))


def calibration_style_names(styles: int) -> list[str]:
    """Names of the styles in the HD_CALIBRATION_STYLE bit mask, preferred first."""
    return [name for bit, name in _STYLE_NAMES if styles & bit]


#: events of the native callback (hd_servo.c)
EVENT_NAMES = {1: "command_stale_begin", 2: "command_stale", 3: "warm_motors_begin", 4: "warm_motors_end",
               5: "force_error", 6: "device_fault_begin", 7: "device_fault_end", 8: "fault", 9: "hd_error"}
_EPISODE_ENDS = (2, 4, 7)  # events that close a stale / warm / device-fault episode: they carry its length


class HDErrorInfo(Structure):
    """``typedef struct { HDerror errorCode; int internalErrorCode; HHD hHD; }``
    (12 bytes), returned BY VALUE by ``hdGetError``."""
    _fields_ = [("errorCode", c_uint), ("internalErrorCode", c_int), ("hHD", c_uint)]


#: ``HDCallbackCode (HDCALLBACK *)(void *)``; HDCALLBACK is stdcall = cdecl on x86-64.
HDCallback = CFUNCTYPE(c_uint, c_void_p)

_PROTOTYPES: dict[str, tuple[object, list]] = {
    "hdInitDevice": (c_uint, [c_char_p]),
    "hdDisableDevice": (None, [c_uint]),
    "hdMakeCurrentDevice": (None, [c_uint]),
    "hdBeginFrame": (None, [c_uint]),
    "hdEndFrame": (None, [c_uint]),
    "hdGetError": (HDErrorInfo, []),
    "hdGetErrorString": (c_char_p, [c_uint]),
    "hdEnable": (None, [c_uint]),
    "hdDisable": (None, [c_uint]),
    "hdGetDoublev": (None, [c_uint, POINTER(c_double)]),
    "hdSetDoublev": (None, [c_uint, POINTER(c_double)]),
    "hdSetSchedulerRate": (None, [c_ulong]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdScheduleAsynchronous": (c_ulong, [HDCallback, c_void_p, c_ushort]),
    "hdScheduleSynchronous": (None, [HDCallback, c_void_p, c_ushort]),
    "hdUnschedule": (None, [c_ulong]),
}
#: present in OpenHaptics; used when the library has them
_OPTIONAL = {
    "hdGetIntegerv": (None, [c_uint, POINTER(c_int)]),
    "hdGetString": (c_char_p, [c_uint]),
    "hdCheckCalibration": (c_uint, []),
    "hdUpdateCalibration": (None, [c_uint]),
    "hdGetSchedulerTimeStamp": (c_double, []),
    "hdWaitForCompletion": (ctypes.c_ubyte, [c_ulong, c_uint]),
}


class _HD:
    """The HD functions of one loaded library, with prototypes declared."""

    def __init__(self, lib: ctypes.CDLL, path: str):
        self.lib = lib
        self.path = path
        for name, (restype, argtypes) in _PROTOTYPES.items():
            fn = getattr(lib, name)          # AttributeError if missing
            fn.restype = restype
            fn.argtypes = argtypes
            setattr(self, name, fn)
        for name, (restype, argtypes) in _OPTIONAL.items():
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = restype
                fn.argtypes = argtypes
            setattr(self, name, fn)

    def address(self, name: str) -> int | None:
        fn = getattr(self.lib, name, None)
        return None if fn is None else ctypes.cast(fn, c_void_p).value

    def error_string(self, code: int) -> str:
        try:
            s = self.hdGetErrorString(code)
        except Exception:  # noqa: BLE001
            return ""
        return s.decode(errors="replace") if s else ""

    def drain(self, limit: int = 64) -> list[tuple[int, int]]:
        """Pop the whole error stack; returns [(code, internal)] newest first."""
        out = []
        for _ in range(limit):
            e = self.hdGetError()
            if e.errorCode == HD_SUCCESS:
                break
            out.append((int(e.errorCode), int(e.internalErrorCode)))
        return out


def load_hd_library(library_path: str = "libHD.so") -> _HD:
    """Load an HD library and declare its prototypes.

    Raises :class:`DeviceError` ``DEV_LIBRARY_NOT_FOUND`` if it cannot be
    loaded, ``DEV_LIBRARY_INVALID`` if a required function is missing."""
    try:
        lib = ctypes.CDLL(str(library_path))
    except OSError as exc:
        raise DeviceError(
            DEV_LIBRARY_NOT_FOUND,
            f"cannot load the OpenHaptics HD library {str(library_path)!r} ({exc}); install "
            "OpenHaptics (libHD.so and the Touch driver, e.g. libPhantomIOLib42.so) and make it "
            "findable (LD_LIBRARY_PATH), or pass library_path= (for tests without a Touch: "
            "devices.hdbuild.build_standin())") from exc
    try:
        return _HD(lib, str(library_path))
    except AttributeError as exc:
        raise DeviceError(DEV_LIBRARY_INVALID,
                          f"{str(library_path)!r} is not an HD library: {exc}") from exc


# --- the native servo library (hd_servo.c) ------------------------------------
class Sample(Structure):
    _fields_ = [("frame", c_uint64), ("t_ns", c_int64), ("sched_ts", c_double), ("q", c_double * 3),
                ("gimbal", c_double * 3), ("pos", c_double * 3), ("fault_code", c_uint32),
                ("fault_internal", c_int32)]


class Event(Structure):
    _fields_ = [("kind", c_uint32), ("code", c_uint32), ("frame", c_uint64), ("t_ns", c_int64),
                ("value", c_int64), ("value_ns", c_int64)]


class _Api(Structure):
    _fields_ = [(n, c_void_p) for n in ("begin_frame", "end_frame", "get_doublev", "set_doublev", "get_error",
                                        "scheduler_time_stamp", "check_calibration", "update_calibration")]


class Calib(Structure):
    _fields_ = [("api", _Api), ("handle", c_uint), ("style", c_uint), ("state", c_uint), ("error_code", c_uint32)]


class First(Structure):
    _fields_ = [("api", _Api), ("handle", c_uint), ("read_gimbal", c_int), ("q", c_double * 3),
                ("gimbal", c_double * 3), ("pos", c_double * 3), ("error_code", c_uint32),
                ("gimbal_error", c_uint32)]


_SERVO_LIB: dict[str, ctypes.CDLL] = {}
#: the loop state a compiled loop shares (``loop_state()``; ``elsync_rt.runtime.touchkernel`` has the same
#: slots): the last frame read, its CLOCK_MONOTONIC time (ns), when a frozen frame count was first seen (0:
#: not suspected), commands clamped, commands the sustained limit scaled
LS_FRAME, LS_FRAME_T_NS, LS_STALL_SUSPECT_NS, LS_CLAMPED, LS_SUSTAINED, N_LS = range(6)


def load_servo_library(path: str | None = None) -> ctypes.CDLL:
    """The native servo callback library (built on first use); raises DeviceError."""
    if path is None:
        from .hdbuild import BuildError, build_servo
        try:
            path = str(build_servo())
        except (BuildError, OSError) as exc:
            raise DeviceError(DEV_SERVO_UNAVAILABLE, f"the Touch's native servo callback could not be built: "
                              f"{exc}") from exc
    lib = _SERVO_LIB.get(path)
    if lib is not None:
        return lib
    try:
        lib = ctypes.CDLL(path)
    except OSError as exc:
        raise DeviceError(DEV_SERVO_UNAVAILABLE, f"cannot load the native servo library {path!r}: {exc}") from exc
    sizes = (c_int * 4)()
    lib.elsync_servo_sizes(sizes)
    expect = (ctypes.sizeof(Sample), ctypes.sizeof(Event), ctypes.sizeof(Calib), ctypes.sizeof(First))
    if tuple(sizes) != expect:
        raise DeviceError(DEV_SERVO_UNAVAILABLE, f"{path!r}: structure sizes {tuple(sizes)} differ from {expect}")
    lib.elsync_servo_create.restype = c_void_p
    lib.elsync_servo_destroy.argtypes = [c_void_p]
    lib.elsync_servo_configure.restype = c_int
    lib.elsync_servo_configure.argtypes = [c_void_p, POINTER(c_void_p), c_uint, c_uint, c_int, c_double, c_double,
                                           c_double, c_double, c_int, c_double, c_double]
    lib.elsync_servo_read.restype = c_int
    lib.elsync_servo_read.argtypes = [c_void_p, POINTER(Sample)]
    lib.elsync_servo_write.argtypes = [c_void_p, POINTER(c_double), c_int64]
    lib.elsync_servo_clear.argtypes = [c_void_p]
    lib.elsync_servo_request_stop.argtypes = [c_void_p]
    lib.elsync_servo_latch.argtypes = [c_void_p, c_uint]
    lib.elsync_servo_wait.restype = c_uint64
    lib.elsync_servo_wait.argtypes = [c_void_p, c_uint64, c_int64]
    lib.elsync_servo_pop_event.restype = c_int
    lib.elsync_servo_events_pending.restype = c_int
    lib.elsync_servo_events_pending.argtypes = [c_void_p]
    lib.elsync_servo_pop_event.argtypes = [c_void_p, POINTER(Event)]
    lib.elsync_servo_counters.argtypes = [c_void_p, POINTER(c_uint64)]
    lib.elsync_servo_pop_app_error.restype = c_int
    lib.elsync_servo_pop_app_error.argtypes = [c_void_p, POINTER(HDErrorInfo)]
    lib.elsync_servo_hand_error.restype = c_int
    lib.elsync_servo_hand_error.argtypes = [c_void_p, c_uint, c_int]
    lib.elsync_servo_arm_signals.restype = c_int
    lib.elsync_servo_arm_signals.argtypes = [c_void_p]
    lib.elsync_servo_disarm_signals.argtypes = [c_void_p]
    lib.elsync_servo_periods.restype = c_int
    lib.elsync_servo_periods.argtypes = [c_void_p, POINTER(c_uint64), c_int, POINTER(c_int64), c_int]
    lib.elsync_servo_duty.restype = c_int
    lib.elsync_servo_duty.argtypes = [c_void_p, POINTER(c_uint64), c_int, POINTER(c_double)]
    lib.elsync_servo_codes.restype = c_int
    lib.elsync_servo_codes.argtypes = [c_void_p, POINTER(c_uint32), POINTER(c_uint64), c_int]
    _SERVO_LIB[path] = lib
    return lib


# the joint-mode sustained limit's constants and the torque clamp's name (devices.touchspec)

@njit(cache=True)
def joint_tip_force(q, tau, l1, l2, damp2):
    """The tip force (N, device frame) equivalent to joint torques ``tau`` (N m) at joint angles ``q``
    (rad; the elbow absolute, as OpenHaptics reports it), as a tuple: ``F = (J J^T + damp2 I)^-1 J tau``,
    J = elsync_rt.models.touch3's Jacobian with links ``l1``, ``l2`` (m), ``damp2`` = lambda^2 (m^2).
    lambda = 0 would be ``J^-T tau`` exactly; a small lambda (devices.touchspec.TOUCH_TIP_FORCE_DAMPING_M,
    1 mm) changes it by under 0.11 % inside the joint ranges (smallest singular value >= 30 mm) and keeps it
    finite at a singular posture, where J^-T blows up.  Closed form (3x3 adjugate), no allocation;
    elsync_rt.runtime.touchkernel repeats it, the same operations in the same order."""
    s1 = math.sin(q[0])
    c1 = math.cos(q[0])
    s2 = math.sin(q[1])
    c2 = math.cos(q[1])
    s3 = math.sin(q[2])
    c3 = math.cos(q[2])
    rho = l1 * c2 + l2 * s3
    j00 = -c1 * rho
    j01 = s1 * l1 * s2
    j02 = -s1 * l2 * c3
    j11 = l1 * c2
    j12 = l2 * s3
    j20 = -s1 * rho
    j21 = -c1 * l1 * s2
    j22 = c1 * l2 * c3
    # v = J tau (J[1, 0] = 0)
    v0 = j00 * tau[0] + j01 * tau[1] + j02 * tau[2]
    v1 = j11 * tau[1] + j12 * tau[2]
    v2 = j20 * tau[0] + j21 * tau[1] + j22 * tau[2]
    # M = J J^T + damp2 I (symmetric), solved by its adjugate
    m00 = j00 * j00 + j01 * j01 + j02 * j02 + damp2
    m01 = j01 * j11 + j02 * j12
    m02 = j00 * j20 + j01 * j21 + j02 * j22
    m11 = j11 * j11 + j12 * j12 + damp2
    m12 = j11 * j21 + j12 * j22
    m22 = j20 * j20 + j21 * j21 + j22 * j22 + damp2
    a00 = m11 * m22 - m12 * m12
    a01 = m02 * m12 - m01 * m22
    a02 = m01 * m12 - m02 * m11
    a11 = m00 * m22 - m02 * m02
    a12 = m01 * m02 - m00 * m12
    a22 = m00 * m11 - m01 * m01
    det = m00 * a00 + m01 * a01 + m02 * a02
    return ((a00 * v0 + a01 * v1 + a02 * v2) / det, (a01 * v0 + a11 * v1 + a12 * v2) / det,
            (a02 * v0 + a12 * v1 + a22 * v2) / det)


@njit(cache=True)
def _hold_mean_square(cmd, f2, ms, alpha, cont2):
    """Scale ``cmd`` (whose tip force has squared norm ``f2``) in place so the exponential mean of the squared
    tip force (state ``ms[0]``, weight ``alpha`` per call) stays at most ``cont2``; update ``ms``; 1 if it
    scaled.  The tip force is linear in the command: scaling the command by s scales it by s."""
    room = (cont2 - (1.0 - alpha) * ms[0]) / alpha
    scaled = 0
    if f2 > room:
        s = math.sqrt(room / f2) if room > 0.0 else 0.0
        for i in range(cmd.shape[0]):
            cmd[i] *= s
        f2 = f2 * s * s
        scaled = 1
    ms[0] = (1.0 - alpha) * ms[0] + alpha * f2
    return scaled


@njit(cache=True)
def limit_sustained_joint(tau, q, ms, alpha, cont2, l1, l2, damp2):
    """:func:`limit_sustained` for a joint command: scale ``tau`` in place so the exponential mean of
    ``|F|^2``, F = :func:`joint_tip_force` of ``tau`` at joint angles ``q``, stays at most ``cont2``.
    Updates ``ms``; 1 if it scaled."""
    f0, f1, f2 = joint_tip_force(q, tau, l1, l2, damp2)
    return _hold_mean_square(tau, f0 * f0 + f1 * f1 + f2 * f2, ms, alpha, cont2)


@njit(cache=True)
def limit_sustained(cmd, ms, alpha, cont2):
    """Scale ``cmd`` in place so the exponential mean of ``|cmd|^2`` (state ``ms[0]``, weight ``alpha``
    per call) stays at most ``cont2``; updates ``ms``; 1 if it scaled.  Peaks above the continuous
    limit pass while the mean is low, a sustained force settles at ``sqrt(cont2)``.  Cartesian mode's;
    joint mode's is :func:`limit_sustained_joint` (the same on the equivalent tip force)."""
    f2 = 0.0
    for v in cmd:
        f2 += v * v
    return _hold_mean_square(cmd, f2, ms, alpha, cont2)


_LIVE: "weakref.WeakSet[TouchDevice]" = weakref.WeakSet()
#: the TouchDevice that holds this process's HD scheduler (from start() to the end of stop())
_PROCESS_TOUCH: "weakref.WeakSet[TouchDevice]" = weakref.WeakSet()
#: elsync_servo_counters' slots
N_SERVO_COUNTERS = 9
#: errors the device raises by itself, which recover by themselves: handled by the servo callback by class
TRANSIENT_CODES = frozenset((HD_WARM_MOTORS, HD_EXCEEDED_MAX_FORCE, HD_EXCEEDED_MAX_FORCE_IMPULSE,
                             HD_EXCEEDED_MAX_VELOCITY, HD_FORCE_ERROR, HD_DEVICE_FAULT))
#: ... and with the scheduler-class errors (hduIsSchedulerError, which latch), what the servo callback handles
#: whoever pops it from the one error stack (hd_servo.c is_device_class)
DEVICE_CLASS_CODES = TRANSIENT_CODES | {HD_COMM_ERROR, HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR, HD_INVALID_PRIORITY,
                                        HD_SCHEDULER_FULL}


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT and SIGTERM (on the main thread, where Python runs handlers) until the block is done, then
    deliver each one that came, once: a second Ctrl-C must not cut a teardown in half."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    old = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, lambda signum, _frame: came.append(signum))
            except (ValueError, OSError):   # pragma: no cover - not the main interpreter
                pass
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        for sig in dict.fromkeys(came):
            signal.raise_signal(sig)


@atexit.register
def _stop_live_devices() -> None:   # pragma: no cover - exercised at exit
    for dev in list(_LIVE):
        try:
            dev.stop()
        except Exception:  # noqa: BLE001
            pass


class TouchDevice(Device, ServoDriven):
    """A Touch servoed by a native HD callback (see the module docstring).

    Parameters
    ----------
    library_path : str
        Path or soname of the HD library (``"libHD.so"``).
    device_name : str | None
        Configured device name (``"Default Device"``); ``None`` passes
        ``HD_DEFAULT_DEVICE`` (NULL), which fails on some Linux setups.
    mode : ``"joint"`` | ``"cartesian"``
    limits : float | array_like of 3 | None
        Max ``|command|`` per axis (N m or N); None = the device's limits;
        values above them are capped.
    scheduler_rate_hz : int
        ``hdSetSchedulerRate`` value (1000).
    priority : int
        Priority of the servo callback (``HD_MAX_SCHEDULER_PRIORITY``).
    start_timeout : float
        Seconds ``start()`` waits for the first servo frames.
    command_timeout_s : float
        The native callback outputs zero when the loop's command is older.
    stall_timeout_s : float
        A frame count frozen for longer latches ``DEV_STALLED``.
    force_error_limit, force_error_window_s : int, float
        Force/velocity errors latch after this many within this window.
    warm_clear_s : float
        Forces stay off until HD_WARM_MOTORS has not been reported for this long.
    device_fault_hold_s, device_fault_clear_s : float
        After a device fault the output stays zero for ``hold``; faults that
        keep coming for longer than ``clear`` latch.
    force_error_ramp_s : float
        After a force or velocity error (one zeroed frame) the output ramps
        back from zero to the command over this long; 0 steps back at once.
    calibrate : bool
        Check (and where possible update) the calibration at start.
    servo_library : str | None
        Path of a built ``hd_servo.c``; None builds it (cached).

    Attributes (besides the protocol's): ``frame`` / ``frame_t_ns`` /
    ``sched_ts`` of the last :meth:`read`, ``max_force_N``,
    ``continuous_force_N``, ``calibration`` (dict), ``model`` (string or None).
    """

    n = 3

    def __init__(self, library_path: str = "libHD.so", device_name: str | None = "Default Device",
                 mode: str = "joint", limits=None, *, scheduler_rate_hz: int = 1000,
                 priority: int = HD_MAX_SCHEDULER_PRIORITY, start_timeout: float = 1.0,
                 command_timeout_s: float = 0.003, stall_timeout_s: float = 0.005, force_error_limit: int = 10,
                 force_error_window_s: float = 1.0, warm_clear_s: float = 0.1, device_fault_hold_s: float = 0.1,
                 device_fault_clear_s: float = 0.5, force_error_ramp_s: float = 0.05, calibrate: bool = True,
                 servo_library: str | None = None):
        if mode not in ("joint", "cartesian"):
            raise ValueError(f"mode: expected 'joint' or 'cartesian', got {mode!r}")
        if not (0 <= int(priority) <= HD_MAX_SCHEDULER_PRIORITY):
            raise ValueError(f"priority: expected 0..65535, got {priority}")
        for name, v in (("command_timeout_s", command_timeout_s), ("stall_timeout_s", stall_timeout_s),
                        ("force_error_window_s", force_error_window_s), ("warm_clear_s", warm_clear_s),
                        ("device_fault_hold_s", device_fault_hold_s), ("device_fault_clear_s", device_fault_clear_s)):
            if not (0 < float(v) < 3600):
                raise ValueError(f"{name}: expected 0 < s < 3600, got {v}")
        if not (1 <= int(force_error_limit) <= 64):
            raise ValueError(f"force_error_limit: expected 1..64, got {force_error_limit}")
        if not (0.0 <= float(force_error_ramp_s) <= 1.0):
            raise ValueError(f"force_error_ramp_s: expected 0 <= s <= 1, got {force_error_ramp_s}")
        self.library_path = str(library_path)
        self.device_name = device_name
        self.mode = mode
        self._user_limits = None if limits is None else as_limits(limits, 3)
        self.max_force_N = TOUCH_PEAK_FORCE_N
        self.continuous_force_N = TOUCH_CONTINUOUS_FORCE_N
        self.limits = self._device_limits()
        self.max_force_norm = self.max_force_N
        self.scheduler_rate_hz = int(scheduler_rate_hz)
        self.priority = int(priority)
        self.start_timeout = float(start_timeout)
        self.command_timeout_s = float(command_timeout_s)
        self.stall_timeout_ns = int(float(stall_timeout_s) * 1e9)
        self.force_error_limit = int(force_error_limit)
        self.force_error_window_s = float(force_error_window_s)
        self.warm_clear_s = float(warm_clear_s)
        self.device_fault_hold_s = float(device_fault_hold_s)
        self.device_fault_clear_s = float(device_fault_clear_s)
        self.force_error_ramp_s = float(force_error_ramp_s)
        self.calibrate = bool(calibrate)
        self.stop_errors: list[str] = []
        self.servo_library = servo_library
        self.last_error = None
        # frame, frame time, stall suspicion and the clamp counts: one array a compiled loop shares
        self._ls = np.zeros(N_LS, dtype=np.int64)
        self.calibration: dict = {}
        self.model = None
        self.sched_ts = -1.0

        self._hd: _HD | None = None
        self._sv = None                # servo library
        self._servo = None             # Servo* (int)
        self._handle = HD_INVALID_HANDLE
        self._sched_handle = 0
        self._scheduler_started = False
        self._force_enabled = False
        self._running = False
        self._fault = 0
        self._keep = []                # ctypes objects the C side points into

        # preallocated buffers
        self._sample = Sample()
        self._sample_words = np.frombuffer(self._sample, dtype=np.float64)  # the same bytes, for compiled code
        self._q_view = np.ctypeslib.as_array(self._sample.q)
        self._pos_view = np.ctypeslib.as_array(self._sample.pos)
        self._cmd = np.zeros(3)                    # clamped command, SI
        self._raw_out = (c_double * 3)()
        self._raw_out_np = np.ctypeslib.as_array(self._raw_out)
        self._raw_one = (c_double * 1)()
        self._clamp = Clamp(3)
        self._ms = np.zeros(1)                     # mean |F|^2 (the sustained limit; joint mode: tip force)
        self._wr = np.zeros(10)                    # loop_state's write constants
        # joint mode's equivalent tip force: link lengths (m), lambda^2 of its damped inverse (m^2)
        self._tip_l1, self._tip_l2 = (float(v) for v in TOUCH_LINK_LENGTHS_M)
        self._tip_damp2 = TOUCH_TIP_FORCE_DAMPING_M ** 2
        self._event = Event()
        self._out_scale = JOINT_TORQUE_HD_PER_NM if mode == "joint" else 1.0
        self._cmd_enum = HD_CURRENT_JOINT_TORQUE if mode == "joint" else HD_CURRENT_FORCE
        self._servo_cb = None
        self._final_counters: dict = {}   # counters() of the last run, kept after stop()

    # ------------------------------------------------------------- loop state
    def _slot(i: int, doc: str):  # noqa: N805 - a property factory used in the class body
        return property(lambda self: int(self._ls[i]), lambda self, v: self._ls.__setitem__(i, v), doc=doc)

    frame = _slot(LS_FRAME, "The frame count of the last read.")
    frame_t_ns = _slot(LS_FRAME_T_NS, "CLOCK_MONOTONIC ns of the last read's frame.")
    clamped = _slot(LS_CLAMPED, "Commands clamped to the limits.")
    sustained_limited = _slot(LS_SUSTAINED, "Commands the sustained-force limit scaled (both modes).")
    _stall_suspect_ns = _slot(LS_STALL_SUSPECT_NS, "When a frozen frame count was first seen (0: none).")
    del _slot

    def loop_state(self, running: bool = True):
        """What a compiled loop that calls the servo library itself needs (``elsync_rt.runtime.touchkernel``):
        ``(servo, sample, state, ms, cmd, raw_out, wr, path)``: the native ``Servo*``; the sample buffer as
        13 float64 words (the kernels read it as int64 too); the ``LS_*`` array; the sustained limit's mean
        |F|^2; the clamped command (SI) and the one sent (device units), as :meth:`write` keeps them; the
        write's constants now (limits, output scale, force norm limit, the sustained limit's weight per frame
        and its bound on the mean |F|^2, then joint mode's link lengths l1, l2 and lambda^2 of its tip force,
        :func:`joint_tip_force`); the servo library's path (the kernels' symbols). None unless
        running and not faulted (with ``running`` False: the buffers, ``servo`` 0, for compiling). The caller
        holds no lock: it runs the loop's ticks, nothing else uses the device meanwhile."""
        if running and (not self._running or self._fault or not self._servo):
            return None
        wr = self._wr
        wr[:3] = self.limits
        wr[3] = self._out_scale
        wr[4] = self.max_force_norm
        wr[5] = 1.0 / self.scheduler_rate_hz
        wr[6] = self.continuous_force_N ** 2
        wr[7] = self._tip_l1
        wr[8] = self._tip_l2
        wr[9] = self._tip_damp2
        return (self._servo or 0, self._sample_words, self._ls, self._ms, self._cmd, self._raw_out_np, wr,
                self._sv._name if self._sv is not None else None)

    # ------------------------------------------------------------- helpers
    def _device_limits(self) -> np.ndarray:
        """Per-axis bounds: Cartesian HD_NOMINAL_MAX_FORCE; joint the vendor example's torque clamp (not a
        rating: the tip-force ratings bound a joint command through the sustained limit in :meth:`write`)."""
        lim = np.full(3, self.max_force_N) if self.mode == "cartesian" else np.array(TOUCH_EXAMPLE_TORQUE_CLAMP_NM)
        return lim if self._user_limits is None else np.minimum(self._user_limits, lim)

    def _errors(self) -> list[tuple[int, int]]:
        """The whole error stack, and the errors the servo callback popped that an application-thread call
        caused (handed back to us), newest first.  There is one error stack for all threads
        (OpenHaptics_ProgGuide.pdf, "Error Handling"): a device-class error popped here while the servo callback
        runs is handed to it (``elsync_servo_hand_error``), which handles it by class, as if it had popped it."""
        errs = self._hd.drain()
        servo = self._servo
        if servo:
            e = HDErrorInfo()
            back = []
            while self._sv.elsync_servo_pop_app_error(servo, byref(e)):
                back.append((int(e.errorCode), int(e.internalErrorCode)))
            errs.extend(reversed(back))              # popped by the callback before anything left on the stack
            if self._sched_handle:
                for code, internal in errs:
                    if code in DEVICE_CLASS_CODES:
                        self._sv.elsync_servo_hand_error(servo, code, internal)
        return errs

    def _check(self, what: str) -> None:
        """Raise DeviceError if ``what`` left an error.  Once the scheduler runs, the device's own transients
        (warm motors, force and velocity errors, a device fault: the hardware watchdog cutting forces for a
        moment, which the device recovers from by itself, ErrorHandling.c) are the servo callback's to handle,
        not a failure of ``what``."""
        errs = self._errors()
        if self._scheduler_started:
            errs = [e for e in errs if e[0] not in TRANSIENT_CODES]
        if errs:
            code, internal = errs[-1]              # oldest = root cause
            more = ", ".join(error_name(c) for c, _ in errs[:-1])
            raise DeviceError(code, f"{what} failed" + (f" (then: {more})" if more else ""),
                              text=self._hd.error_string(code), internal=internal)

    def _api(self) -> _Api:
        hd = self._hd
        return _Api(hd.address("hdBeginFrame"), hd.address("hdEndFrame"), hd.address("hdGetDoublev"),
                    hd.address("hdSetDoublev"), hd.address("hdGetError"), hd.address("hdGetSchedulerTimeStamp"),
                    hd.address("hdCheckCalibration"), hd.address("hdUpdateCalibration"))

    def _get_double(self, enum: int) -> float | None:
        self._hd.hdGetDoublev(enum, self._raw_one)
        v = float(self._raw_one[0])
        return v if not self._hd.drain() and math.isfinite(v) else None

    def _get_int(self, enum: int) -> int | None:
        if self._hd.hdGetIntegerv is None:
            return None
        v = c_int(0)
        self._hd.hdGetIntegerv(enum, byref(v))
        return None if self._hd.drain() else int(v.value)

    def _sync(self, cb_name: str, data, what: str) -> None:
        """Run one of hd_servo.c's one-shot callbacks synchronously in the servo thread; raise on an HD error
        (the device's transients there, e.g. a device fault from the hardware watchdog, are not a failure)."""
        cb = HDCallback(ctypes.cast(getattr(self._sv, cb_name), c_void_p).value)
        self._keep.append(cb)
        data.error_code = 0
        self._hd.hdScheduleSynchronous(cb, ctypes.cast(byref(data), c_void_p), HD_DEFAULT_SCHEDULER_PRIORITY)
        self._check(what)
        if data.error_code and data.error_code not in TRANSIENT_CODES:
            raise DeviceError(data.error_code, f"{what} failed", text=self._hd.error_string(data.error_code))

    def _calibrate(self, styles: int | None) -> None:
        """hdCheckCalibration, and hdUpdateCalibration where the device can do it by itself, as the vendor's
        Calibration.c does: the state read in one frame (one synchronous callback), the update in a callback of
        its own (no frame), the state read again in a later tick.  ``styles``: HD_CALIBRATION_STYLE, read before
        the scheduler started (state queries are safe "only when the scheduler is not running")."""
        hd = self._hd
        info = {"styles": calibration_style_names(styles) if styles is not None else None}
        self.calibration = info
        if hd.hdCheckCalibration is None:
            info["state"] = "unknown (the library has no hdCheckCalibration)"
            return
        style = next((bit for bit, _ in _STYLE_NAMES if styles and styles & bit), 0)
        c = Calib(self._api(), self._handle, style, 0, 0)
        self._sync("elsync_calibration_status_callback", c, "hdCheckCalibration")
        before = after = int(c.state)
        if before == HD_CALIBRATION_NEEDS_UPDATE and style in (HD_CALIBRATION_AUTO, HD_CALIBRATION_INKWELL):
            self._sync("elsync_calibration_update_callback", c, "hdUpdateCalibration")
            # the state read again in a later tick: a tick holds one frame (hdBeginFrame, OpenHaptics_Ref.pdf)
            time.sleep(2.0 / self.scheduler_rate_hz)
            self._sync("elsync_calibration_status_callback", c, "hdCheckCalibration after hdUpdateCalibration")
            after = int(c.state)
        info.update(style=dict(_STYLE_NAMES).get(style), before=CALIBRATION_STATE_NAMES.get(before, hex(before)),
                    state=CALIBRATION_STATE_NAMES.get(after, hex(after)), updated=after != before)
        if after == HD_CALIBRATION_NEEDS_MANUAL_INPUT or (after == HD_CALIBRATION_NEEDS_UPDATE
                                                          and style == HD_CALIBRATION_ENCODER_RESET):
            what = ("put the stylus in the inkwell" if styles is None or styles & HD_CALIBRATION_INKWELL
                    else "place the device at its reset position (all links orthogonal)")
            raise DeviceError(DEV_NOT_CALIBRATED, f"the device is not calibrated: {what}, then start again",
                              text=f"hdCheckCalibration: {info['state']}")
        if after != HD_CALIBRATION_OK:
            raise DeviceError(DEV_NOT_CALIBRATED, "the device's calibration did not become OK",
                              text=f"hdCheckCalibration: {info['state']} after hdUpdateCalibration")

    # ----------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Open, calibrate, arm and start servoing the device.  No-op if running.  Raises DeviceError."""
        if self._running:
            return
        if self._hd is not None or self._handle != HD_INVALID_HANDLE:
            self.stop()                              # leftovers of a failed run
        other = next((d for d in _PROCESS_TOUCH if d is not self), None)
        if other is not None:
            # OpenHaptics has one scheduler per process, and this driver's servo callback serves one device on
            # it; two devices would need one callback framing both (unverified without two units)
            raise DeviceError(DEV_SCHEDULER_BUSY, f"another Touch ({other.device_name or 'HD_DEFAULT_DEVICE'!s}) "
                              "already runs in this process: one Touch per process, run one agent per device")
        self._load_command_kernels()
        self._sv = load_servo_library(self.servo_library)
        hd = load_hd_library(self.library_path)
        self._hd = hd
        _PROCESS_TOUCH.add(self)
        self._fault = 0
        self.last_error = None
        self.stop_errors = []
        self.clamped = self.sustained_limited = 0
        self._cmd.fill(0.0)
        self._ms[0] = 0.0
        self._stall_suspect_ns = 0
        self.frame = 0
        hd.drain()                                   # errors left by someone else
        try:
            name = None if self.device_name is None else self.device_name.encode()
            handle = int(hd.hdInitDevice(name))
            errs = hd.drain()
            if errs or handle == HD_INVALID_HANDLE:
                code, internal = errs[-1] if errs else (HD_DEVICE_FAULT, None)
                self._hd = None
                raise DeviceError(code, f"hdInitDevice({self.device_name!r}) failed"
                                  + ("" if errs else " (HD_INVALID_HANDLE, no error reported)"),
                                  text=hd.error_string(code) if errs else "", internal=internal)
            self._handle = handle
            hd.hdMakeCurrentDevice(handle)
            self._check("hdMakeCurrentDevice")
            # every state query before hdStartScheduler: from the application thread they are safe "only when
            # the scheduler is not running" (OpenHaptics_ProgGuide.pdf)
            if hd.hdGetString is not None:
                s = hd.hdGetString(HD_DEVICE_MODEL_TYPE)
                self.model = s.decode(errors="replace") if s and not hd.drain() else None
            self.max_force_N = self._get_double(HD_NOMINAL_MAX_FORCE) or TOUCH_PEAK_FORCE_N
            self.continuous_force_N = min(self._get_double(HD_NOMINAL_MAX_CONTINUOUS_FORCE)
                                          or TOUCH_CONTINUOUS_FORCE_N, self.max_force_N)
            styles = self._get_int(HD_CALIBRATION_STYLE) if self.calibrate else None
            self.limits = self._device_limits()
            self.max_force_norm = self.max_force_N

            hd.hdEnable(HD_FORCE_OUTPUT)
            self._check("hdEnable(HD_FORCE_OUTPUT)")
            self._force_enabled = True
            hd.hdSetSchedulerRate(self.scheduler_rate_hz)
            self._check(f"hdSetSchedulerRate({self.scheduler_rate_hz})")
            hd.hdStartScheduler()
            self._scheduler_started = True
            self._check("hdStartScheduler")
            if self.calibrate:
                self._calibrate(styles)

            first = First(self._api(), self._handle, 1)
            self._sync("elsync_first_sample_callback", first, "reading the first sample")
            read_gimbal = 0 if first.gimbal_error else 1

            sv = self._sv
            self._servo = sv.elsync_servo_create()
            if not self._servo:
                raise DeviceError(DEV_SERVO_UNAVAILABLE, "elsync_servo_create: out of memory")
            api = self._api()
            self._keep.append(api)
            ok = sv.elsync_servo_configure(self._servo, ctypes.cast(byref(api), POINTER(c_void_p)), self._handle,
                                           self._cmd_enum, read_gimbal, self.command_timeout_s, self.warm_clear_s,
                                           self.device_fault_hold_s, self.device_fault_clear_s,
                                           self.force_error_limit, self.force_error_window_s,
                                           self.force_error_ramp_s)
            if not ok:
                raise DeviceError(DEV_SERVO_UNAVAILABLE, "elsync_servo_configure refused the configuration")
            self._servo_cb = HDCallback(ctypes.cast(sv.elsync_servo_callback, c_void_p).value)
            self._sched_handle = int(hd.hdScheduleAsynchronous(self._servo_cb, self._servo, self.priority))
            self._check("hdScheduleAsynchronous(servo)")
            if self._sched_handle == 0:
                raise DeviceError(HD_INVALID_VALUE, "hdScheduleAsynchronous returned handle 0")
            # from here the first SIGINT/SIGTERM zeroes the output at the next frame, before Python sees it
            sv.elsync_servo_arm_signals(self._servo)
            deadline = time.monotonic() + self.start_timeout
            while True:
                frame = sv.elsync_servo_wait(self._servo, 1, 20_000_000)
                sv.elsync_servo_read(self._servo, byref(self._sample))
                if self._sample.fault_code:
                    code = int(self._sample.fault_code)
                    raise DeviceError(code, "the servo loop reported an error at start", text=hd.error_string(code))
                if frame >= 2:
                    break
                if time.monotonic() > deadline:
                    raise DeviceError(DEV_TIMEOUT, f"the HD servo loop did not tick within "
                                      f"{self.start_timeout} s after hdStartScheduler")
        except BaseException:
            self.stop()
            raise
        self.frame = int(self._sample.frame)
        self.frame_t_ns = int(self._sample.t_ns)
        self._running = True
        _LIVE.add(self)

    def _load_command_kernels(self) -> None:
        """Load (or compile) the compiled clamp and sustained limit of :meth:`write` on scratch buffers of its
        types, before the device is opened: a first write that loads them (about 0.2 s from numba's cache,
        seconds on a cold one) would leave the arm without torque, falling, while the caller's loop waits."""
        cmd, out, ms = np.zeros(3), np.zeros(3), np.zeros(1)
        self._clamp.apply(cmd, np.ones(3), out)
        limit_sustained(out, ms, 1.0 / self.scheduler_rate_hz, 1.0)
        limit_sustained_joint(out, np.zeros_like(self._q_view), ms, 1.0 / self.scheduler_rate_hz, 1.0,
                              self._tip_l1, self._tip_l2, self._tip_damp2)

    def stop(self) -> None:
        """Zero the output, then tear down in the vendor's order (every OpenHaptics example: hdStopScheduler,
        hdUnschedule, hdDisableDevice), with this device made current for hdDisable(HD_FORCE_OUTPUT).

        Idempotent, safe after errors and after a failed start, and whole under repeated SIGINT/SIGTERM: the
        output is zero from the first signal (the servo's own handler), and a signal that comes during the
        teardown is held until it is done, then delivered.  HD errors of the teardown go to ``stop_errors``."""
        self._running = False
        with _signals_held():
            self._teardown()

    def _teardown(self) -> None:
        hd, sv, servo = self._hd, self._sv, self._servo
        if servo:
            sv.elsync_servo_request_stop(servo)
            sv.elsync_servo_disarm_signals(servo)
        try:
            if hd is None:
                return
            if self._sched_handle and self._scheduler_started:
                # two servo frames after the stop request, so a frame that outputs zero went out
                c = (c_uint64 * N_SERVO_COUNTERS)()
                sv.elsync_servo_counters(servo, c)
                f0, deadline = c[0], time.monotonic() + 0.1
                while c[0] < f0 + 2 and time.monotonic() < deadline:
                    time.sleep(0.0005)
                    sv.elsync_servo_counters(servo, c)
            if self._scheduler_started:
                hd.hdStopScheduler()
                self._scheduler_started = False
            if self._sched_handle:
                hd.hdUnschedule(self._sched_handle)
                self._sched_handle = 0
            if self._handle != HD_INVALID_HANDLE:
                hd.hdMakeCurrentDevice(self._handle)
                if self._force_enabled:
                    hd.hdDisable(HD_FORCE_OUTPUT)
                    self._force_enabled = False
                hd.hdDisableDevice(self._handle)
                self._handle = HD_INVALID_HANDLE
            self.stop_errors = [error_name(c) for c, _ in reversed(self._errors())]
        except Exception:  # noqa: BLE001 -- stop must not raise
            pass
        finally:
            if servo and not self._sched_handle:
                self._final_counters = self.counters()
                sv.elsync_servo_destroy(servo)
                self._servo = None
            self._hd = None
            self._keep.clear()
            _LIVE.discard(self)
            _PROCESS_TOUCH.discard(self)

    # ------------------------------------------------------------- loop API
    def _latch(self, code: int, text: str) -> int:
        if not self._fault:
            self._cmd.fill(0.0)
            self._fault = int(code)
            self.last_error = (int(code), error_name(code), text)
            if self._servo:
                self._sv.elsync_servo_latch(self._servo, int(code))
        return self._fault

    def _servo_fault(self, code: int) -> int:
        hd = self._hd
        text = hd.error_string(code) if hd is not None and code < 0x1000 else ""
        internal = int(self._sample.fault_internal)
        return self._latch(code, text + (f" (internal {internal})" if internal else "")
                           or "non-finite reading from the device")

    def loop_fault(self, code: int) -> int:
        """What the compiled loop's kernels (``elsync_rt.runtime.touchkernel``) saw, latched and named as
        :meth:`read` and :meth:`write` do: ``DEV_STALLED`` (a frozen frame count, its read), a non-finite
        command (``HD_INVALID_VALUE``, its write), else the servo's fault code in the sample."""
        if self._fault:
            return self._fault
        s = self._sample
        if code == DEV_STALLED:
            return self._latch(DEV_STALLED, f"the servo frame count stopped at {s.frame} for "
                               f"{(time.monotonic_ns() - s.t_ns) / 1e6:.1f} ms")
        if code == HD_INVALID_VALUE:
            self._sv.elsync_servo_clear(self._servo)
            return self._latch(HD_INVALID_VALUE, "non-finite command")
        return self._servo_fault(int(code))

    def read(self, out: np.ndarray) -> int:
        """Copy the latest servo sample (rad, or m) into ``out``; return 0, ``DEV_NOT_STARTED`` or the
        latched fault code.  Also updates ``frame``, ``frame_t_ns`` and ``sched_ts``."""
        if not self._running:
            return DEV_NOT_STARTED
        if self._fault:
            return self._fault
        s = self._sample
        self._sv.elsync_servo_read(self._servo, byref(s))
        if s.fault_code:
            return self._servo_fault(int(s.fault_code))
        if s.frame == self.frame:                 # no new frame since the last read: is the servo alive?
            now = time.monotonic_ns()
            if now - s.t_ns > self.stall_timeout_ns:
                if self._stall_suspect_ns == 0:
                    self._stall_suspect_ns = now
                elif now - self._stall_suspect_ns > 1_000_000:   # confirmed a period later
                    return self._latch(DEV_STALLED, f"the servo frame count stopped at {s.frame} for "
                                       f"{(now - s.t_ns) / 1e6:.1f} ms")
        else:
            self._stall_suspect_ns = 0
        self.frame = int(s.frame)
        self.frame_t_ns = int(s.t_ns)
        self.sched_ts = float(s.sched_ts)
        np.copyto(out, self._q_view if self.mode == "joint" else self._pos_view)
        return 0

    def wait_frame(self, resumed: bool = False) -> int:
        """Sleep (GIL released) until the servo publishes a frame newer than the last :meth:`read`; return
        0, or ``DEV_STALLED`` if none comes within ``stall_timeout_s`` (and once more within a period), or
        the latched fault.  Then :meth:`read` returns that frame.  ``resumed``: the first wait was done
        (a compiled loop's, ``elsync_rt.runtime.touchkernel.touch_wait``); go on from the second."""
        if not self._running:
            return DEV_NOT_STARTED
        if self._fault:
            return self._fault
        sv, servo, last = self._sv, self._servo, self.frame
        # the second wait: a pause of the whole machine freezes both threads, give the servo one more period
        for timeout_ns in ((2_000_000,) if resumed else (self.stall_timeout_ns, 2_000_000)):
            if sv.elsync_servo_wait(servo, last, timeout_ns) > last:
                return 0
            sv.elsync_servo_read(servo, byref(self._sample))
            if self._sample.fault_code:
                return self._servo_fault(int(self._sample.fault_code))
        if self.servo_scheduled() is False:   # the vendor examples' liveness check (hdWaitForCompletion)
            return self._latch(DEV_STALLED, "the servo callback is no longer scheduled "
                               "(hdWaitForCompletion(HD_WAIT_CHECK_STATUS) is false)")
        return self._latch(DEV_STALLED, f"no servo frame for {(time.monotonic_ns() - self._sample.t_ns) / 1e6:.1f} ms "
                           f"(frame count stopped at {self._sample.frame})")

    def write(self, cmd: np.ndarray, tick: int = 0) -> int:
        """Store ``cmd`` (N m, or N) clamped to ``limits`` for the next servo frame, stamped with ``tick``;
        return status.  Then the sustained limit: the 1 s exponential RMS of the tip force is held at
        ``continuous_force_N`` (HD_NOMINAL_MAX_CONTINUOUS_FORCE, the Touch's only continuous rating, a tip
        force).  Cartesian: ``|F| <= max_force_norm`` first, then the limit on F.  Joint: the per-joint
        clamp is the vendor example's (devices.touchspec.TOUCH_EXAMPLE_TORQUE_CLAMP_NM), not a rating; the
        limit acts on the equivalent tip force ``J(q)^-T tau`` (damped near singular postures,
        :func:`joint_tip_force`) at the joint angles of the newest sample (the last :meth:`read`'s), and
        scales tau by the factor it scales that force by."""
        if not self._running:
            return DEV_NOT_STARTED
        if self._fault:
            return self._fault
        r = self._clamp.apply(cmd, self.limits, self._cmd)
        if r < 0:
            self._sv.elsync_servo_clear(self._servo)
            return self._latch(HD_INVALID_VALUE, "non-finite command")
        if self.mode == "cartesian":
            c = self._cmd
            nrm = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
            if nrm > self.max_force_norm:
                np.multiply(c, self.max_force_norm / nrm, out=c)
                r = 1
            # 1 s exponential mean at the nominal servo rate
            self.sustained_limited += limit_sustained(c, self._ms, 1.0 / self.scheduler_rate_hz,
                                                      self.continuous_force_N ** 2)
        else:  # the same on the equivalent tip force, at the newest sample's joint angles
            self.sustained_limited += limit_sustained_joint(self._cmd, self._q_view, self._ms,
                                                            1.0 / self.scheduler_rate_hz, self.continuous_force_N ** 2,
                                                            self._tip_l1, self._tip_l2, self._tip_damp2)
        np.multiply(self._cmd, self._out_scale, out=self._raw_out_np)
        self._sv.elsync_servo_write(self._servo, self._raw_out, tick)
        self.clamped += r
        return 0

    def clear_command(self) -> None:
        """Forget the stored command: zero output from the next frame, and nothing counts as stale until the
        next :meth:`write` (e.g. between a warm-up write and the start of the loop)."""
        self._cmd.fill(0.0)
        if self._servo:
            self._sv.elsync_servo_clear(self._servo)

    def events_pending(self) -> bool:
        """Whether :meth:`poll_events` has something to return."""
        return bool(self._servo) and bool(self._sv.elsync_servo_events_pending(self._servo))

    def poll_events(self) -> list[dict]:
        """What the servo callback reported since the last call: ``{"kind", "code", "error", "frame", "t_ns"}``
        plus ``frames`` and ``duration`` (s) for the end of a stale / warm / device-fault episode."""
        out = []
        if not self._servo:
            return out
        ev = self._event
        while self._sv.elsync_servo_pop_event(self._servo, byref(ev)):
            d = {"kind": EVENT_NAMES.get(ev.kind, f"event_{ev.kind}"), "frame": int(ev.frame), "t_ns": int(ev.t_ns)}
            if ev.code:
                d["code"] = int(ev.code)
                d["error"] = error_name(ev.code)
            if ev.kind in _EPISODE_ENDS:
                d["frames"] = int(ev.value)
                d["duration"] = ev.value_ns / 1e9
            out.append(d)
        return out

    def counters(self) -> dict:
        """Frames, frames output as zero by cause, and every HD code seen with its count."""
        if not self._servo:
            return dict(self._final_counters)
        c = (c_uint64 * N_SERVO_COUNTERS)()
        self._sv.elsync_servo_counters(self._servo, c)
        codes, counts = (c_uint32 * 32)(), (c_uint64 * 32)()
        n = self._sv.elsync_servo_codes(self._servo, codes, counts, 32)
        return {"frames": int(c[0]), "stale_frames": int(c[1]), "warm_frames": int(c[2]),
                "force_error_frames": int(c[3]), "device_fault_frames": int(c[4]), "fault_frames": int(c[5]),
                "events_dropped": int(c[6]), "ramp_frames": int(c[7]), "app_errors_dropped": int(c[8]),
                "stop_errors": list(self.stop_errors), "clamped": self.clamped,
                "sustained_limited": self.sustained_limited,
                "codes": {error_name(codes[i]): int(counts[i]) for i in range(n)}}

    def servo_periods(self, reset: bool = False) -> dict | None:
        """The servo's frame periods since start (or the last reset), from the native callback's own
        histogram (10 us bins): ``{"frames", "p50", "p99", "max"}`` in s, and where the library has
        hdGetSchedulerTimeStamp the callback's duty (time from the start of the tick to the end of its work)
        ``duty_p50 / duty_p99 / duty_max``; None before any frame."""
        if not self._servo:
            return None
        hist, mx = (c_uint64 * 2001)(), c_int64(0)
        duty, dmx = (c_uint64 * 1001)(), c_double(0.0)
        nd = self._sv.elsync_servo_duty(self._servo, duty, 1001, byref(dmx))
        n = self._sv.elsync_servo_periods(self._servo, hist, 2001, byref(mx), 1 if reset else 0)

        def quantiles(h, width):
            h = np.array(h, dtype=np.float64)
            cum = np.cumsum(h) / h.sum()
            centre = (np.arange(len(h)) + 0.5) * width
            return float(centre[np.searchsorted(cum, 0.5)]), float(centre[np.searchsorted(cum, 0.99)])
        frames = sum(hist[:n])
        if frames == 0:
            return None
        p50, p99 = quantiles(hist[:n], 1e-5)
        out = {"frames": int(frames), "p50": p50, "p99": p99, "max": mx.value / 1e9}
        if sum(duty[:nd]):           # the library has hdGetSchedulerTimeStamp
            d50, d99 = quantiles(duty[:nd], 1e-6)
            out.update(duty_p50=d50, duty_p99=d99, duty_max=float(dmx.value))
        return out

    def servo_scheduled(self) -> bool | None:
        """hdWaitForCompletion(handle, HD_WAIT_CHECK_STATUS): whether the servo callback is still scheduled
        (None if the library lacks the call)."""
        hd = self._hd
        if hd is None or hd.hdWaitForCompletion is None or not self._sched_handle:
            return None
        return bool(hd.hdWaitForCompletion(self._sched_handle, HD_WAIT_CHECK_STATUS))

    @property
    def command(self) -> np.ndarray:
        """Copy of the stored (clamped) command, SI."""
        return self._cmd.copy()

    @property
    def running(self) -> bool:
        return self._running


#: the config keys of a Touch (``device.<key>``), the bounds a config may set and the TouchDevice keyword
#: each becomes (times in seconds)
TOUCH_SETTINGS = {
    "library": Setting("text", keyword="library_path"),
    "name": Setting("text", keyword="device_name"),   # "default": HD_DEFAULT_DEVICE
    "command_timeout": Setting("number", 0.0005, 1.0, keyword="command_timeout_s"),
    "stall_timeout": Setting("number", 0.002, 10.0, keyword="stall_timeout_s"),
    "force_error_limit": Setting("integer", 1, 64, keyword="force_error_limit"),
    "force_error_window": Setting("number", 0.001, 600.0, keyword="force_error_window_s"),
    "warm_clear": Setting("number", 0.001, 600.0, keyword="warm_clear_s"),
    "device_fault_hold": Setting("number", 0.001, 60.0, keyword="device_fault_hold_s"),
    "device_fault_clear": Setting("number", 0.001, 600.0, keyword="device_fault_clear_s"),
    "force_error_ramp": Setting("number", 0.0, 1.0, keyword="force_error_ramp_s"),
    "calibrate": Setting("flag", keyword="calibrate"),
}
#: the most a config may ask of a Touch (devices.touchspec: the vendor example's joint torque clamp, the peak
#: force); a config asking more is refused, also for a simulated Touch
TOUCH_LIMITS = VendorLimits("Touch", TOUCH_EXAMPLE_TORQUE_CLAMP_NM, TOUCH_PEAK_FORCE_N)


#: the device name that stands for HD_DEFAULT_DEVICE (NULL to hdInitDevice), in a config and on the command line
DEFAULT_DEVICE_WORD = "default"


def device_name_from_setting(text: str | None) -> str | None:
    """A configured device name as hdInitDevice takes it: the word ``default`` is HD_DEFAULT_DEVICE (None).
    Some Linux set-ups need the name configured with Touch_Setup, some (custom names with the 2022 drivers) the
    default device."""
    if text is None or text.strip().lower() == DEFAULT_DEVICE_WORD:
        return None
    return text


def _build(setup: DeviceSetup) -> TouchDevice:
    """A TouchDevice with the agent's limits (TouchDevice caps them at the vendor's) and its settings."""
    limits = setup.limits
    if len(limits) < 3:  # the Touch has 3 actuated joints; the model may use the first ones only
        limits = np.concatenate([limits, np.full(3 - len(limits), limits.max())])
    kw = TOUCH.keywords(setup.settings)
    if "device_name" in kw:
        kw["device_name"] = device_name_from_setting(kw["device_name"])
    return TouchDevice(mode=setup.mode, limits=np.minimum(limits, 1e3), **kw)


#: device type ``touch``
TOUCH = register(DeviceType("touch", "Touch", TouchDevice, _build, settings=TOUCH_SETTINGS,
                            vendor_limits=TOUCH_LIMITS))
