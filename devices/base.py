"""Device protocol: a small lifecycle plus ``read`` / ``write`` (docs/architecture.md, rule 3).

Modelled on a ros2_control hardware interface:

* ``start()``  -- acquire and arm the device; may raise :class:`DeviceError`.
* ``read(out)`` -- fill ``out`` (shape ``(n,)``, float64) with positions in SI
  units (rad in joint mode, m in Cartesian mode); return a status code.
* ``write(cmd)`` -- command torque (N m, joint mode) or force (N, Cartesian
  mode), clamped to ``limits`` before it reaches the hardware; return a status.
* ``stop()`` -- zero the output and release the device; idempotent and safe
  to call at any time, including after errors or a failed ``start()``.

Inside the loop nothing raises: ``read``/``write`` return ``0`` (``HD_SUCCESS``)
or a non-zero error code.  Codes below ``0x1000`` are OpenHaptics HD error
codes (:data:`HD_ERROR_NAMES`); codes from ``0x1000`` up are this package's own
(:data:`DEV_ERROR_NAMES`).  Any non-zero status is a *latched fault*: the
device has zeroed its output, keeps returning the same code from every
``read``/``write`` and ignores commands until ``stop()`` and a new ``start()``.
``last_error`` then holds ``(code, name, text)``.

The runtime never asks a device for velocity: the controllers are output
feedback, so the protocol has no velocity getter on purpose.
"""

from __future__ import annotations

import abc

import numpy as np
from numba import njit

__all__ = [
    "Device",
    "SimulatedPlant",
    "ServoDriven",
    "DeviceError",
    "HD_ERROR_NAMES",
    "DEV_ERROR_NAMES",
    "ERROR_NAMES",
    "error_name",
    "HD_SUCCESS",
    "HD_INVALID_ENUM",
    "HD_INVALID_VALUE",
    "HD_INVALID_OPERATION",
    "HD_INVALID_INPUT_TYPE",
    "HD_BAD_HANDLE",
    "HD_WARM_MOTORS",
    "HD_EXCEEDED_MAX_FORCE",
    "HD_EXCEEDED_MAX_FORCE_IMPULSE",
    "HD_EXCEEDED_MAX_VELOCITY",
    "HD_FORCE_ERROR",
    "HD_DEVICE_FAULT",
    "HD_DEVICE_ALREADY_INITIATED",
    "HD_COMM_ERROR",
    "HD_COMM_CONFIG_ERROR",
    "HD_TIMER_ERROR",
    "HD_ILLEGAL_BEGIN",
    "HD_ILLEGAL_END",
    "HD_FRAME_ERROR",
    "HD_INVALID_PRIORITY",
    "HD_SCHEDULER_FULL",
    "HD_INVALID_LICENSE",
    "DEV_NOT_STARTED",
    "DEV_LIBRARY_NOT_FOUND",
    "DEV_LIBRARY_INVALID",
    "DEV_NONFINITE_STATE",
    "DEV_PLANT_EXCEPTION",
    "DEV_CALLBACK_EXCEPTION",
    "DEV_TIMEOUT",
    "DEV_STALLED",
    "DEV_NOT_CALIBRATED",
    "DEV_SERVO_UNAVAILABLE",
    "all_finite",
]

# --- OpenHaptics HD error codes (hdDefines.h) -------------------------------
HD_SUCCESS = 0x0000
# function errors
HD_INVALID_ENUM = 0x0100
HD_INVALID_VALUE = 0x0101
HD_INVALID_OPERATION = 0x0102
HD_INVALID_INPUT_TYPE = 0x0103
HD_BAD_HANDLE = 0x0104
# force errors
HD_WARM_MOTORS = 0x0200
HD_EXCEEDED_MAX_FORCE = 0x0201
HD_EXCEEDED_MAX_FORCE_IMPULSE = 0x0202
HD_EXCEEDED_MAX_VELOCITY = 0x0203
HD_FORCE_ERROR = 0x0204
# device errors
HD_DEVICE_FAULT = 0x0300
HD_DEVICE_ALREADY_INITIATED = 0x0301
HD_COMM_ERROR = 0x0302
HD_COMM_CONFIG_ERROR = 0x0303
HD_TIMER_ERROR = 0x0304
# haptic rendering context
HD_ILLEGAL_BEGIN = 0x0400
HD_ILLEGAL_END = 0x0401
HD_FRAME_ERROR = 0x0402
# scheduler
HD_INVALID_PRIORITY = 0x0500
HD_SCHEDULER_FULL = 0x0501
# licensing
HD_INVALID_LICENSE = 0x0600

HD_ERROR_NAMES: dict[int, str] = {
    HD_SUCCESS: "HD_SUCCESS",
    HD_INVALID_ENUM: "HD_INVALID_ENUM",
    HD_INVALID_VALUE: "HD_INVALID_VALUE",
    HD_INVALID_OPERATION: "HD_INVALID_OPERATION",
    HD_INVALID_INPUT_TYPE: "HD_INVALID_INPUT_TYPE",
    HD_BAD_HANDLE: "HD_BAD_HANDLE",
    HD_WARM_MOTORS: "HD_WARM_MOTORS",
    HD_EXCEEDED_MAX_FORCE: "HD_EXCEEDED_MAX_FORCE",
    HD_EXCEEDED_MAX_FORCE_IMPULSE: "HD_EXCEEDED_MAX_FORCE_IMPULSE",
    HD_EXCEEDED_MAX_VELOCITY: "HD_EXCEEDED_MAX_VELOCITY",
    HD_FORCE_ERROR: "HD_FORCE_ERROR",
    HD_DEVICE_FAULT: "HD_DEVICE_FAULT",
    HD_DEVICE_ALREADY_INITIATED: "HD_DEVICE_ALREADY_INITIATED",
    HD_COMM_ERROR: "HD_COMM_ERROR",
    HD_COMM_CONFIG_ERROR: "HD_COMM_CONFIG_ERROR",
    HD_TIMER_ERROR: "HD_TIMER_ERROR",
    HD_ILLEGAL_BEGIN: "HD_ILLEGAL_BEGIN",
    HD_ILLEGAL_END: "HD_ILLEGAL_END",
    HD_FRAME_ERROR: "HD_FRAME_ERROR",
    HD_INVALID_PRIORITY: "HD_INVALID_PRIORITY",
    HD_SCHEDULER_FULL: "HD_SCHEDULER_FULL",
    HD_INVALID_LICENSE: "HD_INVALID_LICENSE",
}

# --- this package's own status codes (not HD codes; >= 0x1000) -------------
DEV_NOT_STARTED = 0x1001          # read/write before start() or after stop()
DEV_LIBRARY_NOT_FOUND = 0x1002    # the HD shared library could not be loaded
DEV_LIBRARY_INVALID = 0x1003      # loaded, but a required symbol is missing
DEV_NONFINITE_STATE = 0x1004      # simulated state or a device sample became NaN/inf
DEV_PLANT_EXCEPTION = 0x1005      # the simulated plant's dynamics callable raised
DEV_CALLBACK_EXCEPTION = 0x1006   # Python code in the servo callback (or tick hook) raised
DEV_TIMEOUT = 0x1007              # the device's servo loop did not tick in time
DEV_STALLED = 0x1008              # the servo loop stopped ticking while running (frame count frozen)
DEV_NOT_CALIBRATED = 0x1009       # the device needs manual calibration (stylus in the inkwell)
DEV_SERVO_UNAVAILABLE = 0x100A    # the native servo callback could not be built or loaded
DEV_SCHEDULER_BUSY = 0x100B       # the process's HD scheduler already serves another device of this driver

DEV_ERROR_NAMES: dict[int, str] = {
    DEV_NOT_STARTED: "DEV_NOT_STARTED",
    DEV_LIBRARY_NOT_FOUND: "DEV_LIBRARY_NOT_FOUND",
    DEV_LIBRARY_INVALID: "DEV_LIBRARY_INVALID",
    DEV_NONFINITE_STATE: "DEV_NONFINITE_STATE",
    DEV_PLANT_EXCEPTION: "DEV_PLANT_EXCEPTION",
    DEV_CALLBACK_EXCEPTION: "DEV_CALLBACK_EXCEPTION",
    DEV_TIMEOUT: "DEV_TIMEOUT",
    DEV_STALLED: "DEV_STALLED",
    DEV_NOT_CALIBRATED: "DEV_NOT_CALIBRATED",
    DEV_SERVO_UNAVAILABLE: "DEV_SERVO_UNAVAILABLE",
    DEV_SCHEDULER_BUSY: "DEV_SCHEDULER_BUSY",
}

#: Every status code a device in this package can return, with its name.
ERROR_NAMES: dict[int, str] = {**HD_ERROR_NAMES, **DEV_ERROR_NAMES}


def error_name(code: int) -> str:
    """Name of a status code, e.g. ``0x302 -> "HD_COMM_ERROR"``; unknown codes
    give ``"UNKNOWN_ERROR_0x...."``."""
    name = ERROR_NAMES.get(int(code))
    return name if name is not None else f"UNKNOWN_ERROR_0x{int(code):04X}"


class DeviceError(Exception):
    """A device failed outside the loop (typically in ``start()``).

    Attributes: ``code`` (int; the HD error code where one applies, else a
    ``DEV_*`` code), ``name`` (e.g. ``"HD_DEVICE_FAULT"``), ``text`` (the
    device's own description, e.g. from ``hdGetErrorString``; may be empty),
    ``internal`` (the vendor's internal error code, or None).
    """

    def __init__(self, code: int, message: str, *, name: str | None = None,
                 text: str = "", internal: int | None = None):
        self.code = int(code)
        self.name = name if name is not None else error_name(code)
        self.text = text
        self.internal = internal
        self.message = message
        super().__init__(f"{message} [{self.name} (0x{self.code:04X})"
                         + (f", internal {internal}" if internal is not None else "")
                         + (f": {text}" if text else "") + "]")

    @property
    def as_tuple(self) -> tuple[int, str, str]:
        """``(code, name, text)``, the same shape as ``Device.last_error``."""
        return (self.code, self.name, self.text or self.message)


class Device(abc.ABC):
    """Abstract device (see the module docstring for the contract).

    Attributes
    ----------
    mode : str
        ``"joint"`` (positions in rad, commands in N m) or ``"cartesian"``
        (positions in m, commands in N).
    n : int
        Dimension of positions and of commands.
    limits : numpy.ndarray, shape (n,)
        Max ``|command|`` per axis (N m or N); ``write`` clamps to it.
    last_error : tuple[int, str, str] | None
        ``(code, name, text)`` of the latched fault, or None.
    clamped : int
        Number of ``write`` calls in which at least one axis was clamped.
    """

    mode: str
    n: int
    limits: np.ndarray
    last_error: tuple[int, str, str] | None = None
    clamped: int = 0

    @abc.abstractmethod
    def start(self) -> None:
        """Acquire and arm the device; raise :class:`DeviceError` on failure."""

    @abc.abstractmethod
    def read(self, out: np.ndarray) -> int:
        """Fill ``out`` (float64, shape ``(n,)``) with positions; return status.

        Real-time safe: no allocation, no exception.  On a non-zero status the
        content of ``out`` is the last good sample (or untouched) and must not
        be used for control."""

    @abc.abstractmethod
    def write(self, cmd: np.ndarray) -> int:
        """Command ``cmd`` (shape ``(n,)``), clamped to ``limits``; return status.

        Real-time safe.  A non-finite command is a fault (HD_INVALID_VALUE):
        the output goes to zero and stays there."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Zero the output and release the device.  Idempotent, never raises
        for device reasons, safe after errors and after a failed start."""

    def loop_fault(self, code: int) -> int:
        """Latch and name a fault a compiled loop saw in this device's kernels (its read or write returned
        ``code``, and the loop zeroed the output); returns the status ``read`` returns from now on. A device
        whose loop kernels are its own Python ``read``/``write`` has latched it already."""
        return int(code)

    # ros2_control-style convenience: ``with dev: ...`` = start/stop
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# Optional abilities, beyond the Device contract. A device has one by subclassing its protocol
# (nominal, not by having methods of these names); the runtime checks them with isinstance.

class SimulatedPlant(abc.ABC):
    """A device whose plant is a simulation, so the runtime may place it and push it.

    The runtime holds it at the scenario's ``q0`` until ``t = 0`` (with zero torque since
    ``start()`` it would be falling under gravity; the thesis's plants rest there), and applies
    the scenario's disturbances to it as the world's torque (to a real device's command instead).
    """

    @abc.abstractmethod
    def set_state(self, q, qd=None) -> None:
        """Place the plant at ``(q, qd)`` now (rad, rad/s; ``qd`` default zero)."""

    @abc.abstractmethod
    def set_disturbance(self, tau_ext=None) -> None:
        """Add the external joint torque ``tau_ext`` (N m, one per joint, in both modes) to the
        plant's input from now on; ``None`` clears it. Not clamped: it models the world, not the
        actuator."""

    @abc.abstractmethod
    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the plant's exact ``(q, qd)`` (no encoder): ground truth, e.g. to map a world's
        force on the tool through ``J(q)'``. Controllers never use it (output feedback)."""


class ServoDriven(abc.ABC):
    """A device whose own servo loop runs the hardware (a Touch's HD scheduler): it publishes frames,
    sends the loop's latest command at every frame (zeroing it when stale), and reports what happened.

    The runtime can let its frames drive the loop (``device.clock: device``), clears the warm-up
    command before the loop, and logs its events, counters and servo periods.

    Attributes: ``frame`` (count) and ``frame_t_ns`` (CLOCK_MONOTONIC, ns) of the frame the last
    ``read`` returned.
    """

    frame: int
    frame_t_ns: int

    @abc.abstractmethod
    def wait_frame(self) -> int:
        """Block (without the GIL) until the servo publishes a frame newer than the last ``read``;
        return a status (non-zero if none comes in time, or a latched fault)."""

    @abc.abstractmethod
    def write(self, cmd: np.ndarray, tick: int = 0) -> int:
        """:meth:`Device.write`, the command stamped with the loop tick that wrote it."""

    @abc.abstractmethod
    def clear_command(self) -> None:
        """Forget the stored command: zero output from the next frame, and nothing counts as stale
        until the next ``write``."""

    @abc.abstractmethod
    def poll_events(self) -> list[dict]:
        """What the servo reported since the last call, oldest first: dicts with ``kind`` and
        ``t_ns`` (CLOCK_MONOTONIC) and the event's own fields."""

    @abc.abstractmethod
    def counters(self) -> dict:
        """The servo's counts since start (frames, frames output as zero by cause, codes seen)."""

    @abc.abstractmethod
    def servo_periods(self, reset: bool = False) -> dict | None:
        """Statistics of the servo's frame periods (s) since start or the last ``reset``; None before
        any frame."""


def as_limits(limits, n: int, what: str = "limits") -> np.ndarray:
    """Validate ``limits`` (scalar or length-``n`` sequence, all > 0 and finite)
    into a fresh float64 array of shape ``(n,)``.  Raises ValueError."""
    arr = np.array(limits, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{what}: expected a scalar or {n} values, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what}: every value must be finite and > 0, got {arr.tolist()}")
    return arr


@njit(cache=True)
def all_finite(x):
    """Every entry finite (one compiled call: cheaper than ``np.isfinite(x).all()`` on a few values)."""
    for v in x:
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def _clamp(cmd, limits, out):
    for v in cmd:
        if not np.isfinite(v):
            return -1
    clamped = 0
    for i in range(cmd.shape[0]):
        v = cmd[i]
        if v > limits[i]:
            v = limits[i]
            clamped = 1
        elif v < -limits[i]:
            v = -limits[i]
            clamped = 1
        out[i] = v
    return clamped


@njit(cache=True)
def quantize(q, quantum, out):
    """``out <- round(q / quantum) * quantum``; False if the result is not finite."""
    ok = True
    for i in range(q.shape[0]):
        v = np.rint(q[i] / quantum) * quantum
        out[i] = v
        if not np.isfinite(v):
            ok = False
    return ok


class Clamp:
    """Allocation-free clamping to ``[-limits, limits]`` for vectors of size ``n``.

    The checks are small compiled loops: at these sizes (2-6 values) one
    call costs less than the 3-8 numpy ufunc calls of the vectorised form,
    and nothing is allocated. No arithmetic touches inf/nan, so no
    floating-point warnings either.
    """

    def __init__(self, n: int):
        self.n = n
        self.zeros = np.zeros(n)
        self.ones = np.ones(n)

    def all_finite(self, x: np.ndarray) -> bool:
        """True iff every entry of ``x`` (shape ``(n,)``) is finite."""
        return all_finite(x)

    def apply(self, cmd: np.ndarray, limits: np.ndarray, out: np.ndarray) -> int:
        """``out <- clip(cmd, -limits, limits)`` (``out`` must not alias ``cmd``).
        Returns -1 if ``cmd`` has a non-finite entry (``out`` untouched), 1 if
        some axis was clamped, else 0."""
        return _clamp(cmd, limits, out)


def clamp_into(cmd: np.ndarray, limits: np.ndarray, out: np.ndarray) -> int:
    """Convenience (allocating) form of :meth:`Clamp.apply`."""
    return Clamp(len(out)).apply(cmd, limits, out)
