"""The compiled law dispatch: one branch per built-in law, by ``LawSpec.law_id``.

The simulator's loop calls ``law_init`` / ``law_step`` with the law's id;
numba compiles (and caches) one loop that serves every law here. A law
without a branch runs on a copy of the loop (or of the controller's entry)
compiled for it alone (``for_law``), so a branch is an optimisation (on-disk
cache), not a requirement.
"""
from __future__ import annotations

import types

from numba import njit

from . import ch3_adaptive, ch4_robust, ch5_redundant
from .law import LawOutput, LawParams, LawState, PeerInputs

from ..jit import kernel


@kernel(inline=True)
def law_init(law_id, t, y, h, p, s):
    if law_id == 0:
        ch3_adaptive.init(t, y, h, p, s)
    elif law_id == 1:
        ch3_adaptive.init_velocity_form(t, y, h, p, s)
    elif law_id == 2 or law_id == 3:
        ch4_robust.init(t, y, h, p, s)
    elif law_id == 4:
        ch5_redundant.init(t, y, h, p, s)


@kernel(inline=True)
def law_step(law_id, t, y, h, peers, p, s, o):
    if law_id == 0:
        ch3_adaptive.step(t, y, h, peers, p, s, o)
    elif law_id == 1:
        ch3_adaptive.step_velocity_form(t, y, h, peers, p, s, o)
    elif law_id == 2:
        ch4_robust.step(t, y, h, peers, p, s, o)
    elif law_id == 3:
        ch4_robust.step_task(t, y, h, peers, p, s, o)
    elif law_id == 4:
        ch5_redundant.step(t, y, h, peers, p, s, o)



@kernel(inline=True)
def law_desired(law_id, t, p, s):
    """The law's ``desired`` (``LawSpec.desired``): the trajectory's part of a tick."""
    if law_id == 0 or law_id == 1:
        ch3_adaptive.desired(t, p, s)
    elif law_id == 2 or law_id == 3:
        ch4_robust.desired(t, p, s)
    elif law_id == 4:
        ch5_redundant.desired(t, p, s)


@kernel(inline=True)
def law_step_given_desired(law_id, t, y, h, peers, p, s, o):
    """``law_step`` after ``law_desired`` (``LawSpec.step_given_desired``)."""
    if law_id == 0:
        ch3_adaptive.step_given_desired(t, y, h, peers, p, s, o)
    elif law_id == 1:
        ch3_adaptive.step_velocity_form_given_desired(t, y, h, peers, p, s, o)
    elif law_id == 2:
        ch4_robust.step_given_desired(t, y, h, peers, p, s, o)
    elif law_id == 3:
        ch4_robust.step_task_given_desired(t, y, h, peers, p, s, o)
    elif law_id == 4:
        ch5_redundant.step_given_desired(t, y, h, peers, p, s, o)


@njit(cache=True)
def law_step_flat(law_id, t, y, h, peer_e, peer_ef, delta, k3, k4,
                  kind, geometry, des_offset, des_terms, gains, gamma_theta, alpha, subtask, theta_hat0, b_hat0, phi,
                  gam, xf, e0, ye0, acc_th, acc_s, des, reg, vec, mat, e, ef, rf, x, theta_hat, b_hat, force, tau):
    """``law_step`` with the records' fields as arguments: the live controller's entry from Python.

    Calling a compiled function with four NamedTuples from Python costs ~4 us more per call than
    with their arrays as plain arguments (numba types a tuple in Python, an array on its fast path;
    measured: 14-15.7 us against 10.4-10.7 us per controller step, ch3_sim agent 1). The fields
    are in the records' order (``control.law``).
    """
    law_step(law_id, t, y, h, PeerInputs(peer_e, peer_ef, delta, k3, k4),
             LawParams(kind, geometry, des_offset, des_terms, gains, gamma_theta, alpha, subtask, theta_hat0,
                       b_hat0, phi, gam),
             LawState(xf, e0, ye0, acc_th, acc_s, des, reg, vec, mat), LawOutput(e, ef, rf, x, theta_hat, b_hat, force, tau))


_copies: dict = {}


def recompiled(fn, suffix: str, replace: dict, **jit_options):
    """A copy of the compiled function ``fn`` whose global names in ``replace`` refer to other objects
    (the same code with other globals; compiled in this process, not cached)."""
    key = (fn, suffix, tuple(sorted((k, id(v)) for k, v in replace.items())), tuple(sorted(jit_options.items())))
    copy = _copies.get(key)
    if copy is None:
        py = fn.py_func
        g = dict(py.__globals__, **replace)
        copy = njit(**jit_options)(types.FunctionType(py.__code__, g, f"{py.__name__}_{suffix}", py.__defaults__,
                                                      py.__closure__))
        _copies[key] = (copy, tuple(replace.values()))  # keeps the replacements alive for their ids
        return copy
    return copy[0]


def for_law(fn, spec, **jit_options):
    """``fn`` (a compiled function that calls ``law_init``/``law_step``) for ``spec``: ``fn`` itself for a law
    with a branch here, else a copy of ``fn`` whose ``law_init``/``law_step`` call that law's kernels."""
    if spec.law_id >= 0:
        return fn
    key = (spec.name, spec.init, spec.step)
    entries = _copies.get(key)
    if entries is None:
        init_, step_ = spec.init, spec.step

        @njit
        def plugin_init(law_id, t, y, h, p, s):
            init_(t, y, h, p, s)

        @njit
        def plugin_step(law_id, t, y, h, peers, p, s, o):
            step_(t, y, h, peers, p, s, o)

        entries = _copies[key] = (plugin_init, plugin_step)
    return recompiled(fn, spec.name, {"law_init": entries[0], "law_step": entries[1]}, **jit_options)
