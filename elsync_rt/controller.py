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

where the measurement is the law's input (joint angles ``q``, or for
``robust_task`` the task position ``x``; ``redundant`` takes ``q``) and the
command is a joint torque (N m), or for ``robust_task`` the Cartesian force
(N) — map it with ``joint_torque(q, force)`` for a joint-torque device. The
simulator runs the same kernels (``simulator._simulate``), so a live agent
and a simulated one compute the same numbers from the same inputs.
"""
from __future__ import annotations

import numpy as np

from . import models
from .config import Scenario
from .control.adaptive import adaptive_init, adaptive_step
from .control.filters import filter_advance, filter_matrices, filter_matrices_into
from .control.gains import K1, K2, KF
from .control.redundant import redundant_init, redundant_step
from .control.robust import robust_init, robust_step
from .smallmat import tmatvec


class AgentController:
    def __init__(self, scen: Scenario, agent_id: int):
        self.scenario = scen
        self.agent = scen.agents[scen.agent_index(agent_id)]
        info = scen.model_info
        self.kind = info.kind
        self.law = scen.law
        self.dt = scen.dt
        self.alpha = scen.alpha
        self.in_links = scen.in_links(agent_id)
        n_in = len(self.in_links)
        m = scen.error_dim
        n, p = info.n_dof, info.n_params
        a = self.agent
        self.gains = np.ascontiguousarray(a.gains)
        self.g_theta = a.gamma_theta.copy()
        kf = a.gains[KF] if scen.law != "adaptive" else None
        self.phi, self.gam = filter_matrices(a.gains[K1], a.gains[K2], kf, scen.alpha, scen.dt)
        self._kf = a.gains[KF].copy() if kf is not None else np.zeros(m)
        self._c = 0.0 if kf is None else 1.0
        self._phi_h, self._gam_h = self.phi.copy(), self.gam.copy()  # the filter over a measured interval
        self.des_offset = scen.desired.offset
        self.des_terms = np.ascontiguousarray(scen.desired.terms)
        self.k3 = np.array([scen.links[l].k3 for l in self.in_links]).reshape(n_in, m)
        self.k4 = np.array([scen.links[l].k4 for l in self.in_links]).reshape(n_in, m)
        self.geometry = a.geometry.copy()
        self.subtask = scen.subtask.copy()
        self.th0 = a.theta_hat0.copy()
        self.b0 = a.b_hat0.copy()
        # state
        self.xf = np.zeros((m, 2))
        self.e0 = np.zeros(m)
        self.ye0 = np.zeros(p)
        self.acc_th = np.zeros(p)
        self.acc_s = np.zeros(m)
        self._xf_prev = np.zeros((m, 2))
        self._e_prev = np.zeros(m)
        self._t_prev = None
        # outputs
        self.e = np.zeros(m)
        self.ef = np.zeros(m)
        self.rf = np.zeros(m)
        self.x = np.zeros(m)
        self.theta_hat = self.th0.copy()
        self.b_hat = np.zeros(m)
        self.force = np.zeros(m)  # redundant: the bracket applied through J'
        self.command = np.zeros(m if scen.law == "robust_task" else n)

    @property
    def n_in(self) -> int:
        return len(self.in_links)

    def init(self, t: float, y: np.ndarray) -> None:
        if self.law == "adaptive":
            adaptive_init(t, y, self.kind, self.des_offset, self.des_terms, self.gains, self.dt, self.xf, self.e0,
                          self.ye0, self.acc_th, self.acc_s)
        elif self.law == "redundant":
            redundant_init(t, y, self.kind, self.geometry, self.des_offset, self.des_terms, self.gains, self.xf,
                           self.e0)
        else:
            robust_init(t, y, self.des_offset, self.des_terms, self.gains, self.dt, self.xf, self.e0, self.acc_s)
        self.e[:] = self.e0
        self.ef[:] = 0.0
        self._t_prev = None

    def step(self, t: float, y: np.ndarray, peer_e: np.ndarray, peer_ef: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """One tick; ``peer_e``/``peer_ef`` (n_in, m) in the order of ``in_links``; returns ``command``."""
        dt = self.dt
        if self._t_prev is not None:
            h = t - self._t_prev
            if abs(h - self.dt) > 1e-9:  # off the nominal period (more than rounding): the measured one
                dt = h
                filter_matrices_into(self.gains[K1], self.gains[K2], self._kf, self._c, self.alpha, h,
                                     self._phi_h, self._gam_h)
                np.copyto(self.xf, self._xf_prev)
                filter_advance(self._e_prev, self._phi_h, self._gam_h, self.xf)
        np.copyto(self._xf_prev, self.xf)
        self._t_prev = t
        self._kernel(t, y, peer_e, peer_ef, delta, dt)
        np.copyto(self._e_prev, self.e)
        return self.command

    def _kernel(self, t, y, peer_e, peer_ef, delta, dt):
        if self.law == "adaptive":
            adaptive_step(t, y, self.kind, self.des_offset, self.des_terms, peer_e, peer_ef, delta, self.k3, self.k4,
                          self.gains, self.g_theta, self.phi, self.gam, dt, self.th0, self.b0, self.e0, self.ye0,
                          self.xf, self.acc_th, self.acc_s, self.e, self.ef, self.rf, self.theta_hat, self.b_hat,
                          self.command)
        elif self.law == "redundant":
            redundant_step(t, y, self.kind, self.geometry, self.des_offset, self.des_terms, peer_e, peer_ef, delta,
                           self.k3, self.k4, self.gains, self.alpha, self.subtask, self.th0, self.phi, self.gam,
                           self.xf, self.x, self.e, self.ef, self.rf, self.force, self.command)
        else:
            robust_step(t, y, self.des_offset, self.des_terms, peer_e, peer_ef, delta, self.k3, self.k4, self.gains,
                        self.phi, self.gam, dt, self.b0, self.e0, self.xf, self.acc_s, self.e, self.ef, self.rf,
                        self.b_hat, self.command)

    def joint_torque(self, q: np.ndarray, force: np.ndarray) -> np.ndarray:
        """``J(q)' F`` for a task-space command on a joint-torque device."""
        return tmatvec(models.jacobian(self.kind, q, self.geometry), force)
