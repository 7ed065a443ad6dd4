"""``ghost router``: a zenoh router for multi-host setups (no zenohd package here).

zenoh-python opens a session in ``router`` mode, which routes between peers
and clients like zenohd. Loopback only by default, as every session of the
bench: multicast scouting off, endpoints checked by ``rtc.transport.bus``.
"""
from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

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


def run_router(port: int, config_file: Path | None, stop: threading.Event, lowlatency: bool = False) -> str:
    """Run a router until ``stop`` is set; returns its zenoh id."""
    session = zenoh.open(router_config(port, config_file, lowlatency))
    zid = str(session.zid())
    log.info("zenoh router %s listening on 127.0.0.1:%d", zid, port)
    try:
        stop.wait()
    finally:
        session.close()
    return zid
