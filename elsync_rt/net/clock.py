"""Clock offset of a peer from NTP-style exchanges, keeping the minimum-RTT sample of a sliding window.

A PING leaves at ``t1`` (our clock), reaches the peer at ``t2`` and its PONG
leaves at ``t3`` (peer's clock), and arrives at ``t4`` (ours). With
``theta = peer_clock - our_clock`` and one-way delays ``d1, d2 >= 0``::

    offset = ((t2 - t1) + (t3 - t4)) / 2 = theta + (d1 - d2) / 2
    rtt    = (t4 - t1) - (t3 - t2)       = d1 + d2

so every exchange bounds the true offset: ``|offset - theta| <= rtt / 2``,
whatever the asymmetry. The estimate is the offset of the exchange with the
smallest RTT among the last ``window`` accepted ones; its uncertainty is
that RTT / 2. Pure: no clock is read here.

    cs = ClockSync(window=64)
    cs.add(t1, t2, t3, t4)         # -> bool (False: inconsistent timestamps, RTT beyond max_rtt_ns)
    cs.offset_ns, cs.uncertainty_ns, cs.rtt_ns, cs.n
    cs.to_peer(t_ns), cs.to_local(t_ns)
"""
from __future__ import annotations

import collections


class ClockSync:
    def __init__(self, window: int = 64, max_rtt_ns: int = 100_000_000):
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self.max_rtt_ns = int(max_rtt_ns)
        self._samples: collections.deque[tuple[int, int, int]] = collections.deque(maxlen=window)  # (t4, off, rtt)
        self._best: tuple[int, int, int] | None = None
        self.rejected = 0

    def add(self, t1: int, t2: int, t3: int, t4: int) -> bool:
        """Feed one exchange (integer ns); False (and not kept) if it is inconsistent or too slow."""
        rtt = (t4 - t1) - (t3 - t2)
        if t4 < t1 or t3 < t2 or rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected += 1
            return False
        off = ((t2 - t1) + (t3 - t4)) // 2
        dropped = self._samples[0] if len(self._samples) == self.window else None
        s = (t4, off, rtt)
        self._samples.append(s)
        if self._best is None or rtt <= self._best[2]:
            self._best = s
        elif dropped is not None and dropped is self._best:
            self._best = min(self._samples, key=lambda x: (x[2], -x[0]))
        return True

    @property
    def n(self) -> int:
        """Exchanges in the window."""
        return len(self._samples)

    @property
    def ready(self) -> bool:
        return self._best is not None

    @property
    def offset_ns(self) -> int:
        """peer clock - our clock (0 before any exchange)."""
        return self._best[1] if self._best is not None else 0

    @property
    def rtt_ns(self) -> int | None:
        return self._best[2] if self._best is not None else None

    @property
    def uncertainty_ns(self) -> int | None:
        """Bound on |offset_ns - true offset| (min RTT / 2), None before any exchange."""
        return (self._best[2] + 1) // 2 if self._best is not None else None

    @property
    def best_time_ns(self) -> int | None:
        """Our clock when the best exchange completed (its age tells how much drift may have built up)."""
        return self._best[0] if self._best is not None else None

    def to_peer(self, t_local_ns: int) -> int:
        return t_local_ns + self.offset_ns

    def to_local(self, t_peer_ns: int) -> int:
        return t_peer_ns - self.offset_ns

    def reset(self) -> None:
        """Forget everything (the peer restarted: its clock may be another)."""
        self._samples.clear()
        self._best = None
