"""Wire format: one authenticated msgpack datagram per message, and a decoder that never raises.

Every datagram is ONE msgpack array whose last element is the tag::

    [version, kind, sender, dest, session, seq, *payload, tag]

    version  int     VERSION
    kind     int     SAMPLE | HELLO | PING | PONG | START | BYE
    sender   int     agent id of the sender
    dest     int     agent id the datagram is meant for (a datagram replayed to another agent is dropped)
    session  uint64  random per process run, != 0 (a restarted peer has a new one)
    seq      int     per (session, dest), +1 per datagram of any kind, from 0
    tag      bin 16  HMAC-SHA256(key, every byte before the 16 tag bytes)[:16]
                     (so it covers the array header and the bin header ``c4 10`` too)

Payloads::

    SAMPLE  epoch, t_ns, e, ef[, rf]   epoch: the run's start epoch (START), t_ns = tick * dt_ns (sender's
                                       experiment time on the nominal grid); e, ef, rf: bin, ``dim``
                                       little-endian float64 each (rf present iff the law has it)
    HELLO   ready, tick                ready: bool; tick: the sender's current tick, -1 when not running
    PING    t1                         t1: pinger's local clock (ns) at send
    PONG    t1, t2, t3                 t1 echoed; t2/t3: responder's clock at receipt of PING / at send
    START   epoch, start_ns            epoch: random uint64 of the run; start_ns: t = 0 on the SENDER's clock
    BYE                                the sender is leaving

``Codec.decode`` checks, cheapest first, and drops with one of the ``Reason``
strings; nothing it drops reaches the caller, and the tag is verified before
the body is parsed (only the classification of an already rejected datagram
looks inside unauthenticated bytes). Sequence state lives in ``ReplayGuard``.
"""
from __future__ import annotations

import collections
import hmac
import math
import os
import struct
import sys
from typing import NamedTuple

import msgpack
import numpy as np

from .auth import TAG_LEN, Hmac

# The constants here (kinds, REASONS, CUR_*) are compiled into numba kernels (net.fastwire, net.fastguard):
# this comment names numba so that jit.py's cache digest covers this file and an edit recompiles them.

VERSION = 1
SAMPLE, HELLO, PING, PONG, START, BYE = 1, 2, 3, 4, 5, 6
KIND_NAMES = {SAMPLE: "sample", HELLO: "hello", PING: "ping", PONG: "pong", START: "start", BYE: "bye"}
HEADER_FIELDS = 6  # version, kind, sender, dest, session, seq
_PAYLOAD = {HELLO: 2, PING: 1, PONG: 3, START: 2, BYE: 0}  # SAMPLE: 4 or 5 (rf)
_TRAILER = b"\xc4" + bytes([TAG_LEN])  # msgpack bin8 header of the tag
_TAIL = TAG_LEN + len(_TRAILER)
MIN_LEN = 7 + _TAIL  # fixarray + 6 one-byte header fields, then the tag
_PLACEHOLDER = bytes(TAG_LEN)
U64 = (1 << 64) - 1
I64 = (1 << 63) - 1
MAX_ID = (1 << 31) - 1
_LITTLE = sys.byteorder == "little"


class Reason:
    """Why a datagram was dropped (the string goes into counters and the event log)."""
    NOT_BYTES = "not bytes"
    EMPTY = "empty"
    OVERSIZED = "oversized"
    TRUNCATED = "truncated"
    TRAILING = "trailing bytes"
    NOT_MSGPACK = "not msgpack"
    BAD_STRUCTURE = "bad structure"
    BAD_TYPE = "bad type"
    OUT_OF_RANGE = "out of range"
    WRONG_VERSION = "wrong version"
    UNKNOWN_KIND = "unknown kind"
    BAD_TAG = "bad tag"
    OWN_ID = "own sender id"
    UNKNOWN_SENDER = "unknown sender"
    WRONG_DEST = "wrong destination"
    ADDR_MISMATCH = "sender address mismatch"
    WRONG_DIM = "wrong dimension"
    NON_FINITE = "non-finite value"
    ABSURD = "absurd magnitude"
    OFF_GRID = "time off grid"
    NO_EPOCH = "no run epoch"
    WRONG_EPOCH = "wrong run epoch"
    TIME_WINDOW = "sender time outside window"
    STALE_SEQ = "stale seq"
    REPLAYED_SEQ = "replayed seq"
    OLD_SESSION = "old session"


REASONS = tuple(v for k, v in vars(Reason).items() if not k.startswith("_"))


# ----------------------------------------------------------------------------- decoded messages

class Sample(NamedTuple):
    """A peer's filter outputs at one sender tick. ``vals`` = ``[e, ef(, rf)]`` (read-only float64)."""
    sender: int
    session: int
    seq: int
    epoch: int
    t_ns: int
    tick: int
    vals: np.ndarray
    dim: int

    kind = SAMPLE

    @property
    def e(self) -> np.ndarray:
        return self.vals[:self.dim]

    @property
    def ef(self) -> np.ndarray:
        return self.vals[self.dim:2 * self.dim]

    @property
    def rf(self) -> np.ndarray | None:
        return self.vals[2 * self.dim:] if self.vals.shape[0] > 2 * self.dim else None


class Hello(NamedTuple):
    sender: int
    session: int
    seq: int
    ready: bool
    tick: int  # -1: not running
    kind = HELLO


class Ping(NamedTuple):
    sender: int
    session: int
    seq: int
    t1: int
    kind = PING


class Pong(NamedTuple):
    sender: int
    session: int
    seq: int
    t1: int
    t2: int
    t3: int
    kind = PONG


class Start(NamedTuple):
    sender: int
    session: int
    seq: int
    epoch: int
    start_ns: int  # t = 0 on the sender's clock
    kind = START


class Bye(NamedTuple):
    sender: int
    session: int
    seq: int
    kind = BYE


def new_session() -> int:
    """A random non-zero 64-bit id (session ids and run epochs)."""
    while True:
        s = int.from_bytes(os.urandom(8), "little")
        if s:
            return s


# ----------------------------------------------------------------------------- replay guard

class _Stream:
    """Sequence numbers seen of one (sender, session): highest ``hi`` and a bitmask of the last ``window``."""
    __slots__ = ("session", "hi", "mask")

    def __init__(self, session: int):
        self.session = session
        self.hi = -1
        self.mask = 0


#: ``ReplayGuard.bound`` columns of a bound sender's current session (int64): present, session bits, highest seq
CUR_PRESENT, CUR_SESSION, CUR_HI = 0, 1, 2
_W64 = (1 << 64) - 1


class _BoundStream:
    """A bound sender's current stream: its state is row ``row`` of the guard's arrays (``ReplayGuard.bind``),
    which compiled code (``runtime.tick``) reads and advances too."""
    __slots__ = ("cur", "words")

    def __init__(self, cur, words):
        self.cur, self.words = cur, words

    @property
    def session(self) -> int:
        return int(self.cur[CUR_SESSION]) & U64

    @property
    def hi(self) -> int:
        return int(self.cur[CUR_HI])

    @hi.setter
    def hi(self, v: int) -> None:
        self.cur[CUR_HI] = v

    @property
    def mask(self) -> int:
        m = 0
        for i in range(self.words.shape[0] - 1, -1, -1):
            m = (m << 64) | int(self.words[i])
        return m

    @mask.setter
    def mask(self, m: int) -> None:
        for i in range(self.words.shape[0]):
            self.words[i] = (m >> (64 * i)) & _W64

    def load(self, s: _Stream) -> "_BoundStream":
        b = s.session
        self.cur[CUR_SESSION] = b - (1 << 64) if b >= 1 << 63 else b
        self.cur[CUR_PRESENT] = 1
        self.hi = s.hi
        self.mask = s.mask
        return self


class _SenderState:
    __slots__ = ("current", "candidates", "retired", "retired_order")

    def __init__(self):
        self.current: _Stream | None = None
        self.candidates: collections.OrderedDict[int, _Stream] = collections.OrderedDict()
        self.retired: set[int] = set()
        self.retired_order: collections.deque[int] = collections.deque()


class ReplayGuard:
    """Per-sender sequence state: drops repeated and stale sequence numbers and superseded sessions.

    Each sender has at most one *current* session. A datagram of the current
    session is accepted if its ``seq`` is new and within ``window`` of the
    highest seen (reordering inside the window is fine). A datagram of a
    new session is a restart only when it proves freshness, i.e. ``admit(...,
    promote=True)`` (the codec sets it for a sample of the current run epoch
    with a plausible sender time) or ``confirm(sender, session)`` (the agent
    calls it when that session answered one of its own PINGs): the old
    session is then retired and all its datagrams are dropped as
    ``old session``. Until then the new session is a *candidate*: its
    datagrams (e.g. HELLO, PING from a restarting peer) get their own
    sequence check and are delivered, but do not displace the current
    session, so a replayed HELLO of some earlier run cannot cut off a live
    peer. ``admit`` changes state only when it accepts.
    """

    def __init__(self, window: int = 256, max_candidates: int = 4, retired_memory: int = 64):
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self._full = (1 << window) - 1
        self.max_candidates = max_candidates
        self.retired_memory = retired_memory
        self._senders: dict[int, _SenderState] = {}
        self.restarts = 0  # promotions that retired an earlier session
        self._bound: dict[int, _BoundStream] = {}
        self.bound_ids = np.zeros(0, dtype=np.int64)
        self.bound = np.zeros((0, 3), dtype=np.int64)
        self.bound_mask = np.zeros((0, (window + 63) // 64), dtype=np.uint64)

    def bind(self, senders) -> None:
        """Keep the current session of each of ``senders`` in arrays shared with compiled code: row ``r`` of
        ``bound`` (``CUR_*`` columns) and ``bound_mask`` (the seen-mask, 64 bits per word, bit d = seq
        hi - d) is ``bound_ids[r]``. Call before any datagram is admitted."""
        if self._senders:
            raise RuntimeError("bind before the first admit")
        ids = [int(x) for x in senders]
        self.bound_ids = np.array(ids, dtype=np.int64)
        self.bound = np.zeros((len(ids), 3), dtype=np.int64)
        self.bound_mask = np.zeros((len(ids), (self.window + 63) // 64), dtype=np.uint64)
        self._bound = {j: _BoundStream(self.bound[r], self.bound_mask[r]) for r, j in enumerate(ids)}

    def current(self, sender: int) -> int | None:
        st = self._senders.get(sender)
        return st.current.session if st is not None and st.current is not None else None

    def _seq_check(self, s: _Stream, seq: int) -> str | None:
        if seq > s.hi:
            return None
        d = s.hi - seq
        if d >= self.window:
            return Reason.STALE_SEQ
        if (s.mask >> d) & 1:
            return Reason.REPLAYED_SEQ
        return None

    def _mark(self, s: _Stream, seq: int) -> None:
        if seq > s.hi:
            shift = seq - s.hi
            s.mask = ((s.mask << shift) | 1) & self._full if shift < self.window else 1
            s.hi = seq
        else:
            s.mask |= 1 << (s.hi - seq)

    def _retire(self, st: _SenderState, session: int) -> None:
        if session in st.retired:
            return
        st.retired.add(session)
        st.retired_order.append(session)
        while len(st.retired_order) > self.retired_memory:
            st.retired.discard(st.retired_order.popleft())

    def _promote(self, sender: int, st: _SenderState, stream: _Stream) -> None:
        if st.current is not None:
            self._retire(st, st.current.session)
            self.restarts += 1
        for sess in st.candidates:
            if sess != stream.session:
                self._retire(st, sess)
        st.candidates.clear()
        bound = self._bound.get(sender)
        st.current = stream if bound is None else bound.load(stream)

    def admit(self, sender: int, session: int, seq: int, promote: bool = False) -> str | None:
        """None if accepted (state updated), else the reason."""
        st = self._senders.get(sender)
        if st is None:
            st = self._senders[sender] = _SenderState()
        cur = st.current
        if cur is not None and cur.session == session:
            if seq > cur.hi:  # the common case, inline
                shift = seq - cur.hi
                cur.mask = ((cur.mask << shift) | 1) & self._full if shift < self.window else 1
                cur.hi = seq
                return None
            why = self._seq_check(cur, seq)
            if why is None:
                self._mark(cur, seq)
            return why
        if session in st.retired:
            return Reason.OLD_SESSION
        cand = st.candidates.get(session)
        if cand is not None:
            why = self._seq_check(cand, seq)
            if why is not None:
                return why
        else:
            cand = _Stream(session)
        self._mark(cand, seq)
        if promote:
            self._promote(sender, st, cand)
        else:
            st.candidates[session] = cand
            st.candidates.move_to_end(session)
            while len(st.candidates) > self.max_candidates:
                st.candidates.popitem(last=False)  # forgotten, not retired: it may come back as a candidate
        return None

    def confirm(self, sender: int, session: int) -> bool:
        """Make ``session`` the sender's current one (it proved freshness). False if it is retired."""
        st = self._senders.get(sender)
        if st is None:
            st = self._senders[sender] = _SenderState()
        if st.current is not None and st.current.session == session:
            return True
        if session in st.retired:
            return False
        self._promote(sender, st, st.candidates.get(session) or _Stream(session))
        return True


# ----------------------------------------------------------------------------- codec

def _classify(data) -> str:
    """Why bytes without a well-placed tag trailer are not a datagram (rejection path only)."""
    try:
        obj = msgpack.unpackb(data, use_list=False, raw=False)
    except msgpack.ExtraData:
        return Reason.TRAILING
    except (msgpack.FormatError, msgpack.StackError):
        return Reason.NOT_MSGPACK
    except ValueError:  # incomplete input, or a declared length beyond the data
        return Reason.TRUNCATED
    except Exception:  # e.g. unhashable map keys, bad UTF-8
        return Reason.NOT_MSGPACK
    if isinstance(obj, tuple) and len(obj) > HEADER_FIELDS and isinstance(obj[-1], bytes) \
            and len(obj[-1]) < TAG_LEN:
        return Reason.TRUNCATED
    return Reason.BAD_STRUCTURE


_unpackb = msgpack.unpackb
_compare = hmac.compare_digest
_frombuffer = np.frombuffer
_new_tuple = tuple.__new__
_F8 = np.dtype("<f8")


def _is_int(x) -> bool:
    return type(x) is int


class Codec:
    """Encoder and validating decoder of one agent's datagrams.

    key       deployment key (b"": no key, loopback only, see ``auth.require_key_for``)
    dim       m, the length of e, ef (and rf)
    has_rf    whether samples carry rf
    senders   ids allowed to send to us: a dict ``id -> (ip, port)`` (then the source address is checked
              too, unless ``check_addr=False``) or any iterable of ids
    self_id   our agent id (a datagram claiming it is dropped, one for another dest too)
    session   our session id (random when None); ``epoch``: the run's epoch once known (``set_epoch``)
    dt_ns     nominal tick; a sample's t_ns must be a multiple
    max_abs   bound on |value| of e, ef, rf; ``past_ns``/``future_ns``: the window of a sample's t_ns
              around the receiver's experiment time ``now_ns`` (``max(now_ns, 0)``, so tick-0 samples
              exchanged before the start pass)
    """

    def __init__(self, key: bytes, dim: int, has_rf: bool, senders, *, self_id: int,
                 session: int | None = None, epoch: int | None = None, dt_ns: int = 1_000_000,
                 max_datagram: int = 512, max_abs: float = 1e6, past_ns: int = 2_000_000_000,
                 future_ns: int = 100_000_000, check_addr: bool = True, replay_window: int = 256):
        if dim < 1 or dt_ns < 1:
            raise ValueError("dim and dt_ns must be positive")
        self.mac = Hmac(key)
        self.dim = int(dim)
        self.has_rf = bool(has_rf)
        self.width = (3 if has_rf else 2) * self.dim
        self.self_id = int(self_id)
        self.session = new_session() if session is None else int(session)
        if not 0 < self.session <= U64:
            raise ValueError("session must be a non-zero uint64")
        self.epoch = epoch
        self.dt_ns = int(dt_ns)
        self.max_datagram = int(max_datagram)
        self.max_abs = float(max_abs)
        self.past_ns = int(past_ns)
        self.future_ns = int(future_ns)
        if isinstance(senders, dict):
            self.addresses = {int(k): (str(v[0]), int(v[1])) for k, v in senders.items()}
            self.check_addr = check_addr
        else:
            self.addresses = {int(k): None for k in senders}
            self.check_addr = False
        self.guard = ReplayGuard(replay_window)
        self._seq: dict[int, int] = {}
        self._seq_slot: dict[int, int] = {}
        self._seq_arr = np.zeros(0, dtype=np.int64)
        self._nbytes = 8 * self.dim
        self._vals = struct.Struct(f"<{self.width}d")
        self._sample_len = HEADER_FIELDS + (5 if has_rf else 4) + 1
        self._pack = msgpack.Packer(autoreset=True, use_bin_type=True).pack
        self.accepted = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self._reported: collections.Counter[str] = collections.Counter()
        needed = self.sample_size()
        if needed > self.max_datagram:
            raise ValueError(f"max_datagram {self.max_datagram} < sample size {needed}")

    # -- setup
    def set_epoch(self, epoch: int | None) -> None:
        self.epoch = epoch

    def confirm(self, sender: int, session: int) -> bool:
        """Promote a peer's session that proved freshness (answered our PING): see ``ReplayGuard``."""
        return self.guard.confirm(sender, session)

    def is_current(self, msg) -> bool:
        """Whether ``msg`` comes from its sender's current (proven fresh) session; honour state-changing
        control messages (HELLO ready, START, BYE) only then, or after ``confirm``."""
        return self.guard.current(msg.sender) == msg.session

    def sample_size(self) -> int:
        """Upper bound of an encoded sample's length in bytes."""
        return 1 + 1 + 1 + 5 + 5 + 9 + 9 + 9 + 9 + (3 if self.has_rf else 2) * (2 + self._nbytes) + _TAIL

    # -- encoding
    def bind_seq(self, dests) -> np.ndarray:
        """Keep the next seq of each of ``dests`` in an int64 array (returned; slot ``i`` is ``dests[i]``) that
        compiled encoding advances too (``runtime.tick``). Call before the first datagram to them."""
        dests = [int(d) for d in dests]
        self._seq_arr = np.array([self._seq.get(d, 0) for d in dests], dtype=np.int64)
        self._seq_slot = {d: i for i, d in enumerate(dests)}
        return self._seq_arr

    def _next_seq(self, dest: int) -> int:
        i = self._seq_slot.get(dest)
        if i is not None:
            s = int(self._seq_arr[i])
            self._seq_arr[i] = s + 1
            return s
        s = self._seq.get(dest, 0)
        self._seq[dest] = s + 1
        return s

    def _seal(self, fields: list) -> bytes:
        """msgpack of ``fields + [tag placeholder]``, the placeholder replaced by the tag."""
        fields.append(_PLACEHOLDER)
        body = self._pack(fields)[:-TAG_LEN]
        return body + self.mac.tag(body)

    def encode_sample(self, dest: int, tick: int, e: np.ndarray, ef: np.ndarray, rf: np.ndarray | None = None,
                      ) -> bytes:
        """The datagram of our tick ``tick`` for ``dest``; arrays are float64 of length dim."""
        if _LITTLE:
            eb, efb = e.tobytes(), ef.tobytes()
        else:
            eb, efb = e.astype("<f8").tobytes(), ef.astype("<f8").tobytes()
        seq = self._next_seq(dest)
        if self.has_rf:
            rfb = rf.tobytes() if _LITTLE else rf.astype("<f8").tobytes()
            fields = [VERSION, SAMPLE, self.self_id, dest, self.session, seq, self.epoch or 0,
                      int(tick) * self.dt_ns, eb, efb, rfb, _PLACEHOLDER]
        else:
            fields = [VERSION, SAMPLE, self.self_id, dest, self.session, seq, self.epoch or 0,
                      int(tick) * self.dt_ns, eb, efb, _PLACEHOLDER]
        body = self._pack(fields)[:-TAG_LEN]
        return body + self.mac.tag(body)

    def encode_hello(self, dest: int, ready: bool, tick: int = -1) -> bytes:
        return self._seal([VERSION, HELLO, self.self_id, dest, self.session, self._next_seq(dest),
                           bool(ready), int(tick)])

    def encode_ping(self, dest: int, t1_ns: int) -> bytes:
        return self._seal([VERSION, PING, self.self_id, dest, self.session, self._next_seq(dest), int(t1_ns)])

    def encode_pong(self, dest: int, t1_ns: int, t2_ns: int, t3_ns: int) -> bytes:
        return self._seal([VERSION, PONG, self.self_id, dest, self.session, self._next_seq(dest),
                           int(t1_ns), int(t2_ns), int(t3_ns)])

    def encode_start(self, dest: int, epoch: int, start_ns: int) -> bytes:
        return self._seal([VERSION, START, self.self_id, dest, self.session, self._next_seq(dest),
                           int(epoch), int(start_ns)])

    def encode_bye(self, dest: int) -> bytes:
        return self._seal([VERSION, BYE, self.self_id, dest, self.session, self._next_seq(dest)])

    # -- decoding
    def _drop(self, reason: str):
        self.rejected[reason] += 1
        return None, reason

    def take_rejects(self) -> dict[str, int]:
        """Counts of drops by reason since the last call (for rate-limited event logging)."""
        out = {}
        for k, v in self.rejected.items():
            d = v - self._reported[k]
            if d:
                out[k] = d
                self._reported[k] = v
        return out

    def decode(self, data, src_addr=None, now_ns: int | None = None):
        """``(message, None)`` or ``(None, reason)``; never raises.

        ``src_addr``: the ``(ip, port)`` it came from (checked against ``senders`` when that is a dict).
        ``now_ns``: the receiver's experiment time (offset-corrected, ns since the common start; negative
        before it). When given, a sample's t_ns must lie in ``[now - past_ns, now + future_ns]``
        (``now`` clamped at 0). Always pass it in the loop: a sample of a new session of a sender is
        taken as that sender's restart only after these checks (see ReplayGuard).
        """
        try:
            if not isinstance(data, (bytes, bytearray, memoryview)):
                return self._drop(Reason.NOT_BYTES)
            n = len(data)
            if n == 0:
                return self._drop(Reason.EMPTY)
            if n > self.max_datagram:
                return self._drop(Reason.OVERSIZED)
            if n < MIN_LEN or data[n - _TAIL:n - TAG_LEN] != _TRAILER or not 0x90 <= data[0] <= 0x9F:
                return self._drop(_classify(data))
            if data[1] != VERSION:
                return self._drop(Reason.WRONG_VERSION if data[1] <= 0x7F else Reason.BAD_STRUCTURE)
            if not _compare(self.mac.tag(data[:n - TAG_LEN]), data[n - TAG_LEN:]):
                return self._drop(Reason.BAD_TAG)
            # authenticated from here on: parse and check the content
            try:
                obj = _unpackb(data, use_list=False, raw=False)
            except msgpack.ExtraData:
                return self._drop(Reason.TRAILING)
            except Exception:
                return self._drop(Reason.NOT_MSGPACK)
            if type(obj) is not tuple or len(obj) <= HEADER_FIELDS:
                return self._drop(Reason.BAD_STRUCTURE)
            _, kind, sender, dest, session, seq = obj[:HEADER_FIELDS]
            if type(kind) is not int:
                return self._drop(Reason.BAD_TYPE)
            if kind == SAMPLE:
                if len(obj) != self._sample_len:
                    return self._drop(Reason.WRONG_DIM if len(obj) in (HEADER_FIELDS + 5, HEADER_FIELDS + 6)
                                      else Reason.BAD_STRUCTURE)
            elif kind in _PAYLOAD:
                if len(obj) != HEADER_FIELDS + _PAYLOAD[kind] + 1:
                    return self._drop(Reason.BAD_STRUCTURE)
            else:
                return self._drop(Reason.UNKNOWN_KIND)
            if type(sender) is not int or type(dest) is not int or type(session) is not int \
                    or type(seq) is not int:
                return self._drop(Reason.BAD_TYPE)
            if sender == self.self_id:
                return self._drop(Reason.OWN_ID)
            if sender not in self.addresses:
                return self._drop(Reason.UNKNOWN_SENDER)
            if dest != self.self_id:
                return self._drop(Reason.WRONG_DEST)
            if self.check_addr and src_addr != self.addresses[sender]:
                return self._drop(Reason.ADDR_MISMATCH)
            if not (0 < session <= U64 and 0 <= seq <= I64):
                return self._drop(Reason.OUT_OF_RANGE)
            if kind != SAMPLE:
                return self._decode_control(obj, kind, sender, session, seq)
            # sample
            epoch, t_ns = obj[6], obj[7]
            if type(epoch) is not int or type(t_ns) is not int:
                return self._drop(Reason.BAD_TYPE)
            nb = self._nbytes
            blobs = obj[8:-1]
            for b in blobs:
                if type(b) is not bytes:
                    return self._drop(Reason.BAD_TYPE)
                if len(b) != nb:
                    return self._drop(Reason.WRONG_DIM)
            blob = b"".join(blobs)
            bound = self.max_abs
            for x in self._vals.unpack(blob):
                if not -bound <= x <= bound:  # also false for NaN
                    return self._drop(Reason.ABSURD if math.isfinite(x) else Reason.NON_FINITE)
            if not 0 <= t_ns <= I64:
                return self._drop(Reason.OUT_OF_RANGE)
            tick, rem = divmod(t_ns, self.dt_ns)
            if rem:
                return self._drop(Reason.OFF_GRID)
            if epoch != self.epoch:
                return self._drop(Reason.NO_EPOCH if self.epoch is None else Reason.WRONG_EPOCH)
            if now_ns is not None:
                ref = now_ns if now_ns > 0 else 0
                if not ref - self.past_ns <= t_ns <= ref + self.future_ns:
                    return self._drop(Reason.TIME_WINDOW)
            why = self.guard.admit(sender, session, seq, True)
            if why is not None:
                return self._drop(why)
            self.accepted += 1
            return _new_tuple(Sample, (sender, session, seq, epoch, t_ns, tick, _frombuffer(blob, _F8),
                                       self.dim)), None
        except Exception:  # pragma: no cover - a bug here must still not reach the loop
            return self._drop(Reason.BAD_STRUCTURE)

    def _decode_control(self, obj, kind, sender, session, seq):
        p = obj[HEADER_FIELDS:-1]
        if kind == HELLO:
            ready, tick = p
            if type(ready) is not bool or not _is_int(tick):
                return self._drop(Reason.BAD_TYPE)
            if not -1 <= tick <= I64:
                return self._drop(Reason.OUT_OF_RANGE)
            msg = Hello(sender, session, seq, ready, tick)
        elif kind == PING:
            (t1,) = p
            if not _is_int(t1):
                return self._drop(Reason.BAD_TYPE)
            if not -I64 <= t1 <= I64:
                return self._drop(Reason.OUT_OF_RANGE)
            msg = Ping(sender, session, seq, t1)
        elif kind == PONG:
            if not all(_is_int(x) for x in p):
                return self._drop(Reason.BAD_TYPE)
            if not all(-I64 <= x <= I64 for x in p):
                return self._drop(Reason.OUT_OF_RANGE)
            msg = Pong(sender, session, seq, *p)
        elif kind == START:
            epoch, start_ns = p
            if not (_is_int(epoch) and _is_int(start_ns)):
                return self._drop(Reason.BAD_TYPE)
            if not (0 < epoch <= U64 and -I64 <= start_ns <= I64):
                return self._drop(Reason.OUT_OF_RANGE)
            msg = Start(sender, session, seq, epoch, start_ns)
        else:
            msg = Bye(sender, session, seq)
        why = self.guard.admit(sender, session, seq, promote=False)
        if why is not None:
            return self._drop(why)
        self.accepted += 1
        return msg, None
