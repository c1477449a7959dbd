"""The Touch's sustained-force limit in joint mode: the equivalent tip force J(q)^-T tau of a joint command
is held at HD_NOMINAL_MAX_CONTINUOUS_FORCE (1 s exponential RMS), as Cartesian mode holds |F|.

The pure functions (devices.touch.joint_tip_force / limit_sustained_joint, their compiled twins in
elsync_rt.runtime.touchkernel, devices.touchspec.equivalent_tip_force) at fixed postures, then a TouchDevice
against the C stand-in commanded a constant 0.35 N m on the shoulder every frame."""
from __future__ import annotations

import ctypes
import math
import time
from ctypes import c_double, c_ulonglong

import numpy as np
import pytest

from devices import touchspec
from devices.touch import TouchDevice, joint_tip_force, limit_sustained_joint, load_servo_library
from elsync_rt.models import touch3
from elsync_rt.runtime import touchkernel as tk

GEO = np.array(touch3.DEFAULT_GEOMETRY)
CENTER = np.array(touch3.CENTER_POSTURE)
L1, L2 = touchspec.TOUCH_LINK_LENGTHS_M
DAMP2 = touchspec.TOUCH_TIP_FORCE_DAMPING_M ** 2
CONT = touchspec.TOUCH_CONTINUOUS_FORCE_N
SHOULDER = np.array([0.0, 0.35, 0.0])   # N m: the example clamp's shoulder value, held
Vec3 = c_double * 3


def exact_tip_force(q, tau):
    """J(q)^-T tau with touch3's Jacobian (numpy's solver, no damping)."""
    return np.linalg.solve(touch3.jacobian(np.asarray(q, dtype=float), GEO).T, np.asarray(tau, dtype=float))


def postures(n, seed=0):
    """Random postures inside touch3's joint ranges (elbow range on q3 - q2)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(touch3.JOINT_RANGES).T
    c = rng.uniform(lo, hi, size=(n, 3))
    return np.column_stack([c[:, 0], c[:, 1], c[:, 1] + c[:, 2]])


# ---------------------------------------------------------------- the equivalent tip force

def test_the_link_lengths_are_touch3s():
    assert touchspec.TOUCH_LINK_LENGTHS_M == tuple(touch3.DEFAULT_GEOMETRY[:2])


def test_the_tip_force_is_touch3s_inverse_transpose_jacobian_and_the_twins_agree():
    """Undamped, joint_tip_force is J^-T tau of touch3's Jacobian; damped (1 mm), it is within 0.11 % of it
    wherever sigma_min(J) >= 30 mm; the compiled twin gives the same bits; touchspec's numpy version agrees."""
    rng = np.random.default_rng(1)
    checked = 0
    for q in postures(400):
        tau = rng.normal(size=3) * 0.2
        J = touch3.jacobian(q, GEO)
        smin = np.linalg.svd(J, compute_uv=False)[-1]
        exact = exact_tip_force(q, tau)
        undamped = np.array(joint_tip_force(q, tau, L1, L2, 0.0))
        damped = np.array(joint_tip_force(q, tau, L1, L2, DAMP2))
        twin = tk.joint_tip_force(q[0], q[1], q[2], tau, L1, L2, DAMP2)
        assert np.array(twin).tobytes() == damped.tobytes()
        np.testing.assert_allclose(touchspec.equivalent_tip_force(q, tau), damped, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(J.T @ undamped, tau, rtol=1e-9, atol=1e-12)   # tau = J' F
        if smin >= 0.03:
            checked += 1
            np.testing.assert_allclose(undamped, exact, rtol=1e-8, atol=1e-12)
            assert np.linalg.norm(damped - exact) <= 1.2e-3 * np.linalg.norm(exact)
            assert np.linalg.norm(damped) <= np.linalg.norm(exact) * (1 + 1e-12)   # damping only shrinks F
    assert checked > 300
    # the (T, 3) form and a two-joint command (elbow torque zero)
    qs = postures(5, seed=2)
    taus = rng.normal(size=(5, 2)) * 0.1
    F = touchspec.equivalent_tip_force(qs, taus)
    for q, t, f in zip(qs, taus, F):
        np.testing.assert_allclose(f, np.array(joint_tip_force(q, np.append(t, 0.0), L1, L2, DAMP2)), rtol=1e-9)


def test_near_a_singular_posture_the_damped_force_stays_finite():
    """The wrist over the waist axis (reach rho = 0: J's first column vanishes) is inside the joint ranges.
    J^-T of a waist torque grows as 1 / rho; the damped force is finite, at most |tau| / (2 lambda) (reached at
    rho = lambda = 1 mm), so a steady waist torque there is scaled to almost nothing. At rho = 0 exactly no tip
    force balances a waist torque and the damped force's tangential part is rho tau1 / (rho^2 + lambda^2) = 0:
    0.2 N m reads as under 0.88 N only for |rho| < 4.4 um, far below the 55 um resolution of the tip."""
    lam = touchspec.TOUCH_TIP_FORCE_DAMPING_M
    q2 = 1.74                                                  # link 1 past vertical, near its stop

    def at_reach(rho):                                         # link 2 up: l1 cos q2 + l2 sin q3 = rho
        return np.array([0.2, q2, math.pi - math.asin((rho - L1 * math.cos(q2)) / L2)])

    q0, q1 = at_reach(0.0), at_reach(lam)
    assert touch3.in_range(q0) and touch3.in_range(q1)
    assert abs(L1 * math.cos(q0[1]) + L2 * math.sin(q0[2])) < 1e-12
    waist = np.array([0.2, 0.0, 0.0])
    for q in (q0, q1, at_reach(1e-4), at_reach(1e-2)):
        for tau in (waist, np.array([0.2, 0.35, 0.2]), SHOULDER):
            f = np.array(joint_tip_force(q, tau, L1, L2, DAMP2))
            assert np.all(np.isfinite(f))
            assert np.linalg.norm(f) <= np.linalg.norm(tau) / (2 * lam) * (1 + 1e-6)
    assert np.linalg.norm(joint_tip_force(q1, waist, L1, L2, DAMP2)) == pytest.approx(0.2 / (2 * lam), rel=1e-3)
    assert np.linalg.norm(joint_tip_force(q0, waist, L1, L2, DAMP2)) < 1e-9
    assert np.linalg.norm(joint_tip_force(at_reach(4.3e-6), waist, L1, L2, DAMP2)) < CONT
    assert np.linalg.norm(joint_tip_force(at_reach(4.5e-6), waist, L1, L2, DAMP2)) > CONT
    # the limiter 1 mm from the axis: a steady waist torque is scaled to almost nothing, the mean held at the bound
    ms = np.zeros(1)
    cmd = np.zeros(3)
    for _ in range(3000):
        cmd[:] = waist
        limit_sustained_joint(cmd, q1, ms, 1e-3, CONT * CONT, L1, L2, DAMP2)
        assert ms[0] <= CONT * CONT * (1 + 1e-12)
    assert 0.0 <= cmd[0] < 0.002


# ---------------------------------------------------------------- the limiter, at a fixed posture

def test_a_constant_shoulder_torque_is_held_at_the_continuous_force():
    """0.35 N m on the shoulder at touch3's centre posture is 2.92 N at the tip (3.3x the continuous 0.88 N).
    Through limit_sustained_joint every 1 ms: the first 94 commands (0.094 s) pass whole, the 95th gets what
    room is left, then the command is scaled so the 1 s exponential mean of |F|^2 stays at 0.88^2: from then
    on the tip force is 0.88 N, tau scaled by 0.30; the 1 s moving RMS of the tip force is 0.88 N from
    t = 1.095 s (one window after the peak; 1.23 N at most before). The compiled write (touch_write) does the
    same, byte for byte."""
    unlimited = np.linalg.norm(exact_tip_force(CENTER, SHOULDER))
    assert unlimited == pytest.approx(2.9237, abs=1e-3)
    assert touchspec.sustained_force_n(np.tile(exact_tip_force(CENTER, SHOULDER), (3000, 1)), 1e-3) \
        == pytest.approx(unlimited)                                    # without the limiter: sustained 2.92 N

    # the device's buffers and the compiled write on a servo block that no HD device drives (writes only)
    d = TouchDevice(library_path="unused", mode="joint")
    sv = load_servo_library()
    servo = sv.elsync_servo_create()
    try:
        _, sample, ls, ms_k, cmd_si, raw_out, wr, path = d.loop_state(running=False)
        assert tk.load_servo_symbols(sv._name)
        rec = tk.TouchRecord(int(servo), sample, sample.view(np.int64), ls, ms_k, cmd_si, raw_out, wr, 1, False)
        sample[tk.W_Q:tk.W_Q + 3] = CENTER                             # the sample the last read would leave
        n = 3000
        ms = np.zeros(1)
        F_py, tau_py, scaled = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=int)
        for k in range(n):
            tau = SHOULDER.copy()
            scaled[k] = limit_sustained_joint(tau, CENTER, ms, wr[tk.WR_ALPHA], wr[tk.WR_CONT2], wr[tk.WR_L1],
                                              wr[tk.WR_L2], wr[tk.WR_DAMP2])
            tau_py[k] = tau
            F_py[k] = exact_tip_force(CENTER, tau)
            assert ms[0] <= CONT * CONT * (1 + 1e-12)
            assert tk.touch_write(rec, SHOULDER, k, 0) == 0
            assert cmd_si.tobytes() == tau.tobytes() and ms_k[0] == ms[0]
            assert raw_out.tobytes() == (tau * 1000.0).tobytes()      # mN m, as sent
    finally:
        sv.elsync_servo_destroy(servo)
    assert ls[tk.LS_SUSTAINED] == scaled.sum()
    first = int(np.argmax(scaled))
    assert first == 94 and scaled[:first].sum() == 0 and scaled[first:].all()   # acts from 0.095 s on
    Fn = np.linalg.norm(F_py, axis=1)
    assert Fn[0] == pytest.approx(unlimited)
    assert CONT < Fn[first] < unlimited                                # the room left, then
    np.testing.assert_allclose(Fn[first + 1:], CONT, rtol=2e-4)      # 0.88 N (damping: +0.0085 % here)
    np.testing.assert_allclose(tau_py[-1], SHOULDER * CONT / unlimited, rtol=2e-3)   # tau scaled by 0.30
    er = touchspec.exponential_rms(F_py, 1e-3)
    mr = touchspec.moving_rms(F_py, 1e-3)
    assert er.max() <= CONT * 1.0002                                   # the limiter's own figure, throughout
    assert mr[first + 1000:].max() <= CONT * 1.0002                    # one window after the peak: at the bound
    assert mr[:first + 1000].max() == pytest.approx(1.23, abs=0.01)    # the window holding the 0.095 s peak


# ---------------------------------------------------------------- a Touch (the C stand-in) running it

def _standin_controls(path):
    lib = ctypes.CDLL(str(path))   # the same handle as the driver's
    protos = {
        "hdStandinSetJoints": (None, [ctypes.POINTER(c_double)]),
        "hdStandinGetLastFrame": (c_ulonglong, [ctypes.POINTER(c_double), ctypes.POINTER(c_double)]),
        "hdStandinSetParams": (None, [ctypes.POINTER(c_double), ctypes.POINTER(c_double), c_double, c_double]),
        "hdStandinSchedulerRunning": (ctypes.c_int, []),
        "hdStandinIsInitialized": (ctypes.c_int, []),
        "hdStandinReset": (ctypes.c_int, []),
    }
    for name, (res, args) in protos.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib


def test_a_touch_holds_a_constant_shoulder_torque_at_the_continuous_force(standin):
    """A TouchDevice in joint mode on the stand-in, held at the centre posture (a hand on the stylus: the
    stand-in's joints set back every frame, no gravity), commanded 0.35 N m on the shoulder every frame for
    3 s or more. What it outputs (its command, and the torque of the stand-in's last frame), seen at the tip
    through J(q)^-T at the frame's joint angles: 2.92 N at first, then held at 0.88 N; the 1 s moving RMS over
    every servo frame (a command held until the next) is at most 0.88 N (1 %) from one window after the
    limiter first acted on (t = 1.1 s when the loop writes every frame), and the limiter scaled most
    commands."""
    lib = _standin_controls(standin)
    assert lib.hdStandinReset() == 1
    lib.hdStandinSetParams(None, Vec3(0.3, 0.3, 0.3), 0.0, 0.0)       # no gravity; damped, should a frame slip
    hold = Vec3(*CENTER)
    lib.hdStandinSetJoints(hold)
    d = TouchDevice(library_path=str(standin), mode="joint", stall_timeout_s=0.1)
    d.start()
    q = np.zeros(3)
    rows = []                                                          # frame, q, command (N m), stand-in (mN m)
    f_out, t_out = Vec3(), Vec3()
    try:
        t0 = time.monotonic()
        acted = None                                                   # the frame of the first scaled command
        # 3 s, and 1.6 s of frames after the limiter first acted (a busy machine may write less often than
        # every frame: the limiter's mean advances one servo period per write, so its start-up allowance of
        # ~95 writes then lasts longer than 95 ms), at most 10 s
        while time.monotonic() - t0 < 10.0:
            assert d.wait_frame() == 0
            assert d.read(q) == 0
            lib.hdStandinSetJoints(hold)
            assert d.write(SHOULDER) == 0
            lib.hdStandinGetLastFrame(f_out, t_out)
            rows.append((d.frame, q.copy(), d.command, np.array(t_out[:])))
            if acted is None and d.sustained_limited:
                acted = d.frame
            if time.monotonic() - t0 > 3.0 and acted is not None and d.frame > acted + 1600:
                break
        counters = d.counters()
    finally:
        d.stop()
    assert not lib.hdStandinIsInitialized()
    frames = np.array([r[0] for r in rows])
    F = np.array([exact_tip_force(r[1], r[2]) for r in rows])
    Fn = np.linalg.norm(F, axis=1)
    assert np.abs(np.array([r[1] for r in rows]) - CENTER).max() < 0.02   # the posture held
    assert Fn[0] == pytest.approx(2.92, abs=0.02)                       # the first commands pass whole
    assert counters["sustained_limited"] > 0.8 * len(rows)              # the limiter acted, on most commands
    assert counters["sustained_limited"] == d.sustained_limited
    tail = slice(len(rows) // 2, None)
    np.testing.assert_allclose(Fn[tail], CONT, rtol=0.01)               # held at 0.88 N
    # what the stand-in's motors got (its last frame, mN m), seen at the tip: the same, frames later
    F_dev = np.linalg.norm([exact_tip_force(r[1], r[3] / 1000.0) for r in rows[len(rows) // 2:]], axis=1)
    assert np.median(np.abs(F_dev - CONT)) < 0.01 * CONT and F_dev.max() <= CONT * 1.01
    # per servo frame: each command goes out from the next frame until the next write
    per_frame = np.repeat(F[:-1], np.maximum(np.diff(frames), 0), axis=0)
    mr = touchspec.moving_rms(per_frame, 1e-3)
    assert mr.max() > 1.0                                               # the first peak, in the first window
    settled = acted - frames[0] + 1050                                  # a window (and a margin) after it
    assert len(mr) > settled + 500
    assert mr[settled:].max() <= CONT * 1.01, mr[settled:].max()        # 1 s RMS at the bound from then on


# ---------------------------------------------------------------- the Touch scenarios stay below it

@pytest.mark.parametrize("sync", [True, False])
def test_the_touch_scenarios_joint_torques_stay_below_the_sustained_limit(sync):
    """The sustained equivalent tip force J^-T tau of every agent's commands (before any clamp) in ch3_exp
    (touch2: the uncommanded elbow hanging, q3 = max(0, q2 - 0.81)) and ch4_exp (J'F: F again) stays under the
    continuous 0.88 N, with 5 % to spare: the limiter would not act in a live run. 2026-12-23: ch3_exp
    0.822 / 0.774 / 0.802 N with sync, 0.762 / 0.755 / 0.767 N without; ch4_exp 0.701 / 0.730 / 0.698 N and
    0.739 / 0.751 / 0.752 N."""
    from conftest import simulated
    from elsync_rt.tune.limits import touch_angles

    for name in ("ch3_exp", "ch4_exp"):
        r = simulated(name, sync)
        for i in range(r.tau.shape[0]):
            F = touchspec.equivalent_tip_force(touch_angles(r.q[i]), r.tau[i])
            if name == "ch4_exp":
                gap = np.linalg.norm(F - r.force[i], axis=1)   # the damping: lambda^2 / sigma_min^2 <= 1.4e-4
                assert np.all(gap <= 3e-4 * np.linalg.norm(r.force[i], axis=1) + 1e-9)
            assert touchspec.sustained_force_n(F, r.scenario.dt) < 0.95 * CONT, (name, i)
