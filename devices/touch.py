"""3D Systems Touch (Phantom Omni) through the OpenHaptics HD API, via ctypes.

:class:`TouchDevice` implements the :class:`~devices.base.Device` protocol.
It loads ``libHD.so`` (or any library exporting the same functions, e.g. the
stand-in built by :func:`devices.hdbuild.build_standin`) with ``ctypes.CDLL``
and declares ``argtypes``/``restype`` for every function it calls.

Lifecycle (order per notes/openhaptics.md)
-----------------------------------------
``start()``: ``hdInitDevice(name)`` -> ``hdGetError`` -> ``hdMakeCurrentDevice``
-> ``hdGetDoublev(HD_NOMINAL_MAX_FORCE)`` -> ``hdEnable(HD_FORCE_OUTPUT)`` ->
``hdSetSchedulerRate(1000)`` -> ``hdStartScheduler`` -> one synchronous
callback that takes the first sample (so ``read`` never returns a made-up zero)
-> ``hdScheduleAsynchronous(servo)`` at the highest priority -> wait for the
first servo ticks.  Every step is checked with ``hdGetError``; a failure
tears down what was set up and raises :class:`~devices.base.DeviceError` with
the HD code and name (e.g. ``hdInitDevice`` on a bad name -> ``HD_DEVICE_FAULT``).
A library that cannot be loaded raises ``DEV_LIBRARY_NOT_FOUND``.

``stop()``: command zero and wait for one servo frame that outputs it ->
``hdUnschedule`` -> ``hdStopScheduler`` -> ``hdDisable(HD_FORCE_OUTPUT)`` ->
``hdDisableDevice``.  Idempotent; safe after errors and after a failed start.
Devices still running at interpreter exit are stopped by an ``atexit`` hook.

Servo callback (HD scheduler thread, 1 kHz)
-------------------------------------------
``hdBeginFrame`` -> get positions (joint mode: ``HD_CURRENT_JOINT_ANGLES``,
rad; Cartesian: ``HD_CURRENT_POSITION``, mm -> m) and publish them under a lock
-> call the optional tick hook -> set the latest command (joint:
``HD_CURRENT_JOINT_TORQUE`` = N m x :data:`JOINT_TORQUE_HD_PER_NM`; Cartesian:
``HD_CURRENT_FORCE``, N) -> ``hdEndFrame`` -> drain ``hdGetError``.  An HD
error latches a fault: the command is zeroed from the next frame on, and the
code is returned by every later ``read``/``write`` with ``last_error =
(code, name, hdGetErrorString(code))``.  The HD error stack is LIFO, so after
draining it the *oldest* error of the tick is reported (the root cause).

Tick hook (device-driven loop)
------------------------------
``on_tick`` (constructor argument or attribute) is called as ``on_tick(tick)``
from the servo callback, every servo tick once ``start()`` has returned and
until a fault or ``stop()``, *inside the HD frame*: after the
new sample is published and before the command is sent.  A hook that calls
``read()`` then ``write()`` therefore sees this tick's sample and its command
goes out in the same frame (zero added latency), so a 1 kHz loop can be driven
by the device's own scheduler instead of a Python timer.  The hook runs in a
foreign (non-Python) thread holding the GIL and must be short (well below
1 ms); it must not call ``stop()`` (that only requests a stop from there), or
block.  An exception in the hook latches ``DEV_CALLBACK_EXCEPTION``.

The GIL
-------
The servo callback is Python, so every tick it must take the GIL.  If another
Python thread busy-spins (e.g. a loop's spin-wait before its deadline), the
callback waits up to ``sys.getswitchinterval()`` (5 ms by default): measured
with the stand-in, servo gaps p99 5.8 ms / max 16 ms at 5 ms, versus p99
1.25 ms at 0.2 ms.  Either drive the loop from ``on_tick`` (and let the main
thread sleep), or lower the switch interval -- ``gil_switch_interval_s=2e-4``
makes ``start()`` set it and ``stop()`` restore it.  Do not start/stop
``tracemalloc`` while a TouchDevice runs: CPython 3.11 can crash when
tracemalloc is stopped while a foreign thread is calling into Python.

Units and conventions
---------------------
Joint mode: ``q`` = the first three of ``HD_CURRENT_JOINT_ANGLES`` (waist,
shoulder, elbow; OpenHaptics measures the elbow angle absolutely, not relative
to the shoulder -- the models' Touch kinematics must use the same convention).
Cartesian mode: position in m in the device's own frame (for a real Touch:
OpenHaptics' frame; for the stand-in: ``elsync_rt.models.touch3.fk`` with
its default geometry, and forces mapped to joint torques with touch3's
Jacobian transpose -- see ``hd_standin.c``).

Limits
------
Cartesian: per axis ``HD_NOMINAL_MAX_FORCE`` (3.3 N for the Touch if the
library does not report it), and the Euclidean norm of the force is also
limited to it (the device's limit is on the magnitude).  Joint: per joint
``HD_NOMINAL_MAX_FORCE * 0.135 m`` (0.4455 N m with 3.3 N) -- the torque that
puts the peak force at the end of one link; a derived bound, not a vendor
figure.  User ``limits`` are capped to these at ``start()``.
"""

from __future__ import annotations

import atexit
import ctypes
import math
import sys
import threading
import time
import weakref
from ctypes import CFUNCTYPE, POINTER, c_char_p, c_double, c_int, c_uint, c_ulong, c_ushort, c_void_p
from typing import Callable

import numpy as np

from .base import (
    DEV_CALLBACK_EXCEPTION,
    DEV_LIBRARY_INVALID,
    DEV_LIBRARY_NOT_FOUND,
    DEV_NONFINITE_STATE,
    DEV_NOT_STARTED,
    DEV_TIMEOUT,
    HD_DEVICE_FAULT,
    HD_INVALID_VALUE,
    HD_SUCCESS,
    Device,
    DeviceError,
    as_limits,
    Clamp,
    error_name,
)
from .sim import TOUCH_LINK_LENGTH_M

__all__ = [
    "TouchDevice",
    "HDErrorInfo",
    "HDCallback",
    "load_hd_library",
    "JOINT_TORQUE_HD_PER_NM",
    "POSITION_M_PER_HD",
    "TOUCH_PEAK_FORCE_N",
    "HD_CURRENT_POSITION",
    "HD_CURRENT_JOINT_ANGLES",
    "HD_NOMINAL_MAX_FORCE",
    "HD_NOMINAL_MAX_CONTINUOUS_FORCE",
    "HD_CURRENT_FORCE",
    "HD_CURRENT_JOINT_TORQUE",
    "HD_FORCE_OUTPUT",
    "HD_INVALID_HANDLE",
    "HD_CALLBACK_DONE",
    "HD_CALLBACK_CONTINUE",
    "HD_MAX_SCHEDULER_PRIORITY",
    "HD_DEFAULT_SCHEDULER_PRIORITY",
]

# --- HD constants (hdDefines.h) ---------------------------------------------
HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050            # mm
HD_CURRENT_VELOCITY = 0x2051            # mm/s (never used: output feedback)
HD_CURRENT_JOINT_ANGLES = 0x2100        # rad
HD_CURRENT_GIMBAL_ANGLES = 0x2150       # rad
HD_NOMINAL_MAX_FORCE = 0x2603           # N
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604  # N
HD_CURRENT_FORCE = 0x2700               # N
HD_CURRENT_JOINT_TORQUE = 0x2703        # mN m (per driver code; unconfirmed)
HD_FORCE_OUTPUT = 0x4000
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 65535
HD_DEFAULT_SCHEDULER_PRIORITY = 32767

#: HD_CURRENT_JOINT_TORQUE units per N m.  Open-source Touch drivers send
#: joint torques in mN m; this is NOT confirmed by a vendor document -- check
#: it on the hardware (e.g. hang a known weight) and change it here if needed.
JOINT_TORQUE_HD_PER_NM = 1000.0
#: metres per HD_CURRENT_POSITION unit (mm).
POSITION_M_PER_HD = 1e-3
#: Touch peak force (N), used when the library does not report HD_NOMINAL_MAX_FORCE.
TOUCH_PEAK_FORCE_N = 3.3


class HDErrorInfo(ctypes.Structure):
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


_LIVE: "weakref.WeakSet[TouchDevice]" = weakref.WeakSet()


@atexit.register
def _stop_live_devices() -> None:   # pragma: no cover - exercised at exit
    for dev in list(_LIVE):
        try:
            dev.stop()
        except Exception:  # noqa: BLE001
            pass


class TouchDevice(Device):
    """A Touch driven by the HD scheduler (see the module docstring).

    Parameters
    ----------
    library_path : str
        Path or soname of the HD library (``"libHD.so"``).
    device_name : str | None
        Configured device name (``"Default Device"``); ``None`` passes
        ``HD_DEFAULT_DEVICE`` (NULL), which fails on some Linux setups.
    mode : ``"joint"`` | ``"cartesian"``
    limits : float | array_like of 3 | None
        Max ``|command|`` per axis (N m or N); None = the device maxima.
    on_tick : callable ``(tick: int) -> None`` | None
        Hook called from the servo callback every tick (see module docstring).
    scheduler_rate_hz : int
        ``hdSetSchedulerRate`` value (1000).
    priority : int
        Priority of the servo callback (``HD_MAX_SCHEDULER_PRIORITY``).
    start_timeout : float
        Seconds ``start()`` waits for the first servo ticks.
    ignore_errors : iterable of int
        HD codes that are counted (``ignored_errors``) but do not latch a
        fault, e.g. ``{HD_WARM_MOTORS}``; empty by default (everything latches).
    gil_switch_interval_s : float | None
        If set, ``start()`` calls ``sys.setswitchinterval`` with it (process
        wide) and ``stop()`` restores the previous value.  See "The GIL".

    Attributes (besides the protocol's): ``ticks`` (servo callbacks run),
    ``max_force_N`` (nominal max force used), ``max_force_norm`` (Cartesian
    force-magnitude limit, N), ``ignored_errors``.
    """

    n = 3

    def __init__(self, library_path: str = "libHD.so", device_name: str | None = "Default Device",
                 mode: str = "joint", limits=None, *, on_tick: Callable[[int], None] | None = None,
                 scheduler_rate_hz: int = 1000, priority: int = HD_MAX_SCHEDULER_PRIORITY,
                 start_timeout: float = 1.0, ignore_errors=(),
                 gil_switch_interval_s: float | None = None):
        if mode not in ("joint", "cartesian"):
            raise ValueError(f"mode: expected 'joint' or 'cartesian', got {mode!r}")
        if not (0 <= int(priority) <= HD_MAX_SCHEDULER_PRIORITY):
            raise ValueError(f"priority: expected 0..65535, got {priority}")
        self.library_path = str(library_path)
        self.device_name = device_name
        self.mode = mode
        self.n = 3
        self._user_limits = None if limits is None else as_limits(limits, 3)
        self.max_force_N = TOUCH_PEAK_FORCE_N
        self.limits = self._device_limits(self.max_force_N)
        if self._user_limits is not None:
            self.limits = np.minimum(self._user_limits, self.limits)
        self.max_force_norm = self.max_force_N
        self.on_tick = on_tick
        self.scheduler_rate_hz = int(scheduler_rate_hz)
        self.priority = int(priority)
        self.start_timeout = float(start_timeout)
        self.ignore_errors = frozenset(int(c) for c in ignore_errors)
        if gil_switch_interval_s is not None and not (0 < gil_switch_interval_s < 1):
            raise ValueError(f"gil_switch_interval_s: expected 0 < s < 1, got {gil_switch_interval_s}")
        self.gil_switch_interval_s = gil_switch_interval_s
        self._saved_switch_interval: float | None = None
        self.last_error = None
        self.clamped = 0
        self.ticks = 0
        self.ignored_errors = 0

        self._hd: _HD | None = None
        self._handle = HD_INVALID_HANDLE
        self._sched_handle = 0
        self._scheduler_started = False
        self._force_enabled = False
        self._running = False
        self._fault = 0
        self._stop_req = False
        self._servo_ident = None
        self._lock = threading.Lock()

        # preallocated buffers
        self._sample = np.zeros(3)                 # SI positions, published by the servo
        self._cmd = np.zeros(3)                    # clamped command, SI
        self._clamp = Clamp(3)
        self._raw_in = (c_double * 3)()
        self._raw_out = (c_double * 3)()
        self._raw_one = (c_double * 1)()
        self._raw_in_np = np.ctypeslib.as_array(self._raw_in)
        self._raw_out_np = np.ctypeslib.as_array(self._raw_out)
        if mode == "joint":
            self._pos_enum, self._cmd_enum = HD_CURRENT_JOINT_ANGLES, HD_CURRENT_JOINT_TORQUE
            self._in_scale, self._out_scale = 1.0, JOINT_TORQUE_HD_PER_NM
        else:
            self._pos_enum, self._cmd_enum = HD_CURRENT_POSITION, HD_CURRENT_FORCE
            self._in_scale, self._out_scale = POSITION_M_PER_HD, 1.0
        self._servo_cb = None
        self._first_cb = None

    # ------------------------------------------------------------- helpers
    def _device_limits(self, max_force_N: float) -> np.ndarray:
        if self.mode == "cartesian":
            return np.full(3, max_force_N)
        return np.full(3, max_force_N * TOUCH_LINK_LENGTH_M)

    def _check(self, what: str) -> None:
        """Raise DeviceError if the HD error stack holds an error."""
        errs = self._hd.drain()
        if errs:
            code, internal = errs[-1]              # oldest = root cause
            more = ", ".join(error_name(c) for c, _ in errs[:-1])
            raise DeviceError(code, f"{what} failed" + (f" (then: {more})" if more else ""),
                              text=self._hd.error_string(code), internal=internal)

    def _latch(self, code: int, text: str) -> None:
        if self._fault:
            return
        self._cmd.fill(0.0)
        self.last_error = (int(code), error_name(code), text)
        self._fault = int(code)

    def _on_hd_errors(self, first: HDErrorInfo) -> None:
        """Servo thread: drain the error stack after `first` and latch."""
        errs = [(int(first.errorCode), int(first.internalErrorCode))] + self._hd.drain()
        fatal = [(c, i) for c, i in errs if c not in self.ignore_errors]
        self.ignored_errors += len(errs) - len(fatal)
        if not fatal:
            return
        code, internal = fatal[-1]                  # LIFO stack: last popped = oldest
        text = self._hd.error_string(code)
        if internal:
            text += f" (internal {internal})"
        others = sorted({c for c, _ in fatal[:-1]} - {code})
        if others:
            text += " (also: " + ", ".join(error_name(c) for c in others) + ")"
        self._latch(code, text)

    def _make_callbacks(self):
        hd = self._hd
        h = self._handle
        begin, end = hd.hdBeginFrame, hd.hdEndFrame
        getd, setd, geterr = hd.hdGetDoublev, hd.hdSetDoublev, hd.hdGetError
        pos_enum, cmd_enum = self._pos_enum, self._cmd_enum
        raw_in, raw_out = self._raw_in, self._raw_out
        raw_in_np, raw_out_np = self._raw_in_np, self._raw_out_np
        in_scale, out_scale = self._in_scale, self._out_scale
        sample, cmd, lock = self._sample, self._cmd, self._lock
        finite = Clamp(3).all_finite
        CONT = HD_CALLBACK_CONTINUE

        def servo(_data):
            try:
                begin(h)
                try:
                    getd(pos_enum, raw_in)
                    # check before publishing: a reader must never get a non-finite sample with status 0
                    if finite(raw_in_np):
                        with lock:
                            np.multiply(raw_in_np, in_scale, out=sample)
                            self.ticks += 1
                            tick = self.ticks
                    else:
                        with lock:
                            self.ticks += 1
                            tick = self.ticks
                        self._latch(DEV_NONFINITE_STATE, "device returned a non-finite position")
                    if self._servo_ident is None:
                        self._servo_ident = threading.get_ident()
                    hook = self.on_tick
                    if hook is not None and self._running and not self._fault and not self._stop_req:
                        hook(tick)
                    with lock:
                        if self._fault or self._stop_req:
                            raw_out_np.fill(0.0)
                        else:
                            np.multiply(cmd, out_scale, out=raw_out_np)
                except BaseException as exc:  # noqa: BLE001 -- never let it escape into C
                    raw_out_np.fill(0.0)
                    self._latch(DEV_CALLBACK_EXCEPTION, f"servo callback / tick hook raised {exc!r}")
                setd(cmd_enum, raw_out)
                end(h)
                e = geterr()
                if e.errorCode != HD_SUCCESS:
                    self._on_hd_errors(e)
            except BaseException as exc:  # noqa: BLE001
                self._latch(DEV_CALLBACK_EXCEPTION, f"servo callback raised {exc!r}")
            return CONT

        def first_sample(_data):
            try:
                begin(h)
                getd(pos_enum, raw_in)
                end(h)
                with lock:
                    np.multiply(raw_in_np, in_scale, out=sample)
            except BaseException as exc:  # noqa: BLE001
                self._latch(DEV_CALLBACK_EXCEPTION, f"first-sample callback raised {exc!r}")
            return HD_CALLBACK_DONE

        return HDCallback(servo), HDCallback(first_sample)

    # ----------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Open, arm and start servoing the device (see module docstring).
        No-op if already running.  Raises DeviceError."""
        if self._running:
            return
        if self._hd is not None or self._handle != HD_INVALID_HANDLE:
            self.stop()                              # leftovers of a failed run
        hd = load_hd_library(self.library_path)
        self._hd = hd
        self._fault = 0
        self.last_error = None
        self._stop_req = False
        self._servo_ident = None
        self.ticks = 0
        self.clamped = 0
        self._cmd.fill(0.0)
        stale = hd.drain()                           # errors left by someone else
        del stale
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

            hd.hdGetDoublev(HD_NOMINAL_MAX_FORCE, self._raw_one)
            if not hd.drain() and math.isfinite(self._raw_one[0]) and self._raw_one[0] > 0:
                self.max_force_N = float(self._raw_one[0])
            else:
                self.max_force_N = TOUCH_PEAK_FORCE_N
            lim = self._device_limits(self.max_force_N)
            self.limits = lim if self._user_limits is None else np.minimum(self._user_limits, lim)
            self.max_force_norm = self.max_force_N

            hd.hdEnable(HD_FORCE_OUTPUT)
            self._check("hdEnable(HD_FORCE_OUTPUT)")
            self._force_enabled = True
            hd.hdSetSchedulerRate(self.scheduler_rate_hz)
            self._check(f"hdSetSchedulerRate({self.scheduler_rate_hz})")
            hd.hdStartScheduler()
            self._scheduler_started = True
            self._check("hdStartScheduler")

            if self.gil_switch_interval_s is not None and self._saved_switch_interval is None:
                self._saved_switch_interval = sys.getswitchinterval()
                sys.setswitchinterval(self.gil_switch_interval_s)
            self._servo_cb, self._first_cb = self._make_callbacks()
            hd.hdScheduleSynchronous(self._first_cb, None, self.priority)
            self._check("first sample (hdScheduleSynchronous)")
            if self._fault:
                raise DeviceError(self._fault, "first sample failed", text=self.last_error[2])

            self._sched_handle = int(hd.hdScheduleAsynchronous(self._servo_cb, None, self.priority))
            self._check("hdScheduleAsynchronous(servo)")
            if self._sched_handle == 0:
                raise DeviceError(HD_INVALID_VALUE, "hdScheduleAsynchronous returned handle 0")

            deadline = time.monotonic() + self.start_timeout
            while self.ticks < 2 and not self._fault:
                if time.monotonic() > deadline:
                    raise DeviceError(DEV_TIMEOUT, f"the HD servo loop did not tick within "
                                      f"{self.start_timeout} s after hdStartScheduler")
                time.sleep(0.001)
            if self._fault:
                code, name, text = self.last_error
                raise DeviceError(code, "the servo loop reported an error at start", text=text)
        except BaseException:
            self.stop()
            raise
        self._running = True
        _LIVE.add(self)

    def stop(self) -> None:
        """Zero the output, then unschedule, stop the scheduler, disable the
        device.  Idempotent.  From the tick hook (servo thread) it only zeroes
        the output and requests the stop; call it again from another thread."""
        with self._lock:
            self._cmd.fill(0.0)
        self._stop_req = True
        self._running = False
        if self._servo_ident is not None and threading.get_ident() == self._servo_ident:
            return
        hd = self._hd
        if hd is None:
            return
        try:
            if self._sched_handle:
                t0 = self.ticks
                deadline = time.monotonic() + 0.1
                while self.ticks < t0 + 2 and time.monotonic() < deadline:
                    time.sleep(0.001)                # let zero go out in a frame
                hd.hdUnschedule(self._sched_handle)
                self._sched_handle = 0
            if self._scheduler_started:
                hd.hdStopScheduler()
                self._scheduler_started = False
            if self._handle != HD_INVALID_HANDLE:
                if self._force_enabled:
                    hd.hdDisable(HD_FORCE_OUTPUT)
                    self._force_enabled = False
                hd.hdDisableDevice(self._handle)
                self._handle = HD_INVALID_HANDLE
            hd.drain()
        except Exception:  # noqa: BLE001 -- stop must not raise
            pass
        finally:
            if self._saved_switch_interval is not None:
                sys.setswitchinterval(self._saved_switch_interval)
                self._saved_switch_interval = None
            self._hd = None
            _LIVE.discard(self)

    # ------------------------------------------------------------- loop API
    def read(self, out: np.ndarray) -> int:
        """Copy the latest servo sample (rad, or m) into ``out``; return 0,
        ``DEV_NOT_STARTED`` or the latched fault code."""
        if not self._running:
            return DEV_NOT_STARTED
        with self._lock:
            if self._fault:
                return self._fault
            np.copyto(out, self._sample)
        return 0

    def write(self, cmd: np.ndarray) -> int:
        """Store ``cmd`` (N m, or N) clamped to ``limits`` (and, Cartesian, to
        ``|F| <= max_force_norm``) for the next servo frame; return status."""
        if not self._running:
            return DEV_NOT_STARTED
        if self._fault:
            return self._fault
        with self._lock:
            r = self._clamp.apply(cmd, self.limits, self._cmd)
            if r < 0:
                self._latch(HD_INVALID_VALUE, "non-finite command")
                return self._fault
            if self.mode == "cartesian":
                nrm = math.sqrt(float(np.dot(self._cmd, self._cmd)))
                if nrm > self.max_force_norm:
                    np.multiply(self._cmd, self.max_force_norm / nrm, out=self._cmd)
                    r = 1
        self.clamped += r
        return self._fault

    @property
    def command(self) -> np.ndarray:
        """Copy of the stored (clamped) command, SI."""
        with self._lock:
            return self._cmd.copy()

    @property
    def running(self) -> bool:
        return self._running
