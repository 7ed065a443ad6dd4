"""Protobuf schemas of a recording, and the per-topic encoders that write them.

Every array topic is recorded in protobuf, the encoding Foxglove and
Lichtblick decode natively (with 64-bit integers exact, which JSON in a
browser is not):

* 2-D ``uint16`` / ``uint8`` arrays (the WFS frame) -> ``foxglove.RawImage``
  (``mono16`` / ``mono8``), drawn by the Image panel;
* 2-D ``float32`` arrays (SLM phase, DM map, science image) -> ``foxglove.Grid``
  with one ``FLOAT32`` field named after the quantity (``opd_nm``, ``command``,
  ``contrast``), which the 3D panel colours with a colour map and a range; the
  science image has a second field, ``log10_contrast``;
* any other array (residual, DM command, ...) -> ``ghost.Array``, whose values
  are a packed numeric field that Foxglove plots (``values_f32[12]``);
* a table of integers (the RTC's latency stamps) -> ``ghost.Table``.

``foxglove.RawImage`` and ``foxglove.Grid`` are Foxglove's own descriptors, as
the Foxglove SDK ships them, with one field added: ``ghost`` (number 1000), a
``ghost.FrameInfo`` holding the frame counter, every stamp, dtype and shape.
A reader with the stock descriptor skips it as an unknown field.

Each message is assembled from pieces the protobuf library serialised: the
parts that never change for a topic (frame id, sizes, the data field's tag and
length) once, the stamps per message; the array's bytes go in as they are.
Concatenated serialisations of one message type are that message (protobuf's
merge rule), so the result is exactly what the library would have written.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import foxglove.messages as fm
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message

from rtc.transport import keys, wire

GHOST_FIELD = 1000  # number of the ``ghost`` field added to Foxglove's RawImage and Grid
LOG10_FLOOR = 1e-10  # log10_contrast of a science pixel at or below this contrast
_F = descriptor_pb2.FieldDescriptorProto

# ghost.Array: which packed field holds which wire dtype (the rest go as raw bytes in ``data``)
ARRAY_FIELDS = {np.dtype("<f4"): "values_f32", np.dtype("<f8"): "values_f64",
                np.dtype("<i4"): "values_i32", np.dtype("<u4"): "values_u32"}
IMAGE_ENCODINGS = {np.dtype("<u2"): "mono16", np.dtype("u1"): "mono8"}
ENCODING_DTYPES = {"mono16": "<u2", "16UC1": "<u2", "mono8": "u1", "8UC1": "u1", "32FC1": "<f4"}
GRID_DTYPES = {7: np.dtype("<f4"), 8: np.dtype("<f8"), 1: np.dtype("u1"), 3: np.dtype("<u2"),
               5: np.dtype("<u4"), 6: np.dtype("<i4")}  # PackedElementField.NumericType -> dtype


def _ghost_file() -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FileDescriptorProto(name="ghost/recording.proto", package="ghost", syntax="proto3")
    info = f.message_type.add(name="FrameInfo")
    for number, (name, kind) in enumerate([("frame", _F.TYPE_UINT64), ("t_exposure_ns", _F.TYPE_INT64),
                                           ("t_readout_ns", _F.TYPE_INT64), ("t_publish_ns", _F.TYPE_INT64),
                                           ("t_aux_ns", _F.TYPE_INT64), ("dtype", _F.TYPE_STRING)], 1):
        info.field.add(name=name, number=number, type=kind, label=_F.LABEL_OPTIONAL)
    info.field.add(name="shape", number=7, type=_F.TYPE_UINT32, label=_F.LABEL_REPEATED)
    array = f.message_type.add(name="Array")
    array.field.add(name="ghost", number=1, type=_F.TYPE_MESSAGE, type_name=".ghost.FrameInfo",
                    label=_F.LABEL_OPTIONAL)
    for number, (name, kind) in enumerate([("values_f32", _F.TYPE_FLOAT), ("values_f64", _F.TYPE_DOUBLE),
                                           ("values_i32", _F.TYPE_SFIXED32), ("values_u32", _F.TYPE_FIXED32)], 2):
        array.field.add(name=name, number=number, type=kind, label=_F.LABEL_REPEATED)
    array.field.add(name="data", number=6, type=_F.TYPE_BYTES, label=_F.LABEL_OPTIONAL)
    table = f.message_type.add(name="Table")
    table.field.add(name="columns", number=1, type=_F.TYPE_STRING, label=_F.LABEL_REPEATED)
    table.field.add(name="values", number=2, type=_F.TYPE_SFIXED64, label=_F.LABEL_REPEATED)  # row-major
    table.field.add(name="t_publish_ns", number=3, type=_F.TYPE_INT64, label=_F.LABEL_OPTIONAL)
    return f


@cache
def file_descriptor_set(name: str) -> bytes:
    """The serialised ``FileDescriptorSet`` of schema ``name`` (what goes into the MCAP Schema record)."""
    ghost = _ghost_file()
    if name.startswith("ghost."):
        return descriptor_pb2.FileDescriptorSet(file=[ghost]).SerializeToString()
    stock = descriptor_pb2.FileDescriptorSet.FromString(getattr(fm, name.removeprefix("foxglove.")).get_schema().data)
    files = [ghost]
    for f in stock.file:
        if f.name == f"foxglove/{name.removeprefix('foxglove.')}.proto":
            f.dependency.append(ghost.name)
            f.message_type[0].field.add(name="ghost", number=GHOST_FIELD, type=_F.TYPE_MESSAGE,
                                        type_name=".ghost.FrameInfo", label=_F.LABEL_OPTIONAL, json_name="ghost")
        files.append(f)
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString()


@cache
def message_class(name: str, schema_data: bytes) -> type[Message]:
    """The message class of ``name`` built from a ``FileDescriptorSet`` (a recording's own schema)."""
    pool = descriptor_pool.DescriptorPool()
    pending = list(descriptor_pb2.FileDescriptorSet.FromString(schema_data).file)
    while pending:  # add each file after its dependencies, whatever the order in the set
        added = [f for f in pending if all(_has_file(pool, d) for d in f.dependency)]
        if not added:
            raise ValueError(f"schema {name}: unresolved imports {sorted({d for f in pending for d in f.dependency})}")
        for f in added:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _has_file(pool: descriptor_pool.DescriptorPool, name: str) -> bool:
    try:
        pool.FindFileByName(name)
    except KeyError:
        return False
    return True


def ours(name: str) -> type[Message]:
    """Message class of one of the schemas this module writes."""
    return message_class(name, file_descriptor_set(name))


@dataclass(frozen=True)
class Stream:
    """What a stream's values are: quantity (the Grid field's name) and units, for channel metadata."""

    quantity: str
    units: str
    log10: bool = False  # a Grid with a log10 field beside the value


_COMMAND = "normalised DM command (0..1 = 0..200 V)"
STREAMS = {"slm/phase": Stream("opd_nm", "nm (optical path difference)"),
           "wfs/frame": Stream("intensity", "ADU"),
           "dm/command": Stream("command", _COMMAND),
           "dm/state": Stream("command", _COMMAND),
           "sci/frame": Stream("contrast", "contrast (fraction of the unocculted peak)", log10=True),
           "rtc/residual": Stream("residual", _COMMAND)}


def stream_of(topic: str) -> Stream:
    """The stream description of ``topic`` (``<root>/<node>/<name>``), or a generic one."""
    parts = topic.split("/")
    return STREAMS.get("/".join(parts[-2:]), Stream("value", "")) if len(parts) >= 3 else Stream("value", "")


def schema_for(sample: wire.Sample) -> str:
    """Schema name an array sample is recorded with."""
    if sample.array.ndim == 2 and sample.dtype in IMAGE_ENCODINGS:
        return "foxglove.RawImage"
    if sample.array.ndim == 2 and sample.dtype == np.dtype("<f4"):
        return "foxglove.Grid"
    return "ghost.Array"


def _tag_and_length(cls: type[Message], field: str, n_bytes: int, fill: Any) -> bytes:
    """The serialised tag and length of a length-delimited ``field`` holding ``n_bytes`` of payload."""
    message = cls()
    if isinstance(fill, bytes):
        setattr(message, field, fill)
    else:
        getattr(message, field).extend(fill)
    raw = message.SerializeToString()
    return raw[: len(raw) - n_bytes]


@dataclass(frozen=True)
class BatchParts:
    """The parts of an :class:`ArrayEncoder`'s messages that do not change from sample to sample."""

    layout: bytes  # the first 24 bytes of every sample's wire header (magic, version, dtype, shape)
    nbytes: int  # the array's bytes
    timestamp: bool  # whether the message has a timestamp (field 1) before ``ghost``
    ghost_tag: bytes  # the ``ghost`` field's tag
    info_tail: bytes  # ``ghost.FrameInfo``'s dtype and shape, serialised
    body: bytes  # the constant fields, then the data field's tag and length


class ArrayEncoder:
    """Encode one topic's samples of one dtype and shape (see the module docstring)."""

    def __init__(self, topic: str, sample: wire.Sample) -> None:
        self.schema = schema_for(sample)
        self.dtype = wire.wire_dtype(sample.dtype)
        self.shape = sample.array.shape
        self.stream = stream_of(topic)
        cls = self._cls = ours(self.schema)
        self._timestamp = self.schema != "ghost.Array"
        n = sample.array.size
        if self.schema == "foxglove.RawImage":
            height, width = self.shape
            constant = cls(frame_id=topic, width=width, height=height, encoding=IMAGE_ENCODINGS[sample.dtype],
                           step=width * self.dtype.itemsize)
            self.nbytes = n * self.dtype.itemsize
            prefix = _tag_and_length(cls, "data", self.nbytes, bytes(self.nbytes))
        elif self.schema == "foxglove.Grid":
            height, width = self.shape
            grid_fields = [self.stream.quantity] + ([f"log10_{self.stream.quantity}"] if self.stream.log10 else [])
            stride = 4 * len(grid_fields)
            constant = cls(frame_id=topic, column_count=width, row_stride=width * stride, cell_stride=stride)
            constant.pose.orientation.w = 1.0
            constant.cell_size.x = constant.cell_size.y = 1.0 / max(width, height)  # the grid spans one unit
            for k, name in enumerate(grid_fields):
                constant.fields.add(name=name, offset=4 * k, type=7)  # FLOAT32
            self.nbytes = n * stride
            prefix = _tag_and_length(cls, "data", self.nbytes, bytes(self.nbytes))
        else:
            constant = cls()
            field = ARRAY_FIELDS.get(self.dtype)
            self.nbytes = n * self.dtype.itemsize
            prefix = (_tag_and_length(cls, field, self.nbytes, np.zeros(n, self.dtype).tolist()) if field
                      else _tag_and_length(cls, "data", self.nbytes, bytes(self.nbytes)))
        self._constant = constant.SerializeToString()
        self._prefix = prefix if self.nbytes else b""
        self._log10 = self.schema == "foxglove.Grid" and self.stream.log10
        # the stamps go into one message reused for every sample (an encoder serves one writer thread)
        self._stamps = cls()
        self._stamps.ghost.dtype = self.dtype.name
        self._stamps.ghost.shape.extend(self.shape)
        self.batch = None if self._log10 else self._batch_parts(cls)

    def _batch_parts(self, cls: type[Message]) -> BatchParts:
        """What :func:`rtc.recording.batches.encode_batch` needs to write this encoder's messages."""
        tagged = cls()
        tagged.ghost.SetInParent()
        _payload, header = wire.encode(np.zeros(self.shape, self.dtype), 0, 0, 0, 0)
        return BatchParts(layout=header[:24], nbytes=self.nbytes, timestamp=self._timestamp,
                          ghost_tag=tagged.SerializeToString()[:-1],  # the tag, without the empty field's length
                          info_tail=self._stamps.ghost.SerializeToString(), body=self._constant + self._prefix)

    def metadata(self) -> dict[str, str]:
        """Channel metadata: kind, dtype, shape, quantity and units (of the channel's first sample)."""
        return {"ghost.kind": "array", "ghost.dtype": self.dtype.name,
                "ghost.shape": "x".join(map(str, self.shape)) or "scalar",
                "ghost.quantity": self.stream.quantity, "ghost.units": self.stream.units}

    def encode(self, sample: wire.Sample) -> bytes:
        """One message: the sample's stamps, the topic's constant fields and the array's bytes."""
        array = sample.array
        if array.dtype != self.dtype or not array.flags.c_contiguous:
            array = np.ascontiguousarray(array, dtype=self.dtype)
        stamps = self._stamps
        info = stamps.ghost
        info.frame, info.t_exposure_ns, info.t_readout_ns = sample.frame, sample.t_exposure_ns, sample.t_readout_ns
        info.t_publish_ns, info.t_aux_ns = sample.t_publish_ns, sample.t_aux_ns
        if self._timestamp:
            stamps.timestamp.seconds, stamps.timestamp.nanos = divmod(max(sample.t_exposure_ns or sample.t_publish_ns, 0),
                                                                      10**9)
        if self._log10:
            cells = np.empty(array.shape + (2,), np.float32)
            cells[..., 0] = array
            np.log10(np.maximum(array, LOG10_FLOOR), out=cells[..., 1])
            data: Any = cells.data
        else:
            data = array.data
        return b"".join((stamps.SerializeToString(), self._constant, self._prefix, data))


def table_of(value: Any) -> bool:
    """Whether a JSON value is a table of integers: ``{"columns": [str], "rows": [[int]], "t_publish_ns"?}``."""
    if not (isinstance(value, dict) and set(value) - {"t_publish_ns"} == {"columns", "rows"}):
        return False
    columns, rows, stamp = value["columns"], value["rows"], value.get("t_publish_ns", 1)
    return (isinstance(columns, list) and columns and all(isinstance(c, str) for c in columns)
            and isinstance(rows, list) and isinstance(stamp, int) and not isinstance(stamp, bool) and 0 < stamp < 2**63
            and all(isinstance(r, list) and len(r) == len(columns)
                    and all(isinstance(x, int) and not isinstance(x, bool) and -2**63 <= x < 2**63 for x in r)
                    for r in rows))


def encode_table(value: dict[str, Any]) -> bytes:
    """A ``ghost.Table`` message of a table (see :func:`table_of`)."""
    cls = ours("ghost.Table")
    head = cls(columns=value["columns"], t_publish_ns=value.get("t_publish_ns", 0)).SerializeToString()
    values = np.asarray(value["rows"], dtype="<i8").reshape(-1)
    if not values.size:
        return head
    return b"".join((head, _tag_and_length(cls, "values", 8 * values.size, [0] * values.size), values.data))


def decode_table(message: Message) -> dict[str, Any]:
    """The JSON value a ``ghost.Table`` message was made from."""
    columns = list(message.columns)
    values = np.array(message.values, dtype=np.int64)
    table: dict[str, Any] = {"columns": columns,
                             "rows": values.reshape(-1, len(columns)).tolist() if columns else []}
    if message.t_publish_ns:
        table["t_publish_ns"] = message.t_publish_ns
    return table


def json_schema(value: dict[str, Any], title: str = "ghost.Json") -> dict[str, Any]:
    """A JSON schema for the object ``value`` and objects shaped like it, typed so Foxglove lists and plots them.

    It keeps to what Foxglove's and Lichtblick's JSON-schema parser accepts
    (``packages/mcap-support/src/parseJsonSchema.ts``): every object has
    ``properties``; a field is a boolean, string, number, object, or an array
    of one of those. Other fields (``null``, empty or mixed lists, lists of
    lists) are left out of the schema but stay in the messages. Integers are
    typed ``number``, which covers a field that is sometimes a float, and no
    field is required or closed, so later messages may differ.
    """
    def of(v: Any) -> dict[str, Any] | None:
        if isinstance(v, bool):
            return {"type": "boolean"}
        if isinstance(v, (int, float)):
            return {"type": "number"}
        if isinstance(v, str):
            return {"type": "string"}
        if isinstance(v, dict):
            fields = {str(k): of(x) for k, x in v.items()}
            return {"type": "object", "properties": {k: f for k, f in fields.items() if f is not None}}
        if isinstance(v, list) and v:
            items = [of(x) for x in v]
            if items[0] is not None and items[0]["type"] != "array" and all(i == items[0] for i in items):
                return {"type": "array", "items": items[0]}
        return None
    return {"title": title, **of(value)}
