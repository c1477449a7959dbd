"""The drain, compiled: the tick's datagrams read, decoded, checked and stored in one call.

``FastDrain.tick`` reads slices of pending datagrams with ``recvmmsg``
(``net.fastsock``) within the tick's budget, and goes through them in
order. For each one it runs

- ``net.fastwire.decode_sample`` -- the tag check and every check of
  ``Codec.decode`` for a sample -- which accepts, rejects with Codec's
  reason, or falls back;
- for a sample of a bound in-neighbour, the replay check of its current
  session (``net.fastguard``) and the store into its inbox
  (``net.peers.inbox_put``, the kernel ``PeerInbox.put`` runs).

It stops at the first datagram it cannot decide (a control message, a new
session, anything unusual): the caller hands that one to the Python path
(``Codec.decode`` and the agent's handling, ``FastDrain.fallback``) and
calls ``tick`` again to resume, so datagrams are taken in arrival order and
every verdict is the one the Python path gives. Counts go to ``stats``
(accepted) and ``rejects`` (by reason code) until ``settle`` moves them to
the codec and the agent's counters.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..net import fastwire
from ..net.fastguard import GUARD_FALLBACK, GUARD_OK, guard_admit_bound
from ..net.fastwire import FALLBACK, decode_sample, mac_state, reason_of, sender_tables
from ..net.fastsock import RecvRing, address_key, now_ns as now, recv_batch
from ..net.auth import TAG_LEN
from ..net.peers import inbox_put
from ..net.wire import MIN_LEN

#: ``stats`` slots
ST_ACCEPTED, ST_REJECTED, ST_RECEIVED = 0, 1, 2
#: ``state`` slots of a drain in progress: the batch read, the next row of it, datagrams taken, the time
#: budget's end (monotonic ns), the last batch's request, whether the budget cut the drain, the batch's stamp
S_BATCH, S_NEXT, S_TAKEN, S_DEADLINE, S_WANT, S_DEFERRED, S_STAMP, S_JUNK = range(8)
#: ``drain_tick``'s results
DONE, FALLBACK_ROW, JUNK_ROWS = 0, 1, 2
_TAIL = TAG_LEN + 2  # bin8 header of the tag, the tag


@njit(cache=True, inline="always")
def _stateless_reject(row, n):
    """Bytes ``Codec.decode`` rejects before any state is read (no tag trailer, no fixarray header): only its
    reason needs the Python path (``_classify``), so it can wait until the slice is done."""
    return n < MIN_LEN or row[n - _TAIL] != 0xC4 or row[n - _TAIL + 1] != TAG_LEN or row[0] < 0x90 or row[0] > 0x9F


class Ring(NamedTuple):
    """The receive ring (``net.fastsock.RecvRing``): socket, ``recvmmsg``'s headers, the rows and their
    lengths, each row's source address id, the kernel's drop count, a timespec scratch."""

    fd: int
    mm: np.ndarray
    names: np.ndarray
    control: np.ndarray
    rows: np.ndarray
    lens: np.ndarray
    srcs: np.ndarray
    overflow: np.ndarray
    timespec: np.ndarray


class SampleCheck(NamedTuple):
    """What ``net.fastwire.decode_sample`` checks a sample against (``Codec.decode``'s rules)."""

    addr_keys: np.ndarray
    mac: np.ndarray
    self_id: int
    senders: np.ndarray
    sender_addr: np.ndarray
    check_addr: bool
    dim: int
    n_blobs: int
    max_datagram: int
    dt_ns: int
    max_abs: float
    past_ns: int
    future_ns: int
    has_epoch: bool
    epoch: int


class Guard(NamedTuple):
    """The decoded header and values of the sample at hand, and the replay guard of the bound senders
    (``net.fastguard``)."""

    header: np.ndarray
    values: np.ndarray
    bound_ids: np.ndarray
    bound: np.ndarray
    bound_mask: np.ndarray
    window: int


class Drain(NamedTuple):
    """One agent's drain as one argument: the ring, the drain's ``S_*`` state, its budget (datagrams per
    slice, per tick, ns), the checks, the guard, the inbox store, the counts (``ST_*``, rejects by reason
    code) and the rows of stateless rejects."""

    ring: Ring
    state: np.ndarray
    slice_n: int
    max_n: int
    budget_ns: int
    check: SampleCheck
    guard: Guard
    store: tuple
    stats: np.ndarray
    rejects: np.ndarray
    junk: np.ndarray


@njit(cache=True)
def _decide(d, start, count, has_now, now_ns):
    """Rows ``start..count-1`` (see the module docstring); returns the first row left to Python, or ``count``.
    Stateless rejects go to ``junk`` (``state[S_JUNK]`` of them) for the Python path to name their reason."""
    ring, c, g, state = d.ring, d.check, d.guard, d.state
    in_vals, in_ticks, in_seqs, in_st = d.store
    rx, lens, stamp = ring.rows, ring.lens, state[S_STAMP]
    for i in range(start, count):
        code = decode_sample(c.mac, rx[i], lens[i], c.self_id, c.senders, c.sender_addr, c.check_addr,
                             ring.srcs[i], c.dim, c.n_blobs, c.max_datagram, c.dt_ns, c.max_abs, c.past_ns,
                             c.future_ns, c.has_epoch, c.epoch, has_now, now_ns, g.header, g.values)
        if code == FALLBACK:
            if _stateless_reject(rx[i], lens[i]):
                d.junk[state[S_JUNK]] = i
                state[S_JUNK] += 1
                continue
            return i
        if code > 0:
            d.rejects[code] += 1
            d.stats[ST_REJECTED] += 1
            continue
        hdr = g.header
        r = -1
        for b in range(g.bound_ids.shape[0]):
            if g.bound_ids[b] == hdr[0]:
                r = b
                break
        if r < 0:  # a sample from a sender that is not an in-neighbour: the agent's own verdict
            return i
        verdict = guard_admit_bound(g.bound, g.bound_mask, r, hdr[1], hdr[2], g.window)
        if verdict == GUARD_FALLBACK:  # not its current session (a restart, a candidate): ReplayGuard decides
            return i
        if verdict != GUARD_OK:
            d.rejects[verdict] += 1
            d.stats[ST_REJECTED] += 1
            continue
        d.stats[ST_ACCEPTED] += 1
        inbox_put(in_vals[r], in_ticks[r], in_seqs[r], in_st[r], hdr[1], hdr[2], hdr[5], stamp, g.values)
    return count


@njit(cache=True)
def drain_tick(d, resume, has_now, now_ns):
    """One tick's drain (the module docstring): slices of at most ``d.slice_n`` datagrams read with
    ``recvmmsg`` until the socket is empty, ``d.max_n`` are taken or ``d.budget_ns`` have passed
    (``state[S_DEFERRED]`` then says so). Returns ``DONE``, or ``FALLBACK_ROW`` with the row left to Python
    in ``state[S_NEXT]``; the caller takes it and calls again with ``resume`` to go on."""
    state, ring = d.state, d.ring
    if resume:  # Python took the row at S_NEXT (if any) and the junk rows
        state[S_NEXT] += 1
        state[S_JUNK] = 0
    else:
        state[S_JUNK] = 0
        state[S_BATCH] = 0
        state[S_NEXT] = 0
        state[S_TAKEN] = 0
        state[S_WANT] = 0
        state[S_DEFERRED] = 0
        state[S_DEADLINE] = now(ring.timespec) + d.budget_ns
    while True:
        i = _decide(d, state[S_NEXT], state[S_BATCH], has_now, now_ns)
        if i < state[S_BATCH]:
            state[S_NEXT] = i
            return FALLBACK_ROW
        if state[S_JUNK] > 0:  # the slice's stateless rejects: named by Python before the rows are reused
            state[S_NEXT] = state[S_BATCH]
            return JUNK_ROWS
        if state[S_WANT] > 0:  # a slice is done
            if state[S_BATCH] < state[S_WANT]:
                return DONE  # the socket is empty
            if now(ring.timespec) >= state[S_DEADLINE]:
                state[S_DEFERRED] = 1
                return DONE
        if state[S_TAKEN] >= d.max_n:
            state[S_DEFERRED] = 1
            return DONE
        want = min(d.slice_n, d.max_n - state[S_TAKEN])
        got = recv_batch(ring.fd, ring.mm, ring.names, ring.control, ring.lens, want, d.check.addr_keys,
                         ring.srcs, ring.overflow)
        state[S_STAMP] = now(ring.timespec)
        state[S_BATCH] = got
        state[S_NEXT] = 0
        state[S_WANT] = want
        state[S_TAKEN] += got
        d.stats[ST_RECEIVED] += got
        if got == 0:
            return DONE


class FastDrain:
    """The receive ring and the compiled drain of one agent (the module docstring).

    ``codec``'s guard must be bound to ``in_senders`` (``ReplayGuard.bind``) in the order of the inbox
    ``store`` rows; ``key`` is the codec's key (for the compiled tag); ``fd`` the agent's UDP socket;
    ``slice_len`` datagrams per ``recvmmsg``.
    """

    def __init__(self, codec, key: bytes, in_senders, store, slice_len: int, fd: int = -1):
        guard = codec.guard
        if list(guard.bound_ids) != [int(j) for j in in_senders]:
            raise ValueError("the codec's guard must be bound to the in-neighbours, in the store's order")
        self.codec = codec
        self.mac = mac_state(key)
        self.senders, self.sender_addr, self.addr_index = sender_tables(codec)
        # the source addresses as recv_batch compares them, in addr_index's order of address ids
        keys = np.full(max(self.addr_index.values(), default=-1) + 1, -1, dtype=np.int64)
        for (ip, port), idx in self.addr_index.items():
            keys[idx] = address_key(ip, port)
        self.addr_keys = keys
        self.n_blobs = 3 if codec.has_rf else 2
        # one byte more than the largest datagram accepted: a longer one reads as longer, not cut to fit
        self.ring = RecvRing(fd, slice_len, codec.max_datagram + 1)
        self.srcs = np.zeros(slice_len, dtype=np.int64)
        self.ovfl = np.zeros(1, dtype=np.int64)
        self.state = np.zeros(8, dtype=np.int64)
        self.junk = np.zeros(slice_len, dtype=np.int64)
        self.hdr = np.zeros(6, dtype=np.int64)
        self.vals = np.zeros(self.n_blobs * codec.dim)
        self.stats = np.zeros(3, dtype=np.int64)
        self.rejects = np.zeros(len(fastwire.REASONS) + 1, dtype=np.int64)
        self.store = store
        self.slice_len = int(slice_len)
        self._guard = guard

    def tick(self, now_ns: int | None, max_n: int, budget_ns: int, resume: bool = False) -> int:
        return drain_tick(self.record(max_n, budget_ns), resume, now_ns is not None,
                          now_ns if now_ns is not None else 0)

    def record(self, max_n: int, budget_ns: int) -> Drain:
        """The drain as one argument of ``drain_tick`` (``runtime.loop`` passes it too), with the codec's epoch
        now."""
        c, r, g = self.codec, self.ring, self._guard
        epoch = c.epoch
        check = SampleCheck(self.addr_keys, self.mac, c.self_id, self.senders, self.sender_addr, c.check_addr, c.dim,
                            self.n_blobs, c.max_datagram, c.dt_ns, c.max_abs, c.past_ns, c.future_ns,
                            epoch is not None, fastwire.as_i64(epoch) if epoch is not None else 0)
        return Drain(Ring(r.fd, r.mm, r.names, r.control, r.rows, r.lens, self.srcs, self.ovfl, r.timespec),
                     self.state, self.slice_len, max_n, budget_ns, check,
                     Guard(self.hdr, self.vals, g.bound_ids, g.bound, g.bound_mask, g.window), tuple(self.store),
                     self.stats, self.rejects, self.junk)

    def junk_rows(self):
        """The stateless rejects of the current slice: ``[(datagram bytes, (ip, port), receive time ns)]``."""
        r = self.ring
        stamp = int(self.state[S_STAMP])
        return [(bytes(r.rows[i, :r.lens[i]]), r.address(i), stamp) for i in self.junk[:self.state[S_JUNK]]]

    def fallback(self):
        """The row left to Python: ``(datagram bytes, (ip, port), receive time ns)``."""
        i = int(self.state[S_NEXT])
        r = self.ring
        return bytes(r.rows[i, :r.lens[i]]), r.address(i), int(self.state[S_STAMP])

    @property
    def deferred(self) -> bool:
        return bool(self.state[S_DEFERRED])

    def settle(self, counters, ep) -> None:
        """Move the compiled counts to the codec (accepted, rejected by reason), the agent's counters and the
        endpoint's (received, the kernel's drops)."""
        stats = self.stats
        if stats[ST_RECEIVED]:
            ep.received += int(stats[ST_RECEIVED])
            stats[ST_RECEIVED] = 0
            if self.ovfl[0]:
                ep.kernel_dropped = int(self.ovfl[0])
        if stats[ST_ACCEPTED]:
            n = int(stats[ST_ACCEPTED])
            self.codec.accepted += n
            counters.received += n
            stats[ST_ACCEPTED] = 0
        if stats[ST_REJECTED]:
            counters.rejected += int(stats[ST_REJECTED])
            stats[ST_REJECTED] = 0
            rej = self.codec.rejected
            for code in np.flatnonzero(self.rejects):
                rej[reason_of(int(code))] += int(self.rejects[code])
            self.rejects[:] = 0
