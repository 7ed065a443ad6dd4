"""A stream's ring of datagrams in memory another process of the host can map: its samples without Zenoh.

A :class:`rtc.transport.native.Ring` holds the last datagrams a compiled
sender put on its link, for the thread that publishes their Zenoh copies.
Served (:class:`ServedRing`), its arrays live in an anonymous shared mapping
(``memfd_create``), which :class:`RingServer` hands, as a file descriptor
over a Unix socket of Linux's abstract namespace (``SCM_RIGHTS``), to any
process of the host that asks at the ring's address (:func:`ring_address`).
The reader (:class:`RingReader`) maps it read-only and reads what was put
since its last look, with no message, no wake-up and no thread of the
sender's involved. Like the local link, it needs no set-up and leaves
nothing behind: the socket and the mapping go with the processes that hold
them.

Two readers use it. The RTC reads the DM's applied states' stamps
(``rtc.node.dm_states``): through Zenoh they came on ordinary threads of
both processes and the hub, which a 5 kHz loop's real-time threads starved
for a second and more, and the RTC then took a DM that was applying for a
silent one. The recorder reads whole datagrams of the loop's three compiled
streams (WFS frames, DM commands, DM states: ``rtc.recording.rings``),
whose Zenoh copies it lost by the thousand at 5 kHz (docs/performance.md).
A ring holds :func:`slots_for` seconds of its stream, so that a reader may
be held up that long without losing a sample.

Layout of the mapping: ``ctl`` (4 int64: ``native.RING_*``), ``lengths``
(``slots`` int64), then ``slots`` rows of ``slot_bytes``. The writer puts a
slot, then counts it (x86 does not reorder the stores); a reader takes the
slots counted since its last look and, after copying them, drops those the
writer may have put again meanwhile.
"""
from __future__ import annotations

import json
import logging
import math
import mmap
import os
import socket
import threading

import numpy as np

from rtc.transport import native, wire

log = logging.getLogger(__name__)

CTL_LEN = 4
_FRAME, _T_PUB, _T_AUX = 24, 48, 56  # offsets of the frame counter, t_pub and t_aux in a datagram's wire header
_INFO_MAX = 256
_MAGIC = np.frombuffer(wire.MAGIC, np.uint8)


HOLD_S = 3.0  # at least this much of its stream a served ring holds (its readers may be held up that long)
MIN_SLOTS = 1024
MAX_SLOTS = 1 << 15  # 6.5 s at 5 kHz; about 90 MB of WFS frames, touched when the ring is made


def slots_for(period_ns: int, hold_s: float = HOLD_S) -> int:
    """Slots of a served ring for a stream sent every ``period_ns``: a power of two holding ``hold_s`` or more
    of it, at least :data:`MIN_SLOTS` (also for an unknown period, 0) and at most :data:`MAX_SLOTS`."""
    if period_ns <= 0:
        return MIN_SLOTS
    need = min(MAX_SLOTS, max(MIN_SLOTS, int(math.ceil(hold_s * 1e9 / int(period_ns)))))
    return 1 << (need - 1).bit_length()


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
        self.slots[:] = 0  # every page now, not one first touch every few samples of the sender's real-time path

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
        self._closing = False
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
            if self._closing:
                conn.close()
                return
            with conn:
                try:
                    socket.send_fds(conn, [self._info], [self.shared.fd])
                    self.handed += 1
                except OSError:
                    log.debug("could not hand the ring at %r out", self.address, exc_info=True)

    def close(self) -> None:
        """Stop serving and free the address (another server may bind it at once, as a restarted sender)."""
        if self._sock is None:
            return
        self._closing = True
        # a thread blocked in accept() keeps the socket, and its address, until accept returns: wake it
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_CLOEXEC) as wake:
            wake.settimeout(0.5)
            try:
                wake.connect(self.address)
            except OSError:
                pass
        self._thread.join(1.0)
        self._sock.close()
        self._sock = None


class ServedRing:
    """A compiled sender's :class:`rtc.transport.native.Ring` in shared memory, served at the address of its
    link (:func:`ring_address`; none without a link), holding :func:`slots_for` of its stream.

    ``publish``, ``name``, ``slot_bytes``, ``window_ns``: as for :class:`native.Ring`; ``period_ns``: how
    often the stream is sent.
    """

    def __init__(self, publish, name: str, slot_bytes: int, window_ns: int, period_ns: int,
                 link_address: bytes | None) -> None:
        self.shared = SharedArrays(name.replace("/", "-"), slots_for(period_ns), slot_bytes)
        self.ring = native.Ring(publish, name, slot_bytes, window_ns, slots=self.shared.n_slots,
                                memory=self.shared.arrays)
        self.server = RingServer(self.shared, ring_address(link_address)) if link_address is not None else None

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        self.ring.close()
        self.shared.close()


class RingReader:
    """What a sender put on its shared ring, read from a mapping of it (:meth:`attach`): the headers'
    stamps (:meth:`take`) or whole datagrams (:meth:`take_datagrams`)."""

    def __init__(self, buffer, slots: int, slot_bytes: int, from_oldest: bool = False,
                 identity: tuple[int, int] = (0, 0)) -> None:
        self._map = buffer
        self.identity = identity  # the mapped file's (st_dev, st_ino): which ring this is
        self.ctl, self.lengths, self.slots = _views(buffer, slots, slot_bytes)
        seq = int(self.ctl[native.RING_SEQ])
        # what was put before this reader came is not its, unless it asks for what the ring still holds
        self.done = max(0, seq - slots) if from_oldest else seq
        self.lost = self.rejected = 0

    @classmethod
    def attach(cls, address: bytes, timeout_s: float = 0.5, from_oldest: bool = False,
               populate: bool = False, same_as: RingReader | None = None) -> RingReader | None:
        """Map the ring served at ``address``; None if nobody serves it (not started, or another host).

        ``from_oldest``: the first take starts at the oldest sample the ring still holds (else at the next
        one put). ``populate``: map every page now (a reader of whole datagrams, which would otherwise fault
        each page in on its first read). ``same_as``: a reader returned as it is if the ring served is the
        one it maps (a quiet stream, not a new sender)."""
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
            stat = os.fstat(fd)
            if stat.st_size < size:
                return None
            identity = (stat.st_dev, stat.st_ino)
            if same_as is not None and same_as.identity == identity:
                return same_as
            flags = mmap.MAP_SHARED | (getattr(mmap, "MAP_POPULATE", 0) if populate else 0)
            buffer = mmap.mmap(fd, size, flags=flags, prot=mmap.PROT_READ)
        except (ValueError, KeyError, TypeError, OSError):
            log.warning("the shared ring at %r is not one this reader knows", address)
            return None
        finally:
            os.close(fd)
        return cls(buffer, slots, slot_bytes, from_oldest, identity)

    def newest_t_aux(self) -> int:
        """``t_aux`` of the newest datagram put (0 if none): for the DM's states, when it last applied."""
        seq = int(self.ctl[native.RING_SEQ])
        if seq == 0:
            return 0
        return int(self.slots[(seq - 1) % len(self.slots), _T_AUX:_T_AUX + 8].view(np.int64)[0])

    @property
    def pending(self) -> int:
        """Samples put and not yet taken (more than the ring holds: some are lost already)."""
        return int(self.ctl[native.RING_SEQ]) - self.done

    def _rows(self, width: int | None, limit: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the first ``width`` bytes (None: all) of the slots put since the last take, at most
        ``limit`` of them (None: all), with their lengths; those overwritten before they were copied are
        counted in :attr:`lost`, those without the wire's magic in :attr:`rejected`."""
        seq = int(self.ctl[native.RING_SEQ])
        k = len(self.slots)
        start = max(self.done, seq - k + 1)  # slot seq % k may be being written now
        self.lost += start - self.done
        end = seq if limit is None else min(seq, start + limit)
        self.done = max(start, end)
        if start >= end:
            return np.zeros((0, width or self.slots.shape[1]), np.uint8), np.zeros(0, np.int64)
        idx = np.arange(start, end) % k
        rows, lengths = self.slots[idx, :width], self.lengths[idx]  # copies
        overwritten = min(max(0, int(self.ctl[native.RING_SEQ]) + 1 - k - start), idx.size)  # one in progress
        self.lost += overwritten
        rows, lengths = rows[overwritten:], lengths[overwritten:]
        good = np.all(rows[:, :4] == _MAGIC, axis=1)  # the sender's own compiled code wrote them; still checked
        if not good.all():
            self.rejected += int((~good).sum())
            rows, lengths = rows[good], lengths[good]
        return rows, lengths

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame counters and ``t_aux`` stamps (int64) of the datagrams put since the last call, oldest first;
        those the sender put again before they were read are dropped and counted in :attr:`lost`."""
        headers, _lengths = self._rows(wire.HEADER_SIZE, None)
        frames = np.ascontiguousarray(headers[:, _FRAME:_FRAME + 8]).view(np.int64).ravel()
        t_aux = np.ascontiguousarray(headers[:, _T_AUX:_T_AUX + 8]).view(np.int64).ravel()
        return frames, t_aux

    def take_datagrams(self, limit: int | None = None, after_ns: int = 0) -> tuple[bytes, bytes, int, int]:
        """The datagrams put since the last call (at most ``limit``; the rest stay for the next), as one bus
        batch (``rtc.transport.wire.encode_batch``'s payloads and headers) of those published after
        ``after_ns`` (their ``t_pub``): ``(payload, headers, samples, newest t_pub)`` (0: none)."""
        rows, lengths = self._rows(None, limit)
        if rows.shape[0]:
            t_pub = np.ascontiguousarray(rows[:, _T_PUB:_T_PUB + 8]).view(np.int64).ravel()
            keep = t_pub > after_ns
            if not keep.all():
                rows, lengths, t_pub = rows[keep], lengths[keep], t_pub[keep]
        n = rows.shape[0]
        if n == 0:
            return b"", b"", 0, 0
        headers = rows[:, :wire.HEADER_SIZE].tobytes()
        if (lengths == lengths[0]).all():
            payload = rows[:, wire.HEADER_SIZE:int(lengths[0])].tobytes()
        else:
            payload = b"".join(rows[i, wire.HEADER_SIZE:int(lengths[i])].tobytes() for i in range(n))
        return payload, headers, n, int(t_pub[-1])

    def close(self) -> None:
        self._map = None
