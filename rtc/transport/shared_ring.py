"""A stream's ring of datagrams in memory another process of the host can map: its samples' stamps without Zenoh.

A :class:`rtc.transport.native.Ring` holds the last datagrams a compiled
sender put on its link, for the thread that publishes their Zenoh copies.
Made with ``shared=True`` its arrays live in an anonymous shared mapping
(``memfd_create``), which :class:`RingServer` hands, as a file descriptor
over a Unix socket of Linux's abstract namespace (``SCM_RIGHTS``), to any
process of the host that asks at the ring's address (:func:`ring_address`).
The reader (:class:`RingReader`) maps it read-only and reads the headers
of what was put since its last look, with no message, no wake-up and no
thread of the sender's involved. Like the local link, it needs no set-up
and leaves nothing behind: the socket and the mapping go with the
processes that hold them.

The RTC reads the DM's applied states this way (``rtc.node.dm_states``):
through Zenoh they came on ordinary threads of both processes and the hub,
which a 5 kHz loop's real-time threads starved for a second and more, and
the RTC then took a DM that was applying for a silent one (docs/performance.md).

Layout of the mapping: ``ctl`` (4 int64: ``native.RING_*``), ``lengths``
(``slots`` int64), then ``slots`` rows of ``slot_bytes``. The writer puts a
slot, then counts it (x86 does not reorder the stores); a reader takes the
slots counted since its last look and, after copying them, drops those the
writer may have put again meanwhile.
"""
from __future__ import annotations

import json
import logging
import mmap
import os
import socket
import threading

import numpy as np

from rtc.transport import native, wire

log = logging.getLogger(__name__)

CTL_LEN = 4
_FRAME, _T_AUX = 24, 56  # offsets of the frame counter and t_aux in a datagram's wire header
_INFO_MAX = 256
_MAGIC = np.frombuffer(wire.MAGIC, np.uint8)


def ring_address(link: bytes) -> bytes:
    """The address at which a shared ring of the stream whose link is ``link`` is handed out."""
    return link + b":ring"


def _layout(slots: int, slot_bytes: int) -> tuple[int, int, int]:
    """Byte offsets of ``lengths`` and of the slots, and the mapping's size."""
    lengths_at = 8 * CTL_LEN
    slots_at = lengths_at + 8 * slots
    return lengths_at, slots_at, slots_at + slots * slot_bytes


def _views(buffer, slots: int, slot_bytes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lengths_at, slots_at, _size = _layout(slots, slot_bytes)
    ctl = np.frombuffer(buffer, np.int64, CTL_LEN, 0)
    lengths = np.frombuffer(buffer, np.int64, slots, lengths_at)
    rows = np.frombuffer(buffer, np.uint8, slots * slot_bytes, slots_at).reshape(slots, slot_bytes)
    return ctl, lengths, rows


class SharedArrays:
    """A ring's ``ctl``, ``lengths`` and ``slots`` in a shared anonymous mapping (:attr:`fd`)."""

    def __init__(self, name: str, slots: int, slot_bytes: int) -> None:
        self.n_slots, self.slot_bytes = slots, slot_bytes
        size = _layout(slots, slot_bytes)[2]
        self.fd = os.memfd_create(f"ghost-ring-{name}", os.MFD_CLOEXEC)
        os.ftruncate(self.fd, size)
        self._map = mmap.mmap(self.fd, size)
        self.ctl, self.lengths, self.slots = _views(self._map, slots, slot_bytes)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ctl, lengths, slots)``, as :class:`rtc.transport.native.Ring` takes them (``memory``)."""
        return self.ctl, self.lengths, self.slots

    def close(self) -> None:
        """Give the descriptor back; the mapping stays while the arrays are referenced (the compiled
        sender may still hold them)."""
        try:
            os.close(self.fd)
        except OSError:
            pass


class RingServer:
    """Hands the mapping of ``shared`` to whoever connects at ``address`` (a thread that waits in accept)."""

    def __init__(self, shared: SharedArrays, address: bytes) -> None:
        self.shared, self.address = shared, address
        self.handed = 0
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_CLOEXEC)
        try:
            self._sock.bind(address)
        except OSError:  # another process serves this stream's ring (a second sender): readers ask it
            self._sock.close()
            self._sock = None
            log.warning("the shared ring at %r is served by another process", address)
            return
        self._sock.listen(4)
        self._info = json.dumps({"slots": shared.n_slots, "slot_bytes": shared.slot_bytes}).encode()
        self._thread = threading.Thread(target=self._run, name="ring server", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:  # closed
                return
            with conn:
                try:
                    socket.send_fds(conn, [self._info], [self.shared.fd])
                    self.handed += 1
                except OSError:
                    log.debug("could not hand the ring at %r out", self.address, exc_info=True)

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()


class RingReader:
    """The headers of what a sender put on its shared ring, read from a mapping of it (:meth:`attach`)."""

    def __init__(self, buffer, slots: int, slot_bytes: int) -> None:
        self._map = buffer
        self.ctl, self.lengths, self.slots = _views(buffer, slots, slot_bytes)
        self.done = int(self.ctl[native.RING_SEQ])  # what was put before this reader came is not its
        self.lost = self.rejected = 0

    @classmethod
    def attach(cls, address: bytes, timeout_s: float = 0.5) -> RingReader | None:
        """Map the ring served at ``address``; None if nobody serves it (not started, or another host)."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_CLOEXEC) as sock:
            sock.settimeout(timeout_s)
            try:
                sock.connect(address)
                info, fds, _flags, _addr = socket.recv_fds(sock, _INFO_MAX, 1)
            except OSError:
                return None
        if not fds:
            return None
        fd = fds[0]
        try:
            spec = json.loads(info)
            slots, slot_bytes = int(spec["slots"]), int(spec["slot_bytes"])
            size = _layout(slots, slot_bytes)[2]
            if os.fstat(fd).st_size < size:
                return None
            buffer = mmap.mmap(fd, size, prot=mmap.PROT_READ)
        except (ValueError, KeyError, TypeError, OSError):
            log.warning("the shared ring at %r is not one this reader knows", address)
            return None
        finally:
            os.close(fd)
        return cls(buffer, slots, slot_bytes)

    def newest_t_aux(self) -> int:
        """``t_aux`` of the newest datagram put (0 if none): for the DM's states, when it last applied."""
        seq = int(self.ctl[native.RING_SEQ])
        if seq == 0:
            return 0
        return int(self.slots[(seq - 1) % len(self.slots), _T_AUX:_T_AUX + 8].view(np.int64)[0])

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame counters and ``t_aux`` stamps (int64) of the datagrams put since the last call, oldest first;
        those the sender put again before they were read are dropped and counted in :attr:`lost`."""
        seq = int(self.ctl[native.RING_SEQ])
        k = len(self.slots)
        start = max(self.done, seq - k)
        self.lost += start - self.done
        self.done = seq
        if start >= seq:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        rows = np.arange(start, seq) % k
        headers = self.slots[rows, :wire.HEADER_SIZE]  # a copy
        overwritten = min(max(0, int(self.ctl[native.RING_SEQ]) - k - start), rows.size)
        self.lost += overwritten
        headers = headers[overwritten:]
        good = np.all(headers[:, :4] == _MAGIC, axis=1)  # the sender's own compiled code wrote them; still checked
        if not good.all():
            self.rejected += int((~good).sum())
            headers = headers[good]
        frames = np.ascontiguousarray(headers[:, _FRAME:_FRAME + 8]).view(np.int64).ravel()
        t_aux = np.ascontiguousarray(headers[:, _T_AUX:_T_AUX + 8]).view(np.int64).ravel()
        return frames, t_aux

    def close(self) -> None:
        self._map = None
