"""Off-loop MCAP logging for the live 1 kHz agent: a writer process fed through a pipe.

Loop side (``AsyncLogWriter``, in the agent process)::

    log = AsyncLogWriter("run.mcap", events_topic=events_topic(2))
    ch = register_topic(log, state_topic(2))      # before the loop (may block briefly)
    ...
    # every tick, never blocks, no disk I/O:
    log.put(ch, t_ns, encode(state))              # ~1-2 us: pack into a preallocated batch buffer
    log.end_tick()                                # one non-blocking os.write of the tick's batch
    ...
    log.close()                                   # flush, finish the file, wait for the process

Writer side (``_writer_main``, in its own process): polls the pipe every
``poll_s`` (20 ms; it does not block in read, so the agent's write never has
to wake it -- that wake-up cost the agent ~25 us p50 / ~0.6 ms p99 per tick
when measured here, the plain write ~1.5 us / ~9 us), feeds a
:class:`~elsync_rt.log.writer.McapLogWriter`, closes a chunk at least every
250 ms of log time (and after ``idle_flush_s`` of wall time without data),
and finishes the file (summary + footer) on ``close()``, on EOF of the pipe
(the agent exited or was SIGKILLed: the kernel closes its end) and on
SIGTERM. SIGINT is ignored in the writer: Ctrl-C reaches the whole process
group, and the agent's own handler must be able to log its "stop" event
and then close the log.

Channel: an anonymous pipe, the agent's end non-blocking, enlarged with
``F_SETPIPE_SZ`` (default 1 MiB, ~0.5-1 s of a 1 kHz agent's log; capped by
/proc/sys/fs/pipe-max-size). Frames are ``u32 length, u8 kind, ...``;
a message frame is ``u16 channel, u64 log_time_ns, data``. ``end_tick``
sends the whole batch in one ``os.write``; if the pipe is full the batch is
dropped and its messages counted in ``dropped``; a partial write keeps the
remainder and sends it first next tick (frames are never split or lost
half-way). The cumulative drop count travels to the writer in the next batch
that gets through, so the writer knows it even if the agent is killed; at the
end it logs one ``log_dropped`` event on ``events_topic``.

Rows (:mod:`elsync_rt.log.rows`): a channel registered with a
:class:`~elsync_rt.log.rows.RowLayout` (``add_row_topic``/``add_row_channel``,
or ``rows.register_row_topic``) also takes messages as rows of float64, so a
compiled tick can log by filling a preallocated block and the loop makes one
call per tick::

    lay = state_layout(2, 2, 2)                        # t, q[2], e[2], ef[2], tau[2]: width 9
    cs = register_row_topic(log, state_topic(2), lay)  # before the loop
    ch = np.zeros(8, np.int64); tn = np.zeros(8, np.int64); rows = np.zeros((8, 32))
    ...
    # the compiled tick: ch[i] = cs; tn[i] = t_ns; rows[i, lay.offset("q"):...] = q; ...; returns n
    log.put_rows(ch, tn, rows, n)                      # one frame for the n rows
    log.end_tick()

``put_row(channel_id, log_time_ns, row)`` queues a single row (exactly the
layout's width) for the odd message outside the block.

A rows frame is ``u32 length, u8 kind, u32 n, u32 width, i64 channel[n],
i64 log_time_ns[n], f64 row[n][width]`` (``width``: the block's W, copied in
one piece, or the widest layout among the n rows if that is at most half of W;
the slots past a row's own layout are ignored); the writer process
turns row i into ``layout.encode(row)`` -- the bytes ``encode(dict)`` gives --
and writes it as an ordinary message on channel i with log time i, in block
order and in order with the ``put`` calls around it. The layout travels to the
writer once, in a ``K_LAYOUT`` control frame after the channel's.

Start method: **spawn**. The writer gets exactly the read end of its pipe
(multiprocessing passes only the fds it pickles), so it sees EOF as soon as
the agent dies; with fork it would inherit the write end of its own pipe
(unless closed by hand) and of every other pipe and socket of the agent --
a second AsyncLogWriter's child would then keep the first one's pipe open
and the first writer would never see EOF. Fork is also unsafe in a process
with threads (UDP receiver, device callback threads, the compiler's thread pool;
deprecated by CPython 3.12 for that reason) and copies a large, possibly
mlock'ed, heap. The price is ~0.2-0.5 s of start-up (a fresh interpreter
importing numpy), paid once before the loop, and the usual spawn rule that
the main script must be import-safe (``if __name__ == "__main__":``).
``start_method="fork"`` remains available.

The writer process lowers its priority (``nice``), drops SCHED_FIFO if it
inherited it, and optionally pins itself to ``cpus`` so it never competes
with the loop's core.

Live view (``live="name"``, :mod:`elsync_rt.live`): the writer process also hands
every schema, channel and message it writes to the live aggregator listening on
that abstract Unix socket, without ever waiting for it (``log.liveforward``): what
does not fit is dropped there and counted, the file is written exactly as without
it, and the counts end the log in a ``live_dropped`` event.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import select
import signal
import struct
import sys
import time
import traceback
from typing import Mapping, Optional, Sequence

import numpy as np

from .encode import encode
from .rows import RowLayout

__all__ = ["AsyncLogWriter"]

K_MSG = 0
K_SCHEMA = 1
K_CHANNEL = 2
K_FLUSH = 3
K_DROPPED = 4
K_CLOSE = 5
K_LAYOUT = 6  # [channel id, RowLayout.spec()] (JSON), after that channel's K_CHANNEL
K_ROWS = 7  # a block of rows, see the module docstring

# frame: u32 length of what follows, u8 kind; message: u16 channel, u64 log_time
_FMSG = struct.Struct("<IBHQ")
_FMSG_HDR = _FMSG.size  # 15
_FHDR = struct.Struct("<IB")
_FDROP = struct.Struct("<IBQQ")  # cumulative dropped messages, dropped batches
_U32 = struct.Struct("<I")
_FROWS = struct.Struct("<IBII")  # length, kind, n rows, width (float64 slots per row sent)
_FROWS_HDR = _FROWS.size  # 13
ROWS_HEADER_BYTES = _FROWS_HDR  # a K_ROWS frame's header (the compiled loop writes frames too: runtime.loop)
_F64 = np.dtype(np.float64)
_I64DT = np.dtype("<i8")
_ROW1 = struct.Struct("<qq")  # one row's channel id and log time


def _as_count(n, channel_ids) -> int:
    """Rows a rejected put_rows call counts: n if it is a count, else the ids' length, else 1."""
    if n is None:
        try:
            n = len(channel_ids)
        except TypeError:
            n = 1
    return n if isinstance(n, int) and n > 0 else 1


F_SETPIPE_SZ = 1031
F_GETPIPE_SZ = 1032


def _set_pipe_size(fd: int, size: int) -> int:
    """Try to set the pipe buffer to ``size`` bytes; returns the size in force."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - non-POSIX
        return 0
    want = max(4096, int(size))
    for s in (want, min(want, _pipe_max())):
        try:
            return fcntl.fcntl(fd, F_SETPIPE_SZ, s)
        except OSError:
            continue
    try:
        return fcntl.fcntl(fd, F_GETPIPE_SZ)
    except OSError:
        return 0


def _pipe_max() -> int:
    try:
        with open("/proc/sys/fs/pipe-max-size") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 1 << 20


class AsyncLogWriter:
    """Loop-side handle of an MCAP writer process.

    Parameters
    ----------
    path : str
        The MCAP file the writer process creates.
    pipe_size : int
        Requested pipe buffer in bytes (F_SETPIPE_SZ; the kernel rounds up to
        a power-of-two number of pages, minimum one page). ``self.pipe_size``
        is the size granted.
    max_batch : int
        Bytes one tick's batch may hold; ``put`` beyond it drops (counted).
    events_topic : str | None
        Topic of the ``log_dropped`` event written at the end if anything was
        dropped (registered with the events schema if the agent did not);
        default "/log/events".
    start_method : "spawn" | "fork"
    nice, cpus : priority increment and CPU set of the writer process.
    poll_s : the writer process reads the pipe every ``poll_s`` seconds (it
        does not block in read, see ``_writer_main``); the pipe must hold
        that long of log: 1 MiB is ~0.5 s at 2 kB per tick.
    idle_flush_s : the writer closes its open chunk after this much wall
        time without new data (bounds loss if the writer is killed while idle).
    start_timeout_s : the constructor waits until the writer process has
        created the file (``OSError`` with the reason if it cannot), so that
        the loop never starts before the writer reads.
    control_timeout_s : how long blocking calls (``add_*``, ``flush``,
        ``close``) wait for pipe space before giving up.
    live : name of a live aggregator's abstract Unix socket (``elsync_rt.live``)
        the writer process forwards every message to; None: no live view.
    **writer_kwargs : passed to McapLogWriter (chunk_size, chunk_span_ns,
        compression, profile, ...).

    Attributes updated on the loop side: ``dropped`` (messages),
    ``dropped_batches``, ``sent`` (messages handed to the pipe), ``alive``.
    """

    def __init__(
        self,
        path,
        *,
        pipe_size: int = 1 << 20,
        max_batch: int = 256 * 1024,
        events_topic: Optional[str] = None,
        start_method: str = "spawn",
        nice: int = 10,  # it JSON-encodes the loop's rows (~20 % of a core per agent at 1 kHz): yield to the loops
        cpus: Optional[Sequence[int]] = None,
        idle_flush_s: float = 0.5,
        poll_s: float = 0.02,
        start_timeout_s: float = 30.0,
        control_timeout_s: float = 10.0,
        live: Optional[str] = None,
        **writer_kwargs,
    ) -> None:
        self.path = os.fspath(path)
        self.dropped = 0
        self.dropped_batches = 0
        self.sent = 0
        self.rejected = 0  # put() calls with an invalid channel id / negative time; rows likewise (per row)
        self.alive = True
        self._closed = False
        self._timeout = float(control_timeout_s)
        self._n_schemas = 0
        self._n_channels = 0
        self._schema_keys: dict = {}
        self._topics: dict = {}
        self._reported_drops = 0
        self._row_layouts: dict = {}  # channel id -> RowLayout
        self._row_widths: dict = {}  # channel id -> layout width (the hot path's check)
        self._block = None  # put_rows' bound block: the arrays, their views, W, rows (see _bind_block)

        self._cap = int(max_batch)
        self._buf = bytearray(self._cap)
        self._view = memoryview(self._buf)
        self._pos = 0
        self._count = 0
        self._pending = b""  # remainder of a partially written batch

        ctx = mp.get_context(start_method)
        r_conn, w_conn = ctx.Pipe(duplex=False)
        self._w_conn = w_conn  # keeps the fd open
        self._fd = w_conn.fileno()
        self.pipe_size = _set_pipe_size(self._fd, pipe_size)
        st_r, st_w = ctx.Pipe(duplex=False)  # writer -> agent: "ok" once the file is open
        self.process = ctx.Process(
            target=_writer_main,
            name="elsync-log-writer",
            args=(r_conn, st_w, self.path, dict(writer_kwargs), events_topic, float(idle_flush_s),
                  float(poll_s), int(nice), list(cpus) if cpus is not None else None, live),
            daemon=False,
        )
        self.process.start()
        r_conn.close()  # only the child reads; a dead child then gives EPIPE here
        st_w.close()
        os.set_blocking(self._fd, False)
        atexit.register(self.close)
        try:
            if not st_r.poll(start_timeout_s):
                raise TimeoutError(f"log writer process did not start within {start_timeout_s} s")
            status = st_r.recv_bytes()
        except EOFError:
            status = b"log writer process exited during start-up"
        except BaseException:
            self._abort()
            raise
        finally:
            st_r.close()
        if status != b"ok":
            self._abort()
            raise OSError(f"cannot start the log writer for {self.path}: {status.decode(errors='replace')}")

    def _abort(self) -> None:
        self._closed = True
        self.alive = False
        try:
            atexit.unregister(self.close)
        except Exception:  # pragma: no cover
            pass
        try:
            self._w_conn.close()
        except OSError:
            pass
        self.process.join(5)
        if self.process.exitcode is None:
            self.process.kill()
            self.process.join(5)

    # ---------------------------------------------------------- registration
    def add_schema(self, name: str, schema, encoding: str = "jsonschema") -> int:
        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        payload = encode([name, encoding, bytes(data).decode("utf-8")])
        self._control(K_SCHEMA, payload)
        self._n_schemas += 1
        self._schema_keys[(name, bytes(data))] = self._n_schemas
        return self._n_schemas

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "json",
                    metadata: Optional[Mapping[str, str]] = None) -> int:
        if schema_id != 0 and not (1 <= schema_id <= self._n_schemas):
            raise ValueError(f"unknown schema id {schema_id}")
        payload = encode([topic, schema_id, message_encoding, dict(metadata or {})])
        self._control(K_CHANNEL, payload)
        self._n_channels += 1
        self._topics[topic] = self._n_channels
        return self._n_channels

    def add_topic(self, topic: str, schema_name: str, schema, metadata=None) -> int:
        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        sid = self._schema_keys.get((schema_name, bytes(data)))
        if sid is None:
            sid = self.add_schema(schema_name, data)
        return self.add_channel(topic, sid, metadata=metadata)

    def add_row_channel(self, topic: str, schema_id: int, layout: RowLayout,
                        metadata: Optional[Mapping[str, str]] = None) -> int:
        """``add_channel`` for a channel that also takes rows (``put_rows``/``put_row``) of ``layout``."""
        if not isinstance(layout, RowLayout):
            raise TypeError(f"layout must be a RowLayout, got {type(layout).__name__}")
        cid = self.add_channel(topic, schema_id, "json", metadata)
        self._control(K_LAYOUT, encode([cid, layout.spec()]))
        self._row_layouts[cid] = layout
        self._row_widths[cid] = layout.width
        return cid

    def add_row_topic(self, topic: str, schema_name: str, schema, layout: RowLayout, metadata=None) -> int:
        """``add_topic`` for a row channel (schema registered once per name and content)."""
        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        sid = self._schema_keys.get((schema_name, bytes(data)))
        if sid is None:
            sid = self.add_schema(schema_name, data)
        return self.add_row_channel(topic, sid, layout, metadata=metadata)

    def row_layout(self, channel_id: int) -> Optional[RowLayout]:
        return self._row_layouts.get(channel_id)

    @property
    def channels(self) -> dict:
        return dict(self._topics)

    # -------------------------------------------------------------- hot path
    def put(self, channel_id: int, log_time_ns: int, data: bytes) -> bool:
        """Queue one encoded message for this tick. Never blocks; False if dropped."""
        off = self._pos
        n = len(data)
        end = off + _FMSG_HDR + n
        if end > self._cap:
            self.dropped += 1
            return False
        try:
            _FMSG.pack_into(self._buf, off, n + 11, K_MSG, channel_id, log_time_ns)
        except struct.error:
            self.rejected += 1
            return False
        self._view[off + _FMSG_HDR:end] = data
        self._pos = end
        self._count += 1
        return True

    def put_obj(self, channel_id: int, log_time_ns: int, obj) -> bool:
        """``put(channel_id, log_time_ns, encode(obj))``."""
        return self.put(channel_id, log_time_ns, encode(obj))

    def put_rows(self, channel_ids, log_times_ns, rows, n: Optional[int] = None) -> int:
        """Queue rows ``0..n-1`` of a block as n messages, in order. Never blocks; returns the rows queued.

        ``channel_ids``: int64[>= n], each a row channel; ``log_times_ns``: int64[>= n], each >= 0;
        ``rows``: C-contiguous float64[>= n, W], row i holding the message in its channel's layout in
        ``rows[i, :layout.width]`` (``W`` >= that width; slots past it are not read). ``n`` defaults to
        the block's length. A row whose channel is not a row channel, whose layout is wider than ``W``, or
        whose time is negative is left out and counted in ``rejected``; the others go ahead. A malformed
        block (rows not 2-D C-contiguous float64, ids/times not 1-D integer, fewer than n entries) rejects
        all n. If the tick's batch has no room for the frame, the rows are counted in ``dropped``.

        Pass the same three arrays every tick: the first call binds byte views of them (kept, with a
        reference to the arrays), later calls copy from those views without any numpy call (one costs
        ~0.3-0.7 us on the 2-CPU VM here: slicing with numpy made this call ~9 us for 3 rows, the views
        2-4 us in a tight loop). New arrays are bound anew (~5 us); integer arrays of another dtype, non-contiguous ones
        or lists are converted (copied) on every call.
        """
        b = self._block
        if b is None or b[0] is not channel_ids or b[1] is not log_times_ns or b[2] is not rows:
            b = self._bind_block(channel_ids, log_times_ns, rows)
            if b is None:
                self.rejected += _as_count(n, channel_ids)
                return 0
        _a, _b, _c, ch, tn, ch_b, tn_b, rows_b, cap, n_max = b
        if n is None:
            n = n_max
        elif not 0 <= n <= n_max:
            self.rejected += _as_count(n, channel_ids)
            return 0
        if n == 0:
            return 0
        widths = self._row_widths
        wmax = 0
        bad = False
        for i in range(n):  # ~0.1 us a row: the one per-row Python step of the hot path
            w = widths.get(ch[i])
            if w is None or w > cap or tn[i] < 0:
                bad = True
            elif w > wmax:
                wmax = w
        if bad:  # rare: keep the good rows only
            keep = [i for i in range(n) if widths.get(ch[i], cap + 1) <= cap and tn[i] >= 0]
            self.rejected += n - len(keep)
            if not keep:
                return 0
        else:
            keep = None
        k = n if keep is None else len(keep)
        # width sent: the block's W if the widest row fills (nearly) all of it -- one copy; else wmax per row
        full = keep is None and 2 * wmax > cap
        wd = cap if full else wmax
        off = self._pos
        p = off + _FROWS_HDR
        end = p + 16 * k + 8 * k * wd
        if end > self._cap:
            self.dropped += k
            return 0
        _FROWS.pack_into(self._buf, off, end - off - 4, K_ROWS, k, wd)
        view = self._view
        if keep is None:
            view[p:p + 8 * k] = ch_b[:8 * k]
            p += 8 * k
            view[p:p + 8 * k] = tn_b[:8 * k]
            p += 8 * k
            if full:
                view[p:end] = rows_b[:8 * k * cap]
            else:
                step, sz = 8 * cap, 8 * wd
                for i in range(k):
                    view[p:p + sz] = rows_b[i * step:i * step + sz]
                    p += sz
        else:
            struct.pack_into(f"<{k}q", self._buf, p, *[ch[i] for i in keep])
            p += 8 * k
            struct.pack_into(f"<{k}q", self._buf, p, *[tn[i] for i in keep])
            p += 8 * k
            step, sz = 8 * cap, 8 * wd
            for i in keep:
                view[p:p + sz] = rows_b[i * step:i * step + sz]
                p += sz
        self._pos = end
        self._count += k
        return k

    def _bind_block(self, channel_ids, log_times_ns, rows):
        """Validate a block and make the views put_rows copies from; cache it if no conversion was needed.
        None if the block is malformed."""
        try:
            if rows.dtype != _F64 or rows.ndim != 2 or not rows.flags.c_contiguous:
                return None
            ch = np.asarray(channel_ids)
            tn = np.asarray(log_times_ns)
            if ch.ndim != 1 or tn.ndim != 1 or ch.dtype.kind not in "iu" or tn.dtype.kind not in "iu":
                return None
            exact = ch is channel_ids and tn is log_times_ns and ch.dtype == _I64DT and tn.dtype == _I64DT \
                and ch.flags.c_contiguous and tn.flags.c_contiguous
            if not exact:
                ch = np.ascontiguousarray(ch, dtype=_I64DT)
                tn = np.ascontiguousarray(tn, dtype=_I64DT)
            ch_b, tn_b = memoryview(ch).cast("B"), memoryview(tn).cast("B")
            rows_b = memoryview(rows).cast("B") if rows.size else memoryview(b"")
        except (AttributeError, TypeError, ValueError, OverflowError):
            return None
        n_max = min(ch.shape[0], tn.shape[0], rows.shape[0])
        b = (channel_ids, log_times_ns, rows, memoryview(ch), memoryview(tn), ch_b, tn_b, rows_b,
             int(rows.shape[1]), n_max)
        if exact:
            self._block = b
        return b

    def put_row(self, channel_id: int, log_time_ns: int, row) -> bool:
        """Queue one row (C-contiguous float64[layout.width] exactly) on a row channel. Never blocks; False if
        rejected (not a row channel, wrong width or dtype, negative time: counted in ``rejected``) or dropped.
        For the odd message outside the tick's block; a block goes through ``put_rows``."""
        w = self._row_widths.get(channel_id)
        try:
            ok = (w is not None and 0 <= log_time_ns < 1 << 63 and row.ndim == 1 and row.shape[0] == w
                  and row.dtype == _F64 and row.flags.c_contiguous)
        except (AttributeError, TypeError):
            ok = False
        if not ok:
            self.rejected += 1
            return False
        off = self._pos
        p = off + _FROWS_HDR + 16
        end = p + 8 * w
        if end > self._cap:
            self.dropped += 1
            return False
        _FROWS.pack_into(self._buf, off, end - off - 4, K_ROWS, 1, w)
        _ROW1.pack_into(self._buf, off + _FROWS_HDR, channel_id, log_time_ns)
        if w:
            self._view[p:end] = memoryview(row).cast("B")
        self._pos = end
        self._count += 1
        return True

    def end_tick(self) -> bool:
        """Send this tick's batch with one non-blocking write. False if (part of) it was dropped."""
        if self._pending:
            k = self._try_write(self._pending)
            if k < len(self._pending):
                self._pending = self._pending[k:]
                if self._count:
                    self.dropped += self._count
                    self.dropped_batches += 1
                self._pos = 0
                self._count = 0
                return False
            self._pending = b""
        if self.dropped != self._reported_drops and self._pos + _FDROP.size <= self._cap:
            _FDROP.pack_into(self._buf, self._pos, _FDROP.size - 4, K_DROPPED, self.dropped,
                             self.dropped_batches)
            self._pos += _FDROP.size
            report = self.dropped
        else:
            report = None
        n = self._pos
        if n == 0:
            return True
        return self._written(n, self._try_write(self._view[:n]), report)

    def _written(self, n: int, k: int, report) -> bool:
        """The batch's first ``k`` of ``n`` bytes went into the pipe: count it sent, or dropped if none did."""
        ok = True
        if k == 0:
            self.dropped += self._count
            self.dropped_batches += 1
            ok = False
        else:
            if k < n:
                self._pending = bytes(self._view[k:n])  # rare: partial write of a large batch
            self.sent += self._count
            if report is not None:
                self._reported_drops = report
        self._pos = 0
        self._count = 0
        return ok

    # ------------------------------------------------- a loop in compiled code
    def loop_buffer(self):
        """``(pipe fd, batch buffer as uint8, capacity)`` for a loop in compiled code that writes each tick's
        ``K_ROWS`` frame into the buffer from offset 0 and the pipe itself (``runtime.loop``), or None
        while anything is left for ``end_tick``: a batch begun, a partial write, a drop not yet reported,
        the writer process gone. Its successful batches are counted with ``loop_sent``, any other with
        ``loop_finish``."""
        if self._closed or not self.alive or self._pos or self._count or self._pending \
                or self.dropped != self._reported_drops:
            return None
        return self._fd, np.frombuffer(self._buf, dtype=np.uint8), self._cap

    def loop_sent(self, messages: int) -> None:
        """Messages the compiled loop's whole writes carried."""
        self.sent += int(messages)

    def loop_finish(self, n: int, messages: int, written: int) -> bool:
        """A batch of ``messages`` in the buffer's first ``n`` bytes, of which the compiled loop's write took
        ``written`` (-1: an error): what ``end_tick`` does after its write; on an error ``end_tick`` itself,
        which writes again and tells a full pipe (dropped) from a gone reader."""
        self._pos, self._count = int(n), int(messages)
        if written < 0:
            return self.end_tick()
        return self._written(self._pos, int(written), None)

    def _try_write(self, data) -> int:
        if not self.alive:
            return 0
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0
        except (BrokenPipeError, OSError):
            self.alive = False  # writer process gone; everything from now on is dropped
            return 0

    # ------------------------------------------------------- blocking sends
    def _write_all(self, data) -> None:
        mv = memoryview(data)
        deadline = time.monotonic() + self._timeout
        while len(mv):
            if not self.alive:
                raise BrokenPipeError("log writer process is gone")
            try:
                k = os.write(self._fd, mv)
                mv = mv[k:]
                continue
            except BlockingIOError:
                pass
            except (BrokenPipeError, OSError):
                self.alive = False
                raise
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("log writer process does not read its pipe")
            select.select([], [self._fd], [], min(left, 0.1))

    def _send_batch_blocking(self) -> None:
        """Deliver pending bytes and the current batch (not counted as dropped)."""
        if self._pending:
            self._write_all(self._pending)
            self._pending = b""
        if self.dropped != self._reported_drops and self._pos + _FDROP.size <= self._cap:
            _FDROP.pack_into(self._buf, self._pos, _FDROP.size - 4, K_DROPPED, self.dropped,
                             self.dropped_batches)
            self._pos += _FDROP.size
            self._reported_drops = self.dropped
        if self._pos:
            self._write_all(self._view[:self._pos])
            self.sent += self._count
        self._pos = 0
        self._count = 0

    def _control(self, kind: int, payload: bytes = b"") -> None:
        if self._closed:
            raise ValueError("AsyncLogWriter is closed")
        self._send_batch_blocking()
        self._write_all(_FHDR.pack(len(payload) + 1, kind) + payload)

    def flush(self) -> None:
        """Send what is queued and ask the writer to close its chunk (not for the loop: may block)."""
        self._control(K_FLUSH)

    # ---------------------------------------------------------------- close
    def close(self, timeout: Optional[float] = None) -> Optional[int]:
        """Send everything, let the writer finish the file, wait for it. Idempotent.

        Returns the writer process's exit code (0 = file finished), or None if
        it did not exit within ``timeout`` (default control_timeout_s + 20 s).
        """
        if self._closed:
            return self.process.exitcode
        self._closed = True
        try:
            atexit.unregister(self.close)
        except Exception:  # pragma: no cover
            pass
        try:
            if self.alive:
                self._send_batch_blocking()
                self._write_all(_FHDR.pack(1 + 16, K_CLOSE) + struct.pack("<QQ", self.dropped,
                                                                            self.dropped_batches))
        except (OSError, TimeoutError) as exc:
            print(f"elsync log: could not send the end of the log to the writer: {exc}", file=sys.stderr)
        finally:
            try:
                self._w_conn.close()  # EOF for the writer in any case
            except OSError:
                pass
        self.process.join(self._timeout + 20.0 if timeout is None else timeout)
        if self.dropped:
            print(f"elsync log: {self.dropped} messages dropped ({self.dropped_batches} ticks) "
                  f"writing {self.path}", file=sys.stderr)
        return self.process.exitcode

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "AsyncLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ======================================================================
# writer process
# ======================================================================
def _writer_main(r_conn, status_conn, path, writer_kwargs, events_topic, idle_flush_s, poll_s, nice, cpus,
                 live=None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    stop = []

    def _on_term(signum, frame):  # finish the file at the next poll (never mid-write)
        stop.append(signum)

    signal.signal(signal.SIGTERM, _on_term)
    try:
        if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError):
            pass

    from .schema import event, schema_for_topic
    from .writer import McapLogWriter

    fd = r_conn.fileno()
    try:
        w = McapLogWriter(path, **writer_kwargs)
    except BaseException as exc:
        status_conn.send_bytes(f"{type(exc).__name__}: {exc}".encode())
        status_conn.close()
        sys.exit(1)
    tee = None
    if live:
        try:  # the live view must never stop the log: without it, log as before
            from .liveforward import LiveForwarder, LiveTee

            w = tee = LiveTee(w, LiveForwarder(live), events_topic)
        except Exception:  # noqa: BLE001
            traceback.print_exc()
    status_conn.send_bytes(b"ok")
    status_conn.close()
    dropped = 0
    dropped_batches = 0
    last_t = 0
    broken_tail = 0
    exit_code = 0
    buf = bytearray()
    layouts: dict = {}  # channel id -> RowLayout, from K_LAYOUT frames
    try:
        os.set_blocking(fd, False)
        idle_since = time.monotonic()
        eof = False
        while not eof:
            # Poll instead of blocking in read(): a reader blocked on the pipe is woken by
            # every os.write of the agent, which then pays a context switch (tens of us,
            # up to ~0.6 ms p99 measured here) inside its tick. Polling every poll_s
            # keeps the agent's end_tick at one plain write.
            got = False
            while True:
                try:
                    chunk = os.read(fd, 1 << 20)
                except BlockingIOError:
                    break
                except InterruptedError:  # pragma: no cover - PEP 475 retries
                    continue
                if not chunk:
                    eof = True
                    broken_tail = len(buf)
                    break  # EOF: the agent closed its end or died
                got = True
                buf += chunk
                p, last_t, info = _consume(buf, w, last_t, layouts)
                if p:
                    del buf[:p]
                if info is not None:
                    kind, a, b = info
                    dropped, dropped_batches = max(dropped, a), max(dropped_batches, b)
                    if kind == K_CLOSE:
                        eof = True
                        break
            if tee is not None:
                _pump(tee)
            if stop:
                break  # SIGTERM: finish with what has arrived
            now = time.monotonic()
            if got:
                idle_since = now
            elif w.open_chunk_bytes and now - idle_since >= idle_flush_s:
                w.flush()  # idle: put the open chunk on disk
            if not eof:
                time.sleep(poll_s)
        if dropped or broken_tail or _BAD[0]:
            topic = events_topic or "/log/events"
            cid = w.channels.get(topic)
            if cid is None:
                name, sch = schema_for_topic("/agent/0/events")
                cid = w.add_topic(topic, name, sch)
            w.write(cid, last_t, encode(event(last_t * 1e-9, "log_dropped", {
                "dropped": dropped, "ticks": dropped_batches, "incomplete_bytes_at_eof": broken_tail,
                "unknown_channel": _BAD[0]})))
        if tee is not None:
            tee.event("live_dropped", tee.fwd.stats(), final=True)  # always: the stream's account of itself
            _pump(tee)
            tee.fwd.close()
    except BaseException:
        exit_code = 1
        traceback.print_exc()
    finally:
        try:
            w.close()
        except BaseException:
            exit_code = 1
            traceback.print_exc()
    if exit_code:
        sys.exit(exit_code)


def _pump(tee) -> None:
    """Forward what the live tee queued; a fault of the live view is printed, never passed to the log."""
    try:
        tee.pump()
    except Exception:  # noqa: BLE001
        traceback.print_exc()


_BAD = [0]  # messages with an unregistered channel id (writer process only); rows without a layout too


def _consume(buf: bytearray, w, last_t: int, layouts: Optional[dict] = None):
    """Apply every complete frame in buf; returns (bytes consumed, last log time, control info).

    ``layouts``: the writer's channel id -> RowLayout map, filled by K_LAYOUT frames, used by K_ROWS."""
    if layouts is None:
        layouts = {}
    n = len(buf)
    p = 0
    unpack_hdr = _FHDR.unpack_from
    unpack_msg = _FMSG.unpack_from
    write = w.write
    mv = memoryview(buf)
    info = None
    try:
        while p + 5 <= n:
            length, kind = unpack_hdr(buf, p)
            end = p + 4 + length
            if end > n:
                break
            if kind == K_MSG:
                _l, _k, cid, t = unpack_msg(buf, p)
                try:
                    write(cid, t, mv[p + _FMSG_HDR:end])
                except (IndexError, AttributeError):  # unregistered channel id: skip it
                    if cid == 0 or cid >= len(w.channels) + 1:
                        _BAD[0] += 1
                    else:  # pragma: no cover - a real bug
                        raise
                if t > last_t:
                    last_t = t
            elif kind == K_ROWS:
                _l, _k, nr, wd = _FROWS.unpack_from(buf, p)
                q = p + _FROWS_HDR
                ids = struct.unpack_from(f"<{2 * nr}q", buf, q)
                q += 16 * nr
                # one tolist for the block (the array, a view of buf, dies at once: buf stays resizable)
                vals = np.frombuffer(buf, dtype="<f8", count=nr * wd, offset=q).tolist() if nr * wd else []
                for i in range(nr):
                    cid, t = ids[i], ids[nr + i]
                    lay = layouts.get(cid)
                    if lay is None or lay.width > wd:  # the loop side checks this; a bad frame must not kill us
                        _BAD[0] += 1
                        continue
                    write(cid, t, encode(lay.dict_from_list(vals[i * wd:i * wd + lay.width])))
                    if t > last_t:
                        last_t = t
            elif kind == K_LAYOUT:
                cid, spec = _loads(mv[p + 5:end])
                layouts[int(cid)] = RowLayout.from_spec(spec)
            elif kind == K_SCHEMA:
                name, enc, data = _loads(mv[p + 5:end])
                w.add_schema(name, data.encode("utf-8"), encoding=enc)
            elif kind == K_CHANNEL:
                topic, sid, menc, md = _loads(mv[p + 5:end])
                w.add_channel(topic, sid, message_encoding=menc, metadata=md)
            elif kind == K_FLUSH:
                w.flush()
            elif kind == K_DROPPED:
                _l, _k, a, b = _FDROP.unpack_from(buf, p)
                info = (K_DROPPED, a, b) if info is None or info[0] != K_CLOSE else info
            elif kind == K_CLOSE:
                a, b = struct.unpack_from("<QQ", buf, p + 5)
                p = end
                info = (K_CLOSE, a, b)
                break
            else:
                raise ValueError(f"bad frame kind {kind} in the log pipe")
            p = end
    finally:
        mv.release()
    return p, last_t, info


def _loads(b):
    import orjson
    return orjson.loads(bytes(b))
