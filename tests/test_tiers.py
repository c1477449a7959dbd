"""The tiers' guard (tests/conftest.py) knows an agent process when it sees one."""
from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import agent_command


@pytest.mark.parametrize("args, verb", [
    ([sys.executable, "-m", "elsync_rt.cli", "agent", "--config", "c.yaml", "--id", "1"], "agent"),
    ([sys.executable, "-m", "elsync_rt.cli", "launch", "c.yaml"], "launch"),
    (["/venv/bin/elsync", "demo", "--duration", "2"], "demo"),
    ("elsync launch c.yaml --no-realtime", "launch"),
    ([sys.executable, "-m", "elsync_rt.runtime.agent"], "agent module"),
    ([sys.executable, "-m", "elsync_rt.cli", "agent", "--help"], None),
    ([sys.executable, "-m", "elsync_rt.cli", "sim", "c.yaml"], None),
    (["elsync", "device", "check"], None),
    ([sys.executable, "-c", "print(1)"], None),
])
def test_agent_commands_are_recognised(args, verb):
    assert agent_command(args) == verb


def test_a_test_not_marked_live_may_run_other_processes():
    assert subprocess.run([sys.executable, "-c", "pass"]).returncode == 0
