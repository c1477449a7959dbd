"""Network faults on purpose (``network.inject``), from compiled code: loss, duplication and reordering
applied to the rows that ``fastsock.send_rows`` sends (the rule, in Python, is ``FaultInjector`` in
tests/test_fastinject.py, which checks the kernel against it).

``send_injected(fd, tx, tx_len, addrs, n, results, inj)`` replaces ``send_rows`` in compiled send code when the
config has ``network.inject``, so samples with faults no longer need a Python call per datagram. Row ``i``
is always destination ``i`` (as in ``send_rows`` called by the tick), so what is held back is kept per row
index. Per row, the rule of ``FaultInjector.send``, with the draws in the same order:

1. draw < loss: dropped (``counts[0] += 1``), nothing sent;
2. else, when nothing is held for ``i``, draw < reorder: the row is copied into ``held[i]``
   (``counts[2] += 1``) and nothing is sent now;
3. else the row is sent (``sendto``, ``MSG_DONTWAIT``), then draw < duplicate: sent again
   (``counts[1] += 1``), then the datagram held for ``i``, if any, is sent right after it and released.

The generator is not Python's ``random.Random``: it is xorshift64* (Vigna's ``xorshift64*``, state in
``rng[0]``, seeded by one splitmix64 step of the seed), in integer arithmetic numba compiles, and its float
in [0, 1) is the top 53 bits of a step's output. So for the same seed the compiled sends make other decisions
than ``FaultInjector`` does; the same seed gives the same sequence in every process and on every machine.

Contracts:

``Injector``
    The state, a record of arrays numba passes as one argument: ``probs`` float64 (3,) the loss,
    duplicate and reorder probabilities per datagram; ``rng`` uint64 (1,) the generator's state (never 0);
    ``held`` uint8 (n_dest, row_bytes) the datagram held back per destination; ``held_len`` int64 (n_dest,)
    its length, 0 when none is held; ``counts`` int64 (3,) dropped, duplicated, reordered.
    Every constructor gives the same array types, so a compiled caller is compiled once for all of them.
``new_injector(loss, duplicate, reorder, seed, n_dest, row_bytes)``
    A fresh injector, nothing held, counts 0. ``seed`` is any Python int (taken modulo 2**64; 0 works).
``no_injector(n_dest, row_bytes)``
    All probabilities 0: ``send_injected`` then calls ``send_rows`` itself and draws nothing.
``injector_counts(inj)``
    ``{"dropped", "duplicated", "reordered"}`` as Python ints (``FaultInjector.counts``'s form).
``send_injected(fd, tx, tx_len, addrs, n, results, inj)``
    ``send_rows``'s arguments and meaning: row ``i`` of ``tx`` (``tx_len[i]`` bytes) to ``addrs[i]``
    (``fastsock.sockaddr``) for ``i < n``, without waiting. ``results[i]``: 1 if row ``i`` itself went out
    in this call (its first send or its duplicate), 0 if not (dropped, held back, or the socket refused it).
    Returns how many datagrams went out, duplicates and released held ones included (``FaultInjector.send``'s
    return summed over the rows), so it can exceed ``n``. Needs ``n <= n_dest`` (not checked, as
    ``send_rows`` does not check its arrays). A row that is to be held back but does not fit ``held``
    (longer than ``row_bytes``, or empty: length 0 means "none held") is sent once instead, with no duplicate
    draw, and is not counted as reordered. With all three probabilities 0 and nothing held for rows
    ``< n`` it is ``send_rows`` exactly (the same ``sendto`` calls, no draw); a datagram still held when the
    probabilities are set to 0 is released by the rule above (drawing, with no fault possible).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..jit import kernel
from .fastsock import _SOCKADDR_IN, MSG_DONTWAIT, _sendto, send_rows

_MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15  # splitmix64's increment; also the state used for the one seed that mixes to 0
_XS_MUL = np.uint64(0x2545F4914F6CDD1D)  # xorshift64*'s output multiplier
_S12, _S25, _S27, _S11 = np.uint64(12), np.uint64(25), np.uint64(27), np.uint64(11)
_TWO_M53 = 1.0 / 9007199254740992.0  # 2**-53
_LOSS, _DUPLICATE, _REORDER = 0, 1, 2            # probs
_DROPPED, _DUPLICATED, _REORDERED = 0, 1, 2      # counts


class Injector(NamedTuple):
    """The compiled fault injector's state (the module docstring has the contract)."""

    probs: np.ndarray     # float64 (3,): loss, duplicate, reorder
    rng: np.ndarray       # uint64 (1,): xorshift64* state, never 0
    held: np.ndarray      # uint8 (n_dest, row_bytes): the datagram held back per destination
    held_len: np.ndarray  # int64 (n_dest,): its length, 0 = none held
    counts: np.ndarray    # int64 (3,): dropped, duplicated, reordered


def _seed_state(seed: int) -> int:
    """The generator's first state for ``seed``: splitmix64's first output (a bijection of the seed, so
    neighbouring seeds give unrelated streams); the one seed that mixes to 0, xorshift's fixed point, gets
    a nonzero state instead."""
    z = (int(seed) + _GOLDEN) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    z ^= z >> 31
    return z if z else _GOLDEN


def new_injector(loss: float, duplicate: float, reorder: float, seed: int, n_dest: int,
                 row_bytes: int) -> Injector:
    """An injector with these probabilities per datagram for ``n_dest`` destinations of rows of up to
    ``row_bytes`` bytes, its generator seeded with ``seed``; nothing held, counts 0."""
    probs = np.array([loss, duplicate, reorder], dtype=np.float64)
    rng = np.array([_seed_state(seed)], dtype=np.uint64)
    return Injector(probs, rng, np.zeros((n_dest, row_bytes), dtype=np.uint8), np.zeros(n_dest, dtype=np.int64),
                    np.zeros(3, dtype=np.int64))


def no_injector(n_dest: int, row_bytes: int) -> Injector:
    """An injector that injects nothing: ``send_injected`` is then ``send_rows``."""
    return new_injector(0.0, 0.0, 0.0, 0, n_dest, row_bytes)


def injector_counts(inj: Injector) -> dict:
    """What ``inj`` did so far, as ``FaultInjector.counts`` reports it."""
    c = inj.counts
    return {"dropped": int(c[_DROPPED]), "duplicated": int(c[_DUPLICATED]), "reordered": int(c[_REORDERED])}


@kernel(inline=True)
def _uniform(rng):
    """One xorshift64* step of ``rng[0]``: a float in [0, 1) from the top 53 bits of its output."""
    x = rng[0]  # uint64 throughout: every operand below is uint64, so numba wraps and never goes to float
    x ^= x >> _S12
    x ^= x << _S25
    x ^= x >> _S27
    rng[0] = x
    return np.float64((x * _XS_MUL) >> _S11) * _TWO_M53


@kernel(inline=True)
def _send(fd, buf, length, addr):
    """``sendto`` without waiting: 1 sent, 0 not."""
    return 1 if _sendto(fd, buf.ctypes.data, length, MSG_DONTWAIT, addr.ctypes.data, _SOCKADDR_IN) >= 0 else 0


@kernel
def send_injected(fd, tx, tx_len, addrs, n, results, inj):
    """``send_rows`` with ``inj``'s faults (the module docstring has the contract). Returns how many datagrams
    went out."""
    probs, held, held_len = inj.probs, inj.held, inj.held_len
    loss, duplicate, reorder = probs[_LOSS], probs[_DUPLICATE], probs[_REORDER]
    if loss == 0.0 and duplicate == 0.0 and reorder == 0.0:
        pending = False  # a datagram held before the probabilities went to 0 still goes out by the rule
        for i in range(n):
            if held_len[i] != 0:
                pending = True
                break
        if not pending:
            return send_rows(fd, tx, tx_len, addrs, n, results)
    rng, counts = inj.rng, inj.counts
    row_bytes = held.shape[1]
    out = 0
    for i in range(n):
        if _uniform(rng) < loss:
            counts[_DROPPED] += 1
            results[i] = 0
            continue
        length = tx_len[i]
        row = tx[i]
        if held_len[i] == 0 and _uniform(rng) < reorder:
            if 0 < length <= row_bytes:
                dst = held[i]
                for b in range(length):
                    dst[b] = row[b]
                held_len[i] = length
                counts[_REORDERED] += 1
                results[i] = 0
                continue
            sent = _send(fd, row, length, addrs[i])  # cannot be held: sent on time instead (documented)
            results[i] = sent
            out += sent
            continue
        sent = _send(fd, row, length, addrs[i])
        again = 0
        if _uniform(rng) < duplicate:
            counts[_DUPLICATED] += 1
            again = _send(fd, row, length, addrs[i])
        results[i] = 1 if sent + again > 0 else 0
        out += sent + again
        if held_len[i] != 0:
            out += _send(fd, held[i], held_len[i], addrs[i])
            held_len[i] = 0
    return out
