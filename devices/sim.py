"""Simulated device: a plant integrated in real time between reads.

:class:`SimDevice` implements the :class:`~devices.base.Device` protocol on
top of any plant given as a pure function ``dynamics(q, qd, tau) -> qdd``
(numpy arrays, SI units), so the device does not depend on how the models are
implemented.  The runtime passes e.g.::

    SimDevice(lambda q, qd, tau: elsync_rt.models.forward_dynamics(kind, q, qd, tau, th),
              q0, limits=tau_max)

Time model
----------
The plant state ``(q, qd)`` lives at time ``t`` (a reading of ``clock``).  Each
``read()``/``write()``/``set_disturbance()`` first advances the state from
``t`` to ``clock()`` with Heun (explicit trapezoidal, RK2) substeps of equal
length ``h <= max_substep``, with the torque held at the last written command
(zero-order hold, exactly: ``write`` integrates up to "now" with the *old*
command before it latches the new one).  A long gap (say a 100 ms VM stall) is
just more substeps; a gap longer than ``max_gap`` (default 1 s) is integrated
for ``max_gap`` only and the rest is counted in ``time_dropped`` (the plant is
frozen for that time), which bounds the cost of one call.

Measurement model
-----------------
``read`` returns encoder-quantized joint angles ``round(q / quantum) * quantum``
(Cartesian mode: ``fk`` of the quantized angles, as a real device computes its
position from its encoders).  The default quantum models the Touch:
:data:`TOUCH_JOINT_QUANTUM_RAD`.

Faults
------
If the state becomes non-finite, or ``dynamics`` raises, the device latches a
fault (``DEV_NONFINITE_STATE`` / ``DEV_PLANT_EXCEPTION``), zeroes its output
and returns that code from every ``read``/``write`` -- never NaN -- until
``start()`` is called again.  A non-finite command latches ``HD_INVALID_VALUE``.

Cartesian mode
--------------
``read`` returns ``fk(q)`` (m) and ``write`` takes a force ``F`` (N) applied
as ``tau = J(q)^T F``, with ``J = jacobian(q)`` re-evaluated at every Heun
stage (the force, not the torque, is held).

Limits of a simulated Touch
---------------------------
``limits`` is the only clamp: per joint (N m) in joint mode, per axis (N) in
Cartesian mode.  The Touch's vendor limits live in :mod:`devices.touchspec`
(the per-joint torque clamp 0.200 / 0.350 / 0.200 N m of the vendor's
CommandJointTorque example, peak force 3.3 N, continuous force 0.88 N); the
configuration refuses limits above them for the Touch models, and the shipped
Touch scenarios pass them (``ch3_exp``: 0.200 / 0.350 N m; ``ch4_exp``: 3.3 N
per axis).  Unlike :class:`devices.TouchDevice`, a simulated device clamps
neither the joint torques ``J' F`` in Cartesian mode nor, in either mode, the
sustained (1 s RMS) tip force (``F``, or ``J^-T tau`` in joint mode); the
offline simulator clamps ``J' F`` to the config's ``torque_limit``.  The shipped gains keep every command inside
all of these, so none of the clamps acts (the configs give the margins).

Fast path
---------
Given ``kernels`` (a :class:`SimKernels`, which the runtime passes for the
scenario's models: :mod:`elsync_rt.runtime.simkernel`), ``read``, ``write``,
``set_state`` and ``set_disturbance`` advance the plant with one compiled call
each (time model, held torque, Heun, finite check, and the quantization and
copy into ``out`` or the clamp of the command).  It is the stepper path's
arithmetic, bit for bit; the device keeps its state in arrays the kernels
update (``t``, ``substeps``, ``time_dropped``, ``clamped`` read them).

Velocity is integrated internally but never returned by ``read`` (output
feedback).  Beyond the device protocol a SimDevice is a
:class:`~devices.base.SimulatedPlant`: the runtime may place the plant
(:meth:`set_state`), push it with the world's torque (:meth:`set_disturbance`)
and read its exact state (:meth:`true_state`, ground truth, never for control).

Registered as device type ``sim`` (:mod:`devices.registry`): built from the
scenario's plant model, with ``encoder_resolution`` (rad, 0 for none, or
``touch``, the default :data:`TOUCH_JOINT_QUANTUM_RAD`).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, NamedTuple

import numpy as np

from .base import (
    DEV_NONFINITE_STATE,
    DEV_NOT_STARTED,
    DEV_PLANT_EXCEPTION,
    HD_INVALID_VALUE,
    Device,
    DeviceError,
    SimulatedPlant,
    as_limits,
    Clamp,
    quantize,
    error_name,
)
from .registry import DeviceSetup, DeviceType, Setting, register

__all__ = ["SimDevice", "SimKernels", "SIM", "TOUCH_JOINT_QUANTUM_RAD", "TOUCH_POSITION_RESOLUTION_M",
           "TOUCH_LINK_LENGTH_M"]

#: Nominal position resolution of the Touch at the stylus (3D Systems data
#: sheet: > 450 dpi, i.e. ~0.055 mm).
TOUCH_POSITION_RESOLUTION_M = 0.055e-3
#: Touch link length l1 = l2 (m).
TOUCH_LINK_LENGTH_M = 0.135
#: Joint encoder quantum used by default: the nominal tip resolution seen
#: through one link, 0.055 mm / 0.135 m = 4.07e-4 rad (about 15 400 counts
#: per revolution).  This is a derived figure, not a vendor encoder spec.
TOUCH_JOINT_QUANTUM_RAD = TOUCH_POSITION_RESOLUTION_M / TOUCH_LINK_LENGTH_M

Dynamics = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

# What a SimKernels kernel returns (0: done); the device latches the fault with its code and text.
KERNEL_NONFINITE_STATE = 1   # the state became non-finite (DEV_NONFINITE_STATE)
KERNEL_ENCODER_OVERFLOW = 2  # q / quantum overflowed in read (DEV_NONFINITE_STATE)
KERNEL_INVALID_COMMAND = 3   # a non-finite command in write (HD_INVALID_VALUE)
# slots of the device's state arrays f (float64) and c (int64) that the kernels read and update
_F_T, _F_DROPPED, _F_H_MAX, _F_GAP_MAX, _F_QUANTUM = range(5)   # t, time_dropped, max_substep, max_gap, quantum
_C_SUBSTEPS, _C_CLAMPED, _C_CARTESIAN, _C_NQ, _C_N = range(5)   # substeps, clamped, mode, n_q, n


def _buffer_size(n_q: int, n: int) -> int:
    return 5 * n_q + 2 * n + 5


def _buffer_layout(buf: np.ndarray, n_q: int, n: int):
    """Views of a SimDevice's buffer: ``y = [q | qd]``, ``tau``, ``dist``, ``qq`` (``n_q`` each), ``cmd``,
    ``limits`` (``n`` each), ``f`` (the ``_F_*`` slots)."""
    o = 5 * n_q
    return (buf[:2 * n_q], buf[2 * n_q:3 * n_q], buf[3 * n_q:4 * n_q], buf[4 * n_q:o], buf[o:o + n],
            buf[o + n:o + 2 * n], buf[o + 2 * n:])


class SimKernels(NamedTuple):
    """A plant's compiled fast path for :class:`SimDevice`: the stepper path of ``_advance`` fused
    with the rest of ``read`` / ``write``, over the device's own buffers (no allocation).

    With ``buf`` (float64, :func:`_buffer_layout`: ``q, qd, tau`` (input torque), ``dist``
    (disturbance), ``qq`` (quantized angles), ``cmd`` (held command), ``limits``, ``f`` (the
    ``_F_*`` slots)), ``c`` (int64, the ``_C_*`` slots: counters, Cartesian mode, ``n_q``, ``n``)
    and the plant's arguments ``P = plant``, each returns 0 or a ``KERNEL_*`` code:

    * ``read(t_now, out, buf, c, *P)``: advance to ``t_now``, then ``out`` <- the angles
      quantized by ``f[_F_QUANTUM]`` (0: none) through ``qq``, or in Cartesian mode their ``fk``;
    * ``write(t_now, cmd_in, buf, c, *P)``: advance, then ``cmd`` <- ``cmd_in`` clamped to
      ``limits`` (``c[_C_CLAMPED] += 1`` if it was);
    * ``advance(t_now, buf, c, *P)``: advance only.

    To advance is what ``SimDevice._advance`` does with a stepper: if ``t_now > f[_F_T]``, set
    ``f[_F_T]``, drop and count the time beyond ``f[_F_GAP_MAX]``, take ``nsub`` Heun substeps of
    the same length with ``tau = cmd + dist`` held (Cartesian mode: ``tau`` holds ``J(q)' F`` on
    entry, computed by the device, and the kernel adds ``dist``), add ``nsub`` to
    ``c[_C_SUBSTEPS]`` and report a non-finite state.
    """

    read: Callable
    write: Callable
    advance: Callable
    plant: tuple


class SimDevice(Device, SimulatedPlant):
    """A simulated plant behind the device protocol.

    Parameters
    ----------
    dynamics : callable ``(q, qd, tau) -> qdd``
        Forward dynamics, arrays of shape ``(n_q,)`` in SI units.  It must not
        modify or keep its arguments (they are the device's own buffers).
    q0 : array_like, shape (n_q,)
        Initial joint angles (rad).  ``start()`` resets the state to
        ``(q0, qd0)``.
    limits : float or array_like, shape (n,)
        Max ``|command|`` per axis: N m (joint mode) or N (Cartesian mode).
    mode : ``"joint"`` | ``"cartesian"``
    fk, jacobian : callables ``q -> x`` (shape ``(n,)``, m) and
        ``q -> J`` (shape ``(n, n_q)``); required in Cartesian mode.
    qd0 : array_like, optional
        Initial joint velocity (rad/s), default zero.
    quantum_rad : float or None
        Encoder quantum (rad); ``None`` or ``0`` disables quantization.
    clock : callable ``() -> float``
        Seconds, monotonic.  Inject a fake clock for deterministic tests.
    max_substep : float
        Longest Heun substep (s).
    max_gap : float
        Longest time integrated by one call (s); the excess is dropped and
        counted in ``time_dropped``.
    stepper : callable ``(q, qd, tau, h, nsub) -> None``, optional
        A faster integrator of the same plant: ``nsub`` Heun substeps of
        length ``h`` in place on ``q``/``qd`` with ``tau`` held (e.g. a
        compiled one). With it, the actuator torque of a Cartesian command,
        ``J(q)' F``, is evaluated once per call and held, as a device that
        updates its motors once per servo frame does.
    kernels : SimKernels, optional
        The same integration (as ``stepper``) fused with the rest of each call:
        ``read``/``write``/``set_state``/``set_disturbance`` then make one
        compiled call each (plus, in Cartesian mode, ``jacobian`` and one
        numpy product for ``J(q)' F``), with the same numbers.  ``stepper``
        is then unused.

    Attributes (besides the protocol's): ``n_q``, ``t`` (clock time of the
    state), ``substeps`` (total Heun substeps taken), ``time_dropped`` (s).
    Zero array allocations in the device's own code on the read/write path
    (the ``dynamics``/``fk``/``jacobian`` callables may allocate).  All methods
    are thread-safe (one lock, also on the fast path), so a test harness may
    call :meth:`set_disturbance` from another thread.
    """

    def __init__(self, dynamics: Dynamics, q0, *, limits, mode: str = "joint",
                 fk: Callable | None = None, jacobian: Callable | None = None,
                 qd0=None, quantum_rad: float | None = TOUCH_JOINT_QUANTUM_RAD,
                 clock: Callable[[], float] = time.monotonic,
                 max_substep: float = 1e-3, max_gap: float = 1.0, stepper: Callable | None = None,
                 kernels: SimKernels | None = None):
        if mode not in ("joint", "cartesian"):
            raise ValueError(f"mode: expected 'joint' or 'cartesian', got {mode!r}")
        if not callable(dynamics):
            raise TypeError("dynamics must be a callable (q, qd, tau) -> qdd")
        q0 = np.array(q0, dtype=np.float64).reshape(-1)
        if q0.size == 0 or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0: expected a non-empty finite vector, got {q0.tolist()}")
        n_q = q0.size
        qd0 = np.zeros(n_q) if qd0 is None else np.array(qd0, dtype=np.float64).reshape(-1)
        if qd0.shape != (n_q,) or not np.all(np.isfinite(qd0)):
            raise ValueError(f"qd0: expected {n_q} finite values, got {qd0.tolist()}")
        if not (max_substep > 0 and math.isfinite(max_substep)):
            raise ValueError(f"max_substep: expected a finite value > 0, got {max_substep}")
        if not (max_gap > 0 and math.isfinite(max_gap)):
            raise ValueError(f"max_gap: expected a finite value > 0, got {max_gap}")
        if quantum_rad is not None and not (quantum_rad >= 0 and math.isfinite(quantum_rad)):
            raise ValueError(f"quantum_rad: expected None or a finite value >= 0, got {quantum_rad}")

        if mode == "cartesian":
            if fk is None or jacobian is None:
                raise ValueError("cartesian mode needs both fk(q) and jacobian(q)")
            x0 = np.asarray(fk(q0), dtype=np.float64).reshape(-1)
            n = x0.size
            J0 = np.asarray(jacobian(q0), dtype=np.float64)
            if J0.shape != (n, n_q):
                raise ValueError(f"jacobian(q0): expected shape {(n, n_q)}, got {J0.shape}")
        else:
            n = n_q

        self.mode = mode
        self.n = n
        self.n_q = n_q
        self.limits = as_limits(limits, n)
        self.last_error = None

        self._dyn = dynamics
        self._stepper = stepper
        self._fk = fk
        self._jac = jacobian
        self._clock = clock
        self._h_max = float(max_substep)
        self._gap_max = float(max_gap)
        self._quantum = float(quantum_rad) if quantum_rad else 0.0
        self._q0 = q0
        self._qd0 = qd0
        self._lock = threading.Lock()
        self._started = False
        self._fault = 0

        # preallocated buffers (never reallocated)
        z = lambda m: np.zeros(m, dtype=np.float64)  # noqa: E731
        # one buffer [q | qd | tau | dist | qq | cmd | limits | f] (_buffer_layout) and the counters c,
        # the state the kernels update in place (two arguments instead of nine); views made once
        self._buf = z(_buffer_size(n_q, n))
        v = _buffer_layout(self._buf, n_q, n)
        self._y, self._tau, self._dist, self._qq, self._cmd, lim, self._f = v
        np.copyto(lim, self.limits)
        self.limits = lim
        self._f[:] = (math.nan, 0.0, self._h_max, self._gap_max, self._quantum)
        self._c = np.array([0, 0, mode == "cartesian", n_q, n], dtype=np.int64)
        # predictor yp, stage derivatives K1, K2 = [qd | qdd] of the Python path
        self._yp, self._K1, self._K2 = z(2 * n_q), z(2 * n_q), z(2 * n_q)
        self._q, self._qd = self._y[:n_q], self._y[n_q:]
        self._qp, self._qdp = self._yp[:n_q], self._yp[n_q:]
        self._K1q, self._K1qd = self._K1[:n_q], self._K1[n_q:]
        self._K2q, self._K2qd = self._K2[:n_q], self._K2[n_q:]
        # self._tau: input torque, _dist: external joint torque (N m), _qq: quantized angles,
        # _cmd: held command (N m or N)
        self._clamp = Clamp(n)
        self._finy = Clamp(2 * n_q)              # (its all_finite) for the state
        self._cart = mode == "cartesian"
        self._kread = self._kwrite = self._kadvance = None
        if kernels is not None:
            if not isinstance(kernels, SimKernels):
                raise TypeError(f"kernels: expected a SimKernels, got {type(kernels).__name__}")
            self._kread, self._kwrite, self._kadvance = kernels.read, kernels.write, kernels.advance
            self._kargs = (self._buf, self._c) + tuple(kernels.plant)

    # ------------------------------------------------------------ counters
    @property
    def t(self) -> float:
        """Clock time of the state (s); NaN before the first ``start()``."""
        return float(self._f[_F_T])

    @property
    def substeps(self) -> int:
        """Heun substeps taken in total."""
        return int(self._c[_C_SUBSTEPS])

    @property
    def time_dropped(self) -> float:
        """Time not integrated (beyond ``max_gap`` in one call), s."""
        return float(self._f[_F_DROPPED])

    @property
    def clamped(self) -> int:
        """Commands that ``write`` clamped."""
        return int(self._c[_C_CLAMPED])

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Reset the state to ``(q0, qd0)`` at ``t = clock()``, clear any fault
        and arm the device.  Raises :class:`DeviceError` if ``dynamics`` fails
        or returns the wrong shape at the initial state."""
        with self._lock:
            np.copyto(self._q, self._q0)
            np.copyto(self._qd, self._qd0)
            self._cmd.fill(0.0)
            self._fault = 0
            self.last_error = None
            try:
                qdd = np.asarray(self._dyn(self._q, self._qd, self._tau), dtype=np.float64)
            except Exception as exc:  # noqa: BLE001
                raise DeviceError(DEV_PLANT_EXCEPTION,
                                  f"SimDevice.start: dynamics raised {exc!r} at q0") from exc
            if qdd.shape != (self.n_q,):
                raise DeviceError(DEV_PLANT_EXCEPTION,
                                  f"SimDevice.start: dynamics returned shape {qdd.shape}, "
                                  f"expected {(self.n_q,)}")
            self._f[_F_T] = float(self._clock())
            self._started = True

    def stop(self) -> None:
        """Zero the output and disarm.  The state is kept (frozen); the
        latched fault, if any, stays readable in ``last_error``."""
        with self._lock:
            self._cmd.fill(0.0)
            self._started = False

    # ------------------------------------------------------------- loop API
    def read(self, out: np.ndarray) -> int:
        """Advance to ``clock()`` and fill ``out`` with quantized positions
        (rad, or m in Cartesian mode).  Returns 0 or a latched fault code."""
        with self._lock:
            if not self._started:
                return DEV_NOT_STARTED
            if self._fault:
                return self._fault
            if self._kread is not None:
                t_now = self._clock()
                if self._cart and self._jt_force(t_now):
                    return self._fault
                try:
                    r = self._kread(t_now, out, *self._kargs)
                except Exception as exc:  # noqa: BLE001 -- never raise in the loop
                    return self._latch(DEV_PLANT_EXCEPTION, f"stepper raised {exc!r}")
                return self._kernel_fault(r, t_now) if r else 0
            status = self._advance(self._clock())
            if status:
                return status
            q = self._q
            if self._quantum > 0.0:
                qq = self._qq
                if not quantize(q, self._quantum, qq):  # q/quantum overflows for |q| near 1e305
                    return self._latch(DEV_NONFINITE_STATE, f"encoder reading overflowed at q={q.tolist()}")
                q = qq
            if self.mode == "joint":
                np.copyto(out, q)
            else:
                try:
                    np.copyto(out, self._fk(q))
                except Exception as exc:  # noqa: BLE001
                    return self._latch(DEV_PLANT_EXCEPTION, f"fk raised {exc!r}")
            return 0

    def write(self, cmd: np.ndarray) -> int:
        """Advance to ``clock()`` under the previous command, then hold
        ``cmd`` (N m, or N in Cartesian mode) clamped to ``limits``."""
        with self._lock:
            if not self._started:
                return DEV_NOT_STARTED
            if self._fault:
                return self._fault
            if self._kwrite is not None:
                t_now = self._clock()
                if self._cart and self._jt_force(t_now):
                    return self._fault
                try:
                    r = self._kwrite(t_now, cmd, *self._kargs)
                except Exception as exc:  # noqa: BLE001 -- never raise in the loop
                    return self._latch(DEV_PLANT_EXCEPTION, f"stepper raised {exc!r}")
                return self._kernel_fault(r, t_now) if r else 0
            status = self._advance(self._clock())
            if status:
                return status
            r = self._clamp.apply(cmd, self.limits, self._cmd)
            if r < 0:
                return self._latch(HD_INVALID_VALUE, "non-finite command")
            self._c[_C_CLAMPED] += r
            return 0

    # ------------------------------------------------ SimulatedPlant
    def set_disturbance(self, tau_ext=None) -> None:
        """Add an external joint torque ``tau_ext`` (N m, shape ``(n_q,)``,
        in both modes) to the plant input from now on; ``None`` clears it.
        Not clamped: it models the world, not the actuator."""
        with self._lock:
            if self._started and not self._fault:
                self._advance_now()
            if tau_ext is None:
                self._dist.fill(0.0)
            else:
                np.copyto(self._dist, np.asarray(tau_ext, dtype=np.float64).reshape(self.n_q))

    def set_state(self, q, qd=None) -> None:
        """Place the plant at ``(q, qd)`` now (``qd`` default zero)."""
        with self._lock:
            if self._started and not self._fault:
                # the clock moves to now, the time since the last call is not integrated: its motion is replaced
                # here, and a plant let go meanwhile (a long pause under gravity) could only fault on it
                self._f[_F_T] = max(self._clock(), float(self._f[_F_T]))   # never backwards, as _advance
            np.copyto(self._q, np.asarray(q, dtype=np.float64).reshape(self.n_q))
            if qd is None:
                self._qd.fill(0.0)
            else:
                np.copyto(self._qd, np.asarray(qd, dtype=np.float64).reshape(self.n_q))

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the unquantized ``(q, qd)`` at time ``t`` -- ground truth
        for tests and logs; controllers must not use it (output feedback)."""
        with self._lock:
            return self._q.copy(), self._qd.copy()

    @property
    def command(self) -> np.ndarray:
        """Copy of the held (clamped) command, N m or N."""
        with self._lock:
            return self._cmd.copy()

    def loop_kernels(self, running: bool = True):
        """``(read, write, args)`` for a caller that runs the loop in compiled code and calls the kernels
        itself (``elsync_rt.runtime.loop``): ``read(t_now, out, *args)`` and ``write(t_now, cmd,
        *args)``, with ``t_now = time.monotonic()``'s clock in s, and every nonzero result handed to
        :meth:`kernel_result`. None unless that is exactly what ``read``/``write`` do here: kernels
        given, joint mode (Cartesian mode computes ``J' F`` in numpy first), the default clock, and (with
        ``running``) started and not faulted. The caller holds no lock: nothing else may use the device
        meanwhile."""
        with self._lock:
            if self._kread is None or self._cart or self._clock is not time.monotonic or \
                    (running and (not self._started or self._fault)):
                return None
            return self._kread, self._kwrite, self._kargs

    def loop_fault(self, code: int) -> int:
        """A kernel's nonzero result in the compiled loop (``Device.loop_fault``): latched as ``kernel_result``."""
        return self.kernel_result(code, time.monotonic())

    def kernel_result(self, r: int, t_now: float) -> int:
        """The status ``read``/``write`` return for a kernel's nonzero result ``r`` at ``t_now`` (latched)."""
        with self._lock:
            return self._kernel_fault(r, t_now)

    # -------------------------------------------------------------- private
    def _latch(self, code: int, text: str) -> int:
        self._fault = code
        self.last_error = (code, error_name(code), text)
        self._cmd.fill(0.0)
        return code

    def _advance_now(self) -> int:
        """Advance to ``clock()`` (the kernel's or the Python path)."""
        t_now = self._clock()
        if self._kadvance is None:
            return self._advance(t_now)
        if self._cart and self._jt_force(t_now):
            return self._fault
        try:
            r = self._kadvance(t_now, *self._kargs)
        except Exception as exc:  # noqa: BLE001
            return self._latch(DEV_PLANT_EXCEPTION, f"stepper raised {exc!r}")
        return self._kernel_fault(r, t_now) if r else 0

    def _jt_force(self, t_now) -> int:
        """Fast path, Cartesian mode: ``tau <- J(q)' F`` if the kernel will step (numpy's product,
        as ``_input_torque``: a compiled loop would round differently); non-zero if it latched."""
        f = self._f
        dt = t_now - float(f[_F_T])
        if dt > 0.0:
            try:
                np.matmul(self._cmd, self._jac(self._q), out=self._tau)   # (J^T F)^T = F^T J
            except Exception as exc:  # noqa: BLE001
                f[_F_T] = t_now            # as _advance, which had moved the clock before it raised
                if dt > self._gap_max:
                    f[_F_DROPPED] += dt - self._gap_max
                return self._latch(DEV_PLANT_EXCEPTION, f"stepper raised {exc!r}")
        return 0

    def _kernel_fault(self, r: int, t_now) -> int:
        """Latch what a kernel reported, with the codes and texts of the Python path."""
        q, qd = self._q, self._qd
        if r == KERNEL_NONFINITE_STATE:
            return self._latch(DEV_NONFINITE_STATE, f"simulated state became non-finite at t={t_now:.6f} "
                                                    f"(q={q.tolist()}, qd={qd.tolist()})")
        if r == KERNEL_ENCODER_OVERFLOW:
            return self._latch(DEV_NONFINITE_STATE, f"encoder reading overflowed at q={q.tolist()}")
        if r == KERNEL_INVALID_COMMAND:
            return self._latch(HD_INVALID_VALUE, "non-finite command")
        return self._latch(DEV_PLANT_EXCEPTION, f"stepper kernel returned {r}")

    def _input_torque(self, q: np.ndarray) -> None:
        """self._tau <- actuator torque at q (+ disturbance)."""
        if self.mode == "joint":
            np.add(self._cmd, self._dist, out=self._tau)
        else:
            np.matmul(self._cmd, self._jac(q), out=self._tau)   # (J^T F)^T = F^T J
            np.add(self._tau, self._dist, out=self._tau)

    def _advance(self, t_now: float) -> int:
        f = self._f
        dt = t_now - float(f[_F_T])
        if not dt > 0.0:          # same instant, clock went backwards, or NaN
            return 0
        f[_F_T] = t_now
        if dt > self._gap_max:
            f[_F_DROPPED] += dt - self._gap_max
            dt = self._gap_max
        nsub = int(math.ceil(dt / self._h_max - 1e-9))
        if nsub < 1:
            nsub = 1
        h = dt / nsub
        hh = 0.5 * h
        y, yp, K1, K2 = self._y, self._yp, self._K1, self._K2
        q, qd, qp, qdp = self._q, self._qd, self._qp, self._qdp
        K1q, K1qd, K2q, K2qd = self._K1q, self._K1qd, self._K2q, self._K2qd
        finite = self._finy.all_finite
        dyn, tau = self._dyn, self._tau
        joint = self.mode == "joint"
        if self._stepper is not None:
            try:
                self._input_torque(q)
                self._stepper(q, qd, tau, h, nsub)
            except Exception as exc:  # noqa: BLE001 -- never raise in the loop
                return self._latch(DEV_PLANT_EXCEPTION, f"stepper raised {exc!r}")
            self._c[_C_SUBSTEPS] += nsub
            if not finite(y):
                return self._latch(DEV_NONFINITE_STATE,
                                   f"simulated state became non-finite at t={t_now:.6f} "
                                   f"(q={q.tolist()}, qd={qd.tolist()})")
            return 0
        try:
            if joint:                          # held torque: the same at every stage
                np.add(self._cmd, self._dist, out=tau)
            for _ in range(nsub):
                # Heun: K1 = f(y); yp = y + h K1; K2 = f(yp); y += h/2 (K1 + K2)
                if not joint:
                    self._input_torque(q)
                np.copyto(K1q, qd)
                np.copyto(K1qd, dyn(q, qd, tau))
                np.multiply(K1, h, out=yp)
                np.add(yp, y, out=yp)
                if not joint:
                    self._input_torque(qp)
                np.copyto(K2q, qdp)
                np.copyto(K2qd, dyn(qp, qdp, tau))
                np.add(K1, K2, out=K1)
                np.multiply(K1, hh, out=K1)
                np.add(y, K1, out=y)
                self._c[_C_SUBSTEPS] += 1
                if not finite(y):
                    return self._latch(DEV_NONFINITE_STATE,
                                       f"simulated state became non-finite at t={t_now:.6f} "
                                       f"(q={q.tolist()}, qd={qd.tolist()})")
        except Exception as exc:  # noqa: BLE001 -- never raise in the loop
            return self._latch(DEV_PLANT_EXCEPTION, f"dynamics raised {exc!r}")
        return 0


def _build(setup: DeviceSetup) -> SimDevice:
    """The scenario's plant integrated in real time with the simulator's own stepper (so live and simulated
    plants agree), measured through the Touch's encoder unless ``encoder_resolution`` says otherwise."""
    plant = setup.plant()
    quantum = setup.settings.get("encoder_resolution", "touch")
    kwargs = {} if quantum == "touch" else {"quantum_rad": float(quantum)}
    cartesian = setup.mode == "cartesian"
    return SimDevice(plant.dynamics, setup.q0, limits=setup.limits, mode=setup.mode,
                     fk=plant.fk if cartesian else None, jacobian=plant.jacobian if cartesian else None,
                     stepper=plant.stepper, kernels=plant.sim_kernels, **kwargs)


#: device type ``sim``
SIM = register(DeviceType("sim", "simulated device", SimDevice, _build, settings={
    "encoder_resolution": Setting("number", minimum=0.0, words=("touch",)),
}))
