"""The log writer process's side of the live view: hand every written message to the aggregator, never wait.

Runs inside the log writer process (``log.async_writer``), not in the loop; the aggregator
(``elsync_rt.live.server``) reads its packets (``RECORD``, ``abstract_address``). ``LiveTee`` wraps the
writer's :class:`~elsync_rt.log.writer.McapLogWriter`: each schema, channel and message goes to the file
first, then is queued for the aggregator; ``pump()`` (once per poll of the pipe, every ~20 ms) sends the
queue as a few packets on a Unix SOCK_SEQPACKET connection with MSG_DONTWAIT.

Why SEQPACKET: it keeps message boundaries (a packet is a batch of whole messages), a connected pair is
limited by the sender's buffer in bytes rather than by ``net.unix.max_dgram_qlen`` (10 datagrams) as an
unconnected datagram socket is, the aggregator sees EOF when a writer dies, and a send to a dead
aggregator fails at once (EPIPE / ECONNRESET) instead of vanishing.

Never waiting: a send that would block drops that packet's messages (counted in ``dropped``); schema and
channel packets are kept and sent first at the next pump (data waits behind them, dropped, until they are
through), so the aggregator always knows a channel before its messages. If the aggregator is not there
or goes away, the messages are dropped and counted, and the forwarder reconnects every
``RECONNECT_S`` (re-announcing every schema and channel); the log and the loop do not notice.

Packets (first byte):
  ``S`` + JSON ``[schema id, name, encoding, data]``
  ``C`` + JSON ``[channel id, topic, schema id, message encoding]``
  ``M`` + records ``u16 channel id, u64 log_time_ns, u32 length, data`` (little-endian), in write order.
"""
from __future__ import annotations

import errno
import json
import socket
import struct
import time

__all__ = ["LiveForwarder", "LiveTee", "abstract_address", "RECORD"]

RECORD = struct.Struct("<HQI")
MAX_PACKET = 48 * 1024  # bytes of one data packet (a few per pump at 1 kHz)
SNDBUF = 1 << 20  # asked for; the kernel caps it at net.core.wmem_max (212992 by default)
RECONNECT_S = 1.0


def abstract_address(name: str) -> bytes:
    """The Linux abstract-namespace address of ``name`` (no file to create or remove)."""
    return b"\0" + name.encode()


class LiveForwarder:
    """Non-blocking, counting sender of schemas, channels and message batches to the aggregator ``name``."""

    def __init__(self, name: str, *, max_packet: int = MAX_PACKET) -> None:
        self.name = name
        self.max_packet = int(max_packet)
        self.sock: socket.socket | None = None
        self.sent = 0  # messages handed to the socket
        self.dropped = 0  # messages not handed (socket full, aggregator absent or gone)
        self.dropped_packets = 0
        self.connects = 0
        self.reason = "not connected yet"  # why the last connection ended or failed
        self.changes: list[tuple[str, str]] = []  # ("up" | "down", reason), for the owner to log
        self._announce: list[bytes] = []  # every schema and channel packet, re-sent on (re)connect
        self._ctl: list[bytes] = []  # control packets still to send, in order
        self._packets: list[bytearray] = []
        self._counts: list[int] = []
        self._next_try = 0.0
        self._connect()

    # ------------------------------------------------------------- queueing
    def schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        self._control(b"S" + json.dumps([sid, name, encoding, bytes(data).decode("utf-8")]).encode())

    def channel(self, cid: int, topic: str, sid: int, message_encoding: str) -> None:
        self._control(b"C" + json.dumps([cid, topic, sid, message_encoding]).encode())

    def message(self, cid: int, log_time_ns: int, data) -> None:
        n = len(data)
        if self._packets and len(self._packets[-1]) + RECORD.size + n <= self.max_packet:
            p = self._packets[-1]
            self._counts[-1] += 1
        else:
            p = bytearray(b"M")
            self._packets.append(p)
            self._counts.append(1)
        p += RECORD.pack(cid, log_time_ns, n)
        p += data

    def _control(self, packet: bytes) -> None:
        self._announce.append(packet)
        self._ctl.append(packet)

    # -------------------------------------------------------------- sending
    def pump(self) -> None:
        """Send what is queued without ever blocking; drop (and count) what does not fit."""
        packets, counts = self._packets, self._counts
        self._packets, self._counts = [], []
        if self.sock is None and time.monotonic() >= self._next_try:
            self._connect()
        i = 0
        if self.sock is not None:
            while self._ctl:
                if not self._send(self._ctl[0]):
                    break
                self._ctl.pop(0)
            if not self._ctl:
                while i < len(packets) and self._send(packets[i]):
                    self.sent += counts[i]
                    i += 1
        for k in range(i, len(packets)):
            self.dropped += counts[k]
            self.dropped_packets += 1

    def _send(self, packet) -> bool:
        try:
            self.sock.send(packet, socket.MSG_DONTWAIT)
            return True
        except BlockingIOError:
            return False
        except OSError as exc:  # EPIPE, ECONNRESET, EMSGSIZE (one message larger than the buffer)
            if exc.errno == errno.EMSGSIZE:  # one message larger than the socket's buffer: drop this packet
                return False
            self._down(f"{type(exc).__name__}: {exc.strerror or exc}")
            return False

    def _connect(self) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
            except OSError:
                pass
            s.connect(abstract_address(self.name))
        except OSError as exc:
            s.close()
            self._next_try = time.monotonic() + RECONNECT_S
            self.reason = f"cannot connect to the live server: {exc.strerror or exc}"
            return
        s.setblocking(False)
        self.sock = s
        self.connects += 1
        self._ctl = list(self._announce)  # a new aggregator knows nothing of us yet
        self.changes.append(("up", f"connected to the live server ({self.connects})"))

    def _close_socket(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None

    def _down(self, reason: str) -> None:
        self._close_socket()
        self.reason = reason
        self._next_try = time.monotonic() + RECONNECT_S
        self.changes.append(("down", reason))

    def close(self) -> None:
        self.pump()
        self._close_socket()

    def stats(self) -> dict:
        return {"dropped": self.dropped, "sent": self.sent, "dropped_packets": self.dropped_packets,
                "connects": self.connects, "connected": self.sock is not None,
                "reason": None if self.sock is not None else self.reason}


class LiveTee:
    """A McapLogWriter that also forwards every schema, channel and message to a :class:`LiveForwarder`.

    The file is written first and exactly as without the tee; only ``write``, ``add_schema``,
    ``add_channel`` (and ``add_topic``, through them) are intercepted, the rest is the writer's."""

    def __init__(self, writer, forwarder: LiveForwarder, events_topic: str | None = None) -> None:
        self._w = writer
        self.fwd = forwarder
        self.events_topic = events_topic
        self.last_t = 0
        self._schema_of: dict[int, tuple] = {}

    def __getattr__(self, name):
        return getattr(self._w, name)

    @property
    def channels(self) -> dict:
        return self._w.channels

    def add_schema(self, name: str, schema, encoding: str = "jsonschema") -> int:
        sid = self._w.add_schema(name, schema, encoding=encoding)
        data = self._w._schemas[sid - 1][3]
        self.fwd.schema(sid, name, encoding, data)
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "json", metadata=None) -> int:
        cid = self._w.add_channel(topic, schema_id, message_encoding=message_encoding, metadata=metadata)
        self.fwd.channel(cid, topic, schema_id, message_encoding)
        return cid

    def add_topic(self, topic: str, schema_name: str, schema, metadata=None) -> int:
        from .encode import encode

        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        for sid, name, _enc, d in self._w._schemas:
            if name == schema_name and d == data:
                break
        else:
            sid = self.add_schema(schema_name, data)
        return self.add_channel(topic, sid, metadata=metadata)

    def write(self, channel_id: int, log_time_ns: int, data) -> None:
        self._w.write(channel_id, log_time_ns, data)  # raises for an unknown channel: nothing forwarded
        self.fwd.message(channel_id, log_time_ns, data)
        if log_time_ns > self.last_t:
            self.last_t = log_time_ns

    def pump(self) -> None:
        """Send the queue; log the connection's ups and downs as ``live`` events (file and stream).

        The events go out once the agent has registered its events topic: a channel registered here
        while the agent is still registering its own would shift the channel ids the agent counts."""
        if self.fwd.changes and (self.events_topic or "/log/events") in self._w.channels:
            changes, self.fwd.changes = self.fwd.changes, []
            for state, reason in changes:
                self.event("live", {"state": state, "reason": reason})
        self.fwd.pump()

    def event(self, kind: str, detail: dict, *, final: bool = False) -> bool:
        """Write an event at the last log time; registers the events topic only if ``final`` (at the end)."""
        from .encode import encode
        from .schema import event, schema_for_topic

        topic = self.events_topic or "/log/events"
        cid = self._w.channels.get(topic)
        if cid is None:
            if not final:
                return False
            name, sch = schema_for_topic("/agent/0/events")
            cid = self.add_topic(topic, name, sch)
        self.write(cid, self.last_t, encode(event(self.last_t * 1e-9, kind, detail)))
        return True
