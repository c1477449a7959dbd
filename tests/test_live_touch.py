"""The real Touch driver path (ctypes over the HD API) in live agents, against the C stand-in library."""
from __future__ import annotations

import numpy as np
import pytest

from elsync_rt import livesummary
from elsync_rt.log.reader import read_log
from livehelpers import events, scenario_file, start_agent




@pytest.mark.parametrize("name,mode", [("ch3_exp", "joint"), ("ch4_exp", "cartesian")])
def test_agents_drive_the_standin_touch(tmp_path, standin, name, mode):
    dur = 6.0
    device = {"type": "touch", "library": str(standin), "name": "Default Device", "mode": mode}
    if mode == "joint":
        device["torque_limit"] = [0.45, 0.45]
    else:
        device["force_limit"] = [3.3, 3.3, 3.3]
    cfg = scenario_file(tmp_path, name, device=device)
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", dur) for i in (1, 2, 3)}
    for i, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"agent {i}: {err}"
    for i in (1, 2, 3):
        log = read_log(tmp_path / f"a{i}.mcap")
        kinds = [e["kind"] for e in events(log, i)]
        assert "fault" not in kinds and kinds[-1] == "stop"
        lg = livesummary.load_agent_log(str(tmp_path / f"a{i}.mcap"))
        assert len(lg.tick) > 0.9 * dur * 1000
        err = np.linalg.norm(lg.e, axis=1)
        assert np.all(np.isfinite(err))
        # the law drives the simulated Touch toward the trajectory
        assert err[-500:].mean() < 0.5 * err[:50].mean() or err[-500:].max() < (0.02 if mode == "cartesian" else 0.05)
        if mode == "cartesian":
            # positions come from HD_CURRENT_POSITION (mm) converted to m; forces are within the device's limit
            state = log.topics[f"/agent/{i}/state"]
            x = np.array([m["x"] for m in state.messages])
            assert np.abs(x).max() < 0.3
