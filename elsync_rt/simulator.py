"""Offline simulator of a whole network, running the same control kernels as a live agent.

Per tick ``t_k = k dt``: every agent measures its position, reads each
in-neighbour's history at ``t_k - T_ij(t_k)`` (``net.delay.sample_delayed``,
the live agents' function; a sample sent at tick k reaches peers from tick
k+1 on, as on a network), runs its law, and the plants are integrated to the
next tick with Heun (``substeps`` per tick), torque and disturbance held.
The whole loop is compiled (numba), so many agents and many runs are cheap;
the result is arrays, which ``run`` turns into a summary and an MCAP log.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import models
from .smallmat import tmatvec
from .config import Scenario
from .control.adaptive import adaptive_init, adaptive_init_velocity_form, adaptive_step, adaptive_step_velocity_form
from .control.filters import filter_matrices
from .control.gains import K1, K2, KF
from .control.redundant import redundant_init, redundant_step
from .control.robust import robust_init, robust_step
from .net.delay import sample_delayed
from .signals import TERM_WIDTH, eval_scalar

LAW_ID = {"adaptive": 0, "robust": 1, "robust_task": 2, "redundant": 3}


@njit(cache=True)
def _plant_step(kind, q, qd, tau, th, dt, substeps):
    """Heun (RK2) from t to t + dt with ``tau`` held, in place."""
    plant_heun(kind, q, qd, tau, th, dt / substeps, substeps)


@njit(cache=True)
def plant_heun(kind, q, qd, tau, th, h, substeps):
    """``substeps`` Heun (RK2) steps of length ``h`` with ``tau`` held, in place on ``q``, ``qd``.

    Also the simulated device's integrator (devicefactory), so a live agent's
    simulated plant integrates exactly as the simulator's.
    """
    for _ in range(substeps):
        a0 = models.forward_dynamics(kind, q, qd, tau, th)
        q1 = q + h * qd
        v1 = qd + h * a0
        a1 = models.forward_dynamics(kind, q1, v1, tau, th)
        for j in range(q.shape[0]):
            q[j] += 0.5 * h * (qd[j] + v1[j])
            qd[j] += 0.5 * h * (a0[j] + a1[j])


@njit(cache=True)
def _measure(law, kind, q, geo, y):
    if law == 2:
        x = models.fk(kind, q, geo)
        for a in range(y.shape[0]):
            y[a] = x[a]
    else:
        for a in range(y.shape[0]):
            y[a] = q[a]


@njit(cache=True)
def _simulate(law, kind, dt, n_ticks, substeps, velocity_form,
              th_true, geo, q0, des_offset, des_terms,
              link_from, link_to, delay_offset, delay_terms, delta, k3, k4, in_links,
              gains, g_theta, alpha, phi, gam, th0, b0, subtask,
              dist_agent, dist_axis, dist_t0, dist_t1, dist_amp, tau_limit, force_limit,
              rec_q, rec_x, rec_e, rec_ef, rec_rf, rec_tau, rec_u, rec_th, rec_b,
              rec_peer, rec_delay_req, rec_delay_real, rec_late):
    n_agents = q0.shape[0]
    n = q0.shape[1]
    m = rec_e.shape[2]
    n_par = th_true.shape[1]
    q = q0.copy()
    qd = np.zeros((n_agents, n))
    xf = np.zeros((n_agents, m, 2))
    e0 = np.zeros((n_agents, m))
    ye0 = np.zeros((n_agents, n_par))
    acc_th = np.zeros((n_agents, n_par))
    acc_s = np.zeros((n_agents, m))
    hist = np.zeros((n_agents, n_ticks, 2 * m))  # what each agent sent: [e, e_f] per tick
    hist_ticks = np.arange(n_ticks)
    y = np.zeros(m)
    tau = np.zeros((n_agents, n))
    max_in = in_links.shape[1]
    peer_e = np.zeros((max_in, m))
    peer_ef = np.zeros((max_in, m))
    peer_delta = np.zeros(max_in)
    peer_k3 = np.zeros((max_in, m))
    peer_k4 = np.zeros((max_in, m))
    buf = np.zeros(2 * m)
    force = np.zeros(m)

    # t = 0: initial states, and the initial samples agents exchange before the start
    for i in range(n_agents):
        _measure(law, kind, q[i], geo[i], y)
        if law == 0:
            if velocity_form:
                adaptive_init_velocity_form(0.0, q[i], qd[i], kind, des_offset, des_terms, gains[i], dt, xf[i],
                                            e0[i], acc_th[i], acc_s[i])
            else:
                adaptive_init(0.0, q[i], kind, des_offset, des_terms, gains[i], dt, xf[i], e0[i], ye0[i],
                              acc_th[i], acc_s[i])
        elif law == 3:
            redundant_init(0.0, q[i], kind, geo[i], des_offset, des_terms, gains[i], xf[i], e0[i])
        else:
            robust_init(0.0, y, des_offset, des_terms, gains[i], dt, xf[i], e0[i], acc_s[i])
        for a in range(m):
            hist[i, 0, a] = e0[i, a]  # e_f(0) = 0

    for k in range(n_ticks):
        t = k * dt
        newest = k - 1 if k > 0 else 0
        for i in range(n_agents):
            # peer samples at t - T_ij(t)
            nl = 0
            for s in range(max_in):
                l = in_links[i, s]
                if l < 0:
                    break
                req = eval_scalar(t, delay_offset[l], delay_terms[l])
                src, late = sample_delayed(hist[link_from[l]], hist_ticks, newest, (t - req) / dt, buf)
                for a in range(m):
                    peer_e[s, a] = buf[a]
                    peer_ef[s, a] = buf[m + a]
                    peer_k3[s, a] = k3[l, a]
                    peer_k4[s, a] = k4[l, a]
                    rec_peer[l, k, a] = buf[a]
                    rec_peer[l, k, m + a] = buf[m + a]
                peer_delta[s] = delta[l]
                rec_delay_req[l, k] = req
                rec_delay_real[l, k] = t - src * dt
                rec_late[l, k] = late
                nl += 1
            pe = peer_e[:nl]
            pef = peer_ef[:nl]
            pd = peer_delta[:nl]
            p3 = peer_k3[:nl]
            p4 = peer_k4[:nl]
            _measure(law, kind, q[i], geo[i], y)
            if law == 0:
                if velocity_form:
                    adaptive_step_velocity_form(t, q[i], qd[i], kind, des_offset, des_terms, pe, pef, pd, p3, p4,
                                                gains[i], g_theta[i], phi[i], gam[i], dt, th0[i], b0[i], xf[i],
                                                acc_th[i], acc_s[i], rec_e[i, k], rec_ef[i, k], rec_rf[i, k],
                                                rec_th[i, k], rec_b[i, k], tau[i])
                else:
                    adaptive_step(t, q[i], kind, des_offset, des_terms, pe, pef, pd, p3, p4, gains[i], g_theta[i],
                                  phi[i], gam[i], dt, th0[i], b0[i], e0[i], ye0[i], xf[i], acc_th[i], acc_s[i],
                                  rec_e[i, k], rec_ef[i, k], rec_rf[i, k], rec_th[i, k], rec_b[i, k], tau[i])
                for a in range(n):
                    rec_u[i, k, a] = tau[i, a]
            elif law == 3:
                redundant_step(t, q[i], kind, geo[i], des_offset, des_terms, pe, pef, pd, p3, p4, gains[i], alpha,
                               subtask[i], th0[i], phi[i], gam[i], xf[i], rec_x[i, k], rec_e[i, k], rec_ef[i, k],
                               rec_rf[i, k], rec_u[i, k], tau[i])
                for j in range(n_par):
                    rec_th[i, k, j] = th0[i, j]
            else:
                robust_step(t, y, des_offset, des_terms, pe, pef, pd, p3, p4, gains[i], phi[i], gam[i], dt, b0[i],
                            e0[i], xf[i], acc_s[i], rec_e[i, k], rec_ef[i, k], rec_rf[i, k], rec_b[i, k],
                            rec_u[i, k])
                if law == 2:
                    for a in range(m):  # a force-controlled device clamps the force it is sent
                        force[a] = min(max(rec_u[i, k, a], -force_limit[i, a]), force_limit[i, a])
                    jac = models.jacobian(kind, q[i], geo[i])
                    tj = tmatvec(jac, force)
                    for j in range(n):
                        tau[i, j] = tj[j]
                    for a in range(m):
                        rec_x[i, k, a] = y[a]
                else:
                    for j in range(n):
                        tau[i, j] = rec_u[i, k, j]
            for a in range(m):
                hist[i, k, a] = rec_e[i, k, a]
                hist[i, k, m + a] = rec_ef[i, k, a]
            for j in range(n):
                rec_q[i, k, j] = q[i, j]
                rec_tau[i, k, j] = tau[i, j]
        # plants: torque (clamped to the device limits, as a device does) and disturbance held over the tick
        for i in range(n_agents):
            applied = tau[i].copy()
            for j in range(n):
                if applied[j] > tau_limit[i, j]:
                    applied[j] = tau_limit[i, j]
                elif applied[j] < -tau_limit[i, j]:
                    applied[j] = -tau_limit[i, j]
            for d in range(dist_agent.shape[0]):
                if dist_agent[d] == i and dist_t0[d] <= t < dist_t1[d]:
                    if law == 2 or law == 3:  # a task-space force on the end effector
                        force[:] = 0.0
                        force[dist_axis[d]] = dist_amp[d]
                        applied += tmatvec(models.jacobian(kind, q[i], geo[i]), force)
                    else:
                        applied[dist_axis[d]] += dist_amp[d]
            _plant_step(kind, q[i], qd[i], applied, th_true[i], dt, substeps)


@dataclass
class SimResult:
    """Arrays of one simulated run; index [agent, tick, axis]. Links index [link, tick]."""

    scenario: Scenario
    t: np.ndarray
    q: np.ndarray
    x: np.ndarray | None
    e: np.ndarray
    ef: np.ndarray
    rf: np.ndarray
    tau: np.ndarray
    force: np.ndarray | None
    theta_hat: np.ndarray | None
    b_hat: np.ndarray | None
    peer: np.ndarray  # [link, tick, 2m]: e_j, ef_j used
    delay_requested: np.ndarray
    delay_realized: np.ndarray
    late: np.ndarray
    wall_time: float


def pack(scen: Scenario) -> dict:
    """The scenario as the arrays the kernel takes (also what a sweep would batch)."""
    info = scen.model_info
    m = scen.error_dim
    ids = [a.id for a in scen.agents]
    index = {aid: i for i, aid in enumerate(ids)}
    n_links = len(scen.links)
    kmax = max([len(l.delay.terms) for l in scen.links] + [1])
    delay_terms = np.zeros((n_links, kmax, TERM_WIDTH))
    for l, link in enumerate(scen.links):
        delay_terms[l, :len(link.delay.terms)] = link.delay.terms
    in_lists = [scen.in_links(a.id) for a in scen.agents]
    max_in = max([len(x) for x in in_lists] + [1])
    in_links = -np.ones((len(ids), max_in), dtype=np.int64)
    for i, lst in enumerate(in_lists):
        in_links[i, :len(lst)] = lst
    phis, gams = [], []
    for a in scen.agents:
        kf = a.gains[KF] if scen.law != "adaptive" else None
        phi, gam = filter_matrices(a.gains[K1], a.gains[K2], kf, scen.alpha, scen.dt)
        phis.append(phi)
        gams.append(gam)
    return dict(
        law=LAW_ID[scen.law], kind=info.kind, dt=scen.dt,
        th_true=np.array([a.params for a in scen.agents]),
        geo=np.array([a.geometry for a in scen.agents]).reshape(len(ids), -1),
        q0=np.array([a.q0 for a in scen.agents]),
        des_offset=scen.desired.offset, des_terms=scen.desired.terms,
        link_from=np.array([index[l.sender] for l in scen.links], dtype=np.int64).reshape(-1),
        link_to=np.array([index[l.receiver] for l in scen.links], dtype=np.int64).reshape(-1),
        delay_offset=np.array([l.delay.offset[0] for l in scen.links]).reshape(-1),
        delay_terms=delay_terms,
        delta=np.full(n_links, 1.0 if scen.sync else 0.0),
        k3=np.array([l.k3 for l in scen.links]).reshape(n_links, m),
        k4=np.array([l.k4 for l in scen.links]).reshape(n_links, m),
        in_links=in_links,
        gains=np.array([a.gains for a in scen.agents]),
        g_theta=np.array([a.gamma_theta for a in scen.agents]),
        alpha=scen.alpha, phi=np.array(phis), gam=np.array(gams),
        th0=np.array([a.theta_hat0 for a in scen.agents]),
        b0=np.array([a.b_hat0 for a in scen.agents]),
        subtask=np.repeat(scen.subtask[None], len(ids), axis=0),
        dist_agent=np.array([index[d.agent] for d in scen.disturbances], dtype=np.int64).reshape(-1),
        dist_axis=np.array([d.axis for d in scen.disturbances], dtype=np.int64).reshape(-1),
        dist_t0=np.array([d.start for d in scen.disturbances]).reshape(-1),
        dist_t1=np.array([d.stop for d in scen.disturbances]).reshape(-1),
        dist_amp=np.array([d.amplitude for d in scen.disturbances]).reshape(-1),
        tau_limit=np.array([a.torque_limit for a in scen.agents]),
        force_limit=np.array([a.force_limit for a in scen.agents]),
    )


def simulate(scen: Scenario, *, velocity_form: bool = False) -> SimResult:
    """Run the scenario (sync and duration as configured) and return the arrays."""
    if velocity_form and scen.law != "adaptive":
        raise ValueError("the velocity-form cross-check exists for the adaptive law only")
    p = pack(scen)
    info = scen.model_info
    n_agents, n, m, n_par = len(scen.agents), info.n_dof, scen.error_dim, info.n_params
    n_links = len(scen.links)
    n_ticks = int(round(scen.duration / scen.dt)) + 1
    rec = dict(
        rec_q=np.zeros((n_agents, n_ticks, n)), rec_x=np.zeros((n_agents, n_ticks, m)),
        rec_e=np.zeros((n_agents, n_ticks, m)), rec_ef=np.zeros((n_agents, n_ticks, m)),
        rec_rf=np.zeros((n_agents, n_ticks, m)), rec_tau=np.zeros((n_agents, n_ticks, n)),
        rec_u=np.zeros((n_agents, n_ticks, max(m, n))), rec_th=np.zeros((n_agents, n_ticks, n_par)),
        rec_b=np.zeros((n_agents, n_ticks, m)), rec_peer=np.zeros((n_links, n_ticks, 2 * m)),
        rec_delay_req=np.zeros((n_links, n_ticks)), rec_delay_real=np.zeros((n_links, n_ticks)),
        rec_late=np.zeros((n_links, n_ticks), dtype=np.bool_),
    )
    start = time.perf_counter()
    _simulate(p["law"], p["kind"], p["dt"], n_ticks, scen.substeps, velocity_form,
              p["th_true"], p["geo"], p["q0"], p["des_offset"], p["des_terms"],
              p["link_from"], p["link_to"], p["delay_offset"], p["delay_terms"], p["delta"], p["k3"], p["k4"],
              p["in_links"], p["gains"], p["g_theta"], p["alpha"], p["phi"], p["gam"], p["th0"], p["b0"],
              p["subtask"], p["dist_agent"], p["dist_axis"], p["dist_t0"], p["dist_t1"], p["dist_amp"],
              p["tau_limit"], p["force_limit"], **rec)
    wall = time.perf_counter() - start
    task = scen.task_space
    return SimResult(
        scenario=scen, t=np.arange(n_ticks) * scen.dt, q=rec["rec_q"],
        x=rec["rec_x"] if task else None, e=rec["rec_e"], ef=rec["rec_ef"], rf=rec["rec_rf"],
        tau=rec["rec_tau"], force=rec["rec_u"][:, :, :m] if task else None,
        theta_hat=rec["rec_th"] if scen.law in ("adaptive", "redundant") else None,
        b_hat=rec["rec_b"] if scen.law in ("adaptive", "robust", "robust_task") else None,
        peer=rec["rec_peer"], delay_requested=rec["rec_delay_req"], delay_realized=rec["rec_delay_real"],
        late=rec["rec_late"], wall_time=wall)
