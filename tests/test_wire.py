"""Wire protocol and bus helpers: round trips, rejections, loopback pub/sub."""

from __future__ import annotations

import struct
import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from rtc.transport import bus, keys, wire
from waiting import wait_until

DTYPES = ["float32", "float64", "uint16", "uint32", "int32", "uint8", "complex64"]


def unique_root() -> str:
    return f"test{uuid.uuid4().hex[:12]}"


def header(**fields: object) -> bytes:
    """A wire header with some fields overridden (for fault injection)."""
    _, att = wire.encode(np.zeros((2, 3), np.float32), 5, 1, 2, 3)
    values = dict(zip(["magic", "version", "dtype", "ndim", "s0", "s1", "s2", "s3",
                       "frame", "t_exp", "t_read", "t_pub", "t_aux"], struct.unpack(wire.HEADER_FORMAT, att),
                      strict=True))
    values.update(fields)
    return struct.pack(wire.HEADER_FORMAT, *values.values())


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(), (7,), (3, 5), (2, 3, 4), (2, 1, 3, 2)])
def test_round_trip_is_exact(dtype: str, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    array = (rng.normal(size=shape) * 100).astype(dtype)
    if dtype == "complex64":
        array = (array * (1 + 0.5j)).astype(dtype)
    payload, att = wire.encode(array, 2**40 + 3, 11, 22, 33, 44)
    sample = wire.decode(payload, att, expect=(dtype, shape))
    assert len(att) == wire.HEADER_SIZE == 64
    assert sample.dtype == np.dtype(dtype) and sample.shape == shape
    assert np.array_equal(sample.array, array)
    assert (sample.frame, sample.t_exposure_ns, sample.t_readout_ns, sample.t_publish_ns,
            sample.t_aux_ns) == (2**40 + 3, 11, 22, 33, 44)


def test_encode_normalises_byte_order_and_layout() -> None:
    array = np.arange(12, dtype=">f4").reshape(3, 4).T
    payload, att = wire.encode(array, 0, 0, 0)
    sample = wire.decode(payload, att)
    assert sample.dtype == np.dtype("<f4") and np.array_equal(sample.array, array)


def test_encode_stamps_publish_time_and_refuses_bad_input() -> None:
    before = time.time_ns()
    _, att = wire.encode(np.zeros(3, np.float32), 0, 0, 0)
    assert wire.decode(bytes(12), att).t_publish_ns >= before
    with pytest.raises(wire.WireError) as err:
        wire.encode(np.zeros(3, np.int64), 0, 0, 0)
    assert err.value.reason is wire.Reason.BAD_DTYPE
    with pytest.raises(wire.WireError):
        wire.encode(np.zeros((1,) * 5, np.float32), 0, 0, 0)


@pytest.mark.parametrize("payload, att, expect, reason", [
    (bytes(24), header(magic=b"XXXX"), None, wire.Reason.BAD_MAGIC),
    (bytes(24), header(version=2), None, wire.Reason.BAD_VERSION),
    (bytes(24), header(dtype=99), None, wire.Reason.BAD_DTYPE),
    (bytes(20), header(), None, wire.Reason.BAD_SIZE),
    (bytes(24), header()[:40], None, wire.Reason.BAD_HEADER),
    (bytes(24), None, None, wire.Reason.BAD_HEADER),
    (bytes(24), header(ndim=5), None, wire.Reason.BAD_HEADER),
    (bytes(24), header(), ("float64", (2, 3)), wire.Reason.DTYPE_MISMATCH),
    (bytes(24), header(), ("float32", (3, 2)), wire.Reason.SHAPE_MISMATCH),
])
def test_decode_rejects_with_reason(payload: bytes, att: bytes | None, expect: object,
                                    reason: wire.Reason) -> None:
    counter = wire.RejectCounter()
    with pytest.raises(wire.WireError) as err:
        wire.decode(payload, att, expect=expect)  # type: ignore[arg-type]
    assert isinstance(err.value, ValueError) and err.value.reason is reason
    counter.count(err.value.reason)
    assert counter.as_dict() == {reason.value: 1} and counter.total == 1


def test_has_nonfinite() -> None:
    assert not wire.has_nonfinite(np.ones(4, np.float32))
    assert wire.has_nonfinite(np.array([1.0, np.nan]))
    assert wire.has_nonfinite(np.array([np.inf], np.float32))
    assert wire.has_nonfinite(np.array([1 + 1j * np.nan], np.complex64))
    big = np.full(4, 3e38, np.float32)  # finite, but its float32 sum overflows: checked one by one
    with np.errstate(over="ignore"):
        assert not wire.has_nonfinite(big) and np.isinf(np.add.reduce(big))
    assert wire.has_nonfinite(np.array([1.0, -np.inf, np.inf]))  # the sum is NaN
    assert not wire.has_nonfinite(np.zeros(0, np.float32)) and not wire.has_nonfinite(np.zeros(3, np.uint16))
    assert not wire.has_nonfinite(np.arange(4, dtype=np.uint16))


def test_reject_counter_is_thread_safe() -> None:
    counter = wire.RejectCounter()
    threads = [threading.Thread(target=lambda: [counter.count("x") for _ in range(1000)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter.as_dict() == {"x": 4000}


def test_json_helpers() -> None:
    msg = {"event": "loop_closed", "gain": np.float32(0.5), "modes": np.arange(3)}
    assert wire.decode_json(wire.encode_json(msg)) == {"event": "loop_closed", "gain": 0.5,
                                                       "modes": [0, 1, 2]}
    assert wire.decode_json(b"") is None
    with pytest.raises(wire.WireError) as err:
        wire.decode_json(b"{not json")
    assert err.value.reason is wire.Reason.BAD_JSON
    with pytest.raises(ValueError):
        wire.encode_json({"x": float("nan")})


def test_keys() -> None:
    assert keys.WFS_FRAME == "ghost/wfs/frame" and keys.RTC_CONTROL == "ghost/rtc/control/**"
    assert keys.key("dm", "command", root="t1") == "t1/dm/command"
    assert keys.alive("dm", root="t1") == "t1/alive/dm"
    assert keys.node_config("wfs") == "ghost/wfs/config"
    assert keys.node_state("wfs", root="r") == "r/wfs/state"
    with pytest.raises(ValueError):
        keys.key("", root="t1")


def test_bus_config_is_loopback_only() -> None:
    assert bus.BusConfig().listen == ["tcp/127.0.0.1:0"]
    for endpoint in ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"]:
        assert bus.is_loopback_endpoint(endpoint)
    for endpoint in ["tcp/192.168.1.2:7447", "tcp/0.0.0.0:7447", "udp/127.0.0.1:7447",
                     "tcp/[::]:7447", "tcp/example.org:7447"]:
        assert not bus.is_loopback_endpoint(endpoint)
        with pytest.raises(ValueError):
            bus.BusConfig(connect=[endpoint])
    conf = bus.BusConfig(connect=["tcp/127.0.0.1:7447"]).to_zenoh()
    assert '"enabled":false' in conf.get_json("scouting/multicast").replace(" ", "")
    with pytest.raises(ValueError):
        bus.BusConfig(mode="client")


def test_bus_config_file_is_checked(tmp_path) -> None:
    good = tmp_path / "good.json5"
    good.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:0"]},'
                    ' scouting: {multicast: {enabled: true}}}')
    conf = bus.BusConfig(config_file=good).to_zenoh()
    assert "false" in conf.get_json("scouting/multicast/enabled")
    bad = tmp_path / "bad.json5"
    bad.write_text('{connect: {endpoints: ["tcp/10.1.2.3:7447"]}}')
    with pytest.raises(ValueError):
        bus.BusConfig(config_file=bad).to_zenoh()


def test_pubsub_delivers_and_counts_malformed(sessions) -> None:
    a, b = sessions
    topic = keys.key("dm", "command", root=unique_root())
    applied: list[wire.Sample] = []
    reasons: list[wire.Reason] = []
    done = threading.Event()

    def on_command(sample: wire.Sample | None, reason: wire.Reason | None) -> None:
        if sample is not None:
            applied.append(sample)
        else:
            reasons.append(reason)  # type: ignore[arg-type]
        if len(applied) + len(reasons) == 6:
            done.set()

    sub = bus.subscribe(b, topic, on_command, expect=("float32", (492,)), reject_nonfinite=True)
    pub = bus.Publisher.declare(a, topic, congestion=zenoh.CongestionControl.BLOCK)
    try:
        assert pub.wait_matched(5.0)
        good = np.linspace(0, 1, 492, dtype=np.float32)
        pub.put(good, 1, 10, 20)
        payload, att = wire.encode(good, 2, 0, 0)
        pub.put_encoded(payload[:-4], att)                      # truncated payload
        pub.put_encoded(payload, b"BAD!" + att[4:])             # wrong magic
        pub.put(np.zeros(491, np.float32), 3, 0, 0)             # wrong shape
        pub.put(np.full(492, np.nan, np.float32), 4, 0, 0)      # NaN command
        pub.put(good * 0.5, 5, 30, 40)
        assert done.wait(5.0), (applied, reasons)
    finally:
        pub.close()
        sub.close()
    assert [s.frame for s in applied] == [1, 5]
    assert np.array_equal(applied[0].array, good) and applied[0].key == topic
    assert applied[1].t_exposure_ns == 30 and applied[1].t_readout_ns == 40
    assert sub.rejects.as_dict() == {"bad_size": 1, "bad_magic": 1, "shape_mismatch": 1, "nonfinite": 1}
    assert sorted(r.value for r in reasons) == sorted(sub.rejects.as_dict())


def test_queryables_liveliness_and_json_stream(sessions) -> None:
    a, b = sessions
    root = unique_root()
    gains: dict[str, float] = {}

    def control(query_key: str, request: dict) -> dict:
        if request["gain"] > 1:
            raise ValueError("gain above 1")
        gains[query_key] = request["gain"]
        return {"ok": True, "gain": request["gain"]}

    queryable = bus.serve_json(a, keys.rtc_control(root=root), control)
    state = bus.serve_json(a, keys.node_state("rtc", root=root), lambda k, r: {"loop": "open"})
    token = bus.announce(a, "rtc", root=root)
    events: list[bus.JsonMessage] = []
    got = threading.Event()
    sub = bus.subscribe_json(b, keys.key("rtc", "events", root=root),
                             lambda m, r: (events.append(m), got.set()))
    pub = bus.Publisher.declare(a, keys.key("rtc", "events", root=root))
    try:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and "rtc" not in bus.alive_nodes(b, root=root):
            time.sleep(0.05)
        assert bus.alive_nodes(b, root=root) == ["rtc"]
        gain_key = keys.rtc_control("gain", root=root)
        assert bus.query_json(b, gain_key, {"gain": 0.8}) == {"ok": True, "gain": 0.8}
        assert gains == {gain_key: 0.8}
        assert bus.query_json(b, keys.node_state("rtc", root=root)) == {"loop": "open"}
        with pytest.raises(bus.RemoteError, match="gain above 1"):
            bus.query_json(b, gain_key, {"gain": 2.0})
        with pytest.raises(TimeoutError, match="nobody/config"):
            bus.query_json(b, keys.node_config("nobody", root=root), timeout_s=0.3)
        assert pub.wait_matched(5.0)
        pub.put_json({"event": "loop_closed", "frame": 7})
        assert got.wait(5.0)
        assert events[0].value == {"event": "loop_closed", "frame": 7}
        token.undeclare()  # a node gone is not reported alive (neither by the query nor the history)
        token = None
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and bus.alive_nodes(b, root=root):
            time.sleep(0.05)
        assert bus.alive_nodes(b, root=root) == []
    finally:
        pub.close()
        sub.close()
        if token is not None:
            token.undeclare()
        state.undeclare()
        queryable.undeclare()


def test_a_slow_verb_on_a_worker_holds_up_no_other_query(sessions) -> None:
    """``serve_json(..., worker=)``: the handler runs on the worker, replies come in order, and a
    queryable answered on Zenoh's thread replies while the worker's handler is still busy."""
    a, b = sessions
    root = unique_root()
    release = threading.Event()
    order: list[int] = []

    def slow(_key: str, request: dict) -> dict:
        assert release.wait(10.0)
        order.append(request["n"])
        return {"n": request["n"], "thread": threading.current_thread().name}

    worker = bus.SerialWorker("test-verbs")
    handles = [bus.serve_json(a, keys.rtc_control("set", root=root), slow, worker),
               bus.serve_json(a, keys.rtc_control("status", root=root), lambda k, r: {"loop": "open"})]
    replies: dict[int, object] = {}
    try:
        deadline = time.monotonic() + 5.0  # the two queryables' routes reach the other session first
        while True:
            try:
                assert bus.query_json(b, keys.rtc_control("status", root=root), timeout_s=0.5) == {"loop": "open"}
                break
            except TimeoutError:
                assert time.monotonic() < deadline
        askers = [threading.Thread(target=lambda n=n: replies.__setitem__(
            n, bus.query_json(b, keys.rtc_control("set", root=root), {"n": n}, timeout_s=10.0))) for n in (1, 2)]
        askers[0].start()
        time.sleep(0.2)  # the first request reaches the worker before the second is sent
        askers[1].start()
        t0 = time.monotonic()
        assert bus.query_json(b, keys.rtc_control("status", root=root), timeout_s=5.0) == {"loop": "open"}
        assert time.monotonic() - t0 < 5.0 and not replies  # answered while the worker is blocked
        release.set()
        for t in askers:
            t.join(10.0)
        assert replies == {1: {"n": 1, "thread": "test-verbs"}, 2: {"n": 2, "thread": "test-verbs"}}
        assert order == [1, 2]
    finally:
        release.set()
        for h in handles:
            h.undeclare()
        worker.close()


def test_a_batch_splits_into_its_samples_and_a_single_sample_is_a_batch_of_one() -> None:
    parts = [wire.encode(np.full((2, 3), f, np.float32), f, 10 + f, 20 + f, 30 + f) for f in range(3)]
    parts.append(wire.encode(np.arange(5, dtype=np.uint16), 3, 0, 0, 33))  # the headers say each size
    payload, att = wire.encode_batch(parts)
    samples = wire.decode_all(payload, att)
    assert [s.frame for s in samples] == [0, 1, 2, 3]
    assert [s.t_publish_ns for s in samples] == [30, 31, 32, 33]
    assert np.array_equal(samples[2].array, np.full((2, 3), 2, np.float32))
    assert np.array_equal(samples[3].array, np.arange(5, dtype=np.uint16))
    one = wire.split(*parts[0])
    assert len(one) == 1 and one[0][1] == parts[0][1]
    with pytest.raises(wire.WireError) as err:
        wire.split(payload[:-2], att)  # the headers need more bytes than came
    assert err.value.reason is wire.Reason.BAD_SIZE
    with pytest.raises(wire.WireError) as err:
        wire.split(payload, att + b"x")
    assert err.value.reason is wire.Reason.BAD_HEADER
    with pytest.raises(wire.WireError) as err:
        wire.split(payload, att[:64] + b"BAD!" + att[68:])
    assert err.value.reason is wire.Reason.BAD_MAGIC


def test_batched_zenoh_copies_reach_every_kind_of_subscriber_in_order(sessions) -> None:
    """A linked publisher's Zenoh copies go in batches of its window; a quiet stream's last ones are flushed."""
    from rtc.transport import local_link
    from rtc.transport.inputs import LatestSample

    a, b = sessions
    key = keys.key("wfs", "frame", root=unique_root())
    addr = local_link.link_address(1, key)
    receiver = local_link.LinkReceiver(addr, timeout_s=1.0)  # the link's consumer: it delivers
    got: list[int] = []
    sub = bus.subscribe(b, key, lambda s, r: s is not None and got.append(s.frame))
    latest = LatestSample(b, key)
    pub = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK,
                                link=local_link.LinkSender(addr), batch_ns=50_000_000)
    flusher = bus.BatchFlusher(period_s=0.01)
    flusher.add(pub.batch)
    try:
        assert pub.wait_matched(5.0)
        for f in range(30):
            pub.put(np.full(4, f, np.uint16), f, 0, 0)
            assert receiver.recv() is not None  # (a full receive queue would refuse the next datagrams)
        assert wait_until(lambda: len(got) == 30, 5.0), got  # the last ones by the flusher
        assert got == list(range(30))
        assert pub.batch.samples == 30 and pub.batch.messages < 30
        assert latest.latest().frame == 29  # of a batch, the newest sample
        assert pub.link.sent == 30
        receiver.close()  # the link no longer delivers: a sample goes at once
        pub.put(np.full(4, 30, np.uint16), 30, 0, 0)
        assert wait_until(lambda: got[-1] == 30, 2.0)
    finally:
        flusher.close()
        pub.close()
        sub.close()
        latest.close()
    assert sub.rejects.total == 0


def test_put_many_sends_rows_with_their_own_stamps_in_capped_batches(sessions) -> None:
    """The RTC's review thread publishes the residuals of every frame it caught up on at once: each row a
    sample with its own frame and stamps, in messages of at most ``per_message`` samples."""
    a, b = sessions
    key = keys.key("rtc", "residual", root=unique_root())
    got: list[wire.Sample] = []
    messages: list[int] = []
    sub = bus.subscribe(b, key, lambda s, r: s is not None and got.append(s))
    raw = b.declare_subscriber(key, lambda zs: messages.append(len(zs.attachment.to_bytes()) // wire.HEADER_SIZE))
    pub = bus.Publisher.declare(a, key, congestion=zenoh.CongestionControl.BLOCK)
    try:
        assert pub.wait_matched(5.0)
        rows = np.arange(40 * 3, dtype=np.float32).reshape(40, 3)
        frames = np.arange(100, 140) * 5
        pub.put_many(rows, frames, frames + 1, frames + 2, frames + 3, per_message=16)
        pub.put_many(rows[:1], frames[:1] + 1000, frames[:1], frames[:1], frames[:1])  # one row: one sample
        assert wait_until(lambda: len(got) == 41, 5.0), len(got)
    finally:
        pub.close()
        sub.close()
        raw.undeclare()
    assert [s.frame for s in got] == [*frames.tolist(), 1500]
    assert all(s.t_exposure_ns == s.frame + 1 and s.t_readout_ns == s.frame + 2 and s.t_aux_ns == s.frame + 3
               for s in got[:40])
    np.testing.assert_array_equal(np.stack([s.array for s in got[:40]]), rows)
    assert sorted(messages) == [1, 8, 16, 16]


def test_an_outbox_flush_returns_once_what_was_queued_before_it_is_published() -> None:
    """The RTC's open and close verbs answer only once their event is out (``JsonOutbox.flush``)."""
    published: list = []

    class SlowPublisher:
        def put_json(self, obj) -> None:
            time.sleep(0.1)
            published.append(obj)

    outbox = bus.JsonOutbox(SlowPublisher(), "test outbox")
    try:
        outbox.put_json({"event": "a"})
        outbox.put_json({"event": "b"})
        assert outbox.flush(5.0) and [m["event"] for m in published] == ["a", "b"]
        outbox.put_json({"event": "c"})
        assert not outbox.flush(0.01)  # still publishing: the caller is told, not held
    finally:
        outbox.close()
    assert [m["event"] for m in published] == ["a", "b", "c"]
