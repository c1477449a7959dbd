"""A small Foxglove WebSocket client for the tests (the ``websockets`` package, subprotocol foxglove.sdk.v1).

Only what the tests need: connect (retrying until the server listens), read serverInfo and
advertisements, subscribe to topics by name, receive message data (opcode 1: u32 subscription id,
u64 log time, payload), send playback control requests (opcode 3).
"""
from __future__ import annotations

import json
import struct
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 1
OP_TIME = 2
OP_PLAYBACK_CONTROL = 3  # client -> server


class FoxClient:
    def __init__(self, url: str, timeout_s: float = 60.0, **kw) -> None:
        t_end = time.monotonic() + timeout_s
        while True:
            try:
                self.ws = connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=5, **kw).__enter__()
                break
            except (OSError, TimeoutError):
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.1)
        self.server_info = None
        self.channels: dict[int, dict] = {}  # channel id -> advertisement
        self.by_topic: dict[str, dict] = {}
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.messages: dict[str, list[tuple[int, bytes]]] = {}  # topic -> [(log time, payload)]
        self.times: list[int] = []  # Time messages
        self.json_ops: list[dict] = []  # other JSON messages (status, playbackState if JSON, ...)
        self.binary_ops: list[tuple[int, bytes]] = []  # other binary messages (opcode, body)
        self._next_sub = 1
        self.closed = False  # the server closed the connection (it stopped)

    def close(self) -> None:
        self.ws.close()

    def handle(self, m) -> None:
        if isinstance(m, str):
            d = json.loads(m)
            op = d.get("op")
            if op == "serverInfo":
                self.server_info = d
            elif op == "advertise":
                for c in d["channels"]:
                    self.channels[c["id"]] = c
                    self.by_topic.setdefault(c["topic"], c)
            else:
                self.json_ops.append(d)
            return
        op = m[0]
        if op == OP_MESSAGE_DATA:
            sub, t = struct.unpack_from("<IQ", m, 1)
            self.messages.setdefault(self.subs.get(sub, "?"), []).append((t, bytes(m[13:])))
        elif op == OP_TIME:
            self.times.append(struct.unpack_from("<Q", m, 1)[0])
        else:
            self.binary_ops.append((op, bytes(m[1:])))

    def pump(self, seconds: float) -> None:
        """Receive and handle messages for ``seconds`` (or until the server closes the connection)."""
        self.wait_for(lambda: False, seconds)

    def wait_for(self, pred, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while not pred():
            left = t_end - time.monotonic()
            if left <= 0 or self.closed:
                return False
            try:
                self.handle(self.ws.recv(timeout=min(left, 0.5)))
            except TimeoutError:
                pass
            except ConnectionClosed:
                self.closed = True
        return True

    def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sid = self._next_sub
            self._next_sub += 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.by_topic[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def playback(self, command: str, speed: float = 1.0, seek_ns: int | None = None, request_id: str = "r") -> None:
        rid = request_id.encode()
        self.ws.send(struct.pack("<BBfBQI", OP_PLAYBACK_CONTROL, 0 if command == "play" else 1, speed,
                                 seek_ns is not None, seek_ns or 0, len(rid)) + rid)
