#!/usr/bin/env python3
"""Benchmark of the row hand-off to the log (elsync_rt.log.rows) against today's dict + encode + put.

    PYTHONPATH=. python tools/bench_log_rows.py            # 3 s of 1 kHz ticks per variant
    PYTHONPATH=. python tools/bench_log_rows.py --seconds 1

Producer side, in a 1 kHz loop (sleep to the deadline - 200 us, then spin; gc frozen and disabled), a
writer process reading the pipe, per tick one state (2 DOF + theta_hat[5] + b_hat[2]), one timing and
``--peers`` peer messages:

* ``dicts``: today's agent path -- build the dicts from the live arrays, ``encode`` each, ``put`` each,
  ``end_tick``;
* ``rows, numba fill``: an njit function (the future compiled tick's hand-off) writes the block
  (channel ids, log times, rows) by offsets, then ``put_rows`` once and ``end_tick``; also the part
  ``put_rows`` and ``end_tick`` alone, which is what stays in Python once the fill is inside the
  compiled tick's own call (the whole figure includes a separate njit call's dispatch, ~1-5 us here);
* ``rows, python fill``: the same block filled from Python with numpy slice assignments (what the row
  path costs a tick that stays in Python).

Writer side: ``_consume`` of a pipe's worth of frames into a McapLogWriter (zstd), per message, for
message frames (pre-encoded JSON) and rows frames (JSON encoded there); and ``RowLayout.encode`` alone.

Times are p50 / p99 / max in microseconds, measured with perf_counter_ns around the producer's work only.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from elsync_rt.log import McapLogWriter, encode  # noqa: E402
from elsync_rt.log import async_writer as aw  # noqa: E402
from elsync_rt.log.async_writer import AsyncLogWriter  # noqa: E402
from elsync_rt.log.reader import read_log  # noqa: E402
from elsync_rt.log.rows import peer_layout, register_row_topic, state_layout, timing_layout  # noqa: E402
from elsync_rt.log.schema import peer_topic, register_topic, state_topic, timing_topic  # noqa: E402

M, N_THETA, N_B = 2, 5, 2


def _live(rng):
    """The arrays a tick logs from (updated in place each tick, as the agent's buffers are)."""
    return dict(q=rng.standard_normal(M), e=rng.standard_normal(M) * 1e-2, ef=rng.standard_normal(M) * 1e-2,
                tau=rng.standard_normal(M), theta=rng.standard_normal(N_THETA), b=rng.standard_normal(N_B),
                pe=rng.standard_normal((4, M)), pef=rng.standard_normal((4, M)))


def _make_fill():
    import numba

    @numba.njit(cache=True, nogil=True)
    def fill(ch, tn, rows, off, cids, sv, pe, pef, sc):
        """The compiled tick's hand-off: state, the peers, timing into rows 0..n-1 by the layouts' offsets.

        cids: state, timing, peer channel ids; sv: q, e, ef, tau (m each), theta_hat, b_hat concatenated;
        sc: t, t_ns, delay_requested, delay_realized, late, in_sync, period, lateness, compute, overrun.
        off: state q, e, ef, tau, theta_hat, b_hat; peer e, ef, delay_requested, delay_realized, late,
        in_sync; timing period, lateness, compute, overrun (t is slot 0 of every layout)."""
        m = pe.shape[1]
        t, t_ns = sc[0], np.int64(sc[1])
        ch[0] = cids[0]
        tn[0] = t_ns
        r = rows[0]
        r[0] = t
        for j in range(4):
            r[off[j]:off[j] + m] = sv[j * m:(j + 1) * m]
        nt = off[5] - off[4]
        r[off[4]:off[5]] = sv[4 * m:4 * m + nt]
        r[off[5]:off[5] + sv.shape[0] - 4 * m - nt] = sv[4 * m + nt:]
        n = 1
        for s in range(cids.shape[0] - 2):
            ch[n] = cids[2 + s]
            tn[n] = t_ns
            r = rows[n]
            r[0] = t
            r[off[6]:off[6] + m] = pe[s]
            r[off[7]:off[7] + m] = pef[s]
            r[off[8]] = sc[2]
            r[off[9]] = sc[3]
            r[off[10]] = sc[4]
            r[off[11]] = sc[5]
            n += 1
        ch[n] = cids[1]
        tn[n] = t_ns
        r = rows[n]
        r[0] = t
        r[off[12]] = sc[6]
        r[off[13]] = sc[7]
        r[off[14]] = sc[8]
        r[off[15]] = sc[9]
        return n + 1

    return fill


def _pace(nxt):
    slack = nxt - time.perf_counter() - 200e-6
    if slack > 0:
        time.sleep(slack)
    while time.perf_counter() < nxt:
        pass


def run(mode, seconds, n_peers, tmp, fill=None):
    path = os.path.join(tmp, f"{mode.replace(' ', '_').replace(',', '')}.mcap")
    w = AsyncLogWriter(path)
    ls, lt, lp = state_layout(M, M, M, n_theta=N_THETA, n_b=N_B), timing_layout(), peer_layout(M)
    if mode == "dicts":
        cs, ct = register_topic(w, state_topic(1)), register_topic(w, timing_topic(1))
        cps = [register_topic(w, peer_topic(1, j + 2)) for j in range(n_peers)]
    else:
        cs, ct = register_row_topic(w, state_topic(1), ls), register_row_topic(w, timing_topic(1), lt)
        cps = [register_row_topic(w, peer_topic(1, j + 2), lp) for j in range(n_peers)]
    width = max(ls.width, lt.width, lp.width)
    ch = np.zeros(8, np.int64)
    tn = np.zeros(8, np.int64)
    rows = np.zeros((8, width))  # W = the widest layout: put_rows sends rows[:n] in one contiguous copy
    off = np.array([ls.offset(k) for k in ("q", "e", "ef", "tau", "theta_hat", "b_hat")]
                   + [lp.offset(k) for k in ("e", "ef", "delay_requested", "delay_realized", "late", "in_sync")]
                   + [lt.offset(k) for k in ("period", "lateness", "compute", "overrun")], np.int64)
    cids = np.array([cs, ct] + cps, np.int64)
    sc = np.zeros(10)
    v = _live(np.random.default_rng(1))
    q, e, ef, tau, th, b, pe, pef = v["q"], v["e"], v["ef"], v["tau"], v["theta"], v["b"], v["pe"], v["pef"]
    sv = np.concatenate([q, e, ef, tau, th, b])  # the compiled tick's state (it would own these arrays)
    if fill is not None:  # compile / load before the loop
        fill(ch, tn, rows, off, cids, sv, pe, pef, sc)
    so = ls.offsets
    po = lp.offsets
    to = lt.offsets
    n = int(seconds * 1000)
    total = np.zeros(n, np.int64)
    part = np.zeros(n, np.int64)
    ends = np.zeros(n, np.int64)
    clock = time.perf_counter_ns
    put, put_rows, end_tick = w.put, w.put_rows, w.end_tick
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        nxt = time.perf_counter() + 0.01
        for i in range(n):
            nxt += 1e-3
            _pace(nxt)
            q[0] += 1e-4  # the live buffers change every tick
            t = i * 1e-3
            t_ns = i * 1_000_000
            req, real, late, sync = 0.1 + 1e-5 * (i % 9), 0.1003, i % 7 == 0, True
            period, lateness, compute, overrun = 1e-3 + 1e-7 * (i % 5), 2e-6 * (i % 3), 1.4e-5, False
            if mode == "rows, numba fill":  # the compiled tick has these values at hand: not timed
                sv[0] = q[0]
                sc[:] = (t, t_ns, req, real, late, sync, period, lateness, compute, overrun)
            a = clock()
            if mode == "dicts":
                put(cs, t_ns, encode({"t": t, "q": q, "e": e, "ef": ef, "tau": tau, "theta_hat": th, "b_hat": b}))
                for s in range(n_peers):
                    put(cps[s], t_ns, encode({"t": t, "e": pe[s], "ef": pef[s], "delay_requested": req,
                                              "delay_realized": real, "late": late, "in_sync": sync}))
                timing = {"t": t, "period": period, "lateness": lateness, "compute": compute, "overrun": overrun}
                put(ct, t_ns, encode(timing))
                c = clock()
                c2 = c
                end_tick()
            elif mode == "rows, numba fill":
                k = fill(ch, tn, rows, off, cids, sv, pe, pef, sc)  # in the real tick: inside its one call
                c = clock()
                put_rows(ch, tn, rows, k)
                c2 = clock()
                end_tick()
            else:  # rows, python fill
                r = rows[0]
                ch[0] = cs
                tn[0] = t_ns
                r[0] = t
                r[so["q"]:so["q"] + M] = q
                r[so["e"]:so["e"] + M] = e
                r[so["ef"]:so["ef"] + M] = ef
                r[so["tau"]:so["tau"] + M] = tau
                r[so["theta_hat"]:so["theta_hat"] + N_THETA] = th
                r[so["b_hat"]:so["b_hat"] + N_B] = b
                for s in range(n_peers):
                    r = rows[1 + s]
                    ch[1 + s] = cps[s]
                    tn[1 + s] = t_ns
                    r[0] = t
                    r[po["e"]:po["e"] + M] = pe[s]
                    r[po["ef"]:po["ef"] + M] = pef[s]
                    r[po["delay_requested"]] = req
                    r[po["delay_realized"]] = real
                    r[po["late"]] = late
                    r[po["in_sync"]] = sync
                r = rows[1 + n_peers]
                ch[1 + n_peers] = ct
                tn[1 + n_peers] = t_ns
                r[0] = t
                r[to["period"]] = period
                r[to["lateness"]] = lateness
                r[to["compute"]] = compute
                r[to["overrun"]] = overrun
                c = clock()
                put_rows(ch, tn, rows, 2 + n_peers)
                c2 = clock()
                end_tick()
            d = clock()
            total[i] = d - a
            part[i] = (c2 - c) if mode != "dicts" else (c - a)
            ends[i] = d - c2
    finally:
        gc.enable()
        gc.unfreeze()
    assert w.close() == 0
    got = sum(len(td) for td in read_log(path).topics.values())
    assert w.dropped == 0 and w.rejected == 0 and got == n * (2 + n_peers), (w.dropped, w.rejected, got)
    return total / 1e3, part / 1e3, ends / 1e3


def writer_cost(n_ticks, n_peers, tmp):
    """us per message of the writer process's _consume: message frames vs rows frames (zstd MCAP)."""
    ls, lt, lp = state_layout(M, M, M, n_theta=N_THETA, n_b=N_B), timing_layout(), peer_layout(M)
    v = _live(np.random.default_rng(2))
    ctrl = bytearray()
    topics = [state_topic(1), timing_topic(1)] + [peer_topic(1, j + 2) for j in range(n_peers)]
    lays = [ls, lt] + [lp] * n_peers
    for cid, (tp, lay) in enumerate(zip(topics, lays), start=1):
        pl = encode([tp, 0, "json", {}])
        ctrl += aw._FHDR.pack(len(pl) + 1, aw.K_CHANNEL) + pl
        pl = encode([cid, lay.spec()])
        ctrl += aw._FHDR.pack(len(pl) + 1, aw.K_LAYOUT) + pl
    msgs_buf, rows_buf = bytearray(ctrl), bytearray(ctrl)
    width = max(x.width for x in lays)
    block = np.zeros((len(lays), width))
    for i in range(n_ticks):
        t, t_ns = i * 1e-3, i * 1_000_000
        dicts = [{"t": t, "q": v["q"] + i * 1e-6, "e": v["e"], "ef": v["ef"], "tau": v["tau"], "theta_hat": v["theta"],
                  "b_hat": v["b"]},
                 {"t": t, "period": 1e-3 + 1e-9 * i, "lateness": 2e-6, "compute": 1.4e-5, "overrun": False}]
        dicts += [{"t": t, "e": v["pe"][s], "ef": v["pef"][s], "delay_requested": 0.1, "delay_realized": 0.1003,
                   "late": False, "in_sync": True} for s in range(n_peers)]
        for cid, d in enumerate(dicts, start=1):
            data = encode(d)
            msgs_buf += aw._FMSG.pack(len(data) + 11, aw.K_MSG, cid, t_ns) + data
            lays[cid - 1].row(d, out=block[cid - 1, :lays[cid - 1].width])
        k = len(dicts)
        ids = np.concatenate([np.arange(1, k + 1), np.full(k, t_ns)]).astype("<i8").tobytes()
        body = aw._FROWS.pack(0, aw.K_ROWS, k, width)[4:] + ids + block.tobytes()
        rows_buf += aw._U32.pack(len(body)) + body
    n_msgs = n_ticks * len(lays)
    out = {}
    for name, buf in (("message frames", msgs_buf), ("rows frames", rows_buf)):
        path = os.path.join(tmp, f"w_{name[0]}.mcap")
        w = McapLogWriter(path, compression="zstd")
        b = bytearray(buf)
        t0 = time.perf_counter()
        p, _, _ = aw._consume(b, w, 0, {})
        w.close()
        dt = time.perf_counter() - t0
        assert p == len(buf)
        out[name] = (dt / n_msgs * 1e6, len(buf) / n_msgs)
    a = read_log(os.path.join(tmp, "w_m.mcap"))
    r = read_log(os.path.join(tmp, "w_r.mcap"))
    assert all(a[tp].raw == r[tp].raw for tp in topics)
    row = ls.row({"t": 0.1, "q": v["q"], "e": v["e"], "ef": v["ef"], "tau": v["tau"], "theta_hat": v["theta"],
                  "b_hat": v["b"]})
    n = 50_000
    t0 = time.perf_counter()
    for _ in range(n):
        ls.encode(row)
    out["RowLayout.encode (state row)"] = ((time.perf_counter() - t0) / n * 1e6, None)
    return out


def hot(n_peers, reps=20_000):
    """Tight-loop cost of the producer's calls (no sleep, no end_tick: the batch is reset): us per tick."""
    with tempfile.TemporaryDirectory() as tmp:
        w = AsyncLogWriter(os.path.join(tmp, "hot.mcap"))
        ls, lt, lp = state_layout(M, M, M, n_theta=N_THETA, n_b=N_B), timing_layout(), peer_layout(M)
        cs = register_row_topic(w, state_topic(1), ls)
        ct = register_row_topic(w, timing_topic(1), lt)
        cps = [register_row_topic(w, peer_topic(1, j + 2), lp) for j in range(n_peers)]
        v = _live(np.random.default_rng(1))
        q, e, ef, tau, th, b, pe, pef = v["q"], v["e"], v["ef"], v["tau"], v["theta"], v["b"], v["pe"], v["pef"]
        width = max(ls.width, lt.width, lp.width)
        ch = np.array([cs] + cps + [ct] + [0] * 4, np.int64)
        tn = np.zeros(len(ch), np.int64)
        rows = np.zeros((len(ch), width))
        k = 2 + n_peers
        put, put_rows = w.put, w.put_rows

        def dicts():
            for i in range(reps):
                t, t_ns = i * 1e-3, i * 1_000_000
                put(cs, t_ns, encode({"t": t, "q": q, "e": e, "ef": ef, "tau": tau, "theta_hat": th, "b_hat": b}))
                for s in range(n_peers):
                    put(cps[s], t_ns, encode({"t": t, "e": pe[s], "ef": pef[s], "delay_requested": 0.1,
                                              "delay_realized": 0.1003, "late": False, "in_sync": True}))
                put(ct, t_ns, encode({"t": t, "period": 1e-3, "lateness": 2e-6, "compute": 1.4e-5, "overrun": False}))
                w._pos = w._count = 0

        def block():
            for i in range(reps):
                put_rows(ch, tn, rows, k)
                w._pos = w._count = 0

        def loop():
            for i in range(reps):
                w._pos = w._count = 0

        out = {}
        for name, fn in (("dicts + encode + put", dicts), ("put_rows", block), ("(loop overhead)", loop)):
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                fn()
                best = min(best, time.perf_counter() - t0)
            out[name] = best / reps * 1e6
        w.close()
    return out


def pct(a):
    return f"{np.percentile(a, 50):6.2f} / {np.percentile(a, 99):6.2f} / {np.max(a):7.1f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="1 kHz ticks per variant, in seconds")
    ap.add_argument("--peers", type=int, default=1, help="peer messages per tick (in-links)")
    args = ap.parse_args(argv)
    import numba
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, numba {numba.__version__}, "
          f"cpus {os.cpu_count()}; {2 + args.peers} messages a tick")
    fill = _make_fill()
    print("\n## producer, tight loop (no sleep, no end_tick), us per tick, best of 3")
    for name, us in hot(args.peers).items():
        print(f"{name:22s} {us:6.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        print("\n## producer, paced 1 kHz loop, us per tick: p50 / p99 / max")
        for mode in ("dicts", "rows, numba fill", "rows, python fill"):
            total, part, ends = run(mode, args.seconds, args.peers, tmp, fill if "numba" in mode else None)
            what = "dicts+encode+put" if mode == "dicts" else "put_rows"
            print(f"{mode:18s} whole {pct(total)} | {what:16s} {pct(part)} | end_tick {pct(ends)}")
        print("\n## writer process, per message (us; bytes through the pipe per message)")
        for name, (us, size) in writer_cost(20_000, args.peers, tmp).items():
            print(f"{name:30s} {us:6.2f} us" + (f"   {size:6.0f} B" if size else ""))


if __name__ == "__main__":
    main()
