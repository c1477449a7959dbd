"""Multi-host test: one agent per network namespace, real delay, jitter and loss on the wire between them.

tools/testbed/netns_run.py builds the testbed (three agent namespaces, veths into a switch namespace, private
10.213.x.0/24 addresses, nothing in the root namespace) and runs ch3_exp in it for 10 s with the
deployment key from ELSYNC_KEY. Every pair gets 20 +- 5 ms and 0.5 % loss except the sample link
3 -> 2, which gets 150 +- 5 ms (no loss): more than its requested T_23(t) (60-100 ms), so agent 2
must flag its samples late. The impairment is tc netem where the kernel has it, else the tool's
userspace wire (see its docstring); the report printed at the end says which.

All namespaces share one kernel clock, so the true clock offset is 0; the tool also measures, on
the wire, where each agent's t = 0 really lies, which gives the grid error of each agent and the
delay really realized on each link.

Skips (and says why) when namespaces cannot be built: not root, no iproute2, EPERM.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import ROOT
from livehelpers import load_tool

DURATION = 10.0
DELAY, JITTER, LOSS = 0.020, 0.005, 0.005
SLOW = (3, 2, 0.150)  # the pair whose wire delay exceeds the requested T of the link 3 -> 2
MS = 1e-3


tool = load_tool("netns_run")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    why = tool.unavailable_reason()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    out = tmp_path_factory.mktemp("netns")
    try:
        res = tool.run_scenario(ROOT / "configs" / "ch3_exp.yaml", duration=DURATION, out_dir=out, delay=DELAY,
                                jitter=JITTER, loss=LOSS, slow=[(SLOW[0], SLOW[1], tool.Impair(SLOW[2], JITTER, 0.0))],
                                realtime=True, start_timeout=30.0)
    except tool.NetnsUnavailable as exc:
        pytest.skip(f"network namespaces unavailable: {exc}")
    an = tool.analyze(res)
    print("\n" + tool.report(res, an))
    return res, an


def _links(an):
    return {(r["sender"], r["receiver"]): r for r in an["links"]}


def test_every_agent_exits_0(run):
    res, an = run
    for i, a in sorted(res.agents.items()):
        assert not a.timed_out, f"agent {i} did not finish in time: {a.stderr[-800:]}"
        assert a.returncode == 0, f"agent {i} exit {a.returncode}: {a.stderr[-800:]}"
        assert "error" not in an["agents"][i], an["agents"][i]
        assert an["agents"][i]["ticks"] >= 0.95 * DURATION / 0.001
        assert an["agents"][i]["stop"].get("reason") == "end of run"


def test_the_testbed_is_gone(run):
    res, _ = run
    assert len(res.namespaces) == len(res.agents) + 1
    left = {line.split()[0] for line in tool._ip("netns", "list").stdout.splitlines() if line.strip()}
    assert not left & set(res.namespaces), f"left behind: {sorted(left & set(res.namespaces))}"


def test_clock_offset_estimates_are_within_their_uncertainty(run):
    """One kernel clock: the true offset is 0, so each estimate must be 0 within its own bound; and the
    grid each agent actually runs on (t = 0 as measured on the wire) is off the reference's by no more."""
    res, an = run
    ref = min(res.agents)
    for i, a in sorted(an["agents"].items()):
        if i == ref:
            assert a["clock_offset_ns"] == 0
            continue
        off, unc = a["clock_offset_ns"], a["clock_uncertainty_ns"]
        assert unc is not None and unc > 0
        assert abs(off) < unc + 1_000_000, f"agent {i}: offset {off / 1e6:.3f} ms +- {unc / 1e6:.3f} ms"
        # the exchange's RTT bounds it (20 +- 5 ms each way): RTT/2 >= 15 ms, and not absurdly more
        assert 10e6 < unc < 40e6
        g = a["grid_err_ns"]
        if g is not None:
            assert abs(g) < unc + 1_000_000, f"agent {i}: t = 0 off the reference's by {g / 1e6:.3f} ms"


def test_links_faster_than_requested_realize_the_requested_delay(run):
    res, an = run
    for (j, i), r in _links(an).items():
        imp = res.impair[(j, i)]
        if imp.delay + imp.jitter >= r["req_min"]:
            continue
        assert r["n"] > 0.8 * (DURATION - r["req_max"]) / 0.001
        assert r["err_p99"] < 1 * MS, f"{j}->{i}: |real-req| p99 {r['err_p99'] / MS:.3f} ms"
        assert r["late_frac"] < 0.01, f"{j}->{i}: {100 * r['late_frac']:.2f} % late"
        assert r["in_sync_frac"] > 0.99
        if np.isfinite(r["skew"]):  # the delay really realized: off only by the two grids' skew
            assert r["true_err_p99"] < abs(r["skew"]) + 1 * MS
            ui = an["agents"][i]["clock_uncertainty_ns"] or 0
            uj = an["agents"][j]["clock_uncertainty_ns"] or 0
            assert abs(r["skew"]) < (ui + uj) / 1e9 + 1 * MS


def test_link_slower_than_requested_is_flagged_late(run):
    res, an = run
    j, i, d = SLOW
    r = _links(an)[(j, i)]
    assert res.impair[(j, i)].delay == d > r["req_max"]
    assert r["late_frac"] > 0.9, f"{j}->{i}: only {100 * r['late_frac']:.1f} % of the ticks late"
    # the newest sample is about the wire's delay old (jitter, the 1 ms grid and, in the log, the grids' skew)
    skew = r["skew"] if np.isfinite(r["skew"]) else 0.0
    assert abs(r["late_real_p50"] - d) < JITTER + 3 * MS + abs(skew), r["late_real_p50"]
    if np.isfinite(r["skew"]):
        assert abs(r["late_true_p50"] - d) < JITTER + 3 * MS, r["late_true_p50"]
    assert an["agents"][i]["stop"]["late"] >= r["late_frac"] * r["n"]
    assert r["in_sync_frac"] > 0.99  # late samples still enter the sums (the newest value stands in)


def test_datagrams_are_lost_at_the_wire_rate_and_the_run_survives(run):
    res, an = run
    for (j, i), r in _links(an).items():
        imp = res.impair[(j, i)]
        lost, recv = r["lost"], r["received"]
        assert recv > 0.9 * DURATION / 0.001
        # a few datagrams still in flight (reordered by the jitter) when the receiver stops count as gaps
        if imp.loss:
            expected = imp.loss * (recv + lost)
            assert lost > 0, f"{j}->{i}: no datagram lost at {100 * imp.loss:g} % loss"
            assert expected / 3 < lost < 3 * expected + 15, f"{j}->{i}: lost {lost}, expected ~{expected:.0f}"
        else:
            assert lost <= 15, f"{j}->{i}: lost {lost} on a lossless wire"
        wire = (r["emulator"] or {}).get("dropped")
        if wire is not None:  # the emulator's own count of what it dropped on that pair
            assert wire - 5 <= lost <= wire + 15, f"{j}->{i}: lost {lost}, the wire dropped {wire}"
        # nothing hostile on this wire: the only drops allowed are samples that overtook (jitter) or outlived
        # (loss) the START that tells their run epoch
        stop = an["agents"][i]["stop"]
        assert set(stop.get("reject_reasons", {})) <= {"no run epoch"}, stop.get("reject_reasons")
        assert stop["rejected"] <= 50


def test_each_grid_runs_on_the_offset_its_start_event_logs(run):
    res, an = run
    ref = min(res.agents)
    for i, a in sorted(an["agents"].items()):
        if i == ref or a.get("grid_err_ns") is None:
            continue
        # start_local = start_ref - offset, so the grid error is -offset (within the wire tap's ~0.1 ms)
        assert abs(a["grid_err_ns"] + a["clock_offset_ns"]) < 300_000, (
            f"agent {i}: grid {a['grid_err_ns'] / 1e6:.3f} ms off the reference, "
            f"start event offset {a['clock_offset_ns'] / 1e6:.3f} ms")
