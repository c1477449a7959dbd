#!/usr/bin/env python3
"""Run a live scenario with one agent per network namespace, real delay/jitter/loss between them.

    python tools/testbed/netns_run.py                               # ch3_exp, 10 s, 20 +- 5 ms, 0.5 % loss,
                                                            # 150 ms (no loss) on the link 3 -> 2
    python tools/testbed/netns_run.py --config configs/ch4_exp.yaml --duration 20 --delay 10 --jitter 2 \
        --loss 1 --slow 3:2:150:5:0 --out runs/netns --json runs/netns/report.json

Needs root and iproute2. Prints a per-link report (netem delay, requested delay, realized
``|real - req|`` p50/p99, late %, lost datagrams) and the clock offsets the agents estimated.

Testbed (``Testbed``): namespaces ``elsnt-<random>-a<id>`` (one per agent, ``lo`` up, ``eth0`` with
``10.213.<random>.<n>/24``) and ``elsnt-<random>-sw``, which holds the other end of every agent's
veth. Nothing is created in the root namespace, so no traffic leaves the namespaces, and
everything is deleted on the way out (also on errors and SIGINT/SIGTERM). Neighbours are static
(no ARP on the impaired path).

Impairment, per ordered pair of agents ``j -> i`` (every datagram j sends to i: samples and the
control traffic of the start barrier and the clock; ``--slow`` changes one pair only, see below):

* ``netem`` (the kernel's ``sch_netem``): the switch namespace bridges the veths (``br0``); on the
  egress of i's veth end there (the wire into agent i) an HTB root with one class per source j
  (a u32 filter on the source address) and a ``netem delay D jitter J loss L`` leaf in each.
  Impairing on the switch side rather than on j's own ``eth0`` leaves the frames as j sent them
  where the tap below reads them; the delay of a pair is the same either way.
* ``user`` (when the kernel has no ``sch_netem``, e.g. a VM kernel built without it): no bridge;
  a forwarder process in the switch namespace reads every frame the agents send (AF_PACKET on
  the veth ends), drops it with probability L, holds it for ``D + U(-J, J)`` (netem's default
  jitter distribution, reordering included) and writes it to the destination's veth. The agents'
  kernels, sockets and UDP are untouched; only the wire in the middle is emulated. It zeroes
  the UDP checksum (valid for IPv4: "none"), since a veth leaves it to offload.

``--emulator auto`` (default) uses netem when the kernel has it, else ``user``.

Ground truth: all namespaces share one kernel clock, so the true clock offset between agents is 0.
The forwarder process (a passive tap under netem) reads the tick time ``t_ns`` of every sample
frame as it reaches the switch; the minimum of (arrival - t_ns) over an agent's samples is where
its ``t = 0`` really lies on CLOCK_MONOTONIC (within its wake-up + send latency, tens of us).
From it: each agent's true grid error against the reference (what its clock offset estimate got
wrong), and the true realized delay of a link, ``logged realized + (start_i - start_j)``.

Why per destination and not the whole interface: every non-reference agent estimates its clock
offset from PING/PONG exchanges with the reference, and ``ClockSync`` rejects exchanges whose RTT
exceeds 100 ms (``net/clock.py``, ``max_rtt_ns``). 150 ms on all of an agent's egress puts it on
every RTT to or from the reference, so the start barrier would never complete; 150 ms only on
the path of one sample link (``3 -> 2`` for ch3_exp, requested 60-100 ms) keeps the clock paths at
20 +- 5 ms and still makes netem's delay exceed the requested one on that link.
``--slow-scope interface`` applies it to the whole interface instead (to show that failure).

Library use (tests/test_netns.py):

    reason = unavailable_reason()          # None, or why namespaces cannot be used here
    res = run_scenario("configs/ch3_exp.yaml", duration=10.0, out_dir=tmp)   # -> RunResult
    rows = analyze(res)                    # per-link dicts (see ``analyze``)
    print(report(res, rows))
"""
from __future__ import annotations

import argparse
import heapq
import json
import os
import random
import secrets
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = ROOT / "configs" / "ch3_exp.yaml"
PREFIX = "elsnt-"
KEY_ENV = "ELSYNC_KEY"
BASE_PORT = 47000


class NetnsUnavailable(RuntimeError):
    """Network namespaces (or what the testbed needs) cannot be used here; the message says why."""


@dataclass(frozen=True)
class Impair:
    """One direction of one pair: delay and jitter in s, loss as a probability."""
    delay: float
    jitter: float = 0.0
    loss: float = 0.0

    def text(self) -> str:
        s = f"{self.delay * 1e3:.0f}"
        if self.jitter:
            s += f"+-{self.jitter * 1e3:.0f}"
        s += " ms"
        if self.loss:
            s += f" {self.loss * 100:g}%"
        return s


# ---------------------------------------------------------------------------------------------- shell
def _run(cmd: list[str], check: bool = True, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip() or r.stdout.strip()}")
    return r


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return _run(["ip", *args], check=check)


def _nsx(ns: str, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return _run(["ip", "netns", "exec", ns, *cmd], check=check)


def unavailable_reason() -> str | None:
    """Why a namespace testbed cannot be built here (not root, no iproute2, EPERM...), or None."""
    if sys.platform != "linux":
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (euid is %d)" % os.geteuid()
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"'{tool}' not found: install iproute2 (apt-get install iproute2)"
    name = f"{PREFIX}{secrets.token_hex(3)}-probe"
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"cannot create a network namespace: {r.stderr.strip() or 'exit %d' % r.returncode}"
    try:
        r = _ip("-n", name, "link", "add", "v0", "type", "veth", "peer", "name", "v1", check=False)
        if r.returncode != 0:
            return f"cannot create a veth pair in a namespace: {r.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


def netem_available() -> tuple[bool, str]:
    """Whether the kernel has sch_netem (probed on a veth in a scratch namespace), and why not."""
    name = f"{PREFIX}{secrets.token_hex(3)}-probe"
    _ip("netns", "add", name)
    try:
        _ip("-n", name, "link", "add", "v0", "type", "veth", "peer", "name", "v1")
        r = _run(["tc", "-n", name, "qdisc", "add", "dev", "v0", "root", "netem", "delay", "1ms"], check=False)
        if r.returncode == 0:
            return True, ""
        why = r.stderr.strip() or f"exit {r.returncode}"
        try:
            import gzip
            cfg = gzip.open("/proc/config.gz", "rt").read()
            if "# CONFIG_NET_SCH_NETEM is not set" in cfg:
                why += " (kernel built without CONFIG_NET_SCH_NETEM"
                why += ", no loadable modules)" if "# CONFIG_MODULES is not set" in cfg else ")"
        except OSError:
            pass
        return False, why
    finally:
        _ip("netns", "del", name, check=False)


# ---------------------------------------------------------------------------------------------- testbed
class Testbed:
    """Namespaces, veths and the impairment for ``ids`` (agent ids); a context manager that cleans up."""

    def __init__(self, ids: list[int], impair: dict[tuple[int, int], Impair], emulator: str = "auto",
                 seed: int | None = None):
        self.ids = list(ids)
        self.impair = dict(impair)
        self.suffix = secrets.token_hex(3)
        self.subnet = random.randint(1, 254)
        self.ns = {i: f"{PREFIX}{self.suffix}-a{i}" for i in self.ids}
        self.sw = f"{PREFIX}{self.suffix}-sw"
        self.ip = {i: f"10.213.{self.subnet}.{n + 1}" for n, i in enumerate(self.ids)}
        self.port = {i: f"p{n + 1}" for n, i in enumerate(self.ids)}  # veth end in the switch namespace
        self.mac: dict[int, str] = {}
        self.created: list[str] = []
        self.forwarder: subprocess.Popen | None = None
        self.forwarder_stats: dict | None = None
        self.netem_stats: dict | None = None
        self.seed = secrets.randbits(31) if seed is None else seed
        self._tmp = tempfile.mkdtemp(prefix="elsnt-")
        self.requested_emulator = emulator
        self.emulator = emulator
        self.netem_note = ""

    # -- life
    def __enter__(self) -> "Testbed":
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def up(self) -> None:
        if self.emulator in ("auto", "netem"):
            ok, why = netem_available()
            self.netem_note = why
            if self.emulator == "netem" and not ok:
                raise NetnsUnavailable(f"tc netem is not available: {why}")
            self.emulator = "netem" if ok else "user"
        for ns in [self.sw, *self.ns.values()]:
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                raise NetnsUnavailable(f"cannot create network namespace {ns}: {r.stderr.strip()}")
            self.created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for i in self.ids:
            ns, p = self.ns[i], self.port[i]
            _ip("-n", self.sw, "link", "add", p, "type", "veth", "peer", "name", "eth0", "netns", ns)
            # no IPv6 chatter on the wire (router solicitations, MLD): best effort
            _nsx(ns, "sh", "-c", "echo 1 > /proc/sys/net/ipv6/conf/eth0/disable_ipv6", check=False)
            _nsx(self.sw, "sh", "-c", f"echo 1 > /proc/sys/net/ipv6/conf/{p}/disable_ipv6", check=False)
            _ip("-n", ns, "addr", "add", f"{self.ip[i]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", self.sw, "link", "set", p, "up")
            self.mac[i] = json.loads(_ip("-n", ns, "-j", "link", "show", "eth0").stdout)[0]["address"]
        for i in self.ids:
            for j in self.ids:
                if i != j:
                    _ip("-n", self.ns[i], "neigh", "replace", self.ip[j], "lladdr", self.mac[j], "dev", "eth0",
                        "nud", "permanent")
        if self.emulator == "netem":
            self._netem_up()
        self._forwarder_up()  # netem: a passive tap on the frames the agents send

    def _leaf(self, imp: Impair) -> list[str]:
        netem = ["netem", "limit", "100000", "delay", f"{imp.delay * 1e3:g}ms"]
        if imp.jitter:
            netem.append(f"{imp.jitter * 1e3:g}ms")
        if imp.loss:
            netem += ["loss", f"{imp.loss * 100:g}%"]
        return netem

    def _netem_up(self) -> None:
        _ip("-n", self.sw, "link", "add", "br0", "type", "bridge")
        for i in self.ids:
            _ip("-n", self.sw, "link", "set", self.port[i], "master", "br0")
        _ip("-n", self.sw, "link", "set", "br0", "up")
        tc = ["tc", "-n", self.sw]
        for i in self.ids:  # the wire into i: one HTB class + netem leaf per source j
            dev = self.port[i]
            _run(tc + ["qdisc", "add", "dev", dev, "root", "handle", "1:", "htb", "default", "99"])
            _run(tc + ["class", "add", "dev", dev, "parent", "1:", "classid", "1:99", "htb", "rate", "10gbit"])
            for n, j in enumerate(self.ids):
                if i == j:
                    continue
                cid = 10 + n
                _run(tc + ["class", "add", "dev", dev, "parent", "1:", "classid", f"1:{cid}", "htb", "rate", "10gbit"])
                _run(tc + ["qdisc", "add", "dev", dev, "parent", f"1:{cid}", "handle", f"{cid}:",
                           *self._leaf(self.impair[(j, i)])])
                _run(tc + ["filter", "add", "dev", dev, "parent", "1:", "protocol", "ip", "prio", "1", "u32",
                           "match", "ip", "src", f"{self.ip[j]}/32", "flowid", f"1:{cid}"])

    def _forwarder_up(self) -> None:
        spec = {
            "ports": {self.port[i]: {"id": i, "ip": self.ip[i]} for i in self.ids},
            "pairs": {f"{j}>{i}": [imp.delay, imp.jitter, imp.loss] for (j, i), imp in self.impair.items()},
            "seed": self.seed,
            "forward": self.emulator == "user",
            "stats": os.path.join(self._tmp, "forwarder.json"),
            "ready": os.path.join(self._tmp, "forwarder.ready"),
        }
        spec_path = os.path.join(self._tmp, "forwarder-spec.json")
        Path(spec_path).write_text(json.dumps(spec))
        self.forwarder = subprocess.Popen(["ip", "netns", "exec", self.sw, sys.executable, os.path.abspath(__file__),
                                           "_forward", spec_path], stdout=subprocess.DEVNULL,
                                          stderr=open(os.path.join(self._tmp, "forwarder.err"), "w"))
        t_end = time.monotonic() + 10
        while not os.path.exists(spec["ready"]):
            if self.forwarder.poll() is not None or time.monotonic() > t_end:
                err = Path(self._tmp, "forwarder.err").read_text()
                raise RuntimeError(f"the forwarder did not start: {err.strip() or 'timeout'}")
            time.sleep(0.02)
        self._spec = spec

    def collect_stats(self) -> None:
        """The forwarder's counters and wire times (it stops); netem's per-pair counts (tc -s)."""
        if self.emulator == "netem":
            out = {}
            for i in self.ids:
                r = _run(["tc", "-n", self.sw, "-s", "-j", "qdisc", "show", "dev", self.port[i]], check=False)
                try:
                    qd = json.loads(r.stdout)
                except ValueError:
                    continue
                by_handle = {q.get("handle"): q for q in qd}
                for n, j in enumerate(self.ids):
                    q = by_handle.get(f"{10 + n}:")
                    if i != j and q is not None:
                        out[f"{j}>{i}"] = {"sent": q.get("packets"), "dropped": q.get("drops")}
            self.netem_stats = out
        if self.forwarder is not None and self.forwarder.poll() is None:
            self.forwarder.send_signal(signal.SIGTERM)
            try:
                self.forwarder.wait(5)
            except subprocess.TimeoutExpired:
                self.forwarder.kill()
                self.forwarder.wait()
            try:
                self.forwarder_stats = json.loads(Path(self._spec["stats"]).read_text())
            except (OSError, ValueError):
                self.forwarder_stats = None

    def down(self) -> None:
        if self.forwarder is not None and self.forwarder.poll() is None:
            self.forwarder.kill()
            self.forwarder.wait()
        for ns in reversed(self.created):
            _ip("netns", "del", ns, check=False)
        self.created.clear()
        shutil.rmtree(self._tmp, ignore_errors=True)

    # -- use
    def exec_prefix(self, agent_id: int) -> list[str]:
        return ["ip", "netns", "exec", self.ns[agent_id]]

    def emulator_counts(self, j: int, i: int) -> dict | None:
        stats = self.forwarder_stats if self.emulator == "user" else self.netem_stats
        return (stats or {}).get(f"{j}>{i}")

    def grid_starts_ns(self) -> dict[int, int]:
        """Each agent's ``t = 0`` on the shared CLOCK_MONOTONIC as seen on the wire: the minimum over its
        samples (tick >= 1) of (time the frame reached the switch - the sample's t_ns). It exceeds the
        true start by the agent's wake-up + compute + send latency (tens of us)."""
        st = (self.forwarder_stats or {}).get("_start_ns", {})
        return {int(k): int(v) for k, v in st.items()}


# ---------------------------------------------------------------------------------------------- forwarder
ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4


def _forward_main(spec_path: str) -> int:
    """The userspace wire (runs inside the switch namespace): see the module docstring."""
    spec = json.loads(Path(spec_path).read_text())
    rng = random.Random(spec["seed"])
    socks, port_of_ip, id_of_ip = {}, {}, {}
    for name, p in spec["ports"].items():
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        s.bind((name, 0))
        s.setblocking(False)
        socks[s.fileno()] = (s, name)
        ip = socket.inet_aton(p["ip"])
        port_of_ip[ip] = s
        id_of_ip[ip] = p["id"]
    pairs = {tuple(int(x) for x in k.split(">")): v for k, v in spec["pairs"].items()}
    stats = {k: {"sent": 0, "dropped": 0, "hold_err_us": []} for k in spec["pairs"]}
    other = {"arp": 0, "ignored": 0}
    forward = bool(spec.get("forward", True))
    start_ns: dict[int, int] = {}  # sender id -> min(arrival - t_ns) over its samples of tick >= 1
    try:
        import msgpack
        unpack = msgpack.unpackb
    except ImportError:  # pragma: no cover - the project depends on msgpack
        unpack = None
    heap: list = []
    seq = 0
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    try:  # the wire should not wait for the agents' spinning loops; it sleeps in select() otherwise
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
        other["sched_fifo"] = 30
    except (OSError, AttributeError):
        other["sched_fifo"] = None
    Path(spec["ready"]).write_text("1")
    rlist = [s for s, _ in socks.values()]
    mono = time.monotonic
    while not stop:
        now = mono()
        while heap and heap[0][0] <= now:
            due, _, out, frame, key = heapq.heappop(heap)
            try:
                out.send(frame)
            except OSError:
                pass
            st = stats[key]
            st["sent"] += 1
            if len(st["hold_err_us"]) < 200_000:
                st["hold_err_us"].append((mono() - due) * 1e6)
            now = mono()
        timeout = min(max(heap[0][0] - now, 0.0), 0.05) if heap else 0.05
        try:
            ready, _, _ = select.select(rlist, [], [], timeout)
        except InterruptedError:
            continue
        for s in ready:
            while True:
                try:
                    frame, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if addr[2] == PACKET_OUTGOING:
                    continue  # our own writes to this port
                t_in_ns = time.monotonic_ns()
                t_in = t_in_ns / 1e9
                etype = frame[12:14]
                if etype == b"\x08\x06" and len(frame) >= 42:  # ARP: unimpaired, to the target's port
                    other["arp"] += 1
                    if not forward:
                        continue
                    out = port_of_ip.get(frame[38:42])
                    for o in ([out] if out is not None else rlist):
                        if o is not s:
                            try:
                                o.send(frame)
                            except OSError:
                                pass
                    continue
                if etype != b"\x08\x00" or len(frame) < 34:
                    other["ignored"] += 1
                    continue
                src, dst = frame[26:30], frame[30:34]
                out = port_of_ip.get(dst)
                key_t = (id_of_ip.get(src), id_of_ip.get(dst))
                if out is None or key_t not in pairs:
                    other["ignored"] += 1
                    continue
                key = f"{key_t[0]}>{key_t[1]}"
                ihl = (frame[14] & 0x0F) * 4
                if frame[23] == 17 and unpack is not None:  # UDP: a sample's t_ns tells the sender's grid
                    try:
                        obj = unpack(frame[14 + ihl + 8:], raw=False, use_list=False)
                        if obj[1] == 1 and obj[2] == key_t[0] and obj[7] > 0:  # SAMPLE, tick >= 1
                            lag = t_in_ns - obj[7]
                            if lag < start_ns.get(key_t[0], lag + 1):
                                start_ns[key_t[0]] = lag
                    except Exception:  # noqa: BLE001 - not ours to judge: pass it on
                        pass
                if not forward:
                    stats[key]["sent"] += 1
                    continue
                delay, jitter, loss = pairs[key_t]
                if loss and rng.random() < loss:
                    stats[key]["dropped"] += 1
                    continue
                if frame[23] == 17:  # UDP: checksum "none" (a veth leaves the real one to offload)
                    off = 14 + ihl + 6
                    frame = frame[:off] + b"\0\0" + frame[off + 2:]
                d = delay + (rng.uniform(-jitter, jitter) if jitter else 0.0)
                seq += 1
                heapq.heappush(heap, (t_in + max(d, 0.0), seq, out, frame, key))
    for st in stats.values():
        h = np.asarray(st.pop("hold_err_us"))
        st["hold_err_us_p50"] = float(np.percentile(h, 50)) if len(h) else None
        st["hold_err_us_p99"] = float(np.percentile(h, 99)) if len(h) else None
        st["hold_err_us_max"] = float(h.max()) if len(h) else None
        st["held_over_1ms"] = int((h > 1000).sum())
    Path(spec["stats"]).write_text(json.dumps({**stats, "_other": other,
                                               "_start_ns": {str(k): v for k, v in start_ns.items()}}))
    return 0


# ---------------------------------------------------------------------------------------------- run
@dataclass
class AgentRun:
    id: int
    returncode: int | None
    log: Path
    stdout: str
    stderr: str
    timed_out: bool = False  # still running at duration + start_timeout: stopped with SIGTERM


@dataclass
class RunResult:
    config: Path  # the namespace copy of the scenario
    duration: float
    emulator: str
    emulator_note: str
    impair: dict  # (j, i) -> Impair
    agents: dict  # id -> AgentRun
    links: list  # [(sender, receiver)] of the scenario
    ip: dict
    emulator_counts: dict = field(default_factory=dict)  # "j>i" -> {"sent", "dropped", ...}
    grid_start_ns: dict = field(default_factory=dict)  # id -> t = 0 on CLOCK_MONOTONIC, from the wire
    wall_s: float = 0.0
    namespaces: list = field(default_factory=list)  # the names it created (all deleted on return)


def impairments(ids: list[int], delay: float, jitter: float, loss: float,
                slow: list[tuple[int, int, Impair]] = (), slow_scope: str = "link") -> dict:
    """Every ordered pair gets ``Impair(delay, jitter, loss)``; ``slow`` entries ``(j, i, imp)`` override
    the pair ``j -> i`` (``slow_scope="interface"``: every pair leaving ``j``)."""
    out = {(j, i): Impair(delay, jitter, loss) for j in ids for i in ids if i != j}
    for j, i, imp in slow:
        for (a, b) in list(out):
            if a == j and (b == i or slow_scope == "interface"):
                out[(a, b)] = imp
    return out


def namespace_config(src: Path, dst: Path, ip: dict, *, duration: float | None = None) -> Path:
    """A copy of scenario ``src`` with every agent on its namespace address and the key from ELSYNC_KEY."""
    data = yaml.safe_load(Path(src).read_text())
    for a in data["agents"]:
        a["address"] = f"{ip[int(a['id'])]}:{BASE_PORT + int(a['id'])}"
    net = dict(data.get("network") or {})
    net.pop("key_file", None)
    net["key_env"] = KEY_ENV
    data["network"] = net
    if duration is not None:
        data["duration"] = float(duration)
    dst.write_text(yaml.safe_dump(data, sort_keys=False))
    return dst


def run_scenario(config: str | Path = DEFAULT_CONFIG, *, duration: float = 10.0, out_dir: str | Path,
                 delay: float = 0.020, jitter: float = 0.005, loss: float = 0.005,
                 slow: list[tuple[int, int, Impair]] | None = None, slow_scope: str = "link",
                 emulator: str = "auto", realtime: bool = False, start_timeout: float = 40.0,
                 seed: int | None = None) -> RunResult:
    """Run every agent of ``config`` in its own namespace for ``duration`` s; logs go to ``out_dir``.

    ``slow`` defaults to ``[(3, 2, Impair(0.150, jitter, 0))]`` when the scenario has the link 3 -> 2.
    Raises NetnsUnavailable when the testbed cannot be built.
    """
    why = unavailable_reason()
    if why:
        raise NetnsUnavailable(why)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scen = yaml.safe_load(Path(config).read_text())
    ids = [int(a["id"]) for a in scen["agents"]]
    links = [(int(l["from"]), int(l["to"])) for l in scen.get("links", [])]
    if slow is None:
        slow = [(3, 2, Impair(0.150, jitter, 0.0))] if (3, 2) in links else []
    imp = impairments(ids, delay, jitter, loss, slow, slow_scope)
    key = secrets.token_hex(16)
    t0 = time.monotonic()
    with Testbed(ids, imp, emulator, seed=seed) as tb:
        names = [tb.sw, *tb.ns.values()]
        cfg = namespace_config(Path(config), out_dir / f"{Path(config).stem}-netns.yaml", tb.ip, duration=duration)
        env = dict(os.environ, **{KEY_ENV: key})
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        procs, files, timed_out = {}, {}, set()
        try:
            for i in ids:
                log = out_dir / f"agent{i}.mcap"
                if log.exists():
                    log.unlink()
                fo = open(out_dir / f"agent{i}.stdout", "w+")
                fe = open(out_dir / f"agent{i}.stderr", "w+")
                files[i] = (log, fo, fe)
                cmd = tb.exec_prefix(i) + [sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg),
                                           "--id", str(i), "--out", str(log), "--duration", str(duration)]
                if not realtime:
                    cmd.append("--no-realtime")
                procs[i] = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env, cwd=str(ROOT),
                                            start_new_session=True)
            deadline = time.monotonic() + duration + start_timeout
            for i, p in procs.items():
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    timed_out.add(i)
                    p.send_signal(signal.SIGTERM)  # the agent stops cleanly and closes its log
                    try:
                        p.wait(5)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        p.wait()
            tb.collect_stats()
        finally:  # interrupted or failed: stop what still runs (SIGTERM closes an agent's log), then kill
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs.values():
                try:
                    p.wait(3)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        agents = {}
        for i, (log, fo, fe) in files.items():
            fo.seek(0)
            fe.seek(0)
            agents[i] = AgentRun(i, procs[i].returncode, log, fo.read(), fe.read(), i in timed_out)
            fo.close()
            fe.close()
        counts = {f"{j}>{i}": tb.emulator_counts(j, i) for (j, i) in imp}
        res = RunResult(cfg, duration, tb.emulator, tb.netem_note, imp, agents, links, dict(tb.ip),
                        counts, tb.grid_starts_ns(), 0.0, names)
    res.wall_s = time.monotonic() - t0
    return res


# ---------------------------------------------------------------------------------------------- analysis
def _events(lg, kind: str) -> dict:
    for ev in lg.events:
        if ev.get("kind") == kind:
            return ev.get("detail") or {}
    return {}


def analyze(res: RunResult) -> dict:
    """Per-link and per-agent figures from the agents' logs.

    Returns ``{"links": [row, ...], "agents": {id: row}}``; a link row (``sender -> receiver``) has
    ``netem`` (Impair), ``req_min``/``req_max`` (s), ``n`` (ticks after the first ``max T`` seconds),
    ``err_p50``/``err_p99``/``err_max`` (|realized - requested| over those ticks that are neither late
    nor out of the sums, s), ``late_frac`` (over the ticks after ``max T``), ``late_real_p01/p50/p99``
    (realized delay of the late ticks, s), ``in_sync_frac``, ``lost`` (the receiver's stop-event
    count, over all its in-links: ``lost_shared`` says if it has more than one), ``received``
    (datagrams of the receiver), ``emulator`` (the emulator's own counts for the pair), ``skew``
    (start_i - start_j on the wire, s: what the clocks put between the two grids), ``true_err_p50/p99``
    (|realized + skew - requested| over the same ticks as err: the delay really realized) and
    ``late_true_p50``. An agent row has the start/stop-event clock offset and uncertainty, the stop
    event, and ``grid_err_ns`` (its t = 0 minus the reference's, measured on the wire; the true
    offset is 0, so this is what the offset estimate got wrong, sign aside).
    """
    from elsync_rt.analysis.livesummary import load_agent_log

    logs = {}
    for i, a in res.agents.items():
        try:
            logs[i] = load_agent_log(str(a.log))
        except Exception as exc:  # noqa: BLE001 - reported, the caller asserts
            logs[i] = exc
    grid = res.grid_start_ns
    ref = min(res.agents)
    agents = {}
    for i, lg in logs.items():
        if isinstance(lg, Exception):
            agents[i] = {"error": str(lg), "returncode": res.agents[i].returncode}
            continue
        st, sp = _events(lg, "start"), _events(lg, "stop")
        agents[i] = {"returncode": res.agents[i].returncode, "clock_offset_ns": st.get("clock_offset_ns"),
                     "clock_uncertainty_ns": st.get("clock_uncertainty_ns"),
                     "final_offset_ns": sp.get("clock_offset_ns"),
                     "final_uncertainty_ns": sp.get("clock_uncertainty_ns"),
                     "stop": sp, "ticks": len(lg.tick),
                     "grid_err_ns": grid[i] - grid[ref] if i in grid and ref in grid else None}
    rows = []
    in_deg = {}
    for j, i in res.links:
        in_deg[i] = in_deg.get(i, 0) + 1
    for j, i in res.links:
        row = {"sender": j, "receiver": i, "netem": res.impair.get((j, i)),
               "emulator": res.emulator_counts.get(f"{j}>{i}")}
        lg = logs.get(i)
        if isinstance(lg, Exception) or lg is None or j not in lg.peers:
            row["error"] = "no log" if not isinstance(lg, Exception) else str(lg)
            rows.append(row)
            continue
        p = lg.peers[j]
        t, req, real, late, ins = p["t"], p["delay_requested"], p["delay_realized"], p["late"], p["in_sync"]
        settled = t > req.max()
        ok = settled & ~late & ins & np.isfinite(real)
        err = np.abs(real - req)[ok]
        lr = real[settled & late & np.isfinite(real)]
        sp = agents[i]["stop"]
        skew = (grid[i] - grid[j]) / 1e9 if i in grid and j in grid else float("nan")
        true_err = np.abs(real + skew - req)[ok]
        row.update(
            req_min=float(req.min()), req_max=float(req.max()), n=int(settled.sum()),
            err_p50=float(np.percentile(err, 50)) if len(err) else float("nan"),
            err_p99=float(np.percentile(err, 99)) if len(err) else float("nan"),
            err_max=float(err.max()) if len(err) else float("nan"),
            late_frac=float(late[settled].mean()) if settled.any() else float("nan"),
            late_real_p01=float(np.percentile(lr, 1)) if len(lr) else float("nan"),
            late_real_p50=float(np.percentile(lr, 50)) if len(lr) else float("nan"),
            late_real_p99=float(np.percentile(lr, 99)) if len(lr) else float("nan"),
            in_sync_frac=float(ins[settled].mean()) if settled.any() else float("nan"),
            lost=sp.get("lost"), received=sp.get("received"), lost_shared=in_deg[i] > 1,
            skew=skew, true_err_p50=float(np.percentile(true_err, 50)) if len(true_err) else float("nan"),
            true_err_p99=float(np.percentile(true_err, 99)) if len(true_err) else float("nan"),
            late_true_p50=float(np.percentile(lr + skew, 50)) if len(lr) else float("nan"))
        rows.append(row)
    return {"links": rows, "agents": agents}


def _ms(x: float, nd: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x * 1e3:.{nd}f}"


def report(res: RunResult, an: dict) -> str:
    em = res.emulator if res.emulator == "netem" else "user (AF_PACKET forwarder in the switch namespace)"
    lines = [f"netns run: {res.config.name}, {res.duration:g} s, agents {sorted(res.agents)} on "
             f"{', '.join(f'{i}={res.ip[i]}' for i in sorted(res.ip))}, wall {res.wall_s:.1f} s",
             f"emulator: {em}" + (f"; tc netem unavailable: {res.emulator_note}" if res.emulator_note else ""), ""]
    lines += [f"{'link':>6}  {'wire j->i':>15}  {'requested':>9}  {'|real-req|':>10}  {'p99':>6}  {'true p50':>8}  "
              f"{'p99':>6}  {'late':>6}  {'late real':>9}  {'true':>6}  {'lost':>5}  {'loss':>5}  {'wire':>5}",
              f"{'':>6}  {'delay, loss':>15}  {'ms':>9}  {'p50 ms':>10}  {'ms':>6}  {'ms':>8}  {'ms':>6}  "
              f"{'%':>6}  {'p50 ms':>9}  {'ms':>6}  {'':>5}  {'%':>5}  {'drop':>5}"]
    for r in an["links"]:
        name = f"{r['sender']}->{r['receiver']}"
        imp = r["netem"].text() if r["netem"] else "-"
        if "error" in r:
            lines.append(f"{name:>6}  {imp:>15}  ({r['error']})")
            continue
        req = f"{r['req_min'] * 1e3:.0f}-{r['req_max'] * 1e3:.0f}"
        lost, recv = r["lost"], r["received"]
        rate = f"{100 * lost / (lost + recv):.2f}" if lost is not None and recv else "-"
        wd = (r["emulator"] or {}).get("dropped")
        lines.append(f"{name:>6}  {imp:>15}  {req:>9}  {_ms(r['err_p50']):>10}  {_ms(r['err_p99']):>6}  "
                     f"{_ms(r['true_err_p50']):>8}  {_ms(r['true_err_p99']):>6}  {100 * r['late_frac']:>6.2f}  "
                     f"{_ms(r['late_real_p50'], 1):>9}  {_ms(r['late_true_p50'], 1):>6}  "
                     f"{str(lost) + ('*' if r['lost_shared'] else ''):>5}  {rate:>5}  {'-' if wd is None else wd:>5}")
    lines += ["  |real-req|: the logged realized delay (receiver's grid) minus the requested T, over the ticks after",
              "  the first max-T seconds that are neither late nor out of the sums; true: the same with the grids'",
              "  real skew (measured on the wire) added, i.e. the delay really realized; late %: of the ticks after",
              "  max T; late real: realized delay of the late ticks (logged, and true); lost: the receiver's",
              "  stop-event count of sequence gaps (all datagram kinds, * = over several in-links); wire drop:",
              "  what the emulator dropped on that pair", ""]
    lines.append(f"{'agent':>5}  {'exit':>4}  {'offset':>7}  {'+-':>6}  {'at stop':>7}  {'+-':>6}  {'grid err':>8}  "
                 f"{'sent':>6}  {'received':>8}  {'rejected':>8}  {'late':>5}  {'overruns':>8}")
    lines.append(f"{'':>5}  {'':>4}  {'ms':>7}  {'ms':>6}  {'ms':>7}  {'ms':>6}  {'ms':>8}")
    for i in sorted(an["agents"]):
        a = an["agents"][i]
        if "error" in a:
            lines.append(f"{i:>5}  {a['returncode']!s:>4}  ({a['error']})")
            continue
        sp = a["stop"]

        def f(ns, nd=3):
            return "-" if ns is None else f"{ns / 1e6:.{nd}f}"
        lines.append(f"{i:>5}  {a['returncode']!s:>4}  {f(a['clock_offset_ns']):>7}  "
                     f"{f(a['clock_uncertainty_ns'], 1):>6}  "
                     f"{f(a['final_offset_ns']):>7}  {f(a['final_uncertainty_ns'], 1):>6}  {f(a['grid_err_ns']):>8}  "
                     f"{sp.get('sent', '-'):>6}  {sp.get('received', '-'):>8}  {sp.get('rejected', '-'):>8}  "
                     f"{sp.get('late', '-'):>5}  {sp.get('overruns', '-'):>8}")
    lines.append("  offset +- uncertainty: the estimate (reference clock - own) at the start event and at stop; the")
    lines.append("  true offset is 0 (one kernel clock); grid err: the agent's t = 0 minus the reference's, measured")
    lines.append("  on the wire (what the estimate in force got wrong)")
    fw = [v for v in res.emulator_counts.values() if v and v.get("hold_err_us_p99") is not None]
    if fw:
        lines.append(f"forwarder: hold time error (sent - due) p50 {max(v['hold_err_us_p50'] for v in fw):.0f} us, "
                     f"p99 {max(v['hold_err_us_p99'] for v in fw):.0f} us, "
                     f"max {max(v['hold_err_us_max'] for v in fw):.0f} us (worst pair); frames held > 1 ms too long: {sum(v['held_over_1ms'] for v in fw)} of "
                     f"{sum(v['sent'] for v in fw)}")
    return "\n".join(lines)


def _jsonable(res: RunResult, an: dict) -> dict:
    def conv(x):
        if isinstance(x, Impair):
            return {"delay": x.delay, "jitter": x.jitter, "loss": x.loss}
        if isinstance(x, dict):
            return {str(k): conv(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [conv(v) for v in x]
        if isinstance(x, float) and not np.isfinite(x):
            return None
        return x
    return conv({"config": str(res.config), "duration": res.duration, "emulator": res.emulator,
                 "emulator_note": res.emulator_note,
                 "impair": {f"{j}>{i}": v for (j, i), v in res.impair.items()}, **an})


# ---------------------------------------------------------------------------------------------- CLI
def _slow_arg(text: str) -> tuple[int, int, Impair]:
    """``J:I:DELAY_MS[:JITTER_MS[:LOSS_PCT]]``"""
    parts = text.split(":")
    if not 3 <= len(parts) <= 5:
        raise argparse.ArgumentTypeError("expected J:I:DELAY_MS[:JITTER_MS[:LOSS_PCT]]")
    j, i = int(parts[0]), int(parts[1])
    d = float(parts[2]) / 1e3
    jit = float(parts[3]) / 1e3 if len(parts) > 3 else None
    loss = float(parts[4]) / 100 if len(parts) > 4 else 0.0
    return j, i, Impair(d, jit if jit is not None else -1.0, loss)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_forward"]:
        return _forward_main(argv[1])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("--duration", type=float, default=10.0, help="s (default 10)")
    ap.add_argument("--out", help="log directory (default: a temporary one, deleted)")
    ap.add_argument("--delay", type=float, default=20.0, help="ms on every pair (default 20)")
    ap.add_argument("--jitter", type=float, default=5.0, help="ms (default 5)")
    ap.add_argument("--loss", type=float, default=0.5, help="%% (default 0.5)")
    ap.add_argument("--slow", type=_slow_arg, action="append",
                    help="J:I:DELAY_MS[:JITTER_MS[:LOSS_PCT]] for the pair J -> I (default 3:2:150 if that "
                         "link exists, jitter as --jitter, no loss); repeatable")
    ap.add_argument("--no-slow", action="store_true", help="no slow pair")
    ap.add_argument("--slow-scope", choices=("link", "interface"), default="link",
                    help="interface: the slow delay on every datagram J sends (breaks the clock sync: see the doc)")
    ap.add_argument("--emulator", choices=("auto", "netem", "user"), default="auto")
    ap.add_argument("--realtime", action="store_true", help="agents with SCHED_FIFO (default --no-realtime)")
    ap.add_argument("--start-timeout", type=float, default=40.0, help="s allowed beyond --duration")
    ap.add_argument("--seed", type=int, help="forwarder's random seed")
    ap.add_argument("--json", help="write the figures as JSON here")
    a = ap.parse_args(argv)
    slow = [] if a.no_slow else a.slow
    if slow:
        slow = [(j, i, Impair(im.delay, a.jitter / 1e3 if im.jitter < 0 else im.jitter, im.loss))
                for j, i, im in slow]
    tmp = None
    out = a.out
    if out is None:
        tmp = tempfile.mkdtemp(prefix="elsnt-run-")
        out = tmp

    def on_signal(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_signal)
    try:
        res = run_scenario(a.config, duration=a.duration, out_dir=out, delay=a.delay / 1e3, jitter=a.jitter / 1e3,
                           loss=a.loss / 100, slow=slow, slow_scope=a.slow_scope, emulator=a.emulator,
                           realtime=a.realtime, start_timeout=a.start_timeout, seed=a.seed)
        an = analyze(res)
        print(report(res, an))
        for i, ag in sorted(res.agents.items()):
            if ag.returncode != 0 or ag.timed_out:
                why = " (timed out: stopped with SIGTERM)" if ag.timed_out else ""
                print(f"agent {i} exit {ag.returncode}{why}: {ag.stderr.strip()[-500:]}", file=sys.stderr)
        if a.json:
            Path(a.json).write_text(json.dumps(_jsonable(res, an), indent=1))
        return 0 if all(ag.returncode == 0 and not ag.timed_out for ag in res.agents.values()) else 1
    except NetnsUnavailable as exc:
        print(f"netns_run: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("netns_run: interrupted; the testbed is removed", file=sys.stderr)
        return 130
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
