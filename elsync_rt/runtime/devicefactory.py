"""Build an agent's device from its configuration (the edge where runtime meets ``devices``).

The device type (``device.type``) and how it is built come from the device registry
(:mod:`devices.registry`: ``sim`` in ``devices/sim.py``, ``touch`` in ``devices/touch.py``). This
module resolves what every type is built from, a :class:`devices.registry.DeviceSetup`: the
validated ``device:`` section, the command limits of the device's mode, ``q0``, and the
scenario's model of the plant as plain functions (``elsync_rt.models``, and its compiled Heun,
``models.integrate``, the simulator's too, so that a simulated device and the simulator integrate
alike; with it the simulated device's read and write as one compiled call each,
:mod:`elsync_rt.runtime.simkernel`).
"""
from __future__ import annotations

import numpy as np
from devices import registry
from devices.registry import DeviceSetup, PlantModel
from devices.sim import SimKernels

from .. import models
from ..config import Agent, Scenario


def build_device(scen: Scenario, agent: Agent):
    """The device of ``agent`` in ``scen`` (not started)."""
    dev = agent.device
    limits = np.where(np.isfinite(dev.limits), dev.limits, 1e6)  # "unlimited" still needs a number
    setup = DeviceSetup(dev.settings, dev.mode, limits, agent.q0, lambda: plant_model(scen, agent))
    return registry.get(dev.type).make(setup)


def plant_model(scen: Scenario, agent: Agent) -> PlantModel:
    """The scenario's model of ``agent``'s plant: its true parameters and geometry (copies)."""
    from ..models.integrate import plant_heun_into
    from .simkernel import sim_advance, sim_read, sim_write

    kind = scen.model_info.kind
    n = scen.model_info.n_dof
    n_th, n_geo = agent.params.size, agent.geometry.size
    # one buffer [th | geo | vecs | fd_mats] (copies of the parameters and geometry, then the Heun's
    # scratch, allocated once), so the fast path's kernels take the plant as one array (simkernel._plant)
    p = np.zeros(n_th + n_geo + 7 * n + 2 * n * n)
    o = n_th + n_geo
    th, geo = p[:n_th], p[n_th:o]
    th[:] = agent.params
    geo[:] = agent.geometry
    vecs, fd_mats = p[o:o + 7 * n].reshape(7, n), p[o + 7 * n:].reshape(2, n, n)
    heun, fd_vecs = vecs[:4], vecs[4:]

    def dynamics(q, qd, tau):
        return models.forward_dynamics(kind, q, qd, tau, th)

    def fk(q):
        return models.fk(kind, q, geo)

    def jacobian(q):
        return models.jacobian(kind, q, geo)

    def stepper(q, qd, tau, h, nsub):  # the simulator's compiled Heun (models.integrate), so the plants agree
        plant_heun_into(kind, q, qd, tau, th, h, nsub, heun, fd_mats, fd_vecs)

    # the same Heun on the same scratch, fused with the device's own arithmetic (SimDevice's fast path)
    kernels = SimKernels(sim_read, sim_write, sim_advance, (kind, n_th, n_geo, p))
    return PlantModel(dynamics, fk, jacobian, stepper, kernels)
