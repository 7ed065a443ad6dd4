"""Recorder and recordings: bus -> MCAP -> numpy round trips, crash tolerance."""

from __future__ import annotations

import base64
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
import zenoh
from mcap.reader import make_reader

from rtc.transport import bus, keys, wire
from rtc.recording.recorder import Recorder
from rtc.recording.storage import RecordingWriter, open_recording, software
from waiting import wait_until

REPO = Path(__file__).resolve().parents[1]
BLOCK = zenoh.CongestionControl.BLOCK


def unique_root() -> str:
    return f"test{uuid.uuid4().hex[:12]}"


@pytest.fixture()
def sessions():
    port = bus.free_loopback_port()
    a = bus.open_session(bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    b = bus.open_session(bus.BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
    yield a, b, port
    b.close()
    a.close()


def recording(publisher_session: zenoh.Session, recorder_session: zenoh.Session, key: str,
              writer: Path | RecordingWriter, max_queued: int = 50_000) -> tuple[Recorder, bus.Publisher]:
    """A recorder of ``key`` (to a path, or through a given writer), and a lossless publisher on it that
    the recorder matches."""
    writer = RecordingWriter(writer) if isinstance(writer, Path) else writer
    recorder = Recorder(writer, flush_interval_s=0.2, max_queued=max_queued)
    recorder.start(recorder_session, [key])
    pub = bus.Publisher.declare(publisher_session, key, congestion=BLOCK)
    assert pub.wait_matched(5.0)
    return recorder, pub


def test_a_recorder_of_one_concrete_key_keeps_every_message_and_stops_at_once(sessions, tmp_path: Path) -> None:
    a, b, _ = sessions
    recorder, pub = recording(a, b, keys.key("dm", "command", root=unique_root()), tmp_path / "one.mcap")
    try:
        for frame in range(50):
            pub.put(np.full(492, frame, np.float32), frame, 0, 0)
        assert wait_until(lambda: recorder.received == 50, 5.0)
    finally:
        pub.close()
        t0 = time.monotonic()
        recorder.close()
    assert time.monotonic() - t0 < 1.5  # the receiver thread was woken, not waited out
    frames = [m.frame for m in open_recording(tmp_path / "one.mcap").messages()]
    assert frames == list(range(50))


def test_record_and_read_back_is_lossless(sessions, tmp_path: Path) -> None:
    a, b, _ = sessions
    root = unique_root()
    path = tmp_path / "run.mcap"
    recorder = Recorder(RecordingWriter(path), flush_interval_s=0.2)
    recorder.start(b, [keys.everything(root)])
    recorder.add_metadata("bench", {"loop_rate_hz": "350", "gain": "0.8"})
    fits = b"SIMPLE  =                    T" + bytes(2850)
    recorder.add_attachment("cm.fits", fits, "application/fits")
    rng = np.random.default_rng(3)
    streams = {
        keys.key("wfs", "frame", root=root):
            [rng.normal(size=(36, 40)).astype(np.float32) for _ in range(5)],
        keys.key("sci", "frame", root=root):
            [rng.integers(0, 65535, (24, 30)).astype(np.uint16) for _ in range(4)],
        keys.key("dm", "command", root=root):
            [rng.random(492).astype(np.float32) for _ in range(6)],
    }
    streams[keys.key("wfs", "frame", root=root)][1][3, 4] = np.nan  # NaN survives the trip
    publishers = {k: bus.Publisher.declare(a, k, congestion=BLOCK) for k in streams}
    events_key = keys.key("rtc", "events", root=root)
    events = bus.Publisher.declare(a, events_key, congestion=BLOCK)
    stamps: dict[str, list[int]] = {k: [] for k in streams}
    try:
        assert all(p.wait_matched(5.0) for p in [*publishers.values(), events])
        for key, arrays in streams.items():
            for frame, array in enumerate(arrays):
                stamps[key].append(publishers[key].put(array, frame, 1000 + frame, 2000 + frame, 7))
        events.put_json({"event": "loop_closed", "frame": 2, "gain": 0.8})
        publishers[keys.key("dm", "command", root=root)].put_encoded(b"abc", b"GHST")  # malformed
        assert wait_until(lambda: recorder.received == 17, 5.0), recorder.stats()
    finally:
        for p in [*publishers.values(), events]:
            p.close()
        recorder.close()
    assert recorder.stats()["written"] == 16 and recorder.rejects.as_dict() == {"bad_header": 1}

    rec = open_recording(path)
    info = {t.name: t for t in rec.topics()}
    assert {k: t.count for k, t in info.items()} == {**{k: len(v) for k, v in streams.items()}, events_key: 1}
    assert info[keys.key("wfs", "frame", root=root)].schema == "foxglove.Grid"  # float32 here
    assert info[keys.key("sci", "frame", root=root)].schema == "foxglove.RawImage"  # uint16 here
    assert info[keys.key("dm", "command", root=root)].schema == "ghost.Array"
    assert info[events_key].schema == "ghost.Json"
    assert rec.metadata() == {"bench": {"loop_rate_hz": "350", "gain": "0.8"},  # and what the recorder lost
                              "recorder": {"dropped_json": "{}", "unwritten_json": "{}",
                                           "rejected_json": '{"bad_header": 1}', "rings_json": "{}"},
                              "software": software()}
    assert rec.attachments() == {"cm.fits": fits}
    assert not rec.truncated
    for key, arrays in streams.items():
        messages = list(rec.messages([key]))
        assert [m.frame for m in messages] == list(range(len(arrays)))
        for m, array, t_pub in zip(messages, arrays, stamps[key], strict=True):
            assert m.array is not None and m.array.dtype == array.dtype
            np.testing.assert_array_equal(m.array, array)  # exact, NaN included
            assert (m.t_exposure_ns, m.t_readout_ns, m.t_aux_ns) == (1000 + m.frame, 2000 + m.frame, 7)
            assert m.publish_time_ns == m.t_publish_ns == t_pub <= m.log_time_ns
    (event,) = rec.messages([events_key])
    assert event.data == {"event": "loop_closed", "frame": 2, "gain": 0.8}


def stock(name: str):
    """The message class of a Foxglove schema as the Foxglove SDK ships it (no ghost field)."""
    import foxglove.messages
    from google.protobuf import descriptor_pb2, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(getattr(foxglove.messages, name).get_schema().data)
    return message_factory.GetMessages(fds.file)[f"foxglove.{name}"]


def file_classes(path: Path) -> list[tuple[str, str, object, bytes]]:
    """(topic, schema name, message class built from the file's own schema, message bytes) of every message."""
    from google.protobuf import descriptor_pb2, message_factory
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            classes = message_factory.GetMessages(descriptor_pb2.FileDescriptorSet.FromString(schema.data).file)
            out.append((channel.topic, schema.name, classes[schema.name], message.data))
    return out


def test_images_and_grids_decode_with_foxglove_s_own_descriptors(tmp_path: Path) -> None:
    path = tmp_path / "img.mcap"
    writer = RecordingWriter(path, compression="none")
    writer.open()
    wfs = np.arange(12, dtype=np.uint16).reshape(3, 4)
    sci = np.array([[1e-5, 2e-3, 0.0], [0.5, 1.0, -1e-7]], np.float32)
    writer.write("ghost/wfs/frame", wire.Sample(wfs, 9, 1_500_000_000_000_000_001, 2, 3), 4)
    writer.write("ghost/sci/frame", wire.Sample(sci, 10, 1_500_000_000_000_000_002, 2, 3), 5)
    writer.close()
    (_, _, _, image), (_, _, _, grid) = file_classes(path)
    m = stock("RawImage").FromString(image)  # ghost's field is an unknown field to the stock descriptor
    assert (m.timestamp.seconds, m.timestamp.nanos) == (1_500_000_000, 1)
    assert (m.width, m.height, m.encoding, m.step, m.frame_id) == (4, 3, "mono16", 8, "ghost/wfs/frame")
    np.testing.assert_array_equal(np.frombuffer(m.data, "<u2").reshape(3, 4), wfs)
    g = stock("Grid").FromString(grid)
    assert [(f.name, f.offset, f.type) for f in g.fields] == [("contrast", 0, 7), ("log10_contrast", 4, 7)]
    assert (g.column_count, g.cell_stride, g.row_stride, g.pose.orientation.w) == (3, 8, 24, 1.0)
    cells = np.frombuffer(g.data, "<f4").reshape(2, 3, 2)
    np.testing.assert_array_equal(cells[..., 0], sci)
    np.testing.assert_allclose(cells[..., 1], np.log10(np.maximum(sci, 1e-10)), rtol=1e-6)
    with open(path, "rb") as f:
        metadata = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
    assert metadata["ghost/sci/frame"] == {"ghost.kind": "array", "ghost.dtype": "float32", "ghost.shape": "2x3",
                                           "ghost.quantity": "contrast",
                                           "ghost.units": "contrast (fraction of the unocculted peak)"}
    assert metadata["ghost/wfs/frame"]["ghost.units"] == "ADU"


def test_each_message_is_what_protobuf_serialises_for_its_own_fields(tmp_path: Path) -> None:
    # the writer splices pieces the library serialised once per topic; the result must parse to exactly
    # the message the library builds from the sample, for every topic, dtype and layout
    path = tmp_path / "pieces.mcap"
    writer = RecordingWriter(path, compression="none")
    writer.open()
    rng = np.random.default_rng(3)
    topic = 'odd/"name"%d'
    values = [rng.integers(0, 4000, (3, 4)).astype(np.uint16),
              rng.integers(0, 4000, (2, 5)).astype(np.uint16),                  # same topic, new shape
              np.asfortranarray(rng.normal(size=(3, 2)).astype(np.float32)),    # not C-ordered
              np.arange(6, dtype=">i4"),                                      # big-endian on the wire as <i4
              rng.normal(size=7).astype(np.float32),
              rng.normal(size=(2, 2)),                                        # float64 2-D: an Array
              np.array([1 + 2j, np.nan], np.complex64)]                      # raw bytes
    stamps = [(k, 1_700_000_000_000_000_000 + 17 * k, 5 + k, 2**62 + k, k % 2) for k in range(len(values))]
    for k, (value, stamp) in enumerate(zip(values, stamps, strict=True)):
        writer.write(topic, wire.Sample(value, *stamp), 100 + 2 * k)
        writer.write(topic, wire.Sample(value, *stamp), 101 + 2 * k)          # the pieces, reused
    writer.close()
    messages = file_classes(path)
    for k, (value, (frame, t_exp, t_read, t_pub, t_aux)) in enumerate(zip(values, stamps, strict=True)):
        little = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
        for _, schema, cls, data in messages[2 * k:2 * k + 2]:
            expected = cls()
            info = expected.ghost
            info.frame, info.t_exposure_ns, info.t_readout_ns, info.t_publish_ns, info.t_aux_ns = \
                frame, t_exp, t_read, t_pub, t_aux
            info.dtype, info.shape[:] = little.dtype.name, value.shape
            if schema == "ghost.Array":
                field = {"f": "values_f32" if value.dtype.itemsize == 4 else "values_f64", "i": "values_i32"}
                if value.dtype.kind in field:
                    getattr(expected, field[value.dtype.kind]).extend(little.ravel().tolist())
                else:
                    expected.data = little.tobytes()
            else:
                expected.timestamp.seconds, expected.timestamp.nanos = divmod(t_exp, 10**9)
                expected.frame_id = topic
                if schema == "foxglove.RawImage":
                    expected.height, expected.width = value.shape
                    expected.encoding, expected.step = "mono16", 2 * value.shape[1]
                else:
                    expected.column_count, expected.cell_stride, expected.row_stride = \
                        value.shape[1], 4, 4 * value.shape[1]
                    expected.fields.add(name="value", offset=0, type=7)
                    expected.pose.orientation.w = 1.0
                    expected.cell_size.x = expected.cell_size.y = 1.0 / max(value.shape)
                expected.data = little.tobytes()
            assert cls.FromString(data) == expected, (k, schema)
    read = [m.array for m in open_recording(path).messages()]
    for value, a, b in zip(values, read[::2], read[1::2], strict=True):
        assert a.dtype == value.dtype.newbyteorder("<") and a.shape == value.shape
        np.testing.assert_array_equal(a, value)
        np.testing.assert_array_equal(b, value)


def test_latency_tables_keep_their_nanoseconds_in_protobuf(tmp_path: Path) -> None:
    path = tmp_path / "table.mcap"
    writer = RecordingWriter(path, compression="none")
    writer.open()
    table = {"columns": ["frame", "exposure"], "rows": [[1, 2**60 + 1], [2, 2**60 + 3]], "t_publish_ns": 2**60 + 5}
    writer.write("ghost/rtc/latency", table, 7)
    writer.write("ghost/rtc/latency", {"columns": ["frame"], "rows": [], "t_publish_ns": 9}, 8)
    writer.write("ghost/rtc/latency", {"columns": ["frame"], "rows": [[1.5]]}, 9)  # not integers: JSON
    writer.close()
    rec = open_recording(path)
    assert {t.schema for t in rec.topics()} == {"ghost.Json,ghost.Table"} and rec.topics()[0].is_json
    first, empty, floats = rec.messages()
    assert (first.data, first.publish_time_ns, first.schema) == (table, 2**60 + 5, "ghost.Table")
    assert empty.data == {"columns": ["frame"], "rows": [], "t_publish_ns": 9}
    assert (floats.data, floats.schema) == ({"columns": ["frame"], "rows": [[1.5]]}, "ghost.Json")


def test_recordings_of_the_json_layout_still_read(tmp_path: Path) -> None:
    # up to 2026-12-17 arrays were JSON with base64 data; the oldest files (the mcap package's writer) also
    # had publish_time = t_publish_ns and sequence = frame
    from mcap.writer import Writer

    legacy = {"image": ("foxglove.RawImage", {"title": "foxglove.RawImage", "type": "object"}),
              "array": ("ghost.Array", {"title": "ghost.Array", "type": "object"}),
              "json": ("ghost.Json", {"title": "ghost.Json"})}
    path = tmp_path / "old.mcap"
    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    residual = np.linspace(0, 1, 5, dtype=np.float32)
    with open(path, "wb") as stream:
        old = Writer(stream)
        old.start(profile="", library="ghost-recorder")
        ids = {kind: old.register_schema(name, "jsonschema", json.dumps(schema).encode())
               for kind, (name, schema) in legacy.items()}
        img = old.register_channel("ghost/wfs/frame", "json", ids["image"], {"ghost.kind": "image"})
        arr = old.register_channel("ghost/rtc/residual", "json", ids["array"], {"ghost.kind": "array"})
        ev = old.register_channel("ghost/rtc/events", "json", ids["json"], {"ghost.kind": "json"})
        ghost = {"frame": 5, "t_exposure_ns": 10, "t_readout_ns": 11, "t_publish_ns": 12, "t_aux_ns": 0,
                 "dtype": "uint16", "shape": [3, 4]}
        body = {"data": base64.b64encode(image.tobytes()).decode(), "timestamp": {"sec": 0, "nsec": 10},
                "frame_id": "ghost/wfs/frame", "width": 4, "height": 3, "encoding": "mono16", "step": 8,
                "ghost": ghost}
        old.add_message(img, log_time=20, data=json.dumps(body).encode(), publish_time=12, sequence=5)
        flat = {"data": base64.b64encode(residual.tobytes()).decode(), **ghost, "frame": 6, "dtype": "float32",
                "shape": [5]}
        old.add_message(arr, log_time=25, data=json.dumps(flat).encode(), publish_time=25, sequence=0)
        old.add_message(ev, log_time=30, data=b'{"event": "loop_closed"}', publish_time=30, sequence=0)
        old.add_metadata("bench", {"a": "b"})
        old.finish()
    rec = open_recording(path)
    frame, res, event = rec.messages()
    np.testing.assert_array_equal(frame.array, image)
    np.testing.assert_array_equal(res.array, residual)
    assert (frame.frame, frame.t_exposure_ns, frame.publish_time_ns, frame.log_time_ns) == (5, 10, 12, 20)
    assert (res.frame, res.publish_time_ns) == (6, 12)
    assert event.data == {"event": "loop_closed"} and event.publish_time_ns == 30
    assert rec.metadata() == {"bench": {"a": "b"}}


def test_json_objects_have_an_object_schema_and_recordings_name_their_software(tmp_path: Path) -> None:
    # Foxglove reads a JSON schema only if it says "type": "object"; other JSON values get their own
    path = tmp_path / "json.mcap"
    writer = RecordingWriter(path, compression="none")
    writer.open()
    writer.write("ghost/rtc/events", {"event": "loop_closed", "t_publish_ns": 5}, 10)
    writer.write("ghost/x/list", [1, 2.5, "three"], 11)
    writer.close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name: json.loads(s.data) for s in reader.get_summary().schemas.values()}
    assert schemas["ghost.Json"] == {"title": "ghost.Json", "type": "object", "properties": {
        "event": {"type": "string"}, "t_publish_ns": {"type": "number"}}}  # typed from the first message
    assert "type" not in schemas["ghost.JsonValue"]
    rec = open_recording(path)
    event, value = rec.messages()
    assert (event.data, event.publish_time_ns, value.data) == ({"event": "loop_closed", "t_publish_ns": 5}, 5,
                                                                [1, 2.5, "three"])
    software = rec.metadata()["software"]
    git = subprocess.run(["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"], capture_output=True,
                         text=True)
    assert software["package"] == "ghost-bench" and software["version"] not in ("", "unknown")
    assert software["commit"] == (git.stdout.strip() if git.returncode == 0 else "unknown")
    assert software["dirty"] in (("true", "false") if git.returncode == 0 else ("unknown",))


def test_non_image_arrays_are_exact(tmp_path: Path) -> None:
    path = tmp_path / "arrays.mcap"
    writer = RecordingWriter(path)
    writer.open()
    values = [np.random.default_rng(1).normal(size=(8, 8)),              # float64 2-D
              np.arange(24, dtype=np.int32).reshape(2, 3, 4),
              np.array([1 + 2j, np.nan], dtype=np.complex64),
              np.array(np.uint32(7))]
    for i, value in enumerate(values):
        writer.write(f"t/{i}", wire.Sample(value, i, 0, 0, 0), 100 + i)
    writer.close()
    rec = open_recording(path)
    assert {t.schema for t in rec.topics()} == {"ghost.Array"}
    for m, value in zip(rec.messages(), values, strict=True):
        assert m.array.dtype == value.dtype and m.array.shape == value.shape
        np.testing.assert_array_equal(m.array, value)


def test_truncated_file_reads_up_to_last_flushed_chunk(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    writer = RecordingWriter(path, chunk_size=64 * 1024)
    writer.open()
    writer.add_metadata("bench", {"k": "v"})
    for frame in range(50):
        writer.write("t/img", wire.Sample(np.full((40, 40), frame, np.float32), frame, 0, 0, 0), frame)
    writer.flush()
    flushed = path.stat().st_size
    for frame in range(50, 60):
        writer.write("t/img", wire.Sample(np.full((40, 40), frame, np.float32), frame, 0, 0, 0), frame)
    writer.close()
    data = path.read_bytes()
    for cut in (flushed, flushed + 100, len(data) - 30):
        (tmp_path / "partial.mcap").write_bytes(data[:cut])
        rec = open_recording(tmp_path / "partial.mcap")
        frames = [m.frame for m in rec.messages()]
        assert frames[:50] == list(range(50)) and rec.truncated
        assert all(np.all(m.array == m.frame) for m in rec.messages())
        assert rec.metadata() == {"bench": {"k": "v"}, "software": software()}


RECORDER_SCRIPT = """
import sys, threading
from rtc.transport.bus import BusConfig
from rtc.recording.recorder import run_recorder
run_recorder(BusConfig.model_validate_json(sys.argv[1]), sys.argv[2], None, threading.Event(),
             root=sys.argv[3], flush_interval_s=0.2, metadata={"bench": {"run": "kill-test"}})
"""


def test_sigkilled_recorder_leaves_a_readable_file(sessions, tmp_path: Path) -> None:
    a, _, port = sessions
    root = unique_root()
    path = tmp_path / "killed.mcap"
    config = bus.BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", RECORDER_SCRIPT, config.model_dump_json(),
                             str(path), root], cwd=REPO, env=env)
    alive = threading.Event()
    watcher = a.liveliness().declare_subscriber(keys.alive("recorder", root), lambda s: alive.set(),
                                                history=True)
    pub = bus.Publisher.declare(a, keys.key("wfs", "frame", root=root), congestion=BLOCK)
    try:
        assert alive.wait(15.0), "recorder subprocess did not come up"
        assert pub.wait_matched(5.0)
        for frame in range(40):
            pub.put(np.full((36, 36), frame, np.float32), frame, frame, frame)

        def first_batch_on_disk() -> bool:
            return path.exists() and sum(1 for _ in open_recording(path).messages()) >= 40

        assert wait_until(first_batch_on_disk, 5.0)
        for frame in range(40, 60):
            pub.put(np.full((36, 36), frame, np.float32), frame, frame, frame)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(5.0) == -signal.SIGKILL
    finally:
        pub.close()
        watcher.undeclare()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rec = open_recording(path)
    messages = list(rec.messages())
    frames = [m.frame for m in messages]
    assert frames[:40] == list(range(40)) and frames == sorted(set(frames))
    assert all(m.array.shape == (36, 36) and np.all(m.array == m.frame) for m in messages)
    assert rec.truncated
    assert rec.metadata() == {"bench": {"run": "kill-test"}, "software": software()}


class GatedWriter(RecordingWriter):
    """A writer that writes nothing until ``gate`` is set: a recorder falling behind."""

    def __init__(self, path: Path, gate: threading.Event) -> None:
        super().__init__(path)
        self.gate = gate

    def write(self, *args, **kwargs):
        self.gate.wait(10.0)
        return super().write(*args, **kwargs)

    def write_batch(self, *args, **kwargs) -> int:
        return 0  # every sample through write()


@pytest.mark.parametrize("batch", [1, 5])
def test_a_recorder_that_falls_behind_drops_and_counts_instead_of_growing(sessions, tmp_path: Path,
                                                                          batch: int) -> None:
    """The queue is bounded in samples (a batch counts as its samples): a stalled writer makes the
    receivers drop the newest and count them per key."""
    a, b, _ = sessions
    key = keys.key("dm", "command", root=unique_root())
    gate = threading.Event()

    path = tmp_path / "behind.mcap"
    recorder, pub = recording(a, b, key, GatedWriter(path, gate), max_queued=10)
    try:
        for first in range(0, 60, batch):
            pub.put_encoded(*wire.encode_batch([wire.encode(np.full(492, f, np.float32), f, 0, 0, f + 1)
                                                for f in range(first, first + batch)]))
        assert wait_until(lambda: sum(recorder.dropped.values()) + recorder.stats()["queued"] >= 60 - batch, 5.0)
        assert recorder.stats()["queued"] <= 10 + batch  # the bound (+ the message the writer holds)
    finally:
        gate.set()
        pub.close()
        recorder.close()
    dropped = recorder.stats()["dropped"]
    frames = [m.frame for m in open_recording(path).messages()]
    assert dropped[key] > 0 and dropped[key] % batch == 0 and len(frames) + dropped[key] == 60
    assert frames == sorted(frames)
    meta = open_recording(path).metadata()["recorder"]
    assert json.loads(meta["dropped_json"]) == {key: dropped[key]}


class SlowWriter(RecordingWriter):
    """A writer that takes ``seconds`` per sample: a recorder far behind at a stop."""

    def __init__(self, path: Path, seconds: float) -> None:
        super().__init__(path)
        self.seconds = seconds

    def write(self, *args, **kwargs):
        time.sleep(self.seconds)
        return super().write(*args, **kwargs)

    def write_batch(self, *args, **kwargs) -> int:
        return 0  # every sample through write()


def test_a_recorder_far_behind_stops_within_its_budget_and_says_what_it_left_out(sessions, tmp_path: Path) -> None:
    """A stop writes what is queued for at most ``drain_s``, counts the rest per key and still finishes an
    indexed file: the supervisor's grace period never has to kill it mid-write."""
    a, b, _ = sessions
    key = keys.key("wfs", "frame", root=unique_root())
    path = tmp_path / "far-behind.mcap"
    recorder, pub = recording(a, b, key, SlowWriter(path, 0.02))
    try:
        for frame in range(400):  # 8 s of writing at 20 ms a sample
            pub.put(np.full((4, 4), frame, np.uint16), frame, 0, 0)
        assert wait_until(lambda: recorder.received + recorder.stats()["queued"] >= 400, 10.0)
    finally:
        pub.close()
        t0 = time.monotonic()
        recorder.close(drain_s=1.0)
        took = time.monotonic() - t0
    stats = recorder.stats()
    assert took < 6.0, took  # the budget, then the counts and the summary (CI-safe bound)
    rec = open_recording(path)
    written = [m.frame for m in rec.messages()]
    assert rec.indexed() is not None and not rec.truncated  # a finished file, with its summary
    assert stats["unwritten"][key] > 0 and len(written) + stats["unwritten"][key] == 400
    assert written == list(range(len(written)))  # the oldest first, none twice
    assert json.loads(rec.metadata()["recorder"]["unwritten_json"]) == {key: stats["unwritten"][key]}


def test_a_recorder_behind_still_keeps_every_json_message(sessions, tmp_path: Path) -> None:
    """Events and telemetry are few and carry what happened: only stream samples are dropped."""
    a, b, _ = sessions
    root = unique_root()
    frames_key, events_key = keys.key("wfs", "frame", root=root), keys.key("rtc", "events", root=root)
    gate = threading.Event()

    path = tmp_path / "events.mcap"
    recorder = Recorder(GatedWriter(path, gate), flush_interval_s=0.2, max_queued=5)
    recorder.start(b, [keys.everything(root)])
    frames = bus.Publisher.declare(a, frames_key, congestion=BLOCK)
    events = bus.Publisher.declare(a, events_key, congestion=BLOCK)
    try:
        assert frames.wait_matched(5.0) and events.wait_matched(5.0)
        for k in range(30):
            frames.put(np.full((4, 4), k, np.uint16), k, 0, 0)
            events.put_json({"event": "e", "k": k})
        assert wait_until(lambda: sum(recorder.dropped.values()) + recorder._queue.qsize() >= 59, 5.0)
    finally:
        gate.set()
        frames.close()
        events.close()
        recorder.close()
    kept = [m for m in open_recording(path).messages() if m.topic == events_key]
    assert [m.data["k"] for m in kept] == list(range(30))
    assert recorder.stats()["dropped"] == {frames_key: recorder.dropped[frames_key]} and recorder.dropped[frames_key] > 0


def test_a_batch_is_recorded_as_its_samples_each_stamped_as_if_alone(sessions, tmp_path: Path) -> None:
    a, b, _ = sessions
    recorder, pub = recording(a, b, keys.key("wfs", "frame", root=unique_root()), tmp_path / "batch.mcap")
    try:
        for first in (0, 10):
            pub.put_encoded(*wire.encode_batch([wire.encode(np.full((3, 3), f, np.uint16), f, 0, 0, 1000 * f)
                                                for f in range(first, first + 10)]))
        assert wait_until(lambda: recorder.received == 20, 5.0)
    finally:
        pub.close()
        recorder.close()
    messages = list(open_recording(tmp_path / "batch.mcap").messages())
    assert [m.frame for m in messages] == list(range(20))
    assert all(np.array_equal(m.data, np.full((3, 3), m.frame, np.uint16)) for m in messages)
    gaps = np.diff([m.log_time_ns for m in messages[:10]])
    assert np.all(gaps == 1000)  # spread as they were published, ending at the batch's receive time
    assert recorder.stats()["written"] == 20
