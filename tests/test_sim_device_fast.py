"""SimDevice's fast path (one compiled call per read / write, ``elsync_rt.runtime.simkernel``) against its
stepper path (the previous implementation: ``_advance`` calling devicefactory's ``stepper`` closure, then
``quantize`` / ``fk`` / the clamp in Python), bit for bit.

Both devices are built from the same :func:`plant_model` (the same compiled Heun, parameters, geometry and
jacobian) and driven by the same script of clock steps (zero, backwards, ~1 ms, a 100 ms stall, longer than
``max_gap``), commands (inside and beyond the limits), disturbances and state placements. Every return
code, reading, state, counter and latched fault must be identical (``array_equal`` on float64: bitwise,
up to the sign of zero, which no arithmetic here produces differently).
"""
from __future__ import annotations

import zlib

import numpy as np
import pytest

from devices import SimDevice
from devices.base import DEV_NONFINITE_STATE, DEV_NOT_STARTED, DEV_PLANT_EXCEPTION, HD_INVALID_VALUE
from devices.sim import TOUCH_JOINT_QUANTUM_RAD, SimKernels
from elsync_rt import config
from elsync_rt.runtime.devicefactory import build_device, plant_model
from test_devices import allocations

CONFIGS = {"planar2": "configs/ch3_sim.yaml", "touch2": "configs/ch3_exp.yaml",
           "planar3": "configs/ch5_sim.yaml", "touch3": "configs/ch4_exp.yaml"}


class FakeClock:
    def __init__(self, t=64.0):
        self.t = t

    def __call__(self):
        return self.t


def _scenario(model):
    scen = config.load(CONFIGS[model])
    return scen, scen.agents[0]


def _pair(model, mode, quantum, max_gap=1.0, limits=None):
    """(fast, reference, clock of fast, clock of reference): the same plant, two paths."""
    scen, agent = _scenario(model)
    devs, clocks = [], []
    for fast in (True, False):
        plant = plant_model(scen, agent)     # each device its own scratch, as in a run
        clk = FakeClock()
        n = len(agent.device.force_limit) if mode == "cartesian" else len(agent.q0)
        lim = limits if limits is not None else np.full(n, 0.3 if mode == "joint" else 2.0)
        d = SimDevice(plant.dynamics, agent.q0, limits=lim, mode=mode,
                      fk=plant.fk if mode == "cartesian" else None,
                      jacobian=plant.jacobian if mode == "cartesian" else None,
                      quantum_rad=quantum, clock=clk, max_gap=max_gap, stepper=plant.stepper,
                      kernels=plant.sim_kernels if fast else None)
        assert (d._kread is not None) == fast
        devs.append(d)
        clocks.append(clk)
    return devs[0], devs[1], clocks[0], clocks[1]


def _same(a, b):
    qa, qda = a.true_state()
    qb, qdb = b.true_state()
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(qda, qdb)
    np.testing.assert_array_equal(a.command, b.command)
    assert (a.t == b.t) or (np.isnan(a.t) and np.isnan(b.t))
    assert a.substeps == b.substeps
    assert a.time_dropped == b.time_dropped
    assert a.clamped == b.clamped
    assert a.last_error == b.last_error


def _script(rng, fast, ref, cf, cr, n_ops, n_cmd, n_q, max_gap):
    """Random operations on both devices; everything compared after each."""
    oa, ob = np.zeros(fast.n), np.zeros(ref.n)
    for _ in range(n_ops):
        u = rng.random()
        if u < 0.08:
            dt = 0.0
        elif u < 0.12:
            dt = -rng.random() * 1e-3                       # the clock went backwards
        elif u < 0.15:
            dt = rng.random() * 0.1                         # a VM stall
        elif u < 0.16:
            dt = max_gap + rng.random() * 3.0               # longer than max_gap: dropped
        else:
            dt = rng.uniform(0.5e-3, 2.5e-3)
        cf.t += dt
        cr.t = cf.t
        op = rng.random()
        if op < 0.45:
            ra, rb = fast.read(oa), ref.read(ob)
            assert ra == rb
            np.testing.assert_array_equal(oa, ob)
        elif op < 0.9:
            cmd = rng.normal(size=n_cmd) * (0.2 if fast.mode == "joint" else 1.5)
            assert fast.write(cmd) == ref.write(cmd)
        elif op < 0.96:
            d = None if rng.random() < 0.3 else rng.normal(size=n_q) * 0.05
            fast.set_disturbance(d)
            ref.set_disturbance(d)
        else:
            q = np.asarray(ref.true_state()[0]) + rng.normal(size=n_q) * 0.01
            qd = None if rng.random() < 0.5 else rng.normal(size=n_q) * 0.1
            fast.set_state(q, qd)
            ref.set_state(q, qd)
        _same(fast, ref)


CASES = [(m, "joint") for m in CONFIGS] + [("planar3", "cartesian"), ("touch3", "cartesian")]


@pytest.mark.parametrize("model,mode", CASES)
@pytest.mark.parametrize("quantum", [None, TOUCH_JOINT_QUANTUM_RAD, 1e-3])
def test_fast_path_is_bitwise_the_stepper_path(model, mode, quantum):
    rng = np.random.default_rng(zlib.crc32(repr((model, mode, quantum)).encode()))
    max_gap = 0.05 if quantum == 1e-3 else 1.0
    fast, ref, cf, cr = _pair(model, mode, quantum, max_gap=max_gap)
    out = np.zeros(fast.n)
    assert fast.read(out) == ref.read(out) == DEV_NOT_STARTED
    assert fast.write(np.zeros(fast.n)) == ref.write(np.zeros(fast.n)) == DEV_NOT_STARTED
    fast.start()
    ref.start()
    _same(fast, ref)
    _script(rng, fast, ref, cf, cr, 600, fast.n, fast.n_q, max_gap)
    assert fast.last_error is None
    assert fast.substeps > 600 and fast.time_dropped > 0 and fast.clamped > 0
    # stop and start again: the same reset on both
    fast.stop(); ref.stop()
    assert fast.read(out) == ref.read(out) == DEV_NOT_STARTED
    fast.start(); ref.start()
    _same(fast, ref)
    _script(rng, fast, ref, cf, cr, 50, fast.n, fast.n_q, max_gap)


@pytest.mark.parametrize("model,mode", [("touch2", "joint"), ("touch3", "cartesian")])
def test_nonfinite_state_latches_as_before(model, mode):
    fast, ref, cf, cr = _pair(model, mode, TOUCH_JOINT_QUANTUM_RAD)
    fast.start(); ref.start()
    cf.t += 1e-3; cr.t = cf.t
    big = np.full(fast.n_q, 1e300)
    fast.set_state(fast.true_state()[0], big)        # q' ~ 1e300: q overflows within a step
    ref.set_state(ref.true_state()[0], big)
    cf.t += 1e-3; cr.t = cf.t
    out_a, out_b = np.full(fast.n, 7.0), np.full(ref.n, 7.0)
    ra, rb = fast.read(out_a), ref.read(out_b)
    assert ra == rb == DEV_NONFINITE_STATE
    np.testing.assert_array_equal(out_a, out_b)      # untouched
    assert fast.last_error == ref.last_error
    assert "became non-finite at t=" in fast.last_error[2]
    _same(fast, ref)
    cf.t += 1e-3; cr.t = cf.t
    assert fast.write(np.zeros(fast.n)) == ref.write(np.zeros(ref.n)) == DEV_NONFINITE_STATE
    assert fast.read(out_a) == DEV_NONFINITE_STATE
    _same(fast, ref)
    fast.stop(); ref.stop(); fast.start(); ref.start()
    assert fast.read(out_a) == 0 and fast.last_error is None


def test_nonfinite_state_latches_in_write_and_set_disturbance():
    for op in ("write", "set_disturbance"):
        fast, ref, cf, cr = _pair("planar3", "joint", None)
        fast.start(); ref.start()
        inf = np.full(fast.n_q, np.inf)
        fast.set_disturbance(inf); ref.set_disturbance(inf)   # the world's torque becomes infinite
        cf.t += 1e-3; cr.t = cf.t
        if op == "write":
            assert fast.write(np.zeros(3)) == ref.write(np.zeros(3)) == DEV_NONFINITE_STATE
        else:
            fast.set_disturbance(None); ref.set_disturbance(None)
        assert fast.last_error == ref.last_error and fast.last_error[0] == DEV_NONFINITE_STATE
        _same(fast, ref)


def test_encoder_overflow_latches_as_before():
    fast, ref, cf, cr = _pair("planar2", "joint", 1e-10)
    fast.start(); ref.start()
    q = np.full(fast.n_q, 1e300)                     # finite, but q / quantum overflows
    fast.set_state(q); ref.set_state(q)
    cf.t += 1e-3; cr.t = cf.t
    out_a, out_b = np.zeros(fast.n), np.zeros(ref.n)
    assert fast.read(out_a) == ref.read(out_b) == DEV_NONFINITE_STATE
    assert "encoder reading overflowed" in fast.last_error[2]
    np.testing.assert_array_equal(out_a, out_b)
    _same(fast, ref)


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
def test_nonfinite_command_latches_as_before(mode):
    fast, ref, cf, cr = _pair("touch3", mode, None)
    fast.start(); ref.start()
    n = fast.n
    assert fast.write(np.full(n, 0.1)) == ref.write(np.full(n, 0.1)) == 0
    cf.t += 1e-3; cr.t = cf.t
    bad = np.zeros(n); bad[1] = np.nan
    assert fast.write(bad) == ref.write(bad) == HD_INVALID_VALUE
    assert fast.last_error == ref.last_error == (HD_INVALID_VALUE, "HD_INVALID_VALUE", "non-finite command")
    assert np.all(fast.command == 0)
    _same(fast, ref)                                  # advanced under the old command before the check
    cf.t += 1e-3; cr.t = cf.t
    out = np.zeros(n)
    assert fast.read(out) == HD_INVALID_VALUE


def test_factory_builds_the_fast_path():
    scen, agent = _scenario("touch2")
    d = build_device(scen, agent)
    assert isinstance(plant_model(scen, agent).sim_kernels, SimKernels)
    assert d._kread is not None
    d.start()
    out = np.zeros(d.n)
    assert d.read(out) == 0 and d.write(np.zeros(d.n)) == 0


def test_bad_kernels_argument():
    with pytest.raises(TypeError):
        SimDevice(lambda q, qd, tau: 0 * q, [0.0], limits=1.0, kernels=(1, 2, 3, ()))


def test_fast_read_write_do_not_allocate():
    fast, _, cf, _ = _pair("touch2", "joint", TOUCH_JOINT_QUANTUM_RAD)
    fast.start()
    out, cmd = np.zeros(fast.n), np.array([0.05, -0.02])

    def tick():
        cf.t += 1e-3
        fast.read(out)
        fast.write(cmd)
    _, grown, peak = allocations(tick)
    assert grown <= 64 and peak < 600, (grown, peak)   # the fake clock's own float stays


def test_jacobian_exception_latches_as_before():
    """Cartesian mode: a jacobian that raises is a plant exception, latched alike (clock and counters too)."""
    fast, ref, cf, cr = _pair("touch3", "cartesian", None)
    for d in (fast, ref):
        jac, calls = d._jac, [0]

        def bad(q, jac=jac, calls=calls):
            calls[0] += 1
            if calls[0] > 3:
                raise ZeroDivisionError("jacobian broke")
            return jac(q)
        d._jac = bad
    fast.start(); ref.start()
    out = np.zeros(3)
    for _ in range(6):
        cf.t += 1.5; cr.t = cf.t                      # beyond max_gap: counted in time_dropped
        assert fast.write(np.full(3, 0.5)) == ref.write(np.full(3, 0.5))
        assert fast.read(out) == ref.read(out)
        _same(fast, ref)
    assert fast.last_error[0] == DEV_PLANT_EXCEPTION and "jacobian broke" in fast.last_error[2]


@pytest.mark.parametrize("model", ["touch3", "planar2"])
def test_placing_the_plant_does_not_integrate_the_pause_before(model):
    """``set_state`` after a long pause (the arm let go under gravity while a caller got ready): the clock
    moves to now and nothing of the pause is integrated -- its motion is replaced, and integrating it could
    only fault (a plant that falls into a singular posture). Both paths, and the compiled loop's placing."""
    from elsync_rt.runtime.simkernel import SimRecord, sim_record_place

    fast, ref, cf, cr = _pair(model, "joint", TOUCH_JOINT_QUANTUM_RAD)
    fast.start(); ref.start()
    steps0 = fast.substeps
    cf.t += 0.7; cr.t = cf.t                          # 0.7 s with no call
    q = np.asarray(fast.true_state()[0]) + 0.1
    fast.set_state(q); ref.set_state(q)
    assert fast.substeps == ref.substeps == steps0    # nothing integrated
    assert fast.t == ref.t == cf.t and fast.time_dropped == 0.0
    np.testing.assert_array_equal(fast.true_state()[0], q)
    np.testing.assert_array_equal(fast.true_state()[1], np.zeros(fast.n_q))
    _same(fast, ref)
    cf.t += 1e-3; cr.t = cf.t                         # then one ordinary step from rest at q
    oa, ob = np.zeros(fast.n), np.zeros(ref.n)
    assert fast.read(oa) == ref.read(ob) == 0 and fast.substeps == steps0 + 1
    _same(fast, ref)
    # the loop's kernel on the fast device's own buffers: the same placing
    cf.t += 0.7
    t_ns = int(round(cf.t * 1e9))
    steps = fast.substeps
    sim_record_place(SimRecord(*fast._kargs), t_ns, q - 0.05)
    assert fast.substeps == steps and fast.t == t_ns / 1e9
    np.testing.assert_array_equal(fast.true_state()[0], q - 0.05)
    np.testing.assert_array_equal(fast.true_state()[1], np.zeros(fast.n_q))
    sim_record_place(SimRecord(*fast._kargs), t_ns - 1000, q)          # an earlier clock: time never goes back
    assert fast.t == t_ns / 1e9
