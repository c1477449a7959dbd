"""Compile (or load from the on-disk cache) everything an agent's tick calls, in this process.

An agent compiles its kernels before its device starts (``Agent._warm_up_compute``); on a cold cache that
takes about a minute. ``elsync launch`` calls ``compile_if_cold`` once before it starts the agents, so
they load the kernels from the cache instead of each compiling the same code side by side on the
machine's cores (the tests' session fixture does the same for the laws the live tests run). On a cold cache it
says so and shows its steps (``progress``); ``cold`` tells cheaply whether it will compile.
"""
from __future__ import annotations

import multiprocessing
import os
import sys
import time

import numpy as np

from .. import metrics, models
from ..config import Scenario
from ..net import wire
from ..net.peers import PeerInbox, new_store
from .controller import AgentController
from .drain import FastDrain
from .loop import AgentLoop
from .tick import TickCore, new_grid


def key_kernels(spec) -> list:
    """The compiled functions whose cached presence says the tick's kernels for the law ``spec`` are on disk
    (the outermost ones: loading them loads what they call)."""
    from .drain import drain_tick
    from .loop import loop_entry
    from .tick import tick_entries

    return [tick_entries(spec)[0], drain_tick, loop_entry(spec)]


def cold(spec) -> bool:
    """Whether ``compile_kernels`` will compile (numba's cache holds no current tick for the law ``spec``):
    one index read each."""
    from ..jit import all_cached

    return not all_cached(key_kernels(spec))


def compile_if_cold(scen: Scenario, progress=None) -> bool:
    """``compile_kernels`` for ``scen``'s agents on simulated devices when the cache is cold (``cold``); on a
    warm one nothing, for each agent loads its kernels itself (loading them here as well cost this process
    numba's start-up and the loads, ~1.3 s before the agents started). True if it compiled."""
    if not cold(scen.spec):
        return False
    compile_kernels(scen, touch=False, progress=progress)
    return True


def compile_kernels(scen: Scenario, touch: bool | None = None, progress=None, parallel: bool | None = None) -> None:
    """The tick's kernels for ``scen``'s law: the compiled core (peer reads, law, rows, samples), the compiled
    drain, the inbox kernels, the simulated device's read and write, and the compiled loop (the copies of the
    tick and the loop that call that law alone, ``dispatch.law_copy``); with ``touch`` (None: if an agent has
    a Touch) the Touch's compiled loop too (the loop's copy for its record).

    On a cold cache with more than one core (``parallel`` None), the law's step and init and the samples'
    encoding compile in a second process while this one compiles the drain, the inbox, the tick's other parts
    and what the loop calls besides the tick (the simulated device's kernels with it); the core and then the
    loop, which call all of them, load them from the cache and compile only themselves. On the 2-core VM
    the first compile of ch3_exp takes about 30 s, against 41-44 s when the tick and the loop called every
    built-in law and the loop compiled its callees itself.

    ``progress``: a callable taking one line, called before each step ("[2/5] the compiled loop") when the
    cache is cold (``cold``); "auto" prints to stderr then; None is silent."""
    want_touch = touch if touch is not None else any(x.device.type == "touch" for x in scen.agents)
    sim_dev = scen.agents[0].device.type == "sim"
    is_cold = cold(scen.spec)
    if parallel is None:
        parallel = is_cold and (os.cpu_count() or 1) > 1
    n_steps = 3 + int(sim_dev) + int(bool(want_touch))
    if progress == "auto":
        progress = _stderr_line if is_cold else None
        if progress is not None:
            progress(f"compiling the agents' 1 kHz tick for this machine ({scen.law}, {n_steps} steps; first run "
                     "only, up to a minute on 2 cores; later runs load it from numba's cache)...")
    t_start = time.monotonic()
    done = [0]

    def step(what: str) -> None:
        done[0] += 1
        if progress is not None:
            progress(f"  [{done[0]}/{n_steps}] {what} ({time.monotonic() - t_start:.0f} s)")

    helper = None
    if parallel:  # the law and the samples' encoding in a second process, meanwhile
        helper = multiprocessing.get_context("spawn").Process(target=_compile_the_law, args=(scen,),
                                                              name="elsync-precompile")
        helper.start()
    parts = _Parts(scen)
    step("the compiled drain and the inbox" + (" (and in a second process the law and the samples' encoding)"
                                               if helper else ""))
    drain = parts.new_drain()
    parts.compile_drain(drain)
    step("the tick's parts around the law (peer reads, log rows" + (")" if helper else ", samples)")
         + (" and the loop's, with the simulated device" if sim_dev else ""))
    parts.compile_core_parts(samples=helper is None)
    if sim_dev:
        from .devicefactory import build_device

        parts.agent_loop(drain, build_device(scen, parts.agent)).compile_callees()  # nothing started
    if helper is not None:
        helper.join()  # a failure there is compiled again here, where its error shows
    if sim_dev:
        step("the simulated device's calls from Python")
        dev = _sim_device(scen, parts)
    step("the tick's core" + (", and the compiled 1 kHz loop" if sim_dev else ""))
    parts.compile_core()
    if sim_dev:  # the agents' loop in compiled code
        parts.compile_loop(drain, dev)
    if want_touch:
        from devices.touch import TouchDevice

        from .loop import touch_symbols

        step("the Touch's compiled loop")
        dev = TouchDevice()  # not started: nothing opened
        if touch_symbols(dev):
            parts.compile_loop(drain, dev)
    if progress is not None:
        progress(f"  done in {time.monotonic() - t_start:.0f} s; later runs load it from the cache")


class _Parts:
    """An agent's tick parts for ``scen``'s first agent, built as ``Agent`` builds them (no socket)."""

    def __init__(self, scen: Scenario):
        a = self.agent = scen.agents[0]
        self.scen = scen
        ctl = self.ctl = AgentController(scen, a.id)
        spec = self.spec = ctl.spec
        self.m = m = scen.error_dim
        n = scen.model_info.n_dof
        self.q0 = q0 = np.asarray(a.q0, dtype=float)  # not a singular pose (q = 0 is one for the arms of ch. 5)
        links = [scen.links[l] for l in ctl.in_links]
        joint_map = bool(spec.commands_force)
        self.width = (3 if spec.has_rf else 2) * m
        self.store = new_store(1, 16, self.width)
        core = self.core = TickCore(ctl, links, self.store, [0] * len(links), sync=True, y=np.zeros(m),
                                    q_buf=q0.copy(), law_reads_q=bool(spec.task_space and spec.measures == "q"),
                                    n_cmd=n if joint_map else ctl.command.shape[0], joint_map=joint_map,
                                    timeout_ns=1, dt_ns=1_000_000)
        core.y[:] = models.fk(scen.model_info.kind, q0, np.asarray(a.geometry, float))[:m] if spec.measures == "x" \
            else q0[:m]
        codec = self.codec = wire.Codec(b"", m, spec.has_rf, [a.id + 1], self_id=a.id)
        codec.guard.bind([a.id + 1])
        codec.bind_seq([a.id + 1])
        core.send_samples(codec, b"", [a.id + 1])

    def compile_core_parts(self, samples: bool = True) -> None:
        """What the tick calls besides the law's step, one call each on the records the tick passes them; the
        samples' encoding and sending too unless ``samples`` is False (``compile_samples``)."""
        from .tick import R_CH_PEER, _read_peers, _rows

        rec = self.core.record()
        law = rec.law
        _read_peers(rec.arena, rec.inboxes, self.scen.dt, 1_000_000, 0, law.timeout_ns, law.dt_ns)
        # rows to write into, as log_rows makes them (the parts have none; compiled code does not check bounds):
        # a row per in-link and two more, every field's offset -1 (not written), the log's types
        n_rows = rec.inboxes.row.shape[0] + 2
        log = rec.log._replace(rows=np.zeros((n_rows, 8)), channel=np.zeros(n_rows, np.int64),
                               log_time=np.zeros(n_rows, np.int64),
                               fields=np.full(R_CH_PEER + n_rows - 2, -1, np.int64))
        _rows(rec.arena, log, law.measures_x, self.scen.dt, 1_000_000)
        if samples:
            self.compile_samples()

    def compile_samples(self) -> None:
        from .tick import tick_send

        tick_send(self.core.record(), 1_000_000)

    def compile_core(self) -> None:
        self.core.init(0.0)
        self.core.started()
        self.core.run(self.scen.dt, 1_000_000, 0, 1_000_000)
        self.core.run(1.3 * self.scen.dt, 1_300_000, 0)  # the off-nominal period's path

    def compile_loop(self, drain: FastDrain, dev) -> None:
        """The compiled loop for ``dev`` (not started) with these parts: a call of no tick
        (``AgentLoop.compile``), on the records an agent's run passes."""
        self.agent_loop(drain, dev).compile()

    def agent_loop(self, drain: FastDrain, dev) -> AgentLoop:
        """The agent's loop for ``dev`` (not started) with these parts, as an agent's run builds it (nothing
        compiled)."""
        from types import SimpleNamespace

        from devices import ServoDriven

        from ..log.rows import state_layout, timing_layout

        a, spec, core, m = self.agent, self.spec, self.core, self.m
        n_tau = core.out.shape[0]
        clock = a.device.clock == "device" and isinstance(dev, ServoDriven)
        lay = state_layout(core.q.shape[0], m, n_tau, rf=spec.has_rf, n_x=m if spec.task_space else 0,
                           n_force=self.ctl.force.shape[0] if spec.task_space else 0,
                           n_theta=self.ctl.theta_hat.shape[0] if "theta_hat" in spec.estimates else 0,
                           n_b=self.ctl.b_hat.shape[0] if "b_hat" in spec.estimates else 0)
        cap = 1 << 20
        log = SimpleNamespace(loop_buffer=lambda: (-1, np.zeros(cap, dtype=np.uint8), cap))
        agent = SimpleNamespace(core=core, fast_drain=drain, drain_max=0, drain_budget_ns=0,
                                timing_layout=timing_layout(device_period=clock), test_stall=None,
                                watchdog_overruns=self.scen.network.watchdog_overruns, device=dev, m=m,
                                dev_in=np.zeros(dev.n), dev_out=np.zeros(dev.n), me=a, scen=self.scen, id=a.id,
                                state_layout=lay, log=log, spec=spec, ch_timing=0, last_tick=-1, dt_ns=1_000_000,
                                start_local_ns=0, first_tick=0, end_ns=0, device_clock=clock,
                                grid=new_grid(self.width))
        return AgentLoop(agent)

    def new_drain(self) -> FastDrain:
        return FastDrain(self.codec, b"", [self.agent.id + 1], self.store, 1)

    def compile_drain(self, drain: FastDrain) -> None:
        drain.tick(None, 0, 0)  # max 0: reads nothing
        spare = PeerInbox(0, self.m, self.spec.has_rf, 1_000_000, 4)
        vals = np.zeros(self.width)
        vals.flags.writeable = False  # as a decoded sample's (a view of its datagram)
        spare.put(wire.Sample(0, 1, 0, 0, 0, 0, vals, self.m), 0)
        spare.seen(wire.Sample(0, 1, 1, 0, 0, 0, vals, self.m), 0)
        spare.sample(0, 0.0, np.zeros(self.width))


def _sim_device(scen: Scenario, parts: _Parts):
    """The simulated device of ``parts``'s agent (not started), its kernels compiled through the calls an agent
    makes (it ends stopped)."""
    from .devicefactory import build_device

    from .loop import exercise_device

    a = parts.agent
    dev = build_device(scen, a)
    dev.start()
    dev.read(np.zeros(dev.n))
    dev.write(np.zeros(dev.n))
    exercise_device(dev, a.q0)  # as the agent's warm-up calls them, and its jacobian
    models.jacobian(scen.model_info.kind, dev.true_state()[0], a.geometry)
    dev.set_state(parts.q0)  # the barrier's placing of the plant
    dev.set_disturbance(np.zeros(scen.model_info.n_dof))
    dev.set_disturbance(None)
    dev.stop()
    return dev


def _compile_the_law(scen: Scenario) -> None:
    """The second process of ``compile_kernels``: the tick's law step and init (the copies the tick calls), on
    the records the tick passes them, then the samples' encoding and sending (none of it shares compiled code
    with the drain, the tick's other parts, the loop's or the simulated device), and the metrics of a
    launch's summary."""
    from ..control.dispatch import law_copy
    from .tick import _law, _law_init

    parts = _Parts(scen)
    rec = parts.core.record()
    law_copy(_law_init, parts.spec)(rec.arena, rec.law, 0.0)  # the core and the tick's init load them
    law_copy(_law, parts.spec)(rec.arena, rec.law, scen.dt)
    parts.compile_samples()
    # and the launch's summary after the run (livesummary), which would compile at the run's end
    z = np.zeros((1, 2, 1))
    metrics.compute(np.arange(2) * scen.dt, [parts.agent.id], z, z, z, [], False)


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)

