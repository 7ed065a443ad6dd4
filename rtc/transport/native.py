"""The local link's per-message path in compiled code: receive, check and send wire samples.

A sample on the loop's critical path crosses three processes per frame
(WFS frame -> RTC, command -> DM, DM state -> WFS camera). Written in
Python, the receive side of each hop (``recv``, split, claim, the header's
``struct``, the checks, a ``Sample``) and the send side (the header,
``sendmsg``) cost tens of microseconds of interpreter per message on a
cold core, several times the system calls themselves
(docs/performance.md). Here the system calls and the byte work are one
compiled call each, holding no GIL:

* :func:`take` receives every datagram queued on a link's socket (the
  first one blocking, if asked), checks each header and payload as
  :func:`rtc.transport.wire.decode` does (same reasons, same order), counts
  the rejects, notes each datagram's identity for the consumer's
  :class:`rtc.transport.local_link.Claims`, and keeps the last good one;
* :func:`send` writes a sample's 64-byte header and payload into a buffer
  and sends it as one datagram.

The bytes on the link are the same as before: :mod:`rtc.transport.wire`
stays the definition of the format, and tests hold the two equal.
:class:`LinkInbox` and :class:`LinkOutbox` are the Python ends.
"""
from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time

import numpy as np
from numba import njit, types

from rtc.transport import wire

log = logging.getLogger(__name__)

# libc by symbol name (linked when the code loads, so the compiled functions can be cached); pointers as intp
_recv = types.ExternalFunction("recv", types.intp(types.int32, types.intp, types.uintp, types.int32))
_sendto = types.ExternalFunction("sendto", types.intp(types.int32, types.intp, types.uintp, types.int32,
                                                      types.intp, types.uint32))
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
_ppoll = types.ExternalFunction("ppoll", types.int32(types.intp, types.uint64, types.intp, types.intp))
_clock_nanosleep = types.ExternalFunction("clock_nanosleep", types.int32(types.int32, types.int32, types.intp,
                                                                         types.intp))
TIMER_ABSTIME = 1

MSG_DONTWAIT = 0x40
CLOCK_REALTIME = 0
HEADER = wire.HEADER_SIZE
VERSION = wire.PROTOCOL_VERSION
MAX_NDIM = wire.MAX_NDIM

# reject reasons by index, in the order wire.decode tests them
REASONS = (wire.Reason.BAD_HEADER, wire.Reason.BAD_MAGIC, wire.Reason.BAD_VERSION, wire.Reason.BAD_DTYPE,
           wire.Reason.BAD_SIZE, wire.Reason.DTYPE_MISMATCH, wire.Reason.SHAPE_MISMATCH, wire.Reason.NONFINITE)
_BAD_HEADER, _BAD_MAGIC, _BAD_VERSION, _BAD_DTYPE, _BAD_SIZE, _DTYPE_MISMATCH, _SHAPE_MISMATCH, _NONFINITE = range(8)
GOOD = -1

# item size by wire code (0: not a wire code), and the codes whose items are float32 / float64 numbers
ITEMSIZE = np.zeros(256, np.int64)
for _dt, _code in wire.DTYPE_CODES.items():
    ITEMSIZE[_code] = _dt.itemsize
F4 = _F4 = wire.DTYPE_CODES[np.dtype("<f4")]
U2 = wire.DTYPE_CODES[np.dtype("<u2")]
_C8 = wire.DTYPE_CODES[np.dtype("<c8")]
_F8 = wire.DTYPE_CODES[np.dtype("<f8")]
_MAGIC = np.frombuffer(wire.MAGIC, np.uint8).copy()

# META fields written by take(): the kept datagram's header, decoded
META_SIZE, META_CODE, META_NDIM, META_SHAPE, META_FRAME, META_T_EXP, META_T_READ, META_T_PUB, META_T_AUX = (
    0, 1, 2, 3, 7, 8, 9, 10, 11)
META_LEN = 12


@njit(nogil=True, cache=True)
def sleep_until(t_ns: int, ts: np.ndarray) -> None:
    """Sleep until the wall-clock time ``t_ns`` (CLOCK_REALTIME, absolute), ``ts`` an int64 pair to use."""
    ts[0] = t_ns // 1_000_000_000
    ts[1] = t_ns % 1_000_000_000
    _clock_nanosleep(CLOCK_REALTIME, TIMER_ABSTIME, ts.ctypes.data, 0)


@njit(nogil=True, cache=True)
def now_ns(ts: np.ndarray) -> int:
    """``time.time_ns()`` (CLOCK_REALTIME) into and from the int64 pair ``ts``."""
    _clock_gettime(CLOCK_REALTIME, ts.ctypes.data)
    return ts[0] * 1_000_000_000 + ts[1]


@njit(nogil=True, cache=True)
def _poll_fd(fd: int, timeout_ns: int) -> bool:
    """Whether socket ``fd`` has a datagram queued, waiting up to ``timeout_ns`` (0: just ask; -1: no limit)."""
    pfd = np.zeros(1, np.int64)  # struct pollfd {int fd; short events; short revents}: POLLIN = 1
    pfd[0] = np.int64(fd) | (np.int64(1) << 32)
    spec = np.zeros(2, np.int64)
    if timeout_ns >= 0:
        spec[0] = timeout_ns // 1_000_000_000
        spec[1] = timeout_ns % 1_000_000_000
    n = _ppoll(pfd.ctypes.data, 1, spec.ctypes.data if timeout_ns >= 0 else 0, 0)
    return n > 0 and ((pfd[0] >> 48) & 1) == 1


@njit(nogil=True, cache=True)
def wait_either(fd_a: int, fd_b: int, timeout_ns: int) -> bool:
    """Wait up to ``timeout_ns`` until socket ``fd_a`` or ``fd_b`` has a datagram queued; whether one has."""
    pfd = np.zeros(2, np.int64)
    pfd[0] = np.int64(fd_a) | (np.int64(1) << 32)
    pfd[1] = np.int64(fd_b) | (np.int64(1) << 32)
    spec = np.zeros(2, np.int64)
    spec[0] = timeout_ns // 1_000_000_000
    spec[1] = timeout_ns % 1_000_000_000
    return _ppoll(pfd.ctypes.data, 2, spec.ctypes.data, 0) > 0


@njit(nogil=True, cache=True)
def readable(fd: int) -> bool:
    """Whether socket ``fd`` has a datagram queued (no wait)."""
    return _poll_fd(fd, 0)


@njit(nogil=True, cache=True)
def wait_readable(fd: int, until_ns: int, ts: np.ndarray) -> bool:
    """Wait until socket ``fd`` has a datagram or the wall clock reaches ``until_ns``; whether one came."""
    left = until_ns - now_ns(ts)
    return _poll_fd(fd, left) if left > 0 else readable(fd)


@njit(nogil=True, cache=True)
def _u32(b: np.ndarray, o: int) -> int:
    return np.int64(b[o]) | (np.int64(b[o + 1]) << 8) | (np.int64(b[o + 2]) << 16) | (np.int64(b[o + 3]) << 24)


@njit(nogil=True, cache=True)
def i64(b: np.ndarray, o: int) -> int:
    """The little-endian int64 at byte ``o`` of ``b`` (uint8)."""
    v = np.uint64(0)
    for i in range(8):
        v |= np.uint64(b[o + i]) << np.uint64(8 * i)
    return np.int64(v)


@njit(nogil=True, cache=True)
def _put_u32(b: np.ndarray, o: int, v: int) -> None:
    for i in range(4):
        b[o + i] = (v >> (8 * i)) & 0xFF


@njit(nogil=True, cache=True)
def _put_i64(b: np.ndarray, o: int, v: int) -> None:
    u = np.uint64(v)
    for i in range(8):
        b[o + i] = np.uint8((u >> np.uint64(8 * i)) & np.uint64(0xFF))


@njit(nogil=True, cache=True)
def _header(b: np.ndarray, o: int, limit: int) -> int:
    """The payload size the header at ``b[o:o + 64]`` announces, or ``-1 - reason``; sizes above ``limit``
    come back as ``limit + 1`` (no overflow)."""
    for i in range(4):
        if b[o + i] != _MAGIC[i]:
            return -1 - _BAD_MAGIC
    if (np.int64(b[o + 4]) | (np.int64(b[o + 5]) << 8)) != VERSION:
        return -1 - _BAD_VERSION
    code = np.int64(b[o + 6])
    if ITEMSIZE[code] == 0:
        return -1 - _BAD_DTYPE
    ndim = np.int64(b[o + 7])
    if ndim > MAX_NDIM:
        return -1 - _BAD_HEADER
    count = 1  # exact while it fits, else saturated above the limit (no overflow; a later 0 dim gives 0)
    for d in range(ndim):
        count *= _u32(b, o + 8 + 4 * d)
        if count > limit:
            count = limit + 1
    size = count * ITEMSIZE[code]
    return size if size <= limit else limit + 1


@njit(nogil=True, cache=True)
def check(b: np.ndarray, n: int, want_code: int, want_shape: np.ndarray, nonfinite: bool) -> int:
    """Why the datagram ``b[:n]`` is rejected (an index into :data:`REASONS`), or :data:`GOOD`.

    ``want_code`` 0 and ``want_shape[0]`` -1: any; otherwise ``want_shape`` holds the wanted ndim, then the
    dimensions. ``nonfinite``: reject a float payload holding a NaN or an infinity.
    """
    if n < HEADER:
        return _BAD_HEADER
    size = _header(b, 0, n)
    if size < 0:
        return -1 - size
    if n - HEADER != size:
        return _BAD_SIZE
    code = np.int64(b[6])
    ndim = np.int64(b[7])
    if want_code > 0 and code != want_code:
        return _DTYPE_MISMATCH
    if want_shape[0] >= 0:
        if ndim != want_shape[0]:
            return _SHAPE_MISMATCH
        for d in range(ndim):
            if _u32(b, 8 + 4 * d) != want_shape[1 + d]:
                return _SHAPE_MISMATCH
    if nonfinite and size > 0:
        if code == _F4 or code == _C8:
            v = b[HEADER:n].view(np.float32)
            for i in range(v.size):
                if not math.isfinite(v[i]):
                    return _NONFINITE
        elif code == _F8:
            w = b[HEADER:n].view(np.float64)
            for i in range(w.size):
                if not math.isfinite(w[i]):
                    return _NONFINITE
    return GOOD


@njit(nogil=True, cache=True)
def stamps(att: np.ndarray, payload_size: int, frames: np.ndarray, t_aux: np.ndarray) -> int:
    """Frame counters and ``t_aux`` stamps of a message's samples (one, or a batch), from the headers alone.

    Each header is checked as :func:`rtc.transport.wire.split` and :func:`rtc.transport.wire.decode` check
    it, and their payload sizes must add up to ``payload_size``; the payloads are not read. Returns how many
    samples, or ``-1 - reason`` (:data:`REASONS`) for a malformed message (also when there are more than
    ``frames`` holds).
    """
    if att.size == 0 or att.size % HEADER:
        return -1 - _BAD_HEADER
    k = att.size // HEADER
    if k > frames.size:
        return -1 - _BAD_HEADER
    total = 0
    for i in range(k):
        o = i * HEADER
        size = _header(att, o, payload_size)
        if size < 0:
            return size
        total += size
        if total > payload_size:
            return -1 - _BAD_SIZE
        frames[i] = i64(att, o + 24)
        t_aux[i] = i64(att, o + 56)
    return k if total == payload_size else -1 - _BAD_SIZE


@njit(nogil=True, cache=True)
def take(fd: int, rows: np.ndarray, block: bool, want_code: int, want_shape: np.ndarray, nonfinite: bool,
         ts: np.ndarray, rejects: np.ndarray, ids: np.ndarray, meta: np.ndarray) -> tuple:
    """Every datagram queued on socket ``fd`` (the first one waited for if ``block``), checked.

    Datagrams go into the rows of ``rows`` (2, capacity) in turn; the last good one's row is kept.
    Returns ``(received, n_ids, good, kept_row, t_receive_ns, woken)``: datagrams read (empty wake-ups
    not counted), identities noted in ``ids`` ((frame, t_publish) per datagram with a whole header, up
    to ``len(ids)``), good ones, the kept row (-1: none) and when it was read; ``woken``: an empty
    datagram came. Rejects are added to ``rejects`` by :data:`REASONS` index; the kept datagram's
    header goes into ``meta`` (``META_*``).
    """
    received = 0
    n_ids = 0
    good = 0
    kept = -1
    t_kept = 0
    woken = False
    flags = 0 if block else MSG_DONTWAIT
    cap = rows.shape[1]
    while True:
        r = 1 if kept == 0 else 0
        row = rows[r]
        n = _recv(fd, row.ctypes.data, cap, flags)
        flags = MSG_DONTWAIT
        if n < 0:
            break
        if n == 0:
            woken = True
            continue
        t = now_ns(ts)
        received += 1
        if n >= HEADER and n_ids < ids.shape[0]:
            ids[n_ids, 0] = i64(row, 24)
            ids[n_ids, 1] = i64(row, 48)
            n_ids += 1
        reason = check(row, n, want_code, want_shape, nonfinite)
        if reason != GOOD:
            rejects[reason] += 1
            continue
        good += 1
        kept, t_kept = r, t
        read_meta(row, n, meta)
    return received, n_ids, good, kept, t_kept, woken


@njit(nogil=True, cache=True)
def note_ids(ids: np.ndarray, n_ids: int, id_ring: np.ndarray, counters: np.ndarray, at: int) -> None:
    """The first ``n_ids`` identities of ``ids`` into the ring ``id_ring``, ``counters[at]`` counting them
    all (for a :class:`rtc.transport.inputs.Forwarder`, which drops Zenoh's copies of what they name)."""
    for i in range(n_ids):
        slot = counters[at] % id_ring.shape[0]
        id_ring[slot, 0] = ids[i, 0]
        id_ring[slot, 1] = ids[i, 1]
        counters[at] += 1


def merged_rejects(reasons: tuple, counts: np.ndarray, counter: wire.RejectCounter) -> dict[str, int]:
    """``counter``'s rejects by reason, plus compiled code's ``counts`` (by ``reasons`` index)."""
    merged = counter.as_dict()
    for reason, n in zip(reasons, counts.tolist()):
        if n:
            merged[reason.value] = merged.get(reason.value, 0) + n
    return merged


@njit(nogil=True, cache=True)
def read_meta(b: np.ndarray, n: int, meta: np.ndarray) -> None:
    """The header of the (checked) datagram ``b[:n]`` into ``meta`` (``META_*``)."""
    meta[META_SIZE] = n - HEADER
    meta[META_CODE] = b[6]
    meta[META_NDIM] = b[7]
    for d in range(4):
        meta[META_SHAPE + d] = _u32(b, 8 + 4 * d)
    for i in range(5):
        meta[META_FRAME + i] = i64(b, 24 + 8 * i)


@njit(nogil=True, cache=True)
def write_header(out: np.ndarray, code: int, shape: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int,
                 t_publish_ns: int, t_aux_ns: int) -> None:
    """The 64-byte wire header into ``out[:64]`` (``shape``: ndim, then the dimensions)."""
    ndim = shape[0]
    for i in range(4):
        out[i] = _MAGIC[i]
    out[4] = VERSION & 0xFF
    out[5] = VERSION >> 8
    out[6] = code
    out[7] = ndim
    for d in range(4):
        _put_u32(out, 8 + 4 * d, shape[1 + d] if d < ndim else 0)
    _put_i64(out, 24, frame)
    _put_i64(out, 32, t_exposure_ns)
    _put_i64(out, 40, t_readout_ns)
    _put_i64(out, 48, t_publish_ns)
    _put_i64(out, 56, t_aux_ns)


@njit(nogil=True, cache=True)
def send_in_place(fd: int, address: np.ndarray, out: np.ndarray, n_payload: int, code: int, shape: np.ndarray,
                  frame: int, t_exposure_ns: int, t_readout_ns: int, t_aux_ns: int, ts: np.ndarray) -> tuple:
    """Send the payload already in ``out[64:64 + n_payload]`` with its header written now, to ``address``.

    The publish stamp is taken just before the send. Returns ``(sent, t_publish_ns, length)``; ``sent`` is
    False when the datagram did not go (no consumer bound, a full queue: the caller asks the socket why).
    """
    t_pub = now_ns(ts)
    write_header(out, code, shape, frame, t_exposure_ns, t_readout_ns, t_pub, t_aux_ns)
    n = HEADER + n_payload
    sent = _sendto(fd, out.ctypes.data, n, MSG_DONTWAIT, address.ctypes.data, address.size)
    return sent == n, t_pub, n


@njit(nogil=True, cache=True)
def copy_into(dst: np.ndarray, at: int, src: np.ndarray, n: int) -> None:
    """``dst[at:at + n] = src[:n]`` as a loop. A compiled slice assignment from an array brings numba's
    shape-mismatch message with it, whose string formatting is most of a small function's compile time,
    again in every process that compiles one."""
    for i in range(n):
        dst[at + i] = src[i]


@njit(nogil=True, cache=True)
def send(fd: int, address: np.ndarray, out: np.ndarray, payload: np.ndarray, code: int, shape: np.ndarray,
         frame: int, t_exposure_ns: int, t_readout_ns: int, t_aux_ns: int, ts: np.ndarray) -> tuple:
    """:func:`send_in_place` of ``payload``'s bytes, copied into ``out`` first."""
    copy_into(out, HEADER, payload, payload.size)
    return send_in_place(fd, address, out, payload.size, code, shape, frame, t_exposure_ns, t_readout_ns,
                         t_aux_ns, ts)


def signed(frame: int) -> int:
    """A u64 frame counter as the int64 of the same bits (the compiled code's type)."""
    return frame - (1 << 64) if frame >= 1 << 63 else frame


def unsigned(frame: int) -> int:
    """:func:`signed`'s inverse: the wire's u64 frame counter."""
    return frame % (1 << 64)


def identity(ids: np.ndarray, i: int) -> tuple[int, int]:
    """The ``i``-th identity :func:`take` noted, as :func:`rtc.transport.wire.identity` gives it."""
    return unsigned(int(ids[i, 0])), int(ids[i, 1])


def sockaddr(address: bytes) -> np.ndarray:
    """``struct sockaddr_un`` bytes of a Unix socket ``address`` (family, then the path; abstract: leading NUL)."""
    return np.frombuffer(np.uint16(socket.AF_UNIX).tobytes() + address, np.uint8).copy()


def want(expect: tuple | None) -> tuple[int, np.ndarray]:
    """:func:`check`'s ``want_code`` and ``want_shape`` for an ``expect`` ``(dtype, shape)`` (None: any)."""
    shape = np.full(1 + wire.MAX_NDIM, -1, np.int64)
    if expect is None:
        return 0, shape
    dims = tuple(expect[1])
    shape[0] = len(dims)
    shape[1:1 + len(dims)] = dims
    return wire.DTYPE_CODES[wire.wire_dtype(expect[0])], shape


class LinkInbox:
    """The receive side of one link in compiled code: :func:`take` with its buffers, and the kept sample.

    ``expect``/``reject_nonfinite`` as for :func:`rtc.transport.wire.decode`. :meth:`take` returns what
    :func:`take` returns; :meth:`sample` is the kept datagram as a :class:`rtc.transport.wire.Sample` with
    its own copy of the array (the buffers are reused).
    """

    def __init__(self, fd: int, expect: tuple | None, reject_nonfinite: bool, key: str,
                 capacity: int = 1 << 16, max_ids: int = 64) -> None:
        self.fd, self.key = fd, key
        self.rows = np.zeros((2, capacity), np.uint8)
        self.code, self.shape = want(expect)
        self.nonfinite = reject_nonfinite
        self.ts = np.zeros(2, np.int64)
        self.rejects = np.zeros(len(REASONS), np.int64)
        self.ids = np.zeros((max_ids, 2), np.int64)
        self.meta = np.zeros(META_LEN, np.int64)

    def kept_identity(self) -> tuple[int, int]:
        """The identity of the sample the last :meth:`take` kept."""
        return unsigned(int(self.meta[META_FRAME])), int(self.meta[META_T_PUB])

    def take(self, block: bool) -> tuple:
        return take(self.fd, self.rows, block, self.code, self.shape, self.nonfinite, self.ts, self.rejects,
                    self.ids, self.meta)

    def rejected(self) -> list[wire.Reason]:
        """The reasons :meth:`take` counted since the last call, one per reject."""
        out = [REASONS[i] for i in np.flatnonzero(self.rejects) for _ in range(int(self.rejects[i]))]
        self.rejects[:] = 0
        return out

    def sample(self, row: int) -> wire.Sample:
        """The sample kept in ``row`` by the last :meth:`take`."""
        return self._sample(self.rows[row], self.meta)

    def _sample(self, b: np.ndarray, meta: np.ndarray) -> wire.Sample:
        return sample_of(b, meta, self.key)


def sample_of(b: np.ndarray, meta: np.ndarray, key: str) -> wire.Sample:
    """The checked datagram ``b`` (its header decoded in ``meta``, :func:`read_meta`) as a
    :class:`rtc.transport.wire.Sample` with its own copy of the array (the buffers are reused)."""
    m = meta.tolist()
    ndim = m[META_NDIM]
    dt = wire.CODE_DTYPES[m[META_CODE]]
    array = b[HEADER:HEADER + m[META_SIZE]].view(dt).reshape(m[META_SHAPE:META_SHAPE + ndim]).copy()
    return wire.Sample(array, unsigned(m[META_FRAME]), m[META_T_EXP], m[META_T_READ], m[META_T_PUB], m[META_T_AUX], key)


class LinkOutbox:
    """The send side of one link in compiled code: :func:`send` with its buffer and the consumer's address."""

    def __init__(self, fd: int, address: bytes, capacity: int = 1 << 16) -> None:
        self.fd = fd
        self.address = sockaddr(address)
        self.out = np.zeros(capacity, np.uint8)
        self.ts = np.zeros(2, np.int64)
        self._shapes: dict[tuple, np.ndarray] = {}

    def shape_of(self, shape: tuple[int, ...]) -> np.ndarray:
        s = self._shapes.get(shape)
        if s is None:
            s = np.zeros(1 + wire.MAX_NDIM, np.int64)
            s[0] = len(shape)
            s[1:1 + len(shape)] = shape
            self._shapes[shape] = s
        return s

    def send(self, array: np.ndarray, code: int, frame: int, t_exposure_ns: int, t_readout_ns: int,
             t_aux_ns: int) -> tuple[bool, int, int]:
        """``(sent, t_publish_ns, length)`` of :func:`send` for a C-contiguous little-endian ``array``."""
        return send(self.fd, self.address, self.out, array.reshape(-1).view(np.uint8), code,
                    self.shape_of(array.shape), signed(frame), t_exposure_ns, t_readout_ns, t_aux_ns, self.ts)

    def encoded(self, length: int) -> tuple[bytes, bytes]:
        """``(payload, attachment)`` of the datagram last written (for the Zenoh copy)."""
        return self.out[HEADER:length].tobytes(), self.out[:HEADER].tobytes()


@njit(nogil=True, cache=True)
def unseen(att: np.ndarray, id_ring: np.ndarray, out: np.ndarray) -> int:
    """Which headers of a message (``att``: one or a batch) name a sample not in ``id_ring``; how many.

    ``out[i]`` is set for each such header (a header cut short counts as unseen: its consumer rejects it).
    """
    k = (att.size + HEADER - 1) // HEADER
    n = 0
    for i in range(min(k, out.size)):
        o = i * HEADER
        seen = False
        if o + HEADER <= att.size:
            frame, t_pub = i64(att, o + 24), i64(att, o + 48)
            for j in range(id_ring.shape[0]):
                if id_ring[j, 0] == frame and id_ring[j, 1] == t_pub:
                    seen = True
                    break
        out[i] = not seen
        n += not seen
    return n


# --- the Zenoh copies of a stream sent in compiled code: a ring the sender writes, a thread that publishes it

RING_SEQ, RING_SIGNALLED, RING_T_FIRST = 0, 1, 2  # Ring.ctl: samples put, put when last signalled, first since
COPIES_DEPTH = 256  # the most samples one turn of a ring's publisher sends as Zenoh copies


@njit(nogil=True, cache=True)
def signal(signal_fd: int, signal_address: np.ndarray) -> None:
    """An empty datagram to ``signal_address`` from ``signal_fd``: wakes the thread that waits on it."""
    _sendto(signal_fd, signal_address.ctypes.data, 0, MSG_DONTWAIT, signal_address.ctypes.data, signal_address.size)


@njit(nogil=True, cache=True)
def ring_put(slots: np.ndarray, lengths: np.ndarray, ctl: np.ndarray, src: np.ndarray, n: int, window_ns: int,
             t_ns: int, signal_fd: int, signal_address: np.ndarray) -> None:
    """Copy the datagram ``src[:n]`` into the ring's next slot, then wake its publisher (an empty datagram
    to ``signal_address``) if ``window_ns`` is 0 or the first sample since the last wake is that old."""
    seq = ctl[RING_SEQ]
    slot = seq % slots.shape[0]
    copy_into(slots[slot], 0, src, n)
    lengths[slot] = n
    written(ctl, window_ns, t_ns, signal_fd, signal_address)


@njit(nogil=True, cache=True)
def written(ctl: np.ndarray, window_ns: int, t_ns: int, signal_fd: int, signal_address: np.ndarray) -> None:
    """Count the slot just written (``ctl``: ``RING_*``), then wake the reader (:func:`signal`) if
    ``window_ns`` is 0 or the first slot since the last wake was written ``window_ns`` before ``t_ns``."""
    seq = ctl[RING_SEQ]
    if ctl[RING_SIGNALLED] == seq:  # the first since the last wake
        ctl[RING_T_FIRST] = t_ns
    ctl[RING_SEQ] = seq + 1  # x86: the slot's bytes are visible before the count (stores are not reordered)
    if window_ns == 0 or t_ns - ctl[RING_T_FIRST] >= window_ns:
        ctl[RING_SIGNALLED] = seq + 1
        signal(signal_fd, signal_address)


class Waker:
    """A datagram socket bound to an address of its own, which a Python thread waits on (:attr:`sock`) and
    compiled code wakes with :func:`signal` (or :func:`ring_put`) from :attr:`signal_fd` to
    :attr:`signal_address`."""

    def __init__(self, name: str, timeout_s: float) -> None:
        address = f"\0ghost-{name}:{os.getpid()}:{id(self)}".encode()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.sock.bind(address)
        self.sock.settimeout(timeout_s)
        self.signal_fd = self.sock.fileno()  # sending to its own address from this socket
        self.signal_address = sockaddr(address)

    def wake(self) -> None:
        """Wake the waiting thread from Python."""
        try:
            self.sock.sendto(b"", self.signal_address[2:].tobytes())
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()


class Ring:
    """The Zenoh copies of one linked stream, written by compiled code and published by a thread of its own.

    The compiled sender puts each datagram it sent on the link into a slot (:func:`ring_put`) and, once per
    ``window_ns`` (every sample when 0, as :class:`rtc.transport.bus.Batch` does below two frames per
    window), wakes the publisher with an empty datagram on a socket of the ring's own. The publisher
    (:meth:`run`) publishes what was put since its last turn as one batch message (one sample: a message of
    its own), and on its own every ``window_ns`` or 20 ms, what a stream that went quiet left. Samples the
    publisher fell more than ``depth`` samples behind on are lost to the copies and counted in ``dropped``
    (``depth``: ``len(slots)`` or :data:`COPIES_DEPTH`, whichever is less, so that a publisher starved for a
    while sends no batch larger than that). ``memory``: the three arrays (``ctl``, ``lengths``, ``slots``) to
    use, e.g. shared ones another process reads (:class:`rtc.transport.shared_ring.SharedArrays`), which may
    hold many more samples than the copies need.
    """

    def __init__(self, publish, name: str, slot_bytes: int, window_ns: int, slots: int = COPIES_DEPTH,
                 memory: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        self.publish, self.name, self.window_ns = publish, name, window_ns
        if memory is None:
            self.ctl, self.lengths, self.slots = (np.zeros(4, np.int64), np.zeros(slots, np.int64),
                                                  np.zeros((slots, slot_bytes), np.uint8))
        else:  # (ctl, lengths, slots) where another process may read them (rtc.transport.shared_ring)
            self.ctl, self.lengths, self.slots = memory
        self.messages = self.samples = self.dropped = 0
        self._done = 0
        self._waker = Waker(f"ring:{name}", max(window_ns / 1e9, 0.02))
        self.signal_fd, self.signal_address = self._waker.signal_fd, self._waker.signal_address
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.run, name=f"ring {name}", daemon=True)
        self._thread.start()

    def run(self) -> None:
        while not self._stop.is_set():
            try:
                self._waker.sock.recv(1)
                quiet_ns = 0
            except (TimeoutError, OSError):
                quiet_ns = self.window_ns
            if self._stop.is_set():
                break
            try:
                self.flush(quiet_ns)
            except Exception:  # noqa: BLE001 - a closed publisher must not end the thread's loop
                log.debug("ring %s: publishing failed", self.name, exc_info=True)
        self.flush()

    def flush(self, quiet_ns: int = 0) -> None:
        """Publish what was put and not yet published (``quiet_ns``: only if its first is that old)."""
        seq = int(self.ctl[RING_SEQ])
        if seq == self._done or quiet_ns and time.time_ns() - int(self.ctl[RING_T_FIRST]) < quiet_ns:
            return
        k = len(self.slots)
        start = max(self._done, seq - min(k, COPIES_DEPTH))
        items = []
        for s in range(start, seq):
            slot = s % k
            n = int(self.lengths[slot])
            items.append((self.slots[slot, HEADER:n].tobytes(), self.slots[slot, :HEADER].tobytes()))
        overwritten = max(0, int(self.ctl[RING_SEQ]) + 1 - k - start)  # put again (or being put) while copied
        self.dropped += start - self._done + overwritten
        items = items[overwritten:]
        self._done = seq
        if not items:
            return
        self.messages += 1
        self.samples += len(items)
        if len(items) == 1:
            self.publish(items[0][0], items[0][1])
        else:
            self.publish(*wire.encode_batch(items))

    def close(self) -> None:
        self._stop.set()
        self._waker.wake()
        self._thread.join(2.0)
        self._waker.close()


WARM_UP_PARTS = ("link", "stamps", "unseen")


def warm_up(*parts: str) -> None:
    """Compile (or load from numba's cache) the functions here that Python calls, with the types it calls
    them with, on dummy data, so that no first call compiles while a loop runs (compiling holds the GIL for
    up to seconds). ``parts`` (:data:`WARM_UP_PARTS`; none: all): ``link`` (:class:`LinkInbox.take`,
    :class:`LinkOutbox.send`), ``stamps``, ``unseen``. Each user
    warms what it calls when it is built (loading one function from the cache takes milliseconds, seconds
    under ``tracemalloc``)."""
    parts = parts or WARM_UP_PARTS
    datagram = np.frombuffer(b"".join(wire.encode(np.zeros(4, np.float32), 0, 0, 0)[::-1]), np.uint8).copy()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
        s.setblocking(False)
        inbox = LinkInbox(s.fileno(), ("<f4", (4,)), True, "warm-up", capacity=256)
        if "link" in parts:
            inbox.take(False)
            LinkOutbox(s.fileno(), b"\0ghost-warm-up-nobody", capacity=256).send(np.zeros(4, np.float32), F4, 0, 0,
                                                                                 0, 0)
    if "stamps" in parts:
        stamps(datagram[:HEADER], 16, np.zeros(1, np.int64), np.zeros(1, np.int64))
    if "unseen" in parts:
        unseen(datagram[:HEADER], np.zeros((1, 2), np.int64), np.zeros(1, np.bool_))
