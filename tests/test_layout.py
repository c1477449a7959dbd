"""The package's layout: calls go one way.

The import graph of ``elsync_rt`` and ``devices`` is read from the source (every ``import``, at module
level or inside a function), at two levels: modules, and units (a subpackage of ``elsync_rt`` such as
``sim``, a top-level module such as ``config``, and ``devices`` as a whole). Neither level has a cycle,
and each unit imports only the units below it (``ALLOWED``), so that from the bottom up:

    jit, paths, metrics, log, models, net, devices   import nothing of the package (models, net: jit; net: paths)
    control     models
    modelfile   a device's identified model file (models, paths)
    config      control, models, devices, modelfile, paths
    sim         the offline simulator and its sweep, over config, control, models, net, log, metrics
    live        the live view, over config and log
    runtime     the live agent, over config, control, models, net, log, live, devices, metrics (never sim)
    analysis    figures, replays, reproduction, over all of the above but live
    ident       excitation and identification of a device's model, over runtime and sim
    tune        gain tuning over the simulator, and analysis's gain check
    bench, cli  at the top

``elsync_rt.jit`` relies on part of it: ``models`` is a leaf (its compiled code calls ``models`` only) and
``log`` is self-contained (it imports nothing else of the package).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("elsync_rt", "devices")

#: unit -> the units it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "elsync_rt": {"jit"},  # elsync_rt/__init__.py installs the cache locator
    "jit": set(),
    "paths": set(),
    "metrics": set(),
    "log": set(),
    "models": {"jit"},
    "net": {"jit", "paths"},  # paths: the reading of a key file
    "devices": set(),
    "control": {"models", "jit"},
    "modelfile": {"models", "paths"},
    "config": {"control", "models", "devices", "modelfile", "paths"},
    "sim": {"config", "control", "models", "net", "log", "metrics", "jit"},
    "live": {"config", "log"},
    "runtime": {"config", "control", "models", "net", "log", "live", "devices", "jit", "metrics"},
    "analysis": {"config", "control", "models", "log", "metrics", "sim", "runtime", "paths"},
    "bench": {"config", "net", "runtime", "sim", "paths"},
    "ident": {"config", "devices", "log", "models", "modelfile", "runtime", "sim", "jit"},
    "tune": {"analysis", "config", "devices", "models", "modelfile", "sim", "jit"},
    "cli": {"analysis", "bench", "config", "control", "devices", "ident", "jit", "live", "log", "metrics",
            "modelfile", "models", "net", "paths", "runtime", "sim", "tune"},
}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules) -> str | None:
    """The module of ``modules`` that ``name`` (a module, or a name inside one) is, or lies in."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, dict[str, int]]:
    """Module -> {imported module of the packages: line of the first such import}."""
    modules = _modules()
    graph: dict[str, dict[str, int]] = {}
    for mod, path in modules.items():
        here = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = here
                    for _ in range(node.level - 1):
                        pkg = pkg.rpartition(".")[0]
                    base = f"{pkg}.{base}" if base else pkg
                # ``from pkg import mod`` imports the module pkg.mod; ``from mod import name``, mod
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                r = _resolve(t, modules)
                if r is not None and r != mod:
                    edges.setdefault(r, node.lineno)
        graph[mod] = edges
    return graph


def unit(mod: str) -> str:
    """``elsync_rt.sim.engine`` -> ``sim``; ``elsync_rt.config`` -> ``config``; ``devices.sim`` -> ``devices``."""
    parts = mod.split(".")
    if parts[0] != "elsync_rt":
        return parts[0]
    return parts[1] if len(parts) > 1 else "elsync_rt"


def unit_graph(graph) -> dict[tuple[str, str], list[str]]:
    """(unit, imported unit) -> the imports that make the arrow, as ``module:line -> module``."""
    out: dict[tuple[str, str], list[str]] = {}
    for mod, edges in graph.items():
        for target, line in edges.items():
            a, b = unit(mod), unit(target)
            if a != b:
                out.setdefault((a, b), []).append(f"{mod}:{line} -> {target}")
    return out


def cycles(edges) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    succ: dict[str, list[str]] = {}
    for a, b in edges:
        succ.setdefault(a, []).append(b)
        succ.setdefault(b, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(succ):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def _why(arrows, comp) -> str:
    return "; ".join(w for (a, b), ws in sorted(arrows.items()) if a in comp and b in comp for w in ws)


def test_the_graph_sees_function_local_and_relative_imports(graph):
    assert "elsync_rt.config" in graph["elsync_rt.runtime.agent"]  # from ..config import ...
    assert "elsync_rt.analysis.sweepplot" in graph["elsync_rt.cli"]  # inside cmd_sweep
    assert "elsync_rt.models.planar2" in graph["elsync_rt.models"]  # from . import planar2


def test_no_module_imports_itself_back(graph):
    arrows = {(a, b): [f"{a}:{line} -> {b}"] for a, edges in graph.items() for b, line in edges.items()}
    found = cycles(arrows)
    assert not found, "import cycles between modules: " + " | ".join(_why(arrows, c) for c in found)


def test_no_cycle_between_subpackages(graph):
    arrows = unit_graph(graph)
    found = cycles(arrows)
    assert not found, "import cycles between units: " + " | ".join(_why(arrows, c) for c in found)


def test_every_unit_has_its_place(graph):
    units = {unit(m) for m in graph}
    assert units == set(ALLOWED), f"units not in ALLOWED: {sorted(units - set(ALLOWED))}; " \
                                  f"gone: {sorted(set(ALLOWED) - units)}"


def test_each_unit_imports_only_what_lies_below_it(graph):
    wrong = [f"{a} -> {b} ({'; '.join(ws)})" for (a, b), ws in sorted(unit_graph(graph).items())
             if b not in ALLOWED.get(a, set())]
    assert not wrong, "imports against the layering: " + " | ".join(wrong)


def test_allowed_is_itself_one_way():
    assert not cycles({(a, b): [] for a, bs in ALLOWED.items() for b in bs})


@pytest.mark.parametrize("low, high", [
    ("runtime", "sim"),       # the live agent (and its simulated device) never runs the offline simulator
    ("sim", "analysis"),      # the simulator's sweep does not draw its figures
    ("config", "sim"),        # the config key syntax is config's own
    ("control", "config"),    # laws know models, not configs
    ("log", "live"),          # the log writer's live tee is the log's
    ("models", "control"),
])
def test_named_directions(graph, low, high):
    assert (low, high) not in unit_graph(graph), unit_graph(graph)[(low, high)]


def test_models_is_a_leaf_as_the_numba_cache_assumes(graph):
    """``elsync_rt.jit``: a compiled function of ``models`` depends on ``models`` only; ``log``'s on ``log``."""
    for mod, edges in graph.items():
        for target in edges:
            if unit(mod) == "models":
                assert unit(target) in ("models", "jit"), f"{mod} imports {target}"
            if unit(mod) == "log":
                assert unit(target) == "log", f"{mod} imports {target}"


def test_devices_imports_nothing_of_elsync_rt(graph):
    bad = [f"{m} -> {t}" for m, edges in graph.items() if m.startswith("devices") for t in edges
           if not t.startswith("devices")]
    assert not bad, bad
