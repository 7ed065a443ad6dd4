"""HTTP side of the live monitor: one static page and a few JSON/PNG endpoints (stdlib only).

Routes (``ThreadingHTTPServer``; everything served locally, no CDN)::

    GET  /                       the page (tools/monitor_page.html)
    GET  /api/state              MonitorModel.snapshot() as JSON
    GET  /api/image/<name>.png   latest wfs | dm | sci frame (404 before the first one)
    POST /api/control/<verb>     open | close | set, JSON body; the RTC's reply, or 409/504 with the reason

The server listens on loopback unless ``allow_remote`` is given. Control
requests must carry ``Content-Type: application/json`` (a cross-site form
cannot, without a CORS preflight this server never answers) and a Host
header naming the server, so that another web page cannot drive the loop.
"""
from __future__ import annotations

import ipaddress
import json
import logging
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from rtc.transport import bus, wire

from tools.ops.monitor_model import IMAGES, MonitorModel
from tools.ops.monitor_render import render

log = logging.getLogger(__name__)
PAGE = Path(__file__).with_name("monitor_page.html")
POST_VERBS = ("open", "close", "set")
MAX_BODY = 64 * 1024


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback IP addresses."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_host(host: str, allow_remote: bool) -> None:
    """Refuse to serve on a non-loopback address unless explicitly allowed.

    Raises
    ------
    ValueError
        Naming the address and the flag that would allow it.
    """
    if not allow_remote and not is_loopback_host(host):
        raise ValueError(f"refusing to serve the monitor on {host!r}: not a loopback address "
                         "(pass --allow-remote to expose the loop controls to the network)")


class _Handler(BaseHTTPRequestHandler):
    server: MonitorHttpServer
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), fmt % args)

    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, wire.encode_json(obj), "application/json")

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8")
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        elif path == "/api/state":
            self._json(HTTPStatus.OK, _finite(self.server.model.snapshot()))
        elif path.startswith("/api/image/") and path.endswith(".png"):
            self._image(path[len("/api/image/"):-len(".png")])
        else:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page {path}"})

    def _image(self, name: str) -> None:
        sample = self.server.model.image(name) if name in IMAGES else None
        if sample is None:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no {name} frame yet"})
            return
        png, info = render(name, sample.array)
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "image/png")
        self.send_header("Content-Length", str(len(png)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Frame", str(sample.frame))
        self.send_header("X-Range", f"{info['vmin']:.4g} {info['vmax']:.4g} {info['scale']}")
        self.end_headers()
        self.wfile.write(png)

    def do_POST(self) -> None:  # noqa: N802
        path = self.path.split("?", 1)[0]
        verb = path[len("/api/control/"):] if path.startswith("/api/control/") else ""
        if verb not in POST_VERBS:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no such control {path}"})
            return
        if self.headers.get("Content-Type", "").split(";")[0].strip() != "application/json" or \
                not self.server.host_allowed(self.headers.get("Host", "")):
            self._json(HTTPStatus.FORBIDDEN, {"error": "control requests need a JSON body sent by this page"})
            return
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_BODY:
            self._json(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, {"error": "request too large"})
            return
        try:
            request = json.loads(self.rfile.read(length) or b"{}")
            if not isinstance(request, dict):
                raise ValueError("the body must be a JSON object")
        except ValueError as exc:
            self._json(HTTPStatus.BAD_REQUEST, {"error": f"bad request: {exc}"})
            return
        try:
            reply = self.server.model.control(verb, request)
        except TimeoutError as exc:
            self._json(HTTPStatus.GATEWAY_TIMEOUT, {"error": f"the RTC did not answer: {exc}"})
        except (bus.RemoteError, ValueError) as exc:
            self._json(HTTPStatus.CONFLICT, {"error": _reason(exc)})
        else:
            self._json(HTTPStatus.OK, {"ok": True, "verb": verb, "reply": reply})


def _reason(exc: Exception) -> str:
    """The RTC's refusal reason out of a RemoteError message."""
    text = str(exc).split("failed: ", 1)[-1]
    try:
        return json.loads(text)["error"].split(": ", 1)[-1]
    except (ValueError, KeyError, TypeError):
        return text


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN and infinities become null (browsers reject them in JSON)."""
    if isinstance(obj, float):
        return obj if obj == obj and abs(obj) != float("inf") else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


class MonitorHttpServer(ThreadingHTTPServer):
    """The monitor's web server around a :class:`MonitorModel`."""

    daemon_threads = True

    def __init__(self, model: MonitorModel, host: str = "127.0.0.1", port: int = 8050,
                 allow_remote: bool = False) -> None:
        check_host(host, allow_remote)
        self.model = model
        super().__init__((host, port), _Handler)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"

    def host_allowed(self, header: str) -> bool:
        """The Host header names this server (by its address, or localhost, on its port)."""
        host, port = self.server_address[:2]
        names = {f"{host}:{port}", f"localhost:{port}", f"127.0.0.1:{port}"}
        return header in names or self.server_address[0] in ("0.0.0.0", "::")

    def start(self) -> MonitorHttpServer:
        """Serve in a background thread (returns ``self``)."""
        self._thread = threading.Thread(target=self.serve_forever, name="monitor-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and close the socket."""
        if self._thread is not None:
            self.shutdown()
            self._thread.join(5.0)
            self._thread = None
        self.server_close()
