"""A flood at one agent of a 3-agent loopback run, and what the victim's loop made of it (docs/benchmarks.md).

    python tools/testbed/flood.py                         # ch3_exp, victim 2, junk then wrong tags, 12 s each
    python tools/testbed/flood.py --kind junk --duration 20 --realtime

Starts the scenario's three agents on free loopback ports with the config's own watchdog (not the
tests' lenient one), waits until the victim runs, then fires datagrams at its port from one
process as fast as it can (``FLOODER``: junk bytes, or samples of an honest sender's layout sealed
with a wrong key, which fail only the tag check). After the run it prints, per agent, the tick
lateness and compute (p50, p99) from the log's timing topic, and for the victim: the flood sent,
rejected, dropped by the kernel on a full buffer, the ticks whose drain the budget cut, the share
of ticks its honest in-neighbour was in its sums, and whether any agent stopped on its watchdog.
Exit 0 when every agent ended normally.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hostile import write_config  # noqa: E402  (the same experiment set-up as the hostile datagrams')

FLOODER = textwrap.dedent("""
    import socket, sys, time
    import numpy as np
    from elsync_rt.net import wire
    host, port, kind, seconds = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if kind == "junk":
        payloads = [bytes([i % 251]) * (1 + i % 97) for i in range(64)]
    else:  # a sample of a real sender's layout under the wrong key: only the tag is wrong
        c = wire.Codec(b"wrong key, wrong key, wrong key!", 2, False, {1: (host, port)}, self_id=1)
        payloads = [c.encode_sample(2, k, np.zeros(2), np.zeros(2)) for k in range(64)]
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        for p in payloads:
            try:
                s.sendto(p, (host, port))
            except OSError:
                pass
        n += len(payloads)
    print(n)
""")
KINDS = ("junk", "wrong-tag")


def run(out: Path, config: Path, kind: str, duration: float, victim: int, realtime: bool) -> dict:
    """One flooded run; returns the figures ``main`` prints."""
    from elsync_rt.analysis import livesummary

    cfg = write_config(config, out, key=False, duration=duration)  # free loopback ports, simulated devices
    data = yaml.safe_load(cfg.read_text())
    host, port = next(a["address"] for a in data["agents"] if a["id"] == victim).split(":")
    ids = [a["id"] for a in data["agents"]]
    procs = {i: subprocess.Popen([sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg), "--id",
                                  str(i), "--out", str(out / f"a{i}.mcap"), "--duration", str(duration)]
                                 + ([] if realtime else ["--no-realtime"]), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for i in ids}
    deadline = time.monotonic() + 120
    while not (out / f"a{victim}.mcap").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)  # the barrier and the first ticks
    flood = subprocess.run([sys.executable, "-c", FLOODER, host, port, kind, str(max(1.0, duration - 3.5))],
                           capture_output=True, text=True, timeout=duration + 120)
    ends = {i: p.communicate(timeout=duration + 120) for i, p in procs.items()}
    res = {"kind": kind, "sent": int(flood.stdout.strip() or 0), "exit": {i: p.returncode for i, p in procs.items()},
           "stderr": {i: e[1].strip().splitlines()[-1:] for i, e in ends.items()}, "agents": {}}
    for i in ids:
        lg = livesummary.load_agent_log(str(out / f"a{i}.mcap"))
        late, comp = lg.timing["lateness"] * 1e6, lg.timing["compute"] * 1e6
        stop = next((e["detail"] for e in reversed(lg.events) if e["kind"] == "stop"), {})
        row = {"late": np.percentile(late, [50, 99]), "compute": np.percentile(comp, [50, 99]),
               "watchdog": any(e["kind"] == "watchdog" for e in lg.events), "stop": stop,
               "ticks": len(lg.tick), "loop": next((e["detail"].get("loop") for e in lg.events
                                                    if e["kind"] == "start"), None)}
        if i == victim:  # a peer row is logged on each tick an in-neighbour's sample is held; in_sync: in the sums
            row["in_sums"] = {j: np.count_nonzero(p["in_sync"]) / max(1, len(lg.tick)) for j, p in lg.peers.items()}
        res["agents"][i] = row
    res["victim"] = victim
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/ch3_exp.yaml")
    ap.add_argument("--kind", choices=KINDS, action="append", help="default: both")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--victim", type=int, default=2)
    ap.add_argument("--realtime", action="store_true", help="real-time settings (SCHED_FIFO) for the agents")
    ap.add_argument("--out", help="keep the logs here (default: a temporary directory)")
    a = ap.parse_args(argv)
    ok = True
    for kind in a.kind or KINDS:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(a.out) / kind if a.out else Path(tmp)
            out.mkdir(parents=True, exist_ok=True)
            r = run(out, Path(a.config), kind, a.duration, a.victim, a.realtime)
        v = r["agents"][r["victim"]]
        st = v["stop"]
        print(f"{kind}: flood {r['sent']} datagrams in {a.duration - 3.5:g} s at agent {r['victim']}; rejected "
              f"{st.get('rejected')}, kernel-dropped {st.get('kernel_dropped')}, deferred ticks "
              f"{st.get('drain_deferred')}; in-neighbours in the sums on "
              + ", ".join(f"{100 * f:.2f} % (agent {j})" for j, f in v["in_sums"].items()) + " of its ticks")
        print(f"{'agent':>5} {'loop':>8} {'late p50':>8} {'p99':>7} {'comp p50':>8} {'p99':>7} {'ticks':>6} "
              f"{'watchdog':>8} {'exit':>4}")
        for i, row in r["agents"].items():
            print(f"{i:>5} {str(row['loop']):>8} {row['late'][0]:8.1f} {row['late'][1]:7.1f} {row['compute'][0]:8.1f} "
                  f"{row['compute'][1]:7.1f} {row['ticks']:>6} {'yes' if row['watchdog'] else 'no':>8} "
                  f"{r['exit'][i]:>4}")
            ok &= r["exit"][i] == 0 and not row["watchdog"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
