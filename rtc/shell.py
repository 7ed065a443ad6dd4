"""What every node shell shares: its context, its session helpers and a wall-clock pacer.

Frame counters (wire header ``frame``) live in three disjoint ranges so that
any stamp can be traced to its origin: WFS exposures and the loop commands
computed from them count from 0; calibration pokes count from
:data:`CALIBRATION_FRAME0`; DM states not caused by a command (start,
``dm flat``, watchdog) count from :data:`DM_LOCAL_FRAME0`.

A node is a small class with ``describe()`` (its configuration, served on
``<root>/<node>/config``), ``state()`` (live counters, served on
``<root>/<node>/state``), ``run(stop)`` and ``close()``. :func:`run_node`
opens the session, builds the node, declares the queryables and the
liveliness token ``<root>/alive/<node>`` once the node is ready, runs it
until ``stop`` is set and undeclares everything.
"""
from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import zenoh

from rtc import bus, keys, local_link, sched, wire
from tools.config import BenchConfig
from tools.runtime_config import Clock

log = logging.getLogger(__name__)

CALIBRATION_FRAME0 = 1 << 48
DM_LOCAL_FRAME0 = 1 << 49
BUS_DRAIN_S = 0.02  # a linked queue whose link is silent this long takes Zenoh's own samples


def is_loop_frame(frame: int) -> bool:
    """True for a WFS exposure (or the command computed from it)."""
    return 0 <= frame < CALIBRATION_FRAME0


@dataclass(frozen=True)
class NodeContext:
    """Everything a node is started with (validated at the edge, passed in explicitly).

    Attributes
    ----------
    config : BenchConfig
        The whole bench configuration.
    bus : BusConfig
        How to join the bus (loopback only).
    root : str
        Key-expression root of this bench.
    calibration : Path, optional
        Calibration FITS file (RTC, DM flat, linear camera).
    epoch_ns : int
        Wall-clock origin of the frame counters, ns since the Unix epoch (the
        supervisor passes its start; 0, the Unix epoch itself, keeps nodes
        started separately, e.g. by systemd, on one count across restarts).
    run_s, close_at_s : float, optional
        Lockstep clock only: bench seconds to run, and when to close the loop.
    record : Path, optional
        Recorder only: the recording file.
    """

    config: BenchConfig
    bus: bus.BusConfig = field(default_factory=bus.BusConfig)
    root: str = keys.ROOT
    calibration: Path | None = None
    epoch_ns: int = 0
    run_s: float | None = None
    close_at_s: float | None = None
    record: Path | None = None

    @property
    def topics(self) -> keys.Topics:
        return keys.Topics(self.root)

    @property
    def lockstep(self) -> bool:
        return self.config.runtime.clock is Clock.lockstep


class Node(Protocol):
    name: str

    def describe(self) -> dict[str, Any]: ...

    def state(self) -> dict[str, Any]: ...

    def run(self, stop: threading.Event) -> None: ...

    def close(self) -> None: ...


class Shell:
    """A node's bus handles; everything declared through it is undeclared by :meth:`close`."""

    def __init__(self, ctx: NodeContext, session: zenoh.Session) -> None:
        self.ctx = ctx
        self.session = session
        self.topics = ctx.topics
        self.bus_sched = "other"  # what zenoh's threads run at (set by run_node)
        self.cpu_latency = "system default"  # the CPU wake-up latency limit held (set by run_node)
        self._handles: list[Any] = []

    @property
    def links(self) -> bool:
        """Whether the loop's hops also go by the local link (real time, ``runtime.bus.local_link``)."""
        return self.ctx.config.runtime.bus.local_link and not self.ctx.lockstep

    def _link_address(self, key: str) -> bytes:
        return local_link.link_address(self.ctx.config.runtime.bus.port, key)

    def publisher(self, key: str, lossless: bool = False, link: bool = False) -> bus.Publisher:
        """Loop data drops when congested in real time; lockstep and ``lossless`` streams block.

        ``link``: the samples also go by the key's local link (see :attr:`links`).
        """
        block = lossless or self.ctx.lockstep
        sender = local_link.LinkSender(self._link_address(key)) if link and self.links else None
        pub = bus.Publisher.declare(self.session, key, congestion=zenoh.CongestionControl.BLOCK if block
                                    else zenoh.CongestionControl.DROP, link=sender)
        self._handles.append(pub)
        return pub

    def subscribe(self, key: str, callback: bus.SampleCallback, **kwargs: Any) -> bus.Subscription:
        sub = bus.subscribe(self.session, key, callback, **kwargs)
        self._handles.append(sub)
        return sub

    def subscribe_json(self, key: str, callback: Callable[[bus.JsonMessage | None, Any], None]
                       ) -> bus.Subscription:
        sub = bus.subscribe_json(self.session, key, callback)
        self._handles.append(sub)
        return sub

    def queue(self, key: str, handle: Callable[[wire.Sample, int], None], link: bool = False,
              **kwargs: Any) -> SampleQueue:
        """A :class:`SampleQueue`; ``link``: it also consumes the key's local link (see :attr:`links`)."""
        address = self._link_address(key) if link and self.links else None
        q = SampleQueue(self.session, key, handle, link=address, **kwargs)
        self._handles.append(q)
        return q

    def latest(self, key: str, expect: tuple[Any, tuple[int, ...]] | None = None) -> LatestSample:
        sub = LatestSample(self.session, key, expect)
        self._handles.append(sub)
        return sub

    def serve(self, key: str, handler: Callable[[str, Any], Any]) -> None:
        self._handles.append(bus.serve_json(self.session, key, handler))

    def close(self) -> None:
        for handle in reversed(self._handles):
            try:
                handle.close() if hasattr(handle, "close") else handle.undeclare()
            except Exception:  # noqa: BLE001 - closing must go on
                log.debug("undeclare failed", exc_info=True)
        self._handles.clear()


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
            try:
                sample = wire.decode(zs.payload.to_bytes(), None if att is None else att.to_bytes(), self._expect,
                                     str(zs.key_expr))
                if wire.has_nonfinite(sample.array):
                    raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
                self.sample = sample
                self.received += 1
            except wire.WireError as exc:
                self.rejects.count(exc.reason)
        return self.sample

    def close(self) -> None:
        self._sub.undeclare()


Check = Callable[[wire.Sample], "wire.Reason | None"]


class SampleQueue:
    """The loop's inputs: every sample of a key through a bounded FIFO, the newest one processed.

    A thread of the node blocks on the FIFO, drains whatever else has queued
    meanwhile, decodes and checks every message (rejects are counted, never
    passed on) and hands only the newest good one to ``handle(sample,
    t_receive_ns)``; older good ones are counted as ``superseded``. A node
    that falls behind thus acts on the newest frame or command instead of
    working through a backlog, and the zenoh threads never run node code.

    With a ``link`` address (:mod:`rtc.local_link`) a thread blocks on the
    link instead: it handles the newest good datagram at once, then drains
    the Zenoh subscription (a ring of ``capacity`` samples) off the critical
    path, where the copies of samples the link already brought are dropped
    after reading their header (and so are samples published before the
    newest one it brought: their datagrams were dropped, a full receive
    queue), and any other sample (a publisher with no
    link here: on another host, or injected by a test) is checked and
    handled as above. While the link brings samples, nothing waits on Zenoh,
    so its copies cost no wake-up. When the link has been silent for
    :data:`BUS_DRAIN_S` and Zenoh brought a sample of its own, a second
    thread takes Zenoh's samples as they come, until the link speaks again.
    ``handle`` is never called from both threads at once; ``via_link`` and
    ``via_bus`` count the samples handled from each.

    Parameters
    ----------
    expect, reject_nonfinite
        As for :func:`rtc.bus.subscribe`.
    check : callable(sample) -> Reason or None, optional
        Further checks (e.g. a set of accepted shapes).
    realtime : int
        ``SCHED_FIFO`` priority of the queue threads (0: normal priority); see
        :mod:`rtc.sched`. The loop's queues (RTC frames, DM commands) use it.
    link : bytes, optional
        Local-link address to consume as well; if another process holds it,
        the queue logs a warning and takes the key from Zenoh only.
    """

    def __init__(self, session: zenoh.Session, key: str, handle: Callable[[wire.Sample, int], None], *,
                 expect: tuple[Any, tuple[int, ...]] | None = None, reject_nonfinite: bool = False,
                 check: Check | None = None, capacity: int = 256, realtime: int = 0,
                 link: bytes | None = None) -> None:
        self.session, self.key, self._handle = session, key, handle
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
        if link is not None:
            try:
                self._link = local_link.LinkReceiver(link, timeout_s=BUS_DRAIN_S)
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

    def _from_bus(self, zs: zenoh.Sample) -> wire.Sample | None:
        """A Zenoh sample decoded and checked, unless the link brought it, or a newer one, first.

        Every sample the link did not bring is checked (rejects counted), even one found stale.
        """
        if zs.kind != zenoh.SampleKind.PUT or bus.is_wake(zs):
            return None
        att = zs.attachment
        att = None if att is None else att.to_bytes()
        if not self._claims.claim(att):
            return None  # the link brought this one
        sample = self._decode(zs.payload.to_bytes(), att, str(zs.key_expr))
        if sample is not None and sample.t_publish_ns < self._link_t_publish:
            self.superseded += 1  # its datagram was dropped (a full receive queue) and a newer one came
            return None
        return sample

    def _take_bus(self, zs: zenoh.Sample | None, t_zs: int) -> bool:
        """Handle the newest good one of the Zenoh samples from ``zs`` on (under the lock); True if any."""
        newest, t_receive, good = None, 0, 0
        while zs is not None:
            sample = self._from_bus(zs)
            if sample is not None:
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
        while True:
            datagram = link.recv()  # None when the link was silent for BUS_DRAIN_S
            t_dg = time.time_ns()
            if self._stop.is_set():
                return
            with self._lock:
                newest, t_receive, good = None, 0, 0
                while datagram is not None:
                    if datagram:  # empty: a wake-up
                        payload, att = local_link.split(datagram)
                        if self._claims.claim(att):
                            sample = self._decode(payload, att, self.key)
                            if sample is not None:
                                good += 1
                                newest, t_receive = sample, t_dg
                    datagram = link.try_recv()
                    t_dg = time.time_ns()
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


def run_node(factory: Callable[[NodeContext, Shell], Node], ctx: NodeContext, stop: threading.Event,
             bus_priority: int = 0, cpu_latency_us: int = -1) -> None:
    """Open the session, build the node, announce it, run it until ``stop``, close everything.

    ``bus_priority`` > 0 puts zenoh's worker threads (started with the session) at ``SCHED_FIFO``
    of that priority where permitted; ``Shell.bus_sched`` says what they run at. ``cpu_latency_us``
    >= 0 holds that CPU wake-up latency limit while the node runs (:class:`rtc.sched.CpuLatencyRequest`;
    ``Shell.cpu_latency`` says whether it holds).
    """
    with sched.CpuLatencyRequest(cpu_latency_us) as latency:
        _run_node(factory, ctx, stop, bus_priority, latency.describe())


def _run_node(factory: Callable[[NodeContext, Shell], Node], ctx: NodeContext, stop: threading.Event,
              bus_priority: int, cpu_latency: str) -> None:
    session = bus.open_session(ctx.bus)
    raised = sched.set_threads_realtime(bus_priority)
    # what the imports built lives as long as the process: out of the collector's sight, so that a
    # full collection (milliseconds over the libraries' objects) never stalls a frame
    gc.collect()
    gc.freeze()
    shell = Shell(ctx, session)
    shell.bus_sched = f"fifo:{bus_priority} ({', '.join(raised)})" if raised else "other"
    shell.cpu_latency = cpu_latency
    node: Node | None = None
    token = None
    try:
        node = factory(ctx, shell)
        gc.freeze()  # and so does the node (no collection here: its queues already run)
        shell.serve(ctx.topics.config(node.name), lambda _k, _r: node.describe())
        shell.serve(ctx.topics.state(node.name), lambda _k, _r: node.state())
        token = bus.announce(session, node.name, ctx.root)
        log.info("node %s up", node.name)
        node.run(stop)
    finally:
        if token is not None:
            token.undeclare()
        if node is not None:
            node.close()
        shell.close()
        session.close()


class Pacer:
    """Deadlines ``epoch_ns + k / rate_hz`` on the wall clock; late frames are skipped and counted.

    ``wait`` returns the index k of the next deadline, sleeping until it; if
    the caller is more than one period late, the missed deadlines are
    skipped (a real camera drops frames it cannot read out).
    """

    def __init__(self, rate_hz: float, epoch_ns: int = 0) -> None:
        self.period_ns = int(round(1e9 / rate_hz))
        self.epoch_ns = epoch_ns
        self.last = -1
        self.skipped = 0

    def deadline_ns(self, k: int) -> int:
        return self.epoch_ns + k * self.period_ns

    def wait(self, stop: threading.Event) -> int | None:
        """Index of the next deadline once reached, or None when ``stop`` is set."""
        now = time.time_ns()
        passed = (now - self.epoch_ns) // self.period_ns
        k = max(self.last + 1, passed) if self.last >= 0 else max(passed + 1, 0)
        if self.last >= 0:
            self.skipped += k - self.last - 1
        self.last = k
        while not stop.is_set():
            remaining = self.deadline_ns(k) - time.time_ns()
            if remaining <= 0:
                return k
            time.sleep(min(remaining / 1e9, 0.05))
        return None


def rate_since(count: int, t0_ns: int) -> float:
    """Mean rate (Hz) of ``count`` events since ``t0_ns``."""
    dt = (time.time_ns() - t0_ns) / 1e9
    return count / dt if dt > 0 else 0.0


def finite_or_none(x: float) -> float | None:
    """JSON-safe float (NaN and infinities become null)."""
    return float(x) if math.isfinite(x) else None
