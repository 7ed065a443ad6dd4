"""The WFS camera's compiled exposure path (devices.nodes.wfs_native) against the Python linear camera.

Same reference, same DM commands, same generator: the frames are the same, bit for bit, and go out
on the link with the stamps a frame carries, and on Zenoh from the ring.
"""
from __future__ import annotations

import signal
import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from devices.detector import Detector
from devices.linear_camera import LinearisedCamera
from devices.nodes.wfs_native import ST_DM_FRAME, ST_PUBLISHED, ST_SKIPPED, WfsNativePath
from rtc.transport import bus, keys, local_link, wire
from waiting import wait_until

SIDE, N_ACT = 8, 16
RATE_HZ = 1000.0


class ToyWfs:
    """A camera of 8 x 8 pixels with a disk of valid ones (only what the linear camera reads)."""

    frame_shape = (SIDE, SIDE)

    def __init__(self) -> None:
        y, x = np.mgrid[:SIDE, :SIDE] - (SIDE - 1) / 2
        self.valid = x**2 + y**2 < (SIDE / 2) ** 2
        self.detector = Detector(read_noise_e=3.0, gain_e_per_adu=2.0, bias_adu=100.0)

    def expected(self, phase_rad: np.ndarray) -> np.ndarray:
        return 500.0 * (1.0 + 0.1 * np.cos(phase_rad))


@pytest.fixture()
def rig(sessions):
    a, b = sessions
    root = f"t{uuid.uuid4().hex[:10]}"
    frame_key, state_key = keys.key("wfs", "frame", root=root), keys.key("dm", "state", root=root)
    wfs = ToyWfs()
    im = np.random.default_rng(3).normal(0, 0.05, (int(wfs.valid.sum()), N_ACT)).astype(np.float32)
    linear = LinearisedCamera(wfs, im, gaussian_noise=True)
    rtc = local_link.LinkReceiver(local_link.link_address(1, frame_key), timeout_s=1.0)
    # BLOCK: on a loaded machine Zenoh may drop a DROP publisher's samples, and the test counts every copy
    pub = bus.Publisher.declare(a, frame_key, congestion=zenoh.CongestionControl.BLOCK,
                                link=local_link.LinkSender(local_link.link_address(1, frame_key)))
    copies: list[wire.Sample] = []
    sub = bus.subscribe(b, frame_key, lambda s, r: s is not None and copies.append(s))
    state_link = local_link.link_address(1, state_key)
    path = WfsNativePath(a, state_key, state_link, pub, linear, np.arange(N_ACT), (4, 4),
                         np.full(N_ACT, 0.5, np.float32), RATE_HZ, time.time_ns(), 0)
    path.warm_up()
    dm = local_link.LinkSender(state_link)
    yield linear, path, rtc, dm, copies
    path.close()
    for h in (dm, sub, pub, rtc):
        h.close()


def test_the_compiled_frames_are_the_python_cameras_and_carry_their_stamps(rig) -> None:
    linear, path, rtc, dm, copies = rig
    ref = linear.reference(np.linspace(0, 3, SIDE * SIDE).reshape(SIDE, SIDE), np.full(N_ACT, 0.5, np.float32))
    path.set_reference(ref)
    commands = np.linspace(0.4, 0.6, N_ACT).astype(np.float32)
    payload, attachment = wire.encode(commands.reshape(4, 4), 7, 0, 0)
    assert dm.send(attachment, payload)
    stop = threading.Event()
    thread = threading.Thread(target=path.run, args=(np.random.default_rng(11), stop))
    thread.start()
    try:
        frames = []
        while len(frames) < 70:  # past one block of normals (64): the loop draws them frame by frame
            datagram = rtc.recv()
            assert datagram is not None, "no frame on the link"
            frames.append(wire.decode(*local_link.split(datagram), expect=("<u2", (SIDE, SIDE))))
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()
    python = np.random.default_rng(11)
    for sample in frames:
        assert np.array_equal(sample.array, linear.expose(ref, commands, python)), sample.frame
        assert sample.t_aux_ns == 7 and sample.t_exposure_ns <= sample.t_readout_ns <= sample.t_publish_ns
    ks = [s.frame for s in frames]
    assert ks == sorted(set(ks))  # one frame per deadline, in order
    assert path.st[ST_DM_FRAME] == 7 and path.st[ST_PUBLISHED] >= 70
    assert wait_until(lambda: len(copies) >= 70, 5.0), (len(copies), path.ring.samples, path.ring.dropped)
    assert [s.frame for s in copies[:70]] == ks
    assert np.mean(np.diff([s.t_exposure_ns for s in frames])) == pytest.approx(1e9 / RATE_HZ, rel=0.5)


def test_a_bad_dm_state_is_counted_and_the_last_good_one_kept(rig) -> None:
    linear, path, rtc, dm, copies = rig
    path.set_reference(linear.reference(np.zeros((SIDE, SIDE)), np.full(N_ACT, 0.5, np.float32)))
    bad = np.full((4, 4), 0.3, np.float32)
    bad[1, 1] = np.nan
    for array in (bad, np.zeros((3, 3), np.float32)):
        assert dm.send(*wire.encode(array, 3, 0, 0)[::-1])
    stop = threading.Event()
    thread = threading.Thread(target=path.run, args=(np.random.default_rng(1), stop))
    thread.start()
    try:
        assert wait_until(lambda: sum(path.rejected().values()) == 2, 5.0), path.rejected()
    finally:
        stop.set()
        thread.join(5.0)
    assert path.rejected() == {"nonfinite": 1, "shape_mismatch": 1}
    assert path.st[ST_DM_FRAME] == -1 and np.all(path.current_commands() == 0.5)


def test_a_thread_holding_the_gil_does_not_hold_up_the_exposures(rig) -> None:
    """The exposure loop comes back to Python only when stopped: a thread that keeps the GIL (the reference
    worker, an ordinary thread preempted on a full machine) does not stop the frames. Up to 2026-12-25 the
    loop came back every 64 frames and waited there for the GIL: at 5 kHz the camera fell silent for
    80-110 ms, and the DM's watchdog tripped."""
    linear, path, rtc, dm, copies = rig
    path.set_reference(linear.reference(np.zeros((SIDE, SIDE)), np.full(N_ACT, 0.5, np.float32)))
    t0 = time.perf_counter()
    sum(range(1_000_000))
    n = int(1_000_000 * 0.4 / max(time.perf_counter() - t0, 1e-4))  # about 0.4 s in one C call, GIL held
    stop = threading.Event()
    thread = threading.Thread(target=path.run, args=(np.random.default_rng(2), stop))
    thread.start()
    try:
        assert wait_until(lambda: path.st[ST_PUBLISHED] > 100, 5.0)  # past a block of 64, as the old loop
        before, skipped = int(path.st[ST_PUBLISHED]), int(path.st[ST_SKIPPED])
        t0 = time.monotonic()
        sum(range(n))
        held = time.monotonic() - t0
        during, missed = int(path.st[ST_PUBLISHED]) - before, int(path.st[ST_SKIPPED]) - skipped
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive() and held > 0.1
    assert during >= 0.5 * held * RATE_HZ, f"{during} frames while the GIL was held {held:.2f} s ({missed} skipped)"


def test_on_the_main_thread_a_signal_handler_stops_the_exposures(rig) -> None:
    """A node's SIGTERM handler runs on its main thread, which waits for the stop while the exposure loop
    runs on a thread of its own: the handler runs and the stop is heard (a loop that never let it run had
    the supervisor kill the camera after its grace period)."""
    linear, path, rtc, dm, copies = rig
    path.set_reference(linear.reference(np.zeros((SIDE, SIDE)), np.full(N_ACT, 0.5, np.float32)))
    stop, heard, forced = threading.Event(), [], []

    def on_alarm(signum, frame) -> None:
        heard.append(time.monotonic())
        stop.set()

    def last_resort() -> None:  # the loop did not come back: end it, the test then fails
        if not stop.wait(10.0):
            forced.append(1)
            path.stop[0] = 1

    previous = signal.signal(signal.SIGALRM, on_alarm)
    threading.Thread(target=last_resort, daemon=True).start()
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        path.run(np.random.default_rng(5), stop)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert heard and not forced, "the exposure loop did not let the signal handler run until it was ended"
    assert path.st[ST_PUBLISHED] > 0
