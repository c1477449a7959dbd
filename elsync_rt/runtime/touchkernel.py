"""The Touch's wait, read and write as compiled calls into its native servo library (``devices/hd_servo.c``).

``devices.touch.TouchDevice`` trades data with the HD servo callback through the lock-free block of
``hd_servo.c``; its ``read``/``wait_frame``/``write`` are Python around one ctypes call each. The compiled
loop (``runtime.fastloop.touch_loop_run``) calls the same C functions itself, by symbol name
(``numba.types.ExternalFunction``, as ``net.fastsock`` calls libc), on the device's own buffers: the sample
the servo publishes, and its loop state (``TouchDevice.loop_state``: frame, frame time, stall suspicion,
clamp counts), so either path can run any tick.

The kernels do the common case only and change nothing when they hand a case back: a latched fault, a frame
count that has not moved for longer than the stall timeout, a wait that timed out, a non-finite command.
The caller then runs that tick's device step on the Python path (``TouchDevice.read`` / ``wait_frame`` /
``write``), which latches the fault, names it, and counts it, as before.

The clamp is ``runtime.simkernel.clamp_into`` (``devices.base._clamp``'s rule); the Cartesian force limits
(the norm, then ``devices.touch.limit_sustained``) are repeated here: numba's cache tracks this package
only (``elsync_rt.jit``), and ``tests/test_touch_kernel.py`` checks both paths give the same bytes.
"""
from __future__ import annotations

import math

import llvmlite.binding as llvm
from numba import njit, types

from .simkernel import clamp_into

# hd_servo.c, by symbol name (pointers as intp); the library is loaded into the JIT's symbol table by
# ``load_servo_symbols`` before any of these kernels is compiled or loaded from the cache
_servo_read = types.ExternalFunction("elsync_servo_read", types.intc(types.intp, types.intp))
_servo_write = types.ExternalFunction("elsync_servo_write", types.void(types.intp, types.intp, types.int64))
_servo_wait = types.ExternalFunction("elsync_servo_wait", types.uint64(types.intp, types.uint64, types.int64))
_servo_events_pending = types.ExternalFunction("elsync_servo_events_pending", types.intc(types.intp))

#: the kernels' results: done, or the Python path must run this step
T_OK, T_PYTHON = 0, 1
#: ``TouchDevice.loop_state()`` slots (int64): the last frame read, its CLOCK_MONOTONIC time (ns), when a
#: frozen frame count was first seen (0: not suspected), commands clamped, commands the sustained limit scaled
LS_FRAME, LS_FRAME_T_NS, LS_STALL_SUSPECT_NS, LS_CLAMPED, LS_SUSTAINED, N_LS = range(6)
#: ``Sample`` (hd_servo.c) in 8-byte words: frame (u64), t_ns (i64), sched_ts, q[3], gimbal[3], pos[3], then
#: fault_code (u32) and fault_internal (i32) in the last word
W_FRAME, W_T_NS, W_SCHED_TS, W_Q, W_GIMBAL, W_POS, W_FAULT, N_SAMPLE_WORDS = 0, 1, 2, 3, 6, 9, 12, 13
#: ``wr`` (the write's constants, float64): limits (3), the output scale (SI -> device units), the Cartesian
#: force norm limit, the sustained limit's weight per call and its bound on the mean |F|^2
WR_LIMITS, WR_SCALE, WR_MAX_NORM, WR_ALPHA, WR_CONT2, N_WR = 0, 3, 4, 5, 6, 7

_loaded: list[str] = []


def load_servo_symbols(path: str) -> bool:
    """Make ``path`` (a built ``hd_servo.c``) the library the kernels' symbols resolve to; False if another one
    already is (the symbols are process-wide: the caller then runs the Python path)."""
    if _loaded:
        return _loaded[0] == path
    llvm.load_library_permanently(path)
    _loaded.append(path)
    return True


@njit(cache=True)
def touch_read(now_ns, out, servo, sample_f, sample_i, ls, cartesian, stall_timeout_ns):
    """``TouchDevice.read``'s common case: the newest sample's angles (rad) or position (m) into ``out``; the
    loop state updated. ``T_PYTHON`` (nothing changed) on a latched fault, and on a frame count frozen for
    longer than the stall timeout (the Python path decides between a pause and a stall)."""
    _servo_read(servo, sample_f.ctypes.data)
    if sample_i[W_FAULT] & 0xFFFFFFFF:
        return T_PYTHON
    frame = sample_i[W_FRAME]
    if frame == ls[LS_FRAME]:
        if now_ns - sample_i[W_T_NS] > stall_timeout_ns:
            return T_PYTHON
    else:
        ls[LS_STALL_SUSPECT_NS] = 0
    ls[LS_FRAME] = frame
    ls[LS_FRAME_T_NS] = sample_i[W_T_NS]
    at = W_POS if cartesian else W_Q
    for i in range(out.shape[0]):
        out[i] = sample_f[at + i]
    return T_OK


@njit(cache=True)
def touch_wait(servo, ls, timeout_ns):
    """``TouchDevice.wait_frame``'s first wait: until the servo publishes a frame newer than the last read
    (``T_OK``), or a fault or ``timeout_ns`` (``T_PYTHON``: ``wait_frame(resumed=True)`` goes on from there).
    Holds the GIL: nothing else in an agent's process needs it during a tick."""
    last = ls[LS_FRAME]
    return T_OK if _servo_wait(servo, last, timeout_ns) > last else T_PYTHON


@njit(cache=True)
def touch_write(cmd, tick, servo, wr, cmd_si, raw_out, ls, ms, cartesian):
    """``TouchDevice.write``'s common case: ``cmd`` (N m, or N) clamped to the limits (Cartesian: also the
    force norm and the sustained limit) into ``cmd_si``, in device units into ``raw_out`` and stored for the
    next servo frame, stamped with ``tick``. ``T_PYTHON`` (nothing stored) for a non-finite command."""
    r = clamp_into(cmd, wr[WR_LIMITS:WR_LIMITS + 3], cmd_si)
    if r < 0:
        return T_PYTHON
    if cartesian:
        nrm = math.sqrt(cmd_si[0] * cmd_si[0] + cmd_si[1] * cmd_si[1] + cmd_si[2] * cmd_si[2])
        if nrm > wr[WR_MAX_NORM]:
            s = wr[WR_MAX_NORM] / nrm
            for i in range(3):
                cmd_si[i] *= s
            r = 1
        # devices.touch.limit_sustained
        alpha = wr[WR_ALPHA]
        f2 = 0.0
        for i in range(3):
            f2 += cmd_si[i] * cmd_si[i]
        room = (wr[WR_CONT2] - (1.0 - alpha) * ms[0]) / alpha
        if f2 > room:
            s = math.sqrt(room / f2) if room > 0.0 else 0.0
            for i in range(3):
                cmd_si[i] *= s
            f2 = f2 * s * s
            ls[LS_SUSTAINED] += 1
        ms[0] = (1.0 - alpha) * ms[0] + alpha * f2
    for i in range(3):
        raw_out[i] = cmd_si[i] * wr[WR_SCALE]
    _servo_write(servo, raw_out.ctypes.data, tick)
    ls[LS_CLAMPED] += r
    return T_OK


@njit(cache=True)
def touch_events_pending(servo):
    """Whether the servo callback has reported something (``TouchDevice.poll_events`` takes it)."""
    return _servo_events_pending(servo) != 0
