"""A first run says what it compiles (once), and the cache checks behind it are right both ways."""
from __future__ import annotations

import os
import subprocess
import sys

from conftest import CONFIGS, ROOT, simulated

_COLD_PROBE = """
import sys
from elsync_rt import config
from elsync_rt.cli import _say_if_cold_sim
from elsync_rt.runtime.precompile import cold
_say_if_cold_sim(config.load(sys.argv[1]))
print("tick cold:", cold(config.load(sys.argv[1]).spec), file=sys.stderr)
"""


def test_an_empty_cache_is_cold_and_the_sim_says_it_compiles_once(tmp_path):
    """With numba's cache elsewhere and empty, ``elsync sim`` announces the compile (the check compiles
    nothing: it reads the cache's index files)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    r = subprocess.run([sys.executable, "-c", _COLD_PROBE, str(CONFIGS / "ch3_sim.yaml")], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "compiling the simulator's loop for the law adaptive on the planar2 model (first run only" in r.stderr
    assert "tick cold: True" in r.stderr
    assert not list((tmp_path / "empty").rglob("engine.*.nbc"))  # the simulator's loop was not compiled


def test_a_cached_simulator_is_not_announced(capsys):
    from elsync_rt import config, jit
    from elsync_rt.cli import _say_if_cold_sim
    from elsync_rt.sim import engine

    simulated("ch3_sim")  # compiled (or loaded) and on disk
    assert jit.cached(engine._simulate) and engine.loop_is_cached(config.load(CONFIGS / "ch3_sim.yaml"))
    _say_if_cold_sim(config.load(CONFIGS / "ch3_sim.yaml"))
    assert "compiling" not in capsys.readouterr().err


def test_the_simulators_loop_is_cached_per_law_and_model():
    """The loop is compiled by the law's id and the model's kind (``jit.specialized``): the cache check asks for
    that version, not for any version of the loop."""
    from elsync_rt import config, jit
    from elsync_rt.sim import engine

    simulated("ch3_sim")
    scen = config.load(CONFIGS / "ch3_sim.yaml")
    law, kind = scen.spec.law_id, scen.model_info.kind
    assert jit.cached(engine._simulate, {0: law, 6: kind})
    assert not jit.cached(engine._simulate, {0: law, 6: 99})  # no model has kind 99
    assert not jit.cached(engine._simulate, {0: 99, 6: kind})


def test_precompile_shows_its_steps_on_a_cold_cache(monkeypatch):
    """``compile_kernels(progress=...)``: a headline, numbered steps and the end, when the cache is cold."""
    from elsync_rt import config
    from elsync_rt.runtime import precompile

    lines, cold = [], precompile.cold
    monkeypatch.setattr(precompile, "cold", lambda spec: True)
    monkeypatch.setattr(precompile, "_stderr_line", lines.append)
    scen = config.load(CONFIGS / "ch3_sim.yaml")
    precompile.compile_kernels(scen, progress="auto")
    assert lines[0].startswith("compiling the agents' 1 kHz tick for this machine (adaptive, 4 steps; first run")
    assert [ln.split("]")[0].strip() for ln in lines[1:-1]] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    # cold on 2 cores or more: the law's step and the samples' encoding in a second process, beside the drain,
    # the tick's other parts and the loop's
    assert ("in a second process the law and the samples' encoding" in lines[1]) == ((os.cpu_count() or 1) > 1)
    assert "later runs load it from the cache" in lines[-1]
    assert not cold(scen.spec)  # what it compiled is on disk


_RECORD_MODULE = '''
from typing import NamedTuple
import numpy as np
from numba import njit

class {name}(NamedTuple):
    values: np.ndarray

@njit(cache=True)
def total(rec):
    return rec.values.sum()
'''


def test_a_cache_index_naming_a_gone_record_class_is_read_as_stale(tmp_path):
    """numba's index pickles the signatures, record classes by name: after a record class is renamed, the old
    index cannot be unpickled. ``elsync_rt.jit`` reads it as stale (the kernel compiles again) instead of
    letting the load raise."""
    mod = tmp_path / "recmod.py"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}
    call = ("import elsync_rt.jit as j; j.install(); import numpy as np, recmod; "
            "print(recmod.total(recmod.{name}(np.ones(3))))")
    for name in ("Record", "Renamed"):
        mod.write_text(_RECORD_MODULE.format(name=name))
        r = subprocess.run([sys.executable, "-c", call.format(name=name)], capture_output=True, text=True, env=env,
                           timeout=120)
        assert r.returncode == 0 and r.stdout.strip() == "3.0", r.stderr[-2000:]
    assert list((tmp_path / "cache").rglob("recmod.total-*.nbi"))


_IMPORT_PROBE = """
import sys
import elsync_rt.cli, elsync_rt.log.async_writer, elsync_rt.log.liveforward, elsync_rt.log.writer
print("numba imported:", "numba" in sys.modules)
from elsync_rt.models import planar2
from numba.core import caching
impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
print("locator:", impl._locator_classes[0].__name__)
print("planar2.mass:", type(planar2.mass._cache._impl.locator).__name__)
"""


def test_numba_is_imported_only_by_what_compiles_and_then_the_tree_locator_is_first():
    """The CLI's entry and the log writer process's modules do not import numba (a writer process starts without
    it); the first compiled module imports it, and its cached kernels get the tree's cache locator."""
    r = subprocess.run([sys.executable, "-c", _IMPORT_PROBE], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["numba imported: False", "locator: PackageTreeLocator",
                                     "planar2.mass: PackageTreeLocator"], r.stdout
