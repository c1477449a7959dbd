"""Behavioural tests of the device layer (devices/): SimDevice with a fake
clock, TouchDevice through ctypes against the C stand-in HD library."""

from __future__ import annotations

import ctypes
import gc
import math
import time
import tracemalloc
from ctypes import c_double, c_int, c_uint, c_ulonglong

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices import (
    DEV_LIBRARY_INVALID,
    DEV_LIBRARY_NOT_FOUND,
    DEV_NONFINITE_STATE,
    DEV_NOT_STARTED,
    DEV_PLANT_EXCEPTION,
    HD_COMM_ERROR,
    HD_DEVICE_FAULT,
    HD_ERROR_NAMES,
    HD_EXCEEDED_MAX_FORCE,
    HD_INVALID_VALUE,
    JOINT_TORQUE_HD_PER_NM,
    TOUCH_JOINT_QUANTUM_RAD,
    DeviceError,
    SimDevice,
    TouchDevice,
    build_standin,
)
from devices.base import DEV_STALLED, HD_DEVICE_ALREADY_INITIATED, Clamp, error_name
from conftest import wait_until
from devices.touchspec import TOUCH_EXAMPLE_TORQUE_CLAMP_NM
from devices.touch import HDErrorInfo, load_hd_library
from elsync_rt.models import touch3

# ============================================================== fixtures

Vec3 = c_double * 3


@pytest.fixture(scope="session")
def standin_path(tmp_path_factory):
    """Build the stand-in libHD with gcc once per session (tmp dir)."""
    return build_standin(tmp_path_factory.mktemp("hd_standin"))


@pytest.fixture(scope="session")
def standin_lib(standin_path):
    """The stand-in's test controls (same dlopen handle as the driver's)."""
    lib = ctypes.CDLL(str(standin_path))
    protos = {
        "hdStandinInjectError": (None, [c_uint, c_int]),
        "hdStandinSetJoints": (None, [ctypes.POINTER(c_double)]),
        "hdStandinGetJoints": (None, [ctypes.POINTER(c_double)]),
        "hdStandinGetOutput": (None, [ctypes.POINTER(c_double)]),
        "hdStandinGetLastFrame": (c_ulonglong, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
        "hdStandinSetBadName": (None, [ctypes.c_char_p, c_uint]),
        "hdStandinSetParams": (None, [ctypes.POINTER(c_double), ctypes.POINTER(c_double),
                                      c_double, c_double]),
        "hdStandinSetModel": (c_int, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
        "hdStandinGetModel": (None, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
        "hdStandinGetOutputState": (None, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
        "hdStandinAdvance": (c_int, [c_double]),
        "hdStandinSetMaxForce": (None, [c_double, c_double]),
        "hdStandinTicks": (c_ulonglong, []),
        "hdStandinSchedulerRunning": (c_int, []),
        "hdStandinIsInitialized": (c_int, []),
        "hdStandinReset": (c_int, []),
        "hdStandinAppThreadQueries": (c_ulonglong, []),
        "hdStandinFirstAppThreadQuery": (c_uint, []),
    }
    for name, (res, args) in protos.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


class Standin:
    """Convenience wrapper over the stand-in controls."""

    def __init__(self, lib, path):
        self.lib, self.path = lib, str(path)

    def set_joints(self, q):
        self.lib.hdStandinSetJoints(Vec3(*q))

    def joints(self):
        v = Vec3()
        self.lib.hdStandinGetJoints(v)
        return np.array(v[:])

    def output(self):
        v = Vec3()
        self.lib.hdStandinGetOutput(v)
        return np.array(v[:])

    def last_frame(self):
        f, t = Vec3(), Vec3()
        n = self.lib.hdStandinGetLastFrame(f, t)
        return np.array(f[:]), np.array(t[:]), int(n)

    def output_state(self):
        """(joint angles the held motor torque was computed at, that torque),
        read atomically."""
        q, t = Vec3(), Vec3()
        self.lib.hdStandinGetOutputState(q, t)
        return np.array(q[:]), np.array(t[:])

    def model(self):
        th, geo = (c_double * 9)(), (c_double * 4)()
        self.lib.hdStandinGetModel(th, geo)
        return np.array(th[:]), np.array(geo[:])

    def set_model(self, th=None, geo=None):
        return self.lib.hdStandinSetModel(None if th is None else (c_double * 9)(*th),
                                          None if geo is None else (c_double * 4)(*geo))

    def no_gravity(self, friction=None):
        self.lib.hdStandinSetParams(None, None if friction is None else Vec3(*friction),
                                    0.0, 0.0)

    def inject(self, code, after_ticks=5):
        self.lib.hdStandinInjectError(code, after_ticks)


@pytest.fixture
def standin(standin_lib, standin_path):
    """Fresh stand-in state for each test; every device made with
    ``standin.touch(...)`` is stopped afterwards."""
    assert standin_lib.hdStandinReset() == 1, "a previous test left the device open"
    s = Standin(standin_lib, standin_path)
    made = []

    def touch(**kw):
        # a loaded test machine (a VM's vCPU held by its host) can hold even a real-time servo thread past the
        # driver's 5 ms stall timeout: a test about stalls says its own
        kw.setdefault("stall_timeout_s", 0.1)
        d = TouchDevice(library_path=s.path, **kw)
        made.append(d)
        return d

    s.touch = touch
    yield s
    for d in made:
        d.stop()
    assert not standin_lib.hdStandinSchedulerRunning()
    assert not standin_lib.hdStandinIsInitialized()
    # the driver queries no device state from the application thread while the scheduler runs (the vendor: safe
    # "only when the scheduler is not running"); a test that does so on purpose resets the count
    if made:
        assert standin_lib.hdStandinAppThreadQueries() == 0, hex(standin_lib.hdStandinFirstAppThreadQuery())


GEO = np.array(touch3.DEFAULT_GEOMETRY)
TH = np.array(touch3.DEFAULT_PARAMS)


def touch_fk(q):
    """The stand-in's FK: touch3's, default geometry (m)."""
    return touch3.fk(np.asarray(q, dtype=float), GEO)


def touch_jacobian(q):
    return touch3.jacobian(np.asarray(q, dtype=float), GEO)


# ======================================================= base / tables

def test_error_table_and_names():
    assert HD_ERROR_NAMES[0x0302] == "HD_COMM_ERROR"
    assert HD_ERROR_NAMES[0x0300] == "HD_DEVICE_FAULT"
    assert HD_ERROR_NAMES[0x0201] == "HD_EXCEEDED_MAX_FORCE"
    assert HD_ERROR_NAMES[0x0600] == "HD_INVALID_LICENSE"
    assert len(HD_ERROR_NAMES) == 22
    assert error_name(DEV_NOT_STARTED) == "DEV_NOT_STARTED"
    assert error_name(0x7777).startswith("UNKNOWN_ERROR")
    e = DeviceError(HD_COMM_ERROR, "boom", text="cable")
    assert (e.code, e.name) == (0x302, "HD_COMM_ERROR")
    assert "HD_COMM_ERROR" in str(e) and "cable" in str(e) and "boom" in str(e)


def test_hderrorinfo_is_12_bytes():
    assert ctypes.sizeof(HDErrorInfo) == 12


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
       st.lists(st.floats(1e-3, 10.0), min_size=3, max_size=3))
def test_clamp_property(cmd, lim):
    cmd, lim = np.array(cmd), np.array(lim)
    out = np.zeros(3)
    r = Clamp(3).apply(cmd, lim, out)
    assert np.all(np.abs(out) <= lim)
    inside = np.abs(cmd) <= lim
    assert np.array_equal(out[inside], cmd[inside])
    assert np.array_equal(np.sign(out[~inside]), np.sign(cmd[~inside]))
    assert r == (0 if inside.all() else 1)


# ============================================================ SimDevice

I_SIM = np.array([2e-3, 1e-3])
B_SIM = np.array([1e-2, 5e-3])
G_SIM = np.array([0.0, 0.05])


def sim_dyn(q, qd, tau):
    """2-DOF damped double integrator plus gravity on joint 2."""
    return (tau - B_SIM * qd - G_SIM * np.cos(q)) / I_SIM


def sim_dyn_scalar(q, qd, tau):
    return [(tau[i] - B_SIM[i] * qd[i] - G_SIM[i] * math.cos(q[i])) / I_SIM[i] for i in range(2)]


def heun_reference(q, qd, tau, dt, nsub, dyn=sim_dyn_scalar):
    """Independent plain-float Heun (trapezoidal) integrator."""
    q, qd = list(q), list(qd)
    h = dt / nsub
    for _ in range(nsub):
        k1 = dyn(q, qd, tau)
        qp = [q[i] + h * qd[i] for i in range(len(q))]
        qdp = [qd[i] + h * k1[i] for i in range(len(q))]
        k2 = dyn(qp, qdp, tau)
        q = [q[i] + 0.5 * h * (qd[i] + qdp[i]) for i in range(len(q))]
        qd = [qd[i] + 0.5 * h * (k1[i] + k2[i]) for i in range(len(q))]
    return np.array(q), np.array(qd)


def rk4_fine(q, qd, tau, T, n=20000):
    y = np.concatenate([q, qd]).astype(float)
    h = T / n

    def f(y):
        return np.concatenate([y[2:], sim_dyn(y[:2], y[2:], tau)])
    for _ in range(n):
        k1 = f(y); k2 = f(y + h / 2 * k1); k3 = f(y + h / 2 * k2); k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y[:2], y[2:]


DT = 2.0 ** -10      # ~0.98 ms, exactly representable: fake-clock steps add up exactly


class FakeClock:
    def __init__(self, t=64.0):
        self.t = t

    def __call__(self):
        return self.t


def make_sim(clock, **kw):
    kw.setdefault("limits", [0.5, 0.5])
    kw.setdefault("quantum_rad", None)
    return SimDevice(sim_dyn, [0.1, 0.4], clock=clock, **kw)


def test_sim_not_started_and_lifecycle():
    clk = FakeClock()
    d = make_sim(clk)
    out = np.zeros(2)
    assert d.read(out) == DEV_NOT_STARTED
    assert d.write(np.zeros(2)) == DEV_NOT_STARTED
    d.start()
    assert d.read(out) == 0
    np.testing.assert_allclose(out, [0.1, 0.4])
    assert d.write(np.array([0.1, 0.1])) == 0
    d.stop()
    d.stop()                                   # idempotent
    assert np.all(d.command == 0)
    assert d.read(out) == DEV_NOT_STARTED
    assert d.mode == "joint" and d.n == 2 and d.last_error is None


def test_sim_matches_reference_integration():
    clk = FakeClock()
    d = make_sim(clk, max_substep=1e-3)
    d.start()
    tau = np.array([0.02, 0.08])
    assert d.write(tau) == 0
    out = np.zeros(2)
    q_ref, qd_ref = np.array([0.1, 0.4]), np.zeros(2)
    for _ in range(512):                      # 0.5 s of ~1 ms ticks
        clk.t += DT
        assert d.read(out) == 0
        q_ref, qd_ref = heun_reference(q_ref, qd_ref, tau, DT, 1)
    np.testing.assert_allclose(out, q_ref, rtol=0, atol=1e-12)
    q, qd = d.true_state()
    np.testing.assert_allclose(qd, qd_ref, rtol=0, atol=1e-10)
    # and the scheme is accurate: close to a fine RK4 solution
    q_ex, qd_ex = rk4_fine(np.array([0.1, 0.4]), np.zeros(2), tau, 0.5)
    np.testing.assert_allclose(q, q_ex, rtol=1e-4, atol=0)   # 2nd order, h ~ 1 ms


def test_sim_is_real_time_independent_of_read_cadence():
    """The state at time t does not depend on how often read() was called."""
    c1, c2 = FakeClock(), FakeClock()
    a, b = make_sim(c1), make_sim(c2)
    a.start(); b.start()
    tau = np.array([0.05, 0.1])
    a.write(tau); b.write(tau)
    out_a, out_b = np.zeros(2), np.zeros(2)
    for _ in range(300):
        c1.t += 1e-3
        a.read(out_a)
    c2.t += 0.3                                # one read after 300 ms
    assert b.read(out_b) == 0
    np.testing.assert_allclose(out_a, out_b, atol=1e-12)
    assert b.substeps == 300                   # split into <= 1 ms substeps


def test_sim_zero_order_hold_applies_command_from_write_time():
    c1, c2 = FakeClock(), FakeClock()
    a, b = make_sim(c1), make_sim(c2)
    a.start(); b.start()
    c1.t += 0.2; c2.t += 0.2
    a.write(np.array([0.3, 0.3]))              # a gets a torque at t = 0.2
    b.read(np.zeros(2))
    qa, _ = a.true_state(); qb, _ = b.true_state()
    np.testing.assert_array_equal(qa, qb)      # not applied before it was written
    c1.t += 0.1; c2.t += 0.1
    oa, ob = np.zeros(2), np.zeros(2)
    a.read(oa); b.read(ob)
    q0, qd0 = heun_reference([0.1, 0.4], [0, 0], [0.0, 0.0], 0.2, 200)
    q1, _ = heun_reference(q0, qd0, [0.3, 0.3], 0.1, 100)
    np.testing.assert_allclose(oa, q1, atol=1e-12)
    assert np.all(oa > ob)


def test_sim_quantizes_to_encoder_counts():
    clk = FakeClock()
    d = SimDevice(sim_dyn, [0.1, 0.4], limits=0.5, clock=clk)   # default quantum
    assert TOUCH_JOINT_QUANTUM_RAD == pytest.approx(0.055e-3 / 0.135)
    d.start()
    d.write(np.array([0.01, 0.07]))
    out = np.zeros(2)
    for _ in range(50):
        clk.t += 1e-3
        assert d.read(out) == 0
        counts = out / TOUCH_JOINT_QUANTUM_RAD
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
        q, _ = d.true_state()
        assert np.all(np.abs(out - q) <= TOUCH_JOINT_QUANTUM_RAD / 2 + 1e-15)


def test_sim_survives_100ms_gap_and_huge_gap():
    clk = FakeClock()
    d = make_sim(clk)
    d.start()
    tau = np.array([0.1, 0.2])
    d.write(tau)
    out = np.zeros(2)
    clk.t += 0.1                               # a 100 ms VM stall
    assert d.read(out) == 0
    q_ref, _ = heun_reference([0.1, 0.4], [0, 0], tau, 0.1, 100)
    np.testing.assert_allclose(out, q_ref, atol=1e-12)
    assert np.all(np.isfinite(out))
    clk.t += 1000.0                            # absurd gap: bounded work, no crash
    before = d.substeps
    assert d.read(out) == 0
    # bounded work, counted in substeps (not timed): max_gap (1 s) at max_substep (1 ms), not 1e6 substeps
    assert d.substeps - before == 1000
    assert d.time_dropped == pytest.approx(999.0)
    assert np.all(np.isfinite(out))


def test_sim_stiff_plant_with_big_gap_stays_stable():
    """A stiff spring that plain Euler over a 100 ms step would blow up."""
    k, c = 400.0, 1.0

    def dyn(q, qd, tau):
        return tau - k * q - c * qd
    clk = FakeClock()
    d = SimDevice(dyn, [0.5], limits=1.0, quantum_rad=None, clock=clk, max_substep=1e-3)
    d.start()
    out = np.zeros(1)
    for _ in range(20):
        clk.t += 0.1
        assert d.read(out) == 0
    assert abs(out[0]) < 0.5


def test_sim_nonfinite_state_is_a_fault_not_nan():
    def dyn(q, qd, tau):
        return np.where(q > 0.2, np.inf, 10.0 + 0 * q)
    clk = FakeClock()
    d = SimDevice(dyn, [0.0], limits=1.0, quantum_rad=None, clock=clk)
    d.start()
    out = np.zeros(1)
    assert d.read(out) == 0
    status = 0
    for _ in range(1000):
        clk.t += 1e-3
        status = d.read(out)
        if status:
            break
    assert status == DEV_NONFINITE_STATE
    assert np.all(np.isfinite(out))            # last good sample, never NaN
    assert d.last_error[0] == DEV_NONFINITE_STATE
    assert d.last_error[1] == "DEV_NONFINITE_STATE"
    assert d.write(np.array([0.5])) == DEV_NONFINITE_STATE   # latched
    assert np.all(d.command == 0)
    clk.t += 1e-3
    assert d.read(out) == DEV_NONFINITE_STATE
    d.stop()
    d.start()                                   # start re-arms from q0
    assert d.read(out) == 0 and d.last_error is None


def test_sim_dynamics_exception_is_a_fault():
    calls = []

    def dyn(q, qd, tau):
        calls.append(1)
        if len(calls) > 3:
            raise ZeroDivisionError("plant broke")
        return np.zeros(1)
    clk = FakeClock()
    d = SimDevice(dyn, [0.0], limits=1.0, clock=clk)
    d.start()
    clk.t += 0.01
    out = np.zeros(1)
    assert d.read(out) == DEV_PLANT_EXCEPTION
    assert "plant broke" in d.last_error[2]


def test_sim_clamps_and_rejects_nonfinite_commands():
    clk = FakeClock()
    d = make_sim(clk, limits=[0.5, 0.2])
    d.start()
    assert d.write(np.array([3.0, -0.1])) == 0
    np.testing.assert_array_equal(d.command, [0.5, -0.1])
    assert d.write(np.array([-9.0, -9.0])) == 0
    np.testing.assert_array_equal(d.command, [-0.5, -0.2])
    assert d.clamped == 2
    assert d.write(np.array([0.1, 0.1])) == 0
    assert d.clamped == 2
    assert d.write(np.array([np.nan, 0.0])) == HD_INVALID_VALUE
    assert d.last_error[1] == "HD_INVALID_VALUE"
    assert np.all(d.command == 0)


def test_sim_disturbance_adds_to_torque():
    c1, c2 = FakeClock(), FakeClock()
    a, b = make_sim(c1), make_sim(c2)
    a.start(); b.start()
    a.write(np.array([0.1, 0.1]))
    b.set_disturbance([0.1, 0.1])
    oa, ob = np.zeros(2), np.zeros(2)
    for _ in range(100):
        c1.t += 1e-3; c2.t += 1e-3
        a.read(oa); b.read(ob)
    np.testing.assert_allclose(oa, ob, atol=1e-14)
    b.set_disturbance(None)
    np.testing.assert_array_equal(b._dist, 0)


def planar_fk(q):
    l1, l2 = 0.3, 0.25
    return np.array([l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]),
                     l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1])])


def planar_jac(q):
    l1, l2 = 0.3, 0.25
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])


def test_sim_cartesian_mode_reads_fk_and_applies_jt_force():
    clk = FakeClock()
    d = SimDevice(sim_dyn, [0.1, 0.4], limits=[2.0, 2.0], mode="cartesian", fk=planar_fk,
                  jacobian=planar_jac, quantum_rad=None, clock=clk)
    d.start()
    out = np.zeros(2)
    assert d.read(out) == 0
    np.testing.assert_allclose(out, planar_fk([0.1, 0.4]))
    F = np.array([1.0, -5.0])                  # y clamped to -2
    assert d.write(F) == 0
    np.testing.assert_array_equal(d.command, [1.0, -2.0])
    Fc = [1.0, -2.0]

    def dyn_cart(q, qd, _tau):
        J = planar_jac(q)
        tau = [J[0][0] * Fc[0] + J[1][0] * Fc[1], J[0][1] * Fc[0] + J[1][1] * Fc[1]]
        return sim_dyn_scalar(q, qd, tau)
    q_ref, qd_ref = np.array([0.1, 0.4]), np.zeros(2)
    x0 = out.copy()
    for _ in range(200):
        clk.t += 1e-3
        assert d.read(out) == 0
        q_ref, qd_ref = heun_reference(q_ref, qd_ref, None, 1e-3, 1, dyn=dyn_cart)
    np.testing.assert_allclose(out, planar_fk(q_ref), atol=1e-12)
    assert np.dot(out - x0, Fc) > 0            # moves along the force


def test_sim_validates_arguments():
    with pytest.raises(ValueError):
        SimDevice(sim_dyn, [0.0, 0.0], limits=[1.0])
    with pytest.raises(ValueError):
        SimDevice(sim_dyn, [0.0, 0.0], limits=[1.0, -1.0])
    with pytest.raises(ValueError):
        SimDevice(sim_dyn, [0.0, 0.0], limits=1.0, mode="cartesian")
    with pytest.raises(ValueError):
        SimDevice(sim_dyn, [np.nan, 0.0], limits=1.0)
    bad = SimDevice(lambda q, qd, tau: np.zeros(3), [0.0, 0.0], limits=1.0)
    with pytest.raises(DeviceError) as ei:
        bad.start()
    assert ei.value.name == "DEV_PLANT_EXCEPTION"


def allocations(fn, n=2000, repeats=3):
    """What 2n calls of ``fn`` allocate, the least of ``repeats`` windows: (numpy array bytes still allocated
    after them, bytes of all Python allocations kept over the last n, transient peak bytes of all Python
    allocations). What the first calls allocate once (a cache entry) is in the first n and not in the second.
    Arrays made and freed per call (a temporary, a 0-d reduction result) show up in the peak of every window,
    ~150 B to ~1 kB each; the constant few hundred bytes are numpy scalars.

    No collection in a window: a full one empties the interpreter's free lists (refilled by the calls) and
    finalizes earlier tests' garbage, hundreds of bytes counted as if the calls had allocated them. The counts
    are every thread's: a message to a pytest-xdist worker (its channel's thread, ~1.3 kB) lands in one window
    now and then, not in all of them."""
    for _ in range(20):
        fn()
    got = []
    gc.disable()
    tracemalloc.start()
    try:
        filt = [tracemalloc.DomainFilter(True, np.lib.tracemalloc_domain)]
        for _ in range(repeats):
            before = tracemalloc.take_snapshot().filter_traces(filt)
            tracemalloc.reset_peak()
            base, _ = tracemalloc.get_traced_memory()
            for _ in range(n):
                fn()
            mid, _ = tracemalloc.get_traced_memory()
            for _ in range(n):
                fn()
            cur, peak = tracemalloc.get_traced_memory()
            after = tracemalloc.take_snapshot().filter_traces(filt)
            got.append((sum(s.size_diff for s in after.compare_to(before, "filename")), cur - mid, peak - base))
    finally:
        tracemalloc.stop()
        gc.enable()
    return tuple(min(w[i] for w in got) for i in range(3))


def test_sim_write_does_not_allocate():
    clk = FakeClock()
    d = make_sim(clk)
    d.start()
    cmd = np.array([0.1, 0.7])
    grown, _, peak = allocations(lambda: d.write(cmd))   # same instant: no integration
    assert grown == 0
    assert peak < 600, peak


def test_sim_read_allocates_only_in_the_plant():
    clk = FakeClock()
    n_dyn = [0]
    qdd = np.zeros(2)

    def dyn(q, qd, tau):                       # an allocation-free plant
        n_dyn[0] += 1
        return qdd
    d = SimDevice(dyn, [0.1, 0.2], limits=1.0, clock=clk)
    d.start()
    d.write(np.array([0.1, 0.1]))
    out = np.zeros(2)

    def tick():
        clk.t += DT
        d.read(out)
    grown, _, peak = allocations(tick)
    assert grown == 0
    assert peak < 600, peak


# ========================================================== TouchDevice

def test_missing_library_is_a_device_error(tmp_path):
    missing = tmp_path / "nope" / "libHD.so"
    d = TouchDevice(library_path=str(missing))
    with pytest.raises(DeviceError) as ei:
        d.start()
    e = ei.value
    assert e.code == DEV_LIBRARY_NOT_FOUND and e.name == "DEV_LIBRARY_NOT_FOUND"
    assert str(missing) in str(e) and "OpenHaptics" in str(e)
    d.stop()                                   # safe after a failed start
    out = np.zeros(3)
    assert d.read(out) == DEV_NOT_STARTED


def test_library_without_hd_symbols_is_a_device_error():
    with pytest.raises(DeviceError) as ei:
        load_hd_library("libm.so.6")
    assert ei.value.code == DEV_LIBRARY_INVALID


def test_bad_device_name_raises_with_code_and_name(standin):
    d = standin.touch(device_name="Bad Device")
    with pytest.raises(DeviceError) as ei:
        d.start()
    assert ei.value.code == HD_DEVICE_FAULT and ei.value.name == "HD_DEVICE_FAULT"
    assert "hdInitDevice" in str(ei.value) and "Bad Device" in str(ei.value)
    assert not standin.lib.hdStandinIsInitialized()
    # a configured failure code (comm error) surfaces the same way
    standin.lib.hdStandinSetBadName(b"Unplugged", HD_COMM_ERROR)
    d2 = standin.touch(device_name="Unplugged")
    with pytest.raises(DeviceError) as ei:
        d2.start()
    assert (ei.value.code, ei.value.name) == (HD_COMM_ERROR, "HD_COMM_ERROR")


def test_a_device_another_client_holds_gets_already_initiated(standin):
    """The device opened by other code in the process (not a TouchDevice): hdInitDevice's own error, named.
    (A second TouchDevice is refused before it calls the library: tests/test_touch_runtime.py.)"""
    hd = load_hd_library(standin.path)
    h = hd.hdInitDevice(b"Default Device")
    assert h != 0xFFFFFFFF
    try:
        b = standin.touch()
        with pytest.raises(DeviceError) as ei:
            b.start()
        assert ei.value.code == HD_DEVICE_ALREADY_INITIATED and "hdInitDevice" in ei.value.message
        assert hd.hdGetError().errorCode == 0     # the failed start left nothing on the stack
    finally:
        hd.hdDisableDevice(h)


def test_touch_joint_start_and_read_plausible(standin):
    standin.no_gravity()                     # falling freely it would trip the device's velocity limit
    standin.set_joints([0.1, 0.9, 0.3])
    d = standin.touch(mode="joint")
    d.start()
    out = np.zeros(3)
    assert d.read(out) == 0
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, [0.1, 0.9, 0.3], atol=0.05)
    np.testing.assert_allclose(d.limits, TOUCH_EXAMPLE_TORQUE_CLAMP_NM)   # the vendor example's torque clamp
    assert d.max_force_N == pytest.approx(3.3)
    t0 = d.frame
    time.sleep(0.2)
    assert d.read(out) == 0
    assert d.frame - t0 > 50                  # the HD servo loop is running
    np.testing.assert_allclose(out, standin.joints(), atol=0.02)


def test_touch_joint_torque_moves_joints_the_right_way(standin):
    standin.no_gravity()
    standin.set_joints([0.0, 0.8, 0.2])
    # a 20 ms command timeout and a write every poll, as a loop writes: on a busy machine the servo thread may
    # not run a frame within the default 3 ms of one write
    d = standin.touch(mode="joint", command_timeout_s=0.02)
    d.start()
    q0 = np.zeros(3)
    assert d.read(q0) == 0
    tau = np.array([0.03, -0.03, 0.03])
    assert d.write(tau) == 0
    # the stand-in receives mN m and applies exactly the commanded N m
    assert wait_until(lambda: d.write(tau) == 0 and np.allclose(standin.output(), tau, atol=1e-9))
    _, torque_mNm, _ = standin.last_frame()
    np.testing.assert_allclose(torque_mNm, tau * JOINT_TORQUE_HD_PER_NM)
    t_end = time.monotonic() + 0.06
    while time.monotonic() < t_end:        # a command must stay fresh (the device zeroes a stale one)
        assert d.write(tau) == 0
        time.sleep(0.001)
    q1 = np.zeros(3)
    assert d.read(q1) == 0
    dq = q1 - q0
    assert np.all(np.sign(dq) == np.sign(tau)), dq
    assert np.all(np.abs(dq) > 0.005)


def test_touch_joint_clamps_above_limits(standin):
    d = standin.touch(mode="joint", limits=[0.1, 0.1, 5.0])
    d.start()
    np.testing.assert_allclose(d.limits, [0.1, 0.1, 0.2])   # capped to the vendor example's torque clamp
    assert d.write(np.array([10.0, -10.0, 0.05])) == 0
    np.testing.assert_allclose(d.command, [0.1, -0.1, 0.05])
    assert d.clamped == 1
    assert d.write(np.array([0.0, 0.0, 100.0])) == 0
    np.testing.assert_allclose(d.command, [0.0, 0.0, 0.2])
    time.sleep(0.03)
    out = np.zeros(3)
    assert d.read(out) == 0 and d.last_error is None   # never above the device max
    assert np.all(np.abs(standin.output()) <= np.array(TOUCH_EXAMPLE_TORQUE_CLAMP_NM) + 1e-12)


def test_touch_stop_zeroes_output_and_releases(standin):
    standin.no_gravity()
    d = standin.touch(mode="joint")
    d.start()
    d.write(np.array([0.05, 0.05, 0.05]))
    assert wait_until(lambda: np.all(standin.output() > 0.04))
    d.stop()
    _, torque, _ = standin.last_frame()
    np.testing.assert_array_equal(torque, 0.0)           # a zero frame went out first
    assert not standin.lib.hdStandinSchedulerRunning()
    assert not standin.lib.hdStandinIsInitialized()
    out = np.zeros(3)
    assert d.read(out) == DEV_NOT_STARTED
    assert d.write(np.ones(3)) == DEV_NOT_STARTED
    d.stop()                                              # idempotent
    d.start()                                             # and restartable
    assert d.read(out) == 0


def test_touch_cartesian_reads_metres_and_force_moves_along_it(standin):
    standin.no_gravity()
    standin.set_joints([0.0, 0.7, 0.3])
    d = standin.touch(mode="cartesian")
    d.start()
    x0 = np.zeros(3)
    assert d.read(x0) == 0
    np.testing.assert_allclose(x0, touch_fk(standin.joints()), atol=1e-12)
    assert 0.02 < np.linalg.norm(x0) < 0.5               # metres, not millimetres
    F = np.array([1.0, 0.0, 0.0])
    assert wait_until(lambda: d.write(F) == 0 and standin.last_frame()[0][0] == 1.0)  # rewritten: see below
    q_out, tau = standin.output_state()
    np.testing.assert_allclose(tau, touch_jacobian(q_out).T @ F, atol=1e-12)
    t_end = time.monotonic() + 0.06
    while time.monotonic() < t_end:
        assert d.write(F) == 0
        time.sleep(0.001)
    x1 = np.zeros(3)
    assert d.read(x1) == 0
    dx = x1 - x0
    assert dx[0] > 1e-3 and np.dot(dx, F) > 0, dx


JOINT_LO = np.array([r[0] for r in touch3.JOINT_RANGES])
JOINT_HI = np.array([r[1] for r in touch3.JOINT_RANGES])
HD_CURRENT_POSITION, HD_CURRENT_VELOCITY, HD_CURRENT_FORCE = 0x2050, 0x2051, 0x2700


def test_touch_cartesian_is_touch3_fk_and_jt_force(standin):
    """For random joint angles, TouchDevice in Cartesian mode reads
    touch3.fk(q) (the stand-in reports 1000 fk mm) to 1e-9 m, and a commanded
    force F becomes the joint torque J(q)^T F with touch3's Jacobian."""
    standin.no_gravity()                     # at rest with zero command: nothing moves
    rng = np.random.default_rng(20240611)
    d = standin.touch(mode="cartesian")
    d.start()
    assert standin.lib.hdStandinAdvance(1e-3) == 0       # the scheduler owns the plant
    x = np.zeros(3)
    for _ in range(20):
        c = rng.uniform(JOINT_LO + 0.02, JOINT_HI - 0.02)   # in touch3.limit_coords: the elbow relative
        q = np.array([c[0], c[1], c[2] + c[1]])
        assert d.write(np.zeros(3)) == 0
        assert wait_until(lambda: np.all(standin.output() == 0.0))
        standin.set_joints(q)
        assert d.read(x) == 0
        t0 = d.frame
        assert wait_until(lambda: d.read(x) == 0 and d.frame >= t0 + 3)
        assert d.read(x) == 0
        np.testing.assert_array_equal(standin.joints(), q)
        np.testing.assert_allclose(x, touch3.fk(q, GEO), rtol=0, atol=1e-9)
        F = rng.uniform(-1.5, 1.5, 3)
        # written again until a frame shows it, as the loop writes every tick: a single write goes stale
        # after command_timeout (3 ms) if the VM holds the servo thread that long, and is then zeroed
        assert wait_until(lambda: d.write(F) == 0 and np.array_equal(standin.last_frame()[0], F))
        q_out, tau = standin.output_state()          # atomic: torque and where it was computed
        np.testing.assert_allclose(tau, touch3.jacobian(q_out, GEO).T @ F, rtol=0, atol=1e-12)
        np.testing.assert_allclose(q_out, q, atol=0.05)      # the arm has barely moved
        assert d.last_error is None


def test_standin_model_is_touch3(standin):
    """Defaults are touch3's, bit for bit; fk(centre posture) = 0; bad models
    are refused; the SetParams shorthand maps onto touch3's th."""
    th, geo = standin.model()
    np.testing.assert_array_equal(th, TH)
    np.testing.assert_array_equal(geo, GEO)
    hd = load_hd_library(standin.path)
    h = hd.hdInitDevice(None)
    try:
        assert hd.hdGetError().errorCode == 0
        raw = Vec3()
        standin.set_joints(touch3.CENTER_POSTURE)
        hd.hdGetDoublev(HD_CURRENT_POSITION, raw)
        np.testing.assert_allclose(raw[:], 0.0, atol=1e-12)          # mm
        q = np.array([0.3, 0.9, 0.4])
        standin.set_joints(q)
        hd.hdGetDoublev(HD_CURRENT_POSITION, raw)
        np.testing.assert_allclose(np.array(raw[:]), 1e3 * touch3.fk(q, GEO), rtol=0, atol=1e-12)
        # another geometry is used by fk and J alike
        geo2 = np.array([0.15, 0.12, 0.01, 0.1])
        assert standin.set_model(geo=geo2) == 1
        hd.hdGetDoublev(HD_CURRENT_POSITION, raw)
        np.testing.assert_allclose(np.array(raw[:]), 1e3 * touch3.fk(q, geo2), rtol=0, atol=1e-12)
        hd.hdEnable(0x4000)
        F = np.array([0.4, -0.7, 1.1])
        hd.hdBeginFrame(h)
        hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(*F))
        hd.hdEndFrame(h)
        assert hd.hdGetError().errorCode == 0
        np.testing.assert_allclose(standin.output(), touch3.jacobian(q, geo2).T @ F,
                                   rtol=0, atol=1e-15)
    finally:
        hd.hdDisableDevice(h)
        hd.drain()
    assert standin.set_model(TH, GEO) == 1
    bad_th = []
    for i, v in [(0, 0.0), (1, -1e-3), (3, 0.0), (6, -1e-4), (4, math.nan),
                 (2, 2.0 * math.sqrt(TH[1] * TH[3]) * 1.001)]:      # M not positive definite
        b = TH.copy()
        b[i] = v
        bad_th.append(b)
    for b in bad_th:
        assert standin.set_model(th=b) == 0
    assert standin.set_model(geo=[0.0, 0.135, 0.0, 0.14]) == 0
    assert standin.set_model(geo=[0.135, math.inf, 0.0, 0.14]) == 0
    th2, geo2 = standin.model()
    np.testing.assert_array_equal(th2, TH)
    np.testing.assert_array_equal(geo2, GEO)
    standin.no_gravity(friction=[0.01, 0.02, 0.03])
    th3, _ = standin.model()
    np.testing.assert_array_equal(th3[:4], TH[:4])
    np.testing.assert_array_equal(th3[4:], [0.0, 0.0, 0.01, 0.02, 0.03])
    standin.lib.hdStandinSetParams(Vec3(1e-3, 1e-3, 1e-3), None, 0.1, 0.1)   # no diagonal inertia
    assert hd.hdGetError().errorCode == HD_INVALID_VALUE
    np.testing.assert_array_equal(standin.model()[0], th3)


def test_standin_dynamics_match_a_touch3_simulation(standin):
    """Stepped by hand (hdStandinAdvance, 1 ms ticks) under a task-space PD
    sent as HD_CURRENT_FORCE, with gravity, the stand-in follows the project's
    simulator plant step (touch3, Heun, torque held over the tick) with the
    same law computed from touch3.fk/jacobian."""
    from elsync_rt.models.integrate import plant_step

    hd = load_hd_library(standin.path)
    q0 = np.array(touch3.CENTER_POSTURE) + np.array([0.15, -0.2, 0.15])
    standin.set_joints(q0)
    kp, kd, dt = 100.0, 1.5, 1e-3              # N/m, N s/m, s

    def law(x, v):                             # PD, magnitude held below 3.3 N
        F = kp * (x_d - x) - kd * v
        n = np.linalg.norm(F)
        return F if n <= 3.0 else F * (3.0 / n)
    x_d = np.array([0.02, -0.02, -0.02])       # m
    q, qd = q0.copy(), np.zeros(3)
    q_s = q0.copy()
    raw = Vec3()
    err_q, err_tau, margin = 0.0, 0.0, touch3.range_margin(q0).min()
    h = hd.hdInitDevice(None)
    try:
        hd.hdEnable(0x4000)
        hd.hdDisable(0x2606)                 # HD_SOFTWARE_VELOCITY_LIMIT: the free arm's PD peaks at 1.29 m/s
        assert hd.hdGetError().errorCode == 0
        for _ in range(600):
            # the stand-in: one servo frame, then one tick of the plant
            hd.hdBeginFrame(h)
            hd.hdGetDoublev(HD_CURRENT_POSITION, raw)
            x_s = 1e-3 * np.array(raw[:])
            hd.hdGetDoublev(HD_CURRENT_VELOCITY, raw)
            v_s = 1e-3 * np.array(raw[:])
            F_s = law(x_s, v_s)
            hd.hdSetDoublev(HD_CURRENT_FORCE, Vec3(*F_s))
            hd.hdEndFrame(h)
            assert hd.hdGetError().errorCode == 0
            q_s = standin.joints()
            err_tau = max(err_tau, np.abs(standin.output() - touch3.jacobian(q_s, GEO).T @ F_s).max())
            assert standin.lib.hdStandinAdvance(dt) == 1
            # the simulation
            J = touch3.jacobian(q, GEO)
            F = law(touch3.fk(q, GEO), J @ qd)
            plant_step(3, q, qd, J.T @ F, TH, dt, 50)
            q_s = standin.joints()
            err_q = max(err_q, np.abs(q_s - q).max())
            margin = min(margin, touch3.range_margin(q_s).min())
    finally:
        hd.hdDisableDevice(h)
        hd.drain()
    assert margin > 0                        # no stop touched (the elbow's range is on q3 - q2)
    assert np.linalg.norm(touch3.fk(q0, GEO) - x_d) > 0.05           # it really moved
    assert np.linalg.norm(touch3.fk(q_s, GEO) - x_d) < 0.01          # near x_d (gravity sag)
    assert err_tau < 1e-12, err_tau
    assert err_q < 1e-7, err_q               # RK4 at 1 ms vs Heun at 20 us: ~3e-9 rad
    assert standin.lib.hdStandinAdvance(0.0) == 0
    assert standin.lib.hdStandinAdvance(math.nan) == 0


def test_touch_cartesian_clamps_per_axis_and_norm(standin):
    d = standin.touch(mode="cartesian")
    d.start()
    np.testing.assert_allclose(d.limits, 3.3)
    assert d.write(np.array([100.0, -100.0, 100.0])) == 0
    cmd = d.command
    assert np.linalg.norm(cmd) == pytest.approx(3.3)
    assert np.all(np.abs(cmd) <= 3.3)
    assert d.clamped == 1
    time.sleep(0.03)
    out = np.zeros(3)
    assert d.read(out) == 0 and d.last_error is None     # stand-in saw no excess
    f, _, _ = standin.last_frame()
    assert np.linalg.norm(f) <= 3.3 * (1 + 1e-9)


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
@pytest.mark.parametrize("code,name", [(0x300, "HD_DEVICE_FAULT"), (0x302, "HD_COMM_ERROR")])
def test_touch_injected_errors_latch_and_zero_output(standin, mode, code, name):
    """A scheduler-class error latches at once; a device fault that does not clear (the stand-in repeats an
    injected one every frame) latches after device_fault_clear_s."""
    standin.no_gravity()
    # a 20 ms command timeout and a write every poll: a busy machine's servo thread may miss the default 3 ms
    d = standin.touch(mode=mode, command_timeout_s=0.02)
    d.start()
    cmd = np.array([0.05, 0.05, 0.05]) if mode == "joint" else np.array([0.5, 0.5, 0.5])
    assert wait_until(lambda: d.write(cmd) == 0 and np.any(np.abs(standin.output()) > 1e-3))
    standin.inject(code, after_ticks=5)
    out = np.zeros(3)
    assert wait_until(lambda: d.read(out) != 0, timeout=5.0)
    assert d.read(out) == code
    assert d.last_error[0] == code and d.last_error[1] == name
    assert name in d.last_error[2]                       # hdGetErrorString text
    assert d.write(cmd) == code                          # commands refused
    assert np.all(d.command == 0)
    assert wait_until(lambda: np.all(standin.output() == 0.0))
    f, t, _ = standin.last_frame()
    assert np.all(f == 0) and np.all(t == 0)
    time.sleep(0.02)
    assert d.read(out) == code                           # stays latched
    assert np.all(standin.output() == 0.0)


def test_touch_stand_in_raises_exceeded_force_by_itself(standin):
    """The stand-in enforces HD_NOMINAL_MAX_FORCE; the driver reports it.  Without the ramp back after an error
    (with it, the ramped force passes below the limit and the tip speeds up: a velocity error may latch first)."""
    d = standin.touch(mode="cartesian", force_error_ramp_s=0.0)
    d.start()
    standin.lib.hdStandinSetMaxForce(1.0, 0.5)           # device limit drops below ours
    out = np.zeros(3)
    stop = time.monotonic() + 5.0
    while d.read(out) == 0 and time.monotonic() < stop:  # the device refuses it every frame: errors pile up
        assert d.write(np.array([2.0, 0.0, 0.0])) in (0, HD_EXCEEDED_MAX_FORCE)
        time.sleep(0.001)
    assert d.read(out) == HD_EXCEEDED_MAX_FORCE          # latched after force_error_limit in the window
    assert d.last_error[1] == "HD_EXCEEDED_MAX_FORCE"
    assert d.counters()["codes"]["HD_EXCEEDED_MAX_FORCE"] >= d.force_error_limit
    assert wait_until(lambda: np.all(standin.output() == 0.0))


def test_standin_c_api_directly(standin):
    """The stand-in behaves like the HD API for a plain C-style client."""
    hd = load_hd_library(standin.path)
    h = hd.hdInitDevice(b"Default Device")
    assert h != 0xFFFFFFFF and hd.hdGetError().errorCode == 0
    try:
        hd.hdEnable(0x4000)
        big = Vec3(10.0, 0.0, 0.0)
        hd.hdSetDoublev(0x2700, big)                     # outside a frame
        assert hd.hdGetError().errorCode == 0x402        # HD_FRAME_ERROR: force is set inside a frame only
        hd.hdBeginFrame(h)
        hd.hdSetDoublev(0x2700, big)
        hd.hdEndFrame(h)
        e = hd.hdGetError()
        assert e.errorCode == HD_EXCEEDED_MAX_FORCE and e.hHD == h
        assert b"EXCEEDED_MAX_FORCE" in hd.hdGetErrorString(e.errorCode)
        assert hd.hdGetError().errorCode == 0            # stack now empty
        hd.hdEndFrame(h)
        assert hd.hdGetError().errorCode == 0x401        # HD_ILLEGAL_END
        v = (c_double * 1)()
        hd.hdGetDoublev(0x2603, v)
        assert v[0] == pytest.approx(3.3)
        hd.hdGetDoublev(0x9999, v)
        assert hd.hdGetError().errorCode == 0x100        # HD_INVALID_ENUM
        # synchronous callback runs (once) in the scheduler thread, caller waits
        seen = []

        @ctypes.CFUNCTYPE(c_uint, ctypes.c_void_p)
        def once(_):
            seen.append(standin.lib.hdStandinTicks())
            return 0
        hd.hdSetSchedulerRate(1000)
        hd.hdStartScheduler()
        hd.hdScheduleSynchronous(once, None, 100)
        assert len(seen) == 1
        # asynchronous: CONTINUE keeps it scheduled, DONE removes it
        count = [0]

        @ctypes.CFUNCTYPE(c_uint, ctypes.c_void_p)
        def three(_):
            count[0] += 1
            return 0 if count[0] >= 3 else 1
        hd.hdScheduleAsynchronous(three, None, 100)
        assert wait_until(lambda: count[0] >= 3)
        time.sleep(0.02)
        assert count[0] == 3
        hd.hdStopScheduler()
    finally:
        hd.hdDisableDevice(h)
        hd.drain()


def test_touch_servo_runs_while_python_holds_the_gil(standin):
    """The servo callback is native: frames keep coming while a Python thread holds the GIL (a Python
    callback would get none for the whole switch interval, set to 1 s here)."""
    import sys
    d = standin.touch(mode="joint")
    d.start()
    out = np.zeros(3)
    assert d.read(out) == 0
    f0 = d.frame
    old = sys.getswitchinterval()
    sys.setswitchinterval(1.0)
    try:
        t_end = time.perf_counter() + 0.3
        x = 0
        while time.perf_counter() < t_end:               # pure Python: never releases the GIL
            x += 1
    finally:
        sys.setswitchinterval(old)
    assert d.read(out) == 0
    assert d.frame - f0 > 100                            # ~300 at 1 kHz; a GIL-bound callback: 0-1


def test_touch_stale_command_is_zeroed_by_the_device_and_resumes(standin):
    """The device-side watchdog: no fresh command for longer than command_timeout -> zero output, counted
    and reported with its duration; a fresh command brings the output back."""
    standin.no_gravity()
    # a 20 ms timeout (3 ms by default): on a busy machine the servo thread may not run a frame within 3 ms of
    # a write, and the command would be stale before it acted; the loop here writes every poll, as a loop does
    d = standin.touch(mode="joint", command_timeout_s=0.02)
    d.start()
    tau = np.array([0.03, 0.03, 0.03])
    tick = iter(range(1, 1 << 30))
    assert wait_until(lambda: d.write(tau, next(tick)) == 0 and np.allclose(standin.output(), tau))
    time.sleep(0.1)                                       # the loop "stalls" for 100 ms
    assert np.all(standin.output() == 0.0)                # zeroed by the callback itself
    assert wait_until(lambda: d.write(tau, next(tick)) == 0 and np.allclose(standin.output(), tau))
    ev = [e for e in d.poll_events() if e["kind"] == "command_stale"]
    assert len(ev) == 1 and 0.03 < ev[0]["duration"] < 1.0 and ev[0]["frames"] > 20, ev
    assert d.counters()["stale_frames"] >= 20
    d.stop()


def test_touch_recoverable_force_errors_are_counted_not_latched(standin):
    d = standin.touch(mode="joint")
    d.start()
    out = np.zeros(3)
    for _ in range(3):
        standin.inject(0x202, after_ticks=2)              # HD_EXCEEDED_MAX_FORCE_IMPULSE
        time.sleep(0.01)
        assert d.write(np.array([0.01, 0.01, 0.01])) == 0
    time.sleep(0.02)
    assert d.read(out) == 0 and d.last_error is None
    c = d.counters()
    assert c["codes"].get("HD_EXCEEDED_MAX_FORCE_IMPULSE") == 3 and c["force_error_frames"] >= 1
    kinds = [e["kind"] for e in d.poll_events()]
    assert kinds.count("force_error") == 3


def test_touch_warm_motors_pause_forces_until_cool(standin):
    standin.no_gravity()
    d = standin.touch(mode="joint", warm_clear_s=0.05)
    d.start()
    tau = np.array([0.02, 0.02, 0.02])
    assert wait_until(lambda: (d.write(tau), np.allclose(standin.output(), tau))[1])   # commanding
    standin.inject(0x200, after_ticks=3)                  # HD_WARM_MOTORS once: the device then stops reporting it
    out = np.zeros(3)
    stop = time.monotonic() + 2.0
    seen = []
    while time.monotonic() < stop:
        assert d.read(out) == 0
        d.write(tau)
        seen += d.poll_events()
        if any(e["kind"] == "warm_motors_end" for e in seen):
            break
        time.sleep(0.001)
    kinds = [e["kind"] for e in seen]
    assert "warm_motors_begin" in kinds and "warm_motors_end" in kinds
    end = next(e for e in seen if e["kind"] == "warm_motors_end")
    assert end["duration"] >= 0.05
    assert d.counters()["warm_frames"] > 10
    assert wait_until(lambda: (d.write(tau), np.allclose(standin.output(), tau))[1])  # forces back on
    assert d.last_error is None


def test_touch_stalled_servo_latches_dev_stalled(standin):
    d = standin.touch(mode="joint")
    d.start()
    out = np.zeros(3)
    assert d.wait_frame() == 0 and d.read(out) == 0
    d._hd.hdStopScheduler()                              # the servo loop stops ticking
    assert d.wait_frame() == DEV_STALLED
    assert d.last_error[1] == "DEV_STALLED"
    assert d.read(out) == DEV_STALLED


def test_touch_unscheduled_servo_is_reported_as_such(standin):
    d = standin.touch(mode="joint")
    d.start()
    assert d.servo_scheduled() is True
    d._hd.hdUnschedule(d._sched_handle)                  # the callback is gone, the scheduler still runs
    assert d.wait_frame() == DEV_STALLED
    assert "no longer scheduled" in d.last_error[2]


def test_touch_nonfinite_command_latches_invalid_value(standin):
    d = standin.touch(mode="joint")
    d.start()
    assert d.write(np.array([np.nan, 0.0, 0.0])) == HD_INVALID_VALUE
    assert d.last_error[1] == "HD_INVALID_VALUE"
    out = np.zeros(3)
    assert d.read(out) == HD_INVALID_VALUE
    assert wait_until(lambda: np.all(standin.output() == 0.0))


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
def test_touch_read_write_do_not_allocate(mode):
    """read/write are pure Python+numpy on preallocated buffers.  Measured
    with the servo thread NOT running: tracemalloc races with the per-call
    thread states of a foreign (C) thread calling into Python in CPython 3.11
    and can crash, so the device is marked running without starting it."""
    from devices.touch import load_servo_library
    d = TouchDevice(library_path="unused", mode=mode)
    d._sv = load_servo_library()
    d._servo = d._sv.elsync_servo_create()
    d._running = True
    out = np.zeros(3)
    cmd = np.array([50.0, 0.2, -0.3])          # clamped, and norm-limited in cartesian

    def step():
        d.read(out)
        d.write(cmd)
    grown, _, peak = allocations(step)
    d._running = False
    d._sv.elsync_servo_destroy(d._servo)
    d._servo = None
    assert grown == 0
    assert peak < 800, peak


def test_touch_hot_motors_pause_forces_until_the_device_reports_cool(standin):
    """The stand-in's thermal model: motors at T = 1 report HD_WARM_MOTORS every frame and output nothing
    until every motor has cooled below the clear level; the driver keeps forces off meanwhile and turns
    them back on once the device has stopped reporting it for warm_clear_s."""
    L = standin.lib
    L.hdStandinSetThermal.argtypes = [c_double, c_double, c_double]
    L.hdStandinSetThermal.restype = c_int
    L.hdStandinSetMotorTemperature.argtypes = [ctypes.POINTER(c_double)]
    assert L.hdStandinSetThermal(20.0, 0.3, 0.5) == 1            # cools from 1 to 0.5 in ~0.2 s
    standin.no_gravity()
    d = standin.touch(mode="joint", warm_clear_s=0.05)
    d.start()
    tau = np.array([0.02, 0.02, 0.02])
    out = np.zeros(3)
    assert wait_until(lambda: (d.write(tau), np.allclose(standin.output(), tau))[1])   # commanding
    L.hdStandinSetMotorTemperature((c_double * 3)(1.0, 1.0, 1.0))
    seen, zero_seen = [], False
    stop = time.monotonic() + 5.0
    while time.monotonic() < stop:
        assert d.read(out) == 0
        d.write(tau)
        seen += d.poll_events()
        zero_seen |= bool(np.all(standin.output() == 0.0))
        if any(e["kind"] == "warm_motors_end" for e in seen):
            break
        time.sleep(0.001)
    kinds = [e["kind"] for e in seen]
    assert "warm_motors_begin" in kinds and "warm_motors_end" in kinds and zero_seen
    end = next(e for e in seen if e["kind"] == "warm_motors_end")
    assert 0.1 < end["duration"] < 3.0
    assert d.counters()["codes"]["HD_WARM_MOTORS"] > 50              # reported every frame while hot
    assert wait_until(lambda: (d.write(tau), np.allclose(standin.output(), tau))[1])
    assert d.last_error is None
    L.hdStandinSetThermal(20.0, 60.0, 0.5)


def test_sustained_force_is_limited_to_the_continuous_force():
    """A Cartesian command's 1 s exponential mean of |F|^2 never exceeds HD_NOMINAL_MAX_CONTINUOUS_FORCE^2:
    a short peak passes whole, a sustained 2 N settles at the continuous 0.88 N."""
    from devices.touch import limit_sustained
    ms = np.zeros(1)
    alpha, cont = 1e-3, 0.88
    mags = []
    for _ in range(6000):
        f = np.array([2.0, 0.0, 0.0])
        limit_sustained(f, ms, alpha, cont * cont)
        mags.append(np.linalg.norm(f))
        assert ms[0] <= cont * cont * (1 + 1e-12)
    assert mags[0] == 2.0 and mags[100] == 2.0                      # the first ~0.2 s pass unscaled
    assert abs(mags[-1] - cont) < 1e-3                              # sustained: the continuous force
    f = np.array([0.5, 0.0, 0.0])                                   # below it: untouched
    assert limit_sustained(f, ms, alpha, cont * cont) == 0 and f[0] == 0.5


# ============================================================== the compiled loop's kernels (runtime.touchkernel)
def _kernels_on(d):
    """The started Touch's record for the compiled loop, with the kernels' symbols bound to its servo library."""
    from elsync_rt.runtime import touchkernel as tk
    from elsync_rt.runtime.loop import device_record

    rec = device_record(d)
    assert isinstance(rec, tk.TouchRecord) and rec.servo
    return tk, rec


def test_the_kernels_share_the_touchs_layouts():
    from devices import touch as touch_mod
    from elsync_rt.runtime import touchkernel as tk

    names = ("LS_FRAME", "LS_FRAME_T_NS", "LS_STALL_SUSPECT_NS", "LS_CLAMPED", "LS_SUSTAINED", "N_LS")
    assert [getattr(tk, n) for n in names] == [getattr(touch_mod, n) for n in names]
    for field, word in (("frame", tk.W_FRAME), ("t_ns", tk.W_T_NS), ("sched_ts", tk.W_SCHED_TS), ("q", tk.W_Q),
                        ("gimbal", tk.W_GIMBAL), ("pos", tk.W_POS), ("fault_code", tk.W_FAULT)):
        assert getattr(touch_mod.Sample, field).offset == 8 * word, field
    assert ctypes.sizeof(touch_mod.Sample) == 8 * tk.N_SAMPLE_WORDS


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
def test_the_compiled_wait_and_read_give_the_frame_read_gives(standin, mode):
    d = standin.touch(mode=mode)
    d.start()
    tk, rec = _kernels_on(d)
    words = rec.sample_words
    got, again = np.zeros(3), np.zeros(3)
    same = 0
    for _ in range(30):
        before = d.frame
        assert tk.touch_wait(rec) == 0
        assert tk.touch_read(rec, time.monotonic_ns(), got) == 0
        frame, frame_ns = d.frame, d.frame_t_ns  # the device's own state moved with the kernel's read
        assert frame > before and frame == words[tk.W_FRAME] and frame_ns == words[tk.W_T_NS]
        assert tk.touch_frame(rec) == (frame, frame_ns)
        assert d.read(again) == 0  # the Python path, right after: the same frame unless the servo ticked
        if d.frame == frame:
            same += 1
            assert got.tobytes() == again.tobytes()
    assert same >= 10
    if mode == "cartesian":  # m (from the HD API's mm): the forward kinematics of the same frame's joint angles
        assert np.abs(got).max() < 0.3
        np.testing.assert_allclose(got, touch_fk(rec.sample[tk.W_Q:tk.W_Q + 3]), atol=1e-9)


def test_the_compiled_read_confirms_a_frozen_servo_a_period_later(standin):
    """``touch_read`` decides a stall as ``TouchDevice.read`` does: a frame count frozen past the stall timeout
    is suspected, and a stall if still frozen a period later; ``loop_fault`` then latches and names it."""
    d = standin.touch(mode="joint", stall_timeout_s=0.005)
    d.start()
    tk, rec = _kernels_on(d)
    out = np.zeros(3)
    assert tk.touch_wait(rec) == 0
    d._hd.hdStopScheduler()                              # the servo loop stops ticking
    time.sleep(0.002)
    assert tk.touch_read(rec, time.monotonic_ns(), out) == 0  # the last frame
    assert tk.touch_wait(rec) == 1                       # no frame within the stall timeout
    time.sleep(0.006)
    assert tk.touch_read(rec, time.monotonic_ns(), out) == 0   # suspected
    assert rec.state[tk.LS_STALL_SUSPECT_NS] > 0
    time.sleep(0.0015)
    assert tk.touch_read(rec, time.monotonic_ns(), out) == DEV_STALLED  # confirmed a period later
    assert d.loop_fault(DEV_STALLED) == DEV_STALLED and d.last_error[1] == "DEV_STALLED"
    assert "frame count stopped" in d.last_error[2]
    assert d.read(out) == DEV_STALLED and d.loop_state() is None  # latched: no compiled loop runs it any more


def test_the_compiled_read_returns_a_latched_fault_for_python_to_name(standin):
    d = standin.touch(mode="joint")
    d.start()
    tk, rec = _kernels_on(d)
    out = np.zeros(3)
    standin.inject(HD_COMM_ERROR, after_ticks=2)         # a scheduler-class error: the servo latches it
    assert wait_until(lambda: tk.touch_read(rec, time.monotonic_ns(), out) == HD_COMM_ERROR, timeout=1.0)
    assert d.loop_fault(HD_COMM_ERROR) == HD_COMM_ERROR  # named and latched by the device
    assert d.last_error[1] == "HD_COMM_ERROR" and d.read(out) == HD_COMM_ERROR


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
def test_the_compiled_write_stores_what_write_stores(standin, mode):
    """The same commands through ``TouchDevice.write`` and ``touch_write``: the same clamped command, the same
    bytes to the servo, the same counts; forces held above the continuous limit long enough for the
    sustained limit to act (joint mode: on the equivalent tip force, at the sample's joint angles).  No ramp
    after force errors: these commands can make the stand-in's tip fast, and the last check wants the motors
    to hold the command itself."""
    standin.no_gravity()
    standin.set_joints(touch3.CENTER_POSTURE)
    d = standin.touch(mode=mode, force_error_ramp_s=0.0)
    d.start()
    tk, rec = _kernels_on(d)
    raw_out = rec.raw_out
    rng = np.random.default_rng(7)
    scale = d.limits * 1.5
    cmds = rng.normal(size=(400, 3)) * scale
    if mode == "cartesian":
        cmds[:300] = [0.0, 2.5, 0.0]                     # above HD_NOMINAL_MAX_CONTINUOUS_FORCE for 0.3 s
    else:
        cmds[:300] = [0.0, 0.35, 0.0]                    # ~2.9 N at the tip at the centre posture, for 0.3 s
    cmds[::7] *= 4.0                                     # some far beyond the limits
    cartesian = mode == "cartesian"

    def through(write):
        d._ms[0] = 0.0
        d.clamped = d.sustained_limited = 0
        seen = []
        for k, c in enumerate(cmds):
            assert write(np.ascontiguousarray(c), k) == 0
            seen.append((d.command.tobytes(), raw_out.tobytes(), d.clamped, d.sustained_limited, float(d._ms[0])))
        return seen

    python = through(d.write)
    assert rec.cartesian == cartesian
    compiled = through(lambda c, k: tk.touch_write(rec, c, k, 0))
    assert compiled == python
    assert python[-1][2] > 50 and python[-1][3] > 10  # the limits acted: the clamp, and the sustained limit
    if mode == "joint":  # what the stand-in's motors hold: the command, in N m (written again: it goes stale)
        last = np.ascontiguousarray(cmds[-1])
        assert wait_until(lambda: (tk.touch_write(rec, last, 0, 0),
                                   np.allclose(standin.output(), d.command))[1])


def test_the_compiled_write_refuses_a_non_finite_command(standin):
    d = standin.touch(mode="joint")
    d.start()
    tk, rec = _kernels_on(d)
    assert tk.touch_write(rec, np.array([0.01, 0.0, 0.0]), 1, 0) == 0
    stored, state = rec.raw_out.copy(), rec.state.copy()
    bad = np.array([0.0, np.inf, 0.0])
    assert tk.touch_write(rec, bad, 2, 0) == HD_INVALID_VALUE
    assert (rec.raw_out == stored).all() and (rec.state == state).all()  # nothing stored
    assert d.loop_fault(HD_INVALID_VALUE) == HD_INVALID_VALUE and d.last_error[2] == "non-finite command"
    assert d.write(bad, 2) == HD_INVALID_VALUE


def test_the_servo_callbacks_events_are_seen_pending(standin):
    d = standin.touch(mode="joint", command_timeout_s=0.002)
    d.start()
    tk, rec = _kernels_on(d)
    d.poll_events()
    assert not tk.touch_events(rec) and not d.events_pending()
    d.write(np.array([0.01, 0.0, 0.0]))                  # once, then no more: the command goes stale
    assert wait_until(lambda: tk.touch_events(rec), timeout=1.0)
    assert d.events_pending()
    assert [e["kind"] for e in d.poll_events()][0] == "command_stale_begin"
    assert not tk.touch_events(rec)
