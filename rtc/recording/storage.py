"""Recordings: one writer and one reader, so that no other code touches MCAP.

Storage layout (MCAP, JSON message encoding, one topic per key expression):

* 2-D float32 / uint16 / uint8 arrays -> ``foxglove.RawImage`` (``32FC1``,
  ``mono16``, ``mono8``), which Foxglove and Lichtblick display; the extra
  ``ghost`` object holds dtype, shape, frame counter and every stamp;
* any other array -> ``ghost.Array`` (dtype, shape, frame, stamps, base64
  little-endian C-order bytes); lossless for every wire dtype;
* JSON objects -> ``ghost.Json`` (the object itself, schema ``"type": "object"``);
  any other JSON value -> ``ghost.JsonValue``.

Every recording carries a ``software`` metadata record: package version,
git commit and whether the checkout had uncommitted changes (:func:`software`).

``log_time`` is the receive time (and MCAP's ``publish_time`` the same,
as the Foxglove SDK writes it; up to 2026-12-17 it was the source's
``t_publish_ns`` and ``sequence`` the frame counter): the source's stamps
are in each message, where the reader takes them from, for old files too.
Configuration and calibration products go in metadata and attachments. The
reader streams the file record by record and stops cleanly at the first
incomplete record, so a file whose writer was killed reads back up to its
last flushed chunk.
"""

from __future__ import annotations

import base64
import binascii
import importlib.util
import json
import logging
import struct
import subprocess
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Any, Literal

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from rtc.transport import wire

log = logging.getLogger(__name__)

TopicKind = Literal["image", "array", "json", "value"]
IMAGE_ENCODINGS = {np.dtype("<f4"): "32FC1", np.dtype("<u2"): "mono16", np.dtype("u1"): "mono8"}
_ENCODING_DTYPES = {"32FC1": "<f4", "mono16": "<u2", "16UC1": "<u2", "mono8": "u1", "8UC1": "u1"}
_STAMPS = {"frame": {"type": "integer"}, "t_exposure_ns": {"type": "integer"},
           "t_readout_ns": {"type": "integer"}, "t_publish_ns": {"type": "integer"},
           "t_aux_ns": {"type": "integer"}, "dtype": {"type": "string"},
           "shape": {"type": "array", "items": {"type": "integer"}}}
_B64 = {"type": "string", "contentEncoding": "base64"}
_INT = {"type": "integer", "minimum": 0}
SCHEMAS: dict[TopicKind, tuple[str, dict[str, Any]]] = {
    "image": ("foxglove.RawImage", {
        "title": "foxglove.RawImage", "type": "object", "properties": {
            "timestamp": {"type": "object", "properties": {"sec": _INT, "nsec": _INT}},
            "frame_id": {"type": "string"}, "width": _INT, "height": _INT,
            "encoding": {"type": "string"}, "step": _INT, "data": _B64,
            "ghost": {"type": "object", "properties": _STAMPS}}}),
    "array": ("ghost.Array", {"title": "ghost.Array", "type": "object",
                              "properties": {**_STAMPS, "data": _B64}}),
    # JSON objects (events, telemetry, latency, ticks): Foxglove reads a schema only of "type": "object"
    "json": ("ghost.Json", {"title": "ghost.Json", "type": "object"}),
    "value": ("ghost.JsonValue", {"title": "ghost.JsonValue"}),  # any other JSON value
}
_JSON_KINDS = ("json", "value")
_KIND_OF_SCHEMA = {name: kind for kind, (name, _) in SCHEMAS.items()}
_DATA_PREFIX = b'{"data":"'


def _truncation_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError]
    if importlib.util.find_spec("zstandard"):
        import zstandard
        errors.append(zstandard.ZstdError)
    if importlib.util.find_spec("lz4"):
        errors.append(RuntimeError)  # lz4.frame reports corrupt frames as RuntimeError
    return tuple(errors)


_TRUNCATION_ERRORS = _truncation_errors()


@cache
def software() -> dict[str, str]:
    """The software that writes a recording: the package's version and, from a git checkout, its commit.

    ``commit`` and ``dirty`` (uncommitted changes to tracked files) are ``"unknown"`` outside a
    checkout or without git.
    """
    try:
        version = package_metadata.version("ghost-bench")
    except package_metadata.PackageNotFoundError:
        version = "unknown"
    root = Path(__file__).resolve().parents[2]
    commit = dirty = "unknown"
    try:
        git = ["git", "-C", str(root)]
        commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                                check=True).stdout.strip()
        status = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                text=True, timeout=10, check=True).stdout
        dirty = "true" if status.strip() else "false"
    except (OSError, subprocess.SubprocessError):
        pass
    return {"package": "ghost-bench", "version": version, "commit": commit, "dirty": dirty}


def _stamps(sample: wire.Sample) -> dict[str, Any]:
    return {"frame": sample.frame, "t_exposure_ns": sample.t_exposure_ns,
            "t_readout_ns": sample.t_readout_ns, "t_publish_ns": sample.t_publish_ns,
            "t_aux_ns": sample.t_aux_ns, "dtype": sample.dtype.name, "shape": list(sample.shape)}


def kind_of(value: Any) -> TopicKind:
    """Storage kind of a value: ``image`` for displayable 2-D arrays, else array, json (an object) or value."""
    if isinstance(value, wire.Sample):
        return "image" if value.array.ndim == 2 and value.dtype in IMAGE_ENCODINGS else "array"
    return "json" if isinstance(value, dict) else "value"


def _array_template(topic: str, sample: wire.Sample, kind: TopicKind) -> tuple[np.dtype, bytes, bool]:
    """The JSON after the base64 data of one topic's arrays, with ``%d`` where the stamps go.

    Built once per topic, dtype and shape with ``json.dumps`` (the same bytes as dumping the
    whole object), so writing a message is one ``%`` format and no JSON encoding.
    """
    marks = [f"@@{i}@@" for i in range(7)]
    stamps = {**_stamps(sample), "frame": marks[2], "t_exposure_ns": marks[3], "t_readout_ns": marks[4],
              "t_publish_ns": marks[5], "t_aux_ns": marks[6]}
    if kind == "array":
        fields: dict[str, Any] = stamps
    else:
        height, width = sample.shape
        fields = {"timestamp": {"sec": marks[0], "nsec": marks[1]},
                  "frame_id": topic, "width": width, "height": height,
                  "encoding": IMAGE_ENCODINGS[sample.dtype],
                  "step": width * sample.dtype.itemsize, "ghost": stamps}
    text = json.dumps(fields).replace("%", "%%")
    for mark in marks:
        text = text.replace(f'"{mark}"', "%d")
    return wire.wire_dtype(sample.dtype), b'",' + text[1:].encode(), kind == "image"


class RecordingWriter:
    """Write a recording (rosbag2-like: ``open``, ``create_topic``, ``write``, ``close``).

    The MCAP writer is the Foxglove SDK's (Rust: chunking, compression and
    indexes off the Python path); this class only encodes the messages.

    Parameters
    ----------
    path : str or Path
        Output file (``.mcap``), replaced if it exists.
    chunk_size : int, optional
        Uncompressed chunk size in bytes; a chunk is the unit that survives a crash.
    compression : {"auto", "zstd", "lz4", "none"}, optional
        Chunk compression; ``auto`` is lz4, the cheaper one, because every
        recording is written live (docs/performance.md, "The recorder's cost
        per sample").
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 512 * 1024,
                 compression: str = "auto") -> None:
        self.path = Path(path)
        self.chunk_size = chunk_size
        kinds = {"auto": "lz4", "zstd": "zstd", "lz4": "lz4", "none": "none"}
        if compression.lower() not in kinds:
            raise ValueError(f"compression {compression!r}: expected one of {sorted(kinds)}")
        self.compression = kinds[compression.lower()]
        self._context: foxglove.Context | None = None
        self._mcap: foxglove.mcap.MCAPWriter | None = None
        self._channels: dict[tuple[str, TopicKind], foxglove.Channel] = {}
        self._templates: dict[tuple[str, TopicKind, np.dtype, tuple[int, ...]], tuple[np.dtype, bytes, bool]] = {}

    def open(self) -> None:
        """Create the file and write the MCAP header."""
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[self.compression]
        # compression_threads=0: compress on the writing thread (the recorder's, at its priority)
        options = MCAPWriteOptions(compression=compression, chunk_size=self.chunk_size, profile="",
                                   compression_threads=0)
        self._context = foxglove.Context()
        self._mcap = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._context,
                                        writer_options=options)
        self._mcap.write_metadata("software", software())
        log.info("recording to %s (%s, chunks of %d B)", self.path, self.compression, self.chunk_size)

    def _writer(self) -> foxglove.mcap.MCAPWriter:
        if self._mcap is None:
            raise RuntimeError(f"recording {self.path} is not open")
        return self._mcap

    def create_topic(self, name: str, kind: TopicKind) -> foxglove.Channel:
        """Register topic ``name`` for values of ``kind``; return its channel."""
        channel = self._channels.get((name, kind))
        if channel is None:
            self._writer()
            schema_name, schema = SCHEMAS[kind]
            channel = foxglove.Channel(
                name, schema=foxglove.Schema(name=schema_name, encoding="jsonschema",
                                             data=json.dumps(schema).encode()),
                message_encoding="json", context=self._context, metadata={"ghost.kind": kind})
            self._channels[(name, kind)] = channel
        return channel

    def write(self, topic: str, value: wire.Sample | Any, log_time_ns: int) -> None:
        """Write one array sample or JSON value, received at ``log_time_ns``.

        MCAP's ``publish_time`` is the log time; the source's own stamps are
        in the message (an array's ``t_publish_ns``, or a JSON object's).
        """
        kind = kind_of(value)
        data = wire.encode_json(value) if kind in _JSON_KINDS else self._encode_array(topic, value, kind)
        self.create_topic(topic, kind).log(data, log_time=log_time_ns)

    def _encode_array(self, topic: str, sample: wire.Sample, kind: TopicKind) -> bytes:
        key = (topic, kind, sample.array.dtype, sample.array.shape)
        template = self._templates.get(key)
        if template is None:
            template = self._templates[key] = _array_template(topic, sample, kind)
        dtype, suffix, has_timestamp = template
        array = sample.array
        if array.dtype != dtype or not array.flags.c_contiguous:
            array = np.ascontiguousarray(array, dtype=dtype)
        # base64 needs no JSON escaping: splice it in rather than let json scan it
        b64 = binascii.b2a_base64(array.data, newline=False)
        stamps = (sample.frame, sample.t_exposure_ns, sample.t_readout_ns, sample.t_publish_ns, sample.t_aux_ns)
        if has_timestamp:
            stamp = max(sample.t_exposure_ns or sample.t_publish_ns, 0)
            stamps = (stamp // 10**9, stamp % 10**9, *stamps)
        return b"".join((_DATA_PREFIX, b64, suffix % stamps))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Store a named string-to-string map (bench configuration, versions)."""
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise TypeError(f"metadata {name!r} must map str to str")
        self._writer().write_metadata(name, dict(data))
        self.flush()

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0) -> None:
        """Store a named file (e.g. a calibration product as FITS bytes)."""
        self._writer().attach(log_time=log_time_ns, create_time=log_time_ns, name=name,
                              media_type=media_type, data=bytes(data))
        self.flush()

    def flush(self) -> None:
        """End the current chunk and push everything to the OS (crash-safe point)."""
        self._writer().flush()

    def close(self) -> None:
        """Write the summary and close the file."""
        if self._mcap is None:
            return
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        self._mcap.close()
        self._mcap, self._context = None, None
        log.info("recording %s closed", self.path)


@dataclass(frozen=True)
class TopicInfo:
    """Summary of one topic: message count, first/last receive time, mean rate."""

    name: str
    count: int
    first_ns: int
    last_ns: int
    rate_hz: float
    schema: str


@dataclass(frozen=True, eq=False)
class Message:
    """One recorded message, decoded.

    ``data`` is a numpy array (image and array topics) or the JSON value;
    the stamps are ``None`` for JSON messages. ``publish_time_ns`` is the
    source's publish stamp (an array's ``t_publish_ns``, a JSON object's
    ``t_publish_ns`` field), else MCAP's ``publish_time``.
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    schema: str
    data: Any
    frame: int | None = None
    t_exposure_ns: int | None = None
    t_readout_ns: int | None = None
    t_publish_ns: int | None = None
    t_aux_ns: int | None = None

    @property
    def array(self) -> np.ndarray | None:
        """The array, or ``None`` for a JSON message."""
        return self.data if isinstance(self.data, np.ndarray) else None


def _loads_with_data(data: bytes) -> dict[str, Any]:
    """``json.loads`` with a fast path for our own layout (base64 ``data`` first)."""
    end = data.find(b'"', len(_DATA_PREFIX)) if data.startswith(_DATA_PREFIX) else -1
    if end < 0 or data[end + 1:end + 2] != b",":
        return json.loads(data)
    obj = json.loads(b"{" + data[end + 2:])
    obj["data"] = data[len(_DATA_PREFIX):end]
    return obj


def _decode_array(obj: dict[str, Any], kind: TopicKind) -> tuple[np.ndarray, dict[str, Any]]:
    raw = bytearray(base64.b64decode(obj["data"]))
    meta = obj.get("ghost", {}) if kind == "image" else obj
    if "dtype" in meta:
        dtype, shape = wire.wire_dtype(meta["dtype"]), tuple(meta["shape"])
        return np.frombuffer(raw, dtype=dtype).reshape(shape), meta
    dtype = np.dtype(_ENCODING_DTYPES[obj["encoding"]])  # a RawImage from another writer
    height, width, step = obj["height"], obj["width"], obj["step"]
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, step)[:, : width * dtype.itemsize]
    return np.ascontiguousarray(rows).view(dtype).reshape(height, width), meta


class Recording:
    """Read access to one recording; see :func:`open_recording`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truncated = False
        self._index: tuple[dict[str, TopicInfo], dict[str, dict[str, str]], dict[str, bytes]] | None = None

    def _records(self) -> Iterator[Any]:
        with open(self.path, "rb") as stream:
            records = StreamReader(stream, validate_crcs=True).records
            count = 0
            try:
                for record in records:
                    count += 1
                    yield record
            except _TRUNCATION_ERRORS as exc:
                self.truncated = True
                log.warning("%s is incomplete after %d records (%s); reading what was flushed",
                            self.path, count, exc or type(exc).__name__)

    def _scan(self) -> tuple[dict[str, TopicInfo], dict[str, dict[str, str]], dict[str, bytes]]:
        if self._index is None:
            stats: dict[str, list[Any]] = {}
            channels: dict[int, str] = {}
            schemas: dict[int, str] = {}
            metadata: dict[str, dict[str, str]] = {}
            attachments: dict[str, bytes] = {}
            for rec in self._records():
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                    entry = stats.setdefault(rec.topic, [0, None, None, set()])
                    entry[3].add(schemas.get(rec.schema_id, ""))
                elif isinstance(rec, McapMessage) and rec.channel_id in channels:
                    entry = stats[channels[rec.channel_id]]
                    entry[0] += 1
                    entry[1] = rec.log_time if entry[1] is None else min(entry[1], rec.log_time)
                    entry[2] = rec.log_time if entry[2] is None else max(entry[2], rec.log_time)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    attachments[rec.name] = bytes(rec.data)
            topics = {}
            for name, (count, first, last, names) in sorted(stats.items()):
                span_s = ((last or 0) - (first or 0)) / 1e9
                rate = (count - 1) / span_s if count > 1 and span_s > 0 else 0.0
                topics[name] = TopicInfo(name, count, first or 0, last or 0, rate, ",".join(sorted(names)))
            self._index = (topics, metadata, attachments)
        return self._index

    def topics(self) -> list[TopicInfo]:
        """Every topic with its message count, time span and mean rate (receive clock)."""
        return list(self._scan()[0].values())

    def metadata(self) -> dict[str, dict[str, str]]:
        """Named metadata maps stored in the recording."""
        return dict(self._scan()[1])

    def attachments(self) -> dict[str, bytes]:
        """Named attachments (configuration files, calibration products)."""
        return dict(self._scan()[2])

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[Message]:
        """Yield messages in file (receive) order, optionally only from ``topics``."""
        wanted = None if topics is None else set(topics)
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        for rec in self._records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            elif isinstance(rec, McapMessage) and rec.channel_id in channels:
                topic, schema = channels[rec.channel_id]
                if wanted is None or topic in wanted:
                    yield self._decode(topic, schema, rec)

    @staticmethod
    def _decode(topic: str, schema: str, rec: McapMessage) -> Message:
        kind = _KIND_OF_SCHEMA.get(schema, "json")
        obj = json.loads(rec.data) if kind in _JSON_KINDS else _loads_with_data(rec.data)
        if kind in _JSON_KINDS:
            stamp = obj.get("t_publish_ns") if isinstance(obj, dict) else None
            publish = stamp if isinstance(stamp, int) else rec.publish_time
            return Message(topic, rec.log_time, publish, schema, obj)
        array, meta = _decode_array(obj, kind)
        stamps = {k: meta.get(k) for k in ("frame", "t_exposure_ns", "t_readout_ns",
                                            "t_publish_ns", "t_aux_ns")}
        publish = stamps["t_publish_ns"] if isinstance(stamps["t_publish_ns"], int) else rec.publish_time
        return Message(topic, rec.log_time, publish, schema, array, **stamps)


def open_recording(path: str | Path) -> Recording:
    """Open a recording for reading (a truncated file reads up to its last chunk).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {path}")
    return Recording(path)
