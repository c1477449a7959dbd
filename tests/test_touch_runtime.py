"""The Touch driver follows the HD API's rules (the vendor's reference, programmer's guide and examples), against the
C stand-in: calibration in the vendor's callbacks, one error stack shared by the threads, the vendor's teardown,
signals during it, one Touch per process, and the ramp back after a force error."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from ctypes import c_double

import numpy as np
import pytest

from conftest import ROOT, wait_until
from devices.base import DEV_SCHEDULER_BUSY, HD_FRAME_ERROR, HD_INVALID_OPERATION, DeviceError
from test_devices import Standin, standin, standin_lib, standin_path  # noqa: F401 -- fixtures

HD_CURRENT_FORCE = 0x2700


def test_calibration_that_needs_an_update_is_updated(standin, monkeypatch):
    """A Touch whose stylus went into the inkwell reports NEEDS_UPDATE: start() updates it (the state read in
    one frame, the update in a callback of its own, the state read again later) and runs."""
    monkeypatch.setenv("HD_STANDIN_CALIBRATION", "needs_update")
    d = standin.touch(mode="joint")
    d.start()
    assert d.calibration["before"] == "NEEDS_UPDATE" and d.calibration["state"] == "OK"
    assert d.calibration["updated"] is True and d.calibration["styles"] == ["INKWELL"]
    out = np.zeros(3)
    assert d.read(out) == 0 and d.last_error is None


def test_an_application_thread_error_is_handed_back_not_latched(standin):
    """One error stack for all threads: an error an application-thread call caused, popped by the servo
    callback, does not latch the servo; it comes back to the application, which reports it."""
    d = standin.touch(mode="joint")
    d.start()
    force = (c_double * 3)(0.0, 0.0, 0.0)
    d._hd.hdSetDoublev(HD_CURRENT_FORCE, force)              # outside a frame: an error of this thread's call
    # the servo callback pops it first (it drains the stack before its frame every tick)
    assert wait_until(lambda: any(c in d.counters()["codes"] for c in ("HD_FRAME_ERROR", "HD_INVALID_OPERATION")))
    time.sleep(0.01)
    out = np.zeros(3)
    assert d.read(out) == 0 and d.last_error is None         # the servo goes on
    assert d.write(np.array([0.01, 0.0, 0.0])) == 0
    with pytest.raises(DeviceError) as exc:
        d._check("hdSetDoublev(HD_CURRENT_FORCE) outside a frame")
    assert exc.value.code in (HD_FRAME_ERROR, HD_INVALID_OPERATION)
    d._check("nothing")                                      # reported once


def test_the_devices_transients_during_start_do_not_fail_it(standin, monkeypatch):
    """Force, velocity and device-fault errors the device raises in the first servo ticks (while start() runs
    its synchronous callbacks) are the device's to recover from, not a failed start."""
    monkeypatch.setenv("HD_STANDIN_INJECT", "HD_EXCEEDED_MAX_VELOCITY@1,HD_DEVICE_FAULT@2,"
                                            "HD_EXCEEDED_MAX_FORCE_IMPULSE@3,HD_EXCEEDED_MAX_VELOCITY@6")
    d = standin.touch(mode="joint")
    d.start()
    out = np.zeros(3)
    assert d.read(out) == 0 and d.last_error is None


def test_the_teardown_is_the_vendors_order(standin):
    """hdStopScheduler, hdUnschedule, then hdMakeCurrentDevice, hdDisable(HD_FORCE_OUTPUT), hdDisableDevice;
    a second stop() does nothing."""
    d = standin.touch(mode="joint")
    d.start()
    calls = []
    hd = d._hd
    for name in ("hdStopScheduler", "hdUnschedule", "hdMakeCurrentDevice", "hdDisable", "hdDisableDevice"):
        fn = getattr(hd, name)
        setattr(hd, name, lambda *a, _fn=fn, _name=name: (calls.append(_name), _fn(*a))[1])
    d.stop()
    assert calls == ["hdStopScheduler", "hdUnschedule", "hdMakeCurrentDevice", "hdDisable", "hdDisableDevice"]
    assert not standin.lib.hdStandinSchedulerRunning() and not standin.lib.hdStandinIsInitialized()
    assert d.stop_errors == []
    d.stop()
    assert len(calls) == 5


_HELD_SIGNAL_PROGRAM = """
import signal
from devices.touch import _signals_held
# Python's own handler, as a process started from a terminal has it: one started in the background by a shell
# without job control inherits SIGINT ignored, and a held signal put back as ignored is never raised
signal.signal(signal.SIGINT, signal.default_int_handler)
done = []
try:
    with _signals_held():
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)
        done.append(True)
    print("not raised")
except KeyboardInterrupt:
    print("raised", done == [True], signal.getsignal(signal.SIGINT) is signal.default_int_handler)
"""


def test_a_signal_during_the_teardown_waits_for_its_end():
    """A second Ctrl-C while the device is being torn down is held, then delivered once it is done.

    In a process of its own: what a signal does depends on the process's state (its handlers, which thread
    runs), and a test worker's is whatever the tests before it left."""
    r = subprocess.run([sys.executable, "-c", _HELD_SIGNAL_PROGRAM], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["raised", "True", "True"], r.stdout + r.stderr


def test_a_second_touch_in_one_process_is_refused(standin):
    d1 = standin.touch(mode="joint")
    d1.start()
    d2 = standin.touch(mode="joint", device_name="Second Device")
    with pytest.raises(DeviceError, match="one Touch per process") as exc:
        d2.start()
    assert exc.value.code == DEV_SCHEDULER_BUSY
    out = np.zeros(3)
    assert d1.read(out) == 0 and d1.write(np.array([0.01, 0.0, 0.0])) == 0   # the first one is untouched
    d1.stop()
    d2.start()                                               # once the first is stopped, the second may run
    assert d2.read(out) == 0


@pytest.mark.parametrize("ramp_s", [0.05, 0.0])
def test_the_output_ramps_back_after_a_force_error(standin, monkeypatch, tmp_path, ramp_s):
    """After a force error the servo zeroes one frame, then the command comes back linearly over
    force_error_ramp (the amplifiers' ramp), or at once with 0."""
    trace = tmp_path / "trace.csv"
    monkeypatch.setenv("HD_STANDIN_TRACE", str(trace))
    standin.no_gravity()
    d = standin.touch(mode="joint", force_error_ramp_s=ramp_s)
    d.start()
    cmd = np.array([0.004, 0.0, 0.0])                         # small: the waist barely moves in 0.6 s
    assert d.write(cmd) == 0     # a process's first write loads the compiled write (~0.4 s): before the error
    standin.inject(0x202, after_ticks=300)                   # HD_EXCEEDED_MAX_FORCE_IMPULSE
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        assert d.write(cmd) == 0
        time.sleep(0.0005)
    ramp_frames = d.counters()["ramp_frames"]
    d.stop()
    rows = list(csv.DictReader(trace.open()))
    t = np.array([float(r["t_s"]) for r in rows])
    req = np.array([float(r["req_tau1_mNm"]) for r in rows]) * 1e-3
    on = np.flatnonzero(req > 0)
    # every run of zeroed frames while the loop was writing, and the first frame output after it: a stale
    # command's (a busy machine can hold this loop past the 3 ms timeout) comes back whole, the error's ramps
    starts = [k for k in range(on[0] + 1, on[-1]) if req[k] == 0.0 and req[k - 1] > 0.0]
    back = [k + np.argmax(req[k:] > 0.0) for k in starts]
    partial = [k for k, j in zip(starts, back) if req[j] < 0.9 * cmd[0]]
    assert starts, "no zeroed frame"
    if ramp_s == 0.0:
        assert partial == [] and ramp_frames == 0
        return
    assert partial                                           # (a stale run within the ramp also comes back partial)
    k0 = partial[0]
    after = slice(k0 + 1, k0 + 200)
    ta, ra = t[after] - t[k0], req[after]
    live = ra > 0.0                                          # (a stale frame on a busy machine is zero)
    # the ramp starts at the servo callback's clock in the zeroed frame, which a loaded machine can run a few
    # ms after the frame's time in the trace: its start, from the ramp's own points, within 10 ms after the frame
    rising = live & (ra < 0.95 * cmd[0])
    lag = float(np.median(ta[rising] - ra[rising] / cmd[0] * ramp_s))
    assert -0.001 < lag < 0.010, lag
    expect = np.clip((ta - lag) / ramp_s, 0.0, 1.0) * cmd[0]
    np.testing.assert_allclose(ra[live], expect[live], atol=0.06 * cmd[0])   # linear, over ramp_s
    assert ra[live][0] < 0.15 * cmd[0]                       # it starts near zero ...
    assert np.all(ra[live & (ta > lag + ramp_s + 0.002)] == pytest.approx(cmd[0]))  # ... and is whole after
    assert 20 <= ramp_frames <= 60                           # (stale frames within the ramp are not counted)
