"""The Foxglove layout of a scenario: per agent e and e_f, tau, the delays of its in-links, its events; lateness.

    python -m elsync_rt.live.layout configs/ch3_exp.yaml --out docs/foxglove/ch3_exp.json

The layout is the Foxglove app's layout file (``configById`` + a mosaic ``layout`` tree, as the app
exports and imports it: Layouts > Import from file). Every plot series is a message path
``/topic.field[i]`` on the log's own topics, timestamped by the message's log time ("receiveTime" in a
WebSocket or MCAP source); ``series_paths`` lists them, and the tests check each against a live log.

One column per agent: a plot of e and e_f, a plot of tau, one plot of the requested and realized delay
per in-link, and a table of the agent's events; under the columns one plot of every agent's tick
lateness, and beside it, for a config with ``live.tunable``, a Parameters panel (the gains tuned live).
Pure: a scenario in, a dict out.
"""
from __future__ import annotations

import argparse
import json
import re
import sys

from ..log.schema import events_topic, peer_topic, state_topic, timing_topic

_COLOURS = ["#4e98e2", "#f5774d", "#a0d468", "#ed5565", "#ac92ec", "#ffce54", "#48cfad", "#ec87c0"]


def _series(paths_labels) -> list[dict]:
    return [{"value": p, "label": lab, "enabled": True, "timestampMethod": "receiveTime",
             "color": _COLOURS[k % len(_COLOURS)]} for k, (p, lab) in enumerate(paths_labels)]


def _plot(title: str, paths_labels) -> dict:
    return {"foxglovePanelTitle": title, "paths": _series(paths_labels), "showXAxisLabels": True,
            "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp",
            "followingViewWidth": 10, "sidebarDimension": 240}


def _mosaic(ids: list, direction: str):
    """A balanced binary mosaic tree over ``ids`` (panel ids or trees; equal shares) in ``direction``."""
    if len(ids) == 1:
        return ids[0]
    k = len(ids) // 2
    return {"first": _mosaic(ids[:k], direction), "second": _mosaic(ids[k:], direction),
            "direction": direction, "splitPercentage": round(100.0 * k / len(ids), 3)}


def build(scen) -> dict:
    """The layout dict of ``scen`` (any scenario with agents and links)."""
    m = scen.error_dim
    n_tau = scen.model_info.n_dof
    config: dict[str, dict] = {}
    columns = []
    for a in scen.agents:
        i = a.id
        ids = []
        pid = f"Plot!e{i}"
        config[pid] = _plot(f"agent {i}: e and e_f", [(f"{state_topic(i)}.e[{k}]", f"e[{k}]") for k in range(m)]
                            + [(f"{state_topic(i)}.ef[{k}]", f"ef[{k}]") for k in range(m)])
        ids.append(pid)
        pid = f"Plot!tau{i}"
        config[pid] = _plot(f"agent {i}: tau (N m)", [(f"{state_topic(i)}.tau[{k}]", f"tau[{k}]")
                                                      for k in range(n_tau)])
        ids.append(pid)
        for link in scen.links:
            if link.receiver != i:
                continue
            j = link.sender
            pid = f"Plot!delay{i}from{j}"
            config[pid] = _plot(f"link {j} -> {i}: delay (s)", [(f"{peer_topic(i, j)}.delay_requested", "requested"),
                                                               (f"{peer_topic(i, j)}.delay_realized", "realized")])
            ids.append(pid)
        tid = f"Table!events{i}"
        config[tid] = {"foxglovePanelTitle": f"agent {i}: events", "topicPath": events_topic(i)}
        ids.append(tid)
        columns.append(_mosaic(ids, "column"))
    lid = "Plot!lateness"
    config[lid] = _plot("tick lateness (s)", [(f"{timing_topic(a.id)}.lateness", f"agent {a.id}") for a in scen.agents])
    bottom = lid
    if scen.tunable:  # the app's Parameters panel lists the server's parameters: the tunable keys
        config["Parameters!tuning"] = {"foxglovePanelTitle": "live tuning: " + ", ".join(t.key for t in scen.tunable)}
        bottom = {"first": lid, "second": "Parameters!tuning", "direction": "row", "splitPercentage": 70}
    top = _mosaic(columns, "row")
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": {"first": top, "second": bottom, "direction": "column", "splitPercentage": 80}}


_PATH = re.compile(r"^(?P<topic>(/[A-Za-z0-9_]+)+)\.(?P<field>[A-Za-z_][A-Za-z0-9_]*)(\[(?P<index>\d+)\])?$")


def series_paths(layout: dict) -> list[tuple[str, str, int | None]]:
    """Every (topic, field, index or None) a plot series of ``layout`` reads; ValueError on a path it cannot parse."""
    out = []
    for panel_id, cfg in layout["configById"].items():
        for s in cfg.get("paths", []):
            mt = _PATH.match(s["value"])
            if mt is None:
                raise ValueError(f"{panel_id}: cannot parse the message path {s['value']!r}")
            idx = mt.group("index")
            out.append((mt.group("topic"), mt.group("field"), int(idx) if idx is not None else None))
    return out


def table_topics(layout: dict) -> list[str]:
    return [cfg["topicPath"] for cfg in layout["configById"].values() if "topicPath" in cfg]


def panel_ids(tree) -> list[str]:
    """The panel ids in a mosaic tree."""
    if isinstance(tree, str):
        return [tree]
    return panel_ids(tree["first"]) + panel_ids(tree["second"])


def main(argv=None) -> int:
    from ..config import ConfigError, load

    ap = argparse.ArgumentParser(prog="python -m elsync_rt.live.layout", description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--out", help="layout file (default: stdout)")
    a = ap.parse_args(argv)
    try:
        text = json.dumps(build(load(a.config)), indent=2) + "\n"
    except ConfigError as exc:
        print(f"elsync layout: {exc}", file=sys.stderr)
        return 2
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
