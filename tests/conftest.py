"""Shared fixtures: the shipped configs and cached simulation runs."""
from __future__ import annotations

import functools
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
SCENARIOS = ("ch3_sim", "ch3_exp", "ch4_sim", "ch4_exp", "ch5_sim")


@functools.lru_cache(maxsize=None)
def simulated(name: str, sync: bool = True, duration: float | None = None):
    """A simulated run of a shipped scenario (cached across tests: the runs are deterministic)."""
    from elsync_rt import config
    from elsync_rt.sim.engine import simulate

    return simulate(config.load(CONFIGS / f"{name}.yaml").with_overrides(sync=sync, duration=duration))


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) the live controller's kernels for every shipped law once, in this process, before
    any test: agent processes then load them from numba's on-disk cache instead of three of them compiling
    the same code side by side for tens of seconds on a fresh clone (a test timed its device's faults
    from the device's start)."""
    import numpy as np

    from elsync_rt import config, models
    from elsync_rt.net.peers import new_store
    from elsync_rt.runtime.controller import AgentController
    from elsync_rt.runtime.tick import TickCore

    for name in SCENARIOS:
        scen = config.load(CONFIGS / f"{name}.yaml")
        a = scen.agents[0]
        ctl = AgentController(scen, a.id)
        q0 = np.asarray(a.q0, dtype=float)  # not a singular pose (q = 0 is one for the arms of chapter 5)
        y = models.fk(scen.model_info.kind, q0, np.asarray(a.geometry, float)) if ctl.spec.measures == "x" else q0
        links = [scen.links[l] for l in ctl.in_links]
        n = scen.model_info.n_dof
        joint_map = bool(ctl.spec.commands_force)
        core = TickCore(ctl, links, new_store(1, 16, (3 if ctl.spec.has_rf else 2) * scen.error_dim),
                        [0] * len(links), sync=True, y=np.zeros(scen.error_dim), q_buf=q0.copy(),
                        law_reads_q=bool(ctl.spec.task_space and ctl.spec.measures == "q"),
                        n_cmd=n if joint_map else ctl.command.shape[0], joint_map=joint_map, timeout_ns=1,
                        dt_ns=1_000_000)
        core.y[:] = y[:scen.error_dim]
        ctl.init(0.0, core.q if core.law_reads_q else core.y)
        core.started()
        core.run(scen.dt, 1_000_000, 0)
        ctl.step(scen.dt, y, np.zeros((ctl.n_in, scen.error_dim)), np.zeros((ctl.n_in, scen.error_dim)),
                 np.ones(ctl.n_in))  # the controller's own entry (replay, tests)
        if a.device.get("type", "sim") == "sim":  # and the simulated device's read / write kernels
            from elsync_rt.runtime.devicefactory import build_device

            dev = build_device(scen, a)
            dev.start()
            dev.read(np.zeros(dev.n))
            dev.write(np.zeros(dev.n))
            dev.stop()


@pytest.fixture
def configs_dir() -> Path:
    return CONFIGS


@pytest.fixture(scope="session")
def standin(tmp_path_factory):
    """The C stand-in for the OpenHaptics HD library, built once per test session."""
    import devices

    try:
        return devices.build_standin(tmp_path_factory.mktemp("hd"))
    except devices.BuildError as exc:  # pragma: no cover - gcc is part of the test environment
        pytest.fail(f"cannot build the HD stand-in: {exc}")


def wait_until(pred, timeout=1.0, step=0.002):
    """Poll ``pred`` every ``step`` s until it is true or ``timeout`` s pass; its last value."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return pred()
