"""The live tick's compiled core (runtime.tick) against the Python path it replaces, bit for bit."""
from __future__ import annotations

import math

import numpy as np
import pytest

from elsync_rt import config, models
from elsync_rt.models.signals import eval_scalar
from elsync_rt.net.peers import PeerInbox, new_store
from elsync_rt.net.wire import Sample
from elsync_rt.runtime.controller import AgentController
from elsync_rt.runtime.tick import ALIVE_CHANGED, NONFINITE, TickCore

from conftest import CONFIGS

DT_NS = 1_000_000
TIMEOUT_NS = 250_000_000


def _python_peers(scen, links, inboxes, t, t_ns, now, alive, e, ef, delta, buf):
    """What Agent._read_peers did before the compiled core: the specification (``buf`` persists across
    links and ticks: with nothing held a link gets what it holds)."""
    dt = scen.dt
    m = e.shape[1]
    out = []
    for s, (link, ib) in enumerate(zip(links, inboxes)):
        ok = ib.alive(now, TIMEOUT_NS)
        alive[s] = ok
        req = eval_scalar(t, link.delay.offset[0], link.delay.terms)
        realized, late = ib.sample(t_ns, req, buf)
        e[s] = buf[:m]
        ef[s] = buf[m:2 * m]
        if math.isnan(realized):
            delta[s] = 0.0
            out.append(None)
            continue
        used = ok and realized >= min(req, t) - dt
        delta[s] = (1.0 if scen.sync else 0.0) if used else 0.0
        out.append((req, realized, late))
    return out


def _setup(name):
    scen = config.load(CONFIGS / f"{name}.yaml")
    agent = next(a for a in scen.agents if scen.in_links(a.id))
    ref, ctl = AgentController(scen, agent.id), AgentController(scen, agent.id)
    links = [scen.links[l] for l in ref.in_links]
    senders = sorted({l.sender for l in links})
    m, n = scen.error_dim, scen.model_info.n_dof
    width = (3 if ref.spec.has_rf else 2) * m
    stores = [new_store(len(senders), 400, width) for _ in range(2)]
    inboxes = [{j: PeerInbox(j, m, ref.spec.has_rf, DT_NS, 400, store=(st, r)) for r, j in enumerate(senders)}
               for st in stores]
    joint_map = bool(ref.spec.commands_force)  # a joint-torque device: J' F
    reads_q = bool(ref.spec.task_space and ref.spec.measures == "q")
    core = TickCore(ctl, links, stores[1], [senders.index(l.sender) for l in links], sync=scen.sync,
                    y=np.zeros(m), q_buf=np.zeros(n), law_reads_q=reads_q,
                    n_cmd=n if joint_map else ref.command.shape[0], joint_map=joint_map, timeout_ns=TIMEOUT_NS,
                    dt_ns=DT_NS)
    return scen, agent, ref, core, links, senders, inboxes, joint_map, reads_q


@pytest.mark.parametrize("name", ["ch3_exp", "ch4_exp", "ch5_sim", "ch3_sim"])
def test_core_equals_the_python_tick(name):
    scen, agent, ref, core, links, senders, inboxes, joint_map, reads_q = _setup(name)
    rng = np.random.default_rng(7)
    m, n = scen.error_dim, scen.model_info.n_dof
    kind, geo = scen.model_info.kind, np.asarray(agent.geometry, float)
    q0 = np.asarray(agent.q0, float)  # rad (the config converts)
    n_in = len(links)
    e_ref, ef_ref, d_ref = np.zeros((n_in, m)), np.zeros((n_in, m)), np.zeros(n_in)
    alive_ref = [False] * n_in
    buf_ref = np.zeros(inboxes[0][senders[0]].width)
    width = inboxes[0][senders[0]].width
    session = {j: int(rng.integers(1, 2**64 - 1, dtype=np.uint64)) for j in senders}
    seq = {j: 0 for j in senders}

    def measure(q):
        core.q[:] = q
        if ref.spec.measures == "x":
            core.y[:] = models.fk(kind, q, geo)
        else:
            core.y[:] = q[:m]
        return core.q if reads_q else core.y

    q = q0.copy()
    yin = measure(q)
    ref.init(0.0, yin.copy())
    core.init(0.0)  # the law's init as the loop runs it (compiled, on the arena's measurement)
    t = 0.0
    now = 10**12
    compared = {"used": 0, "late": 0, "off_period": 0, "restart": 0}
    for k in range(1, 700):
        # the network: samples of each sender, some lost, some late, a restart, a silent stretch
        for j in senders:
            if 150 <= k < 150 + 300 and j == senders[0]:
                continue  # silent for 300 ms: the link goes down and comes back
            if k == 600 and j == senders[-1]:
                session[j] = int(rng.integers(1, 2**63))  # the sender restarts
                seq[j] = 0
                compared["restart"] += 1
            if rng.random() < 0.1:
                seq[j] += 1
                continue  # lost
            tick = k - int(rng.integers(0, 30))
            vals = rng.standard_normal(width) * 0.01
            s = Sample(j, session[j], seq[j], 1, tick * DT_NS, tick, vals, m)
            seq[j] += 1
            for ib in inboxes:
                ib[j].put(s, now)
        off = rng.random() < 0.1
        t = k * scen.dt + (rng.uniform(-3e-4, 3e-4) if off else 0.0)
        t_ns = int(round(t * 1e9))
        now += 1_000_000
        q = q + 0.001 * rng.standard_normal(q.shape)
        yin = measure(q)
        msgs = _python_peers(scen, links, [inboxes[0][l.sender] for l in links], t, t_ns, now, alive_ref, e_ref,
                             ef_ref, d_ref, buf_ref)
        cmd = ref.step(t, yin.copy(), e_ref, ef_ref, d_ref)
        out_ref = ref.joint_torque(q, cmd) if joint_map else cmd
        flags = core.run(t, t_ns, now)
        assert np.array_equal(core.peer_e, e_ref) and np.array_equal(core.peer_ef, ef_ref)
        assert np.array_equal(core.delta, d_ref)
        assert [bool(a) for a in core.alive] == alive_ref
        for s, msg in enumerate(msgs):
            assert bool(core.used[s]) == (msg is not None)
            if msg is not None:
                assert (core.req[s], core.realized[s], bool(core.late[s])) == msg
                compared["used"] += 1
                compared["late"] += msg[2]
        assert np.array_equal(core.out, out_ref), (k, core.out, out_ref)
        assert not flags & NONFINITE
        compared["off_period"] += off
    assert core.late_count() == sum(ib.late for ib in inboxes[0].values())
    assert all(compared.values()), compared  # every path was exercised


def test_core_flags_a_non_finite_command_and_liveness_changes():
    scen, agent, ref, core, links, senders, inboxes, joint_map, reads_q = _setup("ch3_exp")
    core.ctl.init(0.0, core.y)
    core.started()
    s = Sample(senders[0], 5, 0, 1, 0, 0, np.zeros(inboxes[1][senders[0]].width), scen.error_dim)
    inboxes[1][senders[0]].put(s, 1000)
    assert core.run(scen.dt, DT_NS, 2000) & ALIVE_CHANGED
    assert not core.run(2 * scen.dt, 2 * DT_NS, 3000) & ALIVE_CHANGED
    assert core.run(3 * scen.dt, 3 * DT_NS, 1000 + TIMEOUT_NS + 1) & ALIVE_CHANGED  # timed out
    core.y[0] = np.nan
    assert core.run(4 * scen.dt, 4 * DT_NS, 5000) & NONFINITE
