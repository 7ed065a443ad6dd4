"""The loop's short cut on one host: wire samples as Unix datagrams, beside Zenoh.

Zenoh carries every stream, but a hop through it between two Python
processes goes through the sender's and receiver's zenoh threads, TCP on
loopback, a channel and the GIL, where a Unix datagram between two
``SCHED_FIFO`` threads is several times faster (docs/performance.md). So the hops of the loop's
critical path, WFS frame -> RTC, RTC command -> DM and DM state -> WFS
camera, also go as one datagram each (the 64-byte wire header, then the payload: the exact bytes
Zenoh carries) to a socket the consumer binds on Linux's abstract namespace,
named after the bench's hub port and the key (:func:`link_address`). The
sender sends it first and then publishes on Zenoh as always, so recorders,
monitors and any other subscriber see the same stream; the consumer takes
whichever copy of a sample arrives first and drops the other unread
(:class:`Claims`, keyed by frame counter and publish stamp).

Nothing needs to be set up or cleaned: an abstract socket vanishes with its
process, a sender with no consumer bound (another host, a consumer not yet
started or restarting) just sees the send refused and the Zenoh copy does the
work. Datagrams to a full receive queue are dropped and counted, as Zenoh's
``CongestionControl.DROP`` does. Every datagram is decoded and checked like a
Zenoh sample: the link is a faster path, not a trusted one.
"""
from __future__ import annotations

import errno
import logging
import socket
import struct
from collections import OrderedDict

from rtc.transport import wire

log = logging.getLogger(__name__)

MAX_DATAGRAM = 1 << 16  # receive buffer; larger samples (none on the loop's path) go by Zenoh only
_UNREACHABLE = (errno.ECONNREFUSED, errno.ENOENT)


def link_address(port: int, key: str) -> bytes:
    """Abstract-namespace address of the link of ``key`` on the bench whose hub listens on ``port``."""
    return b"\0ghost-link:%d:%s" % (port, key.encode())


class LinkSender:
    """Sends encoded samples to a link's consumer, if one is bound; never blocks."""

    def __init__(self, address: bytes) -> None:
        self.address = address
        self.sent = 0
        self.dropped = 0  # the consumer's queue was full
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)

    def send(self, attachment: bytes, payload: bytes) -> bool:
        """Send one sample; False if no consumer is bound here, its queue is full or it is too large."""
        try:
            self._sock.sendmsg((attachment, payload), (), 0, self.address)
        except BlockingIOError:
            self.dropped += 1
            return False
        except OSError as exc:
            if exc.errno not in _UNREACHABLE and exc.errno != errno.EMSGSIZE:
                log.debug("link send to %r failed: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def fileno(self) -> int:
        """The socket's descriptor (for ``rtc.transport.native``)."""
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()


class LinkBusy(RuntimeError):
    """Another process already consumes this link."""


class LinkReceiver:
    """The consumer's end of a link: binds its address and receives whole datagrams.

    ``timeout_s``: longest block in :meth:`recv` (None: no limit).
    """

    def __init__(self, address: bytes, timeout_s: float | None = None) -> None:
        self.address = address
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        if timeout_s is not None:  # the kernel's receive timeout: a blocking recv() then ends with EAGAIN
            seconds = int(timeout_s)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                  struct.pack("ll", seconds, int((timeout_s - seconds) * 1e6)))
        try:
            self._sock.bind(address)
        except OSError as exc:
            self._sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise LinkBusy(f"another process consumes {address[1:].decode()!r}") from None
            raise

    def recv(self) -> bytes | None:
        """Block for the next datagram (an empty one is :meth:`wake`'s); None after ``timeout_s``."""
        try:
            return self._sock.recv(MAX_DATAGRAM)
        except BlockingIOError:
            return None

    def try_recv(self) -> bytes | None:
        """The next datagram if one is queued, else None."""
        try:
            return self._sock.recv(MAX_DATAGRAM, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None

    def fileno(self) -> int:
        """The socket's descriptor (for ``select``)."""
        return self._sock.fileno()

    def wake(self) -> None:
        """Wake a thread blocked in :meth:`recv` with an empty datagram; never waits (a full queue wakes it
        as well)."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            try:
                s.sendto(b"", socket.MSG_DONTWAIT, self.address)
            except OSError:
                log.debug("could not wake %r", self.address, exc_info=True)

    def close(self) -> None:
        self._sock.close()


def split(datagram: bytes) -> tuple[memoryview, bytes]:
    """A datagram's ``(payload, attachment)``, as :func:`rtc.transport.wire.decode` takes them."""
    return memoryview(datagram)[wire.HEADER_SIZE:], datagram[:wire.HEADER_SIZE]


class Claims:
    """Which samples one consumer has taken, by their identity (:func:`rtc.transport.wire.identity`).

    The first copy of a sample to be :meth:`claim`-ed is handled; its other
    copy finds it taken. Only the latest ``keep`` identities are remembered.
    One thread only.
    """

    def __init__(self, keep: int = 512) -> None:
        self._seen: OrderedDict[tuple[int, int], None] = OrderedDict()
        self._keep = keep

    def claim(self, attachment: bytes | None) -> bool:
        """True unless a copy of the sample with this header was claimed before (it is claimed now).

        A header of the wrong size has no identity: always True (the decoder rejects it).
        """
        identity = wire.identity(attachment)
        return True if identity is None else self.claim_identity(identity)

    def claim_identity(self, identity: tuple[int, int]) -> bool:
        """:meth:`claim` by the identity itself (``(frame, t_publish_ns)``, e.g. from ``native.take``)."""
        if identity in self._seen:
            return False
        self._seen[identity] = None
        if len(self._seen) > self._keep:
            self._seen.popitem(last=False)
        return True
