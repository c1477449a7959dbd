"""A minimal, fast, spec-conformant MCAP writer for JSON log messages.

Why not ``mcap.writer.Writer``: its ``add_message`` costs ~4 us (a record
dataclass, a ``RecordBuilder`` and several dicts per message). A simulation
writes ~0.5 M messages and has ~2-3 us per message for encode + write, so
this writer keeps the per-message path to one ``struct.pack_into`` into a
preallocated chunk buffer, one slice copy and two ``array.append`` calls for
the message index. Everything else (compression, index and summary records)
happens once per chunk or once per file. :meth:`McapLogWriter.write_batch`
writes the same bytes for many messages at once with a few numpy operations
per chunk instead of Python work per message (the simulator's whole log).

File layout written (MCAP spec v0, https://mcap.dev/spec)::

    Magic Header
    Schema* Channel*          (data section, outside chunks, as registered)
    ( Chunk MessageIndex* )*  (one MessageIndex per channel present in the chunk)
    DataEnd                   (data_section_crc = CRC-32 of every byte before it)
    Schema* Channel* ChunkIndex* Statistics          (summary section)
    SummaryOffset*                                   (one per summary group)
    Footer Magic              (summary_crc = CRC-32 as the spec defines it)

Chunks carry ``uncompressed_crc`` (CRC-32 of the records, or 0 if
``crc=False``; 0 means "not computed" in the spec). Messages carry
``sequence = 0`` ("not used") and ``publish_time = log_time``.

Durability: a chunk is closed and written to the OS (one unbuffered
``write``) when it reaches ``chunk_size`` bytes, when a message's log time is
``chunk_span_ns`` or more past the chunk's first message, on ``flush()`` and
on ``close()``. A writer killed at any moment therefore leaves a file whose
complete chunks are all readable (see ``elsync_rt.log.reader``); it loses at
most the open chunk. With ``fsync=True`` each chunk is also fsync'ed (power
loss), which costs milliseconds; off by default.

Log times are unsigned 64-bit integer nanoseconds (experiment time since the
common start); a negative time raises ``struct.error``.
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from array import array
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

from .encode import encode

try:  # optional compressors; both are dependencies of mcap
    import zstandard as _zstd
except ImportError:  # pragma: no cover - depends on the environment
    _zstd = None
try:
    import lz4.frame as _lz4
except ImportError:  # pragma: no cover
    _lz4 = None

__all__ = [
    "McapLogWriter",
    "MAGIC",
    "available_compressions",
    "LIBRARY",
]

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "elsync_rt.log"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

# Message record: opcode u8, record length u64, channel_id u16, sequence u32,
# log_time u64, publish_time u64, then the data (rest of the record).
_MSG = struct.Struct("<BQHIQQ")
_MSG_HDR = _MSG.size  # 31
_MSG_FIXED = _MSG_HDR - 9  # 22 bytes of content before the data
_Q = struct.Struct("<Q")
_I = struct.Struct("<I")
_H = struct.Struct("<H")
_OPLEN = struct.Struct("<BQ")
# The same message record header as a packed numpy record (31 bytes, no alignment padding), so that
# write_batch can frame a chunk's worth of records in a few array operations.
_MSG_DTYPE = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                       ("log_time", "<u8"), ("publish_time", "<u8")])
assert _MSG_DTYPE.itemsize == _MSG_HDR
_MSG_VOID = np.dtype(f"V{_MSG_HDR}")
_HDR_GAP = bytes(_MSG_HDR)  # room for a header between two messages' data, filled in afterwards
RECORD_GAP = _MSG_HDR  # bytes before each message in write_gapped's layout

if sys.byteorder != "little":  # pragma: no cover - MCAP is little-endian
    raise ImportError("elsync_rt.log.writer assumes a little-endian host")


def available_compressions() -> tuple:
    """Chunk compressions usable here ("none" always; "zstd"/"lz4" if importable)."""
    out = ["none"]
    if _zstd is not None:
        out.append("zstd")
    if _lz4 is not None:
        out.append("lz4")
    return tuple(out)


def _str(s: str) -> bytes:
    b = s.encode("utf-8")
    return _I.pack(len(b)) + b


def _map_str_str(m: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in m.items())
    return _I.pack(len(body)) + body


def _record(opcode: int, content: bytes) -> bytes:
    return _OPLEN.pack(opcode, len(content)) + content


def schema_record(schema_id: int, name: str, encoding: str, data: bytes) -> bytes:
    return _record(OP_SCHEMA, _H.pack(schema_id) + _str(name) + _str(encoding) + _I.pack(len(data)) + data)


def channel_record(channel_id: int, schema_id: int, topic: str, message_encoding: str,
                   metadata: Mapping[str, str]) -> bytes:
    return _record(OP_CHANNEL, _H.pack(channel_id) + _H.pack(schema_id) + _str(topic)
                   + _str(message_encoding) + _map_str_str(metadata))


class _NullCompressor:
    name = ""

    @staticmethod
    def compress(data) -> bytes:
        return bytes(data)


def _make_compressor(compression: str, level: Optional[int], zstd_params: Optional[Mapping] = None):
    if compression == "zstd" and _zstd is not None:
        lvl = 1 if level is None else level
        if zstd_params:
            params = _zstd.ZstdCompressionParameters.from_level(lvl, write_content_size=True, **zstd_params)
            c = _zstd.ZstdCompressor(compression_params=params)
        else:
            c = _zstd.ZstdCompressor(level=lvl, write_content_size=True)
        return _Named(c.compress, "zstd")
    if compression == "lz4" and _lz4 is not None:
        lvl = 0 if level is None else level
        return _Named(lambda data: _lz4.compress(data, compression_level=lvl), "lz4")
    if compression in ("zstd", "lz4", "none", "", None):
        return _NullCompressor()  # fall back to none when the library is missing
    raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")


class _Named:
    __slots__ = ("compress", "name")

    def __init__(self, fn, name):
        self.compress = fn
        self.name = name


_CHUNKS_IN_FLIGHT = 8  # background compression: at most this many closed chunks not yet written (~8 MiB)


class McapLogWriter:
    """Write one MCAP file of JSON messages with jsonschema schemas.

    Parameters
    ----------
    path : str | os.PathLike
        File to create (truncated if it exists).
    chunk_size : int
        Close a chunk when its uncompressed records would exceed this many
        bytes (default 1 MiB, as mcap's writer).
    chunk_span_ns : int
        Close a chunk when a message's log time is at least this far past the
        chunk's first message (default 250 ms of log time).
    compression : "zstd" | "lz4" | "none"
        Chunk compression; falls back to "none" if the module is missing
        (``self.compression`` tells which is used).
    compression_level : int | None
        zstd level (default 1: on these logs it compresses better than 3,
        to ~1/3, at ~440 MB/s = ~0.5 us per 200-byte message, vs ~190 MB/s
        for level 3) or lz4 frame level (default 0: ~580 MB/s, to ~2/3).
    zstd_params : Mapping | None
        zstd parameters over the level's (``zstandard.ZstdCompressionParameters``
        names, e.g. ``{"hash_log": 12}``).
    profile : str
        MCAP header profile string.
    crc : bool
        Compute chunk, data-section and summary CRCs (else written as 0,
        which the spec defines as "not computed").
    fsync : bool
        fsync the file after every chunk (power-loss safety; slow).
    background : bool | int
        Compress (and CRC) each closed chunk on worker threads while the caller fills the next one
        (zstd and zlib release the GIL, so other cores do it): ``True`` is one thread, an int that
        many, each with its own compressor. The file is the same, byte for byte (chunks are written
        in order), and a closed chunk reaches the OS when a later one closes (or on
        ``flush``/``close``) instead of at once. For a writer that produces far faster than real
        time (the simulator's log, where compression is half the time); off by default.

    Hot path: :meth:`write` (and :meth:`write_many`, :meth:`write_batch`). Not thread-safe.
    """

    def __init__(
        self,
        path,
        *,
        chunk_size: int = 1024 * 1024,
        chunk_span_ns: int = 250_000_000,
        compression: str = "zstd",
        compression_level: Optional[int] = None,
        profile: str = "elsync",
        library: str = LIBRARY,
        crc: bool = True,
        fsync: bool = False,
        background: bool | int = False,
        zstd_params: Optional[Mapping] = None,
    ) -> None:
        if chunk_size < 1024:
            raise ValueError("chunk_size must be >= 1024 bytes")
        if chunk_span_ns <= 0:
            raise ValueError("chunk_span_ns must be > 0")
        self.path = os.fspath(path)
        self._compressor = _make_compressor(compression, compression_level, zstd_params)
        self._compression = (compression, compression_level, zstd_params)
        self.compression = self._compressor.name or "none"
        self._chunk_size = int(chunk_size)
        self._span = int(chunk_span_ns)
        self._crc = bool(crc)
        self._fsync = bool(fsync)
        self._f = open(self.path, "wb", buffering=0)
        self._offset = 0  # bytes written to the file so far
        self._data_crc = 0
        self._closed = False
        self._pid = os.getpid()

        # chunk state
        self._buf = memoryview(bytearray(self._chunk_size + 64 * 1024))  # slice-assign via a view: ~2x faster
        self._pool = None  # background: the worker threads, the chunks in flight (in order) and free buffers
        self._pending: list = []
        self._spare: list = []
        if background:
            import threading
            from concurrent.futures import ThreadPoolExecutor

            workers = 1 if background is True else int(background)
            if workers < 1:
                raise ValueError("background must be True or a number of threads >= 1")
            self._pool = ThreadPoolExecutor(workers, thread_name_prefix="mcap-chunk")
            self._local = threading.local()  # a compressor per worker: a zstd compressor is not thread-safe
        self._limit = self._chunk_size
        self._pos = 0
        self._t_close = -1  # < 0: no message in the open chunk yet
        self._index: list = [None]  # channel id -> array('Q') of (log_time, offset) pairs

        # registries / summary
        self._schemas: list = []  # (id, name, encoding, data)
        self._channels: list = []  # (id, schema_id, topic, message_encoding, metadata)
        self._chunk_indexes: list = []  # bytes of ChunkIndex records
        self._channel_counts: dict = {}
        self._message_count = 0
        self._t_min: Optional[int] = None
        self._t_max: Optional[int] = None
        self.chunk_count = 0

        self._put(MAGIC + _record(OP_HEADER, _str(profile) + _str(library)))

    # ------------------------------------------------------------------ file
    def _put(self, data) -> None:
        """Write bytes to the file (data section), updating offset and CRC."""
        mv = memoryview(data)
        n = len(mv)
        written = 0
        while written < n:  # raw files may write short
            written += self._f.write(mv[written:])
        if self._crc:
            self._data_crc = zlib.crc32(mv, self._data_crc)
        self._offset += n

    # ------------------------------------------------------------- registry
    def add_schema(self, name: str, schema, encoding: str = "jsonschema") -> int:
        """Register a schema; ``schema`` is a jsonschema dict (or bytes). Returns its id (>= 1)."""
        self._check_open()
        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        sid = len(self._schemas) + 1
        self._schemas.append((sid, name, encoding, bytes(data)))
        self._put(schema_record(sid, name, encoding, bytes(data)))
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "json",
                    metadata: Optional[Mapping[str, str]] = None) -> int:
        """Register a channel (topic) using ``schema_id`` (0 = no schema). Returns its id (>= 1)."""
        self._check_open()
        if schema_id != 0 and not (1 <= schema_id <= len(self._schemas)):
            raise ValueError(f"unknown schema id {schema_id}")
        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError("too many channels (max 65535)")
        md = dict(metadata or {})
        self._channels.append((cid, schema_id, topic, message_encoding, md))
        self._index.append(array("Q"))
        self._channel_counts[cid] = 0
        self._put(channel_record(cid, schema_id, topic, message_encoding, md))
        return cid

    def add_topic(self, topic: str, schema_name: str, schema, metadata=None) -> int:
        """Convenience: register a schema (reusing one with the same name and data) and a channel."""
        data = schema if isinstance(schema, (bytes, bytearray)) else encode(schema)
        for sid, name, _enc, d in self._schemas:
            if name == schema_name and d == data:
                break
        else:
            sid = self.add_schema(schema_name, data)
        return self.add_channel(topic, sid, metadata=metadata)

    @property
    def channels(self) -> dict:
        """topic -> channel id."""
        return {c[2]: c[0] for c in self._channels}

    # --------------------------------------------------------------- hot path
    def write(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """Append one message (``data`` already encoded). ~0.3-0.5 us."""
        off = self._pos
        n = len(data)
        end = off + _MSG_HDR + n
        if end > self._limit or log_time_ns >= self._t_close:
            off = self._roll(log_time_ns, n)
            end = off + _MSG_HDR + n
        buf = self._buf
        _MSG.pack_into(buf, off, OP_MESSAGE, _MSG_FIXED + n, channel_id, 0, log_time_ns, log_time_ns)
        buf[off + _MSG_HDR:end] = data
        ix = self._index[channel_id]
        ix.append(log_time_ns)
        ix.append(off)
        self._pos = end

    def write_many(self, channel_id: int, log_times_ns: Iterable[int], datas: Sequence[bytes]) -> None:
        """Append many messages of one channel (same as calling :meth:`write` in a loop, less call overhead)."""
        if isinstance(log_times_ns, np.ndarray):
            log_times_ns = log_times_ns.astype(np.int64, copy=False).tolist()
        pack_into = _MSG.pack_into
        index = self._index
        ix = index[channel_id]
        buf = self._buf
        for t, data in zip(log_times_ns, datas):
            off = self._pos
            n = len(data)
            end = off + _MSG_HDR + n
            if end > self._limit or t >= self._t_close:
                off = self._roll(t, n)
                end = off + _MSG_HDR + n
                ix = index[channel_id]  # a closed chunk gets fresh index arrays
                buf = self._buf
            pack_into(buf, off, OP_MESSAGE, _MSG_FIXED + n, channel_id, 0, t, t)
            buf[off + _MSG_HDR:end] = data
            ix.append(t)
            ix.append(off)
            self._pos = end

    def write_batch(self, channel_ids, log_times_ns, datas: Sequence[bytes]) -> None:
        """Append message ``datas[k]`` on channel ``channel_ids[k]`` at ``log_times_ns[k]`` for every k in order.

        The file gets exactly the bytes of calling :meth:`write` once per message (same chunk
        boundaries, records and indexes) for ~1/2 to 1/3 of the cost without compression
        (~0.3 us per message instead of ~0.8 on the simulator's log): per chunk, the data go into
        the buffer with one ``join`` that leaves 31-byte gaps, the record headers into the gaps with
        one numpy assignment, and the message index gets one array per channel. ``channel_ids``
        and ``log_times_ns`` are sequences (or numpy arrays) of ints, or one int for all messages.
        """
        self._check_open()
        count = len(datas)
        if count:
            self._batch(channel_ids, log_times_ns, np.fromiter(map(len, datas), np.int64, count), datas, None)

    def write_gapped(self, channel_ids, log_times_ns, lengths, gapped) -> None:
        """:meth:`write_batch` of messages laid out back to back in ``gapped``, each after a gap of
        ``RECORD_GAP`` bytes (its record header goes there): message k is
        ``gapped[g_k + RECORD_GAP : g_k + RECORD_GAP + lengths[k]]`` with ``g_k`` the sum over
        earlier messages of ``RECORD_GAP + lengths``. Same bytes as :meth:`write_batch`; a chunk's
        records are one slice copy of ``gapped`` (the gap bytes are overwritten), no per-message
        object. The simulator's compiled log encoder (``log.jsonfill``) writes this layout.
        """
        self._check_open()
        lens = np.asarray(lengths, dtype=np.int64)
        if len(lens):
            if (lens < 0).any() or int(lens.sum()) + _MSG_HDR * len(lens) > len(gapped):
                raise ValueError("gapped buffer shorter than its messages")
            self._batch(channel_ids, log_times_ns, lens, None, memoryview(gapped).cast("B"))

    def _batch(self, channel_ids, log_times_ns, lens, datas, gapped) -> None:
        """Frame messages of ``lens`` bytes, from ``datas`` (a sequence of bytes) or ``gapped``, into chunks."""
        count = len(lens)
        chans = np.broadcast_to(np.asarray(channel_ids), (count,))
        times = np.broadcast_to(np.asarray(log_times_ns), (count,))
        if chans.dtype.kind not in "iu" or times.dtype.kind not in "iu":
            raise TypeError("channel ids and log times must be integers")
        if not ((chans >= 1) & (chans < len(self._index))).all():
            raise ValueError("unknown channel id")
        if times.dtype.kind == "i" and (times < 0).any():
            raise struct.error("log_time_ns must be >= 0 (unsigned 64-bit ns)")
        times = times.astype(np.uint64)
        ends = np.cumsum(lens + _MSG_HDR)  # end of record k, counted from the first record of the batch
        i = 0
        while i < count:
            if self._t_close < 0:  # empty chunk: what write() does for a chunk's first message
                self._roll(int(times[i]), int(lens[i]))
            # write() rolls at the first message whose record would end past the limit or whose log
            # time is at or past the chunk's closing time; every message before it goes into this chunk
            base = int(ends[i - 1]) if i else 0
            j = int(np.searchsorted(ends, base + self._limit - self._pos, side="right"))
            late = np.flatnonzero(times[i:j] >= self._t_close)
            if len(late):
                j = i + int(late[0])
            if j == i:
                self._close_chunk()
                continue
            rel = (ends[i:j] - lens[i:j] - _MSG_HDR) - base
            body = _HDR_GAP.join(datas[i:j]) if gapped is None else gapped[base + _MSG_HDR:int(ends[j - 1])]
            self._frame(chans[i:j], times[i:j], lens[i:j], body, rel)
            i = j

    def _frame(self, chans, times, lens, body, rel) -> None:
        """Put records into the open chunk; ``body`` is their data with a gap for each header but the
        first, ``rel`` their offsets from the chunk's current end."""
        off = self._pos
        end = off + int(rel[-1] + _MSG_HDR + lens[-1])
        self._buf[off + _MSG_HDR:end] = body
        offsets = rel + off
        hdr = np.empty(len(lens), _MSG_DTYPE)
        hdr["op"] = OP_MESSAGE
        hdr["length"] = lens + _MSG_FIXED
        hdr["channel"] = chans
        hdr["sequence"] = 0
        hdr["log_time"] = times
        hdr["publish_time"] = times
        # A view with a 31-byte item starting at every byte of the buffer puts the headers at their
        # unaligned offsets in one assignment; as opaque V31 items it is ~5x faster than as records.
        at = np.ndarray((len(self._buf) - _MSG_HDR + 1,), _MSG_VOID, self._buf, strides=(1,))
        at[offsets] = hdr.view(_MSG_VOID)
        del at
        # message index: (log_time, offset) pairs per channel, in write order
        pairs = np.empty((len(lens), 2), np.uint64)
        pairs[:, 0] = times
        pairs[:, 1] = offsets
        first = int(chans[0])
        if (chans == first).all():
            self._index[first].frombytes(pairs.tobytes())
        else:
            order = np.argsort(chans, kind="stable")
            by_channel = chans[order]
            data = pairs[order].tobytes()
            cuts = [0, *(np.flatnonzero(by_channel[1:] != by_channel[:-1]) + 1).tolist(), len(order)]
            for a, b in zip(cuts, cuts[1:]):
                self._index[int(by_channel[a])].frombytes(data[16 * a:16 * b])
        self._pos = end

    def write_obj(self, channel_id: int, log_time_ns: int, obj) -> None:
        """Encode ``obj`` with :func:`encode` and write it."""
        self.write(channel_id, log_time_ns, encode(obj))

    def _roll(self, t: int, n: int) -> int:
        """Slow path of write: close the chunk if full or its time span is over; grow the buffer."""
        if self._closed:
            raise ValueError("write to a closed McapLogWriter")
        need = _MSG_HDR + n
        if self._t_close >= 0 and (self._pos + need > self._limit or t >= self._t_close):
            self._close_chunk()
        if self._pos + need > len(self._buf):
            new = memoryview(bytearray(self._pos + need))
            new[:self._pos] = self._buf[:self._pos]
            self._buf = new
        if self._pos + need > self._limit:
            self._limit = self._pos + need  # one message larger than chunk_size: own chunk
        if self._t_close < 0:
            if t < 0:
                raise struct.error("log_time_ns must be >= 0 (unsigned 64-bit ns)")
            self._t_close = t + self._span
        return self._pos

    # ------------------------------------------------------------- chunking
    def _squeeze(self, raw):
        """(uncompressed CRC, compressed bytes) of a chunk's records; on the worker thread when ``background``."""
        ucrc = zlib.crc32(raw) if self._crc else 0
        compressor = self._compressor
        if self._pool is not None:
            compressor = getattr(self._local, "compressor", None)
            if compressor is None:
                compressor = self._local.compressor = _make_compressor(*self._compression)
        data = compressor.compress(raw)
        raw.release()
        return ucrc, data

    def _finish_pending(self, keep: int = 0) -> None:
        """Write the chunks in flight (``background``), in order, as their compression is done, until at most
        ``keep`` are left; ones already done are written too."""
        while self._pending and (len(self._pending) > keep or self._pending[0][0].done()):
            future, buf, rest = self._pending.pop(0)
            self._emit_chunk(*future.result(), *rest)
            if len(buf) == self._chunk_size + 64 * 1024:
                self._spare.append(buf)

    def _close_chunk(self) -> None:
        pos = self._pos
        if pos == 0:
            self._finish_pending()
            return
        raw = self._buf[:pos]
        rest = self._index_chunk(pos)
        if self._pool is None:
            self._emit_chunk(*self._squeeze(raw), *rest)
        else:  # it compresses while the caller fills the next chunk; a batch closes several chunks at once
            self._finish_pending(keep=_CHUNKS_IN_FLIGHT - 1)
            self._pending.append((self._pool.submit(self._squeeze, raw), self._buf, rest))
            self._buf = self._spare.pop() if self._spare else memoryview(bytearray(self._chunk_size + 64 * 1024))
        self._pos = 0
        self._t_close = -1
        self._limit = self._chunk_size
        if len(self._buf) > self._chunk_size + 64 * 1024:  # shrink after an oversized message
            self._buf = memoryview(bytearray(self._chunk_size + 64 * 1024))

    def _index_chunk(self, pos):
        """The open chunk's message indexes and time range (the indexes restart empty); counts it."""
        # message indexes and time range
        t_lo = None
        t_hi = None
        mi_parts = []
        mi_channels = []
        counts = self._channel_counts
        nmsg = 0
        for cid in range(1, len(self._index)):
            ix = self._index[cid]
            if not ix:
                continue
            pairs = np.frombuffer(ix, dtype=np.uint64).reshape(-1, 2)
            times = pairs[:, 0]
            if len(times) > 1 and bool((times[1:] < times[:-1]).any()):
                pairs = pairs[np.argsort(times, kind="stable")]
                times = pairs[:, 0]
                body = pairs.tobytes()
            else:
                body = ix.tobytes()
            lo = int(times[0])  # sorted by now
            hi = int(times[-1])
            t_lo = lo if t_lo is None or lo < t_lo else t_lo
            t_hi = hi if t_hi is None or hi > t_hi else t_hi
            k = len(pairs)
            nmsg += k
            counts[cid] += k
            mi_channels.append(cid)
            mi_parts.append(_record(OP_MESSAGE_INDEX, _H.pack(cid) + _I.pack(len(body)) + body))
            self._index[cid] = array("Q")
        if t_lo is None:
            t_lo = t_hi = 0
        if nmsg:
            self._message_count += nmsg
            self._t_min = t_lo if self._t_min is None else min(self._t_min, t_lo)
            self._t_max = t_hi if self._t_max is None else max(self._t_max, t_hi)
        return pos, t_lo, t_hi, mi_channels, mi_parts

    def _emit_chunk(self, ucrc, data, pos, t_lo, t_hi, mi_channels, mi_parts) -> None:
        """Write a chunk record and its message indexes, and note its chunk index."""
        cname = self._compressor.name.encode()
        chunk_content_len = 8 + 8 + 8 + 4 + 4 + len(cname) + 8 + len(data)
        header = (_OPLEN.pack(OP_CHUNK, chunk_content_len)
                  + struct.pack("<QQQI", t_lo, t_hi, pos, ucrc)
                  + _I.pack(len(cname)) + cname + _Q.pack(len(data)))
        chunk_start = self._offset
        chunk_length = 9 + chunk_content_len
        mi_offsets = []
        o = chunk_start + chunk_length
        for cid, part in zip(mi_channels, mi_parts):
            mi_offsets.append(_H.pack(cid) + _Q.pack(o))
            o += len(part)
        mi_length = o - chunk_start - chunk_length
        self._put(b"".join([header, data, *mi_parts]))
        if self._fsync:
            os.fsync(self._f.fileno())

        mio = b"".join(mi_offsets)
        self._chunk_indexes.append(_record(
            OP_CHUNK_INDEX,
            struct.pack("<QQQQ", t_lo, t_hi, chunk_start, chunk_length)
            + _I.pack(len(mio)) + mio + _Q.pack(mi_length) + _I.pack(len(cname)) + cname
            + _Q.pack(len(data)) + _Q.pack(pos)))
        self.chunk_count += 1

    @property
    def message_count(self) -> int:
        """Messages written so far (closed chunks + open chunk)."""
        return self._message_count + sum(len(ix) for ix in self._index[1:]) // 2

    @property
    def open_chunk_bytes(self) -> int:
        """Uncompressed bytes in the open (not yet written) chunk."""
        return self._pos

    @property
    def bytes_written(self) -> int:
        return self._offset

    # ------------------------------------------------------------ lifecycle
    def flush(self) -> None:
        """Close the open chunk and write it to the OS (a crash then loses nothing written so far)."""
        self._check_open()
        self._close_chunk()
        self._finish_pending()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("McapLogWriter is closed")

    def close(self) -> None:
        """Close the open chunk, write DataEnd, summary and footer. Idempotent."""
        if self._closed:
            return
        try:
            self._close_chunk()
            self._finish_pending()
            self._put(_record(OP_DATA_END, _I.pack(self._data_crc if self._crc else 0)))
            summary_start = self._offset
            groups = []  # (opcode, bytes)
            if self._schemas:
                groups.append((OP_SCHEMA, b"".join(schema_record(*s) for s in self._schemas)))
            if self._channels:
                groups.append((OP_CHANNEL, b"".join(channel_record(*c) for c in self._channels)))
            if self._chunk_indexes:
                groups.append((OP_CHUNK_INDEX, b"".join(self._chunk_indexes)))
            counts = b"".join(_H.pack(cid) + _Q.pack(n) for cid, n in sorted(self._channel_counts.items()))
            stats = (_Q.pack(self._message_count) + _H.pack(len(self._schemas))
                     + struct.pack("<IIII", len(self._channels), 0, 0, self.chunk_count)
                     + _Q.pack(self._t_min or 0) + _Q.pack(self._t_max or 0)
                     + _I.pack(len(counts)) + counts)
            groups.append((OP_STATISTICS, _record(OP_STATISTICS, stats)))
            summary = b"".join(g for _, g in groups)
            summary_offset_start = summary_start + len(summary)
            offsets = []
            o = summary_start
            for op, g in groups:
                offsets.append(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, o, len(g))))
                o += len(g)
            so = b"".join(offsets)
            footer_head = _OPLEN.pack(OP_FOOTER, 8 + 8 + 4) + _Q.pack(summary_start) + _Q.pack(summary_offset_start)
            tail = summary + so + footer_head
            scrc = zlib.crc32(tail) if self._crc else 0
            self._crc = False  # data CRC no longer tracked
            self._put(tail + _I.pack(scrc) + MAGIC)
            if self._fsync:
                os.fsync(self._f.fileno())
        finally:
            self._closed = True
            self._f.close()
            if self._pool is not None:
                self._pool.shutdown(wait=True)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "McapLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            if not self._closed and os.getpid() == self._pid:  # never from a forked copy
                self.close()
        except Exception:
            pass
