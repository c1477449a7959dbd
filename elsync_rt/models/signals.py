"""Smooth time signals with exact derivatives: desired trajectories and delays.

A vector signal of dimension ``d`` is a per-component offset plus a sum of
terms; each term belongs to one component and is

    amp * sin(freq * t + phase) * (1 - exp(-ramp * t**3))     (ramp > 0)
    amp * sin(freq * t + phase)                                (ramp == 0)

which covers every trajectory of the thesis ((3.37), (3.41), (4.39), (5.28):
a cosine is a sine with phase pi/2) and the delays ``T_ij(t) = c + a sin(w t)``.
Users write new ones in YAML as data (see ``config.py``); nothing is ever
evaluated as code.

Packed form, shared by the live loop and the simulator (numba-friendly):
``offset`` (d,) and ``terms`` (K, 5) with columns TERM_* below.
"""
from __future__ import annotations

import numpy as np

from ..jit import kernel

TERM_COMPONENT = 0
TERM_AMP = 1
TERM_FREQ = 2  # rad/s
TERM_PHASE = 3  # rad
TERM_RAMP = 4  # 1/s^3
TERM_WIDTH = 5


@kernel
def eval_signal(t, offset, terms, out):
    """Value and first three time derivatives at ``t`` into ``out`` (4, d).

    Row r of ``out`` is the r-th derivative. Exact (product rule on the
    sine and the ramp ``g = 1 - exp(-c t^3)``), because the adaptive law needs
    ``d/dt Y(q_d, q_d', q_d'')`` and so ``q_d'''``.
    """
    d = offset.shape[0]
    for c in range(d):
        out[0, c] = offset[c]
        out[1, c] = 0.0
        out[2, c] = 0.0
        out[3, c] = 0.0
    for k in range(terms.shape[0]):
        c = int(terms[k, TERM_COMPONENT])
        a = terms[k, TERM_AMP]
        w = terms[k, TERM_FREQ]
        ph = terms[k, TERM_PHASE]
        ramp = terms[k, TERM_RAMP]
        sn = np.sin(w * t + ph)
        cs = np.cos(w * t + ph)
        s0 = a * sn
        s1 = a * w * cs
        s2 = -a * w * w * sn
        s3 = -a * w * w * w * cs
        if ramp > 0.0:
            h = np.exp(-ramp * t * t * t)
            g0 = 1.0 - h
            g1 = 3.0 * ramp * t * t * h
            g2 = (6.0 * ramp * t - 9.0 * ramp * ramp * t ** 4) * h
            g3 = (6.0 * ramp - 54.0 * ramp * ramp * t ** 3 + 27.0 * ramp ** 3 * t ** 6) * h
            out[0, c] += s0 * g0
            out[1, c] += s1 * g0 + s0 * g1
            out[2, c] += s2 * g0 + 2.0 * s1 * g1 + s0 * g2
            out[3, c] += s3 * g0 + 3.0 * s2 * g1 + 3.0 * s1 * g2 + s0 * g3
        else:
            out[0, c] += s0
            out[1, c] += s1
            out[2, c] += s2
            out[3, c] += s3


@kernel
def eval_scalar(t, offset0, terms):
    """Value of a scalar signal (a delay) at ``t``; derivatives not needed."""
    v = offset0
    for k in range(terms.shape[0]):
        a = terms[k, TERM_AMP]
        w = terms[k, TERM_FREQ]
        ph = terms[k, TERM_PHASE]
        ramp = terms[k, TERM_RAMP]
        s = a * np.sin(w * t + ph)
        if ramp > 0.0:
            s *= 1.0 - np.exp(-ramp * t * t * t)
        v += s
    return v


def evaluate(offset: np.ndarray, terms: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Values and derivatives over many times, shape (len(times), 4, d). For tools and tests."""
    out = np.empty((len(times), 4, len(offset)))
    for i, t in enumerate(times):
        eval_signal(float(t), offset, terms, out[i])
    return out


def rate_bound(terms: np.ndarray) -> float:
    """An upper bound of sup |dT/dt| for a scalar signal without ramps: sum |amp * freq|.

    Exact for a single sinusoid, which is what every thesis delay is.
    """
    return float(np.sum(np.abs(terms[:, TERM_AMP] * terms[:, TERM_FREQ]))) if len(terms) else 0.0


def lower_bound(offset0: float, terms: np.ndarray) -> float:
    """A lower bound of a scalar signal without ramps: offset - sum |amp|."""
    return float(offset0 - np.sum(np.abs(terms[:, TERM_AMP]))) if len(terms) else float(offset0)
