"""The compiled drain (runtime.drain over net.fastsock) against the Python path, on real loopback sockets."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from elsync_rt.net.peers import PeerInbox, new_store
from elsync_rt.net.wire import SAMPLE, Codec
from elsync_rt.runtime.drain import DONE, FALLBACK_ROW, JUNK_ROWS, FastDrain

KEY = b"k" * 32
DT = 1_000_000
DIM = 2


class _Counters:
    received = rejected = 0


class _Ep:
    received = kernel_dropped = 0


def _receiver(addresses, self_id, senders, epoch):
    codec = Codec(KEY, DIM, False, {j: addresses[j] for j in addresses if j != self_id}, self_id=self_id,
                  epoch=epoch, dt_ns=DT)
    codec.guard.bind(senders)
    store = new_store(len(senders), 64, 2 * DIM)
    inbox = {j: PeerInbox(j, DIM, False, DT, 64, store=(store, r)) for r, j in enumerate(senders)}
    return codec, store, inbox


def _python_take(codec, inbox, counters, data, addr, recv_ns, now):
    """Agent._take: the Python path, the specification."""
    msg, _ = codec.decode(data, addr, now)
    if msg is None:
        counters.rejected += 1
        return
    if msg.kind == SAMPLE:
        ib = inbox.get(msg.sender)
        if ib is None:
            counters.rejected += 1
            codec.rejected["not_an_in_neighbour"] += 1
            return
        ib.put(msg, recv_ns)
        counters.received += 1


def _traffic(rng, codecs, epoch):
    """Datagrams as the network brings them: samples (in order, reordered, replayed), control messages, a
    restarted sender, junk, forged tags, a sample from a non-neighbour, oversized ones."""
    out = []
    tick = {j: 0 for j in codecs}
    sent = []
    for _ in range(400):
        j = int(rng.choice(list(codecs)))
        c = codecs[j]
        r = rng.random()
        if r < 0.55:
            tick[j] += 1
            d = c.encode_sample(1, tick[j], rng.standard_normal(DIM), rng.standard_normal(DIM))
            sent.append(d)
        elif r < 0.62 and sent:
            d = sent[int(rng.integers(0, len(sent)))]  # a replay
        elif r < 0.68:
            d = c.encode_ping(1, int(rng.integers(0, 10**9)))
        elif r < 0.72:
            d = c.encode_hello(1, True, tick[j])
        elif r < 0.74:  # the sender restarts: a new session
            codecs[j] = c = Codec(KEY, DIM, False, {1: ("127.0.0.1", 1)}, self_id=j, epoch=epoch, dt_ns=DT)
            tick[j] += 1
            d = c.encode_sample(1, tick[j], rng.standard_normal(DIM), rng.standard_normal(DIM))
        elif r < 0.80:
            d = bytes(rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8))
        elif r < 0.86:
            good = bytearray(c.encode_sample(1, tick[j], np.ones(DIM), np.ones(DIM)))
            good[-1] ^= 0x55  # a forged tag
            d = bytes(good)
        elif r < 0.88:
            d = b"\x9b" + bytes(700)  # oversized
        else:
            tick[j] += 1
            d = c.encode_sample(1, tick[j] - int(rng.integers(0, 5)), np.full(DIM, np.nan), np.ones(DIM))
        out.append((j, d))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compiled_drain_equals_the_python_path(seed):
    rng = np.random.default_rng(seed)
    socks = {j: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for j in (1, 2, 3, 4)}
    for s in socks.values():
        s.bind(("127.0.0.1", 0))
    rx = socks[1]
    rx.setblocking(False)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    addresses = {j: s.getsockname() for j, s in socks.items()}
    epoch = 2**63 + 5
    # agent 1 listens to 2 and 3 (in-neighbours); 4 only talks control with it
    fast_codec, store, fast_inbox = _receiver(addresses, 1, [2, 3], epoch)
    ref_codec, _, ref_inbox = _receiver(addresses, 1, [2, 3], epoch)
    fast = FastDrain(fast_codec, KEY, [2, 3], store, 16, rx.fileno())
    senders = {j: Codec(KEY, DIM, False, {1: addresses[1]}, self_id=j, epoch=epoch, dt_ns=DT) for j in (2, 3, 4)}
    traffic = _traffic(rng, senders, epoch)
    fc, rc, ep = _Counters(), _Counters(), _Ep()
    now = 50 * DT
    fell_back = junk = 0
    for batch in np.array_split(np.arange(len(traffic)), 20):
        for i in batch:
            j, d = traffic[i]
            socks[j].sendto(d, addresses[1])
        time.sleep(0.005)
        code = fast.tick(now, 64, 10**9)
        while code != DONE:
            for data, addr, recv_ns in fast.junk_rows():
                _python_take(fast_codec, fast_inbox, fc, data, addr, recv_ns, now)
                junk += 1
            if code == FALLBACK_ROW:
                data, addr, recv_ns = fast.fallback()
                _python_take(fast_codec, fast_inbox, fc, data, addr, recv_ns, now)
                fell_back += 1
            code = fast.tick(now, 64, 10**9, resume=True)
        fast.settle(fc, ep)
    # the reference: the same datagrams, in the same order, through the Python path alone
    for j, d in traffic:
        _python_take(ref_codec, ref_inbox, rc, d, addresses[j], 0, now)
    assert ep.received == len(traffic)
    assert (fc.received, fc.rejected) == (rc.received, rc.rejected)
    assert fast_codec.accepted == ref_codec.accepted
    assert dict(fast_codec.rejected) == dict(ref_codec.rejected)
    for j in (2, 3):
        f, r = fast_inbox[j], ref_inbox[j]
        assert np.array_equal(f.vals, r.vals) and np.array_equal(f.ticks, r.ticks) and np.array_equal(f.seqs, r.seqs)
        assert (f.newest, f.session, f.received, f.duplicates, f.out_of_order, f.restarts, f.lost) == \
            (r.newest, r.session, r.received, r.duplicates, r.out_of_order, r.restarts, r.lost)
        assert fast_codec.guard.current(j) == ref_codec.guard.current(j)
    assert fc.received > 100 and fc.rejected > 50 and fell_back > 20 and junk > 10  # every path was taken
    for s in socks.values():
        s.close()


def test_the_budget_defers_and_leaves_the_rest_in_the_socket():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    addresses = {1: rx.getsockname(), 2: tx.getsockname()}
    codec, store, inbox = _receiver(addresses, 1, [2], 7)
    fast = FastDrain(codec, KEY, [2], store, 16, rx.fileno())
    for _ in range(100):
        tx.sendto(b"junk", addresses[1])
    time.sleep(0.01)
    c, ep = _Counters(), _Ep()
    code = fast.tick(0, 40, 10**9)  # at most 40 a tick
    while code != DONE:  # junk without a tag trailer: its reason comes from the Python path, a slice at a time
        assert code == JUNK_ROWS
        for data, addr, recv_ns in fast.junk_rows():
            _python_take(codec, inbox, c, data, addr, recv_ns, 0)
        code = fast.tick(0, 40, 10**9, resume=True)
    fast.settle(c, ep)
    assert fast.deferred and ep.received == 40 and c.rejected == 40
    code = fast.tick(0, 1000, 10**9)
    while code != DONE:
        assert code == JUNK_ROWS
        for data, addr, recv_ns in fast.junk_rows():
            _python_take(codec, inbox, c, data, addr, recv_ns, 0)
        code = fast.tick(0, 1000, 10**9, resume=True)
    fast.settle(c, ep)
    assert not fast.deferred and ep.received == 100 and c.rejected == 100
    rx.close()
    tx.close()
