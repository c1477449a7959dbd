"""The device registry: a device type is one file, and the runtime uses only what a device declares.

The headline test defines a toy device in this file, registers it from here (no module of the
package is edited), and runs a live single-agent loop on it through the runtime's device factory:
the config accepts its own setting and refuses it on other types, and the agent treats it by the
protocols it subclasses -- a :class:`devices.SimulatedPlant` is held at ``q0`` and gets the
scenario's disturbance as the world's torque; a plain device gets the disturbance added to its
command.
"""
from __future__ import annotations

import re
import time
from pathlib import Path

from typing import NamedTuple

import numpy as np
import pytest
import yaml
from numba import njit

import devices
from devices import registry
from devices.base import HD_INVALID_VALUE, Device, ServoDriven, SimulatedPlant
from elsync_rt import config
from elsync_rt.jit import cached
from elsync_rt.log.reader import read_log
from elsync_rt.runtime.agent import Agent
from elsync_rt.runtime.devicefactory import build_device
from elsync_rt.runtime.loop import loop_entry

from conftest import CONFIGS
from livehelpers import events, free_ports

ROOT = Path(__file__).resolve().parents[1]


class ToyMotor(Device):
    """Each joint a unit inertia with viscous friction ``damping``, Euler-integrated on the monotonic clock.
    Keeps every command it was given (a test device: it may allocate)."""

    mode = "joint"

    def __init__(self, q0, limits, damping: float):
        self.n = len(q0)
        self.limits = np.asarray(limits, dtype=np.float64)
        self.damping = damping
        self.last_error = None
        self.clamped = 0
        self.q, self.qd = np.array(q0, dtype=np.float64), np.zeros(self.n)
        self.tau, self.world = np.zeros(self.n), np.zeros(self.n)
        self.t = None
        self.commands: list[np.ndarray] = []

    def _advance(self) -> None:
        now = time.monotonic()
        h, self.t = now - self.t, now
        self.qd += h * (self.tau + self.world - self.damping * self.qd)
        self.q += h * self.qd

    def start(self) -> None:
        self.t = time.monotonic()

    def read(self, out: np.ndarray) -> int:
        self._advance()
        out[:] = self.q
        return 0

    def write(self, cmd: np.ndarray) -> int:
        self._advance()
        self.commands.append(np.array(cmd))
        np.clip(cmd, -self.limits, self.limits, out=self.tau)
        return 0

    def stop(self) -> None:
        self.tau.fill(0.0)


class ToyArm(ToyMotor, SimulatedPlant):
    """The same plant, declaring that it is simulated: its state and the world's torque are the runtime's."""

    def __init__(self, *args):
        super().__init__(*args)
        self.held: list[np.ndarray] = []
        self.disturbances: list = []

    def set_state(self, q, qd=None) -> None:
        self.q[:] = q
        self.qd[:] = 0.0 if qd is None else qd
        self.held.append(np.array(q))

    def set_disturbance(self, tau_ext=None) -> None:
        self.world[:] = 0.0 if tau_ext is None else tau_ext
        self.disturbances.append(None if tau_ext is None else np.array(tau_ext))

    def true_state(self):
        return self.q.copy(), self.qd.copy()


class ToyRecord(NamedTuple):
    """``CompiledToyMotor``'s arrays for its compiled kernels: ``state`` = q, qd, tau (n each), then t (ns, as a
    float) and the count of compiled reads and writes."""

    state: np.ndarray
    limits: np.ndarray
    damping: float


@njit
def _toy_advance(rec, now_ns):
    n = rec.limits.shape[0]
    s = rec.state
    h = (now_ns - s[3 * n]) / 1e9
    s[3 * n] = now_ns
    for i in range(n):
        s[n + i] += h * (s[2 * n + i] - rec.damping * s[n + i])
        s[i] += h * s[n + i]


@njit
def toy_read(rec, now_ns, out):
    _toy_advance(rec, now_ns)
    n = rec.limits.shape[0]
    for i in range(n):
        out[i] = rec.state[i]
    rec.state[3 * n + 1] += 1
    return 0


@njit
def toy_write(rec, cmd, tick, now_ns):
    _toy_advance(rec, now_ns)
    n = rec.limits.shape[0]
    for i in range(n):
        if not np.isfinite(cmd[i]):
            return HD_INVALID_VALUE
        rec.state[2 * n + i] = min(max(cmd[i], -rec.limits[i]), rec.limits[i])
    rec.state[3 * n + 2] += 1
    return 0


@njit
def toy_halt(rec, code):
    n = rec.limits.shape[0]
    for i in range(n):
        rec.state[2 * n + i] = 0.0


class CompiledToyMotor(Device):
    """``ToyMotor``'s plant with compiled kernels for the loop (``registry.LoopKernels``); its Python
    ``read``/``write`` (the start barrier's, the stop's) call the same kernels."""

    mode = "joint"

    def __init__(self, q0, limits, damping: float):
        self.n = len(q0)
        self.limits = np.asarray(limits, dtype=np.float64)
        self.damping = damping
        self.last_error = None
        self.clamped = 0
        self.state = np.zeros(3 * self.n + 3)
        self.state[:self.n] = q0
        self.record = ToyRecord(self.state, self.limits, float(damping))
        self.python_calls = 0

    def start(self) -> None:
        self.state[3 * self.n] = time.monotonic_ns()

    def read(self, out: np.ndarray) -> int:
        self.python_calls += 1
        return toy_read(self.record, time.monotonic_ns(), out)

    def write(self, cmd: np.ndarray) -> int:
        self.python_calls += 1
        return toy_write(self.record, cmd, 0, time.monotonic_ns())

    def stop(self) -> None:
        toy_halt(self.record, 0)

    def loop_record(self) -> ToyRecord:
        return self.record


def _toy_type(cls) -> registry.DeviceType:
    return registry.DeviceType(
        "toy", "toy arm", cls,
        lambda setup: cls(setup.q0, setup.limits, setup.settings.get("damping", 1.0)),
        settings={"damping": registry.Setting("number", minimum=0.0, maximum=100.0)},
        loop_kernels=registry.LoopKernels(ToyRecord, toy_read, toy_write, toy_halt)
        if cls is CompiledToyMotor else None)


@pytest.fixture(params=[ToyArm, ToyMotor, CompiledToyMotor], ids=["simulated", "plain", "compiled"])
def toy(request):
    dtype = registry.register(_toy_type(request.param))
    yield dtype
    registry.unregister(dtype.name)


def _single_agent(tmp_path: Path, device: dict) -> Path:
    """ch3_exp cut to agent 1 alone (no links) on a free loopback port, with a disturbance at 0.1-0.2 s."""
    data = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())
    data["agents"] = [{**data["agents"][0], "address": f"127.0.0.1:{free_ports(1)[0]}"}]
    data["links"] = []
    data["disturbances"] = [{"agent": 1, "axis": 1, "start": 0.1, "stop": 0.2, "amplitude": 0.05}]
    data["device"] = {**data["device"], **device}
    data["network"] = {"watchdog_overruns": 500, "start_delay": 0.1}
    path = tmp_path / "one.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_device_registered_from_a_test_runs_a_live_agent(tmp_path, toy):
    scen = config.load(_single_agent(tmp_path, {"type": "toy", "damping": 2.0}))
    agent = Agent(scen, 1, str(tmp_path / "a1.mcap"), realtime=False, start_timeout_s=10.0)
    dev = agent.device
    assert type(dev) is toy.device_class and dev.damping == 2.0
    assert agent.run(0.4) == 0, agent.faulted
    log = read_log(tmp_path / "a1.mcap")
    states = list(log.topics["/agent/1/state"].messages)
    assert len(states) > 100
    stop = [e for e in events(log, 1) if e["kind"] == "stop"]
    assert stop and stop[-1]["detail"]["reason"] == "end of run"
    if toy.loop_kernels is not None:
        # the loop ran the type's own compiled kernels: a read and a write per tick, none through Python
        n = dev.n
        assert int(dev.state[3 * n + 1]) >= len(states) and int(dev.state[3 * n + 2]) >= len(states)
        assert dev.python_calls < 0.2 * len(states)  # the barrier's and the warm-up's only
        assert np.array_equal(dev.state[2 * n:3 * n], np.zeros(n))  # the stop's zero output
        # on the loop's own copy for this record class (a test's), kept in numba's cache for the next run
        assert agent.loop.entry is not loop_entry(scen.spec) and cached(agent.loop.entry)
    else:
        # what the device was told (after the warm-up's zero command) is the logged torque, tick by tick
        sent = np.array(dev.commands[1:1 + len(states)])
        assert np.array_equal(sent, np.array([s["tau"] for s in states]))
    q0 = scen.agents[0].q0
    t = np.array([s["t"] for s in states])
    tau0 = np.array([s["tau"][0] for s in states])
    on = int(np.searchsorted(t, 0.1))          # the first tick of the pulse
    step = tau0[on] - tau0[on - 1]
    if toy.simulated_plant:
        # held at q0 before t = 0; the pulse went to the plant as the world's torque, then was cleared
        assert dev.held and np.array_equal(dev.held[-1], q0)
        assert np.allclose(states[0]["q"], q0, atol=1e-6)
        pulses = [d for d in dev.disturbances if d is not None]
        assert pulses and np.array_equal(pulses[0], [0.05, 0.0]) and dev.disturbances[-1] is None
        assert abs(step) < 0.01                # the command itself does not jump
    else:
        # a real device: the pulse is added to the command it is sent
        assert not hasattr(dev, "held")
        assert abs(step - 0.05) < 0.01


def test_the_config_checks_a_device_type_by_its_declared_settings(tmp_path, toy):
    assert "toy" in registry.names() and "damping" in registry.section_keys()
    scen = config.load(_single_agent(tmp_path, {"type": "toy", "damping": 2.0}))
    assert scen.agents[0].device.clock == "timer"          # not servo-driven: the timer drives the loop
    dev = build_device(scen, scen.agents[0])
    assert isinstance(dev, toy.device_class) and np.array_equal(dev.limits, [0.2, 0.35])

    def refused(device: dict) -> str:
        with pytest.raises(config.ConfigError) as exc:
            config.load(_single_agent(tmp_path, device))
        return str(exc.value)

    assert re.search(r"device\.damping: only a toy arm \(device\.type: toy\) has this setting",
                     refused({"type": "sim", "damping": 2.0}))
    assert "device.damping: expected a number <= 100.0" in refused({"type": "toy", "damping": 1e3})
    assert "device.stall_timeout: only a Touch (device.type: touch) has this setting" in \
        refused({"type": "toy", "stall_timeout": 0.1})
    assert "device.clock: expected one of timer, got 'device'" in refused({"type": "toy", "clock": "device"})
    assert "device.type: expected one of sim, touch, toy, got 'toi'" in refused({"type": "toi"})


def test_without_its_registration_the_type_is_unknown(tmp_path):
    with pytest.raises(config.ConfigError, match=r"device\.type: expected one of sim, touch, got 'toy'"):
        config.load(_single_agent(tmp_path, {"type": "toy"}))
    with pytest.raises(config.ConfigError, match=r"device\.damping: unknown key"):
        config.load(_single_agent(tmp_path, {"damping": 2.0}))


def test_the_builtin_types_declare_their_settings_and_abilities():
    sim, touch = registry.get("sim"), registry.get("touch")
    assert registry.names()[:2] == ("sim", "touch") and registry.DEFAULT_TYPE == "sim"
    assert sim.device_class is devices.SimDevice and touch.device_class is devices.TouchDevice
    assert sim.simulated_plant and not sim.servo_driven and sim.clocks == ("timer",)
    assert touch.servo_driven and not touch.simulated_plant and touch.clocks == ("device", "timer")
    assert set(sim.settings) == {"encoder_resolution"}
    assert {"library", "name", "command_timeout", "stall_timeout", "force_error_limit", "calibrate"} <= \
        set(touch.settings)
    assert touch.vendor_limits.joint_torque_nm == (0.200, 0.350, 0.200) and touch.vendor_limits.force_n == 3.3
    # every Touch setting becomes a TouchDevice keyword of the type the constructor takes
    kw = touch.keywords({"library": "x.so", "stall_timeout": 0.1, "force_error_limit": 3, "calibrate": False})
    assert kw == {"library_path": "x.so", "stall_timeout_s": 0.1, "force_error_limit": 3, "calibrate": False}
    assert type(kw["force_error_limit"]) is int


def test_registering_a_taken_name_or_a_non_device_is_refused():
    with pytest.raises(ValueError, match="already registered"):
        registry.register(registry.DeviceType("sim", "toy", ToyArm, lambda s: None))
    with pytest.raises(TypeError, match="Device subclass"):
        registry.DeviceType("toy", "toy", object, lambda s: None)
    with pytest.raises(ValueError, match="a key of every device"):
        registry.DeviceType("toy", "toy", ToyArm, lambda s: None, settings={"mode": registry.Setting("text")})
    # build must return the class whose protocols the runtime relies on
    wrong = registry.DeviceType("toy", "toy", ToyArm, lambda s: ToyMotor([0.0], [1.0], 1.0))
    with pytest.raises(TypeError, match="returned ToyMotor, not a ToyArm"):
        wrong.make(None)


def test_the_protocols_are_nominal():
    """A device has an optional ability by declaring its protocol, not by having a method of that name."""
    class LooksSimulated(ToyMotor):
        def set_state(self, q, qd=None):
            pass

    assert not isinstance(LooksSimulated([0.0], [1.0], 1.0), SimulatedPlant)
    assert issubclass(devices.SimDevice, SimulatedPlant) and issubclass(devices.TouchDevice, ServoDriven)


def test_the_runtime_probes_no_device_attribute():
    """The agent decides by the named protocols; config and factory read device types from the registry."""
    agent = (ROOT / "elsync_rt/runtime/agent.py").read_text()
    assert not re.search(r"(has|get)attr\((self\.)?dev(ice)?\b", agent)
    for path in ("elsync_rt/runtime/agent.py", "elsync_rt/runtime/devicefactory.py", "elsync_rt/config.py"):
        text = (ROOT / path).read_text()
        assert not re.search(r"""["'](sim|touch)["']""", text), f"{path} spells a device type"


def test_launch_refuses_a_device_that_is_no_simulated_plant(tmp_path):
    """`elsync launch` runs every agent on this machine with simulated plants: it asks the registry."""
    from elsync_rt.runtime.launch import LaunchError, launch

    dtype = registry.register(_toy_type(ToyMotor))
    try:
        scen = config.load(_single_agent(tmp_path, {"type": "toy", "damping": 2.0}))
        with pytest.raises(LaunchError, match="launch uses simulated devices, got device type toy"):
            launch(str(tmp_path / "one.yaml"), scen, tmp_path / "out", realtime=False, quiet=True)
    finally:
        registry.unregister(dtype.name)
