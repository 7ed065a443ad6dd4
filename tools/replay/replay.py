"""Replay a recording on the bus with its original timing (``ghost replay``).

Every recorded message is republished on its own key expression (or the same
key under another root), with exactly the bytes a live node sent: arrays as
the raw little-endian payload plus the 64-byte wire header rebuilt from the
recorded stamps (``rtc.transport.wire.encode`` is deterministic, so the header is
bit-identical, original ``t_publish_ns`` included), JSON messages as compact
JSON (``rtc.transport.wire.encode_json``, the encoder the nodes use). A subscriber (the
monitor, a recorder, a test) therefore attaches exactly as to a live bench.

Timing: message *i* is due at ``start + (log_time_i - log_time_0) / speed``
on the monotonic clock; the replayer sleeps until each message is due and
never sleeps to catch up, so a late message (a slow disk chunk) is sent at
once and the next ones keep their original spacing to the schedule. With
``loop`` the file starts again one mean message interval after its last
message, on the same schedule. Reading goes through ``rtc.recording.storage`` only.
"""
from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from rtc.transport import bus, wire

from rtc.recording.storage import Message, Recording, TopicInfo

log = logging.getLogger(__name__)
_COARSE_SLEEP_S = 0.05  # longest single wait, so that a stop request is seen quickly
SWITCH_INTERVAL_S = 0.0005


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay and how.

    Attributes
    ----------
    speed : float
        Time scale: 2.0 replays twice as fast (log-time deltas divided by ``speed``).
    loop : bool
        Start again at the end, until stopped.
    topics : tuple of str
        Topics to replay, as full keys (``ghost/wfs/frame``) or relative to
        the recording's root (``wfs/frame``); empty = every topic.
    root : str, optional
        Key-expression root to publish under; ``None`` keeps the recorded keys.
    lossless : bool
        Block on every stream when the transport is congested; by default
        array streams drop like the live loop data and JSON streams block.
    lead_s : float
        How far ahead of the schedule messages are read and encoded, s.
    """

    speed: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()
    root: str | None = None
    lossless: bool = False
    lead_s: float = 0.5

    def __post_init__(self) -> None:
        if not (self.speed > 0 and np.isfinite(self.speed)):
            raise ValueError(f"speed must be a positive number, got {self.speed!r}")


@dataclass(frozen=True)
class Outgoing:
    """One message ready to publish: due time (ns after the start), key and wire bytes."""

    due_ns: int
    topic: str
    payload: bytes
    attachment: bytes | None
    cycle: int = 0


def wire_bytes(message: Message) -> tuple[bytes, bytes | None]:
    """The payload and attachment a live node sent for a recorded ``message``."""
    array = message.array
    if array is None:
        return wire.encode_json(message.data), None
    return wire.encode(array, message.frame or 0, message.t_exposure_ns or 0, message.t_readout_ns or 0,
                       message.t_publish_ns if message.t_publish_ns is not None else message.publish_time_ns,
                       message.t_aux_ns or 0)


def recorded_root(recording: Recording) -> str:
    """Key root of a recording: the ``bench`` metadata's, else the first chunk the topics share."""
    root = recording.metadata().get("bench", {}).get("root")
    if root:
        return root
    firsts = {t.name.split("/", 1)[0] for t in recording.topics()}
    return firsts.pop() if len(firsts) == 1 else ""


def rename(topic: str, old_root: str, new_root: str | None) -> str:
    """``topic`` moved from ``old_root`` to ``new_root`` (unchanged if ``new_root`` is None)."""
    if new_root is None or not old_root or not topic.startswith(old_root + "/"):
        return topic
    return f"{new_root}/{topic[len(old_root) + 1:]}"


def select_topics(available: Iterable[TopicInfo], wanted: Iterable[str], root: str) -> list[TopicInfo]:
    """The recorded topics named by ``wanted`` (full or root-relative names); all if empty.

    Raises
    ------
    ValueError
        If a wanted topic is not in the recording (the message lists those that are).
    """
    topics = {t.name: t for t in available}
    wanted = list(wanted)
    if not wanted:
        return list(topics.values())
    chosen, unknown = [], []
    for name in wanted:
        name = name.strip("/")
        full = name if name in topics else f"{root}/{name}"
        if full in topics:
            chosen.append(topics[full])
        else:
            unknown.append(name)
    if unknown:
        raise ValueError(f"not in the recording: {', '.join(unknown)}; topics are: {', '.join(topics)}")
    return list({t.name: t for t in chosen}.values())


def schedule(recording: Recording, topics: list[TopicInfo], speed: float, loop: bool) -> Iterator[Outgoing]:
    """Messages of ``topics`` in log-time order with their due times (ns after the start)."""
    names = [t.name for t in topics]
    if not names or sum(t.count for t in topics) == 0:
        return
    first = min(t.first_ns for t in topics)
    last = max(t.last_ns for t in topics)
    count = sum(t.count for t in topics)
    cycle_ns = (last - first) + ((last - first) // max(count - 1, 1) or 1_000_000)
    cycle = 0
    while True:
        for m in recording.messages(names):
            payload, attachment = wire_bytes(m)
            yield Outgoing(int((m.log_time_ns - first + cycle * cycle_ns) / speed), m.topic, payload, attachment,
                           cycle)
        if not loop:
            return
        cycle += 1


@dataclass
class ReplayStats:
    """What a replay sent: messages per topic, cycles started, and how late messages went out."""

    sent: dict[str, int] = field(default_factory=dict)
    cycles: int = 0
    late_us: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        late = np.asarray(self.late_us) if self.late_us else np.zeros(1)
        return {"sent": dict(self.sent), "messages": sum(self.sent.values()), "cycles": self.cycles,
                "late_p50_us": float(np.percentile(late, 50)), "late_p99_us": float(np.percentile(late, 99)),
                "late_max_us": float(late.max())}


class Replayer:
    """Publish a recording's messages on a session, on schedule (see module docstring).

    Publishers are declared up front, one per topic: JSON topics block when
    congested (as the nodes' lossless streams do), array topics drop.
    """

    def __init__(self, session: zenoh.Session, recording: Recording, options: ReplayOptions = ReplayOptions()
                 ) -> None:
        self.recording, self.options = recording, options
        self.root = recorded_root(recording)
        self.topics = select_topics(recording.topics(), options.topics, self.root)
        self.stats = ReplayStats(sent={t.name: 0 for t in self.topics})
        self._publishers: dict[str, bus.Publisher] = {}
        for t in self.topics:
            lossless = options.lossless or t.is_json
            congestion = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
            self._publishers[t.name] = bus.Publisher.declare(session, rename(t.name, self.root, options.root),
                                                             congestion=congestion)

    @property
    def keys(self) -> dict[str, str]:
        """Recorded topic -> key expression it is published on."""
        return {name: pub.key for name, pub in self._publishers.items()}

    def wait_matched(self, timeout_s: float = 2.0) -> bool:
        """Block until every topic has a subscriber (or ``timeout_s`` passes); True if all matched."""
        deadline = time.monotonic() + timeout_s
        return all(pub.wait_matched(max(0.0, deadline - time.monotonic())) for pub in self._publishers.values())

    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        """Replay until the end (or forever with ``loop``) or until ``stop`` is set."""
        stop = stop or threading.Event()
        done = threading.Event()
        start = time.monotonic_ns()
        ahead: queue.Queue[Outgoing | None] = queue.Queue()
        reader = threading.Thread(target=self._read_ahead, args=(ahead, start, done), name="replay-reader",
                                  daemon=True)
        reader.start()
        try:
            self._send_all(ahead, start, stop)
        finally:
            done.set()
            reader.join(5.0)
        return self.stats

    def _read_ahead(self, ahead: queue.Queue, start: int, done: threading.Event) -> None:
        """Reader thread: decode and encode messages up to ``lead_s`` ahead of the schedule."""
        opts = self.options
        lead_ns = int(opts.lead_s * 1e9)
        try:
            for item in schedule(self.recording, self.topics, opts.speed, opts.loop):
                while item.due_ns - (time.monotonic_ns() - start) > lead_ns:
                    if done.wait(0.01):
                        return
                if done.is_set():
                    return
                ahead.put(item)
        finally:
            ahead.put(None)

    def _send_all(self, ahead: queue.Queue, start: int, stop: threading.Event) -> None:
        while (item := ahead.get()) is not None:
            if not self._wait_until(start + item.due_ns, stop):
                break
            self._publishers[item.topic].put_encoded(item.payload, item.attachment)
            self.stats.late_us.append((time.monotonic_ns() - start - item.due_ns) / 1e3)
            self.stats.sent[item.topic] += 1
            self.stats.cycles = item.cycle + 1
            if len(self.stats.late_us) > 100_000:
                del self.stats.late_us[:50_000]

    @staticmethod
    def _wait_until(t_ns: int, stop: threading.Event) -> bool:
        """Sleep until monotonic ``t_ns``; False if ``stop`` was set meanwhile."""
        while (remaining := t_ns - time.monotonic_ns()) > 0:
            if remaining > 2_000_000:
                if stop.wait(min(remaining / 1e9 - 0.001, _COARSE_SLEEP_S)):
                    return False
            else:
                time.sleep(remaining / 1e9)
        return not stop.is_set()

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.close()
        self._publishers.clear()


def run_replay(bus_config: bus.BusConfig, recording: Recording, options: ReplayOptions,
               stop: threading.Event, on_ready: Any = None) -> dict[str, Any]:
    """Open a session, replay ``recording`` on it, close everything; return the replay stats.

    ``on_ready(replayer)`` is called once the publishers are declared, before the first message.
    While it runs, the interpreter's GIL switch interval is at most :data:`SWITCH_INTERVAL_S`: the
    sending thread then waits at most that long for the reading thread to yield (the 5 ms default
    made the replay's lateness several times worse on a loaded machine: docs/performance.md).
    """
    session = bus.open_session(bus_config)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(min(interval, SWITCH_INTERVAL_S))
    try:
        replayer = Replayer(session, recording, options)
        try:
            if on_ready is not None:
                on_ready(replayer)
            return replayer.run(stop).as_dict()
        finally:
            replayer.close()
    finally:
        sys.setswitchinterval(interval)
        session.close()
