"""The replay check of a bound sender's current session, compiled (``wire.ReplayGuard.bind``).

``ReplayGuard.admit`` handles every case; this kernel handles the one that
matters for speed, a datagram of the sender's *current* session, on the
guard's own arrays, and says ``GUARD_FALLBACK`` for everything else (no
current session, another session: candidates, restarts and retired
sessions stay in Python). The seen-mask is ``bound_mask[r]``: bit ``d`` of
the 64-bit words (word ``d // 64``) is seq ``hi - d``, as ``_Stream.mask``.
"""
from __future__ import annotations

import numpy as np

from ..jit import kernel
from .wire import CUR_HI, CUR_PRESENT, CUR_SESSION, REASONS, Reason

GUARD_OK = 0
GUARD_FALLBACK = -1
#: rejection codes: 1 + the reason's index in ``wire.REASONS``
GUARD_STALE = 1 + REASONS.index(Reason.STALE_SEQ)
GUARD_REPLAYED = 1 + REASONS.index(Reason.REPLAYED_SEQ)


@kernel
def _shift_left(words, shift, window):
    """``mask = (mask << shift) & full`` over the words (``shift < window``)."""
    nw = words.shape[0]
    whole, bits = shift // 64, shift % 64
    ub, rb = np.uint64(bits), np.uint64(64 - bits)
    for i in range(nw - 1, -1, -1):
        v = np.uint64(0)
        src = i - whole
        if src >= 0:
            v = words[src] << ub if bits else words[src]
            if bits and src - 1 >= 0:
                v |= words[src - 1] >> rb
        words[i] = v
    top = window - 64 * (nw - 1)  # valid bits of the last word
    if top < 64:
        words[nw - 1] &= (np.uint64(1) << np.uint64(top)) - np.uint64(1)


@kernel
def guard_admit_bound(bound, mask, r, session, seq, window):
    """``ReplayGuard.admit`` for row ``r``'s current session (``session`` as int64 bits): ``GUARD_OK`` (and the
    state advanced), ``GUARD_STALE`` / ``GUARD_REPLAYED``, or ``GUARD_FALLBACK`` (not its current session)."""
    cur = bound[r]
    if cur[CUR_PRESENT] == 0 or cur[CUR_SESSION] != session:
        return GUARD_FALLBACK
    words = mask[r]
    hi = cur[CUR_HI]
    if seq > hi:
        shift = seq - hi
        if shift < window:
            _shift_left(words, shift, window)
            words[0] |= np.uint64(1)
        else:
            for i in range(words.shape[0]):
                words[i] = np.uint64(0)
            words[0] = np.uint64(1)
        cur[CUR_HI] = seq
        return GUARD_OK
    d = hi - seq
    if d >= window:
        return GUARD_STALE
    w = d // 64
    bit = np.uint64(d % 64)
    if (words[w] >> bit) & np.uint64(1):
        return GUARD_REPLAYED
    words[w] |= np.uint64(1) << bit
    return GUARD_OK
