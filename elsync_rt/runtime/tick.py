"""The live tick's compiled core: the delayed peer reads, the law, the command, in one call.

Calling a compiled function from Python costs about 100-300 ns per array
argument (numba checks and unboxes each one); the law alone takes ~38 arrays,
which made its call cost ~10 us for < 1 us of arithmetic. So every float
array a tick touches lives in one flat ``float64`` *arena*, each a block
of it, and the compiled code cuts its views from a layout table (offset and
shape per block). The Python side keeps views of the same blocks (the
controller's records are rebound to them), so both see one state and the
slow paths (status line, events, tests) keep working unchanged.

``TickCore(agent_controller, links, inbox_store, inbox_rows, ...)`` builds
the arena once; ``core.run(t, t_ns, now_local_ns)`` then does, per tick:

1. each in-link's liveness (a sample within the peer timeout), requested
   delay ``T_ij(t)`` and value at ``t - T_ij(t)`` from the inbox ring
   (``net.peers.inbox_sample``, the same kernel ``PeerInbox.sample`` runs),
   and whether the peer is in the sums (as ``Agent._read_peers`` decides);
2. the law (``control.dispatch.law_step``) with the measured interval when
   it is off the nominal period (as ``AgentController.step``);
3. the command: a task force mapped through ``J(q)'`` for a joint-torque
   device, and the finite check.

It returns flags (``NONFINITE``, ``ALIVE_CHANGED``); the per-link results
(``alive``, ``req``, ``realized``, ``late``, ``used``) are arena views.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .. import models
from typing import NamedTuple

from ..control.dispatch import copy_for, law_copy, law_init, law_step
from ..control.filters import filter_advance, filter_matrices_into
from ..control.gains import K1, K2
from ..control.law import LawOutput, LawParams, LawState, PeerInputs
from ..models.signals import eval_scalar
from ..models.smallmat import lerp_into, tmatvec_into
from ..net.fastinject import Injector, new_injector, no_injector, send_injected
from ..net.fastsock import send_rows, sockaddr
from ..net.fastwire import as_i64, encode_sample_into, mac_state
from ..net.peers import LAST_RECV_NS, NEVER, inbox_sample

# arena blocks, in this order (``_BLOCKS`` gives each one's rank)
(GEOMETRY, DES_OFFSET, DES_TERMS, GAINS, GAMMA_THETA, SUBTASK, THETA_HAT0, B_HAT0, PHI, GAM,
 XF, E0, YE0, ACC_TH, ACC_S, DES, REG, VEC, MAT,
 E, EF, RF, X, THETA_HAT, B_HAT, FORCE, TAU,
 PEER_E, PEER_EF, DELTA, K3, K4, Y, Q, PHI_H, GAM_H, XF_PREV, E_PREV, KF,
 DELAY_OFFSET, DELAY_TERMS, REQ, REALIZED, LATE, USED, ALIVE, PEER_BUF, OUT, JAC, SCALARS) = range(50)
_RANKS = (1, 1, 2, 2, 1, 2, 1, 1, 3, 2,
          2, 1, 1, 1, 1, 2, 3, 2, 3,
          1, 1, 1, 1, 1, 1, 1, 1,
          2, 2, 1, 2, 2, 1, 1, 3, 2, 2, 1, 1,
          1, 3, 1, 1, 1, 1, 1, 1, 1, 2, 1)
#: SCALARS slots
S_T_PREV, S_HAS_T_PREV, S_DT, S_ALPHA, S_C, S_SYNC, S_LATE_COUNT, S_ROWS, N_SCALARS = 0, 1, 2, 3, 4, 5, 6, 7, 8
#: ``rowinfo`` slots: offsets in a row of the state fields (-1: not logged) and of the peer fields, then the
#: channel ids of state, timing and each in-link's peer topic (``log.rows``, ``AsyncLogWriter.put_rows``)
(R_T, R_Q, R_E, R_EF, R_TAU, R_RF, R_X, R_FORCE, R_THETA, R_B,
 RP_T, RP_E, RP_EF, RP_REQ, RP_REAL, RP_LATE, RP_SYNC, R_CH_STATE, R_CH_TIMING, R_CH_PEER) = range(20)
STATE_FIELDS = ("t", "q", "e", "ef", "tau", "rf", "x", "force", "theta_hat", "b_hat")
PEER_FIELDS = ("t", "e", "ef", "delay_requested", "delay_realized", "late", "in_sync")
#: ``run``'s flags
NONFINITE, ALIVE_CHANGED = 1, 2


class Arena(NamedTuple):
    """Every float array of the tick in one buffer: ``values``, cut into blocks by ``layout`` (offset, shape)."""

    values: np.ndarray
    layout: np.ndarray


class Inboxes(NamedTuple):
    """The in-links' inbox rows (``row`` per in-link) of the inbox store (``net.peers.new_store``)."""

    row: np.ndarray
    vals: np.ndarray
    ticks: np.ndarray
    state: np.ndarray


class LogRows(NamedTuple):
    """The tick's log rows (``log.rows`` layouts), their channel ids and log times; ``fields``: the ``R_*``
    offsets of each field in a row (-1: not logged) and the channel ids."""

    rows: np.ndarray
    channel: np.ndarray
    log_time: np.ndarray
    fields: np.ndarray


class Sender(NamedTuple):
    """The tick's samples for the out-neighbours: encoding (tag state, datagram rows and lengths, seqs,
    destinations, ids, session, epoch, blobs per sample), the socket (-1: encode only), the destinations'
    ``sockaddr`` rows, the counts (sent, failed, then the last send's result per destination), and whether
    the fault injector (``net.fastinject``) acts."""

    mac: np.ndarray
    tx: np.ndarray
    tx_len: np.ndarray
    seqs: np.ndarray
    dests: np.ndarray
    self_id: int
    session: int
    epoch: int
    n_blobs: int
    sock_fd: int
    addrs: np.ndarray
    stats: np.ndarray
    injecting: bool
    inject: Injector


class LawSetup(NamedTuple):
    """What the tick does around the law: its id, the model, whether it reads q (a task-space law on joint
    angles) and logs the measured x, whether it commands a force, mapped through ``J(q)'`` (``joint_map``);
    the peer timeout and the period (ns)."""

    law_id: int
    kind: int
    law_reads_q: bool
    measures_x: bool
    command_force: bool
    joint_map: bool
    timeout_ns: int
    dt_ns: int


class Core(NamedTuple):
    """One agent's tick, as one argument of the compiled calls."""

    arena: Arena
    inboxes: Inboxes
    log: LogRows
    sender: Sender
    law: LawSetup


@njit(cache=True, inline="always")
def vector(arena, b):
    """Block ``b`` of the arena, rank 1."""
    o = arena.layout[b, 0]
    return arena.values[o:o + arena.layout[b, 1]]


@njit(cache=True, inline="always")
def matrix(arena, b):
    """Block ``b`` of the arena, rank 2."""
    lay = arena.layout
    o = lay[b, 0]
    d0, d1 = lay[b, 1], lay[b, 2]
    return arena.values[o:o + d0 * d1].reshape((d0, d1))


@njit(cache=True, inline="always")
def cube(arena, b):
    """Block ``b`` of the arena, rank 3."""
    lay = arena.layout
    o = lay[b, 0]
    d0, d1, d2 = lay[b, 1], lay[b, 2], lay[b, 3]
    return arena.values[o:o + d0 * d1 * d2].reshape((d0, d1, d2))


@njit(cache=True)
def _read_peers(arena, inboxes, t, t_ns, now_local, timeout_ns, dt_ns):
    """Step 1 (see the module docstring); returns whether a link's liveness changed."""
    sc = vector(arena, SCALARS)
    dt = sc[S_DT]
    dt_s = dt_ns / 1e9
    sync = sc[S_SYNC]
    peer_e, peer_ef, delta = matrix(arena, PEER_E), matrix(arena, PEER_EF), vector(arena, DELTA)
    m = peer_e.shape[1]
    off, terms = vector(arena, DELAY_OFFSET), cube(arena, DELAY_TERMS)
    req_, real_, late_, used_, alive_ = (vector(arena, REQ), vector(arena, REALIZED), vector(arena, LATE),
                                         vector(arena, USED), vector(arena, ALIVE))
    buf = vector(arena, PEER_BUF)
    vals, ticks, st = inboxes.vals, inboxes.ticks, inboxes.state
    changed = False
    for s in range(inboxes.row.shape[0]):
        r = inboxes.row[s]
        last = st[r, LAST_RECV_NS]
        ok = last != NEVER and now_local - last <= timeout_ns
        okf = 1.0 if ok else 0.0
        if okf != alive_[s]:
            alive_[s] = okf
            changed = True
        req = eval_scalar(t, off[s], terms[s])
        realized, late = inbox_sample(vals[r], ticks[r], st[r], t_ns, dt_ns, dt_s, req, buf)
        if late:
            sc[S_LATE_COUNT] += 1.0
        for a in range(m):
            peer_e[s, a] = buf[a]
            peer_ef[s, a] = buf[m + a]
        req_[s] = req
        real_[s] = realized
        late_[s] = 1.0 if late else 0.0
        if math.isnan(realized):  # no sample of j held at all: out of the sums, no peer message
            delta[s] = 0.0
            used_[s] = 0.0
            continue
        # right after a peer (re)joins its history does not reach back to t - T yet: keep it out
        # (for t < T the value at t = 0 stands in by design, and the realized delay is t)
        used = ok and realized >= min(req, t) - dt
        delta[s] = sync if used else 0.0
        used_[s] = 1.0
    return changed


@njit(cache=True, inline="always")
def _law_records(arena, kind):
    """The law's records over the arena's blocks."""
    sc = vector(arena, SCALARS)
    peers = PeerInputs(matrix(arena, PEER_E), matrix(arena, PEER_EF), vector(arena, DELTA), matrix(arena, K3),
                       matrix(arena, K4))
    p = LawParams(kind, vector(arena, GEOMETRY), vector(arena, DES_OFFSET), matrix(arena, DES_TERMS),
                  matrix(arena, GAINS), vector(arena, GAMMA_THETA), sc[S_ALPHA], matrix(arena, SUBTASK),
                  vector(arena, THETA_HAT0), vector(arena, B_HAT0), cube(arena, PHI), matrix(arena, GAM))
    s = LawState(matrix(arena, XF), vector(arena, E0), vector(arena, YE0), vector(arena, ACC_TH),
                 vector(arena, ACC_S), matrix(arena, DES), cube(arena, REG), matrix(arena, VEC), cube(arena, MAT))
    o = LawOutput(vector(arena, E), vector(arena, EF), vector(arena, RF), vector(arena, X), vector(arena, THETA_HAT),
                  vector(arena, B_HAT), vector(arena, FORCE), vector(arena, TAU))
    return peers, p, s, o


@njit(cache=True, inline="always")
def _law_input(arena, law):
    return vector(arena, Q) if law.law_reads_q else vector(arena, Y)


@njit(cache=True)
def _law(arena, law, t):
    """Step 2: the law over the measured interval (``AgentController.step``)."""
    sc = vector(arena, SCALARS)
    dt = sc[S_DT]
    xf, gains = matrix(arena, XF), matrix(arena, GAINS)
    xf_prev, e_prev = matrix(arena, XF_PREV), vector(arena, E_PREV)
    if sc[S_HAS_T_PREV] != 0.0:
        h = t - sc[S_T_PREV]
        if abs(h - dt) > 1e-9:  # off the nominal period (more than rounding): the measured one
            dt = h
            phi_h, gam_h = cube(arena, PHI_H), matrix(arena, GAM_H)
            filter_matrices_into(gains[K1], gains[K2], vector(arena, KF), sc[S_C], sc[S_ALPHA], h, phi_h, gam_h)
            xf[:, :] = xf_prev
            filter_advance(e_prev, phi_h, gam_h, xf)
    xf_prev[:, :] = xf
    sc[S_T_PREV] = t
    sc[S_HAS_T_PREV] = 1.0
    peers, p, s, o = _law_records(arena, law.kind)
    law_step(law.law_id, t, _law_input(arena, law), dt, peers, p, s, o)
    e_prev[:] = o.e


@njit(cache=True)
def _law_init(arena, law, t):
    """The law's first tick (``AgentController.init``): p(0), e(0), the accumulators; ef(0) = 0."""
    sc = vector(arena, SCALARS)
    peers, p, s, o = _law_records(arena, law.kind)
    law_init(law.law_id, t, _law_input(arena, law), sc[S_DT], p, s)
    o.e[:] = s.e0
    o.ef[:] = 0.0
    sc[S_HAS_T_PREV] = 0.0


@njit(cache=True)
def tick_init(core, t):
    """Before the first tick's ``tick_run``: the law's init at ``t`` on the measurement in the arena."""
    _law_init(core.arena, core.law, t)


@njit(cache=True, inline="always")
def _put(row, at, v):
    if at >= 0:
        for i in range(v.shape[0]):
            row[at + i] = v[i]


@njit(cache=True)
def _rows(arena, log, measures_x, t, t_ns):
    """Step 4: the log's state row and each used in-link's peer row (``log.rows`` layouts at the offsets
    ``log.fields``), from row 0 on; their count into ``SCALARS[S_ROWS]``."""
    ri, rows = log.fields, log.rows
    r = rows[0]
    r[ri[R_T]] = t
    _put(r, ri[R_Q], vector(arena, Q))
    _put(r, ri[R_E], vector(arena, E))
    _put(r, ri[R_EF], vector(arena, EF))
    _put(r, ri[R_TAU], vector(arena, OUT))
    _put(r, ri[R_RF], vector(arena, RF))
    _put(r, ri[R_X], vector(arena, Y) if measures_x else vector(arena, X))
    _put(r, ri[R_FORCE], vector(arena, FORCE))
    _put(r, ri[R_THETA], vector(arena, THETA_HAT))
    _put(r, ri[R_B], vector(arena, B_HAT))
    log.channel[0] = ri[R_CH_STATE]
    log.log_time[0] = t_ns
    n = 1
    pe, pef, delta = matrix(arena, PEER_E), matrix(arena, PEER_EF), vector(arena, DELTA)
    req, real, late, used = vector(arena, REQ), vector(arena, REALIZED), vector(arena, LATE), vector(arena, USED)
    for s in range(used.shape[0]):
        if used[s] == 0.0:
            continue
        r = rows[n]
        r[ri[RP_T]] = t
        _put(r, ri[RP_E], pe[s])
        _put(r, ri[RP_EF], pef[s])
        r[ri[RP_REQ]] = req[s]
        r[ri[RP_REAL]] = real[s]
        r[ri[RP_LATE]] = late[s]
        r[ri[RP_SYNC]] = 1.0 if delta[s] != 0.0 else 0.0
        log.channel[n] = ri[R_CH_PEER + s]
        log.log_time[n] = t_ns
        n += 1
    vector(arena, SCALARS)[S_ROWS] = n


@njit(cache=True, inline="always")
def _samples(arena, n_blobs):
    """The tick's sample ``[e, ef(, rf)]`` (E, EF, RF are consecutive blocks) and its dimension."""
    o = arena.layout[E, 0]
    m = arena.layout[E, 1]
    return arena.values[o:o + n_blobs * m], m


@njit(cache=True)
def _encode(vals, m, sender, tx, tx_len, t_ns):
    """Step 5: the sample ``vals`` (``[e, ef(, rf)]``) for each out-neighbour into ``tx`` (``tx_len``: its
    bytes), each with the next seq of its destination (``Codec.bind_seq``'s array)."""
    s = sender
    for i in range(s.dests.shape[0]):
        tx_len[i] = encode_sample_into(s.mac, tx[i], s.self_id, s.dests[i], s.session, s.seqs[i], s.epoch, t_ns,
                                       vals, m, s.n_blobs)
        s.seqs[i] += 1


@njit(cache=True)
def tick_run(core, t, t_ns, now_local, encode_at_ns):
    """One tick's compiled core (the module docstring); returns ``NONFINITE | ALIVE_CHANGED`` flags."""
    arena, law = core.arena, core.law
    flags = 0
    if _read_peers(arena, core.inboxes, t, t_ns, now_local, law.timeout_ns, law.dt_ns):
        flags |= ALIVE_CHANGED
    _law(arena, law, t)
    out = vector(arena, OUT)
    cmd = vector(arena, FORCE) if law.command_force else vector(arena, TAU)
    if law.joint_map:
        jac = matrix(arena, JAC)
        models.jacobian_into(law.kind, vector(arena, Q), vector(arena, GEOMETRY), jac)
        tmatvec_into(jac, cmd, out)
    else:
        for j in range(out.shape[0]):
            out[j] = cmd[j]
    for j in range(out.shape[0]):
        if not np.isfinite(out[j]):
            flags |= NONFINITE
    if core.log.rows.shape[0] > 0:
        _rows(arena, core.log, law.measures_x, t, t_ns)
    if encode_at_ns >= 0 and not flags & NONFINITE:
        tick_send(core, encode_at_ns)
    return flags


@njit(cache=True)
def tick_send(core, encode_at_ns):
    """Steps 5 and 6: the tick's samples encoded at ``encode_at_ns``, and sent if there is a socket."""
    vals, m = _samples(core.arena, core.sender.n_blobs)
    _send_vals(vals, m, core.sender, encode_at_ns)


@njit(cache=True)
def _send_vals(vals, m, sender, t_ns):
    _encode(vals, m, sender, sender.tx, sender.tx_len, t_ns)
    if sender.sock_fd >= 0 and not sender.injecting:
        n = sender.dests.shape[0]
        sent = send_rows(sender.sock_fd, sender.tx, sender.tx_len, sender.addrs, n, sender.stats[2:])
        sender.stats[0] += sent
        sender.stats[1] += n - sent
    elif sender.sock_fd >= 0:
        n = sender.dests.shape[0]
        counts = sender.inject.counts
        held_back = counts[0] + counts[2]  # dropped and reordered on purpose: not failures
        sent = send_injected(sender.sock_fd, sender.tx, sender.tx_len, sender.addrs, n, sender.stats[2:],
                             sender.inject)
        sender.stats[0] += sent
        sender.stats[1] += n - sender.stats[2:2 + n].sum() - (counts[0] + counts[2] - held_back)


#: ``Grid.state`` slots of the device clock's sends (``tick_send_grid``): the next grid tick to send, then
#: the previous servo frame's count and CLOCK_MONOTONIC time (ns; -1: none yet)
G_NEXT, G_PREV_FRAME, G_PREV_FRAME_NS, N_GRID = range(4)
MAX_CATCHUP_TICKS = 64  # grid ticks sent at most after a long gap between device frames (receivers bridge the rest)


class Grid(NamedTuple):
    """The device clock's sends: ``state`` (``G_*``), the previous frame's t (``t_prev[0]``, NaN: none) and
    sample (``prev``), the interpolated sample (``val``)."""

    state: np.ndarray
    t_prev: np.ndarray
    prev: np.ndarray
    val: np.ndarray


def new_grid(width: int) -> Grid:
    return Grid(np.array([0, -1, -1], dtype=np.int64), np.full(1, np.nan), np.zeros(width), np.zeros(width))


@njit(cache=True)
def tick_send_grid(core, grid, t, k, dt):
    """Device clock: the sample of every grid tick from ``grid.state[G_NEXT]`` to ``k`` (the last
    ``MAX_CATCHUP_TICKS`` of them), each the value at ``tick * dt`` interpolated between the previous frame's
    (``grid.prev`` at ``grid.t_prev[0]``; NaN: none, hold this one) and this tick's, encoded and sent as
    ``tick_send`` does; then this tick's becomes the previous. Returns how many grid ticks."""
    sender = core.sender
    now, m = _samples(core.arena, sender.n_blobs)
    prev, val, gs = grid.prev, grid.val, grid.state
    dt_ns = core.law.dt_ns
    j = 0
    prev_t = grid.t_prev[0]
    if not prev_t == prev_t:  # the first frame: hold its value back to the first grid tick
        for i in range(now.shape[0]):
            prev[i] = now[i]
        prev_t = t
    span = t - prev_t
    for g in range(max(gs[G_NEXT], k - MAX_CATCHUP_TICKS + 1), k + 1):
        frac = (g * dt - prev_t) / span if span > 0 else 1.0
        frac = min(max(frac, 0.0), 1.0)
        lerp_into(prev, now, frac, val)
        _send_vals(val, m, sender, g * dt_ns)
        j += 1
    for i in range(now.shape[0]):
        prev[i] = now[i]
    gs[G_NEXT] = k + 1
    grid.t_prev[0] = t
    return j


class TickCore:
    """The arena of one agent's tick and its compiled call (the module docstring).

    ``ctl`` is the agent's ``AgentController``: its records, peer gains and off-period filter buffers are
    moved into the arena (the controller keeps working on them). ``links`` are the agent's in-links
    (``config.Link``) in ``in_links`` order, ``inbox_rows`` each one's row of the inbox store
    ``(vals, ticks, seqs, st)``; ``q_buf`` is the agent's joint-angle buffer (read for ``J(q)``);
    ``y`` the law's input buffer. After ``__init__`` use ``self.y``, ``self.q``, ``self.out``,
    ``self.peer_e`` ... (views of the arena).
    """

    def __init__(self, ctl, links, store, inbox_rows, *, sync: bool, y, q_buf, law_reads_q: bool, n_cmd: int,
                 joint_map: bool, timeout_ns: int, dt_ns: int):
        spec = ctl.spec
        m = ctl.e.shape[0]
        n_in = len(links)
        width = store[0].shape[2]
        n_terms = max([l.delay.terms.shape[0] for l in links] + [1])
        delay_terms = np.zeros((n_in, n_terms, links[0].delay.terms.shape[1] if links else 5))
        for s, l in enumerate(links):
            delay_terms[s, :l.delay.terms.shape[0]] = l.delay.terms
        p, st, o = ctl.params, ctl.state, ctl.out
        n = ctl.scenario.model_info.n_dof
        scalars = np.zeros(N_SCALARS)
        scalars[S_DT] = ctl.dt
        scalars[S_ALPHA] = ctl.alpha
        scalars[S_C] = ctl._c
        scalars[S_SYNC] = 1.0 if sync else 0.0
        blocks = [p.geometry, p.des_offset, p.des_terms, p.gains, p.gamma_theta, p.subtask, p.theta_hat0, p.b_hat0,
                  p.phi, p.gam, *st, *o,
                  np.zeros((n_in, m)), np.zeros((n_in, m)), np.zeros(n_in), ctl.k3, ctl.k4, y, q_buf,
                  ctl._phi_h, ctl._gam_h, ctl._xf_prev, ctl._e_prev, ctl._kf,
                  np.array([l.delay.offset[0] for l in links], dtype=float), delay_terms, np.zeros(n_in),
                  np.zeros(n_in), np.zeros(n_in), np.zeros(n_in), np.zeros(n_in), np.zeros(width), np.zeros(n_cmd),
                  np.zeros((m, n)), scalars]
        assert len(blocks) == len(_RANKS)
        lay = np.zeros((len(blocks), 4), dtype=np.int64)
        off = 0
        for b, (arr, rank) in enumerate(zip(blocks, _RANKS)):
            arr = np.asarray(arr, dtype=np.float64)
            if arr.ndim != rank:
                raise ValueError(f"arena block {b}: rank {arr.ndim}, expected {rank}")
            lay[b, 0] = off
            lay[b, 1:1 + rank] = arr.shape
            off += arr.size
        self.f = np.zeros(off)
        self.lay = lay
        views = []
        for b, arr in enumerate(blocks):
            o_, shape = lay[b, 0], tuple(int(d) for d in lay[b, 1:1 + _RANKS[b]])
            v = self.f[o_:o_ + int(np.prod(shape))].reshape(shape)
            v[...] = arr
            views.append(v)
        self.views = views
        # the controller works on the arena from now on (its Python path, e.g. init, stays valid)
        ctl.params = ctl.params._make([ctl.params.kind, *views[GEOMETRY:GEOMETRY + 5], ctl.params.alpha,
                                       *views[SUBTASK:PHI + 2]])
        ctl.state = type(ctl.state)._make(views[XF:MAT + 1])
        ctl.out = type(ctl.out)._make(views[E:TAU + 1])
        ctl.phi, ctl.gam = views[PHI], views[GAM]
        ctl.e, ctl.ef, ctl.rf, ctl.x = views[E], views[EF], views[RF], views[X]
        ctl.theta_hat, ctl.b_hat, ctl.force = views[THETA_HAT], views[B_HAT], views[FORCE]
        ctl.command = views[FORCE] if spec.commands_force else views[TAU]
        ctl.k3, ctl.k4 = views[K3], views[K4]
        ctl._phi_h, ctl._gam_h, ctl._xf_prev, ctl._e_prev, ctl._kf = views[PHI_H:KF + 1]
        ctl._fields = (*ctl.params, *ctl.state, *ctl.out)
        self.ctl = ctl
        self.y, self.q, self.out = views[Y], views[Q], views[OUT]
        self.peer_e, self.peer_ef, self.delta = views[PEER_E], views[PEER_EF], views[DELTA]
        self.req, self.realized, self.late, self.used, self.alive = views[REQ:ALIVE + 1]
        self.scalars = views[SCALARS]
        self.link_row = np.asarray(inbox_rows, dtype=np.int64)
        self.store = store
        self.law_id = spec.law_id
        self.kind = int(ctl.params.kind)
        self.command_force = bool(spec.commands_force)
        self.joint_map = bool(joint_map)
        self.timeout_ns = int(timeout_ns)
        self.dt_ns = int(dt_ns)
        self.law_reads_q = bool(law_reads_q)
        self.measures_x = spec.measures == "x"
        # no log rows until log_rows() says where they go
        self.rows = np.zeros((0, 1))
        self.row_ch = self.row_t = np.zeros(0, dtype=np.int64)
        self.rowinfo = np.zeros(R_CH_PEER, dtype=np.int64)
        # no samples encoded until send_samples() says for whom
        self.codec = None
        self.mac = mac_state(b"")
        self.tx = np.zeros((0, 1), dtype=np.uint8)
        self.tx_len = self.seqs = self.dests = np.zeros(0, dtype=np.int64)
        self.n_blobs = 2
        self.sock_fd = -1
        self.tx_addrs = np.zeros((0, 16), dtype=np.uint8)
        self.send_stats = np.zeros(2, dtype=np.int64)
        self.injecting = False
        self.inject = no_injector(0, 1)
        # the compiled entries: the tick's copies for the law (cached under its digest); the agent's compiled
        # loop calls them too (runtime.loop)
        self.tick_run, self.tick_init = tick_entries(spec)

    def started(self) -> None:
        """After the controller's init: the first run uses the nominal period (``AgentController.init``
        forgets the previous tick's time too)."""
        self.scalars[S_HAS_T_PREV] = 0.0

    def log_rows(self, state_layout, peer_layout, state_channel: int, timing_channel: int, peer_channels,
                 timing_width: int) -> None:
        """Have ``run`` write the log's state and peer rows (``log.rows`` layouts, channel ids of an
        ``AsyncLogWriter``) into ``self.rows``, one row beyond them left for the caller's timing row:
        ``self.n_rows()`` after a run is where it goes."""
        n_in = self.link_row.shape[0]
        ri = np.full(R_CH_PEER + n_in, -1, dtype=np.int64)
        for i, name in enumerate(STATE_FIELDS):
            if name in state_layout.names:
                ri[R_T + i] = state_layout.offset(name)
        for i, name in enumerate(PEER_FIELDS):
            ri[RP_T + i] = peer_layout.offset(name)
        ri[R_CH_STATE], ri[R_CH_TIMING] = state_channel, timing_channel
        ri[R_CH_PEER:] = peer_channels
        width = max(state_layout.width, peer_layout.width, timing_width)
        self.rows = np.zeros((n_in + 2, width))
        self.row_ch = np.zeros(n_in + 2, dtype=np.int64)
        self.row_t = np.zeros(n_in + 2, dtype=np.int64)
        self.rowinfo = ri

    def send_samples(self, codec, key: bytes, dests, addresses=None, sock_fd: int = -1, inject=None) -> None:
        """Have ``run`` (given ``encode_at_ns``) encode the tick's sample for each of ``dests`` into
        ``self.tx[i, :self.tx_len[i]]`` with ``codec``'s ids, session, epoch and seqs (``Codec.bind_seq`` of
        exactly ``dests``): the bytes ``codec.encode_sample`` gives. With a socket ``sock_fd`` (>= 0) and the
        ``(ip, port)`` of each destination, it sends them too, through ``inject`` (a ``config.FaultInjection``
        or None: ``net.fastinject``): ``send_stats`` counts sent, failed, then the last tick's result per
        destination (1 sent)."""
        if list(codec._seq_slot) != [int(d) for d in dests]:
            raise ValueError("the codec's seqs must be bound to the destinations, in order")
        self.codec = codec
        self.mac = mac_state(key)
        self.tx = np.zeros((len(dests), codec.sample_size()), dtype=np.uint8)
        self.tx_len = np.zeros(len(dests), dtype=np.int64)
        self.seqs = codec._seq_arr
        self.dests = np.array(dests, dtype=np.int64)
        self.n_blobs = 3 if codec.has_rf else 2
        self.sock_fd = int(sock_fd)
        self.tx_addrs = np.array([sockaddr(*a) for a in addresses], dtype=np.uint8).reshape(len(dests), 16) \
            if addresses is not None else np.zeros((len(dests), 16), dtype=np.uint8)
        self.send_stats = np.zeros(2 + len(dests), dtype=np.int64)
        row_bytes = codec.sample_size()
        self.injecting = inject is not None
        self.inject = no_injector(len(dests), row_bytes) if inject is None else \
            new_injector(inject.loss, inject.duplicate, inject.reorder, inject.seed, len(dests), row_bytes)

    def n_rows(self) -> int:
        return int(self.scalars[S_ROWS])

    def init(self, t: float) -> None:
        """The law's first tick at ``t`` on the measurement in ``self.y`` (or ``self.q``), compiled."""
        self.tick_init(self.record(), t)

    def run(self, t: float, t_ns: int, now_local_ns: int, encode_at_ns: int = -1) -> int:
        """One tick (the module docstring); with ``encode_at_ns >= 0`` (the sender time ``tick * dt_ns``) also
        step 5, the samples for the out-neighbours (``send_samples``)."""
        return self.tick_run(self.record(), t, t_ns, now_local_ns, encode_at_ns)

    def record(self) -> Core:
        """The tick as one argument of the compiled calls (``tick_run``; ``runtime.loop``)."""
        vals, ticks, _seqs, st = self.store
        c = self.codec
        session, epoch, self_id = (as_i64(c.session), as_i64(c.epoch or 0), c.self_id) if c is not None else (0, 0, 0)
        return Core(Arena(self.f, self.lay), Inboxes(self.link_row, vals, ticks, st),
                    LogRows(self.rows, self.row_ch, self.row_t, self.rowinfo),
                    Sender(self.mac, self.tx, self.tx_len, self.seqs, self.dests, self_id, session, epoch,
                           self.n_blobs, self.sock_fd, self.tx_addrs, self.send_stats, self.injecting, self.inject),
                    LawSetup(self.law_id, self.kind, self.law_reads_q, self.measures_x, self.command_force,
                             self.joint_map, self.timeout_ns, self.dt_ns))

    def late_count(self) -> int:
        return int(self.scalars[S_LATE_COUNT])


def tick_entries(spec) -> tuple:
    """``(tick_run, tick_init)`` for the law ``spec``: their copies that call its kernels alone (``_law`` and
    ``_law_init`` through ``dispatch.law_copy``), cached under its digest (``dispatch.copy_for``)."""
    return (copy_for(tick_run, spec, {"_law": law_copy(_law, spec)}),
            copy_for(tick_init, spec, {"_law_init": law_copy(_law_init, spec)}))
