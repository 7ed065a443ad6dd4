"""The recorder's compiled batch path (rtc.recording.batches) writes what the Python path writes, byte for byte.

Every schema the loop's streams use, every stamp a header can hold (zero, the extremes of uint64 and
int64, negative ones), batches of one and of many; a batch that does not match its topic's layout is
left to the Python path, which writes or rejects it as it always did.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtc.recording.channels import Channels
from rtc.recording.recorder import unbatch
from rtc.transport import wire

RNG = np.random.default_rng(0)
STREAMS = {  # topic: an array of its dtype and shape, and the schema it is recorded with
    "g/wfs/frame": (RNG.integers(0, 4000, (36, 36)).astype(np.uint16), "foxglove.RawImage"),
    "g/dm/command": (RNG.random(492).astype(np.float32), "ghost.Array"),
    "g/dm/state": (RNG.random((24, 24)).astype(np.float32), "foxglove.Grid"),
    "g/slm/phase": (RNG.random((108, 108)).astype(np.float32), "foxglove.Grid"),
    "g/x/f64": (RNG.random(7), "ghost.Array"),
    "g/x/u16": (np.arange(6, dtype=np.uint16), "ghost.Array"),  # raw bytes in ``data``
    "g/x/c8": (np.arange(6, dtype=np.complex64).reshape(1, 2, 3), "ghost.Array"),
    "g/x/u8": (np.arange(5, dtype=np.uint8)[None], "foxglove.RawImage"),
    "g/x/empty": (np.zeros(0, np.float32), "ghost.Array"),
}
U64, I64 = st.integers(0, 2**64 - 1), st.integers(-(2**63), 2**63 - 1)
EDGES = [(0, 0, 0, 0, 0), (2**64 - 1, -1, -(2**63), 2**63 - 1, -5), (5, 0, 0, 1_766_000_000_123_456_789, 0),
         (9, 1_766_000_000_000_000_000, 7, 1, 0)]


class Log:
    """A channel that keeps what it is given."""

    def __init__(self) -> None:
        self.messages: list[tuple[bytes, int]] = []

    def log(self, data: bytes, *, log_time: int) -> None:
        self.messages.append((data, log_time))


def topic_with_a_channel(channels: Channels, topic: str):
    array, schema = STREAMS[topic]
    encoder, _channel = channels._array_topic(topic, wire.decode(*wire.encode(array, 1, 2, 3, 4)))
    assert encoder.schema == schema
    writer = channels._batches[(topic, encoder.batch.layout)]
    writer.channel = Log()
    return encoder, writer


def batch(array: np.ndarray, stamps: list[tuple[int, int, int, int, int]]) -> tuple[bytes, bytes]:
    parts = [wire.encode(array, f, e, r, p, x) for f, e, r, p, x in stamps]
    return b"".join(p for p, _ in parts), b"".join(h for _, h in parts)


def python_path(encoder, topic: str, payload: bytes, attachment: bytes, t_recv: int) -> list[tuple[bytes, int]]:
    return [(encoder.encode(value), t) for value, t in unbatch(topic, payload, attachment, t_recv)]


@pytest.mark.parametrize("topic", sorted(STREAMS))
def test_every_stream_and_edge_stamp_is_written_as_the_python_path_writes_it(topic: str) -> None:
    encoder, writer = topic_with_a_channel(Channels(), topic)
    array = STREAMS[topic][0]
    for stamps in (EDGES, EDGES[1:2], EDGES * 10):  # a batch, one sample, more than the buffers first held
        payload, attachment = batch(array, stamps)
        writer.channel.messages.clear()
        assert writer.write(payload, attachment, 10**18) == len(stamps)
        assert writer.channel.messages == python_path(encoder, topic, payload, attachment, 10**18)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(U64, I64, I64, I64, I64), min_size=1, max_size=20), st.sampled_from(sorted(STREAMS)))
def test_any_stamps_are_written_as_the_python_path_writes_them(stamps, topic: str) -> None:
    encoder, writer = topic_with_a_channel(Channels(), topic)
    payload, attachment = batch(STREAMS[topic][0], stamps)
    assert writer.write(payload, attachment, 2**62) == len(stamps)
    assert writer.channel.messages == python_path(encoder, topic, payload, attachment, 2**62)


def test_a_batch_off_its_topics_layout_is_left_to_the_python_path() -> None:
    channels = Channels()
    _encoder, writer = topic_with_a_channel(channels, "g/dm/command")
    array = STREAMS["g/dm/command"][0]
    good = wire.encode(array, 1, 0, 0, 5)
    cases = {
        "another shape": wire.encode(array[:-1], 2, 0, 0, 6),
        "another dtype": wire.encode(array.astype(np.float64), 2, 0, 0, 6),
        "bad magic": (good[0], b"XXXX" + good[1][4:]),
        "bad version": (good[0], good[1][:4] + b"\x09\x00" + good[1][6:]),
    }
    for name, (payload, header) in cases.items():
        batched = wire.encode_batch([good, (payload, header)])
        assert channels.write_batch("g/dm/command", *batched, 1) == 0, name
        assert writer.write(*batched, 1) == 0, name
    short = wire.encode_batch([good, good])
    assert writer.write(short[0][:-4], short[1], 1) == 0  # a payload cut short
    assert writer.write(short[0], short[1][:-1], 1) == 0  # a header cut short
    assert channels.write_batch("g/other", *short, 1) == 0  # a topic with no channel yet
    assert writer.channel.messages == []
