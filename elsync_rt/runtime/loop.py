"""The agent's 1 kHz loop: whole ticks in compiled code, from the wait to the log frame.

``loop_run`` runs ticks until Python is needed, and every tick it begins it finishes:

1. the wait: on the timer (``wait_timer``: ``clock_nanosleep`` to the deadline less the spin, then spin;
   whole periods missed are skipped and counted), or on the device's clock (``device.clock:
   device``): its next servo frame is the tick, ``t`` the frame's time stamp on the common clock;
2. the device read (``runtime.devicekernels``), its mapping to the law's input (``fk`` for a task-space
   law on joint angles), the finite check; on the first tick a simulated plant is placed at ``q0`` and the
   law initialized;
3. the drain of the socket (``drain.drain_tick``);
4. a tuned change whose tick has come, written into the arena (``TuneQueue``, filled by
   ``tuning.TuneInbox`` between ticks);
5. the core (``tick.tick_run``): peer reads, law, command, log rows; on the timer the samples encoded and
   sent (through the seeded fault injector, ``net.fastinject``, if the config has one);
6. a disturbance window's push: the world's torque on a simulated plant, or added to a real device's
   command (``J(q)' d`` for a task-space law on joint angles);
7. the device write; the device clock's samples for every grid tick passed (``tick.tick_send_grid``);
8. the watchdog: an overrun (late by a period, or ticks skipped) is counted, and more than
   ``network.watchdog_overruns`` in 1000 ticks zero the output and stop the run;
9. the timing row, and the tick's rows as one ``K_ROWS`` frame written into the log writer's pipe.

What goes wrong inside a tick ends it in compiled code, the output zeroed: a device fault (read or write:
the device's code, which Python then names, ``loop_fault``), a non-finite reading or command, the
watchdog. ``loop_run`` returns an event code (``EV_*``) with the counts in ``state``; Python's work runs
between ticks, after the return: clock pings, reports, the status line, the tuning socket, the datagrams
the compiled drain leaves to the Python path (control messages; the tick goes on with the samples taken
so far), link up/down events, the device's events, naming a fault and deciding to stop. It returns when
that work is due, when a link's liveness changed, when a tuned change took effect, after
``clock.max_ticks`` ticks (so a signal's stop is seen within them), and at the run's end.
"""
from __future__ import annotations

import os
import time
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
from devices.base import DEV_NONFINITE_STATE
from numba import njit

from .. import models
from ..log.async_writer import K_ROWS, ROWS_HEADER_BYTES
from ..models.smallmat import copy_head, tmatvec_into
from ..net.fastsock import now_ns, readable, sleep_until_ns, write_nowait
from .devicekernels import (device_events, device_frame, device_halt, device_place, device_push, device_read,
                            device_wait, device_write, exercise, for_record)
from .drain import DONE, S_DEFERRED, drain_tick
from .tick import ALIVE_CHANGED, G_PREV_FRAME, G_PREV_FRAME_NS, GEOMETRY, NONFINITE, OUT, Q, S_ROWS, SCALARS, Y, \
    tick_init, tick_run, tick_send_grid, vector

#: what ``loop_run`` returns
(EV_BETWEEN,            # Python's work between ticks is due, or ``max_ticks`` ran
 EV_END,                # the run's last tick ran (a frame past the end, on the device clock)
 EV_WAIT,               # the device clock's wait timed out; no tick begun (``wait_frame(resumed=True)``)
 EV_READ_FAULT,         # the device read failed: ``state[FAULT_CODE]``, output zeroed
 EV_NONFINITE_READING,  # the reading was not finite: output zeroed
 EV_NONFINITE_COMMAND,  # the law's command was not finite: output zeroed, no rows for the tick
 EV_WRITE_FAULT,        # the device write failed: ``state[FAULT_CODE]``, output zeroed
 EV_WATCHDOG,           # too many overruns: output zeroed, the tick's rows logged
 EV_LOG_PARTIAL,        # the pipe took part of the tick's frame (``LOG_*``: ``AsyncLogWriter.loop_finish``)
 ) = range(9)
#: ``Loop.state`` slots. The tick at hand: its grid tick, the previous tick's wake (-1: none), its wake,
#: lateness, ticks skipped before it, start of its compute, ``now_local`` at its drain, ``t_ns``, the device's
#: period (ns). Counts since the call: ticks, skipped, overruns, drains cut by their budget, log messages
#: written. The last whole tick: grid tick, ``now_local``, ``t_ns``. Flags: a link's liveness changed, the
#: drain code left to Python (``drain.DONE``: none), a disturbance acts, the device clock's end came, the law
#: is initialized, the test stall was done. A fault's code and time; the frame ``EV_LOG_PARTIAL`` left
#: (bytes, messages, written); ticks profiled; the watchdog's overruns kept and the next slot of its ring.
(TICK, PREV_WAKE, WAKE, LATE, SKIP, T0, NOW, T_NS, DEVICE_PERIOD_NS,
 TICKS, SKIPPED, OVERRUNS, DEFERRED, SENT,
 LAST_TICK, LAST_NOW, LAST_T_NS,
 ALIVE_FLAG, DRAIN_LEFT, DISTURBING, ENDED, INITIALIZED, STALL_DONE,
 FAULT_CODE, FAULT_AT_NS, LOG_BYTES, LOG_MESSAGES, LOG_WRITTEN, PROFILED, WATCHDOG_KEPT, WATCHDOG_NEXT,
 N_STATE) = range(32)
#: ``Loop.deadlines`` (monotonic ns, or ``NEVER``): clock ping, reject/link report, status line, tuning report
DL_PING, DL_REPORT, DL_STATUS, DL_TUNE_REPORT, N_DL = range(5)
NEVER = 1 << 62
#: the watchdog's window (ticks)
WATCHDOG_WINDOW = 1000
#: ``Loop.marks`` / ``Loop.profile`` columns (``ELSYNC_LOOP_PROFILE``): a whole tick's end of each step, ns
#: after its compute began
PROF_STEPS = ("read", "drain", "core", "send", "write", "rows", "log write")
PROFILE_TICKS = 600_000
#: ``Loop.timing``: offsets in the timing row of t, period, lateness, compute, overrun, device_period (-1: none)
TIMING_FIELDS = ("t", "period", "lateness", "compute", "overrun", "device_period")


class Clock(NamedTuple):
    """When ticks happen: the timer's start (tick 0's deadline, ns) and period, the spin before a deadline,
    the run's last tick, the period in s and ns, ``t = 0`` on this machine's clock, the first tick's and the
    end's ``t_ns``, whether the device's frames are the ticks, the most ticks per call."""

    start_ns: int
    period_ns: int
    spin_ns: int
    last_tick: int
    dt: float
    dt_ns: int
    start_local_ns: int
    first_ns: int
    end_ns: int
    device_clock: bool
    max_ticks: int


class Loop(NamedTuple):
    """The loop's own state (``state``: the slots above; ``deadlines``: ``DL_*``), scratch, the clock, the
    tuning socket (-1: none), the timing row's offsets (``TIMING_FIELDS``) and channel, the profile, the
    watchdog (a ring of the last overrun ticks, its limit), the test stall (``ELSYNC_TEST_STALL``: at
    ``t_ns``, for ns; -1: none), and ``q0``, where a simulated plant starts."""

    state: np.ndarray
    deadlines: np.ndarray
    timespec: np.ndarray
    peek: np.ndarray
    clock: Clock
    tune_fd: int
    timing: np.ndarray
    timing_channel: int
    marks: np.ndarray
    profile: np.ndarray
    watchdog: np.ndarray
    stall: np.ndarray
    q0: np.ndarray


class DeviceBuffers(NamedTuple):
    """The device's buffers (``device.n`` each: what it read, what it is sent), the law's geometry and the
    forward kinematics' scratch (a task-space law on joint angles)."""

    reading: np.ndarray
    command: np.ndarray
    geometry: np.ndarray
    fk: np.ndarray


class Disturbance(NamedTuple):
    """The agent's disturbance windows (s, the law's error axis, amplitude), the push's scratch (in the
    error space, ``J``, in joint space) and the state row's offset of ``tau``."""

    start: np.ndarray
    stop: np.ndarray
    axis: np.ndarray
    amplitude: np.ndarray
    push: np.ndarray
    jac: np.ndarray
    torque: np.ndarray
    tau_at: int
    task_space: bool


class TuneQueue(NamedTuple):
    """Tuned changes waiting for their tick, in apply order (``tuning.TuneInbox`` writes them between
    ticks): ``due`` tick, the arena cells each writes (``n_cells`` of ``cells``) and the ``value``; what the
    loop did: the ``old`` values, the tick and ``t_ns`` it applied each at; ``counts``: queued, applied."""

    due: np.ndarray
    n_cells: np.ndarray
    cells: np.ndarray
    value: np.ndarray
    old: np.ndarray
    applied_tick: np.ndarray
    applied_t_ns: np.ndarray
    counts: np.ndarray


#: ``TuneQueue.counts`` slots
TQ_QUEUED, TQ_APPLIED = 0, 1


class LogPipe(NamedTuple):
    """The log writer's pipe and batch buffer (``AsyncLogWriter.loop_buffer``), and the core's rows, their
    channel ids and log times as bytes."""

    fd: int
    buf: np.ndarray
    capacity: int
    rows_bytes: np.ndarray
    channel_bytes: np.ndarray
    time_bytes: np.ndarray


@njit(cache=True, inline="always")
def _finite(x):
    for v in x:
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True, inline="always")
def _u32(buf, at, v):
    buf[at] = v & 0xFF
    buf[at + 1] = (v >> 8) & 0xFF
    buf[at + 2] = (v >> 16) & 0xFF
    buf[at + 3] = (v >> 24) & 0xFF


@njit(cache=True)
def frame_into(buf, rows_bytes, channel_bytes, time_bytes, k, width):
    """Rows ``0..k-1`` as one ``K_ROWS`` frame at the buffer's start (``AsyncLogWriter.put_rows`` with the
    block's full width); returns its bytes."""
    end = ROWS_HEADER_BYTES + 16 * k + 8 * k * width
    _u32(buf, 0, end - 4)
    buf[4] = K_ROWS
    _u32(buf, 5, k)
    _u32(buf, 9, width)
    p = ROWS_HEADER_BYTES
    for i in range(8 * k):
        buf[p + i] = channel_bytes[i]
    p += 8 * k
    for i in range(8 * k):
        buf[p + i] = time_bytes[i]
    p += 8 * k
    for i in range(8 * k * width):
        buf[p + i] = rows_bytes[i]
    return end


def frame_bytes(n_rows: int, width: int) -> int:
    """The size of ``frame_into``'s frame."""
    return ROWS_HEADER_BYTES + 16 * n_rows + 8 * n_rows * width


@njit(cache=True)
def wait_timer(state, timespec, clock):
    """Step 1 on the timer (``rt.Ticker.wait`` calls it too): sleep to the next tick's deadline less the
    spin, then spin; whole periods missed are skipped. The tick, its wake, lateness and skipped ticks into
    ``state``; -1 past the last tick (before the wait, or after it skipped there)."""
    nxt = state[TICK] + 1
    if nxt > clock.last_tick:
        state[SKIP] = 0
        return -1
    now = now_ns(timespec)
    skipped = 0
    due = clock.start_ns + nxt * clock.period_ns
    if now - due >= clock.period_ns:  # missed whole ticks: go to the current one
        # (past the end: the run's remaining ticks are the skipped ones, counted by the caller at its end)
        current = min((now - clock.start_ns) // clock.period_ns, clock.last_tick + 1)
        skipped = current - nxt
        nxt = current
        due = clock.start_ns + nxt * clock.period_ns
    else:
        if due - now - clock.spin_ns > 0:
            sleep_until_ns(timespec, due - clock.spin_ns)
        while now_ns(timespec) < due:
            pass
    wake = now_ns(timespec)
    state[TICK] = nxt
    state[WAKE] = wake
    state[LATE] = wake - due
    state[SKIP] = skipped
    state[T_NS] = nxt * clock.dt_ns
    state[DEVICE_PERIOD_NS] = -1
    return nxt if nxt <= clock.last_tick else -1


#: ``_wait_frame``'s results besides a tick: a frame before the run's first tick (wait again)
FRAME_EARLY = -1


@njit(cache=True)
def _wait_frame(loop, device, buffers, grid):
    """Step 1 and the read on the device clock: the next servo frame read into ``buffers.reading``; 0 (a tick, its
    state filled: the grid tick is ``t_ns // dt_ns``), ``FRAME_EARLY``, ``EV_WAIT``, ``EV_END`` or
    ``EV_READ_FAULT``."""
    state, clock = loop.state, loop.clock
    if device_wait(device) != 0:
        return EV_WAIT
    wake = now_ns(loop.timespec)
    code = device_read(device, wake, buffers.reading)
    if code != 0:
        state[FAULT_CODE] = code
        state[FAULT_AT_NS] = wake
        return EV_READ_FAULT
    frame, frame_ns = device_frame(device)
    t_ns = frame_ns - clock.start_local_ns
    if t_ns < clock.first_ns:
        return FRAME_EARLY
    if t_ns > clock.end_ns:
        state[ENDED] = 1
        return EV_END
    gs = grid.state
    if gs[G_PREV_FRAME] < 0:  # the first frame has the nominal period
        skipped, period_ns = 0, clock.dt_ns
    else:
        skipped, period_ns = frame - gs[G_PREV_FRAME] - 1, frame_ns - gs[G_PREV_FRAME_NS]
    gs[G_PREV_FRAME] = frame
    gs[G_PREV_FRAME_NS] = frame_ns
    state[TICK] = t_ns // clock.dt_ns
    state[WAKE] = wake
    state[LATE] = wake - frame_ns
    state[SKIP] = skipped
    state[T_NS] = t_ns
    state[DEVICE_PERIOD_NS] = period_ns
    return 0


@njit(cache=True)
def _measure(core, buffers):
    """Step 2's mapping: the reading into the core's ``q``, and the law's input ``y`` (the reading, or its
    forward kinematics for a task-space law on joint angles); whether ``y`` is finite."""
    q, y = vector(core.arena, Q), vector(core.arena, Y)
    copy_head(buffers.reading, q)
    if core.law.joint_map:
        models.fk_into(core.law.kind, q, buffers.geometry, buffers.fk)
        copy_head(buffers.fk, y)
    else:
        copy_head(buffers.reading, y)
    return _finite(y)


@njit(cache=True)
def _halt(loop, device, buffers, code):
    """A device fault ends the tick: output zero, latched; ``code`` kept for Python to name."""
    buffers.command[:] = 0.0
    device_halt(device, code)
    loop.state[FAULT_CODE] = code


@njit(cache=True)
def _zero_output(loop, device, buffers):
    """A fault of the law or the loop ends the tick: a zero command written (the stop writes it again)."""
    buffers.command[:] = 0.0
    device_write(device, buffers.command, loop.state[TICK] if loop.clock.device_clock else 0, now_ns(loop.timespec))


@njit(cache=True)
def apply_tuned(tune, values, k, t_ns):
    """Step 4: every queued change due at tick ``k``, in order: its cells of the arena ``values`` written,
    the old values, the tick and ``t_ns`` kept; returns how many took effect."""
    counts = tune.counts
    applied = 0
    while counts[TQ_APPLIED] < counts[TQ_QUEUED] and tune.due[counts[TQ_APPLIED]] <= k:
        i = counts[TQ_APPLIED]
        for c in range(tune.n_cells[i]):
            at = tune.cells[i, c]
            tune.old[i, c] = values[at]
            values[at] = tune.value[i]
        tune.applied_tick[i] = k
        tune.applied_t_ns[i] = t_ns
        counts[TQ_APPLIED] += 1
        applied += 1
    return applied


@njit(cache=True)
def disturbance_at(dist, t, kind, q, geometry):
    """The windows holding ``t`` summed per axis of the law's error space into ``dist.push``, and as joint
    torques into ``dist.torque`` (``J(q)' d`` for a task-space law); whether a window holds ``t``."""
    d = dist.push
    d[:] = 0.0
    on = False
    for w in range(dist.start.shape[0]):
        if dist.start[w] <= t < dist.stop[w]:
            d[dist.axis[w]] += dist.amplitude[w]
            on = True
    if dist.task_space:
        models.jacobian_into(kind, q, geometry, dist.jac)
        tmatvec_into(dist.jac, d, dist.torque)
    else:
        dist.torque[:] = d
    return on


@njit(cache=True)
def _disturb(dist, t, core, device, buffers, now):
    """Step 6 (``disturbance_at``): a simulated plant takes the torque as the world's (at the measured
    angles), held until a tick outside every window clears it; a real device gets the push added to its
    command (through ``J(q)'`` for a force on a joint-torque device, as is for a Cartesian one), and the
    state row's ``tau`` says so. Whether a window holds ``t``."""
    on = disturbance_at(dist, t, core.law.kind, vector(core.arena, Q), vector(core.arena, GEOMETRY))
    if device_push(device, now, dist.torque) or not on:
        return on
    src = dist.torque if core.law.joint_map or not dist.task_space else dist.push
    row = core.log.rows[0]
    for j in range(min(buffers.command.shape[0], src.shape[0])):
        buffers.command[j] += src[j]
    if dist.tau_at >= 0:
        for j in range(vector(core.arena, OUT).shape[0]):
            row[dist.tau_at + j] = buffers.command[j]
    return on


@njit(cache=True, inline="always")
def _in_window(dist, t):
    for w in range(dist.start.shape[0]):
        if dist.start[w] <= t < dist.stop[w]:
            return True
    return False


@njit(cache=True)
def _watchdog(loop, k):
    """Step 8 for an overrun at tick ``k``: counted, kept in the ring; True when more than the limit fell in
    the last ``WATCHDOG_WINDOW`` ticks."""
    state, ring = loop.state, loop.watchdog
    state[OVERRUNS] += 1
    size = ring.shape[0]  # the limit + 1
    ring[state[WATCHDOG_NEXT]] = k
    state[WATCHDOG_NEXT] = (state[WATCHDOG_NEXT] + 1) % size
    if state[WATCHDOG_KEPT] < size:
        state[WATCHDOG_KEPT] += 1
    # more than the limit within the window: the oldest of the last limit + 1 is in it
    return state[WATCHDOG_KEPT] == size and ring[state[WATCHDOG_NEXT]] >= k - WATCHDOG_WINDOW


@njit(cache=True)
def _finish(loop, core, log, t, overrun):
    """Step 9: the timing row, the tick's rows as one frame into the log's pipe, the profile. -1, or
    ``EV_LOG_PARTIAL``."""
    state, timing, marks, timespec = loop.state, loop.timing, loop.marks, loop.timespec
    rows = core.log.rows
    width = rows.shape[1]
    n = int(vector(core.arena, SCALARS)[S_ROWS])
    row = rows[n]
    row[timing[0]] = t
    row[timing[1]] = (state[WAKE] - state[PREV_WAKE]) / 1e9 if state[PREV_WAKE] >= 0 else loop.clock.dt
    row[timing[2]] = state[LATE] / 1e9
    row[timing[4]] = 1.0 if overrun else 0.0
    if timing[5] >= 0:
        row[timing[5]] = state[DEVICE_PERIOD_NS] / 1e9
    core.log.channel[n] = loop.timing_channel
    core.log.log_time[n] = state[T_NS]
    state[PREV_WAKE] = state[WAKE]
    marks[5] = now_ns(timespec)
    row[timing[3]] = (marks[5] - state[T0]) / 1e9
    n += 1
    nbytes = frame_into(log.buf, log.rows_bytes, log.channel_bytes, log.time_bytes, n, width)
    written = write_nowait(log.fd, log.buf, nbytes)
    prof = loop.profile
    if prof.shape[0] > 0:
        pr = prof[state[PROFILED] % prof.shape[0]]
        marks[6] = now_ns(timespec)
        for i in range(len(PROF_STEPS)):
            pr[i] = marks[i] - state[T0]
        state[PROFILED] += 1
    state[LAST_TICK] = state[TICK]
    state[LAST_NOW] = state[NOW]
    state[LAST_T_NS] = state[T_NS]
    if written != nbytes:
        state[LOG_BYTES], state[LOG_MESSAGES], state[LOG_WRITTEN] = nbytes, n, written
        return EV_LOG_PARTIAL
    state[SENT] += n
    return -1


@njit(cache=True)
def _python_due(loop):
    """Whether Python's work between ticks is due (the module docstring)."""
    state, deadlines = loop.state, loop.deadlines
    now_local = state[LAST_NOW]
    due = False
    for d in range(N_DL):
        if now_local >= deadlines[d]:
            due = True
    return due or state[ALIVE_FLAG] != 0 or state[DRAIN_LEFT] != DONE or \
        (loop.tune_fd >= 0 and readable(loop.tune_fd, loop.peek))


@njit(cache=True)
def loop_run(loop, core, drain, device, buffers, dist, tune, grid, log):
    """Ticks until Python is needed (the module docstring); returns ``EV_*``, the counts in ``loop.state``."""
    state, clock, timespec, marks = loop.state, loop.clock, loop.timespec, loop.marks
    values = core.arena.values
    out = vector(core.arena, OUT)
    for _ in range(clock.max_ticks):
        # 1-2. the wait and the device read
        if clock.device_clock:
            r = _wait_frame(loop, device, buffers, grid)
            if r == FRAME_EARLY:
                continue
            if r == EV_READ_FAULT:
                _halt(loop, device, buffers, state[FAULT_CODE])
                return r
            if r != 0:
                return r
            state[T0] = state[WAKE]
        else:
            if wait_timer(state, timespec, clock) < 0:
                state[SKIPPED] += state[SKIP]
                return EV_END
            state[T0] = now_ns(timespec)
            if state[INITIALIZED] == 0:  # a simulated plant has been falling since its start: at rest at q0
                device_place(device, state[T0], loop.q0)
            code = device_read(device, state[T0], buffers.reading)
            if code != 0:
                state[FAULT_AT_NS] = state[T0]
                _halt(loop, device, buffers, code)
                return EV_READ_FAULT
        k, t_ns = state[TICK], state[T_NS]
        t = t_ns / 1e9 if clock.device_clock else k * clock.dt
        state[TICKS] += 1
        state[SKIPPED] += state[SKIP]
        marks[0] = now_ns(timespec)
        if not _measure(core, buffers):
            _halt(loop, device, buffers, np.int64(DEV_NONFINITE_STATE))  # not a constant: typed by value
            return EV_NONFINITE_READING
        if state[INITIALIZED] == 0:
            tick_init(core, t)
            state[INITIALIZED] = 1
        # 3. the drain
        now_local = now_ns(timespec)
        state[NOW] = now_local
        # np.bool_: a constant argument would be typed by its value (numba's literal types), compiling a second
        # drain beside the one Python's calls use, and loaded from the cache (FastDrain.tick)
        code = drain_tick(drain, np.bool_(False), np.bool_(True), now_local - clock.start_local_ns)
        if code != DONE:  # Python takes that datagram and goes on with the drain after the tick
            state[DRAIN_LEFT] = code
        elif drain.state[S_DEFERRED]:
            state[DEFERRED] += 1
        marks[1] = now_ns(timespec)
        # 4-5. a tuned change due; the core, and on the timer its samples
        tuned = 0
        if tune.counts[TQ_APPLIED] < tune.counts[TQ_QUEUED]:
            tuned = apply_tuned(tune, values, k, t_ns)
        flags = tick_run(core, t, t_ns, now_local, -1 if clock.device_clock else t_ns)
        marks[2] = now_ns(timespec)
        if flags & ALIVE_CHANGED:
            state[ALIVE_FLAG] = 1
        if flags & NONFINITE:
            _zero_output(loop, device, buffers)
            return EV_NONFINITE_COMMAND
        # 6-7. the disturbance, the device write
        copy_head(out, buffers.command)
        if dist.start.shape[0] > 0 and (state[DISTURBING] or _in_window(dist, t)):
            state[DISTURBING] = _disturb(dist, t, core, device, buffers, marks[2])
        marks[3] = now_ns(timespec)
        code = device_write(device, buffers.command, k if clock.device_clock else 0, marks[3])
        if code != 0:
            state[FAULT_AT_NS] = marks[3]
            _halt(loop, device, buffers, code)
            return EV_WRITE_FAULT
        if loop.stall[0] >= 0 and state[STALL_DONE] == 0 and t_ns >= loop.stall[0]:
            state[STALL_DONE] = 1  # the test hook: the loop stalls, the device's watchdog must zero the output
            sleep_until_ns(timespec, now_ns(timespec) + loop.stall[1])
        if clock.device_clock:
            tick_send_grid(core, grid, t, k, clock.dt)
        marks[4] = now_ns(timespec)
        # 8-9. the watchdog, the timing row and the log frame
        overrun = state[LATE] >= clock.dt_ns or state[SKIP] > 0
        if overrun and _watchdog(loop, k):
            _zero_output(loop, device, buffers)
            _finish(loop, core, log, t, overrun)
            return EV_WATCHDOG
        if _finish(loop, core, log, t, overrun) == EV_LOG_PARTIAL:
            return EV_LOG_PARTIAL
        if tuned or _python_due(loop) or device_events(device):
            return EV_BETWEEN
    return EV_BETWEEN


_NO_TICKER = SimpleNamespace(start_ns=0, period_ns=1, spin_ns=0)  # a clock for a call of no tick


class AgentLoop:
    """One agent's compiled loop: its records, built from the agent's parts once, and ``loop_run``'s copy
    compiled for the agent's law (``loop_entry``)."""

    def __init__(self, agent, tune_queue: TuneQueue | None = None):
        self.agent = a = agent
        core = a.core
        self.core_record = core.record()
        self.drain_record = a.fast_drain.record(a.drain_max, a.drain_budget_ns)
        self.state = np.zeros(N_STATE, dtype=np.int64)
        self.state[PREV_WAKE] = -1
        self.state[DRAIN_LEFT] = DONE
        self.deadlines = np.full(N_DL, NEVER, dtype=np.int64)
        tl = a.timing_layout
        self.timing = np.array([tl.offset(x) if x in tl.names else -1 for x in TIMING_FIELDS], dtype=np.int64)
        # ELSYNC_LOOP_PROFILE=DIR: each whole tick's step times, saved to DIR/agent-<id>.npy (save_profile)
        self.profile_dir = os.environ.get("ELSYNC_LOOP_PROFILE")
        self.profile = np.zeros((PROFILE_TICKS if self.profile_dir else 0, len(PROF_STEPS)), dtype=np.int64)
        stall = a.test_stall
        self.stall = np.array([-1, 0] if stall is None else [int(stall[0] * 1e9), int(stall[1] * 1e9)],
                              dtype=np.int64)
        self.watchdog = np.zeros(a.watchdog_overruns + 1, dtype=np.int64)
        self.marks = np.zeros(len(PROF_STEPS), dtype=np.int64)
        self.timespec = np.zeros(2, dtype=np.int64)
        self.peek = np.zeros(1, dtype=np.uint8)
        m = a.m
        self.buffers = DeviceBuffers(a.dev_in, a.dev_out, np.asarray(a.me.geometry, dtype=np.float64), np.zeros(m))
        dists = [d for d in a.scen.disturbances if d.agent == a.id]
        self.dist = Disturbance(np.array([d.start for d in dists], dtype=np.float64),
                                np.array([d.stop for d in dists], dtype=np.float64),
                                np.array([d.axis for d in dists], dtype=np.int64),
                                np.array([d.amplitude for d in dists], dtype=np.float64), np.zeros(m),
                                np.zeros((m, a.scen.model_info.n_dof)), np.zeros(a.scen.model_info.n_dof),
                                a.state_layout.offset("tau"), bool(a.scen.task_space))
        self.tune = tune_queue if tune_queue is not None else empty_tune_queue()
        self.q0 = np.asarray(a.me.q0, dtype=np.float64)
        lb = a.log.loop_buffer()
        if lb is None:
            raise RuntimeError("the log writer has no loop buffer")
        width = core.rows.shape[1]
        need = frame_bytes(core.rows.shape[0], width)
        if need > lb[2]:
            raise RuntimeError(f"a tick's log frame ({need} bytes) is larger than the log writer's batch ({lb[2]})")
        self.log_fd = lb[0]
        self.log = LogPipe(lb[0], lb[1], lb[2], core.rows.reshape(-1).view(np.uint8), core.row_ch.view(np.uint8),
                           core.row_t.view(np.uint8))
        self.device = device_record(a.device, running=False)
        # the loop compiled for the law (cached under its digest), and for the device's record if that is not
        # the package's
        self.entry = for_record(loop_entry(a.spec), self.device)

    def clock(self, ticker, max_ticks: int) -> Clock:
        a = self.agent
        return Clock(ticker.start_ns, ticker.period_ns, ticker.spin_ns, a.last_tick, a.scen.dt, a.dt_ns,
                     int(a.start_local_ns or 0), a.first_tick * a.dt_ns, a.end_ns, bool(a.device_clock), int(max_ticks))

    def run(self, ticker, max_ticks: int, tune_fd: int) -> int:
        """Ticks until Python is needed (``loop_run``); returns ``EV_*``, the counts in ``self.state``. The log
        writer's batch must be empty (``end_tick``); while it holds bytes of an earlier write (a full pipe) or a
        drop not yet reported, the loop's first frame goes through ``loop_finish`` after it (no pipe: -1)."""
        ready = self.agent.log.loop_buffer() is not None
        if (self.log.fd >= 0) != ready:
            self.log = self.log._replace(fd=self.log_fd if ready else -1)
        return self.entry(self._record(ticker, max_ticks, tune_fd), self.core_record, self.drain_record, self.device,
                          self.buffers, self.dist, self.tune, self.agent.grid, self.log)

    def _record(self, ticker, max_ticks: int, tune_fd: int) -> Loop:
        return Loop(self.state, self.deadlines, self.timespec, self.peek, self.clock(ticker, max_ticks), int(tune_fd),
                    self.timing, int(self.agent.ch_timing), self.marks, self.profile, self.watchdog, self.stall,
                    self.q0)

    def start(self) -> bool:
        """The running device's record (after its start); False if the device is not running (a fault
        latched before the first tick)."""
        dev = device_record(self.agent.device, running=True)
        if dev is None:
            return False
        self.device = dev
        self.drain_record = self.agent.fast_drain.record(self.agent.drain_max, self.agent.drain_budget_ns)
        self.core_record = self.agent.core.record()
        return True

    def compile(self) -> None:
        """Compile (or load) the loop for these records: a call of no tick, before the device starts."""
        self.run(_NO_TICKER, 0, -1)

    def compile_callees(self) -> None:
        """Compile (or load) the functions ``loop_run`` calls besides the tick, the drain and the device clock's
        sends, by their signatures on these records, running none of them (the device's kernels they call
        compile with them): ``runtime.precompile`` does it while a second process compiles the law, and the
        loop's own compile then loads them (more than half of its time on a cold cache). An argument typed
        otherwise in the loop costs a compile there, nothing else."""
        from numba import typeof
        from numba.core import types

        rec, core, dev, buf = self._record(_NO_TICKER, 0, -1), self.core_record, self.device, self.buffers
        i64, f64 = types.int64, types.float64
        calls = ((wait_timer, (rec.state, rec.timespec, rec.clock)), (_wait_frame, (rec, dev, buf, self.agent.grid)),
                 (_measure, (core, buf)), (_halt, (rec, dev, buf, i64)), (_zero_output, (rec, dev, buf)),
                 (apply_tuned, (self.tune, core.arena.values, i64, i64)),
                 (_disturb, (self.dist, f64, core, dev, buf, i64)), (_watchdog, (rec, i64)),
                 (_finish, (rec, core, self.log, f64, types.boolean)), (_python_due, (rec,)))
        for fn, args in calls:
            fn.compile(tuple(a if isinstance(a, types.Type) else typeof(a) for a in args))

    def take_counts(self) -> dict:
        """The counts since the last call, zeroed."""
        state = self.state
        got = {"ticks": int(state[TICKS]), "skipped": int(state[SKIPPED]), "overruns": int(state[OVERRUNS]),
               "deferred": int(state[DEFERRED]), "sent": int(state[SENT])}
        state[TICKS] = state[SKIPPED] = state[OVERRUNS] = state[DEFERRED] = state[SENT] = 0
        return got

    def save_profile(self) -> None:
        """The kept step times (ns after each tick's compute began, columns ``PROF_STEPS``), if asked for."""
        if self.profile_dir:
            n = min(int(self.state[PROFILED]), self.profile.shape[0])
            os.makedirs(self.profile_dir, exist_ok=True)
            np.save(os.path.join(self.profile_dir, f"agent-{self.agent.id}.npy"), self.profile[:n])


def empty_tune_queue(max_pending: int = 16, max_cells: int = 1) -> TuneQueue:
    return TuneQueue(np.zeros(max_pending, dtype=np.int64), np.zeros(max_pending, dtype=np.int64),
                     np.zeros((max_pending, max_cells), dtype=np.int64), np.zeros(max_pending),
                     np.zeros((max_pending, max_cells)), np.zeros(max_pending, dtype=np.int64),
                     np.zeros(max_pending, dtype=np.int64), np.zeros(2, dtype=np.int64))


def device_record(dev, running: bool = True):
    """The record the loop's device kernels take for ``dev`` (``runtime.devicekernels``): the simulated
    device's and the Touch's own kernels where they apply, a registered device type's, else the device's
    Python methods through object mode. None if ``running`` and the device is not running."""
    import devices
    from devices.sim import SimDevice
    from devices.touch import TouchDevice

    from .devicekernels import python_record, register
    from .simkernel import SimRecord, sim_read, sim_write
    from .touchkernel import TouchRecord

    shipped = dev.loop_kernels(running=False) if type(dev) is SimDevice else None
    if shipped is not None and shipped[0] is sim_read and shipped[1] is sim_write:
        k = dev.loop_kernels(running=running)
        return None if k is None else SimRecord(*k[2])
    if type(dev) is TouchDevice and touch_symbols(dev):
        ls = dev.loop_state(running=running)
        if ls is None:
            return None
        servo, sample, state, ms, cmd, raw_out, wr, _ = ls
        return TouchRecord(int(servo), sample, sample.view(np.int64), state, ms, cmd, raw_out, wr,
                           int(dev.stall_timeout_ns), dev.mode == "cartesian")
    else:
        for dtype in devices.registry.types():
            lk = getattr(dtype, "loop_kernels", None)
            if lk is not None and isinstance(dev, dtype.device_class):
                register(lk.record, lk)
                return dev.loop_record()
    return python_record(dev)


def exercise_device(dev, q0) -> bool:
    """The loop's device kernels once on the running ``dev`` (``devicekernels.exercise``: a read, a zero
    command, the plant placed at ``q0``, the world's torque cleared, the events), so its first ticks do not
    load them (tens to hundreds of ms) and skip ahead; False if it has no running record."""
    rec = device_record(dev)
    if rec is None:
        return False
    for_record(exercise, rec)(rec, time.monotonic_ns(), np.zeros(dev.n), np.zeros(dev.n),
                              np.asarray(q0, dtype=np.float64))
    return True


def touch_symbols(dev) -> bool:
    """Whether the Touch's servo library (built now if need be) is the one the kernels' symbols resolve to."""
    from devices.base import DeviceError
    from devices.touch import load_servo_library

    from .touchkernel import load_servo_symbols

    try:
        return load_servo_symbols(load_servo_library(dev.servo_library)._name)
    except DeviceError:  # no compiler for hd_servo.c: the device's start says so
        return False


def loop_entry(spec):
    """``loop_run`` for the law ``spec``: its copy calling the law's copies of the tick
    (``tick.tick_entries``), cached under the law's digest."""
    from ..control.dispatch import copy_for
    from .tick import tick_entries

    run, init = tick_entries(spec)
    return copy_for(loop_run, spec, {"tick_run": run, "tick_init": init})
