"""Summaries of live runs from their logs: the simulator's table plus timing and network figures.

One MCAP file per agent. Ticks are aligned across agents by log time (every
agent ticks on the same nominal grid ``t = k dt`` from the common start); the
tracking/sync table uses the ticks every agent logged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import metrics
from ..control import registry
from ..log.reader import read_log


@dataclass
class AgentLog:
    id: int
    path: str
    tick: np.ndarray  # (T,) int
    y: np.ndarray  # (T, m): q, or x for task-space laws
    q: np.ndarray
    e: np.ndarray
    tau: np.ndarray
    timing: dict  # field -> array
    peers: dict  # sender id -> dict of arrays
    events: list
    config: dict
    truncated: bool


def load_agent_logs(path: str) -> list[AgentLog]:
    """Every agent of one log file (a live agent's file holds one, a simulation's all)."""
    log = read_log(path)
    ids = log.state_agent_ids()
    if not ids:
        raise ValueError(f"{path}: not an elsync log (no /agent/<id>/state topic)")
    return [_agent_log(log, path, aid) for aid in ids]


def load_agent_log(path: str) -> AgentLog:
    """The one agent of a live agent's log file."""
    logs = load_agent_logs(path)
    if len(logs) != 1:
        raise ValueError(f"{path}: expected one agent's log, found agents {[lg.id for lg in logs]}")
    return logs[0]


def _agent_log(log, path: str, aid: int) -> AgentLog:
    st = log.topics[f"/agent/{aid}/state"]
    if not len(st.log_time_ns):
        raise ValueError(f"{path}: the log holds no tick of agent {aid} (it never started)")
    dt = float(log.config.get("dt", 0.001))
    tick = np.rint(np.asarray(st.log_time_ns, dtype=np.int64) / (dt * 1e9)).astype(np.int64)
    _, q = st.field("q")
    _, e = st.field("e")
    _, tau = st.field("tau")
    y = st.field("x")[1] if "x" in st.messages[0] else q
    timing = {}
    tt = log.topics.get(f"/agent/{aid}/timing")
    if tt is not None and len(tt.log_time_ns):
        for f in ("lateness", "compute", "period"):
            timing[f] = tt.field(f)[1]
        timing["overrun"] = np.array([m["overrun"] for m in tt.messages], dtype=bool)
    peers = {}
    sync = bool(log.config.get("sync", True))
    for j in log.peer_ids(aid):
        data = log.topics[f"/agent/{aid}/peer/{j}"]
        if len(data.log_time_ns):
            peers[j] = {
                "t": data.field("delay_requested")[0],
                "delay_requested": data.field("delay_requested")[1],
                "delay_realized": data.field("delay_realized")[1],
                "late": np.array([m["late"] for m in data.messages], dtype=bool),
                "in_sync": np.array([m.get("in_sync", sync) for m in data.messages], dtype=bool),
            }
    ev = log.topics.get(f"/agent/{aid}/events")
    events = list(ev.messages) if ev is not None else []
    return AgentLog(aid, str(path), tick, y, q, e, tau, timing, peers, events, log.config, log.truncated)


def tracking_table(logs: list[AgentLog]) -> str:
    """The simulator's metrics table over the ticks every agent logged (law and links from the /config)."""
    cfg = logs[0].config
    task = registry.get(cfg.get("law")).task_space
    links = [(int(l["from"]), int(l["to"])) for l in cfg.get("links", [])]
    common = logs[0].tick
    for lg in logs[1:]:
        common = np.intersect1d(common, lg.tick)
    if len(common) < 2:
        return "no common ticks across the logs"
    dt = float(cfg.get("dt", 0.001))

    def pick(lg, arr):
        return arr[np.searchsorted(lg.tick, common)]

    y = np.array([pick(lg, lg.y) for lg in logs])
    e = np.array([pick(lg, lg.e) for lg in logs])
    tau = np.array([pick(lg, lg.tau) for lg in logs])
    index = {lg.id: i for i, lg in enumerate(logs)}
    idx_links = [(index[s], index[r]) for s, r in links if s in index and r in index]
    m = metrics.compute(common * dt, [lg.id for lg in logs], y, e, tau, idx_links, task)
    return metrics.table(m)


def settled_samples(peer: dict) -> np.ndarray:
    """Mask of the samples of a peer (``AgentLog.peers``) whose delay can be judged: on time, and from after
    the first delay had passed (before that, t = 0 values stand in; 5 ms margin)."""
    return (peer["t"] > peer["delay_requested"] + 0.005) & ~peer["late"]


def _stop_stats(lg: AgentLog) -> dict:
    for ev in reversed(lg.events):
        if ev.get("kind") == "stop":
            return ev.get("detail", {}) or {}
    return {}


def timing_table(logs: list[AgentLog]) -> str:
    head = (f"{'agent':>5}  {'late p50':>9}  {'p99':>8}  {'p99.9':>8}  {'>200us':>7}  {'>1ms':>6}  "
            f"{'compute p50':>11}  {'p99':>8}  {'ticks':>6}  {'skipped':>7}")
    rows = [head, f"{'':>5}  {'us':>9}  {'us':>8}  {'us':>8}  {'ticks':>7}  {'ticks':>6}  {'us':>11}  {'us':>8}"]
    for lg in logs:
        tm = lg.timing
        if not tm:
            rows.append(f"{lg.id:>5}  (no timing topic)")
            continue
        late = tm["lateness"] * 1e6
        comp = tm["compute"] * 1e6
        p = np.percentile(late, [50, 99, 99.9])
        c = np.percentile(comp, [50, 99])
        rows.append(f"{lg.id:>5}  {p[0]:>9.1f}  {p[1]:>8.1f}  {p[2]:>8.1f}  {int((late > 200).sum()):>7}  "
                    f"{int((late > 1000).sum()):>6}  {c[0]:>11.1f}  {c[1]:>8.1f}  {len(late):>6}  "
                    f"{_stop_stats(lg).get('skipped_ticks', 0):>7}")
    return "\n".join(rows)


def network_table(logs: list[AgentLog]) -> str:
    head = (f"{'agent':>5}  {'sent':>7}  {'received':>8}  {'rejected':>8}  {'deferred':>8}  {'k-drop':>6}  "
            f"{'lost':>5}  {'late':>5}  {'|real-req| p99':>14}  {'max':>8}")
    rows = [head, f"{'':>5}  {'':>7}  {'':>8}  {'':>8}  {'ticks':>8}  {'':>6}  {'':>5}  {'samples':>5}  "
                  f"{'ms':>14}  {'ms':>8}"]
    for lg in logs:
        st = _stop_stats(lg)
        dev = []
        late = 0
        for j, p in lg.peers.items():
            dev.append(np.abs(p["delay_realized"] - p["delay_requested"])[settled_samples(p)])
            late += int(p["late"].sum())
        d = np.concatenate(dev) * 1e3 if dev else np.zeros(0)
        p99 = f"{np.percentile(d, 99):.3f}" if len(d) else "-"
        dmax = f"{d.max():.3f}" if len(d) else "-"
        rows.append(f"{lg.id:>5}  {st.get('sent', '-'):>7}  {st.get('received', '-'):>8}  "
                    f"{st.get('rejected', '-'):>8}  {st.get('drain_deferred', '-'):>8}  "
                    f"{st.get('kernel_dropped', '-'):>6}  {st.get('lost', '-'):>5}  {late:>5}  {p99:>14}  {dmax:>8}")
    return "\n".join(rows)


def timing_and_network(logs: list[AgentLog]) -> list[str]:
    """The timing and the network table, each under its heading."""
    return ["timing (tick lateness = wake-up minus deadline)", timing_table(logs), "", "network",
            network_table(logs)]


def summary(paths: list[str], *, title: str = "") -> str:
    logs, skipped = [], []
    for p in paths:
        try:
            logs.extend(load_agent_logs(p))
        except ValueError as exc:
            skipped.append(str(exc))
    if not logs:
        return "\n".join([title] + skipped if title else skipped)
    logs.sort(key=lambda lg: lg.id)
    parts = [title] if title else []
    parts += [tracking_table(logs), ""] + timing_and_network(logs)
    parts += skipped
    bad = [lg.id for lg in logs if lg.truncated]
    if bad:
        parts.append(f"note: the logs of agents {bad} were cut short (writer killed); complete chunks were read")
    return "\n".join(parts)
