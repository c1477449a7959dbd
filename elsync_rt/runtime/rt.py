"""The real-time tick: absolute deadlines, sleep then a short spin, skip-ahead on overrun.

``Ticker`` keeps ``deadline = start + k * period`` (never ``now + period``, so
errors do not accumulate), sleeps until ``spin`` before the deadline and spins
the rest (``time.sleep`` alone wakes ~100 us late). If a stall made it miss
whole ticks (these VMs stall for 5-100 ms now and then), it skips ahead to the
current tick instead of running a burst of catch-up ticks, and reports how many
it skipped: overruns are counted, never absorbed. The wait is the compiled
loop's (``runtime.loop.wait_timer``).

``enter_realtime`` asks for what helps (SCHED_FIFO, CPU affinity, mlockall,
1 ns timer slack, idle states that wake at once, the garbage collector frozen
and off) and quietly falls back when the OS refuses; it returns what it got,
for the log.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct

import numpy as np

NS = 1_000_000_000
_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE = 1, 2
#: the kernel's PM QoS request for the CPUs' wake-up latency (Documentation/power/pm_qos_interface.rst)
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_latency_fd: int | None = None  # held open: the request lasts while the file is open


class Ticker:
    """Ticks on absolute deadlines ``start + k * period``, waited for by the compiled loop's own wait
    (``runtime.loop.wait_timer``), one call per tick, for a loop in Python (``ident.excite``)."""

    def __init__(self, period_ns: int, start_ns: int, *, spin_ns: int = 200_000, first_tick: int = 0):
        from .loop import N_STATE, TICK

        Ticker.prepare()
        if period_ns <= 0:
            raise ValueError("period must be positive")
        self.period_ns = int(period_ns)
        self.start_ns = int(start_ns)
        self.spin_ns = int(spin_ns)
        self._state = np.zeros(N_STATE, dtype=np.int64)
        self._state[TICK] = first_tick - 1
        self._timespec = np.zeros(2, dtype=np.int64)
        self.skipped = 0  # ticks never run because of a stall
        self.overruns = 0  # ticks that started more than one period late
        self.last_wake_ns = 0

    @staticmethod
    def prepare() -> None:
        """Load (or compile) the wait now, not at the first tick: a call past the last tick, which returns."""
        from .loop import N_STATE, Clock, wait_timer

        wait_timer(np.zeros(N_STATE, dtype=np.int64), np.zeros(2, dtype=np.int64),
                   Clock(0, 1, 0, -1, 1e-9, 1, 0, 0, 0, False, 0))

    @property
    def tick(self) -> int:
        from .loop import TICK

        return int(self._state[TICK])

    def deadline(self, tick: int) -> int:
        return self.start_ns + tick * self.period_ns

    def wait(self) -> tuple[int, int, int]:
        """Block until the next tick is due; returns (tick, lateness_ns, skipped_now)."""
        from .loop import LATE, SKIP, WAKE, Clock, wait_timer

        wait_timer(self._state, self._timespec, Clock(self.start_ns, self.period_ns, self.spin_ns, 1 << 62,
                                                      self.period_ns / NS, self.period_ns, 0, 0, 0, False, 0))
        lateness, skipped = int(self._state[LATE]), int(self._state[SKIP])
        self.skipped += skipped
        if lateness >= self.period_ns or skipped:
            self.overruns += 1
        self.last_wake_ns = int(self._state[WAKE])
        return self.tick, lateness, skipped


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
    got["cpu_dma_latency_us"] = 0 if hold_cpu_latency(0) else None
    gc.collect()
    gc.freeze()
    gc.disable()
    got["gc"] = "frozen, disabled"
    return got


def hold_cpu_latency(us: int) -> bool:
    """Ask the kernel to keep every CPU in idle states that wake within ``us`` µs (0: the shallowest) until
    ``release_cpu_latency`` or the process ends; False if refused (not root, no such file).

    On hardware a deep C-state adds tens to hundreds of µs to a timer's wake-up, the 1 kHz loop's
    lateness; cyclictest (rt-tests) holds this request for the same reason. A VM without a cpuidle
    driver (these machines: ``/sys/devices/system/cpu/cpuidle/current_driver`` is ``none``) only halts,
    so the request changes nothing measurable here.
    """
    global _latency_fd
    if _latency_fd is not None:
        return True
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError:
        return False
    try:
        os.write(fd, struct.pack("=i", int(us)))
    except OSError:
        os.close(fd)
        return False
    _latency_fd = fd
    return True


def release_cpu_latency() -> None:
    """Drop ``hold_cpu_latency``'s request (closing the file ends it)."""
    global _latency_fd
    if _latency_fd is not None:
        os.close(_latency_fd)
        _latency_fd = None


def leave_realtime() -> None:
    """Back to normal scheduling (before teardown, which may block)."""
    release_cpu_latency()
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, PermissionError):
        pass
    gc.unfreeze()  # what enter_realtime set aside is collected again, as before it
    gc.enable()
