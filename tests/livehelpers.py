"""Helpers for tests that run real agent processes on loopback."""
from __future__ import annotations

import importlib.util
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from conftest import CONFIGS, ROOT


def load_tool(name: str):
    """The testbed harness ``tools/testbed/<name>.py`` as the module ``name`` (loaded once)."""
    path = ROOT / "tools" / "testbed" / f"{name}.py"
    known = sys.modules.get(name)
    if known is not None and Path(getattr(known, "__file__", "")) == path:
        return known
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


#: the watchdog of every live test's agents, which run without real-time priority (tools/testbed/hostile.py's)
NO_REALTIME_WATCHDOG_OVERRUNS = load_tool("hostile").NO_REALTIME_WATCHDOG_OVERRUNS

#: an agent's overrides under which its law's command overflows (test_faults, test_fastloop): theta_hat(p2) =
#: 1e308 and b_hat = 1.7e308 held (no adaptation), so tau_1 = 1e308 q_d1'' - 1.7e308 overflows to -inf at the
#: first tick where q_d1'' < -0.097 rad/s^2 (``overflow_tick``)
BLOWUP = {"theta_hat0": [0.0, 1e308, 0.0, 0.0], "b_hat0": [1.7e308, 0.0],
          "gains": {"gamma_theta": [0.0, 0.0, 0.0, 0.0], "gamma_b": [0.0, 0.0]}}


def overflows(scen, t: float) -> bool:
    """``BLOWUP``'s command at time ``t`` (s) is -inf, from the trajectory alone (the other terms are far below
    one ulp)."""
    import math

    import numpy as np

    from elsync_rt.models.signals import eval_signal

    des = np.empty((4, 2))
    eval_signal(t, scen.desired.offset, scen.desired.terms, des)
    return not math.isfinite(float(des[2, 0]) * 1e308 - 1.7e308)


def overflow_tick(scen, n_ticks: int):
    """The first grid tick below ``n_ticks`` at which ``BLOWUP``'s command overflows; None if none."""
    for k in range(n_ticks):
        if overflows(scen, k * scen.dt):
            return k
    return None


def free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def scenario_file(tmp_path: Path, name: str = "ch3_exp", **over) -> Path:
    """A copy of a shipped scenario on free loopback ports, with top-level overrides."""
    data = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    for a, port in zip(data["agents"], free_ports(len(data["agents"]))):
        a["address"] = f"127.0.0.1:{port}"
    # the tests run agents without real-time priority on shared 2-core machines: a busy neighbour
    # can make many ticks late; keep the watchdog for truly stuck loops (50 % of ticks) so a loaded
    # machine does not stop a test run (the default, 10 %, is for real experiments)
    data.setdefault("network", {})["watchdog_overruns"] = NO_REALTIME_WATCHDOG_OVERRUNS
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def agent_cmd(config: Path, agent_id: int, out: Path, duration: float, *extra: str) -> list[str]:
    return [sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(config), "--id", str(agent_id),
            "--out", str(out), "--duration", str(duration), "--no-realtime", *extra]


def start_agent(config: Path, agent_id: int, out: Path, duration: float, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(agent_cmd(config, agent_id, out, duration, *extra), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def events(log, agent_id: int) -> list[dict]:
    return list(log.topics[f"/agent/{agent_id}/events"].messages)


def wait_started(paths, timeout_s: float = 90.0) -> None:
    """Wait until each agent's log (being written) holds its ``start`` event: the run has begun.

    A fixed sleep raced the agents' start-up (imports, the compiled kernels' cache, the barrier): 4-7 s
    on a 2-core machine, more when it is loaded, so a signal meant for a running agent could come before
    its first tick.
    """
    from elsync_rt.log.reader import read_log

    deadline = time.monotonic() + timeout_s
    pending = [Path(p) for p in paths]
    while pending:
        assert time.monotonic() < deadline, f"not started within {timeout_s:g} s: {[str(p) for p in pending]}"
        time.sleep(0.2)
        left = []
        for path in pending:
            try:
                log = read_log(path)
                started = any(m.get("kind") == "start" for name, td in log.topics.items()
                              if name.endswith("/events") for m in td.messages)
            except (OSError, ValueError, KeyError):  # not there yet, or its first chunk not yet written
                started = False
            if not started:
                left.append(path)
        pending = left


#: the share of a run's ticks that a busy machine still runs: with a core kept busy by another process, three
#: agents without real-time priority and the other test worker, an agent ran 3595 of 4001 ticks (90 %; the
#: rest skipped and counted); an agent that stops ticking, or ticks slowly, runs far fewer
MIN_TICK_SHARE = 0.75


def assert_ticked(log, agent_id: int, duration: float, dt: float = 1e-3, max_pause_s: float = 0.5) -> None:
    """Every tick of a run accounted for: the ticks the stop event says ran plus those it says were skipped
    are the run's ticks (0 to duration / dt), each tick that ran logged its state row, no pause between two
    logged ticks is longer than ``max_pause_s``, and at least ``MIN_TICK_SHARE`` of the ticks ran."""
    import numpy as np

    n_run = int(round(duration / dt)) + 1
    stop = [e for e in events(log, agent_id) if e["kind"] == "stop"][-1]["detail"]
    t = np.array([m["t"] for m in log.topics[f"/agent/{agent_id}/state"].messages])
    assert stop["ticks"] + stop["skipped_ticks"] == n_run, (agent_id, stop["ticks"], stop["skipped_ticks"], n_run)
    assert stop["ticks"] == len(t), (agent_id, stop["ticks"], len(t))
    assert len(t) >= MIN_TICK_SHARE * n_run, (agent_id, len(t), n_run)
    assert np.diff(t).max() < max_pause_s, (agent_id, float(np.diff(t).max()))
