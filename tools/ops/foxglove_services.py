"""The bench's control verbs as Foxglove services (``ghost foxglove``): each calls the node's queryable.

A service is named by the queryable's key (``ghost/rtc/control/open``), takes a
JSON object and answers the queryable's JSON; a refusal (a gain out of range,
the loop already open) comes back to the client as the service's error.
"""
from __future__ import annotations

from typing import Any

import zenoh

from rtc.recording.live import Service
from rtc.transport import bus, keys

SET_TIMEOUT_S = 30.0  # a new number of modes compiles two pseudo-inverses (tools.cli.control)

# (node, verb, request fields for the client's form, description)
VERBS = (("rtc", "open", {}, "open the loop"),
         ("rtc", "close", {}, "close the loop"),
         ("rtc", "set", {"gain": "number", "leak": "number", "n_modes": "integer", "reconstructor": "string"},
          "change gain, leak, controlled modes or reconstructor"),
         ("rtc", "status", {}, "loop state, settings, counters, residual, latency"),
         ("rtc", "reset", {}, "zero the counters and latency statistics"),
         ("dm", "flat", {}, "DM to its calibrated flat (loop open)"),
         ("dm", "zero", {}, "DM to zero (loop open)"))


def control_services(session: zenoh.Session, topics: keys.Topics) -> list[Service]:
    """One service per control verb of :data:`VERBS`, answered through ``session``."""
    def call(key: str, timeout_s: float) -> Any:
        def handler(request: dict[str, Any]) -> Any:
            return bus.query_json(session, key, request, timeout_s=timeout_s)
        return handler

    return [Service(topics.control(node, verb), call(topics.control(node, verb), SET_TIMEOUT_S if verb == "set"
                                                      else 5.0), description, fields)
            for node, verb, fields, description in VERBS]
