"""The device registry: every device type the runtime can build, by its config name (``device.type``).

A device type is one :class:`DeviceType`, registered once (with :func:`register`) in the module
that defines the device:

- its ``name`` (``device.type``) and ``title`` (how config errors name it);
- its ``device_class``, a :class:`~devices.base.Device` whose optional abilities are named
  protocols it subclasses: :class:`~devices.base.SimulatedPlant` (the runtime holds the plant at
  ``q0`` before ``t = 0`` and applies the scenario's disturbances to it as the world's torque) and
  :class:`~devices.base.ServoDriven` (its own servo frames can drive the loop, ``device.clock:
  device``; the runtime logs its events and counters). The runtime checks these with
  ``isinstance``, nothing else;
- the config keys only it accepts (``settings``: :class:`Setting`, checked by the config with
  these bounds, every error naming the key);
- the most its maker allows (``vendor_limits``), which the config holds ``torque_limit`` and
  ``force_limit`` to;
- ``build``, which makes the device from a :class:`DeviceSetup`: what the runtime resolved from
  the validated config (the settings, mode, command limits, ``q0`` and, on demand, the scenario's
  model of the plant as plain functions);
- optionally ``loop_kernels`` (:class:`LoopKernels`): compiled read and write kernels for the
  runtime's compiled loop; without them the loop calls the device's Python methods.

``sim`` registers in :mod:`devices.sim`, ``touch`` in :mod:`devices.touch`. To add a device, write
its module in this folder (a ``Device`` subclass and one ``register`` call) and import it in
``devices/__init__.py``; config, device factory and agent need no change.

Nothing here imports ``elsync_rt`` (calls go one way: runtime -> devices).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .base import Device, ServoDriven, SimulatedPlant

__all__ = ["DEFAULT_TYPE", "COMMON_KEYS", "Setting", "VendorLimits", "PlantModel", "DeviceSetup", "LoopKernels",
           "DeviceType",
           "register", "unregister", "names", "types", "get", "section_keys"]

#: ``device.type`` when a config names none
DEFAULT_TYPE = "sim"
#: keys of every device's config section (the runtime reads them); a type's settings come on top
COMMON_KEYS = ("type", "mode", "clock", "torque_limit", "force_limit", "notes")
SETTING_KINDS = ("number", "integer", "flag", "text")


@dataclass(frozen=True)
class Setting:
    """One config key of a device type (``device.<key>``): what it holds, its bounds and the keyword it becomes.

    ``kind``: ``"number"`` (finite, within ``minimum`` / ``maximum``, inclusive), ``"integer"``
    (the same bounds), ``"flag"`` (true or false) or ``"text"`` (a non-empty string). ``words``:
    strings a number key also accepts (``encoder_resolution: touch``). ``keyword``: the device
    constructor's keyword the value goes to (:meth:`DeviceType.keywords`); None when ``build``
    reads the key itself.
    """

    kind: str
    minimum: float | None = None
    maximum: float | None = None
    words: tuple[str, ...] = ()
    keyword: str | None = None

    def __post_init__(self):
        if self.kind not in SETTING_KINDS:
            raise ValueError(f"Setting kind: expected one of {', '.join(SETTING_KINDS)}, got {self.kind!r}")
        if self.words and self.kind != "number":
            raise ValueError("Setting words: only a number key accepts words in its place")

    def convert(self, value: Any) -> Any:
        """A validated config value as the device constructor takes it."""
        if isinstance(value, str) and value in self.words:
            return value
        return {"number": float, "integer": int, "flag": bool, "text": str}[self.kind](value)


@dataclass(frozen=True)
class VendorLimits:
    """The most a device's maker allows; a config asking for more is refused at load."""

    product: str                        # how the errors name the device, e.g. "Touch"
    joint_torque_nm: tuple[float, ...]  # per actuated joint, N m
    force_n: float                      # per Cartesian axis, N


@dataclass(frozen=True)
class PlantModel:
    """The scenario's model of an agent's plant as functions of numpy arrays (SI units)."""

    dynamics: Callable   # (q, qd, tau) -> qdd
    fk: Callable         # q -> x, the task position
    jacobian: Callable   # q -> dx/dq
    stepper: Callable | None = None  # (q, qd, tau, h, nsub): nsub Heun steps of length h, in place
    sim_kernels: Any = None          # devices.sim.SimKernels: the stepper fused with SimDevice's read/write


@dataclass(frozen=True)
class DeviceSetup:
    """What a device type is built from, resolved by the runtime from the validated config."""

    settings: Mapping[str, Any]        # the keys of the agent's ``device:`` section that only its type accepts
    mode: str                          # "joint" (rad, N m) or "cartesian" (m, N)
    limits: np.ndarray                 # max |command| per axis, N m or N, finite
    q0: np.ndarray                     # the scenario's initial joint angles (rad)
    plant: Callable[[], PlantModel]    # the scenario's plant model, made on demand (only a simulation needs it)


@dataclass(frozen=True)
class LoopKernels:
    """A device type's side of the runtime's compiled 1 kHz loop: numba-compiled functions (``@njit``) over
    one record, a ``typing.NamedTuple`` of the device's arrays and numbers (class ``record``), which the
    device's ``loop_record()`` returns (after ``start``; its types must not change between calls).
    ``now_ns`` is CLOCK_MONOTONIC in ns; a code is 0, or a device code the device's ``loop_fault`` names::

        read(rec, now_ns, out) -> code          the measurement into out (rad, or m)
        write(rec, cmd, tick, now_ns) -> code   the command (N m, or N), clamped; tick: the grid tick
        halt(rec, code)                         output zero from now on (the loop saw a fault)
        wait(rec) -> 0 | 1                      ServoDriven: 0 once a frame newer than the last read is there
        frame(rec) -> (count, t_ns)             ServoDriven: the last read's frame
        place(rec, now_ns, q)                   SimulatedPlant: at rest at q (the first tick)
        push(rec, now_ns, tau) -> bool          SimulatedPlant: the world's torque from now on (True)
        events(rec) -> bool                     whether the device has events for Python to log

    The optional ones default to doing nothing. Without ``loop_kernels`` the loop calls the device's own
    Python methods, one call per step (see docs/extending.md for the cost)."""

    record: type
    read: Callable
    write: Callable
    halt: Callable
    wait: Callable | None = None
    frame: Callable | None = None
    place: Callable | None = None
    push: Callable | None = None
    events: Callable | None = None


@dataclass(frozen=True)
class DeviceType:
    """One kind of device the runtime can build (see the module docstring)."""

    name: str
    title: str
    device_class: type
    build: Callable[[DeviceSetup], Device]
    settings: Mapping[str, Setting] = field(default_factory=dict)
    vendor_limits: VendorLimits | None = None
    loop_kernels: LoopKernels | None = None

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name.isidentifier()):
            raise ValueError(f"device type name: expected an identifier, got {self.name!r}")
        if not (isinstance(self.device_class, type) and issubclass(self.device_class, Device)):
            raise TypeError(f"device type {self.name}: device_class must be a devices.base.Device subclass, "
                            f"got {self.device_class!r}")
        if not callable(self.build):
            raise TypeError(f"device type {self.name}: build must be a callable (DeviceSetup) -> Device")
        for key, setting in self.settings.items():
            if key in COMMON_KEYS:
                raise ValueError(f"device type {self.name}: {key!r} is a key of every device, not a setting")
            if not isinstance(setting, Setting):
                raise TypeError(f"device type {self.name}: setting {key!r} must be a Setting")

    @property
    def simulated_plant(self) -> bool:
        """Its devices are :class:`~devices.base.SimulatedPlant` s."""
        return issubclass(self.device_class, SimulatedPlant)

    @property
    def servo_driven(self) -> bool:
        """Its devices are :class:`~devices.base.ServoDriven`: their servo frames can drive the loop."""
        return issubclass(self.device_class, ServoDriven)

    @property
    def clocks(self) -> tuple[str, ...]:
        """The ``device.clock`` values it allows, the default first: a servo-driven device drives the loop."""
        return ("device", "timer") if self.servo_driven else ("timer",)

    def keywords(self, settings: Mapping[str, Any]) -> dict:
        """The constructor keywords of the settings present in ``settings`` (those with a ``keyword``)."""
        return {s.keyword: s.convert(settings[k]) for k, s in self.settings.items()
                if s.keyword is not None and k in settings}

    def make(self, setup: DeviceSetup) -> Device:
        """``build(setup)``, checked to be a ``device_class`` (whose protocols the runtime relies on)."""
        dev = self.build(setup)
        if not isinstance(dev, self.device_class):
            raise TypeError(f"device type {self.name}: build returned {type(dev).__name__}, "
                            f"not a {self.device_class.__name__}")
        return dev


_TYPES: dict[str, DeviceType] = {}


def register(dtype: DeviceType, *, replace: bool = False) -> DeviceType:
    """Make ``dtype`` available as ``device.type: <dtype.name>``; returns it."""
    if not isinstance(dtype, DeviceType):
        raise TypeError(f"expected a DeviceType, got {type(dtype).__name__}")
    if dtype.name in _TYPES and not replace and _TYPES[dtype.name] is not dtype:
        raise ValueError(f"a device type named {dtype.name!r} is already registered")
    _TYPES[dtype.name] = dtype
    return dtype


def unregister(name: str) -> None:
    """Forget the device type ``name`` (a plug-in's, or a test's)."""
    _TYPES.pop(name, None)


def names() -> tuple[str, ...]:
    """Every registered ``device.type``, in registration order."""
    return tuple(_TYPES)


def types() -> tuple[DeviceType, ...]:
    return tuple(_TYPES.values())


def get(name: str) -> DeviceType:
    try:
        return _TYPES[name]
    except KeyError:
        raise KeyError(f"unknown device type {name!r} (known: {', '.join(_TYPES)})") from None


def section_keys() -> tuple[str, ...]:
    """Every key a ``device:`` section may hold: the common ones, then each type's settings."""
    keys = dict.fromkeys(COMMON_KEYS)
    for dtype in _TYPES.values():
        keys.update(dict.fromkeys(dtype.settings))
    return tuple(keys)
