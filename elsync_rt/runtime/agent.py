"""One live agent: a device, the control law and its peers, at 1 kHz, logged to MCAP.

Life of an agent (``run_agent``):

1. setup (may block): config -> controller, device (started, held at zero
   output), UDP endpoint, codec, one inbox per in-link, log writer process.
2. start barrier: every agent says HELLO to every other agent; the others
   estimate their clock offset to the reference (the lowest id) with
   PING/PONG (NTP-style, minimum RTT); when the reference has heard every
   agent ready, it picks ``t = 0`` a little ahead on its clock and sends
   START, again and again until then (and to anyone who says HELLO later,
   which is how a restarted agent rejoins a running experiment). Meanwhile
   each agent sends its initial sample (``e(0)``, ``e_f(0) = 0``) so that
   peers hold a value for ``t - T < 0``.
3. the loop, every tick ``k`` at ``t = k dt`` on the common grid (timer clock), or
   once per servo frame of a device that drives the loop (``device.clock:
   device``, the default for a Touch: ``t`` is the frame's own time stamp and
   the law steps over the measured period; samples for peers are still sent
   for every grid tick, interpolated between frames): read the device; drain every pending datagram; per in-link read the peer at
   ``t - T_ij(t)`` (``net.delay``, the simulator's function) and decide
   whether it is alive; write a gain tuned live whose tick has come (``runtime.tuning``); run the law;
   clamp and write; send ``(e, e_f[, r_f])``
   to every out-neighbour; hand the tick's log messages to the writer
   process; watchdog.
4. stop (end of run, SIGINT/SIGTERM, fault): zero the output, say BYE,
   log the counters in a ``stop`` event, finish the log.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import time
from dataclasses import dataclass

import devices
import numpy as np

from .. import models
from ..config import Scenario
from ..control import registry
from .controller import AgentController
from .devicefactory import build_device
from ..log import encode
from ..log.async_writer import AsyncLogWriter
from ..log.rows import peer_layout, register_row_topic, state_layout, timing_layout
from ..log.schema import CONFIG_TOPIC, event, events_topic, peer_topic, register_topic, state_topic, timing_topic
from ..net import auth, wire
from ..net.clock import ClockSync
from ..net.fastinject import injector_counts
from ..net.peers import PeerInbox, new_store, ring_ticks_for
from ..net.transport import UdpEndpoint, resolve
from .rt import Ticker, enter_realtime, leave_realtime
from .drain import DONE, FALLBACK_ROW, FastDrain
from . import loop as L
from .loop import AgentLoop
from .tick import G_NEXT, TickCore, new_grid
from .tuning import ParamWriter, TuneInbox
from ..models.signals import eval_signal
from ..models.smallmat import copy_head

NS = 1_000_000_000
HELLO_PERIOD_NS = 50_000_000
PING_PERIOD_NS = 20_000_000
PING_PERIOD_RUNNING_NS = 100_000_000
STATUS_PERIOD_NS = 500_000_000
REJECT_EVENT_PERIOD_NS = 1_000_000_000
#: the most ticks the compiled loop runs before it returns to Python (which then sees a stop signal)
FAST_MAX_TICKS = 100
MIN_CLOCK_SAMPLES = 8  # clock exchanges with the reference before an agent says it is ready
#: device events of the native servo callback that go to the log, by the kind they are logged as
DEVICE_EVENT_KINDS = {"command_stale": "command_stale", "warm_motors_begin": "warm_motors",
                      "warm_motors_end": "warm_motors", "force_error": "force_error",
                      "device_fault_begin": "device_fault", "device_fault_end": "device_fault",
                      "hd_error": "device_error"}


def _test_stall() -> tuple[float, float] | None:
    """Test hook: ``ELSYNC_TEST_STALL="T:S"`` stalls the loop once for S seconds at the first tick with t >= T
    (after the command is written), to exercise the device-side watchdog."""
    spec = os.environ.get("ELSYNC_TEST_STALL")
    if not spec:
        return None
    try:
        at, dur = (float(v) for v in spec.split(":"))
    except ValueError:
        raise AgentFault(f"ELSYNC_TEST_STALL={spec!r}: expected T:S (seconds), e.g. 2.0:0.05") from None
    return at, dur


#: the drain's budget per tick is the config's (network.drain_max, network.drain_budget_us)
DRAIN_SLICE = 16  # datagrams read between two looks at the clock


class AgentFault(RuntimeError):
    """A runtime fault that stops the agent (exit code 1)."""


@dataclass
class Counters:
    sent: int = 0
    send_failed: int = 0
    received: int = 0
    rejected: int = 0
    late: int = 0
    overruns: int = 0
    skipped_ticks: int = 0
    ticks: int = 0
    drain_deferred: int = 0  # ticks whose drain stopped on its budget, leaving datagrams for the next tick


class _Stop:
    def __init__(self):
        self.reason = None

    def __call__(self, signum, frame):
        self.reason = signal.Signals(signum).name


def _key_for(scen: Scenario) -> bytes:
    """The deployment key named by the config (a relative key_file is relative to the config's folder)."""
    key_file = scen.network.key_file
    if key_file is not None and not os.path.isabs(key_file):
        key_file = os.path.join(os.path.dirname(scen.source) or ".", key_file)
    return auth.load_key(key_file, scen.network.key_env)


class Agent:
    """The live agent of ``agent_id`` in ``scen`` (see the module docstring)."""

    def __init__(self, scen: Scenario, agent_id: int, out_path: str, *, realtime: bool = True,
                 status_stream=None, start_timeout_s: float = 60.0, cpu: int | None = None,
                 phase_ns: int = 0, live: str | None = None):
        self.scen = scen
        self.live = live  # the live aggregator's socket name: the log writer forwards to it (elsync_rt.live)
        self.tune: TuneInbox | None = None  # live tuning (config live.tunable, with a live aggregator)
        self.id = agent_id
        self.me = scen.agents[scen.agent_index(agent_id)]
        if self.me.address is None:
            raise AgentFault(f"agent {agent_id} has no address in {scen.source}")
        self.realtime = realtime
        self.cpu = cpu
        self.phase_ns = int(phase_ns)
        self.status_stream = status_stream
        self.start_timeout_ns = int(start_timeout_s * NS)
        self.dt_ns = int(round(scen.dt * NS))
        self.m = scen.error_dim
        self.spec = registry.get(scen.law)
        self.has_rf = self.spec.has_rf
        self.ref_id = min(a.id for a in scen.agents)
        self.addresses = {a.id: (resolve(a.address[0]), a.address[1]) for a in scen.agents if a.address is not None}
        missing = [a.id for a in scen.agents if a.address is None]
        if missing:
            raise AgentFault(f"agents {missing} have no address in {scen.source}")
        net = scen.network
        self.peer_timeout_ns = int(net.peer_timeout * NS)
        self.drain_max = net.drain_max
        self.drain_budget_ns = int(net.drain_budget_us * 1000)
        self.watchdog_overruns = net.watchdog_overruns  # per 1000 ticks
        self.start_delay_ns = int(net.start_delay * NS)
        key = self.key = _key_for(scen)
        auth.require_key_for(list(self.addresses.values()), key)
        self.in_links = scen.in_links(agent_id)
        self.out_links = [l for l in scen.links if l.sender == agent_id]
        self.senders = sorted({scen.links[l].sender for l in self.in_links})
        # every agent may talk control with every other (barrier, clock); samples come from in-neighbours
        self.codec = wire.Codec(key, self.m, self.has_rf,
                                {a: self.addresses[a] for a in self.addresses if a != agent_id},
                                self_id=agent_id, dt_ns=self.dt_ns)
        max_delay = max([scen.links[l].delay.offset[0] + float(np.abs(scen.links[l].delay.terms[:, 1]).sum())
                         for l in self.in_links] + [0.0])
        # the inboxes' state is one store of arrays, shared with the compiled tick (runtime.tick)
        ring = ring_ticks_for(max_delay, self.dt_ns, margin_s=0.5)
        self.inbox_store = new_store(len(self.senders), ring, (3 if self.has_rf else 2) * self.m)
        self.inbox_row = {j: r for r, j in enumerate(self.senders)}
        self.inbox = {j: PeerInbox(j, self.m, self.has_rf, self.dt_ns, ring, store=(self.inbox_store, r))
                      for r, j in enumerate(self.senders)}
        # the in-neighbours' current sessions and our seq per out-neighbour in arrays the compiled drain and
        # encoding share with the codec (runtime.drain, runtime.tick)
        self.codec.guard.bind(self.senders)
        self.out_dests = [l.receiver for l in scen.links if l.sender == agent_id]
        self.codec.bind_seq(self.out_dests)
        self.fast_drain = FastDrain(self.codec, key, self.senders, self.inbox_store, DRAIN_SLICE)
        self.ctl = AgentController(scen, agent_id)
        self.device = build_device(scen, self.me)
        # the device's optional abilities: the protocols its class declares (devices.base)
        self.simulated_plant = isinstance(self.device, devices.SimulatedPlant)
        self.servo_driven = isinstance(self.device, devices.ServoDriven)
        self.cartesian = self.me.device.cartesian
        self.device_clock = self.me.device.clock == "device" and self.servo_driven
        self.test_stall = _test_stall()
        self.out_path = out_path
        # a slow path to the reference must still yield samples; the minimum-RTT choice prefers fast ones
        self.clock = ClockSync(max_rtt_ns=int(net.max_rtt * NS))
        self.counters = Counters()
        self.last_t: float | None = None  # t of the last tick run
        self.stop = _Stop()
        self.epoch = None
        self.start_local_ns = None  # t = 0 on our monotonic clock
        self.faulted = None
        self.pings: dict[int, int] = {}  # t1 of our outstanding pings -> peer
        self.rt_info: dict = {}
        self.offset_used_ns = 0
        self.link_counts: dict = {}
        self.ready_peers: dict[int, bool] = {}

    # ------------------------------------------------------------------ helpers
    def _send(self, data: bytes, peer: int) -> None:
        if self.ep.send(data, self.addresses[peer]):
            self.counters.sent += 1
        else:
            self.counters.send_failed += 1

    def _log_event(self, t: float, kind: str, detail) -> None:
        self.log.put(self.ch_events, max(0, int(t * NS)), encode(event(t, kind, detail)))

    # ------------------------------------------------------------------ control traffic
    def _handle_control(self, msg, recv_ns: int) -> None:
        kind = msg.kind
        if msg.sender in self.inbox:
            self.inbox[msg.sender].seen(msg, recv_ns)
        if kind == wire.PING:
            self._send(self.codec.encode_pong(msg.sender, msg.t1, recv_ns, time.monotonic_ns()), msg.sender)
        elif kind == wire.PONG:
            # only answers to our own pings count (t1 is ours, sent to that peer): a fresh answer proves the
            # peer's session; the reference's answers also feed the clock offset estimate
            if self.pings.pop(msg.t1, None) == msg.sender:
                self.codec.confirm(msg.sender, msg.session)
                if msg.sender == self.ref_id:
                    self.clock.add(msg.t1, msg.t2, msg.t3, recv_ns)
        elif kind == wire.HELLO:
            if self.codec.is_current(msg):
                self.ready_peers[msg.sender] = bool(msg.ready)
            if self.id == self.ref_id and self.epoch is not None:
                self._send(self.codec.encode_start(msg.sender, self.epoch, self.start_ref_ns), msg.sender)
        elif kind == wire.START:
            if msg.sender == self.ref_id and self.epoch is None and self.clock.n >= MIN_CLOCK_SAMPLES and \
                    self.codec.is_current(msg):
                self.epoch = msg.epoch
                self.start_ref_ns = msg.start_ns
                self.start_local_ns = self.clock.to_local(msg.start_ns)
                self.codec.set_epoch(msg.epoch)
        elif kind == wire.BYE:
            inbox = self.inbox.get(msg.sender)
            if inbox is not None and self.codec.is_current(msg):
                inbox.forget(msg.session)

    def _ping(self, peer: int) -> None:
        now = time.monotonic_ns()
        while now in self.pings:  # t1 identifies the ping: keep it unique
            now += 1
        self.pings[now] = peer
        if len(self.pings) > 256:  # unanswered ones: forget the oldest
            self.pings.pop(next(iter(self.pings)))
        self._send(self.codec.encode_ping(peer, now), peer)

    def _drain(self, now_exp_ns: int | None, code: int | None = None) -> None:
        """The pending datagrams, within the tick's drain budget (``network.drain_max`` datagrams and
        ``network.drain_budget_us``): what is left waits for the next tick, or the kernel drops it
        when its buffer fills, so a flood cannot decide how long a tick takes. Compiled, socket calls
        included (runtime.drain), but for the datagrams it leaves to ``_take`` (control messages,
        restarts, anything unusual)."""
        fd = self.fast_drain
        if code is None:  # else: the compiled loop's drain of this tick stopped with ``code`` (runtime.loop)
            code = fd.tick(now_exp_ns, self.drain_max, self.drain_budget_ns)
        while code != DONE:
            for data, addr, recv_ns in fd.junk_rows():  # stateless rejects: the reason is all that is left
                self._take(data, addr, recv_ns, now_exp_ns)
            if code == FALLBACK_ROW:
                data, addr, recv_ns = fd.fallback()
                self._take(data, addr, recv_ns, now_exp_ns)
            code = fd.tick(now_exp_ns, self.drain_max, self.drain_budget_ns, resume=True)
        fd.settle(self.counters, self.ep)
        if fd.deferred:
            self.counters.drain_deferred += 1

    def _take(self, data: bytes, addr, recv_ns: int, now_exp_ns: int | None) -> None:
        """One datagram through the Python path: ``Codec.decode`` and what the agent does with it."""
        msg, reason = self.codec.decode(data, addr, now_exp_ns)
        if msg is None:
            self.counters.rejected += 1
            return
        if msg.kind == wire.SAMPLE:
            inbox = self.inbox.get(msg.sender)
            if inbox is None:
                self.counters.rejected += 1
                self.codec.rejected["not_an_in_neighbour"] += 1
                return
            inbox.put(msg, recv_ns)
            self.counters.received += 1
        else:
            self._handle_control(msg, recv_ns)

    # ------------------------------------------------------------------ start barrier
    def _initial_sample(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        des = np.empty((4, self.m))
        eval_signal(0.0, self.scen.desired.offset, self.scen.desired.terms, des)
        return des[0] - y, np.zeros(self.m), np.zeros(self.m)

    def _barrier(self) -> int:
        """Wait for START (or compute our late-join tick); returns the first tick to run."""
        others = [a for a in self.addresses if a != self.id]
        t_begin = time.monotonic_ns()
        next_hello = next_ping = next_sample = 0
        y = np.zeros(self.m)
        while True:
            if self.stop.reason:
                raise KeyboardInterrupt
            now = time.monotonic_ns()
            if now - t_begin > self.start_timeout_ns:
                heard = sorted(self.ready_peers)
                raise AgentFault(f"no common start within {self.start_timeout_ns / NS:.0f} s "
                                 f"(heard from agents {heard} of {others}; clock samples {self.clock.n})")
            clock_ok = self.id == self.ref_id or self.clock.n >= MIN_CLOCK_SAMPLES
            if now >= next_hello:
                next_hello = now + HELLO_PERIOD_NS
                for p in others:
                    self._send(self.codec.encode_hello(p, clock_ok), p)
            if now >= next_ping:  # every peer: proves sessions both ways; the reference's: the clock
                next_ping = now + PING_PERIOD_NS
                for p in others:
                    self._ping(p)
            if now >= next_sample and self.epoch is not None and (self.start_local_ns is None or
                                                                   now < self.start_local_ns):
                # the initial sample, for peers' t - T < 0; receivers accept samples of this run only
                next_sample = now + 20_000_000
                if self.simulated_plant:  # a simulated plant holds still before t = 0
                    self.device.set_state(self.me.q0)
                if self._read(y) == 0:
                    e0, ef0, rf0 = self._initial_sample(y)
                    for l in self.out_links:
                        self._send(self.codec.encode_sample(l.receiver, 0, e0, ef0, rf0 if self.has_rf else None),
                                   l.receiver)
            if self.id == self.ref_id and self.epoch is None and clock_ok and \
                    all(self.ready_peers.get(p) for p in others):
                self.epoch = wire.new_session()
                self.start_ref_ns = now + self.start_delay_ns
                self.start_local_ns = self.start_ref_ns
                self.codec.set_epoch(self.epoch)
                for p in others:
                    self._send(self.codec.encode_start(p, self.epoch, self.start_ref_ns), p)
            if self.start_local_ns is not None:
                if self.id != self.ref_id and now < self.start_local_ns - 2 * PING_PERIOD_NS:
                    # keep t = 0 on the best offset estimate until just before it (the minimum RTT improves)
                    self.start_local_ns = self.clock.to_local(self.start_ref_ns)
                first = max(0, -(-(now - self.start_local_ns) // self.dt_ns))  # ceil
                if now - self.start_local_ns > -2 * PING_PERIOD_NS or first > 0:
                    return int(first)
            self.ep.wait(0.005)
            # once t = 0 is known, sender times are checked against it here too: a far-future sample
            # with a valid tag must not become a peer's newest tick before the start
            self._drain(None if self.start_local_ns is None else time.monotonic_ns() - self.start_local_ns)

    def _warm_up_compute(self) -> None:
        """Compile (or load) what the run calls, before the device starts: with a cold compile cache this takes
        seconds, and a device's servo must not run meanwhile. The loop (``runtime.loop``) runs no tick; the
        barrier's and the between-ticks Python paths call the drain, the inbox and the encoding."""
        self.codec.encode_sample(self.id, 0, self.ctl.e, self.ctl.ef, self.ctl.rf if self.has_rf else None)
        encode({"t": 0.0, "q": self.q_buf, "e": self.ctl.e})
        self.fast_drain.tick(None, 0, 0)  # max 0: reads nothing
        # the Python path's inbox kernels (a sample's values are a read-only view of its datagram)
        spare = PeerInbox(0, self.m, self.has_rf, self.dt_ns, 4)
        vals = np.zeros(spare.width)
        vals.flags.writeable = False
        spare.put(wire.Sample(0, 1, 0, 0, 0, 0, vals, self.m), 0)
        spare.seen(wire.Sample(0, 1, 1, 0, 0, 0, vals, self.m), 0)
        spare.sample(0, 0.0, np.zeros(spare.width))
        self.loop = AgentLoop(self)
        self.loop.compile()

    def _warm_up_device(self) -> None:
        """The device's side of the tick once after its start (the barrier's read; the loop's kernels, a zero
        command among them: ``devicekernels.exercise``), so the first ticks do not load them (tens to
        hundreds of ms) and skip ahead."""
        self._read(np.zeros(self.m))
        # a device that is not running: its read and write say so, in the loop's start
        if not L.exercise_device(self.device, self.me.q0):
            self._write(np.zeros(self.ctl.command.shape[0]))
        if self.servo_driven:  # no command until the loop runs (nothing stale before)
            self.device.clear_command()
        if self.simulated_plant:
            models.jacobian(self.scen.model_info.kind, self.device.true_state()[0], self.me.geometry)
            # what the start and the disturbances call (the barrier places the plant once t = 0 is known)
            self.device.set_state(self.me.q0)
            self.device.set_disturbance(None)

    # ------------------------------------------------------------------ device
    def _read(self, y: np.ndarray) -> int:
        """Measurement of the law (q, or x for task space) into ``y``; device status.

        A device may have more joints than the model (a 3-joint Touch running the 2-joint touch2
        law): the model's joints are the first ones, the others get zero torque (thesis 3.7).
        """
        status = self.device.read(self.dev_in)
        if status:
            return status
        copy_head(self.dev_in, self.q_buf)
        if self._joint_map():
            copy_head(models.fk(self.scen.model_info.kind, self.q_buf, self.me.geometry), y)
        elif y is not self.q_buf:
            copy_head(self.dev_in, y)
        return 0

    def _write(self, out: np.ndarray, tick: int = 0) -> int:
        copy_head(out, self.dev_out)
        return self.device.write(self.dev_out, tick) if self.device_clock else self.device.write(self.dev_out)

    # ------------------------------------------------------------------ run
    def run(self, duration: float | None = None) -> int:
        scen = self.scen
        duration = scen.duration if duration is None else duration
        n = scen.model_info.n_dof
        links = [scen.links[l] for l in self.in_links]
        joint_map = self._joint_map()
        # the tick's compiled core owns the measurement buffers (q, and the law's y), the law's records
        # and the peer buffers: one arena (runtime.tick)
        self.core = TickCore(self.ctl, links, self.inbox_store, [self.inbox_row[l.sender] for l in links],
                             sync=scen.sync, y=np.zeros(self.m), q_buf=np.zeros(n if not self.cartesian else self.m),
                             law_reads_q=bool(self.spec.task_space and self.spec.measures == "q"),
                             n_cmd=n if joint_map else self.ctl.command.shape[0], joint_map=joint_map,
                             timeout_ns=self.peer_timeout_ns, dt_ns=self.dt_ns)
        self.q_buf = self.core.q
        self.core.send_samples(self.codec, self.key, self.out_dests)  # the socket once it exists (run)
        self.dev_in = np.zeros(self.device.n)
        self.dev_out = np.zeros(self.device.n)
        # the device clock's sends: the grid's next tick, the previous frame and its sample (runtime.tick.Grid)
        self.grid = new_grid((3 if self.has_rf else 2) * self.m)
        self.last_tick = int(round(duration / scen.dt))
        self.first_tick = 0
        self.end_ns = int(round(duration * NS))
        self.log = AsyncLogWriter(self.out_path, events_topic=events_topic(self.id), live=self.live)
        self.ep = None
        # installed last before the block whose end puts the caller's handlers back (a writer that fails to
        # start leaves them as they were)
        old = {s: signal.signal(s, self.stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.ch_config = register_topic(self.log, CONFIG_TOPIC)
            # the tick's messages go to the writer process as rows of numbers (log.rows): it writes the JSON
            spec, m = self.spec, self.m
            n_tau = self.core.out.shape[0]
            self.state_layout = state_layout(
                self.q_buf.shape[0], m, n_tau, rf=spec.has_rf, n_x=m if spec.task_space else 0,
                n_force=self.ctl.force.shape[0] if spec.task_space else 0,
                n_theta=self.ctl.theta_hat.shape[0] if "theta_hat" in spec.estimates else 0,
                n_b=self.ctl.b_hat.shape[0] if "b_hat" in spec.estimates else 0)
            self.timing_layout = timing_layout(device_period=self.device_clock)
            self.ch_state = register_row_topic(self.log, state_topic(self.id), self.state_layout)
            self.ch_timing = register_row_topic(self.log, timing_topic(self.id), self.timing_layout)
            self.ch_events = register_topic(self.log, events_topic(self.id))
            p_layout = peer_layout(m)
            self.ch_peer = {l: register_row_topic(self.log, peer_topic(self.id, scen.links[l].sender), p_layout)
                            for l in self.in_links}
            self.core.log_rows(self.state_layout, p_layout, self.ch_state, self.ch_timing,
                               [self.ch_peer[l] for l in self.in_links], self.timing_layout.width)
            cfg = dict(scen.raw)
            cfg.update(sync=scen.sync, duration=duration, _source={"kind": "live", "file": scen.source,
                                                                    "agent": self.id})
            self.log.put(self.ch_config, 0, encode(cfg))
            self.log.end_tick()
            self.ep = UdpEndpoint(self.addresses[self.id])
            self.fast_drain.ring.fd = self.ep.fileno()
            # the core sends the tick's samples itself (through the config's fault injector, if any)
            self.core.send_samples(self.codec, self.key, self.out_dests, [self.addresses[d] for d in self.out_dests],
                                   self.ep.fileno(), inject=self.scen.network.inject)
            self._warm_up_compute()
            self.device.start()
            self._warm_up_device()
            # before the barrier: mlockall and gc.collect take ~0.1 s, which must not delay tick 0
            self.rt_info = enter_realtime(fifo=True, cpu=self.cpu) if self.realtime else {}
            first_tick = self._barrier()
            # the offset t = 0 was placed with (the estimate keeps moving during the run, for the log)
            self.offset_used_ns = 0 if self.id == self.ref_id else self.start_ref_ns - self.start_local_ns
            return self._loop(first_tick, duration)
        except KeyboardInterrupt:
            if self.counters.ticks == 0:  # stopped before it ran: not a successful run
                self.faulted = f"stopped by {self.stop.reason} before the start"
                return 1
            self.faulted = None
            return 0
        finally:
            self._shutdown()
            for s, h in old.items():
                signal.signal(s, h)

    def _shutdown(self) -> None:
        leave_realtime()
        self.device_stats = None
        if self.servo_driven:
            try:
                if not self.faulted:  # after a fault the counters say the rest; the fault stays the last event
                    self._device_events(self.last_t if self.last_t is not None else 0.0)
                self.device_stats = self.device.counters()
                periods = self.device.servo_periods()
                if periods:
                    self.device_stats["servo_period"] = periods
            except Exception:  # noqa: BLE001 - stopping must go on
                pass
        try:
            self.device.write(np.zeros(self.device.n))
        except Exception:  # noqa: BLE001 - stopping must go on
            pass
        try:
            self.device.stop()
        except Exception:  # noqa: BLE001
            pass
        if self.ep is not None:
            for p in self.addresses:
                if p != self.id:
                    self._send(self.codec.encode_bye(p), p)
            self.ep.close()
        self._settle_sends()
        c = self.counters
        lost = sum(ib.lost for ib in self.inbox.values())
        stats = {"reason": self.stop.reason or self.faulted or "end of run", "sent": c.sent,
                 "send_failed": c.send_failed, "received": c.received, "rejected": c.rejected,
                 "reject_reasons": dict(self.codec.rejected), "lost": lost, "late": c.late,
                 "ticks": c.ticks, "overruns": c.overruns, "skipped_ticks": c.skipped_ticks,
                 "drain_deferred": c.drain_deferred,
                 "kernel_dropped": self.ep.kernel_dropped if self.ep is not None else 0,
                 "peers": {str(j): {"received": ib.received, "lost": ib.lost, "duplicates": ib.duplicates,
                                    "out_of_order": ib.out_of_order, "late": ib.late, "restarts": ib.restarts}
                           for j, ib in self.inbox.items()},
                 "injected": injector_counts(self.core.inject) if self.scen.network.inject is not None else None,
                 "log_dropped": self.log.dropped, "clock_offset_ns": self.clock.offset_ns if self.clock.ready
                 else 0, "clock_uncertainty_ns": self.clock.uncertainty_ns}
        if self.device_stats is not None:
            stats["device"] = self.device_stats
        t_end = self.counters.ticks * self.scen.dt
        t_last = self.last_t if self.last_t is not None else t_end
        if self.tune is not None:
            try:  # pending changes refused and logged; bye to the live server
                self.tune.close(t_last)
            except Exception:  # noqa: BLE001 - stopping must go on
                pass
            stats["tuning"] = self.tune.stats()
        rejects = self.codec.take_rejects()  # the drops of the last second before the stop
        if rejects:
            self._log_event(t_last, "rejected", {"counts": rejects})
        try:
            self._log_event(t_last, "stop", stats)
            self.log.end_tick()
        finally:
            self.log.close()
        self.final_stats = stats

    def _law_input(self, y: np.ndarray) -> np.ndarray:
        """What the law measures: ``y`` (q, or x), or the joints ``q`` for a task-space law fed joint angles."""
        return self.q_buf if self.spec.task_space and self.spec.measures == "q" else y

    def _joint_map(self) -> bool:
        """Whether a task-space force command must be mapped through J' for a joint-torque device."""
        return self.spec.commands_force and not self.cartesian

    def _loop(self, first_tick: int, duration: float) -> int:
        """The run's ticks: the compiled loop (``runtime.loop``) runs every tick; what it hands back (an
        ``EV_*`` code) is Python's work between ticks, or the end."""
        scen, c = self.scen, self.counters
        dt = scen.dt
        self.first_tick = first_tick
        self.grid.state[G_NEXT] = first_tick  # the next grid tick whose sample goes to the peers (device clock)
        links = [scen.links[l] for l in self.in_links]
        alive_before = [False] * len(links)
        core = self.core
        self._next_ping = 0
        self._next_reject_report = 0
        status_next = 0
        tune_in = self.tune = self._tune_inbox(first_tick * dt, self.last_tick)
        rt_info = self.rt_info
        # under SCHED_FIFO with 1 ns timer slack the wake-up itself is accurate to ~10 us: spin little,
        # so three agents on two cores do not keep each other off the CPU; otherwise spin 200 us
        spin = 30_000 if rt_info.get("sched_fifo") else 200_000
        # phase: agents sharing a machine wake at staggered instants instead of all at once (tick k is
        # still t = k dt for the law and the delays; only the wall-clock instant of the read moves)
        ticker = Ticker(self.dt_ns, self.start_local_ns + self.phase_ns, first_tick=first_tick, spin_ns=spin)
        loop = self.loop
        if tune_in is not None:
            loop.tune = tune_in.queue
        running = loop.start()
        if self.servo_driven:  # the stop event's servo periods: those of the run itself
            self.device.servo_periods(reset=True)
        self._log_event(first_tick * dt, "start", {"first_tick": first_tick, "epoch": self.epoch,
                                                   "clock_offset_ns": self.offset_used_ns,
                                                   "clock_uncertainty_ns": self.clock.uncertainty_ns,
                                                   "realtime": rt_info, "loop": "compiled"})
        if not running:  # the device faulted before the first tick (at the start barrier): its read says why
            self.last_t = first_tick * dt
            self._device_fault(self.last_t, self._read(np.zeros(self.m)) or devices.DEV_NOT_STARTED)
            return 1
        st, dl = loop.state, loop.deadlines
        st[L.TICK] = first_tick - 1
        tune_fd = tune_in.sock.fileno() if tune_in is not None else -1
        while not self.stop.reason:
            dl[L.DL_PING] = self._next_ping if self.id != self.ref_id else L.NEVER
            dl[L.DL_REPORT] = self._next_reject_report
            dl[L.DL_STATUS] = status_next if self.status_stream is not None else L.NEVER
            dl[L.DL_TUNE_REPORT] = tune_in.next_report if tune_in is not None else L.NEVER
            self.log.end_tick()  # the events Python logged go first: the loop's frames start at the buffer's head
            ev = loop.run(ticker, FAST_MAX_TICKS, tune_fd)
            counts = loop.take_counts()
            c.ticks += counts["ticks"]
            c.skipped_ticks += counts["skipped"]
            c.overruns += counts["overruns"]
            c.drain_deferred += counts["deferred"]
            self.log.loop_sent(counts["sent"])
            if counts["ticks"]:
                self.last_t = int(st[L.LAST_T_NS]) / NS if self.device_clock else int(st[L.LAST_TICK]) * dt
            t = self.last_t if self.last_t is not None else first_tick * dt
            now_local = int(st[L.LAST_NOW])
            self.fast_drain.settle(c, self.ep)
            c.late = core.late_count()
            if st[L.DRAIN_LEFT] != DONE:  # the datagram the compiled drain stopped at, and the rest
                self._drain(int(st[L.NOW]) - self.start_local_ns, int(st[L.DRAIN_LEFT]))
                st[L.DRAIN_LEFT] = DONE
            if st[L.ALIVE_FLAG]:
                self._peer_events(t, links, core.alive, alive_before)
                st[L.ALIVE_FLAG] = 0
            if tune_in is not None:
                tune_in.settle()
            if ev == L.EV_LOG_PARTIAL:  # the frame is in the writer's buffer, its pipe write cut short
                self.log.loop_finish(int(st[L.LOG_BYTES]), int(st[L.LOG_MESSAGES]), int(st[L.LOG_WRITTEN]))
            if ev in (L.EV_BETWEEN, L.EV_LOG_PARTIAL, L.EV_END, L.EV_WAIT):
                if self.servo_driven:
                    self._device_events(t)
                self._housekeeping(t, now_local)
                if tune_in is not None:
                    tune_in.poll(int(round(t / dt)), t, now_local)
                if self.status_stream is not None and now_local >= status_next:
                    status_next = now_local + STATUS_PERIOD_NS
                    self._status(t, core.alive, core.peer_e, core.delta)
            if ev == L.EV_END:
                break
            if ev == L.EV_WAIT:  # the device clock's wait timed out: the device's own wait goes on, then decides
                status = self._wait_on(self.device)
                if status:
                    if not self.stop.reason:
                        self._device_fault(t, status)
                    break
            elif ev == L.EV_READ_FAULT and self.device_clock:  # the frame's read: its tick had not begun
                self._device_fault(t, self.device.loop_fault(int(st[L.FAULT_CODE])))
                break
            elif ev in (L.EV_READ_FAULT, L.EV_WRITE_FAULT):
                self._device_fault(self._tick_t(st), self.device.loop_fault(int(st[L.FAULT_CODE])))
                break
            elif ev == L.EV_NONFINITE_READING:
                self._device_fault(self._tick_t(st), devices.DEV_NONFINITE_STATE)
                break
            elif ev == L.EV_NONFINITE_COMMAND:
                self.faulted = "non-finite command"
                self._log_event(self._tick_t(st), "fault", {"source": "law", "command": core.out.tolist()})
                break
            elif ev == L.EV_WATCHDOG:
                self.faulted = "watchdog: repeated overruns"
                self._log_event(t, "watchdog", {"overruns_last_second": int(st[L.WATCHDOG_KEPT])})
                break
        loop.save_profile()
        if self.status_stream is not None:
            self.status_stream.write("\n")
        return 1 if self.faulted else 0

    def _tick_t(self, st) -> float:
        """The ``t`` of the tick the compiled loop stopped in (the run's last, for the stop event)."""
        self.last_t = int(st[L.T_NS]) / NS if self.device_clock else int(st[L.TICK]) * self.scen.dt
        return self.last_t

    @staticmethod
    def _wait_on(dev) -> int:
        """The device clock's wait after the compiled one timed out: the device's own, from its second wait."""
        try:
            return dev.wait_frame(resumed=True)
        except TypeError:  # a device whose wait has no second stage
            return dev.wait_frame()

    def _tune_inbox(self, t: float, last_tick: int) -> TuneInbox | None:
        """The loop's tuning socket (``runtime.tuning``) if the config lists ``live.tunable`` and a live
        aggregator serves this agent; without one the run goes on untunable, and says so in the log."""
        if not (self.live and self.scen.tunable):
            return None
        try:
            return TuneInbox(self.live, self.id, self.scen, ParamWriter(self.ctl, self.scen, self.id), self._log_event,
                             arena=self.core.f, t0_local_ns=self.start_local_ns, dt_ns=self.dt_ns, last_tick=last_tick)
        except OSError as exc:
            self._log_event(t, "info", {"text": f"live tuning unavailable: {exc.strerror or exc}"})
            return None

    def _peer_events(self, t: float, links, alive, before: list) -> None:
        """The in-links whose liveness the tick's core found changed: their up/down events."""
        for s, link in enumerate(links):
            ok = bool(alive[s])
            if ok != before[s]:
                before[s] = ok
                self._log_event(t, "peer_up" if ok else "peer_down", {"peer": link.sender})

    def _housekeeping(self, t: float, now_local: int) -> None:
        """Clock pings to the reference agent, and the rate-limited reports of rejects and links."""
        if self.id != self.ref_id and now_local >= self._next_ping:
            self._next_ping = now_local + PING_PERIOD_RUNNING_NS
            self._ping(self.ref_id)
        if now_local >= self._next_reject_report:
            self._next_reject_report = now_local + REJECT_EVENT_PERIOD_NS
            rejects = self.codec.take_rejects()
            if rejects:
                self._log_event(t, "rejected", {"counts": rejects})
            self._link_report(t)

    def _state_message(self, t, e, ef, rf, out, cmd, x_out) -> dict:
        """``/agent/<id>/state`` with the fields the law logs (``LawSpec.state_fields``).

        A Cartesian device gives no joint angles: q and tau then hold the position and the force sent.
        """
        spec, ctl = self.spec, self.ctl
        state = {"t": t, "q": self.q_buf, "e": e, "ef": ef, "tau": out}
        if spec.has_rf:
            state["rf"] = rf
        if spec.task_space:
            state["x"] = x_out
            state["force"] = cmd if spec.commands_force else ctl.force  # else (chapter 5) the bracket through J'
        if "theta_hat" in spec.estimates:
            state["theta_hat"] = ctl.theta_hat
        if "b_hat" in spec.estimates:
            state["b_hat"] = ctl.b_hat
        return state

    def _device_events(self, t: float) -> None:
        """Log what the device's servo callback reported (stale commands, warm motors, errors)."""
        for ev in self.device.poll_events():
            name = ev.pop("kind")
            kind = DEVICE_EVENT_KINDS.get(name)
            if kind is None:  # the start of a stale episode is logged at its end, with its duration
                continue
            t_ns = ev.pop("t_ns")
            # at the latest at the tick that reports it (the servo may be a frame ahead of the loop)
            t_ev = min((t_ns - self.start_local_ns) / NS, t) if self.start_local_ns is not None else t
            if name.endswith("_begin"):
                ev["state"] = "begin"
            elif name.endswith("_end"):
                ev["state"] = "end"
            self._log_event(max(t_ev, 0.0), kind, ev)

    def _device_fault(self, t: float, status: int) -> None:
        if self.servo_driven:  # what led to it comes first in the log
            self._device_events(t)
        name = self.device.last_error or devices.error_name(status)
        self.faulted = f"device error {name}"
        self._log_event(t, "fault", {"source": "device", "code": status, "error": name})

    def _link_report(self, t: float) -> None:
        """Once a second: what the network did to each in-link since the last report (lost ticks are
        bridged by the delay buffer, duplicates ignored, out-of-order samples put in their slot).
        ``lost_total`` is the current number of missing sequence numbers: a datagram that arrives
        late fills its gap, so it can go down."""
        for j, ib in self.inbox.items():
            now = (ib.duplicates, ib.out_of_order, ib.too_old, ib.restarts)
            before, lost_before = self.link_counts.get(j, ((0, 0, 0, 0), 0))
            if now != before or ib.lost != lost_before:
                d = [a - b for a, b in zip(now, before)]
                self._log_event(t, "link", {"peer": j, "lost_total": ib.lost, "duplicates": d[0],
                                            "out_of_order": d[1], "too_old": d[2], "restarts": d[3],
                                            "received": ib.received})
                self.link_counts[j] = (now, ib.lost)

    def _settle_sends(self) -> None:
        """The core's counts of the samples it sent (and failed to send) into the counters and the endpoint's
        (no errno names: the compiled sendto gives none)."""
        st = getattr(getattr(self, "core", None), "send_stats", None)
        if st is None or not (st[0] or st[1]):
            return
        sent, failed = int(st[0]), int(st[1])
        st[0] = st[1] = 0
        self.counters.sent += sent
        self.counters.send_failed += failed
        if self.ep is not None:
            self.ep.sent += sent
            self.ep.send_failed += failed

    def _status(self, t: float, alive, peer_e, delta) -> None:
        self._settle_sends()
        lost = sum(ib.lost for ib in self.inbox.values())
        unit, scale = ("mm", 1e3) if self.scen.task_space else ("deg", 180 / math.pi)
        used = [s for s in range(len(alive)) if delta[s]]
        sync_err = max((float(np.abs(self.ctl.e - peer_e[s]).max()) * scale for s in used), default=0.0)
        self.status_stream.write(
            f"\ragent {self.id}  t {t:7.2f} s  max|e| {float(np.abs(self.ctl.e).max()) * scale:7.3f} {unit}  "
            f"sync err {sync_err:7.3f} {unit}  peers {int(sum(alive))}/{len(alive)}  late {self.counters.late}  "
            f"lost {lost}  rejected {self.counters.rejected}  deferred {self.counters.drain_deferred}  "
            f"kernel-dropped {self.ep.kernel_dropped}  overruns {self.counters.overruns}  ")
        self.status_stream.flush()


def run_agent(scen: Scenario, agent_id: int, out_path: str, *, realtime: bool = True,
              duration: float | None = None, cpu: int | None = None, phase_ns: int = 0,
              live: str | None = None) -> int:
    status = sys.stderr if sys.stderr.isatty() else None
    agent = Agent(scen, agent_id, out_path, realtime=realtime, status_stream=status, cpu=cpu, phase_ns=phase_ns,
                  live=live)
    code = agent.run(duration)
    if agent.faulted:
        print(f"elsync agent {agent_id}: stopped: {agent.faulted}", file=sys.stderr)
    return code
