"""Bus recorder: every sample under some key expressions, to one recording file.

Zenoh's receive threads never run Python here: each subscription delivers
into a zenoh FIFO channel (``capacity`` messages, in Rust), a receiver thread
per subscription takes the bytes out and stamps the receive time into a
``queue.SimpleQueue``, and one writer thread decodes, encodes, compresses and
writes (:class:`rtc.recording.storage.RecordingWriter`; a stream's batch in one
compiled call, :mod:`rtc.recording.batches`, once its topic has a channel). So the receive path never
waits on the disk, nor on the GIL while the writer compresses (with a Python
callback on zenoh's thread, a busy recorder stalled its links and the
publishers dropped samples for it). The writer thread also owns every file
operation (metadata and attachments are queued too) and ends the current
chunk every ``flush_interval_s``, which bounds what a SIGKILL can lose.

On one host the loop's three compiled streams (WFS frames, DM commands, DM
states) are taken from their senders' shared rings instead, once served
(``rings`` of :meth:`Recorder.start`, :mod:`rtc.recording.rings`): their
Zenoh copies came on threads a 5 kHz loop starves, and were lost by the
thousand before they reached this queue. The rings' batches go through the
same queue and writer; a ring waits while the queue is full instead of dropping.

The queue is bounded (``max_queued`` samples, a batch counting as its
samples, about 2 s of every stream at 5 kHz, and what is queued at a stop
is written within seconds): a writer that cannot keep up (at 5 kHz on two
cores it could not: docs/performance.md) makes the receivers drop and
count the newest stream samples (JSON messages, the events and telemetry,
are always queued) instead of growing the
process's memory without limit (as it did at 5 kHz before the bound; docs/performance.md).
Drops are counted per key (``stats()["dropped"]``), logged, and written with
the other counts into the recording's ``recorder`` metadata at close.

A stop is bounded: :meth:`Recorder.close` unsubscribes, then the writer
writes what is queued for at most ``drain_s`` seconds; what is still queued
then is counted per key as ``unwritten`` instead of written, and the file is
finished (the counts, then MCAP's summary) in any case. So a recorder far
behind at a stop still closes a complete, indexed file within its budget,
and says what it left out; the supervisor's grace period is longer than the
budget, so it never kills the recorder mid-write (up to 2026-12-17 a
recorder behind by more than the grace period was killed, and the end of
the run and the file's index were lost).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from rtc.transport import bus, keys, wire
from rtc.recording.rings import RingTaps
from rtc.recording.storage import RecordingWriter

log = logging.getLogger(__name__)

_SAMPLE, _METADATA, _ATTACHMENT, _STOP = range(4)
DRAIN_S = 5.0  # the longest a stop spends writing what is queued (below the supervisor's grace_s of 10 s)


def classify(key: str, payload: bytes, attachment: bytes | None) -> wire.Sample | Any:
    """Decode one bus message of one sample: a wire array if it has a GHST header, else JSON.

    Raises
    ------
    rtc.transport.wire.WireError
        For a malformed array or undecodable JSON.
    """
    if attachment is not None and attachment[:4] == wire.MAGIC:
        return wire.decode(payload, attachment, key=key)
    if attachment is not None:
        raise wire.WireError(wire.Reason.BAD_MAGIC, f"attachment {attachment[:4]!r} on {key}")
    return wire.decode_json(payload)


def samples_of(attachment: bytes | None) -> int:
    """How many samples a bus message carries (a batch's headers, ``rtc.transport.wire.split``)."""
    return max(1, len(attachment) // wire.HEADER_SIZE) if attachment is not None else 1


def unbatch(key: str, payload: bytes, attachment: bytes | None, t_recv_ns: int) -> list[tuple[Any, int]]:
    """Each value of a bus message (:func:`classify`) with its ``log_time``.

    A batch arrived at once; its samples are stamped as if each had come
    alone: the batch's receive time less how much earlier than the batch's
    last sample it was published. One malformed sample rejects the whole
    message (``rtc.transport.wire.WireError``), before any of it is written.
    """
    if attachment is None or len(attachment) <= wire.HEADER_SIZE:
        return [(classify(key, payload, attachment), t_recv_ns)]
    samples = [classify(key, p, a) for p, a in wire.split(payload, attachment)]
    t_last = samples[-1].t_publish_ns
    return [(sample, t_recv_ns - max(0, t_last - sample.t_publish_ns)) for sample in samples]


class Recorder:
    """Record bus samples to a :class:`RecordingWriter`.

    Parameters
    ----------
    writer : RecordingWriter
        Destination; opened by :meth:`start`, closed by :meth:`close`.
    flush_interval_s : float, optional
        Longest time a received message waits before its chunk reaches the OS.
    """

    def __init__(self, writer: RecordingWriter, *, flush_interval_s: float = 1.0, capacity: int = 16384,
                 max_queued: int = 50_000) -> None:
        self.writer = writer
        self.max_queued = max_queued
        self._queued = 0  # samples in the queue (receivers add, the writer subtracts)
        self._count_lock = threading.Lock()
        self.dropped: dict[str, int] = {}
        self.unwritten: dict[str, int] = {}  # queued at a stop, past the drain budget
        self._drain_deadline: float | None = None
        self._last_drop_log = 0.0
        self.capacity = capacity
        self.flush_interval_s = flush_interval_s
        self.rejects = wire.RejectCounter()
        self.received = 0
        self.written = 0
        self._queue: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._subscribers: list[tuple[str, Any, threading.Thread]] = []
        self._session: zenoh.Session | None = None
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._closed = False
        self._rings: RingTaps | None = None

    def start(self, session: zenoh.Session, key_exprs: Sequence[str] = (keys.ALL,),
              rings: Sequence[tuple[str, bytes]] = ()) -> None:
        """Open the file, start the writer thread and subscribe to ``key_exprs``; ``rings``: the streams
        (key, shared ring's address) to take from their senders' shared rings once served
        (:mod:`rtc.recording.rings`)."""
        if self._thread is not None or self._closed:
            raise RuntimeError("recorder already started")
        self.writer.open()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        self._session = session
        if rings:
            self._rings = RingTaps(rings, self._queue_batch, self._room, time.time_ns())
        for key_expr in key_exprs:
            sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(self.capacity))
            thread = threading.Thread(target=self._receive, args=(sub,), name=f"recorder-receive {key_expr}",
                                      daemon=True)
            thread.start()
            self._subscribers.append((key_expr, sub, thread))
        log.info("recording %s to %s", list(key_exprs), self.writer.path)

    def _receive(self, sub: Any) -> None:
        """Move every message of one subscription from zenoh's channel to the writer's queue."""
        while True:
            zs = sub.recv()
            t_recv = time.time_ns()
            if self._stopping and bus.is_wake(zs):
                return  # the wake-up of close(): everything before it in the channel is queued
            if zs.kind == zenoh.SampleKind.PUT:
                att = zs.attachment
                att = None if att is None else att.to_bytes()
                key = str(zs.key_expr)
                n = samples_of(att)
                tap = self._rings.get(key) if self._rings is not None and att is not None else None
                if tap is not None:
                    with tap.lock:
                        if not tap.admit(att):
                            continue  # its shared ring is recorded instead
                if att is not None and self._queued >= self.max_queued:
                    # a stream's sample or batch; JSON (events, telemetry) is always kept
                    self._drop(key, n)
                    continue
                with self._count_lock:
                    self._queued += n
                self._queue.put((_SAMPLE, key, zs.payload.to_bytes(), att, t_recv))

    def _queue_batch(self, key: str, payload: bytes, headers: bytes, n: int, log_ns: int) -> None:
        """Queue ``n`` samples of a shared ring as one batch (their log times: their ``t_pub``)."""
        with self._count_lock:
            self._queued += n
        self._queue.put((_SAMPLE, key, payload, headers, log_ns))

    def _room(self) -> int:
        """How many more samples the queue takes before the receivers drop."""
        return self.max_queued - self._queued

    def _drop(self, key: str, n: int = 1) -> None:
        """A message of ``n`` samples the full queue cannot take: counted per key, logged at most every 5 s."""
        self.dropped[key] = self.dropped.get(key, 0) + n
        now = time.monotonic()
        if now - self._last_drop_log > 5.0:
            self._last_drop_log = now
            log.warning("recorder behind by %d samples: dropping (so far %s)", self.max_queued,
                        dict(sorted(self.dropped.items())))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Queue a named ``{str: str}`` map for the file (bench configuration...)."""
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise TypeError(f"metadata {name!r} must map str to str")
        self._put(_METADATA, name, dict(data))

    def add_attachment(self, name: str, data: bytes,
                       media_type: str = "application/octet-stream") -> None:
        """Queue a named file for the recording (e.g. calibration FITS bytes)."""
        self._put(_ATTACHMENT, name, bytes(data), media_type, time.time_ns())

    def _put(self, *item: Any) -> None:
        if self._closed:
            raise RuntimeError("recorder is closed")
        self._queue.put(item)

    def _run(self) -> None:
        try:
            self._loop()
        except Exception:
            log.exception("recorder writer thread failed; recording stops here")
        finally:
            try:  # what the recorder lost, the last thing before the summary
                self.writer.add_metadata("recorder", {
                    "dropped_json": json.dumps(dict(sorted(self.dropped.items()))),
                    "unwritten_json": json.dumps(dict(sorted(self.unwritten.items()))),
                    "rejected_json": json.dumps(self.rejects.as_dict()),
                    "rings_json": json.dumps(self._rings.describe() if self._rings is not None else {})})
            except Exception:  # noqa: BLE001 - the file must still be finished
                log.exception("could not write the recorder's counts")
            self.writer.close()

    def _loop(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            try:
                item = self._queue.get(timeout=self.flush_interval_s)
            except queue.Empty:
                item = None
            if item is not None and item[0] == _STOP:
                break
            if item is not None and item[0] == _SAMPLE and self._drain_deadline is not None \
                    and time.monotonic() > self._drain_deadline:
                self._skip(item)  # past the stop's budget: counted, not written
                continue
            if item is not None:
                dirty |= self._handle(item)
            if dirty and time.monotonic() - last_flush >= self.flush_interval_s:
                self.writer.flush()
                last_flush, dirty = time.monotonic(), False

    def _skip(self, item: tuple[Any, ...]) -> None:
        _, key, _payload, attachment, _t = item
        n = samples_of(attachment)
        with self._count_lock:
            self._queued -= n
        self.received += n
        self.unwritten[key] = self.unwritten.get(key, 0) + n

    def _handle(self, item: tuple[Any, ...]) -> bool:
        tag = item[0]
        if tag == _METADATA:
            self.writer.add_metadata(item[1], item[2])
            return False
        if tag == _ATTACHMENT:
            self.writer.add_attachment(item[1], item[2], item[3], item[4])
            return False
        _, key, payload, attachment, t_recv = item
        n = samples_of(attachment)
        with self._count_lock:
            self._queued -= n
        self.received += n
        if attachment is not None:
            written = self.writer.write_batch(key, payload, attachment, t_recv)  # the compiled path
            if written:
                self.written += written
                return True
        try:
            values = unbatch(key, payload, attachment, t_recv)
            for value, log_time in values:
                self.writer.write(key, value, log_time)
                self.written += 1
        except wire.WireError as exc:
            self.rejects.count(exc.reason)
            log.debug("not recorded (%s): %s", key, exc)
            return False
        except (ValueError, TypeError) as exc:  # e.g. NaN in a JSON message
            self.rejects.count(wire.Reason.BAD_JSON)
            log.debug("not recorded (%s): %s", key, exc)
            return False
        return True

    def stats(self) -> dict[str, Any]:
        """Counts of received, written and rejected messages, and the queue depth."""
        return {"received": self.received, "written": self.written, "queued": self._queued,
                "dropped": dict(sorted(self.dropped.items())), "unwritten": dict(sorted(self.unwritten.items())),
                "rejected": self.rejects.as_dict(),
                "rings": self._rings.describe() if self._rings is not None else {}}

    def close(self, drain_s: float = DRAIN_S) -> None:
        """Stop subscribing, write what is queued for at most ``drain_s``, count the rest, finish the file."""
        if self._closed:
            return
        self._stopping = True
        for key_expr, sub, thread in self._subscribers:
            bus.wake_receiver(self._session, key_expr)
            thread.join(2.0)
            if not thread.is_alive():
                sub.undeclare()
        self._subscribers.clear()
        if self._rings is not None:
            self._rings.close()  # a last pass: what the rings still hold is queued
            for key, tap in self._rings.describe().items():
                if tap["lost"]:  # overwritten before the recorder read them: it fell behind
                    self.dropped[key] = self.dropped.get(key, 0) + int(tap["lost"])
        self._closed = True
        if self._thread is not None:
            self._drain_deadline = time.monotonic() + drain_s
            self._queue.put((_STOP,))
            self._thread.join(drain_s + 10.0)  # the drain, then the counts and MCAP's summary
            if self._thread.is_alive():
                log.error("recorder writer thread did not finish within %.1f s", drain_s + 10.0)
        if self.unwritten:
            log.warning("recorder stopped %.1f s into writing what it had queued: not written %s", drain_s,
                        dict(sorted(self.unwritten.items())))
        log.info("recorder closed: %s", self.stats())


def run_recorder(
    bus_config: bus.BusConfig,
    path: str | Path,
    keys_to_record: Sequence[str] | None,
    stop_event: threading.Event,
    *,
    root: str = keys.ROOT,
    node_name: str = "recorder",
    metadata: dict[str, dict[str, str]] | None = None,
    flush_interval_s: float = 1.0,
) -> dict[str, Any]:
    """Run a recorder until ``stop_event`` is set; return its final stats.

    Opens a session, records ``keys_to_record`` (``<root>/**`` when ``None``),
    announces ``<root>/alive/<node_name>`` once subscribed, and closes
    everything on exit.
    """
    recorder = Recorder(RecordingWriter(path), flush_interval_s=flush_interval_s)
    for name, data in (metadata or {}).items():
        recorder.add_metadata(name, data)
    session = bus.open_session(bus_config)
    try:
        recorder.start(session, list(keys_to_record or [keys.everything(root)]))
        token = bus.announce(session, node_name, root)
        try:
            stop_event.wait()
        finally:
            token.undeclare()
    finally:
        recorder.close()
        session.close()
    return recorder.stats()
