"""The Touch's wait, read and write as compiled calls into its native servo library (``devices/hd_servo.c``).

``devices.touch.TouchDevice`` trades data with the HD servo callback through the lock-free block of
``hd_servo.c``; its ``read``/``wait_frame``/``write`` are Python around one ctypes call each. The compiled
loop (``runtime.loop``, through ``runtime.devicekernels``) calls the same C functions itself, by symbol name
(``numba.types.ExternalFunction``, as ``net.fastsock`` calls libc), on the device's own buffers
(``TouchRecord``, from ``TouchDevice.loop_state``): the sample the servo publishes, and the loop state (frame,
frame time, stall suspicion, clamp counts).

The kernels decide what the Python methods decide: a fault the servo latched (its code, from the sample), a
frame count frozen past the stall timeout and again a period later (``DEV_STALLED``), a non-finite command
(``HD_INVALID_VALUE``, nothing stored). The loop then zeroes the output (``touch_halt``) and Python names the
fault between ticks (``TouchDevice.loop_fault``). A wait that times out goes on in Python, between ticks
(``TouchDevice.wait_frame(resumed=True)``), which decides between a pause of the machine and a stall.

The clamp is ``runtime.simkernel.clamp_into`` (``devices.base._clamp``'s rule); the force limits (Cartesian:
the norm, then ``devices.touch.limit_sustained``; joint: ``devices.touch.limit_sustained_joint`` on the
equivalent tip force ``devices.touch.joint_tip_force``, at the joint angles of the sample the last read
left in the sample buffer) are repeated here: numba's cache tracks this package only (``elsync_rt.jit``),
and ``tests/test_devices.py`` (``test_the_compiled_write_stores_what_write_stores``) checks both paths
give the same bytes.
"""
from __future__ import annotations

import math

from typing import NamedTuple

import llvmlite.binding as llvm
import numpy as np
from devices.base import DEV_STALLED, HD_INVALID_VALUE
from numba import njit, types

from .simkernel import clamp_into

# hd_servo.c, by symbol name (pointers as intp); the library is loaded into the JIT's symbol table by
# ``load_servo_symbols`` before any of these kernels is compiled or loaded from the cache
_servo_read = types.ExternalFunction("elsync_servo_read", types.intc(types.intp, types.intp))
_servo_write = types.ExternalFunction("elsync_servo_write", types.void(types.intp, types.intp, types.int64))
_servo_wait = types.ExternalFunction("elsync_servo_wait", types.uint64(types.intp, types.uint64, types.int64))
_servo_events_pending = types.ExternalFunction("elsync_servo_events_pending", types.intc(types.intp))
_servo_latch = types.ExternalFunction("elsync_servo_latch", types.void(types.intp, types.uintc))

#: ``TouchDevice.loop_state()`` slots (int64): the last frame read, its CLOCK_MONOTONIC time (ns), when a
#: frozen frame count was first seen (0: not suspected), commands clamped, commands the sustained limit scaled
LS_FRAME, LS_FRAME_T_NS, LS_STALL_SUSPECT_NS, LS_CLAMPED, LS_SUSTAINED, N_LS = range(6)
#: ``Sample`` (hd_servo.c) in 8-byte words: frame (u64), t_ns (i64), sched_ts, q[3], gimbal[3], pos[3], then
#: fault_code (u32) and fault_internal (i32) in the last word
W_FRAME, W_T_NS, W_SCHED_TS, W_Q, W_GIMBAL, W_POS, W_FAULT, N_SAMPLE_WORDS = 0, 1, 2, 3, 6, 9, 12, 13
#: ``TouchRecord.constants`` (the write's, float64): limits (3), the output scale (SI -> device units), the Cartesian
#: force norm limit, the sustained limit's weight per call and its bound on the mean |F|^2, the link lengths
#: l1, l2 (m) and lambda^2 (m^2) of joint mode's equivalent tip force
WR_LIMITS, WR_SCALE, WR_MAX_NORM, WR_ALPHA, WR_CONT2, WR_L1, WR_L2, WR_DAMP2, N_WR = 0, 3, 4, 5, 6, 7, 8, 9, 10

_loaded: list[str] = []


def load_servo_symbols(path: str) -> bool:
    """Make ``path`` (a built ``hd_servo.c``) the library the kernels' symbols resolve to; False if another one
    already is (the symbols are process-wide: the caller then runs the Python path)."""
    if _loaded:
        return _loaded[0] == path
    llvm.load_library_permanently(path)
    _loaded.append(path)
    return True


class TouchRecord(NamedTuple):
    """A running Touch for the compiled loop (``TouchDevice.loop_state``): the native ``Servo*``, the sample
    buffer (float64 words, and the same bytes as int64), the ``LS_*`` loop state, the sustained limit's mean
    |F|^2, the clamped command (SI) and the one sent (device units), the write's ``WR_*`` constants, the
    stall timeout (ns) and the mode."""

    servo: int
    sample: np.ndarray
    sample_words: np.ndarray
    state: np.ndarray
    mean_square: np.ndarray
    cmd: np.ndarray
    raw_out: np.ndarray
    constants: np.ndarray
    stall_timeout_ns: int
    cartesian: bool


#: a frozen frame count is a stall when it is still frozen this long after it was first seen (``TouchDevice.read``)
STALL_CONFIRM_NS = 1_000_000


@njit(cache=True)
def touch_read(dev, now_ns, out):
    """``TouchDevice.read``: the newest sample's angles (rad) or position (m) into ``out``, the loop state
    updated; 0, the servo's fault code (its sample carries one: the caller halts, Python names it), or
    ``DEV_STALLED`` when the frame count stayed frozen past the stall timeout and again a period later."""
    s, loop_state = dev.sample_words, dev.state
    _servo_read(dev.servo, dev.sample.ctypes.data)
    fault = s[W_FAULT] & 0xFFFFFFFF
    if fault:
        return fault
    frame = s[W_FRAME]
    if frame == loop_state[LS_FRAME]:
        if now_ns - s[W_T_NS] > dev.stall_timeout_ns:
            if loop_state[LS_STALL_SUSPECT_NS] == 0:
                loop_state[LS_STALL_SUSPECT_NS] = now_ns
            elif now_ns - loop_state[LS_STALL_SUSPECT_NS] > STALL_CONFIRM_NS:
                return DEV_STALLED
    else:
        loop_state[LS_STALL_SUSPECT_NS] = 0
    loop_state[LS_FRAME] = frame
    loop_state[LS_FRAME_T_NS] = s[W_T_NS]
    at = W_POS if dev.cartesian else W_Q
    for i in range(out.shape[0]):
        out[i] = dev.sample[at + i]
    return 0


@njit(cache=True)
def touch_wait(dev):
    """``TouchDevice.wait_frame``'s first wait: 0 once the servo publishes a frame newer than the last read,
    1 on a fault or after the stall timeout (``wait_frame(resumed=True)`` goes on from there, in Python, between
    ticks). Holds the GIL: nothing else in an agent's process needs it during a tick."""
    last = dev.state[LS_FRAME]
    return 0 if _servo_wait(dev.servo, last, dev.stall_timeout_ns) > last else 1


@njit(cache=True)
def touch_frame(dev):
    """The last read's frame count and its CLOCK_MONOTONIC time (ns)."""
    return dev.state[LS_FRAME], dev.state[LS_FRAME_T_NS]


@njit(cache=True)
def touch_halt(dev, code):
    """Zero output from the next servo frame on, latched with ``code`` (``TouchDevice._latch`` names it)."""
    for i in range(3):
        dev.cmd[i] = 0.0
    _servo_latch(dev.servo, code)


@njit(cache=True)
def touch_events(dev):
    """Whether the servo callback has reported something (``TouchDevice.poll_events`` takes it)."""
    return _servo_events_pending(dev.servo) != 0


@njit(cache=True)
def joint_tip_force(q0, q1, q2, tau, l1, l2, damp2):
    """``devices.touch.joint_tip_force`` (the same operations in the same order; joint angles as scalars): the
    tip force ``(J J^T + damp2 I)^-1 J tau`` equivalent to the joint torques ``tau``, J =
    ``models.touch3.jacobian``'s formula with links ``l1``, ``l2``, as a tuple; no allocation."""
    s1 = math.sin(q0)
    c1 = math.cos(q0)
    s2 = math.sin(q1)
    c2 = math.cos(q1)
    s3 = math.sin(q2)
    c3 = math.cos(q2)
    rho = l1 * c2 + l2 * s3
    j00 = -c1 * rho
    j01 = s1 * l1 * s2
    j02 = -s1 * l2 * c3
    j11 = l1 * c2
    j12 = l2 * s3
    j20 = -s1 * rho
    j21 = -c1 * l1 * s2
    j22 = c1 * l2 * c3
    v0 = j00 * tau[0] + j01 * tau[1] + j02 * tau[2]
    v1 = j11 * tau[1] + j12 * tau[2]
    v2 = j20 * tau[0] + j21 * tau[1] + j22 * tau[2]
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
def touch_write(dev, cmd, tick, now_ns):
    """``TouchDevice.write``: ``cmd`` (N m, or N) clamped to the limits, then (Cartesian) the force norm, and
    the sustained limit on the tip force (Cartesian: the command; joint: its equivalent tip force at the joint
    angles of the sample the last read left), into ``cmd``, in device units into ``raw_out`` and stored for
    the next servo frame, stamped with ``tick``. ``HD_INVALID_VALUE`` (nothing stored) for a non-finite
    command."""
    constants, cmd_si, raw_out = dev.constants, dev.cmd, dev.raw_out
    loop_state, mean_square = dev.state, dev.mean_square
    r = clamp_into(cmd, constants[WR_LIMITS:WR_LIMITS + 3], cmd_si)
    if r < 0:
        return HD_INVALID_VALUE
    alpha = constants[WR_ALPHA]
    if dev.cartesian:
        nrm = math.sqrt(cmd_si[0] * cmd_si[0] + cmd_si[1] * cmd_si[1] + cmd_si[2] * cmd_si[2])
        if nrm > constants[WR_MAX_NORM]:
            s = constants[WR_MAX_NORM] / nrm
            for i in range(3):
                cmd_si[i] *= s
            r = 1
        # devices.touch.limit_sustained
        f2 = 0.0
        for i in range(3):
            f2 += cmd_si[i] * cmd_si[i]
    else:
        # devices.touch.limit_sustained_joint: the same on J(q)^-T tau (damped)
        q = dev.sample
        f0, f1, fz = joint_tip_force(q[W_Q], q[W_Q + 1], q[W_Q + 2], cmd_si, constants[WR_L1], constants[WR_L2],
                                     constants[WR_DAMP2])
        f2 = f0 * f0 + f1 * f1 + fz * fz
    room = (constants[WR_CONT2] - (1.0 - alpha) * mean_square[0]) / alpha
    if f2 > room:
        s = math.sqrt(room / f2) if room > 0.0 else 0.0
        for i in range(3):
            cmd_si[i] *= s
        f2 = f2 * s * s
        loop_state[LS_SUSTAINED] += 1
    mean_square[0] = (1.0 - alpha) * mean_square[0] + alpha * f2
    for i in range(3):
        raw_out[i] = cmd_si[i] * constants[WR_SCALE]
    _servo_write(dev.servo, raw_out.ctypes.data, tick)
    loop_state[LS_CLAMPED] += r
    return 0
