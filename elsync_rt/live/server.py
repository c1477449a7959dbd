"""The live aggregator: one process per machine that serves every connected log writer on one Foxglove server.

    python -m elsync_rt.live.server --listen NAME --host 127.0.0.1 --port 8765

Log writer processes (``log.liveforward``) connect to the abstract Unix socket ``NAME`` and send their
schemas, channels and message batches; the aggregator creates one Foxglove channel per topic with the
log's own JSON schema (two writers announcing the same topic and schema share it: ``/config``) and logs
every message with its log time. It runs at a low priority (nice 10) beside the loops: under load it
falls behind, its socket fills and the writers drop (and count) batches, which slows nobody.

The server is read-only (no client publishing, parameters or services advertised) unless it is given the
config's ``live.tunable`` keys (``--tunable JSON``): then it advertises Foxglove's parameters capability,
one parameter per key, and sends accepted changes to the agents' loops (``live.tune``). A client that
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

from . import tune
from ..log.liveforward import RECORD, abstract_address

RECV_BYTES = 1 << 20
DRAIN_S = 3.0  # after SIGTERM: at most this long to serve what is still queued
STOP_S = 2.0  # then at most this long for the SDK to close its clients' connections
ANSWER_S = 3.0  # a tuned change's answers from the agents: after this long, the status says who is missing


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

    def __init__(self, listen: str, host: str, port: int, name: str = "elsync live",
                 tunable: list[dict] | None = None, agents: list[int] | None = None) -> None:
        import foxglove
        from foxglove.websocket import Capability, ServerListener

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
        self.tuner = _Tuner(listen, tunable, agents) if tunable else None
        agg = self

        class _Listener(ServerListener):
            def on_subscribe(self, client, channel) -> None:  # SDK thread: only queue the work
                if channel.id in agg.latched:
                    agg.resend.append(channel.id)

            def on_get_parameters(self, client, param_names, request_id=None):
                return agg.tuner.get(param_names) if agg.tuner is not None else []

            def on_set_parameters(self, client, parameters, request_id=None):
                if agg.tuner is None:
                    return []
                try:
                    return agg.tuner.set(client, parameters)
                except Exception as exc:  # noqa: BLE001 - the SDK's thread: a fault here must not end the server
                    agg.tuner._status(f"refused: the live server failed on it ({type(exc).__name__}: {exc})",
                                      error=True)
                    return []

        caps = [Capability.Parameters] if self.tuner is not None else []  # read-only unless the config says
        self.server = foxglove.start_server(name=name, host=host, port=port, server_listener=_Listener(),
                                            capabilities=caps, session_id=uuid.uuid4().hex)
        if self.tuner is not None:
            self.tuner.server = self.server
        self.port = self.server.port
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listen, selectors.EVENT_READ, None)
        if self.tuner is not None:
            self.sel.register(self.tuner.sock, selectors.EVENT_READ, self.tuner)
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
            if self.tuner is not None:
                self.tuner.expire()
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
            if self.tuner is not None and key.data is self.tuner:
                self.tuner.receive()
                continue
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


class _Tuner:
    """The parameters of a tunable run: the client's side (SDK thread) and the agents' (the main loop).

    ``set`` checks each change (a known key, a finite number within its bounds, every agent the server
    serves running) and refuses anything else with an error status the client sees: a change that could
    reach only some of the agents would leave them with different gains. An accepted change goes to every
    agent (each has said hello in the last ``HELLO_STALE_NS``), stamped with one apply tick (``tune.apply_tick`` of the latest experiment
    time among them), and the agents' answers become status messages: applied from that tick by all, or
    who refused and why, or who did not answer within ``ANSWER_S``."""

    def __init__(self, listen: str, tunable: list[dict], agents: list[int] | None = None) -> None:
        from foxglove import Parameter, ParameterType, StatusLevel

        self.Parameter, self.Float64, self.Level = Parameter, ParameterType.Float64, StatusLevel
        self.listen = listen
        self.keys = {t["key"]: dict(t, initial=t["value"]) for t in tunable}
        self.server = None
        self.lock = threading.Lock()
        self.expected = set(agents or ())  # the agents this server serves (none given: whoever says hello)
        self.agents: dict[int, dict] = {}  # agent id -> its last hello, and when it came
        self.requests: dict[int, dict] = {}
        self._pending_status: list[tuple] = []  # statuses decided under the lock, published after it
        self.next_id = 1
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(tune.server_address(listen))
        self.sock.setblocking(False)
        self.buf = bytearray(tune.MAX_DATAGRAM + 1)

    def _param(self, key: str):
        return self.Parameter(key, value=float(self.keys[key]["value"]), type=self.Float64)

    def get(self, names):
        with self.lock:
            return [self._param(k) for k in (names or self.keys) if k in self.keys]

    def set(self, client, parameters):
        out = []
        for p in parameters:
            name = p.name
            tk = self.keys.get(name)
            if tk is None:
                self._status(f"{name}: refused, not tunable (this run's live.tunable: {', '.join(self.keys)})",
                             error=True)
                out.append(self.Parameter(name))  # unset: published to nobody
                continue
            value, why = tune.check_value(tk, p.get_value())
            if why is None:
                why = self._send(name, value, f"foxglove client {client.id}")
            if why is not None:
                self._status(f"{name} = {p.get_value()!r} refused: {why}", error=True)
            with self.lock:
                out.append(self._param(name))
        return out

    def _send(self, key: str, value: float, source: str) -> str | None:
        """Send an accepted change to the running agents; the reason if it went to none."""
        now = time.monotonic_ns()
        with self.lock:
            running = {a: h for a, h in self.agents.items() if now - h["heard"] <= tune.HELLO_STALE_NS}
            if not running:
                return "no agent is running (none has said hello in the last 3 s)"
            missing = sorted(self.expected - set(running))
            if missing:
                return (f"agent{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} not running (no "
                        f"hello in the last 3 s): the agents would no longer share their gains")
            dt_ns = min(h["dt_ns"] for h in running.values())
            tick = tune.apply_tick(max(now - h["t0_ns"] for h in running.values()), dt_ns)
            last = min(h["last_tick"] for h in running.values())
            if tick > last:
                return f"the run ends at tick {last}, before tick {tick}"
            rid, sent, failed = self._post(key, value, tick, dt_ns, source, sorted(running))
            if failed:  # all or none: withdraw it from those that took it, long before its tick
                why = "; ".join(failed)
                self.requests.pop(rid, None)
                cancel = tune.encode({"op": "cancel", "id": rid, "reason": f"not every agent could take it ({why})"})
                for a in sent:
                    try:
                        self.sock.sendto(cancel, socket.MSG_DONTWAIT, tune.agent_address(self.listen, a))
                    except OSError as exc:
                        why += f"; and the withdrawal did not reach agent {a} ({exc.strerror or exc}): its log says"
                return f"not every agent could take it ({why})"
            self.keys[key]["value"] = value
        self._status(f"{key} = {value:g} at tick {tick} (t = {tick * dt_ns / 1e9:.3f} s) on agents "
                     f"{', '.join(map(str, sent))}", sid=f"tune-{rid}")
        return None

    def _post(self, key: str, value: float, tick: int, dt_ns: int, source: str, agents) -> tuple:
        """Send one change to ``agents`` and record it (under the lock); (request id, sent to, failures)."""
        rid = self.next_id
        self.next_id += 1
        msg = tune.encode({"op": "set", "id": rid, "key": key, "value": value, "tick": tick, "source": source})
        sent, failed = [], []
        for a in agents:
            try:
                self.sock.sendto(msg, socket.MSG_DONTWAIT, tune.agent_address(self.listen, a))
                sent.append(a)
            except OSError as exc:
                failed.append(f"agent {a}: {exc.strerror or exc}")
        if sent:
            self.requests[rid] = {"key": key, "value": value, "tick": tick, "dt_ns": dt_ns, "sent": sent,
                                  "applied": {}, "refused": {}, "sent_at": time.monotonic()}
        return rid, sent, failed

    def _rejoined(self, agent: int, hello: dict) -> None:
        """An agent process that is new to us (a restart rejoining the run) starts from the config's gains:
        send it every value tuned since, for a tick ahead on its clock (under the lock)."""
        tuned = [(k, t["value"]) for k, t in self.keys.items() if t["value"] != t["initial"]]
        if not tuned:
            return
        tick = tune.apply_tick(time.monotonic_ns() - hello["t0_ns"], hello["dt_ns"])
        for key, value in tuned:
            rid, sent, failed = self._post(key, value, tick, hello["dt_ns"], f"rejoin of agent {agent}", [agent])
            self._pending_status.append((f"agent {agent} (re)joined: {key} = {value:g} sent to it for tick {tick}"
                                         + (f"; NOT sent: {failed[0]}" if failed else ""), bool(failed), rid))

    def receive(self) -> None:
        """The agents' hellos and answers (main loop), a bounded number per call."""
        for _ in range(256):
            try:
                n, _addr = self.sock.recvfrom_into(self.buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            msg = tune.decode(memoryview(self.buf)[:n]) if n <= tune.MAX_DATAGRAM else None
            if msg is None:
                continue
            try:
                self._answer(msg)
            except (KeyError, TypeError, ValueError):
                continue  # a malformed answer: skip it

    def _answer(self, msg: dict) -> None:
        op, agent = msg.get("op"), int(msg["agent"])
        with self.lock:
            if op == "hello":
                hello = {"t0_ns": int(msg["t0_ns"]), "dt_ns": int(msg["dt_ns"]), "last_tick": int(msg["last_tick"]),
                         "pid": int(msg.get("pid", 0)), "heard": time.monotonic_ns()}
                before = self.agents.get(agent)
                self.agents[agent] = hello
                if before is None or before["pid"] != hello["pid"]:
                    self._rejoined(agent, hello)
            elif op == "bye":
                self.agents.pop(agent, None)
        if op in ("hello", "bye"):
            while self._pending_status:
                text, error, rid = self._pending_status.pop(0)
                self._status(text, error=error, sid=f"tune-{rid}")
            return
        with self.lock:
            req = self.requests.get(int(msg["id"]))
            if req is None or op not in ("applied", "refused"):
                return
            if op == "applied":
                req["applied"][agent] = int(msg["tick"])
            else:
                req["refused"][agent] = str(msg.get("reason", "?"))
            done = len(req["applied"]) + len(req["refused"]) >= len(req["sent"])
            if done:
                self.requests.pop(int(msg["id"]), None)
        if not done:
            return
        self._report(int(msg["id"]), req)

    def _report(self, rid: int, req: dict, unanswered=()) -> None:
        """The status of a change every agent has answered (or that timed out): applied from its tick by
        all, or what each did."""
        key, value, tick = req["key"], req["value"], req["tick"]
        applied = sorted(req["applied"])
        if not req["refused"] and not unanswered:
            late = {a: k for a, k in req["applied"].items() if k != tick}
            note = ("; " + ", ".join(f"agent {a} at its next tick {k}" for a, k in sorted(late.items())) +
                    f" (its loop skipped tick {tick})") if late else ""
            self._status(f"{key} = {value:g} applied from tick {tick} (t = {tick * req['dt_ns'] / 1e9:.3f} s) by "
                         f"agents {', '.join(map(str, applied))}{note}", sid=f"tune-{rid}")
            return
        parts = [f"agent {a} applied it at tick {k}" for a, k in sorted(req["applied"].items())]
        parts += [f"agent {a} refused: {why}" for a, why in sorted(req["refused"].items())]
        parts += [f"agent {a} did not answer (its log says what it did)" for a in unanswered]
        self._status(f"{key} = {value:g} (for tick {tick}): " + "; ".join(parts), error=True, sid=f"tune-{rid}")

    def expire(self) -> None:
        """Changes some agent has not answered within ANSWER_S: say so (main loop)."""
        now = time.monotonic()
        with self.lock:
            old = [(rid, req) for rid, req in self.requests.items() if now - req["sent_at"] > ANSWER_S]
            for rid, _ in old:
                self.requests.pop(rid)
        for rid, req in old:
            self._report(rid, req, [a for a in req["sent"] if a not in req["applied"] and a not in req["refused"]])

    def _status(self, text: str, *, error: bool = False, sid: str | None = None) -> None:
        if self.server is None:
            return
        try:
            self.server.publish_status(text, self.Level.Error if error else self.Level.Info,
                                       id=sid or f"tune-{uuid.uuid4().hex[:8]}")
        except Exception:  # noqa: BLE001 - a status that cannot go out changes nothing in the run
            pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m elsync_rt.live.server")
    ap.add_argument("--listen", required=True, help="abstract Unix socket name the log writers connect to")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--name", default="elsync live")
    ap.add_argument("--nice", type=int, default=10)
    ap.add_argument("--tunable", default="", help="JSON list of {key, lo, hi, value}: the config's live.tunable")
    ap.add_argument("--agents", default="", help="comma list of the agent ids this server serves (tuning)")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group: the CLI stops us when done
    try:
        os.nice(a.nice)
    except OSError:
        pass
    try:
        agg = Aggregator(a.listen, a.host, a.port, a.name, tunable=json.loads(a.tunable) if a.tunable else None,
                         agents=[int(x) for x in a.agents.split(",") if x])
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
                     stderr=None, tunable=(), agents=()) -> AggregatorProcess:
    """Start an aggregator process and wait until it serves; AggregatorError with its reason if it cannot.

    ``tunable``: the scenario's ``config.Tunable`` keys (none: the server is read-only); ``agents``: the ids
    of the agents it serves, each of which must run for a change to be accepted."""
    listen = f"elsync-live-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "elsync_rt.live.server", "--listen", listen, "--host", host, "--port", str(port),
           "--name", name]
    if tunable:
        cmd += ["--tunable", json.dumps([{"key": t.key, "lo": t.lo, "hi": t.hi, "value": t.value} for t in tunable]),
                "--agents", ",".join(str(int(a)) for a in agents)]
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
