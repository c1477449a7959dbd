"""Bit-exact re-run of a log: the law, fed what the log says it was fed, must give the logged commands.

The log holds every input of the law: the configuration (/config), per tick
the time and the measurement (``q``, or ``x`` for the task-space law), and per
in-link the peer sample used (``e``, ``ef``) and whether it entered the sync
sums (``in_sync``; a simulation's links all follow its ``sync`` flag). The
re-run builds the same :class:`~elsync_rt.runtime.controller.AgentController` the live
agent and the simulator use, initializes it at the first logged tick and
steps it through every logged tick, comparing each command with the logged
one with ``==`` on float64 (JSON carries floats exactly: shortest round-trip
representation).

Gains tuned live are inputs too: each ``param_set`` event of the agent (``runtime.tuning``) is written
into the controller through the same ``ParamWriter`` the loop used, before the step of the tick whose
state message has the event's ``t_ns`` as log time, as the loop did.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import config
from ..runtime.controller import AgentController
from ..runtime.tuning import ParamWriter
from ..log.reader import read_log


@dataclass
class RerunResult:
    agent: int
    ticks: int
    mismatch_tick: int | None = None
    expected: list | None = None
    computed: list | None = None

    @property
    def ok(self) -> bool:
        return self.mismatch_tick is None


def rerun_file(path: str) -> list[RerunResult]:
    log = read_log(path)
    scen = config.parse_logged(log.config, str(path))
    ids = log.state_agent_ids()
    return [rerun_agent(log, scen, aid) for aid in ids]


def rerun_agent(log, scen: config.Scenario, agent_id: int, *, apply_tuning: bool = True) -> RerunResult:
    """Re-run one agent's law from its log; ``apply_tuning=False`` ignores its ``param_set`` events (to
    show where they mattered)."""
    ctl = AgentController(scen, agent_id)
    states = log.topics[f"/agent/{agent_id}/state"]
    times = states.log_time_ns
    msgs = states.messages
    in_senders = [scen.links[l].sender for l in ctl.in_links]
    m = scen.error_dim
    peers = []
    for j in in_senders:
        topic = log.topics.get(f"/agent/{agent_id}/peer/{j}")
        by_time = {}
        if topic is not None:
            for t_ns, pm in zip(topic.log_time_ns, topic.messages):
                by_time[int(t_ns)] = pm
        peers.append(by_time)
    n_in = len(in_senders)
    pe = np.zeros((n_in, m))
    pef = np.zeros((n_in, m))
    delta = np.zeros(n_in)
    sync = 1.0 if scen.sync else 0.0
    key_in = "x" if ctl.spec.measures == "x" else "q"  # what the law measured, and what it commanded
    key_out = "force" if ctl.spec.commands_force else "tau"
    changes = tuned_changes(log, agent_id) if apply_tuning else {}
    writer = ParamWriter(ctl, scen, agent_id) if changes else None
    unknown = {key for todo in changes.values() for key, _ in todo} - set(writer.cells if writer else ())
    if unknown:
        raise config.ConfigError(scen.source, "live.tunable", f"the log sets {', '.join(sorted(unknown))}, which "
                                 f"its configuration does not make tunable")
    n_cmd = None
    for k, (t_ns, msg) in enumerate(zip(times, msgs)):
        y = np.array(msg[key_in], dtype=np.float64)
        if k == 0:
            ctl.init(msg["t"], y)
        for s, by_time in enumerate(peers):
            pm = by_time.get(int(t_ns))
            if pm is None:  # no sample used from this peer this tick: it is out of the sums
                delta[s] = 0.0
                continue
            pe[s] = pm["e"]
            pef[s] = pm["ef"]
            delta[s] = (1.0 if pm["in_sync"] else 0.0) * sync if "in_sync" in pm else sync
        for key, value in changes.get(int(t_ns), ()):
            writer.write(key, value)
        cmd = ctl.step(msg["t"], y, pe, pef, delta)
        logged = msg[key_out]
        n_cmd = len(logged) if n_cmd is None else n_cmd
        if not np.array_equal(cmd[:n_cmd], np.array(logged, dtype=np.float64)):
            tick = int(round(int(t_ns) / (scen.dt * 1e9)))
            return RerunResult(agent_id, k + 1, tick, list(logged), cmd[:n_cmd].tolist())
    return RerunResult(agent_id, len(msgs))


def tuned_changes(log, agent_id: int) -> dict[int, list[tuple[str, float]]]:
    """The agent's ``param_set`` events: state log time (ns) -> [(key, value)] in the order applied."""
    topic = log.topics.get(f"/agent/{agent_id}/events")
    out: dict[int, list] = {}
    for msg in (topic.messages if topic is not None else ()):
        if msg.get("kind") == "param_set":
            d = msg["detail"]
            out.setdefault(int(d["t_ns"]), []).append((d["key"], float(d["value"])))
    return out


def report(results: list[RerunResult]) -> tuple[str, bool]:
    lines, ok = [], True
    for r in results:
        if r.ok:
            lines.append(f"agent {r.agent}: {r.ticks} ticks re-run, every command equal to the logged one bit for bit")
        else:
            ok = False
            lines.append(f"agent {r.agent}: MISMATCH at tick {r.mismatch_tick}: logged {r.expected}, "
                         f"re-run computed {r.computed}")
    return "\n".join(lines), ok
