"""MCAP logging: fast JSON writer, off-loop writer process, reader/recovery, schemas."""
from .encode import decode, encode
from .writer import McapLogWriter, available_compressions

__all__ = ["McapLogWriter", "available_compressions", "encode", "decode"]
