"""Measure a live run: ``elsync launch`` of a scenario, then lateness, compute, datagrams and delays, per agent.

    python tools/bench/bench_live.py [configs/ch3_exp.yaml] [--duration 30] [--out runs/bench-live] [--no-realtime] [--live]

Prints tick lateness p50/p99/p99.9, ticks over 200 us and over 1 ms, per-tick compute p50/p99,
datagrams sent/received/lost, late samples, |realized - requested delay| p99, and the largest
difference between the live joint trajectories and ``elsync sim`` of the same config.

``--live``: the launch serves the run on a Foxglove WebSocket (``--live 127.0.0.1:<free port>``) and one
client (the ``websockets`` package, in a thread) subscribes to every topic and reads everything: run it
alternately with and without to see what the live view costs the loops.
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from elsync_rt import config
from elsync_rt.analysis import livesummary
from elsync_rt.control import registry
from elsync_rt.sim.engine import simulate


def _subscriber(url: str, counts: dict, done: threading.Event) -> None:
    """A Foxglove client that subscribes to every advertised topic and reads everything until the server
    closes: a minimal WebSocket client on a plain socket (large reads, frames counted, not decoded), so that
    what the benchmark measures is the live view's cost and not a Python client's."""
    import base64
    import os
    import struct

    host, port = url.removeprefix("ws://").split(":")
    while not done.is_set():
        try:
            sock = socket.create_connection((host, int(port)), timeout=5)
            break
        except OSError:
            time.sleep(0.1)
    else:
        return
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  f"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
    buf = bytearray()
    while b"\r\n\r\n" not in buf:
        buf += sock.recv(4096)
    buf = buf[buf.index(b"\r\n\r\n") + 4:]

    def send(op: int, payload: bytes) -> None:  # a client's frames are masked (RFC 6455)
        mask = os.urandom(4)
        n = len(payload)
        hdr = bytes([0x80 | op]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
                                    if n < 65536 else bytes([0x80 | 127]) + struct.pack(">Q", n))
        sock.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    next_sub = 1
    sock.settimeout(1.0)
    while True:
        p = 0
        while len(buf) - p >= 2:  # the server's frames are not masked
            op, n = buf[p] & 0x0F, buf[p + 1] & 0x7F
            h = 2
            if n == 126:
                if len(buf) - p < 4:
                    break
                n, h = struct.unpack_from(">H", buf, p + 2)[0], 4
            elif n == 127:
                if len(buf) - p < 10:
                    break
                n, h = struct.unpack_from(">Q", buf, p + 2)[0], 10
            if len(buf) - p < h + n:
                break
            if op == 2:
                counts["messages"] = counts.get("messages", 0) + (buf[p + h] == 1)
            elif op == 1:
                d = json.loads(bytes(buf[p + h:p + h + n]))
                if d.get("op") == "advertise":
                    subs = [{"id": next_sub + k, "channelId": c["id"]} for k, c in enumerate(d["channels"])]
                    next_sub += len(subs)
                    send(1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())
                    counts["channels"] = counts.get("channels", 0) + len(subs)
            elif op == 9:
                send(10, bytes(buf[p + h:p + h + n]))  # pong
            elif op == 8:
                sock.close()
                return
            p += h + n
        del buf[:p]
        try:
            chunk = sock.recv(1 << 18)
        except socket.timeout:
            continue
        except OSError:
            chunk = b""
        if not chunk:
            sock.close()
            return
        buf += chunk


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default="configs/ch3_exp.yaml")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", default="runs/bench-live")
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--live", action="store_true", help="serve the run live with one subscribed client")
    a = ap.parse_args()
    out = Path(a.out)
    for old in out.glob("*.mcap"):
        old.unlink()
    cmd = [sys.executable, "-m", "elsync_rt.cli", "launch", a.config, "--duration", str(a.duration), "--out", str(out)]
    if a.no_realtime:
        cmd.append("--no-realtime")
    counts: dict = {}
    done = threading.Event()
    client = None
    if a.live:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd += ["--live", f"127.0.0.1:{port}"]
        client = threading.Thread(target=_subscriber, args=(f"ws://127.0.0.1:{port}", counts, done), daemon=True)
        client.start()
    r = subprocess.run(cmd, capture_output=True, text=True)
    done.set()
    if client is not None:
        client.join(10)
    if r.returncode != 0:
        print(r.stdout, r.stderr)
        return 1
    scen = config.load(a.config).with_overrides(duration=a.duration)
    sim = simulate(scen)
    logs = sorted((livesummary.load_agent_log(str(p)) for p in out.glob("*.mcap")), key=lambda lg: lg.id)
    unit, scale = ("mm", 1e3) if scen.task_space else ("deg", 180 / np.pi)
    print(f"{scen.name}: {len(logs)} agents, {a.duration:g} s, realtime {'off' if a.no_realtime else 'on'}, "
          f"live {'on' if a.live else 'off'}")
    if a.live:
        served = [ln for ln in r.stderr.splitlines() if "served" in ln]
        print(f"live: the client subscribed to {counts.get('channels', 0)} channels and received "
              f"{counts.get('messages', 0)} messages; {served[-1] if served else 'no server summary'}")
    head = (f"{'agent':>5} {'late p50':>8} {'p99':>7} {'p99.9':>7} {'>200us':>7} {'>1ms':>6} {'%>1ms':>6} "
            f"{'comp p50':>8} {'p99':>7} {'sent':>6} {'recv':>6} {'lost':>5} {'late':>5} {'|dT| p99 ms':>11} "
            f"{'live-sim max':>12}")
    print(head)
    for lg in logs:
        i = scen.agent_index(lg.id)
        late = lg.timing["lateness"] * 1e6
        comp = lg.timing["compute"] * 1e6
        stop = next((e["detail"] for e in reversed(lg.events) if e["kind"] == "stop"), {})
        dev = []
        n_late = 0
        for p in lg.peers.values():
            settled = (p["t"] > p["delay_requested"] + 0.005) & ~p["late"] & p["in_sync"]
            dev.append(np.abs(p["delay_realized"] - p["delay_requested"])[settled])
            n_late += int(p["late"].sum())
        d = np.concatenate(dev) * 1e3 if dev else np.full(1, np.nan)  # no in-links (one agent alone): no delays
        ok = lg.tick < len(sim.t)
        ticks = lg.tick[ok]
        y_live = lg.y[ok]
        y_sim = (sim.x if registry.get(scen.law).measures == "x" else sim.q)[i, ticks]
        diff = np.abs(y_live - y_sim).max() * scale
        p = np.percentile(late, [50, 99, 99.9])
        c = np.percentile(comp, [50, 99])
        print(f"{lg.id:>5} {p[0]:>8.1f} {p[1]:>7.1f} {p[2]:>7.1f} {int((late > 200).sum()):>7} "
              f"{int((late > 1000).sum()):>6} {100 * (late > 1000).mean():>6.2f} {c[0]:>8.1f} {c[1]:>7.1f} "
              f"{stop.get('sent', 0):>6} {stop.get('received', 0):>6} {stop.get('lost', 0):>5} {n_late:>5} "
              f"{np.percentile(d, 99):>11.4f} {diff:>9.3f} {unit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
