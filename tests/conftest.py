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
    from elsync_rt import config
    from elsync_rt.runtime.precompile import compile_kernels

    for name in SCENARIOS:  # and the Touch's compiled loop for the scenarios test_live_touch runs on a Touch
        compile_kernels(config.load(CONFIGS / f"{name}.yaml"), touch=name in ("ch3_exp", "ch4_exp"))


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
