"""Drive one device along an excitation trajectory and log it (the edge: devices, clocks, files).

The desired motion (:class:`Plan`) starts at the device's current posture ``q_s``, blends into the
designed Fourier trajectory over ``ramp`` seconds, follows it for ``periods`` periods and blends back
to ``q_s``: with a quintic ``s(t)`` (0 to 1, zero slope and curvature at both ends)

    q_des = q_s + s(t) (q_F(t) - q_s)

which stays inside the joint ranges (they bound linear coordinates of q, and both ends are inside).

The position loop needs no velocity measurement, like the project's laws: a PD on the position error
``e = q_des - q`` whose D acts on a lead filter of e (a first-order "dirty derivative" ``e_f = w s / (s +
w) e``, discretized exactly at the tick), plus the nominal model's torque along the desired motion
(feed-forward, from the analytic q_des', q_des''):

    tau = Y(q_des, q_des', q_des'') theta_nominal + K_p e + K_d e_f

at full strength from the first tick (a Touch at rest is held against gravity at once) and faded out over
the last ``fade`` seconds, where the arm is let go (no stop checks there). Tracking need not be perfect:
identification uses the measured q and the applied torque.

Stops (zero output, one line, the log kept): a device error; a bounded coordinate closer than
``stop_margin`` to its stop; ``|e|`` above ``max_error``; a speed (the lead filter of q) above
``speed_factor`` times the design's limit; the torque at its limit for ``saturation_s`` in a row; SIGINT.

Log (MCAP, the runtime's topics, readable by ``elsync replay`` / ``plot`` / ``identify``): ``/config``
(the scenario, with ``_source.kind = "excite"`` and the design under ``_excitation``), per tick
``/agent/<id>/state`` with ``t, q, e, ef`` and ``tau`` *as applied* (after the device's clamps and, on a
Touch, its sustained-force limiter: the device's stored command), plus ``tau_cmd`` (the loop's torque
before them) and ``q_des``; ``/agent/<id>/events``: ``start`` (the design: coefficients, condition
number, predicted peak torques), ``info`` and ``stop`` (why).
"""
from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field

import numpy as np
from devices.base import SimulatedPlant

from .. import models
from .design import Design

__all__ = ["Plan", "Gains", "default_gains", "Result", "run", "TickerClock", "FrameClock", "FakeClock",
           "ExciteStop"]


def _quintic(x):
    """s, s', s'' of the quintic smoothstep at x in [0, 1] (clipped)."""
    x = min(max(x, 0.0), 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - x) * (1 - 2 * x))


@dataclass(frozen=True)
class Plan:
    design: Design
    q_start: np.ndarray
    periods: int
    ramp: float = 3.0

    @property
    def excitation_time(self) -> float:
        return self.periods * self.design.traj.period

    @property
    def duration(self) -> float:
        return self.excitation_time + 2.0 * self.ramp

    def desired(self, t: float):
        """q_des, q_des', q_des'' at plan time t (s)."""
        q, qd, qdd = self.design.traj.eval(t - self.ramp)
        T, Tr = self.duration, self.ramp
        if t < Tr:
            s, s1, s2 = _quintic(t / Tr)
            s1, s2 = s1 / Tr, s2 / (Tr * Tr)
        elif t > T - Tr:
            s, s1, s2 = _quintic((T - t) / Tr)
            s1, s2 = -s1 / Tr, s2 / (Tr * Tr)
        else:
            return q, qd, qdd
        d = q - self.q_start
        return self.q_start + s * d, s1 * d + s * qd, s2 * d + 2 * s1 * qd + s * qdd


@dataclass(frozen=True)
class Gains:
    kp: np.ndarray        # N m / rad
    kd: np.ndarray        # N m s / rad, on the lead filter of e
    w: float = 2 * math.pi * 20.0   # lead filter's corner (rad/s)


def default_gains(model: str) -> Gains:
    """Modest gains: a Touch's are a small share of its 0.2-0.35 N m limits for errors of a few degrees."""
    n = models.MODELS[model].n_dof
    if model in ("touch2", "touch3"):
        kp = np.array([0.6, 1.0, 0.6])[:n]
        kd = np.array([0.012, 0.02, 0.012])[:n]
    else:
        kp = np.full(n, 200.0)
        kd = np.full(n, 20.0)
    return Gains(kp, kd)


class ExciteStop(Exception):
    """A safety stop: ``reason`` is the one line printed."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


class TickerClock:
    """A 1 kHz (``dt``) loop on the runtime's Ticker; plan time is the wake-up time."""

    def __init__(self, dt: float = 1e-3):
        from ..runtime.rt import Ticker

        Ticker.prepare()  # the compiled wait loaded before the first tick's deadline is set
        self.dt = dt
        self._make = Ticker
        self.ticker = None

    def wait(self) -> float:
        """The tick's actual wake-up time since the first deadline (s): the device is read right after it, and
        a late tick's sample is that much later. The first call starts the ticks."""
        if self.ticker is None:
            self.ticker = self._make(int(round(self.dt * 1e9)), time.monotonic_ns())
        self.ticker.wait()
        return (self.ticker.last_wake_ns - self.ticker.start_ns) / 1e9


class FrameClock:
    """The device's own servo frames (a Touch: ``wait_frame``); plan time from the frames' time stamps."""

    def __init__(self, device):
        self.device = device
        self.t0 = None

    def wait(self) -> float:
        code = self.device.wait_frame()
        if code:
            raise ExciteStop(f"device: no servo frame ({_err(code)})")
        return math.nan   # the frame's time is known after read(): see run()

    def frame_time(self) -> float:
        ns = self.device.frame_t_ns
        if self.t0 is None:
            self.t0 = ns
        return (ns - self.t0) / 1e9


class FakeClock:
    """Simulated time for a simulated device (tests, offline runs): every wait advances ``dt``; ``now`` is
    the SimDevice's clock."""

    def __init__(self, dt: float = 1e-3):
        self.dt = dt
        self.k = -1

    def now(self) -> float:
        return max(self.k, 0) * self.dt

    def wait(self) -> float:
        self.k += 1
        return self.k * self.dt


def _err(code: int) -> str:
    from devices.base import error_name

    return f"{error_name(code)}, code {code}"


@dataclass
class Result:
    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray          # applied
    tau_cmd: np.ndarray
    q_des: np.ndarray
    stopped: str | None      # the safety stop's reason, None if the plan ran to its end
    ticks: int
    max_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clamped_ticks: int = 0


def warm_up(model: str, theta, d: Design) -> None:
    """Compile (or load) the loop's kernels before a device runs."""
    n = d.traj.n
    models.inverse_dynamics(models.KIND[model], np.zeros(n), np.zeros(n), np.zeros(n), np.asarray(theta, float))
    d.bounds.margins(np.zeros(n))


def run(device, plan: Plan, clock, *, gains: Gains | None = None, theta_nominal=None, log=None,
        agent_id: int = 1, fade: float = 0.5, stop_margin: float = 0.05, max_error: float = 0.5,
        speed_factor: float = 1.6, saturation_s: float = 0.2, keep: bool = True, started: bool = False,
        progress=None) -> Result:
    """Run ``plan`` on ``device`` (started here unless ``started``, always stopped at the end) with ticks from
    ``clock``; log to ``log`` (an :class:`ExciteLog`) if given. Returns what was measured (``keep``)."""
    d = plan.design
    model, n = d.model, d.traj.n
    kind = models.KIND[model]
    g = gains or default_gains(model)
    th = np.asarray(d.theta_nominal if theta_nominal is None else theta_nominal, float)
    bd = d.bounds
    tau_lim = np.minimum(bd.tau_max, np.asarray(getattr(device, "limits", bd.tau_max), float)[:n])
    n_dev = int(getattr(device, "n", n))
    q_buf = np.zeros(n_dev)
    cmd = np.zeros(n_dev)
    ticks_total = int(math.ceil(plan.duration / 1e-3)) + 10
    rows = ticks_total if keep else 1
    T = np.zeros(rows)
    Q = np.zeros((rows, n))
    TAU = np.zeros((rows, n))
    TAUC = np.zeros((rows, n))
    QD = np.zeros((rows, n))
    frame_clock = isinstance(clock, FrameClock)
    stopped = None
    k = 0
    sat = 0
    clamped = 0
    max_e = np.zeros(n)
    x_e = None                 # lead filter states (of e and of q)
    x_q = None
    t_prev = None
    interrupted = []
    servo_events = frame_clock and hasattr(device, "events_pending")
    events_seen = []
    warm_up(model, th, d)
    # the ramps may be faster than the trajectory: |s'| <= 1.875 / ramp times the distance to cover
    q_tr, qd_tr, _ = d.traj.eval(np.linspace(0.0, d.traj.period, 400))
    planned = np.abs(qd_tr).max(axis=0) + 1.875 / plan.ramp * np.abs(q_tr - plan.q_start).max(axis=0)
    speed_max = speed_factor * np.maximum(bd.qd_max, planned)
    old = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):  # noqa: ARG001
        interrupted.append(signum)

    try:  # installed last before the block whose end puts the caller's handler back
        signal.signal(signal.SIGINT, on_sigint)
    except ValueError:       # not the main thread
        old = None
    try:
        if not started:
            device.start()
        if log is not None:
            log.event(0.0, "start", {"excitation": d.summary(), "q_start": plan.q_start.tolist(),
                                     "periods": plan.periods, "ramp": plan.ramp, "duration": plan.duration,
                                     "gains": {"kp": g.kp.tolist(), "kd": g.kd.tolist(), "lead_w": g.w}})
        if isinstance(device, SimulatedPlant):   # at rest at the plan's start, from the first tick
            device.set_state(plan.q_start)
        while True:
            t = clock.wait()
            code = device.read(q_buf)
            if code:
                raise ExciteStop(f"device: read failed ({_err(code)})")
            if frame_clock:
                t = clock.frame_time()
            if t > plan.duration or interrupted:
                if interrupted:
                    stopped = "interrupted (SIGINT): output zeroed"
                break
            q = q_buf[:n]
            qdes, qdes1, qdes2 = plan.desired(t)
            e = qdes - q
            h = 1e-3 if t_prev is None else max(t - t_prev, 1e-5)
            t_prev = t
            if x_e is None:
                x_e, x_q, e_prev, q_prev = np.zeros(n), np.zeros(n), e.copy(), q.copy()
            # lead filters (dirty derivatives): a first-order low-pass of the finite difference over the
            # real time step, so a late tick (frames missed) does not read as a jump in speed
            a = 1.0 - math.exp(-g.w * h)
            x_e += a * ((e - e_prev) / h - x_e)
            x_q += a * ((q - q_prev) / h - x_q)
            e_prev[:] = e
            q_prev[:] = q
            ef = x_e
            qdot = x_q
            if servo_events and device.events_pending():
                _log_device_events(device, clock, log, events_seen)
            fading = fade > 0 and t > plan.duration - fade   # the output goes to zero: the arm is let go
            margin = bd.margins(q)
            j = int(np.argmin(margin))
            if margin[j] < stop_margin and not fading:
                raise ExciteStop(f"joint range: {bd.range_names[j]} at {bd.coords(q)[j]:.3f} rad, "
                                 f"within {stop_margin:g} rad of its stop")
            if np.any(np.abs(e) > max_error) and not fading:
                j = int(np.argmax(np.abs(e)))
                raise ExciteStop(f"tracking error: joint {j + 1} is {e[j]:+.3f} rad off the trajectory "
                                 f"(more than {max_error:g} rad)")
            if np.any(np.abs(qdot) > speed_max) and not fading:
                j = int(np.argmax(np.abs(qdot) / speed_max))
                raise ExciteStop(f"speed: joint {j + 1} at {qdot[j]:+.2f} rad/s (limit {speed_max[j]:.2f})")
            ff = models.inverse_dynamics(kind, qdes, qdes1, qdes2, th)
            u = ff + g.kp * e + g.kd * ef
            if fading:
                u *= max(0.0, (plan.duration - t) / fade)
            over = np.abs(u) > tau_lim
            if np.any(over):
                clamped += 1
                sat += 1
                if sat * 1e-3 > saturation_s:
                    j = int(np.argmax(np.abs(u) / tau_lim))
                    raise ExciteStop(f"torque limit: joint {j + 1} commanded {u[j]:+.3f} N m "
                                     f"(limit {tau_lim[j]:.3f}) for {saturation_s:g} s")
                u = np.clip(u, -tau_lim, tau_lim)
            else:
                sat = 0
            cmd[:n] = u
            code = device.write(cmd)
            if code:
                raise ExciteStop(f"device: write failed ({_err(code)})")
            applied = np.asarray(device.command, float)[:n]
            if not fading:
                np.maximum(max_e, np.abs(e), out=max_e)
            r = k if keep else 0
            if r < rows:
                T[r], Q[r], TAU[r], TAUC[r], QD[r] = t, q, applied, u, qdes
            if log is not None:
                log.state(t, q, e, ef, applied, u, qdes)
            if progress is not None and k % 1000 == 0:
                progress(t, plan.duration)
            k += 1
    except ExciteStop as exc:
        stopped = exc.reason
    except KeyboardInterrupt:
        stopped = "interrupted: output zeroed"
    finally:
        try:
            cmd[:] = 0.0
            if getattr(device, "running", True):
                device.write(cmd)
        except Exception:  # noqa: BLE001 - stopping anyway
            pass
        device.stop()
        if old is not None:
            signal.signal(signal.SIGINT, old)
    if servo_events:
        try:
            _log_device_events(device, clock, log, events_seen)
        except Exception:  # noqa: BLE001 - after stop the servo's events may be gone
            pass
    m = min(k, rows) if keep else 0
    if log is not None:
        log.event(T[m - 1] if m else 0.0, "stop", {"reason": stopped or "done", "ticks": k,
                                                   "max_error": max_e.tolist(), "clamped_ticks": clamped})
    return Result(T[:m], Q[:m], TAU[:m], TAUC[:m], QD[:m], stopped, k, max_e, clamped)


#: the servo's events during which the torque that acted is not the logged one (the output was zeroed or ramped)
_EVENT_KIND = {"command_stale_begin": "command_stale", "command_stale": "command_stale",
               "warm_motors_begin": "warm_motors", "warm_motors_end": "warm_motors", "force_error": "force_error",
               "device_fault_begin": "device_fault", "device_fault_end": "device_fault", "fault": "device_fault",
               "hd_error": "device_error"}


def _log_device_events(device, clock, log, seen: list) -> None:
    """The Touch servo's events, logged with the plan-time window in which the output was not the command:
    ``detail.t_begin`` / ``t_end`` (an episode's start without its end: ``t_end`` null until the end event);
    ``elsync identify`` leaves those samples out."""
    for ev in device.poll_events():
        t_end = (ev["t_ns"] - clock.t0) / 1e9 if clock.t0 is not None else 0.0
        kind = _EVENT_KIND.get(ev["kind"], "device_error")
        if ev["kind"].endswith("_begin"):
            detail = {**ev, "t_begin": t_end, "t_end": None}
        elif "duration" in ev:
            detail = {**ev, "t_begin": t_end - ev["duration"], "t_end": t_end}
        elif ev["kind"] == "force_error":    # one zeroed frame, then the ramp back (50 ms by default)
            detail = {**ev, "t_begin": t_end, "t_end": t_end + 0.1}
        else:
            detail = {**ev, "t_begin": t_end, "t_end": None}
        seen.append(detail)
        if log is not None:
            log.event(max(t_end, 0.0), kind, detail)


class ExciteLog:
    """The excitation's MCAP log (module docstring)."""

    def __init__(self, path, agent_id: int, config: dict):
        from ..log.encode import encode
        from ..log.schema import CONFIG_TOPIC, events_topic, register_topic, state_topic
        from ..log.writer import McapLogWriter

        self.w = McapLogWriter(path)
        self._encode = encode
        ch_cfg = register_topic(self.w, CONFIG_TOPIC)
        self.ch_state = register_topic(self.w, state_topic(agent_id))
        self.ch_events = register_topic(self.w, events_topic(agent_id))
        self.w.write(ch_cfg, 0, encode(config))

    def state(self, t, q, e, ef, tau, tau_cmd, q_des):
        self.w.write(self.ch_state, int(round(max(t, 0.0) * 1e9)), self._encode(
            {"t": float(t), "q": q.tolist(), "e": e.tolist(), "ef": ef.tolist(), "tau": tau.tolist(),
             "tau_cmd": tau_cmd.tolist(), "q_des": q_des.tolist()}))

    def event(self, t, kind, detail):
        from ..log.schema import event

        self.w.write(self.ch_events, int(round(max(t, 0.0) * 1e9)), self._encode(event(float(t), kind, detail)))

    def close(self):
        self.w.close()


def simulated_device(model: str, theta, q0, *, limits, quantum_rad=None, clock=None, noise=None):
    """A :class:`devices.SimDevice` of ``model`` with parameters ``theta`` (the simulator's Heun), on
    ``clock`` (e.g. a :class:`FakeClock`'s ``now``). ``noise = (sigma_q, sigma_tau, seed)`` adds Gaussian
    noise to every reading (rad, on top of the quantization) and to the torque that acts on the plant
    (N m, the motor's error: the logged, applied command stays the nominal one)."""
    from devices.sim import SimDevice

    from ..sim.engine import plant_heun_into

    kind = models.KIND[model]
    n = models.MODELS[model].n_dof
    th = np.array(theta, dtype=float)
    vecs, mats, fd_vecs = np.zeros((4, n)), np.zeros((2, n, n)), np.zeros((3, n))

    def dynamics(q, qd, tau):
        return models.forward_dynamics(kind, q, qd, tau, th)

    def stepper(q, qd, tau, h, nsub):
        plant_heun_into(kind, q, qd, tau, th, h, nsub, vecs, mats, fd_vecs)

    kw = {} if clock is None else {"clock": clock}
    dev = SimDevice(dynamics, q0, limits=limits, quantum_rad=quantum_rad, stepper=stepper, **kw)
    return dev if noise is None else _NoisyDevice(dev, *noise)


class _NoisyDevice:
    """A device whose readings and acting torque carry Gaussian noise (see :func:`simulated_device`)."""

    def __init__(self, dev, sigma_q: float, sigma_tau: float, seed: int = 0):
        self.dev, self.sq, self.st = dev, float(sigma_q), float(sigma_tau)
        self.rng = np.random.default_rng(seed)
        self.n = dev.n
        self.limits = dev.limits
        self._cmd = np.zeros(dev.n)
        self._noisy = np.zeros(dev.n)

    def start(self):
        self.dev.start()

    def stop(self):
        self.dev.stop()

    @property
    def running(self):
        return True

    def read(self, out):
        code = self.dev.read(out)
        out += self.rng.normal(0.0, self.sq, out.shape) if self.sq > 0 else 0.0
        return code

    def write(self, cmd):
        np.clip(cmd, -self.limits, self.limits, out=self._cmd)
        self._noisy[:] = self._cmd + (self.rng.normal(0.0, self.st, cmd.shape) if self.st > 0 else 0.0)
        return self.dev.write(self._noisy)

    @property
    def command(self):
        return self._cmd.copy()


def run_from_config(config_path: str, agent_id: int, *, duration: float = 60.0, periods: int = 12,
                    out: str | None = None, harmonics: int = 5, ramp: float = 3.0, say=print) -> tuple[int, str, "Result"]:
    """``elsync excite``: design for the agent's model, run its device alone, log. Returns (exit code, log path,
    result); raises ``ValueError`` (a design that fits no limits) and the config's errors."""
    from dataclasses import replace

    from devices.base import ServoDriven

    from .. import config as config_mod
    from ..runtime.devicefactory import build_device
    from .design import design, model_bounds, single_sine
    from .logs import TORQUE_DELAY_S

    scen = config_mod.load(config_path)
    idx = scen.agent_index(agent_id)
    agent = scen.agents[idx]
    model = scen.model
    info = models.MODELS[model]
    raw_agent = scen.raw["agents"][idx] if isinstance(scen.raw.get("agents"), list) else {}
    nominal = (np.asarray(agent.theta_hat0, float) if isinstance(raw_agent, dict) and "params_hat" in raw_agent
               else np.asarray(info.default_params, float))
    lim = np.asarray(agent.device.torque_limit, float)[:info.n_dof]
    default_lim = model_bounds(model).tau_max
    tau_max = np.where(np.isfinite(lim), np.minimum(lim, default_lim) if model in ("touch2", "touch3") else lim,
                       default_lim)
    bounds = model_bounds(model, tau_max=tau_max)
    period = duration / periods
    say(f"elsync excite: designing a {harmonics}-harmonic excitation of {model}, period {period:g} s ...")
    dsg = design(model, nominal, period=period, harmonics=harmonics, bounds=bounds)
    naive = single_sine(dsg)
    say(f"design: condition number {dsg.cond:.3g} (a single sine of the same amplitudes: {naive.cond:.3g}); "
        "predicted peak torque " + ", ".join(f"{p:.3f}/{m:.3f}" for p, m in zip(dsg.peak_tau, tau_max))
        + " N m; peak speed " + ", ".join(f"{v:.2f}" for v in dsg.peak_qd) + " rad/s; offsets "
        + ", ".join(f"{o:.3f}" for o in dsg.traj.offset) + " rad")
    for j in range(dsg.traj.n):
        say(f"  joint {j + 1}: a = [{', '.join(f'{v:+.3f}' for v in dsg.traj.a[j])}], "
            f"b = [{', '.join(f'{v:+.3f}' for v in dsg.traj.b[j])}] rad/s")
    dev_agent = replace(agent, device=replace(agent.device, mode="joint"))
    device = build_device(scen, dev_agent)
    servo = isinstance(device, ServoDriven)
    delay = TORQUE_DELAY_S["touch" if servo else "sim"]
    out = out or f"runs/{scen.name}-agent{agent_id}-excite.mcap"
    from pathlib import Path

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    cfg = dict(scen.raw)
    cfg["_source"] = {"kind": "excite", "file": scen.source, "agent": agent_id}
    cfg["_excitation"] = {**dsg.summary(), "torque_delay": delay, "single_sine_condition_number": naive.cond,
                          "periods": periods, "ramp": ramp}
    cfg["duration"] = duration + 2 * ramp
    warm_up(model, nominal, dsg)   # compile before the device runs: no pause with the arm let go
    # the clock too (the compiled wait loads in ~0.5 s): a device is let go from its start to the first tick
    clock = FrameClock(device) if servo and agent.device.clock == "device" else TickerClock()
    log = ExciteLog(out, agent_id, cfg)
    device.start()
    q_buf = np.zeros(int(getattr(device, "n", info.n_dof)))
    if servo:
        device.wait_frame()
    code = device.read(q_buf)
    if not code and isinstance(device, SimulatedPlant):
        # a simulated plant fell while its first read compiled: hold it at rest at q0 (as the runtime does)
        device.set_state(agent.q0)
        code = device.read(q_buf)
    if code:
        device.stop()
        log.close()
        say(f"elsync excite: device: the first reading failed ({_err(code)})")
        return 1, out, None
    q_start = q_buf[:info.n_dof].copy()
    m = bounds.margins(q_start)
    if m.min() < 0.05:
        j = int(np.argmin(m))
        device.stop()
        log.close()
        say(f"elsync excite: the device's posture is outside the excitation's joint ranges "
            f"({bounds.range_names[j]} at {bounds.coords(q_start)[j]:.3f} rad): move it towards the middle")
        return 2, out, None
    plan = Plan(dsg, q_start, periods, ramp)
    log.event(0.0, "info", {"duration": plan.duration, "q_start": q_start.tolist()})
    say(f"excite: agent {agent_id} on its {type(device).__name__}, {plan.duration:g} s "
        f"({ramp:g} s ramps, {periods} periods); Ctrl-C stops with zero output; log {out}")
    try:
        res = run(device, plan, clock, theta_nominal=nominal, log=log, agent_id=agent_id, started=True)
    finally:
        log.close()
    if res.stopped:
        say(f"elsync excite: stopped with zero output: {res.stopped} (log {out})")
        return 1, out, res
    say(f"excite: done, {res.ticks} ticks, max tracking error "
        + ", ".join(f"{v:.3f}" for v in res.max_error) + f" rad; next: elsync identify {out}")
    return 0, out, res
