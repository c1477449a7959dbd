"""The compiled fault injector (``net.fastinject``) over real UDP sockets on 127.0.0.1.

The reference for the rule is ``FaultInjector`` below (the agents' Python injector before the loop was
compiled, kept here as the rule's statement), driven by a Python port of the compiled
generator (xorshift64* seeded by splitmix64): for the same seed both must make the same decisions in the same
order of draws, so each destination must receive exactly the datagrams ``FaultInjector.send`` would send.
"""
from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from elsync_rt.net import fastinject
from elsync_rt.net.fastinject import injector_counts, new_injector, no_injector, send_injected
from elsync_rt.net.fastsock import send_rows, sockaddr


class FaultInjector:
    """The rule, in Python: loss, then a hold-back per destination (reordering: sent right after the next
    one to the same destination), then a duplicate, with one ``random()`` draw per decision."""

    def __init__(self, loss: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0, seed: int = 0):
        import random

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


M64 = (1 << 64) - 1
ROW_BYTES = 32
NEAR_ONE = 0.999999


class PortedRandom:
    """The compiled generator in Python ints: ``random.Random``'s ``random()`` for ``FaultInjector``."""

    def __init__(self, seed: int):
        self.x = fastinject._seed_state(seed)

    def random(self) -> float:
        x = self.x
        x ^= x >> 12
        x ^= (x << 25) & M64
        x ^= x >> 27
        self.x = x
        return (((x * 0x2545F4914F6CDD1D) & M64) >> 11) / 2.0 ** 53


@pytest.fixture
def receivers():
    """``make(k)``: ``k`` nonblocking UDP sockets on 127.0.0.1 (port 0, a large receive buffer), and the
    ``sockaddr`` rows of their addresses."""
    socks = []

    def make(k):
        new = []
        for _ in range(k):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # the kernel caps it at rmem_max
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            new.append(s)
        socks.extend(new)
        return new, np.stack([sockaddr(*s.getsockname()) for s in new])

    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    socks.append(sender)
    make.fd = sender.fileno()
    yield make
    for s in socks:
        s.close()


def drain(sock) -> list[bytes]:
    got = []
    while True:
        try:
            got.append(sock.recv(65536))
        except BlockingIOError:
            return got


def rows_for(n_calls: int, n_dest: int):
    """Call ``k``'s row ``i``: the bytes ``seq k (4) | dest i (1) | k % 7 filler bytes`` (lengths vary)."""
    tx = np.zeros((n_calls, n_dest, ROW_BYTES), dtype=np.uint8)
    tx_len = np.zeros((n_calls, n_dest), dtype=np.int64)
    for k in range(n_calls):
        for i in range(n_dest):
            length = 5 + k % 7
            tx[k, i, :4] = np.frombuffer(k.to_bytes(4, "little"), np.uint8)
            tx[k, i, 4] = i
            tx[k, i, 5:length] = 0xA0 + i
            tx_len[k, i] = length
    return tx, tx_len


def payload(tx, tx_len, k, i) -> bytes:
    return tx[k, i, :tx_len[k, i]].tobytes()


def run(fd, socks, addrs, inj, tx, tx_len, send=None, drain_every=16):
    """Every call's rows through ``send_injected`` (or ``send(fd, tx, tx_len, addrs, n, results)``):
    (the returns, the results per call, the datagrams each receiver got, in order)."""
    n_calls, n = tx_len.shape
    returns, results = np.zeros(n_calls, np.int64), np.zeros((n_calls, n), np.int64)
    got = [[] for _ in socks]
    for k in range(n_calls):
        if send is None:
            returns[k] = send_injected(fd, tx[k], tx_len[k], addrs, n, results[k], inj)
        else:
            returns[k] = send(fd, tx[k], tx_len[k], addrs, n, results[k])
        if k % drain_every == drain_every - 1:  # drain as we go: the receive buffers never fill
            for g, s in zip(got, socks):
                g.extend(drain(s))
    for g, s in zip(got, socks):
        g.extend(drain(s))
    return returns, results, got


def reference(loss, duplicate, reorder, seed, tx, tx_len):
    """What ``FaultInjector.send`` sends for these rows with the compiled generator: (the datagrams per
    destination, in order, its returns summed per call, its counts)."""
    ref = FaultInjector(loss, duplicate, reorder, seed)
    ref.rng = PortedRandom(seed)
    n_calls, n = tx_len.shape
    out = [[] for _ in range(n)]

    def send(data, addr):
        out[addr].append(data)
        return True

    returns = [sum(ref.send(send, payload(tx, tx_len, k, i), i) for i in range(n)) for k in range(n_calls)]
    return out, np.array(returns), ref.counts()


def test_no_injector_is_send_rows(receivers):
    socks, addrs = receivers(3)
    tx, tx_len = rows_for(40, 3)
    inj = no_injector(3, ROW_BYTES)
    state = inj.rng.copy()
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    ret_rows, res_rows, got_rows = run(receivers.fd, socks, addrs, None, tx, tx_len, send=send_rows)
    for i in range(3):  # every row once, in order, and exactly what send_rows delivers
        assert got[i] == [payload(tx, tx_len, k, i) for k in range(40)]
        assert got_rows[i] == got[i]
    assert (res == 1).all() and (ret == 3).all()
    assert (res == res_rows).all() and (ret == ret_rows).all()
    assert (inj.rng == state).all(), "the fast path drew a number"
    assert injector_counts(inj) == {"dropped": 0, "duplicated": 0, "reordered": 0}
    # a refused send (a bad descriptor) is reported as send_rows reports it, with or without faults
    bad_res, bad_rows_res = np.ones(3, np.int64), np.ones(3, np.int64)
    assert send_injected(-1, tx[0], tx_len[0], addrs, 3, bad_res, inj) == send_rows(-1, tx[0], tx_len[0], addrs, 3,
                                                                                      bad_rows_res) == 0
    assert (bad_res == 0).all() and (bad_rows_res == 0).all()
    dup = new_injector(0.0, NEAR_ONE, 0.0, 1, 3, ROW_BYTES)
    assert send_injected(-1, tx[0], tx_len[0], addrs, 3, bad_res, dup) == 0 and (bad_res == 0).all()


def test_zero_probabilities_draw_nothing(receivers):
    socks, addrs = receivers(1)
    tx, tx_len = rows_for(10, 1)
    inj = new_injector(0.0, 0.0, 0.0, 12345, 1, ROW_BYTES)
    state = inj.rng.copy()
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    assert (inj.rng == state).all() and got[0] == [payload(tx, tx_len, k, 0) for k in range(10)]


def test_loss_one_sends_nothing(receivers):
    socks, addrs = receivers(2)
    tx, tx_len = rows_for(50, 2)
    inj = new_injector(1.0, NEAR_ONE, NEAR_ONE, 7, 2, ROW_BYTES)
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    assert (ret == 0).all() and (res == 0).all()
    assert injector_counts(inj) == {"dropped": 100, "duplicated": 0, "reordered": 0}
    assert (inj.held_len == 0).all()
    # nothing was on its way: a sentinel sent now is the first datagram each receiver sees
    sentinel = np.full((2, ROW_BYTES), 0xEE, np.uint8)
    assert send_rows(receivers.fd, sentinel, np.array([3, 3]), addrs, 2, np.zeros(2, np.int64)) == 2
    assert got == [[], []] and [drain(s) for s in socks] == [[b"\xee" * 3]] * 2


def test_duplicate_sends_each_row_twice(receivers):
    socks, addrs = receivers(2)
    tx, tx_len = rows_for(100, 2)
    inj = new_injector(0.0, NEAR_ONE, 0.0, 3, 2, ROW_BYTES)
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    for i in range(2):
        assert got[i] == [p for k in range(100) for p in [payload(tx, tx_len, k, i)] * 2]
    assert (ret == 4).all() and (res == 1).all()
    assert injector_counts(inj) == {"dropped": 0, "duplicated": 200, "reordered": 0}


def test_reorder_sends_the_held_row_after_the_next(receivers):
    socks, addrs = receivers(2)
    tx, tx_len = rows_for(20, 2)
    inj = new_injector(0.0, 0.0, NEAR_ONE, 5, 2, ROW_BYTES)
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    for i in range(2):  # 0 held, 1 then 0, 2 held, 3 then 2, ...
        assert got[i] == [payload(tx, tx_len, k ^ 1, i) for k in range(20)]
    assert (ret[0::2] == 0).all() and (ret[1::2] == 4).all()
    assert (res[0::2] == 0).all() and (res[1::2] == 1).all()
    assert injector_counts(inj) == {"dropped": 0, "duplicated": 0, "reordered": 20}
    assert (inj.held_len == 0).all()


def test_a_row_that_cannot_be_held_is_sent(receivers):
    """Longer than row_bytes, or empty (length 0 means none held): sent on time, not counted as reordered."""
    socks, addrs = receivers(3)
    inj = new_injector(0.0, 0.0, NEAR_ONE, 9, 3, 8)
    tx = np.arange(3 * ROW_BYTES, dtype=np.uint8).reshape(3, ROW_BYTES)
    tx_len = np.array([8, 9, 0])
    res = np.zeros(3, np.int64)
    assert send_injected(receivers.fd, tx, tx_len, addrs, 3, res, inj) == 2
    assert list(res) == [0, 1, 1] and list(inj.held_len) == [8, 0, 0]
    assert (inj.held[0] == tx[0, :8]).all()
    assert [drain(s) for s in socks] == [[], [tx[1, :9].tobytes()], [b""]]
    assert injector_counts(inj)["reordered"] == 1
    # the held row is released even after the probabilities go to 0 (nothing is held forever)
    inj.probs[:] = 0.0
    tx2 = np.full((3, ROW_BYTES), 0x55, np.uint8)
    assert send_injected(receivers.fd, tx2, np.array([2, 2, 2]), addrs, 3, res, inj) == 4
    assert [drain(s) for s in socks] == [[b"UU", tx[0, :8].tobytes()], [b"UU"], [b"UU"]]
    assert (inj.held_len == 0).all()


def test_a_refused_send_still_releases_the_held_row(receivers):
    """As FaultInjector pops the held datagram before sending it: a send the socket refuses loses it."""
    socks, addrs = receivers(1)
    inj = new_injector(0.0, 0.0, NEAR_ONE, 11, 1, ROW_BYTES)
    tx, tx_len, res = np.full((1, ROW_BYTES), 7, np.uint8), np.array([4]), np.zeros(1, np.int64)
    assert send_injected(receivers.fd, tx, tx_len, addrs, 1, res, inj) == 0 and inj.held_len[0] == 4
    assert send_injected(-1, tx, tx_len, addrs, 1, res, inj) == 0 and res[0] == 0
    assert inj.held_len[0] == 0 and drain(socks[0]) == []


def test_rates_and_accounting_match_fault_injector(receivers):
    """20000 rows to two destinations at 10 % each: exactly FaultInjector's decisions with the same
    generator, the counts within 5 sigma of the expected, and every row accounted for."""
    p, seed, n_calls = 0.1, 2024, 10000
    socks, addrs = receivers(2)
    tx, tx_len = rows_for(n_calls, 2)
    inj = new_injector(p, p, p, seed, 2, ROW_BYTES)
    ret, res, got = run(receivers.fd, socks, addrs, inj, tx, tx_len)
    want, want_ret, want_counts = reference(p, p, p, seed, tx, tx_len)
    assert got == want
    assert (ret == want_ret).all()
    counts = injector_counts(inj)
    assert counts == want_counts

    rows = 2 * n_calls
    still_held = int((inj.held_len > 0).sum())
    on_time = int(res.sum())
    assert on_time == rows - counts["dropped"] - counts["reordered"]  # every row: dropped, held, or sent
    sent = int(ret.sum())
    assert sent == on_time + counts["duplicated"] + counts["reordered"] - still_held == sum(map(len, got))

    # per destination a two-state chain: from "none held" a row is held w.p. (1-p) p, from "held" the next
    # row releases it w.p. 1-p, so a row finds one held w.p. h = p / (1+p); it is sent on time (then maybe
    # duplicated) w.p. (1-p) - (1-h)(1-p) p
    h = p / (1 + p)
    expect = {"dropped": p, "reordered": (1 - h) * (1 - p) * p, "duplicated": (1 - p - (1 - h) * (1 - p) * p) * p}
    for name, q in expect.items():
        assert abs(counts[name] - rows * q) < 5 * math.sqrt(rows * q * (1 - q)), (name, counts[name], rows * q)


def test_same_seed_same_decisions(receivers):
    socks, addrs = receivers(2)
    tx, tx_len = rows_for(2000, 2)
    runs = [run(receivers.fd, socks, addrs, new_injector(0.2, 0.2, 0.2, s, 2, ROW_BYTES), tx, tx_len)
            for s in (42, 42, 43)]
    (ret_a, res_a, got_a), (ret_b, res_b, got_b), (ret_c, res_c, got_c) = runs
    assert (ret_a == ret_b).all() and (res_a == res_b).all() and got_a == got_b
    assert not (res_a == res_c).all() and got_a != got_c
    a, b = new_injector(0, 0, 0.5, 42, 1, 8), new_injector(0, 0, 0.5, 42, 1, 8)
    assert [fastinject._uniform(a.rng) for _ in range(5)] == [fastinject._uniform(b.rng) for _ in range(5)]


def test_generator_is_the_documented_one():
    # splitmix64's published first output for seed 1234567 (Vigna's reference), the seeding step
    assert fastinject._seed_state(1234567) == 6457827717110365317
    for seed in (0, 1, -1, 2 ** 64 - 1, 1234567):
        inj = new_injector(0, 0, 0, seed, 1, 1)
        assert inj.rng[0] != 0
        port = PortedRandom(seed)
        assert [fastinject._uniform(inj.rng) for _ in range(200)] == [port.random() for _ in range(200)]
    # pinned, so that a run's faults replay in every process and after any edit that keeps the generator
    inj = new_injector(0, 0, 0, 0, 1, 1)
    assert [fastinject._uniform(inj.rng) for _ in range(3)] == [0.4833481342839381, 0.8691389606829488,
                                                                  0.7022433404894405]


def test_generator_floats_are_uniform_in_unit_interval():
    inj = new_injector(0, 0, 0, 0, 1, 1)
    draws = np.array([fastinject._uniform(inj.rng) for _ in range(50000)])
    assert draws.min() >= 0.0 and draws.max() < 1.0
    hist, _ = np.histogram(draws, bins=20, range=(0.0, 1.0))
    expected = draws.size / 20
    assert (np.abs(hist - expected) < 5 * math.sqrt(expected * (1 - 1 / 20))).all(), hist
    assert abs(draws.mean() - 0.5) < 5 * math.sqrt(1 / 12 / draws.size)
