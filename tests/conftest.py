"""Shared fixtures: the shipped configs and cached simulation runs; the test tiers.

Tiers: a test that starts an agent process (a subprocess running ``elsync agent``, ``launch`` or ``demo``, or
the agent module) is marked ``live``; ``python -m pytest -m "not live"`` is the fast tier, ``python -m pytest``
runs everything. The mark is found here (``pytest_collection_modifyitems``: what a test, its fixtures and the
helpers of tests/ they call name), or given by hand (``@pytest.mark.live`` / ``pytestmark``); a test not marked
``live`` that starts an agent process fails (``_refuse_agent_processes``), so the fast tier cannot silently
grow live tests.
"""
from __future__ import annotations

import functools
import os
import subprocess
import time
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
TESTS = Path(__file__).resolve().parent
_HELPER_DIRS = (str(TESTS), str(ROOT / "tools"))  # where the helpers a test calls live (followed by the tiers)
SCENARIOS = ("ch3_sim", "ch3_exp", "ch4_sim", "ch4_exp", "ch5_sim")


def pytest_configure(config):
    _byte_compile_the_tree()


def _byte_compile_the_tree() -> None:
    """Write the bytecode of the project's Python files once, before the tests start processes.

    The suite starts hundreds of Python processes (agents, their log writers, CLI runs). Where the environment
    sets PYTHONDONTWRITEBYTECODE (CI containers do), none of them writes the bytecode of the files it imports,
    so each compiles them again (~0.3 s of CPU for an agent). Python still reads bytecode it finds, and checks
    it against each source file's timestamp, so an edited file is compiled afresh."""
    import compileall

    for d in ("elsync_rt", "devices", "tools"):
        compileall.compile_dir(str(ROOT / d), quiet=2)


@functools.lru_cache(maxsize=None)
def simulated(name: str, sync: bool = True, duration: float | None = None):
    """A simulated run of a shipped scenario (cached across tests: the runs are deterministic)."""
    from elsync_rt import config
    from elsync_rt.sim.engine import simulate

    return simulate(config.load(CONFIGS / f"{name}.yaml").with_overrides(sync=sync, duration=duration))


@pytest.fixture(scope="session")
def compiled_kernels():
    """Compile (or load) the live tick and loops of the laws the live tests run, once, in this process, before
    the first live test: agent processes then load them from numba's on-disk cache instead of three of them
    compiling the same code side by side for tens of seconds on a fresh clone (a test timed its device's faults
    from the device's start). Every ``live`` test uses it (``pytest_collection_modifyitems``); the fast tier
    does not. The tick and the loop are compiled per law: the live tests run the adaptive law (ch3_exp) and the
    task-space robust one (ch4_exp), each on simulated devices and on the Touch (a plug-in law's launch
    compiles its own once; a live test of another shipped law would have its agents compile theirs)."""
    _compile_scenario("ch3_exp", True)  # the tick (its law's step in a second process) and both loops
    _compile_scenario("ch4_exp", True)  # the same for its law: the parts that are not the law's are loaded


def _compile_scenario(name: str, touch: bool) -> None:
    from elsync_rt import config
    from elsync_rt.runtime.precompile import compile_kernels

    compile_kernels(config.load(CONFIGS / f"{name}.yaml"), touch=touch)


@pytest.fixture
def configs_dir() -> Path:
    return CONFIGS


@pytest.fixture(scope="session")
def standin(tmp_path_factory):
    """The C stand-in for the OpenHaptics HD library, built once per test session."""
    import devices

    try:
        return devices.build_standin(tmp_path_factory.mktemp("hd"))
    except devices.BuildError as exc:  # pragma: no cover - gcc is part of the test environment
        pytest.fail(f"cannot build the HD stand-in: {exc}")


def wait_until(pred, timeout=1.0, step=0.002):
    """Poll ``pred`` every ``step`` s until it is true or ``timeout`` s pass; its last value."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ---------------------------------------------------------------------------------------------- the tiers

#: the verbs of ``elsync`` that start agent processes
AGENT_VERBS = frozenset({"agent", "launch", "demo"})
#: functions that start agent processes: a test that calls one (or a helper of tests/ that does) is live
_AGENT_STARTERS = {("livehelpers", "start_agent"), ("livehelpers", "agent_cmd"),
                   ("elsync_rt.runtime.launch", "launch"), ("elsync_rt.cli", "cmd_demo"),
                   ("elsync_rt.cli", "cmd_launch"), ("elsync_rt.cli", "cmd_agent")}


def agent_command(args) -> str | None:
    """The ``elsync`` verb (agent, launch, demo) or agent module a command line runs, else None.

    ``elsync VERB --help`` starts nothing and is not one."""
    if isinstance(args, (str, bytes, os.PathLike)):
        args = [args]
    words = [os.fsdecode(a) if isinstance(a, (bytes, os.PathLike)) else str(a) for a in args]
    if any(w in ("--help", "-h") for w in words):
        return None
    for i, w in enumerate(words):
        if w in ("elsync_rt.runtime.agent",) and i and words[i - 1] == "-m":
            return "agent module"
        cli = (w == "elsync_rt.cli" and i and words[i - 1] == "-m") or os.path.basename(w) == "elsync"
        if cli:
            verb = next((x for x in words[i + 1:] if not x.startswith("-")), None)
            return verb if verb in AGENT_VERBS else None
        if len(words) == 1 and " " in w:  # a shell string
            return agent_command(w.split())
    return None


def _code_words(code: types.CodeType, names: set, consts: set) -> None:
    names.update(code.co_names)
    for c in code.co_consts:
        if isinstance(c, str):
            consts.add(c)
        elif isinstance(c, types.CodeType):
            _code_words(c, names, consts)


def _starts_agents(funcs, module_globals_of) -> bool:
    """Whether ``funcs`` (test functions and fixtures) start agent processes: they (or the functions of tests/
    and tools/ they name, followed through) call a known starter, or run ``elsync_rt.cli`` and name an agent
    verb."""
    names, consts, seen = set(), set(), set()
    todo = list(funcs)
    while todo:
        fn = todo.pop()
        fn = getattr(fn, "__wrapped__", fn)
        code = getattr(fn, "__code__", None)
        if code is None or code in seen:
            continue
        seen.add(code)
        if (getattr(fn, "__module__", None), getattr(fn, "__name__", None)) in _AGENT_STARTERS:
            return True
        local_names: set = set()
        _code_words(code, local_names, consts)
        names |= local_names
        g = module_globals_of(fn)
        for n in local_names:
            obj = g.get(n)
            # a module of tests/ or tools/ (``load_tool``): the functions of it this code names
            objs = [getattr(obj, a, None) for a in local_names] if isinstance(obj, types.ModuleType) and \
                str(getattr(obj, "__file__", "")).startswith(_HELPER_DIRS) else [obj]
            for o in objs:
                if isinstance(o, types.FunctionType):
                    if (o.__module__, o.__name__) in _AGENT_STARTERS:
                        return True
                    if o.__code__.co_filename.startswith(_HELPER_DIRS):  # a helper of the tests: follow it
                        todo.append(o)
    return "elsync_rt.cli" in consts and bool(consts & AGENT_VERBS)



#: tests that run first: they compile what the live tests need but do not compile themselves, the simulator's loop
#: for ch3_exp (the live runs compare their agents with ``simulate``). Run early by the other worker, that compile
#: stays off the live tests' path, the longer one; run where they would come, the live tests got there first
COMPILE_FIRST = ("tests/test_bit_identity.py::test_scenario_is_bit_identical_to_the_recorded_digest[ch3_exp]",)


def pytest_collection_modifyitems(config, items):
    _mark_tiers_and_groups(items)
    _order_the_work(items)


def _order_the_work(items) -> None:
    """The order pytest-xdist hands out the work in (``--no-loadscope-reorder`` in pyproject.toml's addopts:
    it keeps this order): ``COMPILE_FIRST``, then each group's tests together, the largest group first (the
    live tests, then the modules that share a fixture; what xdist's own reordering would do), then the tests
    of no group, in collection order. One process (``-n 0``) runs them in this order too."""
    sizes: dict = {}
    for item in items:
        sizes[_group(item)] = sizes.get(_group(item), 0) + 1
    rank = {it.nodeid: k for k, it in enumerate(items)}
    items.sort(key=lambda it: (it.nodeid not in COMPILE_FIRST, _group(it) is None,
                               -sizes[_group(it)] if _group(it) is not None else 0, rank[it.nodeid]))


def _group(item):
    """The pytest-xdist group of ``item`` (its ``xdist_group`` mark's name), or None."""
    mark = item.get_closest_marker("xdist_group")
    return (mark.args[0] if mark.args else mark.kwargs.get("name")) if mark is not None else None


def _mark_tiers_and_groups(items) -> None:
    for item in items:
        if item.get_closest_marker("live") is None:
            fi = getattr(item, "_fixtureinfo", None)
            funcs = [getattr(item, "function", None)]
            if fi is not None:
                for defs in fi.name2fixturedefs.values():
                    funcs += [d.func for d in defs]
            if _starts_agents([f for f in funcs if f is not None], lambda fn: getattr(fn, "__globals__", {})):
                item.add_marker(pytest.mark.live)
        if item.get_closest_marker("live") is not None:
            if "compiled_kernels" not in item.fixturenames:
                item.fixturenames.insert(0, "compiled_kernels")  # before its module's fixtures start agents
            # under pytest-xdist (``--dist loadgroup``) every live test runs in one worker, one after the
            # other: a live test's agents share the machine with at most one other worker's test, the busy
            # machine the live tests' thresholds allow for, never with another live test's agents
            item.add_marker(pytest.mark.xdist_group("live"))
        elif item.get_closest_marker("xdist_group") is None and _shares_a_module_fixture(item):
            # a module-scoped fixture is built once per worker: the module's tests in one worker build it once
            # (the identification runs, the device-check stand-in runs, the plotted simulations)
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def _shares_a_module_fixture(item) -> bool:
    fi = getattr(item, "_fixtureinfo", None)
    if fi is None or getattr(item, "module", None) is None:
        return False
    return any(d.scope == "module" and getattr(d.func, "__module__", None) == item.module.__name__
               for defs in fi.name2fixturedefs.values() for d in defs)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A test not marked ``live`` may not start an agent process, in its fixtures (of any scope) or its body:
    the fast tier (-m 'not live') stays free of them. The refusal is an error where the process would start,
    and the test fails (``_refused_agent_processes``) even if it caught that error."""
    if item.get_closest_marker("live") is not None:
        yield
        return
    real = subprocess.Popen._execute_child
    refused = item.stash.setdefault(_REFUSED, [])

    def guarded(self, args, *rest, **kw):
        verb = agent_command(args)
        if verb is not None:
            refused.append(args)
            raise RuntimeError(f"{item.nodeid} starts an agent process ({verb}: {args!r}) but is not marked "
                               "live: mark it @pytest.mark.live (or name its helper in tests/conftest.py's "
                               "_AGENT_STARTERS)")
        return real(self, args, *rest, **kw)

    subprocess.Popen._execute_child = guarded
    try:
        yield
    finally:
        subprocess.Popen._execute_child = real


_REFUSED = pytest.StashKey[list]()


@pytest.fixture(autouse=True)
def _refused_agent_processes(request):
    yield
    refused = request.node.stash.get(_REFUSED, None)
    if refused:
        pytest.fail(f"started agent processes without the live mark: {refused!r}", pytrace=False)


#: the CPU priority (nice) of a pytest-xdist worker once it runs a test that starts no agent process
BATCH_NICE = 5
_niced = []


@pytest.fixture(autouse=True)
def _batch_priority(request):
    """Under pytest-xdist, a worker running the tests that start no agent process (and that are not run in the
    live tests' worker, as test_identify's stand-in excite is) lowers its CPU priority (and so that of the
    processes its tests start) to nice ``BATCH_NICE``, once: the live tests' worker, its session
    fixture's compile and its agents, whose start-up is CPU work against the clock, then get the larger share of
    the two cores, and the batch work takes what they leave. With every test beside a live one at the same
    priority, a 3-agent start took 2.5 times as long in the suite as alone. Priorities only order the sharing:
    on a quiet machine the batch worker still gets a whole core when the live tests leave one."""
    if not _niced and os.environ.get("PYTEST_XDIST_WORKER") and request.node.get_closest_marker("live") is None \
            and _group(request.node) != "live":  # a test run in the live tests' worker (test_identify's stand-in)
        _niced.append(True)
        try:
            os.setpriority(os.PRIO_PROCESS, 0, max(os.getpriority(os.PRIO_PROCESS, 0), BATCH_NICE))
        except OSError:  # pragma: no cover - not permitted here: the tests run as they are
            pass
    yield


@pytest.fixture(autouse=True)
def _sigint_handler_kept():
    """Code run in the test process that installs a SIGINT handler puts the caller's back, whatever happens: a
    test that leaves another fails (and the handler is put back for the tests after it, one of which checks
    Ctrl-C with Python's own handler)."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before)
        pytest.fail(f"the test left SIGINT's handler {after!r} in place of {before!r}", pytrace=False)
