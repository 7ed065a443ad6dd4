"""The bench live over the Foxglove WebSocket protocol, through the Foxglove SDK's server.

A :class:`LiveServer` is a recording's channels (:class:`rtc.recording.channels.Channels`)
with a WebSocket server for a sink instead of a file: the same topics,
schemas and bytes as ``ghost up --record`` writes, so Foxglove or
Lichtblick show a live bench and a recording with the same layout. It plugs
into :class:`rtc.recording.recorder.Recorder` as its writer: the recorder's
receive threads and bounded queue feed it, and a viewer that cannot keep up
loses the oldest messages of its own backlog in the SDK (never the loop's).

Control verbs are offered as Foxglove services (JSON request and response)
when the caller passes them: :class:`Service` names a verb and the function
that answers it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import foxglove
from foxglove.websocket import Capability, MessageSchema, ServiceSchema

from rtc.recording.channels import Channels

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Service:
    """A control verb offered to Foxglove clients: ``handler(request) -> reply``, both JSON objects."""

    name: str
    handler: Callable[[dict[str, Any]], Any]
    description: str = ""
    request_fields: dict[str, str] = field(default_factory=dict)  # field -> JSON-schema type, for the form


def _json_schema(name: str, fields: dict[str, str]) -> MessageSchema:
    body = {"title": name, "type": "object", "properties": {k: {"type": t} for k, t in fields.items()}}
    return MessageSchema(encoding="json", schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                                 data=json.dumps(body).encode()))


class LiveServer(Channels):
    """Serve the bench's streams to Foxglove clients on ``ws://host:port``.

    Parameters
    ----------
    host : str, optional
        Interface to listen on; loopback by default (the caller checks what it allows).
    port : int, optional
        TCP port; 0 picks a free one (read :attr:`port` after :meth:`open`).
    services : sequence of Service, optional
        Control verbs offered as Foxglove services.
    name : str, optional
        Server name the client shows.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, services: Sequence[Service] = (),
                 name: str = "ghost") -> None:
        super().__init__()
        self.host, self.port, self.name = host, port, name
        self.services = list(services)
        self.metadata: dict[str, dict[str, str]] = {}
        self._server: foxglove.websocket.WebSocketServer | None = None

    @property
    def path(self) -> str:
        """Where clients connect (the recorder logs its writer's ``path``)."""
        return f"ws://{self.host}:{self.port}"

    def open(self) -> None:
        """Start the WebSocket server."""
        services = [foxglove.websocket.Service(
            name=s.name, schema=ServiceSchema(name=s.name, request=_json_schema(f"{s.name}.Request", s.request_fields),
                                              response=_json_schema(f"{s.name}.Response", {})),
            handler=self._answer(s)) for s in self.services]
        self._server = foxglove.start_server(
            name=self.name, host=self.host, port=self.port, context=self.context, services=services or None,
            capabilities=[Capability.Services] if services else None, supported_encodings=["json"])
        self.port = self._server.port
        log.info("serving the bench to Foxglove clients on %s", self.path)

    @staticmethod
    def _answer(service: Service) -> Callable[[Any], bytes]:
        def handler(request: Any) -> bytes:
            payload = bytes(request.payload)
            body = json.loads(payload) if payload.strip() else {}
            if not isinstance(body, dict):
                raise ValueError(f"{service.name}: the request must be a JSON object")
            return json.dumps(service.handler(body)).encode()
        return handler

    def _check_open(self) -> None:
        if self._server is None:
            raise RuntimeError("the live server is not open")

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Kept for :meth:`describe` (the WebSocket protocol has no metadata records)."""
        self.metadata[name] = dict(data)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0) -> None:
        """Not served (the WebSocket protocol has no attachments)."""

    def flush(self) -> None:
        """Nothing to flush: the SDK sends as messages come."""

    def close(self) -> None:
        """Close the channels and stop the server."""
        self.close_channels()
        if self._server is not None:
            self._server.stop()
            self._server = None
