"""The C stand-in HD library behaves like a real 3D Systems Touch where the vendor's examples,
manuals and public drivers say how (sources cited in devices/hd_standin.c): the servo watchdog,
calibration, motor temperature, force-impulse and velocity limits, servo rate jitter, units and
identification, the per-frame trace and injected bring-up failures.

Every test calls the C API through ctypes, starts from hdStandinReset() and leaves the library
reset (it holds global state shared with the other tests of the process).  Timing-dependent
checks use generous budgets; the deterministic ones step the plant with hdStandinAdvance.
"""
from __future__ import annotations

import csv
import ctypes
import json
import threading
import time
from ctypes import (CFUNCTYPE, POINTER, c_char_p, c_double, c_int, c_uint, c_ulong, c_ulonglong,
                    c_ushort, c_void_p)

import pytest

import conftest

Vec3 = c_double * 3

HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE, HD_CALLBACK_CONTINUE = 0, 1
HD_DEFAULT_PRIO = 32767
# hdDefines.h
HD_SUCCESS = 0
HD_INVALID_ENUM, HD_INVALID_VALUE, HD_INVALID_OPERATION, HD_INVALID_INPUT_TYPE = 0x100, 0x101, 0x102, 0x103
HD_WARM_MOTORS, HD_EXCEEDED_MAX_FORCE = 0x200, 0x201
HD_EXCEEDED_MAX_FORCE_IMPULSE, HD_EXCEEDED_MAX_VELOCITY = 0x202, 0x203
HD_DEVICE_FAULT, HD_COMM_ERROR, HD_COMM_CONFIG_ERROR = 0x300, 0x302, 0x303
HD_CURRENT_BUTTONS, HD_CURRENT_INKWELL_SWITCH = 0x2000, 0x2002
HD_CURRENT_POSITION, HD_CURRENT_VELOCITY = 0x2050, 0x2051
HD_CURRENT_JOINT_ANGLES, HD_CURRENT_GIMBAL_ANGLES = 0x2100, 0x2150
HD_VERSION, HD_DEVICE_MODEL_TYPE, HD_DEVICE_VENDOR, HD_DEVICE_SERIAL_NUMBER = 0x2500, 0x2501, 0x2503, 0x2504
HD_INPUT_DOF, HD_OUTPUT_DOF, HD_CALIBRATION_STYLE = 0x2553, 0x2554, 0x2555
HD_UPDATE_RATE, HD_INSTANTANEOUS_UPDATE_RATE = 0x2600, 0x2601
HD_NOMINAL_MAX_FORCE, HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2603, 0x2604
HD_MOTOR_TEMPERATURE, HD_SOFTWARE_VELOCITY_LIMIT, HD_SOFTWARE_FORCE_IMPULSE_LIMIT = 0x2605, 0x2606, 0x2607
HD_CURRENT_FORCE, HD_CURRENT_JOINT_TORQUE = 0x2700, 0x2703
HD_FORCE_OUTPUT = 0x4000
HD_CALIBRATION_OK, HD_CALIBRATION_NEEDS_UPDATE, HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5000, 0x5001, 0x5002
HD_CALIBRATION_ENCODER_RESET, HD_CALIBRATION_AUTO, HD_CALIBRATION_INKWELL = 1, 2, 4
HD_WAIT_CHECK_STATUS, HD_WAIT_INFINITE = 0, 1
WATCHDOG_INTERNAL = -3001

CALLBACK = CFUNCTYPE(c_uint, c_void_p)
ENV_VARS = ("HD_STANDIN_WATCHDOG", "HD_STANDIN_CALIBRATION", "HD_STANDIN_THERMAL", "HD_STANDIN_RATE",
            "HD_STANDIN_TRACE", "HD_STANDIN_INIT_ERROR", "HD_STANDIN_INJECT", "HD_STANDIN_REPORT")


class HDErrorInfo(ctypes.Structure):
    _fields_ = [("errorCode", c_uint), ("internalErrorCode", c_int), ("hHD", c_uint)]


PROTOS = {
    "hdInitDevice": (c_uint, [c_char_p]),
    "hdDisableDevice": (None, [c_uint]),
    "hdBeginFrame": (None, [c_uint]),
    "hdEndFrame": (None, [c_uint]),
    "hdGetError": (HDErrorInfo, []),
    "hdEnable": (None, [c_uint]),
    "hdDisable": (None, [c_uint]),
    "hdIsEnabled": (ctypes.c_ubyte, [c_uint]),
    "hdGetDoublev": (None, [c_uint, POINTER(c_double)]),
    "hdGetIntegerv": (None, [c_uint, POINTER(c_int)]),
    "hdGetBooleanv": (None, [c_uint, POINTER(ctypes.c_ubyte)]),
    "hdGetString": (c_char_p, [c_uint]),
    "hdSetDoublev": (None, [c_uint, POINTER(c_double)]),
    "hdCheckCalibration": (c_uint, []),
    "hdUpdateCalibration": (None, [c_uint]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdSetSchedulerRate": (None, [c_ulong]),
    "hdScheduleSynchronous": (None, [CALLBACK, c_void_p, c_ushort]),
    "hdScheduleAsynchronous": (c_ulong, [CALLBACK, c_void_p, c_ushort]),
    "hdUnschedule": (None, [c_ulong]),
    "hdWaitForCompletion": (ctypes.c_ubyte, [c_ulong, c_uint]),
    "hdGetSchedulerTimeStamp": (c_double, []),
    "hdStandinReset": (c_int, []),
    "hdStandinIsInitialized": (c_int, []),
    "hdStandinSchedulerRunning": (c_int, []),
    "hdStandinTicks": (c_ulonglong, []),
    "hdStandinAdvance": (c_int, [c_double]),
    "hdStandinSetJoints": (None, [POINTER(c_double)]),
    "hdStandinGetJoints": (None, [POINTER(c_double)]),
    "hdStandinSetJointVelocity": (None, [POINTER(c_double)]),
    "hdStandinGetOutput": (None, [POINTER(c_double)]),
    "hdStandinGetLastFrame": (c_ulonglong, [POINTER(c_double), POINTER(c_double)]),
    "hdStandinWriteReport": (c_int, [c_char_p]),
    "hdStandinSetWatchdog": (c_int, [c_double, c_double]),
    "hdStandinGetWatchdog": (None, [POINTER(c_double), POINTER(c_double)]),
    "hdStandinGetWatchdogState": (None, [POINTER(c_ulonglong), POINTER(c_int)]),
    "hdStandinSetCalibration": (c_int, [c_uint]),
    "hdStandinGetCalibrationOffset": (None, [POINTER(c_double)]),
    "hdStandinSetInkwell": (None, [c_int]),
    "hdStandinSetGimbal": (None, [POINTER(c_double)]),
    "hdStandinSetThermal": (c_int, [c_double, c_double, c_double]),
    "hdStandinSetMotorTemperature": (None, [POINTER(c_double)]),
    "hdStandinSetRateJitter": (c_int, [c_double, c_double, c_ulonglong]),
    "hdGetFloatv": (None, [c_uint, POINTER(ctypes.c_float)]),
    "hdStandinInjectError": (None, [c_uint, c_int]),
    "hdStandinAppThreadQueries": (c_ulonglong, []),
    "hdStandinFirstAppThreadQuery": (c_uint, []),
}


@pytest.fixture(scope="module")
def lib(standin):
    lib = ctypes.CDLL(str(standin))
    for name, (res, args) in PROTOS.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


@pytest.fixture
def hd(lib, monkeypatch):
    """The library, reset before and after; no stand-in environment variable set."""
    for v in ENV_VARS:
        monkeypatch.delenv(v, raising=False)
    assert lib.hdStandinReset() == 1, "a previous test left the stand-in device open"
    yield lib
    if lib.hdStandinSchedulerRunning():
        lib.hdStopScheduler()
    if lib.hdStandinIsInitialized():
        lib.hdDisableDevice(1)
    lib.hdStandinReset()


# ------------------------------------------------------------------ helpers
def errors(lib):
    """Pop the whole error stack: [(code, internal)], most recent first."""
    out = []
    while True:
        e = lib.hdGetError()
        if e.errorCode == HD_SUCCESS:
            return out
        out.append((e.errorCode, e.internalErrorCode))


def codes(lib):
    return [c for c, _ in errors(lib)]


def init(lib):
    h = lib.hdInitDevice(b"Default Device")
    assert h != HD_INVALID_HANDLE, errors(lib)
    assert errors(lib) == []
    return h


def frame(lib, h, torque_mNm=None, force_N=None):
    """One frame from this thread: set what is given, commit; the errors it raised."""
    lib.hdBeginFrame(h)
    if torque_mNm is not None:
        lib.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, Vec3(*torque_mNm))
    if force_N is not None:
        lib.hdSetDoublev(HD_CURRENT_FORCE, Vec3(*force_N))
    lib.hdEndFrame(h)
    return codes(lib)


def getd(lib, pname, n=3):
    v = (c_double * n)()
    lib.hdGetDoublev(pname, v)
    return list(v)


def geti(lib, pname):
    v = c_int(-12345)
    lib.hdGetIntegerv(pname, ctypes.byref(v))
    return v.value


def output(lib):
    v = Vec3()
    lib.hdStandinGetOutput(v)
    return list(v)


def wait_until(pred, timeout=5.0):
    return conftest.wait_until(pred, timeout)


def wd_state(lib):
    trips, tripped = c_ulonglong(), c_int()
    lib.hdStandinGetWatchdogState(ctypes.byref(trips), ctypes.byref(tripped))
    return trips.value, tripped.value


def report(lib, tmp_path):
    path = tmp_path / "report.json"
    assert lib.hdStandinWriteReport(str(path).encode()) == 1
    return json.loads(path.read_text())


# ------------------------------------------------------------------ 1. servo watchdog
def test_watchdog_blocked_servo_thread_cuts_forces_then_they_come_back(hd, tmp_path):
    # ErrorHandling.c SimulateTimeout: a sleep in the servo loop thread disables the hardware
    # ("it needs frequent updates to stay alive"); "Forces should stop momentarily then reappear".
    assert hd.hdStandinSetWatchdog(0.05, 0.1) == 1          # generous budget for a busy machine
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(30.0, 0.0, 0.0)) == []
    assert output(hd)[0] == pytest.approx(0.03)
    hd.hdStartScheduler()
    assert wait_until(lambda: hd.hdStandinTicks() > 20)
    assert wd_state(hd) == (0, 0)
    assert output(hd)[0] == pytest.approx(0.03)

    samples, stop = [], threading.Event()

    def poll():
        while not stop.is_set():
            samples.append(output(hd)[0])
            time.sleep(0.002)

    poller = threading.Thread(target=poll, daemon=True)

    @CALLBACK
    def block(_data):
        time.sleep(0.4)                                     # blocks the servo loop thread
        return HD_CALLBACK_DONE

    poller.start()
    hd.hdScheduleSynchronous(block, None, HD_DEFAULT_PRIO)
    try:
        assert wait_until(lambda: wd_state(hd)[0] >= 1, timeout=3.0), "the watchdog never tripped"
        # regular updates again for the recovery time: forces come back by themselves
        assert wait_until(lambda: wd_state(hd)[1] == 0 and output(hd)[0] > 0.0, timeout=5.0)
    finally:
        stop.set()
        poller.join(5.0)
    assert 0.0 in samples, "the motors were never seen off while the servo thread was blocked"
    assert output(hd)[0] == pytest.approx(0.03)
    trips, _ = wd_state(hd)
    errs = errors(hd)
    # a device fault, pushed once per trip, with the watchdog's internal code
    assert errs.count((HD_DEVICE_FAULT, WATCHDOG_INTERNAL)) == trips >= 1
    # recoverable: not latched -- the next frames commit and raise nothing
    assert frame(hd, h, torque_mNm=(20.0, 0.0, 0.0)) == []
    assert output(hd)[0] == pytest.approx(0.02)
    rep = report(hd, tmp_path)
    assert rep["watchdog_trips"] == trips and rep["fault"] is None
    assert "watchdog" in [e["what"] for e in rep["events"]]
    assert rep["event_frame"] == -1                         # only injections split the windows


def test_watchdog_needs_force_output_and_can_be_configured(hd, monkeypatch):
    @CALLBACK
    def block(_data):
        time.sleep(0.12)
        return HD_CALLBACK_DONE

    assert hd.hdStandinSetWatchdog(0.02, 0.05) == 1
    h = init(hd)
    hd.hdStartScheduler()
    hd.hdScheduleSynchronous(block, None, HD_DEFAULT_PRIO)  # force output off: no watchdog
    assert wait_until(lambda: hd.hdStandinTicks() > 5)
    assert wd_state(hd) == (0, 0) and HD_DEVICE_FAULT not in codes(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert hd.hdStandinSetWatchdog(0.0, 0.05) == 1           # budget 0: off
    hd.hdScheduleSynchronous(block, None, HD_DEFAULT_PRIO)
    assert wd_state(hd) == (0, 0) and HD_DEVICE_FAULT not in codes(hd)
    hd.hdStopScheduler()
    hd.hdDisableDevice(h)

    budget, recover = c_double(), c_double()
    hd.hdStandinGetWatchdog(ctypes.byref(budget), ctypes.byref(recover))
    assert (budget.value, recover.value) == (0.0, 0.05)
    for bad in ((-1.0, 0.1), (0.01, -1.0), (11.0, 0.1), (float("nan"), 0.1)):
        assert hd.hdStandinSetWatchdog(*bad) == 0
    monkeypatch.setenv("HD_STANDIN_WATCHDOG", "25,150")
    h = init(hd)
    hd.hdStandinGetWatchdog(ctypes.byref(budget), ctypes.byref(recover))
    assert (budget.value, recover.value) == pytest.approx((0.025, 0.15))
    hd.hdDisableDevice(h)
    monkeypatch.setenv("HD_STANDIN_WATCHDOG", "off")
    h = init(hd)
    hd.hdStandinGetWatchdog(ctypes.byref(budget), None)
    assert budget.value == 0.0
    hd.hdDisableDevice(h)
    monkeypatch.setenv("HD_STANDIN_WATCHDOG", "10ms")
    assert hd.hdInitDevice(b"Default Device") == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_INVALID_VALUE, -2)]


def test_watchdog_defaults(hd):
    budget, recover = c_double(), c_double()
    hd.hdStandinGetWatchdog(ctypes.byref(budget), ctypes.byref(recover))
    assert (budget.value, recover.value) == (0.010, 0.100)


# ------------------------------------------------------------------ 2. calibration
def test_calibration_inkwell_two_stages(hd):
    # Calibration.c / OpenHaptics_Ref: the Touch (PHANToM Omni) is calibrated in its inkwell;
    # manual input -> (stylus in the inkwell, scheduler running) -> needs update -> update -> ok
    assert hd.hdStandinSetCalibration(HD_CALIBRATION_NEEDS_MANUAL_INPUT) == 1
    q = Vec3(0.1, 0.8, 0.3)
    hd.hdStandinSetJoints(q)
    h = init(hd)
    assert geti(hd, HD_CALIBRATION_STYLE) == HD_CALIBRATION_INKWELL
    assert hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_MANUAL_INPUT
    off = Vec3()
    hd.hdStandinGetCalibrationOffset(off)
    assert any(abs(o) > 0.01 for o in off)
    # an uncalibrated device reports wrong joint angles: the documented offset
    assert getd(hd, HD_CURRENT_JOINT_ANGLES) == pytest.approx([q[j] + off[j] for j in range(3)])
    hd.hdUpdateCalibration(HD_CALIBRATION_INKWELL)          # no calibration data yet: no effect
    assert hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_MANUAL_INPUT and errors(hd) == []
    assert geti(hd, HD_CURRENT_INKWELL_SWITCH) == 0
    hd.hdStandinSetInkwell(1)
    assert geti(hd, HD_CURRENT_INKWELL_SWITCH) == 1
    b = ctypes.c_ubyte(7)
    hd.hdGetBooleanv(HD_CURRENT_INKWELL_SWITCH, ctypes.byref(b))
    assert b.value == 1
    assert hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_MANUAL_INPUT   # the servo loop finds it
    hd.hdStartScheduler()
    assert wait_until(lambda: hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_UPDATE)
    hd.hdStopScheduler()
    hd.hdStandinSetInkwell(0)
    hd.hdStandinSetJoints(q)
    # a style the Touch does not support: HD_DEVICE_FAULT ("could not be performed"), no change
    hd.hdUpdateCalibration(HD_CALIBRATION_AUTO)
    assert errors(hd) == [(HD_DEVICE_FAULT, -HD_CALIBRATION_AUTO)]
    assert hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_UPDATE
    hd.hdUpdateCalibration(HD_CALIBRATION_INKWELL)
    assert errors(hd) == [] and hd.hdCheckCalibration() == HD_CALIBRATION_OK
    assert getd(hd, HD_CURRENT_JOINT_ANGLES) == pytest.approx(list(q))
    # the unsupported-style fault was not latched: frames commit normally
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == []
    assert output(hd)[0] == pytest.approx(0.01)
    # calibration persists from session to session
    hd.hdDisableDevice(h)
    init(hd)
    assert hd.hdCheckCalibration() == HD_CALIBRATION_OK


def test_calibration_from_the_environment(hd, monkeypatch):
    assert hd.hdStandinSetCalibration(0x1234) == 0
    monkeypatch.setenv("HD_STANDIN_CALIBRATION", "needs_update")
    h = init(hd)
    assert hd.hdCheckCalibration() == HD_CALIBRATION_NEEDS_UPDATE
    q = Vec3()
    hd.hdStandinGetJoints(q)
    assert getd(hd, HD_CURRENT_JOINT_ANGLES) != pytest.approx(list(q))
    hd.hdUpdateCalibration(HD_CALIBRATION_INKWELL)
    assert hd.hdCheckCalibration() == HD_CALIBRATION_OK
    assert getd(hd, HD_CURRENT_JOINT_ANGLES) == pytest.approx(list(q))
    hd.hdDisableDevice(h)
    monkeypatch.setenv("HD_STANDIN_CALIBRATION", "calibrated")
    assert hd.hdInitDevice(None) == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_INVALID_VALUE, -2)]


# ------------------------------------------------------------------ 3. warm motors
def test_warm_motors_cut_output_every_frame_until_cool(hd, tmp_path):
    # PreventWarmMotors.c: temperatures normalized room (0) .. overheat (1); ErrorHandling.c
    # relies on HD_WARM_MOTORS being reported for as long as the motors are warm
    assert hd.hdStandinSetThermal(0.2, 0.5, 0.5) == 1       # fast, for the test
    q = Vec3(0.0, 0.6, 0.2)
    hd.hdStandinSetJoints(q)
    h = init(hd)
    assert geti(hd, HD_OUTPUT_DOF) == 3
    hd.hdEnable(HD_FORCE_OUTPUT)
    tau = (0.0, 400.0, 0.0)                                 # 3.4 x the continuous torque, shoulder
    temps, warm_at = [], None
    for k in range(200):
        hd.hdStandinSetJoints(q)                            # the user holds the stylus still
        errs = frame(hd, h, torque_mNm=tau)
        if HD_WARM_MOTORS in errs:
            warm_at = k
            break
        assert errs == []
        assert output(hd)[1] == pytest.approx(0.4)
        assert hd.hdStandinAdvance(0.01) == 1
        temps.append(getd(hd, HD_MOTOR_TEMPERATURE))
    assert warm_at is not None, "the motors never became warm"
    # heating while loaded (the last step became warm part-way, then cooled)...
    assert all(b[1] >= a[1] for a, b in zip(temps[:-1], temps[1:-1]))
    assert temps[-1][1] > 0.9
    assert all(t[0] == 0.0 and t[2] == 0.0 for t in temps)        # ...only the loaded motor
    assert all(0.0 <= x <= 1.0 for t in temps for x in t)
    assert output(hd) == [0.0, 0.0, 0.0]                   # warm: the motors output nothing
    # reported every frame while warm, even with force output off; output stays zero
    warm_frames = 1
    while True:
        hd.hdStandinSetJoints(q)
        assert hd.hdStandinAdvance(0.01) == 1
        errs = frame(hd, h, torque_mNm=tau)
        if HD_WARM_MOTORS not in errs:
            break
        warm_frames += 1
        assert output(hd) == [0.0, 0.0, 0.0]
        assert warm_frames < 500, "the motors never cooled"
        if warm_frames == 3:
            hd.hdDisable(HD_FORCE_OUTPUT)
            assert HD_WARM_MOTORS in frame(hd, h, torque_mNm=tau)
            warm_frames += 1
            hd.hdEnable(HD_FORCE_OUTPUT)
    assert max(getd(hd, HD_MOTOR_TEMPERATURE)) < 0.5       # cleared below the threshold
    assert output(hd)[1] == pytest.approx(0.4)             # forces back
    rep = report(hd, tmp_path)
    assert rep["warm_episodes"] == 1 and rep["warm_frames"] == warm_frames
    assert "HD_WARM_MOTORS" in [e["what"] for e in rep["events"]]


def test_motor_temperature_stays_at_room_below_the_continuous_force(hd):
    # heating only above the continuous rating (a real Touch read ~1e-10 after 12 s at 0.5 N)
    cont = None
    h = init(hd)
    cont = getd(hd, HD_NOMINAL_MAX_CONTINUOUS_FORCE, 1)[0]
    assert cont == pytest.approx(0.88)
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(0.0, 0.9 * cont * 135.0, 0.0)) == []
    for _ in range(3):
        hd.hdStandinSetJoints(Vec3(0.0, 0.6, 0.2))
        assert hd.hdStandinAdvance(10.0) == 1
    assert getd(hd, HD_MOTOR_TEMPERATURE) == [0.0, 0.0, 0.0]
    # a start warm -> HD_WARM_MOTORS at the next frame
    hd.hdStandinSetMotorTemperature(Vec3(1.0, 0.0, 0.0))
    assert HD_WARM_MOTORS in frame(hd, h)
    assert hd.hdStandinSetThermal(0.0, 1.0, 0.5) == 0 and hd.hdStandinSetThermal(1.0, 1.0, 1.0) == 0


def test_thermal_constants_from_the_environment(hd, monkeypatch, tmp_path):
    monkeypatch.setenv("HD_STANDIN_THERMAL", "0.1,0.2,0.3")
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    hd.hdStandinSetJoints(Vec3(0.0, 0.6, 0.2))
    assert frame(hd, h, torque_mNm=(0.0, 440.0, 0.0)) == []
    hd.hdStandinSetJoints(Vec3(0.0, 0.6, 0.2))
    assert hd.hdStandinAdvance(0.2) == 1                    # t_peak 0.1 s: warm by now
    assert HD_WARM_MOTORS in frame(hd, h)
    hd.hdDisableDevice(h)
    monkeypatch.setenv("HD_STANDIN_THERMAL", "0.1")
    assert hd.hdInitDevice(None) == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_INVALID_VALUE, -2)]


# ------------------------------------------------------------------ 4. force impulse, velocity
def test_force_impulse_limit(hd, tmp_path):
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert getd(hd, HD_SOFTWARE_FORCE_IMPULSE_LIMIT, 1) == [4.0]
    assert hd.hdIsEnabled(HD_SOFTWARE_FORCE_IMPULSE_LIMIT) == 1
    assert frame(hd, h, force_N=(0.0, 3.0, 0.0)) == []       # 3 N in one frame: below 4 N/ms
    hd.hdSetDoublev(HD_SOFTWARE_FORCE_IMPULSE_LIMIT, (c_double * 1)(1.0))
    assert errors(hd) == [] and getd(hd, HD_SOFTWARE_FORCE_IMPULSE_LIMIT, 1) == [1.0]
    # a 2 N change in one frame: the impulse error, and that frame outputs zero
    assert frame(hd, h, force_N=(0.0, 1.0, 0.0)) == [HD_EXCEEDED_MAX_FORCE_IMPULSE]
    f, t = Vec3(), Vec3()
    hd.hdStandinGetLastFrame(f, t)
    assert list(f) == [0.0, 0.0, 0.0] and output(hd) == [0.0, 0.0, 0.0]
    assert frame(hd, h, force_N=(0.0, 1.0, 0.0)) == []       # same request again: accepted
    assert output(hd) != [0.0, 0.0, 0.0]
    assert frame(hd, h, force_N=(0.0, 1.5, 0.0)) == []       # 0.5 N/ms: fine
    # joint torques count through the 0.135 m arm: 200 mN m -> 1.48 N
    assert frame(hd, h, force_N=(0.0, 1.5, 0.0), torque_mNm=(200.0, 0.0, 0.0)) == \
        [HD_EXCEEDED_MAX_FORCE_IMPULSE]
    hd.hdDisable(HD_SOFTWARE_FORCE_IMPULSE_LIMIT)
    assert frame(hd, h, torque_mNm=(-200.0, 0.0, 0.0)) == []
    assert output(hd)[0] == pytest.approx(-0.2)
    hd.hdSetDoublev(HD_SOFTWARE_FORCE_IMPULSE_LIMIT, (c_double * 1)(-1.0))
    assert errors(hd) == [(HD_INVALID_VALUE, 0)]
    assert report(hd, tmp_path)["impulse_errors"] == 2
    hd.hdDisableDevice(h)
    init(hd)                                                # limits are per session
    assert getd(hd, HD_SOFTWARE_FORCE_IMPULSE_LIMIT, 1) == [4.0]
    assert hd.hdIsEnabled(HD_SOFTWARE_FORCE_IMPULSE_LIMIT) == 1


def test_normal_control_does_not_trip_the_limits(hd):
    # our controllers: at most ~0.35 N m / 1 N, changing by at most ~0.05 N m per ms
    h = init(hd)
    hd.hdEnable(HD_FORCE_OUTPUT)
    for k in range(8):
        hd.hdStandinSetJoints(Vec3(0.0, 0.6, 0.2))
        tau = min(50.0 * k, 350.0)
        assert frame(hd, h, torque_mNm=(tau, -tau, tau)) == []
    for k in range(8):
        tau = 350.0 - 50.0 * k
        assert frame(hd, h, torque_mNm=(tau, -tau, tau), force_N=(1.0 - 0.125 * k, 0.0, 0.0)) == []


def test_velocity_limit(hd):
    # SimulateKick: "The HDAPI should detect the kick using either its velocity or force impulse
    # detection"; HD_SOFTWARE_VELOCITY_LIMIT is in mm/s at the tip
    h = init(hd)
    assert getd(hd, HD_SOFTWARE_VELOCITY_LIMIT, 1) == [1200.0]
    hd.hdStandinSetJoints(Vec3(0.0, 0.6, 0.2))
    hd.hdStandinSetJointVelocity(Vec3(12.0, 0.0, 0.0))      # waist 12 rad/s: ~1.66 m/s at the tip
    speed = sum(v * v for v in getd(hd, HD_CURRENT_VELOCITY)) ** 0.5
    assert 1300.0 < speed < 2500.0
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == []  # force output off: not checked
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == [HD_EXCEEDED_MAX_VELOCITY]
    assert output(hd) == [0.0, 0.0, 0.0]
    hd.hdSetDoublev(HD_SOFTWARE_VELOCITY_LIMIT, (c_double * 1)(speed * 1.1))
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == []
    assert output(hd)[0] == pytest.approx(0.01)
    hd.hdSetDoublev(HD_SOFTWARE_VELOCITY_LIMIT, (c_double * 1)(1000.0))
    hd.hdDisable(HD_SOFTWARE_VELOCITY_LIMIT)
    assert hd.hdIsEnabled(HD_SOFTWARE_VELOCITY_LIMIT) == 0
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == []
    hd.hdEnable(HD_SOFTWARE_VELOCITY_LIMIT)
    hd.hdStandinSetJointVelocity(Vec3(0.5, 0.0, 0.0))
    assert frame(hd, h, torque_mNm=(10.0, 0.0, 0.0)) == []


# ------------------------------------------------------------------ 5. servo rate
def test_update_rates_before_the_scheduler_are_nominal(hd):
    init(hd)
    assert geti(hd, HD_UPDATE_RATE) == 1000 and getd(hd, HD_UPDATE_RATE, 1) == [1000.0]
    assert geti(hd, HD_INSTANTANEOUS_UPDATE_RATE) == 1000
    hd.hdSetSchedulerRate(500)
    assert getd(hd, HD_INSTANTANEOUS_UPDATE_RATE, 1) == [500.0]
    assert hd.hdStandinSetRateJitter(1000.0, 700.0, 1) == 0
    assert hd.hdStandinSetRateJitter(0.5, 700.0, 1) == 0
    assert hd.hdStandinSetRateJitter(700.0, 1000.0, 1) == 1
    assert hd.hdStandinSetRateJitter(0.0, 0.0, 0) == 1


def test_rate_jitter_spreads_the_measured_rate(hd):
    # "hdrate varies with time 700-900" (a public Touch driver)
    assert hd.hdStandinSetRateJitter(700.0, 1000.0, 12345) == 1
    init(hd)
    rates = []

    @CALLBACK
    def sample(_data):
        v = c_double()
        hd.hdGetDoublev(HD_INSTANTANEOUS_UPDATE_RATE, ctypes.byref(v))
        rates.append(v.value)
        return HD_CALLBACK_CONTINUE if len(rates) < 400 else HD_CALLBACK_DONE

    handle = hd.hdScheduleAsynchronous(sample, None, HD_DEFAULT_PRIO)
    hd.hdStartScheduler()
    assert wait_until(lambda: not hd.hdWaitForCompletion(handle, HD_WAIT_CHECK_STATUS), timeout=20.0)
    hd.hdStopScheduler()
    r = sorted(rates[1:])
    assert len(r) >= 300
    # with a fixed 1 kHz nearly every tick measures close to 1000 Hz; drawn periods of
    # 1.0..1.43 ms put most of them well below (a busy machine only lowers them further)
    assert sum(x < 960.0 for x in r) > 0.5 * len(r)
    assert r[len(r) // 2] > 300.0
    assert getd(hd, HD_UPDATE_RATE, 1)[0] < 1000.0


def test_rate_jitter_from_the_environment(hd, monkeypatch, tmp_path):
    monkeypatch.setenv("HD_STANDIN_RATE", "700-1000:7")
    init(hd)
    assert report(hd, tmp_path)["rate_jitter_hz"] == [700.0, 1000.0]
    hd.hdDisableDevice(1)
    monkeypatch.setenv("HD_STANDIN_RATE", "off")
    init(hd)
    assert report(hd, tmp_path)["rate_jitter_hz"] is None
    hd.hdDisableDevice(1)
    for bad in ("1000-700", "700", "700-1000:x", "0-1000"):
        monkeypatch.setenv("HD_STANDIN_RATE", bad)
        assert hd.hdInitDevice(None) == HD_INVALID_HANDLE, bad
        assert errors(hd) == [(HD_INVALID_VALUE, -2)]


# ------------------------------------------------------------------ 6. units, identification
def test_scheduler_timestamp_and_wait_for_completion(hd):
    init(hd)
    stamps, count = [], [0]

    @CALLBACK
    def timed(_data):
        a = hd.hdGetSchedulerTimeStamp()
        time.sleep(0.003)
        stamps.append((a, hd.hdGetSchedulerTimeStamp()))
        return HD_CALLBACK_DONE

    @CALLBACK
    def twenty(_data):
        count[0] += 1
        return HD_CALLBACK_CONTINUE if count[0] < 20 else HD_CALLBACK_DONE

    handle = hd.hdScheduleAsynchronous(twenty, None, HD_DEFAULT_PRIO)
    assert hd.hdWaitForCompletion(handle, HD_WAIT_CHECK_STATUS) == 1   # scheduled
    assert hd.hdWaitForCompletion(handle, HD_WAIT_INFINITE) == 0       # scheduler stopped: no wait
    hd.hdStartScheduler()
    assert hd.hdWaitForCompletion(handle, HD_WAIT_INFINITE) == 1
    assert count[0] == 20
    assert hd.hdWaitForCompletion(handle, HD_WAIT_CHECK_STATUS) == 0   # it returned DONE
    hd.hdScheduleSynchronous(timed, None, HD_DEFAULT_PRIO)
    (a, b), = stamps
    assert 0.0 <= a < 0.5 and b - a >= 0.0025                          # seconds since the tick began
    hd.hdWaitForCompletion(handle, 7)
    assert errors(hd) == [(HD_INVALID_VALUE, 0)]


def test_identification_units_and_types(hd):
    h = init(hd)
    assert hd.hdGetString(HD_DEVICE_MODEL_TYPE) == b"Touch"
    assert hd.hdGetString(HD_DEVICE_SERIAL_NUMBER)
    assert hd.hdGetString(HD_VERSION) == b"3.00.66"
    assert hd.hdGetString(HD_DEVICE_VENDOR)
    assert errors(hd) == []
    assert hd.hdGetString(0x2999) == b"" and errors(hd) == [(HD_INVALID_ENUM, 0)]
    assert getd(hd, HD_NOMINAL_MAX_CONTINUOUS_FORCE, 1) == [pytest.approx(0.88)]
    assert getd(hd, HD_NOMINAL_MAX_FORCE, 1) == [pytest.approx(3.3)]
    assert getd(hd, HD_CURRENT_GIMBAL_ANGLES) == [0.0, 0.0, 0.0]
    hd.hdStandinSetGimbal(Vec3(0.1, -0.2, 0.3))
    assert getd(hd, HD_CURRENT_GIMBAL_ANGLES) == [0.1, -0.2, 0.3]
    assert (geti(hd, HD_INPUT_DOF), geti(hd, HD_OUTPUT_DOF), geti(hd, HD_CURRENT_BUTTONS)) == (6, 3, 0)
    # the documented types: a double parameter read as an integer, and vice versa
    geti(hd, HD_CURRENT_POSITION)
    getd(hd, HD_CALIBRATION_STYLE, 1)
    geti(hd, 0x2998)
    assert errors(hd) == [(HD_INVALID_ENUM, 0), (HD_INVALID_INPUT_TYPE, 0), (HD_INVALID_INPUT_TYPE, 0)]
    # joint torques are in mN m
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(100.0, -50.0, 25.0)) == []
    assert output(hd) == pytest.approx([0.1, -0.05, 0.025])


# ------------------------------------------------------------------ 7. per-frame trace
def test_trace_csv_has_every_frame_requested_and_applied(hd, monkeypatch, tmp_path):
    path = tmp_path / "trace.csv"
    monkeypatch.setenv("HD_STANDIN_TRACE", str(path))
    h = init(hd)
    hd.hdSetDoublev(HD_SOFTWARE_FORCE_IMPULSE_LIMIT, (c_double * 1)(100.0))  # not tested here
    assert frame(hd, h, torque_mNm=(50.0, 0.0, 0.0)) == []      # force output off: applied 0
    hd.hdEnable(HD_FORCE_OUTPUT)
    assert frame(hd, h, torque_mNm=(50.0, 0.0, 0.0)) == []
    assert frame(hd, h, force_N=(0.0, 9.0, 0.0)) == [HD_EXCEEDED_MAX_FORCE]   # zeroed
    assert frame(hd, h, force_N=(0.0, 0.5, 0.0), torque_mNm=(0.0, 20.0, 0.0)) == []
    hd.hdStandinSetMotorTemperature(Vec3(0.0, 0.0, 1.0))            # warm: zeroed
    assert HD_WARM_MOTORS in frame(hd, h, torque_mNm=(0.0, 20.0, 0.0))
    hd.hdDisableDevice(h)
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t_s", "frame", "req_tau1_mNm", "req_tau2_mNm", "req_tau3_mNm",
                             "req_f1_N", "req_f2_N", "req_f3_N",
                             "applied_tau1_Nm", "applied_tau2_Nm", "applied_tau3_Nm"]
    assert [int(r["frame"]) for r in rows] == [1, 2, 3, 4, 5]
    t = [float(r["t_s"]) for r in rows]
    assert all(b >= a for a, b in zip(t, t[1:])) and t[0] > 0.0
    applied = [[float(r[f"applied_tau{j}_Nm"]) for j in (1, 2, 3)] for r in rows]
    assert [float(r["req_tau1_mNm"]) for r in rows] == [50.0, 50.0, 0.0, 0.0, 0.0]
    assert float(rows[2]["req_f2_N"]) == 9.0                     # the request, before zeroing
    assert applied[0] == [0.0, 0.0, 0.0]
    assert applied[1] == pytest.approx([0.05, 0.0, 0.0])
    assert applied[2] == [0.0, 0.0, 0.0]
    assert applied[3] != [0.0, 0.0, 0.0]
    assert applied[4] == [0.0, 0.0, 0.0]
    assert not list(tmp_path.glob("trace.csv.tmp*"))


# ------------------------------------------------------------------ 8. setup failures
def test_init_error_from_the_environment(hd, monkeypatch):
    monkeypatch.setenv("HD_STANDIN_INIT_ERROR", "HD_COMM_ERROR:-42")
    assert hd.hdInitDevice(b"Default Device") == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_COMM_ERROR, -42)]
    assert hd.hdStandinIsInitialized() == 0
    monkeypatch.setenv("HD_STANDIN_INIT_ERROR", "0x0303")
    assert hd.hdInitDevice(None) == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_COMM_CONFIG_ERROR, -1)]
    monkeypatch.setenv("HD_STANDIN_INIT_ERROR", "device_fault")
    assert hd.hdInitDevice(None) == HD_INVALID_HANDLE
    assert errors(hd) == [(HD_DEVICE_FAULT, -1)]
    for bad in ("HD_NO_SUCH_ERROR", "nan", "0x0302:abc", "0x0302:"):
        monkeypatch.setenv("HD_STANDIN_INIT_ERROR", bad)
        assert hd.hdInitDevice(None) == HD_INVALID_HANDLE, bad
        assert errors(hd) == [(HD_INVALID_VALUE, -2)], bad
    monkeypatch.delenv("HD_STANDIN_INIT_ERROR")
    init(hd)
