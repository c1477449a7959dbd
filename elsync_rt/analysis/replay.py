"""``elsync replay``: what a log (or the logs of one run) says, CSV export, recovery, bit-exact re-run."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from . import livesummary
from ..log.reader import read_log, recover


def files_table(paths: list[str]) -> str:
    rows = [f"{'file':<44} {'kind':<10} {'agents':<10} {'ticks':>7} {'duration s':>10} {'overruns':>8}  note"]
    for p in paths:
        log = read_log(p)
        src = log.config.get("_source", {}) if isinstance(log.config.get("_source"), dict) else {}
        ids = log.state_agent_ids()
        ticks = sum(len(log.topics[f"/agent/{a}/state"].log_time_ns) for a in ids)
        dt = float(log.config.get("dt", 0.001))
        last = max((log.topics[f"/agent/{a}/state"].log_time_ns[-1] for a in ids
                    if len(log.topics[f"/agent/{a}/state"].log_time_ns)), default=0)
        overruns = sum(int(np.sum([m["overrun"] for m in log.topics[f"/agent/{a}/timing"].messages]))
                       for a in ids if f"/agent/{a}/timing" in log.topics)
        note = log.recovery_report() if log.truncated else ""
        rows.append(f"{str(p)[-44:]:<44} {src.get('kind', '?'):<10} {','.join(map(str, ids)):<10} {ticks:>7} "
                    f"{last / 1e9 + dt:>10.3f} {overruns:>8}  {note}")
    return "\n".join(rows)


def delay_table(logs: list[livesummary.AgentLog]) -> str:
    rows = [f"{'link':>7}  {'requested mean':>14}  {'min':>7}  {'max':>7}  {'realized mean':>13}  "
            f"{'|real-req| p99':>14}  {'late':>6}  {'in sync':>7}",
            f"{'':>7}  {'ms':>14}  {'ms':>7}  {'ms':>7}  {'ms':>13}  {'ms':>14}  {'samples':>6}  {'%':>7}"]
    for lg in logs:
        for j, p in sorted(lg.peers.items()):
            req, real = p["delay_requested"] * 1e3, p["delay_realized"] * 1e3
            settled = livesummary.settled_samples(p) & np.isfinite(real)
            dev = np.abs(real - req)[settled]
            rows.append(f"{f'{j}->{lg.id}':>7}  {req.mean():>14.3f}  {req.min():>7.2f}  {req.max():>7.2f}  "
                        f"{np.nanmean(real[settled]) if settled.any() else float('nan'):>13.3f}  "
                        f"{np.percentile(dev, 99) if len(dev) else float('nan'):>14.6f}  {int(p['late'].sum()):>6}  "
                        f"{100 * p['in_sync'].mean():>7.1f}")
    return "\n".join(rows)


def describe(paths: list[str]) -> str:
    logs = []
    for p in paths:
        logs.extend(livesummary.load_agent_logs(p))
    logs.sort(key=lambda lg: lg.id)
    cfg = logs[0].config
    parts = [f"{cfg.get('name', '?')}: law {cfg.get('law')}, model {cfg.get('model')}, "
             f"sync {'on' if cfg.get('sync', True) else 'off'}", files_table(paths), "",
             "tracking and synchronization", livesummary.tracking_table(logs), "",
             "links (requested vs realized delay)", delay_table(logs)]
    if any(lg.timing for lg in logs):
        parts += [""] + livesummary.timing_and_network(logs)
    tuned = tuning_table(logs)
    if tuned:
        parts += ["", "gains tuned live (param_set events)", tuned]
    return "\n".join(parts)


def tuning_table(logs: list[livesummary.AgentLog]) -> str:
    """One row per applied change (``param_set``) and a count of refusals (``param_refused``), per agent."""
    rows = []
    for lg in logs:
        refused = 0
        for ev in lg.events:
            kind, d = ev.get("kind"), ev.get("detail") or {}
            if kind == "param_set":
                skipped = "" if d.get("tick") == d.get("planned_tick") else f" (planned tick {d.get('planned_tick')})"
                rows.append(f"agent {lg.id}  tick {d.get('tick'):>7}  t {ev.get('t', 0.0):8.3f} s  {d.get('key')}: "
                            f"{d.get('old')} -> {d.get('value')}  from {d.get('source')}{skipped}")
            elif kind == "param_refused":
                refused += sum(d["counts"].values()) if isinstance(d.get("counts"), dict) else 1
        if refused:
            rows.append(f"agent {lg.id}  refused or malformed requests: {refused}")
    return "\n".join(rows)


def _flatten(msg: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in msg.items():
        if isinstance(v, list) and all(isinstance(x, (int, float)) or x is None for x in v):
            for i, x in enumerate(v):
                out[f"{prefix}{k}[{i}]"] = x
        elif isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, list):
            out[f"{prefix}{k}"] = repr(v)
        else:
            out[f"{prefix}{k}"] = v
    return out


def export_csv(paths: list[str], out_dir: Path) -> list[Path]:
    """One CSV per topic per file: ``log_time_ns`` then the message's fields, arrays as ``name[i]``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for p in paths:
        log = read_log(p)
        stem = Path(p).stem
        for topic, data in log.topics.items():
            if topic == "/config" or not len(data.log_time_ns):
                continue
            rows = [_flatten(m) for m in data.messages]
            cols = []
            for r in rows:
                for k in r:
                    if k not in cols:
                        cols.append(k)
            path = out_dir / f"{stem}{topic.replace('/', '_')}.csv"
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["log_time_ns"] + cols)
                for t, r in zip(data.log_time_ns, rows):
                    w.writerow([int(t)] + [r.get(c, "") for c in cols])
            written.append(path)
    return written


def recover_copy(path: str, out: str) -> str:
    data = recover(path, out)
    return data.recovery_report() if data.truncated else "the log was complete; copied"
