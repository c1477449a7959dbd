"""The simulator's compiled log encoder (elsync_rt.log.jsonfill) writes what orjson writes.

* ``separators`` finds every ',' and ']' that numpy finds, at any length and alignment;
* ``fill`` of random templates over random float matrices (subnormals, -0.0, huge and
  integral values, the float text orjson writes in every form) gives, message by message,
  the bytes of the message put together in Python from orjson's text of each value;
* a simulated run's log holds, message by message, ``orjson.dumps`` of the message's dict
  built from the result arrays (what a live agent's messages are).
"""
from __future__ import annotations

import numpy as np
import orjson
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp
from mcap.reader import make_reader

from conftest import simulated
from elsync_rt.control import registry
from elsync_rt.log import jsonfill
from elsync_rt.log.writer import RECORD_GAP
from elsync_rt.sim import simlog


def _padded(data: bytes) -> np.ndarray:
    text = np.empty(len(data) + jsonfill.SLACK, np.uint8)
    text[:len(data)] = np.frombuffer(data, np.uint8)
    text[len(data):] = 0xFF  # junk past the end must not count
    return text


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=300).map(lambda b: bytes(c % 128 for c in b)), st.sampled_from([b",", b"]", b"],[", b""]))
def test_separators_finds_every_comma_and_bracket(data, salt):
    data = data + salt * 3
    text = _padded(data)
    seps = np.empty(len(data) + 1, np.int64)
    n = jsonfill.separators(text, len(data), seps)
    raw = np.frombuffer(data, np.uint8)
    assert seps[:n].tolist() == np.flatnonzero((raw == ord(",")) | (raw == ord("]"))).tolist()
    if n:
        assert jsonfill.separators(_padded(data), len(data), np.empty(n - 1, np.int64)) == -1  # never past seps


_floats = st.one_of(st.floats(allow_nan=False, allow_infinity=False),
                    st.sampled_from([0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1e16, 1e17, 123456789012345678.0,
                                     1e-7, 0.1, 1.0, -1.5, 1e21, 1e22]),
                    st.integers(-10**6, 10**6).map(float))


@st.composite
def _case(draw):
    rows = draw(st.integers(1, 6))
    width = draw(st.integers(1, 7))
    matrix = draw(hnp.arrays(np.float64, (rows, width), elements=_floats))
    n_flags = draw(st.integers(0, 2))
    flags = draw(hnp.arrays(np.int64, (n_flags, rows), elements=st.integers(0, 1)))
    literal = st.binary(min_size=0, max_size=40)
    templates = []
    for _ in range(draw(st.integers(1, 4))):
        parts = []
        for _ in range(draw(st.integers(1, 6))):
            kind = draw(st.integers(0, 2 if n_flags else 1))
            if kind == 0:
                parts.append(draw(literal))
            elif kind == 1:
                a = draw(st.integers(0, width - 1))
                parts.append(("values", a, draw(st.integers(a, width - 1))))
            else:
                parts.append(("flag", draw(literal), draw(literal), draw(st.integers(0, n_flags - 1))))
        templates.append(parts)
    return matrix, flags, templates


def _expected(matrix, flags, templates) -> list[bytes]:
    out = []
    for k, row in enumerate(matrix):
        for parts in templates:
            msg = b""
            for p in parts:
                if isinstance(p, bytes):
                    msg += p
                elif p[0] == "values":
                    msg += orjson.dumps(row[p[1]:p[2] + 1].tolist())[1:-1]
                else:
                    msg += p[2] if flags[p[3], k] else p[1]
            out.append(msg)
    return out


def _fill(matrix, flags, templates):
    t = jsonfill.Templates()
    for parts in templates:
        t.add(parts)
    literals, lit_start, lit_end, segs, n_segs = t.arrays()
    js = orjson.dumps(matrix, option=orjson.OPT_SERIALIZE_NUMPY)
    text = _padded(js)
    rows, width = matrix.shape
    seps = np.empty(rows * (width + 1), np.int64)
    n = jsonfill.separators(text, len(js), seps)
    out = np.full(t.max_bytes(rows, RECORD_GAP), 0xEE, np.uint8)
    lens = np.empty(rows * len(templates), np.int64)
    used = jsonfill.fill(text, seps[:n], rows, width, literals, lit_start, lit_end, segs, n_segs, flags,
                         RECORD_GAP, out, lens)
    return used, out, lens


@settings(max_examples=150, deadline=None)
@given(_case())
def test_fill_gives_the_messages_put_together_from_orjson_text(case):
    matrix, flags, templates = case
    used, out, lens = _fill(matrix, flags, templates)
    got, at = [], 0
    for n in lens.tolist():
        at += RECORD_GAP
        got.append(out[at:at + n].tobytes())
        at += n
    assert at == used and used + jsonfill.SLACK <= len(out)
    assert got == _expected(matrix, flags, templates)


def test_fill_refuses_separators_that_do_not_fit_the_matrix():
    matrix = np.arange(6.0).reshape(2, 3)
    t = jsonfill.Templates()
    t.add([b"{", ("values", 0, 2), b"}"])
    js = orjson.dumps(matrix, option=orjson.OPT_SERIALIZE_NUMPY)
    text = _padded(js)
    seps = np.empty(8, np.int64)
    n = jsonfill.separators(text, len(js), seps)
    out = np.empty(t.max_bytes(2, RECORD_GAP), np.uint8)
    lens = np.empty(2, np.int64)
    assert jsonfill.fill(text, seps[:n - 1], 2, 3, *t.arrays(), np.zeros((0, 2), np.int64), RECORD_GAP,
                         out, lens) == -1
    assert jsonfill.fill(text, seps[:n], 2, 3, *t.arrays(), np.zeros((0, 2), np.int64), RECORD_GAP,
                         out, lens) > 0


@pytest.mark.parametrize("name", ["ch3_sim", "ch5_sim"])
def test_a_simulated_log_holds_orjson_of_each_message_dict(tmp_path, name):
    res = simulated(name, True, 1.5)  # 1500 ticks: more than one block of the encoder
    scen = res.scenario
    path = tmp_path / "s.mcap"
    simlog.write(res, path)
    ids = [a.id for a in scen.agents]
    has_rf = registry.get(scen.law).has_rf
    fields = [(nm, getattr(res, nm)) for nm in ("q", "e", "ef", "rf", "tau", "x", "force", "theta_hat", "b_hat")
              if getattr(res, nm) is not None and (nm != "rf" or has_rf)]
    m = scen.error_dim
    seen = 0
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            k = int(round(msg.log_time / (scen.dt * 1e9)))
            parts = channel.topic.split("/")
            if parts[-1] == "state":
                i = ids.index(int(parts[2]))
                want = {"t": float(res.t[k]), **{nm: a[i, k].tolist() for nm, a in fields}}
            elif parts[-2] == "peer":
                l = next(l for l, ln in enumerate(scen.links)
                         if ln.receiver == int(parts[2]) and ln.sender == int(parts[-1]))
                want = {"t": float(res.t[k]), "e": res.peer[l, k, :m].tolist(), "ef": res.peer[l, k, m:].tolist(),
                        "delay_requested": float(res.delay_requested[l, k]),
                        "delay_realized": float(res.delay_realized[l, k]), "late": bool(res.late[l, k])}
            else:
                continue
            assert msg.data == orjson.dumps(want), (channel.topic, k)
            seen += 1
    assert seen == len(res.t) * (len(ids) + len(scen.links))

