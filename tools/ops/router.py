"""``ghost router``: a zenoh router for multi-host setups (no zenohd package here).

zenoh-python opens a session in ``router`` mode, which routes between peers
and clients like zenohd. Loopback only by default, as every session of the
bench: multicast scouting off, endpoints checked by ``rtc.transport.bus``.

With ``access_control`` on (a ``ghost certs init`` hub), the router counts
and logs every message its access control refuses. Zenoh reports each
decision only as a trace line of its ``access_control`` module, so the router
turns on that module's trace (and only it), reads the lines from its own
standard output, logs the first refusal of each kind at once and the rest as
counts every ``SUMMARY_S``, and answers ``<root>/hub/refusals`` with the
counts per identity, action and key.
"""
from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from rtc.transport import bus

log = logging.getLogger(__name__)


def router_config(port: int, config_file: Path | None = None, lowlatency: bool = False) -> zenoh.Config:
    """Router-mode config listening on ``tcp/127.0.0.1:<port>`` (or the file's endpoints: off loopback only
    ``tls/`` ones under mutual TLS, ``rtc.transport.bus.check_endpoints``)."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if lowlatency:  # must match the bench's sessions (runtime.bus.lowlatency)
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    bus.check_endpoints(conf, f"router ({config_file})" if config_file else "router")
    return conf


ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
SUMMARY_S = 10.0  # refusals after the first of their kind are logged as counts this often
PIPE_BYTES = 1 << 20  # Zenoh's trace writes block when the pipe is full: room for about a second of lines
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
# "<zid> on <subject> is unauthorized to Put (ingress) on <key>", or cached: "Using cached result: <zid> is ..."
_FRESH = re.compile(rb"(\w+) on (\S+) is unauthorized to (.+?) \((\w+)\) on (\S+)")
_CACHED = re.compile(rb"Using cached result: (\w+) is unauthorized to (.+?) \((\w+)\) on (\S+)")
_CACHING = re.compile(rb"caching permissions for `([^`]*)`")
_LAST_OF_CACHING = b"Declare Liveliness Subscriber ("  # the last decision of a key's cache (access_control.rs)
_THREAD = re.compile(rb"ThreadId\((\d+)\)")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_SUBJECT = re.compile(rb"(\w+) on (\S+) is (?:un)?authorized to ")


def acl_enabled(conf: zenoh.Config) -> bool:
    try:
        return bool(json.loads(conf.get_json("access_control/enabled")))
    except Exception:  # noqa: BLE001 - no such section
        return False


class Refusals:
    """Counts of the messages the router's access control refused, read from Zenoh's trace lines.

    Fed bytes by :meth:`feed` (the reader thread); the identity is the subject's certificate common name
    when it has one (``CertCommonName(wfs)`` → ``wfs``), else Zenoh's subject string. When a key expression
    is declared, Zenoh decides every action on it once for its cache, on one thread, and logs those decisions
    like a message's: they are skipped (from that thread's "caching permissions" line to its last action)."""

    def __init__(self, logger: logging.Logger = log) -> None:
        self.log, self.lock = logger, threading.Lock()
        self.counts: dict[tuple[str, str, str], int] = {}
        self.who: dict[str, str] = {}  # zenoh id -> identity, from the first (uncached) decision
        self.pending: dict[tuple[str, str, str], int] = {}
        self._tail = b""
        self._caching: dict[bytes, bytes] = {}  # thread -> key whose cache it is computing
        self._last_summary = time.monotonic()

    def feed(self, chunk: bytes) -> None:
        data = self._tail + chunk
        cut = data.rfind(b"\n") + 1
        self._tail, data = data[cut:], data[:cut]
        if b"authorized" in data or b"caching permissions" in data:
            for line in _ANSI.sub(b"", data).splitlines():
                self._line(line)
        self.summarise()

    def _identity(self, zid: str, subject: str) -> str:
        cn = _CN.search(subject)
        return self.who.setdefault(zid, cn.group(1) if cn else subject)

    def _line(self, line: bytes) -> None:
        thread = (m.group(1) if (m := _THREAD.search(line)) is not None else b"")
        if (m := _SUBJECT.search(line)) is not None:  # learn who a zenoh id is from any first-hand decision
            self._identity(m.group(1).decode(errors="replace"), m.group(2).decode(errors="replace"))
        if (m := _CACHING.search(line)) is not None:
            self._caching[thread] = m.group(1)
            return
        if thread in self._caching and b"Using cached result" not in line:
            if _LAST_OF_CACHING in line:
                del self._caching[thread]
            return
        if b"unauthorized" not in line:
            return
        if (m := _CACHED.search(line)) is not None:
            zid, action, _flow, key = (g.decode(errors="replace") for g in m.groups())
            who = self.who.get(zid, zid)
        elif (m := _FRESH.search(line)) is not None:
            zid, subject, action, _flow, key = (g.decode(errors="replace") for g in m.groups())
            who = self._identity(zid, subject)
        else:
            return
        kind = (who, action.lower(), key)
        with self.lock:
            first = kind not in self.counts
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if not first:
                self.pending[kind] = self.pending.get(kind, 0) + 1
        if first:
            self.log.warning("access control refused %s a %s on %s (more are counted)", who, kind[1], key)

    def summarise(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_summary < SUMMARY_S:
            return
        self._last_summary = now
        with self.lock:
            pending, self.pending = self.pending, {}
        for (who, action, key), n in sorted(pending.items()):
            self.log.warning("access control refused %s %d more %s on %s", who, n, action, key)

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            rows = [{"identity": w, "action": a, "key": k, "refused": n} for (w, a, k), n in sorted(self.counts.items())]
        return {"refused": sum(r["refused"] for r in rows), "by_kind": rows}


def _capture_acl_trace(refusals: Refusals) -> None:
    """Turn on the trace of Zenoh's access control and feed its lines to ``refusals``.

    Zenoh's log writer is the process's file descriptor 1: it becomes a pipe read by a thread, and Python's
    own ``sys.stdout`` moves to a copy of the original descriptor."""
    read_fd, write_fd = os.pipe()
    try:
        fcntl.fcntl(write_fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:  # above /proc/sys/fs/pipe-max-size: keep the default
        pass
    sys.stdout.flush()
    original = os.dup(1)
    os.dup2(write_fd, 1)
    os.close(write_fd)
    sys.stdout = os.fdopen(original, "w", buffering=1, encoding=sys.stdout.encoding, errors="replace")

    def reader() -> None:
        while chunk := os.read(read_fd, 1 << 16):
            refusals.feed(chunk)

    threading.Thread(target=reader, name="acl-trace", daemon=True).start()
    directives = ",".join(d for d in (os.environ.get("RUST_LOG", ""), f"{ACL_TARGET}=trace") if d)
    os.environ["RUST_LOG"] = directives  # zenoh reads RUST_LOG first; a user's own directives stay
    zenoh.init_log_from_env_or(directives)


def run_router(port: int, config_file: Path | None, stop: threading.Event, lowlatency: bool = False,
               root: str = "ghost") -> str:
    """Run a router until ``stop`` is set; returns its zenoh id. Under access control it also counts and logs
    refusals and answers ``<root>/hub/refusals`` (the module docstring)."""
    conf = router_config(port, config_file, lowlatency)
    refusals = None
    if acl_enabled(conf):
        refusals = Refusals()
        _capture_acl_trace(refusals)
    session = zenoh.open(conf)
    zid = str(session.zid())
    log.info("zenoh router %s listening on 127.0.0.1:%d", zid, port)
    queryable = None
    if refusals is not None:
        queryable = bus.serve_json(session, f"{root}/hub/refusals", lambda _key, _request: refusals.snapshot())
    try:
        stop.wait()
    finally:
        if refusals is not None:
            refusals.summarise(force=True)
        if queryable is not None:
            queryable.undeclare()
        session.close()
    return zid
