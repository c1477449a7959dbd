"""One in-link's receive side: a ring of the peer's samples by sender tick, read through the delay.

    inbox = PeerInbox.for_delay(sender_id=2, dim=2, has_rf=False, dt_ns=1_000_000, max_delay_s=0.2)
    inbox.put(sample, recv_ns)                       # a decoded wire.Sample of that sender
    inbox.seen(msg, recv_ns)                         # any other accepted message of that sender
    realized_s, late = inbox.sample(t_ns, delay_s, out)   # out (w,) = [e, ef(, rf)] at t - T
    inbox.alive(now_ns, timeout_ns)

``t_ns`` is the receiver's experiment time on the common grid (for the tick
k it is ``k * dt_ns``, as in the simulator), so the query tick is
``(t_ns - T) / dt_ns`` in the sender's ticks. ``sample`` calls
``delay.sample_delayed`` (the simulator's function): between received ticks
the value is interpolated, lost ticks are bridged, and when the network has
not delivered tick ``(t - T)/dt`` yet the newest sample is used and flagged
late. A new session of the sender (a restart) clears the ring.

Counters: ``received`` (samples stored), ``duplicates`` (a tick already
held: the later datagram wins), ``out_of_order`` (a tick older than the
newest), ``too_old`` (older than the ring: dropped), ``late`` (``sample``
calls flagged late), ``early`` (``sample`` calls whose value is more than
a tick newer than ``t - T`` because the ring does not reach back that far
yet, i.e. for ``T`` after a peer (re)joins: the caller should keep such a
peer out of the sums while ``realized < T - dt``), ``restarts``, and
``lost``: gaps in the sequence numbers of the current session (every
datagram of the sender to us counts, so control messages must be reported
with ``seen``).
"""
from __future__ import annotations

import math

import numpy as np

from .delay import NO_SAMPLE, sample_delayed


def ring_ticks_for(max_delay_s: float, dt_ns: int, margin_s: float = 0.1) -> int:
    """Ring length covering ``max_delay_s`` plus ``margin_s`` (network delay, jitter) plus two ticks."""
    return int(math.ceil((max_delay_s + margin_s) * 1e9 / dt_ns)) + 2


class PeerInbox:
    def __init__(self, sender_id: int, dim: int, has_rf: bool, dt_ns: int, ring_ticks: int):
        if ring_ticks < 2:
            raise ValueError("ring_ticks must be >= 2")
        self.sender_id = int(sender_id)
        self.dim = int(dim)
        self.width = (3 if has_rf else 2) * self.dim
        self.dt_ns = int(dt_ns)
        self._dt_s = self.dt_ns / 1e9  # == the config's dt (both correctly rounded)
        self.ring_ticks = int(ring_ticks)
        self.vals = np.zeros((self.ring_ticks, self.width))
        self.ticks = np.full(self.ring_ticks, -1, dtype=np.int64)
        self.seqs = np.full(self.ring_ticks, -1, dtype=np.int64)
        self.newest = -1
        self.session: int | None = None
        self.last_recv_ns: int | None = None  # last sample
        self.last_msg_ns: int | None = None  # last message of any kind
        self.received = self.duplicates = self.out_of_order = self.too_old = self.late = self.early = 0
        self.restarts = 0
        self.lost = 0
        self._seq_lo = self._seq_hi = -1
        self._seq_n = 0

    @classmethod
    def for_delay(cls, sender_id: int, dim: int, has_rf: bool, dt_ns: int, max_delay_s: float,
                  margin_s: float = 0.1) -> "PeerInbox":
        return cls(sender_id, dim, has_rf, dt_ns, ring_ticks_for(max_delay_s, dt_ns, margin_s))

    def covers(self, delay_s: float) -> bool:
        """Whether the ring holds samples as old as ``delay_s`` (plus one tick to interpolate)."""
        return delay_s * 1e9 / self.dt_ns + 2 <= self.ring_ticks

    # -- intake
    def _reset(self, session: int) -> None:
        if self.session is not None:
            self.restarts += 1
        self.session = session
        self.ticks.fill(-1)
        self.seqs.fill(-1)
        self.newest = -1
        self._seq_lo = self._seq_hi = -1
        self._seq_n = 0

    def _account(self, session: int, seq: int, recv_ns: int) -> bool:
        """Sequence accounting; False if the message belongs to another session than the current one."""
        if session != self.session:
            return False
        if self._seq_n == 0:
            self._seq_lo = self._seq_hi = seq
        elif seq > self._seq_hi:
            self._seq_hi = seq
        elif seq < self._seq_lo:
            self._seq_lo = seq
        self._seq_n += 1
        gap = self._seq_hi - self._seq_lo + 1 - self._seq_n
        self.lost = gap if gap > 0 else 0
        self.last_msg_ns = recv_ns
        return True

    def seen(self, msg, recv_ns: int) -> None:
        """A non-sample message of this sender (HELLO, PING, ...): liveness of the link, seq accounting."""
        if msg.session == self.session:
            self._account(msg.session, msg.seq, recv_ns)
        else:
            self.last_msg_ns = recv_ns

    def put(self, s, recv_ns: int) -> bool:
        """Store a decoded sample; False if it was too old for the ring."""
        if s.session != self.session:
            self._reset(s.session)
        self._account(s.session, s.seq, recv_ns)
        self.last_recv_ns = recv_ns
        tick = s.tick
        newest = self.newest
        if tick <= newest - self.ring_ticks:
            self.too_old += 1
            return False
        slot = tick % self.ring_ticks
        if self.ticks[slot] == tick:
            self.duplicates += 1
            if s.seq < self.seqs[slot]:
                return True  # an earlier copy arriving late: keep the later one
        elif tick < newest:
            self.out_of_order += 1
        self.vals[slot] = s.vals
        self.ticks[slot] = tick
        self.seqs[slot] = s.seq
        if tick > newest:
            self.newest = tick
        self.received += 1
        return True

    # -- read through the delay
    def sample(self, t_ns: int, delay_s: float, out: np.ndarray) -> tuple[float, bool]:
        """Fill ``out[:width]`` with the value at sender time ``t - delay``.

        Returns ``(realized_delay_s, late)``: ``t`` minus the sender time the value stands for, and
        whether the network had not delivered that sample yet. With nothing usable held, ``out`` is
        left as is and ``(nan, True)`` is returned.
        """
        k, rem = divmod(t_ns, self.dt_ns)
        t = k * self._dt_s if rem == 0 else t_ns / 1e9  # on the grid: t = k dt exactly as the simulator
        src, late = sample_delayed(self.vals, self.ticks, self.newest, (t - delay_s) / self._dt_s, out)
        if src == NO_SAMPLE:
            self.late += 1
            return math.nan, True
        if late:
            self.late += 1
        realized = t - src * self._dt_s
        if realized < delay_s - self._dt_s and t > delay_s:
            self.early += 1  # the ring does not reach back to t - T yet (just (re)joined): a newer value
        return realized, late

    def alive(self, now_ns: int, timeout_ns: int) -> bool:
        """A sample arrived within ``timeout_ns`` of ``now_ns`` (same clock as the ``recv_ns`` given)."""
        return self.last_recv_ns is not None and now_ns - self.last_recv_ns <= timeout_ns

    def forget(self, session: int | None = None) -> None:
        """The sender left (BYE): drop its samples and count it not alive until it sends again.

        With ``session`` given, only a BYE of the current session counts (a BYE of another session,
        e.g. replayed from an earlier run, is ignored). Counters are kept.
        """
        if self.session is None or (session is not None and session != self.session):
            return
        self.ticks.fill(-1)
        self.seqs.fill(-1)
        self.newest = -1
        self.last_recv_ns = None
