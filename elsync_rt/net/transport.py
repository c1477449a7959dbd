"""Non-blocking IPv4 UDP endpoint: never blocks, never raises on the per-tick path.

    ep = UdpEndpoint(("127.0.0.1", 9001))
    ok = ep.send(datagram, ("127.0.0.1", 9002))   # False on EAGAIN/ENOBUFS/ECONNREFUSED/...
    for data, addr, recv_ns in ep.drain(256): ...   # every pending datagram, at most max_n per call
    ep.wait(0.01)                                   # select() for the non-real-time start phase
    ep.close()

``drain`` reads with ``recvfrom_into`` into one preallocated 64 KiB buffer
(so no datagram is ever truncated: the decoder sees its true length and
drops the oversized ones) and stamps each datagram with the local
``time.monotonic_ns()`` right after reading it. Counters: ``sent``,
``send_failed``, ``send_errors`` (errno name -> count), ``received``,
``recv_errors``.
"""
from __future__ import annotations

import collections
import errno
import select
import socket
import struct
import time

MAX_UDP = 65536
DEFAULT_RCVBUF = 4 << 20
DEFAULT_SNDBUF = 1 << 20


def resolve(host: str) -> str:
    """A numeric IPv4 address for ``host`` (setup only: may block on DNS)."""
    return socket.gethostbyname(host)


SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux <asm-generic/socket.h>
_OVFL_SPACE = socket.CMSG_SPACE(4)


class UdpEndpoint:
    def __init__(self, bind: tuple[str, int], *, rcvbuf: int = DEFAULT_RCVBUF, sndbuf: int = DEFAULT_SNDBUF,
                 tos: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
            try:  # the kernel's count of datagrams it dropped on a full buffer, on each received one
                self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._ovfl = True
            except OSError:
                self._ovfl = False
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(sndbuf))
            if tos is not None:
                try:
                    self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_TOS, int(tos))
                except OSError:
                    pass  # not permitted: best effort
            self.sock.bind((bind[0], int(bind[1])))
            self.sock.setblocking(False)
        except BaseException:
            self.sock.close()
            raise
        self.address: tuple[str, int] = self.sock.getsockname()
        # what the kernel granted (Linux reports twice the request, capped by net.core.rmem_max)
        self.rcvbuf = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.sndbuf = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
        self._buf = bytearray(MAX_UDP)
        self._view = memoryview(self._buf)
        # an empty drain is the common case at 1 kHz: asking poll(0) is cheaper than the exception a
        # non-blocking recv raises on an empty socket (measured ~10 us in the loop, cold caches)
        self._poll = select.poll()
        self._poll.register(self.sock.fileno(), select.POLLIN)
        self.sent = 0
        self.send_failed = 0
        self.send_errors: collections.Counter[str] = collections.Counter()
        self.received = 0
        self.recv_errors: collections.Counter[str] = collections.Counter()
        self.kernel_dropped = 0  # datagrams the kernel dropped on a full receive buffer (SO_RXQ_OVFL)
        self.closed = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes, addr: tuple[str, int]) -> bool:
        """Queue one datagram; True if the kernel took it. Never blocks or raises."""
        try:
            self.sock.sendto(data, addr)
        except OSError as exc:  # EAGAIN, ENOBUFS, ECONNREFUSED (ICMP from an earlier send), EHOSTUNREACH, ...
            self.send_failed += 1
            self.send_errors[errno.errorcode.get(exc.errno, str(exc.errno))] += 1
            return False
        except (TypeError, ValueError, OverflowError):  # a bad address / closed socket: count, do not raise in the loop
            self.send_failed += 1
            self.send_errors["EINVAL"] += 1
            return False
        self.sent += 1
        return True

    def drain(self, max_n: int = 1024) -> list[tuple[bytes, tuple[str, int], int]]:
        """Every pending datagram, at most ``max_n``: ``[(data, (ip, port), recv_monotonic_ns), ...]``.

        The first one is read with its ancillary data: the kernel's running count of datagrams it
        dropped on a full buffer (``kernel_dropped``), once per call, at no cost to the others.
        """
        out = []
        if not self._poll.poll(0):
            return out
        recv = self.sock.recvfrom_into
        buf, view, now = self._buf, self._view, time.monotonic_ns
        first = self._ovfl
        for _ in range(max_n):
            try:
                if first:
                    first = False
                    n, anc, _flags, addr = self.sock.recvmsg_into([buf], _OVFL_SPACE)
                    for level, kind, data in anc:
                        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(data) >= 4:
                            self.kernel_dropped = struct.unpack_from("=I", data)[0]
                else:
                    n, addr = recv(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ECONNREFUSED queued by an ICMP error: skip it, keep reading
                self.recv_errors[errno.errorcode.get(exc.errno, str(exc.errno))] += 1
                if exc.errno in (errno.EBADF, errno.ENOTSOCK):
                    break
                continue
            out.append((bytes(view[:n]), addr, now()))
        self.received += len(out)
        return out

    def wait(self, timeout_s: float) -> bool:
        """True when a datagram is pending within ``timeout_s`` (start phase only; blocks)."""
        try:
            r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return False
        return bool(r)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
