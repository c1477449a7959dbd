"""Deployment keys: refused starts on non-loopback addresses, key sources, and the key never logged."""
import os
import subprocess
import sys

import yaml

from conftest import CONFIGS
from livehelpers import scenario_file
from elsync_rt.log.reader import read_log


def _agent(cfg, tmp_path, env=None):
    return subprocess.run([sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg), "--id", "1",
                           "--out", str(tmp_path / "a.mcap"), "--duration", "1", "--no-realtime"],
                          capture_output=True, text=True, timeout=60, env=env)


def test_non_loopback_without_key_refuses_to_start(tmp_path):
    data = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())
    data["agents"][1]["address"] = "10.99.0.2:47002"
    cfg = tmp_path / "lab.yaml"
    cfg.write_text(yaml.safe_dump(data))
    r = _agent(cfg, tmp_path)
    assert r.returncode == 2
    assert "10.99.0.2" in r.stderr and "key" in r.stderr and str(cfg) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_short_or_missing_key_is_a_config_error(tmp_path):
    (tmp_path / "short.key").write_text("tooshort")
    cfg = scenario_file(tmp_path, network={"key_file": "short.key"})
    r = _agent(cfg, tmp_path)
    assert r.returncode == 2 and "at least 16" in r.stderr
    cfg = scenario_file(tmp_path, network={"key_env": "ELSYNC_TEST_KEY_UNSET"})
    env = {k: v for k, v in os.environ.items() if k != "ELSYNC_TEST_KEY_UNSET"}
    r = _agent(cfg, tmp_path, env)
    assert r.returncode == 2 and "ELSYNC_TEST_KEY_UNSET" in r.stderr


def test_keyed_run_works_and_the_key_is_not_in_the_log(tmp_path):
    secret = "correct horse battery staple 42"
    cfg = scenario_file(tmp_path, network={"key_env": "ELSYNC_TEST_KEY"})
    env = dict(os.environ, ELSYNC_TEST_KEY=secret)
    procs = [subprocess.Popen([sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(cfg), "--id", str(i),
                               "--out", str(tmp_path / f"a{i}.mcap"), "--duration", "2", "--no-realtime"],
                              stderr=subprocess.PIPE, text=True, env=env) for i in (1, 2, 3)]
    for p in procs:
        _, err = p.communicate(timeout=90)
        assert p.returncode == 0, err
    for i in (1, 2, 3):
        raw = (tmp_path / f"a{i}.mcap").read_bytes()
        assert secret.encode() not in raw
        log = read_log(tmp_path / f"a{i}.mcap")
        assert log.config["network"]["key_env"] == "ELSYNC_TEST_KEY"
        assert len(log.topics[f"/agent/{i}/state"].log_time_ns) > 1500
