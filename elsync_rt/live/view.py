"""``elsync view LOG...``: recorded logs served on one Foxglove timeline with play, pause, seek and speed.

The logs (one per agent of a run, or a simulation's) are read with the project's reader (so a log whose
writer was killed plays up to its last complete chunk) and merged by log time; every topic becomes one
channel with its log's JSON schema (``/config``, in every agent's log, is one channel). The server
advertises the SDK's ``PlaybackControl`` and ``Time`` capabilities with the logs' time range: the
Foxglove app then shows its playback bar, and its play / pause / seek / speed requests reach
``on_playback_control_request``. While playing, a pacing loop logs every message whose log time has
come (wall time x speed since the last play or seek) and broadcasts the playback time; at the end it
broadcasts ``Ended``. It starts paused at the first message.

All messages are held in memory (the raw JSON bytes): about 0.3 kB per message, ~5000 messages per
second of a 3-agent run, i.e. ~1.5 MB per second of run.
"""
from __future__ import annotations

import signal
import threading
import time
import uuid

import numpy as np

TICK_S = 0.01  # pacing period of the player loop
MAX_PER_TICK = 50_000  # messages logged per pacing period at most (a huge speed stays responsive)


class Timeline:
    """The merged messages of ``paths``: ``times`` (sorted int64 ns), ``chan`` (topic index), ``raw``."""

    def __init__(self, paths) -> None:
        from ..log.encode import encode
        from ..log.reader import read_log

        self.topics: list[tuple[str, str, bytes]] = []  # (topic, schema name, schema JSON)
        index: dict[tuple, int] = {}
        times, chans, raws = [], [], []
        for p in paths:
            lg = read_log(str(p))
            for topic, td in lg.topics.items():
                sch = encode(td.schema) if td.schema is not None else b""
                key = (topic, td.schema_name, sch)
                if key not in index:
                    index[key] = len(self.topics)
                    self.topics.append(key)
                times.append(np.asarray(td.log_time_ns, dtype=np.int64))
                chans.append(np.full(len(td.raw), index[key], dtype=np.int32))
                raws.extend(td.raw)
        if not raws:
            raise ValueError("the logs hold no messages")
        t = np.concatenate(times)
        order = np.argsort(t, kind="stable")
        self.times = t[order]
        self.chan = np.concatenate(chans)[order]
        self.raw = [raws[i] for i in order.tolist()]
        self.start_ns = int(self.times[0])
        self.end_ns = int(self.times[-1])

    def __len__(self) -> int:
        return len(self.raw)


class Player:
    """Playback state and pacing over a :class:`Timeline` (thread-safe: the SDK calls from its thread)."""

    def __init__(self, timeline: Timeline, log_fn, speed: float = 1.0) -> None:
        self.tl = timeline
        self.log_fn = log_fn  # log_fn(topic index, raw, log_time_ns)
        self.lock = threading.Lock()
        self.speed = float(speed)
        self.playing = False
        self.cursor = 0  # next message to log
        self.now_ns = timeline.start_ns  # playback time
        self._anchor = (time.monotonic(), self.now_ns)
        self.ended = False

    # ------------------------------------------------------------- controls
    def play(self) -> None:
        with self.lock:
            if self.cursor >= len(self.tl):  # play after the end: from the start again
                self._seek(self.tl.start_ns)
            self.playing = True
            self.ended = False
            self._anchor = (time.monotonic(), self.now_ns)

    def pause(self) -> None:
        with self.lock:
            self._advance_clock()
            self.playing = False

    def set_speed(self, speed: float) -> None:
        with self.lock:
            if speed > 0 and np.isfinite(speed):
                self._advance_clock()
                self.speed = float(speed)
                self._anchor = (time.monotonic(), self.now_ns)

    def seek(self, t_ns: int) -> None:
        with self.lock:
            self._seek(int(t_ns))

    def _seek(self, t_ns: int) -> None:
        t_ns = min(max(t_ns, self.tl.start_ns), self.tl.end_ns)
        self.cursor = int(np.searchsorted(self.tl.times, t_ns, side="left"))
        self.now_ns = t_ns
        self.ended = False
        self._anchor = (time.monotonic(), t_ns)

    def _advance_clock(self) -> None:
        if self.playing:
            wall0, t0 = self._anchor
            self.now_ns = min(self.tl.end_ns, t0 + int((time.monotonic() - wall0) * self.speed * 1e9))

    # --------------------------------------------------------------- pacing
    def step(self) -> tuple[int, bool]:
        """Log every message that is due; returns (playback time, just ended)."""
        with self.lock:
            if not self.playing:
                return self.now_ns, False
            self._advance_clock()
            tl = self.tl
            stop = int(np.searchsorted(tl.times, self.now_ns, side="right"))
            stop = min(stop, self.cursor + MAX_PER_TICK)
            for i in range(self.cursor, stop):
                self.log_fn(int(tl.chan[i]), tl.raw[i], int(tl.times[i]))
            self.cursor = stop
            if self.cursor >= len(tl) and not self.ended:
                self.ended = True
                self.playing = False
                self.now_ns = tl.end_ns
                return self.now_ns, True
            if stop < len(tl) and self.now_ns >= tl.end_ns:
                self.now_ns = tl.end_ns
            return self.now_ns, False


def serve(paths, host: str = "127.0.0.1", port: int = 8765, *, speed: float = 1.0, on_ready=None,
          stop_event: threading.Event | None = None) -> int:
    """Serve ``paths`` until SIGINT / SIGTERM (or ``stop_event``); returns the number of messages played."""
    import foxglove
    from foxglove.websocket import (Capability, PlaybackCommand, PlaybackState, PlaybackStatus, ServerListener)

    tl = Timeline(paths)
    channels = [foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema", data=sch),
                                 message_encoding="json") for topic, name, sch in tl.topics]
    bases = [c.base for c in channels]
    played = [0]

    def log_fn(k: int, raw: bytes, t: int) -> None:
        bases[k].log(raw, t)
        played[0] += 1

    player = Player(tl, log_fn, speed=speed)

    def state(request_id, did_seek=False) -> PlaybackState:
        if player.ended:
            status = PlaybackStatus.Ended
        else:
            status = PlaybackStatus.Playing if player.playing else PlaybackStatus.Paused
        return PlaybackState(status=status, current_time=player.now_ns, playback_speed=player.speed,
                             did_seek=did_seek, request_id=request_id)

    class _Listener(ServerListener):
        def on_playback_control_request(self, req) -> PlaybackState:
            did_seek = req.seek_time is not None
            if did_seek:
                player.seek(req.seek_time)
            player.set_speed(req.playback_speed)
            if req.playback_command == PlaybackCommand.Play:
                player.play()
            elif req.playback_command == PlaybackCommand.Pause:
                player.pause()
            return state(req.request_id, did_seek)

    server = foxglove.start_server(name="elsync view", host=host, port=port, server_listener=_Listener(),
                                   capabilities=[Capability.PlaybackControl, Capability.Time],
                                   playback_time_range=(tl.start_ns, tl.end_ns), session_id=uuid.uuid4().hex)
    stop = stop_event or threading.Event()

    def _stop(signum, frame):
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    if on_ready is not None:
        on_ready(server.port, tl)
    try:
        while not stop.wait(TICK_S):
            now, ended = player.step()
            if player.playing or ended:
                server.broadcast_time(now)
            if ended:
                server.broadcast_playback_state(state(None))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        server.stop()
    return played[0]
