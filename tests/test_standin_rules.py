"""The C stand-in HD library enforces the vendor's frame and thread rules (sources quoted in
devices/hd_standin.c, "Frames and threads"; choices the manuals leave open are listed in
docs/standin.md).  Each test breaks one rule on purpose through the C API (ctypes) and checks the
error code the vendor documents:

1. one frame per device per scheduler tick (HD_ILLEGAL_BEGIN; nesting allowed; HD_ONE_FRAME_LIMIT)
2. force outputs set outside a frame (HD_FRAME_ERROR); getting state outside a frame stays legal
3. HD_CURRENT_JOINT_TORQUE overrides HD_CURRENT_FORCE in the same frame
4. one error stack shared by the scheduler thread and the application
5. one scheduler per process; one hdInitDevice per device
6. state queries from the application thread while the scheduler runs are counted

Every test starts from hdStandinReset() and leaves the library reset.
"""
from __future__ import annotations

import ctypes
import json
import threading
from ctypes import c_double, c_float, c_int

import pytest

import conftest

Vec3 = c_double * 3
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE, HD_CALLBACK_CONTINUE = 0, 1
HD_MAX_PRIO, HD_DEFAULT_PRIO, HD_MIN_PRIO = 65535, 32767, 0
# hdDefines.h (OpenHaptics 3.x, danepowell/openhaptics usr/include/HD/hdDefines.h)
HD_SUCCESS = 0
HD_INVALID_ENUM, HD_INVALID_OPERATION = 0x100, 0x102
HD_EXCEEDED_MAX_FORCE, HD_DEVICE_ALREADY_INITIATED = 0x201, 0x301
HD_ILLEGAL_BEGIN, HD_ILLEGAL_END, HD_FRAME_ERROR = 0x400, 0x401, 0x402
HD_CURRENT_POSITION, HD_CURRENT_JOINT_ANGLES = 0x2050, 0x2100
HD_DEVICE_MODEL_TYPE, HD_OUTPUT_DOF, HD_CALIBRATION_STYLE = 0x2501, 0x2554, 0x2555
HD_CURRENT_INKWELL_SWITCH = 0x2002
HD_NOMINAL_MAX_FORCE = 0x2603
HD_SOFTWARE_VELOCITY_LIMIT, HD_SOFTWARE_FORCE_IMPULSE_LIMIT = 0x2606, 0x2607
HD_CURRENT_FORCE, HD_CURRENT_JOINT_TORQUE = 0x2700, 0x2703
HD_FORCE_OUTPUT, HD_ONE_FRAME_LIMIT = 0x4000, 0x4004
HD_CALIBRATION_OK, HD_CALIBRATION_NEEDS_UPDATE, HD_CALIBRATION_INKWELL = 0x5000, 0x5001, 4
HD_WAIT_CHECK_STATUS = 0
QUERY_CHECK_CALIBRATION = 0x10000          # hd_standin.h HD_STANDIN_QUERY_CHECK_CALIBRATION

# the C API's prototypes and the library fixture, shared with the stand-in's behaviour tests
from test_standin_behaviour import CALLBACK, ENV_VARS, lib  # noqa: E402,F401 -- lib: a fixture


@pytest.fixture
def hd(lib, monkeypatch):
    """The library, reset before and after; no stand-in environment variable set; the servo
    watchdog off (these tests block the servo thread for nothing but are not about it)."""
    for v in ENV_VARS:
        monkeypatch.delenv(v, raising=False)
    assert lib.hdStandinReset() == 1, "a previous test left the stand-in device open"
    assert lib.hdStandinSetWatchdog(0.0, 0.1) == 1
    yield lib
    if lib.hdStandinSchedulerRunning():
        lib.hdStopScheduler()
    if lib.hdStandinIsInitialized():
        lib.hdDisableDevice(1)
    lib.hdStandinReset()


def codes(lib):
    """Pop the whole error stack: codes, most recent first."""
    out = []
    while True:
        e = lib.hdGetError()
        if e.errorCode == HD_SUCCESS:
            return out
        out.append(e.errorCode)


def init(lib):
    h = lib.hdInitDevice(b"Default Device")
    assert h != HD_INVALID_HANDLE, codes(lib)
    assert codes(lib) == []
    return h


def output(lib):
    v = Vec3()
    lib.hdStandinGetOutput(v)
    return list(v)


def last_frame(lib):
    f, t = Vec3(), Vec3()
    n = lib.hdStandinGetLastFrame(f, t)
    return n, list(f), list(t)


def getd(lib, pname, n=3):
    v = (c_double * n)()
    lib.hdGetDoublev(pname, v)
    return list(v)


def run_sync(lib, fn):
    """Run fn() once in the scheduler thread (hdScheduleSynchronous); its exception re-raised here."""
    box = {}

    @CALLBACK
    def cb(_data):
        try:
            box["value"] = fn()
        except BaseException as exc:  # pragma: no cover - reported below
            box["exc"] = exc
        return HD_CALLBACK_DONE

    lib.hdScheduleSynchronous(cb, None, HD_DEFAULT_PRIO)
    if "exc" in box:
        raise box["exc"]
    return box.get("value")


def started(lib):
    h = init(lib)
    lib.hdStartScheduler()
    assert conftest.wait_until(lambda: lib.hdStandinTicks() > 2, timeout=5.0)
    assert codes(lib) == []
    return h


# ------------------------------------------------------------------ 1. one frame per tick
def test_two_frames_in_one_synchronous_callback_is_illegal_begin(hd):
    # Ref hdBeginFrame: "Only one frame is allowed per device per scheduler tick unless
    # HD_ONE_FRAME_LIMIT is disabled"; Errors: "HD_ILLEGAL_BEGIN if a frame was already completed
    # for the current device within the current scheduler tick."
    h = started(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    n0 = last_frame(hd)[0]
    seen = []

    def two_frames():
        hd.hdBeginFrame(h)
        hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(10.0, 0.0, 0.0))
        hd.hdEndFrame(h)
        seen.append(codes(hd))                   # the first frame: fine
        hd.hdBeginFrame(h)                       # the second outermost frame of this tick
        seen.append(codes(hd))
        hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(20.0, 0.0, 0.0))
        seen.append(codes(hd))
        hd.hdEndFrame(h)
        seen.append(codes(hd))

    run_sync(hd, two_frames)
    # the rejected begin opens no frame: the set is outside a frame, the end is unmatched
    assert seen == [[], [HD_ILLEGAL_BEGIN], [HD_FRAME_ERROR], [HD_ILLEGAL_END]]
    n, _, tau = last_frame(hd)
    assert n == n0 + 1 and tau == [10.0, 0.0, 0.0]   # only the first frame was committed
    assert output(hd)[0] == pytest.approx(0.010)


def test_two_callbacks_of_one_tick_each_opening_a_frame(hd):
    h = init(hd)
    order = []

    def make(name, torque):
        @CALLBACK
        def cb(_data):
            hd.hdBeginFrame(h)
            hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(torque, 0.0, 0.0))
            hd.hdEndFrame(h)
            order.append((name, hd.hdStandinTicks()))
            return HD_CALLBACK_DONE
        return cb

    first, second = make("first", 5.0), make("second", 7.0)
    # scheduled before the start: both run in the first tick, the higher priority first
    a = hd.hdScheduleAsynchronous(first, None, HD_MAX_PRIO)
    b = hd.hdScheduleAsynchronous(second, None, HD_MIN_PRIO)
    hd.hdStartScheduler()
    assert conftest.wait_until(lambda: not hd.hdWaitForCompletion(b, HD_WAIT_CHECK_STATUS), 5.0)
    assert not hd.hdWaitForCompletion(a, HD_WAIT_CHECK_STATUS)
    assert [o[0] for o in order] == ["first", "second"] and order[0][1] == order[1][1]
    # most recent first: the unmatched end, the set outside a frame, the illegal begin
    assert codes(hd) == [HD_ILLEGAL_END, HD_FRAME_ERROR, HD_ILLEGAL_BEGIN]
    assert last_frame(hd)[2] == [5.0, 0.0, 0.0]


def test_nested_frames_and_one_frame_per_tick_are_allowed(hd):
    # Ref hdBeginFrame: "frames for the same device can be nested within a scheduler tick";
    # ProgGuide "Frames" (troubleshooting): a begin scheduled as the first operation of a tick and
    # an end as the last, with the other callbacks' frames inside.
    h = init(hd)
    ticks = {"begin": 0, "middle": 0, "end": 0}

    @CALLBACK
    def begin_cb(_data):
        hd.hdBeginFrame(h)
        ticks["begin"] += 1
        return HD_CALLBACK_CONTINUE

    @CALLBACK
    def middle_cb(_data):
        hd.hdBeginFrame(h)                       # nested in begin_cb's frame
        hd.hdBeginFrame(h)                       # and once more
        hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(3.0, 0.0, 0.0))
        hd.hdEndFrame(h)
        hd.hdEndFrame(h)
        ticks["middle"] += 1
        return HD_CALLBACK_CONTINUE

    @CALLBACK
    def end_cb(_data):
        hd.hdEndFrame(h)
        ticks["end"] += 1
        return HD_CALLBACK_CONTINUE

    handles = [hd.hdScheduleAsynchronous(begin_cb, None, HD_MAX_PRIO),
               hd.hdScheduleAsynchronous(middle_cb, None, HD_DEFAULT_PRIO),
               hd.hdScheduleAsynchronous(end_cb, None, HD_MIN_PRIO)]
    n0 = last_frame(hd)[0]
    hd.hdStartScheduler()
    assert conftest.wait_until(lambda: ticks["end"] >= 50, timeout=10.0)
    for handle in handles:
        hd.hdUnschedule(handle)
    hd.hdStopScheduler()
    assert codes(hd) == []
    assert ticks["begin"] == ticks["middle"] == ticks["end"]
    n, _, tau = last_frame(hd)
    assert n - n0 == ticks["end"] and tau == [3.0, 0.0, 0.0]   # one committed frame per tick


def test_disabling_one_frame_limit_allows_two_frames_per_tick(hd):
    # Ref Table A-10: HD_ONE_FRAME_LIMIT "Enables or disables the one frame limit check";
    # hdDefines.h: #define HD_ONE_FRAME_LIMIT 0x4004
    h = started(hd)
    assert hd.hdIsEnabled(HD_ONE_FRAME_LIMIT) == 1           # "Most are turned on by default"
    n0 = last_frame(hd)[0]

    def two_frames():
        for _ in range(2):
            hd.hdBeginFrame(h)
            hd.hdEndFrame(h)
        return codes(hd)

    hd.hdDisable(HD_ONE_FRAME_LIMIT)
    assert hd.hdIsEnabled(HD_ONE_FRAME_LIMIT) == 0
    assert run_sync(hd, two_frames) == []
    assert last_frame(hd)[0] == n0 + 2
    hd.hdEnable(HD_ONE_FRAME_LIMIT)
    assert run_sync(hd, two_frames) == [HD_ILLEGAL_END, HD_ILLEGAL_BEGIN]
    hd.hdStopScheduler()
    hd.hdDisableDevice(h)
    init(hd)
    assert hd.hdIsEnabled(HD_ONE_FRAME_LIMIT) == 1           # per session, on at hdInitDevice


def test_frames_while_the_scheduler_is_stopped_have_no_tick_limit(hd):
    # no scheduler, no scheduler tick: each frame the application makes stands alone (a choice,
    # docs/standin.md); also a synchronous callback, which then runs in the caller
    h = init(hd)
    for _ in range(3):
        hd.hdBeginFrame(h)
        hd.hdEndFrame(h)
    assert codes(hd) == []

    def two_frames():
        for _ in range(2):
            hd.hdBeginFrame(h)
            hd.hdEndFrame(h)

    run_sync(hd, two_frames)
    assert codes(hd) == []
    # and after a scheduler run has stopped
    hd.hdStartScheduler()
    run_sync(hd, lambda: (hd.hdBeginFrame(h), hd.hdEndFrame(h)))
    hd.hdStopScheduler()
    hd.hdBeginFrame(h)
    hd.hdEndFrame(h)
    assert codes(hd) == []


# ------------------------------------------------------------------ 2. frame-restricted calls
def test_setting_force_outside_a_frame_is_a_frame_error(hd):
    # Ref Table A-15 HD_FRAME_ERROR: "A function that is restricted to being called within a
    # frame was called outside of one"; ProgGuide "Haptic Frames": "Setting state outside a frame
    # typically results in an error"; ProgGuide "Frames": "Setting state for a device, outside a
    # frame for that device"
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    n0 = last_frame(hd)[0]
    hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.5, 0.0, 0.0))
    assert codes(hd) == [HD_FRAME_ERROR]
    hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(5.0, 0.0, 0.0))
    assert codes(hd) == [HD_FRAME_ERROR]
    assert last_frame(hd)[0] == n0 and output(hd) == [0.0, 0.0, 0.0]   # nothing reached the motors
    # and from a callback, outside its frame
    hd.hdStartScheduler()
    run_sync(hd, lambda: hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.5, 0.0, 0.0)))
    assert codes(hd) == [HD_FRAME_ERROR]


def test_getting_state_outside_a_frame_stays_legal(hd):
    # ProgGuide "Haptic Frames": "Getting state outside a frame typically returns the state from
    # the last frame"; "State": "HD_CURRENT_FORCE will return the force that was set in the
    # previous frame"
    h = init(hd)
    hd.hdBeginFrame(h)
    hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.25, 0.0, 0.0))
    hd.hdEndFrame(h)
    assert codes(hd) == []
    assert getd(hd, HD_CURRENT_FORCE) == [0.25, 0.0, 0.0]
    getd(hd, HD_CURRENT_POSITION)
    getd(hd, HD_CURRENT_JOINT_ANGLES)
    assert hd.hdGetString(HD_DEVICE_MODEL_TYPE) == b"Touch"
    # the limits are device properties, settable outside a frame (a reading: docs/standin.md)
    hd.hdSetDoublev(HD_SOFTWARE_VELOCITY_LIMIT, (c_double * 1)(900.0))
    assert codes(hd) == []


def test_calibration_calls_are_not_frame_restricted(hd):
    # Calibration.c: UpdateCalibrationCallback calls hdCheckCalibration and hdUpdateCalibration
    # in a scheduler callback, outside a frame
    assert hd.hdStandinSetCalibration(HD_CALIBRATION_NEEDS_UPDATE) == 1
    init(hd)
    hd.hdStartScheduler()

    def update():
        if hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_UPDATE:
            hd.hdUpdateCalibration(HD_CALIBRATION_INKWELL)
        return hd.hdCheckCalibration()

    assert run_sync(hd, update) == HD_CALIBRATION_OK
    assert codes(hd) == []


# ------------------------------------------------------------------ 3. joint torque overrides force
@pytest.mark.parametrize("torque_first", [True, False])
def test_joint_torque_overrides_force_in_the_same_frame(hd, torque_first):
    # ProgGuide "Force/Torque Control": "setting the value of HD_CURRENT_JOINT_TORQUE will
    # override the HD_CURRENT_FORCE value" -- in either order (the text gives none)
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    tau, force = Vec3(30.0, -20.0, 10.0), Vec3(0.0, 0.8, 0.0)
    hd.hdBeginFrame(h)
    if torque_first:
        hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, tau)
        hd.hdSetDoublev(HD_CURRENT_FORCE, force)
    else:
        hd.hdSetDoublev(HD_CURRENT_FORCE, force)
        hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, tau)
    assert getd(hd, HD_CURRENT_FORCE) == [0.0, 0.8, 0.0]     # "whatever value the user set"
    hd.hdEndFrame(h)
    assert codes(hd) == []
    _, f, t = last_frame(hd)
    assert f == [0.0, 0.0, 0.0] and t == [30.0, -20.0, 10.0]
    assert output(hd) == pytest.approx([0.030, -0.020, 0.010])   # N m: the joint torque alone


def test_overridden_force_is_not_checked_against_the_force_limit(hd):
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    hd.hdBeginFrame(h)
    hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.0, 0.0, 50.0))  # far above HD_NOMINAL_MAX_FORCE
    hd.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(0.0, 0.0, 0.0))
    hd.hdEndFrame(h)
    assert codes(hd) == []                                   # not sent, so not exceeded
    assert output(hd) == [0.0, 0.0, 0.0]
    # without the joint torque the same force is refused
    hd.hdBeginFrame(h)
    hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.0, 0.0, 50.0))
    hd.hdEndFrame(h)
    assert codes(hd) == [HD_EXCEEDED_MAX_FORCE]


# ------------------------------------------------------------------ 4. one error stack
def test_one_error_stack_for_the_scheduler_and_the_application(hd):
    # ProgGuide "Error Handling" (troubleshooting): "There is only one error stack, so errors that
    # occur in the scheduler thread will appear when queried by the application."
    h = started(hd)
    servo = {}

    def frame_error_in_servo_thread():
        servo["thread"] = threading.get_ident()
        hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(0.1, 0.0, 0.0))   # outside a frame

    run_sync(hd, frame_error_in_servo_thread)
    assert servo["thread"] != threading.get_ident()
    e = hd.hdGetError()
    assert (e.errorCode, e.hHD) == (HD_FRAME_ERROR, h)       # popped by the application
    assert hd.hdGetError().errorCode == HD_SUCCESS
    # an injected error, raised at a scheduler tick in the scheduler thread, reaches it too
    hd.hdStandinInjectError(HD_EXCEEDED_MAX_FORCE, 2)
    got = []
    assert conftest.wait_until(lambda: got.extend(codes(hd)) or HD_EXCEEDED_MAX_FORCE in got, 5.0)
    # the other way: an application-thread error popped from inside a callback
    hd.hdGetDoublev(0x2999, Vec3())                           # HD_INVALID_ENUM, application thread
    popped = run_sync(hd, lambda: hd.hdGetError().errorCode)
    assert popped == HD_INVALID_ENUM
    assert hd.hdGetError().errorCode == HD_SUCCESS           # it was the same stack


# ------------------------------------------------------------------ 5. one scheduler, one init
def test_second_start_scheduler_is_refused_and_the_first_keeps_running(hd):
    # Ref hdStartScheduler: "There is only one scheduler, so it needs to be started once"; no
    # error is documented for a second start: HD_INVALID_OPERATION is the stand-in's assumption
    started(hd)
    hd.hdStartScheduler()
    e = hd.hdGetError()
    assert (e.errorCode, e.hHD) == (HD_INVALID_OPERATION, HD_INVALID_HANDLE)
    assert hd.hdStandinSchedulerRunning() == 1
    t0 = hd.hdStandinTicks()
    assert conftest.wait_until(lambda: hd.hdStandinTicks() > t0 + 5, timeout=5.0)
    hd.hdStopScheduler()
    hd.hdStartScheduler()                                    # stopped: it may start again
    assert codes(hd) == [] and hd.hdStandinSchedulerRunning() == 1


def test_second_init_of_the_same_device_is_already_initiated(hd):
    # Ref hdInitDevice: "HD_DEVICE_ALREADY_INITIATED if the device was already initiated"
    init(hd)
    assert hd.hdInitDevice(b"Default Device") == HD_INVALID_HANDLE
    assert codes(hd) == [HD_DEVICE_ALREADY_INITIATED]
    assert hd.hdStandinIsInitialized() == 1


# ------------------------------------------------------------------ 6. app-thread queries
def test_state_queries_from_the_application_while_the_scheduler_runs_are_counted(hd, tmp_path):
    # ProgGuide "Haptic Device Operations": "Directly making calls to getting state ... within the
    # application is not thread safe ... These calls can be made safely in the application, but
    # only when the scheduler is not running."
    h = init(hd)
    getd(hd, HD_CURRENT_POSITION)                            # before the scheduler: safe
    hd.hdCheckCalibration()
    assert hd.hdStandinAppThreadQueries() == 0 and hd.hdStandinFirstAppThreadQuery() == 0
    hd.hdStartScheduler()

    def in_callback():
        hd.hdBeginFrame(h)
        getd(hd, HD_CURRENT_POSITION)
        hd.hdEndFrame(h)
        v = c_int()
        hd.hdGetIntegerv(HD_OUTPUT_DOF, ctypes.byref(v))
        hd.hdCheckCalibration()

    run_sync(hd, in_callback)
    assert hd.hdStandinAppThreadQueries() == 0               # the scheduler thread's own
    getd(hd, HD_CURRENT_JOINT_ANGLES)                        # the application thread, running
    assert hd.hdStandinAppThreadQueries() == 1
    assert hd.hdStandinFirstAppThreadQuery() == HD_CURRENT_JOINT_ANGLES
    f = (c_float * 1)()
    hd.hdGetFloatv(HD_NOMINAL_MAX_FORCE, f)
    assert f[0] == pytest.approx(3.3)
    v = c_int()
    hd.hdGetIntegerv(HD_CALIBRATION_STYLE, ctypes.byref(v))
    b = ctypes.c_ubyte()
    hd.hdGetBooleanv(HD_CURRENT_INKWELL_SWITCH, ctypes.byref(b))
    hd.hdGetString(HD_DEVICE_MODEL_TYPE)
    hd.hdCheckCalibration()
    assert hd.hdStandinAppThreadQueries() == 6
    assert hd.hdStandinFirstAppThreadQuery() == HD_CURRENT_JOINT_ANGLES
    # another application thread counts as well
    t = threading.Thread(target=lambda: getd(hd, HD_CURRENT_POSITION))
    t.start()
    t.join()
    assert hd.hdStandinAppThreadQueries() == 7
    assert codes(hd) == []                                   # counted, never an HD error
    path = tmp_path / "report.json"
    assert hd.hdStandinWriteReport(str(path).encode()) == 1
    rep = json.loads(path.read_text())
    assert rep["app_thread_queries"] == 7 and rep["first_app_thread_query"] == "0x2100"
    hd.hdStopScheduler()
    getd(hd, HD_CURRENT_POSITION)                            # stopped again: safe
    assert hd.hdStandinAppThreadQueries() == 7
    hd.hdDisableDevice(h)
    init(hd)                                                 # reset at hdInitDevice
    assert hd.hdStandinAppThreadQueries() == 0 and hd.hdStandinFirstAppThreadQuery() == 0


def test_app_thread_query_count_in_the_report_written_at_disable(hd, monkeypatch, tmp_path):
    path = tmp_path / "session.json"
    monkeypatch.setenv("HD_STANDIN_REPORT", str(path))
    h = init(hd)
    hd.hdStartScheduler()
    hd.hdCheckCalibration()
    getd(hd, HD_CURRENT_POSITION)
    hd.hdStopScheduler()
    hd.hdDisableDevice(h)
    rep = json.loads(path.read_text())
    assert rep["app_thread_queries"] == 2
    assert rep["first_app_thread_query"] == "0x%04x" % QUERY_CHECK_CALIBRATION
    assert hd.hdStandinReset() == 1 and hd.hdStandinAppThreadQueries() == 0
