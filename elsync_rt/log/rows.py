"""Row layouts: log messages as fixed rows of float64, JSON-encoded off the loop.

Why: the live agent's 1 kHz tick is moving into compiled code, which
cannot build Python dicts or call orjson. With a :class:`RowLayout` the tick
writes a message as numbers into a preallocated float64 array (a *row*), the
loop hands a block of rows to :meth:`AsyncLogWriter.put_rows
<elsync_rt.log.async_writer.AsyncLogWriter.put_rows>` with one call, and the
writer process turns each row back into the JSON the dict path writes today,
byte for byte.

A layout is an ordered list of fields, each

* ``scalar(name)``: one float64 slot, written as a JSON number;
* ``boolean(name)``: one slot holding 0.0 / 1.0, written as ``false`` /
  ``true`` (any value other than 0.0 -- NaN included -- is true, as
  ``bool(x)`` of a float);
* ``vector(name, n)``: ``n`` consecutive slots, written as a JSON list of
  numbers (``n`` may be 0: ``[]``).

Fields are packed in order with no gaps: ``layout.offset(name)`` is the
field's first slot, ``layout.size(name)`` its number of slots and
``layout.width`` the slots of a whole row. The JSON keys come out in the
layout's order, which is what makes the bytes match a dict built in that order
(orjson keeps insertion order): the layouts of the agent's topics
(:func:`state_layout`, :func:`timing_layout`, :func:`peer_layout`) list the
keys exactly as ``elsync_rt.runtime.agent`` inserts them.

Byte identity with :func:`elsync_rt.log.encode.encode` holds because
``RowLayout.encode`` *is* ``encode`` of the equivalent dict: it builds the dict
from ``row.tolist()`` (Python floats; lists for vectors, bools for booleans)
and calls the same encoder. orjson writes a Python float, a numpy float64
scalar and an element of a float64 array with the same formatter (shortest
round-trip repr, ``-0.0`` kept, NaN / +-inf as ``null``); tests/test_log_rows.py
checks this over arbitrary float64 bit patterns. What a row cannot express:
integers (a float64 slot would be written ``3.0``, not ``3``), strings, nested
objects, vectors whose length varies per message, and float32 / int arrays
(orjson writes float32 elements with float32's shortest repr): log those with
``put``/``put_obj`` as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Iterable, Mapping, Sequence, Tuple

import numpy as np

from .encode import encode

__all__ = [
    "RowField",
    "RowLayout",
    "scalar",
    "boolean",
    "vector",
    "state_layout",
    "timing_layout",
    "peer_layout",
    "register_row_topic",
    "FLOAT",
    "BOOL",
    "VECTOR",
]

FLOAT = "float"
BOOL = "bool"
VECTOR = "vector"
_KINDS = (FLOAT, BOOL, VECTOR)
_SCHEMA_TYPE = {FLOAT: "number", BOOL: "boolean", VECTOR: "array"}


@dataclass(frozen=True)
class RowField:
    name: str
    kind: str  # FLOAT | BOOL | VECTOR
    size: int = 1  # slots in the row (1 for FLOAT and BOOL)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a row field needs a non-empty string name, got {self.name!r}")
        if self.kind not in _KINDS:
            raise ValueError(f"row field {self.name!r}: kind must be one of {_KINDS}, got {self.kind!r}")
        if self.kind != VECTOR and self.size != 1:
            raise ValueError(f"row field {self.name!r}: a {self.kind} has size 1")
        if not isinstance(self.size, (int, np.integer)) or self.size < 0:
            raise ValueError(f"row field {self.name!r}: size must be an int >= 0, got {self.size!r}")


def scalar(name: str) -> RowField:
    return RowField(name, FLOAT, 1)


def boolean(name: str) -> RowField:
    return RowField(name, BOOL, 1)


def vector(name: str, n: int) -> RowField:
    return RowField(name, VECTOR, int(n))


class RowLayout:
    """An ordered list of :class:`RowField`; see the module docstring.

    ``RowLayout([scalar("t"), vector("q", 2), boolean("late")])`` or with
    tuples ``RowLayout([("t", "float"), ("q", "vector", 2), ("late", "bool")])``.

    Attributes: ``fields`` (tuple of RowField), ``width`` (float64 slots per
    row), ``offsets`` / ``sizes`` (dicts name -> first slot / slot count).
    """

    __slots__ = ("fields", "width", "offsets", "sizes", "_build")

    def __init__(self, fields: Iterable[Any]) -> None:
        fs = tuple(f if isinstance(f, RowField) else RowField(*f) for f in fields)
        names = [f.name for f in fs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in a row layout: {names}")
        self.fields: Tuple[RowField, ...] = fs
        self.offsets: Dict[str, int] = {}
        self.sizes: Dict[str, int] = {}
        off = 0
        for f in fs:
            self.offsets[f.name] = off
            self.sizes[f.name] = int(f.size)
            off += int(f.size)
        self.width: int = off
        self._build = self._compile()

    def _compile(self):
        """A function list-of-floats -> dict, generated once: a dict display, no per-field loop or branch
        in the writer's per-message path.

        Only ``repr`` of the field names and integer offsets enter the source, so no name can inject code.
        """
        items = []
        for f in self.fields:
            o = self.offsets[f.name]
            if f.kind == FLOAT:
                v = f"v[{o}]"
            elif f.kind == BOOL:
                v = f"v[{o}] != 0.0"
            else:
                v = f"v[{o}:{o + f.size}]"
            items.append(f"{f.name!r}: {v}")
        src = "def build(v):\n    return {" + ", ".join(items) + "}\n"
        ns: Dict[str, Any] = {}
        exec(compile(src, "<RowLayout>", "exec"), {"__builtins__": {}}, ns)
        return ns["build"]

    # ------------------------------------------------------------- access
    def offset(self, name: str) -> int:
        """First slot of field ``name`` in a row."""
        return self.offsets[name]

    def size(self, name: str) -> int:
        return self.sizes[name]

    def slot(self, name: str) -> slice:
        """``row[layout.slot("q")]`` is the field's slots."""
        o = self.offsets[name]
        return slice(o, o + self.sizes[name])

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    # ----------------------------------------------------------- encoding
    def dict_from_list(self, v: list) -> Dict[str, Any]:
        """``to_dict`` of a row already turned into a list of ``width`` Python floats (the writer's path)."""
        return self._build(v)

    def to_dict(self, row) -> Dict[str, Any]:
        """The message a row stands for: Python floats, lists of floats, bools, in layout order."""
        v = row.tolist() if hasattr(row, "tolist") else list(row)
        if len(v) < self.width:
            raise ValueError(f"row of {len(v)} slots for a layout of width {self.width}")
        return self._build(v)

    def encode(self, row) -> bytes:
        """JSON bytes of a row: exactly ``encode(dict)`` of the equivalent dict (see the module docstring).

        ``row``: a float64 array (or sequence) of at least ``width`` slots; slots past ``width`` are ignored.
        """
        return encode(self.to_dict(row))

    def row(self, msg: Mapping[str, Any], out=None) -> np.ndarray:
        """Fill a row from a message dict (the Python-side inverse of ``to_dict``); ``out`` reused if given.

        Every field must be present; a vector must have exactly its size. Not for the hot path.
        """
        r = np.zeros(self.width) if out is None else out
        for f in self.fields:
            o = self.offsets[f.name]
            x = msg[f.name]
            if f.kind == VECTOR:
                a = np.asarray(x, dtype=np.float64).reshape(-1)
                if a.shape[0] != f.size:
                    raise ValueError(f"field {f.name!r}: {a.shape[0]} values for a vector of {f.size}")
                r[o:o + f.size] = a
            elif f.kind == BOOL:
                r[o] = 1.0 if x else 0.0
            else:
                r[o] = float(x)
        return r

    # ------------------------------------------------------ serialization
    def spec(self) -> list:
        """A JSON-able description, ``[[name, kind, size], ...]`` (what the pipe carries)."""
        return [[f.name, f.kind, int(f.size)] for f in self.fields]

    @classmethod
    def from_spec(cls, spec: Sequence[Sequence[Any]]) -> "RowLayout":
        return cls(RowField(str(n), str(k), int(s)) for n, k, s in spec)

    def check(self, topic_spec) -> None:
        """Raise ValueError unless this layout fits a :class:`~elsync_rt.log.schema.TopicSpec`:
        every field is in the schema with the matching type, every required field is here."""
        if getattr(topic_spec, "additional", False):
            return
        known = {f.name: f for f in topic_spec.fields}
        for f in self.fields:
            sf = known.get(f.name)
            if sf is None:
                raise ValueError(f"row field {f.name!r} is not a field of {topic_spec.pattern}")
            if sf.type != _SCHEMA_TYPE[f.kind] or (f.kind == VECTOR and (sf.items or "number") != "number"):
                raise ValueError(f"row field {f.name!r} is a {f.kind}, {topic_spec.pattern} types it {sf.type}")
        missing = [f.name for f in topic_spec.fields if f.required and f.name not in self.offsets]
        if missing:
            raise ValueError(f"row layout for {topic_spec.pattern} lacks required fields {missing}")

    def __eq__(self, other) -> bool:
        return isinstance(other, RowLayout) and self.fields == other.fields

    def __hash__(self) -> int:
        return hash(self.fields)

    def __repr__(self) -> str:
        inner = ", ".join(f"{f.name}[{f.size}]" if f.kind == VECTOR else f"{f.name}:{f.kind}" for f in self.fields)
        return f"RowLayout({inner}; width={self.width})"


# ----------------------------------------------------- the agent's topics
def state_layout(n_q: int, n_e: int, n_tau: int, *, rf: bool = False, n_x: int = 0, n_force: int = 0,
                 n_theta: int = 0, n_b: int = 0) -> RowLayout:
    """``/agent/<id>/state`` in the key order of ``Agent._state_message``: t, q, e, ef, tau, [rf], [x, force],
    [theta_hat], [b_hat]. ``rf`` has ``n_e`` slots; ``n_x``/``n_force`` > 0 for task-space laws (both or
    neither, as the agent logs them), ``n_theta``/``n_b`` > 0 when the law estimates them."""
    if (n_x > 0) != (n_force > 0):
        raise ValueError("task-space state logs both x and force (n_x and n_force > 0) or neither")
    fs = [scalar("t"), vector("q", n_q), vector("e", n_e), vector("ef", n_e), vector("tau", n_tau)]
    if rf:
        fs.append(vector("rf", n_e))
    if n_x > 0:
        fs += [vector("x", n_x), vector("force", n_force)]
    if n_theta > 0:
        fs.append(vector("theta_hat", n_theta))
    if n_b > 0:
        fs.append(vector("b_hat", n_b))
    return RowLayout(fs)


def timing_layout(device_period: bool = False) -> RowLayout:
    """``/agent/<id>/timing`` as ``Agent._loop`` builds it: t, period, lateness, compute, overrun,
    [device_period] (device-clocked loops)."""
    fs = [scalar("t"), scalar("period"), scalar("lateness"), scalar("compute"), boolean("overrun")]
    if device_period:
        fs.append(scalar("device_period"))
    return RowLayout(fs)


def peer_layout(m: int, *, in_sync: bool = True) -> RowLayout:
    """``/agent/<id>/peer/<j>`` as ``Agent._read_peers`` builds it: t, e, ef, delay_requested,
    delay_realized, late, [in_sync] (always written by a live agent)."""
    fs = [scalar("t"), vector("e", m), vector("ef", m), scalar("delay_requested"), scalar("delay_realized"),
          boolean("late")]
    if in_sync:
        fs.append(boolean("in_sync"))
    return RowLayout(fs)


def register_row_topic(writer, topic: str, layout: RowLayout, metadata=None) -> int:
    """Register an elsync ``topic`` as a row channel on an AsyncLogWriter, with the topic's schema;
    the layout is checked against the schema first. Returns the channel id (for put_rows *and* put)."""
    from .schema import schema_for_topic, spec_for_topic

    layout.check(spec_for_topic(topic))
    name, schema = schema_for_topic(topic)
    return writer.add_row_topic(topic, name, schema, layout, metadata=metadata)

