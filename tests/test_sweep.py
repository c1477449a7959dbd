"""elsync sweep: grid syntax, one row per variant equal to elsync sim of that variant, its outcome against the
error bound, its gain conditions as check-gains decides them, random delays in their bounds, divergence flagged
alone, resume after a kill, and the same results on a Dask cluster."""
from __future__ import annotations

import copy
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from elsync_rt import config
from elsync_rt import metrics
from elsync_rt.analysis import gaincheck
from elsync_rt.models.signals import eval_scalar, rate_bound
from elsync_rt.sim import engine
from elsync_rt.sim.sweep import (
    ABOVE_BOUND, CONVERGED, DEFAULT_ERROR_BOUND, DIVERGED, METRIC_COLUMNS, OUTCOME_COLUMN, SweepError, apply,
    outcome, parse_set, parse_values, random_delays, sweep, variant_raw, variants,
)

from clirun import run_cli
from conftest import CONFIGS

CH3 = CONFIGS / "ch3_sim.yaml"
DURATION = 6.0  # the metrics' last-5-s window fits; a variant is ~30 k agent-ticks


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------
# syntax

def test_values_syntax():
    assert parse_values("1,2.5,true", "k") == (1, 2.5, True)
    assert parse_values("0:1:5", "k") == (0.0, 0.25, 0.5, 0.75, 1.0)
    assert np.allclose(parse_values("1:100:3:log", "k"), (1.0, 10.0, 100.0))
    assert parse_values("[10,20];[30, 40]", "k") == ([10, 20], [30, 40])


def test_key_syntax_and_apply():
    assert config.parse_key("links[*].delay.amp") == ("links", "*", "delay", "amp")
    assert config.parse_key("gains.k3[1]") == ("gains", "k3", 1)
    raw = yaml.safe_load(CH3.read_text())
    apply(raw, "gains.k3", ("gains", "k3"), 70)  # a scalar for a vector: every axis
    apply(raw, "gains.k4[1]", ("gains", "k4", 1), 9)
    apply(raw, "links[*].delay.amp", ("links", "*", "delay", "amp"), 0.01)
    assert raw["gains"]["k3"] == [70, 70] and raw["gains"]["k4"] == [3, 9]
    assert all(l["delay"]["amp"] == 0.01 for l in raw["links"])


@pytest.mark.parametrize("arg, match", [
    ("gains.k3", "expected KEY=VALUES"),
    ("gains..k3=1", "cannot read the key"),
    ("gains.k3=1:2", "a range is a:b:n"),
    ("gains.k3=1:2:x", "n must be an integer"),
    ("gains.k3=0:2:3:log", "log range needs"),
    ("gains.k3=abc", "not a number"),
    ("gains.k3=[1,2];3", "vectors are"),
    ("alpha=nan", "not finite"),
])
def test_bad_set_syntax_is_one_clear_error(arg, match):
    with pytest.raises(SweepError, match=match):
        parse_set(arg)


@pytest.mark.parametrize("args, match", [
    (["--set", "gainz.k3=1"], "gainz"),              # the config's own error names the key
    (["--set", "gains.k3=-5"], "gains.k3"),           # a value the config refuses
    (["--set", "links[9].k3=1"], "links has 5 entries"),
    (["--set", "alpha.x=1"], "alpha is not a mapping"),
    (["--set", "gains.k3=1", "--seeds", "-1"], "--seeds"),
    ([], "at least one --set"),
])
def test_bad_key_or_values_exit_2_with_one_line(tmp_path, args, match):
    r = run_cli("sweep", CH3, "--out", tmp_path / "s", "--duration", "1", *args)
    assert r.returncode == 2, r.stdout + r.stderr
    assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# --------------------------------------------------------------------------
# results

@pytest.fixture(scope="module")
def k3_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    summary = sweep(str(CH3), ["gains.k3=20,90", "alpha=0.01,0.5"], duration=DURATION, out_dir=str(out), chunk=3,
                    quiet=True, conditions=gaincheck.condition_columns)  # as elsync sweep does
    return out, summary


def test_results_have_one_row_per_variant_with_the_documented_columns(k3_sweep):
    out, summary = k3_sweep
    rows = _rows(out / "results.csv")
    assert summary.variants == len(rows) == 4
    links = [f"{l['from']}->{l['to']}" for l in yaml.safe_load(CH3.read_text())["links"]]
    conditions = [f"cond_{kind}[{link}]" for link in links for kind in ("d", "k3", "k5")]
    assert list(rows[0]) == ["gains.k3", "alpha", "seed", *METRIC_COLUMNS, OUTCOME_COLUMN, *conditions]
    assert [(r["gains.k3"], r["alpha"]) for r in rows] == [("20", "0.01"), ("20", "0.5"), ("90", "0.01"),
                                                           ("90", "0.5")]
    assert (out / "sweep.json").exists() and len(list((out / "chunks").glob("*.csv"))) == 2


def test_a_variant_gives_the_metrics_of_elsync_sim_of_that_variant(k3_sweep):
    out, _ = k3_sweep
    row = _rows(out / "results.csv")[2]  # k3 = 90, alpha = 0.01
    raw = yaml.safe_load(CH3.read_text())
    raw["gains"]["k3"] = [90, 90]
    raw["alpha"] = 0.01
    raw["duration"] = DURATION
    m = metrics.of_result(engine.simulate(config.parse(raw, str(CH3))))
    want = {"rms_e_last5s": max(a.rms_tail for a in m.agents), "max_e_last5s": max(a.max_tail for a in m.agents),
            "mean_sync_err": np.mean([a.sync_mean for a in m.agents]), "early_spread": m.early_spread,
            "peak_tau": max(a.peak_torque for a in m.agents)}
    for k, v in want.items():
        assert math.isclose(float(row[k]), v, rel_tol=1e-9, abs_tol=1e-12), k
    assert row["diverged"] == "false" and row["diverged_at"] == ""
    # and sync matters: different k3 give different sync errors (the sweep really changed the gain)
    rows = _rows(out / "results.csv")
    assert float(rows[0]["mean_sync_err"]) != float(rows[2]["mean_sync_err"])


def test_a_diverging_variant_stops_alone_and_is_flagged(tmp_path):
    sweep(str(CH3), ["gains.gamma_theta=[80,10,10,100,100];[1e9,1e9,1e9,1e9,1e9]"], duration=2.0,
          out_dir=str(tmp_path), quiet=True)
    ok, bad = _rows(tmp_path / "results.csv")
    assert ok["diverged"] == "false" and math.isfinite(float(ok["rms_e_last5s"]))
    assert bad["diverged"] == "true" and 0.0 < float(bad["diverged_at"]) < 0.5
    assert bad[OUTCOME_COLUMN] == DIVERGED and ok[OUTCOME_COLUMN] != DIVERGED
    assert not any(k.startswith("cond_") for k in ok)  # no conditions asked for: none tabulated


def test_outcome_tells_divergence_from_an_error_above_the_bound():
    assert outcome({"diverged": "true", "rms_e_last5s": "0.5"}, 10.0) == DIVERGED  # the engine's flag decides
    assert outcome({"diverged": True, "rms_e_last5s": 0.5}, 10.0) == DIVERGED
    assert outcome({"diverged": "false", "rms_e_last5s": "2800.0"}, 10.0) == ABOVE_BOUND
    assert outcome({"diverged": "false", "rms_e_last5s": "nan"}, 10.0) == ABOVE_BOUND
    assert outcome({"diverged": "false", "rms_e_last5s": "10.0"}, 10.0) == CONVERGED
    assert outcome({"diverged": False, "rms_e_last5s": 1.6}, 10.0) == CONVERGED


def test_the_outcome_column_follows_the_error_bound_and_sweep_json_states_it(k3_sweep, tmp_path):
    out, summary = k3_sweep
    rows = _rows(out / "results.csv")
    assert summary.error_bound == DEFAULT_ERROR_BOUND and summary.unit == "deg"
    spec = json.loads((out / "sweep.json").read_text())
    assert spec["error_bound"] == DEFAULT_ERROR_BOUND and spec["error_bound_unit"] == "deg"
    assert [r[OUTCOME_COLUMN] for r in rows] == [outcome(r, DEFAULT_ERROR_BOUND) for r in rows]
    # a bound between the rows' errors splits them, from the same chunks (a resume re-tabulates)
    rms = sorted(float(r["rms_e_last5s"]) for r in rows)
    bound = (rms[0] + rms[-1]) / 2
    copy_dir = tmp_path / "copy"
    (copy_dir / "chunks").mkdir(parents=True)
    (copy_dir / "sweep.json").write_text((out / "sweep.json").read_text().replace(
        f'"error_bound": {DEFAULT_ERROR_BOUND}', f'"error_bound": {bound!r}'))
    for f in (out / "chunks").glob("*.csv"):
        (copy_dir / "chunks" / f.name).write_text(f.read_text())
    again = sweep(None, [], resume=str(copy_dir), quiet=True)
    got = {(r["gains.k3"], r["alpha"]): r[OUTCOME_COLUMN] for r in _rows(again.results)}
    assert again.error_bound == bound and set(got.values()) == {CONVERGED, ABOVE_BOUND}
    assert got == {(r["gains.k3"], r["alpha"]): CONVERGED if float(r["rms_e_last5s"]) <= bound else ABOVE_BOUND
                   for r in rows}


@pytest.mark.parametrize("args, match", [
    (["--error-bound", "0"], "--error-bound"),
    (["--error-bound", "-3"], "--error-bound"),
    (["--error-bound", "inf"], "--error-bound"),
])
def test_a_bad_error_bound_exits_2(tmp_path, args, match):
    r = run_cli("sweep", CH3, "--set", "gains.k3=20", "--out", tmp_path / "s", "--duration", "1", *args)
    assert r.returncode == 2 and match in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = run_cli("sweep", "--resume", tmp_path / "s", "--error-bound", "5")
    assert r.returncode == 2 and "--error-bound" in r.stderr, r.stderr


def _check_gains_statuses(config_file: Path) -> dict[str, str]:
    """``elsync check-gains``'s verdict per per-link condition, read from its printed report."""
    r = run_cli("check-gains", config_file)
    assert r.returncode == 0, r.stderr
    out = {}
    for line in r.stdout.splitlines():
        status, _, rest = line.strip().partition("  ")
        if status in ("holds", "fails") and rest.strip().startswith("link "):
            link, _, statement = rest.strip()[len("link "):].partition(": ")
            kind = next(k for k, s in gaincheck.LINK_CONDITIONS.items() if statement.startswith(s))
            out[f"cond_{kind}[{link}]"] = status
    return out


def test_the_condition_columns_are_what_check_gains_prints_for_that_variant(k3_sweep, tmp_path):
    """One column per checkable condition, holds/fails as `elsync check-gains` decides it on the variant's config
    (k3 = 90 holds on some links and not on others; k5 fails everywhere with alpha = 0.01, holds nowhere)."""
    out, _ = k3_sweep
    rows = _rows(out / "results.csv")
    for row in (rows[2], rows[3]):  # k3 = 90, alpha = 0.01 and 0.5
        raw = yaml.safe_load(CH3.read_text())
        raw["gains"]["k3"] = [90, 90]
        raw["alpha"] = float(row["alpha"])
        raw["duration"] = DURATION
        variant = tmp_path / f"alpha{row['alpha']}.yaml"
        variant.write_text(yaml.safe_dump(raw))
        printed = _check_gains_statuses(variant)
        tabulated = {k: v for k, v in row.items() if k.startswith("cond_")}
        assert tabulated == printed and len(printed) == 3 * len(raw["links"])
        assert {v for k, v in tabulated.items() if k.startswith("cond_k3")} == {"holds", "fails"}
        assert all(v == "fails" for k, v in tabulated.items() if k.startswith("cond_k5"))


def test_a_sweep_file_states_its_error_bound(tmp_path):
    sweep_file = tmp_path / "k3.yaml"
    sweep_file.write_text(f"config: {CH3}\nset: [gains.k3=20]\nduration: 1\nerror_bound: 2.5\n")
    summary = sweep(str(sweep_file), [], out_dir=str(tmp_path / "s"), quiet=True)
    assert summary.error_bound == 2.5
    assert sweep(str(sweep_file), [], out_dir=str(tmp_path / "t"), quiet=True, error_bound=7.0).error_bound == 7.0
    sweep_file.write_text(f"config: {CH3}\nset: [gains.k3=20]\nerror_bound: big\n")
    with pytest.raises(SweepError, match="error_bound"):
        sweep(str(sweep_file), [], out_dir=str(tmp_path / "u"), quiet=True)


def test_resume_runs_only_the_missing_chunks(k3_sweep, tmp_path):
    out, _ = k3_sweep
    copy_dir = tmp_path / "copy"
    (copy_dir / "chunks").mkdir(parents=True)
    (copy_dir / "sweep.json").write_text((out / "sweep.json").read_text())
    first = sorted((out / "chunks").glob("*.csv"))[0]
    (copy_dir / "chunks" / first.name).write_text(first.read_text())  # a sweep killed after its first chunk
    r = run_cli("sweep", "--resume", copy_dir)
    assert r.returncode == 0, r.stderr
    assert "(1 run now)" in r.stdout and "chunk 2/2" in r.stdout and "chunk 1/2" not in r.stdout
    assert (copy_dir / "results.csv").read_text() == (out / "results.csv").read_text()


def test_the_same_sweep_on_a_local_dask_cluster_gives_identical_results(k3_sweep, tmp_path):
    """A real LocalCluster with 2 worker processes (the cluster extra): every row identical to the in-process run."""
    out, _ = k3_sweep
    summary = sweep(str(CH3), ["gains.k3=20,90", "alpha=0.01,0.5"], duration=DURATION, out_dir=str(tmp_path),
                    chunk=3, workers=2, quiet=True, conditions=gaincheck.condition_columns)
    assert summary.variants == 4
    assert (tmp_path / "results.csv").read_text() == (out / "results.csv").read_text()


# --------------------------------------------------------------------------
# random delay realizations

def test_random_delays_stay_inside_the_links_bounds_and_follow_the_seed():
    base = yaml.safe_load(CH3.read_text())
    t = np.linspace(0.0, 60.0, 6001)
    realized = {}
    for seed in (0, 1):
        raw = copy.deepcopy(base)
        random_delays(raw, seed)
        scen = config.parse(raw, "seeded")
        for l, (link, node) in enumerate(zip(scen.links, base["links"])):
            d = node["delay"]
            T = np.array([eval_scalar(x, link.delay.offset[0], link.delay.terms) for x in t])
            assert np.all(np.abs(T - d["mean"]) <= d["amp"] + 1e-12)
            assert rate_bound(link.delay.terms) <= d["amp"] * d["freq"] + 1e-12
            realized[(seed, l)] = T
    assert not np.allclose(realized[(0, 0)], realized[(1, 0)])  # another seed, another realization
    raw = copy.deepcopy(base)
    random_delays(raw, 0)
    again = config.parse(raw, "seeded").links[0]
    assert np.array_equal(np.array([eval_scalar(x, again.delay.offset[0], again.delay.terms) for x in t]),
                          realized[(0, 0)])


def test_seeds_multiply_the_grid():
    axes = [parse_set("gains.k3=1,2")]
    vs = variants(axes, 3)
    assert [(v.values, v.seed) for v in vs] == [((1,), 0), ((1,), 1), ((1,), 2), ((2,), 0), ((2,), 1), ((2,), 2)]
    raw = variant_raw(yaml.safe_load(CH3.read_text()), axes, vs[4], 1.0)
    assert raw["gains"]["k3"] == [2, 2] and "terms" in raw["links"][0]["delay"] and raw["duration"] == 1.0


def test_figures_map_for_two_axes_lines_for_one(k3_sweep, tmp_path):
    from elsync_rt.analysis.sweepplot import plot_summary

    out, summary = k3_sweep
    assert plot_summary(summary) == (out / "map.png",) and (out / "map.png").stat().st_size > 10_000
    one = sweep(str(CH3), ["gains.k3=20,90"], duration=DURATION, out_dir=str(tmp_path), quiet=True)
    assert plot_summary(one) == (tmp_path / "lines.png",) and (tmp_path / "lines.png").stat().st_size > 10_000


def test_the_shipped_sweep_file_is_a_k3_by_delay_grid_of_ch3_sim():
    from elsync_rt.sim.sweep import _read_yaml, _sweep_file, validate

    path = CONFIGS / "sweeps" / "ch3_k3_delay.yaml"
    base, source, sets, seeds, duration = _sweep_file(path, _read_yaml(path), [], 0, None)
    axes = [parse_set(s) for s in sets]
    assert [a.key for a in axes] == ["gains.k3", "links[*].delay.amp"] and len(variants(axes, seeds)) == 54
    assert all(l["delay"]["freq"] == 1.0 and l["delay"]["mean"] == 0.5 for l in base["links"])  # d_ij = amp
    validate(base, source, axes, duration)
    assert (CONFIGS.parent / "docs" / "sweeps" / "ch3_k3_delay" / "map.png").exists()


def test_the_shipped_results_tabulate_outcomes_and_conditions_as_their_readme_states():
    docs = CONFIGS.parent / "docs" / "sweeps" / "ch3_k3_delay"
    rows = _rows(docs / "results.csv")
    spec = json.loads((docs / "sweep.json").read_text())
    assert spec["error_bound"] == 10 and spec["error_bound_unit"] == "deg"
    conds = [k for k in rows[0] if k.startswith("cond_")]
    assert len(conds) == 3 * 5  # d, k3, k5 on each of ch3_sim's five links
    assert all(r[k] == "fails" for r in rows for k in conds if k.startswith("cond_k5"))
    k3_fails = [r for r in rows if any(r[k] == "fails" for k in conds if k.startswith("cond_k3"))]
    converged = [r for r in rows if r[OUTCOME_COLUMN] == CONVERGED]
    readme = (docs / "README.md").read_text()
    assert f"{len(converged)} of the {len(rows)} runs converge" in readme
    assert f"the k3 bound in {len(rows) - len(k3_fails)} of {len(rows)}" in readme
    assert f"{sum(r in converged for r in k3_fails)} of them also fail the k3 bound" in readme
    assert sorted(float(r["links[*].delay.amp"]) for r in rows if r[OUTCOME_COLUMN] == DIVERGED) == \
        pytest.approx([0.02, 0.10, 0.18])
