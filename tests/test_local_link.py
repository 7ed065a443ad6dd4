"""The loop's local link: Unix datagrams beside Zenoh, each sample handled once, nothing trusted."""
from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from rtc.transport import bus, keys, local_link, wire
from rtc.transport.inputs import SampleQueue
from waiting import wait_until


def address() -> bytes:
    return local_link.link_address(1, f"test/{uuid.uuid4().hex}")


def test_a_datagram_carries_the_exact_wire_sample() -> None:
    addr = address()
    receiver = local_link.LinkReceiver(addr, timeout_s=1.0)
    sender = local_link.LinkSender(addr)
    try:
        frame = np.arange(36 * 36, dtype=np.uint16).reshape(36, 36)
        payload, att = wire.encode(frame, 42, 1, 2, 3, 4)
        assert sender.send(att, payload)
        got_payload, got_att = local_link.split(receiver.recv())
        assert bytes(got_payload) == payload and got_att == att
        sample = wire.decode(got_payload, got_att, ("<u2", (36, 36)))
        assert np.array_equal(sample.array, frame) and sample.frame == 42 and sample.t_aux_ns == 4
        assert sender.sent == 1 and sender.dropped == 0
    finally:
        sender.close()
        receiver.close()


def test_a_link_needs_no_consumer_and_has_only_one() -> None:
    addr = address()
    sender = local_link.LinkSender(addr)
    assert not sender.send(b"h" * wire.HEADER_SIZE, b"p")  # nobody bound: refused, no error
    receiver = local_link.LinkReceiver(addr, timeout_s=0.05)
    try:
        with pytest.raises(local_link.LinkBusy, match="another process"):
            local_link.LinkReceiver(addr)
        assert receiver.recv() is None  # silent for the timeout
        assert receiver.try_recv() is None
        receiver.wake()
        assert receiver.recv() == b""
    finally:
        receiver.close()
        sender.close()
    assert not local_link.LinkSender(addr).send(b"h", b"p")  # the address went with its socket


def test_claims_take_each_sample_once() -> None:
    claims = local_link.Claims(keep=2)
    a = wire.encode(np.zeros(3, np.float32), 1, 0, 0, 100)[1]
    b = wire.encode(np.zeros(3, np.float32), 1, 0, 0, 101)[1]  # same frame, published again
    assert claims.claim(a) and not claims.claim(a)
    assert claims.claim(b) and not claims.claim(b)
    assert claims.claim(b"short") and claims.claim(None)  # no identity: left to the decoder
    c = wire.encode(np.zeros(3, np.float32), 2, 0, 0, 102)[1]
    assert claims.claim(c) and claims.claim(a)  # only the latest two are remembered


def test_a_linked_queue_handles_each_sample_once_and_checks_every_path(sessions) -> None:
    a, b = sessions
    key = keys.key("dm", "command", root=f"t{uuid.uuid4().hex[:10]}")
    addr = local_link.link_address(1, key)
    handled: list[tuple[int, int]] = []
    lock = threading.Lock()

    def handle(sample: wire.Sample, t_receive: int) -> None:
        with lock:
            handled.append((sample.frame, sample.t_publish_ns))

    queue = SampleQueue(b, key, handle, expect=("<f4", (492,)), reject_nonfinite=True, link=addr)
    linked = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK,
                                   link=local_link.LinkSender(addr))
    plain = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK)
    try:
        assert queue.linked and linked.wait_matched(5.0)
        good = np.full(492, 0.5, np.float32)
        stamps = []
        for f in range(20):
            stamps.append(linked.put(good, f, 0, 0))
            assert wait_until(lambda: len(handled) > f, 2.0, 0.001)
        # the Zenoh copies arrive and are dropped unread; then samples only Zenoh carries
        assert wait_until(lambda: queue.via_link == 20, 2.0)
        payload, att = wire.encode(good, 19, 0, 0, stamps[-1] - 1)  # older than what the link brought:
        plain.put_encoded(payload, att)                              # as if its datagram had been dropped
        late = plain.put(good, 100, 0, 0)
        plain.put(np.full(492, np.nan, np.float32), 101, 0, 0)
        plain.put(np.zeros(491, np.float32), 102, 0, 0)
        payload, att = wire.encode(np.full(492, np.inf, np.float32), 103, 0, 0)
        linked.link.send(att, payload)
        linked.link.send(b"GHST" + b"\0" * 10, b"\0" * 8)
        assert wait_until(lambda: len(handled) == 21 and queue.rejects.total == 4, 2.0)
    finally:
        linked.close()
        plain.close()
        queue.close()
    assert handled == [(f, t) for f, t in enumerate(stamps)] + [(100, late)]
    assert queue.via_link == 20 and queue.via_bus == 1 and queue.superseded == 1
    assert queue.rejects.as_dict() == {"nonfinite": 2, "shape_mismatch": 1, "bad_header": 1}


def test_without_a_consumer_on_its_link_a_publisher_still_reaches_zenoh(sessions) -> None:
    a, b = sessions
    key = keys.key("wfs", "frame", root=f"t{uuid.uuid4().hex[:10]}")
    got: list[int] = []
    queue = SampleQueue(b, key, lambda s, t: got.append(s.frame))  # no link: Zenoh only
    pub = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK,
                                link=local_link.LinkSender(local_link.link_address(1, key)))
    try:
        assert pub.wait_matched(5.0)
        pub.put(np.zeros((4, 4), np.uint16), 7, 0, 0)
        assert wait_until(lambda: got == [7], 2.0)
        assert pub.link.sent == 0
    finally:
        pub.close()
        queue.close()
    assert not queue.linked and queue.via_bus == 1


def test_a_linked_queue_whose_link_is_silent_takes_zenoh_as_it_comes(sessions) -> None:
    """As on a host where the producer is not: after BUS_DRAIN_S Zenoh's thread takes over."""
    a, b = sessions
    key = keys.key("wfs", "frame", root=f"t{uuid.uuid4().hex[:10]}")
    addr = local_link.link_address(1, key)
    got: list[int] = []
    queue = SampleQueue(b, key, lambda s, t: got.append(s.frame), link=addr)
    plain = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK)
    linked = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK,
                                   link=local_link.LinkSender(addr))
    try:
        assert plain.wait_matched(5.0) and not queue.by_bus
        plain.put(np.zeros(4, np.uint16), 1, 0, 0)
        assert wait_until(lambda: got == [1] and queue.by_bus, 2.0)
        for f in range(2, 6):
            plain.put(np.zeros(4, np.uint16), f, 0, 0)
            assert wait_until(lambda: got[-1] == f, 2.0)
        linked.put(np.zeros(4, np.uint16), 6, 0, 0)  # the link speaks again: Zenoh's thread stands down
        assert wait_until(lambda: got[-1] == 6 and not queue.by_bus, 2.0)
    finally:
        plain.close()
        linked.close()
        queue.close()
    assert got == [1, 2, 3, 4, 5, 6] and queue.via_link == 1 and queue.via_bus == 5


def test_the_dm_busy_waits_only_where_its_window_can_catch_a_command() -> None:
    """dm_poll_us, capped at 30 % of a period (a shared CPU), and off below 200 us."""
    from devices.nodes.dm import poll_lead_ns

    assert poll_lead_ns(400, int(1e9 / 350)) == 400_000
    assert poll_lead_ns(400, 1_000_000) == 300_000  # 1 kHz: 30 % of the period
    assert poll_lead_ns(400, int(1e9 / 1400)) > 0 and poll_lead_ns(400, int(1e9 / 1600)) == 0
    assert poll_lead_ns(2000, 200_000) == 0  # 5 kHz: 60 us would catch nothing
    assert poll_lead_ns(0, int(1e9 / 350)) == 0


def test_a_pulled_link_gives_the_newest_sample_of_either_path_and_checks_each(sessions) -> None:
    """The WFS camera's DM state: taken by its own thread at each exposure, no thread of its own."""
    from rtc.transport.inputs import PulledLink

    a, b = sessions
    key = keys.key("dm", "state", root=f"t{uuid.uuid4().hex[:10]}")
    addr = local_link.link_address(1, key)
    pulled = PulledLink(b, key, addr, expect=("<f4", (3,)), reject_nonfinite=True)
    linked = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK,
                                   link=local_link.LinkSender(addr))
    plain = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK)
    try:
        assert pulled.linked and linked.wait_matched(5.0)
        assert pulled.latest() is None
        for f in range(3):
            linked.put(np.full(3, f, np.float32), f, 0, 0)
        assert pulled.latest().frame == 2  # the datagrams are there at once
        assert pulled.via_link == 3 and pulled.superseded == 2
        time.sleep(0.2)  # their Zenoh copies come, and are dropped unread
        assert pulled.latest().frame == 2 and pulled.via_bus == 0
        plain.put(np.full(3, np.nan, np.float32), 3, 0, 0)
        plain.put(np.zeros(4, np.float32), 4, 0, 0)
        last = plain.put(np.full(3, 5, np.float32), 5, 0, 0)  # only Zenoh carries it
        assert wait_until(lambda: pulled.latest().frame == 5, 2.0)
        assert pulled.latest().t_publish_ns == last and pulled.via_bus == 1
        assert pulled.rejects.as_dict() == {"nonfinite": 1, "shape_mismatch": 1}
    finally:
        linked.close()
        plain.close()
        pulled.close()
