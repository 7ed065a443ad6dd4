"""What every node shell shares: its context, its session helpers and a wall-clock pacer.

Frame counters (wire header ``frame``) live in three disjoint ranges so that
any stamp can be traced to its origin: WFS exposures and the loop commands
computed from them count from 0; calibration pokes count from
:data:`CALIBRATION_FRAME0`; DM states not caused by a command (start,
``dm flat``, watchdog) count from :data:`DM_LOCAL_FRAME0`; commands the RTC
sends that no frame caused (the hold of ``loop open``) count from
:data:`RTC_LOCAL_FRAME0`.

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
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh

from rtc.transport import bus, keys, local_link, memory, native, sched, wire
from rtc.transport.inputs import LatestSample, PulledLink, SampleQueue
from rtc.transport.runtime import Clock, RuntimeConfig, batch_window_us, shares_loop_cpu

# on this signal a node writes every thread's stack to its log (faulthandler): the supervisor sends it to a
# node that did not stop on SIGTERM before it kills it, so that the log says where the node was
STACKS_SIGNAL = signal.SIGUSR1

log = logging.getLogger(__name__)

CALIBRATION_FRAME0 = 1 << 48
DM_LOCAL_FRAME0 = 1 << 49
RTC_LOCAL_FRAME0 = 1 << 50


def is_loop_frame(frame: int) -> bool:
    """True for a WFS exposure (or the command computed from it)."""
    return 0 <= frame < CALIBRATION_FRAME0


@dataclass(frozen=True)
class NodeContext:
    """Everything a node is started with (validated at the edge, passed in explicitly).

    What a node builds its device from is not here: the composition root
    (``tools.assembly.nodes``) hands each node its device objects.

    Attributes
    ----------
    runtime : RuntimeConfig
        How the distributed bench runs (clock, bus, node and scheduling settings).
    rate_hz : float
        The loop rate (``loop.rate_hz``): the WFS exposures, the RTC's frames, the clock's ticks.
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

    runtime: RuntimeConfig
    rate_hz: float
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
        return self.runtime.clock is Clock.lockstep

    @property
    def loop_cpus(self) -> set[int] | None:
        """The CPU the loop's compiled threads move to (``runtime.sched.share_loop_cpu``); None: they stay
        where their process runs."""
        if self.lockstep:
            return None
        s = self.runtime.sched
        return sched.loop_cpus(shares_loop_cpu(s, self.rate_hz), s.rtc_cpu)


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
        self._flusher: bus.BatchFlusher | None = None
        self.served: list[str] = []  # keys of the queryables declared through serve()

    @property
    def links(self) -> bool:
        """Whether the loop's hops also go by the local link (real time, ``runtime.bus.local_link``)."""
        return self.ctx.runtime.bus.local_link and not self.ctx.lockstep

    def _link_address(self, key: str) -> bytes:
        return local_link.link_address(self.ctx.runtime.bus.port, key)

    def link_address(self, key: str) -> bytes:
        """The local-link address of ``key`` on this bench (for a consumer that binds it itself)."""
        return self._link_address(key)

    def track(self, handle: Any) -> Any:
        """Close ``handle`` (anything with ``close()``) with the shell; returns it."""
        self._handles.append(handle)
        return handle

    def publisher(self, key: str, lossless: bool = False, link: bool = False) -> bus.Publisher:
        """Loop data drops when congested in real time; lockstep and ``lossless`` streams block.

        ``link``: the samples also go by the key's local link (see :attr:`links`).
        """
        block = lossless or self.ctx.lockstep
        sender = local_link.LinkSender(self._link_address(key)) if link and self.links else None
        pub = bus.Publisher.declare(self.session, key, congestion=zenoh.CongestionControl.BLOCK if block
                                    else zenoh.CongestionControl.DROP, link=sender,
                                    batch_ns=self.batch_ns if sender is not None else 0)
        self._handles.append(pub)
        if pub.batch is not None:
            if self._flusher is None:
                self._flusher = bus.BatchFlusher()
                self._handles.insert(0, self._flusher)  # closed last: after every publisher flushed
            self._flusher.add(pub.batch)
        return pub

    @property
    def batch_ns(self) -> int:
        """The batch window of linked streams' Zenoh copies: ``runtime.bus.batch_us`` where it holds two
        frames or more, else 0 (``rtc.transport.bus.Batch``)."""
        window_ns = batch_window_us(self.ctx.runtime.bus, self.ctx.rate_hz) * 1000
        return window_ns if window_ns >= 2e9 / self.ctx.rate_hz else 0

    def outbox(self, key: str) -> bus.JsonOutbox:
        """A lossless JSON stream whose messages a thread of its own publishes (see ``bus.JsonOutbox``)."""
        outbox = bus.JsonOutbox(self.publisher(key, lossless=True), f"outbox {key}")
        self._handles.append(outbox)
        return outbox

    def subscribe(self, key: str, callback: bus.SampleCallback, **kwargs: Any) -> bus.Subscription:
        sub = bus.subscribe(self.session, key, callback, **kwargs)
        self._handles.append(sub)
        return sub

    def on_node_gone(self, node: str, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (on Zenoh's thread: it must not wait) each time ``node``'s liveliness token goes
        away: its process ended or lost the bus."""
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                callback()

        self._handles.append(self.session.liveliness().declare_subscriber(self.topics.alive(node), on_token))

    def subscribe_stamps(self, key: str, callback: Callable[[np.ndarray, np.ndarray], None]) -> bus.Subscription:
        sub = bus.subscribe_stamps(self.session, key, callback)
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

    def pulled(self, key: str, **kwargs: Any) -> PulledLink:
        """A :class:`PulledLink` of ``key`` (its local link too where :attr:`links`)."""
        sub = PulledLink(self.session, key, self._link_address(key) if self.links else None, **kwargs)
        self._handles.append(sub)
        return sub

    def latest(self, key: str, expect: tuple[Any, tuple[int, ...]] | None = None) -> LatestSample:
        sub = LatestSample(self.session, key, expect)
        self._handles.append(sub)
        return sub

    def worker(self, name: str, priority: int = 0) -> bus.SerialWorker:
        """A thread that runs what it is given in order (e.g. ``serve``'s queries); closed with the shell."""
        worker = bus.SerialWorker(name, priority)
        self._handles.append(worker)
        return worker

    def serve_samples(self, key: str, handler: Callable[[wire.Sample], tuple[Any, int]]) -> None:
        """Answer array-sample queries on ``key`` (``bus.serve_samples``) on Zenoh's receive thread."""
        self._handles.append(bus.serve_samples(self.session, key, handler))
        self.served.append(key)

    def serve(self, key: str, handler: Callable[[str, Any], Any], worker: bus.SerialWorker | None = None) -> None:
        """Answer JSON queries on ``key``: on Zenoh's receive thread, or on ``worker``'s."""
        self._handles.append(bus.serve_json(self.session, key, handler, worker))
        self.served.append(key)

    def close(self) -> None:
        for handle in reversed(self._handles):
            try:
                handle.close() if hasattr(handle, "close") else handle.undeclare()
            except Exception:  # noqa: BLE001 - closing must go on
                log.debug("undeclare failed", exc_info=True)
        self._handles.clear()
        self._flusher = None


def run_node(factory: Callable[[NodeContext, Shell], Node], ctx: NodeContext, stop: threading.Event,
             bus_priority: int = 0, cpu_latency_us: int = -1, built: Callable[[], None] | None = None) -> None:
    """Open the session, build the node, announce it, run it until ``stop``, close everything.

    ``built`` is called once the node is built, before it is announced (e.g. to start tracing what the
    running node allocates, without its start-up).

    ``bus_priority`` > 0 puts zenoh's worker threads (started with the session) at ``SCHED_FIFO``
    of that priority where permitted; ``Shell.bus_sched`` says what they run at. ``cpu_latency_us``
    >= 0 holds that CPU wake-up latency limit while the node runs (:class:`rtc.transport.sched.CpuLatencyRequest`;
    ``Shell.cpu_latency`` says whether it holds).
    """
    with sched.CpuLatencyRequest(cpu_latency_us) as latency:
        _run_node(factory, ctx, stop, bus_priority, latency.describe(), built)


def _run_node(factory: Callable[[NodeContext, Shell], Node], ctx: NodeContext, stop: threading.Event,
              bus_priority: int, cpu_latency: str, built: Callable[[], None] | None = None) -> None:
    if ctx.runtime.bus.local_link and not ctx.lockstep:
        native.warm_up("link")  # the link's compiled path compiles here, not on its first call in the loop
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
    trimmer: memory.Trimmer | None = None
    try:
        node = factory(ctx, shell)
        gc.freeze()  # and so does the node (no collection here: its queues already run)
        if built is not None:
            built()
        trimmer = memory.Trimmer(ctx.runtime.malloc_trim_s, node.name)
        # on a thread of the node's, not Zenoh's: a node's state may wait for a lock its loop thread holds
        # while that thread publishes (rtc.node.frame_path)
        queries = shell.worker(f"{node.name}-queries")
        # the config answer also names every queryable of the node (``ghost topic list``)
        shell.serve(ctx.topics.config(node.name), lambda _k, _r: {**node.describe(), "serves": sorted(shell.served)},
                    worker=queries)
        shell.serve(ctx.topics.state(node.name), lambda _k, _r: {**node.state(), "malloc_trim": trimmer.describe()},
                    worker=queries)
        token = bus.announce(session, node.name, ctx.root)
        log.info("node %s up", node.name)
        node.run(stop)
    finally:
        if token is not None:
            token.undeclare()
        if trimmer is not None:
            trimmer.close()
            log.info("malloc_trim: %s", trimmer.describe())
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

