"""One ``sendmmsg`` for all out-neighbours' samples against one ``sendto`` each (what the tick does).

Usage::

    PYTHONPATH=. python tools/bench/bench_send.py [--dests 2] [--ticks 20000] [--rounds 7]

A tick's samples (``--dests`` rows of a sample's size, 123 bytes for ch3) go to as many receiving sockets on
127.0.0.1, from compiled code: ``fastsock.send_rows`` (a ``sendto`` per row, the tick's send) and
``fastsock.send_batch`` (one ``sendmmsg`` for the rows). Each round times ``--ticks`` ticks back to back per
way, the rounds alternating the two; the receivers are drained between rounds. Reported: the median per
tick over rounds, each way, and their ratio.
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import time

import numpy as np
from numba import njit

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from elsync_rt.net.fastsock import SendVector, now_ns, send_batch, send_rows, sockaddr  # noqa: E402


@njit
def by_sendto(fd, tx, tx_len, addrs, n, results, ticks, ts):
    t0 = now_ns(ts)
    for _ in range(ticks):
        send_rows(fd, tx, tx_len, addrs, n, results)
    return now_ns(ts) - t0


@njit
def by_sendmmsg(fd, mm, iov, tx_len, n, results, ticks, ts):
    t0 = now_ns(ts)
    for _ in range(ticks):
        send_batch(fd, mm, iov, tx_len, n, results)
    return now_ns(ts) - t0


def drain(socks) -> int:
    got = 0
    for s in socks:
        while True:
            try:
                s.recv(2048)
                got += 1
            except BlockingIOError:
                break
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dests", type=int, default=2)
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--bytes", type=int, default=123)
    a = ap.parse_args()
    rx = []
    for _ in range(a.dests):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        rx.append(s)
    tx_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    fd = tx_sock.fileno()
    tx = np.random.default_rng(1).integers(0, 255, size=(a.dests, a.bytes)).astype(np.uint8)
    tx_len = np.full(a.dests, a.bytes, dtype=np.int64)
    addrs = np.array([sockaddr(*s.getsockname()) for s in rx], dtype=np.uint8)
    vec = SendVector(tx, addrs)
    results = np.zeros(a.dests, dtype=np.int64)
    ts = np.zeros(2, dtype=np.int64)
    ways = {"sendto per row": lambda: by_sendto(fd, tx, tx_len, addrs, a.dests, results, a.ticks, ts),
            "one sendmmsg": lambda: by_sendmmsg(fd, vec.mm, vec.iov, tx_len, a.dests, results, a.ticks, ts)}
    by_sendto(fd, tx, tx_len, addrs, a.dests, results, 10, ts)
    by_sendmmsg(fd, vec.mm, vec.iov, tx_len, a.dests, results, 10, ts)
    drain(rx)
    per_tick = {w: [] for w in ways}
    lost = 0
    for _ in range(a.rounds):
        for w, run in ways.items():
            per_tick[w].append(run() / a.ticks / 1000.0)
            lost += a.ticks * a.dests - drain(rx)
    med = {w: float(np.median(v)) for w, v in per_tick.items()}
    print(f"{a.dests} destinations, {a.bytes} B each, {a.ticks} ticks x {a.rounds} rounds, "
          f"{time.strftime('%Y-%m-%d')} (datagrams not received: {lost})")
    for w, v in per_tick.items():
        print(f"  {w:15s} median {med[w]:6.2f} us/tick   rounds " + " ".join(f"{x:.2f}" for x in v))
    print(f"  sendmmsg / sendto: {med['one sendmmsg'] / med['sendto per row']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
