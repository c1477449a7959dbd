"""The law registry: every law the runtime knows, by its config name.

The thesis's laws are registered here, one module per chapter:

    adaptive     ch3_adaptive   law (3.12) with the velocity-free updates (3.13)
    robust       ch4_robust     law (4.13)-(4.15), joint space
    robust_task  ch4_robust     law (4.13) in task space (4.7), a Cartesian force
    redundant    ch5_redundant  law (5.16) for redundant arms, (5.9), (5.15), (5.29)

To add a law: write its module (two kernels with the signatures of
``control.law`` and a ``LawSpec``), add it to ``BUILTIN`` below, and, for a
cached compiled simulator, one branch in ``control.dispatch``. A law
registered at run time with :func:`register` (a plug-in, or a test) runs
everywhere without the branch. ``ELSYNC_LAWS`` (a comma list of importable
module names) imports plug-in modules that register laws, so that agent
processes and CLI runs see them too.
"""
from __future__ import annotations

import importlib
import os

from . import ch3_adaptive, ch4_robust, ch5_redundant
from .law import Equation, LawSpec

BUILTIN = (ch3_adaptive.SPEC, ch4_robust.SPEC, ch4_robust.SPEC_TASK, ch5_redundant.SPEC)
PLUGINS_ENV = "ELSYNC_LAWS"

# equations every law implements, through the shared filter and sync terms
COMMON_EQUATIONS = (
    Equation("(3.2)-(3.3)", "velocity-free filter: e_f = p - (k1+1) e and the state equation of p, "
                            "discretized by exact zero-order hold", "elsync_rt.control.filters:filter_matrices"),
    Equation("(4.2)-(4.4)", "the same filter with the second state r_f (chapters 4 and 5)",
             "elsync_rt.control.filters:filter_matrices"),
    Equation("(3.2)", "filter output e_f and r_f from the filter state", "elsync_rt.control.filters:filter_output"),
    Equation("(3.12)", "synchronization sums over the delayed peer samples (also in (4.13), (5.16))",
             "elsync_rt.control.filters:sync_terms"),
)

_LAWS: dict[str, LawSpec] = {}
_plugins_loaded = False


def register(spec: LawSpec, *, replace: bool = False) -> LawSpec:
    """Make ``spec`` available under ``spec.name`` (config ``law:``); returns it."""
    if not isinstance(spec, LawSpec):
        raise TypeError(f"expected a LawSpec, got {type(spec).__name__}")
    if spec.name in _LAWS and not replace and _LAWS[spec.name] is not spec:
        raise ValueError(f"a law named {spec.name!r} is already registered")
    if spec.law_id >= 0 and any(s.law_id == spec.law_id and s.name != spec.name for s in _LAWS.values()):
        raise ValueError(f"law {spec.name}: law_id {spec.law_id} is taken")
    _LAWS[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    if any(s.name == name for s in BUILTIN):
        raise ValueError(f"{name} is a built-in law")
    _LAWS.pop(name, None)


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for mod in filter(None, (x.strip() for x in os.environ.get(PLUGINS_ENV, "").split(","))):
        importlib.import_module(mod)


def names() -> tuple[str, ...]:
    _load_plugins()
    return tuple(_LAWS)


def get(name: str) -> LawSpec:
    _load_plugins()
    try:
        return _LAWS[name]
    except KeyError:
        raise KeyError(f"unknown law {name!r} (known: {', '.join(_LAWS)})") from None


def specs() -> tuple[LawSpec, ...]:
    _load_plugins()
    return tuple(_LAWS.values())


for _spec in BUILTIN:
    register(_spec)


def _function(ref: str):
    """The object a ``module:function`` reference names."""
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def equations() -> list[tuple[Equation, str]]:
    """Every thesis equation the registered laws implement, with the law(s) using it, sorted by number."""
    rows: dict[tuple[str, str], list[str]] = {}
    for eq in COMMON_EQUATIONS:
        rows[(eq.number, eq.function)] = [eq, "all laws"]
    for spec in specs():
        for variant in (spec, spec.velocity_form):
            for eq in (variant.equations if variant else ()):
                row = rows.setdefault((eq.number, eq.function), [eq, ""])
                if spec.name not in row[1].split(", "):
                    row[1] = ", ".join(filter(None, [row[1], spec.name]))
    key = lambda r: [float(x) for x in r[0].number.strip("()").split(")")[0].split("-")[0].split(".")]
    return sorted(((eq, laws) for eq, laws in rows.values()), key=lambda r: (key(r), r[0].function))


def equations_markdown() -> str:
    """docs/EQUATIONS.md: each thesis equation the code implements, its file and function."""
    lines = ["# Thesis equations in the code", "",
             "Generated from the law registry (`python -m elsync_rt.control.registry > docs/EQUATIONS.md`);",
             "`tests/test_law_registry.py` keeps it equal to the registry. Equation numbers are the thesis's",
             "(E. Çiçek, *Output Feedback Synchronization of Euler-Lagrange Systems*); [thesis.md](thesis.md): misprints fixed.", "",
             "| equation | what | law | file | function |", "|---|---|---|---|---|"]
    for eq, laws in equations():
        module, _, name = eq.function.partition(":")
        path = module.replace(".", "/") + ".py"
        what = eq.what.replace("|", "\\|")  # a norm's bars would end the table cell
        lines.append(f"| {eq.number} | {what} | {laws} | [`{path}`](../{path}) | `{name}` |")
    lines += ["", "## Laws", "", "| law | chapter | space | measures | command | theorem | summary |",
              "|---|---|---|---|---|---|---|"]
    for spec in specs():
        lines.append(f"| `{spec.name}` | {spec.chapter} | {spec.space} | {spec.measures} | {spec.command} | "
                     f"{spec.theorem or '-'} | {spec.summary} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m elsync_rt.control.registry > docs/EQUATIONS.md
    print(equations_markdown(), end="")
