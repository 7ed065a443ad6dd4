"""The recorder's taps on the loop's shared rings (rtc.recording.rings): a stream's samples from its sender's
memory once it serves its ring, from Zenoh before and after, each exactly once, and what a ring lost counted."""
from __future__ import annotations

import os
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rtc.recording import rings
from rtc.recording.recorder import Recorder
from rtc.recording.storage import RecordingWriter, open_recording
from rtc.transport import bus, keys, native, shared_ring, wire
from waiting import wait_until

SLOT = 128


@pytest.fixture(autouse=True)
def quick(monkeypatch):
    """Rings asked for and given up within tenths of a second, not seconds."""
    monkeypatch.setattr(rings, "ATTACH_EVERY_S", 0.1)
    monkeypatch.setattr(rings, "SILENT_S", 0.3)


def _address(tag: str) -> bytes:
    return b"\0ghost-test-recorder-ring:%d:%s" % (os.getpid(), tag.encode())


def _datagram(frame: int) -> tuple[np.ndarray, bytes, bytes]:
    payload, header = wire.encode(np.full(4, frame, np.float32), frame, 10, 20, time.time_ns())
    return np.frombuffer(header + payload, np.uint8).copy(), payload, header


def _put(ring: native.Ring, frame: int) -> tuple[bytes, bytes]:
    """Put one sample in the ring, as the compiled senders do; its wire bytes."""
    d, payload, header = _datagram(frame)
    native.ring_put(ring.slots, ring.lengths, ring.ctl, d, d.size, 0, time.time_ns(), ring.signal_fd,
                    ring.signal_address)
    return payload, header


def _source(recorder: Recorder, key: str) -> str:
    return recorder.stats()["rings"][key]["source"]


def test_a_stream_goes_from_zenoh_to_its_ring_and_back_with_every_sample_once(sessions, tmp_path: Path) -> None:
    a, b = sessions
    root = f"test{uuid.uuid4().hex[:12]}"
    key = keys.key("wfs", "frame", root=root)
    pub = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK)
    shared = shared_ring.SharedArrays("test-rec", 64, SLOT)
    copies = [True]  # whether the ring's publisher sends its Zenoh copies
    ring = native.Ring(lambda p, h: pub.put_encoded(p, h) if copies[0] else None, "test", SLOT, 0, slots=64,
                       memory=shared.arrays)
    recorder = Recorder(RecordingWriter(tmp_path / "r.mcap"), flush_interval_s=0.2)
    recorder.start(b, [keys.everything(root)], rings=[(key, _address("a"))])
    server = None
    try:
        assert pub.wait_matched(5.0)
        for f in range(10):  # no ring served yet: the Zenoh copies are recorded
            _put(ring, f)
        assert wait_until(lambda: recorder.received == 10, 5.0), recorder.stats()
        copies[0] = False  # 10-19 are only in the ring
        for f in range(10, 20):
            _put(ring, f)
        server = shared_ring.RingServer(shared, _address("a"))
        assert wait_until(lambda: _source(recorder, key) == "shared ring", 5.0)
        for f in range(20, 30):  # in the ring, and copies on Zenoh that the recorder leaves
            pub.put_encoded(*_put(ring, f))
        assert wait_until(lambda: recorder.stats()["rings"][key]["from_ring"] == 20, 5.0), recorder.stats()
        server.close()  # the sender ends: the ring goes silent, nobody serves one, Zenoh again
        assert wait_until(lambda: _source(recorder, key) == "zenoh", 5.0)
        for f in range(30, 40):
            _payload, _header = _datagram(f)[1:]
            pub.put_encoded(_payload, _header)
        assert wait_until(lambda: recorder.received == 40, 5.0), recorder.stats()
    finally:
        if server is not None:
            server.close()
        pub.close()
        recorder.close()
        ring.close()
        shared.close()
    tap = recorder.stats()["rings"][key]
    assert tap["from_ring"] == 20 and tap["lost"] == 0 and tap["mapped"] == 1
    assert tap["zenoh_superseded"] == 10
    frames = [m.frame for m in open_recording(tmp_path / "r.mcap").messages()]
    assert sorted(frames) == list(range(40))  # each once
    assert recorder.stats()["dropped"] == {}


def test_a_writer_that_is_behind_leaves_the_samples_in_the_ring_and_what_it_overwrote_is_counted(
        sessions, tmp_path: Path) -> None:
    _a, b = sessions
    root = f"test{uuid.uuid4().hex[:12]}"
    key = keys.key("dm", "command", root=root)
    shared = shared_ring.SharedArrays("test-rec-lost", 8, SLOT)
    ring = native.Ring(lambda p, h: None, "test", SLOT, 0, slots=8, memory=shared.arrays)
    server = shared_ring.RingServer(shared, _address("b"))
    path = tmp_path / "lost.mcap"
    recorder = Recorder(RecordingWriter(path), flush_interval_s=0.2, max_queued=0)  # never room: taken at the end
    recorder.start(b, [keys.everything(root)], rings=[(key, _address("b"))])
    try:
        assert wait_until(lambda: _source(recorder, key) == "shared ring", 5.0)
        for f in range(30):
            _put(ring, f)
        time.sleep(3 * rings.PERIOD_S)
        assert recorder.stats()["rings"][key]["from_ring"] == 0  # nothing taken while the queue has no room
    finally:
        recorder.close()  # the last pass takes what the ring holds, room or not
        server.close()
        ring.close()
        shared.close()
    rec = open_recording(path)
    frames = [m.frame for m in rec.messages()]
    assert frames == list(range(23, 30))  # the 7 newest (the slot written next is never read)
    assert recorder.stats()["dropped"] == {key: 23}
    assert '"lost": 23' in rec.metadata()["recorder"]["rings_json"]
