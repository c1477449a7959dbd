"""The log's JSON schemas, checked as an outside reader would: with the reference jsonschema library.

For every topic of the schema registry (``elsync_rt.log.schema.TOPICS``):

* the schema documents are valid JSON Schema (``check_schema``) of the draft they declare;
* they stay inside the subset Foxglove's and Lichtblick's jsonschema parser accepts (a port of its
  rules below: one string ``type`` per field);
* real messages -- short simulated runs written by ``elsync_rt.sim.simlog`` (one of them
  diverging), and a short live run whose agents stop one after the other -- and hand-built
  messages with every field, encoded with the project's own ``encode``, validate against the
  schema stored in the MCAP file (read with the ``mcap`` package, not the project's reader) and
  against the Python dict;
* a wrong type, a wrong item type or a missing required field fails validation (so these tests
  can fail).

Non-finite numbers: ``encode`` writes NaN/inf as JSON ``null``. Allowing ``null`` in a typed field
would take ``"type": ["number", "null"]``, which the viewers' parser (mcap-support
``parseJsonSchema``, Foxglove and lichtblick-suite/lichtblick
packages/mcap-support/src/parseJsonSchema.ts: ``switch (fieldSchema.type)`` with string cases only,
``case "null"`` and anything else throw) rejects for the whole channel. So ``null`` occurs only in
the free-form fields (``/config``, an event's ``detail``), where it validates, and a ``null`` in a
typed field fails validation (tested here): the writers keep typed fields finite at the source --
a diverging simulation is logged up to its last finite tick and ends with a ``diverged`` event, a
live agent writes no peer message on a tick without any sample of that peer, and the live state
and timing fields are finite by construction (see the docstring of ``elsync_rt.log.schema``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import orjson
import pytest
import yaml
from jsonschema import Draft202012Validator
from jsonschema.validators import validator_for
from mcap.reader import make_reader

from elsync_rt import config
from elsync_rt.analysis import rerun
from elsync_rt.control import registry
from elsync_rt.sim import engine, simlog
from elsync_rt.sim.engine import simulate
from elsync_rt.log import McapLogWriter, encode, read_log
from elsync_rt.log.schema import (
    CONFIG_TOPIC, EVENT_KINDS, TOPICS, TopicSpec, event, events_topic, peer_topic, register_topic,
    schema_for_topic, spec_for_topic, state_topic, timing_topic,
)

from conftest import CONFIGS, simulated
from livehelpers import events, scenario_file, start_agent

# one concrete topic per registered pattern
CONCRETE = {"/config": CONFIG_TOPIC, "/agent/<id>/state": state_topic(2), "/agent/<id>/peer/<j>": peer_topic(2, 1),
            "/agent/<id>/timing": timing_topic(2), "/agent/<id>/events": events_topic(2)}

def _validator(schema: dict):
    cls = validator_for(schema)
    assert cls is Draft202012Validator, schema.get("$schema")  # the draft the schemas declare
    return cls(schema)


def _errors(schema: dict, msg) -> list[str]:
    return [f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}"
            for e in _validator(schema).iter_errors(msg)]


def _roundtrip(msg):
    """What a reader of the log sees: the project's encoder, then a plain JSON decoder."""
    return orjson.loads(encode(msg))


def _stored_schemas(path) -> dict[str, dict]:
    """topic -> the jsonschema stored in the MCAP file, read with the mcap package."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = {}
    for ch in summary.channels.values():
        sc = summary.schemas[ch.schema_id]
        assert sc.encoding == "jsonschema" and ch.message_encoding == "json", ch.topic
        out[ch.topic] = orjson.loads(sc.data)
    return out


def _sample(spec: TopicSpec, value) -> dict:
    """A message of ``spec`` with every field (required and optional); numbers = ``value``."""
    if spec.additional:  # /config: the resolved YAML, free-form
        return {"name": "x", "dt": 0.001, "duration": value, "agents": [{"id": 1, "q0": [value, 0.1]}],
                "links": {"1": {"2": {"delay": value}}}, "sync": True}
    msg = {}
    for f in spec.fields:
        if f.type == "number":
            msg[f.name] = value
        elif f.type == "array":
            msg[f.name] = np.array([0.25, value, -1.5])  # numpy, as the live agent writes them
        elif f.type == "boolean":
            msg[f.name] = True
        elif f.type == "string":
            msg[f.name] = EVENT_KINDS[0]
        elif f.type == "object":  # events detail: free-form; a fault event carries the commands
            msg[f.name] = {"source": "law", "command": [value, 1.0], "text": "x"}
        else:  # pragma: no cover - a new field type needs a sample here
            raise AssertionError(f"no sample for {spec.pattern} {f.name}: {f.type}")
    return msg


def _write_samples(path, value) -> None:
    """An MCAP file with one hand-built message on a topic of every registered pattern."""
    w = McapLogWriter(str(path))
    try:
        for spec in TOPICS:
            ch = register_topic(w, CONCRETE[spec.pattern])
            w.write(ch, 0, encode(_sample(spec, value)))
    finally:
        w.close()


def _sim_log(tmp_path, name: str):
    path = tmp_path / f"{name}.mcap"
    simlog.write(simulated(name, True, 0.05), path)
    return path


def _check_log(path) -> int:
    stored = _stored_schemas(path)
    data = read_log(path)
    assert set(stored) == set(data.topics)
    n = 0
    for topic, td in data.topics.items():
        assert stored[topic] == schema_for_topic(topic)[1], topic
        assert td.schema == stored[topic] or (td.schema is None and not td.messages), topic  # None: no message
        v = _validator(stored[topic])
        for m in td.messages:
            errs = [e.message for e in v.iter_errors(m)]
            assert not errs, (topic, m, errs)
            n += 1
    return n


def test_every_pattern_has_a_concrete_topic():
    assert set(CONCRETE) == {s.pattern for s in TOPICS}
    for pattern, topic in CONCRETE.items():
        assert spec_for_topic(topic).pattern == pattern


@pytest.mark.parametrize("spec", TOPICS, ids=lambda s: s.pattern)
def test_schema_documents_are_valid_json_schema(spec):
    _, schema = schema_for_topic(CONCRETE[spec.pattern])
    validator_for(schema).check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def _foxglove_accepts(schema: dict, where: str = "") -> None:
    """The rules of Foxglove's mcap-support parseJsonSchema (foxglove/studio, also Lichtblick).

    An object needs ``"type": "object"`` and ``properties``; each property a single string type
    (boolean, string, number, integer, object, array; ``null`` or a list of types throws), an array
    typed ``items`` (boolean, string, number, integer, object); ``oneOf`` only as numeric constants.
    """
    assert schema.get("type") == "object", f"{where}: type {schema.get('type')!r}"
    assert isinstance(schema.get("properties"), dict), f"{where}: no properties"
    for name, prop in schema["properties"].items():
        here = f"{where}.{name}"
        assert "oneOf" not in prop or all(isinstance(a.get("const"), (int, float)) for a in prop["oneOf"]), here
        typ = prop.get("type")
        assert typ in ("boolean", "string", "number", "integer", "object", "array"), f"{here}: type {typ!r}"
        if typ == "object":
            _foxglove_accepts(prop, here)
        elif typ == "array":
            it = prop.get("items", {}).get("type")
            assert it in ("boolean", "string", "number", "integer", "object"), f"{here}: items type {it!r}"
            if it == "object":
                _foxglove_accepts(prop["items"], here)


@pytest.mark.parametrize("spec", TOPICS, ids=lambda s: s.pattern)
def test_schemas_stay_in_the_foxglove_subset(spec):
    name, schema = schema_for_topic(CONCRETE[spec.pattern])
    _foxglove_accepts(schema, name)


@pytest.mark.parametrize("name", ["ch3_sim", "ch5_sim"])
def test_a_simulated_run_validates_against_its_stored_schemas(tmp_path, name):
    path = _sim_log(tmp_path, name)
    n = _check_log(path)
    topics = {spec_for_topic(t).pattern for t in _stored_schemas(path)}
    assert topics == {s.pattern for s in TOPICS} - {"/agent/<id>/timing"}  # a simulation has no wall clock
    assert n > 100


def _logged_arrays(res):
    """(agent id or link, name, array [row, tick, ...]) of everything simlog writes as a typed field."""
    spec = registry.get(res.scenario.law)
    m = res.scenario.error_dim
    state = ["q", "e", "ef"] + (["rf"] if spec.has_rf else []) + ["tau", "x", "force", "theta_hat", "b_hat"]
    out = [("state", nm, getattr(res, nm)) for nm in state if getattr(res, nm) is not None]
    return out + [("peer", "e", res.peer[:, :, :m]), ("peer", "ef", res.peer[:, :, m:]),
                  ("peer", "delay_requested", res.delay_requested), ("peer", "delay_realized", res.delay_realized)]


def _check_diverged_log(path, res) -> dict:
    """The log of a result with a non-finite value: cut before the first such tick, every message valid."""
    n_ticks = len(res.t)
    arrays = _logged_arrays(res)
    finite = [all(np.isfinite(a[:, k]).all() for _, _, a in arrays) for k in range(n_ticks)]
    ids = [a.id for a in res.scenario.agents]
    links = res.scenario.links
    paths = set()  # what went non-finite (or past the engine's bound) at that tick, as message paths
    if all(finite):  # the engine stopped it at its last tick: an error past the bound
        assert res.diverged_at == res.t[-1]
        first = n_ticks - 1
        paths = {f"{state_topic(ids[row])}.e" for row in range(len(ids))
                 if not (np.abs(res.e[row, first]) <= engine.DIVERGENCE_BOUND).all()}
        assert paths
    else:
        first = finite.index(False)
    for kind, name, a in arrays:
        for row in range(a.shape[0]):
            if not np.isfinite(a[row, first]).all():
                topic = state_topic(ids[row]) if kind == "state" else peer_topic(links[row].receiver,
                                                                                 links[row].sender)
                paths.add(f"{topic}.{name}")
    assert _check_log(path) > 0  # every message validates against its stored schema: no null in a typed field
    log = read_log(path)
    for topic, td in log.topics.items():
        if topic.endswith("/state") or "/peer/" in topic:
            assert len(td.messages) == first, topic  # the ticks before the first non-finite one, and no more
            assert not any(b"null" in r for r in td.raw), topic
    t_div = float(res.t[first])
    for aid in ids:
        ev = events(log, aid)
        assert [e["kind"] for e in ev] == ["start", "diverged", "stop"], ev
        div, stop = ev[1], ev[2]
        assert div["t"] == stop["t"] == t_div and stop["detail"] == {"reason": "diverged"}
        d = div["detail"]
        assert d["tick"] == first and d["t"] == t_div
        assert set(d["paths"]) == paths
        assert set(d["fields"]) == {p.rsplit(".", 1)[1] for p in paths}
        assert d["agents"] == sorted({int(p.split("/")[2]) for p in paths})
    return d


def test_a_diverging_simulated_run_is_logged_up_to_its_last_finite_tick(tmp_path):
    """ch3_sim with an absurd Gamma_1 (1e9): estimates, torques and arms blow up within 0.1 s; the engine
    stops the run at the tick its error passes the bound. The log holds the ticks before, a ``diverged``
    event and the stop; every message validates; the re-run reproduces every logged command."""
    data = yaml.safe_load((CONFIGS / "ch3_sim.yaml").read_text())
    data["gains"]["gamma_theta"] = [1e9] * len(data["gains"]["gamma_theta"])
    data["duration"] = 0.2
    res = simulate(config.parse(data, "ch3_sim.yaml with gamma_theta = 1e9"))
    path = tmp_path / "diverged.mcap"
    n = simlog.write(res, path)
    d = _check_diverged_log(path, res)
    assert res.diverged_at is not None and 10 < d["tick"] < 0.2 / res.scenario.dt - 10  # wrong on its way
    assert n == _check_log(path)
    assert all(r.ok and r.ticks == d["tick"] for r in rerun.rerun_file(str(path)))


@pytest.mark.parametrize("tick", [0, 20])
def test_an_injected_non_finite_value_cuts_the_log_at_its_tick(tmp_path, tick):
    """Non-finite values put into copies of a cached result: the first tick names exactly what went wrong
    (a state field of one agent, a link's realized delay), later ones are never written."""
    res = simulated("ch5_sim", True, 0.05)
    tau, real, peer, rf = res.tau.copy(), res.delay_realized.copy(), res.peer.copy(), res.rf.copy()
    tau[1, tick, 0] = math.inf
    real[2, tick] = math.nan
    rf[0, tick + 3, 1] = -math.inf
    peer[0, tick + 1, 0] = math.nan
    res = dataclasses.replace(res, tau=tau, delay_realized=real, peer=peer, rf=rf)
    path = tmp_path / "injected.mcap"
    simlog.write(res, path)
    d = _check_diverged_log(path, res)
    ids, link = [a.id for a in res.scenario.agents], res.scenario.links[2]
    assert d["tick"] == tick
    assert set(d["paths"]) == {f"{state_topic(ids[1])}.tau", f"{peer_topic(link.receiver, link.sender)}.delay_realized"}


def test_hand_built_messages_of_every_topic_validate(tmp_path):
    path = tmp_path / "samples.mcap"
    _write_samples(path, 0.5)
    stored = _stored_schemas(path)
    assert {spec_for_topic(t).pattern for t in stored} == {s.pattern for s in TOPICS}
    for spec in TOPICS:
        topic = CONCRETE[spec.pattern]
        msg = _roundtrip(_sample(spec, 0.5))
        assert _errors(stored[topic], msg) == [], topic
        assert _errors(schema_for_topic(topic)[1], msg) == [], topic
    assert _check_log(path) == len(TOPICS)
    # the events helper's shapes: a plain string and no detail
    for detail in ("peer 3 timed out", None):
        assert _errors(stored[CONCRETE["/agent/<id>/events"]], _roundtrip(event(1.0, "peer_down", detail))) == []


NON_FINITE = pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])


@NON_FINITE
def test_non_finite_numbers_in_free_form_fields_validate(tmp_path, value):
    """/config and an event's detail are free-form objects: a NaN or inf there is null, and valid (a law
    fault logs its non-finite command so)."""
    msgs = {CONFIG_TOPIC: _sample(TOPICS[0], value),
            events_topic(2): event(2.0, "fault", {"source": "law", "command": [value, 1.0], "nested": {"x": value}})}
    path = tmp_path / "free.mcap"
    w = McapLogWriter(str(path))
    try:
        for topic, msg in msgs.items():
            w.write(register_topic(w, topic), 0, encode(msg))
    finally:
        w.close()
    stored = _stored_schemas(path)
    for topic, msg in msgs.items():
        decoded = _roundtrip(msg)
        assert None in (decoded["detail"]["command"] if "detail" in decoded else decoded["agents"][0]["q0"])
        assert _errors(stored[topic], decoded) == []
        assert _errors(schema_for_topic(topic)[1], decoded) == []
    assert _check_log(path) == len(msgs)


@NON_FINITE
def test_non_finite_numbers_in_typed_fields_fail_validation(tmp_path, value):
    """A null in a field typed number, or in a number array, fails: why no writer may put one there."""
    path = tmp_path / "samples.mcap"
    _write_samples(path, 0.5)
    stored = _stored_schemas(path)
    checked = set()
    for spec in TOPICS:
        topic = CONCRETE[spec.pattern]
        good = _sample(spec, 0.5)
        assert _errors(stored[topic], _roundtrip(good)) == []
        for f in spec.fields:
            if f.type not in ("number", "array"):
                continue
            bad = _roundtrip(dict(good, **{f.name: value if f.type == "number" else np.array([0.25, value])}))
            assert (bad[f.name] if f.type == "number" else bad[f.name][1]) is None
            assert _errors(stored[topic], bad), (topic, f.name)
            assert _errors(schema_for_topic(topic)[1], bad), (topic, f.name)
            checked.add((spec.pattern, f.name))
    # among them: a state message with a NaN torque, and the peer's realized delay of a tick without a sample
    assert {("/agent/<id>/state", "tau"), ("/agent/<id>/peer/<j>", "delay_realized"),
            ("/agent/<id>/timing", "period")} <= checked


def test_a_live_log_validates_and_has_no_peer_message_without_a_sample(tmp_path):
    """Live agents of ch3_exp on loopback; agent 3 stops after 0.5 s and says BYE, the others run to 1.2 s.
    The agent listening to 3 then holds no sample of 3 (the BYE emptied its ring) and logs no peer message
    of 3 from that tick on (it used to log them with a null realized delay). Every message of every log
    -- state, peer, timing, events -- validates against its stored schema, and the re-run is bit-exact."""
    cfg = scenario_file(tmp_path)
    scen = config.load(cfg)
    early = 3
    listeners = sorted(l.receiver for l in scen.links if l.sender == early)
    assert listeners
    procs = {a.id: start_agent(cfg, a.id, tmp_path / f"a{a.id}.mcap", 0.5 if a.id == early else 1.2)
             for a in scen.agents}
    for i, p in procs.items():
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    for i in procs:
        path = tmp_path / f"a{i}.mcap"
        assert _check_log(path) > 0
        assert all(r.ok for r in rerun.rerun_file(str(path))), i
    for i in listeners:
        log = read_log(tmp_path / f"a{i}.mcap")
        down = [e["t"] for e in events(log, i) if e["kind"] == "peer_down" and e["detail"].get("peer") == early]
        assert len(down) == 1, events(log, i)
        t_state = np.array([m["t"] for m in log.topics[state_topic(i)].messages])
        peer = log.topics[peer_topic(i, early)].messages
        assert (t_state >= down[0]).sum() > 100  # it ran on, with no sample of 3 held
        assert peer and max(m["t"] for m in peer) < down[0]
        assert all(m["delay_realized"] is not None for m in peer)


@pytest.mark.parametrize("spec", [s for s in TOPICS if s.fields], ids=lambda s: s.pattern)
def test_wrong_types_fail_validation(spec):
    """The negative control: the validation above can fail."""
    schema = schema_for_topic(CONCRETE[spec.pattern])[1]
    good = _roundtrip(_sample(spec, 0.5))
    assert _errors(schema, good) == []
    for f in spec.fields:
        if f.type in ("number", "array", "boolean", "object"):
            bad = dict(good, **{f.name: "0.5"})  # a string where a number/array/bool/object belongs
            assert _errors(schema, bad), (spec.pattern, f.name)
        if f.type == "array":
            bad = dict(good, **{f.name: [0.25, "0.5"]})  # a string item
            assert _errors(schema, bad), (spec.pattern, f.name)
            bad = dict(good, **{f.name: [[0.25]]})  # a nested list
            assert _errors(schema, bad), (spec.pattern, f.name)
        if f.required:
            bad = {k: v for k, v in good.items() if k != f.name}
            assert any("required" in e for e in _errors(schema, bad)), (spec.pattern, f.name)
    assert _errors(schema, [good]), spec.pattern  # not an object at all
