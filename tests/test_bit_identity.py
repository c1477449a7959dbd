"""Proof that a refactoring changed nothing: digests of the five thesis scenarios.

For each scenario of ``configs/`` the simulator's result arrays and its metrics
(as ``elsync sim`` prints them, every float's repr), and for ch3_sim and ch5_sim
the messages of the MCAP log (topic, log time, bytes; ``/config`` without the file path) are
hashed and compared with ``tests/data/bit_identity.json``, recorded on main
before the law-registry redesign. Any change in arithmetic, order
of operations, logged fields or their encoding changes a digest.

To re-record after an intended change of numbers (say why in the commit):
``ELSYNC_RECORD_DIGESTS=1 python -m pytest tests/test_bit_identity.py``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from elsync_rt import config
from elsync_rt import metrics
from elsync_rt.sim import engine, simlog

ROOT = Path(__file__).resolve().parents[1]
DIGESTS = Path(__file__).parent / "data" / "bit_identity.json"
SCENARIOS = ("ch3_sim", "ch3_exp", "ch4_sim", "ch4_exp", "ch5_sim")
RESULT_FIELDS = ("t", "q", "x", "e", "ef", "rf", "tau", "force", "theta_hat", "b_hat", "peer", "delay_requested",
                 "delay_realized", "late")
RECORD = os.environ.get("ELSYNC_RECORD_DIGESTS") == "1"
# the scenarios whose MCAP messages are hashed too (a joint-space and a task-space law: every state field);
# all five logs were checked identical while the redesign landed (2026-12-15)
LOGGED = ("ch3_sim", "ch5_sim")


def _result_digest(result) -> str:
    h = hashlib.sha256()
    for name in RESULT_FIELDS:
        a = getattr(result, name)
        h.update(name.encode() + b"\0")
        h.update(b"None" if a is None else repr((a.dtype.str, a.shape)).encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _metrics_digest(result) -> str:
    text = json.dumps(asdict(metrics.of_result(result)), sort_keys=True, default=repr)
    return hashlib.sha256(repr(metrics.of_result(result)).encode() + text.encode()).hexdigest()


def _log_digest(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            data = message.data
            if channel.topic == "/config":
                cfg = orjson.loads(data)
                cfg["_source"].pop("file")
                data = orjson.dumps(cfg, option=orjson.OPT_SORT_KEYS)
            h.update(channel.topic.encode() + b"\0" + schema.data + str(message.log_time).encode() + b"\0" + data)
            n += 1
    return h.hexdigest(), n


def _digests(name: str, tmp_path: Path) -> dict:
    scen = config.load(ROOT / "configs" / f"{name}.yaml")
    result = engine.simulate(scen)
    out = {"result": _result_digest(result), "metrics": _metrics_digest(result)}
    if name in LOGGED:
        log = tmp_path / f"{name}.mcap"
        simlog.write(result, log)
        out["log"], out["messages"] = _log_digest(log)
    if name == "ch3_sim":  # the velocity-form cross-check of the adaptive law
        out["velocity_form"] = _result_digest(engine.simulate(scen, velocity_form=True))
    return out


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_is_bit_identical_to_the_recorded_digest(name, tmp_path):
    got = _digests(name, tmp_path)
    recorded = json.loads(DIGESTS.read_text()) if DIGESTS.exists() else {}
    if RECORD:
        recorded[name] = got
        DIGESTS.write_text(json.dumps(recorded, indent=1, sort_keys=True) + "\n")
    assert name in recorded, f"no digest recorded for {name}"
    assert got == recorded[name]
