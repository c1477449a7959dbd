"""Write a simulated run as an MCAP log with the live agents' schema.

Topics: ``/config``, ``/agent/<id>/state`` and ``/agent/<id>/peer/<j>`` every
tick, ``/agent/<id>/events`` (start, stop). A simulation has no wall clock,
so it writes no ``/timing`` topic. Messages go out tick by tick in log-time
order, encoded and framed a block of ticks at a time: one orjson call per
block (a matrix of every logged value), the messages put together in
compiled code (:mod:`elsync_rt.log.jsonfill`), one
:meth:`~elsync_rt.log.McapLogWriter.write_gapped` per block.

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

import os
from pathlib import Path

import numpy as np
import orjson

from ..control import registry
from ..log import McapLogWriter, encode, jsonfill
from ..log.writer import RECORD_GAP
from ..log.schema import CONFIG_TOPIC, event, events_topic, peer_topic, register_topic, state_topic
from .engine import DIVERGENCE_BOUND, SimResult

_ZSTD_PARAMS = {"hash_log": 12, "min_match": 7}
_BLOCK = 1000  # ticks encoded and framed at a time: bounds the memory of the per-message bytes


def write(result: SimResult, path: str | Path, *, extra_config: dict | None = None) -> int:
    """Write ``result`` to ``path``; returns the number of messages written."""
    scen = result.scenario
    ids = [a.id for a in scen.agents]
    m = scen.error_dim
    has_rf = registry.get(scen.law).has_rf
    # zstd level 1: ~2x faster than 3, ~15 % larger; with a smaller hash table and longer matches, ~15 %
    # faster again at the same size (these logs are float text: short matches buy little). Compressed on
    # the other cores while the next chunk fills (about half the log's work: a thread per core lets it
    # catch up once encoding ends).
    w = McapLogWriter(str(path), compression_level=1, zstd_params=_ZSTD_PARAMS, background=min(4, os.cpu_count() or 1))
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

        # The ticks go out in blocks of _BLOCK. Per block, one float matrix holds every logged value
        # (a row per tick: t, each agent's fields, each link's e, ef and delays); orjson writes it in
        # one call, and log.jsonfill puts each message together from its template and that text in
        # compiled code (the same bytes as orjson.dumps of the message's dict), laid out for one
        # write_gapped per block. A diverged run is cut before its first non-finite tick.
        times = result.t.tolist()
        diverged = _divergence(result, ids, has_rf)
        n = diverged["tick"] if diverged else len(times)
        fields = [("q", result.q), ("e", result.e), ("ef", result.ef)] + ([("rf", result.rf)] if has_rf else [])
        fields += [(nm, a) for nm, a in (("tau", result.tau), ("x", result.x), ("force", result.force),
                                         ("theta_hat", result.theta_hat), ("b_hat", result.b_hat)) if a is not None]
        columns = _Columns(result.t)
        templates = jsonfill.Templates()
        for i in range(len(ids)):
            parts = [b'{"t":', columns.time]
            for nm, a in fields:
                parts += [f',"{nm}":['.encode(), columns.add(a[i]), b"]"]
            templates.add(parts + [b"}"])
        for l in range(len(scen.links)):
            templates.add([b'{"t":', columns.time, b',"e":[', columns.add(result.peer[l, :, :m]),
                           b'],"ef":[', columns.add(result.peer[l, :, m:]),
                           b'],"delay_requested":', columns.add(result.delay_requested[l]),
                           b',"delay_realized":', columns.add(result.delay_realized[l]),
                           b',"late":', ("flag", b"false", b"true", l), b"}"])
        literals, lit_start, lit_end, segs, n_segs = templates.arrays()
        chans = np.array(state_ch + peer_ch, dtype=np.int64)  # one tick's messages, in write order
        dt_ns = int(round(scen.dt * 1e9))
        rows = min(n, _BLOCK)
        matrix = np.empty((rows, columns.width))
        text = np.empty(0, np.uint8)
        seps = np.empty(rows * (columns.width + 1), np.int64)
        out = np.empty(templates.max_bytes(rows, RECORD_GAP), np.uint8)
        lens = np.empty(rows * len(chans), np.int64)
        late = result.late.astype(np.int64)
        for lo in range(0, n, _BLOCK):
            hi = min(n, lo + _BLOCK)
            k = hi - lo
            block = columns.fill(matrix[:k], lo, hi)
            js = orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY)
            if len(text) < len(js) + jsonfill.SLACK:
                text = np.empty(len(js) + len(js) // 8 + jsonfill.SLACK, np.uint8)
            text[:len(js)] = np.frombuffer(js, np.uint8)
            n_seps = jsonfill.separators(text, len(js), seps)
            used = jsonfill.fill(text, seps[:max(n_seps, 0)], k, columns.width, literals, lit_start, lit_end,
                                 segs, n_segs, late[:, lo:hi], RECORD_GAP, out, lens)
            if n_seps < 0 or used < 0:  # orjson's text of a float matrix always fits: a bug if not
                raise RuntimeError(f"log encoding: orjson text of ticks {lo}..{hi} does not fit its matrix")
            t_ns = np.repeat(np.arange(lo, hi, dtype=np.int64) * dt_ns, len(chans))
            w.write_gapped(np.tile(chans, k), t_ns, lens[:k * len(chans)], out[:used])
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


class _Columns:
    """The logged arrays as columns of one float matrix (a row per tick); ``add`` returns the
    template part that names an array's columns."""

    def __init__(self, t: np.ndarray) -> None:
        self.sources = [t.reshape(-1, 1)]  # each [tick, column]
        self.width = 1
        self.time = ("values", 0, 0)

    def add(self, a: np.ndarray) -> tuple:
        a = a.reshape(a.shape[0], -1)
        self.sources.append(a)
        first = self.width
        self.width += a.shape[1]
        return ("values", first, self.width - 1)

    def fill(self, matrix: np.ndarray, lo: int, hi: int) -> np.ndarray:
        col = 0
        for a in self.sources:
            matrix[:, col:col + a.shape[1]] = a[lo:hi]
            col += a.shape[1]
        return matrix
