"""From logs to a fit: read the joint angles and applied torques of one agent per log, check that they fit the
model, estimate, and print the table (``elsync identify``)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import models
from .design import model_bounds
from .estimate import DEFAULT_CUTOFF_HZ, DEFAULT_MAX_COND, Segment, identify

__all__ = ["InputError", "Loaded", "load", "run", "table"]

#: how much later than its sample a logged torque acts (s): a simulated device applies a command at once and
#: holds it for the tick (half a tick on average); a Touch's servo sends it at the next frame (1.5 frames)
TORQUE_DELAY_S = {"sim": 0.5e-3, "touch": 1.5e-3}


#: the events during which the torque that acted was not the logged one: their samples are left out
DEVICE_EVENT_KINDS = ("command_stale", "warm_motors", "force_error", "device_fault", "device_error")


class InputError(ValueError):
    """A log or model ``elsync identify`` cannot use (one line, exit 2)."""


@dataclass
class Loaded:
    model: str
    segments: list
    theta_nominal: np.ndarray
    tau_max: np.ndarray
    logs: list            # [{path, agent, samples, duration, kind}]
    warnings: list
    cutoff_hz: float


def _device_type(cfg: dict, agent_id: int) -> str:
    for a in cfg.get("agents") or []:
        if isinstance(a, dict) and a.get("id") == agent_id and isinstance(a.get("device"), dict):
            return str(a["device"].get("type", "sim"))
    dev = cfg.get("device")
    return str(dev.get("type", "sim")) if isinstance(dev, dict) else "sim"


def _device_windows(events) -> list:
    """The (t_begin, t_end) windows of the device events (t_end None: to the end of the log). An episode's
    begin event is superseded by its end event (which carries the whole window)."""
    closed, open_ = [], []
    for ev in events:
        det = ev.get("detail") if isinstance(ev, dict) else None
        if ev.get("kind") not in DEVICE_EVENT_KINDS or not isinstance(det, dict) or det.get("t_begin") is None:
            continue
        b = float(det["t_begin"])
        if det.get("t_end") is None:
            open_.append((ev["kind"], b))
        else:
            closed.append((ev["kind"], b, float(det["t_end"])))
    out = [(b, e) for _, b, e in closed]
    for kind, b in open_:
        if not any(k == kind and b0 - 0.05 <= b <= e0 + 0.05 for k, b0, e0 in closed):
            out.append((b, None))
    return out


def load(paths, model: str | None = None, agent_id: int | None = None) -> Loaded:
    """The segments of ``paths`` (one agent each), the model they are of, and the scaling (nominal parameters,
    torque limits) the condition number uses. Raises :class:`InputError`."""
    from ..log.reader import LogReadError, read_log

    if model is not None and model not in models.MODELS:
        raise InputError(f"--model {model}: unknown model (known: {', '.join(models.MODELS)})")
    segments, logs, warnings = [], [], []
    theta_nominal = tau_max = None
    cutoff = None
    loaded_model = None
    for path in paths:
        try:
            log = read_log(path)
        except (LogReadError, OSError) as exc:
            raise InputError(f"{path}: cannot read the log ({exc})") from None
        ids = log.state_agent_ids()
        if not ids:
            raise InputError(f"{path}: no /agent/<id>/state topic, so no joint angles or torques")
        if agent_id is None and len(ids) > 1:
            raise InputError(f"{path}: the log holds several agents ({', '.join(map(str, ids))}): give --id")
        aid = agent_id if agent_id is not None else ids[0]
        if aid not in ids:
            raise InputError(f"{path}: no agent {aid} in the log (agents: {', '.join(map(str, ids))})")
        topic = log[f"/agent/{aid}/state"]
        t, q = topic.field("q")
        t2, tau = topic.field("tau")
        _, ts = topic.field("t")
        if q.size == 0 or tau.size == 0:
            missing = " and no ".join(k for k, v in (("joint angles q", q), ("torque tau", tau)) if v.size == 0)
            raise InputError(f"{path}: agent {aid}'s state has no {missing} (identification needs both: "
                             "elsync excite logs them)")
        if q.shape != tau.shape or t.shape != t2.shape or q.ndim != 2:
            raise InputError(f"{path}: q {q.shape} and tau {tau.shape} do not pair up sample by sample")
        if ts.shape == t.shape and ts.size == t.size:
            t = ts
        cfg = log.config or {}
        logged_model = cfg.get("model")
        use = model or logged_model
        if use is None:
            raise InputError(f"{path}: the log names no model (no /config): give --model")
        if model is not None and logged_model is not None and model != logged_model:
            raise InputError(f"--model {model} does not match {path}, a log of model {logged_model}")
        n = models.MODELS[use].n_dof
        if q.shape[1] != n:
            raise InputError(f"model {use} ({n} joints) does not match {path} ({q.shape[1]} joint angles "
                             "per sample)")
        if loaded_model is not None and use != loaded_model:
            raise InputError(f"{path} is a log of model {use}, the first log of {loaded_model}")
        loaded_model = use
        exc_info = cfg.get("_excitation") if isinstance(cfg.get("_excitation"), dict) else None
        kind = (cfg.get("_source") or {}).get("kind", "unknown") if isinstance(cfg.get("_source"), dict) else "unknown"
        if exc_info is not None:
            delay = float(exc_info.get("torque_delay", TORQUE_DELAY_S["sim"]))
            if theta_nominal is None and exc_info.get("theta_nominal") is not None:
                theta_nominal = np.asarray(exc_info["theta_nominal"], float)
            if tau_max is None and exc_info.get("torque_limit") is not None:
                tau_max = np.asarray(exc_info["torque_limit"], float)
            harm = exc_info.get("trajectory", {})
            if harm and cutoff is None:
                f_max = len(harm["a"][0]) / float(harm["period"])
                cutoff = min(max(DEFAULT_CUTOFF_HZ, 10.0 * f_max), 40.0)
        else:
            dev_type = _device_type(cfg, aid)
            delay = TORQUE_DELAY_S.get(dev_type, TORQUE_DELAY_S["sim"])
            warnings.append(f"{path}: not an excitation log: its tau is the law's command before the device's "
                            "clamps, so it is the applied torque only if no clamp acted")
        ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(tau), axis=1)
        if ok.sum() < 100:
            raise InputError(f"{path}: only {int(ok.sum())} finite samples of agent {aid}")
        t, q, tau = t[ok], q[ok], tau[ok]
        order = np.argsort(t, kind="stable")
        t, q, tau = t[order], q[order], tau[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        exclude = _device_windows(log.messages(f"/agent/{aid}/events"))
        segments.append(Segment(t[keep], q[keep], tau[keep], source=str(path), tau_delay=delay,
                                exclude=tuple(exclude)))
        logs.append({"path": str(path), "agent": int(aid), "kind": kind, "samples": int(keep.sum()),
                     "duration": float(t[-1] - t[0]), "device_events_left_out": len(exclude)})
    info = models.MODELS[loaded_model]
    th = theta_nominal if theta_nominal is not None and theta_nominal.size == info.n_params \
        else np.asarray(info.default_params, float)
    tm = tau_max if tau_max is not None and tau_max.size == info.n_dof else model_bounds(loaded_model).tau_max
    return Loaded(loaded_model, segments, th, tm, logs, warnings, cutoff or DEFAULT_CUTOFF_HZ)


def run(paths, *, model: str | None = None, agent_id: int | None = None, holdout: float = 0.0,
        max_cond: float = DEFAULT_MAX_COND, cutoff_hz: float | None = None):
    """Load and fit: ``(Loaded, Fit)``; :class:`InputError` or :class:`estimate.PoorExcitation` on bad input."""
    ld = load(paths, model, agent_id)
    bounds = model_bounds(ld.model, tau_max=ld.tau_max)
    try:
        fit = identify(ld.model, ld.segments, theta_nominal=ld.theta_nominal, bounds=bounds, holdout=holdout,
                       cutoff_hz=cutoff_hz or ld.cutoff_hz, max_cond=max_cond)
    except ValueError as exc:
        from .estimate import PoorExcitation

        if isinstance(exc, PoorExcitation):
            raise
        raise InputError(str(exc)) from None
    fit.notes["torque_delay"] = [s.tau_delay for s in ld.segments]
    return ld, fit


def table(ld: Loaded, fit, prior=None) -> str:
    """The parameter table and the fit's figures, for the terminal."""
    info = models.MODELS[fit.model]
    prior = ld.theta_nominal if prior is None else np.asarray(prior, float)
    lines = [f"model {fit.model}: {fit.samples} samples from {len(ld.logs)} log(s), condition number "
             f"{fit.cond:.3g}, derivatives: zero-phase Butterworth at {fit.cutoff_hz:g} Hz",
             f"{'param':<7}{'estimate':>13}{'std err':>11}{'(%)':>7}{'nominal':>13}{'change':>9}"]
    for k, name in enumerate(info.param_names):
        v, s, p = fit.theta[k], fit.stderr[k], prior[k]
        rel = 100 * s / abs(v) if v else math.inf
        ch = f"{100 * (v / p - 1):+8.1f}%" if p else "      -"
        lines.append(f"{name:<7}{v:13.5g}{s:11.2g}{rel:7.1f}{p:13.5g}{ch}")
    lines.append("torque error (rms N m, relative) per joint: " + ", ".join(
        f"{r:.3g} ({100 * e:.1f} %)" for r, e in zip(fit.rms, fit.rel_error)) + f"; all {100 * fit.rel_error_all:.2f} %")
    if fit.holdout_rel_error is not None:
        lines.append(f"held out ({fit.holdout_samples} samples): " + ", ".join(
            f"{r:.3g} ({100 * e:.1f} %)" for r, e in zip(fit.holdout_rms, fit.holdout_rel_error))
            + f"; all {100 * fit.holdout_rel_error_all:.2f} %")
    lines.append(f"M(q) positive definite over the joint ranges: {'yes' if fit.mass_pd else 'NO'} (smallest "
                 f"eigenvalue {fit.min_eig:.3g} kg m^2)" + ("; a constrained fit: the least-squares estimate's "
                                                           f"was {fit.unconstrained_min_eig:.3g}" if fit.constrained else ""))
    return "\n".join(lines)
