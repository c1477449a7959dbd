"""Receiver-side delay emulation: a peer's value at ``t - T_ij(t)`` from its sample history.

Every agent ticks on the same nominal grid ``t_k = k dt`` from the common
start, and stamps what it sends with its tick number, so a peer's history is
a ring indexed by sender tick. The value at sender time ``tau`` is the linear
interpolation between ticks ``floor(tau/dt)`` and the next; before the start
(``tau < 0``) it is the value at tick 0, which agents exchange before ``t = 0``.
If the network has not delivered the sample yet (the network's own delay
exceeds ``T_ij(t)``), the newest sample is used and flagged late. A lost
sample is bridged by interpolating between the nearest held neighbours.

The simulator uses the same function on full histories (ring length = run
length, slot k holds tick k), so live and simulated runs read delayed values
identically.
"""
from __future__ import annotations

import numpy as np

from ..jit import kernel

NO_SAMPLE = -1.0
GAP_SEARCH_TICKS = 64  # how far a lost sample is bridged before giving up on a side


@kernel
def _held(ticks, tick):
    return tick >= 0 and ticks[tick % ticks.shape[0]] == tick


@kernel
def sample_delayed(vals, ticks, newest, query_tick, out):
    """Fill ``out`` with the peer's value at sender tick ``query_tick`` (float, ``(t - T)/dt``).

    vals (R, w): ring of samples; ticks (R,) int64: which sender tick each slot
    holds (-1 empty); newest: newest tick received (-1 none). Returns
    ``(source_tick, late)``: the (fractional) sender tick the value stands for,
    so the realized delay is ``t/dt - source_tick`` ticks; ``NO_SAMPLE`` if
    nothing usable is held.
    """
    w = vals.shape[1]
    r = vals.shape[0]
    if newest < 0:
        return NO_SAMPLE, False
    qt = query_tick if query_tick > 0.0 else 0.0
    if qt >= newest:
        slot = newest % r
        for c in range(w):
            out[c] = vals[slot, c]
        return float(newest), qt > newest
    lo = int(np.floor(qt))
    hi = lo + 1
    # bridge lost samples: nearest held tick at or below lo, at or above hi
    lo_found = -1
    for k in range(lo, max(lo - GAP_SEARCH_TICKS, newest - r + 1, -1) - 1, -1):
        if _held(ticks, k):
            lo_found = k
            break
    hi_found = -1
    for k in range(hi, min(hi + GAP_SEARCH_TICKS, newest) + 1):
        if _held(ticks, k):
            hi_found = k
            break
    if lo_found < 0 and hi_found < 0:
        return NO_SAMPLE, False
    if lo_found < 0 or hi_found < 0:
        k = lo_found if lo_found >= 0 else hi_found
        slot = k % r
        for c in range(w):
            out[c] = vals[slot, c]
        return float(k), False
    frac = (qt - lo_found) / (hi_found - lo_found)
    s0 = lo_found % r
    s1 = hi_found % r
    for c in range(w):
        out[c] = vals[s0, c] + frac * (vals[s1, c] - vals[s0, c])
    return qt, False
