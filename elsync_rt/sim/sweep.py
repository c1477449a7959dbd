"""Parameter sweeps: a grid of config variants (times random delay realizations), run in chunks.

A sweep is the product of ``--set KEY=VALUES`` axes over a base config, each
variant optionally with ``--seeds N`` random realizations of its delays.

KEY is a path into the config's YAML (``config.parse_key``, the one reading of a
key): dotted mapping keys and ``[i]`` list indices (0-based), ``[*]`` for every
element of a list::

    alpha   sync   gains.k3   gains.k3[1]   links[0].k3   links[*].delay.amp
    disturbances[0].amplitude   agents[2].q0   agents[0].params.p1   agents[*].params_hat_scale

A scalar given for a list value (``gains.k3=60``) sets every axis.
VALUES is a comma list (``1,2,5``, ``true,false``), ``a:b:n`` (n points from a
to b, linear) or ``a:b:n:log`` (geometric); a vector is bracketed and vectors
are separated by ``;`` (``agents[0].q0=[10,20];[30,40]``).

``--seeds N`` draws, per variant and seed, each link's delay as a sum of three
sinusoids with random phases, frequencies in [freq/2, freq] and amplitudes
that sum to the link's ``amp``: inside the configured bounds on ``T_ij`` and on
``d_ij = sup |dT/dt|`` (``amp * freq``), reproducible from the seed.

Every variant is validated by ``config.parse`` (so a bad value is a config
error naming the key) and simulated by ``sim.engine``, the same engine as
``elsync sim``; a chunk of variants is one batch of that engine, on every
core (threads on disjoint variants; the engine releases the GIL), or one
task on one core of a Dask cluster, and its rows are written to
``DIR/chunks/`` atomically, so a killed sweep loses at most the chunks that
were running, and ``--resume DIR`` skips the finished ones.

results.csv adds to each variant's metrics its ``outcome`` against the sweep's
``error_bound`` (``outcome``) and, given ``conditions`` (``elsync sweep`` gives
check-gains' ``analysis.gaincheck.condition_columns``; sim does not import
analysis), one holds/fails column per checkable gain condition of the variant.
"""
from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .. import config
from .. import metrics

#: the columns of results.csv after the swept keys and ``seed``
METRIC_COLUMNS = ("rms_e_last5s", "max_e_last5s", "mean_sync_err", "early_spread", "peak_tau", "diverged",
                  "diverged_at")
RANDOM_DELAY_TERMS = 3
#: the column after the metrics: what the run did, against the sweep's error bound (``outcome``)
OUTCOME_COLUMN = "outcome"
CONVERGED, ABOVE_BOUND, DIVERGED = "converged", "above bound", "diverged"
#: the default bound on rms_e_last5s (the metrics' unit: deg in joint space, mm in task space) past which a
#: run that did not diverge counts as "above bound": ten times the few-deg (mm) errors of the thesis's scenarios
DEFAULT_ERROR_BOUND = 10.0


class SweepError(ValueError):
    """Bad usage of a sweep (key, values, directory): one line, exit 2."""


@dataclass(frozen=True)
class Axis:
    key: str  # as the user wrote it: the results.csv column
    path: tuple  # parsed: mapping keys (str), list indices (int), "*"
    values: tuple


# ---------------------------------------------------------------- parsing

def _scalar(text: str, key: str):
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        v = float(t)
    except ValueError:
        raise SweepError(f"--set {key}: {t!r} is not a number or true/false") from None
    if not math.isfinite(v):
        raise SweepError(f"--set {key}: {t!r} is not finite")
    return int(v) if v.is_integer() and "." not in t and "e" not in t.lower() else v


def parse_values(text: str, key: str) -> tuple:
    text = text.strip()
    if not text:
        raise SweepError(f"--set {key}: no values")
    if text.startswith("["):
        vectors = []
        for part in text.split(";"):
            part = part.strip()
            if not (part.startswith("[") and part.endswith("]")):
                raise SweepError(f"--set {key}: {part!r}: vectors are [a,b,...] separated by ';'")
            vectors.append([_scalar(x, key) for x in part[1:-1].split(",")])
        return tuple(vectors)
    if ":" in text:
        parts = text.split(":")
        if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "log"):
            raise SweepError(f"--set {key}: {text!r}: a range is a:b:n or a:b:n:log")
        a, b = float(_scalar(parts[0], key)), float(_scalar(parts[1], key))
        try:
            n = int(parts[2])
        except ValueError:
            raise SweepError(f"--set {key}: {text!r}: n must be an integer") from None
        if n < 1:
            raise SweepError(f"--set {key}: {text!r}: n must be at least 1")
        if len(parts) == 4:
            if a <= 0 or b <= 0:
                raise SweepError(f"--set {key}: {text!r}: a log range needs a, b > 0")
            return tuple(float(v) for v in np.geomspace(a, b, n))
        return tuple(float(v) for v in np.linspace(a, b, n))
    return tuple(_scalar(x, key) for x in text.split(","))


def parse_set(text: str) -> Axis:
    key, sep, values = text.partition("=")
    if not sep:
        raise SweepError(f"--set {text}: expected KEY=VALUES")
    key = key.strip()
    try:
        path = config.parse_key(key)
    except config.ConfigKeyError as exc:
        raise SweepError(f"--set {key}: {exc}") from None
    return Axis(key, path, parse_values(values, key))


# ---------------------------------------------------------------- applying

def apply(raw: dict, axis_key: str, path: tuple, value) -> None:
    """Set ``value`` at ``path`` in the raw config, in place (``config.set_key``; its error as a SweepError)."""
    try:
        config.set_key(raw, axis_key, path, value)
    except config.ConfigKeyError as exc:
        raise SweepError(f"--set {axis_key}: {exc}") from None


def random_delays(raw: dict, seed: int) -> None:
    """Each link's ``{mean, amp, freq}`` delay replaced by a random-phase sum of sinusoids in its bounds."""
    for l, link in enumerate(raw.get("links", [])):
        d = link.get("delay")
        if not isinstance(d, dict) or "mean" not in d:
            continue  # a constant delay or explicit terms: nothing to randomize
        amp, freq = float(d.get("amp", 0.0)), float(d.get("freq", 0.0))
        rng = np.random.default_rng([seed, l])
        w = rng.dirichlet(np.ones(RANDOM_DELAY_TERMS))
        r = rng.uniform(0.5, 1.0, RANDOM_DELAY_TERMS)
        phase = rng.uniform(0.0, 2 * math.pi, RANDOM_DELAY_TERMS)
        link["delay"] = {"offset": float(d["mean"]),
                         "terms": [{"amp": float(amp * w[k]), "freq": float(freq * r[k]), "phase": float(phase[k])}
                                   for k in range(RANDOM_DELAY_TERMS) if amp * w[k] != 0.0]}


@dataclass(frozen=True)
class Variant:
    index: int
    values: tuple  # one value per axis
    seed: int | None


def variants(axes: list[Axis], seeds: int) -> list[Variant]:
    combos = list(itertools.product(*[a.values for a in axes])) if axes else [()]
    seed_list = list(range(seeds)) if seeds else [None]
    return [Variant(i, combo, seed) for i, (combo, seed) in enumerate(itertools.product(combos, seed_list))]


def variant_raw(base: dict, axes: list[Axis], v: Variant, duration: float | None) -> dict:
    raw = copy.deepcopy(base)
    for axis, value in zip(axes, v.values):
        apply(raw, axis.key, axis.path, value)
    if v.seed is not None:
        random_delays(raw, v.seed)
    if duration is not None:
        raw["duration"] = duration
    return raw


def validate(base: dict, source: str, axes: list[Axis], duration: float | None) -> None:
    """Every value of every axis, alone on the base config, parses (one line naming key and value if not)."""
    for axis in axes:
        for value in axis.values:
            raw = copy.deepcopy(base)
            apply(raw, axis.key, axis.path, value)
            if duration is not None:
                raw["duration"] = duration
            try:
                config.parse(raw, source)
            except config.ConfigError as exc:
                raise SweepError(f"--set {axis.key}={_fmt(value)}: {exc}") from None


# ---------------------------------------------------------------- running

def run_chunk(base: dict, source: str, axes: list[Axis], chunk: list[Variant], duration: float | None,
              threads: int | None = None) -> list[dict]:
    """The rows of a chunk of variants, in variant order: one batch on the compiled engine, parallel over
    variants on ``threads`` cores (default: all)."""
    from .engine import simulate_batch

    return chunk_rows(axes, chunk, simulate_batch(chunk_scenarios(base, source, axes, chunk, duration),
                                                  threads=threads, reduce=metric_row))


def chunk_scenarios(base: dict, source: str, axes: list[Axis], chunk: list[Variant],
                    duration: float | None) -> list:
    """The parsed scenario of each variant of a chunk."""
    return [config.parse(variant_raw(base, axes, v, duration), source) for v in chunk]


def chunk_rows(axes: list[Axis], chunk: list[Variant], metric_rows: list[dict]) -> list[dict]:
    """The results.csv rows of a chunk, from its variants' ``metric_row``s."""
    rows = []
    for v, metric in zip(chunk, metric_rows):
        row = {a.key: _fmt(val) for a, val in zip(axes, v.values)}
        row["seed"] = "" if v.seed is None else v.seed
        row.update(metric)
        rows.append(row)
    return rows


def _run_local(pending, base: dict, source: str, axes: list[Axis], duration: float | None, done) -> None:
    """The chunks one after another on every core, pipelined: while the engine runs a chunk and its
    metrics (its threads and the metrics kernel release the GIL), this thread parses the next chunk's
    configs, which left the cores idle before. A chunk's rows are written before the next chunk starts, so
    a killed sweep still loses at most the chunk that was running."""
    from concurrent.futures import ThreadPoolExecutor

    from .engine import simulate_batch

    def run(c, scens):
        return chunk_rows(axes, c, simulate_batch(scens, reduce=metric_row))

    if not pending:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="sweep-engine") as engine:
        running = engine.submit(run, pending[0][1], chunk_scenarios(base, source, axes, pending[0][1], duration))
        for i, (n, c) in enumerate(pending):
            upcoming = (chunk_scenarios(base, source, axes, pending[i + 1][1], duration)
                        if i + 1 < len(pending) else None)
            done(n, running.result())
            if upcoming is not None:
                running = engine.submit(run, pending[i + 1][1], upcoming)


def metric_row(result) -> dict:
    """A variant's metric columns (and its agent-ticks, ``_agent_ticks``) from its result."""
    m = metrics.of_result(result)
    sync = [a.sync_mean for a in m.agents if not math.isnan(a.sync_mean)]
    return {"rms_e_last5s": max(a.rms_tail for a in m.agents), "max_e_last5s": max(a.max_tail for a in m.agents),
            "mean_sync_err": float(np.mean(sync)) if sync else math.nan, "early_spread": m.early_spread,
            "peak_tau": max(a.peak_torque for a in m.agents), "diverged": result.diverged_at is not None,
            "diverged_at": "" if result.diverged_at is None else result.diverged_at,
            "_agent_ticks": result.n_agent_ticks}


def outcome(row: dict, error_bound: float) -> str:
    """``diverged``: the engine stopped the run (its error passed ``engine.DIVERGENCE_BOUND`` or turned
    non-finite); ``above bound``: it ran to the end but its worst agent's RMS error over the last 5 s exceeds
    ``error_bound``; ``converged``: within it. ``row``: a metric row, or a results.csv row (strings)."""
    if row["diverged"] in (True, "true"):
        return DIVERGED
    return CONVERGED if float(row["rms_e_last5s"]) <= error_bound else ABOVE_BOUND  # NaN: above


def _fmt(value) -> str:
    if isinstance(value, list):
        return "[" + ",".join(_fmt(x) for x in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def _columns(axes: list[Axis]) -> list[str]:
    return [a.key for a in axes] + ["seed", *METRIC_COLUMNS]


def _csv(rows: list[dict], columns: list[str], header: bool) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, columns, extrasaction="ignore", lineterminator="\n")
    if header:
        w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(v) if isinstance(v, (bool, list)) else (repr(v) if isinstance(v, float) else v)
                    for k, v in r.items()})
    return buf.getvalue()


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@dataclass
class SweepSummary:
    """What a sweep did, and what its figures (``analysis.sweepplot.plot_summary``) are drawn from."""
    variants: int
    run: int  # run now (the rest were finished before a --resume)
    agent_ticks: int
    wall_s: float
    results: Path
    out_dir: Path
    axes: tuple  # of Axis
    base: dict  # the base config (raw)
    source: str  # where the base config came from
    duration: float | None
    error_bound: float  # on rms_e_last5s, in ``unit`` (``outcome``)
    unit: str  # the metrics' unit (``metrics.unit``)

    @property
    def rate(self) -> float:
        return self.agent_ticks / self.wall_s if self.wall_s > 0 else 0.0


#: agent-ticks per chunk: a few seconds of one core's work (a Dask task costs ~1 ms), and ~200 MB of
#: recorded q, e, tau (48 bytes per agent-tick), whatever the sweep's size
CHUNK_AGENT_TICKS = 4e6


def chunk_size_for(base: dict, duration: float | None, target_agent_ticks: float = CHUNK_AGENT_TICKS) -> int:
    """Variants per chunk: about ``target_agent_ticks`` of work, so that a Dask task's ~1 ms overhead does not
    matter and a chunk's arrays stay small."""
    dt = float(base.get("dt", 0.001))
    dur = float(duration if duration is not None else base.get("duration", 30.0))
    per_variant = max(1.0, len(base.get("agents", [])) * (dur / dt + 1))
    return max(1, int(math.ceil(target_agent_ticks / per_variant)))


def sweep(config_path: str, sets: list[str], *, seeds: int = 0, duration: float | None = None,
          out_dir: str | None = None, resume: str | None = None, workers: int | None = None,
          scheduler: str | None = None, chunk: int | None = None, quiet: bool = False,
          error_bound: float | None = None,
          conditions: Callable[[config.Scenario], dict[str, str]] | None = None) -> SweepSummary:
    """Run (or finish) a sweep; returns where the results are and how fast it went (its figures:
    ``analysis.sweepplot.plot_summary``). ``error_bound`` (default: the sweep file's, else
    ``DEFAULT_ERROR_BOUND``; with ``resume``, sweep.json's) decides ``outcome``; ``conditions`` maps a
    variant's scenario to its condition columns of results.csv (none without it)."""

    if resume:
        out = Path(resume)
        try:
            spec = json.loads((out / "sweep.json").read_text())
        except (OSError, ValueError) as exc:
            raise SweepError(f"--resume {resume}: no readable sweep.json ({exc})") from None
        base, source, sets, seeds, duration = (spec["base"], spec["config"], spec["sets"], spec["seeds"],
                                               spec["duration"])
        chunk = spec["chunk"]
        error_bound = _error_bound(spec.get("error_bound", DEFAULT_ERROR_BOUND), f"{resume}/sweep.json: error_bound")
    else:
        source = str(config_path)
        base = _read_yaml(config_path)
        bound_from = "--error-bound"
        if isinstance(base, dict) and "set" in base and "config" in base:  # a sweep file (configs/sweeps/)
            if error_bound is None and "error_bound" in base:
                error_bound, bound_from = base["error_bound"], f"{config_path}: error_bound"
            base, source, sets, seeds, duration = _sweep_file(config_path, base, sets, seeds, duration)
        error_bound = _error_bound(DEFAULT_ERROR_BOUND if error_bound is None else error_bound, bound_from)
        out = Path(out_dir or f"runs/sweep-{Path(config_path).stem}")
    unit = metrics.unit(config.parse(copy.deepcopy(base), source).task_space)  # the base must be valid (exit 2)
    if not sets:
        raise SweepError("give at least one --set KEY=VALUES")
    if seeds < 0:
        raise SweepError(f"--seeds {seeds}: expected 0 or more")
    axes = [parse_set(s) for s in sets]
    if len({a.key for a in axes}) != len(axes):
        raise SweepError("a key is swept twice")
    validate(base, source, axes, duration)
    todo_all = variants(axes, seeds)
    chunk = chunk or chunk_size_for(base, duration)
    chunks = [todo_all[i:i + chunk] for i in range(0, len(todo_all), chunk)]
    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        _write_atomic(out / "sweep.json", json.dumps({
            "config": source, "base": base, "sets": sets, "seeds": seeds, "duration": duration, "chunk": chunk,
            "grid": {a.key: [_fmt(v) for v in a.values] for a in axes}, "variants": len(todo_all),
            "error_bound": error_bound, "error_bound_unit": unit, "versions": _versions()}, indent=1) + "\n")
    columns = _columns(axes)
    pending = [(n, c) for n, c in enumerate(chunks) if not (chunk_dir / f"chunk-{n:06d}.csv").exists()]
    start = time.perf_counter()
    ticks = 0

    def done(n: int, rows: list[dict]) -> None:
        nonlocal ticks
        ticks += sum(r["_agent_ticks"] for r in rows)
        _write_atomic(chunk_dir / f"chunk-{n:06d}.csv", _csv(rows, columns, header=False))
        if not quiet:
            print(f"chunk {n + 1}/{len(chunks)}: {len(rows)} variants", flush=True)

    if scheduler or workers:
        _run_on_dask(pending, base, source, axes, duration, scheduler, workers, done)
    else:
        _run_local(pending, base, source, axes, duration, done)
    wall = time.perf_counter() - start
    parts = [(chunk_dir / f"chunk-{n:06d}.csv").read_text() for n in range(len(chunks))]
    rows = list(csv.DictReader(io.StringIO("".join(parts)), fieldnames=columns))
    extra = [OUTCOME_COLUMN]
    for v, row in zip(todo_all, rows):  # the chunks hold the variants in order
        row[OUTCOME_COLUMN] = outcome(row, error_bound)
        if conditions is not None:
            cond = conditions(config.parse(variant_raw(base, axes, v, duration), source))
            row.update(cond)
            extra += [c for c in cond if c not in extra]
    _write_atomic(out / "results.csv", _csv(rows, columns + extra, header=True))
    return SweepSummary(len(todo_all), sum(len(c) for _, c in pending), ticks, wall, out / "results.csv", out,
                        tuple(axes), base, source, duration, error_bound, unit)


def _error_bound(value, where: str) -> float:
    bound = value if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    if not (math.isfinite(bound) and bound > 0):
        raise SweepError(f"{where} {value!r}: expected a number > 0 (the metrics' unit, deg or mm)")
    return float(bound)


def _read_yaml(path) -> Any:
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SweepError(f"{path}: cannot read ({exc})") from None


SWEEP_FILE_KEYS = ("config", "set", "fixed", "seeds", "duration", "error_bound", "notes")


def _sweep_file(path, spec: dict, sets: list[str], seeds: int, duration: float | None):
    """A sweep file: ``config`` (the base scenario, relative to the file), ``fixed`` (KEY=VALUE set on the
    base first), ``set`` (the axes; --set on the command line adds more), ``seeds``, ``duration``,
    ``error_bound`` (read by ``sweep``)."""
    bad = sorted(set(spec) - set(SWEEP_FILE_KEYS))
    if bad:
        raise SweepError(f"{path}: unknown keys {bad} (a sweep file has {', '.join(SWEEP_FILE_KEYS)})")
    for key in ("set", "fixed"):
        if not isinstance(spec.get(key, []), list) or not all(isinstance(x, str) for x in spec.get(key, [])):
            raise SweepError(f"{path}: {key}: expected a list of KEY=VALUES strings")
    source = str(Path(path).parent / str(spec["config"]))
    base = _read_yaml(source)
    for text in spec.get("fixed", []):
        axis = parse_set(text)
        if len(axis.values) != 1:
            raise SweepError(f"{path}: fixed: {text}: one value, not {len(axis.values)}")
        apply(base, axis.key, axis.path, axis.values[0])
    return (base, source, list(spec["set"]) + list(sets), seeds or int(spec.get("seeds", 0)),
            duration if duration is not None else spec.get("duration"))


def _run_on_dask(pending, base, source, axes, duration, scheduler, workers, done) -> None:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise SweepError("--workers / --scheduler need Dask: pip install 'elsync-rt[cluster]'") from None
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = {client.submit(run_chunk, base, source, axes, c, duration, 1, pure=False): n for n, c in pending}
        for fut in as_completed(futures):
            done(futures[fut], fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _versions() -> dict:
    import platform
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("elsync-rt", "numpy", "numba", "dask", "distributed"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def read_results(path: str | Path) -> list[dict[str, Any]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
