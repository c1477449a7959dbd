"""Compile (or load from the on-disk cache) everything an agent's tick calls, in this process.

An agent compiles its kernels before its device starts (``Agent._warm_up_compute``); on a cold cache that
takes about a minute. ``elsync launch`` calls ``compile_kernels`` once before it starts the agents, so
they load the kernels from the cache instead of each compiling the same code side by side on the
machine's cores (the tests' session fixture does the same for every shipped scenario). On a cold cache it
says so and shows its steps (``progress``); ``cold`` tells cheaply whether it will compile.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from .. import models
from ..config import Scenario
from ..net import wire
from ..net.peers import PeerInbox, new_store
from .controller import AgentController
from .drain import FastDrain
from .fastloop import compile_loop, compile_touch_loop
from .tick import TickCore


def key_kernels(touch: bool = False) -> list:
    """The compiled functions whose cached presence says the tick's kernels are on disk (the outermost ones:
    loading them loads what they call)."""
    from .drain import drain_tick
    from .fastloop import loop_run, touch_loop_run
    from .tick import tick_run

    return [tick_run, drain_tick, loop_run] + ([touch_loop_run] if touch else [])


def cold(touch: bool = False) -> bool:
    """Whether ``compile_kernels`` will compile (numba's cache holds no current tick): one index read each."""
    from ..jit import all_cached

    return not all_cached(key_kernels(touch))


def compile_kernels(scen: Scenario, touch: bool | None = None, progress=None) -> None:
    """The tick's kernels for ``scen``'s law and model: the compiled core (peer reads, law, rows, samples),
    the compiled drain, the inbox kernels, the simulated device's read and write, and the compiled loop; with
    ``touch`` (None: if an agent has a Touch) the Touch's compiled loop too (``fastloop.compile_touch_loop``).

    ``progress``: a callable taking one line, called before each step ("[2/5] the compiled drain") when the
    cache is cold (``cold``); "auto" prints to stderr then; None is silent."""
    want_touch = touch if touch is not None else any(x.device.type == "touch" for x in scen.agents)
    sim_dev = scen.agents[0].device.type == "sim"
    n_steps = 2 + 2 * int(sim_dev) + int(bool(want_touch))
    if progress == "auto":
        progress = _stderr_line if cold(want_touch) else None
        if progress is not None:
            progress(f"compiling the agents' 1 kHz tick for this machine ({scen.law}, {n_steps} steps; first run "
                     "only, a minute or two on 2 cores; later runs load it from numba's cache)...")
    t_start = time.monotonic()
    done = [0]

    def step(what: str) -> None:
        done[0] += 1
        if progress is not None:
            progress(f"  [{done[0]}/{n_steps}] {what} ({time.monotonic() - t_start:.0f} s)")

    step("the tick's core: peer reads, the law, log rows, samples")
    a = scen.agents[0]
    ctl = AgentController(scen, a.id)
    spec = ctl.spec
    m, n = scen.error_dim, scen.model_info.n_dof
    q0 = np.asarray(a.q0, dtype=float)  # not a singular pose (q = 0 is one for the arms of chapter 5)
    links = [scen.links[l] for l in ctl.in_links]
    joint_map = bool(spec.commands_force)
    width = (3 if spec.has_rf else 2) * m
    store = new_store(1, 16, width)
    core = TickCore(ctl, links, store, [0] * len(links), sync=True, y=np.zeros(m), q_buf=q0.copy(),
                    law_reads_q=bool(spec.task_space and spec.measures == "q"),
                    n_cmd=n if joint_map else ctl.command.shape[0], joint_map=joint_map, timeout_ns=1, dt_ns=1_000_000)
    core.y[:] = models.fk(scen.model_info.kind, q0, np.asarray(a.geometry, float))[:m] if spec.measures == "x" \
        else q0[:m]
    codec = wire.Codec(b"", m, spec.has_rf, [a.id + 1], self_id=a.id)
    codec.guard.bind([a.id + 1])
    codec.bind_seq([a.id + 1])
    core.send_samples(codec, b"", [a.id + 1])
    ctl.init(0.0, core.q if core.law_reads_q else core.y)
    core.started()
    core.run(scen.dt, 1_000_000, 0, 1_000_000)
    core.run(1.3 * scen.dt, 1_300_000, 0)  # the off-nominal period's path
    step("the compiled drain and the inbox")
    drain = FastDrain(codec, b"", [a.id + 1], store, 1)
    drain.tick(None, 0, 0)  # max 0: reads nothing
    spare = PeerInbox(0, m, spec.has_rf, 1_000_000, 4)
    vals = np.zeros(width)
    vals.flags.writeable = False  # as a decoded sample's (a view of its datagram)
    spare.put(wire.Sample(0, 1, 0, 0, 0, 0, vals, m), 0)
    spare.seen(wire.Sample(0, 1, 1, 0, 0, 0, vals, m), 0)
    spare.sample(0, 0.0, np.zeros(width))
    if sim_dev:  # the simulated device's read / write kernels
        from .devicefactory import build_device

        dev = build_device(scen, a)
        kernels = dev.loop_kernels(running=False) if hasattr(dev, "loop_kernels") else None
        step("the compiled 1 kHz loop")
        if kernels is not None:  # the agents' loop in compiled code (runtime.fastloop)
            compile_loop(core, drain, kernels[2], dev.n, m)
        step("the simulated device")
        dev.start()
        dev.read(np.zeros(dev.n))
        dev.write(np.zeros(dev.n))
        dev.set_state(q0)  # the barrier's placing of the plant
        dev.set_disturbance(np.zeros(n))
        dev.set_disturbance(None)
        dev.stop()
    if want_touch:
        from devices.touch import TouchDevice

        step("the Touch's compiled loop")
        compile_touch_loop(core, drain, TouchDevice(), m)  # the Touch's loop (not started: nothing is opened)
    if progress is not None:
        progress(f"  done in {time.monotonic() - t_start:.0f} s; later runs load it from the cache")


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)

