"""Log topics and their JSON message schemas: the single source of truth.

Every topic of an elsync MCAP log is described once here, as a
:class:`TopicSpec` listing its fields with type, unit and meaning. From these
specs come:

* the jsonschema dicts registered with each channel (:func:`jsonschema_for`,
  :func:`schema_for_topic`), which Foxglove uses for its message-path
  autocomplete and plots;
* the table of topics in docs/log.md (:func:`schema_markdown`).

Foxglove's jsonschema parser (mcap-support ``parseJsonSchema``; Lichtblick has
the same code, lichtblick-suite/lichtblick
packages/mcap-support/src/parseJsonSchema.ts: ``switch (fieldSchema.type)``
with string cases only, ``case "null"`` and anything else throw) accepts only
a single string ``type`` per field ("number", "integer", "boolean", "string",
"object" with ``properties``, "array" with typed ``items``) and needs
``properties`` on every object. The schemas below stay inside that subset, so
``"type": ["number", "null"]`` (which would break the whole channel in both
viewers) is not used: a field typed "number" must never hold ``null``.

Non-finite numbers are written as JSON ``null`` (:mod:`elsync_rt.log.encode`;
readers turn ``null`` back into NaN). ``null`` occurs only in the free-form
fields, which the schemas leave untyped: the ``/config`` object and an
event's ``detail`` (e.g. the non-finite command of a law fault). Every typed
field is finite by construction, each writer stopping a non-finite value at
its source:

* a simulated run (:mod:`elsync_rt.sim.simlog`) with a non-finite value in any
  logged array (state, peer samples, delays) is written up to its last tick
  at which everything is finite, then a ``diverged`` event (the tick, the
  agents and the fields that went non-finite) and the ``stop`` event with
  reason "diverged";
* a live agent writes a peer message only on a tick that used a sample of
  that peer: with no sample held at all (``PeerInbox.sample`` gives a NaN
  realized delay) it writes none, the peer is out of the sums, and the
  ``peer_down``/``link`` events report the silence;
* a live agent's state: a non-finite reading is a device fault and a
  non-finite command a law fault, and the faulting tick is not logged (the
  command goes into the fault event's free-form detail); e, e_f, r_f come
  from a finite error through the stable filter, and every estimate enters
  the command through sums and products, which carry a NaN or inf into it.
  The peer samples it uses are finite (the wire rejects others,
  ``Reason.NON_FINITE``), the delays are the configuration's finite signals,
  and the timing fields are differences of integer clock readings.

tests/test_log_schema.py validates logs and messages with the ``jsonschema``
library: a diverging simulated run, ``null`` in the free-form fields, and a
non-finite value in a typed field, which must fail.

Conventions: field names lower-case; SI units (rad, m, N, N m, s); times
``t`` are experiment time in seconds since the common start (the MCAP
log_time carries the same instant in integer ns). Joint-space laws log
``q, e, ef, rf`` in rad, task-space laws log them in m (``x`` is the task
position); ``tau`` is then the joint torque computed as ``J' F`` and ``force``
the Cartesian force.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

__all__ = [
    "Field",
    "TopicSpec",
    "TOPICS",
    "CONFIG_TOPIC",
    "state_topic",
    "peer_topic",
    "timing_topic",
    "events_topic",
    "spec_for_topic",
    "schema_for_topic",
    "jsonschema_for",
    "register_topic",
    "event",
    "EVENT_KINDS",
    "schema_markdown",
]


@dataclass(frozen=True)
class Field:
    name: str
    type: str  # "number" | "integer" | "boolean" | "string" | "object" | "array"
    unit: str  # SI unit, "-" for dimensionless / not applicable
    description: str
    required: bool = True
    items: Optional[str] = None  # item type for arrays


@dataclass(frozen=True)
class TopicSpec:
    pattern: str  # e.g. "/agent/<id>/state"
    schema_name: str  # MCAP schema name
    description: str
    rate: str
    fields: Tuple[Field, ...] = ()
    additional: bool = False  # free-form object (e.g. /config)
    _regex: Any = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        parts = re.split(r"<[a-z_]+>", self.pattern)
        rx = re.compile("^" + "[^/]+".join(re.escape(p) for p in parts) + "$")
        object.__setattr__(self, "_regex", rx)

    def matches(self, topic: str) -> bool:
        return self._regex.match(topic) is not None

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


def _arr(name, unit, desc, required=True):
    return Field(name, "array", unit, desc, required, items="number")


_T = Field("t", "number", "s", "experiment time since the common start")

CONFIG = TopicSpec(
    "/config", "elsync.Config",
    "the resolved configuration (the validated YAML as a JSON object), once at start",
    "once", (), additional=True,
)

STATE = TopicSpec(
    "/agent/<id>/state", "elsync.AgentState",
    "the agent's state and control output", "every tick",
    (
        _T,
        _arr("q", "rad", "joint positions as read from the device (m for prismatic joints)"),
        _arr("e", "rad or m", "tracking error q_d - q (joint space) or x_d - x (task space)"),
        _arr("ef", "rad or m", "filter output e_f (velocity surrogate), same space as e"),
        _arr("rf", "rad s or m s", "second filter state r_f of the chapter 4/5 laws", False),
        _arr("tau", "N m", "joint torque command before device clamping"),
        _arr("x", "m", "task-space position f(q) (task-space laws)", False),
        _arr("force", "N", "Cartesian force command F (task-space laws)", False),
        _arr("theta_hat", "model", "parameter estimate th^ (units of the model's theta)", False),
        _arr("b_hat", "N m or N", "disturbance estimate b^", False),
    ),
)

PEER = TopicSpec(
    "/agent/<id>/peer/<j>", "elsync.PeerSample",
    "the delayed sample of peer j that agent id used this tick", "every tick that used a sample from j",
    (
        _T,
        _arr("e", "rad or m", "peer's e_j(t - T_ij) as used"),
        _arr("ef", "rad or m", "peer's e_fj(t - T_ij) as used"),
        _arr("rf", "rad s or m s", "peer's r_fj(t - T_ij) where the law has it", False),
        Field("delay_requested", "number", "s", "the link's configured delay T_ij(t)"),
        Field("delay_realized", "number", "s", "t minus the sender time of the value used"),
        Field("late", "boolean", "-", "true if the network delay exceeded T_ij(t) and the newest sample was used"),
        Field("in_sync", "boolean", "-", "true if the peer's terms entered the sync sums this tick (delta_ij = 1 "
              "and the peer alive); absent in simulations, where it equals the scenario's sync flag", False),
    ),
)

TIMING = TopicSpec(
    "/agent/<id>/timing", "elsync.Timing",
    "loop timing of the tick", "every tick",
    (
        _T,
        Field("period", "number", "s", "measured time since the previous tick"),
        Field("lateness", "number", "s", "wake-up time minus the tick's deadline (a device-driven loop: minus "
              "the time stamp of the servo frame that woke it)"),
        Field("compute", "number", "s", "time spent in read + step + write"),
        Field("overrun", "boolean", "-", "true if the tick missed its deadline (device-driven: woke a period or "
              "more after its frame, or servo frames were skipped)"),
        Field("device_period", "number", "s", "a loop driven by the device's servo frames: the time between this "
              "frame's time stamp and the previous one's, the real period the law stepped over", False),
    ),
)

EVENT_KINDS = (
    "start", "stop", "diverged", "peer_up", "peer_down", "rejected", "fault", "overrun",
    "watchdog", "log_dropped", "link", "info", "command_stale", "warm_motors", "force_error", "device_fault",
    "device_error", "param_set", "param_refused",
)

EVENTS = TopicSpec(
    "/agent/<id>/events", "elsync.Event",
    "discrete events: peer up/down, packets rejected and why, faults, a simulation's divergence, stop, log drops",
    "when they happen",
    (
        _T,
        Field("kind", "string", "-", "event kind, e.g. " + ", ".join(EVENT_KINDS)),
        Field("detail", "object", "-", "free-form details (a plain string is logged as {\"text\": ...})"),
    ),
)

TOPICS: Tuple[TopicSpec, ...] = (CONFIG, STATE, PEER, TIMING, EVENTS)

CONFIG_TOPIC = "/config"


def state_topic(agent_id) -> str:
    return f"/agent/{agent_id}/state"


def peer_topic(agent_id, peer_id) -> str:
    return f"/agent/{agent_id}/peer/{peer_id}"


def timing_topic(agent_id) -> str:
    return f"/agent/{agent_id}/timing"


def events_topic(agent_id) -> str:
    return f"/agent/{agent_id}/events"


def jsonschema_for(spec: TopicSpec) -> Dict[str, Any]:
    """The jsonschema dict of a topic (Foxglove-compatible subset)."""
    props: Dict[str, Any] = {}
    for f in spec.fields:
        desc = f"{f.description} [{f.unit}]" if f.unit != "-" else f.description
        p: Dict[str, Any] = {"type": f.type, "description": desc}
        if f.type == "array":
            p["items"] = {"type": f.items or "number"}
        if f.type == "object":
            p["properties"] = {}
        props[f.name] = p
    out: Dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": spec.schema_name,
        "description": spec.description,
        "type": "object",
        "properties": props,
    }
    req = [f.name for f in spec.fields if f.required]
    if req:
        out["required"] = req
    return out


def spec_for_topic(topic: str) -> TopicSpec:
    for spec in TOPICS:
        if spec.matches(topic):
            return spec
    raise KeyError(f"not an elsync log topic: {topic!r}")


def schema_for_topic(topic: str) -> Tuple[str, Dict[str, Any]]:
    """(schema name, jsonschema dict) for a concrete topic such as "/agent/2/state"."""
    spec = spec_for_topic(topic)
    return spec.schema_name, jsonschema_for(spec)


def register_topic(writer, topic: str, metadata: Optional[Mapping[str, str]] = None) -> int:
    """Register ``topic`` with its schema on a McapLogWriter or AsyncLogWriter; returns the channel id."""
    name, schema = schema_for_topic(topic)
    return writer.add_topic(topic, name, schema, metadata=metadata)


def event(t: float, kind: str, detail: Any = None) -> Dict[str, Any]:
    """An /events message dict; ``detail`` str -> {"text": str}, None -> {}."""
    if detail is None:
        detail = {}
    elif not isinstance(detail, Mapping):
        detail = {"text": str(detail)}
    return {"t": t, "kind": kind, "detail": detail}


def schema_markdown() -> str:
    """A markdown description of every topic and field (for docs/log.md)."""
    lines = [
        "| topic | rate | field | type | unit | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for spec in TOPICS:
        first = True
        rows = spec.fields or (None,)
        for f in rows:
            topic = f"`{spec.pattern}`" if first else ""
            rate = spec.rate if first else ""
            if f is None:
                lines.append(f"| {topic} | {rate} | (object) | object | - | {spec.description} |")
            else:
                typ = f"{f.items or 'number'}[]" if f.type == "array" else f.type
                opt = "" if f.required else " (optional)"
                lines.append(f"| {topic} | {rate} | `{f.name}`{opt} | {typ} | {f.unit} | {f.description} |")
            first = False
    lines.append("")
    lines.append(
        "Messages are JSON (MCAP message encoding `json`, schema encoding `jsonschema`); "
        "log_time is experiment time in integer ns since the common start; arrays are JSON lists. "
        "A non-finite number is written as `null`, which occurs only in the free-form objects (`/config`, "
        "an event's `detail`): the typed fields are finite by construction (a simulation that diverged is "
        "logged up to its last finite tick and ends with a `diverged` event; a live agent logs no peer "
        "message on a tick without a sample of that peer)."
    )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m elsync_rt.log.schema: the table between docs/log.md's schema markers
    print(schema_markdown(), end="")
