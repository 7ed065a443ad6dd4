"""A stream's batch of samples to its recorded messages in compiled code: the recorder's fast path.

At 5 kHz the loop's streams bring the recorder some 16 000 samples a second,
in batches (``rtc.transport.bus``, ``runtime.bus.batch_us``). Decoding each
into a :class:`rtc.transport.wire.Sample` and filling a protobuf message for
it cost the writer about three quarters of its time per sample
(docs/performance.md, "The recorder's batches in compiled code").
:func:`encode_batch` writes every message of a batch in one call instead:
it checks each header against the layout of the topic's first sample
(magic, version, dtype, shape), then writes the message
:meth:`rtc.recording.schemas.ArrayEncoder.encode` would write, byte for
byte: the stamps (``timestamp`` and the ``ghost`` field, proto3 varints,
zero fields left out), the topic's constant fields, the data field's tag and
length, and the array's bytes as they came. A batch that does not match the
layout in every header (a new shape, a malformed header) is left to the
Python path, which writes or rejects it as before.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from rtc.transport import wire
from rtc.transport.native import copy_into, i64

LAYOUT = slice(0, 24)  # the header's magic, version, dtype code, ndim and dimensions
_H = wire.HEADER_SIZE
_SEVEN = np.uint64(7)
_LOW7 = np.uint64(0x7F)
_HIGH = np.uint64(0x80)
_STAMP_MAX = 1 + 10  # tag and varint of one int64 field


@njit(nogil=True, cache=True)
def _varint_len(v: np.uint64) -> int:
    n = 1
    while v >= _HIGH:
        v >>= _SEVEN
        n += 1
    return n


@njit(nogil=True, cache=True)
def _put_varint(out: np.ndarray, o: int, v: np.uint64) -> int:
    while v >= _HIGH:
        out[o] = np.uint8((v & _LOW7) | _HIGH)
        v >>= _SEVEN
        o += 1
    out[o] = np.uint8(v)
    return o + 1


@njit(nogil=True, cache=True)
def encode_batch(att: np.ndarray, payload: np.ndarray, layout: np.ndarray, nbytes: int, timestamp: bool,
                 ghost_tag: np.ndarray, info_tail: np.ndarray, body: np.ndarray, out: np.ndarray,
                 offsets: np.ndarray, t_pub: np.ndarray) -> int:
    """The messages of the batch ``att`` (headers) / ``payload`` into ``out``; how many (-1: not this layout).

    Message ``i`` is ``out[offsets[i]:offsets[i + 1]]`` and its sample's publish stamp ``t_pub[i]``.
    ``layout``: the first 24 header bytes every sample must have; ``nbytes``: each sample's array bytes;
    ``timestamp``: whether the schema has a ``timestamp`` (field 1) before ``ghost``; ``ghost_tag``: the
    ``ghost`` field's tag; ``info_tail``: its dtype and shape fields, serialised; ``body``: the topic's
    constant fields and the data field's tag and length. ``out`` holds at least
    :func:`capacity` bytes for the batch, ``offsets`` and ``t_pub`` one more and one entry per sample.
    """
    n = att.size // _H
    if n == 0 or n * _H != att.size or payload.size != n * nbytes or n + 1 > offsets.size:
        return -1
    for i in range(n):
        h = i * _H
        for j in range(layout.size):
            if att[h + j] != layout[j]:
                return -1
    o = 0
    for i in range(n):
        h = i * _H
        offsets[i] = o
        t_exposure, t_publish = i64(att, h + 32), i64(att, h + 48)
        stamps = (np.uint64(i64(att, h + 24)), np.uint64(t_exposure), np.uint64(i64(att, h + 40)),
                  np.uint64(t_publish), np.uint64(i64(att, h + 56)))
        t_pub[i] = t_publish
        if timestamp:  # google.protobuf.Timestamp of the exposure (else the publish), field 1
            t = max(t_exposure if t_exposure != 0 else t_publish, 0)
            seconds, nanos = np.uint64(t // 1_000_000_000), np.uint64(t % 1_000_000_000)
            size = 0
            if seconds:
                size += 1 + _varint_len(seconds)
            if nanos:
                size += 1 + _varint_len(nanos)
            out[o] = 0x0A
            o = _put_varint(out, o + 1, np.uint64(size))
            if seconds:
                out[o] = 0x08
                o = _put_varint(out, o + 1, seconds)
            if nanos:
                out[o] = 0x10
                o = _put_varint(out, o + 1, nanos)
        size = info_tail.size  # ghost.FrameInfo: frame, the four stamps (fields 1-5), then dtype and shape
        for k in range(5):
            if stamps[k]:
                size += 1 + _varint_len(stamps[k])
        copy_into(out, o, ghost_tag, ghost_tag.size)
        o = _put_varint(out, o + ghost_tag.size, np.uint64(size))
        for k in range(5):
            if stamps[k]:
                out[o] = np.uint8(8 * (k + 1))
                o = _put_varint(out, o + 1, stamps[k])
        copy_into(out, o, info_tail, info_tail.size)
        o += info_tail.size
        copy_into(out, o, body, body.size)
        o += body.size
        copy_into(out, o, payload[i * nbytes:], nbytes)
        o += nbytes
    offsets[n] = o
    return n


def capacity(n: int, nbytes: int, fixed: int) -> int:
    """Bytes :func:`encode_batch` may write for ``n`` samples of ``nbytes``, ``fixed`` constant bytes each."""
    return n * (nbytes + fixed + 2 * (2 + 10) + 2 + 10 + 5 * _STAMP_MAX)


class BatchWriter:
    """One topic's array samples of one layout, written to its channel a bus message at a time.

    Parameters
    ----------
    encoder : rtc.recording.schemas.ArrayEncoder
        The topic's encoder (from its first sample); its :attr:`~rtc.recording.schemas.ArrayEncoder.batch`
        holds the constant parts.
    channel : foxglove.Channel
        Where the messages go (``log``).
    """

    def __init__(self, encoder, channel) -> None:
        parts = encoder.batch
        self.layout = np.frombuffer(parts.layout, np.uint8)
        self.nbytes = parts.nbytes
        self.timestamp = parts.timestamp
        self.ghost_tag = np.frombuffer(parts.ghost_tag, np.uint8)
        self.info_tail = np.frombuffer(parts.info_tail, np.uint8)
        self.body = np.frombuffer(parts.body, np.uint8)
        self.channel = channel
        self._fixed = self.ghost_tag.size + self.info_tail.size + self.body.size
        self._grow(16)

    def _grow(self, n: int) -> None:
        self.out = np.empty(capacity(n, self.nbytes, self._fixed), np.uint8)
        self.offsets = np.zeros(n + 1, np.int64)
        self.t_pub = np.zeros(n, np.int64)

    def write(self, payload: bytes, attachment: bytes, t_recv_ns: int) -> int:
        """Write the samples of one message received at ``t_recv_ns``; how many (0: not this layout).

        Each sample's ``log_time`` is ``t_recv_ns`` less how much earlier than the message's last sample it
        was published (as :func:`rtc.recording.recorder.unbatch` stamps them).
        """
        n = len(attachment) // _H
        if n + 1 > self.offsets.size:
            self._grow(n)
        k = encode_batch(np.frombuffer(attachment, np.uint8), np.frombuffer(payload, np.uint8), self.layout,
                         self.nbytes, self.timestamp, self.ghost_tag, self.info_tail, self.body, self.out,
                         self.offsets, self.t_pub)
        if k <= 0:
            return 0
        offsets = self.offsets[:k + 1].tolist()
        t_pub = self.t_pub[:k].tolist()
        data = self.out[:offsets[k]].tobytes()
        t_last = t_pub[-1]
        log = self.channel.log
        for i in range(k):
            log(data[offsets[i]:offsets[i + 1]], log_time=t_recv_ns - max(0, t_last - t_pub[i]))
        return k
