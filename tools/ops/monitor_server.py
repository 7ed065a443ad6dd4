"""HTTP side of the live monitor: one static page and a few JSON/PNG endpoints (stdlib only).

Routes (``ThreadingHTTPServer``; everything served locally, no CDN)::

    GET  /                       the page (tools/monitor_page.html)
    GET  /api/state              MonitorModel.snapshot() as JSON
    GET  /api/image/<name>.png   latest wfs | dm | sci | slm frame (404 before the first one); its value
                                 range and units in the X-Range and X-Units headers
    GET  /api/colorbar/<name>.png  the colour bar of that frame's map
    POST /api/control/<verb>     open | close | set | reset | calibrate, JSON body; the RTC's reply,
                                 or 409/504 with the reason
    POST /api/dm/<verb>          flat | zero (the DM's reference states)
    POST /api/record/start       {"name": "file.mcap"}: record every stream into the record directory
    POST /api/record/stop        close that recording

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
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from rtc.transport import bus, wire

from tools.ops.monitor_model import DM_VERBS, IMAGES, MonitorModel
from tools.ops.monitor_render import colorbar, render

log = logging.getLogger(__name__)
PAGE = Path(__file__).with_name("monitor_page.html")
POST_VERBS = ("open", "close", "set", "reset", "calibrate")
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
        elif path.startswith("/api/colorbar/") and path.endswith(".png"):
            name = path[len("/api/colorbar/"):-len(".png")]
            if name in IMAGES:
                self._send(HTTPStatus.OK, colorbar(name), "image/png")
            else:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no colour bar {name}"})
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
        self.send_header("X-Units", info["units"])
        self.end_headers()
        self.wfile.write(png)

    def do_POST(self) -> None:  # noqa: N802
        path = self.path.split("?", 1)[0]
        routes = {**{f"/api/control/{v}": ("rtc", v) for v in POST_VERBS},
                  **{f"/api/dm/{v}": ("dm", v) for v in DM_VERBS},
                  "/api/record/start": ("record", "start"), "/api/record/stop": ("record", "stop")}
        if path not in routes:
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
        node, verb = routes[path]
        model = self.server.model
        try:
            if node == "rtc":
                if verb == "calibrate" and not request.get("out"):  # beside the page's recordings
                    request["out"] = str((self.server.record_dir / time.strftime(
                        "calibration-%Y%m%d-%H%M%S.fits")).resolve())
                reply = model.control(verb, request, timeout_s=30.0 if verb in ("set", "calibrate") else 3.0)
            elif node == "dm":
                reply = model.dm_control(verb)
            elif verb == "start":
                reply = model.start_recording(str(self.server.recording_path(request.get("name"))))
            else:
                reply = model.stop_recording()
        except TimeoutError as exc:
            self._json(HTTPStatus.GATEWAY_TIMEOUT, {"error": f"the {node} node did not answer: {exc}"})
        except (bus.RemoteError, ValueError, OSError) as exc:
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
                 allow_remote: bool = False, record_dir: str | Path = ".") -> None:
        check_host(host, allow_remote)
        self.model = model
        self.record_dir = Path(record_dir)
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

    def recording_path(self, name: Any) -> Path:
        """Where a recording the page asks for goes: a plain file name inside :attr:`record_dir` (never a path).

        Raises
        ------
        ValueError
            For a name with a directory part, or not ending in ``.mcap``.
        """
        if name is None or name == "":
            name = time.strftime("ghost-monitor-%Y%m%d-%H%M%S.mcap")
        if not isinstance(name, str) or Path(name).name != name or name.startswith(".") or not name.endswith(".mcap"):
            raise ValueError(f"refused: {name!r} is not a plain file name ending in .mcap")
        return self.record_dir / name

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
