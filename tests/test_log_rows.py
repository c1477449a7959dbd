"""Tests of the row hand-off (elsync_rt.log.rows, AsyncLogWriter.put_rows / put_row).

The contract: a message logged as a row of float64 comes out of the writer
process with the same channel, log time and bytes as ``put(encode(dict))`` of
the equivalent dict, in the same order, mixed with ordinary puts; bad rows are
rejected and counted on the loop side and never reach the file.
"""

from __future__ import annotations

import struct
import types

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_log import _read_all, state_msg  # the async-writer tests' reader (validates CRCs) and state dicts

from elsync_rt.log import McapLogWriter, encode, read_log
from elsync_rt.log import async_writer as aw
from elsync_rt.log.async_writer import AsyncLogWriter
from elsync_rt.log.rows import (
    RowLayout,
    boolean,
    peer_layout,
    register_row_topic,
    scalar,
    state_layout,
    timing_layout,
    vector,
)
from elsync_rt.log.schema import (
    event,
    events_topic,
    peer_topic,
    register_topic,
    spec_for_topic,
    state_topic,
    timing_topic,
)

F64_SPECIAL = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), 5e-324, -5e-324, 2.2250738585072014e-308,
               1.7976931348623157e308, -1.7976931348623157e308, 1e-7, 1e16, 1e21, 1e22, 0.1, 1 / 3, 123456789.0,
               9007199254740993.0, 1e-300, 4.35, 100.0]


def _bits_to_f64(u: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", u))[0]


floats = st.one_of(
    st.sampled_from(F64_SPECIAL),
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.integers(0, 2**64 - 1).map(_bits_to_f64),  # every bit pattern, NaN payloads and signed NaN included
)


# --------------------------------------------------------- float formatting
@settings(max_examples=2000, deadline=None)
@given(floats)
def test_orjson_writes_python_and_numpy_floats_alike(x):
    """The premise of the row path: a float64 read back from a row (Python float, numpy scalar, array
    element, list element) is written with the same bytes as the value the agent puts in its dict."""
    ref = encode(x)
    assert encode(np.float64(x)) == ref
    assert encode(np.array([x])) == b"[" + ref + b"]"
    assert encode([x]) == b"[" + ref + b"]"
    assert encode(float(np.array([x])[0])) == ref
    if x != x or x in (float("inf"), -float("inf")):
        assert ref == b"null"


# ------------------------------------------------------------- layouts
_NAMES = ["t", "q", "e", "ef", "tau", "a", "b_hat", "x", "late", "z9", "über", 'quo"te', "back\\slash"]


@st.composite
def layout_and_msg(draw):
    names = draw(st.lists(st.sampled_from(_NAMES), min_size=0, max_size=9, unique=True))
    fields, msg, row = [], {}, []
    for name in names:
        kind = draw(st.sampled_from(["float", "np_float", "bool", "vector"]))
        if kind == "bool":
            b = draw(st.booleans())
            fields.append(boolean(name))
            msg[name] = b
            row.append(1.0 if b else 0.0)
        elif kind == "vector":
            vals = draw(st.lists(floats, min_size=0, max_size=7))
            fields.append(vector(name, len(vals)))
            msg[name] = np.array(vals, dtype=np.float64)
            row += vals
        else:
            x = draw(floats)
            fields.append(scalar(name))
            msg[name] = x if kind == "float" else np.float64(x)
            row.append(x)
    pad = draw(st.lists(floats, max_size=3))  # slots past the layout's width are ignored
    return RowLayout(fields), msg, np.array(row + pad, dtype=np.float64)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layout_and_msg())
def test_layout_encode_equals_encode_of_dict(case):
    lay, msg, row = case
    assert lay.width <= row.shape[0]
    assert lay.encode(row) == encode(msg)
    assert lay.encode(row[:lay.width].tolist()) == encode(msg)  # a plain list works too
    # offsets: each field's slots are where the layout says, packed in order
    off = 0
    for f in lay.fields:
        assert lay.offset(f.name) == off and lay.size(f.name) == f.size
        off += f.size
    assert off == lay.width
    # row() is the inverse (as bit patterns: NaN != NaN)
    assert lay.row(msg).view(np.uint64).tolist() == row[:lay.width].view(np.uint64).tolist()
    assert RowLayout.from_spec(orjson.loads(encode(lay.spec()))) == lay


def test_bool_slot_is_true_unless_zero():
    lay = RowLayout([boolean("a"), boolean("b"), boolean("c"), boolean("d")])
    assert lay.encode(np.array([0.0, -0.0, 2.0, np.nan])) == b'{"a":false,"b":false,"c":true,"d":true}'


def test_layout_rejects_bad_fields():
    with pytest.raises(ValueError):
        RowLayout([scalar("t"), scalar("t")])
    with pytest.raises(ValueError):
        RowLayout([("x", "int")])
    with pytest.raises(ValueError):
        vector("v", -1)
    with pytest.raises(ValueError):
        RowLayout([("b", "bool", 2)])
    with pytest.raises(ValueError):
        state_layout(2, 2, 2).encode(np.zeros(8))  # shorter than the width
    with pytest.raises(ValueError):
        state_layout(2, 2, 2).row({"t": 0.0, "q": [1.0], "e": [0, 0], "ef": [0, 0], "tau": [0, 0]})


def test_agent_layouts_fit_their_schemas():
    lays = {
        state_topic(1): [state_layout(2, 2, 2), state_layout(3, 3, 3, rf=True, n_theta=5, n_b=3),
                         state_layout(2, 3, 2, n_x=3, n_force=3, rf=True)],
        timing_topic(1): [timing_layout(), timing_layout(device_period=True)],
        peer_topic(1, 2): [peer_layout(2), peer_layout(3, in_sync=False)],
    }
    for topic, ls in lays.items():
        for lay in ls:
            lay.check(spec_for_topic(topic))
    with pytest.raises(ValueError, match="lacks required"):
        RowLayout([scalar("t"), vector("q", 2)]).check(spec_for_topic(state_topic(1)))
    with pytest.raises(ValueError, match="types it"):
        RowLayout([scalar("t"), scalar("period"), scalar("lateness"), scalar("compute"),
                   scalar("overrun")]).check(spec_for_topic(timing_topic(1)))
    with pytest.raises(ValueError, match="not a field"):
        RowLayout(list(timing_layout().fields) + [scalar("bogus")]).check(spec_for_topic(timing_topic(1)))
    with pytest.raises(ValueError):
        state_layout(2, 2, 2, n_x=3)


def test_state_layout_matches_the_agents_state_message():
    """Key order and fields of Agent._state_message for each combination of the law's logged fields."""
    from elsync_rt.runtime.agent import Agent

    rng = np.random.default_rng(3)
    for has_rf in (False, True):
        for task in (False, True):
            for est in ((), ("theta_hat",), ("b_hat",), ("theta_hat", "b_hat")):
                for commands_force in (False, True):
                    m, nq, nth = 3, 4, 5
                    ctl = types.SimpleNamespace(force=rng.standard_normal(m), theta_hat=rng.standard_normal(nth),
                                                b_hat=rng.standard_normal(m))
                    spec = types.SimpleNamespace(has_rf=has_rf, task_space=task, estimates=est,
                                                 commands_force=commands_force)
                    fake = types.SimpleNamespace(spec=spec, ctl=ctl, q_buf=rng.standard_normal(nq))
                    e, ef, rf, out, cmd, x = (rng.standard_normal(m) for _ in range(6))
                    out = rng.standard_normal(nq)
                    msg = Agent._state_message(fake, 0.123, e, ef, rf if has_rf else None, out, cmd, x)
                    lay = state_layout(nq, m, nq, rf=has_rf, n_x=m if task else 0, n_force=m if task else 0,
                                       n_theta=nth if "theta_hat" in est else 0, n_b=m if "b_hat" in est else 0)
                    assert lay.names == tuple(msg)
                    assert lay.encode(lay.row(msg)) == encode(msg)


# the dicts of Agent._loop (timing) and Agent._read_peers (peer), key order as written there
def _timing_msg(i, device_period=None):
    m = {"t": i * 1e-3, "period": 1e-3 + 1e-7 * (i % 7), "lateness": 2e-6 * (i % 5) / 1.0, "compute": 1.4e-5 + i * 1e-9,
         "overrun": i % 11 == 0}
    if device_period is not None:
        m["device_period"] = device_period
    return m


def _peer_msg(i, rng, m=2):
    return {"t": i * 1e-3, "e": rng.standard_normal(m), "ef": rng.standard_normal(m),
            "delay_requested": 0.1 + 0.06 * np.sin(i * 1e-3), "delay_realized": 0.1003 + 1e-6 * i,
            "late": bool(i % 7 == 0), "in_sync": bool(i % 3)}


def test_timing_and_peer_layouts_match_the_agents_dicts():
    rng = np.random.default_rng(0)
    for i in range(50):
        for dp in (None, 1.01e-3):
            lay = timing_layout(device_period=dp is not None)
            msg = _timing_msg(i, dp)
            assert lay.names == tuple(msg) and lay.encode(lay.row(msg)) == encode(msg)
        msg = _peer_msg(i, rng)
        assert peer_layout(2).names == tuple(msg) and peer_layout(2).encode(peer_layout(2).row(msg)) == encode(msg)


# ---------------------------------------------------------- round trips
def _run(path, seed, rows_path: bool, ticks=600):
    """A 1 kHz-like agent log: state + timing + 2 peers per tick and now and then an event. rows_path=False:
    today's put(encode(dict)); True: the same messages as rows in one put_rows per tick, with the events
    (and one state message every 50 ticks) as ordinary puts in between. Returns the writer."""
    rng = np.random.default_rng(seed)
    w = AsyncLogWriter(path, events_topic=events_topic(1), chunk_size=32 * 1024)
    ce = register_topic(w, events_topic(1))
    ls, lt, lp = state_layout(2, 2, 2, n_theta=5), timing_layout(device_period=True), peer_layout(2)
    if rows_path:
        cs = register_row_topic(w, state_topic(1), ls)
        cps = [register_row_topic(w, peer_topic(1, j), lp) for j in (2, 3)]
        ct = register_row_topic(w, timing_topic(1), lt)
    else:
        cs = register_topic(w, state_topic(1))
        cps = [register_topic(w, peer_topic(1, j)) for j in (2, 3)]
        ct = register_topic(w, timing_topic(1))
    block_ch = np.zeros(8, np.int64)
    block_t = np.zeros(8, np.int64)
    block = np.full((8, 24), np.nan)  # wider than any layout: the rest of a row is never read
    for i in range(ticks):
        t_ns = i * 1_000_000
        st_ = state_msg(i, rng=rng)
        if i % 13 == 0:
            st_["q"][0] = np.nan
            st_["tau"][1] = -np.inf
            st_["e"][0] = -0.0
        if i % 17 == 0:
            st_["t"] = 5e-324
        peers = [_peer_msg(i, rng) for _ in cps]
        tm = _timing_msg(i, 1e-3 * (1 + rng.standard_normal() * 1e-3))
        ev = event(i * 1e-3, "info", {"i": i}) if i % 40 == 0 else None
        # per-message log times: the peers' a little off the tick (order must be kept, not sorted)
        msgs = [(cs, ls, t_ns, st_)] + [(c, lp, t_ns + 500 * (2 - j), p) for j, (c, p) in enumerate(zip(cps, peers))]
        if rows_path:
            state_as_bytes = i % 50 == 0  # an ordinary put on a row channel
            if state_as_bytes:
                assert w.put(cs, t_ns, encode(st_))
            n = 0
            for c, lay, tt, msg in msgs[1:] if state_as_bytes else msgs:
                block_ch[n], block_t[n] = c, tt
                lay.row(msg, out=block[n, :lay.width])
                n += 1
            assert w.put_rows(block_ch, block_t, block, n) == n
            if ev is not None:
                assert w.put(ce, t_ns, encode(ev))
            lt.row(tm, out=block[0, :lt.width])
            assert w.put_row(ct, t_ns, block[0, :lt.width])
        else:
            for c, _lay, tt, msg in msgs:
                assert w.put(c, tt, encode(msg))
            if ev is not None:
                assert w.put(ce, t_ns, encode(ev))
            assert w.put(ct, t_ns, encode(tm))
        assert w.end_tick()
    assert w.close() == 0
    return w


@pytest.mark.parametrize("seed", [0, 1])
def test_rows_write_the_same_file_contents_as_put(tmp_path, seed):
    wa = _run(tmp_path / "put.mcap", seed, rows_path=False)
    wb = _run(tmp_path / "rows.mcap", seed, rows_path=True)
    a, sa = _read_all(tmp_path / "put.mcap")
    b, sb = _read_all(tmp_path / "rows.mcap")
    assert len(a) == 600 * 4 + 15 and sa.statistics.message_count == len(a)
    assert b == a  # message by message: topic, log time, bytes, in file order
    assert sb.statistics.message_count == len(b)
    assert wa.sent == wb.sent == len(a) and wb.dropped == 0 and wb.rejected == 0
    d = read_log(tmp_path / "rows.mcap")
    assert not d.truncated
    assert len(d[state_topic(1)].raw) == 600
    assert not any(t == events_topic(1) and b'"log_dropped"' in m for t, _, m in b)


def test_bad_rows_are_rejected_and_counted(tmp_path):
    path = tmp_path / "bad.mcap"
    w = AsyncLogWriter(path, events_topic=events_topic(1))
    lt = timing_layout()
    ct = register_row_topic(w, timing_topic(1), lt)
    cx = w.add_channel("/x", 0)  # an ordinary channel: no layout
    ok_row = lt.row(_timing_msg(1))
    ch = np.array([ct, 99, ct, cx, 0, ct, 70000, ct], np.int64)
    tn = np.array([1, 2, 3, 4, 5, -6, 7, 8], np.int64)
    block = np.tile(np.concatenate([ok_row, [7.0]]), (8, 1))
    assert w.put_rows(ch, tn, block) == 3  # unknown 99, no layout on /x, 0, negative time, 70000: out
    assert w.rejected == 5
    assert w.put_rows(ch, tn, block[:, :4], 1) == 0 and w.rejected == 6  # layout wider than the block
    assert not w.put_row(ct, 9, ok_row[:4]) and w.rejected == 7  # wrong width
    assert not w.put_row(ct, 9, np.concatenate([ok_row, [0.0]])) and w.rejected == 8
    assert not w.put_row(ct, 9, ok_row.astype(np.float32)) and w.rejected == 9  # wrong dtype
    assert not w.put_row(cx, 9, ok_row) and w.rejected == 10  # not a row channel
    assert not w.put_row(ct, -1, ok_row) and w.rejected == 11
    assert w.put_rows(ch, tn, block.astype(np.float32), 2) == 0 and w.rejected == 13  # block not float64
    assert w.put_rows(ch, tn, block[0], 2) == 0 and w.rejected == 15  # not 2-D
    assert w.put_rows(ch, tn, block[:1], 2) == 0 and w.rejected == 17  # fewer rows than n
    assert w.put_rows(ch, tn, block, 0) == 0 and w.rejected == 17
    assert w.put(cx, 10, b'{"i":1}')
    assert w.put_row(ct, 11, ok_row)
    assert w.end_tick()
    assert w.close() == 0 and w.dropped == 0 and w.sent == 5
    got, summary = _read_all(path)
    assert got == [(timing_topic(1), 1, encode(_timing_msg(1))), (timing_topic(1), 3, encode(_timing_msg(1))),
                   (timing_topic(1), 8, encode(_timing_msg(1))), ("/x", 10, b'{"i":1}'),
                   (timing_topic(1), 11, encode(_timing_msg(1)))]
    assert summary.statistics.message_count == 5
    assert not read_log(path).truncated


def test_rows_beyond_the_batch_are_dropped_and_counted(tmp_path):
    path = tmp_path / "drop.mcap"
    w = AsyncLogWriter(path, max_batch=600, events_topic=events_topic(1))
    lay = RowLayout([scalar("t"), vector("v", 20)])  # 168 bytes a row
    c = w.add_row_channel("/v", 0, lay)
    block = np.zeros((4, lay.width))
    ch = np.full(4, c, np.int64)
    tn = np.arange(4, dtype=np.int64)
    assert w.put_rows(ch, tn, block, 4) == 0 and w.dropped == 4  # 13 + 64 + 672 bytes > 600
    assert w.put_rows(ch, tn, block, 2) == 2
    assert w.end_tick()
    assert w.close() == 0
    got, _ = _read_all(path)
    vs = [g for g in got if g[0] == "/v"]
    assert [g[1] for g in vs] == [0, 1] and vs[0][2] == lay.encode(block[0])
    ev = [orjson.loads(g[2]) for g in got if g[0] == events_topic(1)]
    assert len(ev) == 1 and ev[0]["kind"] == "log_dropped" and ev[0]["detail"]["dropped"] == 4


def test_writer_skips_rows_it_has_no_layout_for(tmp_path):
    """A rows frame naming a channel without a layout (only a broken producer sends one) is skipped and
    counted in the writer's unknown_channel count; the rest of the frame and the stream go on."""
    w = McapLogWriter(tmp_path / "c.mcap")
    lay = peer_layout(2)
    buf = bytearray()

    def ctrl(kind, payload):
        buf.extend(aw._FHDR.pack(len(payload) + 1, kind) + payload)

    ctrl(aw.K_CHANNEL, encode(["/p", 0, "json", {}]))
    ctrl(aw.K_CHANNEL, encode(["/q", 0, "json", {}]))
    ctrl(aw.K_LAYOUT, encode([1, lay.spec()]))
    rng = np.random.default_rng(5)
    msgs = [_peer_msg(i, rng) for i in range(3)]
    rows = np.stack([lay.row(m) for m in msgs])
    ids = struct.pack("<6q", 1, 2, 1, 10, 20, 30)
    body = struct.pack("<II", 3, lay.width) + ids + rows.tobytes()
    buf.extend(aw._FHDR.pack(len(body) + 1, aw.K_ROWS) + body)
    buf.extend(aw._FMSG.pack(11 + 2, aw.K_MSG, 2, 40) + b"{}")
    buf.extend(b"\x05\x00")  # an incomplete frame stays in the buffer
    bad0 = aw._BAD[0]
    layouts = {}
    p, last_t, info = aw._consume(buf, w, 0, layouts)
    assert p == len(buf) - 2 and last_t == 40 and info is None
    assert aw._BAD[0] == bad0 + 1 and layouts == {1: lay}
    w.close()
    got, _ = _read_all(tmp_path / "c.mcap")
    assert got == [("/p", 10, encode(msgs[0])), ("/p", 30, encode(msgs[2])), ("/q", 40, b"{}")]


def test_random_blocks_mixed_with_puts_keep_order(tmp_path):
    """Random ticks: blocks of random length with invalid rows sprinkled in (unknown channel, no layout,
    negative time), other blocks (new arrays, int32 ids, lists: bound or converted), put_row and put between
    them. The file holds exactly the valid messages, in call and block order; the counts add up."""
    rng = np.random.default_rng(11)
    path = tmp_path / "mix.mcap"
    w = AsyncLogWriter(path)
    lays = [RowLayout([scalar("t"), vector("v", int(k)), boolean("ok")]) for k in (0, 1, 3, 9)]
    cids = [w.add_row_channel(f"/r{i}", 0, lay) for i, lay in enumerate(lays)]
    cx = w.add_channel("/x", 0)
    lay_of = dict(zip(cids, lays))
    W = 12
    blocks = [(np.zeros(6, np.int64), np.zeros(6, np.int64), np.zeros((6, W))) for _ in range(2)]
    expected, n_rej = [], 0
    for tick in range(400):
        t0 = tick * 1_000_000
        for _ in range(int(rng.integers(1, 4))):
            r = rng.random()
            if r < 0.15:
                d = encode({"tick": tick})
                assert w.put(cx, t0, d)
                expected.append(("/x", t0, d))
                continue
            if r < 0.25:
                c = cids[int(rng.integers(len(cids)))]
                row = rng.standard_normal(lay_of[c].width)
                assert w.put_row(c, t0 + 7, row)
                expected.append((f"/r{cids.index(c)}", t0 + 7, lay_of[c].encode(row)))
                continue
            ch, tn, rows = blocks[int(rng.integers(2))]
            n = int(rng.integers(0, 7))
            for i in range(n):
                ch[i] = rng.choice(cids + [cx, 0, 77]) if rng.random() < 0.2 else rng.choice(cids)
                tn[i] = t0 + int(rng.integers(-3, 1000)) if rng.random() < 0.1 else t0 + int(rng.integers(0, 1000))
                rows[i] = rng.standard_normal(W)
                rows[i, rng.random(W) < 0.1] = np.nan
                c = int(ch[i])
                if c in lay_of:
                    rows[i, lay_of[c].width - 1] = float(rng.random() < 0.5)  # the bool slot
                if c in lay_of and tn[i] >= 0:
                    expected.append((f"/r{cids.index(c)}", int(tn[i]), lay_of[c].encode(rows[i])))
                else:
                    n_rej += 1
            how = rng.random()
            if how < 0.1:
                got = w.put_rows(ch.astype(np.int32), tn.tolist(), rows, n)  # converted, not bound
            elif how < 0.2:
                got = w.put_rows(ch[:n].copy(), tn[:n].copy(), rows[:n].copy())  # new arrays, n from the length
            else:
                got = w.put_rows(ch, tn, rows, n)
            assert got == n - sum(1 for i in range(n) if int(ch[i]) not in lay_of or tn[i] < 0)
        assert w.end_tick()
    assert w.close() == 0
    assert w.rejected == n_rej and w.dropped == 0 and w.sent == len(expected)
    got, summary = _read_all(path)
    assert got == expected
    assert summary.statistics.message_count == len(expected)
