"""A flood at one agent of a 3-agent loopback run: the drain's budget keeps the loop on its deadline.

A flooder process fires datagrams at agent 2's port as fast as one Python process can (about
100-300 k/s here, the issue's 200 k/s): junk, and well-formed samples sealed with a wrong key
(they fail the tag check). The run must end normally, the victim's honest in-neighbour must
stay in its sync sums on >= 99 % of ticks, and the rejected datagrams must be counted, with the
drain's deferred ticks and the kernel's drops, in the stop event.

The watchdog is the tests' lenient one (livehelpers): the flooder takes one of the two cores and the
suite may run beside other work. ``tools/testbed/flood.py`` runs the same flood with the config's own
watchdog and prints the victim's timing.
"""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
import yaml

from elsync_rt.log.reader import read_log
from livehelpers import events, load_tool, scenario_file, start_agent

DURATION = 8.0
VICTIM = 2


FLOODER = load_tool("flood").FLOODER  # tools/testbed/flood.py's flooder (the benchmark of the same run)


@pytest.mark.parametrize("kind", ["junk", "wrong-tag"])
def test_a_flood_at_one_agent_does_not_stall_its_loop(tmp_path, kind):
    cfg = scenario_file(tmp_path, "ch3_exp")
    data = yaml.safe_load(cfg.read_text())
    host, port = next(a["address"] for a in data["agents"] if a["id"] == VICTIM).split(":")
    procs = {i: start_agent(cfg, i, tmp_path / f"a{i}.mcap", DURATION) for i in (1, 2, 3)}
    # the flood starts once the agents run (their first log ticks) and covers most of the run
    deadline = time.monotonic() + 120
    while not (tmp_path / "a2.mcap").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)
    flood = subprocess.run([sys.executable, "-c", FLOODER, host, port, kind, str(DURATION - 3.5)],
                           capture_output=True, text=True, timeout=120)
    sent = int(flood.stdout.strip() or 0)
    out = {i: p.communicate(timeout=120) for i, p in procs.items()}
    for i, p in procs.items():
        assert p.returncode == 0, f"agent {i} exited {p.returncode}: {out[i][1]}"
    lg = read_log(tmp_path / f"a{VICTIM}.mcap")
    ev = events(lg, VICTIM)
    assert not [e for e in ev if e["kind"] == "watchdog"]
    stop = ev[-1]["detail"]
    assert sent > 100_000, f"the flooder sent only {sent} datagrams"
    # every flood datagram was read and rejected, or dropped by the kernel on a full buffer, or is
    # still queued or in flight (a few); none got into the controller
    assert stop["rejected"] > 1000
    assert stop["rejected"] + stop["kernel_dropped"] >= 0.9 * sent, (stop["rejected"], stop["kernel_dropped"], sent)
    assert stop["drain_deferred"] > 0  # the budget cut the drain: the loop did not read the flood to the end
    # the honest in-neighbour stays in the victim's sums: a peer message (a sample held) on >= 99 % of ticks
    t_state = lg.topics[f"/agent/{VICTIM}/state"].field("t")[1]
    for topic in lg.topics:
        if topic.startswith(f"/agent/{VICTIM}/peer/"):
            t_peer = lg.topics[topic].field("t")[1]
            assert len(t_peer) >= 0.99 * len(t_state), (topic, len(t_peer), len(t_state))
