"""Recordings: one writer and one reader, so that no other code touches MCAP.

Storage layout (MCAP, one topic per key expression; schemas in
:mod:`rtc.recording.schemas`):

* array samples -> protobuf: ``foxglove.RawImage`` (WFS frames),
  ``foxglove.Grid`` (SLM phase, DM map, science image, with units and, for
  the science image, log10 contrast) or ``ghost.Array`` (1-D and other
  arrays, as plottable packed numbers); each message holds the frame counter,
  every stamp, dtype and shape (the ``ghost`` field); lossless for every wire
  dtype;
* tables of integers (the RTC's latency stamps) -> protobuf ``ghost.Table``,
  so nanosecond stamps stay exact in a browser;
* JSON objects -> ``ghost.Json``, JSON encoding, with a JSON schema typed
  from the topic's first message; any other JSON value -> ``ghost.JsonValue``.

Channel metadata names each array topic's dtype, shape, quantity and units.
Every recording carries a ``software`` metadata record: package version,
git commit and whether the checkout had uncommitted changes (:func:`software`).

``log_time`` is the receive time (and MCAP's ``publish_time`` the same,
as the Foxglove SDK writes it): the source's stamps are in each message,
where the reader takes them from. Configuration and calibration products go
in metadata and attachments. The reader streams the file record by record
and stops cleanly at the first incomplete record, so a file whose writer was
killed reads back up to its last flushed chunk.

Older recordings still read: those of 2026-12-17 and before stored arrays as
JSON with base64 data (``foxglove.RawImage`` 32FC1 / mono16 and
``ghost.Array`` JSON schemas), the oldest with ``publish_time`` =
t_publish and ``sequence`` = the frame counter.
"""

from __future__ import annotations

import base64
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
from typing import Any

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from rtc.recording import schemas
from rtc.recording.channels import Channels, kind_of
from rtc.transport import wire

log = logging.getLogger(__name__)

JSON_SCHEMAS = ("ghost.Json", "ghost.JsonValue", "ghost.Table")  # topics whose values are JSON

# the layout of recordings up to 2026-12-17 (JSON, base64 data), which the reader still reads
_LEGACY_KINDS = {"foxglove.RawImage": "image", "ghost.Array": "array", "ghost.Json": "json",
                 "ghost.JsonValue": "value"}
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


class RecordingWriter(Channels):
    """Write a recording (rosbag2-like: ``open``, ``create_topic``, ``write``, ``close``).

    The MCAP writer is the Foxglove SDK's (Rust: chunking, compression and
    indexes off the Python path), the sink of this writer's channels
    (:class:`rtc.recording.channels.Channels`, which encode the messages).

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
        self._mcap: foxglove.mcap.MCAPWriter | None = None
        super().__init__()

    def open(self) -> None:
        """Create the file and write the MCAP header."""
        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[self.compression]
        # compression_threads=0: compress on the writing thread (the recorder's, at its priority)
        options = MCAPWriteOptions(compression=compression, chunk_size=self.chunk_size, profile="",
                                   compression_threads=0)
        self._mcap = foxglove.open_mcap(self.path, allow_overwrite=True, context=self.context,
                                        writer_options=options)
        self._mcap.write_metadata("software", software())
        log.info("recording to %s (%s, chunks of %d B)", self.path, self.compression, self.chunk_size)

    def _writer(self) -> foxglove.mcap.MCAPWriter:
        if self._mcap is None:
            raise RuntimeError(f"recording {self.path} is not open")
        return self._mcap

    def _check_open(self) -> None:
        self._writer()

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
        self.close_channels()
        self._mcap.close()
        self._mcap = None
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

    @property
    def is_json(self) -> bool:
        """Whether the topic's values are JSON (events, telemetry, latency tables), not arrays."""
        return any(name in JSON_SCHEMAS for name in self.schema.split(","))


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


def _decode_legacy_array(obj: dict[str, Any], kind: str) -> tuple[np.ndarray, dict[str, Any]]:
    raw = bytearray(base64.b64decode(obj["data"]))
    meta = obj.get("ghost", {}) if kind == "image" else obj
    if "dtype" in meta:
        dtype, shape = wire.wire_dtype(meta["dtype"]), tuple(meta["shape"])
        return np.frombuffer(raw, dtype=dtype).reshape(shape), meta
    dtype = np.dtype(schemas.ENCODING_DTYPES[obj["encoding"]])  # a RawImage from another writer
    height, width, step = obj["height"], obj["width"], obj["step"]
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, step)[:, : width * dtype.itemsize]
    return np.ascontiguousarray(rows).view(dtype).reshape(height, width), meta


_STAMP_NAMES = ("frame", "t_exposure_ns", "t_readout_ns", "t_publish_ns", "t_aux_ns")


def _decode_protobuf_array(schema: str, m: Any) -> tuple[np.ndarray, dict[str, Any]]:
    """The array and stamps of a RawImage, Grid or ghost.Array message (ours, or a RawImage/Grid of others)."""
    info = m.ghost if m.HasField("ghost") else None
    stamps: dict[str, Any] = {k: getattr(info, k) for k in _STAMP_NAMES} if info is not None else {}
    dtype = wire.wire_dtype(info.dtype) if info is not None and info.dtype else None
    shape = tuple(info.shape) if info is not None else None
    if schema == "ghost.Array":
        field = schemas.ARRAY_FIELDS.get(dtype)
        flat = np.array(getattr(m, field), dtype=dtype) if field else np.frombuffer(m.data, dtype=dtype).copy()
        return flat.reshape(shape), stamps
    if schema == "foxglove.RawImage":
        dtype = dtype or np.dtype(schemas.ENCODING_DTYPES[m.encoding])
        rows = np.frombuffer(m.data, dtype=np.uint8).reshape(m.height, m.step)[:, : m.width * dtype.itemsize]
        array = np.ascontiguousarray(rows).view(dtype).reshape(m.height, m.width)
    else:  # foxglove.Grid: the first field is the value
        field = m.fields[0]
        dtype = dtype or schemas.GRID_DTYPES[field.type]
        rows = len(m.data) // m.row_stride if m.row_stride else 0
        array = np.ndarray((rows, m.column_count), dtype=dtype, buffer=m.data, offset=field.offset,
                           strides=(m.row_stride, m.cell_stride)).copy()
    if not stamps:  # a message from another writer: its header stamp is the exposure
        stamps = {"t_exposure_ns": m.timestamp.seconds * 10**9 + m.timestamp.nanos}
    return (array.reshape(shape) if shape else array), stamps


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
            schema_names: dict[int, str] = {}
            metadata: dict[str, dict[str, str]] = {}
            attachments: dict[str, bytes] = {}
            for rec in self._records():
                if isinstance(rec, Schema):
                    schema_names[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                    entry = stats.setdefault(rec.topic, [0, None, None, set()])
                    entry[3].add(schema_names.get(rec.schema_id, ""))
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

    def indexed(self) -> tuple[list[TopicInfo], dict[str, dict[str, str]], list[str]] | None:
        """Topics, metadata and attachment names from the file's summary and indexes alone (no message read).

        Instant on any size; ``None`` for a file without a summary (its writer was killed: use
        :meth:`topics`). Counts are exact; a topic's first and last times are those of the first and
        last chunks holding it, so its rate is good to about a chunk's span.
        """
        from mcap.reader import make_reader

        with open(self.path, "rb") as stream:
            try:
                reader = make_reader(stream)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return None
                metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            except _TRUNCATION_ERRORS:
                return None
        spans: dict[int, tuple[int, int]] = {}
        for chunk in summary.chunk_indexes:
            for cid in chunk.message_index_offsets:
                lo, hi = spans.get(cid, (chunk.message_start_time, chunk.message_end_time))
                spans[cid] = (min(lo, chunk.message_start_time), max(hi, chunk.message_end_time))
        counts = summary.statistics.channel_message_counts
        merged: dict[str, list[Any]] = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas.get(channel.schema_id)
            entry = merged.setdefault(channel.topic, [0, None, None, set()])
            entry[0] += counts.get(cid, 0)
            if cid in spans:
                entry[1] = spans[cid][0] if entry[1] is None else min(entry[1], spans[cid][0])
                entry[2] = spans[cid][1] if entry[2] is None else max(entry[2], spans[cid][1])
            entry[3].add(schema.name if schema is not None else "")
        topics = []
        for name, (count, first, last, names) in sorted(merged.items()):
            span_s = ((last or 0) - (first or 0)) / 1e9
            rate = (count - 1) / span_s if count > 1 and span_s > 0 else 0.0
            topics.append(TopicInfo(name, count, first or 0, last or 0, rate, ",".join(sorted(names))))
        return topics, metadata, sorted(a.name for a in summary.attachment_indexes)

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
        schema_records: dict[int, Schema] = {}
        channels: dict[int, tuple[str, Schema | None, str]] = {}
        for rec in self._records():
            if isinstance(rec, Schema):
                schema_records[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schema_records.get(rec.schema_id), rec.message_encoding)
            elif isinstance(rec, McapMessage) and rec.channel_id in channels:
                topic, schema, encoding = channels[rec.channel_id]
                if wanted is None or topic in wanted:
                    yield self._decode(topic, schema, encoding, rec)

    @staticmethod
    def _decode(topic: str, schema: Schema | None, encoding: str, rec: McapMessage) -> Message:
        name = schema.name if schema is not None else ""
        if encoding == "protobuf" and schema is not None:
            m = schemas.message_class(name, schema.data).FromString(rec.data)
            if name == "ghost.Table":
                table = schemas.decode_table(m)
                return Message(topic, rec.log_time, table.get("t_publish_ns", rec.publish_time), name, table)
            array, stamps = _decode_protobuf_array(name, m)
        else:
            kind = _LEGACY_KINDS.get(name, "json")
            if kind in ("json", "value"):
                obj = json.loads(rec.data)
                stamp = obj.get("t_publish_ns") if isinstance(obj, dict) else None
                publish = stamp if isinstance(stamp, int) else rec.publish_time
                return Message(topic, rec.log_time, publish, name, obj)
            array, meta = _decode_legacy_array(_loads_with_data(rec.data), kind)
            stamps = {k: meta.get(k) for k in _STAMP_NAMES}
        publish = stamps.get("t_publish_ns")
        return Message(topic, rec.log_time, publish if isinstance(publish, int) else rec.publish_time, name, array,
                       **{k: stamps.get(k) for k in _STAMP_NAMES})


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
