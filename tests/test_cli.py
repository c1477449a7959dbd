"""The elsync command: sim with a log, check-gains, help, and the log it writes."""
import subprocess
import sys

import numpy as np
import pytest

from conftest import CONFIGS, simulated
from elsync_rt.cli import main
from elsync_rt.log.reader import read_log


def test_sim_writes_a_log_with_the_design_schema(tmp_path, capsys):
    out = tmp_path / "ch5.mcap"
    assert main(["sim", str(CONFIGS / "ch5_sim.yaml"), "--duration", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "rms |e| last 5s" in text and "early spread" in text and str(out) in text
    log = read_log(out)
    assert not log.truncated
    assert log.config["name"] == "ch5-sim" and log.config["duration"] == 2.0
    state = log.topics["/agent/2/state"]
    assert len(state.log_time_ns) == 2001
    msg = state.messages[1000]
    for key in ("t", "q", "e", "ef", "rf", "tau", "x", "force", "theta_hat"):
        assert key in msg
    assert msg["t"] == pytest.approx(1.0) and state.log_time_ns[1000] == 1_000_000_000
    peer = log.topics["/agent/2/peer/3"].messages[1500]
    assert set(peer) == {"t", "e", "ef", "delay_requested", "delay_realized", "late"}
    assert peer["delay_realized"] == pytest.approx(peer["delay_requested"], abs=1e-9)
    # the logged numbers are the simulated ones, exactly
    res = simulated("ch5_sim", True, 2.0)
    t, q = state.field("q")
    np.testing.assert_array_equal(q, res.q[1])


def test_sim_no_sync_and_no_log(capsys):
    assert main(["sim", str(CONFIGS / "ch3_exp.yaml"), "--no-sync", "--no-log", "--duration", "1"]) == 0
    assert "sync off" in capsys.readouterr().out


def test_out_and_no_log_conflict(capsys, tmp_path):
    assert main(["sim", str(CONFIGS / "ch3_exp.yaml"), "--no-log", "--out", str(tmp_path / "x.mcap")]) == 2
    assert "contradict" in capsys.readouterr().err


def test_check_gains_reports_each_condition(capsys):
    assert main(["check-gains", str(CONFIGS / "ch3_sim.yaml")]) == 0
    text = capsys.readouterr().out
    assert "Theorem 3.1" in text
    # the thesis's own gains: k3 = 60 against d = 0.025 on link 1->4 fails (docs/thesis.md)
    line = next(l for l in text.splitlines() if "link 1->4" in l and "lambda_min(k3)" in l)
    assert line.strip().startswith("fails") and "60 <= 391.5" in line
    line = next(l for l in text.splitlines() if "link 3->1" in l and "d_ij < 1" in l)
    assert line.strip().startswith("holds") and "d = 0.06 < 1" in line
    assert "not checkable" in text


@pytest.mark.parametrize("verb", ["sim", "check-gains", "bench"])
def test_help(verb):
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", verb, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage: elsync" in r.stdout
