"""The drain's compiled path: a slice of received datagrams decoded, checked and stored in one call.

``Agent._drain`` reads a slice of datagrams into preallocated rows
(``UdpEndpoint.drain_into``: the socket calls stay in Python), then
``FastDrain.run`` goes through them in order. For each one it runs

- ``net.fastwire.decode_sample`` -- the tag check and every check of
  ``Codec.decode`` for a sample -- which accepts, rejects with Codec's
  reason, or falls back;
- for a sample of a bound in-neighbour, the replay check of its current
  session (``net.fastguard``) and the store into its inbox
  (``net.peers.inbox_put``, the kernel ``PeerInbox.put`` runs).

It stops at the first datagram it cannot decide (a control message, a new
session, anything unusual) and returns its index: the caller hands that one
to the Python path (``Codec.decode`` and the agent's handling) and calls
``run`` again from the next, so datagrams are taken in arrival order and
every verdict is the one the Python path gives. Counts go to ``stats``
(accepted) and ``rejects`` (by reason code) until ``settle`` moves them to
the codec and the agent's counters.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..net import fastwire
from ..net.fastguard import GUARD_FALLBACK, GUARD_OK, guard_admit_bound
from ..net.fastwire import FALLBACK, decode_sample, mac_state, reason_of, sender_tables
from ..net.peers import inbox_put

#: ``stats`` slots
ST_ACCEPTED, ST_REJECTED = 0, 1


@njit(cache=True)
def drain_run(rx, lens, srcs, stamps, start, count, mac, self_id, senders, sender_addr, check_addr, dim, n_blobs,
              max_datagram, dt_ns, max_abs, past_ns, future_ns, has_epoch, epoch, has_now, now_ns, hdr, vals,
              bound_ids, bound, bound_mask, window, in_vals, in_ticks, in_seqs, in_st, stats, rejects):
    """Datagrams ``start..count-1`` of ``rx`` (see the module docstring); returns the index of the first one
    left to the Python path, or ``count``."""
    for i in range(start, count):
        code = decode_sample(mac, rx[i], lens[i], self_id, senders, sender_addr, check_addr, srcs[i], dim, n_blobs,
                             max_datagram, dt_ns, max_abs, past_ns, future_ns, has_epoch, epoch, has_now, now_ns,
                             hdr, vals)
        if code == FALLBACK:
            return i
        if code > 0:
            rejects[code] += 1
            stats[ST_REJECTED] += 1
            continue
        r = -1
        for b in range(bound_ids.shape[0]):
            if bound_ids[b] == hdr[0]:
                r = b
                break
        if r < 0:  # a sample from a sender that is not an in-neighbour: the agent's own verdict
            return i
        g = guard_admit_bound(bound, bound_mask, r, hdr[1], hdr[2], window)
        if g == GUARD_FALLBACK:  # not its current session (a restart, a candidate): ReplayGuard decides
            return i
        if g != GUARD_OK:
            rejects[g] += 1
            stats[ST_REJECTED] += 1
            continue
        stats[ST_ACCEPTED] += 1
        inbox_put(in_vals[r], in_ticks[r], in_seqs[r], in_st[r], hdr[1], hdr[2], hdr[5], stamps[i], vals)
    return count


class FastDrain:
    """The receive buffers and the compiled drain of one agent (the module docstring).

    ``codec``'s guard must be bound to ``in_senders`` (``ReplayGuard.bind``) in the order of the inbox
    ``store`` rows; ``key`` is the codec's key (for the compiled tag); ``slice_len`` datagrams per call.
    """

    def __init__(self, codec, key: bytes, in_senders, store, slice_len: int):
        guard = codec.guard
        if list(guard.bound_ids) != [int(j) for j in in_senders]:
            raise ValueError("the codec's guard must be bound to the in-neighbours, in the store's order")
        self.codec = codec
        self.mac = mac_state(key)
        self.senders, self.sender_addr, self.addr_index = sender_tables(codec)
        self.n_blobs = 3 if codec.has_rf else 2
        # one byte more than the largest datagram accepted: a longer one reads as longer, not cut to fit
        self.rx = np.zeros((slice_len, codec.max_datagram + 1), dtype=np.uint8)
        self.views = [memoryview(row) for row in self.rx]
        self.lens = np.zeros(slice_len, dtype=np.int64)
        self.srcs = np.zeros(slice_len, dtype=np.int64)
        self.stamps = np.zeros(slice_len, dtype=np.int64)
        self.addrs = [None] * slice_len
        self.hdr = np.zeros(6, dtype=np.int64)
        self.vals = np.zeros(self.n_blobs * codec.dim)
        self.stats = np.zeros(2, dtype=np.int64)
        self.rejects = np.zeros(len(fastwire.REASONS) + 1, dtype=np.int64)
        self.store = store
        self._guard = guard

    def run(self, start: int, count: int, now_ns: int | None) -> int:
        c, g = self.codec, self._guard
        vals, ticks, seqs, st = self.store
        epoch = c.epoch
        return drain_run(self.rx, self.lens, self.srcs, self.stamps, start, count, self.mac, c.self_id, self.senders,
                         self.sender_addr, c.check_addr, c.dim, self.n_blobs, c.max_datagram, c.dt_ns, c.max_abs,
                         c.past_ns, c.future_ns, epoch is not None,
                         fastwire.as_i64(epoch) if epoch is not None else 0, now_ns is not None,
                         now_ns if now_ns is not None else 0, self.hdr, self.vals, g.bound_ids, g.bound,
                         g.bound_mask, g.window, vals, ticks, seqs, st, self.stats, self.rejects)

    def datagram(self, i: int) -> bytes:
        return bytes(self.views[i][:self.lens[i]])

    def settle(self, counters) -> None:
        """Move the compiled counts to the codec (accepted, rejected by reason) and the agent's counters."""
        stats = self.stats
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
