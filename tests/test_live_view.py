"""Live view in Foxglove (elsync_rt.live): a real 3-agent launch served over a real WebSocket, a client that
never reads, playback of the recorded logs, the shipped layout, and bad usage."""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("foxglove")
pytest.importorskip("websockets")
jsonschema = pytest.importorskip("jsonschema")

from conftest import ROOT  # noqa: E402
from foxclient import FoxClient  # noqa: E402
from livehelpers import events, scenario_file  # noqa: E402

from elsync_rt import config  # noqa: E402
from elsync_rt.live import layout as live_layout  # noqa: E402
from elsync_rt.log.reader import read_log  # noqa: E402

DURATION = 5.0
WANT = ["/agent/1/state", "/agent/2/peer/1"]
LAYOUT = ROOT / "docs" / "foxglove" / "ch3_exp.json"


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stalled_socket(port: int) -> socket.socket:
    """A TCP socket with a tiny receive buffer, for a client that never reads (the server's queue fills fast)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    return s


def cli(*args, timeout=60, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "elsync_rt.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """ch3_exp (its ring plus a link 1 -> 2) launched with --live; one client subscribes to WANT and reads,
    another subscribes to every topic and never reads."""
    tmp = tmp_path_factory.mktemp("livefox")
    links = yaml.safe_load((ROOT / "configs" / "ch3_exp.yaml").read_text())["links"]
    links.append({"from": 1, "to": 2, "delay": {"mean": 0.05, "amp": 0.01, "freq": 0.3}})
    cfg = scenario_file(tmp, links=links)
    port = free_tcp_port()
    out = tmp / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "elsync_rt.cli", "launch", str(cfg), "--duration", str(DURATION),
                             "--out", str(out), "--no-realtime", "--live", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"ws://127.0.0.1:{port}"
    try:
        reader = FoxClient(url, timeout_s=120)
        assert reader.wait_for(lambda: all(t in reader.by_topic for t in WANT), 180), sorted(reader.by_topic)
        reader.subscribe(WANT)
        # the config lists no live.tunable: nothing may be set (the SDK refuses without the capability)
        reader.ws.send(json.dumps({"op": "setParameters", "id": "set",
                                   "parameters": [{"name": "gains.k3", "value": 0.5}]}))
        reader.ws.send(json.dumps({"op": "getParameters", "id": "get", "parameterNames": []}))
        stalled = FoxClient(url, sock=stalled_socket(port), max_queue=1)
        stalled.wait_for(lambda: all(t in stalled.by_topic for t in WANT), 30)
        stalled.subscribe(sorted(stalled.by_topic))  # and never reads again
        reader.pump(DURATION + 120)  # until the server closes at the end of the run
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return {"proc": proc, "stdout": stdout, "stderr": stderr, "reader": reader, "cfg": cfg,
            "logs": sorted(out.glob("*.mcap"))}


def _log_of(run, agent_id):
    return read_log(str(next(p for p in run["logs"] if p.name.endswith(f"agent{agent_id}.mcap"))))


def test_launch_with_live_ends_cleanly_and_serves_every_agent_on_one_server(live_run):
    assert live_run["proc"].returncode == 0, live_run["stderr"]
    assert len(live_run["logs"]) == 3
    reader = live_run["reader"]
    for i in (1, 2, 3):  # one connection saw every agent's topics
        for t in (f"/agent/{i}/state", f"/agent/{i}/timing", f"/agent/{i}/events"):
            assert t in reader.by_topic
    assert reader.server_info["capabilities"] == []  # read-only: no publishing, parameters, services
    refusals = [o["message"] for o in reader.json_ops if o.get("op") == "status" and o.get("level") == 2]
    assert refusals.count("Server does not support parameters capability") == 2, reader.json_ops  # set and get
    assert not any(o.get("op") == "parameterValues" for o in reader.json_ops)
    for i in (1, 2, 3):  # and no agent logged anything of it
        assert not any(e["kind"].startswith("param") for e in events(_log_of(live_run, i), i))
    assert re.search(r"elsync live: served \d+ messages from 3 log writers", live_run["stderr"])


def test_client_receives_the_logs_messages_at_the_loop_rate(live_run):
    reader = live_run["reader"]
    dt_ns = int(round(config.load(live_run["cfg"]).dt * 1e9))
    for topic, agent in (("/agent/1/state", 1), ("/agent/2/peer/1", 2)):
        # what the client saw, if nothing came on the topic: its subscriptions, the server's status messages
        assert topic in reader.messages, (sorted(reader.messages), reader.subs, reader.json_ops[-8:],
                                          live_run["stdout"][-600:], live_run["stderr"][-600:])
        got = reader.messages[topic]
        td = _log_of(live_run, agent)[topic]
        logged = dict(zip(td.log_time_ns.tolist(), td.raw))
        times = np.array([t for t, _ in got])
        assert np.all(np.diff(times) > 0), f"{topic}: log times not increasing"
        assert np.median(np.diff(times)) == dt_ns  # one message per tick
        # every message is the log's own (same log time, same JSON bytes) ...
        assert all(logged.get(t) == raw for t, raw in got), topic
        # ... and the stream kept up with the loop from the subscription on, or counted what it dropped
        later = int((td.log_time_ns >= times[0]).sum())
        dropped = next(e["detail"]["dropped"] for e in events(_log_of(live_run, agent), agent)
                       if e["kind"] == "live_dropped")
        assert len(got) + dropped >= 0.9 * later, (topic, len(got), dropped, later)
        # valid against the schema the server advertised, which is the log's
        ad = reader.by_topic[topic]
        assert ad["encoding"] == "json" and ad["schemaEncoding"] == "jsonschema"
        schema = json.loads(ad["schema"])
        assert schema == td.schema
        validator = jsonschema.Draft202012Validator(schema)
        for _, raw in got[:: max(1, len(got) // 200)]:
            validator.validate(json.loads(raw))


def test_a_client_that_never_reads_changes_nothing_in_the_run(live_run):
    assert live_run["proc"].returncode == 0
    for i in (1, 2, 3):
        lg = _log_of(live_run, i)
        evs = events(lg, i)
        kinds = [e["kind"] for e in evs]
        assert "watchdog" not in kinds and "log_dropped" not in kinds and "fault" not in kinds, kinds
        stop = next(e["detail"] for e in evs if e["kind"] == "stop")
        assert stop["reason"] == "end of run" and stop["log_dropped"] == 0
        assert len(lg[f"/agent/{i}/state"]) == stop["ticks"]  # every tick's message is in the file
        live = next(e["detail"] for e in evs if e["kind"] == "live_dropped")  # the stream's own account
        assert live["sent"] > 0 and live["connects"] == 1 and set(live) >= {"dropped", "dropped_packets"}
        assert kinds.index("live_dropped") > kinds.index("stop")
    m = re.search(r"client outbox overflows \(.*\): (\d+)", live_run["stderr"])
    assert m, live_run["stderr"]


def test_shipped_layout_reads_only_topics_and_fields_of_a_live_log(live_run):
    lay = json.loads(LAYOUT.read_text())
    assert sorted(live_layout.panel_ids(lay["layout"])) == sorted(lay["configById"])
    logs = {i: _log_of(live_run, i) for i in (1, 2, 3)}
    topics = {t: td for lg in logs.values() for t, td in lg.topics.items()}
    paths = live_layout.series_paths(lay)
    fields = {f for _, f, _ in paths}
    assert {"e", "ef", "tau", "delay_requested", "delay_realized", "lateness"} <= fields
    for topic, field, index in paths:
        assert topic in topics, topic
        msg = topics[topic].messages[-1]
        assert field in msg, (topic, field)
        if index is None:
            assert isinstance(msg[field], (int, float)), (topic, field)
        else:
            assert isinstance(msg[field], list) and index < len(msg[field]), (topic, field, index)
    for topic in live_layout.table_topics(lay):
        assert topic in topics and topics[topic].messages[0]["kind"]
    # the file is what the generator makes of the shipped config
    assert lay == live_layout.build(config.load(ROOT / "configs" / "ch3_exp.yaml"))


def _playback_state(body: bytes) -> dict:
    status, t, speed, did_seek, n = __import__("struct").unpack_from("<BQfBI", body)
    return {"status": status, "time": t, "speed": speed, "did_seek": bool(did_seek),
            "request_id": body[18:18 + n].decode()}


def test_view_plays_recorded_logs_with_play_pause_seek_speed(live_run):
    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "elsync_rt.cli", "view", *map(str, live_run["logs"]),
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        c = FoxClient(f"ws://127.0.0.1:{port}", timeout_s=60)
        assert c.wait_for(lambda: all(t in c.by_topic for t in WANT), 30)
        assert {"playbackControl", "time"} <= set(c.server_info["capabilities"])
        lg = _log_of(live_run, 1)
        td = lg["/agent/1/state"]
        logged = dict(zip(td.log_time_ns.tolist(), td.raw))
        c.subscribe(["/agent/1/state"])
        c.pump(0.3)
        assert not c.messages  # starts paused
        states = lambda: [_playback_state(b) for op, b in c.binary_ops if op == 5]  # noqa: E731
        c.playback("play", speed=2.0, request_id="play")
        assert c.wait_for(lambda: len(c.messages.get("/agent/1/state", [])) >= 200, 30)
        got = c.messages["/agent/1/state"]
        times = [t for t, _ in got]
        assert all(b > a for a, b in zip(times, times[1:]))
        assert all(logged[t] == raw for t, raw in got)  # the log's own bytes at their log times
        assert c.wait_for(lambda: any(s["request_id"] == "play" for s in states()), 10)
        st = next(s for s in states() if s["request_id"] == "play")
        assert st["status"] == 0 and st["speed"] == 2.0  # Playing
        assert c.times and c.times[-1] > 0  # the playback clock
        # seek ahead: messages from there on
        seek = int(td.log_time_ns[-1] * 0.8)
        assert times[-1] < seek
        c.playback("play", speed=4.0, seek_ns=seek, request_id="seek")
        assert c.wait_for(lambda: c.messages["/agent/1/state"][-1][0] >= seek + 50_000_000, 30)
        st = next(s for s in states() if s["request_id"] == "seek")
        assert st["did_seek"] and seek <= st["time"] < seek + 50_000_000 and st["speed"] == 4.0
        after = [t for t, _ in c.messages["/agent/1/state"] if t >= seek]
        assert after and after[0] - seek < 5_000_000
        # pause: nothing more arrives
        c.playback("pause", speed=4.0, request_id="pause")
        assert c.wait_for(lambda: any(s["request_id"] == "pause" for s in states()), 10)
        c.pump(0.3)
        n = len(c.messages["/agent/1/state"])
        c.pump(0.5)
        assert len(c.messages["/agent/1/state"]) == n
        assert next(s for s in states() if s["request_id"] == "pause")["status"] == 1  # Paused
        # play to the end: Ended
        c.playback("play", speed=50.0, request_id="end")
        assert c.wait_for(lambda: any(s["status"] == 3 for s in states()), 30)  # Ended
        # (the state is a control message: the last data messages may arrive after it)
        assert c.wait_for(lambda: c.messages["/agent/1/state"][-1][0] == td.log_time_ns[-1], 10)
        c.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "serving" in out and "played" in out


# ------------------------------------------------------------------ the log writer's side, no agents
def _listener(name: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.bind(b"\0" + name.encode())
    s.listen(4)
    return s


def _write_log(path, live, n_ticks=800, per_tick=4):
    """A 1 kHz-like writer: ``per_tick`` 2 kB messages per ~1 ms (the pipe keeps up; a stalled live
    socket, ~2 MB, fills after ~250 ticks).

    The writer process runs at the loop's priority here, not its default nice 10: on a busy machine a niced
    writer gets ~10 % of a core against one spinning process, falls behind, and the agent drops whole
    batches at the full pipe (counted as ``log_dropped``; a loss of the log's own, not of the live view,
    which these tests are about)."""
    from elsync_rt.log.async_writer import AsyncLogWriter
    from elsync_rt.log.schema import register_topic

    log = AsyncLogWriter(path, events_topic="/agent/1/events", live=live, nice=0)
    ch = register_topic(log, "/agent/1/timing")
    register_topic(log, "/agent/1/events")
    payload = json.dumps({"t": 0.0, "period": 0.001, "lateness": 0.0, "compute": 1e-5, "overrun": False,
                          "pad": "x" * 2000}).encode()
    for k in range(n_ticks):
        for _ in range(per_tick):
            log.put(ch, k * 1_000_000, payload)
        log.end_tick()
        time.sleep(0.001)
    assert log.close() == 0
    return n_ticks * per_tick


def test_writer_with_a_live_server_that_never_reads_loses_nothing_in_the_file(tmp_path):
    name = f"elsync-test-{time.monotonic_ns()}"
    lst = _listener(name)  # accepts (the kernel does) but never reads
    n = _write_log(tmp_path / "a.mcap", name)
    lst.close()
    lg = read_log(str(tmp_path / "a.mcap"))
    evs = lg["/agent/1/events"].messages
    assert len(lg["/agent/1/timing"]) == n and not lg.truncated, [e for e in evs if e["kind"] != "live"]
    live = next(e["detail"] for e in evs if e["kind"] == "live_dropped")
    assert live["dropped"] > 0 and live["dropped_packets"] > 0
    ups = [e for e in evs if e["kind"] == "live"]  # "connected": forwarded too
    assert [e["detail"]["state"] for e in ups] == ["up"]
    assert live["sent"] + live["dropped"] == n + len(ups)  # every message accounted for


def test_writer_outlives_a_live_server_that_dies_mid_run(tmp_path):
    import threading

    name = f"elsync-dies-{time.monotonic_ns()}"
    lst = _listener(name)
    got = []

    def serve_a_little():  # read some packets, then vanish (as a crashed aggregator would)
        conn, _ = lst.accept()
        while len(got) < 20:
            got.append(conn.recv(1 << 20))
        conn.close()
        lst.close()

    th = threading.Thread(target=serve_a_little, daemon=True)
    th.start()
    n = _write_log(tmp_path / "c.mcap", name)
    th.join(10)
    lg = read_log(str(tmp_path / "c.mcap"))
    assert len(lg["/agent/1/timing"]) == n and not lg.truncated  # the log is whole
    evs = lg["/agent/1/events"].messages
    states = [e["detail"]["state"] for e in evs if e["kind"] == "live"]
    assert states[:2] == ["up", "down"]  # noted as an event; the writer carried on
    live = next(e["detail"] for e in evs if e["kind"] == "live_dropped")
    assert live["sent"] > 0 and live["dropped"] > 0 and not live["connected"]


def test_writer_without_a_live_server_logs_as_before(tmp_path):
    n = _write_log(tmp_path / "b.mcap", f"elsync-nobody-{time.monotonic_ns()}", n_ticks=300)
    lg = read_log(str(tmp_path / "b.mcap"))
    assert len(lg["/agent/1/timing"]) == n
    live = next(e["detail"] for e in lg["/agent/1/events"].messages if e["kind"] == "live_dropped")
    assert live["dropped"] == n and live["sent"] == 0 and not live["connected"]
    assert "cannot connect" in live["reason"]


# ------------------------------------------------------------------ bad usage: one line, exit 2
def _one_error_line(r, *words):
    assert r.returncode == 2, (r.stdout, r.stderr)
    last = r.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in last, last
    assert "Traceback" not in r.stderr


def test_bad_live_addresses_exit_2_before_anything_runs(tmp_path):
    cfg = scenario_file(tmp_path)
    _one_error_line(cli("agent", "--config", cfg, "--id", 1, "--live", "127.0.0.1:70000"), "out of range")
    _one_error_line(cli("launch", cfg, "--live", "localhost:http"), "expected [HOST:]PORT")
    _one_error_line(cli("agent", "--config", cfg, "--id", 1, "--live", "192.0.2.1:8765"), "--live-public")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        _one_error_line(cli("launch", cfg, "--duration", 1, "--live", f"127.0.0.1:{port}"),
                        "cannot start the live server")
        _one_error_line(cli("view", ROOT / "nope.mcap", "--port", port), "no such log file")
        (tmp_path / "bad.mcap").write_text("not a log")
        _one_error_line(cli("view", tmp_path / "bad.mcap", "--port", 0), "not an MCAP file")
        _one_error_line(cli("view", ROOT / "docs" / "foxglove" / "ch3_exp.json", "--port", 70000), "--port")


def test_live_without_the_sdk_names_the_extra(tmp_path):
    cfg = scenario_file(tmp_path)
    code = ("import sys; sys.modules['foxglove'] = None; from elsync_rt.cli import main; "
            f"sys.exit(main(['agent', '--config', {str(cfg)!r}, '--id', '1', '--live']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    _one_error_line(r, "foxglove-sdk", "pip install -e '.[live]'")


def test_public_address_with_the_flag_warns_that_the_stream_is_not_authenticated():
    from elsync_rt.live import LiveUsageError, check_bind, parse_address

    assert parse_address("9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert check_bind("127.0.0.1", False) is None and check_bind("localhost", False) is None
    with pytest.raises(LiveUsageError):
        check_bind("0.0.0.0", False)
    assert "not authenticated" in check_bind("0.0.0.0", True)
