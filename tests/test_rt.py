"""Tests of runtime.rt's real-time settings (each in its own process: they change the whole process)."""
from __future__ import annotations

import os
import struct
import subprocess
import sys

from elsync_rt.runtime.rt import CPU_DMA_LATENCY

_PROBE = """
import struct, sys
from elsync_rt.runtime import rt

def current():
    try:
        with open(rt.CPU_DMA_LATENCY, "rb") as f:
            return struct.unpack("=i", f.read(4))[0]
    except OSError:  # not root: the file is root's only
        return None

got = rt.enter_realtime(fifo=False)
held = current()
rt.leave_realtime()
print(got["cpu_dma_latency_us"], held, current())
"""


def _aggregate_latency_us() -> int:
    with open(CPU_DMA_LATENCY, "rb") as f:
        return struct.unpack("=i", f.read(4))[0]


def test_realtime_holds_the_cpu_wake_latency_request_until_it_leaves():
    """As root, ``enter_realtime`` asks the kernel for 0 µs wake-ups (the file then reads 0) and
    ``leave_realtime`` drops the request (back to what it was); without the right it says so (None)."""
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    reported, held, after = out.stdout.split()
    if os.access(CPU_DMA_LATENCY, os.W_OK):
        before = _aggregate_latency_us()
        assert reported == "0"
        assert int(held) == 0
        assert int(after) == before
    else:
        assert reported == "None"
