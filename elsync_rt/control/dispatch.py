"""The compiled law dispatch: the built-in laws by ``LawSpec.law_id``.

``law_init`` / ``law_step`` (and the trajectory-sharing pair) take the law's id. In compiled code whose
``law_id`` is a literal (the simulator's loop: ``numba.literally``, called through ``jit.specialized``)
they are that law's kernels alone, so a loop is compiled, and cached, per law: a first run compiles the
law it runs, and a run after an edit of a law recompiles the loop of the law it runs, not every law's
(each is recompiled when it is next used). With an id known
only at run time they branch over every built-in law (the controller's entry from Python). A law without
a branch (a plug-in) runs on a copy of the loop (or of the controller's entry) compiled for it alone
(``for_law``), so a branch is an optimisation (on-disk cache), not a requirement; the live tick runs on
such a copy for every law (``law_copy``).
"""
from __future__ import annotations

import hashlib
import os
import re
import types

from numba import njit
from numba.core import types as nbtypes
from numba.extending import overload

from . import ch3_adaptive, ch4_robust, ch5_redundant
from .law import LawOutput, LawParams, LawState, PeerInputs

from ..jit import PACKAGE_PREFIXES, kernel


# One branch per built-in law, for a ``law_id`` known only at run time (and for calls from Python). Cached
# functions of their own, called, not inlined: every caller (the live tick, the controller's entry from Python,
# a replay's re-run) loads the same compiled branches from the cache, where inlined each caller compiled all
# five laws again (about 20 s apiece on a cold cache); a call passing the records costs well under a microsecond.
@kernel
def _law_init_branches(law_id, t, y, h, p, s):
    if law_id == 0:
        ch3_adaptive.init(t, y, h, p, s)
    elif law_id == 1:
        ch3_adaptive.init_velocity_form(t, y, h, p, s)
    elif law_id == 2 or law_id == 3:
        ch4_robust.init(t, y, h, p, s)
    elif law_id == 4:
        ch5_redundant.init(t, y, h, p, s)


@kernel
def _law_step_branches(law_id, t, y, h, peers, p, s, o):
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



@kernel
def _law_desired_branches(law_id, t, p, s):
    """``law_desired``'s branches."""
    if law_id == 0 or law_id == 1:
        ch3_adaptive.desired(t, p, s)
    elif law_id == 2 or law_id == 3:
        ch4_robust.desired(t, p, s)
    elif law_id == 4:
        ch5_redundant.desired(t, p, s)


@kernel
def _law_step_given_desired_branches(law_id, t, y, h, peers, p, s, o):
    """``law_step_given_desired``'s branches."""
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


#: each built-in law's kernels by ``law_id`` (``LawSpec.law_id``, the registry's order)
_INIT = (ch3_adaptive.init, ch3_adaptive.init_velocity_form, ch4_robust.init, ch4_robust.init, ch5_redundant.init)
_STEP = (ch3_adaptive.step, ch3_adaptive.step_velocity_form, ch4_robust.step, ch4_robust.step_task,
         ch5_redundant.step)
_DESIRED = (ch3_adaptive.desired, ch3_adaptive.desired, ch4_robust.desired, ch4_robust.desired,
            ch5_redundant.desired)
_STEP_GIVEN_DESIRED = (ch3_adaptive.step_given_desired, ch3_adaptive.step_velocity_form_given_desired,
                       ch4_robust.step_given_desired, ch4_robust.step_task_given_desired,
                       ch5_redundant.step_given_desired)


def law_init(law_id, t, y, h, p, s):
    """The law's ``init`` (``LawSpec.init``). Compiled code with a literal ``law_id`` (``numba.literally``)
    compiles that law's kernel alone; with any other ``law_id``, a branch per law."""
    _law_init_branches(law_id, t, y, h, p, s)


def law_step(law_id, t, y, h, peers, p, s, o):
    """The law's ``step`` (``LawSpec.step``), as ``law_init``."""
    _law_step_branches(law_id, t, y, h, peers, p, s, o)


def law_desired(law_id, t, p, s):
    """The law's ``desired`` (``LawSpec.desired``): the trajectory's part of a tick, as ``law_init``."""
    _law_desired_branches(law_id, t, p, s)


def law_step_given_desired(law_id, t, y, h, peers, p, s, o):
    """``law_step`` after ``law_desired`` (``LawSpec.step_given_desired``), as ``law_init``."""
    _law_step_given_desired_branches(law_id, t, y, h, peers, p, s, o)


def _literal_law(law_id):
    """The built-in law a literal ``law_id`` names, or None (a value known only at run time)."""
    if isinstance(law_id, nbtypes.IntegerLiteral) and 0 <= law_id.literal_value < len(_STEP):
        return law_id.literal_value
    return None


# Calls, not inline="always": inlined at numba's typed level, the simulator's records came out unwritten (all
# zeros) for ch3_exp and for a plug-in law's copy; as calls, LLVM still inlines the law into the loop.
@overload(law_init, prefer_literal=True, jit_options={"_nrt": False})
def _law_init_compiled(law_id, t, y, h, p, s):
    lit = _literal_law(law_id)
    fn = _INIT[lit] if lit is not None else None
    if fn is not None:
        return lambda law_id, t, y, h, p, s: fn(t, y, h, p, s)
    return lambda law_id, t, y, h, p, s: _law_init_branches(law_id, t, y, h, p, s)


@overload(law_step, prefer_literal=True, jit_options={"_nrt": False})
def _law_step_compiled(law_id, t, y, h, peers, p, s, o):
    lit = _literal_law(law_id)
    fn = _STEP[lit] if lit is not None else None
    if fn is not None:
        return lambda law_id, t, y, h, peers, p, s, o: fn(t, y, h, peers, p, s, o)
    return lambda law_id, t, y, h, peers, p, s, o: _law_step_branches(law_id, t, y, h, peers, p, s, o)


@overload(law_desired, prefer_literal=True, jit_options={"_nrt": False})
def _law_desired_compiled(law_id, t, p, s):
    lit = _literal_law(law_id)
    fn = _DESIRED[lit] if lit is not None else None
    if fn is not None:
        return lambda law_id, t, p, s: fn(t, p, s)
    return lambda law_id, t, p, s: _law_desired_branches(law_id, t, p, s)


@overload(law_step_given_desired, prefer_literal=True, jit_options={"_nrt": False})
def _law_step_given_desired_compiled(law_id, t, y, h, peers, p, s, o):
    lit = _literal_law(law_id)
    fn = _STEP_GIVEN_DESIRED[lit] if lit is not None else None
    if fn is not None:
        return lambda law_id, t, y, h, peers, p, s, o: fn(t, y, h, peers, p, s, o)
    return lambda law_id, t, y, h, peers, p, s, o: _law_step_given_desired_branches(law_id, t, y, h, peers, p, s,
                                                                                    o)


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


def recompiled(fn, suffix: str, replace: dict, *, cache_key: str | None = None, **jit_options):
    """A copy of the compiled function ``fn`` whose global names in ``replace`` refer to other objects
    (the same code with other globals). Compiled in this process, not cached, unless ``cache_key`` names
    the replacements' code (``plugin_digest``): then numba's on-disk cache keeps it under a name of its own,
    ``<fn>__<suffix>_<cache_key>``, next to ``fn``'s (and ``fn``'s file and what it calls stamp it, as
    ``fn``), so other processes and later runs load it."""
    key = (fn, suffix, cache_key, tuple(sorted((k, id(v)) for k, v in replace.items())),
           tuple(sorted(jit_options.items())))
    copy = _copies.get(key)
    if copy is None:
        py = fn.py_func
        g = dict(py.__globals__, **replace)
        name = f"{py.__name__}_{suffix}"
        f = types.FunctionType(py.__code__, g, name, py.__defaults__, py.__closure__)
        if cache_key is not None:
            f.__qualname__ = re.sub(r"\W", "_", f"{py.__qualname__}__{suffix}_{cache_key}")
            jit_options = dict(jit_options, cache=True)
        copy = njit(**jit_options)(f)
        _copies[key] = (copy, tuple(replace.values()))  # keeps the replacements alive for their ids
        return copy
    return copy[0]


_digests: dict = {}


def copy_for(fn, spec, replace: dict, **jit_options):
    """``recompiled`` for the law ``spec``, cached under its code's digest (``plugin_digest``; a built-in
    law's files are the package's, so its digest is of its name and the package's stamps cover its code)."""
    return recompiled(fn, spec.name, replace, cache_key=plugin_digest(spec), **jit_options)


def plugin_digest(spec) -> str:
    """A digest of a plug-in law's code, the key of its cached copies (``recompiled``): ``code_digest`` of its
    name and its kernels."""
    return code_digest(spec.name, (spec.init, spec.step))


def code_digest(name: str, roots) -> str:
    """A digest of the code outside the package that the compiled functions ``roots`` run, under ``name``:
    the source files that define them and the compiled functions they call, followed through their globals
    and through the modules they use from their own directories; the package's own files are left to the
    package's stamps (``jit``). An edit to any of those files gives a new digest (new copies, compiled once).
    Once per process and key (sources do not change under a running process in a way its code follows)."""
    key = (name, *roots)
    if key in _digests:
        return _digests[key]
    seen, files, todo = set(), set(), list(roots)
    while todo:
        obj = todo.pop()
        if isinstance(obj, types.ModuleType):
            path = getattr(obj, "__file__", None)
            if path is None or id(obj) in seen:
                continue
            seen.add(id(obj))
            path = os.path.abspath(path)
            if not path.startswith(PACKAGE_PREFIXES) and any(path.startswith(d + os.sep) for d in _plugin_dirs(files)):
                files.add(path)
                todo.extend(vars(obj).values())
            continue
        py = getattr(obj, "py_func", None)
        if py is None or id(py) in seen:
            continue
        seen.add(id(py))
        path = os.path.abspath(py.__code__.co_filename)
        if path.startswith(PACKAGE_PREFIXES) or not os.path.isfile(path):
            continue
        files.add(path)
        todo.extend(py.__globals__.values())
        todo.extend(c.cell_contents for c in (py.__closure__ or ()))
    h = hashlib.sha256(name.encode())
    for text in sorted(_read(path) for path in files):   # by content: the same code moved is the same code
        h.update(text + b"\0")
    digest = _digests[key] = h.hexdigest()[:16]
    return digest


def _read(path: str) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


def _plugin_dirs(files) -> set:
    return {os.path.dirname(p) for p in files}


def for_law(fn, spec, **jit_options):
    """``fn`` (a compiled function that calls ``law_init``/``law_step``) for ``spec``: ``fn`` itself for a law
    with a branch here (the branch, or a literal ``law_id``, picks its kernels), else ``law_copy``."""
    if spec.law_id >= 0:
        return fn
    return law_copy(fn, spec, **jit_options)


def law_copy(fn, spec, **jit_options):
    """A copy of ``fn`` whose ``law_init``/``law_step`` (and ``law_desired``/``law_step_given_desired``)
    call ``spec``'s kernels alone, cached under its digest (``copy_for``): the live tick's, for any law,
    so a first run compiles the law it runs and no other (built-in laws too: the branch over all five
    made the live tick and loop about a third larger to compile, ``runtime.precompile``)."""
    key = (spec.name, spec.init, spec.step, spec.desired, spec.step_given_desired)
    entries = _copies.get(key)
    if entries is None:
        init_, step_ = spec.init, spec.step

        @njit
        def law_init_of(law_id, t, y, h, p, s):
            init_(t, y, h, p, s)

        @njit
        def law_step_of(law_id, t, y, h, peers, p, s, o):
            step_(t, y, h, peers, p, s, o)

        entries = (law_init_of, law_step_of, _no_desired, _no_step)  # no trajectory share (``LawSpec.desired``)
        if spec.desired is not None:
            desired_, given_ = spec.desired, spec.step_given_desired

            @njit
            def law_desired_of(law_id, t, p, s):
                desired_(t, p, s)

            @njit
            def law_step_given_desired_of(law_id, t, y, h, peers, p, s, o):
                given_(t, y, h, peers, p, s, o)

            entries = (law_init_of, law_step_of, law_desired_of, law_step_given_desired_of)
        _copies[key] = entries
    # one law: no branches to prune (``numba.literally``)
    return copy_for(fn, spec, {"law_init": entries[0], "law_step": entries[1], "law_desired": entries[2],
                               "law_step_given_desired": entries[3], "literally": not_literal}, **jit_options)


@njit(inline="always")
def _no_desired(law_id, t, p, s):
    pass


@njit(inline="always")
def _no_step(law_id, t, y, h, peers, p, s, o):
    pass


@njit(inline="always")
def not_literal(x):
    """``numba.literally`` in a plug-in law's copy: it has no branches to prune, and is compiled once."""
    return x
