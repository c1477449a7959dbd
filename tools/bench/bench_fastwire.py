"""Measure ``elsync_rt.net.fastwire``: ns per tag, per encode, per decode in a compiled loop, against Python.

    PYTHONPATH=. python tools/bench/bench_fastwire.py [--n 100000] [--dim 2] [--rf] [--repeat 5]

Each compiled number is the best of ``--repeat`` loops of ``--n`` calls inside one numba function (so no
Python call per datagram, as in the compiled tick); each Python number the best of ``--repeat`` loops of
``--n`` calls of ``Codec.encode_sample`` / ``Codec.decode`` / ``Hmac.tag``. Tags are measured on a
59-byte and a 71-byte message (bodies of a 2-dim sample without rf: small session and epoch, or
both >= 2**63 as random uint64s are half the time) with both
implementations: libcrypto through ``ExternalFunction`` (``tag_into``, the one the kernels use) and the
SHA-256 compression written in numba (``tag_into_numba``).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit

from elsync_rt.net import fastwire as fw
from elsync_rt.net.auth import Hmac
from elsync_rt.net.wire import Codec

KEY = b"0123456789abcdef-deployment-key"
A1 = ("127.0.0.1", 9001)
A2 = ("127.0.0.1", 9002)
EPOCH = (1 << 63) + 0x5EED  # a run epoch >= 2**63: the uint64 path
DT = 1_000_000


@njit  # not cached: numba would not notice an edit of fastwire.py (outside the package's cache locator)
def _loop_tag(mac, data, n, out, reps):
    s = 0
    for r in range(reps):
        data[0] = r & 0xFF  # a different message each time
        fw.tag_into(mac, data, n, out)
        s += out[0]
    return s


@njit  # not cached: numba would not notice an edit of fastwire.py (outside the package's cache locator)
def _loop_tag_numba(st, data, n, out, reps):
    s = 0
    for r in range(reps):
        data[0] = r & 0xFF
        fw.tag_into_numba(st, data, n, out)
        s += out[0]
    return s


@njit  # not cached: numba would not notice an edit of fastwire.py (outside the package's cache locator)
def _loop_encode(mac, buf, self_id, dest, session, epoch, vals, dim, n_blobs, dt_ns, reps):
    s = 0
    for r in range(reps):
        vals[0] = r * 1e-3
        s += fw.encode_sample_into(mac, buf, self_id, dest, session, r, epoch, r * dt_ns, vals, dim, n_blobs)
    return s


@njit  # not cached: numba would not notice an edit of fastwire.py (outside the package's cache locator)
def _loop_decode(mac, data, n, self_id, senders, sender_addr, src_index, dim, n_blobs, max_datagram, dt_ns,
                 max_abs, past_ns, future_ns, epoch, now_ns, hdr, vals, reps):
    s = 0
    for _ in range(reps):
        s += fw.decode_sample(mac, data, n, self_id, senders, sender_addr, True, src_index, dim, n_blobs,
                              max_datagram, dt_ns, max_abs, past_ns, future_ns, True, epoch, True, now_ns,
                              hdr, vals)
    return s


def best_ns(fn, n, repeat):
    """Best per-call ns of ``fn()`` (which runs n calls) over ``repeat`` runs."""
    fn()  # compile / warm up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter_ns()
        fn()
        best = min(best, (time.perf_counter_ns() - t) / n)
    return best


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--rf", action="store_true")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    n, dim, rep = a.n, a.dim, a.repeat
    n_blobs = 3 if a.rf else 2

    mac = fw.mac_state(KEY)
    st = fw.mac_state_numba(KEY)
    out = np.zeros(16, np.uint8)
    rows = []
    for length in (59, 71):
        data = np.frombuffer(bytes(range(length)), np.uint8).copy()
        rows.append((f"tag {length} B, libcrypto (tag_into)",
                     best_ns(lambda: _loop_tag(mac, data, length, out, n), n, rep)))
        rows.append((f"tag {length} B, numba SHA-256 (tag_into_numba)",
                     best_ns(lambda: _loop_tag_numba(st, data, length, out, n), n, rep)))
        h = Hmac(KEY)
        body = bytes(data)
        rows.append((f"tag {length} B, Python Hmac.tag (hashlib)",
                     best_ns(lambda: [h.tag(body) for _ in range(n)], n, rep)))

    tx = Codec(KEY, dim, a.rf, {2: A2}, self_id=1, epoch=EPOCH)
    vals = np.linspace(-1.0, 1.0, n_blobs * dim)
    buf = np.zeros(tx.sample_size(), np.uint8)
    sess, ep = fw.as_i64(tx.session), fw.as_i64(EPOCH)
    rows.append(("encode, compiled (encode_sample_into)",
                 best_ns(lambda: _loop_encode(mac, buf, 1, 2, sess, ep, vals, dim, n_blobs, DT, n), n, rep)))
    e, ef, rf = vals[:dim].copy(), vals[dim:2 * dim].copy(), (vals[2 * dim:].copy() if a.rf else None)
    rows.append(("encode, Python Codec.encode_sample",
                 best_ns(lambda: [tx.encode_sample(2, k, e, ef, rf) for k in range(n)], n, rep)))

    rx = Codec(KEY, dim, a.rf, {1: A1, 3: ("127.0.0.1", 9003)}, self_id=2, epoch=EPOCH)
    senders, sender_addr, addr_index = fw.sender_tables(rx)
    src = addr_index[A1]
    good = tx.encode_sample(2, 5, e, ef, rf)
    bad = good[:-1] + bytes([good[-1] ^ 1])
    hdr = np.zeros(6, np.int64)
    out_vals = np.zeros(n_blobs * dim)
    for name, d, want in (("valid", good, fw.FAST_OK), ("wrong tag", bad, fw.reason_code("bad tag"))):
        arr = np.frombuffer(bytearray(d), np.uint8)

        def run(arr=arr):
            return _loop_decode(mac, arr, len(d), rx.self_id, senders, sender_addr, src, dim, n_blobs,
                                rx.max_datagram, DT, rx.max_abs, rx.past_ns, rx.future_ns, ep, 5 * DT, hdr,
                                out_vals, n)
        assert run() == want * n, name
        rows.append((f"decode {name}, compiled (decode_sample)", best_ns(run, n, rep)))
    # Python: distinct seqs so the ReplayGuard accepts every one (as in a live stream)
    stream = [tx.encode_sample(2, 5, e, ef, rf) for _ in range(n)]

    def py_decode_valid():
        r = Codec(KEY, dim, a.rf, {1: A1, 3: ("127.0.0.1", 9003)}, self_id=2, epoch=EPOCH)
        dec = r.decode
        for d in stream:
            dec(d, A1, 5 * DT)
        assert r.accepted == n
    rows.append(("decode valid, Python Codec.decode (incl. guard)", best_ns(py_decode_valid, n, rep)))
    rows.append(("decode wrong tag, Python Codec.decode",
                 best_ns(lambda: [rx.decode(bad, A1, 5 * DT) for _ in range(n)], n, rep)))

    print(f"dim {dim}, {'with' if a.rf else 'without'} rf, sample {len(good)} B; best of {rep} x {n} calls")
    for name, ns in rows:
        print(f"  {name:52s} {ns:8.0f} ns")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
