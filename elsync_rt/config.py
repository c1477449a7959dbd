"""Scenario configuration: one YAML schema, validated once into frozen dataclasses.

Every error is a :class:`ConfigError` whose text is one line naming the file,
the key and what was expected. Nothing from a config is ever evaluated as
code: signals are data (offset + sine terms, see ``signals.py``).

Top-level keys (docs/configuration.md has the full reference):
  name, law, model, dt, duration, alpha, sync, units, integration, desired,
  gains, subtask, agents, links, disturbances, network, live
"""
from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import devices

from . import models
from .control import registry
from .control.law import LawSpec
from .models.signals import TERM_WIDTH, lower_bound, rate_bound
from .paths import read_text


class ConfigError(ValueError):
    """A configuration problem: ``file: key: what was expected``."""

    def __init__(self, file: str, key: str, message: str):
        self.file, self.key, self.message = file, key, message
        super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


GAIN_VECTOR_KEYS = ("k1", "k2", "kf", "gamma", "beta", "gamma_b", "gamma_y", "k3", "k4")
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}


@dataclass(frozen=True)
class Signal:
    """Packed signal (see signals.py): offset (d,), terms (K, 5); SI units."""

    offset: np.ndarray
    terms: np.ndarray


@dataclass(frozen=True)
class DeviceConfig:
    """An agent's ``device:`` section (the config's ``device:``, the agent's own keys on top), validated.

    The keys of every device are fields; the keys only its type accepts (``devices.registry``:
    ``DeviceType.settings``, e.g. a Touch's ``library``) are ``settings``, as the config gives them.
    """

    type: str = devices.registry.DEFAULT_TYPE  # a registered device type (devices.registry)
    mode: str = "joint"  # "joint" (commands N m, reads rad) or "cartesian" (commands N, reads m)
    clock: str = "timer"  # "timer" (the agent's), or "device": a servo-driven device's frames drive the loop
    #                       (what the config gives such a device when it names no clock)
    torque_limit: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) N m per joint; inf = unlimited
    force_limit: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (m,) N per task axis; inf = unlimited
    settings: Mapping[str, Any] = field(default_factory=dict)  # the type's own keys (a copy: read, never write)

    @property
    def cartesian(self) -> bool:
        return self.mode == "cartesian"

    @property
    def limits(self) -> np.ndarray:
        """The command limits of the device's mode (N or N m per axis; inf = unlimited)."""
        return self.force_limit if self.cartesian else self.torque_limit


@dataclass(frozen=True)
class Agent:
    id: int
    q0: np.ndarray  # rad
    params: np.ndarray  # true plant parameters (simulation, simulated device)
    geometry: np.ndarray
    theta_hat0: np.ndarray  # initial estimate or constant best guess (LawSpec.theta_hat_source)
    b_hat0: np.ndarray
    gains: np.ndarray  # (N_GAIN_ROWS, m), rows per control/gains.py
    gamma_theta: np.ndarray  # (P,)
    address: tuple[str, int] | None
    device: DeviceConfig  # its limits: devices clamp to them; so does the simulator


@dataclass(frozen=True)
class FaultInjection:
    """``network.inject``: faults the live agents' sends add on purpose (probabilities per datagram)."""

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class NetworkConfig:
    """``network``: the live agents' settings (the simulator reads none of them), validated at load."""

    peer_timeout: float = 0.25  # s of silence before a peer leaves the sync sums (it rejoins when it returns)
    key_file: str | None = None  # the deployment key's file (relative: to the config's folder), or
    key_env: str | None = None  # the environment variable that holds it
    start_delay: float = 0.5  # s between the reference's START and t = 0
    watchdog_overruns: int = 100  # overrun ticks in the last 1000 that stop the agent (output zeroed)
    max_rtt: float = 1.0  # s; clock exchanges slower than this are ignored
    inject: FaultInjection | None = None  # network faults, for tests; None: none
    drain_max: int = 64  # datagrams read per tick at most, and
    drain_budget_us: float = 150.0  # us spent reading and checking them: the rest waits, or the kernel drops it


@dataclass(frozen=True)
class Link:
    sender: int
    receiver: int
    delay: Signal  # seconds
    rate_bound: float  # d_ij >= sup |dT/dt|
    k3: np.ndarray
    k4: np.ndarray


@dataclass(frozen=True)
class Disturbance:
    agent: int
    axis: int  # 0-based axis of the law's error space (joint, or task axis)
    start: float
    stop: float
    amplitude: float  # N m (joint) or N (task space)


@dataclass(frozen=True)
class TuneTarget:
    """One number a live change of a tunable key writes: ``array`` of agent ``agent`` at ``index``.

    ``array`` is ``gains`` (index: gain row of ``control.gains``, axis), ``gamma_theta`` (index: parameter)
    or ``k3`` / ``k4`` (index: the link's index in ``Scenario.links``, axis; the agent is its receiver)."""

    agent: int
    array: str
    index: tuple[int, ...]


@dataclass(frozen=True)
class Tunable:
    """A key of ``live.tunable``: its bounds, the config's value and the numbers a change writes."""

    key: str
    lo: float
    hi: float
    value: float
    targets: tuple[TuneTarget, ...]

    def targets_of(self, agent_id: int) -> tuple[TuneTarget, ...]:
        return tuple(t for t in self.targets if t.agent == agent_id)


@dataclass(frozen=True)
class Scenario:
    source: str
    name: str
    law: str
    model: str
    dt: float
    duration: float
    alpha: float
    sync: bool
    substeps: int
    desired: Signal
    agents: tuple[Agent, ...]
    links: tuple[Link, ...]
    disturbances: tuple[Disturbance, ...]
    subtask: np.ndarray  # (2, n): weights, direction*gain
    network: NetworkConfig = field(default_factory=NetworkConfig)
    raw: dict = field(default_factory=dict)  # the resolved YAML, for the /config log topic
    tunable: tuple[Tunable, ...] = ()  # live.tunable: what a live client may change, within bounds

    def tunable_key(self, key: str) -> Tunable | None:
        return next((tk for tk in self.tunable if tk.key == key), None)

    @property
    def spec(self) -> LawSpec:
        """The law's registry entry (``control.registry``)."""
        return registry.get(self.law)

    @property
    def task_space(self) -> bool:
        return self.spec.task_space

    @property
    def model_info(self) -> models.ModelInfo:
        return models.MODELS[self.model]

    @property
    def error_dim(self) -> int:
        return self.model_info.n_task if self.task_space else self.model_info.n_dof

    def agent_index(self, agent_id: int) -> int:
        for i, a in enumerate(self.agents):
            if a.id == agent_id:
                return i
        raise KeyError(agent_id)

    def in_links(self, agent_id: int) -> tuple[int, ...]:
        """Indices into ``links`` of the links that deliver to ``agent_id``."""
        return tuple(k for k, l in enumerate(self.links) if l.receiver == agent_id)

    def with_overrides(self, *, sync: bool | None = None, duration: float | None = None) -> "Scenario":
        from dataclasses import replace

        out = self
        if sync is not None:
            out = replace(out, sync=sync)
        if duration is not None:
            if not (math.isfinite(duration) and duration > 0):
                raise ConfigError(self.source, "--duration", f"expected a positive number of seconds, got {duration}")
            out = replace(out, duration=float(duration))
        return out


# ---------------------------------------------------------------- validation helpers
class _Ctx:
    def __init__(self, file: str):
        self.file = file

    def fail(self, key: str, message: str):
        raise ConfigError(self.file, key, message)

    def mapping(self, node: Any, key: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(node, dict):
            self.fail(key or "top level", f"expected a mapping, got {_kind(node)}")
        for k in node:
            if not isinstance(k, str) or k not in allowed:
                shown = k if isinstance(k, str) and k.isprintable() and k.strip() == k and k else repr(k)
                self.fail(_join(key, shown), f"unknown key (expected one of: {', '.join(allowed)})")
        for k in required:
            if k not in node:
                self.fail(_join(key, k), "missing required key")
        return node

    def number(self, node: Any, key: str, *, minimum: float | None = None, positive: bool = False,
               maximum: float | None = None, below: float | None = None) -> float:
        if isinstance(node, bool) or not isinstance(node, (int, float)):
            self.fail(key, f"expected a number, got {_kind(node)}")
        v = float(node)
        if not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {node}")
        if positive and v <= 0:
            self.fail(key, f"expected a positive number, got {node}")
        if minimum is not None and v < minimum:
            self.fail(key, f"expected a number >= {minimum}, got {node}")
        if maximum is not None and v > maximum:
            self.fail(key, f"expected a number <= {maximum}, got {node}")
        if below is not None and v >= below:
            self.fail(key, f"expected a number < {below}, got {node}")
        return v

    def integer(self, node: Any, key: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
        if isinstance(node, bool) or not isinstance(node, int):
            self.fail(key, f"expected an integer, got {_kind(node)}")
        if minimum is not None and node < minimum:
            self.fail(key, f"expected an integer >= {minimum}, got {node}")
        if maximum is not None and node > maximum:
            self.fail(key, f"expected an integer <= {maximum}, got {node}")
        return int(node)

    def vector(self, node: Any, key: str, length: int, why: str, *, minimum: float | None = None,
               positive: bool = False) -> np.ndarray:
        if isinstance(node, (int, float)) and not isinstance(node, bool):
            node = [node] * length  # a scalar gain means the same on every axis
        if not isinstance(node, list):
            self.fail(key, f"expected a list of {length} numbers ({why}), got {_kind(node)}")
        if len(node) != length:
            self.fail(key, f"expected a list of {length} numbers ({why}), got {len(node)}")
        return np.array([self.number(v, f"{key}[{i}]", minimum=minimum, positive=positive)
                         for i, v in enumerate(node)], dtype=float)

    def choice(self, node: Any, key: str, options) -> str:
        if not isinstance(node, str) or node not in options:
            self.fail(key, f"expected one of {', '.join(options)}, got {node!r}")
        return node


def _kind(node: Any) -> str:
    if node is None:
        return "nothing (null)"
    return {dict: "a mapping", list: "a list", str: f"the string {node!r}", bool: f"the boolean {node}"}.get(
        type(node), f"{type(node).__name__} {node!r}")


def _join(key: str, sub: str) -> str:
    return f"{key}.{sub}" if key else sub


# ---------------------------------------------------------------- signals
TERM_KEYS = ("amp", "freq", "phase", "ramp", "wave")


def _signal_terms(ctx: _Ctx, node: Any, key: str, component: int, scale: float, allow_ramp: bool) -> list:
    if not isinstance(node, list):
        ctx.fail(key, f"expected a list of terms, got {_kind(node)}")
    rows = []
    for i, term in enumerate(node):
        k = f"{key}[{i}]"
        ctx.mapping(term, k, TERM_KEYS, ("amp",))
        wave = ctx.choice(term.get("wave", "sin"), _join(k, "wave"), ("sin", "cos"))
        ramp = ctx.number(term.get("ramp", 0.0), _join(k, "ramp"), minimum=0.0)
        if ramp and not allow_ramp:
            ctx.fail(_join(k, "ramp"), "a delay has no ramp (its rate bound d_ij must be exact)")
        phase = ctx.number(term.get("phase", 0.0), _join(k, "phase"))
        if wave == "cos":
            phase += math.pi / 2
        rows.append([component, ctx.number(term["amp"], _join(k, "amp")) * scale,
                     ctx.number(term.get("freq", 0.0), _join(k, "freq"), minimum=0.0), phase, ramp])
    return rows


def _vector_signal(ctx: _Ctx, node: Any, key: str, dim: int, scale: float, why: str) -> Signal:
    """A list of ``dim`` components, each a number or {offset, terms}."""
    if not isinstance(node, list) or len(node) != dim:
        ctx.fail(key, f"expected a list of {dim} components ({why}), got "
                      f"{len(node) if isinstance(node, list) else _kind(node)}")
    offset = np.zeros(dim)
    rows: list = []
    for c, comp in enumerate(node):
        k = f"{key}[{c}]"
        if isinstance(comp, (int, float)) and not isinstance(comp, bool):
            offset[c] = ctx.number(comp, k) * scale
            continue
        ctx.mapping(comp, k, ("offset", "terms"))
        offset[c] = ctx.number(comp.get("offset", 0.0), _join(k, "offset")) * scale
        rows += _signal_terms(ctx, comp.get("terms", []), _join(k, "terms"), c, scale, allow_ramp=True)
    return Signal(offset, np.array(rows, dtype=float).reshape(-1, TERM_WIDTH))


def _delay_signal(ctx: _Ctx, node: Any, key: str) -> tuple[Signal, float]:
    """A delay in seconds: a number, ``{mean, amp, freq, phase}`` or ``{offset, terms}``."""
    if isinstance(node, (int, float)) and not isinstance(node, bool):
        sig = Signal(np.array([ctx.number(node, key, minimum=0.0)]), np.zeros((0, TERM_WIDTH)))
    else:
        ctx.mapping(node, key, ("mean", "amp", "freq", "phase", "offset", "terms"))
        if "terms" in node or "offset" in node:
            if any(k in node for k in ("mean", "amp", "freq", "phase")):
                ctx.fail(key, "give either {mean, amp, freq, phase} or {offset, terms}, not both")
            rows = _signal_terms(ctx, node.get("terms", []), _join(key, "terms"), 0, 1.0, allow_ramp=False)
            sig = Signal(np.array([ctx.number(node.get("offset", 0.0), _join(key, "offset"))]),
                         np.array(rows, dtype=float).reshape(-1, TERM_WIDTH))
        else:
            if "mean" not in node:
                ctx.fail(_join(key, "mean"), "missing required key")
            mean = ctx.number(node["mean"], _join(key, "mean"), minimum=0.0)
            amp = ctx.number(node.get("amp", 0.0), _join(key, "amp"))
            freq = ctx.number(node.get("freq", 0.0), _join(key, "freq"), minimum=0.0)
            phase = ctx.number(node.get("phase", 0.0), _join(key, "phase"))
            terms = np.array([[0, amp, freq, phase, 0.0]]) if amp else np.zeros((0, TERM_WIDTH))
            sig = Signal(np.array([mean]), terms)
    if lower_bound(sig.offset[0], sig.terms) < 0:
        ctx.fail(key, "a delay must never be negative (mean >= sum of |amp|)")
    d = rate_bound(sig.terms)
    if d >= 1.0:
        ctx.fail(key, f"expected d_ij = sup|dT/dt| < 1 (Assumption of Theorems 3.1/4.2/5.1), got {d:g}")
    return sig, d


# ---------------------------------------------------------------- loading
TOP_KEYS = ("name", "law", "model", "dt", "duration", "alpha", "sync", "units", "integration", "desired",
            "gains", "subtask", "device", "agents", "links", "disturbances", "network", "live", "notes")
AGENT_KEYS = ("id", "q0", "params", "geometry", "theta_hat0", "params_hat", "params_hat_scale", "b_hat0",
              "gains", "address", "device", "notes")
LINK_KEYS = ("from", "to", "delay", "k3", "k4", "notes")
#: models of a Touch: a simulated one is held to the Touch's vendor limits too
TOUCH_MODELS = ("touch2", "touch3")
DIST_KEYS = ("agent", "axis", "start", "stop", "amplitude", "notes")
GAIN_KEYS = GAIN_VECTOR_KEYS + ("gamma_theta",)


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file. Raises ConfigError (one line) on any problem."""
    path = str(path)
    try:
        text = read_text(path)
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "YAML"
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(path, where, f"YAML syntax error: {problem}") from None
    if data is None:
        raise ConfigError(path, "", "the file is empty (expected a scenario mapping)")
    return parse(data, path)


def parse_logged(cfg: Any, path: str) -> Scenario:
    """The scenario a log's ``/config`` message describes (keys starting with ``_`` are the log's own, e.g.
    ``_source``). Raises :class:`ConfigError` naming ``path`` if there is none or it does not parse."""
    if not isinstance(cfg, dict):
        raise ConfigError(path, "", "the log has no /config message, so the scenario (desired trajectory, "
                          "links) is unknown")
    return parse({k: v for k, v in cfg.items() if not k.startswith("_")}, source=f"{path}:/config")


def parse(data: Any, source: str = "<config>") -> Scenario:
    """Validate a scenario mapping (a YAML document's content) into a :class:`Scenario`.

    The sections are checked in a fixed order (top level, law and model, run settings, units,
    integration, desired, gains, subtask, agents, links, disturbances, network, name, reach, live), so
    the first error reported for an input is always the same one.
    """
    scen = _parse_scenario(data, source)
    if isinstance(data, dict) and data.get("live") is not None:
        scen = replace(scen, tunable=_live(_Ctx(source), data, scen))
    return scen


def _parse_scenario(data: Any, source: str) -> Scenario:
    """Everything of :func:`parse` but the ``live`` section."""
    ctx = _Ctx(source)
    ctx.mapping(data, "", TOP_KEYS, ("law", "model", "desired", "gains", "agents"))
    law, spec, model, info = _law_and_model(ctx, data)
    dt, duration, alpha, sync = _run_settings(ctx, data)
    angle, length = _units(ctx, data)
    substeps = _substeps(ctx, data)
    lm = _LawModel(law, spec, model, info, angle)
    desired = _vector_signal(ctx, data["desired"], "desired", lm.m, length if spec.task_space else angle, lm.axes)
    gains_node = _gains(ctx, data, lm)
    subtask = _subtask(ctx, data, lm)
    agents = _agents(ctx, data, lm, gains_node)
    agent_ids = {a.id for a in agents}
    links = _links(ctx, data, lm, gains_node, agent_ids)
    dists = _disturbances(ctx, data, lm, agent_ids)
    network = _network(ctx, data.get("network", {}))
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        ctx.fail("name", f"expected a string, got {_kind(name)}")
    scen = Scenario(source, name, law, model, dt, duration, alpha, sync, substeps, desired, agents,
                    links, dists, subtask, network, data)
    if spec.task_space:
        _check_reach(ctx, scen)
    return scen


@dataclass(frozen=True)
class _LawModel:
    """The law on the model: the dimensions and axis wording every section after them is checked against."""

    law: str
    spec: LawSpec
    model: str
    info: models.ModelInfo
    angle: float  # rad per configured angle unit (units.angle)

    @property
    def n(self) -> int:
        """Joints of the model."""
        return self.info.n_dof

    @property
    def m(self) -> int:
        """Axes of the law's error space: task axes or joints."""
        return self.info.n_task if self.spec.task_space else self.info.n_dof

    @property
    def axes(self) -> str:
        """What the ``m`` axes are, for messages."""
        return f"{'task axes' if self.spec.task_space else 'joints'} of model {self.model}"


def _law_and_model(ctx: _Ctx, data: dict) -> tuple[str, LawSpec, str, models.ModelInfo]:
    """``law`` and ``model``, and whether the model has what the law needs (kinematics, redundancy)."""
    law = ctx.choice(data["law"], "law", registry.names())
    spec = registry.get(law)
    model = ctx.choice(data["model"], "model", tuple(models.MODELS))
    info = models.MODELS[model]
    if spec.task_space and info.n_task == 0:
        ctx.fail("model", f"law {law} works in task space; model {model} has no kinematics "
                          f"(use one of {', '.join(m for m, i in models.MODELS.items() if i.n_task)})")
    if spec.needs_redundancy and info.n_dof <= info.n_task:
        ctx.fail("model", f"law {law} needs more joints than task axes; {model} has "
                          f"{info.n_dof} joints and {info.n_task} task axes")
    return law, spec, model, info


def _run_settings(ctx: _Ctx, data: dict) -> tuple[float, float, float, bool]:
    """``dt``, ``duration``, ``alpha`` and ``sync``, with their defaults."""
    dt = ctx.number(data.get("dt", 0.001), "dt", positive=True, maximum=0.1)
    duration = ctx.number(data.get("duration", 30.0), "duration", positive=True)
    alpha = ctx.number(data.get("alpha", 0.0), "alpha", minimum=0.0)
    sync = data.get("sync", True)
    if not isinstance(sync, bool):
        ctx.fail("sync", f"expected true or false, got {_kind(sync)}")
    return dt, duration, alpha, sync


def _units(ctx: _Ctx, data: dict) -> tuple[float, float]:
    """``units``: SI per configured angle unit and per configured length unit."""
    units = ctx.mapping(data.get("units", {}), "units", ("angle", "length"))
    angle = ANGLE_UNITS[ctx.choice(units.get("angle", "rad"), "units.angle", tuple(ANGLE_UNITS))]
    length = LENGTH_UNITS[ctx.choice(units.get("length", "m"), "units.length", tuple(LENGTH_UNITS))]
    return angle, length


def _substeps(ctx: _Ctx, data: dict) -> int:
    """``integration``: the method (Heun only) and its substeps per tick."""
    integ = ctx.mapping(data.get("integration", {}), "integration", ("method", "substeps"))
    ctx.choice(integ.get("method", "heun"), "integration.method", ("heun",))
    return ctx.integer(integ.get("substeps", 1), "integration.substeps", minimum=1)


def _gains(ctx: _Ctx, data: dict, lm: _LawModel) -> dict:
    """The top-level ``gains`` mapping, which must hold every gain the law needs (agents and links may
    override them; the vectors are checked where they are used)."""
    gains_node = ctx.mapping(data["gains"], "gains", GAIN_KEYS)
    needed = lm.spec.gains + lm.spec.param_gains
    for k in needed:
        if k not in gains_node:
            ctx.fail(f"gains.{k}", f"missing (law {lm.law} needs {', '.join(needed)})")
    return gains_node


def _subtask(ctx: _Ctx, data: dict, lm: _LawModel) -> np.ndarray:
    """``subtask`` of a redundant law: (2, n) rows of weights and direction * gain; zeros if none."""
    n, model = lm.n, lm.model
    subtask = np.zeros((2, n))
    if "subtask" in data and data["subtask"] is not None:
        if not lm.spec.subtask:
            ctx.fail("subtask", f"law {lm.law} has no sub-task ({_laws_with(lambda s: s.subtask)} have)")
        st = ctx.mapping(data["subtask"], "subtask", ("weights", "direction", "gain"), ("weights", "direction"))
        subtask[0] = ctx.vector(st["weights"], "subtask.weights", n, f"joints of model {model}")
        subtask[1] = ctx.vector(st["direction"], "subtask.direction", n, f"joints of model {model}") * \
            ctx.number(st.get("gain", 1.0), "subtask.gain")
    return subtask


def _agents(ctx: _Ctx, data: dict, lm: _LawModel, gains_node: dict) -> tuple[Agent, ...]:
    """``agents``: a non-empty list; ids and addresses unique."""
    agents_node = data["agents"]
    if not isinstance(agents_node, list) or not agents_node:
        ctx.fail("agents", f"expected a non-empty list of agents, got {_kind(agents_node)}")
    law, spec, model, n, m = lm.law, lm.spec, lm.model, lm.n, lm.m  # the names the device lines read
    agents = []
    seen_ids: set[int] = set()
    seen_addr: set = set()
    for i, an in enumerate(agents_node):
        aid = _agent_id(ctx, an, f"agents[{i}]", seen_ids)
        seen_ids.add(aid)
        key = f"agents[{i}] (id {aid})"
        _resolve_param_files(ctx, an, key, lm)
        q0, params, geometry = _agent_plant(ctx, an, key, lm)
        theta_hat0 = _theta_hat0(ctx, an, key, lm, params)
        b_hat0 = ctx.vector(an.get("b_hat0", 0.0), _join(key, "b_hat0"), m, lm.axes)
        gains, gamma_theta = _agent_gains(ctx, an, key, lm, gains_node)
        address = _agent_address(ctx, an, key, seen_addr)
        if address is not None:
            seen_addr.add(address)
        # device: the registry's types, each with the settings it declares (devices.registry)
        device_types = devices.registry
        device = dict(data.get("device", {}) or {})
        if "device" in data:
            ctx.mapping(device, "device", device_types.section_keys())
        if "device" in an:
            device.update(ctx.mapping(an["device"], _join(key, "device"), device_types.section_keys()))
        type_name = ctx.choice(device.setdefault("type", DeviceConfig.type), _join(key, "device.type"),
                               device_types.names())
        dtype = device_types.get(type_name)
        ctx.choice(device.setdefault("mode", DeviceConfig.mode), _join(key, "device.mode"), ("joint", "cartesian"))
        if device["mode"] == "cartesian" and not spec.commands_force:
            ctx.fail(_join(key, "device.mode"), f"a Cartesian (force) device needs a law that commands a force "
                                                f"({_laws_with(lambda s: s.commands_force)}), not {law}")
        ctx.choice(device.setdefault("clock", dtype.clocks[0]), _join(key, "device.clock"), dtype.clocks)
        for k, v in device.items():
            if k in device_types.COMMON_KEYS:
                continue
            dkey = _join(key, f"device.{k}")
            setting = dtype.settings.get(k)
            if setting is None:
                owners = " or ".join(f"a {t.title} (device.type: {t.name})" for t in device_types.types()
                                     if k in t.settings)
                ctx.fail(dkey, f"only {owners} has this setting")
            if setting.kind == "number" and v not in setting.words:
                ctx.number(v, dkey, minimum=setting.minimum, maximum=setting.maximum)
            elif setting.kind == "integer":
                ctx.integer(v, dkey, minimum=setting.minimum, maximum=setting.maximum)
            elif setting.kind == "flag" and not isinstance(v, bool):
                ctx.fail(dkey, f"expected true or false, got {_kind(v)}")
            elif setting.kind == "text" and (not isinstance(v, str) or not v):
                ctx.fail(dkey, f"expected a non-empty string, got {_kind(v)}")
        # a device (real, or a simulated Touch) never gets more than its maker allows
        vendor = dtype.vendor_limits or (devices.TOUCH_LIMITS if model in TOUCH_MODELS else None)
        torque_limit = np.full(n, np.inf)
        if "torque_limit" in device:
            torque_limit = ctx.vector(device["torque_limit"], _join(key, "device.torque_limit"), n,
                                      f"joints of model {model}, N m", positive=True)
            if vendor is not None:
                for j, (v, vmax) in enumerate(zip(torque_limit, vendor.joint_torque_nm)):
                    if v > vmax:
                        ctx.fail(_join(key, f"device.torque_limit[{j}]"),
                                 f"{v:g} N m is above the {vendor.product}'s joint torque limit {vmax:g} N m "
                                 f"(vendor: {', '.join(f'{x:g}' for x in vendor.joint_torque_nm)} N m)")
        force_limit = np.full(m, np.inf)
        if "force_limit" in device:
            if not spec.commands_force:
                ctx.fail(_join(key, "device.force_limit"), f"law {law} commands no force "
                                                           f"({_laws_with(lambda s: s.commands_force)} do)")
            force_limit = ctx.vector(device["force_limit"], _join(key, "device.force_limit"), m, "task axes, N",
                                     positive=True)
            if vendor is not None:
                for j, v in enumerate(force_limit):
                    if v > vendor.force_n:
                        ctx.fail(_join(key, f"device.force_limit[{j}]"),
                                 f"{v:g} N is above the {vendor.product}'s nominal maximum force {vendor.force_n:g} N")
        settings = {k: v for k, v in device.items() if k not in device_types.COMMON_KEYS}
        dev = DeviceConfig(type_name, device["mode"], device["clock"], torque_limit, force_limit, settings)
        agents.append(Agent(aid, q0, params, geometry, theta_hat0, b_hat0, gains, gamma_theta, address, dev))
    return tuple(agents)


def _agent_id(ctx: _Ctx, an: Any, key: str, seen_ids: set[int]) -> int:
    """One agent's keys and its id, which no agent before it may have."""
    ctx.mapping(an, key, AGENT_KEYS, ("id", "q0"))
    aid = ctx.integer(an["id"], _join(key, "id"), minimum=0)
    if aid in seen_ids:
        ctx.fail(_join(key, "id"), f"duplicate agent id {aid}")
    return aid


def _resolve_param_files(ctx: _Ctx, an: dict, key: str, lm: _LawModel) -> None:
    """``params: FILE`` / ``params_hat: FILE``: a model file of ``elsync identify`` (elsync_rt.modelfile;
    a relative path is relative to the config's folder) of the scenario's model, replaced in place by its
    numbers (so the logged /config holds them)."""
    from .modelfile import ModelFileError, params_vector

    for k in ("params", "params_hat"):
        if isinstance(an.get(k), str):
            path = Path(an[k])
            if not path.is_absolute() and Path(ctx.file).parent.is_dir():
                path = Path(ctx.file).parent / path
            try:
                values = params_vector(path, lm.model)
            except ModelFileError as exc:
                ctx.fail(_join(key, k), str(exc))
            an[k] = dict(zip(lm.info.param_names, values))


def _agent_plant(ctx: _Ctx, an: dict, key: str, lm: _LawModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One agent's start position ``q0`` (rad), true plant parameters and geometry."""
    info = lm.info
    q0 = ctx.vector(an["q0"], _join(key, "q0"), lm.n, f"joints of model {lm.model}") * lm.angle
    params = _param_vector(ctx, an.get("params", list(info.default_params)), _join(key, "params"), info)
    geometry = (ctx.vector(an["geometry"], _join(key, "geometry"), len(info.geometry_names),
                           f"{', '.join(info.geometry_names)}", positive=False)
                if "geometry" in an else np.array(info.default_geometry, dtype=float))
    return q0, params, geometry


def _theta_hat0(ctx: _Ctx, an: dict, key: str, lm: _LawModel, params: np.ndarray) -> np.ndarray:
    """One agent's parameter estimate: the constant best guess or the initial estimate, as the law's
    ``theta_hat_source`` says; a key the law does not use is an error."""
    law, info = lm.law, lm.info
    if lm.spec.theta_hat_source == "best_guess":
        if "params_hat" in an and "params_hat_scale" in an:
            ctx.fail(_join(key, "params_hat"), "give params_hat or params_hat_scale, not both")
        if "params_hat" in an:
            return _param_vector(ctx, an["params_hat"], _join(key, "params_hat"), info)
        scale = ctx.number(an.get("params_hat_scale", 1.0), _join(key, "params_hat_scale"), positive=True)
        return params * scale
    for k in ("params_hat", "params_hat_scale"):
        if k in an:
            ctx.fail(_join(key, k), f"law {law} uses no constant best guess "
                                    f"({_laws_with(lambda s: s.theta_hat_source == 'best_guess')} do)")
    theta_hat0 = (_param_vector(ctx, an["theta_hat0"], _join(key, "theta_hat0"), info)
                  if "theta_hat0" in an else np.zeros(info.n_params))
    if "theta_hat0" in an and lm.spec.theta_hat_source != "initial":
        ctx.fail(_join(key, "theta_hat0"), f"law {law} estimates no parameters "
                                           f"({_laws_with(lambda s: s.theta_hat_source == 'initial')} do)")
    return theta_hat0


def _agent_gains(ctx: _Ctx, an: dict, key: str, lm: _LawModel, gains_node: dict) -> tuple[np.ndarray, np.ndarray]:
    """One agent's gain rows (control/gains.py) and ``gamma_theta``: its own ``gains`` over the top-level
    ones. k3 and k4 belong to links."""
    from .control.gains import N_GAIN_ROWS, ROW_OF_KEY

    spec, info = lm.spec, lm.info
    merged = dict(gains_node)
    if "gains" in an:
        merged.update(ctx.mapping(an["gains"], _join(key, "gains"), GAIN_KEYS))
    gains = np.zeros((N_GAIN_ROWS, lm.m))
    for gk in spec.gains:
        if gk in ("k3", "k4"):
            continue
        gains[ROW_OF_KEY[gk]] = ctx.vector(merged[gk], f"gains.{gk}", lm.m, lm.axes, minimum=0.0)
    gamma_theta = (ctx.vector(merged["gamma_theta"], "gains.gamma_theta", info.n_params,
                              f"parameters of model {lm.model}: {', '.join(info.param_names)}", minimum=0.0)
                   if "gamma_theta" in spec.param_gains else np.zeros(info.n_params))
    return gains, gamma_theta


def _agent_address(ctx: _Ctx, an: dict, key: str, seen_addr: set) -> tuple[str, int] | None:
    """One agent's ``address`` (live runs), if it has one; no agent before it may have the same."""
    if "address" not in an:
        return None
    address = _address(ctx, an["address"], _join(key, "address"))
    if address in seen_addr:
        ctx.fail(_join(key, "address"), f"address {address[0]}:{address[1]} used by two agents")
    return address


def _links(ctx: _Ctx, data: dict, lm: _LawModel, gains_node: dict, agent_ids: set[int]) -> tuple[Link, ...]:
    """``links``: between known agents, none to itself, none twice; each link's delay and its k3, k4
    (its own or the top-level ones)."""
    m, axes = lm.m, lm.axes
    links = []
    pairs: set = set()
    links_node = data.get("links", [])
    if not isinstance(links_node, list):
        ctx.fail("links", f"expected a list of links, got {_kind(links_node)}")
    for i, ln in enumerate(links_node):
        key = f"links[{i}]"
        ctx.mapping(ln, key, LINK_KEYS, ("from", "to", "delay"))
        s = ctx.integer(ln["from"], _join(key, "from"))
        r = ctx.integer(ln["to"], _join(key, "to"))
        for k, v in (("from", s), ("to", r)):
            if v not in agent_ids:
                ctx.fail(_join(key, k), f"names agent {v}, which is not in agents "
                                        f"(ids: {', '.join(map(str, sorted(agent_ids)))})")
        if s == r:
            ctx.fail(key, f"a link from agent {s} to itself")
        if (s, r) in pairs:
            ctx.fail(key, f"duplicate link {s} -> {r}")
        pairs.add((s, r))
        delay, d = _delay_signal(ctx, ln["delay"], _join(key, "delay"))
        k3 = ctx.vector(ln.get("k3", gains_node.get("k3")), _join(key, "k3") if "k3" in ln else "gains.k3", m,
                        axes, minimum=0.0)
        k4 = ctx.vector(ln.get("k4", gains_node.get("k4")), _join(key, "k4") if "k4" in ln else "gains.k4", m,
                        axes, minimum=0.0)
        links.append(Link(s, r, delay, d, k3, k4))
    return tuple(links)


def _disturbances(ctx: _Ctx, data: dict, lm: _LawModel, agent_ids: set[int]) -> tuple[Disturbance, ...]:
    """``disturbances``: force pulses on a known agent's axis (1-based, or x/y/z in task space)."""
    m, axes = lm.m, lm.axes
    dists = []
    dn = data.get("disturbances", [])
    if not isinstance(dn, list):
        ctx.fail("disturbances", f"expected a list, got {_kind(dn)}")
    axis_names = {"x": 0, "y": 1, "z": 2}
    for i, d in enumerate(dn):
        key = f"disturbances[{i}]"
        ctx.mapping(d, key, DIST_KEYS, ("agent", "axis", "start", "stop", "amplitude"))
        ag = ctx.integer(d["agent"], _join(key, "agent"))
        if ag not in agent_ids:
            ctx.fail(_join(key, "agent"), f"names agent {ag}, which is not in agents")
        ax_node = d["axis"]
        if lm.spec.task_space and isinstance(ax_node, str) and ax_node in axis_names:
            ax = axis_names[ax_node]
        else:
            ax = ctx.integer(ax_node, _join(key, "axis"), minimum=1) - 1  # 1-based, as the thesis numbers links
        if ax >= m:
            ctx.fail(_join(key, "axis"), f"expected 1..{m} ({axes}), got {ax + 1}")
        t0 = ctx.number(d["start"], _join(key, "start"), minimum=0.0)
        t1 = ctx.number(d["stop"], _join(key, "stop"))
        if t1 <= t0:
            ctx.fail(_join(key, "stop"), f"expected stop > start ({t0}), got {t1}")
        dists.append(Disturbance(ag, ax, t0, t1, ctx.number(d["amplitude"], _join(key, "amplitude"))))
    return tuple(dists)


def _laws_with(pred) -> str:
    """The registered laws with a property, for error messages."""
    return ", ".join(s.name for s in registry.specs() if pred(s)) or "no law"


def _network(ctx: _Ctx, node: Any) -> NetworkConfig:
    """``network``: live-agent settings, validated here so that an agent never starts on a bad one."""
    ctx.mapping(node, "network", tuple(f.name for f in fields(NetworkConfig)))
    out: dict[str, Any] = {}
    if "peer_timeout" in node:
        out["peer_timeout"] = ctx.number(node["peer_timeout"], "network.peer_timeout", positive=True)
    if "max_rtt" in node:
        out["max_rtt"] = ctx.number(node["max_rtt"], "network.max_rtt", positive=True)
    if "start_delay" in node:
        out["start_delay"] = ctx.number(node["start_delay"], "network.start_delay", positive=True, maximum=60)
    if "drain_max" in node:
        out["drain_max"] = ctx.integer(node["drain_max"], "network.drain_max", minimum=1)
    if "drain_budget_us" in node:
        out["drain_budget_us"] = ctx.number(node["drain_budget_us"], "network.drain_budget_us", positive=True,
                                            maximum=1000)
    if "watchdog_overruns" in node:
        out["watchdog_overruns"] = ctx.integer(node["watchdog_overruns"], "network.watchdog_overruns", minimum=1)
    for k in ("key_file", "key_env"):
        if k in node:
            if not isinstance(node[k], str) or not node[k]:
                ctx.fail(f"network.{k}", f"expected a non-empty string, got {_kind(node[k])}")
            out[k] = node[k]
    if "key_file" in node and "key_env" in node:
        ctx.fail("network", "give key_file or key_env, not both")
    if "inject" in node:
        inj = ctx.mapping(node["inject"], "network.inject", tuple(f.name for f in fields(FaultInjection)))
        out["inject"] = FaultInjection(
            **{k: ctx.number(inj.get(k, 0.0), f"network.inject.{k}", minimum=0.0, below=1.0)
               for k in ("loss", "duplicate", "reorder")},
            seed=ctx.integer(inj.get("seed", 0), "network.inject.seed"))
    return NetworkConfig(**out)


# ---------------------------------------------------------------- live tuning
#: gain rows a live change may write: the law reads them every tick, and nothing is derived from them
#: (k1, k2 and k_f are not: the filter's zero-order hold over dt and its state e_f = p + k1 e come from them
#: once, at the start)
FILTER_GAIN_KEYS = ("k1", "k2", "kf")


def _live(ctx: _Ctx, data: dict, scen: Scenario) -> tuple[Tunable, ...]:
    """``live.tunable``: KEY -> [lo, hi] for each key a live client may change (nothing without it).

    A KEY is a path into the config as ``elsync sweep --set`` reads it (``gains.k3``, ``gains.k3[1]``,
    ``links[0].k4``, ``gains.gamma_theta[2]``). What it means is found the way a sweep finds it: the
    config with the key set to each bound, parsed, against the config itself. The key is tunable if what
    changes are only gains the law reads every tick (gain rows but the filter's, gamma_theta, the links'
    k3 and k4), each set to exactly the value given; those numbers are its targets. The config's value
    (every target's) must lie within the bounds."""
    node = ctx.mapping(data["live"], "live", ("tunable", "notes"))
    table = node.get("tunable")
    if table is None:
        return ()
    if not isinstance(table, dict):
        ctx.fail("live.tunable", f"expected a mapping of config keys to [lo, hi], got {_kind(table)}")
    out = []
    for key, bounds in table.items():
        if not isinstance(key, str) or not key:
            ctx.fail("live.tunable", f"expected config keys such as gains.k3, got {key!r}")
        k = f"live.tunable.{key}"
        if not isinstance(bounds, list) or len(bounds) != 2:
            ctx.fail(k, f"expected bounds [lo, hi], got {_kind(bounds)}")
        lo = ctx.number(bounds[0], f"{k}[0]")
        hi = ctx.number(bounds[1], f"{k}[1]")
        if not lo < hi:
            ctx.fail(k, f"expected lo < hi, got [{bounds[0]}, {bounds[1]}]")
        out.append(_tunable(ctx, data, scen, key, k, lo, hi))
    return tuple(out)


def _tunable(ctx: _Ctx, data: dict, scen: Scenario, key: str, k: str, lo: float, hi: float) -> Tunable:
    try:
        path = parse_key(key)
    except ConfigKeyError as exc:
        ctx.fail(k, str(exc))
    base = {kk: vv for kk, vv in data.items() if kk != "live"}
    targets: dict[TuneTarget, dict] = {}
    for which, v in (("lower", lo), ("upper", hi)):
        raw = copy.deepcopy(base)
        try:
            set_key(raw, key, path, v)
        except ConfigKeyError as exc:
            ctx.fail(k, str(exc))
        try:
            probe = _parse_scenario(raw, scen.source)
        except ConfigError as exc:
            ctx.fail(k, f"the {which} bound {v:g} is not a valid value: {exc.key}: {exc.message}")
        entries, other = _tuned_entries(scen, probe)
        if other:
            ctx.fail(k, f"not tunable live: it changes {other[0]}")
        for target, got in entries:
            if got != v:
                ctx.fail(k, f"not tunable live: {v:g} becomes {got:g} in the law, not the value itself")
            targets.setdefault(target, {})[which] = got
    if not targets:
        ctx.fail(k, f"changes nothing law {scen.law} reads (it uses {', '.join(scen.spec.gains + scen.spec.param_gains)})")
    ordered = tuple(sorted(targets, key=lambda t: (t.agent, t.array, t.index)))
    values = sorted({_target_value(scen, t) for t in ordered})
    if len(values) != 1:
        ctx.fail(k, f"the config gives it {len(values)} different values ({', '.join(f'{x:g}' for x in values)}); "
                    f"make one of them tunable (e.g. {key}[0])")
    value = values[0]
    if not lo <= value <= hi:
        ctx.fail(k, f"the config's value {value:g} is outside the bounds [{lo:g}, {hi:g}]")
    return Tunable(key, lo, hi, value, ordered)


def _target_value(scen: Scenario, t: TuneTarget) -> float:
    if t.array in ("k3", "k4"):
        return float(getattr(scen.links[t.index[0]], t.array)[t.index[1]])
    return float(getattr(scen.agents[scen.agent_index(t.agent)], t.array)[t.index])


def _tuned_entries(base: Scenario, probe: Scenario) -> tuple[list, list[str]]:
    """What differs between two scenarios: [(TuneTarget, new value)] of the numbers a live change may write,
    and a description of everything else that differs (nothing, for a tunable key)."""
    from .control.gains import ROW_OF_KEY

    key_of_row = {r: kk for kk, r in ROW_OF_KEY.items()}
    entries, other = [], []
    for f in fields(Scenario):
        if f.name not in ("source", "raw", "tunable", "agents", "links"):
            other += _differences(getattr(base, f.name), getattr(probe, f.name), f.name)
    for i, (a, b) in enumerate(zip(base.agents, probe.agents)):
        for f in fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name in ("gains", "gamma_theta"):
                for idx in zip(*np.nonzero(x != y)):
                    idx = tuple(int(j) for j in idx)
                    name = key_of_row[idx[0]] if f.name == "gains" else "gamma_theta"
                    if name in FILTER_GAIN_KEYS:
                        other.append(f"gains.{name} of agent {a.id}, from which the filter's discretization and "
                                     f"state are derived at the start")
                    else:
                        entries.append((TuneTarget(a.id, f.name, idx), float(y[idx])))
            else:
                other += _differences(x, y, f"agents[{i}].{f.name}")
    for l, (a, b) in enumerate(zip(base.links, probe.links)):
        for f in fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name in ("k3", "k4"):
                entries += [(TuneTarget(a.receiver, f.name, (l, int(j))), float(y[j])) for j in np.nonzero(x != y)[0]]
            else:
                other += _differences(x, y, f"links[{l}].{f.name}")
    return entries, other


def _differences(a: Any, b: Any, where: str) -> list[str]:
    """Where two parsed values differ (dataclasses, arrays, sequences, mappings, scalars)."""
    if hasattr(a, "__dataclass_fields__") or hasattr(b, "__dataclass_fields__"):
        if type(a) is not type(b):
            return [where]
        return [d for f in fields(a) for d in _differences(getattr(a, f.name), getattr(b, f.name),
                                                             f"{where}.{f.name}")]
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        same = np.shape(a) == np.shape(b) and np.array_equal(a, b, equal_nan=True)
        return [] if same else [where]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [where]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{where}[{i}]")]
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        if set(a) != set(b):
            return [where]
        return [d for kk in a for d in _differences(a[kk], b[kk], f"{where}.{kk}")]
    return [] if a == b else [where]


def _param_vector(ctx: _Ctx, node: Any, key: str, info) -> np.ndarray:
    names = info.param_names
    if isinstance(node, dict):
        ctx.mapping(node, key, tuple(names), tuple(names))
        node = [node[k] for k in names]
    return ctx.vector(node, key, info.n_params, f"parameters of model {info.name}: {', '.join(names)}")


def _address(ctx: _Ctx, node: Any, key: str) -> tuple[str, int]:
    if not isinstance(node, str) or node.count(":") != 1:
        ctx.fail(key, f'expected "host:port", got {_kind(node)}')
    host, port_s = node.split(":")
    if not host or not port_s.isdigit() or not (0 < int(port_s) < 65536):
        ctx.fail(key, f'expected "host:port" with a port in 1..65535, got {node!r}')
    return host, int(port_s)


def reach(model: str, geometry: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Task-space reach of an arm: (centre, inner radius, outer radius) in metres."""
    if model == "planar3":
        lengths = np.abs(geometry[:3])
        inner = max(0.0, 2 * lengths.max() - lengths.sum())
        return np.zeros(2), inner, float(lengths.sum())
    if model == "touch3":
        l1, l2, y0, z0 = geometry[:4]
        return np.array([0.0, y0, z0]), abs(l1 - l2), float(l1 + l2)
    raise KeyError(model)


def _check_reach(ctx: _Ctx, scen: Scenario) -> None:
    from .models.signals import evaluate

    times = np.arange(0.0, scen.duration + scen.dt / 2, max(scen.dt, scen.duration / 20000))
    xd = evaluate(scen.desired.offset, scen.desired.terms, times)[:, 0, :]
    for a in scen.agents:
        centre, inner, outer = reach(scen.model, a.geometry)
        dist = np.linalg.norm(xd - centre, axis=1)
        worst = int(np.argmax(dist))
        if dist[worst] > outer:
            ctx.fail("desired", f"the desired task-space trajectory is out of reach of agent {a.id}: "
                                f"|x_d - base| = {dist[worst]:.3f} m at t = {times[worst]:.2f} s, "
                                f"reach {outer:.3f} m")
        worst = int(np.argmin(dist))
        if dist[worst] < inner:
            ctx.fail("desired", f"the desired task-space trajectory passes inside the unreachable core of "
                                f"agent {a.id}: |x_d - base| = {dist[worst]:.3f} m < {inner:.3f} m")


# ---------------------------------------------------------------- config keys
# A KEY addresses a value of a raw config (the YAML's mapping): dotted mapping keys and ``[i]`` list
# indices (0-based), ``[*]`` for every element of a list (``gains.k3``, ``gains.k3[1]``, ``links[*].delay.amp``).
# One reading of it for ``live.tunable`` and ``elsync sweep --set``.

class ConfigKeyError(ValueError):
    """A KEY that cannot be read, or that does not address the config (the message names the part)."""


_KEY_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+|\*)\]|(\.)")


def parse_key(key: str) -> tuple:
    """``links[0].delay.amp`` -> ``("links", 0, "delay", "amp")`` (mapping keys str, indices int, ``"*"``)."""
    path, pos, expect_name = [], 0, True
    while pos < len(key):
        m = _KEY_TOKEN.match(key, pos)
        if not m or (m.group(1) and not expect_name) or (m.group(3) and expect_name):
            raise ConfigKeyError(f"cannot read the key at {key[pos:]!r} "
                                 f"(expected names, [i] or [*], e.g. links[0].delay.amp)")
        if m.group(1):
            path.append(m.group(1))
            expect_name = False
        elif m.group(2):
            path.append("*" if m.group(2) == "*" else int(m.group(2)))
        else:
            expect_name = True
        pos = m.end()
    if not path or expect_name or not isinstance(path[0], str):
        raise ConfigKeyError("expected a config key such as alpha, gains.k3 or links[0].delay.amp")
    return tuple(path)


def _describe_key(path: tuple) -> str:
    return "".join(f"[{p}]" if not isinstance(p, str) else (f".{p}" if i else p) for i, p in enumerate(path))


def set_key(raw: dict, key: str, path: tuple, value) -> None:
    """Set ``value`` at ``path`` (``parse_key(key)``) in the raw config, in place: every element of a ``[*]``
    list; a scalar for a list value sets every entry."""
    def walk(node, i):
        here = _describe_key(path[:i]) or "the config"
        step = path[i]
        last = i == len(path) - 1
        if step == "*" or isinstance(step, int):
            if not isinstance(node, list):
                raise ConfigKeyError(f"{here} is not a list")
            idx = range(len(node)) if step == "*" else [step]
            if step != "*" and step >= len(node):
                raise ConfigKeyError(f"{here} has {len(node)} entries, no [{step}]")
        else:
            if not isinstance(node, dict):
                raise ConfigKeyError(f"{here} is not a mapping")
            if not last and step not in node:
                raise ConfigKeyError(f"{here} has no key {step!r}")
            idx = [step]
        for j in idx:
            if last:
                old = node[j] if (isinstance(node, dict) and j in node) or isinstance(node, list) else None
                node[j] = ([value] * len(old) if isinstance(old, list) and not isinstance(value, list)
                           else copy.deepcopy(value))
            else:
                walk(node[j], i + 1)
    walk(raw, 0)
