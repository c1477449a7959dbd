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

import itertools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np
from numba import literally, njit

from .. import models
from ..config import Scenario
from ..control import dispatch, registry
from ..control.dispatch import law_desired, law_init, law_step, law_step_given_desired
from ..control.law import LawOutput, LawParams, LawSpec, LawState, PeerInputs, new_output, new_state, params_for
from ..models.integrate import plant_heun_into
from ..models.signals import TERM_AMP, TERM_WIDTH, eval_scalar
from ..models.smallmat import tmatvec_into
from ..net.delay import GAP_SEARCH_TICKS, sample_delayed

from ..jit import kernel, specialized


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
#: the most ticks an agent runs before the next agent's turn (``_run_variant``)
MAX_BLOCK_TICKS = 32
#: rows between two threads' states and scratch (``_simulate_group``): enough bytes that no cache line holds both
ROWS_APART = 16
#: ring slots of the sent-sample history beyond the longest delay (ticks): the reads of a tick stay inside it
HISTORY_MARGIN_TICKS = GAP_SEARCH_TICKS + 4


class Scratch(NamedTuple):
    """The loop's buffers, allocated before it; index ``[variant, ...]`` (``_scratch``).

    Parameters
    ----------
    q, qd : (V, N, n) float
        The plants' joint angles (rad) and velocities (rad/s).
    hist : (V, N, R, 2m) float
        Ring of what each agent sent, ``[e, e_f]``; slot ``k % R`` holds tick ``k``.
    hist_ticks : (V, R) int
        The tick each slot holds (-1: none yet).
    y : (V, ny) float
        The law's measurement (``x``, or ``[q, q']`` for the velocity form).
    tau : (V, N, n) float
        The joint torque each law asks for (N m).
    peer_e, peer_ef, peer_k3, peer_k4 : (V, max_in, m) float
        One agent's in-link samples and gains (``control.law.PeerInputs``).
    peer_delta : (V, max_in) float
    sample : (V, 2m) float
        One delayed read.
    force : (V, m) float
        A task force (N): the clamped command, or a disturbance.
    applied, jtf : (V, n) float
        The torque applied to a plant, and ``J' F`` (N m).
    jac : (V, m, n) float
        ``J(q)`` of a task-space model.
    heun : (V, 4, n) float
        ``plant_heun_into``'s stages.
    fd_mats : (V, 2, n, n) float
    fd_vecs : (V, 3, n) float
        ``models.forward_dynamics_into``'s scratch.
    des_table : (V, B, 4, m) float
    reg_table : (V, B, 2, n, P) float
        The desired trajectory's part of each tick of a block (``LawState.des`` and ``reg``), shared by
        the agents (``_run_variant``).
    """

    q: np.ndarray
    qd: np.ndarray
    hist: np.ndarray
    hist_ticks: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    peer_e: np.ndarray
    peer_ef: np.ndarray
    peer_delta: np.ndarray
    peer_k3: np.ndarray
    peer_k4: np.ndarray
    sample: np.ndarray
    force: np.ndarray
    applied: np.ndarray
    jtf: np.ndarray
    jac: np.ndarray
    heun: np.ndarray
    fd_mats: np.ndarray
    fd_vecs: np.ndarray
    des_table: np.ndarray
    reg_table: np.ndarray


def _scratch(n_variants: int, q0: np.ndarray, m: int, max_in: int, ring: int, ny: int, block: int,
             n_par: int) -> Scratch:
    v, n_agents, n = q0.shape
    hist_ticks = np.full((v, ring), -1, dtype=np.int64)
    hist_ticks[:, 0] = 0  # the initial samples, exchanged before t = 0
    z = np.zeros
    return Scratch(q0.copy(), z((v, n_agents, n)), z((v, n_agents, ring, 2 * m)), hist_ticks, z((v, ny)),
                   z((v, n_agents, n)), z((v, max_in, m)), z((v, max_in, m)), z((v, max_in)), z((v, max_in, m)),
                   z((v, max_in, m)), z((v, 2 * m)), z((v, m)), z((v, n)), z((v, n)), z((v, m, n)),
                   z((v, 4, n)), z((v, 2, n, n)), z((v, 3, n)), z((v, block, 4, m)), z((v, block, 2, n, n_par)))


@kernel(inline=True)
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


@kernel(inline=True)
def _measure(measure, kind, q, qd, geo, y):
    """The law's input into ``y`` when it is not ``q`` itself: ``x = f(q)``, or ``[q, q']`` (velocity form)."""
    if measure == MEASURE_X:
        models.fk_into(kind, q, geo, y)
    elif measure == MEASURE_Q_QDOT:
        n = q.shape[0]
        for j in range(n):
            y[j] = q[j]
            y[n + j] = qd[j]


@kernel(inline=True)
def _read_peers(i, k, t, dt, record_all, net, w, newest, rec):
    """Agent ``i``'s in-neighbour samples at ``t - T_ij(t)`` into ``w``'s peer buffers (and ``rec``); returns how many.

    ``w.hist`` holds what every agent sent per tick; ``newest`` is the last tick a peer's sample has
    reached the receiver by (a sample sent at tick k arrives from tick k+1 on).
    """
    m = w.peer_e.shape[1]
    buf = w.sample
    nl = 0
    for s in range(net.in_links.shape[1]):
        l = net.in_links[i, s]
        if l < 0:
            break
        req = eval_scalar(t, net.delay_offset[l], net.delay_terms[l])
        src, late = sample_delayed(w.hist[net.sender[l]], w.hist_ticks, newest, (t - req) / dt, buf)
        for a in range(m):
            w.peer_e[s, a] = buf[a]
            w.peer_ef[s, a] = buf[m + a]
            w.peer_k3[s, a] = net.k3[l, a]
            w.peer_k4[s, a] = net.k4[l, a]
        w.peer_delta[s] = net.delta[l]
        if record_all:
            for a in range(2 * m):
                rec.peer[l, k, a] = buf[a]
            rec.delay_requested[l, k] = req
            rec.delay_realized[l, k] = t - src * dt
            rec.late[l, k] = late
        nl += 1
    return nl


@kernel(inline=True)
def _apply_output(i, k, slot, force_command, task, record_all, kind, q, y, o, plant, w, rec):
    """The law's output ``o`` of agent ``i`` at tick ``k``: the joint torque ``w.tau[i]`` it asks for (a force
    command clamped to the force limit and mapped by ``J(q)'``), the record and what the agent sends
    (into history slot ``slot``)."""
    m = o.e.shape[0]
    n = q.shape[0]
    tau, force = w.tau[i], w.force
    if force_command:
        for a in range(m):  # a force-controlled device clamps the force it is sent
            force[a] = min(max(o.force[a], -plant.force_limit[i, a]), plant.force_limit[i, a])
        models.jacobian_into(kind, q, plant.geometry[i], w.jac)
        tmatvec_into(w.jac, force, tau)
        for a in range(m):
            rec.x[i, k, a] = y[a]
    else:
        for j in range(n):
            tau[j] = o.tau[j]
        if task:
            for a in range(m):
                rec.x[i, k, a] = o.x[a]
    hist = w.hist[i, slot]
    for a in range(m):
        rec.e[i, k, a] = o.e[a]
        hist[a] = o.e[a]
        hist[m + a] = o.ef[a]
    for j in range(n):
        rec.q[i, k, j] = q[j]
        rec.tau[i, k, j] = tau[j]
    if record_all:
        for a in range(m):
            rec.ef[i, k, a] = o.ef[a]
            rec.rf[i, k, a] = o.rf[a]
            rec.b_hat[i, k, a] = o.b_hat[a]
            rec.force[i, k, a] = o.force[a]
        for j in range(o.theta_hat.shape[0]):
            rec.theta_hat[i, k, j] = o.theta_hat[j]


@kernel(inline=True)
def _advance_plant(i, t, dt, substeps, task, kind, plant, dist, w):
    """Plant ``i`` from ``t`` to ``t + dt``: torque clamped to the device limits (as a device does) plus the
    scenario's disturbance (a task-space force on the end effector for a task law), both held."""
    q, qd, applied, force = w.q[i], w.qd[i], w.applied, w.force
    n = q.shape[0]
    for j in range(n):
        applied[j] = w.tau[i, j]
        if applied[j] > plant.torque_limit[i, j]:
            applied[j] = plant.torque_limit[i, j]
        elif applied[j] < -plant.torque_limit[i, j]:
            applied[j] = -plant.torque_limit[i, j]
    for d in range(dist.agent.shape[0]):
        if dist.agent[d] == i and dist.start[d] <= t < dist.stop[d]:
            if task:
                force[:] = 0.0
                force[dist.axis[d]] = dist.amplitude[d]
                models.jacobian_into(kind, q, plant.geometry[i], w.jac)
                tmatvec_into(w.jac, force, w.jtf)
                for j in range(n):
                    applied[j] += w.jtf[j]
            else:
                applied[dist.axis[d]] += dist.amplitude[d]
    plant_heun_into(kind, q, qd, applied, plant.params[i], dt / substeps, substeps, w.heun, w.fd_mats, w.fd_vecs)


@njit(cache=True, inline='always')
def _law_records(params, states, outs, v, row, i):
    """Agent ``i``'s ``LawParams`` in variant ``v``, and its ``LawState`` and ``LawOutput`` in the thread's
    ``row`` (views of the batch)."""
    b, s, o = params, states, outs
    p = LawParams(b.kind[v, i], b.geometry[v, i], b.des_offset[v, i], b.des_terms[v, i], b.gains[v, i],
                  b.gamma_theta[v, i], b.alpha[v, i], b.subtask[v, i], b.theta_hat0[v, i], b.b_hat0[v, i],
                  b.phi[v, i], b.gam[v, i])
    u = row
    st = LawState(s.xf[u, i], s.e0[u, i], s.ye0[u, i], s.acc_th[u, i], s.acc_s[u, i], s.des[u, i], s.reg[u, i],
                  s.vec[u, i], s.mat[u, i])
    out = LawOutput(o.e[u, i], o.ef[u, i], o.rf[u, i], o.x[u, i], o.theta_hat[u, i], o.b_hat[u, i],
                    o.force[u, i], o.tau[u, i])
    return p, st, out


@njit(cache=True, inline='always')
def _variant(plant, net, dist, rec, scratch, v, row, slot):
    """The records of variant ``v`` (in record ``slot``), and the scratch of the thread's ``row`` (views of the
    batch)."""
    pl = Plant(plant.params[v], plant.geometry[v], plant.q0[v], plant.torque_limit[v], plant.force_limit[v])
    nt = Network(net.sender[v], net.delay_offset[v], net.delay_terms[v], net.delta[v], net.k3[v], net.k4[v],
                 net.in_links[v])
    ds = Disturbances(dist.agent[v], dist.axis[v], dist.start[v], dist.stop[v], dist.amplitude[v])
    r = slot
    rc = Record(rec.q[r], rec.x[r], rec.e[r], rec.ef[r], rec.rf[r], rec.tau[r], rec.force[r], rec.theta_hat[r],
                rec.b_hat[r], rec.peer[r], rec.delay_requested[r], rec.delay_realized[r], rec.late[r])
    w, u = scratch, row
    sc = Scratch(w.q[u], w.qd[u], w.hist[u], w.hist_ticks[u], w.y[u], w.tau[u], w.peer_e[u], w.peer_ef[u],
                 w.peer_delta[u], w.peer_k3[u], w.peer_k4[u], w.sample[u], w.force[u], w.applied[u], w.jtf[u],
                 w.jac[u], w.heun[u], w.fd_mats[u], w.fd_vecs[u], w.des_table[u], w.reg_table[u])
    return pl, nt, ds, rc, sc


@njit(cache=True, inline='always')
def _tabled(s, w, b, share):
    """The state ``s`` with ``des`` (``share`` >= 1) and ``reg`` (``share`` >= 2) row ``b`` of the block's
    trajectory tables."""
    return LawState(s.xf, s.e0, s.ye0, s.acc_th, s.acc_s, w.des_table[b] if share >= 1 else s.des,
                    w.reg_table[b] if share >= 2 else s.reg, s.vec, s.mat)


@kernel(inline=True)  # into _simulate: one function for LLVM to optimize (a call had it optimize the loop twice)
def _run_variant(law_id, share, measure, force_command, task, record_all, kind, dt, n_ticks, substeps, plant, net,
                 dist, params, states, outs, rec, scratch, v, row, slot):
    """Variant ``v`` of the batch (in the state and scratch ``row``, recorded in ``slot``) from start to end
    (or to its diverged tick); returns the ticks it ran.

    The ticks go in blocks of ``block``: each agent runs a whole block, then the next agent. A sample
    sent at tick k is read at ``k + T_ij/dt`` or later, so with ``block`` at most the shortest delay
    (``_block_ticks``) a block reads only what earlier blocks sent, and every number is the one a tick
    by tick loop gives (a test runs both); an agent's records and state stay at hand through its block.
    With ``share`` > 0 (its agents share the desired trajectory, and the law has a ``desired``), the
    trajectory's part of each tick of the block runs once, into ``des_table``/``reg_table``, and every
    agent's step reads it there. A variant stops after the first tick at which any agent's error or
    command went non-finite or past ``DIVERGENCE_BOUND`` (every agent recorded up to it).

    A kernel (``jit.kernel``): the views it cuts per agent-tick cost no reference counts. The records
    ``_variant`` and ``_law_records`` return are plain views, compiled without counts here too.
    """
    pl, nt, ds, rc, w = _variant(plant, net, dist, rec, scratch, v, row, slot)
    n_agents = w.q.shape[0]
    m = w.peer_e.shape[1]
    ring = w.hist_ticks.shape[0]
    block = w.des_table.shape[0]

    # t = 0: initial states, and the initial samples agents exchange before the start
    for i in range(n_agents):
        p, s, o = _law_records(params, states, outs, v, row, i)
        _measure(measure, kind, w.q[i], w.qd[i], pl.geometry[i], w.y)
        yy = w.q[i] if measure == MEASURE_Q else w.y
        law_init(law_id, 0.0, yy, dt, p, s)
        for a in range(m):
            w.hist[i, 0, a] = s.e0[a]  # e_f(0) = 0

    stop = n_ticks  # the first tick at which an agent diverged (n_ticks: none yet)
    for k0 in range(0, n_ticks, block):
        k1 = min(k0 + block, n_ticks)
        if share > 0:
            p, s, o = _law_records(params, states, outs, v, row, 0)
            for k in range(k0, k1):
                law_desired(law_id, k * dt, p, _tabled(s, w, k - k0, 2))
        for i in range(n_agents):
            p, s, o = _law_records(params, states, outs, v, row, i)
            for k in range(k0, min(k1, stop + 1)):
                t = k * dt
                newest = k - 1 if k > 0 else 0
                nl = _read_peers(i, k, t, dt, record_all, nt, w, newest, rc)
                peers = PeerInputs(w.peer_e[:nl], w.peer_ef[:nl], w.peer_delta[:nl], w.peer_k3[:nl],
                                   w.peer_k4[:nl])
                _measure(measure, kind, w.q[i], w.qd[i], pl.geometry[i], w.y)
                yy = w.q[i] if measure == MEASURE_Q else w.y
                if share > 0:
                    law_step_given_desired(law_id, t, yy, dt, peers, p, _tabled(s, w, k - k0, share), o)
                else:
                    law_step(law_id, t, yy, dt, peers, p, s, o)
                _apply_output(i, k, k % ring, force_command, task, record_all, kind, w.q[i], yy, o, pl, w, rc)
                if _diverged(o):
                    stop = k
                    break
                _advance_plant(i, t, dt, substeps, task, kind, pl, ds, w)
        for k in range(k0, k1):
            w.hist_ticks[k % ring] = k  # readers of tick k read up to tick k - 1 only
        if stop < n_ticks:
            return stop + 1
    return n_ticks


@kernel(nogil=True)
def _simulate(law_id, share, measure, force_command, task, record_all, kind, dt, n_ticks, substeps, plant, net,
              dist, params, states, outs, rec, scratch, ran, v, row, slot):
    """Variant ``v`` of a batch, in place on ``rec[slot]``, in the state and scratch ``row`` (set up by
    ``_fresh_row``); ``ran[v]``: the ticks it ran.

    Per tick, every agent reads its peers (``_read_peers``), measures, runs its law
    (``control.dispatch.law_step``) and records (``_apply_output``); then every plant advances
    (``_advance_plant``). A variant whose error or command goes non-finite or past
    ``DIVERGENCE_BOUND`` stops after recording that tick (``k + 1`` ticks run); the others go on.
    Nothing is allocated in the loop: every buffer is in ``scratch``. The GIL is released: threads,
    each taking the next variant not yet run into its own row, use as many cores (``simulate_batch``;
    numba's own ``parallel=True`` compiled the whole tick a second time, for two minutes on a cold cache).

    Parameters
    ----------
    law_id : int
        The law's branch in ``control.dispatch`` (``LawSpec.law_id``).
    share : int
        ``LawSpec.shared_desired`` when every agent of every variant shares its variant's desired
        trajectory, else 0 (``_run_variant``).
    measure : int
        What the law measures: ``MEASURE_Q``, ``MEASURE_X`` or ``MEASURE_Q_QDOT``.
    force_command : bool
        The law commands a task force (``o.force``, clamped to the force limit, applied as ``J' F``).
    task : bool
        A task-space law: disturbances are forces on the end effector.
    record_all : bool
        Record every field; else only ``q``, ``x``, ``e`` and ``tau`` (what the metrics need; the other
        fields of ``rec`` may have no ticks).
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
    params : LawParams
    params : LawParams
        Every field with two leading axes ``[variant, agent]`` (``control.law``).
    states : LawState
    outs : LawOutput
        Every field with two leading axes ``[row, agent]``: a thread's state, ``ROWS_APART`` rows apart.
    rec : Record
        Filled in place, index ``[slot, agent, tick, axis]`` and ``[slot, link, tick]``.
    scratch : Scratch
        Index ``[row, ...]``.
    ran : (V,) int
        Written: the ticks each variant ran.
    v : int
        The variant.
    row : int
        The row of ``states``, ``outs`` and ``scratch`` it runs in (a thread's own).
    slot : int
        The record it fills: ``v``, or the thread's own when the batch reduces each variant as it ends.

    ``plant``, ``net`` and ``dist`` have a leading variant axis on every field.
    """
    literally(law_id)
    literally(share)
    literally(kind)
    ran[v] = _run_variant(law_id, share, measure, force_command, task, record_all, kind, dt, n_ticks, substeps,
                          plant, net, dist, params, states, outs, rec, scratch, v, row, slot)


#: the arguments of ``_simulate`` compiled by value (``jit.specialized``): the law's id, whether its agents share
#: the trajectory's part of a tick, and the model's kind (the branches of the others go before numba types them)
_LITERAL_ARGS = (0, 1, 6)


def loop_is_cached(scen: Scenario, velocity_form: bool = False) -> bool:
    """Whether numba's cache holds the simulator's loop for ``scen``'s law and model (a run loads it instead of
    compiling it); for a plug-in law, its copy of the loop (cached under its code's digest)."""
    from ..jit import cached

    spec = _spec_of(scen, velocity_form)
    if spec.law_id < 0:
        return cached(_loop_for(spec))
    return cached(_simulate, {0: spec.law_id, 6: scen.model_info.kind})


def _loop_for(spec: LawSpec):
    """The compiled loop for ``spec``: for a law without a dispatch branch, copies compiled for it."""
    if spec.law_id >= 0:
        return _simulate
    run = dispatch.for_law(_run_variant, spec)  # with reference counts: a plug-in law may allocate
    return dispatch.copy_for(_simulate, spec, {"_run_variant": run, "literally": dispatch.not_literal},
                                nogil=True)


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

    ``params`` is a tuple of one ``LawParams`` per agent.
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
                  np.array([a.device.torque_limit for a in scen.agents]),
                  np.array([a.device.force_limit for a in scen.agents]))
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


def _stack(records):
    """One record of the same type whose fields stack the records' fields on a new leading axis.

    Fields of unequal shape (the packed terms of delays or of the desired trajectory, where variants
    have more or fewer terms) are zero-padded: a zero term adds exactly nothing.
    """
    fields = []
    for values in zip(*records):
        arrays = [np.asarray(x) for x in values]
        shape = tuple(max(s) for s in zip(*(a.shape for a in arrays)))
        if all(a.shape == shape for a in arrays):
            fields.append(np.ascontiguousarray(np.stack(arrays)))
            continue
        out = np.zeros((len(arrays), *shape), dtype=arrays[0].dtype)
        for k, a in enumerate(arrays):
            out[(k, *(slice(0, d) for d in a.shape))] = a
        fields.append(out)
    return type(records[0])(*fields)


def _longest_delay_ticks(net: Network, dt: float) -> int:
    """An upper bound of every link's delay, in ticks: the mean plus every term's amplitude."""
    if net.delay_offset.size == 0:
        return 0
    bound = net.delay_offset + np.abs(net.delay_terms[..., TERM_AMP]).sum(axis=-1)
    return int(np.ceil(float(bound.max()) / dt))


def _spec_of(scen: Scenario, velocity_form: bool) -> LawSpec:
    spec = registry.get(scen.law)
    if velocity_form:
        if spec.velocity_form is None:
            raise ValueError(f"law {scen.law} has no velocity-form cross-check")
        spec = spec.velocity_form
    return spec


def _batch_key(scen: Scenario, packed) -> tuple:
    """Variants with equal keys run in one batch: the same law, model, grid and shapes (term counts aside)."""
    plant, net, dist, params = packed
    shapes = tuple(np.shape(f) for rec in (plant, net._replace(delay_terms=0), dist) for f in rec)
    shapes += tuple(np.shape(f) for f in params[0]._replace(des_terms=0)) + (len(params),)
    return (scen.law, scen.model_info.kind, scen.dt, int(round(scen.duration / scen.dt)) + 1, scen.substeps, shapes)


def simulate_batch(scens: list[Scenario], *, record_all: bool = False, velocity_form: bool = False,
                   threads: int | None = None, share_desired: bool = True,
                   block_ticks: int | None = None, reduce: Callable[[SimResult], Any] | None = None) -> list:
    """Run many scenarios on the compiled loop, in parallel over variants; one ``SimResult`` each, in order.

    Scenarios of the same law, model, grid and shapes share one batch (a variant axis in every array).
    With ``record_all`` false only ``q``, ``x``, ``e`` and ``tau`` are recorded (enough for
    ``elsync_rt.metrics``; the other arrays of the results have no ticks). ``threads``: at most this many
    cores (default: all numba may use). ``share_desired`` false evaluates the desired trajectory per agent
    (the same numbers, slower: for the tests that show it). ``block_ticks``: ticks per block of the loop
    (default: as many as the shortest delay allows, ``_block_ticks``; 1 is tick by tick, the same numbers).

    ``reduce``: return ``reduce(result)`` per scenario instead, called on the engine's thread as each
    variant ends (a sweep's metrics, in parallel); its arrays are reused by the thread's next variant, so
    ``reduce`` must keep none of them. A batch then holds one record per thread, not per variant.
    """
    packed = [pack(s, _spec_of(s, velocity_form)) for s in scens]
    groups: dict[tuple, list[int]] = {}
    for k, (scen, pk) in enumerate(zip(scens, packed)):
        groups.setdefault(_batch_key(scen, pk), []).append(k)
    results: list = [None] * len(scens)
    for members in groups.values():
        for k, res in zip(members, _simulate_group([scens[k] for k in members], [packed[k] for k in members],
                                                   record_all, velocity_form, threads, share_desired,
                                                   block_ticks, reduce)):
            results[k] = res
    return results


def _shares_desired(params) -> bool:
    """Every agent of every variant (``params`` stacked ``[variant, agent]``) follows its variant's agent 0's
    desired trajectory (true of every config: the trajectory is the scenario's)."""
    return bool(np.all(params.kind == params.kind[:, :1])
                and np.all(params.des_offset == params.des_offset[:, :1])
                and np.all(params.des_terms == params.des_terms[:, :1]))


def _block_ticks(net: Network, dt: float) -> int:
    """Ticks per block of ``_run_variant``: two fewer than the shortest delay any link of any variant can
    have (its mean less its terms' amplitudes), so a block reads no sample sent in it; 1 to
    ``MAX_BLOCK_TICKS``."""
    if net.delay_offset.size == 0:
        return MAX_BLOCK_TICKS
    low = net.delay_offset - np.abs(net.delay_terms[..., TERM_AMP]).sum(axis=-1)
    return int(min(MAX_BLOCK_TICKS, max(1, np.floor(float(low.min()) / dt) - 2)))


def _simulate_group(scens, packed, record_all, velocity_form, threads, share_desired,
                    block_ticks, reduce) -> list:
    scen0 = scens[0]
    spec = _spec_of(scen0, velocity_form)
    info = scen0.model_info
    n_var, n_agents, n, m, n_par = len(scens), len(scen0.agents), info.n_dof, scen0.error_dim, info.n_params
    n_links = len(scen0.links)
    n_ticks = int(round(scen0.duration / scen0.dt)) + 1
    plant = _stack([pk[0] for pk in packed])
    net = _stack([pk[1] for pk in packed])
    dist = _stack([pk[2] for pk in packed])
    params = _stack([_stack(pk[3]) for pk in packed])
    cores = max(1, min(threads or _usable_cores(), n_var))
    rows = cores * ROWS_APART  # thread j runs its variants in row j * ROWS_APART of the states and scratch
    states = _stack([_stack([new_state(m, n_par, n) for _ in range(n_agents)]) for _ in range(rows)])
    outs = _stack([_stack([new_output(m, n, n_par) for _ in range(n_agents)]) for _ in range(rows)])
    task = spec.task_space
    z = np.zeros
    full = n_ticks if record_all else 0
    n_rec = cores if reduce is not None else n_var  # records: one per thread, or one per variant
    rec = Record(z((n_rec, n_agents, n_ticks, n)), z((n_rec, n_agents, n_ticks if task else 0, m)),
                 z((n_rec, n_agents, n_ticks, m)), z((n_rec, n_agents, full, m)), z((n_rec, n_agents, full, m)),
                 z((n_rec, n_agents, n_ticks, n)), z((n_rec, n_agents, full, m)), z((n_rec, n_agents, full, n_par)),
                 z((n_rec, n_agents, full, m)), z((n_rec, n_links, full, 2 * m)), z((n_rec, n_links, full)),
                 z((n_rec, n_links, full)), z((n_rec, n_links, full), dtype=np.bool_))
    measure = MEASURE_Q_QDOT if velocity_form else (MEASURE_X if spec.measures == "x" else MEASURE_Q)
    ny = 2 * n if measure == MEASURE_Q_QDOT else m
    block = block_ticks or _block_ticks(net, scen0.dt)
    # the ring also holds the samples of a block sent before peers read them
    ring = min(n_ticks, max(_longest_delay_ticks(pk[1], scen0.dt) for pk in packed) + HISTORY_MARGIN_TICKS + block)
    scratch = _scratch(rows, np.zeros((rows, *plant.q0.shape[1:])), m, net.in_links.shape[2], max(ring, 1), ny,
                       block, n_par)
    ran = np.zeros(n_var, dtype=np.int64)
    loop = _loop_for(spec)
    share = spec.shared_desired if share_desired and spec.law_id >= 0 and _shares_desired(params) else 0
    args = (spec.law_id, share, measure, spec.commands_force, task, record_all, info.kind, scen0.dt, n_ticks,
            scen0.substeps, plant, net, dist, params, states, outs, rec, scratch, ran)
    # compile (or load the cache) outside the timing: a variant of 0 ticks
    if spec.law_id >= 0:
        loop = specialized(loop, (*args, 0, 0, 0), _LITERAL_ARGS)
    loop(*args[:8], 0, *args[9:], 0, 0, 0)
    order = itertools.count()
    reduced: list = [None] * n_var

    def work(row):
        """Variants one at a time, the next one free (a variant that stops early, diverged, frees its core),
        each in this thread's own row: threads writing the rows of neighbouring variants shared cache
        lines, and two threads ran slower than one."""
        for v in iter(lambda: next(order), None):
            if v >= n_var:
                return
            _fresh_row(plant, params, states, outs, scratch, v, row)
            if reduce is None:
                loop(*args, v, row, v)
                continue
            slot = row // ROWS_APART
            t0 = time.perf_counter()
            loop(*args, v, row, slot)
            reduced[v] = reduce(_result(scens[v], spec, Record(*(f[slot] for f in rec)), int(ran[v]), n_ticks,
                                        time.perf_counter() - t0))

    start = time.perf_counter()
    if cores == 1:
        work(0)
    else:  # threads: the loop releases the GIL
        with ThreadPoolExecutor(cores) as pool:
            for f in [pool.submit(work, j * ROWS_APART) for j in range(cores)]:
                f.result()
    wall = time.perf_counter() - start
    if reduce is not None:
        return reduced
    return [_result(scen, spec, Record(*(f[v] for f in rec)), int(ran[v]), n_ticks, wall / n_var)
            for v, scen in enumerate(scens)]


def _fresh_row(plant, params, states, outs, scratch, v, row) -> None:
    """The state and scratch of ``row`` as a run of variant ``v`` starts (what a new state and
    ``_scratch`` hold): zeros, the plants at ``q0``, ``theta_hat = theta_hat0``, only tick 0's samples held."""
    for f in (*states, *outs, *scratch):
        f[row] = 0
    scratch.q[row] = plant.q0[v]
    outs.theta_hat[row] = params.theta_hat0[v]
    scratch.hist_ticks[row] = -1
    scratch.hist_ticks[row, 0] = 0


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _result(scen: Scenario, spec: LawSpec, rec: Record, ran: int, n_ticks: int, wall: float) -> SimResult:
    diverged_at = None
    if ran < n_ticks:  # stopped at a diverged tick: the arrays end there
        diverged_at = (ran - 1) * scen.dt
        rec = Record(*(a[:, :ran] for a in rec))
        n_ticks = ran
    task = spec.task_space
    return SimResult(
        scenario=scen, t=np.arange(n_ticks) * scen.dt, q=rec.q, x=rec.x if task else None, e=rec.e, ef=rec.ef,
        rf=rec.rf, tau=rec.tau, force=rec.force if task else None,
        theta_hat=rec.theta_hat if "theta_hat" in spec.estimates else None,
        b_hat=rec.b_hat if "b_hat" in spec.estimates else None,
        peer=rec.peer, delay_requested=rec.delay_requested, delay_realized=rec.delay_realized,
        late=rec.late, wall_time=wall, diverged_at=diverged_at)


def simulate(scen: Scenario, *, velocity_form: bool = False, record_all: bool = True) -> SimResult:
    """Run the scenario (sync and duration as configured) and return every array (a batch of one); with
    ``record_all`` false only what the metrics need (``simulate_batch``)."""
    return simulate_batch([scen], record_all=record_all, velocity_form=velocity_form)[0]
