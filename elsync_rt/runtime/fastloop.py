"""The agent's 1 kHz loop in compiled code: whole ticks with no Python between them.

After a 1 ms sleep every step the Python loop takes costs about as much as
the compiled work it calls (one call from Python into compiled code takes
0.6 us in a tight loop but 13-17 us after the sleep, cold caches; docs/benchmarks.md's
figures), so a tick of six Python-level steps took 130-230 us of which the
work was a small part. ``loop_run`` runs the ticks themselves:

1. wait for the tick as ``rt.Ticker.wait`` does (``clock_nanosleep`` to the
   deadline less the spin, then spin; whole periods missed are skipped);
2. read the simulated device (``simkernel.sim_read``, the kernel
   ``SimDevice.read`` runs) and map it to the law's input as ``Agent._read``;
3. drain the socket (``drain.drain_tick``);
4. the tick's core (``tick.tick_run``): peer reads, law, command, log rows,
   the samples encoded and sent;
5. write the device (``simkernel.sim_write``);
6. the timing row, and the tick's rows as one ``K_ROWS`` frame written into
   the log writer's pipe (``AsyncLogWriter.loop_buffer``: the bytes
   ``put_rows`` and ``end_tick`` send).

It returns to Python (``Agent._loop``) when something needs it, with the
place in the tick it stopped at, and Python finishes that tick on its own
path: a device fault or a non-finite reading (``X_READ``), a tuned change due
(``X_TUNE``), a non-finite command (``X_CORE``), a write fault (``X_WRITE``),
an overrun, which the watchdog counts (``X_POST``), a pipe write that did not
take the whole frame (``X_END``). It also returns between two ticks
(``X_BETWEEN``) when the clock pings, the reject and link reports, the status
line or the tuning socket are due, when a link's liveness changed (its event),
after ``max_ticks`` ticks (so a signal's stop is seen within them), and
before a tick past the run's last. That work then runs after the tick's
compute was measured and before the next tick's wake.

A datagram the compiled drain cannot decide (a control message: the clock's
pings and pongs, 10-20 a second; a restart; junk, whose reason Python names)
ends the tick's drain: the tick goes on with the samples taken so far, and
Python takes that datagram and goes on with the drain right after the tick
(the rows stay in the ring until then). Those samples reach the inboxes one
tick later than on the Python loop, with their arrival stamps; a pong's
reply time is stamped when it is sent, so the clock estimate does not move.

A Touch runs ``touch_loop_run``: the same steps, its device read and write
the compiled calls into its servo library (``runtime.touchkernel``), on the
timer or on the device's clock (each servo frame a tick, the samples for the
peers sent for every grid tick passed, interpolated: ``tick.tick_send_grid``).
What the kernels hand back (a latched fault, a frozen frame count, a wait that
timed out, a non-finite command) Python runs from that step on the device's own
Python path (``X_READ``, ``X_WRITE``, or ``X_WAIT``: the frame from its wait),
and the servo callback's events (after the tick). A disturbance window's push
is added to the Touch's command in compiled code (``_push_into``, as
``Agent._disturb`` does for a real device).

``FastLoop.for_agent`` decides whether an agent can use it: the simulated
device with its kernels in joint mode on the timer's clock, or a Touch; the
samples sent from compiled code (no fault injector), no stall hook, a
built-in law, ``AsyncLogWriter``'s pipe, and no disturbance on a task-space
law on a simulated device (its torque ``J(q)' d`` changes every tick);
otherwise (and with ``ELSYNC_PYTHON_LOOP=1``) the Python loop runs every tick,
as before.
"""
from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
from numba import njit

from .. import models
from ..models.smallmat import copy_head, tmatvec_into
from ..net.fastsock import now_ns, readable, sleep_until_ns, write_nowait
from .drain import DONE, S_DEFERRED, drain_tick
from .simkernel import sim_read, sim_write
from .tick import (ALIVE_CHANGED, G_PREV_FRAME, G_PREV_FRAME_NS, MAX_CATCHUP_TICKS, N_GRID, NONFINITE, S_ROWS, tick_run,
                   tick_send, tick_send_grid)
from .touchkernel import LS_FRAME, LS_FRAME_T_NS, T_OK, T_PYTHON, touch_events_pending, touch_read, touch_wait, \
    touch_write

#: ``loop_run``'s results: where in a tick it stopped (Python goes on from there) or ``X_BETWEEN``; the Touch's
#: loop on the device clock also ``X_WAIT``: Python runs the frame from its wait
X_BETWEEN, X_READ, X_TUNE, X_CORE, X_WRITE, X_POST, X_END, X_WAIT = range(8)
#: the Python loop's phase for a tick it runs from its wait (below every ``X_*`` it may finish from)
P_WAIT = 0
#: ``io`` slots: the ticker's last tick, the previous tick's wake (-1: none), then the stopped tick's wake,
#: lateness, skipped ticks, start of its compute (ns), ``now_local``, core flags, the kernel's result or the
#: drain's code, the device's clock at the kernel call (ns); counts since the call: ticks begun, ticks
#: skipped, ticker overruns, drains cut by their budget, messages written, links' liveness changed (0/1),
#: the last whole tick and its ``now_local``; the frame ``X_END`` left: bytes, messages, bytes written; the
#: ticks written to ``prof``; the code of a drain left to Python (``drain.DONE``: none); whether a
#: disturbance acts (``Agent._disturbing``); the stopped tick's ``t_ns`` and the last whole tick's (the device
#: clock's ``t`` is its frame's, not ``k dt``); the stopped tick's device period (ns); a frame past the run's end
#: came (the device clock's end)
(IO_TICK, IO_PREV_WAKE, IO_WAKE, IO_LATE, IO_SKIP, IO_T0, IO_NOW, IO_FLAGS, IO_RESULT, IO_TNOW,
 IO_TICKS, IO_SKIPPED, IO_OVERRUNS, IO_DEFERRED, IO_SENT, IO_ALIVE, IO_LAST_K, IO_LAST_NOW,
 IO_BYTES, IO_MESSAGES, IO_WRITTEN, IO_PROF, IO_DRAIN_LEFT, IO_DISTURBING, IO_TNS, IO_LAST_TNS, IO_DEVP,
 IO_ENDED, N_IO) = range(29)
#: ``prof`` columns (``ELSYNC_LOOP_PROFILE``): a whole tick's end of each step, ns after its compute began
PROF_STEPS = ("read", "drain", "core", "send", "write", "rows", "log write")
#: ``deadlines`` slots (monotonic ns, or ``NEVER``): clock ping, reject/link report, status line, tuning
#: report; then the tick a tuned change is due at
DL_PING, DL_REPORT, DL_STATUS, DL_TUNE_REPORT, DL_TUNE_DUE, N_DL = range(6)
NEVER = 1 << 62
PROFILE_TICKS = 600_000
_FRAME_HDR = 13  # log.async_writer._FROWS: u32 length, u8 kind, u32 rows, u32 width
_K_ROWS = 7      # log.async_writer.K_ROWS


@njit(cache=True, inline="always")
def _finite(x):
    """``devices.base.all_finite``, repeated: numba's cache tracks this package only (``elsync_rt.jit``)."""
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
def _frame(lbuf, rows_b, ch_b, tn_b, k, width):
    """Rows ``0..k-1`` as one ``K_ROWS`` frame at the buffer's start (``AsyncLogWriter.put_rows`` with the
    block's full width); returns its bytes."""
    end = _FRAME_HDR + 16 * k + 8 * k * width
    _u32(lbuf, 0, end - 4)
    lbuf[4] = _K_ROWS
    _u32(lbuf, 5, k)
    _u32(lbuf, 9, width)
    p = _FRAME_HDR
    for i in range(8 * k):
        lbuf[p + i] = ch_b[i]
    p += 8 * k
    for i in range(8 * k):
        lbuf[p + i] = tn_b[i]
    p += 8 * k
    for i in range(8 * k * width):
        lbuf[p + i] = rows_b[i]
    return end


@njit(cache=True)
def _wait_timer(io, ts, start_ns, period_ns, spin_ns, last_tick):
    """Step 1 on the timer (``rt.Ticker.wait``): sleep to the next tick's deadline less the spin, then spin;
    whole periods missed are skipped. The tick, its wake, lateness and skipped ticks into ``io``; returns
    the tick, or -1 past ``last_tick`` (before the wait, or after it skipped there)."""
    nxt = io[IO_TICK] + 1
    if nxt > last_tick:
        return -1
    now = now_ns(ts)
    skipped = 0
    due = start_ns + nxt * period_ns
    if now - due >= period_ns:  # missed whole ticks: go to the current one
        current = (now - start_ns) // period_ns
        skipped = current - nxt
        nxt = current
        due = start_ns + nxt * period_ns
    else:
        if due - now - spin_ns > 0:
            sleep_until_ns(ts, due - spin_ns)
        while now_ns(ts) < due:
            pass
    wake = now_ns(ts)
    lateness = wake - due
    if lateness >= period_ns or skipped:
        io[IO_OVERRUNS] += 1
    io[IO_TICK] = nxt
    io[IO_WAKE] = wake
    io[IO_LATE] = lateness
    io[IO_SKIP] = skipped
    return nxt if nxt <= last_tick else -1


@njit(cache=True, inline="always")
def _begin(io, t0, t_ns):
    """A tick begins: its compute's start, its ``t_ns``, and the counts."""
    io[IO_T0] = t0
    io[IO_TNS] = t_ns
    io[IO_TICKS] += 1
    io[IO_SKIPPED] += io[IO_SKIP]


@njit(cache=True)
def _measure(dev_in, q_buf, y, joint_map, kind, geometry, fk_buf):
    """Step 2's mapping (``Agent._read``): the device's reading into ``q_buf``, and the law's input ``y`` (the
    reading, or its forward kinematics for a task-space law on joint angles); whether ``y`` is finite."""
    copy_head(dev_in, q_buf)
    if joint_map:
        models.fk_into(kind, q_buf, geometry, fk_buf)
        copy_head(fk_buf, y)
    else:
        copy_head(dev_in, y)
    return _finite(y)


@njit(cache=True)
def _measure_compute(io, dl, ts, k, t, t_ns, send, start_local_ns, dev_in, q_buf, y, joint_map, kind, geometry,
                     fk_buf, dhead, dtail, drain_state, cargs, timeout_ns, dt_ns, marks):
    """After a device read that succeeded: its end marked, ``_measure``, then ``_compute``; ``X_READ`` (a
    non-finite reading, for Python's read to name) or ``_compute``'s result."""
    marks[0] = now_ns(ts)
    io[IO_RESULT] = 0
    if not _measure(dev_in, q_buf, y, joint_map, kind, geometry, fk_buf):
        return X_READ
    return _compute(io, dl, ts, k, t, t_ns, send, start_local_ns, dhead, dtail, drain_state, cargs, timeout_ns,
                    dt_ns, marks)


@njit(cache=True)
def _compute(io, dl, ts, k, t, t_ns, send, start_local_ns, dhead, dtail, drain_state, cargs, timeout_ns, dt_ns,
             marks):
    """Steps 3-4: the drain; the core (and with ``send`` its samples encoded at ``t_ns`` and sent). ``X_TUNE``
    (a tuned change due, before the core) or ``X_CORE`` (a non-finite command) hand the tick to Python;
    else -1."""
    now_local = now_ns(ts)
    io[IO_NOW] = now_local
    code = drain_tick(False, *dhead, True, now_local - start_local_ns, *dtail)
    marks[1] = now_ns(ts)
    if code != DONE:  # Python takes the row and goes on with the drain after the tick (the module docstring)
        io[IO_DRAIN_LEFT] = code
    elif drain_state[S_DEFERRED]:
        io[IO_DEFERRED] += 1
    if k >= dl[DL_TUNE_DUE]:
        return X_TUNE
    flags = tick_run(*cargs, t, t_ns, now_local, timeout_ns, dt_ns, -1)
    marks[2] = now_ns(ts)
    if send and not flags & NONFINITE:
        tick_send(cargs[0], cargs[1], *cargs[10:22], t_ns)
    io[IO_FLAGS] = flags
    if flags & ALIVE_CHANGED:
        io[IO_ALIVE] = 1
    return X_CORE if flags & NONFINITE else -1


@njit(cache=True, inline="always")
def _disturbing(t, dist_start, dist_stop):
    """1 if one of the agent's disturbance windows holds ``t``."""
    on = 0
    for d in range(dist_start.shape[0]):
        if dist_start[d] <= t < dist_stop[d]:
            on = 1
    return on


@njit(cache=True)
def _push_into(t, dist_start, dist_stop, dist_axis, dist_amp, d, joint_map, kind, q, geometry, jac, push, cmd):
    """``Agent._disturb`` for a real device: the windows holding ``t`` summed per axis of the law's error space
    into ``d``, and added to the command ``cmd`` (through ``J(q)'`` for a task-space law on joint angles)."""
    d[:] = 0.0
    for w in range(dist_start.shape[0]):
        if dist_start[w] <= t < dist_stop[w]:
            d[dist_axis[w]] += dist_amp[w]
    if joint_map:
        models.jacobian_into(kind, q, geometry, jac)
        tmatvec_into(jac, d, push)
        for j in range(push.shape[0]):
            cmd[j] += push[j]
    else:
        for j in range(d.shape[0]):
            cmd[j] += d[j]


@njit(cache=True)
def _finish(io, dl, ts, tune_fd, peek, k, t, t_ns, dt, device_period, scalars, rows, row_ch, row_t, timing,
            ch_timing, log_fd, lbuf, cap, rows_b, ch_b, tn_b, marks, prof):
    """Step 6: the timing row (``device_period`` in s where the layout has it), the tick's rows as one frame
    into the log's pipe, the profile. ``X_END`` (the pipe took part of it), ``X_BETWEEN`` (Python's work
    between ticks is due), else -1."""
    width = rows.shape[1]
    wake = io[IO_WAKE]
    n = int(scalars[S_ROWS])
    row = rows[n]
    row[timing[0]] = t
    row[timing[1]] = (wake - io[IO_PREV_WAKE]) / 1e9 if io[IO_PREV_WAKE] >= 0 else dt
    row[timing[2]] = io[IO_LATE] / 1e9
    row[timing[4]] = 0.0
    if timing[5] >= 0:
        row[timing[5]] = device_period
    row_ch[n] = ch_timing
    row_t[n] = t_ns
    io[IO_PREV_WAKE] = wake
    marks[5] = now_ns(ts)
    row[timing[3]] = (marks[5] - io[IO_T0]) / 1e9
    n += 1
    nbytes = _FRAME_HDR + 16 * n + 8 * n * width
    if nbytes > cap:  # never with the layouts an agent has (FastLoop checks); as end_tick would: dropped
        io[IO_BYTES], io[IO_MESSAGES], io[IO_WRITTEN] = 0, n, 0
        return X_END
    nbytes = _frame(lbuf, rows_b, ch_b, tn_b, n, width)
    w = write_nowait(log_fd, lbuf, nbytes)
    if prof.shape[0] > 0:
        pr = prof[io[IO_PROF] % prof.shape[0]]
        marks[6] = now_ns(ts)
        for i in range(len(PROF_STEPS)):
            pr[i] = marks[i] - io[IO_T0]
        io[IO_PROF] += 1
    io[IO_LAST_K] = k
    io[IO_LAST_NOW] = io[IO_NOW]
    io[IO_LAST_TNS] = t_ns
    if w != nbytes:
        io[IO_BYTES], io[IO_MESSAGES], io[IO_WRITTEN] = nbytes, n, w
        return X_END
    io[IO_SENT] += n
    now_local = io[IO_NOW]
    if io[IO_ALIVE] or io[IO_DRAIN_LEFT] != DONE or now_local >= dl[DL_PING] or now_local >= dl[DL_REPORT] \
            or now_local >= dl[DL_STATUS] or now_local >= dl[DL_TUNE_REPORT] \
            or (tune_fd >= 0 and readable(tune_fd, peek)):
        return X_BETWEEN
    return -1


@njit(cache=True)
def loop_run(io, dl, tune_fd, peek, ts, last_tick, max_ticks, start_ns, period_ns, spin_ns, dt, dt_ns, start_local_ns,
             dev_in, dev_out, dev_args, q_buf, y, joint_map, kind, geometry, fk_buf, dhead, dtail, drain_state,
             cargs, timeout_ns, scalars, out, log_fd, lbuf, cap, rows, row_ch, row_t, rows_b, ch_b, tn_b, timing,
             ch_timing, marks, prof, dist_start, dist_stop):
    """The simulated device's ticks until Python is needed (the module docstring); returns ``X_*``, the tick's
    state in ``io``.

    ``timing``: the timing row's offsets (t, period, lateness, compute, overrun, device_period or -1).
    ``marks``: the current tick's step ends (ns, ``PROF_STEPS``); ``prof``: rows of them for whole ticks, a
    ring (``io[IO_PROF]`` ticks written; no rows: none kept). ``dist_start``/``dist_stop``: the agent's
    disturbance windows (s); the tick one starts or ends at stops at ``X_CORE`` for Python to set it on the
    device (``Agent._disturb``)."""
    for _ in range(max_ticks):
        k = _wait_timer(io, ts, start_ns, period_ns, spin_ns, last_tick)
        if k < 0:
            return X_BETWEEN
        t = k * dt
        t_ns = k * dt_ns
        _begin(io, now_ns(ts), t_ns)
        # 2. the device (Agent._read)
        t_dev = now_ns(ts)
        io[IO_TNOW] = t_dev
        r = sim_read(t_dev / 1e9, dev_in, *dev_args)
        if r:
            io[IO_RESULT] = r
            return X_READ
        # 2's mapping; 3-4. the drain, the core, its samples encoded and sent
        x = _measure_compute(io, dl, ts, k, t, t_ns, True, start_local_ns, dev_in, q_buf, y, joint_map, kind,
                             geometry, fk_buf, dhead, dtail, drain_state, cargs, timeout_ns, dt_ns, marks)
        if x >= 0:
            return x
        if _disturbing(t, dist_start, dist_stop) != io[IO_DISTURBING]:
            return X_CORE
        # 5. the device's command (Agent._write)
        copy_head(out, dev_out)
        t_dev = now_ns(ts)
        marks[3] = t_dev
        io[IO_TNOW] = t_dev
        r = sim_write(t_dev / 1e9, dev_out, *dev_args)
        marks[4] = now_ns(ts)
        if r:
            io[IO_RESULT] = r
            return X_WRITE
        if io[IO_LATE] >= dt_ns or io[IO_SKIP] > 0:  # an overrun: the watchdog's count is Python's
            return X_POST
        # 6. the timing row and the log frame
        x = _finish(io, dl, ts, tune_fd, peek, k, t, t_ns, dt, -1.0, scalars, rows, row_ch, row_t, timing,
                    ch_timing, log_fd, lbuf, cap, rows_b, ch_b, tn_b, marks, prof)
        if x >= 0:
            return x
    return X_BETWEEN


@njit(cache=True)
def touch_loop_run(io, dl, tune_fd, peek, ts, last_tick, max_ticks, start_ns, period_ns, spin_ns, dt, dt_ns,
                   start_local_ns, device_clock, end_ns, grid, grid_t, grid_prev, grid_val, max_catchup, servo, sample,
                   ls, ms, cmd_si, raw_out, wr, stall_ns, cartesian, dev_in, dev_out, q_buf, y, joint_map, kind,
                   geometry, fk_buf, dhead, dtail, drain_state, cargs, timeout_ns, scalars, out, log_fd, lbuf, cap,
                   rows, row_ch, row_t, rows_b, ch_b, tn_b, timing, ch_timing, marks, prof, dist_start, dist_stop,
                   dist_axis, dist_amp, dist_d, dist_jac, dist_push, tau_at):
    """A Touch's ticks (``runtime.touchkernel``) until Python is needed; returns ``X_*`` as ``loop_run``.

    On the timer (``device_clock`` 0) the ticks are ``loop_run``'s. On the device clock each servo frame is
    a tick: ``t`` is the frame's time stamp on the common clock, lateness the wake after it, skipped the
    frames missed since the last, the law steps over the frame's period (``device_period``, in the timing
    row), and the samples for the peers go out for every grid tick passed (``tick.tick_send_grid``, with
    ``grid``, ``grid_t``, ``grid_prev``: ``Agent``'s). A frame past ``end_ns`` ends the run
    (``io[IO_ENDED]``). A wait or read the kernels hand back ends at ``X_WAIT`` (the device clock: Python
    runs that frame from its wait, ``wait_frame(resumed=True)``) or ``X_READ`` (the timer); in a disturbance
    window the push (``dist_axis``, ``dist_amp``; scratch ``dist_d``, ``dist_jac``, ``dist_push``) is added
    to the command, which the state row's ``tau`` (at ``tau_at``) then logs, as the Python loop does; an
    event of the servo callback waiting returns after the tick (``X_BETWEEN``), for Python to log it."""
    sample_i = sample.view(np.int64)
    for _ in range(max_ticks):
        devp = -1.0
        if device_clock:
            if touch_wait(servo, ls, stall_ns) != T_OK:
                return X_WAIT
            wake = now_ns(ts)
            if touch_read(wake, dev_in, servo, sample, sample_i, ls, cartesian, stall_ns) != T_OK:
                return X_WAIT  # nothing changed: Python's wait returns this frame, its read says why
            frame_ns = ls[LS_FRAME_T_NS]
            t_ns = frame_ns - start_local_ns
            if t_ns > end_ns:
                io[IO_ENDED] = 1
                return X_BETWEEN
            k = t_ns // dt_ns
            t = t_ns / 1e9
            if grid[G_PREV_FRAME] < 0:  # as Agent._next_frame: the first frame has the nominal period
                skipped, devp_ns = 0, dt_ns
            else:
                skipped, devp_ns = ls[LS_FRAME] - grid[G_PREV_FRAME] - 1, frame_ns - grid[G_PREV_FRAME_NS]
            devp = devp_ns / 1e9
            grid[G_PREV_FRAME] = ls[LS_FRAME]
            grid[G_PREV_FRAME_NS] = frame_ns
            io[IO_TICK] = k
            io[IO_WAKE] = wake
            io[IO_LATE] = wake - frame_ns
            io[IO_SKIP] = skipped
            io[IO_DEVP] = devp_ns
            _begin(io, wake, t_ns)
        else:
            k = _wait_timer(io, ts, start_ns, period_ns, spin_ns, last_tick)
            if k < 0:
                return X_BETWEEN
            t = k * dt
            t_ns = k * dt_ns
            t0 = now_ns(ts)
            _begin(io, t0, t_ns)
            if touch_read(t0, dev_in, servo, sample, sample_i, ls, cartesian, stall_ns) != T_OK:
                io[IO_RESULT] = T_PYTHON
                return X_READ
        x = _measure_compute(io, dl, ts, k, t, t_ns, not device_clock, start_local_ns, dev_in, q_buf, y, joint_map,
                             kind, geometry, fk_buf, dhead, dtail, drain_state, cargs, timeout_ns, dt_ns, marks)
        if x >= 0:
            return x
        copy_head(out, dev_out)
        if _disturbing(t, dist_start, dist_stop):
            _push_into(t, dist_start, dist_stop, dist_axis, dist_amp, dist_d, joint_map, kind, q_buf, geometry,
                       dist_jac, dist_push, dev_out)
            for j in range(out.shape[0]):
                rows[0, tau_at + j] = dev_out[j]
        marks[3] = now_ns(ts)
        if touch_write(dev_out, k if device_clock else 0, servo, wr, cmd_si, raw_out, ls, ms, cartesian,
                       sample) != T_OK:
            io[IO_RESULT] = T_PYTHON
            return X_WRITE
        if device_clock:
            tick_send_grid(cargs[0], cargs[1], *cargs[10:22], t, k, dt, dt_ns, grid, grid_t, grid_prev, grid_val,
                           max_catchup)
        marks[4] = now_ns(ts)
        if io[IO_LATE] >= dt_ns or io[IO_SKIP] > 0:
            return X_POST
        x = _finish(io, dl, ts, tune_fd, peek, k, t, t_ns, dt, devp, scalars, rows, row_ch, row_t, timing,
                    ch_timing, log_fd, lbuf, cap, rows_b, ch_b, tn_b, marks, prof)
        if x >= 0:
            return x
        if touch_events_pending(servo):
            return X_BETWEEN
    return X_BETWEEN


class FastLoop:
    """One agent's compiled loop: the arguments of ``loop_run`` (a simulated device) or ``touch_loop_run`` (a
    Touch) gathered from the agent's parts (the module docstring). ``for_agent`` returns None when the agent
    cannot use it."""

    def __init__(self, agent, dev_kernels, timing_layout):
        self.agent = agent
        core, fd = agent.core, agent.fast_drain
        self.core, self.drain = core, fd
        self.touch = dev_kernels is None
        self.dev_args = None if self.touch else dev_kernels[2]
        self.io = np.zeros(N_IO, dtype=np.int64)
        self.dl = np.full(N_DL, NEVER, dtype=np.int64)
        self.peek = np.zeros(1, dtype=np.uint8)
        self.ts = np.zeros(2, dtype=np.int64)
        self.fk_buf = np.zeros(agent.m)
        self.geometry = np.asarray(agent.me.geometry, dtype=np.float64)
        self.timing = np.array([timing_layout.offset(x) if x in timing_layout.names else -1
                                for x in ("t", "period", "lateness", "compute", "overrun", "device_period")],
                               dtype=np.int64)
        self.rows_b = core.rows.reshape(-1).view(np.uint8)
        self.ch_b = core.row_ch.view(np.uint8)
        self.tn_b = core.row_t.view(np.uint8)
        dists = [d for d in agent.scen.disturbances if d.agent == agent.id]
        self.dist_start = np.array([d.start for d in dists], dtype=np.float64)
        self.dist_stop = np.array([d.stop for d in dists], dtype=np.float64)
        self.dist_axis = np.array([d.axis for d in dists], dtype=np.int64)
        self.dist_amp = np.array([d.amplitude for d in dists], dtype=np.float64)
        self.dist_d = np.zeros(agent.m)
        self.dist_push = np.zeros(core.out.shape[0])
        self.dist_jac = np.zeros((agent.m, core.out.shape[0]))
        self.tau_at = agent.state_layout.offset("tau")
        self.marks = np.zeros(len(PROF_STEPS), dtype=np.int64)
        # ELSYNC_LOOP_PROFILE=DIR: each whole tick's step times, saved to DIR/agent-<id>.npy (save_profile)
        self.profile_dir = os.environ.get("ELSYNC_LOOP_PROFILE")
        self.prof = np.zeros((PROFILE_TICKS if self.profile_dir else 0, len(PROF_STEPS)), dtype=np.int64)

    @staticmethod
    def for_agent(agent, timing_layout):
        """The agent's compiled loop, or None if it runs the Python loop (the module docstring)."""
        if os.environ.get("ELSYNC_PYTHON_LOOP") == "1":
            return None
        from devices.sim import SimDevice
        from devices.touch import TouchDevice

        from ..log.async_writer import AsyncLogWriter

        dev = agent.device
        if agent.injector is not None or agent.test_stall is not None or agent.core.law_id < 0 \
                or agent.core.sock_fd < 0 or type(agent.log) is not AsyncLogWriter:
            return None
        n_rows, width = agent.core.rows.shape
        if _FRAME_HDR + 16 * n_rows + 8 * n_rows * width > agent.log._cap:
            return None
        if type(dev) is TouchDevice:
            return FastLoop(agent, None, timing_layout) if _touch_symbols(dev) else None
        if agent.device_clock or agent.servo_driven or type(dev) is not SimDevice \
                or (agent.scen.task_space and any(d.agent == agent.id for d in agent.scen.disturbances)):
            return None
        kernels = dev.loop_kernels(running=False)
        if kernels is None or kernels[0] is not sim_read or kernels[1] is not sim_write:
            return None
        return FastLoop(agent, kernels, timing_layout)

    def run(self, ticker, last_tick: int, max_ticks: int, prev_wake, deadlines, tune_fd: int) -> int:
        """Ticks from ``ticker.tick + 1`` (on the device clock: from the next servo frame) until Python is
        needed; returns ``X_*`` (the state in ``self.io``). None when the log writer has something left for
        ``end_tick``, or the device is not running its kernels (run the tick in Python)."""
        a = self.agent
        lb = a.log.loop_buffer()
        dev_state = a.device.loop_state() if self.touch else a.device.loop_kernels()
        if dev_state is None or lb is None:
            return None
        io = self.io
        kept = io[IO_PROF]
        io[:] = 0
        io[IO_PROF] = kept
        io[IO_DRAIN_LEFT] = DONE
        io[IO_DISTURBING] = 1 if a._disturbing else 0
        io[IO_TICK] = ticker.tick
        io[IO_PREV_WAKE] = -1 if prev_wake is None else prev_wake
        self.dl[:] = deadlines
        x = self._call(ticker, last_tick, max_ticks, tune_fd, dev_state, lb, a.start_local_ns)
        if not (self.touch and a.device_clock):
            ticker.tick = int(io[IO_TICK])
            ticker.skipped += int(io[IO_SKIPPED])
            ticker.overruns += int(io[IO_OVERRUNS])
            if io[IO_TICKS]:
                ticker.last_wake_ns = int(io[IO_WAKE])
        a.log.loop_sent(int(io[IO_SENT]))
        return x

    def _call(self, ticker, last_tick, max_ticks, tune_fd, dev_state, lb, start_local_ns):
        a, core, fd = self.agent, self.core, self.drain
        head = (self.io, self.dl, tune_fd, self.peek, self.ts, last_tick, max_ticks, ticker.start_ns,
                ticker.period_ns, ticker.spin_ns, a.scen.dt, a.dt_ns, start_local_ns)
        parts = (core.q, core.y, core.joint_map, core.kind, self.geometry, self.fk_buf,
                 fd.args_head(a.drain_max, a.drain_budget_ns), fd.args_tail(), fd.state, core.args(), core.timeout_ns,
                 core.scalars, core.out, lb[0], lb[1], lb[2], core.rows, core.row_ch, core.row_t, self.rows_b,
                 self.ch_b, self.tn_b, self.timing, a.ch_timing, self.marks, self.prof, self.dist_start,
                 self.dist_stop)
        if not self.touch:
            return loop_run(*head, a.dev_in, a.dev_out, dev_state[2], *parts)
        dev = a.device
        servo, sample, ls, ms, cmd_si, raw_out, wr, _ = dev_state
        return touch_loop_run(*head, bool(a.device_clock), a.end_ns, a.grid, a.grid_t, a.grid_prev, a.grid_val,
                              MAX_CATCHUP_TICKS, int(servo), sample, ls, ms, cmd_si, raw_out, wr,
                              int(dev.stall_timeout_ns), dev.mode == "cartesian", a.dev_in, a.dev_out, *parts,
                              self.dist_axis, self.dist_amp, self.dist_d, self.dist_jac, self.dist_push, self.tau_at)

    def compile(self) -> None:
        """Compile (or load) this agent's loop: a run of 0 ticks, before its device starts
        (``Agent._warm_up_compute``); a Touch's with the agent's own arguments (the types the run has)."""
        if not self.touch:
            compile_loop(self.core, self.drain, self.dev_args, self.agent.device.n, self.agent.m)
            return
        lb = self.agent.log.loop_buffer()
        if lb is not None:
            no_ticker = SimpleNamespace(start_ns=0, period_ns=1, spin_ns=0)
            self._call(no_ticker, -1, 0, -1, self.agent.device.loop_state(running=False), lb, 0)

    def save_profile(self) -> None:
        """The kept step times (ns after each tick's compute began, columns ``PROF_STEPS``), if asked for."""
        if self.profile_dir:
            n = min(int(self.io[IO_PROF]), self.prof.shape[0])
            os.makedirs(self.profile_dir, exist_ok=True)
            np.save(os.path.join(self.profile_dir, f"agent-{self.agent.id}.npy"), self.prof[:n])

    def device_status(self, x: int) -> int:
        """The status of the stopped tick's device read (``x`` = ``X_READ``) or write (``X_WRITE``): the
        simulated device's for the kernel's result; a Touch's kernels changed nothing when they handed the
        step back, so the Python path runs it (``Agent._read`` / ``_write``)."""
        r = int(self.io[IO_RESULT])
        if not r:
            return 0
        a = self.agent
        if self.touch:
            if x == X_READ:
                return a._read(self.core.y)
            return a._write(self.core.out, int(self.io[IO_TICK]) if a.device_clock else 0)
        return a.device.kernel_result(r, int(self.io[IO_TNOW]) / 1e9)


def _touch_symbols(dev) -> bool:
    """Whether the Touch's servo library (built now if need be) is the one the kernels' symbols resolve to."""
    from devices.base import DeviceError
    from devices.touch import load_servo_library

    from .touchkernel import load_servo_symbols

    try:
        return load_servo_symbols(load_servo_library(dev.servo_library)._name)
    except DeviceError:  # no compiler for hd_servo.c: the device's start says so
        return False


def compile_loop(core, drain, dev_args, n_dev: int, m: int) -> None:
    """Compile (or load) ``loop_run`` for these parts: a run of 0 ticks, before any device starts (the agent's
    warm-up, and ``precompile.compile_kernels`` before ``elsync launch`` starts its agents)."""
    ts = np.zeros(2, dtype=np.int64)
    u8 = np.zeros(1, dtype=np.uint8)
    loop_run(np.zeros(N_IO, dtype=np.int64), np.full(N_DL, NEVER, dtype=np.int64), -1, u8, ts, -1, 0, 0, 1, 0, 1e-3,
             1_000_000, 0, np.zeros(n_dev), np.zeros(n_dev), dev_args, core.q, core.y, core.joint_map, core.kind,
             np.zeros(3), np.zeros(m), drain.args_head(0, 0), drain.args_tail(), drain.state, core.args(),
             core.timeout_ns, core.scalars, core.out, -1, u8, 0, core.rows, core.row_ch, core.row_t,
             core.rows.reshape(-1).view(np.uint8), core.row_ch.view(np.uint8), core.row_t.view(np.uint8),
             np.full(6, -1, dtype=np.int64), 0, np.zeros(len(PROF_STEPS), dtype=np.int64),
             np.zeros((0, len(PROF_STEPS)), dtype=np.int64), np.zeros(0), np.zeros(0))


def compile_touch_loop(core, drain, dev, m: int) -> bool:
    """Compile (or load) ``touch_loop_run`` for these parts and a Touch ``dev`` (not started): a run of 0 ticks
    with the types an agent's run has (``precompile.compile_kernels``); False if the servo library cannot be
    built or is not the one the kernels' symbols resolve to."""
    if not _touch_symbols(dev):
        return False
    ts = np.zeros(2, dtype=np.int64)
    u8 = np.zeros(1, dtype=np.uint8)
    servo, sample, ls, ms, cmd_si, raw_out, wr, _ = dev.loop_state(running=False)
    w = core.n_blobs * m
    touch_loop_run(np.zeros(N_IO, dtype=np.int64), np.full(N_DL, NEVER, dtype=np.int64), -1, u8, ts, -1, 0, 0, 1, 0,
                   1e-3, 1_000_000, 0, True, 0, np.zeros(N_GRID, dtype=np.int64), np.zeros(1), np.zeros(w), np.zeros(w),
                   MAX_CATCHUP_TICKS, int(servo), sample, ls, ms, cmd_si, raw_out, wr, 1, False, np.zeros(dev.n),
                   np.zeros(dev.n), core.q, core.y, core.joint_map, core.kind, np.zeros(3), np.zeros(m),
                   drain.args_head(0, 0), drain.args_tail(), drain.state, core.args(), core.timeout_ns, core.scalars,
                   core.out, -1, u8, 0, core.rows, core.row_ch, core.row_t, core.rows.reshape(-1).view(np.uint8),
                   core.row_ch.view(np.uint8), core.row_t.view(np.uint8), np.full(6, -1, dtype=np.int64), 0,
                   np.zeros(len(PROF_STEPS), dtype=np.int64), np.zeros((0, len(PROF_STEPS)), dtype=np.int64),
                   np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(m),
                   np.zeros((m, core.out.shape[0])), np.zeros(core.out.shape[0]), 0)
    return True

