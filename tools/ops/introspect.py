"""Introspection of a running bench, in the habits of ``ros2 topic`` / ``ros2 node``: what is there, at what rate.

Pure library (it never prints): the ``ghost topic|node|param`` verbs in
``tools.cli.introspect`` format what these functions return.

* :func:`sample_streams` listens to ``<root>/**`` for a while and counts every
  key's samples (a batch counts as its samples), with their periods;
* :func:`topic_table` joins that with the wire table (``keys.Topics``): every
  stream key, whether or not it published in the window, and each alive node's
  queryables (from its ``config`` answer's ``serves``);
* :func:`summarise` turns one value into what ``topic echo`` prints: arrays as
  shape, dtype, frame and min/mean/max, JSON as it is;
* :class:`RateMeter` is ``topic hz``: rate and the period's min/max/std over a
  sliding window of source stamps.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from rtc.recording.recorder import unbatch
from rtc.transport import bus, keys, wire


@dataclass
class StreamSeen:
    """What one key brought during a listening window."""

    key: str
    samples: int = 0
    kind: str = ""  # "array <dtype> <shape>" or "json"
    first_ns: int = 0
    last_ns: int = 0

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.samples - 1) / span if self.samples > 1 and span > 0 else 0.0


def values_of(sample: Any) -> list[tuple[Any, int]]:
    """The values of one Zenoh sample (a batch gives several), each with its source stamp (ns)."""
    t_recv = time.time_ns()
    att = sample.attachment
    att = None if att is None else att.to_bytes()
    out = []
    for value, _log_time in unbatch(str(sample.key_expr), sample.payload.to_bytes(), att, t_recv):
        stamp = value.t_publish_ns if isinstance(value, wire.Sample) else t_recv
        out.append((value, stamp))
    return out


def kind_of(value: Any) -> str:
    if isinstance(value, wire.Sample):
        return f"array {value.dtype.name} {'x'.join(map(str, value.shape)) or 'scalar'}"
    return "json"


def sample_streams(session: zenoh.Session, key_expr: str, window_s: float) -> dict[str, StreamSeen]:
    """Listen to ``key_expr`` for ``window_s`` and report every key that published (malformed ones too)."""
    seen: dict[str, StreamSeen] = {}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        try:
            values = values_of(sample)
        except wire.WireError:
            values = []
        with lock:
            entry = seen.setdefault(key, StreamSeen(key))
            for value, stamp in values:
                entry.kind = kind_of(value)
                entry.first_ns = min(entry.first_ns or stamp, stamp)
                entry.last_ns = max(entry.last_ns, stamp)
                entry.samples += 1

    sub = session.declare_subscriber(key_expr, on_sample)
    try:
        time.sleep(window_s)
    finally:
        sub.undeclare()
    with lock:
        return dict(seen)


@dataclass
class TopicRow:
    key: str
    what: str  # "stream", "queryable", "liveliness"
    node: str  # the node that publishes or serves it
    kind: str = ""
    rate_hz: float | None = None  # None: nothing in the window
    samples: int = 0


PUBLISHED_BY = {"dm/command": "rtc"}  # streams published outside their key's namespace (docs/protocol.md)


def stream_keys(topics: keys.Topics) -> list[str]:
    """Every stream key of the wire table."""
    return [topics.wfs_frame, topics.dm_command, topics.dm_state, topics.dm_events, topics.slm_phase,
            topics.sci_frame, topics.rtc_telemetry, topics.rtc_events, topics.rtc_residual, topics.rtc_latency,
            topics.clock_tick, topics.supervisor_events]


def node_of(key: str, root: str) -> str:
    """The node that publishes or serves ``key``: its namespace, but for :data:`PUBLISHED_BY`."""
    rest = key[len(root) + 1:]
    parts = rest.split("/")
    return PUBLISHED_BY.get(rest) or (parts[1] if parts[0] == "alive" and len(parts) > 1 else parts[0])


def topic_table(session: zenoh.Session, root: str, window_s: float = 1.0,
                describe: Callable[[str], dict[str, Any] | None] | None = None) -> list[TopicRow]:
    """The wire table of ``root`` with what is live: streams and their rates, nodes and their queryables."""
    topics = keys.Topics(root)
    seen = sample_streams(session, topics.everything, window_s)
    rows = []
    for key in [*stream_keys(topics), *sorted(set(seen) - set(stream_keys(topics)))]:
        s = seen.get(key)
        rows.append(TopicRow(key, "stream", node_of(key, root), s.kind if s else "",
                             s.rate_hz if s else None, s.samples if s else 0))
    for node in bus.alive_nodes(session, root):
        rows.append(TopicRow(topics.alive(node), "liveliness", node))
        info = describe(node) if describe is not None else None
        for key in (info or {}).get("serves", [topics.config(node), topics.state(node)]):
            rows.append(TopicRow(key, "queryable", node))
    return rows


def summarise(value: Any) -> dict[str, Any]:
    """What ``topic echo`` shows of one value: an array's frame, stamps, shape, dtype and min/mean/max."""
    if not isinstance(value, wire.Sample):
        return value
    a = value.array
    finite = a[np.isfinite(a)] if a.dtype.kind in "fc" else a
    stats = ({"min": float(np.min(finite.real)), "mean": float(np.mean(finite.real)),
              "max": float(np.max(finite.real))} if finite.size else {})
    return {"frame": value.frame, "dtype": a.dtype.name, "shape": list(a.shape), **stats,
            "non_finite": int(a.size - finite.size), "t_exposure_ns": value.t_exposure_ns,
            "t_readout_ns": value.t_readout_ns, "t_publish_ns": value.t_publish_ns, "t_aux_ns": value.t_aux_ns}


@dataclass
class RateMeter:
    """``topic hz``: the rate of a stream and its period's spread, over the last ``window`` samples."""

    window: int = 1000
    stamps: collections.deque = field(default_factory=collections.deque)
    total: int = 0

    def add(self, stamps_ns: Iterable[int]) -> None:
        for stamp in stamps_ns:
            self.stamps.append(stamp)
            self.total += 1
            while len(self.stamps) > self.window:
                self.stamps.popleft()

    def report(self) -> dict[str, Any]:
        """``rate_hz`` (mean over the window), period ``min_s``/``max_s``/``std_s``, ``window`` samples."""
        s = np.sort(np.fromiter(self.stamps, np.int64)) if self.stamps else np.zeros(0, np.int64)
        if s.size < 2:
            return {"rate_hz": None, "min_s": None, "max_s": None, "std_s": None, "window": int(s.size),
                    "total": self.total}
        periods = np.diff(s) / 1e9
        mean = float(periods.mean())
        return {"rate_hz": 1.0 / mean if mean > 0 else math.inf, "min_s": float(periods.min()),
                "max_s": float(periods.max()), "std_s": float(periods.std()), "window": int(s.size),
                "total": self.total}
