"""The socket system calls of the tick, made from compiled code: ``recvmmsg``, ``sendto``, the clock.

On these machines a call from Python into compiled code costs 0.6 us in a
tight loop but 12-14 us after the 1 ms sleep between two ticks (cold caches;
``tools/bench/bench_live.py`` and docs/benchmarks.md), and a socket call from
Python about as much. So the tick's compiled drain reads the socket itself:
one ``recvmmsg(MSG_DONTWAIT)`` fills up to a slice of preallocated rows,
with each datagram's source address and the kernel's running count of the
datagrams it dropped on a full buffer (``SO_RXQ_OVFL``, an ancillary
message on each datagram). The tick's samples go out with ``sendto`` from
compiled code too. The functions are libc's (glibc, Linux x86-64/aarch64
struct layouts, checked against ``ctypes`` at import), called by symbol
name (``numba.types.ExternalFunction``), which numba's on-disk cache keeps.

``RecvRing(sock_fd, n, row_bytes)`` holds the ``mmsghdr``/``iovec``/
``sockaddr_in``/control buffers; ``recv_batch(...)`` is the compiled call.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import socket

import numpy as np
from numba import njit, types

# the libc functions, by symbol name (pointers as intp: the same registers on the 64-bit ABIs we run on)
_recvmmsg = types.ExternalFunction("recvmmsg", types.intc(types.intc, types.intp, types.uintc, types.intc, types.intp))
_sendto = types.ExternalFunction("sendto", types.intp(types.intc, types.intp, types.uintp, types.intc, types.intp,
                                                      types.uintc))
_clock_gettime = types.ExternalFunction("clock_gettime", types.intc(types.intc, types.intp))
_clock_nanosleep = types.ExternalFunction("clock_nanosleep", types.intc(types.intc, types.intc, types.intp,
                                                                        types.intp))
_sendmmsg = types.ExternalFunction("sendmmsg", types.intc(types.intc, types.intp, types.uintc, types.intc))
_write = types.ExternalFunction("write", types.intp(types.intc, types.intp, types.uintp))
_recv = types.ExternalFunction("recv", types.intp(types.intc, types.intp, types.uintp, types.intc))

MSG_DONTWAIT = 0x40
MSG_PEEK = 0x2
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
SOL_SOCKET = socket.SOL_SOCKET
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)


class _Iovec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.c_void_p),
                ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("hdr", _Msghdr), ("len", ctypes.c_uint)]


# word offsets (8 bytes) of the fields the kernels read and reset, from the C layout
_MM_WORDS = ctypes.sizeof(_Mmsghdr) // 8
_W_NAMELEN = _Msghdr.namelen.offset // 8
_W_CONTROLLEN = _Msghdr.controllen.offset // 8
_W_LEN = _Mmsghdr.len.offset // 8
if ctypes.sizeof(ctypes.c_void_p) != 8 or ctypes.sizeof(_Mmsghdr) % 8 or _Msghdr.namelen.offset % 8 \
        or _Mmsghdr.len.offset % 8:  # pragma: no cover - a 32-bit or unusual ABI
    raise ImportError("elsync_rt.net.fastsock needs a 64-bit Linux ABI")
_CMSG_SPACE = socket.CMSG_SPACE(4)
_SOCKADDR_IN = 16
# libc must be known to the JIT's symbol resolver (it is loaded in the process already)
import llvmlite.binding as _llvm  # noqa: E402

_llvm.load_library_permanently(ctypes.util.find_library("c"))


class RecvRing:
    """The buffers of ``recv_batch`` for socket ``fd``: ``n`` rows of ``row_bytes`` (``rows``), the
    ``mmsghdr`` vector pointing at them (``mm``, uint64 words), the source addresses (``names``) and the
    control buffers (``control``, one ``SO_RXQ_OVFL`` message each)."""

    def __init__(self, fd: int, n: int, row_bytes: int):
        self.fd = int(fd)
        self.rows = np.zeros((n, row_bytes), dtype=np.uint8)
        self.names = np.zeros((n, _SOCKADDR_IN), dtype=np.uint8)
        self.control = np.zeros((n, _CMSG_SPACE), dtype=np.uint8)
        self.iov = np.zeros((n, 2), dtype=np.uint64)
        self.mm = np.zeros((n, _MM_WORDS), dtype=np.uint64)
        self.lens = np.zeros(n, dtype=np.int64)
        for i in range(n):
            self.iov[i] = (self.rows[i].ctypes.data, row_bytes)
            h = _Mmsghdr.from_buffer(self.mm[i])
            h.hdr.name = self.names[i].ctypes.data
            h.hdr.namelen = _SOCKADDR_IN
            h.hdr.iov = self.iov[i].ctypes.data
            h.hdr.iovlen = 1
            h.hdr.control = self.control[i].ctypes.data
            h.hdr.controllen = _CMSG_SPACE
        self.timespec = np.zeros(2, dtype=np.int64)

    def address(self, i: int) -> tuple[str, int]:
        """The source ``(ip, port)`` of row ``i`` (the Python path's form)."""
        b = self.names[i]
        return socket.inet_ntoa(b[4:8].tobytes()), (int(b[2]) << 8) | int(b[3])


class SendVector:
    """The ``mmsghdr`` vector of ``send_batch``: row ``i`` of ``tx`` to ``addrs[i]`` (``sockaddr`` rows), one
    ``sendmmsg`` for all of them (``mm``, uint64 words; ``iov``: each row's address and length)."""

    def __init__(self, tx: np.ndarray, addrs: np.ndarray):
        n = tx.shape[0]
        self.iov = np.zeros((n, 2), dtype=np.uint64)
        self.mm = np.zeros((n, _MM_WORDS), dtype=np.uint64)
        for i in range(n):
            self.iov[i] = (tx[i].ctypes.data, tx.shape[1])
            h = _Mmsghdr.from_buffer(self.mm[i])
            h.hdr.name = addrs[i].ctypes.data
            h.hdr.namelen = _SOCKADDR_IN
            h.hdr.iov = self.iov[i].ctypes.data
            h.hdr.iovlen = 1


@njit(cache=True)
def send_batch(fd, mm, iov, tx_len, n, results):
    """``send_rows`` with one ``sendmmsg`` (``SendVector``'s ``mm`` and ``iov`` over the same rows and
    addresses): rows ``0..n-1``, ``tx_len[i]`` bytes each, without waiting; ``results[i]``: 1 sent, 0 not (the
    call stops at the first row the socket refuses). Returns how many were sent."""
    for i in range(n):
        iov[i, 1] = tx_len[i]
    got = _sendmmsg(fd, mm.ctypes.data, n, MSG_DONTWAIT)
    if got < 0:
        got = 0
    for i in range(n):
        results[i] = 1 if i < got else 0
    return got


def address_key(ip: str, port: int) -> int:
    """``(ip, port)`` as one int, as ``recv_batch`` compares source addresses (IPv4)."""
    return (int.from_bytes(socket.inet_aton(ip), "big") << 16) | int(port)


@njit(cache=True)
def now_ns(timespec):
    """CLOCK_MONOTONIC in ns (``time.monotonic_ns``'s clock)."""
    _clock_gettime(CLOCK_MONOTONIC, timespec.ctypes.data)
    return timespec[0] * 1_000_000_000 + timespec[1]


@njit(cache=True)
def sleep_until_ns(timespec, deadline_ns):
    """Sleep until CLOCK_MONOTONIC reads ``deadline_ns`` (``clock_nanosleep`` with ``TIMER_ABSTIME``); a signal
    cuts the sleep short (the caller spins or waits again)."""
    timespec[0] = deadline_ns // 1_000_000_000
    timespec[1] = deadline_ns % 1_000_000_000
    _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, timespec.ctypes.data, 0)


@njit(cache=True)
def write_nowait(fd, buf, n):
    """``write(fd, buf[:n])`` without waiting (a non-blocking pipe): the bytes written, or -1 (``EAGAIN``, or the
    reader gone: the caller's Python path tells which)."""
    return _write(fd, buf.ctypes.data, n)


@njit(cache=True)
def readable(fd, scratch):
    """Whether a datagram waits on ``fd`` (``recv`` with ``MSG_PEEK | MSG_DONTWAIT`` into one byte)."""
    return _recv(fd, scratch.ctypes.data, 1, MSG_PEEK | MSG_DONTWAIT) >= 0


@njit(cache=True)
def recv_batch(fd, mm, names, control, lens, n, addr_keys, srcs, ovfl):
    """Up to ``n`` pending datagrams into the ring's rows (no wait): their lengths into ``lens``, the index
    in ``addr_keys`` of each one's source address into ``srcs`` (-1: none), and the kernel's drop count, when
    a datagram carries it, into ``ovfl[0]``. Returns how many (0 when none is pending or on an error)."""
    for i in range(n):
        mm[i, _W_NAMELEN] = _SOCKADDR_IN  # in/out fields: the kernel wrote the last call's lengths there
        mm[i, _W_CONTROLLEN] = _CMSG_SPACE
    got = _recvmmsg(fd, mm.ctypes.data, n, MSG_DONTWAIT, 0)
    if got <= 0:
        return 0
    for i in range(got):
        lens[i] = np.int64(mm[i, _W_LEN]) & 0xFFFFFFFF
        b = names[i]
        key = (((np.int64(b[4]) << 24) | (np.int64(b[5]) << 16) | (np.int64(b[6]) << 8) | np.int64(b[7])) << 16) \
            | (np.int64(b[2]) << 8) | np.int64(b[3])
        s = -1
        for k in range(addr_keys.shape[0]):
            if addr_keys[k] == key:
                s = k
                break
        srcs[i] = s
        if np.int64(mm[i, _W_CONTROLLEN]) >= 20:  # cmsghdr: len (8), level (4), type (4), data
            c = control[i]
            level = np.int64(c[8]) | (np.int64(c[9]) << 8) | (np.int64(c[10]) << 16) | (np.int64(c[11]) << 24)
            kind = np.int64(c[12]) | (np.int64(c[13]) << 8) | (np.int64(c[14]) << 16) | (np.int64(c[15]) << 24)
            if level == SOL_SOCKET and kind == SO_RXQ_OVFL:
                ovfl[0] = np.int64(c[16]) | (np.int64(c[17]) << 8) | (np.int64(c[18]) << 16) | \
                    (np.int64(c[19]) << 24)
    return got


def sockaddr(ip: str, port: int) -> np.ndarray:
    """A ``sockaddr_in`` for ``sendto``."""
    a = np.zeros(_SOCKADDR_IN, dtype=np.uint8)
    a[0:2] = np.frombuffer(int(socket.AF_INET).to_bytes(2, "little"), np.uint8)
    a[2:4] = np.frombuffer(int(port).to_bytes(2, "big"), np.uint8)
    a[4:8] = np.frombuffer(socket.inet_aton(ip), np.uint8)
    return a


@njit(cache=True)
def send_rows(fd, tx, tx_len, addrs, n, results):
    """``sendto`` row ``i`` of ``tx`` (``tx_len[i]`` bytes) to ``addrs[i]`` (``sockaddr``), for ``i < n``, without
    waiting; ``results[i]``: 1 sent, 0 not (the socket's buffer full, an ICMP error queued, ...). Returns how
    many were sent."""
    sent = 0
    for i in range(n):
        r = _sendto(fd, tx[i].ctypes.data, tx_len[i], MSG_DONTWAIT, addrs[i].ctypes.data, _SOCKADDR_IN)
        results[i] = 1 if r >= 0 else 0
        sent += results[i]
    return sent
