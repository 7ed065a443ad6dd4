"""Replay: a recording goes back on the bus with its keys, its bytes and its timing.

A synthetic recording (``RecordingWriter``) holds wire arrays (2-D images and
1-D vectors) and JSON messages at irregular intervals, with the exact bytes
a node would have sent. Each test replays it on a free loopback port under a
unique root and compares what a subscriber receives. The report-from-recording
helpers are checked here on small arrays; the report on a real bench
recording is in ``test_monitor.py``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from rtc.transport import bus, wire
from rtc.recording.storage import Message, RecordingWriter, open_recording
from tools.replay.replay import ReplayOptions, Replayer, run_replay, wire_bytes
from tools.experiments.from_recording import analysis_segment, loop_states, uniform

REPO = Path(__file__).resolve().parents[1]
RECORDED_ROOT = "syn"
DURATION_S = 1.2


def unique_root() -> str:
    return f"r{uuid.uuid4().hex[:10]}"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, list[tuple[str, int, bytes, bytes | None]]]:
    """A recording and, in log-time order, (topic, log_time_ns, payload, attachment) of every message."""
    path = tmp_path_factory.mktemp("replay") / "synthetic.mcap"
    rng = np.random.default_rng(7)
    t0 = 1_700_000_000_000_000_000
    plan: list[tuple[int, str, object]] = []
    t = 0.0
    for k in range(int(DURATION_S * 200)):  # ~200 Hz with jitter: camera frames and residual vectors
        t += rng.uniform(3e-3, 7e-3)
        frame = rng.integers(0, 4096, (36, 36), dtype=np.uint16)
        plan.append((int(t * 1e9), "wfs/frame", wire.encode(frame, k, t0 + k, t0 + k + 5, t0 + k + 9)))
        if k % 2 == 0:
            vec = rng.normal(size=350).astype(np.float32)
            plan.append((int(t * 1e9) + 200_000, "rtc/residual", wire.encode(vec, k, t0, t0 + 1, t0 + 2, t0 + 3)))
        if k % 20 == 0:
            plan.append((int(t * 1e9) + 400_000, "rtc/telemetry",
                         (wire.encode_json({"loop": "open", "frame": k, "wfe": float(rng.normal()),
                                            "t_publish_ns": t0 + k}), None)))
    plan.sort(key=lambda p: p[0])
    writer = RecordingWriter(path, chunk_size=32 * 1024)
    writer.open()
    writer.add_metadata("bench", {"root": RECORDED_ROOT})
    expected = []
    for dt_ns, name, (payload, attachment) in plan:
        topic = f"{RECORDED_ROOT}/{name}"
        value = wire.decode(payload, attachment) if attachment else wire.decode_json(payload)
        writer.write(topic, value, t0 + dt_ns)
        expected.append((topic, t0 + dt_ns, payload, attachment))
    writer.close()
    return path, expected


class Capture:
    """A subscriber session on ``port`` recording raw bytes and monotonic arrival times."""

    def __init__(self, port: int, key: str, listen: bool = False) -> None:
        endpoint = f"tcp/127.0.0.1:{port}"
        cfg = bus.BusConfig(listen=[endpoint]) if listen else bus.BusConfig(listen=[], connect=[endpoint])
        self.session = bus.open_session(cfg)
        self.got: list[tuple[int, str, bytes, bytes | None]] = []
        self._sub = self.session.declare_subscriber(key, self._on)

    def _on(self, s) -> None:
        att = s.attachment
        self.got.append((time.monotonic_ns(), str(s.key_expr), s.payload.to_bytes(),
                         None if att is None else att.to_bytes()))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def replay_in_thread(path: Path, port: int, options: ReplayOptions, stop: threading.Event):
    """Run ``run_replay`` in a thread once every topic has a subscriber; returns (thread, result dict)."""
    result: dict = {}

    def ready(replayer: Replayer) -> None:
        assert replayer.wait_matched(5.0), "the test subscriber did not match every topic"
        result["replayer"] = replayer  # its stats: how late each message went out

    def target() -> None:
        result.update(run_replay(bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), open_recording(path), options,
                                 stop, on_ready=ready))

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, result


def run_and_capture(path: Path, options: ReplayOptions, timeout_s: float = 30.0):
    port = bus.free_loopback_port()
    stop = threading.Event()
    capture = None
    thread = None
    try:
        thread, result = replay_in_thread(path, port, options, stop)
        capture = Capture(port, f"{options.root}/**")
        thread.join(timeout_s)
        assert not thread.is_alive(), "replay did not finish in time"
        time.sleep(0.2)  # last messages in flight
        return result, list(capture.got)
    finally:
        stop.set()
        if thread is not None:
            thread.join(5.0)
        if capture is not None:
            capture.close()


@pytest.mark.parametrize("speed", [1.0, 2.5])
def test_replay_is_bit_for_bit_with_the_recorded_timing(synthetic, speed: float) -> None:
    path, expected = synthetic
    root = unique_root()
    result, got = run_and_capture(path, ReplayOptions(speed=speed, root=root, lossless=True))
    assert result["messages"] == len(expected)
    assert len(got) == len(expected)
    # same keys (moved to the new root) and exactly the bytes the nodes sent, in order per topic
    for topic in {e[0] for e in expected}:
        want = [(p, a) for t, _, p, a in expected if t == topic]
        have = [(p, a) for _, k, p, a in got if k == topic.replace(RECORDED_ROOT, root, 1)]
        assert have == want, topic
    # timing: arrival offsets follow the log-time offsets divided by the speed
    log_s = np.array([e[1] for e in expected], dtype=np.float64) / 1e9
    arr_s = np.array([g[0] for g in got], dtype=np.float64) / 1e9
    want_gap, have_gap = np.diff(log_s) / speed, np.diff(arr_s)
    err = np.abs(have_gap - want_gap)
    assert np.median(err) < 1e-3, np.median(err)
    assert np.percentile(err, 90) < 5e-3, np.percentile(err, 90)
    span_want, span_have = (log_s[-1] - log_s[0]) / speed, arr_s[-1] - arr_s[0]
    assert abs(span_have - span_want) < 0.03 * span_want + 0.03, (span_have, span_want)
    # drift over the run, on the messages the replayer sent on time: a host stall that held the sending thread
    # (the replayer then sends at once, never sleeping to catch up) is the machine's, counted apart, and
    # bounded to a tenth of the run here
    late_s = np.asarray(result["replayer"].stats.late_us) / 1e6
    assert late_s.size == len(expected)
    on_time = late_s < 2e-3
    assert on_time.mean() > 0.9, f"the replayer was late for {np.count_nonzero(~on_time)} messages, " \
                                 f"max {late_s.max()} s"
    drift = (arr_s - arr_s[0]) - (log_s - log_s[0]) / speed
    off = np.abs(drift - np.median(drift))[on_time]
    assert np.percentile(off, 95) < 0.01, (np.percentile(off, 95), np.percentile(late_s, [50, 95, 100]))


def test_replay_selects_topics_and_names_unknown_ones(synthetic) -> None:
    path, expected = synthetic
    root = unique_root()
    result, got = run_and_capture(path, ReplayOptions(speed=4.0, root=root, lossless=True,
                                                      topics=("rtc/telemetry", f"{RECORDED_ROOT}/rtc/residual")))
    assert {k for _, k, _, _ in got} == {f"{root}/rtc/telemetry", f"{root}/rtc/residual"}
    assert len(got) == sum(1 for e in expected if not e[0].endswith("wfs/frame"))
    session = bus.open_session(bus.BusConfig())
    try:
        with pytest.raises(ValueError, match="not in the recording: dm/state"):
            Replayer(session, open_recording(path), ReplayOptions(topics=("dm/state",)))
    finally:
        session.close()
    with pytest.raises(ValueError, match="speed"):
        ReplayOptions(speed=0)


def test_replay_loops_until_stopped(synthetic) -> None:
    path, expected = synthetic
    root = unique_root()
    port = bus.free_loopback_port()
    stop = threading.Event()
    capture = thread = None
    options = ReplayOptions(speed=4.0, loop=True, root=root, lossless=True, topics=("rtc/telemetry",))
    try:
        thread, result = replay_in_thread(path, port, options, stop)
        capture = Capture(port, f"{root}/**")
        time.sleep(2.5 * DURATION_S / 4.0 + 0.5)
    finally:
        stop.set()
        if thread is not None:
            thread.join(5.0)
        if capture is not None:
            capture.close()
    assert not thread.is_alive()
    want = [p for t, _, p, _ in expected if t.endswith("rtc/telemetry")]
    assert result["cycles"] >= 2
    assert [p for _, _, p, _ in capture.got[:2 * len(want)]] == want * 2


def test_ghost_replay_command_publishes_the_recording(synthetic) -> None:
    """The CLI verb, as a process: it joins the subscriber's port (taken) and exits 0 at the end."""
    path, expected = synthetic
    root, port = unique_root(), bus.free_loopback_port()
    capture = Capture(port, f"{root}/**", listen=True)
    proc = None
    try:
        argv = [sys.executable, "-m", "tools.cli.monitor", "replay", str(path), "--port", str(port), "--root", root,
                "--lossless", "--speed", "2", "--topics", "wfs/frame,rtc/residual", "--topics", "rtc/telemetry"]
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        time.sleep(0.2)
        capture.close()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["messages"] == len(expected)
    sent = {(p, a) for _, _, p, a in expected}
    assert len(capture.got) >= 0.8 * len(expected)  # the first messages may leave before routes exist
    assert all((p, a) in sent for _, _, p, a in capture.got)
    assert "joining it" in err


def test_wire_bytes_rebuild_the_original_header() -> None:
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    payload, attachment = wire.encode(arr, 42, 1, 2, 3, 4)
    message = Message("syn/x", 10, 3, "foxglove.RawImage", wire.decode(payload, attachment).array, 42, 1, 2, 3, 4)
    assert wire_bytes(message) == (payload, attachment)
    assert wire_bytes(Message("syn/j", 10, 10, "ghost.Json", {"a": [1, 2.5]})) == (b'{"a":[1,2.5]}', None)


def test_report_helpers_fill_gaps_and_follow_loop_events() -> None:
    frames = np.array([10, 11, 13, 14, 17])
    values = np.arange(5, dtype=float)[:, None] * np.ones((1, 2))
    grid, filled, n_filled = uniform(frames, values)
    assert grid.tolist() == list(range(10, 18)) and n_filled == 3
    assert filled[:, 0].tolist() == [0, 1, 1, 2, 3, 3, 3, 4]
    events = [{"event": "loop_closed", "frame": 12}, {"event": "overrun"}, {"event": "loop_opened", "frame": 15}]
    assert loop_states(grid, events, False).tolist() == [False, False, False, True, True, True, False, False]


def test_the_report_analyses_the_last_ol_to_cl_cycle() -> None:
    toggled = [{"event": "loop_closed", "frame": 100}, {"event": "loop_opened", "frame": 200, "reason": "requested"},
               {"event": "loop_closed", "frame": 300}, {"event": "loop_opened", "frame": 350, "divergence": True},
               {"event": "loop_opened", "frame": 500, "reason": "requested"}, {"event": "config_changed"}]
    assert analysis_segment(toggled) == (200, 300, 500)  # the divergence at 350 stays inside
    assert analysis_segment([{"event": "loop_closed", "frame": 7}]) == (-np.inf, 7, np.inf)
    assert analysis_segment([]) == (-np.inf, None, np.inf)
