"""Thin Zenoh helpers: sessions, publishers, decoding subscribers, JSON queries.

Everything a node needs to meet the others on the bus, and nothing more: the
node's own logic stays in plain objects. Sessions are loopback-only by
construction: multicast scouting is always disabled and every listen/connect
endpoint must be ``tcp/`` on 127.0.0.0/8, ``localhost`` or ``[::1]``.

QoS choice for loop data (WFS frames, DM commands): ``express=True`` (no
batching), ``CongestionControl.DROP`` (a stale frame is dropped rather than
blocking the loop) and ``Priority.REAL_TIME``. With zenoh 1.10 defaults every
priority has a 2-batch transmit queue and DROP waits 1 ms before dropping, so
a burst into a receiver that is not draining (e.g. one holding the GIL) loses
samples; streams that must not lose messages (events, tests) use
``CongestionControl.BLOCK``.

Batches: where a stream's samples also go by the local link, the link
carries the loop and Zenoh's copy only serves the other subscribers
(recorder, monitor, science camera, status). From 1 kHz (a 2 ms window), those copies go
as batches (:class:`Batch`, ``runtime.bus.batch_us``): several samples in
one message (``rtc.transport.wire.split``), so the per-message cost of
Zenoh in the publisher and in every subscriber is paid once per batch
instead of once per frame. Every receiver here reads batches.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from rtc.transport import keys, native, sched, wire
from rtc.transport.local_link import LinkSender

log = logging.getLogger(__name__)

# zenoh's runtime for a node process (env ZENOH_RUNTIME, read when the first session opens): one
# application worker thread, and the receive, transmit, accept and network tasks handed over to it
# instead of running on runtimes of their own. A node has a handful of streams, so more threads only
# add wake-ups and GIL traffic: it lowers both the CPU per message and the frame -> DM-applied
# latency (docs/performance.md).
NODE_RUNTIME = ("(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
                "acc: (handover: app), net: (handover: app))")

SampleCallback = Callable[[wire.Sample | None, wire.Reason | None], None]
_WAKE_CHUNK = "_wake"  # stands for the wildcards of a key expression in its wake-up key


def wake_receiver(session: zenoh.Session, key_expr: str) -> None:
    """Wake a thread blocked on a channel subscriber of ``key_expr`` in ``session``.

    Sends an empty message (no attachment) that only this session sees, on a
    key the expression matches; the receiver recognises it with :func:`is_wake`.
    (A channel cannot be undeclared while a thread waits on it.)
    """
    key = key_expr.replace("**", _WAKE_CHUNK).replace("*", _WAKE_CHUNK)
    session.put(key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)


def is_wake(zs: zenoh.Sample) -> bool:
    """True for the message of :func:`wake_receiver` (empty, no attachment: never a bench sample)."""
    return zs.attachment is None and len(zs.payload) == 0


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``tcp/`` or ``tls/<loopback host>:<port>`` endpoints (127.0.0.0/8, localhost, ::1)."""
    proto, _, rest = endpoint.partition("/")
    host = rest.split("?")[0].split("#")[0].rpartition(":")[0].strip("[]")
    if proto not in ("tcp", "tls") or not host:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_loopback(endpoints: Any, where: str, remote_tls: bool = False) -> None:
    """Refuse non-loopback endpoints; with ``remote_tls`` (mutual TLS configured), those on ``tls/`` pass."""
    flat = [e for v in endpoints.values() for e in v] if isinstance(endpoints, dict) else endpoints or []
    bad = [e for e in flat if not is_loopback_endpoint(e) and not (remote_tls and e.startswith("tls/"))]
    if bad:
        hint = ("only tls/ endpoints may leave loopback" if remote_tls else
                "leaving loopback needs a zenoh file with mutual TLS (ghost certs init)")
        raise ValueError(f"{where}: non-loopback endpoints {bad} are not allowed: {hint}")


def check_endpoints(conf: zenoh.Config, where: str) -> None:
    """A session's listen and connect endpoints: loopback; off loopback only ``tls/`` ones, and only when the
    configuration enables mutual TLS (:func:`mutual_tls`: the one setting that leaves loopback).

    Raises
    ------
    ValueError
        Naming the endpoints and what would allow them.
    """
    remote_tls = mutual_tls(conf)
    for section in ("listen", "connect"):
        require_loopback(json.loads(conf.get_json(f"{section}/endpoints")), f"{where} {section}", remote_tls)


def mutual_tls(conf: zenoh.Config) -> bool:
    """Whether a zenoh configuration enables TLS with mutual authentication and names its CA and certificate."""
    try:
        tls = json.loads(conf.get_json("transport/link/tls"))
    except Exception:  # noqa: BLE001 - a missing section reads as no TLS
        return False
    return bool(tls.get("enable_mtls") and tls.get("root_ca_certificate") and tls.get("listen_certificate")
                and tls.get("connect_certificate"))


class BusConfig(BaseModel):
    """Zenoh session options: loopback, or mutual TLS (see below).

    Attributes
    ----------
    mode : {"peer", "client"}
        Zenoh mode; a client needs at least one ``connect`` endpoint.
    listen : list of str
        Endpoints to listen on (peer mode), default an ephemeral loopback port.
    connect : list of str
        Endpoints of peers or a router to connect to.
    config_file : Path, optional
        A zenoh json5 file loaded first; fields set explicitly here override
        it, multicast scouting is forced off and its endpoints are checked.
    lowlatency : bool
        Zenoh's low-latency unicast transport (no batching task, QoS off, so
        priorities are ignored). Every session of one bench must agree.

    Off loopback only through ``config_file``: its non-loopback endpoints must
    be ``tls/`` and it must enable mutual TLS (a CA and this node's
    certificate: ``ghost certs init`` writes such files); otherwise the
    session refuses to open.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    connect: list[str] = Field(default_factory=list)
    config_file: Path | None = None
    lowlatency: bool = False

    @field_validator("listen", "connect")
    @classmethod
    def _loopback_only(cls, value: list[str]) -> list[str]:
        require_loopback(value, "BusConfig")
        return value

    @model_validator(mode="after")
    def _client_connects(self) -> BusConfig:
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("client mode needs at least one connect endpoint")
        return self

    def to_zenoh(self) -> zenoh.Config:
        """Build the ``zenoh.Config`` (loads and validates ``config_file``)."""
        if self.config_file is not None:
            conf = zenoh.Config.from_file(str(self.config_file))
            explicit = self.model_fields_set
        else:
            conf = zenoh.Config()
            explicit = {"mode", "listen", "connect"}
        if "mode" in explicit:
            conf.insert_json5("mode", json.dumps(self.mode))
        if "listen" in explicit or self.mode == "client":
            conf.insert_json5("listen/endpoints", json.dumps(self.listen if self.mode == "peer" else []))
        if "connect" in explicit:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if self.lowlatency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        check_endpoints(conf, f"zenoh ({self.config_file})" if self.config_file else "zenoh")
        return conf


def open_session(config: BusConfig) -> zenoh.Session:
    """Open a Zenoh session from a :class:`BusConfig` (loopback only)."""
    session = zenoh.open(config.to_zenoh())
    log.info("zenoh session %s open (mode=%s listen=%s connect=%s)",
             session.zid(), config.mode, config.listen, config.connect)
    return session


def free_loopback_port() -> int:
    """An unused TCP port on 127.0.0.1 (for tests and benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Batch:
    """The Zenoh copies of a linked stream's samples, published together.

    :meth:`add` keeps a sample; the sample that comes ``window_ns`` or more
    after the oldest kept one publishes them all as one message, on the
    caller's thread. A stream that goes quiet leaves its last samples to
    :meth:`flush` (``quiet_ns``: only if nothing was added for that long),
    which a :class:`BatchFlusher` calls. The lock only guards the list: no
    thread publishes while holding it, so a low-priority flusher never holds
    up the loop thread that adds (priority inversion), and the flusher only
    takes a batch no sample has joined for a window. (A flusher preempted for
    a whole window between taking a batch and publishing it would publish it
    after the next one; every receiver goes by the samples' stamps.)
    """

    def __init__(self, publisher: zenoh.Publisher, window_ns: int) -> None:
        self._pub = publisher
        self.window_ns = window_ns
        self._items: list[tuple[bytes, bytes]] = []
        self._t_first = self._t_last = 0
        self._lock = threading.Lock()
        self.messages = 0  # batches published
        self.samples = 0  # samples in them

    def add(self, payload: bytes, attachment: bytes, t_ns: int) -> None:
        with self._lock:
            if not self._items:
                self._t_first = t_ns
            self._t_last = t_ns
            self._items.append((payload, attachment))
            items = self._take() if t_ns - self._t_first >= self.window_ns else None
        if items:
            self._publish(items)

    def flush(self, quiet_ns: int = 0) -> None:
        with self._lock:
            items = self._take() if self._items and time.time_ns() - self._t_last >= quiet_ns else None
        if items:
            self._publish(items)

    def _take(self) -> list[tuple[bytes, bytes]]:
        items, self._items = self._items, []
        self.samples += len(items)
        self.messages += 1
        return items

    def _publish(self, items: list[tuple[bytes, bytes]]) -> None:
        payload, attachment = wire.encode_batch(items)
        self._pub.put(payload, attachment=attachment)


class BatchFlusher:
    """A thread that flushes batches whose stream went quiet (every ``period_s``, those no sample joined for a window)."""

    def __init__(self, period_s: float = 0.02) -> None:
        self._batches: list[Batch] = []
        self._stop = threading.Event()
        self._period_s = period_s
        self._thread: threading.Thread | None = None

    def add(self, batch: Batch) -> None:
        self._batches.append(batch)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="batch-flusher", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            for batch in list(self._batches):
                try:
                    batch.flush(batch.window_ns)
                except Exception:  # noqa: BLE001 - a closed publisher must not end the others' flushing
                    log.debug("batch flush failed", exc_info=True)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


class Publisher:
    """Publisher of wire-encoded arrays and JSON messages on one key.

    Create it with :meth:`declare`; the constructor only wraps. With a
    ``link`` (:class:`rtc.transport.local_link.LinkSender`) :meth:`put` sends each
    sample as a datagram to the key's consumer on this host first, then
    publishes it on Zenoh as always: at once, or, with a ``batch_ns`` window
    and a sample the link delivered, in a :class:`Batch` (a sample the link
    could not deliver goes at once, after the batch kept so far).
    """

    def __init__(self, publisher: zenoh.Publisher, link: LinkSender | None = None, batch_ns: int = 0) -> None:
        self._pub = publisher
        self.link = link
        # the link's datagrams are written and sent in compiled code (rtc.transport.native)
        self._outbox = None if link is None else native.LinkOutbox(link.fileno(), link.address)
        self.batch = Batch(publisher, batch_ns) if link is not None and batch_ns > 0 else None
        self._matched = threading.Event()
        self._listener: Any = None

    @classmethod
    def declare(
        cls,
        session: zenoh.Session,
        key: str,
        *,
        priority: zenoh.Priority = zenoh.Priority.REAL_TIME,
        congestion: zenoh.CongestionControl = zenoh.CongestionControl.DROP,
        express: bool = True,
        link: LinkSender | None = None,
        batch_ns: int = 0,
    ) -> Publisher:
        """Declare a publisher with low-latency defaults (see module docstring)."""
        pub = session.declare_publisher(
            key, priority=priority, congestion_control=congestion, express=express
        )
        return cls(pub, link, batch_ns)

    @property
    def key(self) -> str:
        """Key expression published to."""
        return str(self._pub.key_expr)

    @property
    def zenoh(self) -> zenoh.Publisher:
        """The Zenoh publisher itself (for a sender whose Zenoh copies go another way, ``native.Ring``)."""
        return self._pub

    def put(self, array: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int,
            t_aux_ns: int = 0) -> int:
        """Encode and publish an array; return its ``t_publish_ns`` stamp."""
        outbox = self._outbox
        code = None if outbox is None else wire.DTYPE_CODES.get(array.dtype)
        if code is not None and array.flags.c_contiguous and array.ndim <= wire.MAX_NDIM:
            sent, t_publish_ns, length = outbox.send(array, code, frame, t_exposure_ns, t_readout_ns, t_aux_ns)
            payload, attachment = outbox.encoded(length)
            if sent:
                self.link.sent += 1
            linked = sent or self.link.send(attachment, payload)  # not sent: the socket says why
        else:
            t_publish_ns = time.time_ns()
            payload, attachment = wire.encode(array, frame, t_exposure_ns, t_readout_ns, t_publish_ns, t_aux_ns)
            linked = self.link is not None and self.link.send(attachment, payload)
        if linked and self.batch is not None:
            self.batch.add(payload, attachment, t_publish_ns)
            return t_publish_ns
        if self.batch is not None:
            self.batch.flush()  # the stream stays in order
        self._pub.put(payload, attachment=attachment)
        return t_publish_ns

    def put_many(self, arrays: np.ndarray, frames: np.ndarray, t_exposure_ns: np.ndarray, t_readout_ns: np.ndarray,
                 t_aux_ns: np.ndarray, per_message: int = 16) -> None:
        """Publish the rows of ``arrays``, each a sample with its own stamps, on Zenoh in batch messages of at
        most ``per_message`` samples (a batch of one is a plain message; with a link, each row as :meth:`put`
        sends it). The cap keeps each message the size of the loop streams' batches: Zenoh's ``DROP``
        congestion control dropped whole batches of hundreds of samples."""
        if self.link is not None:
            for a, f, e, r, x in zip(arrays, frames, t_exposure_ns, t_readout_ns, t_aux_ns):
                self.put(a, int(f), int(e), int(r), int(x))
            return
        t_publish_ns = time.time_ns()
        items = [wire.encode(a, int(f), int(e), int(r), t_publish_ns, int(x))
                 for a, f, e, r, x in zip(arrays, frames, t_exposure_ns, t_readout_ns, t_aux_ns)]
        for start in range(0, len(items), per_message):
            payload, attachment = wire.encode_batch(items[start:start + per_message])
            self._pub.put(payload, attachment=attachment)

    def put_encoded(self, payload: bytes, attachment: bytes | None) -> None:
        """Publish already-encoded bytes (e.g. replay, or fault injection in tests)."""
        self._pub.put(payload, attachment=attachment)

    def put_json(self, obj: Any) -> None:
        """Publish a JSON message (no attachment)."""
        self._pub.put(wire.encode_json(obj))

    def wait_matched(self, timeout_s: float = 2.0) -> bool:
        """Block until at least one subscriber matches, or ``timeout_s`` passes."""
        if self._listener is None:
            def on_status(status: zenoh.MatchingStatus) -> None:
                if status.matching:
                    self._matched.set()
            self._listener = self._pub.declare_matching_listener(on_status)
        if self._pub.matching_status.matching:
            return True
        return self._matched.wait(timeout_s)

    def close(self) -> None:
        """Publish what is batched, undeclare the publisher."""
        if self.batch is not None:
            self.batch.flush()
        if self._listener is not None:
            self._listener.undeclare()
        self._pub.undeclare()
        if self.link is not None:
            self.link.close()


class Subscription:
    """A live subscription; :attr:`rejects` counts malformed messages."""

    def __init__(self, subscriber: Any, rejects: wire.RejectCounter) -> None:
        self._sub = subscriber
        self.rejects = rejects

    def close(self) -> None:
        """Undeclare the subscriber (once: again does nothing)."""
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.undeclare()


def _call(callback: Callable[..., None], rejects: wire.RejectCounter, *args: Any) -> None:
    try:
        callback(*args)
    except Exception:  # noqa: BLE001 - never let a node's bug kill the zenoh thread
        rejects.count(wire.Reason.CALLBACK_ERROR)
        log.exception("subscriber callback failed")


def subscribe(
    session: zenoh.Session,
    key: str,
    callback: SampleCallback,
    *,
    expect: tuple[Any, tuple[int, ...]] | None = None,
    reject_nonfinite: bool = False,
    rejects: wire.RejectCounter | None = None,
) -> Subscription:
    """Subscribe to wire-encoded arrays; malformed samples are counted, not raised.

    ``callback(sample, None)`` is called for a good sample and
    ``callback(None, reason)`` for a rejected one, after counting it, so that a
    node can e.g. hold its last good command. ``expect`` and
    ``reject_nonfinite`` add checks (see :func:`rtc.transport.wire.decode`).
    """
    counter = rejects if rejects is not None else wire.RejectCounter()

    def on_sample(zs: zenoh.Sample) -> None:
        if zs.kind != zenoh.SampleKind.PUT:
            return
        att = zs.attachment
        key_expr = str(zs.key_expr)
        try:
            parts = wire.split(zs.payload.to_bytes(), None if att is None else att.to_bytes())
        except wire.WireError as exc:
            parts = []
            reject(exc, key_expr)
        for payload, attachment in parts:
            try:
                sample = wire.decode(payload, attachment, expect, key_expr)
                if reject_nonfinite and wire.has_nonfinite(sample.array):
                    raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
            except wire.WireError as exc:
                reject(exc, key_expr)
                continue
            _call(callback, counter, sample, None)

    def reject(exc: wire.WireError, key_expr: str) -> None:
        counter.count(exc.reason)
        log.debug("rejected sample on %s: %s", key_expr, exc)
        _call(callback, counter, None, exc.reason)

    return Subscription(session.declare_subscriber(key, on_sample), counter)


def subscribe_stamps(
    session: zenoh.Session,
    key: str,
    callback: Callable[[np.ndarray, np.ndarray], None],
    *,
    rejects: wire.RejectCounter | None = None,
) -> Subscription:
    """Subscribe to when a stream's samples happened: their frame counters and ``t_aux`` stamps only.

    For a node that needs the stamps of a fast stream, not its arrays (the RTC closes each frame's latency
    chain with the DM state's applied stamp): the headers of each message (one sample or a batch) are read
    and checked in compiled code (:func:`rtc.transport.native.stamps`), the payloads never decoded.
    ``callback(frames, t_aux)`` is called once per message with two int64 arrays (frame counters as the
    int64 of their bits); malformed messages are counted, not passed on.
    """
    counter = rejects if rejects is not None else wire.RejectCounter()
    native.warm_up("stamps")

    def on_sample(zs: zenoh.Sample) -> None:
        if zs.kind != zenoh.SampleKind.PUT or zs.attachment is None:
            if zs.kind == zenoh.SampleKind.PUT:
                counter.count(wire.Reason.BAD_HEADER)
            return
        header = np.frombuffer(zs.attachment.to_bytes(), np.uint8)
        k = header.size // wire.HEADER_SIZE
        frames, t_aux = np.empty(k, np.int64), np.empty(k, np.int64)
        n = native.stamps(header, len(zs.payload), frames, t_aux)
        if n < 0:
            counter.count(native.REASONS[-1 - n])
            return
        _call(callback, counter, frames, t_aux)

    return Subscription(session.declare_subscriber(key, on_sample), counter)


@dataclass(frozen=True)
class JsonMessage:
    """A decoded JSON message and the key it arrived on."""

    key: str
    value: Any


def subscribe_json(
    session: zenoh.Session,
    key: str,
    callback: Callable[[JsonMessage | None, wire.Reason | None], None],
    *,
    rejects: wire.RejectCounter | None = None,
) -> Subscription:
    """Subscribe to JSON messages; undecodable ones are counted as ``BAD_JSON``."""
    counter = rejects if rejects is not None else wire.RejectCounter()

    def on_sample(zs: zenoh.Sample) -> None:
        if zs.kind != zenoh.SampleKind.PUT:
            return
        try:
            value = wire.decode_json(zs.payload.to_bytes())
        except wire.WireError as exc:
            counter.count(exc.reason)
            _call(callback, counter, None, exc.reason)
            return
        _call(callback, counter, JsonMessage(str(zs.key_expr), value), None)

    return Subscription(session.declare_subscriber(key, on_sample), counter)


def announce(session: zenoh.Session, node_name: str, root: str = keys.ROOT) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``<root>/alive/<node_name>``; keep it alive."""
    return session.liveliness().declare_token(keys.alive(node_name, root))


def alive_nodes(session: zenoh.Session, root: str = keys.ROOT, timeout_s: float = 3.0,
                settle_s: float = 0.2) -> list[str]:
    """Names of the nodes whose liveliness token is currently present.

    Two views, joined: a liveliness query (it ends as soon as the router has answered; ``timeout_s`` bounds a
    router too busy to answer) and a liveliness subscriber with history, declared first and read ``settle_s``
    after the query's end. The query alone is not enough: while the router's process was busy (a monitor and
    its page served from it), 3 to 9 queries in 100 came back at once with none or some of the six tokens,
    where the joined views had all six in 300 of 300 (docs/performance.md, "Who is alive").
    """
    prefix = keys.key("alive", root=root) + "/"
    present: dict[str, bool] = {}

    def on_token(sample: zenoh.Sample) -> None:
        present[str(sample.key_expr)] = sample.kind == zenoh.SampleKind.PUT

    watcher = session.liveliness().declare_subscriber(keys.alive("*", root), on_token, history=True)
    try:
        replies = session.liveliness().get(keys.alive("*", root), timeout=timeout_s)
        answered = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        time.sleep(settle_s)
    finally:
        watcher.undeclare()
    seen = {key for key, put in present.items() if put} | {key for key in answered if present.get(key, True)}
    return sorted(key[len(prefix):] for key in seen)


def _answer(query: zenoh.Query, handler: Callable[[str, Any], Any]) -> None:
    """Decode the request, call ``handler``, reply with its JSON (or the error it raised)."""
    qkey = str(query.key_expr)
    try:
        payload = query.payload
        request = wire.decode_json(None if payload is None else payload.to_bytes())
        query.reply(query.key_expr, wire.encode_json(handler(qkey, request)))
    except Exception as exc:  # noqa: BLE001 - report to the caller instead of dying
        log.warning("query on %s failed: %s", qkey, exc)
        query.reply_err(wire.encode_json({"error": f"{type(exc).__name__}: {exc}"}))


def _answer_later(query: zenoh.Query, handler: Callable[[str, Any], Any], t_submit: float) -> None:
    """``_answer`` on a worker's thread: then finalise the query (``Query.drop``: the reply is complete)."""
    key, t_start = str(query.key_expr), time.monotonic()
    try:
        _answer(query, handler)
    finally:
        query.drop()
    t_end = time.monotonic()
    if t_end - t_submit > SLOW_QUERY_S:  # the log says where the time went
        log.warning("query on %s answered after %.2f s: %.2f s queued, %.2f s in the handler",
                    key, t_end - t_submit, t_start - t_submit, t_end - t_start)


def serve_json(session: zenoh.Session, key: str, handler: Callable[[str, Any], Any],
               worker: SerialWorker | None = None) -> Any:
    """Declare a queryable answering JSON with ``handler(query_key, request)``.

    ``request`` is the decoded JSON payload (``None`` if empty). A handler
    exception or an undecodable request is answered with ``reply_err`` holding
    ``{"error": ...}``. Without ``worker`` the handler runs on Zenoh's receive
    thread (keep it short); with one, on the worker's thread, in the order the
    queries came, so a slow handler holds up neither Zenoh's threads nor the
    queryables answered on them. Returns the zenoh ``Queryable`` (keep a
    reference).
    """
    if worker is None:
        return session.declare_queryable(key, lambda query: _answer(query, handler))
    return session.declare_queryable(
        key, lambda query: worker.submit(_answer_later, query, handler, time.monotonic()))


def serve_samples(session: zenoh.Session, key: str, handler: Callable[[wire.Sample], tuple[np.ndarray, int]]) -> Any:
    """Declare a queryable answering array samples: ``handler(sample) -> (array, frame)``, on Zenoh's thread.

    The request is a wire sample (payload and attachment); so is the reply. A request that does not decode,
    or a handler that raises, is answered with ``reply_err`` holding ``{"error": ...}``.
    """
    def on_query(query: zenoh.Query) -> None:
        try:
            payload, attachment = query.payload, query.attachment
            sample = wire.decode(b"" if payload is None else payload.to_bytes(),
                                 None if attachment is None else attachment.to_bytes(), key=str(query.key_expr))
            array, frame = handler(sample)
            body, header = wire.encode(array, frame, sample.t_exposure_ns, sample.t_readout_ns)
            query.reply(query.key_expr, body, attachment=header)
        except Exception as exc:  # noqa: BLE001 - report to the caller instead of dying
            log.warning("query on %s failed: %s", key, exc)
            query.reply_err(wire.encode_json({"error": f"{type(exc).__name__}: {exc}"}))

    return session.declare_queryable(key, on_query)


def query_sample(session: zenoh.Session, key: str, array: np.ndarray, frame: int, timeout_s: float) -> wire.Sample | None:
    """Send ``array`` as a wire sample and return the reply's sample; ``None`` if no queryable answered in time.

    Raises
    ------
    RemoteError
        If the queryable answered with an error.
    """
    body, header = wire.encode(array, frame, 0, 0)
    for reply in session.get(key, payload=body, attachment=header, timeout=timeout_s):
        if reply.ok is not None:
            att = reply.ok.attachment
            return wire.decode(reply.ok.payload.to_bytes(), None if att is None else att.to_bytes(), key=key)
        err = reply.err
        raise RemoteError(f"query {key!r} failed: {err.payload.to_bytes().decode(errors='replace') if err else '?'}")
    return None


SLOW_QUERY_S = 1.0  # a worker's answer later than this is logged with where the time went


class SerialWorker:
    """Calls handed to it run one after the other, in order, on a thread of its own.

    ``priority`` > 0 runs the thread ``SCHED_FIFO`` at that priority where
    permitted (``rtc.transport.sched.set_realtime``). A call that raises is
    logged; the next ones run.
    """

    def __init__(self, name: str, priority: int = 0) -> None:
        self._queue: queue.SimpleQueue[tuple[Callable[..., Any], tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._priority = priority
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        self._queue.put((fn, args))

    def _run(self) -> None:
        sched.set_realtime(self._priority)
        while (item := self._queue.get()) is not None:
            fn, args = item
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - one failed call must not end the others
                log.exception("%s: a queued call failed", self._thread.name)

    def close(self, timeout_s: float = 5.0) -> None:
        """Run what is queued, then stop."""
        self._queue.put(None)
        self._thread.join(timeout_s)


class JsonOutbox:
    """JSON messages published in order by a thread of their own.

    A lossless publisher blocks while a subscriber's transmission queue is
    full (``CongestionControl.BLOCK``): a slow subscriber, a test process
    or a recorder starved of CPU, would hold up whoever publishes. Through an
    outbox the caller only queues the message; nothing it says is lost or
    reordered.
    """

    def __init__(self, publisher: Publisher, name: str) -> None:
        self._publisher = publisher
        self._worker = SerialWorker(name)

    def put_json(self, obj: Any) -> None:
        self._worker.submit(self._publisher.put_json, obj)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until what was queued before this call is published (False: not within ``timeout_s``)."""
        done = threading.Event()
        self._worker.submit(done.set)
        return done.wait(timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Publish what is queued, then stop."""
        self._worker.close(timeout_s)


class RemoteError(RuntimeError):
    """A queryable answered with an error."""


def query_json(session: zenoh.Session, key: str, payload: Any = None, timeout_s: float = 2.0) -> Any:
    """Send a JSON query and return the first reply's decoded JSON.

    Raises
    ------
    TimeoutError
        If no queryable replied within ``timeout_s`` (names the key).
    RemoteError
        If the queryable answered with an error.
    """
    body = None if payload is None else wire.encode_json(payload)
    for reply in session.get(key, payload=body, timeout=timeout_s):
        if reply.ok is not None:
            return wire.decode_json(reply.ok.payload.to_bytes())
        err = reply.err
        detail = err.payload.to_bytes().decode(errors="replace") if err is not None else "?"
        raise RemoteError(f"query {key!r} failed: {detail}")
    raise TimeoutError(f"no reply to query {key!r} within {timeout_s} s")
