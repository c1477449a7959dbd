#!/usr/bin/env python3
"""Benchmark of elsync_rt.log: per-message cost of encode + write, and the live loop's put cost.

    PYTHONPATH=. python tools/bench/bench_log.py            # full (~1 min)
    PYTHONPATH=. python tools/bench/bench_log.py --quick    # smaller workload

Measures
1. orjson encode of a realistic 2-DOF state dict (numpy arrays, random values);
2. write cost per message, McapLogWriter vs mcap.writer.Writer, per compression;
3. a simulation-sized log: 5 agents x 40 s x 1 kHz x (state, timing, peer) = 600k
   messages, encode + write all-in, messages/s and us/message;
4. AsyncLogWriter in a 1 kHz loop (sleep + spin to absolute deadlines, gc frozen):
   put() and end_tick() p50/p99/max in us, next to the timer noise floor
   (an empty timed region measured the same way);
5. read_log of the simulation log (fast engine vs official reader).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from elsync_rt.log import McapLogWriter, available_compressions, encode  # noqa: E402
from elsync_rt.log.async_writer import AsyncLogWriter  # noqa: E402
from elsync_rt.log.reader import read_log  # noqa: E402
from elsync_rt.log.schema import peer_topic, register_topic, state_topic, timing_topic  # noqa: E402


def state(rng, i):
    return {"t": i * 1e-3, "q": rng.standard_normal(2), "e": rng.standard_normal(2) * 1e-2,
            "ef": rng.standard_normal(2) * 1e-2, "tau": rng.standard_normal(2),
            "theta_hat": rng.standard_normal(5), "b_hat": rng.standard_normal(2)}


def timing(i):
    return {"t": i * 1e-3, "period": 1e-3 + 1e-7 * (i % 7), "lateness": 2e-6 * (i % 5),
            "compute": 1.4e-5, "overrun": False}


def peer(rng, i):
    return {"t": i * 1e-3, "e": rng.standard_normal(2), "ef": rng.standard_normal(2),
            "delay_requested": 0.1 + 0.06 * np.sin(i * 1e-3), "delay_realized": 0.1003, "late": False}


def per_call(fn, n):
    t0 = time.perf_counter()
    fn(n)
    return (time.perf_counter() - t0) / n * 1e6


def bench_encode(n):
    rng = np.random.default_rng(0)
    objs = [state(rng, i) for i in range(1000)]
    lists = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in o.items()} for o in objs]
    sizes = [len(encode(o)) for o in objs]

    def run(m, src=objs):
        for i in range(m):
            encode(src[i % 1000])

    return per_call(run, n), per_call(lambda m: run(m, lists), n), float(np.mean(sizes))


def bench_write(n, tmp):
    rng = np.random.default_rng(1)
    datas = [encode(state(rng, i)) for i in range(min(n, 100_000))]  # distinct (incompressible digits)
    m = len(datas)
    rows = []
    for comp in available_compressions():
        p = os.path.join(tmp, f"w_{comp}.mcap")
        w = McapLogWriter(p, compression=comp)
        c = w.add_channel("/agent/1/state", 0)
        t0 = time.perf_counter()
        for i in range(n):
            w.write(c, i * 1000, datas[i % m])
        w.close()
        dt = time.perf_counter() - t0
        rows.append((f"McapLogWriter.write ({comp})", dt / n * 1e6, os.path.getsize(p) / n))
    from mcap.writer import CompressionType, Writer
    for comp, ct in (("zstd", CompressionType.ZSTD), ("none", CompressionType.NONE)):
        p = os.path.join(tmp, f"mcap_{comp}.mcap")
        with open(p, "wb") as f:
            mw = Writer(f, compression=ct)
            mw.start()
            sid = mw.register_schema("s", "jsonschema", b"{}")
            ch = mw.register_channel("/agent/1/state", "json", sid)
            t0 = time.perf_counter()
            for i in range(n):
                mw.add_message(ch, i * 1000, datas[i % m], i * 1000)
            mw.finish()
            dt = time.perf_counter() - t0
        rows.append((f"mcap Writer.add_message ({comp})", dt / n * 1e6, os.path.getsize(p) / n))
    return rows


def _blocks(ticks, agents, block=1000, seed=2):
    """Fresh random message dicts, a block of ticks at a time (built outside the timed region)."""
    rng = np.random.default_rng(seed)
    for b0 in range(0, ticks, block):
        yield b0, [[(state(rng, i), timing(i), peer(rng, i)) for _ in range(agents)]
                   for i in range(b0, min(ticks, b0 + block))]


def bench_sim(seconds, agents, tmp, compression="zstd"):
    """Encode + write the log of a whole simulation, as the simulator would (one tick at a time)."""
    ticks = int(seconds * 1000)
    p = os.path.join(tmp, f"sim_{compression}.mcap")
    w = McapLogWriter(p, compression=compression)
    chans = [(register_topic(w, state_topic(a)), register_topic(w, timing_topic(a)),
              register_topic(w, peer_topic(a, (a % agents) + 1))) for a in range(1, agents + 1)]
    write = w.write
    dt = 0.0
    for b0, block in _blocks(ticks, agents):
        t0 = time.perf_counter()
        for j, per_agent in enumerate(block):
            t_ns = (b0 + j) * 1_000_000
            for (cs, ct, cp), (s, tm, pe) in zip(chans, per_agent):
                write(cs, t_ns, encode(s))
                write(ct, t_ns, encode(tm))
                write(cp, t_ns, encode(pe))
        dt += time.perf_counter() - t0
    t0 = time.perf_counter()
    w.close()
    dt += time.perf_counter() - t0
    n = ticks * agents * 3
    return p, n, dt, os.path.getsize(p)


def bench_mcap_sim(seconds, agents, tmp):
    from mcap.writer import Writer
    ticks = int(seconds * 1000)
    p = os.path.join(tmp, "sim_mcap.mcap")
    dt = 0.0
    with open(p, "wb") as f:
        mw = Writer(f)
        mw.start()
        sid = mw.register_schema("s", "jsonschema", b"{}")
        chans = [tuple(mw.register_channel(f"/agent/{a}/{x}", "json", sid) for x in ("state", "timing", "peer/1"))
                 for a in range(1, agents + 1)]
        for b0, block in _blocks(ticks, agents):
            t0 = time.perf_counter()
            for j, per_agent in enumerate(block):
                t_ns = (b0 + j) * 1_000_000
                for (cs, ct, cp), (s, tm, pe) in zip(chans, per_agent):
                    mw.add_message(cs, t_ns, encode(s), t_ns)
                    mw.add_message(ct, t_ns, encode(tm), t_ns)
                    mw.add_message(cp, t_ns, encode(pe), t_ns)
            dt += time.perf_counter() - t0
        t0 = time.perf_counter()
        mw.finish()
        dt += time.perf_counter() - t0
    return ticks * agents * 3, dt


def bench_async(seconds, tmp):
    """A 1 kHz loop (sleep to deadline - 200 us, then spin) that logs state + timing + one peer per tick."""
    p = os.path.join(tmp, "live.mcap")
    t_start = time.perf_counter()
    w = AsyncLogWriter(p)
    t_ready = time.perf_counter() - t_start
    cs, ct, cp = (register_topic(w, t) for t in (state_topic(1), timing_topic(1), peer_topic(1, 2)))
    rng = np.random.default_rng(3)
    st = [encode(state(rng, i)) for i in range(500)]
    pe = [encode(peer(rng, i)) for i in range(500)]
    tm = [encode(timing(i)) for i in range(500)]
    n = int(seconds * 1000)
    put_ns = np.zeros(n, dtype=np.int64)
    put2_ns = np.zeros(n, dtype=np.int64)
    tick_ns = np.zeros(n, dtype=np.int64)
    floor_ns = np.zeros(n, dtype=np.int64)
    clock = time.perf_counter_ns
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        nxt = time.perf_counter() + 0.01
        for i in range(n):
            nxt += 1e-3
            slack = nxt - time.perf_counter() - 200e-6
            if slack > 0:
                time.sleep(slack)
            while time.perf_counter() < nxt:
                pass
            k = i % 500
            t_ns = i * 1_000_000
            a = clock()
            w.put(cs, t_ns, st[k])
            b = clock()
            w.put(ct, t_ns, tm[k])
            w.put(cp, t_ns, pe[k])
            c = clock()
            w.end_tick()
            d = clock()
            e = clock()
            put_ns[i] = b - a
            put2_ns[i] = (c - b) // 2
            tick_ns[i] = d - c
            floor_ns[i] = e - d
    finally:
        gc.enable()
        gc.unfreeze()
    t0 = time.perf_counter()
    w.close()
    t_close = time.perf_counter() - t0
    d = read_log(p)
    got = sum(len(td) for td in d.topics.values())
    return put_ns / 1e3, put2_ns / 1e3, tick_ns / 1e3, floor_ns / 1e3, w.dropped, got, 3 * n, t_ready, t_close


def pct(a):
    return f"{np.percentile(a, 50):.2f} / {np.percentile(a, 99):.2f} / {np.max(a):.1f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller workload")
    args = ap.parse_args(argv)
    n = 50_000 if args.quick else 300_000
    sim_s = 8.0 if args.quick else 40.0
    live_s = 3.0 if args.quick else 10.0
    with tempfile.TemporaryDirectory() as tmp:
        print(f"python {sys.version.split()[0]}, numpy {np.__version__}, cpus {os.cpu_count()}")
        enc_np, enc_list, size = bench_encode(n)
        print("\n## encode (orjson, 2-DOF state dict, 7 fields, mean %.0f bytes)" % size)
        print(f"numpy arrays: {enc_np:.2f} us/message;  plain lists: {enc_list:.2f} us/message")

        print("\n## write only (pre-encoded state messages)")
        print("| writer | us/message | bytes/message on disk |\n|---|---|---|")
        for name, us, b in bench_write(n, tmp):
            print(f"| {name} | {us:.2f} | {b:.0f} |")

        print(f"\n## simulation log: 5 agents x {sim_s:.0f} s x 1 kHz x (state, timing, peer), encode + write")
        print("| writer | messages | total s | us/message | messages/s | MB |\n|---|---|---|---|---|---|")
        for comp in available_compressions():
            p, m, dt, sz = bench_sim(sim_s, 5, tmp, comp)
            print(f"| McapLogWriter ({comp}) | {m} | {dt:.2f} | {dt / m * 1e6:.2f} | {m / dt:,.0f} | {sz / 1e6:.1f} |")
            if comp == "zstd":
                sim_path = p
        m, dt = bench_mcap_sim(sim_s, 5, tmp)
        print(f"| mcap Writer (zstd) | {m} | {dt:.2f} | {dt / m * 1e6:.2f} | {m / dt:,.0f} | |")
        budget = sim_s / 20
        print(f"(20x real time leaves {budget:.1f} s for the whole {sim_s:.0f} s simulation)")

        t0 = time.perf_counter()
        d = read_log(sim_path)
        t1 = time.perf_counter()
        d.field(state_topic(1), "q")
        t2 = time.perf_counter()
        read_log(sim_path, engine="mcap")
        t3 = time.perf_counter()
        print(f"\n## read_log of the simulation log ({d.message_count} messages)")
        print(f"fast engine {t1 - t0:.2f} s ({(t1 - t0) / d.message_count * 1e6:.2f} us/message); "
              f"official reader {t3 - t2:.2f} s; decode one topic + field('q') {t2 - t1:.2f} s")

        put, put2, tick, floor, dropped, got, sent, t_ready, t_close = bench_async(live_s, tmp)
        print(f"\n## AsyncLogWriter in a {live_s:.0f} s 1 kHz loop (3 messages/tick), us: p50 / p99 / max")
        print("| call | p50 / p99 / max |\n|---|---|")
        print(f"| put, first of the tick (cold caches after the sleep) | {pct(put)} |")
        print(f"| put, 2nd and 3rd of the tick (mean of the two) | {pct(put2)} |")
        print(f"| end_tick (one os.write of the batch) | {pct(tick)} |")
        print(f"| empty timed region (noise floor) | {pct(floor)} |")
        print(f"dropped {dropped}; in file {got} of {sent}; writer start-up {t_ready:.2f} s; close {t_close:.2f} s")


if __name__ == "__main__":
    main()
