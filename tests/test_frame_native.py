"""The RTC's compiled frame path (rtc.node.frame_native): what the Python frame path did, frame for frame.

A bench's RTC runs it in real time (tests/test_bus_bench.py, tests/test_faults.py); here each rule is
checked on its own, between a test's WFS camera (the frames' link and Zenoh) and a test's DM (the
commands' link): the commands bit for bit against ``Pipeline.react``, the latency stamps, the review
(residual, safety), every reject, stale frames and Zenoh's copies, the hand-over to Python while a
calibration takes the frames, and the frame lock given up between frames.
"""
from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from rtc.latency import STAMPS
from rtc.node import frame_native as fn
from rtc.node.frame_native import RtcNativePath
from rtc.node.frame_path import FramePath
from rtc.transport import bus, keys, local_link, sched, wire
from rtc.transport.runtime import RtcNodeConfig
from tools.assembly.build import make_pipeline
from waiting import wait_until

RATE_HZ = 350.0
WAIT_S = 10.0  # CI-safe: a frame takes microseconds
COMPILE_WAIT_S = 300.0  # numba compiling the frame loop for a law, if no earlier test left it in its cache


class Rig:
    """A compiled RTC frame path between a test's WFS camera and a test's DM."""

    def __init__(self, sessions, cfg, calibration, bias: float, residual_max_hz: float = 1000.0,
                 attach: bool = True) -> None:
        self.a, self.b = sessions
        root = f"t{uuid.uuid4().hex[:10]}"
        self.frame_key = keys.key("wfs", "frame", root=root)
        self.command_key = keys.key("dm", "command", root=root)
        self.frame_link = local_link.link_address(1, self.frame_key)
        self.dm = local_link.LinkReceiver(local_link.link_address(1, self.command_key), timeout_s=5.0)
        self.command = bus.Publisher.declare(self.a, self.command_key, link=local_link.LinkSender(
            local_link.link_address(1, self.command_key)))
        self.residual = bus.Publisher.declare(self.a, keys.key("rtc", "residual", root=root))
        self.events: list[tuple[str, dict]] = []
        self.pipeline = make_pipeline(cfg, calibration, bias)
        self.reference = make_pipeline(cfg, calibration, bias)  # the Python path, run on the same frames
        self.shape = tuple(calibration.valid.shape)
        settings = RtcNodeConfig(residual_max_hz=residual_max_hz)
        self.path = FramePath(self.pipeline, self.shape, RATE_HZ, settings, False, self.command, self.residual,
                              lambda name, **f: self.events.append((name, f)))
        self.native = RtcNativePath(self.a, self.frame_key, self.frame_link, self.command, self.shape,
                                    int(calibration.flat.size), 0, 0, 0, 0)
        self.wfs = local_link.LinkSender(self.frame_link)
        # another host's camera: blocks where the node's would drop (under CPU starvation Zenoh drops what its
        # transmit queue cannot take within 1 ms; these tests check the RTC's rules, not that QoS)
        self.zenoh_wfs = bus.Publisher.declare(self.b, self.frame_key, congestion=zenoh.CongestionControl.BLOCK)
        assert self.zenoh_wfs.wait_matched(5.0)
        if attach:
            self.path.attach(self.native)
        self.rng = np.random.default_rng(5)
        self.bias = bias

    def frame(self) -> np.ndarray:
        return (self.bias + self.rng.uniform(500, 1500, self.shape)).astype(np.uint16)

    def send(self, frame: np.ndarray, counter: int, link: bool = True, t_publish_ns: int | None = None) -> bytes:
        payload, attachment = wire.encode(frame, counter, 1, 2, t_publish_ns)
        if link:
            assert self.wfs.send(attachment, payload)
        else:
            self.zenoh_wfs.put_encoded(payload, attachment)
        return attachment

    def command_out(self) -> wire.Sample:
        datagram = self.dm.recv()
        assert datagram is not None, "no command on the DM's link"
        payload, attachment = local_link.split(datagram)
        return wire.decode(payload, attachment, ("<f4", (self.pipeline.flat.size,)))

    def close_loop(self) -> None:
        with self.path.lock:
            self.pipeline.close(open_loop_level=1.0)
        self.reference.close(open_loop_level=1.0)

    def close(self) -> None:
        self.native.close()
        for h in (self.zenoh_wfs, self.wfs, self.command, self.residual, self.dm):
            h.close()


@pytest.fixture()
def rig(sessions, default_config, calibration, static_bench):
    r = Rig(sessions, default_config, calibration, static_bench.wfs.detector.bias_adu)
    yield r
    r.close()


def counting_reviews(pipeline) -> list:
    """Record every review of ``pipeline`` (its telemetry and safety test) as (was_closed, wfe): the compiled
    loop's go to its review thread as snapshots (``Pipeline.review_snapshots``)."""
    seen, review = [], pipeline.review_snapshots

    def counted(y, commands, n_clipped, was_closed, generation):
        out = review(y, commands, n_clipped, was_closed, generation)
        seen.extend(zip(was_closed.tolist(), out[1].tolist()))
        return out

    pipeline.review_snapshots = counted
    return seen


def with_law(cfg, name: str):
    """``cfg`` with the law ``name``; the predictive laws predict within a few frames."""
    if name == "integrator":
        return cfg
    loop = cfg.loop.model_copy(update={"controller": name,
                                       "law": {"order": 2, "warmup": 8, "reference": 6, "refit_modes": 100}})
    return cfg.model_copy(update={"loop": loop})


@pytest.fixture(params=["integrator", "predictive", "spc"])
def law_rig(request, sessions, default_config, calibration, static_bench):
    """A rig with each law the compiled loop runs itself."""
    r = Rig(sessions, with_law(default_config, request.param), calibration, static_bench.wfs.detector.bias_adu)
    yield r
    r.close()


def test_closed_loop_commands_are_the_python_paths_bit_for_bit_with_their_stamps(law_rig: Rig) -> None:
    rig = law_rig
    assert rig.path.frame_path == "compiled"
    reviews = counting_reviews(rig.pipeline)
    rig.close_loop()
    for k in range(40):
        frame = rig.frame()
        attachment = rig.send(frame, k)
        command = rig.command_out()
        expected = rig.reference.react(frame)
        assert command.frame == k
        np.testing.assert_array_equal(command.array, expected)
        t_wfs = wire.decode(frame.tobytes(), attachment).t_publish_ns
        assert command.t_exposure_ns == 1 and command.t_readout_ns == 2  # the frame's, carried over
        assert t_wfs < command.t_aux_ns <= command.t_publish_ns  # received, commands ready, sent
    assert wait_until(lambda: rig.path.counts["frames"] == 40, WAIT_S)
    with rig.path.lock:
        assert rig.path.counts["commands"] == 40 and rig.path.last_frame == 39
        np.testing.assert_array_equal(rig.pipeline.commands, rig.reference.commands)
        np.testing.assert_array_equal(rig.pipeline.offset, rig.reference.offset)
        with rig.path.latency_lock:
            rig.path.take_stamps()
            frames, stamps = rig.path.latency.rows()
    assert frames.tolist() == list(range(40))
    col = {name: i for i, name in enumerate(STAMPS)}
    assert (stamps[:, col["receive"]] <= stamps[:, col["compute"]]).all()
    assert (stamps[:, col["compute"]] <= stamps[:, col["command"]]).all()
    # every frame was reviewed (350 Hz, under residual_max_hz), closed, with the Python path's residual
    assert wait_until(lambda: len(reviews) == 40, WAIT_S)
    assert all(closed for closed, _ in reviews)
    assert reviews[-1][1] == pytest.approx(rig.reference.telemetry()[1], rel=1e-6)
    if hasattr(rig.pipeline, "describe"):  # the law's state, learned in the compiled loop, is the Python path's
        assert rig.pipeline.describe() == rig.reference.describe()
        assert rig.pipeline.learned == 40


def test_a_law_switched_to_live_runs_in_python_until_the_loop_is_compiled_for_it(rig: Rig, default_config,
                                                                                 calibration) -> None:
    """The switch as the control verb makes it (``ControlVerbs._switch_law``): the new law is warmed, then
    swapped in under the frame lock and closed. Until the compiled loop is ready for it (its compilation is
    held here) the frames go to Python, and then to the compiled loop; both run the law as the in-process
    pipeline does, bit for bit, across the change."""
    cfg = with_law(default_config, "predictive")
    new, reference = make_pipeline(cfg, calibration, rig.bias), make_pipeline(cfg, calibration, rig.bias)
    assert new.compiled and not rig.native.ready(new.law_parts())
    go, warm = threading.Event(), rig.native.warm

    def held_warm(*args) -> None:
        assert go.wait(WAIT_S)
        warm(*args)

    rig.native.warm = held_warm
    rig.path.warm_up(rig.bias, n=1, pipeline=new)
    with rig.path.lock:
        rig.path.pipeline = new
        new.close(open_loop_level=1.0)
    reference.close(open_loop_level=1.0)
    for k in range(30):
        if k < 10:
            assert rig.path.frame_path == "python (handed over)"
        if k == 10:
            go.set()
            assert wait_until(lambda: rig.path.frame_path == "compiled", COMPILE_WAIT_S)
        frame = rig.frame()
        rig.send(frame, k)
        command = rig.command_out()
        assert command.frame == k
        np.testing.assert_array_equal(command.array, reference.react(frame), err_msg=f"frame {k}")
    assert wait_until(lambda: rig.path.counts["frames"] == 30, WAIT_S)
    with rig.path.lock:
        assert new.describe() == reference.describe() and new.learned == 30
        np.testing.assert_array_equal(new.offset, reference.offset)
    # the compiled loop's own, after it was ready (the first may still go to Python: the loop was waiting in a
    # hand-over turn when it became ready, and takes the compiled path from its next turn)
    assert rig.native.st[fn.ST_STAMPS] in (19, 20)


def test_open_loop_sends_nothing_and_reviews_every_frame(rig: Rig) -> None:
    reviews = counting_reviews(rig.pipeline)
    for k in range(5):  # one at a time: of frames queued together, only the newest is handled
        rig.send(rig.frame(), k)
        assert wait_until(lambda: len(reviews) == k + 1, WAIT_S)
    assert not any(closed for closed, _ in reviews)
    assert rig.dm.try_recv() is None and rig.path.counts["commands"] == 0


def test_bad_frames_are_counted_by_reason_and_never_reach_the_dm(rig: Rig) -> None:
    rig.close_loop()
    good = rig.frame()
    nan = good.astype(np.float32)
    nan[3, 3] = np.nan
    bad = [lambda: rig.send(good[:-1], 0),                                # shape
           lambda: rig.send(good.astype(np.float64), 1),                  # dtype
           lambda: rig.send(nan, 2),                                      # NaN
           lambda: rig.wfs.send(b"GHST", b"\0" * 6),                      # shorter than a header
           lambda: rig.zenoh_wfs.put_encoded(b"\0" * 100, b"GHST" + b"\0" * 10)]  # a header cut short, by Zenoh
    for k, send in enumerate(bad):  # one at a time: of frames queued together, only the newest is checked whole
        send()
        assert wait_until(lambda: rig.native.rejects.total == k + 1, WAIT_S), rig.native.rejects.as_dict()
    assert rig.native.rejects.as_dict() == {"shape_mismatch": 1, "dtype_mismatch": 1, "nonfinite": 1,
                                            "bad_header": 2}
    assert rig.native.rejects.total == 5
    assert rig.dm.try_recv() is None and rig.path.counts["frames"] == 0


def test_stale_frames_and_zenoh_copies_are_counted_and_zenoh_only_frames_handled(rig: Rig) -> None:
    rig.close_loop()
    first = rig.frame()
    rig.send(first, 10)
    assert rig.command_out().frame == 10
    rig.send(rig.frame(), 9)                                 # older counter: stale
    assert wait_until(lambda: rig.path.counts["stale"] == 1, WAIT_S)
    zenoh_only = rig.frame()
    rig.send(zenoh_only, 12, link=False)                     # another host's camera: Zenoh only
    command = rig.command_out()
    assert command.frame == 12 and rig.native.via_bus == 1
    assert wait_until(lambda: rig.path.counts["missed"] == 1, WAIT_S)  # counted once the loop is back in Python
    np.testing.assert_array_equal(command.array, (rig.reference.react(first), rig.reference.react(zenoh_only))[1])


def test_frames_queued_before_the_loop_starts_are_dropped_unread(sessions, default_config, calibration,
                                                                  static_bench) -> None:
    # a camera that runs while the RTC is still being built (its kernels compiling, on a cold cache, for
    # tens of seconds) fills both of its sockets: the last frame there is that old, and handling it would
    # count every frame since as missed
    rig = Rig(sessions, default_config, calibration, static_bench.wfs.detector.bias_adu, attach=False)
    try:
        for k in range(3):
            rig.send(rig.frame(), k)
        rig.send(rig.frame(), 3, link=False)  # by Zenoh: the forwarder passes it to the second socket
        assert wait_until(lambda: rig.native.bus.forwarded == 1, WAIT_S)
        rig.path.attach(rig.native)
        assert rig.native.queued_at_start == 4
        rig.close_loop()
        rig.send(rig.frame(), 1000)
        assert rig.command_out().frame == 1000
        assert wait_until(lambda: rig.path.counts["frames"] == 1, WAIT_S)
        assert rig.path.counts["missed"] == 0 and rig.path.counts["stale"] == 0
    finally:
        rig.close()


def test_a_failure_in_python_on_one_frame_does_not_end_the_loop(rig: Rig) -> None:
    # a law's react or a remote policy's timeout raised out of the hand-over and ended the frame thread: the
    # RTC then handled no frame again, while its node stayed up
    taken: list[int] = []

    class Failing:
        def on_frame(self, sample: wire.Sample) -> None:
            if sample.frame == 0:
                raise RuntimeError("a law's failure")
            taken.append(sample.frame)

    with rig.path.lock:
        rig.path.measure = Failing()
    rig.send(rig.frame(), 0)
    assert wait_until(lambda: rig.native.rejects.as_dict().get("callback_error") == 1, WAIT_S)
    rig.send(rig.frame(), 1)
    assert wait_until(lambda: taken == [1], WAIT_S)


def test_a_calibration_takes_the_frames_in_python(rig: Rig) -> None:
    taken: list[int] = []

    class Measure:
        def on_frame(self, sample: wire.Sample) -> None:
            taken.append(sample.frame)

    with rig.path.lock:
        rig.path.measure = Measure()
    for k in range(3):  # one at a time: of frames queued together, only the newest is handed over
        rig.send(rig.frame(), k)
        assert wait_until(lambda: len(taken) == k + 1, WAIT_S)
    assert taken == [0, 1, 2] and rig.path.counts["frames"] == 0
    with rig.path.lock:
        rig.path.measure = None
    rig.send(rig.frame(), 3)
    assert wait_until(lambda: rig.path.counts["frames"] == 1, WAIT_S)


def test_the_frame_lock_is_given_up_between_frames(rig: Rig) -> None:
    """The loop holds the lock while it waits for frames; a thread asking for it gets it, frames or none."""
    stop = threading.Event()

    def camera() -> None:
        k = 0
        while not stop.is_set():
            rig.send(rig.frame(), k)
            k += 1
            time.sleep(0.002)

    thread = threading.Thread(target=camera, daemon=True)
    thread.start()
    try:
        for _ in range(20):
            t0 = time.monotonic()
            with rig.path.lock:
                n = rig.path.counts["frames"]
            assert time.monotonic() - t0 < 1.0
            time.sleep(0.01)
        def frames() -> int:  # the loop's counters, as every reader takes them: under the lock
            with rig.path.lock:
                return rig.path.counts["frames"]

        assert wait_until(lambda: frames() > n, WAIT_S)
    finally:
        stop.set()
        thread.join(2.0)
    t0 = time.monotonic()
    with rig.path.lock:  # and with no frames at all
        pass
    assert time.monotonic() - t0 < 1.0


class Outbox:
    """A publisher's ``put_json``, kept."""

    def __init__(self) -> None:
        self.messages: list = []

    def put_json(self, obj) -> None:
        self.messages.append(obj)


def test_the_status_and_the_telemetry_never_take_the_loop_out_of_its_frames(rig: Rig) -> None:
    """They read the compiled loop's live counters and stamps, and the review's statistics under the review's
    lock, not the frame lock: the loop serves on while they read (at 5 kHz the telemetry's thread, holding
    the frame lock while preempted, kept the loop from its frames for up to 150 ms: a DM watchdog trip)."""
    from types import SimpleNamespace

    from rtc.node.status import Reporter

    telemetry = Outbox()
    reporter = Reporter(rig.path, SimpleNamespace(calibration_source="test"), rig.native, RtcNodeConfig(), RATE_HZ,
                        telemetry, Outbox(), lambda name, **f: None, dict)
    rig.close_loop()
    asked, wake = [], rig.path.lock.wake  # every taker of the frame lock wakes the loop to have it come out
    rig.path.lock.wake = lambda: (asked.append(1), wake())
    for k in range(20):
        rig.send(rig.frame(), k)
        rig.command_out()
    assert wait_until(lambda: reporter.status()["frames"] == 20, WAIT_S)
    status = reporter.status()
    reporter.publish_telemetry()
    assert not asked, "the status or the telemetry took the frame lock"
    assert (status["commands"], status["frame"], status["loop"]) == (20, 19, "closed")
    assert status["latency"]["compute"]["n"] == 20  # the loop's stamps, taken from its ring while it serves
    message = telemetry.messages[-1]
    assert (message["frames"], message["loop"], message["latency"]["compute"]["n"]) == (20, "closed", 20)
    rig.path.lock.wake = wake
    with rig.path.lock:  # a reset zeroes the loop's own counters too: the live ones start again from 0
        rig.path.reset()
        reporter.reset()
    assert reporter.status()["frames"] == 0
    rig.send(rig.frame(), 20)
    rig.command_out()
    assert wait_until(lambda: reporter.status()["frames"] == 1, WAIT_S)
    # the readers hold the latency log's lock, which the loop's thread and Zenoh's take too, at the ceiling
    permitted = sched.raise_to(3)
    sched.restore(permitted)
    rig.path.lock.ceiling = 3
    try:
        with rig.path.latency_reading():
            during = sched.policy()
    finally:
        rig.path.lock.ceiling = 0
    assert during == ("fifo:3" if permitted is not None else sched.policy())


def test_a_safety_trip_on_the_review_thread_opens_the_loop_and_sends_the_flat(rig: Rig) -> None:
    # the compiled loop's reviews run on a thread of their own; a trip there must still open the loop, send
    # the flat after the frame's commands, and say why, as the Python path does on the frame thread
    window = rig.pipeline.safety.config.window

    def opened() -> bool:
        return any(name == "loop_opened" for name, _ in rig.events)

    def decoded(datagram: bytes) -> wire.Sample:
        return wire.decode(*local_link.split(datagram), ("<f4", (rig.pipeline.flat.size,)))

    with rig.path.lock:
        rig.pipeline.close(open_loop_level=1e-12)  # any residual is a divergence once the window is full
    sent, out = 0, []
    while not opened() and sent < window + 50:
        rig.send(rig.frame(), sent)
        sent += 1
        datagram = rig.dm.recv()
        if datagram is not None:
            out.append(decoded(datagram))
    assert wait_until(opened, WAIT_S)
    while (datagram := rig.dm.try_recv()) is not None:
        out.append(decoded(datagram))
    flat = out[-1]  # the trip's flat, sent from the review thread after the frame's commands
    np.testing.assert_array_equal(flat.array, rig.pipeline.flat)
    assert [name for name, _ in rig.events].count("loop_opened") == 1
    with rig.path.lock:
        assert not rig.pipeline.closed and rig.path.counts["divergences"] == 1
        tripped = rig.path.last_divergence
    assert tripped["frame"] >= window - 1 and "open-loop level" in tripped["reason"]
    assert flat.frame == tripped["frame"]  # the flat carries the tripping frame's counter
    assert not any(np.array_equal(o.array, rig.pipeline.flat) for o in out[:-1])  # the commands before it moved
    rig.send(rig.frame(), sent + 100)  # open now: the frame is handled, nothing is sent
    assert wait_until(lambda: rig.native.st[fn.ST_LAST_FRAME] == sent + 100, WAIT_S)
    assert rig.dm.try_recv() is None


def test_a_verb_and_a_frame_handed_over_to_python_never_wait_on_each_other(sessions, default_config, calibration,
                                                                           static_bench) -> None:
    # a law or reconstructor the compiled loop cannot run has each frame handed over to Python, which reviews
    # it on the loop's thread while that thread holds the frame lock; a control verb takes the frame lock and
    # the review lock too: taken in the other order, the two threads held one lock each and waited for the
    # other (the suite's live-law tests timed out on every verb)
    cfg = default_config.with_changes(loop={"reconstructor": "arcsin"})
    rig = Rig(sessions, cfg, calibration, static_bench.wfs.detector.bias_adu)
    stop = threading.Event()

    def camera() -> None:
        k = 0
        while not stop.is_set():
            payload, attachment = wire.encode(rig.frame(), k, 1, 2)
            rig.wfs.send(attachment, payload)  # a full socket refuses it: the next one goes
            k += 1
            time.sleep(0.001)

    thread = threading.Thread(target=camera, daemon=True)
    taken = []

    def verbs() -> None:
        for _ in range(300):
            with rig.path.lock:
                taken.append(rig.path.counts["frames"])
            time.sleep(0.001)

    verb = threading.Thread(target=verbs, daemon=True)
    try:
        assert rig.path.frame_path == "python (handed over)"
        thread.start()
        assert wait_until(lambda: rig.path.counts["frames"] > 5, WAIT_S)
        verb.start()
        verb.join(WAIT_S)
        assert not verb.is_alive(), f"the verbs' thread waited for ever after {len(taken)} of 300"
        assert taken[-1] > taken[0]  # frames went on between the verbs
    finally:
        stop.set()
        thread.join(2.0)
        rig.close()


def test_reviews_wake_their_thread_once_per_window_and_every_snapshot_is_reviewed() -> None:
    reviews = fn.Reviews(4, slots=16)
    st = np.zeros(fn.ST_LEN, np.int64)
    y = np.zeros(4, np.float32)
    window = 1_000_000

    def note(frame: int, t_done: int, window_ns: int) -> None:
        fn._note_review(y + frame, y, frame, 0, 0, t_done, st, reviews.y, reviews.commands, reviews.meta,
                        reviews.ctl, window_ns, reviews.signal_fd, reviews.signal_address)

    def wakes() -> int:
        n = 0
        reviews._waker.sock.setblocking(False)
        try:
            while True:
                reviews._waker.sock.recv(1)
                n += 1
        except BlockingIOError:
            return n
        finally:
            reviews._waker.sock.settimeout(0.1)

    for k in range(5):  # within one window: one wake, once the window's first is that old
        note(k, 1000 + k * window // 4, window)
    assert wakes() == 1
    note(5, 10 * window, window)  # the next window's first: not yet
    assert wakes() == 0
    note(6, 10 * window, 0)  # no window: at once
    assert wakes() == 1
    seen = []
    assert reviews.drain(lambda y, commands, meta: seen.extend(meta[:, fn.RV_FRAME].tolist())) == 7
    assert seen == list(range(7)) and reviews.lost == 0
