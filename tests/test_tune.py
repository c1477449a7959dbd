"""elsync tune: bound syntax and bad input (one line, exit 2), the limit figures against the device module,
infeasible trials through the constraints, the outputs (best.yaml, trials.csv, figure), --resume, an
identified model file, Dask, and a short run of the thesis demonstration (tools/bench/tune_thesis_demo.py)."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from elsync_rt import config
from elsync_rt.tune.study import TuneError, evaluate, parse_bound, tune

from clirun import run_cli
from conftest import CONFIGS, ROOT

pytest.importorskip("optuna")

CH3 = CONFIGS / "ch3_exp.yaml"
DURATION = 6.0  # the last-5-s window fits; a variant is ~18 k agent-ticks
K1K4 = ["gains.k1=3:30:log", "gains.k4=0.01:0.1:log"]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_bound_syntax():
    b = parse_bound("gains.k3[1]=0.1:10:log")
    assert (b.key, b.path, b.lo, b.hi, b.log) == ("gains.k3[1]", ("gains", "k3", 1), 0.1, 10.0, True)
    assert parse_bound("alpha=50:200").log is False


@pytest.mark.parametrize("args, match", [
    (["--set", "gainz.k3=1:2"], "gainz"),                       # an unknown key: the config's error names it
    (["--set", "links[9].k3=1:2"], "links has 3 entries"),
    (["--set", "law=1:2"], "not a number"),                     # a key that is not a number
    (["--set", "sync=0:1"], "not a number"),
    (["--set", "gains.k3=2:1"], "LO must be below HI"),
    (["--set", "gains.k3=1:1"], "LO must be below HI"),
    (["--set", "gains.k3=0:1:log"], "log range needs LO > 0"),
    (["--set", "gains.k3=-1:1:log"], "log range needs LO > 0"),
    (["--set", "gains.k3=a:1"], "not a number"),
    (["--set", "gains.k3=1:2:lin"], "LO:HI or LO:HI:log"),
    (["--set", "gains.k3=1:2", "--trials", "0"], "at least 1 trial"),
    (["--set", "gains.k3=1:2", "--timeout", "0"], "more than 0 s"),
    (["--set", "gains.k3=1:2", "--seeds", "0"], "at least 1 delay variant"),
    (["--set", "gains.k3=1:2", "--objective", "happiness"], "no such metric"),
    (["--set", "gains.k3=1:2", "--sampler", "magic"], "expected one of"),
    (["--set", "gains.k3=-1:2"], "gains.k3"),                   # a bound the config refuses
    ([], "at least one --set"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, match):
    r = run_cli("tune", CH3, *args, "--out", tmp_path / "t", "--duration", DURATION)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], r.stderr
    assert not (tmp_path / "t" / "study.journal").exists()


def test_without_optuna_one_line_naming_the_extra(tmp_path):
    code = ("import sys; sys.modules['optuna'] = None; from elsync_rt.cli import main; "
            f"sys.exit(main(['tune', {str(CH3)!r}, '--set', 'gains.k1=3:30', '--out', {str(tmp_path)!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["elsync tune: needs Optuna: pip install 'elsync-rt[tune]'"]


def test_the_sustained_force_kernel_is_the_device_modules():
    from devices.touchspec import sustained_force_n
    from elsync_rt.tune.limits import sustained_force

    rng = np.random.default_rng(3)
    f = rng.normal(0.0, 0.5, (4000, 3)) + np.array([0.0, 0.6, 0.0])
    assert sustained_force(f, 0.001) == pytest.approx(sustained_force_n(f, 0.001), rel=1e-9)


def test_a_trial_reads_the_limits_from_the_commands_before_any_clamp():
    """The shipped hand-tuned gains are within the limits (the config's evidence: 85 % of the shoulder's
    clamp, sustained tip force under 0.88 N); a trial with 3x k3 asks more than the clamp at t = 0 and is
    infeasible though the clamped plant converges."""
    from elsync_rt.sim.engine import simulate

    base = yaml.safe_load(CH3.read_text())
    scen = config.parse(base, str(CH3))
    cons = ("diverged", "torque", "sustained_force")
    ok = evaluate(base, str(CH3), [], {}, [None], None, "rms_e_last5s", cons)
    res = simulate(scen, record_all=False)
    use = max(float((np.abs(res.tau[i]).max(axis=0) / scen.agents[i].device.torque_limit).max())
              for i in range(len(scen.agents)))
    assert ok["constraints"]["torque"] == pytest.approx(use - 1.0)
    assert -0.2 < ok["constraints"]["torque"] < 0 and ok["constraints"]["sustained_force"] < 0 and ok["feasible"]
    b = parse_bound("gains.k3=0.1:10")
    hot = evaluate(base, str(CH3), [b], {"gains.k3": 1.2}, [None], DURATION, "rms_e_last5s", cons)
    assert hot["constraints"]["torque"] > 0 and not hot["feasible"] and hot["diverged"] == 0


def test_a_study_writes_best_yaml_trials_csv_and_the_figure_and_resumes(tmp_path):
    out = tmp_path / "t"
    r = run_cli("tune", CH3, *sum((["--set", s] for s in K1K4), []), "--trials", "6", "--seeds", "2",
                "--duration", DURATION, "--seed", "1", "--holdout", "2", "--out", out,
                "--start", "gains.k1=10", "--start", "gains.k4=0.03")
    assert r.returncode == 0, r.stderr
    assert "trial 6/6: best rms_e_last5s" in r.stdout and "left" in r.stdout
    assert "held out (2 delay variants the study never saw)" in r.stdout
    assert "elsync check-gains" in r.stdout and "sufficient conditions fail" in r.stdout  # its verdict
    rows = _rows(out / "trials.csv")
    assert len(rows) == 6 and set(rows[0]) >= {"trial", "state", "gains.k1", "gains.k4", "objective", "feasible",
                                               "c_diverged", "c_torque", "c_sustained_force", "rms_e_last5s"}
    assert float(rows[0]["gains.k1"]) == 10.0  # --start: the first trial
    feasible = [r for r in rows if r["feasible"] == "true"]
    assert feasible and all(float(r[c]) <= 0 for r in feasible for c in ("c_diverged", "c_torque",
                                                                            "c_sustained_force"))
    best = min(feasible, key=lambda r: float(r["objective"]))
    text = (out / "best.yaml").read_text()
    assert f"trial {best['trial']} of study elsync-tune" in text.splitlines()[0]
    tuned = yaml.safe_load(text)
    assert tuned["gains"]["k1"] == [float(f"{float(best['gains.k1']):.4g}")] * 2
    config.load(out / "best.yaml")  # a valid scenario
    assert (out / "tune.png").stat().st_size > 10_000
    # a second run without --resume refuses the directory; with it, the study is completed to --trials
    again = run_cli("tune", CH3, *sum((["--set", s] for s in K1K4), []), "--duration", DURATION,
                    "--seeds", "2", "--out", out)
    assert again.returncode == 2 and "--resume" in again.stderr
    more = run_cli("tune", CH3, *sum((["--set", s] for s in K1K4), []), "--trials", "8", "--seeds", "2",
                   "--duration", DURATION, "--holdout", "0", "--out", out, "--resume")
    assert more.returncode == 0, more.stderr
    assert "8 trials in the study (2 run now" in more.stdout
    assert [r["trial"] for r in _rows(out / "trials.csv")] == [str(i) for i in range(8)]
    changed = run_cli("tune", CH3, "--set", "gains.k1=3:40:log", "--set", K1K4[1], "--trials", "8",
                      "--seeds", "2", "--duration", DURATION, "--out", out, "--resume")
    assert changed.returncode == 2 and "bounds differ" in changed.stderr


def test_an_identified_model_file_replaces_the_plant(tmp_path):
    """--model FILE: the file's params: are every agent's plant; a wrong model is one line, exit 2."""
    info = config.load(CH3).model_info
    heavy = [float(v) * (3.0 if i == 0 else 1.0) for i, v in enumerate(info.default_params)]
    model = tmp_path / "identified.yaml"
    model.write_text(yaml.safe_dump({"model": "touch2", "params": heavy}))
    res = tune(str(CH3), ["gains.k1=9:11"], trials=1, seeds=1, duration=DURATION, out_dir=str(tmp_path / "a"),
               holdout=0, plot=False, progress=None, model=str(model), start=["gains.k1=10"])
    tuned = yaml.safe_load(res.best_yaml.read_text()) if res.best_yaml else None
    base = tune(str(CH3), ["gains.k1=9:11"], trials=1, seeds=1, duration=DURATION, out_dir=str(tmp_path / "b"),
                holdout=0, plot=False, progress=None, start=["gains.k1=10"])
    assert _rows(res.trials_csv)[0]["rms_e_last5s"] != _rows(base.trials_csv)[0]["rms_e_last5s"]
    if tuned is not None:
        assert all(a["params"] == heavy for a in tuned["agents"])
    model.write_text(yaml.safe_dump({"model": "touch3", "params": heavy}))
    with pytest.raises(TuneError, match="model 'touch3', the config's is 'touch2'"):
        tune(str(CH3), ["gains.k1=9:11"], trials=1, out_dir=str(tmp_path / "c"), model=str(model), progress=None)


def test_trials_on_a_local_dask_cluster(tmp_path):
    """--workers 2: a LocalCluster of 2 processes runs the trials; the same trial gives the same numbers."""
    pytest.importorskip("dask.distributed")
    a = tune(str(CH3), K1K4, trials=3, seeds=2, duration=DURATION, out_dir=str(tmp_path / "dask"), workers=2,
             holdout=0, plot=False, progress=None, start=["gains.k1=10", "gains.k4=0.03"])
    b = tune(str(CH3), K1K4, trials=1, seeds=2, duration=DURATION, out_dir=str(tmp_path / "local"),
             holdout=0, plot=False, progress=None, start=["gains.k1=10", "gains.k4=0.03"])
    ra, rb = _rows(a.trials_csv), _rows(b.trials_csv)
    assert len(ra) == 3 and all(r["state"] == "complete" for r in ra)
    assert ra[0]["rms_e_last5s"] == rb[0]["rms_e_last5s"] and ra[0]["c_torque"] == rb[0]["c_torque"]


def test_the_thesis_demonstration_short(tmp_path):
    """tools/bench/tune_thesis_demo.py with a tiny budget: it starts from the thesis's gains (infeasible), writes
    best.yaml, compares it with the shipped hand-tuned gains on held-out variants and prints the verdict."""
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "bench" / "tune_thesis_demo.py"), "ch3_exp", "--trials", "4",
                        "--seeds", "1", "--duration", str(DURATION), "--holdout", "1", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1), r.stderr
    assert "thesis gains: rms_e_last5s" in r.stdout and "(infeasible; " in r.stdout.splitlines()[0]
    assert "shipped hand-tuned gains" in r.stdout
    assert (tmp_path / "ch3_exp" / "trials.csv").exists()
