"""Run every agent of a scenario as its own process on this machine (loopback, simulated devices)."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from devices import registry as device_registry
from devices.base import SimulatedPlant

from ..config import Scenario
from ..net.auth import is_loopback

STARTUP_MARGIN_S = 120.0  # imports, compiled-kernel cache, log writer spawn, start barrier


class LaunchError(RuntimeError):
    pass


def agent_log_path(out_dir: Path, scen: Scenario, agent_id: int, sync: bool) -> Path:
    return out_dir / f"{scen.name}{'' if sync else '-nosync'}-agent{agent_id}.mcap"


def launch(config_path: str, scen: Scenario, out_dir: Path, *, realtime: bool = True, quiet: bool = False,
           extra_env: dict | None = None, live_forward: str | None = None) -> tuple[list[Path], list[int]]:
    """Start one ``elsync agent`` per configured agent, wait for all; returns (log paths, exit codes).

    ``live_forward``: the socket name of a running live aggregator (``elsync_rt.live.server``) that every
    agent's log writer forwards to, so that one Foxglove server shows them all."""
    for a in scen.agents:
        if a.address is None or not is_loopback(a.address[0]):
            raise LaunchError(f"{scen.source}: agents[{scen.agent_index(a.id)}].address: launch runs every agent "
                              f"on this machine and needs a loopback address, got {a.address}")
        dtype = device_registry.get(a.device.type)
        if not issubclass(dtype.device_class, SimulatedPlant):
            raise LaunchError(f"{scen.source}: agent {a.id}: launch uses simulated devices, "
                              f"got device type {dtype.name}")
    out_dir.mkdir(parents=True, exist_ok=True)
    paths, procs = [], []
    import os

    env = dict(os.environ, **(extra_env or {}))
    # the agents load the tick's kernels from the cache instead of each compiling them on a cold one
    from .precompile import compile_if_cold

    compile_if_cold(scen)
    for n, a in enumerate(scen.agents):
        path = agent_log_path(out_dir, scen, a.id, scen.sync)
        cmd = [sys.executable, "-m", "elsync_rt.cli", "agent", "--config", str(config_path), "--id", str(a.id),
               "--out", str(path), "--duration", repr(scen.duration)]
        if not scen.sync:
            cmd.append("--no-sync")
        if not realtime:
            cmd.append("--no-realtime")
        if live_forward:
            cmd += ["--live-forward", live_forward]
        # the agents share this machine's CPUs: stagger their wake-ups over the tick instead of all
        # waking at once and queueing for two cores
        cmd += ["--phase-us", f"{n * scen.dt * 1e6 / len(scen.agents):.1f}"]

        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env))
        paths.append(path)
    deadline = time.monotonic() + scen.duration + STARTUP_MARGIN_S
    codes: list[int] = []
    try:
        for p in procs:
            remaining = max(1.0, deadline - time.monotonic())
            try:
                p.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=10)
    except KeyboardInterrupt:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait(timeout=10)
    for a, p in zip(scen.agents, procs):
        err = p.stderr.read() if p.stderr else ""
        codes.append(p.returncode)
        if err.strip() and not quiet:
            for line in err.strip().splitlines()[-5:]:
                print(f"agent {a.id}: {line}", file=sys.stderr)
    return paths, codes
