"""One agent's controller for a live loop: the compiled law with its buffers allocated once.

``AgentController(scenario, agent_id)`` packs the agent's gains and
discretized filter, allocates every state and output array, and exposes

    init(t, y_or_q)                  first tick (sets p(0), e(0), accumulators)
    step(t, y_or_q, peer_e, peer_ef, delta) -> command   one tick

``t`` is the tick's experiment time. On the nominal grid (``t = k dt``) the
kernels run exactly as the simulator runs them. When the period varies (a
loop driven by a device's own servo frames), ``step`` uses the measured
interval: the filter's last hold is re-advanced over the real interval
(exact zero-order hold, ``filter_matrices_into``) and the update laws'
quadrature weights each sample by its own interval (the trapezoid rule for
a uniform period).

where the measurement is the law's input (``spec.measures``: joint angles
``q``, or the task position ``x``) and the command is a joint torque (N m),
or for a force law (``spec.command == "force"``) the Cartesian force (N) --
map it with ``joint_torque(q, force)`` for a joint-torque device. The
simulator runs the same kernels (``sim.engine._simulate``), so a live agent
and a simulated one compute the same numbers from the same inputs.
"""
from __future__ import annotations

import numpy as np

from .. import models
from ..config import Scenario
from ..control import registry
from ..control.filters import filter_advance, filter_matrices_into
from ..control.gains import K1, K2, KF
from ..control.dispatch import for_law, law_step_flat
from ..control.law import new_output, new_state, params_for
from ..models.smallmat import tmatvec


class AgentController:
    def __init__(self, scen: Scenario, agent_id: int):
        self.scenario = scen
        self.spec = spec = registry.get(scen.law)
        index = scen.agent_index(agent_id)
        self.agent = a = scen.agents[index]
        info = scen.model_info
        self.kind = info.kind
        self.dt = scen.dt
        self.alpha = scen.alpha
        self.in_links = scen.in_links(agent_id)
        n_in = len(self.in_links)
        m = scen.error_dim
        n, p = info.n_dof, info.n_params
        self.params = params_for(scen, index, spec)
        self.phi, self.gam = self.params.phi, self.params.gam
        self._kf = a.gains[KF].copy() if spec.has_rf else np.zeros(m)
        self._c = 1.0 if spec.has_rf else 0.0
        self._phi_h, self._gam_h = self.phi.copy(), self.gam.copy()  # the filter over a measured interval
        self.k3 = np.array([scen.links[l].k3 for l in self.in_links]).reshape(n_in, m)
        self.k4 = np.array([scen.links[l].k4 for l in self.in_links]).reshape(n_in, m)
        self.geometry = self.params.geometry
        self.state = new_state(m, p, n)
        self.out = o = new_output(m, n, p)
        self._xf_prev = np.zeros((m, 2))
        self._e_prev = np.zeros(m)
        self._t_prev = None
        # the outputs, by name (views of ``out``)
        self.e, self.ef, self.rf, self.x = o.e, o.ef, o.rf, o.x
        self.theta_hat, self.b_hat, self.force = o.theta_hat, o.b_hat, o.force
        self.theta_hat[:] = self.params.theta_hat0
        self.command = o.force if spec.commands_force else o.tau
        # the law's entry from Python takes the records' fields flat (numba unboxes arrays fast, tuples not)
        self._fields = (*self.params, *self.state, *self.out)
        self._law_id = spec.law_id
        self._step = for_law(law_step_flat, spec)

    @property
    def n_in(self) -> int:
        return len(self.in_links)

    def init(self, t: float, y: np.ndarray) -> None:
        self.spec.init(t, y, self.dt, self.params, self.state)
        self.e[:] = self.state.e0
        self.ef[:] = 0.0
        self._t_prev = None

    def step(self, t: float, y: np.ndarray, peer_e: np.ndarray, peer_ef: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """One tick; ``peer_e``/``peer_ef`` (n_in, m) in the order of ``in_links``; returns ``command``."""
        dt = self.dt
        xf = self.state.xf
        if self._t_prev is not None:
            h = t - self._t_prev
            if abs(h - self.dt) > 1e-9:  # off the nominal period (more than rounding): the measured one
                dt = h
                gains = self.params.gains
                filter_matrices_into(gains[K1], gains[K2], self._kf, self._c, self.alpha, h, self._phi_h,
                                     self._gam_h)
                np.copyto(xf, self._xf_prev)
                filter_advance(self._e_prev, self._phi_h, self._gam_h, xf)
        np.copyto(self._xf_prev, xf)
        self._t_prev = t
        self._step(self._law_id, t, y, dt, peer_e, peer_ef, delta, self.k3, self.k4, *self._fields)
        np.copyto(self._e_prev, self.e)
        return self.command

    def joint_torque(self, q: np.ndarray, force: np.ndarray) -> np.ndarray:
        """``J(q)' F`` for a task-space command on a joint-torque device."""
        return tmatvec(models.jacobian(self.kind, q, self.geometry), force)

