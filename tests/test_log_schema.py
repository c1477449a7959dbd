"""The log's JSON schemas, checked as an outside reader would: with the reference jsonschema library.

For every topic of the schema registry (``elsync_rt.log.schema.TOPICS``):

* the schema documents are valid JSON Schema (``check_schema``) of the draft they declare;
* they stay inside the subset Foxglove's jsonschema parser accepts (a port of its rules below);
* real messages -- a short simulated run written by ``elsync_rt.sim.simlog`` and read back with
  ``read_log`` -- and hand-built messages with every field, encoded with the project's own
  ``encode``, validate against the schema stored in the MCAP file (read with the ``mcap``
  package, not the project's reader) and against the Python dict;
* a wrong type, a wrong item type or a missing required field fails validation (so these tests
  can fail).

Known gap (xfail, strict): a message with a non-finite number. ``encode`` writes NaN/inf as JSON
``null`` and the schemas say ``"type": "number"``, so a validator rejects it. Allowing ``null``
takes ``"type": ["number", "null"]``, which Foxglove's parser (mcap-support ``parseJsonSchema``:
``switch (fieldSchema.type)`` with string cases only, ``default: throw "Unsupported type"``)
rejects for the whole channel. The two xfail tests pass, and must lose their marker, once the
schemas allow ``null``; ``test_schemas_stay_in_the_foxglove_subset`` then says what that costs.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import orjson
import pytest
from jsonschema import Draft202012Validator
from jsonschema.validators import validator_for
from mcap.reader import make_reader

from elsync_rt.sim import simlog
from elsync_rt.log import McapLogWriter, encode, read_log
from elsync_rt.log.schema import (
    CONFIG_TOPIC, EVENT_KINDS, TOPICS, TopicSpec, event, events_topic, peer_topic, register_topic,
    schema_for_topic, spec_for_topic, state_topic, timing_topic,
)

from conftest import simulated

# one concrete topic per registered pattern
CONCRETE = {"/config": CONFIG_TOPIC, "/agent/<id>/state": state_topic(2), "/agent/<id>/peer/<j>": peer_topic(2, 1),
            "/agent/<id>/timing": timing_topic(2), "/agent/<id>/events": events_topic(2)}

NAN_SCHEMAS = pytest.mark.xfail(
    strict=True,
    reason="non-finite numbers are written as null but the schemas say 'number'; allowing null "
           "(type ['number', 'null']) is outside what Foxglove's jsonschema parser accepts",
)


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


def _sim_log(tmp_path, name: str, nan: bool = False):
    res = simulated(name, True, 0.05)
    if nan:  # the cached result stays untouched: copies with one non-finite value each
        real, tau = res.delay_realized.copy(), res.tau.copy()
        real[0, 0] = math.nan  # a peer sample before any arrived
        tau[0, -1, 0] = math.inf
        res = dataclasses.replace(res, delay_realized=real, tau=tau)
    path = tmp_path / f"{name}.mcap"
    simlog.write(res, path)
    return path


def _check_log(path) -> int:
    stored = _stored_schemas(path)
    data = read_log(path)
    assert set(stored) == set(data.topics)
    n = 0
    for topic, td in data.topics.items():
        assert td.schema == stored[topic] == schema_for_topic(topic)[1], topic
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


@NAN_SCHEMAS
def test_a_simulated_run_with_non_finite_numbers_validates(tmp_path):
    path = _sim_log(tmp_path, "ch5_sim", nan=True)
    raw = read_log(path)
    assert any(b"null" in r for td in raw.topics.values() for r in td.raw)  # the NaN/inf made it to the file
    _check_log(path)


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


def test_non_finite_numbers_in_free_form_fields_validate():
    """/config and an event's detail are free-form objects: a NaN there is null and allowed today."""
    for pattern, msg in ((CONFIG_TOPIC, _sample(TOPICS[0], math.nan)),
                         ("/agent/<id>/events", event(2.0, "fault", {"source": "law", "command": [math.nan, math.inf]}))):
        topic = CONCRETE.get(pattern, pattern)
        decoded = _roundtrip(msg)
        assert None in (decoded.get("detail", {}).get("command") or decoded["agents"][0]["q0"])
        assert _errors(schema_for_topic(topic)[1], decoded) == []


@NAN_SCHEMAS
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_messages_with_non_finite_numbers_validate(tmp_path, value):
    path = tmp_path / "samples.mcap"
    _write_samples(path, value)
    stored = _stored_schemas(path)
    failures = {}
    for spec in TOPICS:
        topic = CONCRETE[spec.pattern]
        msg = _roundtrip(_sample(spec, value))
        if spec.fields:  # every number and every array's middle element is null now
            assert all(msg[f.name] is None if f.type == "number" else msg[f.name][1] is None
                       for f in spec.fields if f.type in ("number", "array")), msg
        errs = _errors(stored[topic], msg)
        if errs:
            failures[topic] = errs
    assert not failures, failures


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
