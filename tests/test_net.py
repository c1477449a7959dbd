"""Network layer: wire format and its hostile-input checks, replay guard, UDP endpoint, clock sync, inbox."""
from __future__ import annotations

import hmac as std_hmac
import math
import random
import socket
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from elsync_rt.net import wire
from elsync_rt.net.auth import (TAG_LEN, Hmac, KeyConfigError, KeyRequiredError, is_loopback, load_key,
                                require_key_for)
from elsync_rt.net.clock import ClockSync
from elsync_rt.net.peers import PeerInbox, ring_ticks_for
from elsync_rt.net.transport import UdpEndpoint
from elsync_rt.net.wire import (BYE, HELLO, PING, PONG, REASONS, SAMPLE, START, VERSION, Codec, Reason,
                                ReplayGuard)

KEY = b"0123456789abcdef-deployment-key"
A1 = ("127.0.0.1", 9001)
A2 = ("127.0.0.1", 9002)
EPOCH = 0x5EED
DT = 1_000_000


def pair(key=KEY, dim=2, has_rf=False, **kw):
    """Sender (id 1) and receiver (id 2) codecs of one run."""
    tx = Codec(key, dim, has_rf, {2: A2}, self_id=1, epoch=EPOCH, **kw)
    rx = Codec(key, dim, has_rf, {1: A1, 3: ("127.0.0.1", 9003)}, self_id=2, epoch=EPOCH, **kw)
    return tx, rx


def vec(*x):
    return np.array(x, dtype=np.float64)


def forge(fields, key=KEY):
    """A correctly tagged datagram of arbitrary ``fields`` (what a key holder with a bug could send)."""
    body = msgpack.packb(list(fields) + [bytes(TAG_LEN)], use_bin_type=True)[:-TAG_LEN]
    return body + Hmac(key).tag(body)


def sample_fields(sender=1, dest=2, session=77, seq=0, epoch=EPOCH, t_ns=5 * DT, vals=((1.0, 2.0), (3.0, 4.0))):
    return [VERSION, SAMPLE, sender, dest, session, seq, epoch, t_ns] + [np.array(v, "<f8").tobytes() for v in vals]


def all_messages(tx: Codec):
    return [tx.encode_sample(2, 5, vec(1, 2), vec(3, 4), vec(5, 6) if tx.has_rf else None),
            tx.encode_hello(2, True, 12), tx.encode_ping(2, 123456789), tx.encode_pong(2, 1, 2, 3),
            tx.encode_start(2, EPOCH, 987654321), tx.encode_bye(2)]


# ----------------------------------------------------------------------------- auth

def test_hmac_matches_stdlib_and_truncates():
    for key in (b"", KEY, bytes(200)):
        mac = Hmac(key)
        for data in (b"", b"x", bytes(range(256)) * 3):
            assert mac.tag(data) == std_hmac.new(key, data, "sha256").digest()[:TAG_LEN]
            assert mac.verify(data, mac.tag(data))
            assert not mac.verify(data + b"!", mac.tag(data))
    assert TAG_LEN >= 16


def test_key_required_off_loopback():
    require_key_for([("127.0.0.1", 1), "127.0.0.5:9", "localhost:3", ("::1", 2)], b"")
    for bad in (("10.0.0.2", 9001), "192.168.1.4:9001", "0.0.0.0:1", "lab-pc-2:9001"):
        with pytest.raises(KeyRequiredError, match="loopback"):
            require_key_for([("127.0.0.1", 1), bad], b"")
        require_key_for([bad], KEY)
    assert is_loopback("127.1.2.3") and not is_loopback("10.1.1.1") and not is_loopback("example.org")


def test_load_key(tmp_path):
    f = tmp_path / "key"
    f.write_bytes(KEY + b"\n")
    assert load_key(key_file=f) == KEY
    assert load_key(key_env="K", environ={"K": KEY.decode()}) == KEY
    assert load_key() == b""
    f.write_bytes(b"short")
    with pytest.raises(KeyConfigError, match="at least 16"):
        load_key(key_file=f)
    with pytest.raises(KeyConfigError, match="cannot read"):
        load_key(key_file=tmp_path / "missing")
    with pytest.raises(KeyConfigError, match="null byte"):
        load_key(key_file="key\x00")
    with pytest.raises(KeyConfigError, match="not set"):
        load_key(key_env="NOPE_ELSYNC", environ={})
    with pytest.raises(KeyConfigError) as exc:
        load_key(key_file=f, key_env="K")
    assert KEY.decode() not in str(exc.value)


# ----------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("dim,has_rf", [(1, False), (2, False), (3, False), (2, True), (3, True)])
def test_sample_round_trip(dim, has_rf):
    tx, rx = pair(dim=dim, has_rf=has_rf)
    rng = np.random.default_rng(dim)
    for tick in (0, 1, 2, 1000):
        e, ef, rf = rng.normal(size=dim), rng.normal(size=dim), rng.normal(size=dim)
        d = tx.encode_sample(2, tick, e, ef, rf if has_rf else None)
        assert len(d) <= tx.sample_size() <= tx.max_datagram
        m, why = rx.decode(d, A1, now_ns=tick * DT)
        assert why is None and m.kind == SAMPLE
        assert (m.sender, m.session, m.tick, m.t_ns, m.epoch) == (1, tx.session, tick, tick * DT, EPOCH)
        np.testing.assert_array_equal(m.e, e)
        np.testing.assert_array_equal(m.ef, ef)
        if has_rf:
            np.testing.assert_array_equal(m.rf, rf)
        else:
            assert m.rf is None
        assert m.vals.dtype == np.float64 and m.vals.shape == ((3 if has_rf else 2) * dim,)
    assert rx.accepted == 4 and not rx.rejected


def test_control_round_trip_and_seq_per_destination():
    tx, rx = pair()
    msgs = [rx.decode(d, A1) for d in all_messages(tx)]
    assert all(why is None for _, why in msgs)
    hello, ping, pong, start, bye = [m for m, _ in msgs[1:]]
    assert (hello.kind, hello.ready, hello.tick) == (HELLO, True, 12)
    assert (ping.kind, ping.t1) == (PING, 123456789)
    assert (pong.kind, pong.t1, pong.t2, pong.t3) == (PONG, 1, 2, 3)
    assert (start.kind, start.epoch, start.start_ns) == (START, EPOCH, 987654321)
    assert bye.kind == BYE
    assert [m.seq for m, _ in msgs] == list(range(6))  # one counter per destination, shared by all kinds
    tx.encode_hello(3, False)  # another destination has its own counter
    assert rx.decode(tx.encode_bye(2), A1)[0].seq == 6
    m, _ = rx.decode(tx.encode_hello(2, False), A1)
    assert m.ready is False and m.tick == -1
    # negative clock readings are legal in PING/PONG/START
    assert rx.decode(tx.encode_ping(2, -5), A1)[0].t1 == -5


def test_unkeyed_codec_is_the_same_format():
    tx, rx = pair(key=b"")
    assert all(rx.decode(d, A1)[1] is None for d in all_messages(tx))
    _, rx_keyed = pair()
    assert all(rx_keyed.decode(d, A1)[1] == Reason.BAD_TAG for d in all_messages(tx))


def test_whole_datagram_is_one_msgpack_array_ending_in_the_tag():
    tx, _ = pair()
    d = tx.encode_sample(2, 3, vec(1, 2), vec(3, 4))
    obj = msgpack.unpackb(d)
    assert obj[:4] == [VERSION, SAMPLE, 1, 2] and obj[-1] == d[-TAG_LEN:]
    assert std_hmac.new(KEY, d[:-TAG_LEN], "sha256").digest()[:TAG_LEN] == d[-TAG_LEN:]


# ----------------------------------------------------------------------------- hostile input, one class at a time

def hostile_cases():
    """(name, datagram or factory(rx), src, now_ns, expected reason, codec kwargs)."""
    tx, _ = pair()
    good = tx.encode_sample(2, 5, vec(1, 2), vec(3, 4))
    flipped_tag = good[:-1] + bytes([good[-1] ^ 1])
    flipped_body = bytearray(good)
    flipped_body[20] ^= 0x40
    wrong_version = bytearray(good)
    wrong_version[1] = 2
    other_key = Codec(b"another-deployment-key!", 2, False, {2: A2}, self_id=1, epoch=EPOCH)
    dim3 = Codec(KEY, 3, False, {2: A2}, self_id=1, epoch=EPOCH)
    with_rf = Codec(KEY, 2, True, {2: A2}, self_id=1, epoch=EPOCH)
    other_epoch = Codec(KEY, 2, False, {2: A2}, self_id=1, epoch=EPOCH + 1)
    no_epoch = Codec(KEY, 2, False, {2: A2}, self_id=1)
    f = sample_fields
    nan, inf = float("nan"), float("inf")
    return [
        ("str", "hello", A1, None, Reason.NOT_BYTES),
        ("none", None, A1, None, Reason.NOT_BYTES),
        ("empty", b"", A1, None, Reason.EMPTY),
        ("oversized", good + bytes(600), A1, None, Reason.OVERSIZED),
        ("truncated", good[:-5], A1, None, Reason.TRUNCATED),
        ("truncated-half", good[:len(good) // 2], A1, None, Reason.TRUNCATED),
        ("trailing", good + b"\x00", A1, None, Reason.TRAILING),
        ("not msgpack", b"\xc1" * 40, A1, None, Reason.NOT_MSGPACK),
        ("plain msgpack, no tag", msgpack.packb([1, 2, 3, 4, 5, 6, 7, 8]), A1, None, Reason.BAD_STRUCTURE),
        ("short array", forge([VERSION, SAMPLE, 1]), A1, None, Reason.BAD_STRUCTURE),
        ("control with extra field", forge([VERSION, BYE, 1, 2, 77, 0, 5]), A1, None, Reason.BAD_STRUCTURE),
        ("wrong version byte", bytes(wrong_version), A1, None, Reason.WRONG_VERSION),
        ("wrong version tagged", forge([2] + f()[1:]), A1, None, Reason.WRONG_VERSION),
        ("unknown kind", forge([VERSION, 99, 1, 2, 77, 0]), A1, None, Reason.UNKNOWN_KIND),
        ("kind not int", forge([VERSION, "sample", 1, 2, 77, 0]), A1, None, Reason.BAD_TYPE),
        ("bad tag (flip)", flipped_tag, A1, None, Reason.BAD_TAG),
        ("bad tag (body flip)", bytes(flipped_body), A1, None, Reason.BAD_TAG),
        ("bad tag (other key)", other_key.encode_sample(2, 5, vec(1, 2), vec(3, 4)), A1, None, Reason.BAD_TAG),
        ("unknown sender", forge(f(sender=42)), A1, None, Reason.UNKNOWN_SENDER),
        ("own id", forge(f(sender=2)), A2, None, Reason.OWN_ID),
        ("wrong dest", forge(f(dest=3)), A1, None, Reason.WRONG_DEST),
        ("address mismatch host", good, ("10.0.0.9", 9001), None, Reason.ADDR_MISMATCH),
        ("address mismatch port", good, ("127.0.0.1", 40000), None, Reason.ADDR_MISMATCH),
        ("sender not int", forge([VERSION, SAMPLE, "1"] + f()[3:]), A1, None, Reason.BAD_TYPE),
        ("seq float", forge(f()[:5] + [1.0] + f()[6:]), A1, None, Reason.BAD_TYPE),
        ("session zero", forge(f(session=0)), A1, None, Reason.OUT_OF_RANGE),
        ("seq negative", forge(f(seq=-1)), A1, None, Reason.OUT_OF_RANGE),
        ("e as list", forge(f()[:8] + [[1.0, 2.0], np.zeros(2).tobytes()]), A1, None, Reason.BAD_TYPE),
        ("e as str", forge(f()[:8] + ["ab" * 8, np.zeros(2).tobytes()]), A1, None, Reason.BAD_TYPE),
        ("dimension 3 for 2", dim3.encode_sample(2, 5, vec(1, 2, 3), vec(3, 4, 5)), A1, None, Reason.WRONG_DIM),
        ("rf not expected", with_rf.encode_sample(2, 5, vec(1, 2), vec(3, 4), vec(5, 6)), A1, None,
         Reason.WRONG_DIM),
        ("short e", forge(f(vals=((1.0,), (3.0, 4.0)))), A1, None, Reason.WRONG_DIM),
        ("nan", forge(f(vals=((nan, 2.0), (3.0, 4.0)))), A1, None, Reason.NON_FINITE),
        ("inf", forge(f(vals=((1.0, 2.0), (3.0, inf)))), A1, None, Reason.NON_FINITE),
        ("-inf", forge(f(vals=((1.0, -inf), (3.0, 4.0)))), A1, None, Reason.NON_FINITE),
        ("absurd", forge(f(vals=((1.0, 2.0), (3.0, -3e9)))), A1, None, Reason.ABSURD),
        ("absurd subnormal ok? no: huge", forge(f(vals=((1e300, 2.0), (3.0, 4.0)))), A1, None, Reason.ABSURD),
        ("t off grid", forge(f(t_ns=5 * DT + 1)), A1, None, Reason.OFF_GRID),
        ("t negative", forge(f(t_ns=-DT)), A1, None, Reason.OUT_OF_RANGE),
        ("t not int", forge(f(t_ns=0.005)), A1, None, Reason.BAD_TYPE),
        ("wrong epoch", other_epoch.encode_sample(2, 5, vec(1, 2), vec(3, 4)), A1, None, Reason.WRONG_EPOCH),
        ("no epoch sent", no_epoch.encode_sample(2, 5, vec(1, 2), vec(3, 4)), A1, None, Reason.WRONG_EPOCH),
        ("t in the future", tx.encode_sample(2, 5000, vec(1, 2), vec(3, 4)), A1, 1 * 10**9, Reason.TIME_WINDOW),
        ("t in the past", tx.encode_sample(2, 10, vec(1, 2), vec(3, 4)), A1, 10 * 10**9, Reason.TIME_WINDOW),
        ("pre-start tick far ahead", tx.encode_sample(2, 900, vec(1, 2), vec(3, 4)), A1, -2 * 10**9,
         Reason.TIME_WINDOW),
        ("hello ready not bool", forge([VERSION, HELLO, 1, 2, 77, 0, 1, -1]), A1, None, Reason.BAD_TYPE),
        ("hello tick < -1", forge([VERSION, HELLO, 1, 2, 77, 0, True, -2]), A1, None, Reason.OUT_OF_RANGE),
        ("ping t1 float", forge([VERSION, PING, 1, 2, 77, 0, 1.5]), A1, None, Reason.BAD_TYPE),
        ("pong t huge", forge([VERSION, PONG, 1, 2, 77, 0, 1, 2, 2**64 - 1]), A1, None, Reason.OUT_OF_RANGE),
        ("start epoch 0", forge([VERSION, START, 1, 2, 77, 0, 0, 5]), A1, None, Reason.OUT_OF_RANGE),
        ("map body", forge([VERSION, PING, 1, 2, 77, 0, {"t1": 1}]), A1, None, Reason.BAD_TYPE),
        ("ext type", forge([VERSION, PING, 1, 2, 77, 0, msgpack.ExtType(5, b"x")]), A1, None, Reason.BAD_TYPE),
    ]


@pytest.mark.parametrize("name,data,src,now,reason", hostile_cases(), ids=lambda x: x if isinstance(x, str) else "")
def test_hostile_datagram_dropped_with_reason(name, data, src, now, reason):
    _, rx = pair()
    msg, why = rx.decode(data, src, now_ns=now)
    assert msg is None and why == reason, name
    assert rx.rejected[reason] == 1 and rx.accepted == 0
    assert rx.take_rejects() == {reason: 1} and rx.take_rejects() == {}


def test_every_reason_is_exercised():
    """The explicit cases above, the no-epoch receiver and the sequence cases cover every reason."""
    covered = {c[4] for c in hostile_cases()} | {Reason.NO_EPOCH, Reason.STALE_SEQ, Reason.REPLAYED_SEQ,
                                                 Reason.OLD_SESSION}
    assert covered == set(REASONS)


def test_receiver_without_epoch_drops_samples():
    tx, _ = pair()
    rx = Codec(KEY, 2, False, {1: A1}, self_id=2)
    assert rx.decode(tx.encode_sample(2, 5, vec(1, 2), vec(3, 4)), A1) == (None, Reason.NO_EPOCH)
    assert rx.decode(tx.encode_hello(2, True), A1)[1] is None  # control traffic works before START
    rx.set_epoch(EPOCH)
    assert rx.decode(tx.encode_sample(2, 6, vec(1, 2), vec(3, 4)), A1)[1] is None


def test_address_check_optional():
    tx, _ = pair()
    rx = Codec(KEY, 2, False, {1: A1}, self_id=2, epoch=EPOCH, check_addr=False)
    assert rx.decode(tx.encode_hello(2, True), ("10.9.9.9", 1))[1] is None
    rx = Codec(KEY, 2, False, [1], self_id=2, epoch=EPOCH)
    assert rx.decode(tx.encode_hello(2, True), None)[1] is None


def test_every_truncation_and_extension_rejected():
    tx, rx = pair()
    for d in all_messages(tx):
        for n in range(len(d)):
            assert rx.decode(d[:n], A1)[0] is None
        for extra in (b"\x00", b"\xc4\x10" + bytes(16), d):
            assert rx.decode(d + extra, A1)[0] is None
        assert rx.decode(memoryview(d), A1)[1] is None  # a memoryview of a good one is fine


# ----------------------------------------------------------------------------- property tests

def _fresh_rx(key=KEY):
    return Codec(key, 2, False, {1: A1}, self_id=2, epoch=EPOCH)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=700))
def test_random_bytes_never_accepted(data):
    msg, why = _fresh_rx().decode(data, A1, now_ns=0)
    assert msg is None and why in REASONS


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([b"", KEY]), st.integers(0, 5), st.data())
def test_any_byte_mutation_rejected(key, which, data):
    tx, _ = pair(key=key)
    good = all_messages(tx)[which]
    i = data.draw(st.integers(0, len(good) - 1), label="index")
    x = data.draw(st.integers(1, 255), label="xor")
    bad = bytearray(good)
    bad[i] ^= x
    rx = _fresh_rx(key)
    msg, why = rx.decode(bytes(bad), A1, now_ns=5 * DT)
    assert msg is None and why in REASONS
    assert rx.decode(good, A1, now_ns=5 * DT)[1] is None  # the original still passes


@pytest.mark.parametrize("key", [b"", KEY])
def test_every_single_byte_flip_rejected(key):
    """Exhaustive: every index of every message kind, three xor patterns (low bit, high bit, all bits)."""
    tx, _ = pair(key=key, has_rf=True)
    n = 0
    for good in all_messages(tx):
        for i in range(len(good)):
            for x in (0x01, 0x80, 0xFF):
                bad = bytearray(good)
                bad[i] ^= x
                rx = Codec(key, 2, True, {1: A1}, self_id=2, epoch=EPOCH)
                assert rx.decode(bytes(bad), A1, now_ns=5 * DT)[0] is None
                n += 1
    assert n > 800


_leaf = (st.none() | st.booleans() | st.integers(-2**64, 2**64 - 1) | st.floats() | st.binary(max_size=40)
         | st.text(max_size=10))
_obj = st.recursive(_leaf, lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=4), c, max_size=3),
                    max_leaves=20)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_obj)
def test_tagged_random_objects_never_raise(obj):
    """Authenticated but arbitrary content: still checked field by field (the key holder may be buggy)."""
    try:
        data = forge(obj if isinstance(obj, list) else [obj])
    except (OverflowError, ValueError):
        return
    msg, why = _fresh_rx().decode(data, A1, now_ns=5 * DT)
    assert msg is None and why in REASONS


_int = st.integers(-2**63, 2**64 - 1) | st.sampled_from([0, 1, 2, 3, 77, EPOCH, 5 * DT])
_field = _int | st.floats() | st.booleans() | st.binary(max_size=24) | st.none()


@settings(max_examples=500, deadline=None)
@given(st.sampled_from([VERSION, 0, 2]), st.integers(0, 8), st.lists(_field, max_size=9))
def test_tagged_near_valid_layouts_never_raise(version, kind, rest):
    """Well-formed headers with random payloads reach the deep checks; a survivor must be well-typed."""
    data = forge([version, kind, 1, 2, 77] + rest)
    rx = _fresh_rx()
    msg, why = rx.decode(data, A1, now_ns=5 * DT)
    assert (msg is None) != (why is None)
    if msg is None:
        assert why in REASONS
        return
    assert type(msg.seq) is int and msg.seq >= 0
    if msg.kind == SAMPLE:
        assert np.isfinite(msg.vals).all() and msg.vals.shape == (4,)
        assert msg.t_ns % DT == 0 and msg.epoch == EPOCH


# ----------------------------------------------------------------------------- replay guard and restarts

def test_replay_guard_window():
    g = ReplayGuard(window=8)
    assert g.admit(1, 10, 0, promote=True) is None
    assert g.admit(1, 10, 0) == Reason.REPLAYED_SEQ
    assert g.admit(1, 10, 3) is None
    assert g.admit(1, 10, 1) is None and g.admit(1, 10, 2) is None  # reordered inside the window
    assert g.admit(1, 10, 2) == Reason.REPLAYED_SEQ
    assert g.admit(1, 10, 20) is None
    assert g.admit(1, 10, 12) == Reason.STALE_SEQ  # 20 - 12 = 8 >= window
    assert g.admit(1, 10, 13) is None
    assert g.admit(1, 10, 13) == Reason.REPLAYED_SEQ
    assert g.admit(1, 10, 1000) is None and g.admit(1, 10, 999) is None
    assert g.admit(2, 10, 0) is None  # senders are independent
    assert g.current(1) == 10 and g.current(2) is None  # 2 is only a candidate


def test_replay_guard_restart_and_candidates():
    g = ReplayGuard(window=16, max_candidates=2)
    assert g.admit(1, 100, 5, promote=True) is None
    # a control message of another session (restarting peer, or a replay of an older run) does not displace
    assert g.admit(1, 200, 0) is None and g.admit(1, 200, 0) == Reason.REPLAYED_SEQ
    assert g.current(1) == 100 and g.admit(1, 100, 6) is None
    # the new session proves freshness: the old one is retired for good
    assert g.admit(1, 200, 1, promote=True) is None
    assert g.current(1) == 200 and g.restarts == 1
    assert g.admit(1, 100, 7) == Reason.OLD_SESSION
    assert g.admit(1, 100, 7, promote=True) == Reason.OLD_SESSION
    assert g.admit(1, 200, 1) == Reason.REPLAYED_SEQ and g.admit(1, 200, 2) is None
    # confirm() promotes a candidate (it answered our PING); others still pending get retired
    for s in (300, 400, 500):
        assert g.admit(1, s, 0) is None
    assert g.confirm(1, 500) and g.current(1) == 500
    assert g.admit(1, 500, 0) == Reason.REPLAYED_SEQ  # its window carried over
    assert g.admit(1, 400, 1) == Reason.OLD_SESSION and g.admit(1, 200, 9) == Reason.OLD_SESSION
    assert not g.confirm(1, 200)


def test_codec_replay_and_restart_semantics():
    tx, rx = pair()
    d = [tx.encode_sample(2, k, vec(k, 0), vec(0, k)) for k in range(5)]
    assert [rx.decode(x, A1, now_ns=10 * DT)[1] for x in d] == [None] * 5
    assert all(rx.decode(x, A1, now_ns=10 * DT)[1] == Reason.REPLAYED_SEQ for x in d)
    # restarted peer: same id, new session, plausible time, same run epoch -> accepted, old session dead
    tx2 = Codec(KEY, 2, False, {2: A2}, self_id=1, epoch=EPOCH)
    assert tx2.session != tx.session
    m, why = rx.decode(tx2.encode_sample(2, 20, vec(1, 1), vec(1, 1)), A1, now_ns=20 * DT)
    assert why is None and m.session == tx2.session and m.seq == 0
    assert rx.decode(tx.encode_sample(2, 21, vec(1, 1), vec(1, 1)), A1, now_ns=21 * DT)[1] == Reason.OLD_SESSION
    assert rx.decode(tx.encode_hello(2, True), A1)[1] == Reason.OLD_SESSION
    assert rx.guard.restarts == 1
    assert rx.is_current(m) and not rx.is_current(m._replace(session=tx.session))


def test_new_session_with_implausible_time_does_not_displace():
    tx, rx = pair()
    assert rx.decode(tx.encode_sample(2, 100, vec(1, 1), vec(1, 1)), A1, now_ns=100 * DT)[1] is None
    ghost = Codec(KEY, 2, False, {2: A2}, self_id=1, epoch=EPOCH)  # e.g. a recording of another session
    assert rx.decode(ghost.encode_sample(2, 90_000, vec(1, 1), vec(1, 1)), A1, now_ns=101 * DT)[1] \
        == Reason.TIME_WINDOW
    # its HELLO is delivered as a candidate but the live session stays current
    assert rx.decode(ghost.encode_hello(2, True), A1)[1] is None
    assert rx.guard.current(1) == tx.session
    assert rx.decode(tx.encode_sample(2, 102, vec(1, 1), vec(1, 1)), A1, now_ns=102 * DT)[1] is None


def test_recording_of_an_earlier_run_is_rejected():
    """Same key, another run: samples carry the run epoch, so a replayed recording never passes."""
    old = Codec(KEY, 2, False, {2: A2}, self_id=1, epoch=1234)
    recording = [old.encode_sample(2, k, vec(1, 1), vec(1, 1)) for k in range(100)]
    _, rx = pair()
    assert {rx.decode(x, A1, now_ns=k * DT)[1] for k, x in enumerate(recording)} == {Reason.WRONG_EPOCH}


def test_replay_to_another_agent_is_rejected():
    tx = Codec(KEY, 2, False, {}, self_id=1, epoch=EPOCH)
    to3 = tx.encode_sample(3, 5, vec(1, 1), vec(1, 1))
    _, rx = pair()
    assert rx.decode(to3, A1, now_ns=5 * DT) == (None, Reason.WRONG_DEST)


# ----------------------------------------------------------------------------- UDP endpoint

def test_udp_10k_datagrams_none_lost():
    tx, rx_codec = pair()
    a = UdpEndpoint(("127.0.0.1", 0))
    b = UdpEndpoint(("127.0.0.1", 0))
    try:
        rx_codec = Codec(KEY, 2, False, {1: a.address}, self_id=2, epoch=EPOCH)
        got = []
        n = 10_000
        for k in range(n):
            assert a.send(tx.encode_sample(2, k, vec(k, -k), vec(0.5 * k, 1)), b.address)
            if k % 100 == 99:  # drain as a loop would (the receive buffer holds a few thousand)
                got += b.drain(1024)
        for _ in range(100):
            if len(got) >= n:
                break
            b.wait(0.01)
            got += b.drain(1024)
        assert len(got) == n and a.sent == n and a.send_failed == 0 and b.received == n
        ticks = []
        for data, addr, t in got:
            m, why = rx_codec.decode(data, addr)
            assert why is None, why
            ticks.append(m.tick)
            assert m.e[0] == m.tick
        assert ticks == list(range(n))  # loopback keeps order
        assert all(isinstance(t, int) for _, _, t in got)
        assert b.drain(10) == []
    finally:
        a.close()
        b.close()


def test_udp_drain_bounded_and_never_raises():
    a = UdpEndpoint(("127.0.0.1", 0))
    b = UdpEndpoint(("127.0.0.1", 0))
    try:
        for i in range(50):
            a.send(bytes([i]) * 10, b.address)
        b.wait(0.5)
        first = b.drain(20)
        rest = b.drain(1000)
        assert len(first) == 20 and len(first) + len(rest) == 50
        assert first[0][0] == bytes(10) and first[0][1] == a.address
        # oversized datagram arrives whole (the decoder then drops it as oversized)
        assert a.send(bytes(5000), b.address)
        b.wait(0.5)
        (data, _, _), = b.drain(5)
        assert len(data) == 5000 and _fresh_rx().decode(data, a.address)[1] == Reason.OVERSIZED
        # failures are counted, never raised
        assert not a.send(bytes(70_000), b.address)  # EMSGSIZE
        assert not a.send(b"x", ("not an address", "x"))
        assert a.send_failed == 2 and sum(a.send_errors.values()) == 2
        # a peer that is gone: sends still return, drains still return
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()
        s.close()
        for _ in range(5):
            a.send(b"ping", dead)
            a.drain(10)
        assert b.rcvbuf > 0 and b.drain(5) == []
    finally:
        a.close()
        b.close()
    a.close()  # idempotent


# ----------------------------------------------------------------------------- clock sync

def _exchanges(theta, rng, n, d_min=20_000, asym=0):
    """(t1, t2, t3, t4) with the peer clock = ours + theta and random one-way delays (ns)."""
    t = 10**12
    out = []
    for _ in range(n):
        d1 = d_min + int(rng.exponential(80_000)) + asym
        d2 = d_min + int(rng.exponential(30_000))
        proc = int(rng.uniform(1_000, 50_000))
        t1 = t
        t2 = t1 + d1 + theta
        t3 = t2 + proc
        t4 = t3 - theta + d2
        out.append((t1, t2, t3, t4))
        t += 10_000_000
    return out


@pytest.mark.parametrize("theta", [0, 123_456_789, -3_700_000_000_000, 1])
def test_clock_sync_within_min_rtt_bound(theta):
    rng = np.random.default_rng(abs(theta) % 1000)
    cs = ClockSync(window=32)
    assert not cs.ready and cs.offset_ns == 0 and cs.uncertainty_ns is None
    rtts = []
    for ex in _exchanges(theta, rng, 200, asym=40_000):
        assert cs.add(*ex)
        rtts.append((ex[3] - ex[0]) - (ex[2] - ex[1]))
        assert abs(cs.offset_ns - theta) <= cs.uncertainty_ns
        assert cs.uncertainty_ns * 2 >= cs.rtt_ns == min(rtts[-32:])
    assert cs.n == 32
    assert abs(cs.to_local(cs.to_peer(5)) - 5) == 0


@settings(max_examples=200, deadline=None)
@given(st.integers(-10**15, 10**15), st.lists(st.tuples(st.integers(0, 10**7), st.integers(0, 10**7),
                                                          st.integers(0, 10**6)), min_size=1, max_size=40))
def test_clock_sync_bound_holds_for_any_delays(theta, delays):
    cs = ClockSync(window=16)
    t = 0
    for d1, d2, proc in delays:
        t1 = t
        t2 = t1 + d1 + theta
        t3 = t2 + proc
        t4 = t3 - theta + d2
        assert cs.add(t1, t2, t3, t4)
        assert abs(cs.offset_ns - theta) <= cs.uncertainty_ns
        t += d1 + d2 + proc + 1000


def test_clock_sync_window_and_rejections():
    cs = ClockSync(window=4, max_rtt_ns=1_000_000)
    assert not cs.add(100, 50, 40, 200)  # responder's clock ran backwards
    assert not cs.add(100, 50, 60, 90)  # t4 before t1
    assert not cs.add(0, 0, 0, 2_000_000)  # too slow
    assert cs.rejected == 3 and not cs.ready
    cs.add(0, 10, 10, 20)  # rtt 20: the best
    for k in range(1, 4):
        cs.add(k * 1000, k * 1000 + 50, k * 1000 + 50, k * 1000 + 100)  # rtt 100
    assert cs.rtt_ns == 20
    cs.add(9000, 9050, 9050, 9100)  # pushes the best out of the window
    assert cs.rtt_ns == 100 and cs.n == 4 and cs.best_time_ns == 9100
    cs.reset()
    assert not cs.ready


# ----------------------------------------------------------------------------- peer inbox

def _stream(codec, ticks, f, dim=2):
    return [(k, codec.encode_sample(2, k, f(k)[:dim], f(k)[dim:])) for k in ticks]


def ramp(k):
    return vec(0.001 * k, 1.0 - 0.002 * k, math.sin(0.01 * k), 0.5)


def run_link(net_delay_ticks, request_s, n=600, seed=0, loss=0.0):
    """Sender ticks 0..n-1; tick k arrives at receiver tick k + net_delay_ticks(k); the receiver drains
    then reads through the requested delay at each tick. Returns per-tick (realized, late, out, inbox)."""
    rng = random.Random(seed)
    tx, rx = pair()
    inbox = PeerInbox.for_delay(1, 2, False, DT, max_delay_s=0.05)
    arrivals = {}
    for k, d in _stream(tx, range(n), ramp):
        if rng.random() < loss and k > 0:
            continue
        # tick 0 is exchanged before the start (t < 0 reads it), the rest travels through the network
        arrivals.setdefault(0 if k == 0 else k + net_delay_ticks(k, rng), []).append(d)
    out = np.zeros(4)
    res = []
    for k in range(n):
        for d in arrivals.pop(k, []):
            m, why = rx.decode(d, A1, now_ns=k * DT)
            assert why is None
            inbox.put(m, k * DT)
        realized, late = inbox.sample(k * DT, request_s(k), out)
        res.append((realized, late, out.copy()))
    return res, inbox


def test_inbox_realizes_requested_delay_when_network_is_faster():
    req = lambda k: 0.008 + 0.003 * math.sin(0.02 * k)  # 5..11 ms; network 0..4 ms with reordering
    res, inbox = run_link(lambda k, rng: rng.randint(0, 4), req)
    for k, (realized, late, out) in enumerate(res):
        if k * 1e-3 < req(k):  # before the start: the value at tick 0
            np.testing.assert_allclose(out, ramp(0))
            continue
        assert not late
        assert abs(realized - req(k)) <= 1e-3  # within one tick (exact here: interpolation)
        assert abs(realized - req(k)) < 1e-9
        q = (k * 1e-3 - req(k)) / 1e-3
        lo = math.floor(q)
        np.testing.assert_allclose(out, ramp(lo) + (q - lo) * (ramp(lo + 1) - ramp(lo)), atol=1e-12)
    assert inbox.out_of_order > 0 and inbox.late == 0 and inbox.early == 0 and inbox.lost == 0 and inbox.received >= 596  # the last few still in flight


def test_inbox_flags_late_when_network_delay_exceeds_request():
    res, inbox = run_link(lambda k, rng: 6, lambda k: 0.002)  # network 6 ms, request 2 ms
    for k, (realized, late, out) in enumerate(res[7:], start=7):
        assert late
        assert abs(realized - 0.006) < 1e-9  # the newest sample is the one sent 6 ticks ago
        np.testing.assert_allclose(out, ramp(k - 6))
    assert inbox.late >= len(res) - 7


def test_inbox_bridges_losses_and_counts_them():
    res, inbox = run_link(lambda k, rng: 1, lambda k: 0.005, loss=0.1, seed=3)
    assert inbox.lost > 30 and inbox.lost == inbox.newest + 1 - inbox.received  # seq == tick here
    for k, (realized, late, out) in enumerate(res[10:], start=10):
        assert not late and abs(realized - 0.005) < 1e-9  # ramp: interpolation bridges the gaps exactly
        np.testing.assert_allclose(out[:2], ramp(k - 5)[:2], atol=1e-12)


def test_inbox_restart_duplicates_too_old_and_alive():
    tx, rx = pair()
    inbox = PeerInbox(1, 2, False, DT, ring_ticks=16)
    out = np.zeros(4)
    assert inbox.sample(0, 0.0, out) == (pytest.approx(math.nan, nan_ok=True), True)
    assert not inbox.alive(0, 10**9)
    msgs = {k: rx.decode(d, A1)[0] for k, d in _stream(tx, range(40), ramp)}
    for k in range(30):
        inbox.put(msgs[k], k * DT)
    assert inbox.newest == 29 and inbox.lost == 0
    assert not inbox.put(msgs[31]._replace(tick=5), 30 * DT) and inbox.too_old == 1  # outside the ring
    # a second copy of tick 29 (a resend, later seq) overwrites; an earlier copy arriving late does not
    inbox.put(msgs[32]._replace(tick=29, vals=vec(9, 9, 9, 9)), 31 * DT)
    assert inbox.duplicates == 1 and inbox.vals[29 % 16, 0] == 9
    inbox.put(msgs[30]._replace(tick=29, vals=vec(8, 8, 8, 8)), 31 * DT)  # seq 30 < 32 held: ignored
    assert inbox.duplicates == 2 and inbox.vals[29 % 16, 0] == 9
    assert inbox.alive(31 * DT + 10**8, 10**8) and not inbox.alive(31 * DT + 10**8 + 1, 10**8)
    # control traffic of the same session counts in the sequence accounting (no false losses)
    inbox.seen(rx.decode(tx.encode_ping(2, 1), A1)[0], 32 * DT)
    assert inbox.lost == 7  # seqs 0..32 and the ping's 40 seen: 33..39 missing
    # restart: a new session clears the ring
    tx2 = Codec(KEY, 2, False, {2: A2}, self_id=1, epoch=EPOCH)
    m = rx.decode(tx2.encode_sample(2, 100, vec(7, 7), vec(7, 7)), A1, now_ns=100 * DT)[0]
    inbox.put(m, 100 * DT)
    assert inbox.restarts == 1 and inbox.newest == 100 and inbox.lost == 0
    assert (inbox.ticks >= 0).sum() == 1
    # BYE: only one of the current session empties the ring and makes the peer not alive at once
    inbox.forget(session=tx.session)
    assert inbox.newest == 100 and inbox.alive(100 * DT, 10**8)
    inbox.forget(session=tx2.session)
    assert inbox.newest == -1 and not inbox.alive(100 * DT, 10**8)
    inbox.put(rx.decode(tx2.encode_sample(2, 101, vec(7, 7), vec(7, 7)), A1, now_ns=101 * DT)[0], 101 * DT)
    assert inbox.alive(101 * DT, 10**8) and inbox.restarts == 1
    realized, late = inbox.sample(101 * DT, 0.010, out)  # tick 91 of the new session is not there
    assert out[0] == 7 and realized == pytest.approx(0.0) and not late
    assert inbox.early == 1  # the rejoined peer's history does not reach back 10 ms yet


def test_ring_covers_configured_delay():
    n = ring_ticks_for(0.2, DT, margin_s=0.1)
    inbox = PeerInbox(1, 2, True, DT, n)
    assert inbox.covers(0.2 + 0.09) and not inbox.covers(0.5)
    assert inbox.vals.shape == (n, 6) and inbox.ticks.dtype == np.int64 and (inbox.ticks == -1).all()
    assert PeerInbox.for_delay(1, 3, False, DT, 0.05).ring_ticks == ring_ticks_for(0.05, DT)


# ----------------------------------------------------------------------------- start barrier, end to end

class _Agent:
    """The handshake an agent runs before t = 0 (HELLO / PING-PONG / START), on real sockets."""

    def __init__(self, aid, ids, reference=1, ep=None, addrs=None):
        self.id, self.ref = aid, reference
        self.ep = ep or UdpEndpoint(("127.0.0.1", 0))
        self.peers = [j for j in ids if j != aid]
        self.addrs = addrs
        self.codec = None
        self.clock = {j: ClockSync(16) for j in self.peers}
        self.pings = {j: {} for j in self.peers}
        self.ready_peers: set[int] = set()
        self.confirmed: dict[int, int] = {}
        self.start = None  # (epoch, local start ns)
        self.inbox = {j: PeerInbox(j, 2, False, DT, 64) for j in self.peers}

    def bind(self, addrs):
        self.addrs = addrs
        self.codec = Codec(KEY, 2, False, {j: addrs[j] for j in self.peers}, self_id=self.id)

    def ready(self):
        return all(self.clock[j].n >= 3 for j in self.peers)

    def announce(self):
        for j in self.peers:
            t1 = time.monotonic_ns()
            self.pings[j][t1] = True
            self.ep.send(self.codec.encode_ping(j, t1), self.addrs[j])
            self.ep.send(self.codec.encode_hello(j, self.ready()), self.addrs[j])
            if self.start is not None and self.id == self.ref:
                self.ep.send(self.codec.encode_start(j, self.start[0], self.start[1]), self.addrs[j])

    def handle(self, now_exp_ns=None):
        for data, addr, rns in self.ep.drain(256):
            m, why = self.codec.decode(data, addr, now_ns=now_exp_ns)
            if m is None:
                continue
            j = m.sender
            if m.kind == PING:
                self.ep.send(self.codec.encode_pong(j, m.t1, rns, time.monotonic_ns()), self.addrs[j])
            elif m.kind == PONG and self.pings[j].pop(m.t1, None):  # echo of a PING we sent: fresh session
                if self.confirmed.get(j) != m.session:
                    self.clock[j].reset()
                    self.confirmed[j] = m.session
                self.codec.confirm(j, m.session)
                self.clock[j].add(m.t1, m.t2, m.t3, rns)
            elif m.kind == HELLO and m.ready and self.confirmed.get(j) == m.session:
                self.ready_peers.add(j)
            elif m.kind == START and j == self.ref and self.confirmed.get(j) == m.session and self.start is None:
                self.codec.set_epoch(m.epoch)
                self.start = (m.epoch, self.clock[j].to_local(m.start_ns))
            elif m.kind == SAMPLE:
                self.inbox[j].put(m, rns)
            if m.kind != SAMPLE:
                self.inbox[j].seen(m, rns)


def _handshake(agents, until, timeout_s=5.0):
    t_end = time.monotonic() + timeout_s
    last = 0.0
    while time.monotonic() < t_end and not until():
        if time.monotonic() - last > 0.01:
            for a in agents:
                a.announce()
            last = time.monotonic()
        for a in agents:
            a.handle()
        for a in agents:
            if a.id == a.ref and a.start is None and a.ready() and a.ready_peers == set(a.peers):
                a.start = (wire.new_session(), time.monotonic_ns() + 200_000_000)
                a.codec.set_epoch(a.start[0])
        agents[0].ep.wait(0.002)
    return until()


def _tick(agents, k, addrs):
    """Every agent sends its tick-k sample to every peer; then all handle traffic until each has it."""
    for a in agents:
        for j in a.peers:
            a.ep.send(a.codec.encode_sample(j, k, vec(a.id, k), vec(0, 0)), addrs[j])
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end:
        for a in agents:
            a.handle(now_exp_ns=k * DT)
        if all(a.inbox[j].newest >= k for a in agents for j in a.peers):
            return
        agents[0].ep.wait(0.002)
    raise AssertionError(f"tick {k} not delivered")


def test_start_barrier_and_restart_over_loopback():
    agents = [_Agent(i, (1, 2, 3)) for i in (1, 2, 3)]
    addrs = {a.id: a.ep.address for a in agents}
    try:
        for a in agents:
            a.bind(addrs)
        assert _handshake(agents, lambda: all(a.start is not None for a in agents))
        epochs = {a.start[0] for a in agents}
        starts = [a.start[1] for a in agents]
        assert len(epochs) == 1
        # one host, one monotonic clock: every local start within the offset uncertainty of the reference's
        for a in agents[1:]:
            assert abs(a.start[1] - starts[0]) <= a.clock[1].uncertainty_ns
        # tick-0 samples before t = 0, then a few ticks
        for k in range(5):
            _tick(agents, k, addrs)
        for a in agents:
            assert all(a.inbox[j].newest == 4 and a.inbox[j].lost == 0 for j in a.peers)
        # agent 3 restarts (new process: new session, same address) and rejoins the running epoch
        old3 = agents[2]
        old_session = old3.codec.session
        new3 = _Agent(3, (1, 2, 3), ep=old3.ep)
        new3.bind(addrs)
        agents[2] = new3
        assert _handshake(agents, lambda: new3.start is not None)
        assert new3.start[0] == agents[0].start[0]
        for k in range(100, 103):
            _tick(agents, k, addrs)
        for a in agents[:2]:
            assert a.inbox[3].session == new3.codec.session and a.inbox[3].restarts == 1
            assert a.inbox[3].newest == 102
            assert a.codec.guard.current(3) == new3.codec.session
            # a datagram of the old incarnation (e.g. replayed) is now dropped
            stale = Codec(KEY, 2, False, {}, self_id=3, session=old_session, epoch=a.codec.epoch)
            stale._seq[a.id] = 10_000
            assert a.codec.decode(stale.encode_sample(a.id, 103, vec(0, 0), vec(0, 0)), addrs[3],
                                  now_ns=103 * DT)[1] == Reason.OLD_SESSION
        assert all(new3.inbox[j].newest == 102 for j in (1, 2))
    finally:
        for a in agents:
            a.ep.close()


@pytest.mark.parametrize("window", [8, 64, 100, 256])
def test_bound_guard_and_its_compiled_check_equal_the_python_guard(window):
    """A bound sender's current stream lives in arrays; the compiled check (net.fastguard) decides the
    current-session cases exactly as ReplayGuard.admit, and falls back for every other session."""
    from elsync_rt.net.fastguard import GUARD_FALLBACK, GUARD_OK, guard_admit_bound
    from elsync_rt.net.peers import session_bits
    from elsync_rt.net.wire import REASONS

    rng = np.random.default_rng(window)
    plain, bound = ReplayGuard(window=window), ReplayGuard(window=window)
    bound.bind([1, 2])
    own = {1: 5, 2: 2**64 - 3}  # each sender's session; now and then a new one (a restart, or a replay)
    hi = {5: 0, 2**64 - 3: 0}
    decided = fell_back = 0
    for i in range(6000):
        sender = int(rng.integers(1, 3))
        sess = own[sender]
        if rng.random() < 0.01:
            sess = int(rng.integers(1, 2**64 - 1, dtype=np.uint64))
            hi[sess] = int(rng.integers(0, 50))
        step = int(rng.choice([1, 1, 1, 2, -1, -3, -window, window, 3 * window, 0]))
        hi[sess] = max(0, hi[sess] + step)
        seq = max(0, hi[sess] + int(rng.integers(-window - 2, 3)) if rng.random() < 0.3 else hi[sess])
        promote = rng.random() < 0.5
        want = plain.admit(sender, sess, seq, promote)
        r = 0 if sender == 1 else 1
        code = guard_admit_bound(bound.bound, bound.bound_mask, r, session_bits(sess), seq, window)
        if code == GUARD_FALLBACK:
            got = bound.admit(sender, sess, seq, promote)
            fell_back += 1
            assert bound.current(sender) != sess or want is not None or got is None
        else:
            got = None if code == GUARD_OK else REASONS[code - 1]
            decided += 1
            assert plain.current(sender) == sess  # only the current session is decided there
        assert got == want, (i, sender, sess, seq)
        if plain.current(sender) is not None:
            own[sender] = plain.current(sender)
        assert bound.current(sender) == plain.current(sender)
        st_p = plain._senders[sender].current
        st_b = bound._senders[sender].current if sender in bound._senders else None
        if st_p is not None:
            assert (st_b.session, st_b.hi, st_b.mask) == (st_p.session, st_p.hi, st_p.mask)
    assert decided > 1000 and fell_back > 20
