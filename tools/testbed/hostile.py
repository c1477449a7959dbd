"""Hostile datagrams against a live agent, and what became of each of them.

    python tools/testbed/hostile.py                          # ch3_exp, victim 2, with a deployment key
    python tools/testbed/hostile.py --no-key --victim 1      # loopback without a key (the empty key)
    python tools/testbed/hostile.py --config configs/ch4_exp.yaml --duration 10 --out runs/hostile

Starts the scenario's agents as processes on free loopback ports (simulated devices), waits
until the victim runs, then fires datagrams of every kind in ``KINDS`` at it from raw
sockets, counting what it sent per kind. After the run it reads the victim's log and prints
a table: kind, sent, rejected, the reason the agent must give, and how many got through (must
be 0), then one line per reason with the counts of the stop event and of the rate-limited
``rejected`` events. Exit 0 if every hostile datagram was rejected with its reason and every
agent ended normally, else 1.

How the datagrams are made
--------------------------
- Captured traffic: a packet socket on ``lo`` (AF_PACKET, a classic BPF filter on the agents'
  UDP ports) copies honest datagrams as they pass; replays, stale copies, truncated and tampered
  copies start from those.
- Spoofed source: kinds that must get past the source-address check (the decoder checks a
  sender's ``(ip, port)`` against the config before the payload) are sent from a raw IP
  socket (``IP_HDRINCL``) with the honest sender's port as the UDP source port.
- Authenticated forgeries: with the deployment key (the tool plays an insider who has it,
  which is the strongest attacker the checks after the tag are for), ``wire``'s own
  encoder layout is re-sealed with the changed field (NaN, wrong dimension, wrong time...).
  Without a key in the config the key is empty (loopback only) and the same holds.
Both need CAP_NET_RAW (root in the test environment); without it ``Attack`` raises.

The expected reason of every stateless kind is cross-checked against a reference
``wire.Codec`` before sending (a datagram the reference would accept is a bug of this
tool, not of the agent). Replayed and stale datagrams depend on the victim's sequence
state; the tool keeps the sequence distance on the safe side (< 150 for a replay, > 300
for a stale one; the window is 256).
"""
from __future__ import annotations

import argparse
import collections
import ctypes
import math
import os
import random
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import yaml

from elsync_rt import config as cfgmod
from elsync_rt.control import registry
from elsync_rt.net import wire
from elsync_rt.net.auth import TAG_LEN, Hmac

R = wire.Reason
#: reasons a datagram gets before its tag is checked (random bytes can only end here)
PRE_AUTH = {R.NOT_BYTES, R.EMPTY, R.OVERSIZED, R.TRUNCATED, R.TRAILING, R.NOT_MSGPACK, R.BAD_STRUCTURE,
            R.WRONG_VERSION, R.BAD_TAG}

#: (kind, the reason the agent must drop it with (a tuple: one of these, found per datagram by the reference
#: decoder), target count, what it is)
KINDS = [
    ("random bytes", tuple(sorted(PRE_AUTH)), 300, "uniform random bytes, 1-600 long (reason depends on the bytes)"),
    ("empty", R.EMPTY, 40, "a zero-length datagram"),
    ("truncated", (R.TRUNCATED, R.BAD_TAG), 100,
     "a captured valid datagram cut short (cut right after the 16-byte ef blob it looks whole: bad tag)"),
    ("oversized", R.OVERSIZED, 60, "a captured valid datagram padded past 512 bytes (a few to 60 kB)"),
    ("trailing bytes", R.TRAILING, 40, "a captured valid datagram with bytes appended"),
    ("wrong types (header)", R.BAD_TYPE, 60, "valid msgpack, tagged: sender/seq/session/kind of the wrong type"),
    ("wrong types (payload)", R.BAD_TYPE, 60, "tagged sample from the sender's port: epoch/t_ns/e of the wrong type"),
    ("NaN / inf", R.NON_FINITE, 60, "tagged sample from the sender's port with NaN, inf or -inf in e or ef"),
    ("wrong dimension", R.WRONG_DIM, 60, "tagged sample from the sender's port: 1 or 3 values, or an rf too many"),
    ("absurd magnitude", R.ABSURD, 60, "tagged sample from the sender's port: |value| 1e7 .. 1e300"),
    ("bad tag", R.BAD_TAG, 100, "a captured datagram with one tag or payload byte flipped, from the sender's port"),
    ("wrong key", R.BAD_TAG, 60, "a well-formed sample from the sender's port tagged with another key"),
    ("unknown sender", R.UNKNOWN_SENDER, 50, "tagged, sender id 99 (not in the config)"),
    ("own sender id", R.OWN_ID, 30, "tagged, claiming the victim's own id"),
    ("wrong version", R.WRONG_VERSION, 30, "tagged, protocol version 2"),
    ("unknown kind", R.UNKNOWN_KIND, 30, "tagged, message kind 42"),
    ("spoofed id, wrong port", R.ADDR_MISMATCH, 60, "tagged sample claiming the in-neighbour's id, from another port"),
    ("misdirected", R.WRONG_DEST, 50, "a captured sample meant for another agent, from its sender's port"),
    ("replayed", R.REPLAYED_SEQ, 200, "a captured sample re-sent from the sender's port 3-40 ms later"),
    ("stale seq", R.STALE_SEQ, 200, "a captured sample re-sent from the sender's port 0.45-1.5 s later"),
    ("sender time off window", R.TIME_WINDOW, 80, "a captured sample re-sealed with t_ns 0.5 s .. 1e6 s ahead or > 2.1 s back"),
    ("wrong run epoch", R.WRONG_EPOCH, 40, "a captured sample re-sealed with another run epoch"),
    ("time off grid", R.OFF_GRID, 40, "a captured sample re-sealed with t_ns 1-999 ns off the tick grid"),
]
KIND_REASON = {k: r for k, r, _, _ in KINDS}
TARGET = {k: n for k, _, n, _ in KINDS}
KEY_ENV = "ELSYNC_HOSTILE_KEY"


# ============================================================================ raw sockets

ETH_P_ALL = 0x0003
ETH_HLEN = 14  # lo carries an Ethernet header (zero MACs)
PACKET_OUTGOING = 4
SO_ATTACH_FILTER = 26


class SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(SockFilter))]


def _bpf_udp_dst_ports(ports: list[int]) -> list[tuple[int, int, int, int]]:
    """Classic BPF: IPv4, UDP, first fragment, UDP destination port in ``ports``."""
    n = len(ports)
    # instructions 0..7, then n port compares, then DROP (8+n), ACCEPT (9+n)
    drop = 8 + n
    prog = [
        (0x28, 0, 0, 12),                       # ldh [12]          ethertype
        (0x15, 0, drop - 2, 0x0800),            # jeq IPv4
        (0x30, 0, 0, ETH_HLEN + 9),             # ldb [23]          protocol
        (0x15, 0, drop - 4, 17),                # jeq UDP
        (0x28, 0, 0, ETH_HLEN + 6),             # ldh [20]          flags / fragment offset
        (0x45, drop - 6, 0, 0x1FFF),            # jset fragment -> drop
        (0xB1, 0, 0, ETH_HLEN),                 # ldxb 4*([14]&0xf) IP header length
        (0x48, 0, 0, ETH_HLEN + 2),             # ldh [x+16]        UDP destination port
    ]
    for i, p in enumerate(ports):
        pc = 8 + i
        prog.append((0x15, (drop + 1) - pc - 1, 0, p))  # jeq port -> accept
    prog.append((0x06, 0, 0, 0))                # drop
    prog.append((0x06, 0, 0, 0xFFFF))           # accept
    return prog


class Sniffer:
    """Copies of the UDP datagrams to ``ports`` on ``lo`` (incoming copies only; one per datagram)."""

    def __init__(self, ports: list[int]):
        self.ports = list(ports)
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        prog = _bpf_udp_dst_ports(self.ports)
        arr = (SockFilter * len(prog))(*[SockFilter(*ins) for ins in prog])
        fprog = SockFprog(len(prog), arr)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(ctypes.string_at(ctypes.addressof(fprog),
                                                                                         ctypes.sizeof(fprog))))
        self._keep = (arr, fprog)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("lo", ETH_P_ALL))
        self.sock.setblocking(False)
        self.ignore: set[bytes] = set()  # payloads we sent ourselves

    def read(self, window_s: float) -> list[tuple[int, int, int, bytes]]:
        """``[(recv_monotonic_ns, src_port, dst_port, payload)]`` seen within ``window_s`` from now."""
        out = []
        end = time.monotonic() + window_s
        while True:
            try:
                frame, addr = self.sock.recvfrom(70000)
            except BlockingIOError:
                if time.monotonic() >= end:
                    break
                time.sleep(0.0005)
                continue
            if addr[2] == PACKET_OUTGOING:
                continue
            ihl = (frame[ETH_HLEN] & 0x0F) * 4
            u = ETH_HLEN + ihl
            sport, dport, ulen = struct.unpack_from("!HHH", frame, u)
            payload = bytes(frame[u + 8:u + ulen])
            if payload in self.ignore:
                continue
            out.append((time.monotonic_ns(), sport, dport, payload))
        return out

    def flush(self) -> None:
        while True:
            try:
                self.sock.recvfrom(70000)
            except BlockingIOError:
                return

    def close(self) -> None:
        self.sock.close()


def _csum(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    s = sum(struct.unpack(f"!{len(data) // 2}H", data))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


class Spoofer:
    """UDP datagrams with any source port on 127.0.0.1 (raw IP socket, header included)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self._id = random.randrange(1 << 16)

    def send(self, payload: bytes, sport: int, dport: int, ip: str = "127.0.0.1") -> None:
        src = dst = socket.inet_aton(ip)
        ulen = 8 + len(payload)
        pseudo = src + dst + struct.pack("!BBH", 0, 17, ulen)
        udp = struct.pack("!HHHH", sport, dport, ulen, 0) + payload
        c = _csum(pseudo + udp) or 0xFFFF
        udp = udp[:6] + struct.pack("!H", c) + udp[8:]
        self._id = (self._id + 1) & 0xFFFF
        iph = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + ulen, self._id, 0x4000, 64, 17, 0, src, dst)
        iph = iph[:10] + struct.pack("!H", _csum(iph)) + iph[12:]
        self.sock.sendto(iph + udp, (ip, 0))

    def close(self) -> None:
        self.sock.close()


def udp_drops(port: int) -> int | None:
    """The kernel's drop counter of the UDP socket bound to 127.0.0.1:port (/proc/net/udp)."""
    want = f"0100007F:{port:04X}"
    try:
        with open("/proc/net/udp") as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[1] == want:
                    return int(cols[-1])
    except OSError:
        return None
    return None


# ============================================================================ datagrams

def seal(key: bytes, fields: list) -> bytes:
    """msgpack of ``fields`` plus the tag, laid out as ``wire.Codec`` does it."""
    body = msgpack.packb(list(fields) + [bytes(TAG_LEN)], use_bin_type=True)[:-TAG_LEN]
    return body + Hmac(key).tag(body)


def unpack(data: bytes):
    try:
        return msgpack.unpackb(data, use_list=True, raw=False)
    except Exception:  # noqa: BLE001
        return None


@dataclass
class Captured:
    t_ns: int            # when we saw it (monotonic)
    sport: int
    dport: int
    data: bytes
    fields: list         # the decoded msgpack array (tag last)

    @property
    def kind(self):
        return self.fields[1]

    @property
    def seq(self):
        return self.fields[5]


@dataclass
class Attack:
    """Fires hostile datagrams at ``victim`` of a running scenario and counts them per kind."""
    scen: cfgmod.Scenario
    victim: int
    key: bytes
    rng: random.Random = field(default_factory=lambda: random.Random(1))
    sent: collections.Counter = field(default_factory=collections.Counter)
    by_reason: collections.Counter = field(default_factory=collections.Counter)  # expected agent counts
    reasons_by_kind: dict = field(default_factory=dict)  # kind -> Counter(reason)
    variants: collections.Counter = field(default_factory=collections.Counter)  # sub-kinds worth counting

    def __post_init__(self):
        scen = self.scen
        self.addr = {a.id: (a.address[0], a.address[1]) for a in scen.agents}
        self.vport = self.addr[self.victim][1]
        self.m = scen.error_dim
        self.has_rf = registry.get(scen.law).has_rf
        self.dt_ns = int(round(scen.dt * 1e9))
        senders = sorted({scen.links[l].sender for l in scen.in_links(self.victim)})
        if not senders:
            raise ValueError(f"agent {self.victim} has no in-neighbour: nothing to spoof")
        self.src = senders[0]
        self.sport = self.addr[self.src][1]
        other = [l for l in scen.links if self.victim not in (l.sender, l.receiver)]
        self.mis = other[0] if other else None  # a link to somebody else, for misdirected datagrams
        ports = [self.vport] + ([self.addr[self.mis.receiver][1]] if self.mis else [])
        self.sniffer = Sniffer(ports)
        self.spoof = Spoofer()
        self.plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.plain.bind(("127.0.0.1", 0))
        self.plain.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.plain_addr = self.plain.getsockname()
        self.pool: collections.deque[Captured] = collections.deque()   # honest samples to the victim
        self.mis_pool: collections.deque[Captured] = collections.deque()
        self.epoch = None
        self.latest: Captured | None = None
        self.other_key = (b"not-the-deployment-key-" + os.urandom(8).hex().encode())
        self.ref = wire.Codec(self.key, self.m, self.has_rf, {i: a for i, a in self.addr.items() if i != self.victim},
                              self_id=self.victim, dt_ns=self.dt_ns)

    # -------------------------------------------------------------- capture
    def capture(self, window_s: float) -> int:
        n = 0
        for t, sp, dp, data in self.sniffer.read(window_s):
            f = unpack(data)
            if not isinstance(f, list) or len(f) < 8 or f[1] != wire.SAMPLE:
                continue
            c = Captured(t, sp, dp, data, f)
            if dp == self.vport and sp == self.sport:
                self.pool.append(c)
                self.latest = c
                self.epoch = f[6]
                n += 1
            elif self.mis is not None and sp == self.addr[self.mis.sender][1] and \
                    dp == self.addr[self.mis.receiver][1]:
                self.mis_pool.append(c)
        now = time.monotonic_ns()
        while self.pool and now - self.pool[0].t_ns > 1.6e9:
            self.pool.popleft()
        while len(self.mis_pool) > 200:
            self.mis_pool.popleft()
        return n

    def wait_running(self, min_t_s: float, timeout_s: float) -> float:
        """Until the in-neighbour's samples to the victim carry t >= min_t_s; returns that t."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.capture(0.05)
            if self.latest is not None and self.latest.fields[7] >= min_t_s * 1e9:
                return self.latest.fields[7] / 1e9
        raise TimeoutError(f"agent {self.victim} did not receive samples of t >= {min_t_s} s within {timeout_s} s")

    def exp_time_ns(self) -> int:
        """The experiment time now, from the freshest honest sample (loopback: ~0.1 ms behind)."""
        c = self.latest
        return c.fields[7] + (time.monotonic_ns() - c.t_ns)

    # -------------------------------------------------------------- sending
    def _note(self, kind: str, reason: str, data: bytes) -> None:
        self.sent[kind] += 1
        self.by_reason[reason] += 1
        self.reasons_by_kind.setdefault(kind, collections.Counter())[reason] += 1
        if len(self.sniffer.ignore) < 100_000:
            self.sniffer.ignore.add(data)

    def _expect(self, kind: str, data: bytes, src) -> str:
        """The reason of a stateless kind, checked against the reference decoder."""
        want = KIND_REASON[kind]
        self.ref.set_epoch(self.epoch)
        msg, got = self.ref.decode(data, src, self.exp_time_ns())
        if msg is not None:
            raise AssertionError(f"hostile.py bug: a {kind!r} datagram would be ACCEPTED: {data[:40].hex()}...")
        if isinstance(want, tuple):
            if got not in want:
                raise AssertionError(f"hostile.py bug: a {kind!r} datagram decodes as {got!r}, not one of {want}")
            return got
        if got != want:
            raise AssertionError(f"hostile.py bug: a {kind!r} datagram decodes as {got!r}, not {want!r}")
        return want

    def send_plain(self, kind: str, data: bytes, check: bool = True) -> None:
        reason = self._expect(kind, data, self.plain_addr) if check else KIND_REASON[kind]
        self.plain.sendto(data, ("127.0.0.1", self.vport))
        self._note(kind, reason, data)

    def send_spoofed(self, kind: str, data: bytes, sport: int | None = None, check: bool = True) -> None:
        sport = self.sport if sport is None else sport
        reason = self._expect(kind, data, ("127.0.0.1", sport)) if check else KIND_REASON[kind]
        self.spoof.send(data, sport, self.vport)
        self._note(kind, reason, data)

    # -------------------------------------------------------------- forgeries
    def _sample_fields(self, base: Captured | None = None) -> list:
        """Fields of a sample of the in-neighbour (from a capture, or made up), without the tag."""
        if base is not None:
            return list(base.fields[:-1])
        e = np.zeros(self.m).tobytes()
        f = [wire.VERSION, wire.SAMPLE, self.src, self.victim, wire.new_session(), self.rng.randrange(1 << 20),
             self.epoch or 1, (self.exp_time_ns() // self.dt_ns) * self.dt_ns, e, e]
        return f + ([e] if self.has_rf else [])

    def _vals(self, values) -> bytes:
        return np.asarray(values, dtype="<f8").tobytes()

    def round(self) -> None:
        """One round: a short capture, then a few datagrams of every kind still short of its target."""
        rng, key, m = self.rng, self.key, self.m
        self.capture(0.02)
        fresh = [c for c in self.pool if time.monotonic_ns() - c.t_ns < 40e6]
        need = {k: TARGET[k] - self.sent[k] for k in TARGET}
        per = 6

        def want(kind):
            return need[kind] > 0

        # replays first, while the captures are fresh (sequence distance small)
        if want("replayed") and fresh and self.latest is not None:
            for c in fresh[-per * 2:]:
                if self.latest.seq - c.seq < 150 and time.monotonic_ns() - c.t_ns > 3e6:
                    self.send_spoofed("replayed", c.data, check=False)
        if want("stale seq") and self.latest is not None:
            old = [c for c in self.pool if 0.45e9 < time.monotonic_ns() - c.t_ns < 1.5e9
                   and self.latest.seq - c.seq > 300]
            for c in rng.sample(old, min(per * 2, len(old))):
                self.send_spoofed("stale seq", c.data, check=False)
        base = fresh[-1] if fresh else self.latest
        if want("sender time off window") and base is not None:
            for _ in range(per):
                f = self._sample_fields(base)
                t = f[7]
                if t > 2.15e9 and rng.random() < 0.4:  # more than the 2 s window back, on the grid, >= 0
                    back = 2_100_000_000 + rng.randrange(0, t - 2_100_000_000 + 1, self.dt_ns)
                    f[7] = t - back
                    self.variants["time window: past"] += 1
                else:
                    f[7] = t + self.dt_ns * rng.choice([500, 1000, 10_000, 1_000_000_000])
                    self.variants["time window: future"] += 1
                self.send_spoofed("sender time off window", seal(key, f))
        if want("wrong run epoch") and base is not None:
            for _ in range(per):
                f = self._sample_fields(base)
                f[6] = (f[6] + rng.randrange(1, 1 << 32)) % (1 << 64) or 1
                self.send_spoofed("wrong run epoch", seal(key, f))
        if want("time off grid") and base is not None:
            for _ in range(per):
                f = self._sample_fields(base)
                f[7] += rng.randrange(1, self.dt_ns)
                self.send_spoofed("time off grid", seal(key, f))
        if want("misdirected") and self.mis_pool:
            for c in list(self.mis_pool)[-per:]:
                self.send_spoofed("misdirected", c.data, sport=c.sport)
            self.mis_pool.clear()
        if want("random bytes"):
            for _ in range(per * 3):
                n = rng.randint(1, 600)
                self.send_plain("random bytes", rng.randbytes(n))
        if want("empty"):
            for _ in range(per):
                self.send_plain("empty", b"")
        if want("truncated") and base is not None:
            for _ in range(per):
                d = rng.choice(list(self.pool)[-50:]).data
                self.send_spoofed("truncated", d[:rng.randint(1, len(d) - 1)])
        if want("oversized") and base is not None:
            for _ in range(per):
                d = base.data
                big = self.sent["oversized"] % 6 == 0
                pad = rng.randint(60_000 - len(d), 64_000 - len(d)) if big else rng.randint(513 - len(d), 1400)
                self.send_plain("oversized", d + rng.randbytes(pad))
        if want("trailing bytes") and base is not None:
            for _ in range(per):
                self.send_spoofed("trailing bytes", base.data + rng.randbytes(rng.randint(1, 8)))
        if want("wrong types (header)"):
            for i in range(per):
                f = self._sample_fields(base)
                j = rng.choice([1, 2, 3, 4, 5])
                f[j] = rng.choice([str(f[j]), float(f[j]) + 0.5, b"\x01", [f[j]], None, True])
                if j == 1 and isinstance(f[j], bool):
                    f[j] = "1"
                self.send_plain("wrong types (header)", seal(key, f))
        if want("wrong types (payload)"):
            for _ in range(per):
                f = self._sample_fields(base)
                j = rng.choice([6, 7, 8, 9])
                if j in (6, 7):
                    f[j] = rng.choice([str(f[j]), float(f[j]), None, b"\x00" * 8])
                else:
                    f[j] = rng.choice([[0.0] * m, "0" * 8 * m, 0.0, None])
                self.send_spoofed("wrong types (payload)", seal(key, f))
        if want("NaN / inf"):
            for _ in range(per):
                f = self._sample_fields(base)
                v = np.frombuffer(f[8 + rng.randrange(2)], dtype="<f8").copy()
                v[rng.randrange(m)] = rng.choice([math.nan, math.inf, -math.inf])
                f[8 + rng.randrange(2)] = v.tobytes()
                if all(math.isfinite(x) for b in f[8:] for x in np.frombuffer(b, dtype="<f8")):
                    f[8] = self._vals([math.nan] * m)
                self.send_spoofed("NaN / inf", seal(key, f))
        if want("wrong dimension"):
            for _ in range(per):
                f = self._sample_fields(base)
                r = rng.random()
                if r < 0.4:
                    f[8] = self._vals([0.1] * (m + 1))
                elif r < 0.7 and m > 1:
                    f[9] = self._vals([0.1] * (m - 1))
                else:  # one value array too many (or too few)
                    f = f + [self._vals([0.0] * m)] if not self.has_rf else f[:-1]
                self.send_spoofed("wrong dimension", seal(key, f))
        if want("absurd magnitude"):
            for _ in range(per):
                f = self._sample_fields(base)
                v = np.frombuffer(f[8], dtype="<f8").copy()
                v[rng.randrange(m)] = rng.choice([-1, 1]) * 10.0 ** rng.uniform(7, 300)
                f[8] = v.tobytes()
                self.send_spoofed("absurd magnitude", seal(key, f))
        if want("bad tag") and base is not None:
            for _ in range(per):
                d = bytearray(rng.choice(list(self.pool)[-50:]).data)
                if rng.random() < 0.5:
                    d[len(d) - 1 - rng.randrange(TAG_LEN)] ^= 1 << rng.randrange(8)
                else:  # a byte of the e blob (structure intact, content changed)
                    # the blobs end at the tag's bin header: counted from the end, not searched for (a
                    # search for c4 <8m> found it inside the random tag or session bytes now and then)
                    blob = len(d) - (TAG_LEN + 2) - (3 if self.has_rf else 2) * (2 + 8 * m)
                    if blob >= 0 and d[blob] == 0xC4 and d[blob + 1] == 8 * m:
                        d[blob + 2 + rng.randrange(8 * m)] ^= 1 << rng.randrange(8)
                    else:  # not a sample of this layout (a captured control message): flip a tag byte
                        d[len(d) - 1 - rng.randrange(TAG_LEN)] ^= 1 << rng.randrange(8)
                self.send_spoofed("bad tag", bytes(d))
        if want("wrong key"):
            for _ in range(per):
                self.send_spoofed("wrong key", seal(self.other_key, self._sample_fields(base)))
        if want("unknown sender"):
            for _ in range(per):
                f = self._sample_fields(base)
                f[2] = rng.choice([99, 1000, 2 ** 31 - 1, 0]) if all(a.id != 0 for a in self.scen.agents) else 99
                self.send_plain("unknown sender", seal(key, f))
        if want("own sender id"):
            for _ in range(per):
                f = self._sample_fields(base)
                f[2] = self.victim
                self.send_plain("own sender id", seal(key, f))
        if want("wrong version"):
            for _ in range(per):
                f = self._sample_fields(base)
                f[0] = rng.choice([0, 2, 3, 127])
                self.send_plain("wrong version", seal(key, f))
        if want("unknown kind"):
            for _ in range(per):
                f = self._sample_fields(base)
                f[1] = rng.choice([0, 7, 42, 127])
                self.send_plain("unknown kind", seal(key, f))
        if want("spoofed id, wrong port"):
            for _ in range(per):
                self.send_plain("spoofed id, wrong port", seal(key, self._sample_fields(base)))

    def done(self) -> bool:
        return all(self.sent[k] >= TARGET[k] for k in TARGET)

    def fire(self, until_exp_s: float, pause_s: float = 0.03) -> None:
        """Rounds until every kind reached its target or the experiment time reaches ``until_exp_s``."""
        while not self.done() and self.exp_time_ns() < until_exp_s * 1e9:
            self.round()
            time.sleep(pause_s)

    def close(self) -> None:
        self.sniffer.close()
        self.spoof.close()
        self.plain.close()


# ============================================================================ accounting

@dataclass
class Accounting:
    rows: list            # (kind, sent, rejected, reason, got through)
    reasons: list         # (reason, expected, stop event count, rejected-event count)
    extra: dict           # reasons the agent counted that we did not send (honest drops)
    ok: bool


def account(sent: collections.Counter, by_reason: collections.Counter, reason_of: dict, stop_detail: dict,
            rejected_events: list[dict]) -> Accounting:
    """Match what was sent against the victim's stop-event ``reject_reasons`` and ``rejected`` events.

    The agent counts per reason, not per kind: a kind counts as wholly rejected when the agent's count
    of its reason equals what we sent with that reason over all kinds (it cannot be more unless honest
    traffic was dropped too, which ``extra`` / the per-reason lines show)."""
    stop_counts = collections.Counter(stop_detail.get("reject_reasons", {}))
    ev_counts = collections.Counter()
    for e in rejected_events:
        ev_counts.update(e["detail"]["counts"])
    reasons = []
    short = {}
    for r in sorted(by_reason, key=lambda r: (-by_reason[r], r)):
        reasons.append((r, by_reason[r], stop_counts.get(r, 0), ev_counts.get(r, 0)))
        short[r] = max(0, by_reason[r] - stop_counts.get(r, 0))
    rows = []
    for kind, _, _, _ in KINDS:
        n = sent.get(kind, 0)
        rs = reason_of.get(kind, {})
        lost = sum(min(short.get(r, 0), c) for r, c in rs.items())
        label = ", ".join(sorted(rs)) if len(rs) <= 2 else f"{len(rs)} pre-tag reasons ({', '.join(sorted(rs))})"
        rows.append((kind, n, n - lost, label or "-", lost))
    extra = {r: c - by_reason.get(r, 0) for r, c in stop_counts.items() if c > by_reason.get(r, 0)}
    ok = all(lost == 0 for *_, lost in rows) and not extra and all(n > 0 for _, n, *_ in rows) and \
        stop_counts == ev_counts
    return Accounting(rows, reasons, extra, ok)


def format_table(acc: Accounting) -> str:
    w = max(len(r[0]) for r in acc.rows)
    lines = [f"{'kind':<{w}}  {'sent':>5}  {'rejected':>8}  {'got through':>11}  reason (as the agent logs it)",
             f"{'-' * w}  {'-' * 5}  {'-' * 8}  {'-' * 11}  {'-' * 40}"]
    for kind, n, rej, reason, lost in acc.rows:
        lines.append(f"{kind:<{w}}  {n:>5}  {rej:>8}  {lost:>11}  {reason}")
    tot = sum(r[1] for r in acc.rows)
    lines.append(f"{'total':<{w}}  {tot:>5}  {sum(r[2] for r in acc.rows):>8}  {sum(r[4] for r in acc.rows):>11}")
    lines += ["", f"{'reason':<28}  {'sent':>5}  {'stop event':>10}  {'rejected events':>15}"]
    for r, exp, stop, ev in acc.reasons:
        lines.append(f"{r:<28}  {exp:>5}  {stop:>10}  {ev:>15}")
    if acc.extra:
        lines.append(f"honest datagrams dropped too (not sent by us): {acc.extra}")
    return "\n".join(lines)


# ============================================================================ a whole run

def _free_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


#: the watchdog of an experiment whose agents run without real-time priority (``run_experiment``): the live
#: tests' (``tests/livehelpers.py``), 50 % of ticks, which a stuck loop still trips; a loaded 2-core machine
#: makes 10 % of ticks late without anything being wrong (a busy-core suite run stopped all three agents
#: of this experiment within 1.1 s, before any hostile datagram, on the default 100 per 1000 ticks)
NO_REALTIME_WATCHDOG_OVERRUNS = 500


def write_config(src: str | Path, out_dir: Path, *, key: bool, duration: float,
                 watchdog_overruns: int | None = None) -> Path:
    """A copy of ``src`` on free loopback ports (simulated devices), with ``network.key_env`` if ``key``,
    and ``network.watchdog_overruns`` if given (else the config's own)."""
    data = yaml.safe_load(Path(src).read_text())
    for a, port in zip(data["agents"], _free_ports(len(data["agents"]))):
        a["address"] = f"127.0.0.1:{port}"
        a.pop("device", None)
    dev = dict(data.get("device") or {})
    dev["type"] = "sim"
    for k in ("library", "name"):
        dev.pop(k, None)
    data["device"] = dev
    data["duration"] = duration
    net = dict(data.get("network") or {})
    net.pop("key_file", None)
    net.pop("key_env", None)
    if key:
        net["key_env"] = KEY_ENV
    if watchdog_overruns is not None:
        net["watchdog_overruns"] = int(watchdog_overruns)
    data["network"] = net
    path = out_dir / f"hostile-{Path(src).stem}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@dataclass
class Result:
    config: Path
    logs: dict            # agent id -> log path
    codes: dict           # agent id -> exit code
    stderr: dict
    attack: Attack
    accounting: Accounting
    stop: dict            # the victim's stop event detail
    udp_drops: int | None
    fire_window: tuple    # experiment times (s) of the first and last hostile datagram


def run_experiment(out_dir: str | Path, *, config: str | Path = "configs/ch3_exp.yaml", victim: int = 2,
                   duration: float = 6.0, key: bool = True, seed: int = 1, start_at: float = 2.2,
                   quiet_tail: float = 1.8, echo=None) -> Result:
    """Start every agent of ``config``, attack ``victim`` from ``start_at`` s until ``duration - quiet_tail``
    (the tail leaves the victim's once-a-second ``rejected`` event time to report the last ones), account.
    ``start_at`` > 2 s lets samples be sent from more than the receiver's 2 s window in the past."""
    from elsync_rt.log.reader import read_log

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = write_config(config, out_dir, key=key, duration=duration,
                       watchdog_overruns=NO_REALTIME_WATCHDOG_OVERRUNS)  # the agents run --no-realtime
    scen = cfgmod.load(cfg)
    env = dict(os.environ)
    secret = os.urandom(24).hex()
    if key:
        env[KEY_ENV] = secret
    logs = {a.id: out_dir / f"hostile-agent{a.id}.mcap" for a in scen.agents}
    procs = {}
    attack = None
    try:
        attack = Attack(scen, victim, secret.encode() if key else b"", rng=random.Random(seed))
        for a in scen.agents:
            cmd = [sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg), "--id", str(a.id),
                   "--out", str(logs[a.id]), "--duration", str(duration), "--no-realtime"]
            procs[a.id] = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                           env=env)
        attack.wait_running(start_at, timeout_s=60.0)
        drops0 = udp_drops(attack.vport)
        t_first = attack.exp_time_ns() / 1e9
        attack.fire(duration - quiet_tail)
        t_last = attack.exp_time_ns() / 1e9
        drops1 = udp_drops(attack.vport)
        if echo:
            echo(f"fired {sum(attack.sent.values())} hostile datagrams at agent {victim} "
                 f"from t = {t_first:.2f} s to {t_last:.2f} s")
    finally:
        codes, errs = {}, {}
        for i, p in procs.items():
            try:
                _, err = p.communicate(timeout=duration + 60)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
            codes[i], errs[i] = p.returncode, err
        if attack is not None:
            attack.close()
    log = read_log(logs[victim])
    ev = list(log.topics[f"/agent/{victim}/events"].messages)
    stop = [e for e in ev if e["kind"] == "stop"][-1]["detail"]
    acc = account(attack.sent, attack.by_reason, attack.reasons_by_kind, stop,
                  [e for e in ev if e["kind"] == "rejected"])
    drops = None if drops0 is None or drops1 is None else drops1 - drops0
    return Result(cfg, logs, codes, errs, attack, acc, stop, drops, (t_first, t_last))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[2] / "configs" / "ch3_exp.yaml"))
    ap.add_argument("--victim", type=int, default=2)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--no-key", action="store_true", help="no network key in the config (empty key, loopback)")
    ap.add_argument("--out", default=None, help="folder for the config copy and the logs (default: a temp dir)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    import tempfile

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hostile-"))
    res = run_experiment(out, config=args.config, victim=args.victim, duration=args.duration,
                         key=not args.no_key, seed=args.seed, echo=print)
    print(f"scenario {res.config} ({'with a deployment key' if not args.no_key else 'no key (loopback)'}), "
          f"victim agent {args.victim}, logs in {out}")
    print(format_table(res.accounting))
    if res.attack.variants:
        print("of which: " + ", ".join(f"{k} {v}" for k, v in sorted(res.attack.variants.items())))
    print(f"victim: exit {res.codes[args.victim]}, stop reason {res.stop.get('reason')!r}, "
          f"{res.stop.get('ticks')} ticks, received {res.stop.get('received')} samples, "
          f"kernel UDP drops during the attack: {res.udp_drops}")
    bad = {i: c for i, c in res.codes.items() if c != 0}
    if bad:
        print(f"agents that did not exit 0: {bad}", file=sys.stderr)
    return 0 if res.accounting.ok and not bad else 1


if __name__ == "__main__":
    sys.exit(main())
