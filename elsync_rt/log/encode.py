"""JSON encoding of log messages (orjson).

``encode(obj) -> bytes`` is the one encoder every log producer uses, so that
the live agent and the simulator write byte-identical messages.

Behaviour (orjson >= 3.9, checked by tests/test_log.py):

* numpy arrays (C-contiguous, any float/int/bool dtype, any rank) become JSON
  (nested) lists, numpy scalars become numbers (``OPT_SERIALIZE_NUMPY``).
  Non-contiguous arrays (slices, transposes) and 0-d arrays are not handled by
  orjson's fast path; they fall back to ``ndarray.tolist()`` in ``default``.
* Non-finite floats (NaN, +inf, -inf) -- Python floats, numpy scalars and
  elements of numpy arrays alike -- are written as ``null`` (orjson does this
  itself, it never raises for them and never writes the non-JSON tokens
  ``NaN``/``Infinity``). Readers therefore see ``None`` where a value was not
  finite; ``LogData.field`` turns ``None`` back into NaN.
* Integers beyond 64 bits raise ``TypeError`` (orjson.JSONEncodeError).
* Dict keys that are not strings (e.g. agent ids in a config) are converted
  with ``OPT_NON_STR_KEYS``.
"""

from __future__ import annotations

from typing import Any

import orjson

__all__ = ["encode", "decode", "ENCODE_OPTIONS"]

ENCODE_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS

_dumps = orjson.dumps
decode = orjson.loads


def _default(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)  # ndarray (non-contiguous, 0-d), numpy scalar
    if tolist is not None:
        return tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def encode(obj: Any, _dumps=_dumps, _opt=ENCODE_OPTIONS, _default=_default) -> bytes:
    """Encode ``obj`` as compact UTF-8 JSON; numpy arrays -> lists, non-finite -> null."""
    return _dumps(obj, default=_default, option=_opt)
