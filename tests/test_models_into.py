"""The allocation-free ``<name>_into(..., out)`` twins of the model functions.

For each model function ``f`` of touch2, planar3 and touch3 (and of planar2,
for the functions that have a twin there), ``f_into`` writing into an ``out``
prefilled with NaN must give exactly (bit for bit) ``f``'s result: NaN left
anywhere means an element was not written, any other difference a change of
arithmetic. ``out`` is reused across the random inputs, as a compiled loop
reuses it.
"""
from __future__ import annotations

import inspect

import numpy as np
import pytest

from elsync_rt.models import planar2, planar3, touch2, touch3

NAMES = ("mass", "mass_partials", "coriolis", "friction", "gravity", "regressor", "regressor_dot",
         "fk", "jacobian", "jacobian_dir")
N_INPUTS = 50


def _cases():
    cases = []
    for mod in (touch2, planar3, touch3):
        for name in NAMES:
            if hasattr(mod, name):
                cases.append((mod, name))
    if any(hasattr(planar2, name + "_into") for name in NAMES):
        cases += [(planar2, name) for name in NAMES if hasattr(planar2, name + "_into")]
    return cases


CASES = _cases()


def _arg_size(mod, arg):
    if arg in ("q", "qd", "qdd", "qddd", "v"):
        return mod.N_DOF
    if arg == "th":
        return mod.N_PARAMS
    if arg == "geo":
        return len(mod.GEOMETRY_NAMES)
    raise AssertionError(f"{mod.__name__}: unexpected argument {arg!r}")


def _random_args(mod, argnames, rng):
    args = []
    for arg in argnames:
        n = _arg_size(mod, arg)
        if arg == "th":
            a = np.asarray(mod.DEFAULT_PARAMS, dtype=np.float64) * rng.uniform(0.5, 1.5, n)
        elif arg == "geo":
            a = np.asarray(mod.DEFAULT_GEOMETRY, dtype=np.float64) * rng.uniform(0.5, 1.5, n)
        elif arg == "q":
            a = rng.uniform(-np.pi, np.pi, n)
        else:
            a = rng.normal(0.0, 2.0, n)
        args.append(a)
    return args


@pytest.mark.parametrize("mod, name", CASES, ids=[f"{m.__name__.rsplit('.', 1)[-1]}.{n}" for m, n in CASES])
def test_into_equals_allocating(mod, name):
    f = getattr(mod, name)
    f_into = getattr(mod, name + "_into")   # the three owned modules must have every twin
    argnames = list(inspect.signature(f.py_func).parameters)
    into_args = list(inspect.signature(f_into.py_func).parameters)
    assert into_args[:-1] == argnames
    if mod is not planar2:   # planar2 is another module's; only its results are checked here
        assert into_args[-1] == "out"
    assert f_into.__doc__ and "no allocation" in f_into.__doc__
    rng = np.random.default_rng(20260513)
    out = None
    for _ in range(N_INPUTS):
        args = _random_args(mod, argnames, rng)
        want = f(*args)
        assert want.dtype == np.float64
        if out is None:
            out = np.empty(want.shape)
        assert out.shape == want.shape
        out[...] = np.nan
        assert f_into(*args, out) is None
        assert np.array_equal(out, want), (name, args, out, want)
        # a reused ``out`` holding stale non-zero values: zeros must be rewritten too
        out[...] = 1.0e300
        f_into(*args, out)
        assert np.array_equal(out, want)


def test_every_listed_function_has_a_twin():
    for mod in (touch2, planar3, touch3):
        for name in NAMES:
            if hasattr(mod, name):
                assert hasattr(mod, name + "_into"), f"{mod.__name__}.{name}_into missing"
    for name in ("mass", "coriolis", "friction", "gravity", "regressor", "regressor_dot"):
        assert hasattr(touch2, name)
    for mod in (planar3, touch3):
        for name in NAMES:
            assert hasattr(mod, name)


def test_planar2_twins_tested_if_present():
    twins = [n for n in NAMES if hasattr(planar2, n + "_into")]
    if not twins:
        pytest.skip("planar2 has no _into functions (yet)")
    assert {(planar2, n) for n in twins} <= set(CASES)
