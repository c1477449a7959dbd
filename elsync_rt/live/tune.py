"""Gains tuned live: the datagrams between the live aggregator and the agents' loops.

A config's ``live.tunable`` (``config.Tunable``) names the keys a client may change, each with bounds.
Only then does the aggregator (``live.server``) advertise Foxglove's parameters capability; it checks a
client's change (known key, a finite number within the bounds) and refuses anything else with a status
message the client sees, so a refused change reaches no agent and no log. An accepted one goes to every
running agent the server serves, stamped with the grid tick it applies at: the aggregator's estimate of
the experiment's current tick plus ``LEAD_NS``, so every agent applies it at the same experiment time
(``runtime.tuning``: at that tick, before the law's step, written in place, logged as a ``param_set``
event; a loop that skipped that tick applies it at the next one it runs, so the value holds from the
same experiment time on every agent; a change that arrives after its tick is refused and logged, never
applied late).

The aggregator learns the experiment's time from the agents: each running loop says ``hello`` once a
second with ``t = 0`` on its CLOCK_MONOTONIC (the common start, which agents of one machine share), its
tick period and its last tick. The loop reads its socket once per tick after the law (a ``poll`` with
zero timeout, ~1 us, and at most ``READS_PER_TICK`` datagrams when there are any), so neither a flood nor
garbage can hold a tick up.

Sockets: Unix datagram sockets in Linux's abstract namespace, named after the aggregator's log socket
``NAME``: ``NAME.tune`` (the aggregator's) and ``NAME.tune.<agent id>`` (each agent loop's). An agent
takes requests only from the aggregator's address, which only the aggregator can hold while it runs.

Datagrams are small JSON objects with an ``op``:
  aggregator -> agent: ``set`` {id, key, value, tick, source}, ``cancel`` {id, reason} (a set that did not reach
  every agent is withdrawn from those it reached: all agents or none)
  agent -> aggregator: ``hello`` {agent, t0_ns, dt_ns, tick, last_tick}, ``applied`` {id, agent, key, value,
  tick, planned_tick, old}, ``refused`` {id, agent, key, reason}, ``bye`` {agent}
"""
from __future__ import annotations

import json
import math

from ..log.liveforward import abstract_address

#: a change applies this far ahead of the aggregator's estimate of the experiment's now: enough for a busy
#: machine to deliver it to every loop first (they read their socket every tick; a loaded 2-core machine
#: delays a tick by up to ~10 ms, rarely more), and little to a human at a slider
LEAD_NS = 100_000_000
MAX_DATAGRAM = 2048  # bytes; a longer datagram is malformed
READS_PER_TICK = 4  # datagrams a loop reads at most per tick
HELLO_PERIOD_NS = 1_000_000_000
HELLO_STALE_NS = 3_000_000_000  # an agent unheard of for this long is no longer running, for the aggregator


def server_address(listen: str) -> bytes:
    return abstract_address(f"{listen}.tune")


def agent_address(listen: str, agent_id: int) -> bytes:
    return abstract_address(f"{listen}.tune.{int(agent_id)}")


def encode(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def decode(data) -> dict | None:
    """The JSON object of a datagram, or None if it is not one."""
    try:
        msg = json.loads(bytes(data))
    except (ValueError, UnicodeDecodeError):
        return None
    return msg if isinstance(msg, dict) else None


def number(value) -> float | None:
    """A finite real number as a float (bools and strings are not numbers), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def check_value(tunable, value) -> tuple[float | None, str | None]:
    """``(value, None)`` if ``value`` may be applied to ``tunable`` (a config.Tunable or its dict), else
    ``(None, reason)``. The one check of a value, in the aggregator and again in each agent."""
    lo, hi = (tunable["lo"], tunable["hi"]) if isinstance(tunable, dict) else (tunable.lo, tunable.hi)
    key = tunable["key"] if isinstance(tunable, dict) else tunable.key
    v = number(value)
    if v is None:
        return None, f"{key}: expected a finite number, got {value!r}"
    if not lo <= v <= hi:
        return None, f"{key}: {v:g} is out of bounds [{lo:g}, {hi:g}]"
    return v, None


def apply_tick(now_exp_ns: int, dt_ns: int) -> int:
    """The first grid tick at or after ``now + LEAD_NS``."""
    return -(-(now_exp_ns + LEAD_NS) // dt_ns)
