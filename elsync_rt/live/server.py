"""The live aggregator: one process per machine that serves every connected log writer on one Foxglove server.

    python -m elsync_rt.live.server --listen NAME --host 127.0.0.1 --port 8765

Log writer processes (``live.forward``) connect to the abstract Unix socket ``NAME`` and send their
schemas, channels and message batches; the aggregator creates one Foxglove channel per topic with the
log's own JSON schema (two writers announcing the same topic and schema share it: ``/config``) and logs
every message with its log time. It runs at a low priority (nice 10) beside the loops: under load it
falls behind, its socket fills and the writers drop (and count) batches, which slows nobody.

The server is read-only: no client publishing, parameters or services are advertised. A client that
reads too slowly loses the oldest data messages of its own outbox (the SDK's ``message_backlog_size``);
the aggregator counts the SDK's "outbox full" notices and prints them, with its message counts, when it
stops (SIGTERM / SIGINT, or its parent process gone).

Start-up protocol (``start_aggregator``): the process prints ``ready PORT`` on stdout once it listens
on both sockets, or ``error: REASON`` and exits 2 (port in use, bad address).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque

from .forward import RECORD, abstract_address

RECV_BYTES = 1 << 20
DRAIN_S = 3.0  # after SIGTERM: at most this long to serve what is still queued
STOP_S = 2.0  # then at most this long for the SDK to close its clients' connections


class _OutboxCounter(logging.Handler):
    """Counts the SDK's notices that a client's outbox overflowed (it drops that client's oldest messages)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.count = 0

    def emit(self, record) -> None:
        if "outbox" in record.getMessage():
            self.count += 1


class _Source:
    """One connected log writer: its schema and channel tables (its ids -> Foxglove channels)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.schemas: dict[int, tuple[str, str, str]] = {}
        self.channels: dict[int, tuple] = {}  # its channel id -> (SDK channel base, latched deque or None)
        self.unknown = 0


class Aggregator:
    """Serve what writers send to ``listen`` on a Foxglove WebSocket server at ``host:port``."""

    def __init__(self, listen: str, host: str, port: int, name: str = "elsync live") -> None:
        import foxglove
        from foxglove.websocket import ServerListener

        self.fox = foxglove
        self.listen = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.listen.bind(abstract_address(listen))
        self.listen.listen(64)
        self.listen.setblocking(False)
        self.outbox = _OutboxCounter()
        sdk_log = logging.getLogger("foxglove")
        sdk_log.addHandler(self.outbox)
        sdk_log.setLevel(logging.INFO)
        sdk_log.propagate = False
        if os.environ.get("ELSYNC_LIVE_SDK_LOG"):  # debugging: the SDK's own log on stderr
            sdk_log.addHandler(logging.StreamHandler(sys.stderr))
        foxglove.set_log_level(logging.INFO)
        logging.getLogger().handlers[:] = [h for h in logging.getLogger().handlers
                                           if not isinstance(h, logging.StreamHandler)]
        self.channels: dict[tuple, object] = {}  # (topic, schema name, data, encoding) -> Channel
        self.latched: dict[int, deque] = {}  # channel id -> its last messages, re-sent on a subscription
        self.resend: deque = deque()
        agg = self

        class _Listener(ServerListener):
            def on_subscribe(self, client, channel) -> None:  # SDK thread: only queue the work
                if channel.id in agg.latched:
                    agg.resend.append(channel.id)

        self.server = foxglove.start_server(name=name, host=host, port=port, server_listener=_Listener(),
                                            capabilities=[], session_id=uuid.uuid4().hex)
        self.port = self.server.port
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listen, selectors.EVENT_READ, None)
        self.sources = 0
        self.messages = 0
        self.stop = False

    def _channel(self, topic: str, schema: tuple[str, str, str], message_encoding: str):
        key = (topic, *schema, message_encoding)
        ch = self.channels.get(key)
        if ch is None:
            name, enc, data = schema
            ch = self.fox.Channel(topic, schema=self.fox.Schema(name=name, encoding=enc, data=data.encode()),
                                  message_encoding=message_encoding)
            self.channels[key] = ch
            if topic == "/config":  # once per writer at the start: a late client would never see it
                self.latched[ch.id()] = deque(maxlen=16)
        return ch

    def _packet(self, src: _Source, mv: memoryview) -> None:
        """Apply one packet (a view of the receive buffer, valid until the next receive)."""
        kind = bytes(mv[:1])
        if kind == b"M":
            p = mv
            n = len(mv)
            q = 1
            unpack = RECORD.unpack_from
            chans = src.channels
            while q + RECORD.size <= n:
                cid, t, ln = unpack(p, q)
                q += RECORD.size
                target = chans.get(cid)
                if target is None:
                    src.unknown += 1
                else:
                    data = bytes(mv[q:q + ln])
                    target[0].log(data, t)
                    if target[1] is not None:
                        target[1].append((data, t))
                    self.messages += 1
                q += ln
        elif kind == b"S":
            sid, name, enc, data = json.loads(bytes(mv[1:]))
            src.schemas[int(sid)] = (name, enc, data)
        elif kind == b"C":
            cid, topic, sid, menc = json.loads(bytes(mv[1:]))
            schema = src.schemas.get(int(sid), ("", "", ""))
            ch = self._channel(topic, schema, menc)
            src.channels[int(cid)] = (ch.base, self.latched.get(ch.id()))

    def run(self) -> None:
        parent = os.getppid()
        self._buf = bytearray(RECV_BYTES)  # one receive buffer for every packet (no allocation per receive)
        self._view = memoryview(self._buf)
        while not self.stop:
            self._poll(0.2)
            while self.resend:
                cid = self.resend.popleft()
                for ch in self.channels.values():
                    if ch.id() == cid:
                        for data, t in list(self.latched.get(cid, ())):
                            ch.base.log(data, t)
            if os.getppid() != parent:  # whoever started us is gone: nobody will stop us
                break
        # stopped (the run is over): serve what the writers sent before they closed, for a bounded time
        t_end = time.monotonic() + DRAIN_S
        while self._poll(0.05) and time.monotonic() < t_end:
            pass
        self.close()

    def _poll(self, timeout: float) -> bool:
        """Accept writers and apply the packets waiting on their sockets; True if there were any."""
        got = False
        buf, view = self._buf, self._view
        for key, _ev in self.sel.select(timeout=timeout):
            got = True
            if key.data is None:
                try:
                    s, _ = self.listen.accept()
                except BlockingIOError:
                    continue
                s.setblocking(False)
                self.sel.register(s, selectors.EVENT_READ, _Source(s))
                self.sources += 1
                continue
            src = key.data
            for _ in range(64):  # bounded: one busy writer must not starve the others
                try:
                    n = src.sock.recv_into(buf)
                except BlockingIOError:
                    break
                except OSError:
                    n = 0
                if not n:
                    self.sel.unregister(src.sock)
                    src.sock.close()
                    break
                try:
                    self._packet(src, view[:n])
                except (ValueError, KeyError, TypeError, UnicodeDecodeError):
                    src.unknown += 1  # a malformed packet: skip it, keep serving
        return got

    def close(self) -> None:
        print(f"elsync live: served {self.messages} messages from {self.sources} log writers on port "
              f"{self.port}; client outbox overflows (the SDK dropped that client's oldest messages): "
              f"{self.outbox.count}", file=sys.stderr, flush=True)
        # the SDK's stop waits for every client's connection to close, which a client that does not
        # read never does: give it STOP_S, then the process exits anyway (main: os._exit)
        t = threading.Thread(target=self._stop_server, daemon=True)
        t.start()
        t.join(STOP_S)

    def _stop_server(self) -> None:
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m elsync_rt.live.server")
    ap.add_argument("--listen", required=True, help="abstract Unix socket name the log writers connect to")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--name", default="elsync live")
    ap.add_argument("--nice", type=int, default=10)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group: the CLI stops us when done
    try:
        os.nice(a.nice)
    except OSError:
        pass
    try:
        agg = Aggregator(a.listen, a.host, a.port, a.name)
    except Exception as exc:  # noqa: BLE001 - one line for the CLI, which exits 2
        print(f"error: {' '.join(str(exc).split())}", flush=True)
        return 2

    def _term(signum, frame):
        agg.stop = True

    signal.signal(signal.SIGTERM, _term)
    print(f"ready {agg.port}", flush=True)
    agg.run()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # not the interpreter's exit: the SDK's atexit shutdown can wait on a stalled client too


class AggregatorProcess:
    """Handle of an aggregator started by ``start_aggregator``."""

    def __init__(self, proc: subprocess.Popen, listen: str, host: str, port: int) -> None:
        self.proc, self.listen, self.host, self.port = proc, listen, host, port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def stop(self, timeout: float = 10.0) -> int | None:
        """Stop it (SIGTERM) and wait; returns its exit code. Its summary line goes to our stderr."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


class AggregatorError(RuntimeError):
    """The aggregator could not start (its one-line reason)."""


def start_aggregator(host: str, port: int, *, name: str = "elsync live", timeout_s: float = 30.0,
                     stderr=None) -> AggregatorProcess:
    """Start an aggregator process and wait until it serves; AggregatorError with its reason if it cannot."""
    listen = f"elsync-live-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "elsync_rt.live.server", "--listen", listen, "--host", host, "--port", str(port),
           "--name", name]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    line = ""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not line:
        if sel.select(timeout=max(0.0, t_end - time.monotonic())):
            line = proc.stdout.readline() or "error: the live server exited during start-up"
    sel.close()
    if line.startswith("ready "):
        return AggregatorProcess(proc, listen, host, int(line.split()[1]))
    if proc.poll() is None:
        proc.kill()
    proc.wait(5)
    reason = line.strip().removeprefix("error: ") or f"the live server did not start within {timeout_s:g} s"
    raise AggregatorError(reason)


if __name__ == "__main__":
    sys.exit(main())
