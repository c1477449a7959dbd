"""elsync_rt.net.fastwire against wire.Codec: the same tag, the same bytes, the same verdicts.

Agreement of a ``decode_sample`` verdict with ``Codec.decode`` (a fresh codec, so its ReplayGuard accepts)
means: FAST_OK <-> Codec accepted a Sample with the same fields and the same values (bit for bit); a
positive code <-> Codec dropped it with that reason; FALLBACK is allowed anywhere (the caller then runs
Codec.decode). Valid samples and wrong-tag samples must be decided by the fast path.
"""
from __future__ import annotations

import collections
import os
import random
import subprocess
import sys
import time
import types

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import test_net as net_tests
from conftest import ROOT
from livehelpers import load_tool
from elsync_rt.net import fastwire as fw
from elsync_rt.net.auth import TAG_LEN, Hmac
from elsync_rt.net.wire import I64, MAX_ID, REASONS, SAMPLE, U64, VERSION, Codec, Reason, Sample

KEY = net_tests.KEY
A1, A2, A3 = ("127.0.0.1", 9001), ("127.0.0.1", 9002), ("127.0.0.1", 9003)
EPOCH = net_tests.EPOCH
BIG_EPOCH = (1 << 63) + 0x5EED
DT = net_tests.DT
FAST_DECIDES = {Reason.EMPTY, Reason.OVERSIZED, Reason.WRONG_VERSION, Reason.BAD_TAG}  # without parsing

_int_edges = [0, 1, 31, 32, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1]
_u64 = st.integers(1, U64) | st.sampled_from([x for x in _int_edges if x] + [2**63, 2**63 + 1, U64])


def rx_factory(key=KEY, dim=2, has_rf=False, senders=None, epoch=EPOCH, **kw):
    """A function making fresh receivers (id 2) of one configuration."""
    senders = {1: A1, 3: A3} if senders is None else senders
    return lambda: Codec(key, dim, has_rf, senders, self_id=2, epoch=epoch, **kw)


_fast = {}


def fast_for(make_rx, key):
    """A FastSampleCodec of that configuration (cached per factory: verdict() does not change the codec)."""
    f = _fast.get((make_rx, key))
    if f is None:
        f = _fast[(make_rx, key)] = fw.FastSampleCodec(make_rx(), key)
    return f


def agree(make_rx, key, data, src=A1, now=None) -> int:
    """The fast verdict on ``data``, asserted to agree with a fresh codec's ``decode``; returns the code."""
    code = fast_for(make_rx, key).verdict(data, src, now)
    msg, why = make_rx().decode(data, src, now)
    if code == fw.FAST_OK:
        assert why is None and type(msg) is Sample, (data.hex(), why)
        f = fast_for(make_rx, key)
        h = f.hdr
        assert (msg.sender, msg.session, msg.seq, msg.epoch, msg.t_ns, msg.tick) == \
               (int(h[0]), fw.as_u64(int(h[1])), int(h[2]), fw.as_u64(int(h[3])), int(h[4]), int(h[5]))
        assert msg.vals.tobytes() == f.vals.tobytes() and msg.dim == f.codec.dim
    elif code > 0:
        assert msg is None and why == fw.reason_of(code), (data.hex(), why, fw.reason_of(code))
    else:
        assert code == fw.FALLBACK, code
    return code


def tx_codec(key=KEY, dim=2, has_rf=False, self_id=1, epoch=EPOCH, session=None, **kw):
    return Codec(key, dim, has_rf, {2: A2}, self_id=self_id, epoch=epoch, session=session, **kw)


def vals_for(dim, n_blobs, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-10, 10, dim) for _ in range(n_blobs)]


def seal_body(body: bytes, key=KEY) -> bytes:
    """``body`` (which must end where the tag's bin header goes) + ``c4 10`` + its tag."""
    body = body + b"\xc4" + bytes([TAG_LEN])
    return body + Hmac(key).tag(body)


# ============================================================================= the tag

@pytest.mark.parametrize("key", [b"", b"k", KEY, bytes(range(64)), bytes(range(65)), os.urandom(200)],
                         ids=["empty", "1", "31", "64", "65", "200"])
def test_tag_matches_hmac_for_every_length(key):
    mac, st_numba = fw.mac_state(key), fw.mac_state_numba(key)
    ref = Hmac(key)
    data = np.frombuffer(os.urandom(601), np.uint8).copy()
    out, out_n = np.zeros(16, np.uint8), np.zeros(16, np.uint8)
    for n in range(601):
        fw.tag_into(mac, data, n, out)
        fw.tag_into_numba(st_numba, data, n, out_n)
        want = ref.tag(data[:n].tobytes())
        assert out.tobytes() == want and out_n.tobytes() == want, n


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=150), st.binary(max_size=600))
def test_tag_matches_hmac_random(key, msg):
    data = np.frombuffer(msg + b"\xAA", np.uint8).copy()  # one byte past n: must not be hashed
    out = np.zeros(16, np.uint8)
    fw.tag_into(fw.mac_state(key), data, len(msg), out)
    assert out.tobytes() == Hmac(key).tag(msg)
    fw.tag_into_numba(fw.mac_state_numba(key), data, len(msg), out)
    assert out.tobytes() == Hmac(key).tag(msg)


# ============================================================================= encode

@settings(max_examples=400, deadline=None)
@given(self_id=st.integers(-40, MAX_ID) | st.sampled_from(_int_edges[:8]),
       dest=st.integers(-40, MAX_ID) | st.sampled_from(_int_edges[:8]),
       session=_u64, seq=st.integers(0, I64) | st.sampled_from(_int_edges),
       epoch=st.none() | st.just(0) | _u64, dt_ns=st.sampled_from([1, 1000, 999_983, 1_000_000]),
       tick=st.integers(0, 2**40) | st.sampled_from(_int_edges), dim=st.integers(1, 6), has_rf=st.booleans(),
       data=st.data())
def test_encode_is_byte_identical(self_id, dest, session, seq, epoch, dt_ns, tick, dim, has_rf, data):
    if tick * dt_ns > I64:
        tick = I64 // dt_ns
    key = data.draw(st.sampled_from([b"", KEY]), label="key")
    tx = Codec(key, dim, has_rf, {dest: A2}, self_id=self_id, session=session, epoch=epoch, dt_ns=dt_ns)
    n_blobs = 3 if has_rf else 2
    fl = st.floats(allow_nan=True, allow_infinity=True, width=64)
    blobs = [np.array(data.draw(st.lists(fl, min_size=dim, max_size=dim)), np.float64) for _ in range(n_blobs)]
    vals = np.concatenate(blobs)
    tx._seq[dest] = seq
    want = tx.encode_sample(dest, tick, *blobs)
    buf = np.zeros(tx.sample_size(), np.uint8)
    n = fw.encode_sample_into(fw.mac_state(key), buf, self_id, dest, fw.as_i64(session), seq,
                              fw.as_i64(epoch or 0), tick * dt_ns, vals, dim, n_blobs)
    assert buf[:n].tobytes() == want


def test_encode_refuses_short_buffers():
    tx = tx_codec(epoch=BIG_EPOCH, session=U64)
    want = tx.encode_sample(2, 5, *vals_for(2, 2))
    vals = np.concatenate(vals_for(2, 2))
    for size in (0, len(want) - 1, len(want), tx.sample_size()):
        buf = np.full(size + 8, 0xAB, np.uint8)
        n = fw.encode_sample_into(fw.mac_state(KEY), buf[:size], 1, 2, fw.as_i64(U64), 0, fw.as_i64(BIG_EPOCH),
                                  5 * DT, vals, 2, 2)
        if size < len(want):
            assert n == -1 and (buf == 0xAB).all()
        else:
            assert buf[:n].tobytes() == want and (buf[size:] == 0xAB).all()
    assert fw.encode_sample_into(fw.mac_state(KEY), np.zeros(200, np.uint8), 1, 2, 5, 0, 0, 0, vals[:3], 2, 2) == -1


def test_fast_codec_encode_follows_the_codec_seq():
    tx = tx_codec(has_rf=True, epoch=BIG_EPOCH, session=U64)
    ref = tx_codec(has_rf=True, epoch=BIG_EPOCH, session=U64)
    f = fw.FastSampleCodec(tx, KEY)
    for k in range(300):
        e, ef, rf = vals_for(2, 3, k)
        assert f.encode_sample(2, k, e, ef, rf) == ref.encode_sample(2, k, e, ef, rf)


# ============================================================================= decode: what must be decided

@settings(max_examples=300, deadline=None)
@given(session=_u64, seq=st.integers(0, I64) | st.sampled_from(_int_edges), epoch=_u64,
       tick=st.integers(0, 10**6), dim=st.integers(1, 6), has_rf=st.booleans(), sender=st.sampled_from([1, 3]),
       lag=st.integers(-100_000_000, 2_000_000_000), key=st.sampled_from([b"", KEY]), check_addr=st.booleans())
def test_valid_samples_are_decided_and_equal(session, seq, epoch, tick, dim, has_rf, sender, lag, key,
                                             check_addr):
    tx = Codec(key, dim, has_rf, {2: A2}, self_id=sender, session=session, epoch=epoch)
    tx._seq[2] = seq
    d = tx.encode_sample(2, tick, *vals_for(dim, 3 if has_rf else 2, tick))
    make = rx_factory(key, dim, has_rf, epoch=epoch, check_addr=check_addr)
    now = tick * DT + lag
    assert agree(make, key, d, A1 if sender == 1 else A3, now) == fw.FAST_OK
    assert agree(make, key, d, A1 if sender == 1 else A3, None) == fw.FAST_OK


@pytest.mark.parametrize("key", [b"", KEY], ids=["no-key", "key"])
@pytest.mark.parametrize("has_rf", [False, True])
def test_wrong_tags_are_decided(key, has_rf):
    tx = tx_codec(key, 2, has_rf)
    make = rx_factory(key, 2, has_rf)
    other = Codec(b"another-deployment-key!", 2, has_rf, {2: A2}, self_id=1, epoch=EPOCH)
    for k in range(50):
        vals = vals_for(2, 3 if has_rf else 2, k)
        good = tx.encode_sample(2, k, *vals)
        assert agree(make, key, good, A1, k * DT) == fw.FAST_OK
        cases = [other.encode_sample(2, k, *vals)]
        for i in range(len(good) - TAG_LEN - 2):  # every body byte, except the header and the tag's bin header
            if i in (0, 1):
                continue
            bad = bytearray(good)
            bad[i] ^= 1 << (k % 8)
            cases.append(bytes(bad))
        for i in range(len(good) - TAG_LEN, len(good)):
            bad = bytearray(good)
            bad[i] ^= 0xFF
            cases.append(bytes(bad))
        for bad in cases:
            assert agree(make, key, bad, A1, k * DT) == fw.reason_code(Reason.BAD_TAG)


def _int_bytes(v: int, enc: str) -> bytes:
    """v in a given (maybe not the smallest) msgpack int encoding."""
    import struct
    code, fmt = {"u8": (0xCC, ">B"), "u16": (0xCD, ">H"), "u32": (0xCE, ">I"), "u64": (0xCF, ">Q"),
                 "i8": (0xD0, ">b"), "i16": (0xD1, ">h"), "i32": (0xD2, ">i"), "i64": (0xD3, ">q")}[enc]
    return bytes([code]) + struct.pack(fmt, v)


_ENC_RANGE = {"u8": (0, 255), "u16": (0, 65535), "u32": (0, 2**32 - 1), "u64": (0, U64), "i8": (-128, 127),
              "i16": (-32768, 32767), "i32": (-2**31, 2**31 - 1), "i64": (-2**63, 2**63 - 1)}


def _packed(x, enc=None) -> bytes:
    if enc is not None and isinstance(x, int):
        return _int_bytes(x, enc)
    return msgpack.packb(x, use_bin_type=True)


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_non_canonical_ints_agree(data):
    """Any int encoding that fits, in any header field: decoded (the same Python ints), never another verdict."""
    fields = net_tests.sample_fields(session=data.draw(_u64, label="session"),
                                     seq=data.draw(st.integers(0, 2**40), label="seq"),
                                     t_ns=DT * data.draw(st.integers(0, 10), label="tick"))
    encs = []
    for j in range(1, 8):
        x = fields[j]
        fits = [e for e, (lo, hi) in _ENC_RANGE.items() if lo <= x <= hi]
        encs.append(data.draw(st.none() | st.sampled_from(fits), label=f"enc{j}"))
    body = bytes([0x90 + len(fields) + 1]) + _packed(fields[0])
    body += b"".join(_packed(fields[j], encs[j - 1]) for j in range(1, 8))
    body += b"".join(_packed(b) for b in fields[8:])
    d = seal_body(body)
    assert agree(rx_factory(), KEY, d, A1, 5 * DT) == fw.FAST_OK


# ============================================================================= decode: agreement everywhere

def test_control_messages_fall_back():
    tx, _ = net_tests.pair(has_rf=False)
    make = rx_factory()
    msgs = net_tests.all_messages(tx)
    assert agree(make, KEY, msgs[0], A1, 5 * DT) == fw.FAST_OK
    for d in msgs[1:]:
        assert agree(make, KEY, d, A1, 5 * DT) == fw.FALLBACK


@pytest.mark.parametrize("key", [b"", KEY], ids=["no-key", "key"])
@pytest.mark.parametrize("has_rf", [False, True])
def test_every_single_byte_corruption_agrees(key, has_rf):
    """Exhaustive over every index of every kind of message: xor 0x01, 0x80, 0xff, and every value of byte 0-8."""
    tx, _ = net_tests.pair(key=key, has_rf=has_rf)
    make = rx_factory(key, 2, has_rf)
    decided = collections.Counter()
    for good in net_tests.all_messages(tx):
        for i in range(len(good)):
            xs = (0x01, 0x80, 0xFF) if i > 8 else range(1, 256)
            for x in xs:
                bad = bytearray(good)
                bad[i] ^= x
                decided[agree(make, key, bytes(bad), A1, 5 * DT) != fw.FALLBACK] += 1
    assert decided[True] > decided[False]


@pytest.mark.parametrize("has_rf", [False, True])
def test_truncations_and_extensions_agree(has_rf):
    tx, _ = net_tests.pair(has_rf=has_rf)
    make = rx_factory(has_rf=has_rf)
    for d in net_tests.all_messages(tx):
        for n in range(len(d) + 1):
            agree(make, KEY, d[:n], A1, 5 * DT)
        for extra in (b"\x00", b"\xc4\x10" + bytes(16), d, bytes(600)):
            agree(make, KEY, d + extra, A1, 5 * DT)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=700))
def test_random_bytes_agree(data):
    agree(rx_factory(), KEY, data, A1, 0)


@settings(max_examples=500, deadline=None)
@given(st.integers(0x90, 0x9F), st.binary(max_size=120), st.sampled_from([b"", KEY]))
def test_tagged_random_bodies_agree(header, body, key):
    """Authenticated junk after a fixarray header and the version: every path of the body grammar."""
    d = seal_body(bytes([header, VERSION]) + body, key)
    agree(rx_factory(key), key, d, A1, 5 * DT)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from([VERSION, 0, 2]), st.integers(0, 8), st.lists(net_tests._field, max_size=9),
       st.sampled_from([1, 2, 3, 42]), st.sampled_from([2, 3]))
def test_tagged_near_valid_layouts_agree(version, kind, rest, sender, dest):
    """test_net's generator of tagged near-valid layouts, with more senders and destinations."""
    try:
        data = net_tests.forge([version, kind, sender, dest, 77] + rest)
    except (OverflowError, ValueError):
        return
    agree(rx_factory(), KEY, data, A1, 5 * DT)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(net_tests._obj)
def test_tagged_random_objects_agree(obj):
    try:
        data = net_tests.forge(obj if isinstance(obj, list) else [obj])
    except (OverflowError, ValueError):
        return
    agree(rx_factory(), KEY, data, A1, 5 * DT)


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_forged_sample_fields_agree(data):
    """A correctly tagged sample with any header / payload field replaced by an edge value or another type."""
    f = net_tests.sample_fields()
    edge_ints = st.sampled_from([-2**63, -1, 0, 1, 2, 3, 77, EPOCH, EPOCH + 1, 5 * DT, 5 * DT + 1, 2**63 - 1,
                                 2**63, U64, 10**12, 7 * DT, 3000 * DT,
                                 BIG_EPOCH, BIG_EPOCH - 2**64])  # the same 64 bits: not the same epoch
    nan, inf = float("nan"), float("inf")
    blob = st.lists(st.sampled_from([0.0, -1.5, 1e6, -1e6, 1e6 + 1, 3e9, -1e300, nan, -nan, inf, -inf, 5e-324]),
                    min_size=0, max_size=4).map(lambda v: np.array(v, "<f8").tobytes())
    for _ in range(data.draw(st.integers(1, 3), label="n changes")):
        j = data.draw(st.integers(1, len(f) - 1), label="field")
        f[j] = data.draw(edge_ints | blob | st.sampled_from([1.0, None, True, "x", b""]), label="value")
    if data.draw(st.booleans(), label="extra blob"):
        f.append(data.draw(blob, label="extra"))
    d = net_tests.forge(f)
    make = data.draw(st.sampled_from([_RX_PLAIN, _RX_NO_EPOCH, _RX_NO_ADDR, _RX_LIST, _RX_BIG_EPOCH]), label="rx")
    src = data.draw(st.sampled_from([A1, A3, A2, ("10.0.0.1", 9001), None]), label="src")
    now = data.draw(st.none() | st.sampled_from([-5 * 10**9, -1, 0, 5 * DT, 3 * 10**9, 10**15]), label="now")
    agree(make, KEY, d, src, now)


_RX_PLAIN = rx_factory()
_RX_NO_EPOCH = rx_factory(epoch=None)
_RX_NO_ADDR = rx_factory(check_addr=False)
_RX_LIST = rx_factory(senders=[1, 3])
_RX_BIG_EPOCH = rx_factory(epoch=BIG_EPOCH)


def _kind_of(data):
    try:
        obj = msgpack.unpackb(data)
        return obj[1] if isinstance(obj, list) and len(obj) > 1 else None
    except Exception:  # noqa: BLE001
        return None


def test_every_named_rejection_agrees_and_sample_checks_are_decided():
    """test_net's hostile cases (one per reason), plus the receiver and window variants."""
    tx = tx_codec()
    e, ef = np.array([1.0, 2.0]), np.array([3.0, 4.0])
    seen = collections.Counter()
    for name, data, src, now, reason in net_tests.hostile_cases():
        if not isinstance(data, bytes):
            continue  # NOT_BYTES: the caller's type, before any kernel
        code = agree(_RX_PLAIN, KEY, data, src, now)
        seen[fw.reason_of(code) if code >= 0 else "fallback"] += 1
        if reason in FAST_DECIDES or (_kind_of(data) == SAMPLE and reason not in (Reason.BAD_STRUCTURE,
                                                                                  Reason.BAD_TYPE)):
            assert code == fw.reason_code(reason), name  # the per-sample checks are all decided here
    good = tx.encode_sample(2, 5, e, ef)
    assert agree(_RX_NO_EPOCH, KEY, good, A1, None) == fw.reason_code(Reason.NO_EPOCH)
    assert agree(_RX_NO_ADDR, KEY, good, ("10.9.9.9", 1), None) == fw.FAST_OK
    assert agree(_RX_LIST, KEY, good, None, None) == fw.FAST_OK
    assert agree(_RX_PLAIN, KEY, good, None, None) == fw.reason_code(Reason.ADDR_MISMATCH)
    assert agree(_RX_PLAIN, KEY, good, A3, None) == fw.reason_code(Reason.ADDR_MISMATCH)
    assert agree(_RX_PLAIN, KEY, good, [1, 2], None) == fw.reason_code(Reason.ADDR_MISMATCH)  # unhashable
    assert agree(_RX_PLAIN, KEY, good, A1, -10**12) == fw.FAST_OK  # before the start: now clamped at 0
    t = 500 * DT  # the window: past_ns 2 s, future_ns 0.1 s around max(now, 0)
    good500 = tx.encode_sample(2, 500, e, ef)
    for now, ok in ((t - 10**8, True), (t - 10**8 - 1, False), (-10**12, False), (t + 2 * 10**9, True),
                    (t + 2 * 10**9 + 1, False), (2**63 - 1, False)):
        want = fw.FAST_OK if ok else fw.reason_code(Reason.TIME_WINDOW)
        assert agree(_RX_PLAIN, KEY, good500, A1, now) == want, now
    assert agree(_RX_PLAIN, KEY, good + bytes(513 - len(good)), A1) == fw.reason_code(Reason.OVERSIZED)
    assert agree(_RX_PLAIN, KEY, good + bytes(512 - len(good)), A1) == fw.FALLBACK  # trailing: _classify's
    assert agree(rx_factory(max_abs=3.0), KEY, good, A1) == fw.reason_code(Reason.ABSURD)
    assert agree(rx_factory(dt_ns=2 * DT), KEY, good, A1) == fw.reason_code(Reason.OFF_GRID)
    assert agree(rx_factory(dim=3), KEY, good, A1) == fw.reason_code(Reason.WRONG_DIM)
    assert agree(rx_factory(has_rf=True), KEY, good, A1) == fw.reason_code(Reason.WRONG_DIM)
    # a uint64 epoch >= 2**63 and the negative int64 with its bits are different epochs
    f = net_tests.sample_fields
    assert agree(_RX_BIG_EPOCH, KEY, net_tests.forge(f(epoch=BIG_EPOCH)), A1) == fw.FAST_OK
    assert agree(_RX_BIG_EPOCH, KEY, net_tests.forge(f(epoch=BIG_EPOCH - 2**64)), A1) == \
        fw.reason_code(Reason.WRONG_EPOCH)
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(session=2**64 - 1)), A1) == fw.FAST_OK
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(session=-1)), A1) == fw.reason_code(Reason.OUT_OF_RANGE)
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(seq=2**63)), A1) == fw.reason_code(Reason.OUT_OF_RANGE)
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(t_ns=2**64 - 1)), A1) == fw.reason_code(Reason.OUT_OF_RANGE)
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(sender=2**64 - 1)), A1) == fw.reason_code(Reason.UNKNOWN_SENDER)
    assert agree(_RX_PLAIN, KEY, net_tests.forge(f(dest=2**63 + 2)), A1) == \
        fw.reason_code(Reason.WRONG_DEST)
    # wrong types that are scalars of the grammar (nil, bool, float, bin for an int, int for a bin): decided
    f = net_tests.sample_fields
    bad_type = fw.reason_code(Reason.BAD_TYPE)
    for fields in (f()[:5] + [1.0] + f()[6:], f()[:2] + [None] + f()[3:], f()[:3] + [True] + f()[4:],
                   f()[:6] + [b"\x00" * 8] + f()[7:], f()[:7] + [0.005] + f()[8:], f()[:8] + [0, f()[9]],
                   f()[:1] + [float(SAMPLE)] + f()[2:], f()[:9] + [False]):
        assert agree(_RX_PLAIN, KEY, net_tests.forge(fields), A1) == bad_type, fields


def test_two_senders_on_one_address():
    """The address id makes the check exact when two senders share an (ip, port) (Codec compares tuples)."""
    make = rx_factory(senders={1: A1, 3: A1, 4: A3})
    for sid in (1, 3):
        d = Codec(KEY, 2, False, {2: A2}, self_id=sid, epoch=EPOCH).encode_sample(2, 5, *vals_for(2, 2))
        assert agree(make, KEY, d, A1, 5 * DT) == fw.FAST_OK
        assert agree(make, KEY, d, A3, 5 * DT) == fw.reason_code(Reason.ADDR_MISMATCH)


# ============================================================================= the hostile tool's corpus

def _load_hostile():
    return load_tool("hostile")


def hostile_corpus(key: bytes, m: int, has_rf: bool, rounds: int, seed: int):
    """tools/testbed/hostile.py's ``Attack.round`` generating offline: no sockets, an honest stream as its capture.

    Returns ``(kind, datagram, source address, receiver's now_ns)``; the victim is agent 2, its in-neighbour
    agent 1 (port 9001), agent 3's traffic is the misdirected pool.
    """
    hostile = _load_hostile()
    a = object.__new__(hostile.Attack)
    a.scen = types.SimpleNamespace(agents=[types.SimpleNamespace(id=i) for i in (1, 2, 3)])
    a.victim, a.key, a.rng = 2, key, random.Random(seed)
    a.sent, a.by_reason, a.reasons_by_kind, a.variants = (collections.Counter(), collections.Counter(), {},
                                                         collections.Counter())
    a.m, a.has_rf, a.dt_ns, a.src, a.sport, a.vport = m, has_rf, DT, 1, A1[1], A2[1]
    a.plain_addr = ("127.0.0.1", 45000)
    a.other_key = b"not-the-deployment-key-0123"
    a.epoch = EPOCH
    tx = Codec(key, m, has_rf, {2: A2, 3: A3}, self_id=1, epoch=EPOCH)
    t0 = time.monotonic_ns()
    a.pool, a.mis_pool = collections.deque(), collections.deque()
    for k in range(2000, 2060):
        for dest, pool, port in ((2, a.pool, A2[1]), (3, a.mis_pool, A3[1])):
            d = tx.encode_sample(dest, k, *vals_for(m, 3 if has_rf else 2, k))
            pool.append(hostile.Captured(t0 - 5_000_000 - (2060 - k) * 10_000, A1[1], port, d,
                                         hostile.unpack(d)))
    a.latest = a.pool[-1]
    # the receiver's clock frozen at t0 (the tool reads the wall clock: a machine held for 0.5 s while the corpus
    # is made would move "now" onto a sample re-sealed 0.5 s ahead, and that sample would then pass)
    a.exp_time_ns = lambda: a.latest.fields[7] + (t0 - a.latest.t_ns)
    out = []
    a.capture = lambda window_s: 0
    a.send_plain = lambda kind, data, check=True: out.append((kind, data, a.plain_addr, a.exp_time_ns()))
    a.send_spoofed = lambda kind, data, sport=None, check=True: out.append(
        (kind, data, ("127.0.0.1", a.sport if sport is None else sport), a.exp_time_ns()))
    for _ in range(rounds):
        a.round()
    return out


@pytest.mark.parametrize("key", [b"", KEY], ids=["no-key", "key"])
@pytest.mark.parametrize("m,has_rf", [(2, False), (3, True)])
def test_hostile_tool_corpus_agrees(key, m, has_rf):
    hostile = _load_hostile()
    corpus = hostile_corpus(key, m, has_rf, rounds=8, seed=m)
    make = rx_factory(key, m, has_rf, senders={1: A1, 3: A3})
    kinds = collections.Counter()
    for kind, data, src, now in corpus:
        code = agree(make, key, data, src, now)
        kinds[kind] += 1
        want = hostile.KIND_REASON[kind]
        if kind in ("bad tag", "wrong key"):
            assert code == fw.reason_code(Reason.BAD_TAG), kind
        if kind in ("NaN / inf", "absurd magnitude", "wrong run epoch", "time off grid",
                    "sender time off window", "spoofed id, wrong port", "misdirected", "own sender id",
                    "unknown sender"):
            assert code == fw.reason_code(want), (kind, fw.reason_of(code))
    assert len(kinds) >= 18 and len(corpus) > 1000


# ============================================================================= a stream, with the guard

def test_stream_through_fast_codec_equals_codec():
    """Replays, reordering, a restart: FastSampleCodec.decode (kernel + the codec's guard) == Codec.decode."""
    rng = random.Random(5)
    tx1 = tx_codec(session=11)
    tx1b = tx_codec(session=2**64 - 3)  # the sender restarted
    stream = []
    for k in range(400):
        src = tx1 if k < 250 else tx1b
        stream.append(src.encode_sample(2, k, *vals_for(2, 2, k)))
        if k % 7 == 0:
            stream.append(tx1.encode_hello(2, True, k))
    for k in range(300):  # replays and reordering
        i = rng.randrange(len(stream))
        stream.insert(rng.randrange(len(stream)), stream[i])
    ref, mine = _RX_PLAIN(), fw.FastSampleCodec(_RX_PLAIN(), KEY)
    fast = 0
    for k, d in enumerate(stream):
        now = min(k, 399) * DT
        want = ref.decode(d, A1, now)
        got, decided = mine.decode(d, A1, now)
        fast += decided
        assert (got[1] == want[1]) and (got[0] is None) == (want[0] is None)
        if want[0] is not None and want[0].kind == SAMPLE:
            assert got[0][:6] == want[0][:6] and got[0].vals.tobytes() == want[0].vals.tobytes()
        elif want[0] is not None:
            assert got[0] == want[0]
    assert ref.rejected == mine.codec.rejected and ref.accepted == mine.codec.accepted
    assert fast > 0.8 * len(stream)


# ============================================================================= the on-disk cache across processes

def test_kernels_load_from_the_cache_in_a_fresh_process():
    """The libcrypto calls are by symbol name: a second process loads the compiled kernels from the cache."""
    tx = tx_codec()
    f = fw.FastSampleCodec(_RX_PLAIN(), KEY)
    d = tx.encode_sample(2, 5, *vals_for(2, 2))
    assert f.verdict(d, A1, 5 * DT) == fw.FAST_OK  # compiled (or loaded) here
    code = (
        "import numpy as np\n"
        "from elsync_rt.net import fastwire as fw\n"
        "from elsync_rt.net.wire import Codec\n"
        f"tx = Codec({KEY!r}, 2, False, {{2: ('127.0.0.1', 9002)}}, self_id=1, epoch={EPOCH})\n"
        f"rx = Codec({KEY!r}, 2, False, {{1: ('127.0.0.1', 9001), 3: ('127.0.0.1', 9003)}}, self_id=2, "
        f"epoch={EPOCH})\n"
        f"f = fw.FastSampleCodec(rx, {KEY!r})\n"
        "d = tx.encode_sample(2, 5, np.ones(2), np.ones(2))\n"
        f"assert f.verdict(d, ('127.0.0.1', 9001), {5 * DT}) == fw.FAST_OK\n"
        "assert f.verdict(d[:-1] + bytes([d[-1] ^ 1]), ('127.0.0.1', 9001), None) == fw.reason_code('bad tag')\n"
        "print(sum(fw.decode_sample.stats.cache_hits.values()), sum(fw.decode_sample.stats.cache_misses.values()))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    hits, misses = map(int, r.stdout.split())
    assert hits == 1 and misses == 0


def test_an_edit_of_the_wire_constants_recompiles_the_kernels(tmp_path):
    """The reason codes are compiled into the kernels, and they come from wire.py, which holds no compiled code:
    after an edit of wire.REASONS, a process gets the edited codes, not the cached kernels' (the package's
    cache locator stamps fastwire's kernels with wire's module-level assignments).

    On a copy of the package, in a private cache: one process compiles, the next runs after the edit."""
    import shutil

    pkg = tmp_path / "pkg" / "elsync_copy"  # another name: the editable install would shadow elsync_rt
    shutil.copytree(ROOT / "elsync_rt", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    prog = (
        "import numpy as np\n"
        "from elsync_copy.net import wire, fastwire as fw\n"
        f"tx = wire.Codec({KEY!r}, 2, False, {{2: ('127.0.0.1', 9002)}}, self_id=1, epoch={EPOCH})\n"
        f"rx = wire.Codec({KEY!r}, 2, False, {{1: ('127.0.0.1', 9001)}}, self_id=2, epoch={EPOCH})\n"
        "d = tx.encode_sample(2, 5, np.ones(2), np.ones(2))\n"
        f"code = fw.FastSampleCodec(rx, {KEY!r}).verdict(d[:-1] + bytes([d[-1] ^ 1]), ('127.0.0.1', 9001))\n"
        "print(code, 1 + wire.REASONS.index('bad tag'))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "pkg"), NUMBA_CACHE_DIR=str(tmp_path / "cache"))

    def run():
        r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, env=env, timeout=900)
        assert r.returncode == 0, r.stderr
        return tuple(map(int, r.stdout.split()))

    code0, want0 = run()
    assert code0 == want0
    src = pkg / "net" / "wire.py"
    line = 'REASONS = tuple(v for k, v in vars(Reason).items() if not k.startswith("_"))\n'
    assert src.read_text().count(line) == 1
    src.write_text(src.read_text().replace(line, line.replace("tuple(v for", "tuple(reversed([v for")
                                           .replace('("_"))', '("_")]))')))
    code1, want1 = run()
    assert want1 != want0 and code1 == want1


def test_reason_codes():
    assert [fw.reason_of(fw.reason_code(r)) for r in REASONS] == list(REASONS)
    assert fw.reason_of(fw.FAST_OK) is None and fw.reason_of(fw.FALLBACK) is None
    assert fw.as_u64(fw.as_i64(U64)) == U64 and fw.as_i64(2**63) == -2**63 and fw.as_i64(5) == 5
    with pytest.raises(ValueError):
        fw.as_i64(-1)
