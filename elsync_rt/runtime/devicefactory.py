"""Build an agent's device from its configuration (the edge where runtime meets ``devices``).

- ``type: sim``: :class:`devices.SimDevice` integrating the scenario's model
  (its ``params`` are the simulated plant) with the Touch's encoder
  quantization, in joint or Cartesian mode.
- ``type: touch``: :class:`devices.TouchDevice` over the OpenHaptics HD API;
  ``library`` (default ``libHD.so``) and ``name`` (default "Default Device"), and the
  device-side watchdog and error settings (``command_timeout``, ``stall_timeout``,
  ``force_error_limit``, ``force_error_window``, ``warm_clear``, ``device_fault_hold``,
  ``device_fault_clear``, seconds) and ``calibrate``.
"""
from __future__ import annotations

import numpy as np

from .. import models
from ..config import TOUCH_TIMING_KEYS, Agent, Scenario


def build_device(scen: Scenario, agent: Agent):
    import devices

    dev_cfg = agent.device
    mode = dev_cfg.get("mode", "joint")
    kind = scen.model_info.kind
    geo = agent.geometry.copy()
    if mode == "cartesian":
        limits = agent.force_limit
    else:
        limits = agent.torque_limit
    limits = np.where(np.isfinite(limits), limits, 1e6)  # "unlimited" still needs a number
    if dev_cfg.get("type", "sim") == "touch":
        if len(limits) < 3:  # the Touch has 3 actuated joints; the model may use the first ones only
            limits = np.concatenate([limits, np.full(3 - len(limits), limits.max())])
        kw = {arg: float(dev_cfg[k]) for k, (arg, _, _) in TOUCH_TIMING_KEYS.items() if k in dev_cfg}
        if "force_error_limit" in dev_cfg:
            kw["force_error_limit"] = int(dev_cfg["force_error_limit"])
        return devices.TouchDevice(library_path=str(dev_cfg.get("library", "libHD.so")),
                                   device_name=dev_cfg.get("name", "Default Device"), mode=mode,
                                   limits=np.minimum(limits, 1e3), calibrate=bool(dev_cfg.get("calibrate", True)),
                                   **kw)
    th = agent.params.copy()

    def dynamics(q, qd, tau):
        return models.forward_dynamics(kind, q, qd, tau, th)

    def fk(q):
        return models.fk(kind, q, geo)

    def jacobian(q):
        return models.jacobian(kind, q, geo)

    from ..sim.engine import plant_heun

    def stepper(q, qd, tau, h, nsub):  # the simulator's compiled Heun, so live and simulated plants agree
        plant_heun(kind, q, qd, tau, th, h, nsub)

    quantum = dev_cfg.get("encoder_resolution", "touch")
    kwargs = {} if quantum == "touch" else {"quantum_rad": float(quantum)}
    return devices.SimDevice(dynamics, agent.q0, limits=limits, mode=mode,
                             fk=fk if mode == "cartesian" else None,
                             jacobian=jacobian if mode == "cartesian" else None, stepper=stepper, **kwargs)
