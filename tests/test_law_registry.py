"""The law registry: what each law is, read from one place, and a new law as one file.

The headline test writes a toy law module (PD on the filter output) into a
temporary directory, registers it from there (``ELSYNC_LAWS`` names it for
the CLI and agent processes), and runs it through ``elsync sim``, a live
loopback network of agent processes (``elsync launch``) and
``elsync replay --rerun``, without touching any module of the package.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from elsync_rt import config
from elsync_rt.analysis.livesummary import load_agent_logs
from elsync_rt.control import dispatch, registry
from elsync_rt.control.law import LawSpec, PeerInputs, new_output, new_state, params_for
from elsync_rt.log.reader import read_log

from conftest import CONFIGS
from livehelpers import free_ports

ROOT = Path(__file__).resolve().parents[1]

TOY_LAW = '''
"""A toy law for the registry test: PD on the filter output, plus the sync terms.

    tau = gamma (k2 e - (k1+1) e_f) + sync terms
"""
import numpy as np
from numba import njit

from elsync_rt.control import registry
from elsync_rt.control.filters import filter_advance, filter_init, filter_output, sync_terms
from elsync_rt.control.gains import GAMMA, K1, K2
from elsync_rt.control.law import JOINT, TORQUE, LawSpec
from elsync_rt.models.signals import eval_signal


@njit
def init(t, y, h, p, s):
    des = np.empty((4, p.des_offset.shape[0]))
    eval_signal(t, p.des_offset, p.des_terms, des)
    for a in range(y.shape[0]):
        s.e0[a] = des[0, a] - y[a]
    filter_init(s.e0, p.gains[K1], s.xf)


@njit
def step(t, y, h, peers, p, s, o):
    des = np.empty((4, p.des_offset.shape[0]))
    eval_signal(t, p.des_offset, p.des_terms, des)
    for a in range(y.shape[0]):
        o.e[a] = des[0, a] - y[a]
    filter_output(o.e, p.gains[K1], s.xf, o.ef, o.rf)
    sync = np.empty(y.shape[0])
    sync_terms(o.e, o.ef, peers.e, peers.ef, peers.delta, peers.k3, peers.k4, p.gains[K1], sync)
    for a in range(y.shape[0]):
        o.tau[a] = p.gains[GAMMA, a] * (p.gains[K2, a] * o.e[a] - (p.gains[K1, a] + 1.0) * o.ef[a]) + sync[a]
    filter_advance(o.e, p.phi, p.gam, s.xf)


SPEC = registry.register(LawSpec(
    name="toy_pd", chapter="test", summary="PD on the filter output", space=JOINT, measures="q",
    command=TORQUE, gains=("k1", "k2", "gamma", "k3", "k4"), has_rf=False, init=init, step=step))
'''


def _toy_config(tmp_path: Path, duration: float) -> Path:
    """ch3_exp's network (three simulated Touch devices, joints 1-2) under the toy law, on free ports."""
    data = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())
    data["law"] = "toy_pd"
    data["duration"] = duration
    data["gains"] = {k: data["gains"][k] for k in ("k1", "k3", "k4")}
    # gamma k2 = 0.4 N m/rad and gamma (k1+1) = 8 N m s/rad-ish damping: inside the Touch's torque limits
    data["gains"].update(gamma=[2.0, 2.0], k2=[0.2, 0.2])
    data["disturbances"] = []
    for a, port in zip(data["agents"], free_ports(len(data["agents"]))):
        a["address"] = f"127.0.0.1:{port}"
        a.pop("theta_hat0", None)
    data.setdefault("network", {})["watchdog_overruns"] = 500  # a busy test machine is not a stuck loop
    path = tmp_path / "toy.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def toy_env(tmp_path, monkeypatch):
    """The toy law module on the path of this process and of every process the test starts."""
    (tmp_path / "toy_pd_law.py").write_text(TOY_LAW)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
               ELSYNC_LAWS="toy_pd_law")
    monkeypatch.syspath_prepend(str(tmp_path))
    import importlib

    importlib.import_module("toy_pd_law")
    yield env
    registry.unregister("toy_pd")
    sys.modules.pop("toy_pd_law", None)


def _elsync(env, *args, timeout=600):
    return subprocess.run([sys.executable, "-m", "elsync_rt.cli", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_a_law_registered_from_a_test_runs_in_the_simulator(tmp_path, toy_env):
    """``elsync sim``: the simulator's loop compiled for a law without a dispatch branch."""
    cfg = _toy_config(tmp_path, 6.0)
    scen = config.load(cfg)
    assert scen.spec.name == "toy_pd" and not scen.spec.has_rf
    r = _elsync(toy_env, "sim", str(cfg), "--out", str(tmp_path / "sim.mcap"))
    assert r.returncode == 0, r.stderr
    sim = read_log(tmp_path / "sim.mcap")
    state = sim.topics["/agent/1/state"].messages
    assert "rf" not in state[0] and "theta_hat" not in state[0] and "b_hat" not in state[0]
    e0 = np.linalg.norm(state[0]["e"])
    tail = [np.linalg.norm(m["e"]) for m in state if m["t"] >= 4.0]
    assert e0 > 0.05 and max(tail) < 0.5 * e0  # PD closes the loop: the error falls from its start


def test_a_law_registered_from_a_test_runs_live_and_rerun(tmp_path, toy_env):
    """Three agent processes on loopback (the tick compiled for the law), then a bit-for-bit re-run of every
    agent's log."""
    cfg = _toy_config(tmp_path, 6.0)
    live = tmp_path / "live"
    r = _elsync(toy_env, "launch", str(cfg), "--duration", "4", "--out", str(live), "--no-realtime")
    assert r.returncode == 0, r.stdout + r.stderr
    logs = sorted(live.glob("*.mcap"))
    assert len(logs) == 3
    for path in logs:
        (lg,) = load_agent_logs(path)
        # the loop is closed by the toy law: the error falls well below its start and stays bounded (a
        # starved loop on a busy machine skips ticks and tracks worse, but not this much worse)
        en = np.linalg.norm(lg.e, axis=1)
        assert np.all(np.isfinite(en)) and en.min() < 0.5 * en[0] and en.max() < 1.0, (en[0], en.min(), en.max())
    r = _elsync(toy_env, "replay", *map(str, logs), "--rerun")  # one process re-runs all three logs
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("every command equal to the logged one bit for bit") == 3, r.stdout


def test_without_the_plugin_the_law_is_an_unknown_law(tmp_path, toy_env):
    """The CLI only knows the toy law through ELSYNC_LAWS: without it, one clear line and exit 2."""
    cfg = _toy_config(tmp_path, 1.0)
    env = {k: v for k, v in toy_env.items() if k != "ELSYNC_LAWS"}
    r = _elsync(env, "sim", str(cfg), "--no-log")
    assert r.returncode == 2
    assert "law" in r.stderr and "toy_pd" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------
# the registry's contents and rules

def test_nothing_outside_the_law_files_spells_a_law_name():
    """A law's name appears as a string literal only in its own module (and so in the registry)."""
    for spec in registry.BUILTIN:
        own = Path(sys.modules[spec.init.py_func.__module__].__file__).resolve()
        for path in (ROOT / "elsync_rt").rglob("*.py"):
            text = path.read_text()
            if f'"{spec.name}"' in text or f"'{spec.name}'" in text:
                assert path.resolve() == own, f"{path} spells law {spec.name!r}"


@pytest.mark.parametrize("spec", registry.BUILTIN + tuple(s.velocity_form for s in registry.BUILTIN
                                                            if s.velocity_form), ids=lambda s: s.name)
def test_the_compiled_dispatch_runs_each_builtin_law_as_its_own_kernels(spec):
    """``dispatch.law_step(law_id, ...)`` computes exactly what the spec's own kernels compute; and so do its
    ``desired`` then ``step_given_desired`` (the simulator's path when agents share the trajectory; its
    tables are tested on two scenarios in test_simulator), state and output, bit for bit."""
    name = {"adaptive (velocity form)": "adaptive"}.get(spec.name, spec.name)
    scen = config.load(CONFIGS / ({"adaptive": "ch3_sim", "robust": "ch4_sim", "robust_task": "ch4_exp",
                                   "redundant": "ch5_sim"}[name] + ".yaml"))
    info = scen.model_info
    m, n, p = scen.error_dim, info.n_dof, info.n_params
    params = params_for(scen, 0, spec)
    rng = np.random.default_rng(3)
    y = (rng.normal(size=2 * n) * 0.3 if spec is not registry.get(name) else
         (np.array([0.0, 0.1, -0.05])[:m] if spec.measures == "x" else np.asarray(scen.agents[0].q0, float)))
    peers = PeerInputs(rng.normal(size=(1, m)) * 0.01, rng.normal(size=(1, m)) * 0.01, np.ones(1),
                       np.full((1, m), 3.0), np.full((1, m), 0.5))
    results = []
    for via_dispatch in (False, True):
        s, o = new_state(m, p, n), new_output(m, n, p)
        if via_dispatch:
            dispatch.law_init(spec.law_id, 0.0, y, scen.dt, params, s)
            for k in range(3):
                dispatch.law_step(spec.law_id, k * scen.dt, y, scen.dt, peers, params, s, o)
        else:
            spec.init(0.0, y, scen.dt, params, s)
            for k in range(3):
                spec.step(k * scen.dt, y, scen.dt, peers, params, s, o)
        results.append(np.concatenate([np.ravel(a) for a in (*s, *o)]))
    assert spec.desired is not None and spec.shared_desired > 0  # every shipped law splits its step
    s, o = new_state(m, p, n), new_output(m, n, p)
    spec.init(0.0, y, scen.dt, params, s)
    for k in range(3):
        spec.desired(k * scen.dt, params, s)
        spec.step_given_desired(k * scen.dt, y, scen.dt, peers, params, s, o)
    results.append(np.concatenate([np.ravel(a) for a in (*s, *o)]))
    assert np.any(results[0] != 0.0)
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])


def test_builtin_law_ids_are_distinct_and_dispatched():
    ids = [s.law_id for s in registry.BUILTIN] + [s.velocity_form.law_id for s in registry.BUILTIN
                                                   if s.velocity_form]
    assert len(set(ids)) == len(ids) and min(ids) >= 0


def test_registering_a_second_law_under_a_taken_name_or_id_is_refused():
    adaptive = registry.get("adaptive")
    clash = LawSpec(name="adaptive", chapter="x", summary="x", space="joint", measures="q", command="torque",
                    gains=(), init=adaptive.init, step=adaptive.step)
    with pytest.raises(ValueError, match="already registered"):
        registry.register(clash)
    with pytest.raises(ValueError, match="law_id 0 is taken"):
        registry.register(LawSpec(name="other", chapter="x", summary="x", space="joint", measures="q",
                                  command="torque", gains=(), init=adaptive.init, step=adaptive.step, law_id=0))
    with pytest.raises(ValueError, match="built-in"):
        registry.unregister("adaptive")


@pytest.mark.parametrize("bad, match", [
    (dict(space="cartesian"), "space must be one of"),
    (dict(measures="x"), "only a task-space law can measure x"),
    (dict(command="force"), "only a task-space law can command a force"),
    (dict(estimates=("q_hat",)), "unknown estimates"),
])
def test_a_malformed_spec_is_refused_when_it_is_made(bad, match):
    adaptive = registry.get("adaptive")
    kw = dict(name="bad", chapter="x", summary="x", space="joint", measures="q", command="torque", gains=(),
              init=adaptive.init, step=adaptive.step)
    with pytest.raises(ValueError, match=match):
        LawSpec(**{**kw, **bad})


def test_the_state_topic_fields_follow_the_spec():
    assert registry.get("adaptive").state_fields == ("theta_hat", "b_hat")
    assert registry.get("robust").state_fields == ("rf", "b_hat")
    assert registry.get("robust_task").state_fields == ("rf", "x", "force", "b_hat")
    assert registry.get("redundant").state_fields == ("rf", "x", "force", "theta_hat")


def test_config_errors_name_the_laws_that_have_what_was_asked(tmp_path):
    data = yaml.safe_load((CONFIGS / "ch4_sim.yaml").read_text())
    data["agents"][0]["theta_hat0"] = [0.0] * 5
    with pytest.raises(config.ConfigError, match=r"law robust estimates no parameters \(adaptive do\)"):
        config.parse(data, "x.yaml")
    data = yaml.safe_load((CONFIGS / "ch4_sim.yaml").read_text())
    data["law"] = "pd"
    with pytest.raises(config.ConfigError, match=r"law: .*adaptive.*robust_task.*redundant"):
        config.parse(data, "x.yaml")


# --------------------------------------------------------------------------
# docs/EQUATIONS.md

REQUIRED_EQUATIONS = ("3.2", "3.3", "3.12", "3.13", "4.7", "4.13", "4.14", "4.15", "5.9", "5.15", "5.16", "5.29")


def _numbers(label: str) -> list[str]:
    """``"(4.14)-(4.15)"`` -> ``["4.14", "4.15"]``."""
    return [x.strip("() ") for x in label.replace(",", "-").split("-") if x.strip("() ")]


def test_equations_md_is_generated_from_the_registry():
    text = (ROOT / "docs" / "EQUATIONS.md").read_text()
    assert text == registry.equations_markdown(), \
        "docs/EQUATIONS.md is stale: python -m elsync_rt.control.registry > docs/EQUATIONS.md"


def test_every_mapped_equation_names_a_function_whose_docs_cite_it():
    """Each row points at a real function in a real file, and that function's docstring (or its module's)
    cites the equation number: the map cannot drift from the code it describes."""
    import importlib
    import inspect

    covered = set()
    for eq, _ in registry.equations():
        module, _, name = eq.function.partition(":")
        mod = importlib.import_module(module)
        fn = getattr(mod, name)
        assert (ROOT / (module.replace(".", "/") + ".py")).is_file()
        docs = (inspect.getdoc(getattr(fn, "py_func", fn)) or "") + (mod.__doc__ or "")
        for number in _numbers(eq.number):
            assert number in docs, f"{eq.function} does not cite ({number})"
            covered.add(number)
    missing = [n for n in REQUIRED_EQUATIONS if n not in covered]
    assert not missing, f"equations without a function: {missing}"


def test_a_plugin_laws_cache_key_follows_its_code_not_its_place(tmp_path):
    """``dispatch.plugin_digest``, the key of a plug-in law's cached copies of the loops: the same code in
    another directory is the same key; an edit of the law's file, or of a helper beside it whose compiled
    function it calls, is a new one; the package's own files are not part of it."""
    import importlib.util

    from elsync_rt.control.dispatch import plugin_digest
    from elsync_rt.control.law import JOINT, TORQUE, LawSpec

    helper = "from numba import njit\n\n\n@njit\ndef gain(x):\n    return 2.0 * x\n"
    law = ("from numba import njit\n\nfrom {helper} import gain\n\n\n@njit\ndef init(t, y, h, p, s):\n    pass\n\n\n"
           "@njit\ndef step(t, y, h, peers, p, s, o):\n    o.tau[0] = gain(y[0]){extra}\n")

    def spec_from(where: Path, name: str, extra: str = "", helper_text: str = helper):
        where.mkdir(exist_ok=True)
        (where / f"{name}_helper.py").write_text(helper_text)
        (where / f"{name}.py").write_text(law.format(helper=f"{name}_helper", extra=extra))
        sys.path.insert(0, str(where))
        try:
            for mod in (f"{name}_helper", name):
                sys.modules.pop(mod, None)
            module = importlib.import_module(name)
        finally:
            sys.path.remove(str(where))
        return LawSpec(name="digest_probe", chapter="test", summary="probe", space=JOINT, measures="q",
                       command=TORQUE, gains=(), has_rf=False, init=module.init, step=module.step)

    a = plugin_digest(spec_from(tmp_path / "a", "probe"))
    assert len(a) == 16
    assert plugin_digest(spec_from(tmp_path / "b", "probe")) == a        # the same files elsewhere
    edited = plugin_digest(spec_from(tmp_path / "c", "probe", extra=" + 1.0"))
    helper_edited = plugin_digest(spec_from(tmp_path / "d", "probe", helper_text=helper.replace("2.0", "3.0")))
    assert len({a, edited, helper_edited}) == 3
