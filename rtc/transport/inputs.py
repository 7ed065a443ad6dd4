"""A node's inputs: the newest sample of a stream on demand, and the loop's sample queues.

:class:`LatestSample` keeps the newest sample of a fast stream for a node
that samples it slowly; :class:`SampleQueue` feeds the loop's critical
path (the RTC's frames, the DM's commands) from Zenoh and, on one host,
from the key's local link (:mod:`rtc.transport.local_link`).
"""
from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from rtc.transport import bus, local_link, native, sched, wire

log = logging.getLogger(__name__)
BUS_DRAIN_S = 0.02  # a linked queue whose link is silent this long takes Zenoh's own samples


class LatestSample:
    """The newest sample of a stream, pulled when the node needs it.

    A one-slot zenoh ring channel keeps only the newest message, so a node
    that samples a fast stream slowly (the science camera reading the 350 Hz
    SLM) does no Python work per message. ``latest()`` decodes what arrived
    since the last call and returns the newest good sample (or the previous
    one if none); rejects are counted.
    """

    def __init__(self, session: zenoh.Session, key: str, expect: tuple[Any, tuple[int, ...]] | None = None) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self._expect = expect
        self.rejects = wire.RejectCounter()
        self.sample: wire.Sample | None = None
        self.received = 0

    def latest(self) -> wire.Sample | None:
        zs = self._sub.try_recv()
        if zs is not None and zs.kind == zenoh.SampleKind.PUT:
            att = zs.attachment
            try:  # of a batch, the newest sample is the last
                payload, att = wire.split(zs.payload.to_bytes(), None if att is None else att.to_bytes())[-1]
                sample = wire.decode(payload, att, self._expect, str(zs.key_expr))
                if wire.has_nonfinite(sample.array):
                    raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
                self.sample = sample
                self.received += 1
            except wire.WireError as exc:
                self.rejects.count(exc.reason)
        return self.sample

    def close(self) -> None:
        self._sub.undeclare()


def claim_taken(claims: local_link.Claims, inbox: native.LinkInbox, n_ids: int, row: int) -> bool:
    """Claim the identity of every datagram the last ``inbox.take`` read; whether the one it kept (``row``,
    -1: none) is claimed now (False: its Zenoh copy was handled first)."""
    kept = None if row < 0 else inbox.kept_identity()
    fresh = False
    for i in range(n_ids):
        identity = native.identity(inbox.ids, i)
        if claims.claim_identity(identity) and identity == kept:
            fresh = True
    return fresh


class PulledLink:
    """The newest sample of a linked stream, taken by the consumer's own thread when it needs it.

    For a node that needs a fast stream's newest sample at moments of its
    own (the WFS camera needs the DM's state as each exposure starts): no
    thread wakes per sample. :meth:`latest` reads every datagram the key's
    local link queued since the last call, then Zenoh's copies (a ring of
    ``capacity`` messages; those the link brought are dropped after reading
    their header, :class:`rtc.transport.local_link.Claims`), so samples only
    Zenoh carries (a producer on another host, or no link here) arrive too.
    Every sample is decoded and checked (rejects counted); the newest good
    one by publish stamp is kept, and the older good ones count as ``superseded``.
    """

    def __init__(self, session: zenoh.Session, key: str, link: bytes | None, *,
                 expect: tuple[Any, tuple[int, ...]] | None = None, reject_nonfinite: bool = False,
                 capacity: int = 64) -> None:
        self.key = key
        self._expect, self._nonfinite = expect, reject_nonfinite
        self.rejects = wire.RejectCounter()
        self.sample: wire.Sample | None = None
        self.superseded = self.via_link = self.via_bus = 0
        self._claims = local_link.Claims()
        self._link: local_link.LinkReceiver | None = None
        self._inbox: native.LinkInbox | None = None
        if link is not None:
            try:
                self._link = local_link.LinkReceiver(link)
                self._inbox = native.LinkInbox(self._link.fileno(), expect, reject_nonfinite, key)
                native.warm_up("link")  # compiled (or loaded) here, not at the first take of a running loop
            except local_link.LinkBusy as exc:
                log.warning("%s: %s comes by Zenoh only", exc, key)
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))

    @property
    def linked(self) -> bool:
        return self._link is not None

    def _take(self, payload: bytes | memoryview, attachment: bytes | None) -> bool:
        if not self._claims.claim(attachment):
            return False
        try:
            sample = wire.decode(payload, attachment, self._expect, self.key)
            if self._nonfinite and wire.has_nonfinite(sample.array):
                raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
        except wire.WireError as exc:
            self.rejects.count(exc.reason)
            return False
        if self.sample is not None and sample.t_publish_ns <= self.sample.t_publish_ns:
            self.superseded += 1  # older than the one kept (its datagram was dropped, a full queue)
            return False
        self.sample = sample
        return True

    def _take_link(self, inbox: native.LinkInbox) -> int:
        """Every datagram the link queued, checked in compiled code; how many good ones were newer."""
        _received, n_ids, good, row, _t, _woken = inbox.take(False)
        if _received == 0:
            return 0
        for reason in inbox.rejected():
            self.rejects.count(reason)
        if not claim_taken(self._claims, inbox, n_ids, row):  # every identity is claimed, the kept one's first
            return 0
        if self.sample is not None and inbox.kept_identity()[1] <= self.sample.t_publish_ns:
            self.superseded += good
            return 0
        self.sample = inbox.sample(row)
        self.via_link += good
        return good

    def latest(self) -> wire.Sample | None:
        """The newest good sample so far (None before the first)."""
        newer = 0
        if self._inbox is not None:
            newer = self._take_link(self._inbox)
        while (zs := self._sub.try_recv()) is not None:
            if zs.kind != zenoh.SampleKind.PUT:
                continue
            att = zs.attachment
            try:
                parts = wire.split(zs.payload.to_bytes(), None if att is None else att.to_bytes())
            except wire.WireError as exc:
                self.rejects.count(exc.reason)
                continue
            for payload, header in parts:
                if self._take(payload, header):
                    self.via_bus += 1
                    newer += 1
        self.superseded += max(0, newer - 1)
        return self.sample

    def close(self) -> None:
        self._sub.undeclare()
        if self._link is not None:
            self._link.close()


Check = Callable[[wire.Sample], "wire.Reason | None"]


def poll_lead_ns(poll_us: int, period_ns: int, max_fraction: float, min_lead_us: int = 0) -> int:
    """How long before a sample is due a compiled frame path busy-waits for it (``rtc.node.frame_native``,
    ``devices.nodes.dm_native``): ``poll_us``, at most ``max_fraction`` of a period; 0 (block) if that is
    0 or under ``min_lead_us``."""
    lead_ns = min(poll_us * 1000, int(max_fraction * period_ns))
    return lead_ns if lead_ns > 0 and lead_ns >= min_lead_us * 1000 else 0


class SampleQueue:
    """The loop's inputs: every sample of a key through a bounded FIFO, the newest one processed.

    A thread of the node blocks on the FIFO, drains whatever else has queued
    meanwhile, decodes and checks every message (rejects are counted, never
    passed on) and hands only the newest good one to ``handle(sample,
    t_receive_ns)``; older good ones are counted as ``superseded``. A node
    that falls behind thus acts on the newest frame or command instead of
    working through a backlog, and the zenoh threads never run node code.

    With a ``link`` address (:mod:`rtc.transport.local_link`) a thread blocks on the
    link instead: it handles the newest good datagram at once, then drains
    the Zenoh subscription (a ring of ``capacity`` samples) off the critical
    path, where the copies of samples the link already brought are dropped
    after reading their header, and any other sample (a publisher with no
    link here: on another host, or injected by a test) is checked and
    handled as above; one published before the newest the link brought
    (its datagram was dropped, a full receive queue) is checked, then
    counted as superseded. While the link brings samples, nothing waits on Zenoh,
    so its copies cost no wake-up. When the link has been silent for
    :data:`BUS_DRAIN_S` and Zenoh brought a sample of its own, a second
    thread takes Zenoh's samples as they come, until the link speaks again.
    ``handle`` is never called from both threads at once; ``via_link`` and
    ``via_bus`` count the samples handled from each.

    Parameters
    ----------
    expect, reject_nonfinite
        As for :func:`rtc.transport.bus.subscribe`.
    check : callable(sample) -> Reason or None, optional
        Further checks (e.g. a set of accepted shapes).
    realtime : int
        ``SCHED_FIFO`` priority of the queue threads (0: normal priority); see
        :mod:`rtc.transport.sched`. The loop's queues (RTC frames, DM commands, the WFS's DM states) use it.
    link : bytes, optional
        Local-link address to consume as well; if another process holds it,
        the queue logs a warning and takes the key from Zenoh only.
    """

    def __init__(self, session: zenoh.Session, key: str, handle: Callable[[wire.Sample, int], None], *,
                 expect: tuple[Any, tuple[int, ...]] | None = None, reject_nonfinite: bool = False,
                 check: Check | None = None, capacity: int = 256, realtime: int = 0,
                 link: bytes | None = None) -> None:
        self.session, self.key, self._handle = session, key, handle
        self.polled = 0  # samples caught busy-waiting: a Python queue blocks (the compiled paths poll)
        self.queued_at_start = 0  # samples dropped unread at the start: none, a queue takes them from its first
        self._realtime = realtime
        self.policy = "other"
        self._expect, self._nonfinite, self._check = expect, reject_nonfinite, check
        self.rejects = wire.RejectCounter()
        self.superseded = 0
        self.via_bus = 0
        self.via_link = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()  # claims, counters and handle: one thread at a time
        self._claims = local_link.Claims()
        self._link_t_publish = 0  # publish stamp of the newest sample the link brought
        self._link: local_link.LinkReceiver | None = None
        self._inbox: native.LinkInbox | None = None
        if link is not None:
            try:
                self._link = local_link.LinkReceiver(link, timeout_s=BUS_DRAIN_S)
                self._inbox = native.LinkInbox(self._link.fileno(), expect, reject_nonfinite, key)
                native.warm_up("link")  # compiled (or loaded) here, not at the first take of a running loop
            except local_link.LinkBusy as exc:
                log.warning("%s: %s comes by Zenoh only", exc, key)
        # without a link Zenoh's thread always takes samples as they come; with one, only while it is silent
        self._by_bus = threading.Event()
        if self._link is None:
            self._by_bus.set()
        channel = zenoh.handlers.FifoChannel if self._link is None else zenoh.handlers.RingChannel
        self._sub = session.declare_subscriber(key, channel(capacity))
        self._threads = [threading.Thread(target=self._run, name=f"queue {key}", daemon=True)]
        if self._link is not None:
            self._threads.append(threading.Thread(target=self._run_link, args=(self._link,),
                                                 name=f"link {key}", daemon=True))
        for thread in self._threads:
            thread.start()

    @property
    def linked(self) -> bool:
        """Whether this queue consumes its local link."""
        return self._link is not None

    @property
    def by_bus(self) -> bool:
        """Whether a thread takes Zenoh's samples as they come (no link, or a silent one)."""
        return self._by_bus.is_set()

    def _decode(self, payload: bytes | memoryview, attachment: bytes | None, key: str) -> wire.Sample | None:
        try:
            sample = wire.decode(payload, attachment, self._expect, key)
            if self._nonfinite and wire.has_nonfinite(sample.array):
                raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
            reason = self._check(sample) if self._check is not None else None
            if reason is not None:
                raise wire.WireError(reason)
            return sample
        except wire.WireError as exc:
            self.rejects.count(exc.reason)
            return None

    def _deliver(self, sample: wire.Sample, t_receive: int, older: int) -> None:
        self.superseded += older
        try:
            self._handle(sample, t_receive)
        except Exception:  # noqa: BLE001 - a bug in one frame must not stop the loop
            self.rejects.count(wire.Reason.CALLBACK_ERROR)
            log.exception("handling a sample of %s failed", self.key)

    def _start_thread(self) -> None:
        if self._realtime:
            sched.set_realtime(self._realtime)
        self.policy = sched.policy()

    def _from_bus(self, zs: zenoh.Sample) -> list[wire.Sample]:
        """A Zenoh message's samples decoded and checked, but those the link brought, or a newer one, first.

        Every sample the link did not bring is checked (rejects counted), even one found stale.
        """
        if zs.kind != zenoh.SampleKind.PUT or bus.is_wake(zs):
            return []
        att = zs.attachment
        try:
            parts = wire.split(zs.payload.to_bytes(), None if att is None else att.to_bytes())
        except wire.WireError as exc:
            self.rejects.count(exc.reason)
            return []
        samples = []
        for payload, header in parts:
            if not self._claims.claim(header):
                continue  # the link brought this one
            sample = self._decode(payload, header, str(zs.key_expr))
            if sample is not None and sample.t_publish_ns < self._link_t_publish:
                self.superseded += 1  # its datagram was dropped (a full receive queue) and a newer one came
                continue
            if sample is not None:
                samples.append(sample)
        return samples

    def _take_bus(self, zs: zenoh.Sample | None, t_zs: int) -> bool:
        """Handle the newest good one of the Zenoh samples from ``zs`` on (under the lock); True if any."""
        newest, t_receive, good = None, 0, 0
        while zs is not None:
            for sample in self._from_bus(zs):
                good += 1
                newest, t_receive = sample, t_zs
            zs = self._sub.try_recv()
            t_zs = time.time_ns()
        if newest is not None:
            self.via_bus += 1
            self._deliver(newest, t_receive, good - 1)
        return newest is not None

    def _run(self) -> None:
        self._start_thread()
        while True:
            self._by_bus.wait()
            if self._stop.is_set():
                return
            zs = self._sub.recv()
            t_zs = time.time_ns()
            if self._stop.is_set():
                return
            with self._lock:
                self._take_bus(zs, t_zs)

    def _run_link(self, link: local_link.LinkReceiver) -> None:
        self._start_thread()
        inbox = self._inbox
        assert inbox is not None
        while True:
            received, n_ids, good, row, t_receive, _woken = inbox.take(True)  # nothing if silent BUS_DRAIN_S
            if self._stop.is_set():
                return
            with self._lock:
                newest = None
                if received:
                    for reason in inbox.rejected():
                        self.rejects.count(reason)
                    if claim_taken(self._claims, inbox, n_ids, row):
                        sample = inbox.sample(row)
                        reason = self._check(sample) if self._check is not None else None
                        if reason is not None:
                            self.rejects.count(reason)
                        else:
                            newest = sample
                if newest is not None:
                    self._by_bus.clear()
                    self._link_t_publish = newest.t_publish_ns
                    self.via_link += 1
                    self._deliver(newest, t_receive, good - 1)
                # off the critical path: Zenoh's copies (dropped unread) and samples only Zenoh brought
                if self._take_bus(self._sub.try_recv(), time.time_ns()) and newest is None:
                    self._by_bus.set()

    def close(self) -> None:
        """Stop the threads (woken by an empty, session-local message or datagram) and undeclare."""
        self._stop.set()
        self._by_bus.set()
        bus.wake_receiver(self.session, self.key)
        if self._link is not None:
            self._link.wake()
        for thread in self._threads:
            thread.join(2.0)
        if not any(thread.is_alive() for thread in self._threads):
            self._sub.undeclare()
            if self._link is not None:
                self._link.close()



class Forwarder:
    """Samples only Zenoh brings, forwarded as datagrams to a second socket of a compiled consumer's.

    A compiled consumer (``devices.nodes.dm_native``, ``devices.nodes.wfs_native``, both ``rtc.transport.native``) reads its link's
    socket, where its producers on this host send, and :attr:`address`, bound here. Zenoh's copies of what
    the link brought are dropped by identity (the consumer writes the identities it received into
    ``id_ring``); anything else Zenoh brings (a producer on another host, a test's injection, or a copy
    that came before its datagram was read) is forwarded as it came, so that the consumer checks and counts
    it like the rest, and takes it only if it is newer than what it applied. Batches that do not split are
    counted in ``rejects``.
    """

    def __init__(self, session, key: str, link: bytes, id_ring: np.ndarray, capacity: int = 256) -> None:
        self.session, self.key, self.id_ring = session, key, id_ring
        self.address = link + b":zenoh"
        self.rejects = wire.RejectCounter()
        self.forwarded = 0
        native.warm_up("unseen")
        self._fresh = np.zeros(256, np.bool_)
        self.inbox = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.inbox.bind(self.address)  # the consumer reads it (fileno)
        self.inbox.setblocking(False)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"queue {key}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            zs = self._sub.recv()
            if self._stop.is_set():
                return
            if zs.kind != zenoh.SampleKind.PUT or bus.is_wake(zs):
                continue
            att = None if zs.attachment is None else zs.attachment.to_bytes()
            fresh = None  # per sample of the message: not brought by the link (None: all, unchecked)
            if att is not None and len(att) % wire.HEADER_SIZE == 0 and len(att) // wire.HEADER_SIZE <= len(self._fresh):
                if native.unseen(np.frombuffer(att, np.uint8), self.id_ring, self._fresh) == 0:
                    continue  # Zenoh's copies of what the link brought: the usual message, dropped unread
                fresh = self._fresh
            try:
                parts = wire.split(zs.payload.to_bytes(), att)
            except wire.WireError as exc:
                self.rejects.count(exc.reason)
                continue
            for i, (payload, header) in enumerate(parts):
                if header is None or len(header) != wire.HEADER_SIZE:
                    self.rejects.count(wire.Reason.BAD_HEADER)  # as wire.decode finds it (no header to forward)
                    continue
                if fresh is not None and not fresh[i]:
                    continue  # the link brought it
                try:
                    self._sock.sendto(header + bytes(payload), self.address)
                    self.forwarded += 1
                except OSError:
                    log.debug("could not forward a sample of %s", self.key, exc_info=True)

    def close(self) -> None:
        self._stop.set()
        bus.wake_receiver(self.session, self.key)
        self._thread.join(2.0)
        if not self._thread.is_alive():
            self._sub.undeclare()
        self._sock.close()
        self.inbox.close()

