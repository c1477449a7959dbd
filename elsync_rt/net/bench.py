"""Cost of the network layer's per-tick operations (microseconds per call, best and median of batches).

    python -m elsync_rt.net.bench [--n 20000]

HMAC alone, encode + tag of a sample, decode + verify of a sample (and of a
forged one: what a flood costs), a PeerInbox put + delayed read, and a UDP
send + drain on loopback.
"""
from __future__ import annotations

import argparse
import hmac
import statistics
import time

import numpy as np

from .auth import Hmac
from .peers import PeerInbox
from .transport import UdpEndpoint
from .wire import Codec

KEY = b"benchmark-deployment-key-32bytes"
DT = 1_000_000


def _batches(fn, n: int, batches: int = 7) -> tuple[float, float]:
    """(best, median) microseconds per call of ``fn(i)`` for i in range(n), over ``batches`` runs."""
    per = []
    for b in range(batches):
        t0 = time.perf_counter_ns()
        for i in range(n):
            fn(b * n + i)
        per.append((time.perf_counter_ns() - t0) / n / 1e3)
    return min(per), statistics.median(per)


def run(n: int = 20000) -> list[tuple[str, float, float]]:
    rows = []
    mac = Hmac(KEY)
    body = bytes(range(90))
    rows.append(("HMAC-SHA256 tag alone (Hmac.tag, 90 B)", *_batches(lambda i: mac.tag(body), n)))
    rows.append(("  reference: hmac.digest (re-derives pads)", *_batches(
        lambda i: hmac.digest(KEY, body, "sha256"), n)))
    for dim, has_rf in ((2, False), (3, True)):
        tx = Codec(KEY, dim, has_rf, {2: ("127.0.0.1", 2)}, self_id=1, epoch=7)
        rx = Codec(KEY, dim, has_rf, {1: ("127.0.0.1", 1)}, self_id=2, epoch=7, replay_window=64)
        e, ef, rf = np.random.randn(dim), np.random.randn(dim), np.random.randn(dim) if has_rf else None
        tag = f"dim {dim}{' + rf' if has_rf else ''}"
        size = len(tx.encode_sample(2, 0, e, ef, rf))
        rows.append((f"encode_sample + tag, {tag} ({size} B)", *_batches(
            lambda i: tx.encode_sample(2, i, e, ef, rf), n)))
        datagrams = [tx.encode_sample(2, i, e, ef, rf) for i in range(7 * n)]
        src = ("127.0.0.1", 1)
        rows.append((f"decode + verify, {tag}", *_batches(
            lambda i: rx.decode(datagrams[i], src, i * DT), n)))
        assert rx.accepted == 7 * n, rx.rejected
        forged = bytearray(datagrams[0])
        forged[-1] ^= 1
        forged = bytes(forged)
        rows.append((f"decode of a bad-tag datagram, {tag}", *_batches(lambda i: rx.decode(forged, src), n)))
        inbox = PeerInbox.for_delay(1, dim, has_rf, DT, 0.1)
        out = np.zeros(inbox.width)
        msgs = [rx.decode(d, src)[0] for d in (tx.encode_sample(2, i, e, ef, rf) for i in range(7 * n))]

        def put_sample(i):
            inbox.put(msgs[i], i)
            inbox.sample(i * DT, 0.0105, out)
        rows.append((f"PeerInbox put + sample, {tag}", *_batches(put_sample, n)))
    a = UdpEndpoint(("127.0.0.1", 0))
    b = UdpEndpoint(("127.0.0.1", 0))
    try:
        d = Codec(KEY, 2, False, {}, self_id=1, epoch=7).encode_sample(2, 0, np.zeros(2), np.zeros(2))
        addr = b.address

        def send_drain(i):
            a.send(d, addr)
            if i % 16 == 15:
                b.drain(64)
        rows.append(("UDP send (+ drain every 16th), loopback", *_batches(send_drain, n)))
        b.drain(10_000)
    finally:
        a.close()
        b.close()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20000, help="calls per batch")
    args = p.parse_args(argv)
    rows = run(args.n)
    w = max(len(r[0]) for r in rows)
    print(f"{'operation':<{w}}  best us  median us")
    for name, best, med in rows:
        print(f"{name:<{w}}  {best:7.2f}  {med:9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
