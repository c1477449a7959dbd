"""Gains tuned live (docs/live.md): a real 3-agent ``launch --live`` whose config lists
``live.tunable``, a real Foxglove WebSocket client that reads and sets the parameters, the logs' param_set
events, ``replay --rerun``; and the agent's tuning socket under garbage and floods (no processes)."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
import yaml

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from conftest import CONFIGS  # noqa: E402
from foxclient import FoxClient  # noqa: E402
from livehelpers import events, scenario_file  # noqa: E402

from elsync_rt import config  # noqa: E402
from elsync_rt.analysis import rerun  # noqa: E402
from elsync_rt.live import tune  # noqa: E402
from elsync_rt.log.reader import read_log  # noqa: E402
from elsync_rt.runtime.precompile import _Parts  # noqa: E402
from elsync_rt.runtime.tuning import ParamWriter, TuneInbox  # noqa: E402

DURATION = 6.0
TUNABLE = {"gains.k3": [0.1, 2.0]}
FIRST, SECOND = 0.8, 1.5  # the in-bounds values the client sets, one after the other


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def statuses(client) -> list[dict]:
    return [o for o in client.json_ops if o.get("op") == "status"]


def set_params(client, params: dict, rid: str, timeout_s: float = 30.0) -> tuple[list[dict], list[dict]]:
    """setParameters; returns (its status message, the answer's parameters). The server says one status per
    change (refused and why, or the tick it applies at), which may come before or after the answer."""
    before = len(client.json_ops)
    client.ws.send(json.dumps({"op": "setParameters", "id": rid,
                               "parameters": [{"name": k, "value": v} for k, v in params.items()]}))
    assert client.wait_for(lambda: any(o.get("op") == "parameterValues" and o.get("id") == rid
                                       for o in client.json_ops[before:]) and
                           any(o.get("op") == "status" for o in client.json_ops[before:]), timeout_s), rid
    new = client.json_ops[before:]
    answer = next(o for o in new if o.get("op") == "parameterValues" and o.get("id") == rid)
    return [o for o in new if o.get("op") == "status"], answer["parameters"]


def set_when_running(client, key: str, value: float, timeout_s: float = 180.0) -> list[dict]:
    """Set ``key`` until the server accepts it: it refuses while no agent's loop runs yet (start-up)."""
    t_end = time.monotonic() + timeout_s
    n = 0
    while True:
        n += 1
        got, params = set_params(client, {key: value}, f"{key}-{value}-{n}")
        if not any(s["level"] == 2 for s in got):
            assert params == [{"name": key, "type": "float64", "value": value}]
            return got
        assert all("no agent is running" in s["message"] or "not running" in s["message"] for s in got), got
        assert time.monotonic() < t_end, "the agents never ran"
        time.sleep(0.2)


def applied_status(client, value: float, timeout_s: float = 60.0) -> dict:
    """The server's status once every agent has answered: applied from the tick it was stamped with."""
    pred = lambda: [s for s in statuses(client) if f"= {value:g} applied from tick" in s["message"]  # noqa: E731
                    or f"= {value:g} (for tick" in s["message"]]
    assert client.wait_for(pred, timeout_s), [s for s in statuses(client) if "running" not in s["message"]]
    return pred()[0]


@pytest.fixture(scope="module")
def tuned_run(tmp_path_factory):
    """ch3_exp with one k3 for every link and axis, ``live.tunable: {gains.k3: [0.1, 2.0]}``, launched with
    --live; one client reads the parameters, sends refused changes, then two accepted ones."""
    tmp = tmp_path_factory.mktemp("livetune")
    cfg = scenario_file(tmp, gains={"k3": [0.3, 0.3]}, live={"tunable": TUNABLE})
    port = free_tcp_port()
    out = tmp / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "elsync_rt.cli", "launch", str(cfg), "--duration", str(DURATION),
                             "--out", str(out), "--no-realtime", "--live", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = {"cfg": cfg}
    try:
        c = FoxClient(f"ws://127.0.0.1:{port}", timeout_s=120)
        assert c.wait_for(lambda: c.server_info is not None, 60)
        c.ws.send(json.dumps({"op": "getParameters", "parameterNames": [], "id": "get"}))
        assert c.wait_for(lambda: any(o.get("id") == "get" for o in c.json_ops), 30)
        run["got"] = next(o for o in c.json_ops if o.get("id") == "get")["parameters"]
        # refused by the server, before and whatever the agents do: they must reach no agent and no log
        run["refused"] = {
            "out_of_bounds": set_params(c, {"gains.k3": 5.0}, "oob"),
            "below": set_params(c, {"gains.k3": 0.05}, "below"),
            "unknown": set_params(c, {"gains.k9": 1.0}, "unknown"),
            "not_tunable": set_params(c, {"gains.k4": 0.05}, "k4"),
            "not_a_number": set_params(c, {"gains.k3": "fast"}, "nan"),
        }
        run["accepted"] = [set_when_running(c, "gains.k3", FIRST)]
        run["applied"] = [applied_status(c, FIRST)]
        run["refused"]["out_of_bounds_running"] = set_params(c, {"gains.k3": 2.5}, "oob2")
        run["accepted"].append(set_when_running(c, "gains.k3", SECOND))
        run["applied"].append(applied_status(c, SECOND))
        run["client"] = c
        c.pump(DURATION + 120)  # until the server closes at the end of the run
        run["stdout"], run["stderr"] = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    run["proc"] = proc
    run["logs"] = sorted(out.glob("*.mcap"))
    return run


def _param_events(path, agent_id):
    return [e for e in events(read_log(str(path)), agent_id) if e["kind"].startswith("param")]


def test_the_run_ends_cleanly_and_advertises_the_tunable_keys(tuned_run):
    assert tuned_run["proc"].returncode == 0, tuned_run["stderr"]
    assert len(tuned_run["logs"]) == 3
    c = tuned_run["client"]
    assert "parameters" in c.server_info["capabilities"]
    assert tuned_run["got"] == [{"name": "gains.k3", "type": "float64", "value": 0.3}]
    assert "live tuning (Foxglove's Parameters panel): gains.k3 in [0.1, 2]" in tuned_run["stderr"]


def test_every_agent_applies_a_change_from_the_same_tick_and_logs_it(tuned_run):
    """Every agent's log has each change at one planned tick, applied at that tick, or where a loaded
    machine made a loop skip it (an overrun), at the first tick that loop ran after it: the value holds
    from the same experiment time on every agent."""
    applied = tuned_run["applied"]
    assert all(s["level"] == 0 and " by agents 1, 2, 3" in s["message"] for s in applied), applied
    planned = [int(s["message"].split("applied from tick ")[1].split()[0]) for s in applied]
    for accepted, tick in zip(tuned_run["accepted"], planned):
        assert any(f"at tick {tick} " in s["message"] for s in accepted), accepted  # the stamp the client saw
    assert planned[0] < planned[1]
    dt_ns = int(round(config.load(tuned_run["cfg"]).dt * 1e9))
    for i, path in enumerate(tuned_run["logs"], start=1):
        log = read_log(str(path))
        state_ns = log.topics[f"/agent/{i}/state"].log_time_ns
        evs = _param_events(path, i)
        assert [e["kind"] for e in evs] == ["param_set", "param_set"], evs
        for e, tick, (old, new) in zip(evs, planned, ((0.3, FIRST), (FIRST, SECOND))):
            d = e["detail"]
            assert (d["key"], d["old"], d["value"]) == ("gains.k3", old, new)
            assert d["planned_tick"] == tick
            first_run = int(state_ns[np.searchsorted(state_ns, tick * dt_ns)])  # the first tick run at or after it
            assert d["t_ns"] == first_run == d["tick"] * dt_ns, (i, d, first_run)
            assert d["source"].startswith("foxglove client ")
        stop = next(e["detail"] for e in events(log, i) if e["kind"] == "stop")
        assert stop["tuning"] == {"applied": 2, "refused": 0, "malformed": 0, "foreign": 0}


def test_replay_rerun_applies_the_logged_changes_bit_for_bit(tuned_run):
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "replay", *map(str, tuned_run["logs"]), "--rerun"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("every command equal to the logged one bit for bit") == 3
    # and the change mattered from its tick on: without it the re-run departs exactly there
    path = tuned_run["logs"][0]
    log = read_log(str(path))
    first_tick = _param_events(path, 1)[0]["detail"]["tick"]  # where agent 1 applied the first change
    scen = config.parse_logged(log.config, str(path))
    res = rerun.rerun_agent(log, scen, 1, apply_tuning=False)
    assert not res.ok and res.mismatch_tick == first_tick


def test_replay_summarizes_the_changes(tuned_run):
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "replay", *map(str, tuned_run["logs"])],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = r.stdout.split("gains tuned live (param_set events)\n")[1].splitlines()
    assert sum(f"gains.k3: 0.3 -> {FIRST}  from foxglove client" in x for x in rows) == 3
    assert sum(f"gains.k3: {FIRST} -> {SECOND}  from foxglove client" in x for x in rows) == 3


def test_out_of_bounds_and_unknown_keys_are_refused_with_a_reason_and_reach_no_log(tuned_run):
    ref = tuned_run["refused"]
    words = {"out_of_bounds": "5 is out of bounds [0.1, 2]", "below": "0.05 is out of bounds [0.1, 2]",
             "out_of_bounds_running": "2.5 is out of bounds [0.1, 2]", "unknown": "gains.k9: refused, not tunable",
             "not_tunable": "gains.k4: refused, not tunable", "not_a_number": "expected a finite number"}
    for case, (got, params) in ref.items():
        assert len(got) == 1 and got[0]["level"] == 2 and words[case] in got[0]["message"], (case, got)
        if case in ("unknown", "not_tunable"):
            assert params == []  # nothing of that name exists to publish
        else:  # the answer holds the value in force, unchanged
            assert params[0]["name"] == "gains.k3" and params[0]["value"] in (0.3, FIRST), (case, params)
    for i, path in enumerate(tuned_run["logs"], start=1):
        values = [e["detail"]["value"] for e in _param_events(path, i)]
        assert values == [FIRST, SECOND]
        raw = b"".join(b for name, td in read_log(str(path)).topics.items() if name.endswith("/events")
                       for b in td.raw)
        assert b"gains.k9" not in raw and b"gains.k4" not in raw


# ---------------------------------------------------------------------- the agent's socket, no processes

def _inbox(tmp_path):
    data = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())
    data["gains"]["k3"] = 0.3
    data["live"] = {"tunable": TUNABLE}
    scen = config.parse(data, "t.yaml")
    core = _Parts(scen).core  # the controller's arrays in a tick's arena, as an agent has them
    ctl = core.ctl
    listen = f"elsync-test-{uuid.uuid4().hex[:8]}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(tune.server_address(listen))
    server.settimeout(5)
    logged = []
    inbox = TuneInbox(listen, 1, scen, ParamWriter(ctl, scen, 1), lambda t, kind, d: logged.append((t, kind, d)),
                      arena=core.f, t0_local_ns=0, dt_ns=1_000_000, last_tick=1000)
    return inbox, ctl, server, listen, logged


def reasons_of(logged) -> list[str]:
    return [d["reason"] for _, kind, d in logged if kind == "param_refused"]


def _send(sock, listen, data: bytes) -> bool:
    try:
        sock.sendto(data, socket.MSG_DONTWAIT, tune.agent_address(listen, 1))
        return True
    except BlockingIOError:  # the agent's queue is full: the kernel refuses more
        return False


def _set(rid, value, tick, key="gains.k3"):
    return json.dumps({"op": "set", "id": rid, "key": key, "value": value, "tick": tick, "source": "test"}).encode()


def test_the_agent_applies_at_the_tick_refuses_late_and_survives_garbage(tmp_path):
    inbox, ctl, server, listen, logged = _inbox(tmp_path)
    try:
        inbox.poll(0, 0.0, 0)
        hello = tune.decode(server.recv(4096))
        assert hello["op"] == "hello" and hello["agent"] == 1 and hello["last_tick"] == 1000
        k3_before = ctl.k3.copy()
        assert np.all(k3_before == 0.3)
        for data in (_set(1, 0.8, 10), _set(2, 0.9, 3), _set(3, 5.0, 20), _set(4, 0.5, 20, key="gains.k4"),
                     _set(5, float("nan"), 20), b"\xff\x00garbage", b"[1, 2]", json.dumps({"op": "set"}).encode(),
                     b"{" * 3000):
            assert _send(server, listen, data)
        for k in range(5, 9):  # the tick k has run: at most READS_PER_TICK datagrams a tick
            seen = inbox.counts["refused"] + inbox.counts["malformed"] + len(inbox.pending)
            inbox.poll(k, k * 1e-3, 1)
            got = inbox.counts["refused"] + inbox.counts["malformed"] + len(inbox.pending) - seen
            assert got <= tune.READS_PER_TICK
        assert inbox.counts == {"applied": 0, "refused": 4, "malformed": 4, "foreign": 0}
        reasons = reasons_of(logged)
        assert any(r.startswith("late: it arrived at tick 5, after its tick 3") for r in reasons)
        assert any("5 is out of bounds" in r for r in reasons) and any("not tunable" in r for r in reasons)
        assert any("expected a finite number" in r for r in reasons)
        assert inbox.due_tick == 10 and np.array_equal(ctl.k3, k3_before)  # nothing written before its tick
        # a change the server withdraws (another agent could not take it) is dropped and logged
        assert _send(server, listen, _set(6, 0.6, 12))
        assert _send(server, listen, json.dumps({"op": "cancel", "id": 6, "reason": "test"}).encode())
        inbox.poll(9, 0.009, 2)
        assert [p[0] for p in inbox.pending] == [10]
        assert reasons_of(logged)[-1] == "cancelled by the live server: test"
        inbox.apply_due(9, 9_000_000)  # the compiled loop's step, a tick early: nothing yet
        assert np.array_equal(ctl.k3, k3_before) and inbox.due_tick == 10
        inbox.apply_due(10, 10_000_000)
        assert np.all(ctl.k3 == 0.8) and inbox.due_tick == TuneInbox.NEVER
        (t, kind, d), = [x for x in logged if x[1] == "param_set"]
        assert (t, d["key"], d["value"], d["old"], d["tick"], d["t_ns"]) == (0.01, "gains.k3", 0.8, 0.3, 10, 10_000_000)
        answers = [tune.decode(server.recv(4096)) for _ in range(6)]
        assert [a["op"] for a in answers] == ["refused"] * 5 + ["applied"]
    finally:
        inbox.close(1.0)
        server.close()


def test_a_flood_from_anyone_else_is_counted_and_never_holds_a_tick(tmp_path):
    inbox, ctl, server, listen, logged = _inbox(tmp_path)
    rogue = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sent = sum(_send(rogue, listen, _set(i, 0.8, 500)) for i in range(200))
        assert sent >= 1  # the kernel queues a few (net.unix.max_dgram_qlen), refuses the rest
        for k in range(1, 200):
            inbox.poll(k, k * 1e-3, k * 1_000_000)
        assert inbox.counts["foreign"] == sent and not inbox.pending and np.all(ctl.k3 == 0.3)
        inbox.poll(300, 0.3, 2_000_000_000)  # the once-a-second reports log the counts
        assert sum(d.get("counts", {}).get("foreign", 0) for _, kind, d in logged if kind == "param_refused") == sent
        # a run that stops with a change pending refuses it, and says so
        assert _send(server, listen, _set(9, 0.7, 900))
        inbox.poll(301, 0.301, 2_000_000_001)
        assert inbox.due_tick == 900
    finally:
        inbox.close(0.302)
        rogue.close()
        server.close()
    assert logged[-1][1] == "param_refused" and "stopped before its tick 900" in logged[-1][2]["reason"]


def test_the_layout_of_a_tunable_config_has_a_parameters_panel():
    from elsync_rt.live import layout

    data = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())
    data["live"] = {"tunable": {"gains.k4": [0.0, 1.0]}}
    lay = layout.build(config.parse(data, "t.yaml"))
    assert "Parameters!tuning" in layout.panel_ids(lay["layout"])
    assert sorted(layout.panel_ids(lay["layout"])) == sorted(lay["configById"])
    assert "Parameters!tuning" not in layout.build(config.load(CONFIGS / "ch3_exp.yaml"))["configById"]


# ---------------------------------------------------------------------- the aggregator, with stand-in agents

class _StandIn:
    """An agent's end of the tuning socket, played by the test: hellos and answers by hand."""

    def __init__(self, listen: str, agent_id: int, pid: int) -> None:
        self.listen, self.id, self.pid = listen, agent_id, pid
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(tune.agent_address(listen, agent_id))
        self.sock.settimeout(20)
        self.t0_ns = time.monotonic_ns()

    def say(self, **msg) -> None:
        self.sock.sendto(tune.encode({"agent": self.id, **msg}), tune.server_address(self.listen))

    def hello(self) -> None:
        self.say(op="hello", pid=self.pid, t0_ns=self.t0_ns, dt_ns=1_000_000, last_tick=10**7, tick=0)

    def request(self) -> dict:
        return tune.decode(self.sock.recv(4096))


def test_the_server_tunes_only_when_all_its_agents_run_and_brings_a_restarted_one_up_to_date():
    from elsync_rt.live.server import start_aggregator

    tk = config.Tunable("gains.k3", 0.1, 2.0, 0.3, ())
    srv = start_aggregator("127.0.0.1", 0, tunable=[tk], agents=[1, 2])
    a1 = a2 = None
    try:
        c = FoxClient(srv.url)
        assert c.wait_for(lambda: c.server_info is not None, 30)
        a1 = _StandIn(srv.listen, 1, pid=100)
        a1.hello()
        for n in range(300):  # until the aggregator has read the hello (a hello has no answer to wait for)
            (st,), _ = set_params(c, {"gains.k3": 0.8}, f"one-missing-{n}")
            if "no agent is running" not in st["message"]:
                break
            time.sleep(0.1)
        assert st["level"] == 2 and "agent 2 not running" in st["message"], st
        a2 = _StandIn(srv.listen, 2, pid=200)
        a2.hello()
        set_when_running(c, "gains.k3", 0.8, timeout_s=60)
        reqs = [a1.request(), a2.request()]
        assert {r["tick"] for r in reqs} == {reqs[0]["tick"]} and reqs[0]["value"] == 0.8
        # the stamp: LEAD_NS ahead of the experiment's now (t = 0 is the stand-ins' start), on the grid
        now_tick = (time.monotonic_ns() - a1.t0_ns) // 1_000_000
        assert now_tick < reqs[0]["tick"] <= now_tick + tune.LEAD_NS // 1_000_000 + 1
        for a, r in ((a1, reqs[0]), (a2, reqs[1])):
            a.say(op="applied", id=r["id"], key=r["key"], value=r["value"], tick=r["tick"], planned_tick=r["tick"],
                  old=0.3)
        applied_status(c, 0.8)
        # a change that cannot reach agent 2 (its socket gone, its hello still fresh) is withdrawn from agent 1
        a2.sock.close()
        (st,), params = set_params(c, {"gains.k3": 1.2}, "agent-2-gone")
        assert st["level"] == 2 and "not every agent could take it (agent 2:" in st["message"], st
        assert params[0]["value"] == 0.8  # the value in force
        r, cancel = a1.request(), a1.request()
        assert (r["op"], r["value"]) == ("set", 1.2) and (cancel["op"], cancel["id"]) == ("cancel", r["id"])
        a2 = _StandIn(srv.listen, 2, pid=200)
        # agent 2 restarts (a new process): it gets the value in force, for a tick ahead of its own clock
        a2.pid = 201
        a2.hello()
        r = a2.request()
        assert (r["key"], r["value"], r["source"]) == ("gains.k3", 0.8, "rejoin of agent 2")
        assert c.wait_for(lambda: any("agent 2 (re)joined: gains.k3 = 0.8" in s["message"] for s in statuses(c)), 20)
    finally:
        for a in (a1, a2):
            if a is not None:
                a.sock.close()
        srv.stop()
