"""The shared ring: a compiled sender's datagrams read by another mapping of its memory (rtc.transport.shared_ring)."""
from __future__ import annotations

import os
import threading
import time

import numpy as np

from rtc.node.dm_states import DmStates
from rtc.transport import native, shared_ring, wire


def _datagram(frame: int, t_aux: int) -> np.ndarray:
    payload, attachment = wire.encode(np.full(4, frame, np.float32), frame, 10, 20, 30, t_aux)
    return np.frombuffer(attachment + payload, np.uint8).copy()


def _ring(name: str, slots: int = 8):
    shared = shared_ring.SharedArrays(name, slots, 128)
    published: list = []
    ring = native.Ring(lambda p, a: published.append(a), name, 128, 10**9, slots=slots, memory=shared.arrays)
    return shared, ring


def _put(ring: native.Ring, frame: int, t_aux: int) -> None:
    d = _datagram(frame, t_aux)
    native.ring_put(ring.slots, ring.lengths, ring.ctl, d, d.size, 10**9, 1, ring.signal_fd, ring.signal_address)


def _address(tag: str) -> bytes:
    return b"\0ghost-test-ring:%d:%s" % (os.getpid(), tag.encode())


def test_a_reader_maps_the_senders_ring_and_takes_the_stamps_put_after_it_came() -> None:
    shared, ring = _ring("a")
    server = shared_ring.RingServer(shared, _address("a"))
    try:
        _put(ring, 1, 1001)  # before the reader: not its
        reader = shared_ring.RingReader.attach(_address("a"))
        assert reader is not None
        assert _until(lambda: server.handed == 1, 2.0)  # counted by the server's thread after it sent the fd
        assert reader.newest_t_aux() == 1001
        for f in range(2, 7):
            _put(ring, f, 1000 + f)
        frames, t_aux = reader.take()
        assert list(frames) == [2, 3, 4, 5, 6] and list(t_aux) == [1002, 1003, 1004, 1005, 1006]
        assert reader.take()[0].size == 0 and reader.lost == 0
        assert reader.newest_t_aux() == 1006
        for f in range(7, 27):  # 20 puts into 8 slots: the 12 oldest are gone before the reader looks,
            _put(ring, f, 1000 + f)  # and the slot the sender writes next may be being written: not taken
        frames, _ = reader.take()
        assert list(frames) == list(range(20, 27)) and reader.lost == 13
        ring.slots[(ring.ctl[native.RING_SEQ]) % 8, :4] = 0  # a slot put next without the wire's magic
        ring.ctl[native.RING_SEQ] += 1
        _put(ring, 28, 1028)
        frames, _ = reader.take()
        assert list(frames) == [28] and reader.rejected == 1
        assert not reader.slots.flags.writeable  # the reader's mapping is read-only
    finally:
        server.close()
        ring.close()
        shared.close()


def test_nobody_serving_the_ring_is_none_and_a_second_server_leaves_the_first_in_place() -> None:
    assert shared_ring.RingReader.attach(_address("nobody"), timeout_s=0.2) is None
    first, ring = _ring("b")
    second, ring2 = _ring("c")
    a = shared_ring.RingServer(first, _address("b"))
    b = shared_ring.RingServer(second, _address("b"))  # the address is taken: it serves nothing
    try:
        _put(ring, 5, 55)
        reader = shared_ring.RingReader.attach(_address("b"))
        assert reader is not None and reader.newest_t_aux() == 55
    finally:
        for x in (a, b, ring, ring2, first, second):
            x.close()


def _until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


class _Sub:
    def __init__(self, log: list) -> None:
        self.log = log

    def close(self) -> None:
        self.log.append("closed")


def test_the_rtc_takes_the_dm_states_from_the_ring_once_it_is_served_and_from_zenoh_after_the_dm_is_gone() -> None:
    got: list = []
    subs: list = []
    came = threading.Event()

    def on_states(frames: np.ndarray, t: np.ndarray) -> None:
        got.extend(zip(frames.tolist(), t.tolist()))
        came.set()

    def subscribe(callback):
        subs.append("subscribed")
        return _Sub(subs)

    states = DmStates(on_states, subscribe, _address("dm"))
    shared, ring = _ring("dm", slots=64)
    try:
        assert states.source == "zenoh" and states.newest_applied_ns() == 0 and subs == ["subscribed"]
        server = shared_ring.RingServer(shared, _address("dm"))  # the DM comes up after the RTC
        assert _until(lambda: states.source == "shared ring", 5.0)
        assert subs == ["subscribed", "closed"]  # Zenoh's copies no longer subscribed to
        _put(ring, 7, 777)
        assert came.wait(2.0)
        assert got == [(7, 777)] and states.newest_applied_ns() == 777
        assert states.describe() == {"source": "shared ring", "from_ring": 1, "ring_lost": 0}
        # a DM restarted without its end reaching the RTC: a new ring at the same address; the reader maps
        # it once the old one has been silent for a second
        server.close()
        shared2, ring2 = _ring("dm2", slots=64)
        server = shared_ring.RingServer(shared2, _address("dm"))
        try:
            frames = iter(range(8, 10**6))

            def a_new_state_came() -> bool:  # the DM applies on: a state every pass until one comes
                f = next(frames)
                _put(ring2, f, 1000 + f)
                return any(g >= 8 for g, _ in got)

            assert _until(a_new_state_came, 8.0) and states.attached >= 2
            f = next(frames)
            _put(ring2, f, 1000 + f)
            assert _until(lambda: states.newest_applied_ns() == 1000 + f and (f, 1000 + f) in got, 2.0)
        finally:
            server.close()
            ring2.close()
            shared2.close()
        states.dm_gone()
        assert states.source == "zenoh" and states.newest_applied_ns() == 0
        assert _until(lambda: len(subs) == 3, 5.0)
        assert subs == ["subscribed", "closed", "subscribed"]
    finally:
        states.close()
        ring.close()
        shared.close()


def test_a_served_ring_holds_seconds_of_its_stream() -> None:
    assert shared_ring.slots_for(200_000) == 16384  # 5 kHz: 3.3 s
    assert shared_ring.slots_for(1_000_000) == 4096  # 1 kHz: 4.1 s
    assert shared_ring.slots_for(int(1e9 / 350)) == 2048  # 350 Hz: 5.9 s
    assert shared_ring.slots_for(10**8) == shared_ring.MIN_SLOTS  # 10 Hz: never fewer than 1024
    assert shared_ring.slots_for(0) == shared_ring.MIN_SLOTS  # no period given
    assert shared_ring.slots_for(1_000) == shared_ring.MAX_SLOTS  # 1 MHz: never more than 32768
    for period_ns in (100_000, 200_000, 1_000_000, 2_857_143, 10**8):
        n = shared_ring.slots_for(period_ns)
        assert n & (n - 1) == 0 and n * period_ns >= shared_ring.HOLD_S * 1e9


def test_whole_datagrams_are_taken_a_limit_at_a_time_and_after_a_publish_stamp() -> None:
    shared, ring = _ring("d", slots=16)
    server = shared_ring.RingServer(shared, _address("d"))
    try:
        sent = []
        for f in range(6):
            payload, header = wire.encode(np.full(4, f, np.float32), f, 10, 20, 100 + f)
            d = np.frombuffer(header + payload, np.uint8).copy()
            native.ring_put(ring.slots, ring.lengths, ring.ctl, d, d.size, 10**9, 1, ring.signal_fd,
                            ring.signal_address)
            sent.append((payload, header))
        reader = shared_ring.RingReader.attach(_address("d"), from_oldest=True)
        assert reader.pending == 6
        payload, headers, n, newest = reader.take_datagrams(limit=3, after_ns=100)  # frames 0-2, of them 1-2
        assert (n, newest) == (2, 102) and reader.pending == 3
        assert [s.frame for s in (wire.decode(p, a) for p, a in wire.split(payload, headers))] == [1, 2]
        payload, headers, n, newest = reader.take_datagrams()
        assert (payload, headers) == (b"".join(p for p, _ in sent[3:]), b"".join(h for _, h in sent[3:]))
        assert (n, newest, reader.pending) == (3, 105, 0)
        assert reader.take_datagrams() == (b"", b"", 0, 0)
        assert shared_ring.RingReader.attach(_address("d"), same_as=reader) is reader  # the same ring
        other, ring2 = _ring("e", slots=16)
        server.close()
        server = shared_ring.RingServer(other, _address("d"))  # a new sender at the address
        fresh = shared_ring.RingReader.attach(_address("d"), same_as=reader)
        assert fresh is not None and fresh is not reader
        ring2.close()
        other.close()
    finally:
        server.close()
        ring.close()
        shared.close()
