"""Read elsync MCAP logs, including files whose writer was killed.

``read_log(path)`` returns a :class:`LogData`: per topic the messages
(log times, raw JSON, decoded dicts on demand, numpy arrays of a field), the
``/config`` dict, and recovery information.

Two engines give the same result (tests check they agree):

* ``engine="fast"`` (default): a small linear scan of the file's records in
  this module (~1 us per message plus JSON decoding). It reads every record
  up to the first incomplete one, checks each chunk's CRC when present, and
  stops at the first damaged record, so nothing corrupt is returned.
* ``engine="mcap"``: the official reader. ``make_reader`` for an intact file;
  for a truncated one ``NonSeekingReader(..., log_time_order=False)``
  (the default ``log_time_order=True`` would buffer and then lose everything),
  collecting every message until it raises ``EndOfFile`` (or ``struct.error``,
  which mcap 1.6 raises when the cut falls inside a record's fixed fields).

Recovery info (both engines): ``truncated`` (no valid footer/summary at the
end), ``last_log_time_ns`` (newest message kept), ``valid_bytes`` (end of the
last complete record) and ``lost_log_time_ns``: 0 if nothing was lost
(intact file, or truncated after DataEnd), the span from the last kept
message to the end of a partially written chunk when that chunk's header
survived, or ``expected_end_ns - last_log_time_ns`` if the caller tells the
expected end; otherwise ``None`` (unknown: a writer killed between chunks
leaves no trace of what it had not yet written).

``recover(path, out_path)`` writes a valid, indexed copy of every message
that could be read.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import orjson

from .writer import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_SCHEMA,
    OP_STATISTICS,
    McapLogWriter,
)

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover
    _zstd = None
try:
    import lz4.frame as _lz4
except ImportError:  # pragma: no cover
    _lz4 = None

__all__ = ["read_log", "recover", "agent_topic", "LogData", "TopicData", "LogReadError"]

_OPLEN = struct.Struct("<BQ")
_MSGH = struct.Struct("<HIQQ")
_Q = struct.Struct("<Q")
_I = struct.Struct("<I")
_H = struct.Struct("<H")


class LogReadError(Exception):
    """The file is not an MCAP file at all (bad magic) or cannot be opened."""


@dataclass
class TopicData:
    """The messages of one topic, in log-time order (stable for equal times)."""

    topic: str
    log_time_ns: np.ndarray  # uint64 -> int64 array of log times
    raw: List[bytes]  # JSON payloads
    schema_name: str = ""
    schema: Optional[dict] = None
    metadata: Dict[str, str] = field(default_factory=dict)
    _decoded: Optional[List[Any]] = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.raw)

    @property
    def messages(self) -> List[Any]:
        """Decoded messages (list of dicts), decoded once on first use."""
        if self._decoded is None:
            loads = orjson.loads
            self._decoded = [loads(b) for b in self.raw]
        return self._decoded

    @property
    def t(self) -> np.ndarray:
        """Log times in seconds (float64)."""
        return self.log_time_ns.astype(np.float64) * 1e-9

    def field(self, name: str, dtype=np.float64) -> Tuple[np.ndarray, np.ndarray]:
        """(log times in s, values) of ``name`` over the messages that have it.

        Values are stacked into an array of shape (n,) or (n, k...); JSON
        ``null`` (a non-finite number at write time) becomes NaN. Messages
        whose value has a different shape than the first are skipped.
        """
        msgs = self.messages
        idx = [i for i, m in enumerate(msgs) if isinstance(m, dict) and name in m]
        if not idx:
            return np.empty(0), np.empty(0, dtype=dtype)
        vals = [msgs[i][name] for i in idx]
        try:
            arr = np.array(vals, dtype=dtype)
        except (ValueError, TypeError):  # ragged
            first = np.shape(vals[0])
            keep = [k for k, v in enumerate(vals) if np.shape(v) == first]
            idx = [idx[k] for k in keep]
            arr = np.array([vals[k] for k in keep], dtype=dtype)
        return self.log_time_ns[idx].astype(np.float64) * 1e-9, arr

    def array(self, name: str, dtype=np.float64) -> np.ndarray:
        """Values of ``name`` only (see :meth:`field`)."""
        return self.field(name, dtype)[1]


@dataclass
class LogData:
    path: str
    topics: Dict[str, TopicData]
    config: Optional[dict]
    profile: str = ""
    library: str = ""
    truncated: bool = False
    data_complete: bool = True  # DataEnd reached: every message the writer wrote is here
    last_log_time_ns: Optional[int] = None
    first_log_time_ns: Optional[int] = None
    lost_log_time_ns: Optional[int] = 0
    valid_bytes: int = 0
    file_bytes: int = 0
    complete_chunks: int = 0
    corrupt: Optional[str] = None  # why reading stopped early on a damaged record
    statistics: Optional[Dict[str, int]] = None  # topic -> count from the summary (intact files)

    def __getitem__(self, topic: str) -> TopicData:
        return self.topics[topic]

    def __contains__(self, topic: str) -> bool:
        return topic in self.topics

    @property
    def message_count(self) -> int:
        return sum(len(td) for td in self.topics.values())

    def messages(self, topic: str) -> List[Any]:
        td = self.topics.get(topic)
        return [] if td is None else td.messages

    def field(self, topic: str, name: str, dtype=np.float64) -> Tuple[np.ndarray, np.ndarray]:
        td = self.topics.get(topic)
        if td is None:
            return np.empty(0), np.empty(0, dtype=dtype)
        return td.field(name, dtype)

    def agent_ids(self) -> List[str]:
        """The ids of every ``/agent/<id>/...`` topic as written, numeric ones first in numeric order."""
        ids = {parsed[0] for parsed in map(agent_topic, self.topics) if parsed is not None}
        return sorted(ids, key=lambda s: (not s.isdigit(), int(s) if s.isdigit() else 0, s))

    def state_agent_ids(self) -> List[int]:
        """The ids of the agents whose ``/agent/<id>/state`` topic is in the log (integer ids), sorted."""
        return sorted(aid for aid, rest in self._integer_agent_topics() if rest == "state")

    def peer_ids(self, agent_id: int) -> List[int]:
        """The ids of the peers whose samples ``agent_id`` logged (``/agent/<id>/peer/<j>`` topics), sorted."""
        peers = []
        for aid, rest in self._integer_agent_topics():
            kind, _, j = rest.partition("/")
            if aid == agent_id and kind == "peer" and _integer_id(j) is not None:
                peers.append(int(j))
        return sorted(peers)

    def _integer_agent_topics(self):
        """(agent id, rest) of every ``/agent/<id>/<rest>`` topic whose id is an integer."""
        for topic in self.topics:
            parsed = agent_topic(topic)
            if parsed is not None and _integer_id(parsed[0]) is not None:
                yield int(parsed[0]), parsed[1]

    def recovery_report(self) -> str:
        if not self.truncated:
            return f"{self.path}: intact, {self.message_count} messages"
        lost = ("unknown" if self.lost_log_time_ns is None
                else f"{self.lost_log_time_ns * 1e-9:.3f} s")
        last = "-" if self.last_log_time_ns is None else f"{self.last_log_time_ns * 1e-9:.3f} s"
        return (f"{self.path}: truncated at byte {self.valid_bytes} of {self.file_bytes}; "
                f"{self.message_count} messages in {self.complete_chunks} complete chunks "
                f"recovered up to t = {last}; log time lost: {lost}"
                + (f"; stopped at a damaged record: {self.corrupt}" if self.corrupt else ""))


def agent_topic(topic: str) -> Optional[Tuple[str, str]]:
    """(agent id, rest) of an agent's topic ``/agent/<id>/<rest>`` (rest ``""`` for ``/agent/<id>``), None for
    any other topic. The one place that reads agent ids out of topic names."""
    parts = topic.split("/", 3)
    if len(parts) < 3 or parts[0] or parts[1] != "agent":
        return None
    return parts[2], parts[3] if len(parts) == 4 else ""


def _integer_id(text: str) -> Optional[int]:
    """An id of a topic name as an integer, None if it is not one."""
    return int(text) if text.lstrip("-").isdigit() else None


# --------------------------------------------------------------------- scan
class _Scan:
    """Everything a linear pass over the records found."""

    def __init__(self) -> None:
        self.profile = ""
        self.library = ""
        self.schemas: Dict[int, Tuple[str, str, bytes]] = {}
        self.channels: Dict[int, Tuple[str, int, str, Dict[str, str]]] = {}
        self.msgs: List[Tuple[int, int, bytes]] = []  # (channel, log_time, data), file order
        self.complete_chunks = 0
        self.valid_bytes = 0
        self.data_end = False
        self.footer_ok = False
        self.partial_chunk: Optional[Tuple[int, int]] = None  # (start, end) times of a cut chunk
        self.corrupt: Optional[str] = None
        self.stats_counts: Optional[Dict[int, int]] = None
        self.orphans = 0


def _rd_str(buf, p: int) -> Tuple[str, int]:
    (n,) = _I.unpack_from(buf, p)
    p += 4
    if p + n > len(buf):
        raise ValueError("string past end of record")
    return bytes(buf[p:p + n]).decode("utf-8"), p + n


def _rd_map(buf, p: int) -> Tuple[Dict[str, str], int]:
    (n,) = _I.unpack_from(buf, p)
    p += 4
    end = p + n
    out = {}
    while p < end:
        k, p = _rd_str(buf, p)
        v, p = _rd_str(buf, p)
        out[k] = v
    return out, end


def _decompress(compression: str, data, usize: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        if _zstd is None:
            raise ValueError("zstd chunk but zstandard is not installed")
        return _zstd.ZstdDecompressor().decompress(data, max_output_size=usize)
    if compression == "lz4":
        if _lz4 is None:
            raise ValueError("lz4 chunk but lz4 is not installed")
        return _lz4.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _records(buf, p: int, end: int, scan: _Scan) -> None:
    """Parse Schema/Channel/Message records in buf[p:end] (a chunk's records)."""
    unpack_oplen = _OPLEN.unpack_from
    unpack_msg = _MSGH.unpack_from
    append = scan.msgs.append
    while p < end:
        op, length = unpack_oplen(buf, p)
        s = p + 9
        e = s + length
        if e > end:
            raise ValueError("record past end of chunk")
        if op == OP_MESSAGE:
            cid, _seq, t, _pub = unpack_msg(buf, s)
            append((cid, t, bytes(buf[s + 22:e])))
        elif op == OP_SCHEMA or op == OP_CHANNEL:
            _definition(op, buf, s, scan)
        p = e


def _definition(op: int, buf, s: int, scan: _Scan) -> None:
    if op == OP_SCHEMA:
        (sid,) = _H.unpack_from(buf, s)
        name, q = _rd_str(buf, s + 2)
        enc, q = _rd_str(buf, q)
        (n,) = _I.unpack_from(buf, q)
        if sid != 0:
            scan.schemas[sid] = (name, enc, bytes(buf[q + 4:q + 4 + n]))
    else:
        cid, sid = struct.unpack_from("<HH", buf, s)
        topic, q = _rd_str(buf, s + 4)
        menc, q = _rd_str(buf, q)
        md, q = _rd_map(buf, q)
        scan.channels[cid] = (topic, sid, menc, md)


def _scan_file(data: bytes, decode_chunks: bool = True, validate_crcs: bool = True) -> _Scan:
    """Walk the top-level records of an MCAP file held in ``data``."""
    scan = _Scan()
    n = len(data)
    if n < 8 or data[:8] != MAGIC:
        if n < 8 and MAGIC.startswith(data):
            return scan  # empty or cut inside the magic: nothing to read
        raise LogReadError("not an MCAP file (bad magic)")
    buf = memoryview(data)
    p = 8
    scan.valid_bytes = 8
    while True:
        if p + 9 > n:
            break
        op, length = _OPLEN.unpack_from(buf, p)
        s = p + 9
        e = s + length
        if e > n:
            if op == OP_CHUNK and n - s >= 16:
                scan.partial_chunk = struct.unpack_from("<QQ", buf, s)
            break
        try:
            if op == OP_CHUNK:
                t0, t1, usize, ucrc = struct.unpack_from("<QQQI", buf, s)
                comp, q = _rd_str(buf, s + 28)
                (clen,) = _Q.unpack_from(buf, q)
                q += 8
                if q + clen > e:
                    raise ValueError("chunk data past end of record")
                if decode_chunks:
                    raw = _decompress(comp, buf[q:q + clen], usize)
                    if len(raw) != usize:
                        raise ValueError("chunk uncompressed size mismatch")
                    if validate_crcs and ucrc != 0 and zlib.crc32(raw) != ucrc:
                        raise ValueError("chunk CRC mismatch")
                    before = len(scan.msgs)
                    try:
                        _records(memoryview(raw), 0, len(raw), scan)
                    except Exception:
                        del scan.msgs[before:]  # all or nothing per chunk
                        raise
                scan.complete_chunks += 1
            elif op == OP_MESSAGE:
                cid, _seq, t, _pub = _MSGH.unpack_from(buf, s)
                scan.msgs.append((cid, t, bytes(buf[s + 22:e])))
            elif op == OP_SCHEMA or op == OP_CHANNEL:
                _definition(op, buf, s, scan)
            elif op == OP_HEADER:
                scan.profile, q = _rd_str(buf, s)
                scan.library, _ = _rd_str(buf, q)
            elif op == OP_DATA_END:
                scan.data_end = True
            elif op == OP_STATISTICS:
                (mlen,) = _I.unpack_from(buf, s + 42)
                counts = {}
                for k in range(mlen // 10):
                    cid, c = struct.unpack_from("<HQ", buf, s + 46 + 10 * k)
                    counts[cid] = c
                scan.stats_counts = counts
            elif op == OP_FOOTER:
                scan.valid_bytes = e
                scan.footer_ok = e + 8 == n and data[e:] == MAGIC
                return scan
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            scan.corrupt = f"{exc} (record opcode 0x{op:02x} at byte {p})"
            return scan
        except Exception as exc:  # decompression errors of zstd/lz4
            scan.corrupt = f"{type(exc).__name__}: {exc} (record opcode 0x{op:02x} at byte {p})"
            return scan
        p = e
        scan.valid_bytes = p
    return scan


def _scan_with_mcap(path: str, intact: bool, scan: _Scan) -> None:
    """Replace scan's messages/definitions with what the official reader returns."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.reader import NonSeekingReader, make_reader

    scan.msgs = []
    scan.schemas = {}
    scan.channels = {}
    with open(path, "rb") as f:
        reader = make_reader(f) if intact else NonSeekingReader(f)
        it = reader.iter_messages(log_time_order=False)
        try:
            for schema, channel, message in it:
                if channel.id not in scan.channels:
                    scan.channels[channel.id] = (channel.topic, channel.schema_id,
                                                 channel.message_encoding, dict(channel.metadata))
                    if schema is not None:
                        scan.schemas[schema.id] = (schema.name, schema.encoding, bytes(schema.data))
                scan.msgs.append((channel.id, message.log_time, bytes(message.data)))
        except (EndOfFile, struct.error):
            if intact:
                raise  # the official reader reports a cut record as either
        except Exception as exc:  # a damaged record in a truncated/corrupt file
            if intact or not isinstance(exc, (McapError, ValueError, struct.error)) and not _is_codec_error(exc):
                raise
            scan.corrupt = scan.corrupt or f"{type(exc).__name__}: {exc}"
        if intact:
            summary = reader.get_summary()
            for ch in summary.channels.values():
                scan.channels.setdefault(ch.id, (ch.topic, ch.schema_id, ch.message_encoding, dict(ch.metadata)))
            for sc in summary.schemas.values():
                scan.schemas.setdefault(sc.id, (sc.name, sc.encoding, bytes(sc.data)))


def _is_codec_error(exc: BaseException) -> bool:
    mod = type(exc).__module__ or ""
    return mod.startswith(("zstd", "lz4", "_zstd"))


def _summary_ok(path: str) -> bool:
    """True if the official seeking reader accepts the footer and summary."""
    try:
        from mcap.reader import make_reader
        with open(path, "rb") as f:
            r = make_reader(f)
            r.get_summary()
        return True
    except Exception:
        return False


def read_log(path, *, engine: str = "fast", validate_crcs: bool = True,
             expected_end_ns: Optional[int] = None) -> LogData:
    """Read an elsync MCAP log (intact or truncated). See the module docstring."""
    path = os.fspath(path)
    scan, intact = _scan_path(path, engine, validate_crcs)
    topics = _topics_of(scan)
    t_min, t_max = _time_span(topics)
    truncated = not intact
    return LogData(
        path=path,
        topics=topics,
        config=_first_config(topics),
        profile=scan.profile,
        library=scan.library,
        truncated=truncated,
        data_complete=not truncated or (scan.data_end and scan.corrupt is None),
        last_log_time_ns=t_max,
        first_log_time_ns=t_min,
        lost_log_time_ns=_lost_log_time(scan, truncated, t_max, expected_end_ns),
        valid_bytes=scan.valid_bytes,
        file_bytes=os.path.getsize(path),
        complete_chunks=scan.complete_chunks,
        corrupt=scan.corrupt,
        statistics=_topic_statistics(scan) if intact else None,
    )


def _scan_path(path: str, engine: str, validate_crcs: bool) -> Tuple[_Scan, bool]:
    """The scan of the file at ``path`` by ``engine``, and whether the file is intact (footer, DataEnd and
    a summary the official reader accepts, nothing damaged)."""
    with open(path, "rb") as f:
        data = f.read()
    scan = _scan_file(data, decode_chunks=(engine == "fast"), validate_crcs=validate_crcs)
    del data  # the scan holds copies of the messages; the file's bytes can go
    intact = scan.footer_ok and scan.data_end and scan.corrupt is None and _summary_ok(path)
    if engine == "mcap":
        _scan_with_mcap(path, intact, scan)
    elif engine != "fast":
        raise ValueError("engine must be 'fast' or 'mcap'")
    return scan, intact


def _topics_of(scan: _Scan) -> Dict[str, TopicData]:
    """The scan's messages per topic, each topic in log-time order; channels of one topic merged, topics
    without messages included, messages of undefined channels counted in ``scan.orphans``."""
    topics: Dict[str, TopicData] = {}
    for cid, (times, raws) in _messages_by_channel(scan.msgs).items():
        ch = scan.channels.get(cid)
        if ch is None:
            scan.orphans += len(times)
            continue
        topic, sid, _menc, md = ch
        td = _topic_data(topic, times, raws, scan.schemas.get(sid), md)
        if topic in topics:  # two channels, same topic: merge
            td = _merged(topics[topic], td)
        topics[topic] = td
    # topics registered but with no messages
    for cid, (topic, sid, _menc, md) in scan.channels.items():
        if topic not in topics:
            sch = scan.schemas.get(sid)
            topics[topic] = TopicData(topic, np.empty(0, dtype=np.int64), [], sch[0] if sch else "",
                                      None, md)
    return topics


def _messages_by_channel(msgs: List[Tuple[int, int, bytes]]) -> Dict[int, Tuple[List[int], List[bytes]]]:
    """Channel id -> (log times, payloads), in file order, channels in order of their first message."""
    per: Dict[int, Tuple[List[int], List[bytes]]] = {}
    for cid, t, d in msgs:
        ent = per.get(cid)
        if ent is None:
            ent = per[cid] = ([], [])
        ent[0].append(t)
        ent[1].append(d)
    return per


def _topic_data(topic: str, times: List[int], raws: List[bytes], sch: Optional[Tuple[str, str, bytes]],
                md: Dict[str, str]) -> TopicData:
    """One channel's messages, stable-sorted by log time, with its schema decoded if it is a jsonschema."""
    tarr = np.array(times, dtype=np.uint64).astype(np.int64)
    if len(tarr) > 1 and bool((tarr[1:] < tarr[:-1]).any()):
        order = np.argsort(tarr, kind="stable")
        tarr = tarr[order]
        raws = [raws[i] for i in order]
    schema_dict = None
    if sch is not None and sch[1] == "jsonschema":
        try:
            schema_dict = orjson.loads(sch[2])
        except orjson.JSONDecodeError:
            schema_dict = None
    return TopicData(topic, tarr, raws, sch[0] if sch else "", schema_dict, md)


def _merged(old: TopicData, new: TopicData) -> TopicData:
    """The messages of two channels of one topic in one log-time order (``old``'s first at equal times);
    schema and metadata of ``new``."""
    tt = np.concatenate([old.log_time_ns, new.log_time_ns])
    order = np.argsort(tt, kind="stable")
    rr = old.raw + new.raw
    return TopicData(new.topic, tt[order], [rr[i] for i in order], new.schema_name, new.schema, new.metadata)


def _time_span(topics: Dict[str, TopicData]) -> Tuple[Optional[int], Optional[int]]:
    """(oldest, newest) log time in ns over all topics; None, None if there are no messages."""
    t_min = None
    t_max = None
    for td in topics.values():
        if len(td.log_time_ns):
            lo, hi = int(td.log_time_ns[0]), int(td.log_time_ns[-1])
            t_min = lo if t_min is None else min(t_min, lo)
            t_max = hi if t_max is None else max(t_max, hi)
    return t_min, t_max


def _first_config(topics: Dict[str, TopicData]) -> Optional[dict]:
    """The first ``/config`` message, if there is one and it is a mapping."""
    if "/config" in topics and len(topics["/config"]):
        msgs = topics["/config"].messages
        return msgs[0] if isinstance(msgs[0], dict) else None
    return None


def _lost_log_time(scan: _Scan, truncated: bool, t_max: Optional[int],
                   expected_end_ns: Optional[int]) -> Optional[int]:
    """Log time in ns the writer wrote but the file lost: 0, a span, or None if unknown (module docstring)."""
    if not truncated or scan.data_end:
        lost: Optional[int] = 0
    elif scan.partial_chunk is not None:
        lost = max(0, int(scan.partial_chunk[1]) - (t_max if t_max is not None else int(scan.partial_chunk[0])))
    else:
        lost = None
    if truncated and expected_end_ns is not None:
        lost = max(0, int(expected_end_ns) - (t_max or 0))
    return lost


def _topic_statistics(scan: _Scan) -> Optional[Dict[str, int]]:
    """Topic -> message count from the file's Statistics record (channels of one topic added), if it has one."""
    if scan.stats_counts is None:
        return None
    stats: Dict[str, int] = {}
    for cid, c in scan.stats_counts.items():
        if cid in scan.channels:
            topic = scan.channels[cid][0]
            stats[topic] = stats.get(topic, 0) + c
    return stats


def recover(path, out_path, *, compression: str = "zstd", **writer_kwargs) -> LogData:
    """Write every readable message of ``path`` into a new, valid, indexed MCAP at ``out_path``.

    Schemas, channels (topic, metadata) and message bytes and log times are
    kept, in the original file order. Returns the :class:`LogData` of the
    *input* (with its recovery information).
    """
    path = os.fspath(path)
    out_path = os.fspath(out_path)
    if os.path.abspath(path) == os.path.abspath(out_path):
        raise ValueError("recover() needs a different output path")
    with open(path, "rb") as f:
        data = f.read()
    scan = _scan_file(data, decode_chunks=True)
    del data
    w = McapLogWriter(out_path, compression=compression, profile=scan.profile or "elsync", **writer_kwargs)
    try:
        sid_map: Dict[int, int] = {0: 0}
        cid_map: Dict[int, int] = {}
        for sid in sorted(scan.schemas):
            name, enc, sdata = scan.schemas[sid]
            sid_map[sid] = w.add_schema(name, sdata, encoding=enc)
        for cid in sorted(scan.channels):
            topic, sid, menc, md = scan.channels[cid]
            cid_map[cid] = w.add_channel(topic, sid_map.get(sid, 0), message_encoding=menc, metadata=md)
        write = w.write
        for cid, t, d in scan.msgs:
            nc = cid_map.get(cid)
            if nc is not None:
                write(nc, t, d)
    finally:
        w.close()
    return read_log(path)
