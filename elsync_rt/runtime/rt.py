"""The real-time tick: absolute deadlines, sleep then a short spin, skip-ahead on overrun.

``Ticker`` keeps ``deadline = start + k * period`` (never ``now + period``, so
errors do not accumulate), sleeps until ``spin`` before the deadline and spins
the rest (``time.sleep`` alone wakes ~100 us late, see notes/realtime.md). If a
stall made it miss whole ticks (these VMs stall for 5-100 ms now and then), it
skips ahead to the current tick instead of running a burst of catch-up ticks,
and reports how many it skipped: overruns are counted, never absorbed.

``enter_realtime`` asks for what helps (SCHED_FIFO, CPU affinity, mlockall,
1 ns timer slack, the garbage collector frozen and off) and quietly falls back
when the OS refuses; it returns what it got, for the log.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time

NS = 1_000_000_000
_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE = 1, 2


class Ticker:
    def __init__(self, period_ns: int, start_ns: int, *, spin_ns: int = 200_000, first_tick: int = 0,
                 clock=time.monotonic_ns, sleep=time.sleep):
        if period_ns <= 0:
            raise ValueError("period must be positive")
        self.period_ns = int(period_ns)
        self.start_ns = int(start_ns)
        self.spin_ns = int(spin_ns)
        self.clock = clock
        self.sleep = sleep
        self.tick = first_tick - 1
        self.skipped = 0  # ticks never run because of a stall
        self.overruns = 0  # ticks that started more than one period late
        self.last_wake_ns = 0

    def deadline(self, tick: int) -> int:
        return self.start_ns + tick * self.period_ns

    def wait(self) -> tuple[int, int, int]:
        """Block until the next tick is due; returns (tick, lateness_ns, skipped_now)."""
        nxt = self.tick + 1
        now = self.clock()
        skipped = 0
        due = self.deadline(nxt)
        if now - due >= self.period_ns:  # missed whole ticks: go to the current one
            current = (now - self.start_ns) // self.period_ns
            skipped = int(current - nxt)
            nxt = int(current)
            due = self.deadline(nxt)
            self.skipped += skipped
        else:
            remaining = due - now - self.spin_ns
            if remaining > 0:
                self.sleep(remaining / NS)
            while self.clock() < due:
                pass
        wake = self.clock()
        lateness = wake - due
        if lateness >= self.period_ns or skipped:
            self.overruns += 1
        self.tick = nxt
        self.last_wake_ns = wake
        return nxt, lateness, skipped


def enter_realtime(*, priority: int = 20, cpu: int | None = None, fifo: bool = True) -> dict:
    """Best effort real-time settings for this process; returns what was obtained."""
    got: dict = {}
    libc = None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        pass
    if libc is not None:
        got["timer_slack_1ns"] = libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
        got["mlockall"] = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (AttributeError, OSError, ValueError):
            got["cpu"] = None
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got["sched_fifo"] = priority
        except (AttributeError, OSError, PermissionError):
            got["sched_fifo"] = None
    gc.collect()
    gc.freeze()
    gc.disable()
    got["gc"] = "frozen, disabled"
    return got


def leave_realtime() -> None:
    """Back to normal scheduling (before teardown, which may block)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, PermissionError):
        pass
    gc.enable()
