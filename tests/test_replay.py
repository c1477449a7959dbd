"""elsync replay: summaries, CSV, killed writers and recovery, bit-exact re-run."""
import csv
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import CONFIGS
from elsync_rt.cli import main
from elsync_rt.log.reader import LogReadError, read_log
from livehelpers import scenario_file, start_agent


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "ch3.mcap"
    assert main(["sim", str(CONFIGS / "ch3_sim.yaml"), "--duration", "6", "--out", str(out)]) == 0
    return out


def test_replay_summary_of_a_simulation(sim_log, capsys):
    capsys.readouterr()
    assert main(["replay", str(sim_log)]) == 0
    text = capsys.readouterr().out
    for words in ("simulation", "1,2,3,4,5", "30005", "rms |e| last 5s", "requested mean", "3->1", "4->2"):
        assert words in text, words


def test_csv_exports_every_topic(sim_log, tmp_path, capsys):
    assert main(["replay", str(sim_log), "--csv", str(tmp_path)]) == 0
    files = {p.name for p in tmp_path.glob("*.csv")}
    assert len(files) == 5 + 5 + 5  # state, events, one in-link peer per agent
    with open(tmp_path / f"{sim_log.stem}_agent_4_state.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0][:4] == ["log_time_ns", "t", "q[0]", "q[1]"] and len(rows) == 6002
    log = read_log(sim_log)
    q = log.topics["/agent/4/state"].field("q")[1]
    assert float(rows[2501][2]) == q[2500, 0]


def test_rerun_of_a_simulation_is_bit_exact(sim_log, capsys):
    assert main(["replay", str(sim_log), "--rerun"]) == 0
    assert capsys.readouterr().out.count("bit for bit") == 5


def test_rerun_reports_the_first_mismatching_tick(sim_log, tmp_path, capsys):
    """Tamper with one logged torque: the re-run must name that tick and exit 1."""
    from elsync_rt.log import McapLogWriter, encode
    from elsync_rt.log.schema import register_topic

    log = read_log(sim_log)
    bad = tmp_path / "tampered.mcap"
    w = McapLogWriter(str(bad))
    chans = {}
    for topic, data in log.topics.items():
        chans[topic] = register_topic(w, topic)
    events = []
    for topic, data in log.topics.items():
        for t_ns, m in zip(data.log_time_ns, data.messages if topic != "/config" else [log.config]):
            if topic == "/agent/2/state" and int(t_ns) == 1_234_000_000:
                m = dict(m, tau=[m["tau"][0] + 1e-12, m["tau"][1]])
            events.append((int(t_ns), topic, m))
    for t_ns, topic, m in sorted(events, key=lambda e: e[0]):
        w.write(chans[topic], t_ns, encode(m))
    w.close()
    assert main(["replay", str(bad), "--rerun"]) == 1
    out = capsys.readouterr().out
    assert "agent 2: MISMATCH at tick 1234" in out
    assert out.count("bit for bit") == 4


def test_killed_writer_is_recovered(tmp_path, capsys):
    """SIGKILL a live agent *and* its writer process: every complete chunk is read, at most ~1 s is lost."""
    cfg = scenario_file(tmp_path)
    # 8 s: the kill comes once the victim's log holds 3 s of run (4-5 s into it on a busy machine), and the
    # survivors must still run when agent 3 sees agent 1 fall silent
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", 8.0) for i in (1, 2, 3)}
    # kill once the victim's log holds 3 s of run (a fixed sleep is too short when a busy machine starts slowly)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        time.sleep(0.5)
        try:
            got = read_log(tmp_path / "a1.mcap").topics.get("/agent/1/state")
        except (LogReadError, OSError):  # not written far enough to read yet
            continue
        if got is not None and len(got.log_time_ns) >= 3000:
            break
    victim = procs[1]
    # the writer is a child of the agent: kill both at once, so nothing gets to finish the file
    kids = subprocess.run(["pgrep", "-P", str(victim.pid)], capture_output=True, text=True).stdout.split()
    for pid in [victim.pid] + [int(k) for k in kids]:
        os.kill(int(pid), signal.SIGKILL)
    for i in (2, 3):
        procs[i].communicate(timeout=60)
    victim.wait(timeout=10)
    log = read_log(tmp_path / "a1.mcap")
    assert log.truncated
    state = log.topics["/agent/1/state"]
    ticks = np.asarray(state.log_time_ns) // 1_000_000
    assert len(ticks) > 2000
    assert np.all(np.diff(ticks) >= 1)  # nothing corrupt: increasing, complete messages
    out = tmp_path / "fixed.mcap"
    assert main(["replay", str(tmp_path / "a1.mcap"), "--recover", str(out)]) == 0
    text = capsys.readouterr().out
    assert "lost" in text or "cut" in text
    fixed = read_log(out)
    assert not fixed.truncated
    assert len(fixed.topics["/agent/1/state"].log_time_ns) == len(ticks)
    # how much log time the kill cost: agent 3 (which hears from 1) saw 1 go silent at t_silent
    ev3 = read_log(tmp_path / "a3.mcap").topics["/agent/3/events"].messages
    t_silent = next(e["t"] for e in ev3 if e["kind"] == "peer_down" and e["detail"]["peer"] == 1) - 0.25
    assert t_silent - ticks[-1] / 1000 < 1.0
