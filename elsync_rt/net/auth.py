"""Authentication of datagrams: HMAC-SHA256 keyed per deployment, and where a key is required.

    mac = Hmac(key)              # key: bytes; b"" (no key) only on loopback
    tag = mac.tag(data)          # TAG_LEN bytes, HMAC-SHA256(key, data) truncated
    mac.verify(data, tag)        # constant-time compare

``Hmac`` precomputes the inner and outer SHA-256 states of the key once
(RFC 2104), so a tag costs two ``copy`` + ``update`` of hashlib states
(~0.6 us) instead of ``hmac.digest``'s ~1.5 us, which re-derives the pads on
every call. The result is bit-identical to ``hmac.new(key, data, "sha256")``.

Setup helpers (raise, they are called once before the loop):

    load_key(key_file=None, key_env=None) -> bytes     b"" when neither is given
    require_key_for(addresses, key)                    KeyRequiredError if key is empty
                                                       and an address is not loopback
"""
from __future__ import annotations

import hashlib
import hmac as _hmac
import ipaddress
import os
from typing import Iterable, Mapping

from ..paths import read_bytes

TAG_LEN = 16  # bytes of HMAC-SHA256 kept on the wire (128 bits); compiled into numba kernels (net.fastwire)
MIN_KEY_LEN = 16  # a configured key shorter than this is refused
_BLOCK = 64  # SHA-256 block size


class AuthSetupError(ValueError):
    """Base of the key problems found at setup (message names the source)."""


class KeyRequiredError(AuthSetupError):
    """No key configured while an agent address is not on loopback."""


class KeyConfigError(AuthSetupError):
    """A key file / environment variable is missing, unreadable or too short."""


class Hmac:
    """HMAC-SHA256 with the key's pads precomputed; ``tag`` returns ``TAG_LEN`` bytes."""

    __slots__ = ("_inner", "_outer")

    def __init__(self, key: bytes):
        key = bytes(key)
        if len(key) > _BLOCK:
            key = hashlib.sha256(key).digest()
        key = key.ljust(_BLOCK, b"\0")
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in key))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))

    def tag(self, data) -> bytes:
        """Truncated HMAC-SHA256 of ``data`` (any bytes-like object)."""
        i = self._inner.copy()
        i.update(data)
        o = self._outer.copy()
        o.update(i.digest())
        return o.digest()[:TAG_LEN]

    def verify(self, data, tag) -> bool:
        return _hmac.compare_digest(self.tag(data), tag)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and the name ``localhost``; False for anything else (incl. 0.0.0.0)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # another host name: it may resolve anywhere


def _host_of(address) -> str:
    if isinstance(address, tuple):
        return str(address[0])
    text = str(address)
    return text.rsplit(":", 1)[0] if ":" in text else text


def require_key_for(addresses: Iterable, key: bytes) -> None:
    """Refuse an empty key when any address (``(host, port)``, ``"host:port"`` or host) is not loopback."""
    if key:
        return
    for a in addresses:
        host = _host_of(a)
        if not is_loopback(host):
            raise KeyRequiredError(
                f"address {host!r} is not loopback: a deployment key is required "
                f"(set network.key_file or network.key_env)")


def load_key(key_file: str | os.PathLike | None = None, key_env: str | None = None,
             environ: Mapping[str, str] | None = None) -> bytes:
    """The deployment key from a file (its bytes, surrounding whitespace stripped) or an environment
    variable (UTF-8); ``b""`` when neither is named. The key itself never appears in a message."""
    environ = os.environ if environ is None else environ
    if key_file is not None and key_env is not None:
        raise KeyConfigError("give network.key_file or network.key_env, not both")
    if key_file is not None:
        try:
            key = read_bytes(key_file).strip()
        except OSError as exc:
            raise KeyConfigError(f"network.key_file: cannot read {str(key_file)!r}: {exc.strerror}") from None
        source = f"network.key_file {str(key_file)!r}"
    elif key_env is not None:
        if key_env not in environ:
            raise KeyConfigError(f"network.key_env: environment variable {key_env!r} is not set")
        key = environ[key_env].strip().encode()
        source = f"network.key_env {key_env!r}"
    else:
        return b""
    if len(key) < MIN_KEY_LEN:
        raise KeyConfigError(f"{source}: key is {len(key)} bytes, expected at least {MIN_KEY_LEN}")
    return key
