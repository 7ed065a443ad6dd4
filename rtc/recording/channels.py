"""The bench's streams as Foxglove channels: one per topic and schema, each message encoded once.

Shared by the MCAP recording (:class:`rtc.recording.storage.RecordingWriter`)
and the live WebSocket server (:class:`rtc.recording.live.LiveServer`), so a
recording and a live view have the same channels, schemas and bytes. The
subclass attaches the sink (a file, a server) to :attr:`Channels.context`.
"""

from __future__ import annotations

import json
from typing import Any, Literal

import foxglove
import numpy as np

from rtc.recording import schemas
from rtc.recording.batches import LAYOUT, BatchWriter
from rtc.transport import wire

TopicKind = Literal["array", "table", "json", "value"]
_VALUE_SCHEMA = {"title": "ghost.JsonValue"}  # any JSON value that is not an object


def kind_of(value: Any) -> TopicKind:
    """Storage kind of a value: an array sample, a table of integers, a JSON object or another JSON value."""
    if isinstance(value, wire.Sample):
        return "array"
    if schemas.table_of(value):
        return "table"
    return "json" if isinstance(value, dict) else "value"


class Channels:
    """Channels of one sink (``context``), created at each topic's first value; not thread-safe."""

    def __init__(self) -> None:
        self.context = foxglove.Context()
        self._channels: dict[tuple[str, str], foxglove.Channel] = {}
        self._arrays: dict[tuple[str, np.dtype, tuple[int, ...]], tuple[schemas.ArrayEncoder, foxglove.Channel]] = {}
        self._batches: dict[tuple[str, bytes], BatchWriter] = {}  # by topic and header layout

    def _check_open(self) -> None:
        """Raise if the sink is not open (subclasses)."""

    def create_topic(self, name: str, value: wire.Sample | Any) -> foxglove.Channel:
        """The channel of topic ``name`` for values like ``value`` (created, with its schema, at the first)."""
        if isinstance(value, wire.Sample):
            return self._array_topic(name, value)[1]
        kind = kind_of(value)
        schema_name = {"table": "ghost.Table", "json": "ghost.Json", "value": "ghost.JsonValue"}[kind]
        channel = self._channels.get((name, schema_name))
        if channel is None:
            if kind == "table":
                channel = self._channel(name, schema_name, "protobuf", schemas.file_descriptor_set(schema_name),
                                        {"ghost.kind": kind})
            else:
                schema = schemas.json_schema(value) if kind == "json" else _VALUE_SCHEMA
                channel = self._channel(name, schema_name, "json", json.dumps(schema).encode(), {"ghost.kind": kind})
        return channel

    def _channel(self, name: str, schema_name: str, encoding: str, schema: bytes,
                 metadata: dict[str, str]) -> foxglove.Channel:
        self._check_open()
        channel = foxglove.Channel(
            name, schema=foxglove.Schema(name=schema_name, encoding="protobuf" if encoding == "protobuf"
                                         else "jsonschema", data=schema),
            message_encoding=encoding, context=self.context, metadata=metadata)
        self._channels[(name, schema_name)] = channel
        return channel

    def _array_topic(self, topic: str, sample: wire.Sample) -> tuple[schemas.ArrayEncoder, foxglove.Channel]:
        key = (topic, sample.array.dtype, sample.array.shape)
        entry = self._arrays.get(key)
        if entry is None:
            encoder = schemas.ArrayEncoder(topic, sample)
            channel = self._channels.get((topic, encoder.schema)) or self._channel(
                topic, encoder.schema, "protobuf", schemas.file_descriptor_set(encoder.schema), encoder.metadata())
            entry = self._arrays[key] = (encoder, channel)
            if encoder.batch is not None:
                self._batches[(topic, encoder.batch.layout)] = BatchWriter(encoder, channel)
        return entry

    def write_batch(self, topic: str, payload: bytes, attachment: bytes, t_recv_ns: int) -> int:
        """Write the array samples of one bus message (one or a batch) in compiled code, where the topic
        already has a channel for their dtype and shape; how many (0: none, for :meth:`write` to do)."""
        writer = self._batches.get((topic, attachment[LAYOUT]))
        return 0 if writer is None else writer.write(payload, attachment, t_recv_ns)

    def write(self, topic: str, value: wire.Sample | Any, log_time_ns: int) -> None:
        """Write one array sample or JSON value, received at ``log_time_ns``.

        MCAP's ``publish_time`` is the log time; the source's own stamps are
        in the message (an array's ``t_publish_ns``, or a JSON object's).
        """
        if isinstance(value, wire.Sample):
            encoder, channel = self._array_topic(topic, value)
            channel.log(encoder.encode(value), log_time=log_time_ns)
            return
        data = schemas.encode_table(value) if kind_of(value) == "table" else wire.encode_json(value)
        self.create_topic(topic, value).log(data, log_time=log_time_ns)

    def close_channels(self) -> None:
        """Close every channel (its sinks see it removed)."""
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        self._arrays.clear()
        self._batches.clear()
