"""Network faults on purpose, for tests: loss, duplication and reordering of outgoing samples.

Configured with ``network.inject: {loss, duplicate, reorder, seed}`` (probabilities per datagram).
A reordered datagram is held back and sent right after the next one to the same destination.
The receiver must cope: duplicates are recognised by tick, late arrivals fill their slot,
lost ticks are bridged by the delay buffer (the last valid samples around the gap).
"""
from __future__ import annotations

import random


class FaultInjector:
    def __init__(self, loss: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0, seed: int = 0):
        self.loss, self.duplicate, self.reorder = float(loss), float(duplicate), float(reorder)
        self.rng = random.Random(seed)
        self.held: dict = {}
        self.dropped = self.duplicated = self.reordered = 0

    def send(self, send, data: bytes, addr) -> int:
        """Pass ``data`` to ``send(data, addr) -> bool`` with faults; returns how many datagrams went out."""
        r = self.rng.random
        if r() < self.loss:
            self.dropped += 1
            return 0
        if addr not in self.held and r() < self.reorder:
            self.held[addr] = data
            self.reordered += 1
            return 0
        n = int(send(data, addr))
        if r() < self.duplicate:
            self.duplicated += 1
            n += int(send(data, addr))
        late = self.held.pop(addr, None)
        if late is not None:
            n += int(send(late, addr))
        return n

    def counts(self) -> dict:
        return {"dropped": self.dropped, "duplicated": self.duplicated, "reordered": self.reordered}
