"""JSON messages from templates and the values of one orjson-encoded matrix, in compiled code.

The simulator's log is ~0.4 M messages per 40 s run, each a fixed template of keys around float
values. Per block of ticks the values go into one float matrix (a row per tick), orjson writes it
once (``[[v,v,..],[v,..],..]``, the same number text as any other orjson call: every float is its
shortest round-trip form), and :func:`fill` copies, per tick and template, the template's literal
text and the text of the row's values it names into the gapped layout of
:meth:`~elsync_rt.log.McapLogWriter.write_gapped`. Message k is then byte for byte what
``orjson.dumps`` of the message's dict would be. Python never touches a message: ~10 ns per
message instead of ~1.2 us for a bytes %-format of split rows.
"""
from __future__ import annotations

import numpy as np
import orjson
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.cpython.unsafe.numbers import trailing_zeros

__all__ = ["Templates", "SLACK", "fill", "separators"]

SLACK = 32  # bytes past the end that fill may read (text, literals) or write (out)
FLOAT_TEXT_MAX = 24  # the longest float64 orjson writes: "-2.2250738585072014e-308"
COMMA, CLOSE = 44, 93  # ord(","), ord("]")
LITERAL, VALUES, FLAG = 0, 1, 2  # segment kinds


@intrinsic
def _copy32(typingctx, dst, dst_at, src, src_at):
    """Copy 32 bytes src[src_at:src_at+32] -> dst[dst_at:dst_at+32]: vector moves, no call, no checks."""
    sig = types.void(dst, types.intp, src, types.intp)

    def codegen(context, builder, signature, args):
        d = context.make_array(signature.args[0])(context, builder, args[0])
        s = context.make_array(signature.args[2])(context, builder, args[2])
        cgutils.raw_memcpy(builder, builder.gep(d.data, [args[1]]), builder.gep(s.data, [args[3]]),
                           context.get_constant(types.intp, 32), 1)
    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _put(out, at, src, lo, hi):
    # 32 bytes at a time (one copy for most values and keys), past hi up to 31 bytes (SLACK): the
    # next segment overwrites them
    i = lo
    while i < hi:
        _copy32(out, at + i - lo, src, i)
        i += 32
    return at + hi - lo


@njit(cache=True, nogil=True)
def fill(text, seps, n_rows, width, literals, lit_start, lit_end, segs, n_segs, flags, gap, out, lens):
    """Write n_rows ticks of messages: per row k, per template t, ``gap`` bytes then segs[t, :n_segs[t]]:
    (LITERAL, i, 0) literal i; (VALUES, a, b) values a..b of row k with their commas; (FLAG, i, f)
    literal i + flags[f, k]. ``seps`` are the positions of every ',' and ']' in ``text`` (the orjson
    text of an (n_rows, width) float matrix): width + 1 per row. ``lens`` gets each message's length.
    ``text`` and ``literals`` need SLACK readable bytes past their ends.

    Returns the bytes used in ``out``, or -1 if ``seps`` does not fit the matrix, -2 if a segment
    names a value, literal or flag that is not there, -3 if ``out`` or ``lens`` is too short: it
    never reads or writes outside its arrays."""
    per_row = width + 1
    n_t = len(n_segs)
    if len(seps) != n_rows * per_row:
        return -1
    for k in range(1, len(seps)):
        if seps[k] <= seps[k - 1]:
            return -1
    if len(seps) and (seps[0] < 1 or seps[-1] + SLACK > len(text)):
        return -1
    for t in range(n_t):
        for s in range(n_segs[t]):
            kind, a, b = segs[t, s, 0], segs[t, s, 1], segs[t, s, 2]
            if kind == VALUES:
                bad = not (0 <= a <= b < width)
            elif kind == LITERAL:
                bad = not (0 <= a < len(lit_start))
            else:
                bad = not (0 <= a < len(lit_start) - 1 and 0 <= b < flags.shape[0] and flags.shape[1] >= n_rows)
            if bad:
                return -2
    for i in range(len(lit_start)):
        if not (0 <= lit_start[i] <= lit_end[i] and lit_end[i] + SLACK <= len(literals)):
            return -2
    if len(lens) < n_rows * n_t:
        return -3
    room = len(out) - SLACK
    pos = 0
    m = 0
    for k in range(n_rows):
        row = k * per_row
        row_start = 2 if k == 0 else seps[row - 1] + 2  # after "[[" or "],["
        for t in range(n_t):
            pos += gap
            first = pos
            for s in range(n_segs[t]):
                kind = segs[t, s, 0]
                a = segs[t, s, 1]
                if kind == VALUES:
                    lo = row_start if a == 0 else seps[row + a - 1] + 1
                    hi = seps[row + segs[t, s, 2]]
                    src = text
                else:
                    if kind == FLAG:
                        a += flags[segs[t, s, 2], k] != 0
                    lo = lit_start[a]
                    hi = lit_end[a]
                    src = literals
                if pos + hi - lo > room:
                    return -3
                pos = _put(out, pos, src, lo, hi)
            lens[m] = pos - first
            m += 1
    return pos


_ONES = np.uint64(0x0101010101010101)
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)


@njit(cache=True, nogil=True, inline="always")
def _zero_bytes(x):
    # the high bit of every byte of x that is zero, exactly (no false positives)
    return ~(((x & _LOW7) + _LOW7) | x | _LOW7)


@njit(cache=True, nogil=True)
def separators(text, n, seps):
    """Write the positions of every ',' and ']' in text[:n] to seps; returns how many, or -1 if more than
    fit. Eight bytes at a time: text must be 8-byte aligned, with SLACK bytes past n (zeroed here)."""
    text[n:n + 8] = 0
    words = text[:(n + 7) // 8 * 8].view(np.uint64)
    comma = _ONES * np.uint64(COMMA)
    close = _ONES * np.uint64(CLOSE)
    count = 0
    cap = len(seps)
    for w in range(len(words)):
        v = words[w]
        hits = _zero_bytes(v ^ comma) | _zero_bytes(v ^ close)
        while hits:
            if count == cap:
                return -1
            seps[count] = w * 8 + (trailing_zeros(hits) >> 3)
            count += 1
            hits &= hits - np.uint64(1)
    return count


class Templates:
    """Message templates as segments (literal text, a range of a matrix row's values, one of two literals
    chosen by a flag), compiled into the arrays :func:`fill` reads."""

    def __init__(self) -> None:
        self.literals: list[bytes] = []
        self._index: dict[bytes, int] = {}
        self.segments: list[list[tuple[int, int, int]]] = []

    def _literal(self, text: bytes) -> int:
        if text not in self._index:
            self._index[text] = len(self.literals)
            self.literals.append(text)
        return self._index[text]

    def add(self, parts) -> None:
        """One template: bytes (literal), ("values", first, last) or ("flag", if_false, if_true, flag row)."""
        segs = []
        for p in parts:
            if isinstance(p, bytes):
                segs.append((LITERAL, self._literal(p), 0))
            elif p[0] == "values":
                segs.append((VALUES, p[1], p[2]))
            else:
                no = len(self.literals)  # the pair gets consecutive indices of its own
                self.literals += [p[1], p[2]]
                segs.append((FLAG, no, p[3]))
        self.segments.append(segs)

    def arrays(self):
        """(literals + SLACK, lit_start, lit_end, segs, n_segs) for :func:`fill`."""
        sizes = np.array([len(x) for x in self.literals], np.int64)
        ends = np.cumsum(sizes)
        total = int(sizes.sum())
        pool = np.zeros(total + SLACK, np.uint8)
        pool[:total] = np.frombuffer(b"".join(self.literals), np.uint8)
        segs = np.zeros((len(self.segments), max(map(len, self.segments), default=0), 3), np.int64)
        for i, t in enumerate(self.segments):
            segs[i, :len(t)] = t
        return pool, ends - sizes, ends, segs, np.array([len(t) for t in self.segments], np.int64)

    def max_bytes(self, n_rows: int, gap: int) -> int:
        """A bound on fill's output for n_rows rows of a float matrix: every gap, literal and flag of every
        message, and FLOAT_TEXT_MAX bytes for each value named plus one for each comma between them."""
        per_row = 0
        for t in self.segments:
            per_row += gap
            for kind, a, b in t:
                if kind == LITERAL:
                    per_row += len(self.literals[a])
                elif kind == FLAG:
                    per_row += max(len(self.literals[a]), len(self.literals[a + 1]))
                else:
                    per_row += (b - a + 1) * (FLOAT_TEXT_MAX + 1)
        return n_rows * per_row + SLACK
