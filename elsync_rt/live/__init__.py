"""Live view in Foxglove: the log's topics served over a Foxglove WebSocket, and recorded logs played back.

Path of a message (nothing here runs in the 1 kHz loop)::

    loop --pipe--> log writer process --MCAP file
                          |
                          +--(log.liveforward.LiveForwarder: non-blocking SOCK_SEQPACKET, drops counted)-->
                                aggregator process (server.py, one per machine) --foxglove-sdk--> clients

The writer process hands every message it writes to the MCAP file (same channel, schema, log time and
JSON bytes) to the aggregator in batches, once per poll of its pipe, with non-blocking sends: when the
aggregator falls behind (its socket full) the batch is dropped and counted, never waited for. The
aggregator serves every agent that connects to it on one WebSocket server (``elsync launch``: all
agents of the machine). A slow WebSocket client is the SDK's business: each client has a bounded
outbox from which the oldest data messages are dropped (``message_backlog_size``).

Gains tuned live (a config's ``live.tunable``; ``tune.py``): the aggregator offers those keys as
Foxglove parameters, checks a client's change and sends it, stamped with the tick it applies at, to each
agent's loop over a Unix datagram socket that the loop polls once per tick (``runtime.tuning``). Without
``live.tunable`` the server is read-only.

``view.py`` serves recorded MCAP logs with the SDK's playback control (play, pause, seek, speed);
``layout.py`` builds the Foxglove layout shipped in docs/foxglove/.

foxglove-sdk is an optional extra (``live``); only server.py and view.py import it, lazily.
"""
from __future__ import annotations

import ipaddress
import socket

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
INSTALL_HINT = "pip install -e '.[live]'"


class LiveUsageError(ValueError):
    """A bad --live address, or the extra is missing (the CLI turns it into one line and exit 2)."""


def parse_address(text: str, default_host: str = DEFAULT_HOST) -> tuple[str, int]:
    """``"[HOST:]PORT"`` -> (host, port); port 0 lets the system pick one. Raises LiveUsageError."""
    text = text.strip()
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port_s = "", text
    host = host.strip("[]") or default_host
    try:
        port = int(port_s)
    except ValueError:
        raise LiveUsageError(f"expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise LiveUsageError(f"port {port} out of range 0..65535 in {text!r}")
    return host, port


def is_loopback_host(host: str) -> bool:
    """True if ``host`` names only loopback addresses (a name is resolved; unresolvable is not loopback)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)


def check_bind(host: str, public: bool) -> str | None:
    """Refuse a non-loopback ``host`` unless ``public``; the warning to print if it is public."""
    if is_loopback_host(host):
        return None
    if not public:
        raise LiveUsageError(f"{host} is not a loopback address: the live stream is not authenticated; "
                             f"add --live-public to serve it to the network anyway")
    return (f"warning: serving the live stream on {host}, which is not loopback: anyone who can reach it "
            f"can watch it (the stream is not authenticated or encrypted)")


def require_sdk() -> None:
    """LiveUsageError naming the missing package unless foxglove-sdk can be imported."""
    try:
        import foxglove  # noqa: F401
        import foxglove.websocket  # noqa: F401
    except ImportError:
        raise LiveUsageError(f"the live view needs the foxglove-sdk package: {INSTALL_HINT}") from None
