"""Device-abstraction layer of elsync-rt (importable package ``devices``).

Like a ros2_control hardware interface: a small lifecycle (``start``/``stop``)
and ``read(out) -> status`` / ``write(cmd) -> status`` only; positions in SI
(rad or m), commands in N m or N, clamped to ``limits``; never velocity.

- :mod:`devices.base`   -- the :class:`Device` protocol, :class:`DeviceError`,
  status codes (:data:`HD_ERROR_NAMES`, :data:`DEV_ERROR_NAMES`), and the named
  optional abilities the runtime checks with ``isinstance``:
  :class:`SimulatedPlant` (placed at q0, pushed by the world, true state) and
  :class:`ServoDriven` (servo frames that can drive the loop, events, counters).
- :mod:`devices.registry` -- every device type by its config name
  (``device.type``): its class, config settings, vendor limits and how it is
  built from a :class:`~devices.registry.DeviceSetup`.
- :mod:`devices.sim`    -- :class:`SimDevice`, any plant ``qdd = f(q, qd, tau)``
  integrated in real time (Heun substeps, zero-order hold, encoder quantization).
- :mod:`devices.touch`  -- :class:`TouchDevice`, a Touch via the OpenHaptics HD
  API (ctypes), servoed by the HD scheduler, with an optional tick hook.
- :mod:`devices.hdbuild` -- :func:`build_standin`, compiles ``hd_standin.c``, a
  stand-in ``libHD`` with a simulated Touch, for tests without hardware.

A device is one module here: a ``Device`` subclass (with the protocols of its
optional abilities) and one :func:`devices.registry.register` call; import it
below, after the built-in ones.

Nothing here imports ``elsync_rt`` (calls go one way: runtime -> devices).
"""

from .base import (  # noqa: F401
    DEV_CALLBACK_EXCEPTION,
    DEV_ERROR_NAMES,
    DEV_LIBRARY_INVALID,
    DEV_LIBRARY_NOT_FOUND,
    DEV_NONFINITE_STATE,
    DEV_NOT_STARTED,
    DEV_PLANT_EXCEPTION,
    DEV_TIMEOUT,
    ERROR_NAMES,
    HD_COMM_ERROR,
    HD_DEVICE_FAULT,
    HD_ERROR_NAMES,
    HD_EXCEEDED_MAX_FORCE,
    HD_INVALID_VALUE,
    HD_SUCCESS,
    HD_WARM_MOTORS,
    Device,
    DeviceError,
    ServoDriven,
    SimulatedPlant,
    error_name,
)
from . import registry  # noqa: F401
from .registry import DeviceSetup, DeviceType, LoopKernels, PlantModel, Setting, VendorLimits  # noqa: F401
from .hdbuild import BuildError, build_standin  # noqa: F401
# the built-in device types register themselves on import, in this order (config messages list them so)
from .sim import SIM, TOUCH_JOINT_QUANTUM_RAD, SimDevice  # noqa: F401
from .touch import JOINT_TORQUE_HD_PER_NM, TOUCH, TOUCH_LIMITS, TOUCH_PEAK_FORCE_N, TouchDevice  # noqa: F401

__all__ = [
    "Device", "DeviceError", "SimDevice", "TouchDevice", "build_standin", "BuildError",
    "SimulatedPlant", "ServoDriven", "registry", "DeviceType", "DeviceSetup", "PlantModel", "Setting",
    "VendorLimits", "SIM", "TOUCH", "TOUCH_LIMITS",
    "HD_ERROR_NAMES", "DEV_ERROR_NAMES", "ERROR_NAMES", "error_name",
    "HD_SUCCESS", "HD_DEVICE_FAULT", "HD_COMM_ERROR", "HD_EXCEEDED_MAX_FORCE",
    "HD_INVALID_VALUE", "HD_WARM_MOTORS",
    "DEV_NOT_STARTED", "DEV_LIBRARY_NOT_FOUND", "DEV_LIBRARY_INVALID", "DEV_NONFINITE_STATE",
    "DEV_PLANT_EXCEPTION", "DEV_CALLBACK_EXCEPTION", "DEV_TIMEOUT",
    "TOUCH_JOINT_QUANTUM_RAD", "JOINT_TORQUE_HD_PER_NM", "TOUCH_PEAK_FORCE_N",
]
