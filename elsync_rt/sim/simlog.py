"""Write a simulated run as an MCAP log with the live agents' schema.

Topics: ``/config``, ``/agent/<id>/state`` and ``/agent/<id>/peer/<j>`` every
tick, ``/agent/<id>/events`` (start, stop). A simulation has no wall clock,
so it writes no ``/timing`` topic. Messages go out tick by tick in log-time
order, encoded and framed a block of ticks at a time: one orjson call per
field column and block, one bytes %-format per message, one
:meth:`~elsync_rt.log.McapLogWriter.write_batch` per block.

A run that diverged (a NaN or inf in any logged array: the state arrays, the
peer samples, the delays) is written up to the last tick at which everything
logged is finite; then every agent's events get a ``diverged`` event at the
first non-finite tick's time, naming the tick, the agents and the fields
that went non-finite, and the ``stop`` event with reason "diverged". So no
typed field of the log is ever ``null`` (see :mod:`elsync_rt.log.schema`).
The scan is one ``np.isfinite`` per whole array; a finite run is written
exactly as before.
"""
from __future__ import annotations

from itertools import chain
from pathlib import Path

import numpy as np
import orjson

from ..control import registry
from ..log import McapLogWriter, encode
from ..log.schema import CONFIG_TOPIC, event, events_topic, peer_topic, register_topic, state_topic
from .engine import DIVERGENCE_BOUND, SimResult

_BLOCK = 1000  # ticks encoded and framed at a time: bounds the memory of the per-message bytes


def write(result: SimResult, path: str | Path, *, extra_config: dict | None = None) -> int:
    """Write ``result`` to ``path``; returns the number of messages written."""
    scen = result.scenario
    ids = [a.id for a in scen.agents]
    m = scen.error_dim
    has_rf = registry.get(scen.law).has_rf
    # zstd level 1: ~2x faster than 3, ~15 % larger; compressed on a second thread while the next chunk fills
    w = McapLogWriter(str(path), compression_level=1, background=True)
    count = 0
    try:
        cfg = dict(scen.raw)
        cfg["sync"] = scen.sync
        cfg["duration"] = scen.duration
        cfg["_source"] = {"kind": "simulation", "file": scen.source, **(extra_config or {})}
        ch = register_topic(w, CONFIG_TOPIC)
        w.write(ch, 0, encode(cfg))
        state_ch = [register_topic(w, state_topic(a)) for a in ids]
        event_ch = [register_topic(w, events_topic(a)) for a in ids]
        peer_ch = [register_topic(w, peer_topic(l.receiver, l.sender)) for l in scen.links]
        for c in event_ch:
            w.write(c, 0, encode(event(0.0, "start", {"mode": "simulation", "sync": scen.sync})))
        count += 1 + len(event_ch)

        # The ticks go out in blocks of _BLOCK. Per block, each field column is encoded with one
        # orjson call and split into per-tick rows; a message is one bytes %-format of its
        # channel's template (about 10x cheaper than building a dict per message); the block's
        # messages, in write order (tick by tick, each tick's channels in order), are framed by one
        # write_batch (the bytes of a write per message, several times cheaper). A diverged run is
        # cut before its first non-finite tick.
        times = result.t.tolist()
        diverged = _divergence(result, ids, has_rf)
        n = diverged["tick"] if diverged else len(times)
        fields = [("q", result.q), ("e", result.e), ("ef", result.ef)] + ([("rf", result.rf)] if has_rf else [])
        fields += [(nm, a) for nm, a in (("tau", result.tau), ("x", result.x), ("force", result.force),
                                         ("theta_hat", result.theta_hat), ("b_hat", result.b_hat)) if a is not None]
        template = ('{"t":%s,' + ",".join(f'"{nm}":[%s]' for nm, _ in fields) + "}").encode()
        peer_template = b'{"t":%s,"e":[%s],"ef":[%s],"delay_requested":%s,"delay_realized":%s,"late":%s}'
        chans = np.array(state_ch + peer_ch, dtype=np.int64)  # one tick's messages, in write order
        dt_ns = int(round(scen.dt * 1e9))
        for lo in range(0, n, _BLOCK):
            hi = min(n, lo + _BLOCK)
            t_rows = _values(result.t[lo:hi])
            columns = []  # per channel: [message bytes per tick]
            for i in range(len(ids)):
                cols = [t_rows] + [_rows(a[i, lo:hi]) for _, a in fields]
                columns.append([template % row for row in zip(*cols)])
            for l in range(len(scen.links)):
                late = [b"true" if v else b"false" for v in result.late[l, lo:hi].tolist()]
                cols = [t_rows, _rows(result.peer[l, lo:hi, :m]), _rows(result.peer[l, lo:hi, m:]),
                        _values(result.delay_requested[l, lo:hi]), _values(result.delay_realized[l, lo:hi]), late]
                columns.append([peer_template % row for row in zip(*cols)])
            t_ns = np.repeat(np.arange(lo, hi, dtype=np.int64) * dt_ns, len(chans))
            w.write_batch(np.tile(chans, hi - lo), t_ns, list(chain.from_iterable(zip(*columns))))
        count += n * len(chans)
        if diverged:
            t_stop, reason = times[n], "diverged"
            for c in event_ch:
                w.write(c, int(round(t_stop * 1e9)), encode(event(t_stop, "diverged", diverged)))
            count += len(event_ch)
        else:
            t_stop, reason = times[-1], "end of run"
        t_end = int(round(t_stop * 1e9))
        for c in event_ch:
            w.write(c, t_end, encode(event(t_stop, "stop", {"reason": reason})))
        count += len(event_ch)
    finally:
        w.close()
    return count



def _divergence(result: SimResult, ids: list, has_rf: bool) -> dict | None:
    """None if every logged array is finite (and the engine did not stop the run), else the ``diverged``
    event's detail.

    ``{"tick": k, "t": t_k, "agents": [...], "fields": [...], "paths": [...]}``: the first tick
    with a non-finite value in a logged array, the agents whose state or incoming peer
    samples went non-finite at that tick, the field names and their message paths
    (``/agent/2/state.tau``, ``/agent/2/peer/1.e``). One ``np.isfinite`` per whole array;
    the per-tick search runs only for an array that has a non-finite value. A run the engine
    stopped with finite values (an error past ``engine.DIVERGENCE_BOUND``) diverged at its last tick.
    """
    scen = result.scenario
    m = scen.error_dim
    state = [("q", result.q), ("e", result.e), ("ef", result.ef)] + ([("rf", result.rf)] if has_rf else [])
    state += [(nm, a) for nm, a in (("tau", result.tau), ("x", result.x), ("force", result.force),
                                    ("theta_hat", result.theta_hat), ("b_hat", result.b_hat)) if a is not None]
    links = [("e", result.peer[:, :, :m]), ("ef", result.peer[:, :, m:]),
             ("delay_requested", result.delay_requested), ("delay_realized", result.delay_realized)]
    found = []  # (first bad tick, agent id, field, message path)
    for kind, arrays in (("state", state), ("peer", links)):
        for name, a in arrays:
            ok = np.isfinite(a)
            if ok.all():
                continue
            ok = ok.reshape(a.shape[0], a.shape[1], -1).all(axis=2)  # [agent or link, tick]
            for row in np.flatnonzero(~ok.all(axis=1)).tolist():
                k = int(np.argmin(ok[row]))
                if kind == "state":
                    found.append((k, ids[row], name, f"/agent/{ids[row]}/state.{name}"))
                else:
                    link = scen.links[row]
                    found.append((k, link.receiver, name, f"/agent/{link.receiver}/peer/{link.sender}.{name}"))
    if not found and result.diverged_at is not None:
        # the engine stopped the run at its last tick: an error past the bound (finite, but diverged)
        last = len(result.t) - 1
        bad = np.flatnonzero(~(np.abs(result.e[:, last]) <= DIVERGENCE_BOUND).all(axis=1)).tolist()
        found = [(last, ids[row], "e", f"/agent/{ids[row]}/state.e") for row in bad]
    if not found:
        return None
    tick = min(f[0] for f in found)
    first = [f for f in found if f[0] == tick]
    fields = []
    for f in first:
        if f[2] not in fields:
            fields.append(f[2])
    return {"tick": tick, "t": float(result.t[tick]), "agents": sorted({f[1] for f in first}), "fields": fields,
            "paths": sorted(f[3] for f in first)}


def _rows(a: np.ndarray) -> list[bytes]:
    """Per-row JSON of a non-empty 2-D float array, without the brackets: [b"1.0,2.0", ...]."""
    text = orjson.dumps(np.ascontiguousarray(a, dtype=np.float64), option=orjson.OPT_SERIALIZE_NUMPY)
    return text[2:-2].split(b"],[")


def _values(a: np.ndarray) -> list[bytes]:
    """JSON of each value of a non-empty 1-D float array: [b"1.0", ...]. Same text as a row of
    :func:`_rows`; orjson writes a 1-D array ~2x faster than the same values as a column."""
    text = orjson.dumps(np.ascontiguousarray(a, dtype=np.float64), option=orjson.OPT_SERIALIZE_NUMPY)
    return text[1:-1].split(b",")
