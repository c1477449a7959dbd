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

from ..jit import kernel
from .delay import NO_SAMPLE, sample_delayed

#: ``PeerInbox.st`` slots: the inbox's scalars in one int64 row, so compiled code (``runtime.tick``)
#: and this class share one state
(NEWEST, SESSION, HAS_SESSION, LAST_RECV_NS, LAST_MSG_NS, RECEIVED, DUPLICATES, OUT_OF_ORDER, TOO_OLD, LATE,
 EARLY, RESTARTS, LOST, SEQ_LO, SEQ_HI, SEQ_N) = range(16)
N_STATE = 16
NEVER = -(1 << 63)  # LAST_RECV_NS / LAST_MSG_NS before any message
_U64 = (1 << 64) - 1


def session_bits(session: int) -> int:
    """A uint64 session id as the int64 with the same bits (how compiled code holds it)."""
    return session - (1 << 64) if session >= 1 << 63 else session


def ring_ticks_for(max_delay_s: float, dt_ns: int, margin_s: float = 0.1) -> int:
    """Ring length covering ``max_delay_s`` plus ``margin_s`` (network delay, jitter) plus two ticks."""
    return int(math.ceil((max_delay_s + margin_s) * 1e9 / dt_ns)) + 2


def new_store(n_senders: int, ring_ticks: int, width: int):
    """The arrays of ``n_senders`` inboxes (``PeerInbox(..., store=(arrays, s))``): vals (S, R, w),
    ticks (S, R), seqs (S, R), st (S, N_STATE)."""
    st = np.zeros((n_senders, N_STATE), dtype=np.int64)
    st[:, NEWEST] = -1
    st[:, LAST_RECV_NS] = NEVER
    st[:, LAST_MSG_NS] = NEVER
    st[:, SEQ_LO] = st[:, SEQ_HI] = -1
    return (np.zeros((n_senders, ring_ticks, width)), np.full((n_senders, ring_ticks), -1, dtype=np.int64),
            np.full((n_senders, ring_ticks), -1, dtype=np.int64), st)


@kernel
def _account(st, session, seq, recv_ns):
    """Sequence accounting of a message of ``session``; False if that is not the current session."""
    if st[HAS_SESSION] == 0 or session != st[SESSION]:
        return False
    if st[SEQ_N] == 0:
        st[SEQ_LO] = seq
        st[SEQ_HI] = seq
    elif seq > st[SEQ_HI]:
        st[SEQ_HI] = seq
    elif seq < st[SEQ_LO]:
        st[SEQ_LO] = seq
    st[SEQ_N] += 1
    gap = st[SEQ_HI] - st[SEQ_LO] + 1 - st[SEQ_N]
    st[LOST] = gap if gap > 0 else 0
    st[LAST_MSG_NS] = recv_ns
    return True


@kernel
def inbox_seen(st, session, seq, recv_ns):
    """A non-sample message of the sender (``PeerInbox.seen``)."""
    if st[HAS_SESSION] != 0 and session == st[SESSION]:
        _account(st, session, seq, recv_ns)
    else:
        st[LAST_MSG_NS] = recv_ns


@kernel
def inbox_put(vals, ticks, seqs, st, session, seq, tick, recv_ns, sample):
    """Store a sample of ``session`` (int64 bits) at sender ``tick`` (``PeerInbox.put``); False if too old."""
    if st[HAS_SESSION] == 0 or session != st[SESSION]:  # a new session of the sender (a restart): clear the ring
        if st[HAS_SESSION] != 0:
            st[RESTARTS] += 1
        st[SESSION] = session
        st[HAS_SESSION] = 1
        ticks[:] = -1
        seqs[:] = -1
        st[NEWEST] = -1
        st[SEQ_LO] = -1
        st[SEQ_HI] = -1
        st[SEQ_N] = 0
    _account(st, session, seq, recv_ns)
    st[LAST_RECV_NS] = recv_ns
    r = ticks.shape[0]
    newest = st[NEWEST]
    if tick <= newest - r:
        st[TOO_OLD] += 1
        return False
    slot = tick % r
    if ticks[slot] == tick:
        st[DUPLICATES] += 1
        if seq < seqs[slot]:
            return True  # an earlier copy arriving late: keep the later one
    elif tick < newest:
        st[OUT_OF_ORDER] += 1
    for c in range(vals.shape[1]):
        vals[slot, c] = sample[c]
    ticks[slot] = tick
    seqs[slot] = seq
    if tick > newest:
        st[NEWEST] = tick
    st[RECEIVED] += 1
    return True


@kernel
def inbox_sample(vals, ticks, st, t_ns, dt_ns, dt_s, delay_s, out):
    """``PeerInbox.sample``: ``out`` <- the value at sender time ``t - delay_s``; returns
    ``(realized_delay_s, late)``, ``(nan, True)`` with nothing held (``out`` untouched)."""
    k = t_ns // dt_ns
    t = k * dt_s if t_ns - k * dt_ns == 0 else t_ns / 1e9  # on the grid: t = k dt exactly as the simulator
    src, late = sample_delayed(vals, ticks, st[NEWEST], (t - delay_s) / dt_s, out)
    if src == NO_SAMPLE:
        st[LATE] += 1
        return math.nan, True
    if late:
        st[LATE] += 1
    realized = t - src * dt_s
    if realized < delay_s - dt_s and t > delay_s:
        st[EARLY] += 1  # the ring does not reach back to t - T yet (just (re)joined): a newer value
    return realized, late


def _field(index: int, doc: str):
    def get(self):
        return int(self.st[index])

    def set_(self, v):
        self.st[index] = v
    return property(get, set_, doc=doc)


def _time_field(index: int, doc: str):
    def get(self):
        v = int(self.st[index])
        return None if v == NEVER else v

    def set_(self, v):
        self.st[index] = NEVER if v is None else v
    return property(get, set_, doc=doc)


class PeerInbox:
    """One sender's ring (see the module docstring). Its state is arrays (``vals``, ``ticks``, ``seqs`` and
    the scalars in ``st``), its own or one row of a ``new_store`` shared with compiled code."""

    def __init__(self, sender_id: int, dim: int, has_rf: bool, dt_ns: int, ring_ticks: int, *, store=None):
        if ring_ticks < 2:
            raise ValueError("ring_ticks must be >= 2")
        self.sender_id = int(sender_id)
        self.dim = int(dim)
        self.width = (3 if has_rf else 2) * self.dim
        self.dt_ns = int(dt_ns)
        self._dt_s = self.dt_ns / 1e9  # == the config's dt (both correctly rounded)
        self.ring_ticks = int(ring_ticks)
        arrays, row = (new_store(1, self.ring_ticks, self.width), 0) if store is None else store
        vals, ticks, seqs, st = arrays
        if vals.shape[1:] != (self.ring_ticks, self.width):
            raise ValueError(f"store rows {vals.shape[1:]} != ({self.ring_ticks}, {self.width})")
        self.vals, self.ticks, self.seqs, self.st = vals[row], ticks[row], seqs[row], st[row]

    newest = _field(NEWEST, "newest sender tick held (-1: none)")
    received = _field(RECEIVED, "samples stored")
    duplicates = _field(DUPLICATES, "a tick already held (the later datagram wins)")
    out_of_order = _field(OUT_OF_ORDER, "a tick older than the newest")
    too_old = _field(TOO_OLD, "older than the ring: dropped")
    late = _field(LATE, "sample calls flagged late")
    early = _field(EARLY, "sample calls whose value is newer than t - T (the ring does not reach back yet)")
    restarts = _field(RESTARTS, "new sessions of the sender")
    lost = _field(LOST, "missing sequence numbers of the current session")
    last_recv_ns = _time_field(LAST_RECV_NS, "receipt of the last sample (None: none yet)")
    last_msg_ns = _time_field(LAST_MSG_NS, "receipt of the last message of any kind (None: none yet)")

    @property
    def session(self) -> int | None:
        """The sender's current session (uint64), None before its first sample."""
        return int(self.st[SESSION]) & _U64 if self.st[HAS_SESSION] else None

    @classmethod
    def for_delay(cls, sender_id: int, dim: int, has_rf: bool, dt_ns: int, max_delay_s: float,
                  margin_s: float = 0.1, *, store=None) -> "PeerInbox":
        return cls(sender_id, dim, has_rf, dt_ns, ring_ticks_for(max_delay_s, dt_ns, margin_s), store=store)

    def covers(self, delay_s: float) -> bool:
        """Whether the ring holds samples as old as ``delay_s`` (plus one tick to interpolate)."""
        return delay_s * 1e9 / self.dt_ns + 2 <= self.ring_ticks

    # -- intake
    def seen(self, msg, recv_ns: int) -> None:
        """A non-sample message of this sender (HELLO, PING, ...): liveness of the link, seq accounting."""
        inbox_seen(self.st, session_bits(msg.session), msg.seq, recv_ns)

    def put(self, s, recv_ns: int) -> bool:
        """Store a decoded sample; False if it was too old for the ring."""
        return inbox_put(self.vals, self.ticks, self.seqs, self.st, session_bits(s.session), s.seq, s.tick,
                         recv_ns, s.vals)

    # -- read through the delay
    def sample(self, t_ns: int, delay_s: float, out: np.ndarray) -> tuple[float, bool]:
        """Fill ``out[:width]`` with the value at sender time ``t - delay``.

        Returns ``(realized_delay_s, late)``: ``t`` minus the sender time the value stands for, and
        whether the network had not delivered that sample yet. With nothing usable held, ``out`` is
        left as is and ``(nan, True)`` is returned.
        """
        return inbox_sample(self.vals, self.ticks, self.st, t_ns, self.dt_ns, self._dt_s, delay_s, out)

    def alive(self, now_ns: int, timeout_ns: int) -> bool:
        """A sample arrived within ``timeout_ns`` of ``now_ns`` (same clock as the ``recv_ns`` given)."""
        last = int(self.st[LAST_RECV_NS])
        return last != NEVER and now_ns - last <= timeout_ns

    def forget(self, session: int | None = None) -> None:
        """The sender left (BYE): drop its samples and count it not alive until it sends again.

        With ``session`` given, only a BYE of the current session counts (a BYE of another session,
        e.g. replayed from an earlier run, is ignored). Counters are kept.
        """
        if not self.st[HAS_SESSION] or (session is not None and session_bits(session) != self.st[SESSION]):
            return
        self.ticks.fill(-1)
        self.seqs.fill(-1)
        self.st[NEWEST] = -1
        self.st[LAST_RECV_NS] = NEVER
