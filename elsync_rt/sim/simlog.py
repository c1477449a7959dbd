"""Write a simulated run as an MCAP log with the live agents' schema.

Topics: ``/config``, ``/agent/<id>/state`` and ``/agent/<id>/peer/<j>`` every
tick, ``/agent/<id>/events`` (start, stop). A simulation has no wall clock,
so it writes no ``/timing`` topic. Messages go out tick by tick in log-time
order; arrays are converted to Python lists once per run (``tolist`` on the
whole record), which keeps the per-message cost to one orjson call and one
record append.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson

from ..control import registry
from ..log import McapLogWriter, encode
from ..log.schema import CONFIG_TOPIC, event, events_topic, peer_topic, register_topic, state_topic
from .engine import SimResult


def write(result: SimResult, path: str | Path, *, extra_config: dict | None = None) -> int:
    """Write ``result`` to ``path``; returns the number of messages written."""
    scen = result.scenario
    ids = [a.id for a in scen.agents]
    m = scen.error_dim
    has_rf = registry.get(scen.law).has_rf
    w = McapLogWriter(str(path), compression_level=1)  # zstd level 1: ~2x faster than 3, ~15 % larger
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

        # Pre-encode each field column with one orjson call per array and split it into
        # per-tick rows; a message is then one bytes %-format (about 10x cheaper than
        # building a dict per message). Non-finite numbers become null, as in encode().
        times = result.t.tolist()
        t_rows = _rows(result.t[:, None])
        columns = []  # (channel, [per-tick message bytes])
        for i in range(len(ids)):
            names = ["q", "e", "ef"] + (["rf"] if has_rf else []) + ["tau"]
            arrays = [result.q[i], result.e[i], result.ef[i]] + ([result.rf[i]] if has_rf else [])
            arrays.append(result.tau[i])
            for name, arr in (("x", result.x), ("force", result.force), ("theta_hat", result.theta_hat),
                              ("b_hat", result.b_hat)):
                if arr is not None:
                    names.append(name)
                    arrays.append(arr[i])
            template = ('{"t":%s,' + ",".join(f'"{nm}":[%s]' for nm in names) + "}").encode()
            cols = [t_rows] + [_rows(a) for a in arrays]
            columns.append((state_ch[i], [template % row for row in zip(*cols)]))
        peer_template = b'{"t":%s,"e":[%s],"ef":[%s],"delay_requested":%s,"delay_realized":%s,"late":%s}'
        for l in range(len(scen.links)):
            late = [b"true" if v else b"false" for v in result.late[l].tolist()]
            cols = [t_rows, _rows(result.peer[l, :, :m]), _rows(result.peer[l, :, m:]),
                    _rows(result.delay_requested[l][:, None]), _rows(result.delay_realized[l][:, None]), late]
            columns.append((peer_ch[l], [peer_template % row for row in zip(*cols)]))
        dt_ns = int(round(scen.dt * 1e9))
        write_msg = w.write
        for k in range(len(times)):
            t_ns = k * dt_ns
            for chan, msgs in columns:
                write_msg(chan, t_ns, msgs[k])
        count += len(times) * len(columns)
        t_end = int(round(times[-1] * 1e9))
        for c in event_ch:
            w.write(c, t_end, encode(event(times[-1], "stop", {"reason": "end of run"})))
        count += len(event_ch)
    finally:
        w.close()
    return count



def _rows(a: np.ndarray) -> list[bytes]:
    """Per-row JSON of a 2-D float array, without the brackets: [b"1.0,2.0", ...]."""
    text = orjson.dumps(np.ascontiguousarray(a, dtype=np.float64), option=orjson.OPT_SERIALIZE_NUMPY)
    return text[2:-2].split(b"],[")
