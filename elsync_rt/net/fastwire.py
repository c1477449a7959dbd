"""Compiled encode / decode of SAMPLE datagrams: the wire format of ``wire.py`` without Python objects.

The live agent's 1 kHz tick runs in numba; this module gives it the sample
datagrams (the only per-tick traffic) as allocation-free kernels
(``jit.kernel``) that are bit-identical to ``wire.Codec``:

    mac = mac_state(key)                              # once: the key's precomputed HMAC material
    tag_into(mac, data, n, out)                       # out[:16] = HMAC-SHA256(key, data[:n])[:16]
    n = encode_sample_into(mac, buf, self_id, dest, session, seq, epoch, t_ns, vals, dim, n_blobs)
                                                      # the length, -1 if buf / vals are too short
    code = decode_sample(mac, data, n, self_id, senders, sender_addr, check_addr, src_index,
                         dim, n_blobs, max_datagram, dt_ns, max_abs, past_ns, future_ns,
                         has_epoch, epoch, has_now, now_ns, hdr_out, vals_out)

Integers that are uint64 on the wire (``session``, ``epoch``) are passed and
returned as the int64 with the same 64 bits (``as_i64`` / ``as_u64``): numba
turns mixed int64 / uint64 arithmetic into float64, so the kernels never see
a uint64. ``encode_sample_into`` writes what ``Codec.encode_sample`` writes
(msgpack's smallest encoding of every int: the Packer's choice), so a
receiver cannot tell the two apart; pass ``epoch = codec.epoch or 0`` as the
codec does.

``decode_sample`` returns

    FAST_OK (0)      an authenticated, well-formed sample that passes every check of ``Codec.decode``
                     except the ReplayGuard: ``hdr_out[:6]`` = sender, session (int64 bits), seq,
                     epoch (int64 bits), t_ns, tick; ``vals_out[:n_blobs * dim]`` = e, ef(, rf).
                     The caller still runs ``codec.guard.admit(sender, session, seq, True)``.
    FALLBACK (-1)    not decided here (another kind, a layout outside the grammar below, a length
                     or trailer that sends Codec.decode to ``_classify``): run ``Codec.decode`` on it
    1 + REASONS.index(reason)   dropped, with exactly the reason ``Codec.decode`` gives those bytes

It repeats Codec.decode's checks in Codec.decode's order: length, trailer
and array header (else FALLBACK), version byte, the tag (so a flood of
well-formed datagrams with wrong tags is decided here, at the price of one
tag), then the body. The body is parsed by a strict grammar: a fixarray of
9..15 elements each of which is an int (any of msgpack's ten encodings,
canonical or not: they decode to the same Python int) or a bin (8, 16, 32),
ending exactly at the tag's bin header. Only then is the datagram known to
be exactly the tuple ``msgpack.unpackb`` would give Codec.decode, and every
later verdict (BAD_TYPE for a bin where an int belongs, WRONG_DIM, ...) is
the same as Codec's. nil, bool and float elements are parsed too (they are
always the wrong type: BAD_TYPE where Codec says so). Anything else in the
body (str: msgpack rejects bad UTF-8 as NOT_MSGPACK; array, map, ext, a
length running into the tag) is FALLBACK: Codec.decode decides it. The
kind must be SAMPLE (an int 2..6 is FALLBACK, any other int UNKNOWN_KIND,
as Codec says). A fixarray of fewer than 9 elements is FALLBACK too.

Senders: ``senders`` is an int64 array of the allowed sender ids;
``sender_addr[i]`` the *address id* of sender ``i``: the index of the first
sender whose configured ``(ip, port)`` equals sender ``i``'s (-1 without
addresses). The caller maps a datagram's source address with ONE dict
lookup, ``src_index = addr_index.get(src_addr, -1)`` (``sender_tables``
builds both from a Codec), and the address check is
``sender_addr[i] == src_index`` -- exactly Codec's ``src_addr ==
addresses[sender]``, also when two senders share an address. ``check_addr``:
whether addresses are checked (Codec.check_addr). ``has_epoch`` False: the
receiver has no run epoch yet (Codec.epoch is None -> NO_EPOCH); ``has_now``
False: no time window (``now_ns=None``).

The tag
-------
HMAC-SHA256 with the key's pads absorbed once (RFC 2104, as ``auth.Hmac``):
a tag of a 59..71-byte body (a 2-dim sample without rf) is three SHA-256
compressions. Two implementations were measured (``tools/bench/bench_fastwire.py``,
best-of ns per tag inside a compiled loop of 10**5, on this 2-vCPU Xeon VM
with the SHA extensions; the VM's speed varied up to 2x between runs):

    libcrypto (OpenSSL 3.0 SHA256_Update / SHA256_Final on copied contexts)    190-320 ns
    SHA-256 compression written here in numba (from the same midstates)      1100-2200 ns
    (for scale: auth.Hmac.tag from Python, hashlib's C path                    900-1900 ns)

Driving SHA256_Transform with this module's own padding instead of
Update / Final measured the same within the noise (264-322 vs 275-319 ns),
so the documented calls stay. The numba compression cannot catch up: even
a perfect software SHA-256 costs several times the CPU's SHA instructions,
so ``tag_into`` calls the system's libcrypto (the one hashlib uses; its
SHA-256 uses the CPU's SHA instructions when present). The functions are
declared as ``numba.types.ExternalFunction``: the compiled code refers to them by
symbol name, resolved when the code is linked, so numba's on-disk cache
(``cache=True``) works in a fresh process -- provided the library is loaded
into LLVM's symbol table first, which importing this module does
(``llvmlite.binding.load_library_permanently``). Import this module before
calling, or loading from the cache, any kernel that calls these. Without a
libcrypto that exports SHA256_Update (OpenSSL 1.1 and 3.x do; it is
deprecated, not removed, in 3.x) the import fails with ``ImportError``
naming what was tried: a silent fallback would let one machine's cached
kernel refer to symbols another lacks. The numba implementation stays here
(``tag_into_numba``, ``mac_state_numba``) for that measurement and as the
reference the tests check.

``mac`` holds scratch space (the working SHA-256 context and digest): the
kernels write into it, so one ``mac`` must not be used by two threads at
once (make one per thread).

Measured per call (same VM, 2-dim sample without rf, session and epoch >= 2**63: 87 bytes; compiled
loops of 10**5; Python per call):

    encode_sample_into   215-550 ns      Codec.encode_sample   2.0-4.7 us
    decode_sample, valid 280-700 ns      Codec.decode          4.2-6.9 us (with the ReplayGuard)
    decode_sample, bad   210-370 ns      Codec.decode          1.8-4.4 us
    tag                                                        (most of both: 190-320 ns)

For the integrator: pass flags as bool and ints as int (int64), data as a
writable C-contiguous uint8 array (a read-only one compiles a second
specialization); keep ``hdr_out`` (int64, 6) and ``vals_out`` (float64,
n_blobs * dim) allocated once. A kernel that calls these and lives outside
the ``elsync_rt`` tree (e.g. tools/) must not be ``cache=True``: the
package's cache locator (``jit.py``) would not notice edits of this file.

Reason codes and layout constants are compiled into the kernels. An edit
of them in ``wire.py`` or ``auth.py`` (which hold no compiled code) still
reaches the cache: the package's cache locator stamps this file's kernels
with the module-level assignments of the modules it imports (``jit.py``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import sys

import numba
import numpy as np
from numba import njit, types

from ..jit import kernel
from .auth import TAG_LEN
from .wire import HEADER_FIELDS, MIN_LEN, REASONS, SAMPLE, VERSION, Codec, Reason

if sys.byteorder != "little":  # pragma: no cover - the float blobs and libcrypto's context words
    raise ImportError("elsync_rt.net.fastwire assumes a little-endian machine")

FAST_OK = 0
FALLBACK = -1
_BLOCK = 64  # SHA-256 block bytes
_TAIL = TAG_LEN + 2  # bin8 header c4 10 + the tag
_U64 = (1 << 64) - 1


def reason_code(reason: str) -> int:
    """The positive return code of a rejection (``1 + REASONS.index(reason)``)."""
    return 1 + REASONS.index(reason)


def reason_of(code: int) -> str | None:
    """The Reason string of a positive code; None for FAST_OK and FALLBACK."""
    return REASONS[code - 1] if code > 0 else None


# Reason codes as module globals: numba compiles them in as constants.
_EMPTY = reason_code(Reason.EMPTY)
_OVERSIZED = reason_code(Reason.OVERSIZED)
_BAD_STRUCTURE = reason_code(Reason.BAD_STRUCTURE)
_BAD_TYPE = reason_code(Reason.BAD_TYPE)
_OUT_OF_RANGE = reason_code(Reason.OUT_OF_RANGE)
_WRONG_VERSION = reason_code(Reason.WRONG_VERSION)
_UNKNOWN_KIND = reason_code(Reason.UNKNOWN_KIND)
_BAD_TAG = reason_code(Reason.BAD_TAG)
_OWN_ID = reason_code(Reason.OWN_ID)
_UNKNOWN_SENDER = reason_code(Reason.UNKNOWN_SENDER)
_WRONG_DEST = reason_code(Reason.WRONG_DEST)
_ADDR_MISMATCH = reason_code(Reason.ADDR_MISMATCH)
_WRONG_DIM = reason_code(Reason.WRONG_DIM)
_NON_FINITE = reason_code(Reason.NON_FINITE)
_ABSURD = reason_code(Reason.ABSURD)
_OFF_GRID = reason_code(Reason.OFF_GRID)
_NO_EPOCH = reason_code(Reason.NO_EPOCH)
_WRONG_EPOCH = reason_code(Reason.WRONG_EPOCH)
_TIME_WINDOW = reason_code(Reason.TIME_WINDOW)
_N_CONTROL_KINDS = 6  # kinds 2..6 are control messages (HELLO .. BYE): Codec.decode's business
_TAG_LEN = TAG_LEN
_MIN_LEN = MIN_LEN
_VERSION = VERSION
_SAMPLE = SAMPLE
_HEADER_FIELDS = HEADER_FIELDS


def as_i64(u: int) -> int:
    """The int64 with the bits of uint64 ``u`` (how session and epoch are passed to the kernels)."""
    if not 0 <= u <= _U64:
        raise ValueError(f"{u} is not a uint64")
    return u - (1 << 64) if u >> 63 else u


def as_u64(i: int) -> int:
    """Inverse of ``as_i64``."""
    return i & _U64


# ============================================================================= the tag: libcrypto

def _find_libcrypto() -> tuple[str, ctypes.CDLL]:
    """The system's libcrypto with SHA256_Update: the one hashlib's ``_hashlib`` has mapped, else the linker's."""
    tried = []
    candidates = []
    try:
        import _hashlib  # noqa: F401  (maps the libcrypto Python itself uses)
        with open("/proc/self/maps") as f:
            for line in f:
                path = line.split()[-1] if len(line.split()) >= 6 else ""
                if "libcrypto" in path and path not in candidates:
                    candidates.append(path)
    except (ImportError, OSError):
        pass
    name = ctypes.util.find_library("crypto")
    if name:
        candidates.append(name)
    candidates += ["libcrypto.so.3", "libcrypto.so.1.1", "libcrypto.so"]
    for path in candidates:
        try:
            lib = ctypes.CDLL(path)
            lib.SHA256_Update  # noqa: B018  (AttributeError if not exported)
            lib.SHA256_Final  # noqa: B018
            lib.SHA256_Init  # noqa: B018
            return path, lib
        except (OSError, AttributeError) as exc:
            tried.append(f"{path}: {exc}")
    raise ImportError("elsync_rt.net.fastwire needs the system's libcrypto (OpenSSL) with SHA256_Update; "
                      "tried " + "; ".join(tried))


LIBCRYPTO_PATH, _libcrypto = _find_libcrypto()
import llvmlite.binding as _llvm  # noqa: E402

# Into LLVM's process-wide symbol table: compiled code (fresh or from the cache) links SHA256_* by name.
_llvm.load_library_permanently(LIBCRYPTO_PATH)
_libcrypto.SHA256_Init.argtypes = [ctypes.c_void_p]
_libcrypto.SHA256_Update.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
_libcrypto.SHA256_Final.argtypes = [ctypes.c_void_p, ctypes.c_void_p]

# Pointers are passed as uintp (arr.ctypes.data): the same register on the C ABI, and no ctypes object.
_sha256_update = types.ExternalFunction("SHA256_Update", types.int32(types.uintp, types.uintp, types.uintp))
_sha256_final = types.ExternalFunction("SHA256_Final", types.int32(types.uintp, types.uintp))

_CTX_WORDS = 28  # sizeof(SHA256_CTX) = 112 bytes: h[8], Nl, Nh, data[16], num, md_len (OpenSSL 1.1, 3.x)
# mac layout (uint32 words): inner context | outer context | working context | digest (8 words)
_M_INNER = 0
_M_OUTER = _CTX_WORDS
_M_WORK = 2 * _CTX_WORDS
_M_DIGEST = 3 * _CTX_WORDS
_M_WORDS = 3 * _CTX_WORDS + 8


def _padded_key(key: bytes) -> bytes:
    key = bytes(key)
    if len(key) > _BLOCK:
        key = hashlib.sha256(key).digest()
    return key.ljust(_BLOCK, b"\0")


def mac_state(key: bytes) -> np.ndarray:
    """The key's HMAC material for ``tag_into`` / the kernels: libcrypto SHA-256 contexts that have absorbed
    the ipad and the opad block, plus scratch (uint32, ``_M_WORDS``). Not shareable between threads."""
    key = _padded_key(key)
    mac = np.zeros(_M_WORDS, np.uint32)
    for off, pad in ((_M_INNER, 0x36), (_M_OUTER, 0x5C)):
        ctx = ctypes.create_string_buffer(4 * _CTX_WORDS)
        if _libcrypto.SHA256_Init(ctx) != 1 or \
                _libcrypto.SHA256_Update(ctx, bytes(b ^ pad for b in key), _BLOCK) != 1:
            raise RuntimeError("libcrypto SHA256_Init / SHA256_Update failed")
        mac[off:off + _CTX_WORDS] = np.frombuffer(ctx.raw, np.uint32)
    return mac


@kernel
def _hmac_digest(mac, data, n):
    """HMAC-SHA256(key, data[:n]) into mac[_M_DIGEST:_M_DIGEST + 8] (32 bytes)."""
    for i in range(_CTX_WORDS):  # the inner context after the ipad block (SHA256_Update mutates it)
        mac[_M_WORK + i] = mac[_M_INNER + i]
    base = mac.ctypes.data  # uintp: offsets as uintp too (uint64 + int64 would be float64 in numba)
    work = base + np.uintp(4 * _M_WORK)
    digest = base + np.uintp(4 * _M_DIGEST)
    _sha256_update(work, data.ctypes.data, n)
    _sha256_final(digest, work)
    for i in range(_CTX_WORDS):
        mac[_M_WORK + i] = mac[_M_OUTER + i]
    _sha256_update(work, digest, 32)
    _sha256_final(digest, work)


@kernel
def tag_into(mac, data, n, out):
    """``out[:16] = HMAC-SHA256(key, data[:n])[:16]`` (data, out: uint8; n <= len(data))."""
    _hmac_digest(mac, data, n)
    for i in range(4):
        w = mac[_M_DIGEST + i]  # the digest's bytes, read as little-endian words
        out[4 * i] = w & 0xFF
        out[4 * i + 1] = (w >> 8) & 0xFF
        out[4 * i + 2] = (w >> 16) & 0xFF
        out[4 * i + 3] = (w >> 24) & 0xFF


@kernel
def _tag_differs(mac, data, tag_at):
    """Nonzero iff data[tag_at:tag_at + 16] is not the tag of data[:tag_at] (compares all 16 bytes: constant time)."""
    _hmac_digest(mac, data, tag_at)
    diff = 0
    for i in range(4):
        w = mac[_M_DIGEST + i]
        p = tag_at + 4 * i
        diff |= (w & 0xFF) ^ data[p]
        diff |= ((w >> 8) & 0xFF) ^ data[p + 1]
        diff |= ((w >> 16) & 0xFF) ^ data[p + 2]
        diff |= ((w >> 24) & 0xFF) ^ data[p + 3]
    return diff


# ============================================================================= the tag in numba (measured, not used)

_K = np.array([
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
], np.int64)
_H0 = (0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19)
_M32 = 0xFFFFFFFF
# numba state layout (int64 words, each holding a uint32): inner midstate | outer midstate | working state | W[64]
_N_INNER, _N_OUTER, _N_WORK, _N_W = 0, 8, 16, 24
_N_WORDS = 24 + 64


def _compress_py(h: list[int], block: bytes) -> list[int]:
    """One SHA-256 compression in Python (setup only: the midstates of the key's pads)."""
    def rotr(x, n):
        return ((x >> n) | (x << (32 - n))) & _M32
    w = [int.from_bytes(block[4 * t:4 * t + 4], "big") for t in range(16)]
    for t in range(16, 64):
        s0 = rotr(w[t - 15], 7) ^ rotr(w[t - 15], 18) ^ (w[t - 15] >> 3)
        s1 = rotr(w[t - 2], 17) ^ rotr(w[t - 2], 19) ^ (w[t - 2] >> 10)
        w.append((w[t - 16] + s0 + w[t - 7] + s1) & _M32)
    a, b, c, d, e, f, g, hh = h
    for t in range(64):
        t1 = (hh + (rotr(e, 6) ^ rotr(e, 11) ^ rotr(e, 25)) + ((e & f) ^ (~e & g)) + int(_K[t]) + w[t]) & _M32
        t2 = ((rotr(a, 2) ^ rotr(a, 13) ^ rotr(a, 22)) + ((a & b) ^ (a & c) ^ (b & c))) & _M32
        hh, g, f, e, d, c, b, a = g, f, e, (d + t1) & _M32, c, b, a, (t1 + t2) & _M32
    return [(x + y) & _M32 for x, y in zip(h, (a, b, c, d, e, f, g, hh))]


def mac_state_numba(key: bytes) -> np.ndarray:
    """The key's SHA-256 midstates after the ipad / opad block, plus scratch, for ``tag_into_numba`` (int64)."""
    key = _padded_key(key)
    st = np.zeros(_N_WORDS, np.int64)
    st[_N_INNER:_N_INNER + 8] = _compress_py(list(_H0), bytes(b ^ 0x36 for b in key))
    st[_N_OUTER:_N_OUTER + 8] = _compress_py(list(_H0), bytes(b ^ 0x5C for b in key))
    return st


@kernel(inline=True)
def _rotr(x, n):
    return ((x >> n) | (x << (32 - n))) & _M32


@kernel
def _compress(st):
    """One compression of st[_N_W:_N_W + 16] (the block's big-endian words) into st[_N_WORK:_N_WORK + 8]."""
    for t in range(16, 64):
        w15 = st[_N_W + t - 15]
        w2 = st[_N_W + t - 2]
        s0 = _rotr(w15, 7) ^ _rotr(w15, 18) ^ (w15 >> 3)
        s1 = _rotr(w2, 17) ^ _rotr(w2, 19) ^ (w2 >> 10)
        st[_N_W + t] = (st[_N_W + t - 16] + s0 + st[_N_W + t - 7] + s1) & _M32
    a = st[_N_WORK]
    b = st[_N_WORK + 1]
    c = st[_N_WORK + 2]
    d = st[_N_WORK + 3]
    e = st[_N_WORK + 4]
    f = st[_N_WORK + 5]
    g = st[_N_WORK + 6]
    h = st[_N_WORK + 7]
    for t in range(64):
        t1 = (h + (_rotr(e, 6) ^ _rotr(e, 11) ^ _rotr(e, 25)) + ((e & f) ^ ((e ^ _M32) & g)) + _K[t]
              + st[_N_W + t]) & _M32
        t2 = ((_rotr(a, 2) ^ _rotr(a, 13) ^ _rotr(a, 22)) + ((a & b) ^ (a & c) ^ (b & c))) & _M32
        h = g
        g = f
        f = e
        e = (d + t1) & _M32
        d = c
        c = b
        b = a
        a = (t1 + t2) & _M32
    st[_N_WORK] = (st[_N_WORK] + a) & _M32
    st[_N_WORK + 1] = (st[_N_WORK + 1] + b) & _M32
    st[_N_WORK + 2] = (st[_N_WORK + 2] + c) & _M32
    st[_N_WORK + 3] = (st[_N_WORK + 3] + d) & _M32
    st[_N_WORK + 4] = (st[_N_WORK + 4] + e) & _M32
    st[_N_WORK + 5] = (st[_N_WORK + 5] + f) & _M32
    st[_N_WORK + 6] = (st[_N_WORK + 6] + g) & _M32
    st[_N_WORK + 7] = (st[_N_WORK + 7] + h) & _M32


@kernel
def tag_into_numba(st, data, n, out):
    """``tag_into`` with the SHA-256 compression in numba (``st`` from ``mac_state_numba``)."""
    for i in range(8):
        st[_N_WORK + i] = st[_N_INNER + i]
    full = n // _BLOCK
    for blk in range(full):
        p = blk * _BLOCK
        for j in range(16):
            q = p + 4 * j
            st[_N_W + j] = (np.int64(data[q]) << 24) | (np.int64(data[q + 1]) << 16) \
                | (np.int64(data[q + 2]) << 8) | np.int64(data[q + 3])
        _compress(st)
    # the tail: the rest of data, 0x80, zeros, the message's bit length (the ipad block counts) big-endian
    rem = n - full * _BLOCK
    n_tail = 1 if rem + 9 <= _BLOCK else 2
    bits = (_BLOCK + n) * 8
    for blk in range(n_tail):
        p = (full + blk) * _BLOCK
        for j in range(16):
            w = 0
            for k in range(4):
                i = p + 4 * j + k
                if i < n:
                    x = np.int64(data[i])
                elif i == n:
                    x = 0x80
                else:
                    x = 0
                w = (w << 8) | x
            st[_N_W + j] = w
        if blk == n_tail - 1:
            st[_N_W + 14] = (bits >> 32) & _M32
            st[_N_W + 15] = bits & _M32
        _compress(st)
    # outer: opad midstate, one block = the 32-byte inner digest, 0x80, zeros, (64 + 32) * 8 bits
    for j in range(8):
        st[_N_W + j] = st[_N_WORK + j]
        st[_N_WORK + j] = st[_N_OUTER + j]
    st[_N_W + 8] = 0x80000000
    for j in range(9, 15):
        st[_N_W + j] = 0
    st[_N_W + 15] = (_BLOCK + 32) * 8
    _compress(st)
    for j in range(4):
        w = st[_N_WORK + j]
        out[4 * j] = (w >> 24) & 0xFF
        out[4 * j + 1] = (w >> 16) & 0xFF
        out[4 * j + 2] = (w >> 8) & 0xFF
        out[4 * j + 3] = w & 0xFF


# ============================================================================= msgpack writing

@kernel(inline=True)
def _put_be(buf, p, v, nbytes):
    """v's low ``nbytes`` bytes big-endian at buf[p:]; returns the end."""
    for k in range(nbytes):
        buf[p + k] = (v >> (8 * (nbytes - 1 - k))) & 0xFF
    return p + nbytes


@kernel(inline=True)
def _put_int(buf, p, v):
    """msgpack of the int v in the Packer's smallest encoding (int64 v)."""
    if v >= 0:
        if v < 0x80:
            buf[p] = v
            return p + 1
        if v <= 0xFF:
            buf[p] = 0xCC
            return _put_be(buf, p + 1, v, 1)
        if v <= 0xFFFF:
            buf[p] = 0xCD
            return _put_be(buf, p + 1, v, 2)
        if v <= 0xFFFFFFFF:
            buf[p] = 0xCE
            return _put_be(buf, p + 1, v, 4)
        buf[p] = 0xCF
        return _put_be(buf, p + 1, v, 8)
    if v >= -32:
        buf[p] = v & 0xFF  # negative fixint 0xe0..0xff
        return p + 1
    if v >= -128:
        buf[p] = 0xD0
        return _put_be(buf, p + 1, v, 1)
    if v >= -32768:
        buf[p] = 0xD1
        return _put_be(buf, p + 1, v, 2)
    if v >= -2147483648:
        buf[p] = 0xD2
        return _put_be(buf, p + 1, v, 4)
    buf[p] = 0xD3
    return _put_be(buf, p + 1, v, 8)


@kernel(inline=True)
def _put_uint_bits(buf, p, bits):
    """msgpack of the uint64 whose bits are the int64 ``bits`` (>= 2**63 when negative: uint64 0xcf)."""
    if bits < 0:
        buf[p] = 0xCF
        return _put_be(buf, p + 1, bits, 8)
    return _put_int(buf, p, bits)


@kernel(inline=True)
def _int_len(v):
    """Bytes of ``_put_int(v)``."""
    if v >= 0:
        return 1 if v < 0x80 else (2 if v <= 0xFF else (3 if v <= 0xFFFF else (5 if v <= 0xFFFFFFFF else 9)))
    return 1 if v >= -32 else (2 if v >= -128 else (3 if v >= -32768 else (5 if v >= -2147483648 else 9)))


@kernel(inline=True)
def _uint_bits_len(bits):
    return 9 if bits < 0 else _int_len(bits)


@kernel(inline=True)
def _bin_header_len(length):
    return 2 if length < 0x100 else (3 if length < 0x10000 else 5)


@kernel(inline=True)
def _put_bin_header(buf, p, length):
    if length < 0x100:
        buf[p] = 0xC4
        return _put_be(buf, p + 1, length, 1)
    if length < 0x10000:
        buf[p] = 0xC5
        return _put_be(buf, p + 1, length, 2)
    buf[p] = 0xC6
    return _put_be(buf, p + 1, length, 4)


@kernel
def encode_sample_into(mac, buf, self_id, dest, session, seq, epoch, t_ns, vals, dim, n_blobs):
    """``Codec.encode_sample``'s bytes into ``buf`` (uint8, long enough: ``Codec.sample_size()``); returns the
    length. session, epoch: int64 bits of the uint64 (``as_i64``); epoch 0 when the codec has none; t_ns =
    tick * dt_ns; vals: float64, e, ef(, rf) concatenated; n_blobs: 2, or 3 with rf.
    -1 (nothing written) if buf or vals is too short: kernels do not check bounds."""
    size = 3 + _int_len(self_id) + _int_len(dest) + _uint_bits_len(session) + _int_len(seq) \
        + _uint_bits_len(epoch) + _int_len(t_ns) + n_blobs * (_bin_header_len(8 * dim) + 8 * dim) + _TAIL
    if buf.shape[0] < size or vals.shape[0] < n_blobs * dim or dim < 1:
        return -1
    buf[0] = 0x90 + _HEADER_FIELDS + 2 + n_blobs + 1  # fixarray: header, epoch, t_ns, blobs, tag
    buf[1] = _VERSION
    buf[2] = _SAMPLE
    p = _put_int(buf, 3, self_id)
    p = _put_int(buf, p, dest)
    p = _put_uint_bits(buf, p, session)
    p = _put_int(buf, p, seq)
    p = _put_uint_bits(buf, p, epoch)
    p = _put_int(buf, p, t_ns)
    bits = vals.view(np.uint64)
    for b in range(n_blobs):
        p = _put_bin_header(buf, p, 8 * dim)
        for i in range(dim):
            x = bits[b * dim + i]
            for k in range(8):  # little-endian float64
                buf[p + k] = (x >> np.uint64(8 * k)) & np.uint64(0xFF)
            p += 8
    buf[p] = 0xC4
    buf[p + 1] = _TAG_LEN
    p += 2
    _hmac_digest(mac, buf, p)
    for i in range(4):
        w = mac[_M_DIGEST + i]
        buf[p + 4 * i] = w & 0xFF
        buf[p + 4 * i + 1] = (w >> 8) & 0xFF
        buf[p + 4 * i + 2] = (w >> 16) & 0xFF
        buf[p + 4 * i + 3] = (w >> 24) & 0xFF
    return p + _TAG_LEN


# ============================================================================= msgpack reading

_T_BAD = 0  # outside the grammar (or running past the end): FALLBACK
_T_INT = 1
_T_BIN = 2
_T_OTHER = 3  # nil, bool, float32, float64: well-formed scalars that are never the right type (BAD_TYPE)


@kernel(inline=True)
def _get_be(data, p, nbytes):
    v = 0
    for k in range(nbytes):
        v = (v << 8) | np.int64(data[p + k])
    return v


@kernel  # not inlined: at its 10 call sites decode_sample compiled in 16.6 s, not 3.2, for 35 ns less per decode
def _read(data, p, end):
    """One element at data[p:end] -> (next p, type, value, aux).

    int: value = the int64 bits, aux = 1 iff the value is >= 2**63 (a uint64 0xcf with the top bit: value + 2**64)
    bin: value = the payload's offset, aux = its length
    """
    if p >= end:
        return end, _T_BAD, 0, 0
    b = np.int64(data[p])
    if b <= 0x7F:
        return p + 1, _T_INT, b, 0
    if b >= 0xE0:
        return p + 1, _T_INT, b - 256, 0
    if b == 0xCC or b == 0xD0:
        if p + 2 > end:
            return end, _T_BAD, 0, 0
        v = np.int64(data[p + 1])
        if b == 0xD0 and v >= 0x80:
            v -= 0x100
        return p + 2, _T_INT, v, 0
    if b == 0xCD or b == 0xD1:
        if p + 3 > end:
            return end, _T_BAD, 0, 0
        v = _get_be(data, p + 1, 2)
        if b == 0xD1 and v >= 0x8000:
            v -= 0x10000
        return p + 3, _T_INT, v, 0
    if b == 0xCE or b == 0xD2:
        if p + 5 > end:
            return end, _T_BAD, 0, 0
        v = _get_be(data, p + 1, 4)
        if b == 0xD2 and v >= 0x80000000:
            v -= 0x100000000
        return p + 5, _T_INT, v, 0
    if b == 0xCF or b == 0xD3:
        if p + 9 > end:
            return end, _T_BAD, 0, 0
        v = _get_be(data, p + 1, 8)
        return p + 9, _T_INT, v, 1 if (b == 0xCF and v < 0) else 0
    if b == 0xC4 or b == 0xC5 or b == 0xC6:
        h = 1 if b == 0xC4 else (2 if b == 0xC5 else 4)
        if p + 1 + h > end:
            return end, _T_BAD, 0, 0
        length = _get_be(data, p + 1, h)
        q = p + 1 + h
        if length > end - q:
            return end, _T_BAD, 0, 0
        return q + length, _T_BIN, q, length
    if b == 0xC0 or b == 0xC2 or b == 0xC3:
        return p + 1, _T_OTHER, 0, 0
    if b == 0xCA or b == 0xCB:
        w = 5 if b == 0xCA else 9
        if p + w > end:
            return end, _T_BAD, 0, 0
        return p + w, _T_OTHER, 0, 0
    # str (msgpack raises on bad UTF-8: NOT_MSGPACK), arrays, maps, ext, 0xc1: Codec.decode's
    return end, _T_BAD, 0, 0


@kernel(inline=True)
def _is(typ, val, big, x):
    """Whether a parsed element is the int x (an int64)."""
    return typ == _T_INT and big == 0 and val == x


@kernel
def decode_sample(mac, data, n, self_id, senders, sender_addr, check_addr, src_index, dim, n_blobs,
                  max_datagram, dt_ns, max_abs, past_ns, future_ns, has_epoch, epoch, has_now, now_ns,
                  hdr_out, vals_out):
    """Codec.decode's verdict on a SAMPLE datagram data[:n], without the ReplayGuard (see the module doc).

    self_id, senders (int64 ids), sender_addr (int64 address ids), check_addr, src_index: who may send;
    dim, n_blobs (2, or 3 with rf), max_datagram, dt_ns, max_abs, past_ns, future_ns: the codec's
    parameters; has_epoch, epoch (int64 bits): the receiver's run epoch; has_now, now_ns: the time window.
    -> FAST_OK (hdr_out[:6], vals_out[:n_blobs * dim] filled), FALLBACK, or a reason code.
    """
    if n < 0 or dim < 1 or dt_ns < 1 or n > data.shape[0] or hdr_out.shape[0] < 6 or vals_out.shape[0] < n_blobs * dim:
        return FALLBACK  # the caller's bug: never read or write outside the arrays
    # -- Codec.decode's order: length, trailer and header (else _classify), version, tag
    if n == 0:
        return _EMPTY
    if n > max_datagram:
        return _OVERSIZED
    tag_at = n - _TAG_LEN
    if n < _MIN_LEN or data[tag_at - 2] != 0xC4 or data[tag_at - 1] != _TAG_LEN \
            or data[0] < 0x90 or data[0] > 0x9F:
        return FALLBACK
    if data[1] != _VERSION:
        return _WRONG_VERSION if data[1] <= 0x7F else _BAD_STRUCTURE
    if _tag_differs(mac, data, tag_at) != 0:
        return _BAD_TAG
    # -- authenticated: parse the whole array by the grammar (ints and bins ending at the tag's header)
    count = np.int64(data[0]) - 0x90
    if count < 9:
        return FALLBACK  # Codec says BAD_STRUCTURE or a control verdict; too rare to mirror
    end = tag_at - 2
    p, k_t, k_v, k_b = _read(data, 2, end)            # kind
    p, s_t, s_v, s_b = _read(data, p, end)            # sender
    p, d_t, d_v, d_b = _read(data, p, end)            # dest
    p, ss_t, ss_v, ss_b = _read(data, p, end)         # session
    p, q_t, q_v, q_b = _read(data, p, end)            # seq
    p, e_t, e_v, e_b = _read(data, p, end)            # epoch
    p, t_t, t_v, t_b = _read(data, p, end)            # t_ns
    if k_t == _T_BAD or s_t == _T_BAD or d_t == _T_BAD or ss_t == _T_BAD or q_t == _T_BAD \
            or e_t == _T_BAD or t_t == _T_BAD:
        return FALLBACK
    first_blob = p
    for _ in range(count - 9):  # the elements between t_ns and the tag
        p, typ, _v, _a = _read(data, p, end)
        if typ == _T_BAD:
            return FALLBACK
    if p != end:
        return FALLBACK  # not one array ending in the tag: Codec says TRAILING / NOT_MSGPACK
    # -- from here every verdict is Codec.decode's on the tuple msgpack gives it
    if k_t != _T_INT:
        return _BAD_TYPE
    if not _is(k_t, k_v, k_b, _SAMPLE):
        if k_b == 0 and 2 <= k_v <= _N_CONTROL_KINDS:
            return FALLBACK  # a control message
        return _UNKNOWN_KIND
    n_fields = _HEADER_FIELDS + 2 + n_blobs + 1
    if count != n_fields:
        return _WRONG_DIM if (count == _HEADER_FIELDS + 5 or count == _HEADER_FIELDS + 6) else _BAD_STRUCTURE
    if s_t != _T_INT or d_t != _T_INT or ss_t != _T_INT or q_t != _T_INT:
        return _BAD_TYPE
    if _is(s_t, s_v, s_b, self_id):
        return _OWN_ID
    who = -1
    if s_b == 0:
        for i in range(senders.shape[0]):
            if senders[i] == s_v:
                who = i
                break
    if who < 0:
        return _UNKNOWN_SENDER
    if not _is(d_t, d_v, d_b, self_id):
        return _WRONG_DEST
    if check_addr and (src_index < 0 or sender_addr[who] != src_index):
        return _ADDR_MISMATCH
    if not ((ss_b == 1 or ss_v > 0) and q_b == 0 and q_v >= 0):  # 0 < session <= U64, 0 <= seq <= I64
        return _OUT_OF_RANGE
    if e_t != _T_INT or t_t != _T_INT:
        return _BAD_TYPE
    nb = 8 * dim
    p = first_blob
    for _ in range(n_blobs):
        p, typ, off, length = _read(data, p, end)
        if typ != _T_BIN:
            return _BAD_TYPE
        if length != nb:
            return _WRONG_DIM
    # values, in order: the first out of bounds decides ABSURD vs NON_FINITE
    out_bits = vals_out.view(np.uint64)
    p = first_blob
    j = 0
    for _ in range(n_blobs):
        p, typ, off, length = _read(data, p, end)
        for i in range(dim):
            q = off + 8 * i
            x = np.uint64(0)
            for k in range(8):
                x |= np.uint64(data[q + k]) << np.uint64(8 * k)
            out_bits[j] = x
            v = vals_out[j]
            if not (-max_abs <= v <= max_abs):  # also false for NaN
                return _ABSURD if np.isfinite(v) else _NON_FINITE
            j += 1
    if not (t_b == 0 and t_v >= 0):  # 0 <= t_ns <= I64
        return _OUT_OF_RANGE
    tick = t_v // dt_ns
    if t_v - tick * dt_ns != 0:
        return _OFF_GRID
    # the receiver's epoch is a uint64: equal iff the same bits and the same side of 2**63
    if not has_epoch:
        return _NO_EPOCH
    if not (e_t == _T_INT and e_v == epoch and e_b == (1 if epoch < 0 else 0)):
        return _WRONG_EPOCH
    if has_now:
        ref = now_ns if now_ns > 0 else 0
        d = t_v - ref  # both in [0, 2**63): no overflow
        if not (-past_ns <= d <= future_ns):
            return _TIME_WINDOW
    hdr_out[0] = s_v
    hdr_out[1] = ss_v
    hdr_out[2] = q_v
    hdr_out[3] = e_v
    hdr_out[4] = t_v
    hdr_out[5] = tick
    return FAST_OK


# ============================================================================= setup helpers (Python)

def sender_tables(codec: Codec) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(senders, sender_addr, addr_index)`` of a codec: the int64 id table, the address id of each sender
    (the index of the first sender with that ``(ip, port)``; -1 without addresses) and the dict that maps a
    source address to its address id (``src_index = addr_index.get(src_addr, -1)``)."""
    ids = list(codec.addresses)
    senders = np.array(ids, np.int64)
    sender_addr = np.full(len(ids), -1, np.int64)
    addr_index: dict = {}
    for i, sid in enumerate(ids):
        a = codec.addresses[sid]
        if a is None:
            continue
        sender_addr[i] = addr_index.setdefault(a, i)
    return senders, sender_addr, addr_index


class FastSampleCodec:
    """The kernels bound to one ``Codec``'s parameters, from Python: what the compiled tick does, written out.

    ``decode(data, src_addr, now_ns)`` returns what ``codec.decode`` returns (it falls back to it, and it
    runs the codec's ReplayGuard and counters on a fast verdict), plus whether the fast path decided.
    ``encode_sample(dest, tick, e, ef, rf)`` returns ``codec.encode_sample``'s bytes (and advances the same
    per-destination seq). For tests and as the reference of the integration; not itself fast.
    """

    def __init__(self, codec: Codec, key: bytes):
        self.codec = codec
        self.mac = mac_state(key)  # the codec's key (Codec keeps only its hashlib states)
        self.senders, self.sender_addr, self.addr_index = sender_tables(codec)
        self.n_blobs = 3 if codec.has_rf else 2
        self.buf = np.zeros(max(codec.max_datagram, codec.sample_size()), np.uint8)
        self.hdr = np.zeros(6, np.int64)
        self.vals = np.zeros(self.n_blobs * codec.dim, np.float64)

    def encode_sample(self, dest: int, tick: int, e, ef, rf=None) -> bytes:
        c = self.codec
        vals = np.concatenate([e, ef] + ([rf] if c.has_rf else [])).astype(np.float64)
        seq = c._next_seq(dest)
        n = encode_sample_into(self.mac, self.buf, c.self_id, dest, as_i64(c.session), seq,
                               as_i64(c.epoch or 0), int(tick) * c.dt_ns, vals, c.dim, self.n_blobs)
        return self.buf[:n].tobytes()

    def verdict(self, data, src_addr=None, now_ns: int | None = None) -> int:
        """The kernel's return code for ``data`` (no guard, no counters)."""
        c = self.codec
        arr = np.frombuffer(bytearray(data), np.uint8)  # writable, like the live receive buffer (one specialization)
        n = len(data)
        src = self.addr_index.get(src_addr, -1) if _hashable(src_addr) else -1
        epoch = c.epoch
        return decode_sample(self.mac, arr, n, c.self_id, self.senders, self.sender_addr, bool(c.check_addr),
                             src, c.dim, self.n_blobs, c.max_datagram, c.dt_ns, c.max_abs, c.past_ns,
                             c.future_ns, epoch is not None, as_i64(epoch) if epoch is not None else 0,
                             now_ns is not None, int(now_ns) if now_ns is not None else 0, self.hdr, self.vals)

    def decode(self, data, src_addr=None, now_ns: int | None = None):
        """``((message, reason), decided_fast)`` with ``(message, reason)`` as ``codec.decode`` gives it."""
        from .wire import Sample
        c = self.codec
        code = self.verdict(data, src_addr, now_ns)
        if code == FALLBACK:
            return c.decode(data, src_addr, now_ns), False
        if code > 0:
            return c._drop(reason_of(code)), True
        sender, session, seq = int(self.hdr[0]), as_u64(int(self.hdr[1])), int(self.hdr[2])
        why = c.guard.admit(sender, session, seq, True)
        if why is not None:
            return c._drop(why), True
        c.accepted += 1
        vals = self.vals.copy()
        vals.flags.writeable = False  # as Codec's (a view of the datagram's bytes)
        msg = Sample(sender, session, seq, as_u64(int(self.hdr[3])), int(self.hdr[4]), int(self.hdr[5]),
                     vals, c.dim)
        return (msg, None), True


def _hashable(x) -> bool:
    try:
        hash(x)
        return True
    except TypeError:
        return False
