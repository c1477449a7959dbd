"""Tests of elsync_rt.log: MCAP writer, reader/recovery, async writer process, schemas, encoding."""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, DataEnd, Footer, Message, SummaryOffset
from mcap.stream_reader import StreamReader, breakup_chunk

from elsync_rt.log import McapLogWriter, available_compressions, encode
from elsync_rt.log.async_writer import AsyncLogWriter
from elsync_rt.log.reader import agent_topic, read_log, recover
from elsync_rt.log.schema import (
    TOPICS,
    event,
    events_topic,
    jsonschema_for,
    peer_topic,
    register_topic,
    schema_for_topic,
    schema_markdown,
    spec_for_topic,
    state_topic,
    timing_topic,
)
from elsync_rt.log.writer import MAGIC

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMPRESSIONS = list(available_compressions())


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def state_msg(i, n=2, rng=None):
    rng = rng or np.random.default_rng(i)
    return {
        "t": i * 1e-3,
        "q": rng.standard_normal(n),
        "e": rng.standard_normal(n),
        "ef": rng.standard_normal(n),
        "tau": rng.standard_normal(n),
        "theta_hat": rng.standard_normal(5),
    }


def write_sample(path, n=3000, compression="zstd", chunk_size=16 * 1024, flush_every=None, **kw):
    """Write n messages over 3 channels; returns (list of (topic, t_ns, data), writer)."""
    w = McapLogWriter(path, compression=compression, chunk_size=chunk_size, **kw)
    cfg = w.add_topic("/config", *schema_for_topic("/config"))
    w.write(cfg, 0, encode({"agents": [{"id": 1}, {"id": 2}], "dt": 0.001}))
    chans = {t: register_topic(w, t, metadata={"agent": "1"}) for t in
             (state_topic(1), timing_topic(1), peer_topic(1, 2))}
    expected = [("/config", 0, encode({"agents": [{"id": 1}, {"id": 2}], "dt": 0.001}))]
    rng = np.random.default_rng(0)
    for i in range(n):
        t_ns = i * 1_000_000
        k = i % 3
        if k == 0:
            topic, d = state_topic(1), encode(state_msg(i, rng=rng))
        elif k == 1:
            topic, d = timing_topic(1), encode({"t": i * 1e-3, "period": 1e-3, "lateness": 2e-6,
                                                "compute": 1.5e-5, "overrun": False})
        else:
            topic, d = peer_topic(1, 2), encode({"t": i * 1e-3, "e": rng.standard_normal(2),
                                                 "ef": rng.standard_normal(2), "delay_requested": 0.1,
                                                 "delay_realized": 0.1003, "late": bool(i % 7 == 0)})
        w.write(chans[topic], t_ns, d)
        expected.append((topic, t_ns, d))
        if flush_every and (i + 1) % flush_every == 0:
            w.flush()
    return expected, w


# ----------------------------------------------------------------- encoding
def test_encode_numpy_and_nonfinite():
    obj = {
        "a": float("nan"), "b": math.inf, "c": -math.inf,
        "arr": np.array([1.0, np.nan, np.inf, -np.inf]),
        "f32": np.array([0.5, np.nan], dtype=np.float32),
        "scalar": np.float64("nan"), "i": np.int64(3), "flag": np.bool_(True),
        "mat": np.eye(2), "strided": np.arange(6.0)[::2], "fortran": np.arange(4.0).reshape(2, 2).T,
        "zero_d": np.array(2.5), "nested": {"x": [1, 2.5, float("nan")]}, 3: "non-str key",
    }
    out = orjson.loads(encode(obj))
    assert out["a"] is None and out["b"] is None and out["c"] is None
    assert out["arr"] == [1.0, None, None, None]
    assert out["f32"] == [0.5, None]
    assert out["scalar"] is None and out["i"] == 3 and out["flag"] is True
    assert out["mat"] == [[1.0, 0.0], [0.0, 1.0]]
    assert out["strided"] == [0.0, 2.0, 4.0]
    assert out["fortran"] == [[0.0, 2.0], [1.0, 3.0]]
    assert out["zero_d"] == 2.5
    assert out["nested"]["x"] == [1, 2.5, None]
    assert out["3"] == "non-str key"
    assert b"NaN" not in encode(obj) and b"Infinity" not in encode(obj)


def test_encode_rejects_unknown_types():
    with pytest.raises(TypeError):
        encode({"x": object()})


# ------------------------------------------------------------------ schemas
def _check_foxglove_subset(schema, where):
    """Foxglove's parseJsonSchema: single string types, objects with properties, typed array items."""
    assert schema["type"] == "object", where
    assert isinstance(schema.get("properties"), dict), where
    for name, f in schema["properties"].items():
        assert name == name.lower(), f"{where}.{name} not lower-case"
        assert isinstance(f["type"], str), f"{where}.{name}"
        assert f["type"] in ("number", "integer", "boolean", "string", "object", "array")
        if f["type"] == "object":
            _check_foxglove_subset(f, f"{where}.{name}")
        if f["type"] == "array":
            assert isinstance(f["items"]["type"], str)


def _validate(value, schema):
    """Tiny validator for the schema subset used here (null is not a number: the writers keep typed fields
    finite, see elsync_rt.log.schema; tests/test_log_schema.py validates with the jsonschema library)."""
    t = schema.get("type")
    if t == "object":
        assert isinstance(value, dict)
        for r in schema.get("required", []):
            assert r in value, f"missing {r}"
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                _validate(value[k], sub)
    elif t == "array":
        assert isinstance(value, list)
        for v in value:
            _validate(v, schema["items"])
    elif t == "number":
        assert isinstance(value, (int, float)) and not isinstance(value, bool), value
    elif t == "integer":
        assert isinstance(value, int) and not isinstance(value, bool)
    elif t == "boolean":
        assert isinstance(value, bool)
    elif t == "string":
        assert isinstance(value, str)


def test_schemas_foxglove_compatible_and_contract_fields():
    for spec in TOPICS:
        _check_foxglove_subset(jsonschema_for(spec), spec.pattern)
    contract = {
        "/agent/1/state": {"t", "q", "e", "ef", "tau", "x"},
        "/agent/1/peer/2": {"t", "e", "ef", "delay_requested", "delay_realized", "late"},
        "/agent/1/timing": {"t", "lateness", "compute", "overrun", "period"},
        "/agent/1/events": {"t", "kind", "detail"},
    }
    for topic, names in contract.items():
        _, sch = schema_for_topic(topic)
        assert names <= set(sch["properties"]), topic
    _, st_schema = schema_for_topic("/agent/7/state")
    assert set(st_schema["required"]) == {"t", "q", "e", "ef", "tau"}
    assert spec_for_topic("/agent/3/peer/12").schema_name == "elsync.PeerSample"
    with pytest.raises(KeyError):
        spec_for_topic("/agent/3/bogus")


def test_example_messages_validate():
    examples = {
        state_topic(1): orjson.loads(encode(state_msg(1))),
        peer_topic(1, 2): {"t": 0.1, "e": [0.0, 1.0], "ef": [0.1, 0.2], "delay_requested": 0.1,
                           "delay_realized": 0.12, "late": False},
        timing_topic(1): {"t": 0.1, "period": 1e-3, "lateness": 1e-6, "compute": 1e-5, "overrun": False},
        events_topic(1): event(0.5, "peer_down", "peer 2 silent for 0.5 s"),
    }
    for topic, msg in examples.items():
        _validate(msg, schema_for_topic(topic)[1])
    with pytest.raises(AssertionError):  # a NaN in a typed field is null, which is not a number
        _validate(orjson.loads(encode({**state_msg(1), "q": np.array([np.nan, 1.0])})),
                  schema_for_topic(state_topic(1))[1])
    assert examples[events_topic(1)]["detail"] == {"text": "peer 2 silent for 0.5 s"}


def test_schema_markdown_lists_every_field():
    md = schema_markdown()
    for spec in TOPICS:
        assert f"`{spec.pattern}`" in md
        for f in spec.fields:
            assert f"`{f.name}`" in md
    # every table row has the same number of cells
    rows = [line for line in md.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in rows}) == 1


# ------------------------------------------------------------------- writer
@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_roundtrip_official_reader(tmp_path, compression):
    path = tmp_path / "a.mcap"
    expected, w = write_sample(path, n=3000, compression=compression)
    assert w.compression == compression
    w.close()
    w.close()  # idempotent
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        got = [(c.topic, m.log_time, m.data) for s, c, m in r.iter_messages(log_time_order=False)]
        assert got == expected
        assert r.get_header().profile == "elsync"
        summary = r.get_summary()
        stats = summary.statistics
        assert stats.message_count == len(expected)
        assert stats.channel_count == 4 and stats.schema_count == 4
        assert stats.chunk_count == len(summary.chunk_indexes) > 5
        assert stats.message_start_time == 0 and stats.message_end_time == expected[-1][1]
        by_topic = {}
        for topic, _, _ in expected:
            by_topic[topic] = by_topic.get(topic, 0) + 1
        assert {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()} == by_topic
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
            sch = summary.schemas[ch.schema_id]
            assert sch.encoding == "jsonschema"
            name, schema = schema_for_topic(ch.topic)
            assert sch.name == name and orjson.loads(sch.data) == schema
            if ch.topic != "/config":
                assert ch.metadata == {"agent": "1"}
        # ordered iteration (log-time order) works too
        f.seek(0)
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
        assert times == sorted(t for _, t, _ in expected)
    with open(path, "rb") as f:
        got = [(c.topic, m.log_time, m.data)
               for s, c, m in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)]
    assert got == expected
    # decoded through mcap's own decoder path is plain JSON
    assert orjson.loads(got[1][2])["t"] == 0.0


@pytest.mark.skipif("zstd" not in COMPRESSIONS, reason="zstandard not installed")
def test_index_and_summary_records_are_consistent(tmp_path):
    path = tmp_path / "idx.mcap"
    expected, w = write_sample(path, n=2000, compression="zstd")
    w.close()
    data = path.read_bytes()
    assert data[:8] == MAGIC and data[-8:] == MAGIC
    records = []
    with open(path, "rb") as f:
        sr = StreamReader(f, emit_chunks=True, validate_crcs=True)  # checks chunk + data-section CRC
        for rec in sr.records:
            records.append(rec)
    chunks = [r for r in records if isinstance(r, Chunk)]
    # walk the raw file to learn each top-level record's offset
    offsets = []
    p = 8
    while p < len(data) - 8:
        op, ln = struct.unpack_from("<BQ", data, p)
        offsets.append((op, p, 9 + ln))
        p += 9 + ln
    assert p == len(data) - 8
    chunk_offs = [(o, ln) for op, o, ln in offsets if op == 0x06]
    mi_offs = [o for op, o, ln in offsets if op == 0x07]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert [(ci.chunk_start_offset, ci.chunk_length) for ci in summary.chunk_indexes] == chunk_offs
    all_mi = []
    for ci, chunk in zip(summary.chunk_indexes, chunks):
        inner = breakup_chunk(chunk, validate_crc=True)
        assert ci.compressed_size == len(chunk.data)
        assert ci.message_start_time == chunk.message_start_time
        assert ci.message_end_time == chunk.message_end_time
        msgs = [m for m in inner if isinstance(m, Message)]
        assert chunk.message_start_time == min(m.log_time for m in msgs)
        assert chunk.message_end_time == max(m.log_time for m in msgs)
        # message indexes: offsets point at the right message records
        import zstandard
        raw = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        assert len(raw) == ci.uncompressed_size == chunk.uncompressed_size
        assert zlib.crc32(raw) == chunk.uncompressed_crc
        for cid, mio in ci.message_index_offsets.items():
            assert mio in mi_offs
            op, ln = struct.unpack_from("<BQ", data, mio)
            assert op == 0x07
            (chan,) = struct.unpack_from("<H", data, mio + 9)
            assert chan == cid
            (nb,) = struct.unpack_from("<I", data, mio + 11)
            pairs = np.frombuffer(data[mio + 15:mio + 15 + nb], dtype="<u8").reshape(-1, 2)
            assert list(pairs[:, 0]) == sorted(pairs[:, 0])
            for t, off in pairs:
                op, ln, c2, seq, lt, pt = struct.unpack_from("<BQHIQQ", raw, int(off))
                assert (op, c2, lt, pt) == (0x05, cid, t, t)
            all_mi.append(len(pairs))
        assert ci.message_index_length == sum(
            ln for op, o, ln in offsets if op == 0x07 and o in ci.message_index_offsets.values())
    assert sum(all_mi) == len(expected)
    # footer, summary offsets and summary CRC
    footer = records[-1]
    assert isinstance(footer, Footer)
    end_footer_fields = len(data) - 8 - 4
    assert footer.summary_crc == zlib.crc32(data[footer.summary_start:end_footer_fields])
    sos = [r for r in records if isinstance(r, SummaryOffset)]
    assert {so.group_opcode for so in sos} == {0x03, 0x04, 0x08, 0x0B}
    for so in sos:
        op, _ = struct.unpack_from("<BQ", data, so.group_start)
        assert op == so.group_opcode
    dataend = [r for r in records if isinstance(r, DataEnd)][0]
    de_off = [o for op, o, ln in offsets if op == 0x0F][0]
    assert dataend.data_section_crc == zlib.crc32(data[:de_off])


def test_chunks_close_on_time_span(tmp_path):
    path = tmp_path / "span.mcap"
    w = McapLogWriter(path, chunk_size=64 << 20, chunk_span_ns=250_000_000)
    c = w.add_channel("/x", 0)
    for i in range(2000):  # 2 s at 1 kHz
        w.write(c, i * 1_000_000, b'{"t":1}')
    w.close()
    with open(path, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    assert len(cis) == 8
    assert all(ci.message_end_time - ci.message_start_time < 250_000_000 for ci in cis)


def test_write_many_equals_write_and_edge_cases(tmp_path):
    datas = [encode({"t": i, "v": [i] * (i % 50)}) for i in range(500)]
    times = np.arange(500, dtype=np.int64)[::-1] * 1000  # decreasing: index must be sorted
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p, many in ((a, False), (b, True)):
        w = McapLogWriter(p, chunk_size=4096)
        c = w.add_channel("/x", 0)
        if many:
            w.write_many(c, times, datas)
        else:
            for t, d in zip(times, datas):
                w.write(c, int(t), d)
        big = b"[" + b"1," * 10000 + b"1]"  # larger than chunk_size: own chunk
        w.write(c, 10**12, big)
        assert w.message_count == 501
        w.close()
        with pytest.raises(ValueError):
            w.write(c, 0, b"{}")
        with pytest.raises(ValueError):
            w.flush()
    assert a.read_bytes() == b.read_bytes()
    with open(a, "rb") as f:
        r = make_reader(f)
        got = [m.data for _, _, m in r.iter_messages()]
    assert got == datas[::-1] + [big]


def test_empty_file_and_negative_time(tmp_path):
    p = tmp_path / "e.mcap"
    w = McapLogWriter(p)
    c = w.add_channel("/x", 0)
    with pytest.raises(struct.error):
        w.write(c, -1, b"{}")
    w.close()
    with open(p, "rb") as f:
        r = make_reader(f)
        assert list(r.iter_messages()) == []
        assert r.get_summary().statistics.message_count == 0
    d = read_log(p)
    assert not d.truncated and d.message_count == 0 and "/x" in d.topics


# ------------------------------------------------------------------- reader
def test_read_log_helpers(tmp_path):
    path = tmp_path / "r.mcap"
    expected, w = write_sample(path, n=900)
    s = register_topic(w, state_topic(2))
    w.write(s, 5, encode({"t": 5e-9, "q": [float("nan"), 1.0], "e": [0, 0], "ef": [0, 0], "tau": [0, 0]}))
    w.close()
    for engine in ("fast", "mcap"):
        d = read_log(path, engine=engine)
        assert not d.truncated and d.lost_log_time_ns == 0
        assert d.config == {"agents": [{"id": 1}, {"id": 2}], "dt": 0.001}
        assert d.agent_ids() == ["1", "2"]
        st_ = d[state_topic(1)]
        assert len(st_) == 300 and d.statistics[state_topic(1)] == 300
        t, q = st_.field("q")
        assert q.shape == (300, 2) and np.allclose(t, np.arange(0, 900, 3) * 1e-3)
        assert st_.raw == [x[2] for x in expected if x[0] == state_topic(1)]
        _, late = d.field(peer_topic(1, 2), "late", dtype=bool)
        assert late.dtype == bool and late.sum() == sum(1 for i in range(900) if i % 3 == 2 and i % 7 == 0)
        _, q2 = d.field(state_topic(2), "q")
        assert np.isnan(q2[0, 0]) and q2[0, 1] == 1.0
        assert d[state_topic(1)].schema["title"] == "elsync.AgentState"


def test_agent_ids_come_from_topic_names(tmp_path):
    assert agent_topic("/agent/2/state") == ("2", "state")
    assert agent_topic("/agent/2/peer/13") == ("2", "peer/13")
    assert agent_topic("/agent/x") == ("x", "")
    assert agent_topic("/config") is None and agent_topic("/agent") is None and agent_topic("agent/2/state") is None
    path = tmp_path / "ids.mcap"
    w = McapLogWriter(path)
    for topic in (state_topic(10), state_topic(2), peer_topic(2, 10), peer_topic(2, 3), peer_topic(10, 2),
                  "/agent/bad/state", "/agent/2/peer/x", "/agent/2/state/extra", "/config"):
        w.write(w.add_channel(topic, 0), 0, b"{}")
    w.close()
    d = read_log(path)
    assert d.agent_ids() == ["2", "10", "bad"]
    assert d.state_agent_ids() == [2, 10]
    assert d.peer_ids(2) == [3, 10] and d.peer_ids(10) == [2] and d.peer_ids(7) == []


def _chunk_ranges(path):
    with open(path, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    return [(ci.chunk_start_offset + ci.chunk_length, ci.message_start_time, ci.message_end_time) for ci in cis]


@pytest.fixture(scope="module")
def truncation_sample(tmp_path_factory):
    path = tmp_path_factory.mktemp("trunc") / "full.mcap"
    expected, w = write_sample(path, n=1500, chunk_size=1 << 20, flush_every=100)
    w.close()
    return path, expected, _chunk_ranges(path), path.read_bytes()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0))
def test_truncated_file_recovers_every_complete_chunk(truncation_sample, tmp_path, frac):
    path, expected, ranges, data = truncation_sample
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)  # Footer.summary_start
    cut = int(frac * len(data))
    p = tmp_path / f"cut_{cut}.mcap"
    p.write_bytes(data[:cut])
    # chunk k holds messages [1 + 100 k, 1 + 100 (k+1)) (+ the /config message in chunk 0)
    complete = sum(1 for end, _, _ in ranges if end <= cut)
    n_expected = 0 if complete == 0 else 1 + 100 * complete
    want = expected[:n_expected]
    results = []
    for engine in ("fast", "mcap"):
        d = read_log(p, engine=engine)
        got = sorted((topic, int(t), raw) for topic, td in d.topics.items() for t, raw in zip(td.log_time_ns, td.raw))
        assert got == sorted(want), engine
        assert d.complete_chunks == complete or engine == "mcap"
        intact = cut == len(data)
        assert d.truncated == (not intact)
        if want:
            assert d.last_log_time_ns == max(t for _, t, _ in want)
        if d.truncated and cut >= summary_start:
            assert d.lost_log_time_ns == 0 and d.data_complete  # cut after DataEnd: nothing lost
        elif d.truncated and complete == len(ranges):
            assert d.lost_log_time_ns is None  # more chunks might have followed: unknown
        if d.truncated and complete < len(ranges) and d.lost_log_time_ns is not None:
            # a partially written chunk's header told how much log time it held
            assert d.lost_log_time_ns == ranges[complete][2] - (d.last_log_time_ns or ranges[complete][1])
        results.append(got)
    assert results[0] == results[1]


def test_truncated_inside_chunk_reports_lost_time(truncation_sample, tmp_path):
    path, expected, ranges, data = truncation_sample
    end3 = ranges[3][0]
    cut = end3 - 50  # inside chunk 3
    p = tmp_path / "c.mcap"
    p.write_bytes(data[:cut])
    d = read_log(p)
    assert d.truncated and d.complete_chunks == 3
    assert d.lost_log_time_ns == ranges[3][2] - d.last_log_time_ns > 0
    assert "truncated" in d.recovery_report()
    out = tmp_path / "fixed.mcap"
    recover(p, out)
    with open(out, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        got = [(c.topic, m.log_time, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
        assert r.get_summary().statistics.message_count == len(got) == 301
    assert got == expected[:301]
    assert not read_log(out).truncated


def test_corrupt_chunk_stops_reading(truncation_sample, tmp_path):
    path, expected, ranges, data = truncation_sample
    bad = bytearray(data)
    pos = ranges[3][0] - 100  # inside the 4th chunk's compressed bytes
    bad[pos] ^= 0xFF
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(bad))
    d = read_log(p)
    assert d.corrupt is not None and d.truncated
    got = sorted((topic, int(t), raw) for topic, td in d.topics.items() for t, raw in zip(td.log_time_ns, td.raw))
    assert got == sorted(expected[:301])  # the three chunks before the damaged one


_KILL_WRITER = textwrap.dedent("""
    import sys, time
    from elsync_rt.log import McapLogWriter, encode
    w = McapLogWriter(sys.argv[1], chunk_size=1 << 20, chunk_span_ns=50_000_000)
    c = w.add_channel("/agent/1/state", w.add_schema("s", {"type": "object", "properties": {}}))
    i = 0
    while True:
        w.write(c, i * 1_000_000, encode({"t": i * 1e-3, "i": i}))
        i += 1
        if i == 1000:
            print("ready", flush=True)
        if i % 100 == 0:
            time.sleep(0.001)
""")


def test_sigkill_writer_mid_run(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_WRITER, str(path)], stdout=subprocess.PIPE, env=_env())
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # no footer at the end: the mcap library refuses the summary (RecordLengthLimitExceeded for the chunk
    # bytes read as a record, or "expected footer" -- all McapError)
    with pytest.raises(McapError):
        with open(path, "rb") as f:
            make_reader(f).get_summary()
    d = read_log(path)
    assert d.truncated and d.corrupt is None
    raw = d["/agent/1/state"].raw
    assert len(raw) >= 950  # chunks of 50 ms log time: at most one chunk lost
    assert [orjson.loads(b)["i"] for b in raw] == list(range(len(raw)))
    assert d.last_log_time_ns == (len(raw) - 1) * 1_000_000
    d2 = read_log(path, engine="mcap")
    assert d2["/agent/1/state"].raw == raw
    out = tmp_path / "rec.mcap"
    recover(path, out)
    with open(out, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == len(raw)


# ------------------------------------------------------------- async writer
def _read_all(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        return [(c.topic, m.log_time, m.data) for _, c, m in r.iter_messages(log_time_order=False)], r.get_summary()


def test_async_writer_nothing_lost(tmp_path):
    path = tmp_path / "live.mcap"
    w = AsyncLogWriter(path, events_topic=events_topic(1), chunk_size=64 * 1024)
    cs = register_topic(w, state_topic(1))
    ct = register_topic(w, timing_topic(1))
    ce = register_topic(w, events_topic(1))
    expected = []
    rng = np.random.default_rng(1)
    for i in range(2000):
        t = i * 1_000_000
        d1 = encode(state_msg(i, rng=rng))
        d2 = encode({"t": i * 1e-3, "period": 1e-3, "lateness": 0.0, "compute": 1e-5, "overrun": False})
        assert w.put(cs, t, d1) and w.put(ct, t, d2)
        expected += [(state_topic(1), t, d1), (timing_topic(1), t, d2)]
        if i == 1500:
            w.put(ce, t, encode(event(i * 1e-3, "info", "half way")))
            expected.append((events_topic(1), t, encode(event(i * 1e-3, "info", "half way"))))
        assert w.end_tick()
        if i % 5 == 0:
            time.sleep(0.004)  # ~1 kHz on average, like the real loop
    w.flush()
    assert w.close() == 0
    assert w.close() == 0  # idempotent
    assert w.dropped == 0 and w.sent == len(expected)
    got, summary = _read_all(path)
    assert got == expected
    assert summary.statistics.message_count == len(expected)


def test_async_writer_drops_and_counts_when_pipe_full(tmp_path):
    path = tmp_path / "drop.mcap"
    w = AsyncLogWriter(path, pipe_size=4096, max_batch=2048, events_topic=events_topic(1), poll_s=0.001)
    assert w.pipe_size == 4096
    cs = register_topic(w, state_topic(1))
    time.sleep(0.5)  # let the child start, then freeze it
    os.kill(w.process.pid, signal.SIGSTOP)
    try:
        d = encode({"t": 0.0, "q": [0.0, 1.0], "e": [0, 0], "ef": [0, 0], "tau": [0, 0]})
        results = []

        def loop():
            for i in range(500):
                ok = w.put(cs, i * 1_000_000, d) and w.put(cs, i * 1_000_000, d)
                results.append(w.end_tick() and ok)

        import threading
        th = threading.Thread(target=loop, daemon=True)
        th.start()
        th.join(60.0)  # a hang guard only (a blocking write would never return while the reader is stopped)
        finished = not th.is_alive()
    finally:
        os.kill(w.process.pid, signal.SIGCONT)
    # never blocked on the full pipe: with the reader stopped, all 500 ticks ended; what fit in the pipe went
    # through, every other tick's batch was dropped and counted, tick by tick
    assert finished and len(results) == 500
    assert w.dropped > 0 and w.dropped_batches > 0
    assert w.sent + w.dropped == 1000
    assert results.count(False) == w.dropped_batches and w.dropped == 2 * w.dropped_batches
    assert w.sent * len(d) <= w.pipe_size  # only what fits in the 4 KiB pipe (frames are longer than d)
    # too big for one batch: dropped at put()
    assert not w.put(cs, 10**9, b"x" * 5000)
    assert w.close() == 0
    got, summary = _read_all(path)
    states = [g for g in got if g[0] == state_topic(1)]
    assert len(states) == w.sent
    ev = [orjson.loads(g[2]) for g in got if g[0] == events_topic(1)]
    assert len(ev) == 1 and ev[0]["kind"] == "log_dropped"
    assert ev[0]["detail"]["dropped"] == w.dropped


def test_async_partial_writes_keep_frames_whole(tmp_path):
    """Batches larger than the pipe: partial writes must never split a frame."""
    path = tmp_path / "partial.mcap"
    w = AsyncLogWriter(path, pipe_size=4096, max_batch=64 * 1024, poll_s=0.001)
    c = w.add_channel("/x", 0)
    time.sleep(0.3)
    os.kill(w.process.pid, signal.SIGSTOP)
    try:
        puts = []
        for tick in range(20):
            for k in range(40):
                d = encode({"tick": tick, "k": k, "pad": "y" * (k * 7 % 300)})
                assert w.put(c, tick * 1_000_000 + k, d)
                puts.append(d)
            w.end_tick()
    finally:
        os.kill(w.process.pid, signal.SIGCONT)
    assert w.close() == 0
    got, _ = _read_all(path)
    data = [g[2] for g in got if g[0] == "/x"]
    assert len(data) == w.sent and w.sent + w.dropped == len(puts)
    assert set(data) <= set(puts)
    assert w.sent > 0


_ASYNC_PARENT = textwrap.dedent("""
    import sys, time
    from elsync_rt.log import encode
    from elsync_rt.log.async_writer import AsyncLogWriter
    from elsync_rt.log.schema import register_topic, state_topic
    if __name__ == "__main__":
        w = AsyncLogWriter(sys.argv[1], idle_flush_s=0.2)
        c = register_topic(w, state_topic(1))
        print(w.process.pid, flush=True)
        i = 0
        while True:
            w.put(c, i * 1_000_000, encode({"t": i * 1e-3, "i": i, "q": [0, 0], "e": [0, 0], "ef": [0, 0], "tau": [0, 0]}))
            w.end_tick()
            i += 1
            if i == 300:
                print("ready", flush=True)
            time.sleep(0.001)
""")


def test_async_parent_sigkill_writer_finishes_file(tmp_path):
    path = tmp_path / "orphan.mcap"
    script = tmp_path / "parent.py"
    script.write_text(_ASYNC_PARENT)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, env=_env())
    child_pid = int(proc.stdout.readline())
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20
    summary = None
    while time.monotonic() < deadline:
        data = path.read_bytes()
        if data.endswith(MAGIC) and len(data) > 16:
            try:
                got, summary = _read_all(path)
                break
            except Exception:
                pass
        time.sleep(0.1)
    assert summary is not None, "writer process did not finish the file after the parent died"
    idx = [orjson.loads(g[2])["i"] for g in got]
    assert len(idx) >= 300 and idx == list(range(len(idx)))
    d = read_log(path)
    assert not d.truncated
    # the writer process has exited
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and _pid_alive(child_pid):
        time.sleep(0.05)
    assert not _pid_alive(child_pid)


def _pid_alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_async_writer_process_killed_leaves_recoverable_file(tmp_path):
    path = tmp_path / "wk.mcap"
    w = AsyncLogWriter(path, chunk_span_ns=20_000_000, idle_flush_s=0.05)
    c = w.add_channel("/x", 0)
    for i in range(200):
        w.put(c, i * 1_000_000, encode({"i": i}))
        w.end_tick()
        time.sleep(0.001)
    time.sleep(0.3)
    os.kill(w.process.pid, signal.SIGKILL)
    w.process.join(5)
    for i in range(200, 400):  # the loop side must not notice beyond counting drops
        w.put(c, i * 1_000_000, encode({"i": i}))
        w.end_tick()
    assert not w.alive and w.dropped > 0
    w.close()
    d = read_log(path)
    assert d.truncated
    idx = [orjson.loads(b)["i"] for b in d["/x"].raw]
    assert idx == list(range(len(idx))) and len(idx) >= 150


def test_async_writer_fork_start_method(tmp_path):
    path = tmp_path / "fork.mcap"
    w = AsyncLogWriter(path, start_method="fork")
    c = register_topic(w, timing_topic(3))
    for i in range(100):
        w.put_obj(c, i, {"t": i * 1e-9, "period": 1e-3, "lateness": 0.0, "compute": 0.0, "overrun": False})
        w.end_tick()
    assert w.close() == 0
    got, _ = _read_all(path)
    assert len(got) == 100 and w.dropped == 0


def test_async_writer_sigterm_finishes_file(tmp_path):
    path = tmp_path / "term.mcap"
    w = AsyncLogWriter(path)
    c = w.add_channel("/x", 0)
    for i in range(50):
        w.put(c, i, b'{"i":1}')
        w.end_tick()
    time.sleep(0.2)
    w.process.terminate()
    w.process.join(10)
    assert w.process.exitcode == 0
    got, summary = _read_all(path)
    assert len(got) == 50
    w.close()


def test_async_writer_start_failure_is_reported(tmp_path):
    with pytest.raises(OSError, match="cannot start the log writer"):
        AsyncLogWriter(tmp_path / "no" / "such" / "dir" / "x.mcap")


def test_async_writer_skips_unknown_channel_ids(tmp_path):
    path = tmp_path / "bad.mcap"
    w = AsyncLogWriter(path)
    c = w.add_channel("/x", 0)
    w.put(c, 1, b'{"i":1}')
    w.put(0, 2, b'{"i":2}')
    w.put(99, 3, b'{"i":3}')
    w.put(c, 4, b'{"i":4}')
    assert not w.put(70000, 5, b"{}") and w.rejected == 1
    w.end_tick()
    assert w.close() == 0
    got, _ = _read_all(path)
    assert [g[2] for g in got if g[0] == "/x"] == [b'{"i":1}', b'{"i":4}']
    ev = [orjson.loads(g[2]) for g in got if g[0] == "/log/events"]
    assert ev[0]["detail"]["unknown_channel"] == 2


# --------------------------------------------------------------------------
# write_batch: the simulator's bulk path writes exactly what one write per message writes

def _ops_for(seed: int):
    import random

    rng = random.Random(seed)
    kw = dict(chunk_size=rng.choice([1024, 2048, 5000, 1 << 20]), chunk_span_ns=rng.choice([1, 10, 100, 10**9]),
              compression=rng.choice(available_compressions()), crc=rng.random() < 0.8)
    ops, t = [], 0
    for _ in range(rng.randint(0, 10)):
        r = rng.random()
        if r < 0.2:
            ops.append(("one", rng.randint(1, 5), rng.randint(0, 2000), bytes(rng.randrange(256) for _ in
                                                                             range(rng.choice([0, 5, 100, 3000])))))
        elif r < 0.28:
            ops.append(("flush",))
        else:
            k = rng.randint(0, 200)
            ts = ([t + i * rng.randint(0, 3) for i in range(k)] if rng.random() < 0.6 else
                  [rng.randint(0, 2000) for _ in range(k)])  # unsorted times too
            t = max(ts + [t])
            ch = rng.randint(1, 5) if rng.random() < 0.3 else np.array([rng.randint(1, 5) for _ in range(k)])
            ds = [bytes([65 + i % 26]) * rng.choice([0, 1, 10, 200, 1500, 6000]) for i in range(k)]
            ops.append(("batch", ch, np.array(ts, dtype=np.int64), ds))
    return kw, ops


def _gapped(datas) -> tuple[np.ndarray, bytes]:
    """write_gapped's layout of ``datas``, the gaps filled with junk (the writer must overwrite it)."""
    from elsync_rt.log.writer import RECORD_GAP

    return (np.array([len(d) for d in datas], np.int64),
            b"".join(b"\xa5" * RECORD_GAP + d for d in datas) + b"tail junk past the last message")


def _write_ops(path, kw, ops, batch) -> int:
    """batch: False (a write per message), True (write_batch) or "gapped" (write_gapped)."""
    w = McapLogWriter(path, **kw)
    for i in range(5):
        w.add_channel(f"/c{i}", 0)
    for op in ops:
        if op[0] == "one":
            w.write(*op[1:])
        elif op[0] == "flush":
            w.flush()
        elif batch == "gapped":
            w.write_gapped(op[1], op[2], *_gapped(op[3]))
        elif batch:
            w.write_batch(*op[1:])
        else:
            _, ch, ts, ds = op
            for c, t, d in zip(np.broadcast_to(ch, len(ds)), ts, ds):
                w.write(int(c), int(t), d)
    n = w.message_count
    w.close()
    return n


@pytest.mark.parametrize("seed", range(40))
def test_write_batch_writes_the_bytes_of_one_write_per_message(tmp_path, seed):
    kw, ops = _ops_for(seed)
    a = _write_ops(tmp_path / "a.mcap", kw, ops, batch=False)
    b = _write_ops(tmp_path / "b.mcap", kw, ops, batch=True)
    assert a == b and (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    with open(tmp_path / "b.mcap", "rb") as f:
        r = make_reader(f)
        assert sum(1 for _ in r.iter_messages()) == r.get_summary().statistics.message_count == b


@pytest.mark.parametrize("seed", range(40))
def test_write_gapped_writes_the_bytes_of_write_batch(tmp_path, seed):
    """The compiled log encoder's layout (each message after a junk-filled gap) gives write_batch's file."""
    kw, ops = _ops_for(seed)
    a = _write_ops(tmp_path / "a.mcap", kw, ops, batch=True)
    b = _write_ops(tmp_path / "b.mcap", kw, ops, batch="gapped")
    assert a == b and (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_write_gapped_rejects_a_buffer_shorter_than_its_messages(tmp_path):
    w = McapLogWriter(tmp_path / "g.mcap")
    c = w.add_channel("/x", 0)
    lens, buf = _gapped([b"{}", b"[1]"])
    with pytest.raises(ValueError, match="shorter"):
        w.write_gapped(c, 0, lens + 100, buf)
    w.write_gapped(c, [0, 1], lens, buf)
    w.close()
    assert [m.data for _, _, m in make_reader(open(tmp_path / "g.mcap", "rb")).iter_messages()] == [b"{}", b"[1]"]


def test_write_batch_rejects_what_write_rejects(tmp_path):
    w = McapLogWriter(tmp_path / "e.mcap")
    c = w.add_channel("/x", 0)
    for bad, exc in (((c, -1, [b"{}"]), struct.error), ((c + 1, 0, [b"{}"]), ValueError),
                     ((c, 0.5, [b"{}"]), TypeError)):
        with pytest.raises(exc):
            w.write_batch(*bad)
    w.write_batch(c, 0, [])
    assert w.message_count == 0
    w.close()
    with pytest.raises(ValueError):
        w.write_batch(c, 0, [b"{}"])


@pytest.mark.parametrize("threads", [True, 3])
@pytest.mark.parametrize("seed", range(12))
def test_background_compression_writes_the_same_bytes(tmp_path, seed, threads):
    """Chunks compressed on worker threads (several in flight, flushes and oversized messages between)
    give the file of the writer that compresses each chunk as it closes."""
    kw, ops = _ops_for(seed)
    kw = dict(kw, compression="zstd")
    a = _write_ops(tmp_path / "a.mcap", kw, ops, batch=True)
    b = _write_ops(tmp_path / "b.mcap", dict(kw, background=threads), ops, batch=True)
    assert a == b and (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_background_flush_puts_every_chunk_in_the_file(tmp_path):
    """``flush`` with chunks in flight waits for them: the file then holds every message written (as the
    reader of a cut log sees it)."""
    from elsync_rt.log.reader import read_log

    w = McapLogWriter(tmp_path / "f.mcap", chunk_size=4096, background=True)
    ch = w.add_channel("/c", 0)
    w.write_batch(np.full(3000, ch), np.arange(3000, dtype=np.int64), [b"{\"t\":1}"] * 3000)
    assert w._pending  # several chunks closed inside the batch are still compressing or waiting
    w.flush()
    assert not w._pending
    assert len(read_log(tmp_path / "f.mcap").topics["/c"].messages) == 3000  # no summary yet: a cut log
    w.close()
