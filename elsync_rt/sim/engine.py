"""Offline simulator of a whole network, running the same control kernels as a live agent.

Per tick ``t_k = k dt``: every agent measures its position, reads each
in-neighbour's history at ``t_k - T_ij(t_k)`` (``net.delay.sample_delayed``,
the live agents' function; a sample sent at tick k reaches peers from tick
k+1 on, as on a network), runs its law, and the plants are integrated to the
next tick with Heun (``substeps`` per tick), torque and disturbance held.
The whole loop is compiled (numba), so many agents and many runs are cheap;
the result is arrays, which ``run`` turns into a summary and an MCAP log.

The loop calls the law through ``control.dispatch`` (one compiled, cached
loop for the built-in laws). A law registered without a branch there gets a
copy of the same loop, compiled for it in this process (``dispatch.for_law``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .. import models
from ..config import Scenario
from ..control import dispatch, registry
from ..control.dispatch import law_init, law_step
from ..control.law import LawSpec, PeerInputs, new_output, new_state, params_for
from ..models.signals import TERM_WIDTH, eval_scalar
from ..models.smallmat import tmatvec
from ..net.delay import sample_delayed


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


class Plant(NamedTuple):
    """The simulated plants, one row per agent.

    Parameters
    ----------
    params : (N, P) float
        True model parameters (``models.MODELS[...].param_names``).
    geometry : (N, g) float
        Geometry (m) for the kinematics.
    q0 : (N, n) float
        Initial joint angles (rad); ``q'(0) = 0``.
    torque_limit : (N, n) float
        Joint torque limits (N m; inf = none): the applied torque is clamped to them.
    force_limit : (N, m) float
        Task force limits (N; inf = none) of a force-commanding law.
    """

    params: np.ndarray
    geometry: np.ndarray
    q0: np.ndarray
    torque_limit: np.ndarray
    force_limit: np.ndarray


class Network(NamedTuple):
    """The directed links, indexed by link ``l``; ``in_links[i]`` lists agent ``i``'s (-1 pads).

    Parameters
    ----------
    sender : (L,) int
        Index of the sending agent.
    delay_offset : (L,) float
        Mean delay (s).
    delay_terms : (L, K, TERM_WIDTH) float
        Packed terms of ``T_ij(t)`` (``models.signals``).
    delta : (L,) float
        1.0 with sync on, 0.0 off.
    k3, k4 : (L, m) float
        Sync gains per link.
    in_links : (N, max_in) int
        Links into each agent, -1 padded.
    """

    sender: np.ndarray
    delay_offset: np.ndarray
    delay_terms: np.ndarray
    delta: np.ndarray
    k3: np.ndarray
    k4: np.ndarray
    in_links: np.ndarray


class Disturbances(NamedTuple):
    """Scenario disturbances: on ``agent`` (index), error axis ``axis``, ``start <= t < stop`` (s),
    ``amplitude`` (N m on a joint, or N along a task axis); each (D,)."""

    agent: np.ndarray
    axis: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    amplitude: np.ndarray


class Record(NamedTuple):
    """What the loop records, index ``[agent, tick, axis]`` (links ``[link, tick]``); shapes in ``SimResult``."""

    q: np.ndarray
    x: np.ndarray
    e: np.ndarray
    ef: np.ndarray
    rf: np.ndarray
    tau: np.ndarray
    force: np.ndarray
    theta_hat: np.ndarray
    b_hat: np.ndarray
    peer: np.ndarray
    delay_requested: np.ndarray
    delay_realized: np.ndarray
    late: np.ndarray


MEASURE_Q, MEASURE_X, MEASURE_Q_QDOT = 0, 1, 2
#: |e| (rad or m) past which a run counts as diverged and stops (any non-finite e or command does too)
DIVERGENCE_BOUND = 1e3


@njit(cache=True)
def _diverged(o):
    """The law's output of one agent-tick is non-finite or past ``DIVERGENCE_BOUND``."""
    for a in range(o.e.shape[0]):
        v = o.e[a]
        if not (abs(v) <= DIVERGENCE_BOUND):  # also true for NaN
            return True
        if not np.isfinite(o.force[a]):
            return True
    for j in range(o.tau.shape[0]):
        if not np.isfinite(o.tau[j]):
            return True
    return False


@njit(cache=True)
def _measure(measure, kind, q, qd, geo, y):
    """The law's input: ``q`` itself, ``x = f(q)`` into ``y``, or ``[q, q']`` into ``y`` (velocity form)."""
    if measure == MEASURE_Q:
        return q
    if measure == MEASURE_X:
        x = models.fk(kind, q, geo)
        for a in range(x.shape[0]):
            y[a] = x[a]
    else:
        n = q.shape[0]
        for j in range(n):
            y[j] = q[j]
            y[n + j] = qd[j]
    return y


@njit(cache=True)
def _read_peers(i, k, t, dt, net, hist, hist_ticks, newest, buf, peer_e, peer_ef, peer_delta, peer_k3, peer_k4, rec):
    """Agent ``i``'s in-neighbour samples at ``t - T_ij(t)`` into the peer buffers (and ``rec``); returns how many.

    ``hist`` (N, T, 2m) is what every agent sent per tick; ``newest`` the last tick a peer's sample has
    reached the receiver by (a sample sent at tick k arrives from tick k+1 on).
    """
    m = peer_e.shape[1]
    nl = 0
    for s in range(net.in_links.shape[1]):
        l = net.in_links[i, s]
        if l < 0:
            break
        req = eval_scalar(t, net.delay_offset[l], net.delay_terms[l])
        src, late = sample_delayed(hist[net.sender[l]], hist_ticks, newest, (t - req) / dt, buf)
        for a in range(m):
            peer_e[s, a] = buf[a]
            peer_ef[s, a] = buf[m + a]
            peer_k3[s, a] = net.k3[l, a]
            peer_k4[s, a] = net.k4[l, a]
            rec.peer[l, k, a] = buf[a]
            rec.peer[l, k, m + a] = buf[m + a]
        peer_delta[s] = net.delta[l]
        rec.delay_requested[l, k] = req
        rec.delay_realized[l, k] = t - src * dt
        rec.late[l, k] = late
        nl += 1
    return nl


@njit(cache=True)
def _apply_output(i, k, force_command, task, kind, q, y, o, plant, tau, force, hist, rec):
    """The law's output ``o`` of agent ``i`` at tick ``k``: the joint torque ``tau[i]`` it asks for (a force
    command clamped to the force limit and mapped by ``J(q)'``), the record and what the agent sends."""
    m = o.e.shape[0]
    n = q.shape[0]
    if force_command:
        for a in range(m):  # a force-controlled device clamps the force it is sent
            force[a] = min(max(o.force[a], -plant.force_limit[i, a]), plant.force_limit[i, a])
        tj = tmatvec(models.jacobian(kind, q, plant.geometry[i]), force)
        for j in range(n):
            tau[i, j] = tj[j]
        for a in range(m):
            rec.x[i, k, a] = y[a]
    else:
        for j in range(n):
            tau[i, j] = o.tau[j]
        if task:
            for a in range(m):
                rec.x[i, k, a] = o.x[a]
    for a in range(m):
        rec.e[i, k, a] = o.e[a]
        rec.ef[i, k, a] = o.ef[a]
        rec.rf[i, k, a] = o.rf[a]
        rec.b_hat[i, k, a] = o.b_hat[a]
        rec.force[i, k, a] = o.force[a]
        hist[i, k, a] = o.e[a]
        hist[i, k, m + a] = o.ef[a]
    for j in range(o.theta_hat.shape[0]):
        rec.theta_hat[i, k, j] = o.theta_hat[j]
    for j in range(n):
        rec.q[i, k, j] = q[j]
        rec.tau[i, k, j] = tau[i, j]


@njit(cache=True)
def _advance_plant(i, t, dt, substeps, task, kind, q, qd, tau_i, plant, dist, force):
    """Plant ``i`` from ``t`` to ``t + dt``: torque clamped to the device limits (as a device does) plus the
    scenario's disturbance (a task-space force on the end effector for a task law), both held."""
    n = q.shape[0]
    applied = tau_i.copy()
    for j in range(n):
        if applied[j] > plant.torque_limit[i, j]:
            applied[j] = plant.torque_limit[i, j]
        elif applied[j] < -plant.torque_limit[i, j]:
            applied[j] = -plant.torque_limit[i, j]
    for d in range(dist.agent.shape[0]):
        if dist.agent[d] == i and dist.start[d] <= t < dist.stop[d]:
            if task:
                force[:] = 0.0
                force[dist.axis[d]] = dist.amplitude[d]
                applied += tmatvec(models.jacobian(kind, q, plant.geometry[i]), force)
            else:
                applied[dist.axis[d]] += dist.amplitude[d]
    _plant_step(kind, q, qd, applied, plant.params[i], dt, substeps)


@njit(cache=True, nogil=True)
def _simulate(law_id, measure, force_command, task, kind, dt, n_ticks, substeps, plant, net, dist, params, states,
              outs, rec):
    """The whole run, in place on ``rec``; returns the number of ticks run.

    Per tick, every agent reads its peers (``_read_peers``), measures, runs its law
    (``control.dispatch.law_step``) and records (``_apply_output``); then every plant advances
    (``_advance_plant``). A run whose error or command goes non-finite or past
    ``DIVERGENCE_BOUND`` stops after recording that tick (``k + 1`` ticks run). The GIL is
    released, so runs on several threads use several cores.

    Parameters
    ----------
    law_id : int
        The law's branch in ``control.dispatch`` (``LawSpec.law_id``).
    measure : int
        What the law measures: ``MEASURE_Q``, ``MEASURE_X`` or ``MEASURE_Q_QDOT``.
    force_command : bool
        The law commands a task force (``o.force``, clamped to the force limit, applied as ``J' F``).
    task : bool
        A task-space law: disturbances are forces on the end effector.
    kind : int
        Model id (``models.KIND``).
    dt : float
        Tick (s).
    n_ticks : int
        Ticks to run, ``t_k = k dt`` for ``k < n_ticks``.
    substeps : int
        Heun steps per tick.
    plant : Plant
    net : Network
    dist : Disturbances
    params, states, outs : tuple of LawParams, LawState, LawOutput
        One per agent (``control.law``).
    rec : Record
        Filled in place, index ``[agent, tick, axis]`` and ``[link, tick]``.
    """
    n_agents = plant.q0.shape[0]
    n = plant.q0.shape[1]
    m = rec.e.shape[2]
    q = plant.q0.copy()
    qd = np.zeros((n_agents, n))
    hist = np.zeros((n_agents, n_ticks, 2 * m))  # what each agent sent: [e, e_f] per tick
    hist_ticks = np.arange(n_ticks)
    y = np.zeros(2 * n if measure == MEASURE_Q_QDOT else m)
    tau = np.zeros((n_agents, n))
    max_in = net.in_links.shape[1]
    peer_e = np.zeros((max_in, m))
    peer_ef = np.zeros((max_in, m))
    peer_delta = np.zeros(max_in)
    peer_k3 = np.zeros((max_in, m))
    peer_k4 = np.zeros((max_in, m))
    buf = np.zeros(2 * m)
    force = np.zeros(m)
    diverged = False

    # t = 0: initial states, and the initial samples agents exchange before the start
    for i in range(n_agents):
        yy = _measure(measure, kind, q[i], qd[i], plant.geometry[i], y)
        law_init(law_id, 0.0, yy, dt, params[i], states[i])
        e0 = states[i].e0
        for a in range(m):
            hist[i, 0, a] = e0[a]  # e_f(0) = 0

    for k in range(n_ticks):
        t = k * dt
        newest = k - 1 if k > 0 else 0
        for i in range(n_agents):
            nl = _read_peers(i, k, t, dt, net, hist, hist_ticks, newest, buf, peer_e, peer_ef, peer_delta, peer_k3,
                             peer_k4, rec)
            peers = PeerInputs(peer_e[:nl], peer_ef[:nl], peer_delta[:nl], peer_k3[:nl], peer_k4[:nl])
            yy = _measure(measure, kind, q[i], qd[i], plant.geometry[i], y)
            o = outs[i]
            law_step(law_id, t, yy, dt, peers, params[i], states[i], o)
            _apply_output(i, k, force_command, task, kind, q[i], yy, o, plant, tau, force, hist, rec)
            if _diverged(o):
                diverged = True
        if diverged:
            return k + 1
        for i in range(n_agents):
            _advance_plant(i, t, dt, substeps, task, kind, q[i], qd[i], tau[i], plant, dist, force)
    return n_ticks


def _loop_for(spec: LawSpec):
    """The compiled loop for ``spec`` (for a law without a dispatch branch, a copy compiled for it)."""
    return dispatch.for_law(_simulate, spec, nogil=True)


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
    diverged_at: float | None = None  # t (s) of the tick where the run diverged and stopped; None: it did not

    @property
    def n_agent_ticks(self) -> int:
        return self.q.shape[0] * self.q.shape[1]


def pack(scen: Scenario, spec: LawSpec):
    """The scenario as the records the loop takes: ``(Plant, Network, Disturbances, params)``.

    ``params`` is a tuple of one ``LawParams`` per agent (also what a sweep would batch).
    """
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
    plant = Plant(np.array([a.params for a in scen.agents]),
                  np.array([a.geometry for a in scen.agents]).reshape(len(ids), -1),
                  np.array([a.q0 for a in scen.agents]),
                  np.array([a.torque_limit for a in scen.agents]),
                  np.array([a.force_limit for a in scen.agents]))
    net = Network(np.array([index[l.sender] for l in scen.links], dtype=np.int64).reshape(-1),
                  np.array([l.delay.offset[0] for l in scen.links]).reshape(-1), delay_terms,
                  np.full(n_links, 1.0 if scen.sync else 0.0),
                  np.array([l.k3 for l in scen.links]).reshape(n_links, m),
                  np.array([l.k4 for l in scen.links]).reshape(n_links, m), in_links)
    dist = Disturbances(np.array([index[d.agent] for d in scen.disturbances], dtype=np.int64).reshape(-1),
                        np.array([d.axis for d in scen.disturbances], dtype=np.int64).reshape(-1),
                        np.array([d.start for d in scen.disturbances]).reshape(-1),
                        np.array([d.stop for d in scen.disturbances]).reshape(-1),
                        np.array([d.amplitude for d in scen.disturbances]).reshape(-1))
    params = tuple(params_for(scen, i, spec) for i in range(len(ids)))
    return plant, net, dist, params


def simulate(scen: Scenario, *, velocity_form: bool = False) -> SimResult:
    """Run the scenario (sync and duration as configured) and return the arrays."""
    spec = registry.get(scen.law)
    if velocity_form:
        if spec.velocity_form is None:
            raise ValueError(f"law {scen.law} has no velocity-form cross-check")
        spec = spec.velocity_form
    info = scen.model_info
    n_agents, n, m, n_par = len(scen.agents), info.n_dof, scen.error_dim, info.n_params
    n_links = len(scen.links)
    n_ticks = int(round(scen.duration / scen.dt)) + 1
    plant, net, dist, params = pack(scen, spec)
    states = tuple(new_state(m, n_par) for _ in range(n_agents))
    outs = tuple(new_output(m, n, n_par) for _ in range(n_agents))
    for p, o in zip(params, outs):
        o.theta_hat[:] = p.theta_hat0
    rec = Record(np.zeros((n_agents, n_ticks, n)), np.zeros((n_agents, n_ticks, m)), np.zeros((n_agents, n_ticks, m)),
                 np.zeros((n_agents, n_ticks, m)), np.zeros((n_agents, n_ticks, m)), np.zeros((n_agents, n_ticks, n)),
                 np.zeros((n_agents, n_ticks, m)), np.zeros((n_agents, n_ticks, n_par)),
                 np.zeros((n_agents, n_ticks, m)), np.zeros((n_links, n_ticks, 2 * m)), np.zeros((n_links, n_ticks)),
                 np.zeros((n_links, n_ticks)), np.zeros((n_links, n_ticks), dtype=np.bool_))
    measure = MEASURE_Q_QDOT if velocity_form else (MEASURE_X if spec.measures == "x" else MEASURE_Q)
    loop = _loop_for(spec)
    start = time.perf_counter()
    ran = loop(spec.law_id, measure, spec.commands_force, spec.task_space, info.kind, scen.dt, n_ticks,
               scen.substeps, plant, net, dist, params, states, outs, rec)
    wall = time.perf_counter() - start
    task = spec.task_space
    diverged_at = None
    if ran < n_ticks:  # stopped at a diverged tick: the arrays end there
        diverged_at = (ran - 1) * scen.dt
        rec = Record(*(a[:, :ran] for a in rec))
        n_ticks = ran
    return SimResult(
        scenario=scen, t=np.arange(n_ticks) * scen.dt, q=rec.q, x=rec.x if task else None, e=rec.e, ef=rec.ef,
        rf=rec.rf, tau=rec.tau, force=rec.force if task else None,
        theta_hat=rec.theta_hat if "theta_hat" in spec.estimates else None,
        b_hat=rec.b_hat if "b_hat" in spec.estimates else None,
        peer=rec.peer, delay_requested=rec.delay_requested, delay_realized=rec.delay_realized,
        late=rec.late, wall_time=wall, diverged_at=diverged_at)
