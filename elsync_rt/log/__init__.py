"""MCAP logging for elsync: JSON messages with jsonschema schemas, one file per run.

- :class:`McapLogWriter` (writer.py): fast in-process writer (simulator, writer process).
- :class:`AsyncLogWriter` (async_writer.py): the live loop's non-blocking handle on a writer process.
- :func:`read_log`, :func:`recover` (reader.py): read intact or truncated logs.
- schema.py: topics, their fields and units, jsonschema dicts, the table of docs/log.md.
- :class:`RowLayout` (rows.py): messages as float64 rows for compiled code, JSON-encoded in the writer.
- :func:`encode` (encode.py): orjson with numpy support; non-finite -> null.
- :class:`LiveTee` (liveforward.py): the writer process's copy of every message to a live
  aggregator (``elsync_rt.live``, which reads the packets it sends).
"""
from .async_writer import AsyncLogWriter
from .encode import decode, encode
from .rows import RowLayout
from .reader import LogData, TopicData, read_log, recover
from .writer import McapLogWriter, available_compressions

__all__ = [
    "AsyncLogWriter",
    "LogData",
    "McapLogWriter",
    "RowLayout",
    "TopicData",
    "available_compressions",
    "decode",
    "encode",
    "read_log",
    "recover",
]
