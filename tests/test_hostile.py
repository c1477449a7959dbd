"""Hostile datagrams against a running agent: every one dropped with its reason, none reaches the controller.

Three ch3_exp agents run on loopback; tools/testbed/hostile.py fires datagrams of every kind in ``hostile.KINDS`` at
agent 2 (random, empty, truncated, oversized, wrong types, NaN/inf, wrong dimension, absurd magnitude, bad
tag, wrong key, unknown sender, spoofed sender id from the wrong port, misdirected, replayed, stale sequence
number, sender time outside the window, wrong epoch, off-grid time), spoofing the honest in-neighbour's
source port from a raw socket where a check needs it, and counts them per kind. Afterwards:

- the victim's stop event ``reject_reasons`` and the sum of its ``rejected`` events (rate-limited, once a
  second) equal, reason by reason, what was sent -- so every hostile datagram is accounted for;
- nothing reached the controller: every peer sample the victim logged as used is, bit for bit, the honest
  sender's logged ``e``/``ef`` read through the delay (interpolated exactly as ``net.delay`` does), and
  ``elsync replay --rerun`` recomputes every logged command bit for bit from the logged inputs;
- the victim did not crash: exit 0, the whole run ticked, its log closed, its in-neighbour stayed in the sums.

Needs CAP_NET_RAW (packet and raw IP sockets) for the capture and the spoofed source ports; the attack tests are
skipped without, the pure-logic negative control of the accounting runs anyway.
"""
from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from conftest import ROOT
from elsync_rt.cli import main as elsync_main
from elsync_rt.log.reader import read_log
from livehelpers import events, load_tool

VICTIM = 2


hostile = load_tool("hostile")


def _raw_sockets_allowed() -> str | None:
    try:
        socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3)).close()
        socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW).close()
    except (PermissionError, OSError) as exc:
        return f"raw sockets not permitted ({exc}): the capture and the spoofed source ports need CAP_NET_RAW"
    return None


_NO_RAW = _raw_sockets_allowed()


@pytest.fixture(scope="module", params=[True, False], ids=["key", "no-key"])
def attacked(request, tmp_path_factory):
    # only the tests that run the attack are skipped without raw sockets; the pure-logic negative control
    # (test_accounting_would_see_a_datagram_that_got_through) runs everywhere
    if _NO_RAW is not None:
        pytest.skip(_NO_RAW)
    key = request.param
    out = tmp_path_factory.mktemp("hostile-key" if key else "hostile-nokey")
    res = hostile.run_experiment(out, config=ROOT / "configs" / "ch3_exp.yaml", victim=VICTIM,
                                 duration=6.0 if key else 5.5, key=key, seed=7 if key else 8)
    print(f"\n{'with a deployment key' if key else 'no key (loopback)'}:\n" + hostile.format_table(res.accounting))
    return res


def test_agents_survive(attacked):
    for i, code in attacked.codes.items():
        assert code == 0, f"agent {i} exited {code}: {attacked.stderr[i]}"
    dur = attacked.attack.scen.duration
    for i, path in attacked.logs.items():
        log = read_log(path)
        assert not log.truncated
        ev = events(log, i)
        assert ev[-1]["kind"] == "stop" and ev[-1]["detail"]["reason"] == "end of run"
        assert "fault" not in [e["kind"] for e in ev] and "watchdog" not in [e["kind"] for e in ev]
        t = log.topics[f"/agent/{i}/state"].field("t")[1]
        assert t.max() >= dur - 0.005
    t0, t1 = attacked.fire_window
    assert t0 > 2.0 and t1 - t0 > 0.5  # the attack hit the running loop, for a while


def test_every_hostile_datagram_is_rejected_with_its_reason(attacked):
    acc, atk = attacked.accounting, attacked.attack
    assert attacked.udp_drops == 0, "the kernel dropped datagrams: they could not be accounted for"
    for kind, _, target, _ in hostile.KINDS:
        assert atk.sent[kind] >= target, f"only {atk.sent[kind]} of {target} {kind!r} datagrams sent"
    assert atk.variants["time window: past"] > 0 and atk.variants["time window: future"] > 0
    for kind, sent, rejected, reason, through in acc.rows:
        assert through == 0 and rejected == sent, (kind, sent, rejected, reason)
    stop_counts = attacked.stop["reject_reasons"]
    assert stop_counts == dict(atk.by_reason), "the victim's drop counts differ from what was sent"
    assert attacked.stop["rejected"] == sum(atk.by_reason.values())
    assert not acc.extra and acc.ok


def test_rejections_are_logged_rate_limited(attacked):
    ev = events(read_log(attacked.logs[VICTIM]), VICTIM)
    rej = [e for e in ev if e["kind"] == "rejected"]
    total = {}
    for e in rej:
        for r, n in e["detail"]["counts"].items():
            total[r] = total.get(r, 0) + n
    assert total == attacked.stop["reject_reasons"]  # every drop reported before the stop
    t = np.array([e["t"] for e in rej])
    assert len(t) >= 2 and np.all(np.diff(t) >= 0.99)  # at most one event a second (checked per tick)


def test_nothing_hostile_reached_the_controller(attacked):
    """Every peer sample the victim used is the honest sender's, and the law re-runs bit for bit."""
    scen = attacked.attack.scen
    src = attacked.attack.src
    dt, dt_ns, m = scen.dt, int(round(scen.dt * 1e9)), scen.error_dim
    vlog = read_log(attacked.logs[VICTIM])
    slog = read_log(attacked.logs[src])
    st = slog.topics[f"/agent/{src}/state"]
    ticks = (st.log_time_ns // dt_ns).astype(int)
    held = np.zeros(ticks.max() + 2, dtype=bool)
    held[ticks] = True
    vals = np.full((ticks.max() + 2, 2 * m), np.nan)
    vals[ticks] = [list(msg["e"]) + list(msg["ef"]) for msg in st.messages]
    # a sender that starts late (a loaded machine skips its first ticks) stands for its start value at the
    # ticks before its first: measured at its start, not logged as a tick, within 1e-6 of its first tick's
    first = ticks.min()
    held[:first] = True
    vals[:first] = vals[first]
    peer = vlog.topics[f"/agent/{VICTIM}/peer/{src}"]
    checked = exact_ticks = 0
    for msg in peer.messages:
        t, req, real = msg["t"], msg["delay_requested"], msg["delay_realized"]
        if real is None or t <= req + 0.002:  # before the sender's first ticks arrive: its value at t = 0
            continue
        got = np.array(list(msg["e"]) + list(msg["ef"]))
        if abs(real - req) > 1e-9:  # not at t - T: the newest tick held (late, or just rejoined)
            k = int(round((t - real) / dt))
            want, start = vals[k], k < first
            exact_ticks += 1
        else:  # interpolated at t - T between the nearest ticks held, as net.delay.sample_delayed
            qt = (t - req) / dt
            lo = int(math.floor(qt))
            while not held[lo]:
                lo -= 1
            hi = int(math.floor(qt)) + 1
            while not held[hi]:
                hi += 1
            frac = (qt - lo) / (hi - lo)
            want, start = vals[lo] + frac * (vals[hi] - vals[lo]), lo < first
        same = np.allclose(got, want, rtol=0.0, atol=1e-6) if start else np.array_equal(got, want)
        assert same, f"t={t}: the victim used {got.tolist()}, the sender sent {want.tolist()}"
        checked += 1
    assert checked > 0.9 * len(peer.messages), (checked, len(peer.messages))
    # the in-neighbour stayed in the sums through the attack (no sample of it was lost or displaced)
    in_sync = np.array([msg["in_sync"] for msg in peer.messages])
    tt = np.array([msg["t"] for msg in peer.messages])
    t0, t1 = attacked.fire_window
    assert in_sync[(tt > t0) & (tt < t1)].mean() > 0.95
    kinds = [(e["kind"], e["detail"].get("peer")) for e in events(vlog, VICTIM)]
    assert ("peer_down", src) not in kinds
    assert attacked.stop["peers"][str(src)]["lost"] == 0 and attacked.stop["peers"][str(src)]["restarts"] == 0
    # and the law, fed what the log says it was fed, gives every logged command bit for bit
    assert elsync_main(["replay", str(attacked.logs[VICTIM]), "--rerun"]) == 0


def test_accounting_would_see_a_datagram_that_got_through():
    """The comparison is not vacuous: one datagram short in the agent's counts is one that got through."""
    R = hostile.R
    sent = {"bad tag": 3, "wrong key": 2, "empty": 1}
    by_reason = {R.BAD_TAG: 5, R.EMPTY: 1}
    kinds = {"bad tag": {R.BAD_TAG: 3}, "wrong key": {R.BAD_TAG: 2}, "empty": {R.EMPTY: 1}}
    ok = hostile.account(sent, by_reason, kinds, {"reject_reasons": {R.BAD_TAG: 5, R.EMPTY: 1}},
                         [{"detail": {"counts": {R.BAD_TAG: 5, R.EMPTY: 1}}}])
    rows = {r[0]: r for r in ok.rows}
    assert rows["bad tag"][4] == rows["wrong key"][4] == rows["empty"][4] == 0
    short = hostile.account(sent, by_reason, kinds, {"reject_reasons": {R.BAD_TAG: 4, R.EMPTY: 1}},
                            [{"detail": {"counts": {R.BAD_TAG: 4, R.EMPTY: 1}}}])
    assert not short.ok and sum(r[4] for r in short.rows) >= 1
    extra = hostile.account(sent, by_reason, kinds, {"reject_reasons": {R.BAD_TAG: 5, R.EMPTY: 1, R.STALE_SEQ: 1}},
                            [{"detail": {"counts": {R.BAD_TAG: 5, R.EMPTY: 1, R.STALE_SEQ: 1}}}])
    assert not extra.ok and extra.extra == {R.STALE_SEQ: 1}
