"""Gains tuned live, the agent's side: changes taken from the live aggregator and applied at their tick.

``ParamWriter`` writes a tunable key's value into the controller's parameter arrays in place (the
numbers ``config.Tunable.targets`` names for this agent); the live loop and ``elsync replay --rerun``
both write through it, so a re-run applies a logged change exactly as the loop did.

``TuneInbox`` is the loop's end of the tuning socket (``live.tune``). Between ticks the agent calls

    inbox.poll(k, t, now_local)     take requests: each one scheduled into ``queue`` or refused
    inbox.settle()                  log the changes the compiled loop applied since the last call

and the compiled loop (``runtime.loop.apply_tuned``) writes each queued change into the tick's arena at
its tick, before the law's step, keeping the old values for ``settle`` to log. ``poll`` costs one
``poll(2)`` with zero timeout when nothing is there; otherwise it reads at most
``READS_PER_TICK`` datagrams. A request is checked again here (the sender, the key, the bounds, the tick)
and scheduled, or refused: too late (its tick has run), after the run's end, too many pending. Refusals
are logged as ``param_refused`` events (at most ``REFUSALS_LOGGED_PER_S`` a second, the rest counted);
malformed datagrams and foreign senders are counted and logged once a second. Applied changes are logged
as ``param_set`` events at the tick they took effect, with the tick's ``t_ns`` (the log time of that tick's
state message), which is what the re-run keys on.

What "at tick K" means: the new value holds for every tick the loop runs at or after experiment time
``K dt``, and for none before, on every agent. A loop that skipped tick K (an overrun: the timer loop
skips ticks it is too late for) applies it at the first tick it runs after K; its event says both
(``tick`` and ``planned_tick``).
"""
from __future__ import annotations

import os
import select
import socket

import numpy as np

from ..config import Scenario
from ..live import tune
from .loop import TQ_APPLIED, TQ_QUEUED, apply_tuned, empty_tune_queue

MAX_PENDING = 16
REFUSALS_LOGGED_PER_S = 10


class ParamWriter:
    """In-place writes of tunable keys into one agent's controller (``AgentController``, or after
    ``TickCore`` rebound it, the tick's arena: build the writer after that)."""

    def __init__(self, ctl, scen: Scenario, agent_id: int) -> None:
        slot_of_link = {l: s for s, l in enumerate(ctl.in_links)}
        arrays = {"gains": ctl.params.gains, "gamma_theta": ctl.params.gamma_theta, "k3": ctl.k3, "k4": ctl.k4}
        self.cells: dict[str, list] = {}
        for tk in scen.tunable:
            cells = []
            for tg in tk.targets_of(agent_id):
                index = (slot_of_link[tg.index[0]], tg.index[1]) if tg.array in ("k3", "k4") else tg.index
                cells.append((arrays[tg.array], index))
            self.cells[tk.key] = cells

    def offsets(self, key: str, values: np.ndarray) -> list[int]:
        """Where each number of ``key`` is in ``values`` (the tick's arena, which every cell is a view of)."""
        base = values.ctypes.data
        out = []
        for arr, index in self.cells[key]:
            idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
            at = arr.ctypes.data + int(np.dot(idx, arr.strides[:idx.shape[0]]))
            off, rem = divmod(at - base, values.itemsize)
            if rem or not 0 <= off < values.shape[0]:
                raise ValueError(f"{key}: its numbers are not in the tick's arena")
            out.append(off)
        return out

    def write(self, key: str, value: float):
        """Write ``value`` into every number of ``key``; returns the old value (a list if they differed)."""
        olds = []
        for arr, index in self.cells[key]:
            olds.append(float(arr[index]))
            arr[index] = value
        distinct = sorted(set(olds))
        return distinct[0] if len(distinct) == 1 else (olds or None)


class TuneInbox:
    """The loop's tuning socket, its pending changes and their events (the module docstring)."""

    NEVER = 1 << 62

    def __init__(self, listen: str, agent_id: int, scen: Scenario, writer: ParamWriter, log_event, *,
                 arena: np.ndarray, t0_local_ns: int, dt_ns: int, last_tick: int) -> None:
        self.agent = int(agent_id)
        self.tunable = {tk.key: tk for tk in scen.tunable}
        self.writer = writer
        self.log_event = log_event
        self.server = tune.server_address(listen)
        self.t0_local_ns, self.dt_ns, self.last_tick = int(t0_local_ns), int(dt_ns), int(last_tick)
        self.pid = os.getpid()  # a restarted agent is a new process: the aggregator sends it the values in force
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(tune.agent_address(listen, agent_id))  # OSError: the caller logs it and runs without
        self.sock.setblocking(False)
        self.poller = select.poll()
        self.poller.register(self.sock.fileno(), select.POLLIN)
        self.buf = bytearray(tune.MAX_DATAGRAM + 1)
        self.pending: list[tuple[int, int, dict]] = []  # (tick, arrival, request), in apply order
        self.due_tick = self.NEVER
        # the pending changes as the compiled loop applies them (runtime.loop.TuneQueue)
        self.arena = arena
        self.cells = {key: writer.offsets(key, arena) for key in writer.cells}
        self.queue = empty_tune_queue(MAX_PENDING, max([len(c) for c in self.cells.values()] + [1]))
        self.next_report = 0
        self.arrivals = 0
        self.counts = {"applied": 0, "refused": 0, "malformed": 0, "foreign": 0}
        self._unlogged = {"malformed": 0, "foreign": 0, "refused": 0}
        self._refusals_logged = 0

    # ------------------------------------------------------------ per tick
    def poll(self, k: int, t: float, now_local: int) -> None:
        if self.poller.poll(0):
            for _ in range(tune.READS_PER_TICK):
                try:
                    n, addr = self.sock.recvfrom_into(self.buf)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self._count("malformed")
                    break
                self._take(self.buf, n, addr, k, t)
        if now_local >= self.next_report:
            self.next_report = now_local + tune.HELLO_PERIOD_NS
            self._report(t, k)

    def apply_due(self, k: int, t_ns: int) -> None:
        """What the compiled loop does at tick ``k`` (``runtime.loop.apply_tuned``), then ``settle``."""
        apply_tuned(self.queue, self.arena, k, t_ns)
        self.settle()

    def settle(self) -> None:
        """The changes the compiled loop applied since the last call: logged as ``param_set`` at the tick each
        took effect, answered, and out of the queue."""
        q = self.queue
        n = int(q.counts[TQ_APPLIED])
        if not n:
            return
        done, self.pending = self.pending[:n], self.pending[n:]
        for i, (planned, _, req) in enumerate(done):
            key, value = req["key"], req["value"]
            olds = [float(v) for v in q.old[i, :q.n_cells[i]]]
            distinct = sorted(set(olds))
            old = distinct[0] if len(distinct) == 1 else (olds or None)
            k, t_ns = int(q.applied_tick[i]), int(q.applied_t_ns[i])
            self.counts["applied"] += 1
            self.log_event(t_ns / 1e9, "param_set", {"key": key, "value": value, "old": old, "tick": k,
                                                     "t_ns": t_ns, "planned_tick": planned, "request": req["id"],
                                                     "source": req["source"]})
            self._reply({"op": "applied", "id": req["id"], "agent": self.agent, "key": key, "value": value,
                         "tick": k, "planned_tick": planned, "old": old})
        self._sync_queue()

    def _sync_queue(self) -> None:
        """The compiled loop's queue: the pending changes, in apply order (between ticks only)."""
        q = self.queue
        for i, (tick, _, req) in enumerate(self.pending):
            cells = self.cells[req["key"]]
            q.due[i] = tick
            q.n_cells[i] = len(cells)
            q.cells[i, :len(cells)] = cells
            q.value[i] = req["value"]
        q.counts[TQ_APPLIED] = 0
        q.counts[TQ_QUEUED] = len(self.pending)
        self.due_tick = self.pending[0][0] if self.pending else self.NEVER

    # ------------------------------------------------------------ requests
    def _take(self, buf, n: int, addr, k: int, t: float) -> None:
        if addr != self.server:
            self._count("foreign")
            return
        msg = tune.decode(memoryview(buf)[:n]) if n <= tune.MAX_DATAGRAM else None
        if msg is not None and msg.get("op") == "cancel":
            return self._cancel(t, msg)
        if msg is None or msg.get("op") != "set":
            self._count("malformed")
            return
        rid, key, tick, source = msg.get("id"), msg.get("key"), msg.get("tick"), msg.get("source", "")
        if not isinstance(rid, int) or isinstance(rid, bool) or not isinstance(key, str) or \
                not isinstance(tick, int) or isinstance(tick, bool) or not isinstance(source, str):
            self._count("malformed")
            return
        req = {"id": rid, "key": key[:200], "value": msg.get("value"), "tick": tick, "source": source[:200]}
        tk = self.tunable.get(key)
        if tk is None:
            return self._refuse(t, req, f"{key}: not tunable in this run's config")
        value, why = tune.check_value(tk, req["value"])
        if why is not None:
            return self._refuse(t, req, why)
        req["value"] = value
        if tick <= k:
            return self._refuse(t, req, f"late: it arrived at tick {k}, after its tick {tick}; not applied late")
        if tick > self.last_tick:
            return self._refuse(t, req, f"its tick {tick} is after the run's last tick {self.last_tick}")
        if len(self.pending) >= MAX_PENDING:
            return self._refuse(t, req, f"{MAX_PENDING} changes are already pending")
        self.arrivals += 1
        self.pending.append((tick, self.arrivals, req))
        self.pending.sort(key=lambda p: (p[0], p[1]))
        self._sync_queue()

    def _cancel(self, t: float, msg: dict) -> None:
        """The server withdraws a pending change (another agent could not take it): drop it, say so."""
        for p in self.pending:
            if p[2]["id"] == msg.get("id"):
                self.pending.remove(p)
                self._sync_queue()
                reason = msg.get("reason")
                return self._refuse(t, p[2], f"cancelled by the live server: {reason if isinstance(reason, str) else '?'}")
        self._count("malformed")  # nothing pending by that id (applied already, or never taken)

    def _refuse(self, t: float, req: dict, reason: str) -> None:
        self.counts["refused"] += 1
        if self._refusals_logged < REFUSALS_LOGGED_PER_S:
            self._refusals_logged += 1
            self.log_event(t, "param_refused", {"key": req["key"], "value": req["value"], "tick": req["tick"],
                                                "request": req["id"], "source": req["source"], "reason": reason})
        else:
            self._unlogged["refused"] += 1
        self._reply({"op": "refused", "id": req["id"], "agent": self.agent, "key": req["key"], "reason": reason})

    def _count(self, what: str) -> None:
        self.counts[what] += 1
        self._unlogged[what] += 1

    def _report(self, t: float, k: int) -> None:
        """Once a second: the counts not logged one by one, and a hello to the aggregator."""
        left = {w: n for w, n in self._unlogged.items() if n}
        if left:
            self.log_event(t, "param_refused", {"reason": "not logged one by one", "counts": left})
            for w in left:
                self._unlogged[w] = 0
        self._refusals_logged = 0
        self._reply({"op": "hello", "agent": self.agent, "pid": self.pid, "t0_ns": self.t0_local_ns,
                     "dt_ns": self.dt_ns, "last_tick": self.last_tick, "tick": int(k)})

    # ------------------------------------------------------------ replies
    def _reply(self, msg: dict) -> None:
        try:
            self.sock.sendto(tune.encode(msg), socket.MSG_DONTWAIT, self.server)
        except (OSError, ValueError):  # no aggregator (yet, or any more), its queue full, or a NaN echoed
            pass

    def close(self, t: float) -> None:
        """At the stop: pending changes that never came are refused (and logged); bye to the aggregator."""
        for planned, _, req in self.pending:
            self._refusals_logged = 0
            self._refuse(t, req, f"the run stopped before its tick {planned}")
        self.pending.clear()
        self._sync_queue()
        left = {w: n for w, n in self._unlogged.items() if n}
        if left:
            self.log_event(t, "param_refused", {"reason": "not logged one by one", "counts": left})
        self._reply({"op": "bye", "agent": self.agent})
        self.sock.close()

    def stats(self) -> dict:
        return dict(self.counts)
