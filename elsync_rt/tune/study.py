"""``elsync tune``: gains (or any numeric config keys) searched with Optuna on the batched engine.

A tune is a set of ``KEY=LO:HI[:log]`` bounds over a base scenario. Each trial sets the keys (the
sweep's key syntax: one gain on every axis, ``gains.k3``; one axis, ``gains.k3[1]``; one link,
``links[0].k3``), runs the scenario over ``seeds`` delay variants (the sweep's random-phase delays,
seeds ``0 .. seeds-1``, each inside its link's bounds on T and dT/dt) in one batch of the engine, and
scores the mean over the variants of a metric of the sweep's metric row (default ``rms_e_last5s``, the
worst agent's RMS tracking error over the last 5 s).

Trials whose run diverges or whose command exceeds the device's limits before any clamp
(:mod:`elsync_rt.tune.limits`) are infeasible: each trial carries its constraint values (``<= 0``:
feasible, Optuna's convention), which TPE's ``constraints_func`` uses, and the best trial is the best
feasible one. The study is an Optuna journal file in the output directory, so ``resume`` continues it;
with a Dask scheduler the trials run on the cluster's workers (one core each).
"""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import keys as K

#: the objectives a tune may minimize: the sweep's metric columns that score a run
OBJECTIVES = ("rms_e_last5s", "max_e_last5s", "mean_sync_err", "early_spread", "peak_tau")
assert all(o in K.METRIC_COLUMNS for o in OBJECTIVES)
#: constraint names, in the order trials carry them (those the base scenario has)
CONSTRAINTS = ("diverged", "torque", "force", "sustained_force")
SAMPLERS = ("tpe", "random", "qmc", "nsga2", "gp", "cmaes")
STUDY_NAME = "elsync-tune"
JOURNAL = "study.journal"
#: first delay seed of the held-out variants (the study uses 0 .. seeds-1)
HOLDOUT_SEED0 = 100_000
#: the objective Optuna is told for a run whose metric is not finite (a diverged run; it is infeasible)
NOT_FINITE = 1e9
#: the largest constraint value stored (a non-finite command)
CAP = 1e6


class TuneError(ValueError):
    """Bad usage of a tune (key, bounds, budget, objective, directory): one line, exit 2."""


@dataclass(frozen=True)
class Bound:
    key: str  # as the user wrote it: the trials.csv column and the Optuna parameter name
    path: tuple
    lo: float
    hi: float
    log: bool

    def text(self) -> str:
        return f"{self.key}={self.lo:g}:{self.hi:g}" + (":log" if self.log else "")


# ---------------------------------------------------------------- parsing

def _number(text: str, key: str, what: str) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise TuneError(f"--set {key}: {what} {text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise TuneError(f"--set {key}: {what} {text.strip()!r} is not finite")
    return v


def parse_bound(text: str) -> Bound:
    """``KEY=LO:HI`` or ``KEY=LO:HI:log``."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise TuneError(f"--set {text}: expected KEY=LO:HI or KEY=LO:HI:log")
    try:
        path = K.parse_key(key)
    except K.SweepError as exc:
        raise TuneError(str(exc)) from None
    parts = rest.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2].strip() != "log"):
        raise TuneError(f"--set {text}: bounds are LO:HI or LO:HI:log")
    lo, hi = _number(parts[0], key, "LO"), _number(parts[1], key, "HI")
    log = len(parts) == 3
    if lo >= hi:
        raise TuneError(f"--set {text}: LO must be below HI")
    if log and lo <= 0:
        raise TuneError(f"--set {text}: a log range needs LO > 0")
    return Bound(key, path, lo, hi, log)


def _values_at(node: Any, path: tuple) -> list:
    """The values at ``path`` (every element of a ``[*]``); [] where the key is absent."""
    if not path:
        return [node]
    step, rest = path[0], path[1:]
    if step == "*":
        return [v for x in node for v in _values_at(x, rest)] if isinstance(node, list) else []
    if isinstance(step, int):
        return _values_at(node[step], rest) if isinstance(node, list) and step < len(node) else []
    return _values_at(node[step], rest) if isinstance(node, dict) and step in node else []


def _is_number(v: Any) -> bool:
    if isinstance(v, list):
        return bool(v) and all(_is_number(x) for x in v)
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_bounds(base: dict, source: str, bounds: list[Bound]) -> None:
    """Every key names a number of the config (or an optional one it accepts) and both bounds parse."""
    if len({b.key for b in bounds}) != len(bounds):
        raise TuneError("a key is given twice")
    for b in bounds:
        for v in _values_at(base, b.path):
            if not _is_number(v):
                raise TuneError(f"--set {b.key}: not a number in {source} (it is {v!r})")
        for value in (b.lo, b.hi):
            raw = copy.deepcopy(base)
            try:
                K.apply(raw, b.key, b.path, value)
                K.parse(raw, source)
            except K.SweepError as exc:
                raise TuneError(str(exc)) from None
            except K.ConfigError as exc:
                raise TuneError(f"--set {b.key}={value:g}: {exc}") from None


def apply_model(base: dict, model_file: str) -> dict:
    """The base config with the plant of an identified model file (``elsync identify``): its ``params:``
    (a list or a mapping by name) on every agent, or per agent (``agents: [{id, params}]``); its
    ``model:``, if given, must be the config's."""
    import yaml

    try:
        spec = yaml.safe_load(Path(model_file).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise TuneError(f"--model {model_file}: cannot read ({' '.join(str(exc).split())})") from None
    if not isinstance(spec, dict) or not ("params" in spec or "agents" in spec):
        raise TuneError(f"--model {model_file}: expected params: (and model:) of an identified model")
    if "model" in spec and spec["model"] != base.get("model"):
        raise TuneError(f"--model {model_file}: model {spec['model']!r}, the config's is {base.get('model')!r}")
    raw = copy.deepcopy(base)
    per_agent = {a.get("id"): a["params"] for a in spec.get("agents", []) if isinstance(a, dict) and "params" in a}
    for agent in raw.get("agents", []):
        if agent.get("id") in per_agent:
            agent["params"] = copy.deepcopy(per_agent[agent["id"]])
        elif "params" in spec:
            agent["params"] = copy.deepcopy(spec["params"])
    return raw


# ---------------------------------------------------------------- one trial

def constraint_names(scen) -> tuple[str, ...]:
    """The constraints the base scenario has: divergence always, the others where it has the limit."""
    names = ["diverged"]
    if any(np.isfinite(a.device.torque_limit).any() for a in scen.agents):
        names.append("torque")
    if scen.spec.commands_force and any(np.isfinite(a.device.force_limit).any() for a in scen.agents):
        names.append("force")
    if scen.model in ("touch2", "touch3"):
        names.append("sustained_force")
    return tuple(names)


def _finite(v: float, cap: float) -> float:
    return cap if (v is None or math.isnan(v) or v > cap) else float(v)


def evaluate(base: dict, source: str, bounds: list[Bound], values: dict, seeds: list[int],
             duration: float | None, objective: str, constraints: tuple[str, ...],
             threads: int | None = None) -> dict:
    """One trial: the keys set to ``values``, every delay seed of ``seeds`` a variant, one engine batch.
    Returns the objective (mean over variants), every metric's mean, the constraint values (<= 0
    feasible), the variants' rows and the engine's and the whole trial's seconds."""
    from ..sim.engine import simulate_batch
    from .limits import TOUCH_CONTINUOUS_FORCE_N, trial_row

    t0 = time.perf_counter()
    scens = []
    for s in seeds:
        raw = copy.deepcopy(base)
        for b in bounds:
            K.apply(raw, b.key, b.path, values[b.key])
        if s is not None:  # None: the configured delays
            K.random_delays(raw, s)
        if duration is not None:
            raw["duration"] = duration
        scens.append(K.parse(raw, source))
    t1 = time.perf_counter()
    rows = simulate_batch(scens, threads=threads, reduce=trial_row, record_all=scens[0].spec.commands_force)
    t2 = time.perf_counter()
    metrics = {}
    for name in OBJECTIVES:
        vals = [float(r[name]) for r in rows]
        metrics[name] = float(np.mean(vals)) if all(math.isfinite(v) for v in vals) else math.nan
    n_div = sum(bool(r["diverged"]) for r in rows)
    cons = {}
    for c in constraints:
        if c == "diverged":
            cons[c] = float(n_div) - 0.5  # -0.5: no variant diverged
        elif c == "torque":
            cons[c] = _finite(max(r["use_tau"] for r in rows) - 1.0, CAP)
        elif c == "force":
            cons[c] = _finite(max(r["use_force"] for r in rows) - 1.0, CAP)
        else:
            cons[c] = _finite(max(r["sustained_n"] for r in rows) / TOUCH_CONTINUOUS_FORCE_N - 1.0, CAP)
    value = metrics[objective]
    return {"value": value if math.isfinite(value) else NOT_FINITE, "metrics": metrics, "constraints": cons,
            "feasible": all(v <= 0 for v in cons.values()), "diverged": n_div,
            "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
            "agent_ticks": int(sum(r["_agent_ticks"] for r in rows)),
            "parse_s": t1 - t0, "engine_s": t2 - t1, "wall_s": time.perf_counter() - t0}


# ---------------------------------------------------------------- the study

@dataclass
class TuneSpec:
    config: str
    bounds: list[str]
    objective: str = "rms_e_last5s"
    seeds: int = 3
    duration: float | None = None
    sampler: str = "tpe"
    model: str | None = None

    def same_search(self, other: "TuneSpec") -> list[str]:
        return [k for k in ("bounds", "objective", "seeds", "duration", "model")
                if getattr(self, k) != getattr(other, k)]


@dataclass
class TuneResult:
    out: Path
    trials: int  # finished trials (complete) in the study
    run: int  # run now
    feasible: int
    best: dict | None  # number, values, value, metrics, constraints
    best_yaml: Path | None
    trials_csv: Path
    figure: Path | None
    wall_s: float
    engine_s: float  # summed over the trials run now
    trial_wall_s: float  # summed over the trials run now (parse + engine + metrics)
    agent_ticks: int
    check_gains: str = ""
    check_gains_fails: int = 0
    holdout: dict = field(default_factory=dict)
    closest: dict | None = None  # with no feasible trial: the one with the smallest summed violation

    @property
    def rate(self) -> float:
        return self.run / self.wall_s if self.wall_s > 0 else 0.0


def _require_optuna():
    try:
        import optuna
    except ImportError:
        raise TuneError("needs Optuna: pip install 'elsync-rt[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _constraints_of(trial) -> list[float]:
    return list(trial.user_attrs.get("constraints", {}).values()) or [CAP]


def _new_constraints(optuna) -> bool:
    """Optuna 5 takes constraints set on the trial (``Trial.set_constraint``); before, a ``constraints_func``."""
    return hasattr(optuna.trial.Trial, "set_constraint")


def make_sampler(name: str, seed: int | None, n_startup: int | None = None):
    optuna = _require_optuna()
    s = optuna.samplers
    cf = {} if _new_constraints(optuna) else {"constraints_func": _constraints_of}
    try:
        if name == "tpe":
            kw = {"n_startup_trials": n_startup} if n_startup else {}
            return s.TPESampler(seed=seed, multivariate=True,
                                constant_liar=True, **kw, **cf)
        if name == "random":
            return s.RandomSampler(seed=seed)
        if name == "qmc":
            return s.QMCSampler(seed=seed, warn_independent_sampling=False)
        if name == "nsga2":
            return s.NSGAIISampler(seed=seed, **cf)
        if name == "gp":
            return s.GPSampler(seed=seed, **cf)
        if name == "cmaes":
            return s.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    except ImportError as exc:  # GP needs scipy and torch, CMA-ES the cmaes package
        raise TuneError(f"--sampler {name}: {exc}") from None
    raise TuneError(f"--sampler {name}: expected one of {', '.join(SAMPLERS)}")


def _storage(out: Path):
    optuna = _require_optuna()
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    return JournalStorage(JournalFileBackend(str(out / JOURNAL)))


def _distributions(bounds: list[Bound]) -> dict:
    optuna = _require_optuna()
    return {b.key: optuna.distributions.FloatDistribution(b.lo, b.hi, log=b.log) for b in bounds}


def _read_yaml(path: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise TuneError(f"{path}: cannot read ({' '.join(str(exc).split())})") from None


def _fmt_time(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class _Local:
    """Trials on threads in this process, one core each (the engine releases the GIL)."""

    def __init__(self, slots: int):
        from concurrent.futures import ThreadPoolExecutor

        self.slots = slots
        self.pool = ThreadPoolExecutor(slots, thread_name_prefix="tune-trial")

    def submit(self, fn, *args):
        return self.pool.submit(fn, *args)

    def wait_one(self, futures):
        from concurrent.futures import FIRST_COMPLETED, wait

        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        return list(done)

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Dask:
    """Trials as tasks on a Dask cluster (an existing one at ``scheduler`` or a LocalCluster of
    ``workers`` processes), one core each."""

    def __init__(self, scheduler: str | None, workers: int | None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise TuneError("--workers / --scheduler need Dask: pip install 'elsync-rt[cluster]'") from None
        self.cluster = None
        try:
            if scheduler:
                self.client = Client(scheduler, timeout=30)
            else:
                self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                            dashboard_address=None)
                self.client = Client(self.cluster)
        except (OSError, TimeoutError) as exc:
            raise TuneError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        self.slots = max(1, sum(self.client.nthreads().values()))

    def submit(self, fn, *args):
        return self.client.submit(fn, *args, pure=False)

    def wait_one(self, futures):
        from dask.distributed import wait

        return list(wait(list(futures), return_when="FIRST_COMPLETED").done)

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def tune(config_path: str, sets: list[str], *, trials: int = 100, seeds: int = 3, duration: float | None = None,
         objective: str = "rms_e_last5s", sampler: str = "tpe", seed: int | None = None,
         timeout: float | None = None, out_dir: str | None = None, resume: bool = False,
         workers: int | None = None, scheduler: str | None = None, model: str | None = None,
         start: list[str] | None = None, holdout: int = 8, plot: bool = True,
         progress: Callable[[str], None] | None = print, jobs: int | None = None) -> TuneResult:
    """Run (or continue) a study; write best.yaml, trials.csv and the figure; check the best gains."""
    if trials < 1:
        raise TuneError(f"--trials {trials}: the budget must be at least 1 trial")
    if timeout is not None and not (timeout > 0):
        raise TuneError(f"--timeout {timeout:g}: the budget must be more than 0 s")
    if seeds < 1:
        raise TuneError(f"--seeds {seeds}: at least 1 delay variant per trial")
    if holdout < 0:
        raise TuneError(f"--holdout {holdout}: expected 0 or more")
    if objective not in OBJECTIVES:
        raise TuneError(f"--objective {objective}: no such metric (one of {', '.join(OBJECTIVES)})")
    if sampler not in SAMPLERS:
        raise TuneError(f"--sampler {sampler}: expected one of {', '.join(SAMPLERS)}")
    if not sets:
        raise TuneError("give at least one --set KEY=LO:HI[:log]")
    bounds = [parse_bound(s) for s in sets]
    base = _read_yaml(config_path)
    if not isinstance(base, dict):
        raise TuneError(f"{config_path}: not a scenario mapping")
    source = str(config_path)
    scen0 = K.parse(copy.deepcopy(base), source)  # ConfigError: exit 2
    if model:
        base = apply_model(base, model)
        try:
            scen0 = K.parse(copy.deepcopy(base), source)
        except K.ConfigError as exc:
            raise TuneError(f"--model {model}: {exc}") from None
    check_bounds(base, source, bounds)
    starts = {}
    for text in start or []:
        k, sep, v = text.partition("=")
        match = [b for b in bounds if b.key == k.strip()]
        if not sep or not match:
            raise TuneError(f"--start {text}: expected KEY=VALUE for a --set key")
        val = _number(v, k.strip(), "VALUE")
        if not match[0].lo <= val <= match[0].hi:
            raise TuneError(f"--start {text}: outside {match[0].text()}")
        starts[match[0].key] = val
    constraints = constraint_names(scen0)
    spec = TuneSpec(source, [b.text() for b in bounds], objective, seeds, duration, sampler, model)
    out = Path(out_dir or f"runs/tune-{Path(config_path).stem}")

    optuna = _require_optuna()
    existing = (out / JOURNAL).exists()
    if existing and not resume:
        raise TuneError(f"--out {out}: holds a study already (--resume continues it, or choose another --out)")
    if resume and not existing:
        raise TuneError(f"--resume: no study in {out} ({out / JOURNAL} is missing)")
    out.mkdir(parents=True, exist_ok=True)
    storage = _storage(out)
    samp = make_sampler(sampler, seed)
    if resume:
        study = optuna.load_study(study_name=STUDY_NAME, storage=storage, sampler=samp)
        old = TuneSpec(**study.user_attrs["spec"])
        diff = spec.same_search(old)
        if diff:
            raise TuneError(f"--resume: {', '.join(diff)} differ from the study in {out} "
                            f"({', '.join(f'{d}={getattr(old, d)!r}' for d in diff)})")
        from optuna.trial import TrialState

        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
            storage.set_trial_state_values(t._trial_id, TrialState.FAIL)  # cut by a kill: run again
    else:
        study = optuna.create_study(study_name=STUDY_NAME, storage=storage, sampler=samp, direction="minimize")
        study.set_user_attr("spec", asdict(spec))
        study.set_user_attr("constraints", list(constraints))
        if starts:
            study.enqueue_trial(starts)

    dists = _distributions(bounds)
    seed_list = list(range(seeds))
    from optuna.trial import TrialState

    done_before = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    todo = max(0, trials - done_before)
    runner = _Dask(scheduler, workers) if (scheduler or workers) else _Local(jobs or _usable_cores())
    threads = 1
    t_start = time.perf_counter()
    run = 0
    engine_s = trial_s = 0.0
    ticks = 0
    pending: dict = {}
    asked = 0
    last_line = 0.0
    last_csv = time.perf_counter()
    try:
        while run < todo:
            elapsed = time.perf_counter() - t_start
            mean_trial = trial_s / run if run else 0.0
            out_of_time = timeout is not None and elapsed + mean_trial / max(1, runner.slots) >= timeout
            while len(pending) < runner.slots and asked < todo and not out_of_time:
                trial = study.ask(dists)
                fut = runner.submit(evaluate, base, source, bounds, dict(trial.params), seed_list, duration,
                                    objective, constraints, threads)
                pending[fut] = trial
                asked += 1
            if not pending:
                break
            for fut in runner.wait_one(pending):
                trial = pending.pop(fut)
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 - a trial that raises fails alone
                    trial.set_user_attr("error", f"{type(exc).__name__}: {exc}")
                    study.tell(trial, state=TrialState.FAIL)
                    run += 1
                    continue
                trial.set_user_attr("constraints", r["constraints"])
                if _new_constraints(optuna):
                    for name, v in r["constraints"].items():
                        trial.set_constraint(name, v)
                trial.set_user_attr("metrics", r["metrics"])
                trial.set_user_attr("feasible", r["feasible"])
                trial.set_user_attr("engine_s", r["engine_s"])
                trial.set_user_attr("wall_s", r["wall_s"])
                study.tell(trial, r["value"])
                run += 1
                engine_s += r["engine_s"]
                trial_s += r["wall_s"]
                ticks += r["agent_ticks"]
                now = time.perf_counter()
                if now - last_csv >= 10.0:  # a killed study leaves trials.csv of what it ran
                    last_csv = now
                    write_trials_csv(study, out / "trials.csv", bounds, constraints)
                if progress and (now - last_line >= 1.0 or run == todo):
                    last_line = now
                    progress(_progress_line(study, run + done_before, trials, now - t_start, run, todo, timeout,
                                            objective, scen0))
        wall = time.perf_counter() - t_start
    except KeyboardInterrupt:
        for trial in pending.values():
            study.tell(trial, state=TrialState.FAIL)
        raise
    finally:
        runner.close()
    return _finish(study, out, base, source, bounds, spec, constraints, scen0, run, wall, engine_s, trial_s, ticks,
                   holdout, plot, progress)


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _unit(scen) -> str:
    return "mm" if scen.task_space else "deg"


def _best(study) -> Any:
    from optuna.trial import TrialState

    ok = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if t.user_attrs.get("feasible")]
    return min(ok, key=lambda t: (t.value, t.number)) if ok else None


def _progress_line(study, done, total, elapsed, run, todo, timeout, objective, scen) -> str:
    best = _best(study)
    rate = run / elapsed if elapsed > 0 else 0.0
    left = (todo - run) / rate if rate > 0 else math.inf
    if timeout is not None:
        left = min(left, max(0.0, timeout - elapsed))
    u = _unit(scen) if objective != "peak_tau" else "N m"
    b = (f"best {objective} {best.value:.4g} {u} (trial {best.number})" if best is not None
         else "no feasible trial yet")
    return f"trial {done}/{total}: {b}; {rate:.2f} trials/s, {_fmt_time(left)} left"


def _finish(study, out, base, source, bounds, spec, constraints, scen0, run, wall, engine_s, trial_s, ticks,
            holdout, plot, progress) -> TuneResult:
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    trials_csv = write_trials_csv(study, out / "trials.csv", bounds, constraints)
    best = _best(study)
    best_yaml = None
    info = None
    if best is not None:
        info = {"number": best.number, "values": dict(best.params), "value": best.value,
                "metrics": best.user_attrs.get("metrics", {}), "constraints": best.user_attrs.get("constraints", {})}
        best_yaml = write_best_yaml(out / "best.yaml", base, bounds, info, spec, scen0, len(complete), out)
    figure = None
    if plot:
        try:
            from .plot import plot_study

            figure = plot_study(study, out / "tune.png", bounds, spec.objective, _unit(scen0))
        except ImportError:
            figure = None  # the figure needs the 'plot' extra; trials.csv is the result
    result = TuneResult(out, len(complete), run, sum(bool(t.user_attrs.get("feasible")) for t in complete), info,
                        best_yaml, trials_csv, figure, wall, engine_s, trial_s, ticks)
    viol = [t for t in complete if t.user_attrs.get("constraints")]
    if best is None and viol:
        t = min(viol, key=lambda t: sum(max(0.0, v) for v in t.user_attrs["constraints"].values()))
        at = []
        for b in bounds:
            v = t.params[b.key]
            span = (math.log(b.hi / b.lo) if b.log else b.hi - b.lo) * 0.01
            if (math.log(v / b.lo) if b.log else v - b.lo) <= span:
                at.append(f"{b.key} at LO {b.lo:g}")
            elif (math.log(b.hi / v) if b.log else b.hi - v) <= span:
                at.append(f"{b.key} at HI {b.hi:g}")
        result.closest = {"number": t.number, "values": dict(t.params), "constraints": t.user_attrs["constraints"],
                          "at_bound": at}
    if best_yaml is not None:
        from ..config import load
        from ..analysis.gaincheck import report

        result.check_gains, result.check_gains_fails = report(load(best_yaml))
        if holdout:
            seeds = list(range(HOLDOUT_SEED0, HOLDOUT_SEED0 + holdout))
            result.holdout = {
                "seeds": seeds,
                "best": evaluate(base, source, bounds, info["values"], seeds, spec.duration, spec.objective,
                                 constraints),
                "config": evaluate(base, source, [], {}, seeds, spec.duration, spec.objective, constraints),
            }
    return result


def write_trials_csv(study, path: Path, bounds: list[Bound], constraints: tuple[str, ...]) -> Path:
    cols = (["trial", "state"] + [b.key for b in bounds] + ["objective", "feasible"]
            + [f"c_{c}" for c in constraints] + list(OBJECTIVES) + ["engine_s", "wall_s"])
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for t in study.get_trials(deepcopy=False):
            ua = t.user_attrs
            m, c = ua.get("metrics", {}), ua.get("constraints", {})
            w.writerow([t.number, t.state.name.lower()] + [repr(t.params[b.key]) if b.key in t.params else ""
                                                            for b in bounds]
                       + ["" if t.value is None else repr(t.value), "" if "feasible" not in ua else
                          str(bool(ua["feasible"])).lower()]
                       + [repr(c[k]) if k in c else "" for k in constraints]
                       + [repr(m[k]) if k in m else "" for k in OBJECTIVES]
                       + [f"{ua['engine_s']:.4f}" if "engine_s" in ua else "", f"{ua['wall_s']:.4f}"
                          if "wall_s" in ua else ""])
    os.replace(tmp, path)
    return path


def write_best_yaml(path: Path, base: dict, bounds: list[Bound], info: dict, spec: TuneSpec, scen0, n: int,
                    out: Path) -> Path:
    import yaml

    raw = copy.deepcopy(base)
    for b in bounds:
        K.apply(raw, b.key, b.path, _round(info["values"][b.key]))
    u = _unit(scen0) if spec.objective != "peak_tau" else "N m"
    cons = ", ".join(f"{k} {v:+.3f}" for k, v in info["constraints"].items())
    head = [f"# elsync tune: the best feasible of {n} trials: trial {info['number']} of study {STUDY_NAME} in "
            f"{out / JOURNAL}",
            f"# score: {spec.objective} {info['value']:.6g} {u}, the mean over {spec.seeds} delay variants "
            f"(seeds 0-{spec.seeds - 1}), duration {spec.duration if spec.duration is not None else base.get('duration')} s",
            f"# constraints (<= 0 within the limits, before any clamp): {cons}",
            f"# from {spec.config}" + (f" with the model of {spec.model}" if spec.model else "") + "; tuned: "
            + ", ".join(f"{b.text()} -> {_round(info['values'][b.key]):g}" for b in bounds),
            f"# sampler {spec.sampler}; check the gains: elsync check-gains {path}"]
    path.write_text("\n".join(head) + "\n" + yaml.safe_dump(raw, sort_keys=False, default_flow_style=None, width=110))
    return path


def _round(v: float) -> float:
    """Four significant digits: what a config states, and no false precision."""
    return float(f"{v:.4g}")


def summary_lines(res: TuneResult, objective: str, unit: str) -> list[str]:
    lines = [f"{res.trials} trials in the study ({res.run} run now, {res.feasible} feasible) in {res.wall_s:.1f} s: "
             f"{res.rate:.2f} trials/s, engine {res.engine_s:.1f} s of {res.trial_wall_s:.1f} s trial time"]
    if res.best is None:
        lines.append("no feasible trial: every trial diverged or exceeded the device limits")
        if res.closest is not None:
            c = ", ".join(f"{k} {v:+.3g}" for k, v in res.closest["constraints"].items() if v > 0)
            vals = ", ".join(f"{k}={v:.4g}" for k, v in res.closest["values"].items())
            lines.append(f"the closest, trial {res.closest['number']} ({vals}), exceeds: {c} (ratio - 1)")
            if res.closest["at_bound"]:
                lines.append("at a bound there: " + ", ".join(res.closest["at_bound"]) + " (widen it?)")
        lines.append(f"trials: {res.trials_csv}")
        return lines
    vals = ", ".join(f"{k}={v:.4g}" for k, v in res.best["values"].items())
    lines.append(f"best: trial {res.best['number']}, {objective} {res.best['value']:.4g} {unit}: {vals}")
    if res.holdout:
        hb, hc = res.holdout["best"], res.holdout["config"]
        n = len(res.holdout["seeds"])

        def one(r):
            return (f"{objective} {r['metrics'][objective]:.4g} {unit}, "
                    f"{'within the limits' if r['feasible'] else 'NOT within the limits / diverged'}")

        lines.append(f"held out ({n} delay variants the study never saw): best {one(hb)}; the config as given "
                     f"{one(hc)}")
    lines.append(f"best.yaml: {res.best_yaml}")
    lines.append(f"trials: {res.trials_csv}")
    if res.figure:
        lines.append(f"figure: {res.figure}")
    verdict = (f"check-gains: {res.check_gains_fails} of the theorem's sufficient conditions fail: allowed (they "
               f"are conservative), but convergence of these gains rests on the simulations, not on the theorem"
               if res.check_gains_fails else "check-gains: the theorem's sufficient conditions hold")
    lines.append("elsync check-gains " + str(res.best_yaml) + ":\n" + res.check_gains)
    lines.append(verdict)
    return lines


def save_json(res: TuneResult, path: Path) -> None:
    """tune.json: the summary of the last run (without the variants' rows)."""
    d = {"trials": res.trials, "run": res.run, "feasible": res.feasible, "best": res.best, "wall_s": res.wall_s,
         "engine_s": res.engine_s, "trial_wall_s": res.trial_wall_s, "agent_ticks": res.agent_ticks,
         "check_gains_fails": res.check_gains_fails,
         "holdout": {k: ({kk: vv for kk, vv in v.items() if kk != "rows"} if isinstance(v, dict) else v)
                     for k, v in res.holdout.items()}}
    path.write_text(json.dumps(d, indent=1, default=float) + "\n")
