"""The RTC's frame path: a WFS frame in, DM commands out, the latency stamped.

It runs on the queue thread of ``rtc.transport.inputs.SampleQueue``, under
the frame lock: check every frame (shape, dtype, NaN: rejected and counted,
the last good command stays on the DM), act on the newest one only (older
queued frames count as superseded), drop stale ones, ``Pipeline.react`` (the
critical path), publish the command (closed loop), then ``Pipeline.review``
(telemetry and the safety test; a trip opens the loop and sends the flat;
above ``runtime.rtc.residual_max_hz`` on every n-th frame only), stamp the
latency log, publish the per-mode residual. In lockstep it runs
``Pipeline.step`` whole and commands on every frame, exactly as
``LockstepLoop`` applies every result. The DM's ``ghost/dm/state`` closes the
latency chain. Frames the compiled loop handles (``rtc.node.frame_native``)
are reviewed from snapshots on a thread of their own (:meth:`FramePath.native_review`).

Everything the control verbs and the status change or read is here too, and
they take :attr:`FramePath.lock` for it: held only for short, bounded work.
No Zenoh thread ever waits for that lock (the frame thread publishes while
holding it): the DM states take :attr:`FramePath.latency_lock`, and the
status queryable runs on a worker of its own.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from rtc.latency import LatencyLog
from rtc.node import frame_native as fn
from rtc.node.calibration import BusMeasure
from rtc.pipeline import Pipeline, StepResult
from rtc.telemetry import LoopStats
from rtc.transport import bus, sched, wire
from rtc.transport.runtime import RtcNodeConfig
from rtc.transport.shell import CALIBRATION_FRAME0, RTC_LOCAL_FRAME0

FRAME_DTYPES = (np.dtype("<u2"), np.dtype("<f4"))
Event = Callable[..., None]


class FrameLock:
    """The frame lock: reentrant; while the compiled frame loop holds it, another thread asking for it has
    the loop come out first.

    The compiled loop (``rtc.node.frame_native``) holds the lock while it serves, waiting for frames
    included. A thread that takes the lock adds itself to :attr:`wanted`, which the loop reads between
    frames, and :attr:`wake` interrupts the loop's wait; the loop then lets go and, before it takes the
    lock again (:meth:`for_loop`), waits until nobody wants it. Without a compiled loop (:attr:`wake` None)
    this is a plain reentrant lock.

    :attr:`review` guards what the loop itself never touches and its review thread does while the loop
    runs: the safety test's state, the loop's generation and the residual statistics. Whoever holds both
    took the frame lock first: every thread that takes the frame lock (:meth:`__enter__`) takes this one
    right after it, and so does the loop's own thread when it reviews a frame handed over to Python; the
    review thread takes it alone, and the frame lock only with it released.

    :attr:`ceiling` (the loop's ``SCHED_FIFO`` priority, once a real-time loop is attached) is a priority
    ceiling: a thread runs at it from asking for the lock to letting go (``sched.raise_to``), and so does
    a thread in :meth:`reviewing`, so that no thread of the loop's priority preempts a holder the loop
    waits for. (At 5 kHz an ordinary thread reading under the frame lock, the node's state query, once kept
    the loop waiting 158 ms, a DM watchdog trip; the readers no longer take it: ``rtc.node.status``,
    docs/performance.md.)
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cv = threading.Condition(threading.Lock())
        self.wanted = np.zeros(1, np.int64)
        self.wake: Callable[[], None] | None = None
        self._owner: int | None = None
        self._depth = 0
        self._asked = False
        self._reviewing = False  # whether this holder took :attr:`review` too (not the compiled loop)
        self._saved: Any = None  # the holder's own scheduling, back at the release (``ceiling``)
        self.review = threading.RLock()
        self.ceiling = 0

    def __enter__(self) -> FrameLock:
        me = threading.get_ident()
        if self._owner == me:
            self._depth += 1
            return self
        saved = sched.raise_to(self.ceiling)
        asked = self.wake is not None
        if asked:
            with self._cv:
                self.wanted[0] += 1
            self.wake()
        self._lock.acquire()
        self.review.acquire()  # after the frame lock, as the loop's thread takes it in a hand-over (on_frame)
        self._owner, self._depth, self._asked, self._reviewing, self._saved = me, 1, asked, True, saved
        return self

    def __exit__(self, *exc: object) -> None:
        self._depth -= 1
        if self._depth:
            return
        asked, saved = self._asked, self._saved
        self._owner, self._saved = None, None
        if self._reviewing:
            self.review.release()
        self._lock.release()
        if asked:
            with self._cv:
                self.wanted[0] -= 1
                self._cv.notify_all()
        sched.restore(saved)

    @contextmanager
    def reviewing(self) -> Iterator[None]:
        """:attr:`review` alone, at the :attr:`ceiling` (what the telemetry and the status read: the compiled
        loop runs on meanwhile)."""
        with sched.raised(self.ceiling), self.review:
            yield

    @contextmanager
    def for_loop(self) -> Iterator[None]:
        """The compiled loop's way in: once nobody else wants the lock, take it without asking."""
        with self._cv:
            while self.wanted[0] > 0:
                self._cv.wait(0.1)
        self._lock.acquire()
        self._owner, self._depth, self._asked, self._reviewing = threading.get_ident(), 1, False, False
        self._saved = None
        try:
            yield
        finally:
            self.__exit__()


class FramePath:
    """The loop's state in the RTC process and the frame callback.

    Parameters
    ----------
    pipeline : Pipeline
        The control law (swapped by :meth:`swap` after a calibration).
    frame_shape : tuple of int
        WFS frames of another shape are rejected.
    rate_hz : float
        The loop rate.
    settings : RtcNodeConfig
        ``runtime.rtc``: budget, history, settling, residual rate cap.
    lockstep : bool
        Every frame commands, open loop included (the in-process loop's order).
    command, residual : Publisher
        ``dm/command`` and ``rtc/residual``.
    event : callable(name, **fields)
        Publishes an ``rtc/events`` message.
    """

    def __init__(self, pipeline: Pipeline, frame_shape: tuple[int, ...], rate_hz: float, settings: RtcNodeConfig,
                 lockstep: bool, command: bus.Publisher, residual: bus.Publisher, event: Event) -> None:
        self.pipeline = pipeline
        self.frame_shape = tuple(frame_shape)
        self.lockstep = lockstep
        self.latency = LatencyLog(settings.budget, settings.history_frames)
        self.stats = LoopStats(int(round(settings.settle_s * rate_hz)))
        self.residual_every = max(1, int(round(rate_hz / settings.residual_max_hz)))
        self.counts = {"frames": 0, "commands": 0, "stale": 0, "missed": 0, "divergences": 0}
        self.lock = FrameLock()
        self.native: Any = None  # the compiled frame loop (rtc.node.frame_native.RtcNativePath), once attached
        # the latency log's own lock, for the DM states that close its chains on Zenoh's receive thread:
        # that thread must never wait for the frame lock, which the frame thread holds while it publishes
        # on Zenoh (a publication that can need Zenoh's thread: with a slow subscriber the two held each
        # other up, docs/performance.md)
        self.latency_lock = threading.Lock()
        self.last_frame = -1
        self._local_frames = 0
        self.last_dm_state_ns = 0  # when a DM state last arrived (the DM is alive and applying)
        # when the DM last applied, by its own stamp, where the RTC can read it at once (rtc.node.dm_states)
        self.dm_applied_ns: Callable[[], int] = lambda: 0
        self.last_divergence: dict[str, Any] | None = None  # frame and reason of the last self-opening
        self.measure: BusMeasure | None = None  # set while a calibration takes the frames
        self.calibrating = False
        self.t0_ns = time.time_ns()
        self._command = command
        self._residual = residual
        self._event = event

    @property
    def loop_state(self) -> str:
        return "calibrating" if self.calibrating else ("closed" if self.pipeline.closed else "open")

    @property
    def frame_path(self) -> str:
        """Which code handles the frames: ``compiled`` (``rtc.node.frame_native``), ``python``, or ``python
        (handed over)`` by the compiled loop (a calibration, another law or reconstructor, or a law switched
        to before the loop is compiled for it)."""
        if self.native is None:
            return "python"
        pipe = self.pipeline
        compiled = self.measure is None and pipe.compiled and self.native.ready(pipe.law_parts())
        return "compiled" if compiled else "python (handed over)"

    def warm_up(self, bias_adu: float, n: int = 20, pipeline: Pipeline | None = None) -> None:
        """Run the open-loop frame path on a uniform frame before frames arrive (no state changes).

        The first calls of each numpy and BLAS kernel are slow (lazy set-up, cold code); without this
        the first frames of a starting RTC queued up and were superseded.
        """
        frame = np.full(self.frame_shape, bias_adu + 1000.0, dtype=np.uint16)
        pipe = pipeline or self.pipeline
        for _ in range(n):
            pipe.rehearse(frame)
        if self.native is not None and pipe.compiled:  # the compiled loop, for this law (a live switch's)
            self.native.warm_later(pipe.loop_parts(), self.residual_every, pipe.law_parts())

    def check(self, sample: wire.Sample) -> wire.Reason | None:
        """Why a frame is rejected, or None."""
        if sample.shape != self.frame_shape:
            return wire.Reason.SHAPE_MISMATCH
        return None if sample.dtype in FRAME_DTYPES else wire.Reason.DTYPE_MISMATCH

    def on_frame(self, sample: wire.Sample, t_receive: int) -> None:
        """The newest good frame (bad ones were counted by the queue; the DM holds the last command)."""
        if self.measure is not None:
            self.measure.on_frame(sample)
            return
        with self.lock:
            f = sample.frame
            if f <= self.last_frame:
                self.counts["stale"] += 1
                return
            if self.last_frame >= 0:
                self.counts["missed"] += f - self.last_frame - 1
            self.last_frame = f
            t_command = 0
            reviewed = self.lockstep or f % self.residual_every == 0
            if self.lockstep:  # exactly LockstepLoop: every result is applied, trips included
                result = self.pipeline.step(sample.array)
                t_done = time.time_ns()
                t_command = self.send(result.commands, sample, t_done)
            else:  # critical path first, telemetry and the safety test after the command is out
                was_closed = self.pipeline.closed
                commands = self.pipeline.react(sample.array)
                t_done = time.time_ns()
                if was_closed:
                    t_command = self.send(commands, sample, t_done)
                if reviewed:  # above residual_max_hz: every n-th frame
                    with self.lock.review:  # (the compiled loop's review thread may still be finishing)
                        result = self._review(commands, was_closed, f, sample.t_exposure_ns, sample.t_readout_ns)
            with self.latency_lock:
                self.latency.record(f, sample.t_exposure_ns, sample.t_readout_ns, sample.t_publish_ns, t_receive,
                                    t_done, t_command)
            self.counts["frames"] += 1
            if reviewed:
                with self.lock.review:
                    self._reviewed(result, f, sample.t_exposure_ns, sample.t_readout_ns, t_done)

    def _review(self, commands: np.ndarray, was_closed: bool, f: int, t_exposure_ns: int,
                t_readout_ns: int) -> StepResult:
        """The telemetry and the safety test after the command is out; a trip's flat is sent at once."""
        result = self.pipeline.review(commands, was_closed)
        if result.event:
            self._send(result.commands, f, t_exposure_ns, t_readout_ns, time.time_ns())
        return result

    def _reviewed(self, result: StepResult, f: int, t_exposure_ns: int, t_readout_ns: int, t_done: int) -> None:
        """A reviewed frame's telemetry, residual and self-opening."""
        self.stats.add(result.wfe, result.residual, result.closed)
        self._residual.put(result.residual, f, t_exposure_ns, t_readout_ns, t_done)
        if result.event:
            self.counts["divergences"] += 1
            self.last_divergence = {"frame": f, "reason": result.event}
            self.stats.opened()
            self._event("loop_opened", frame=f, reason=result.event, divergence=True)

    def send(self, commands: np.ndarray, sample: wire.Sample, t_done: int) -> int:
        """Publish the commands computed from ``sample``; returns the publish stamp."""
        return self._send(commands, sample.frame, sample.t_exposure_ns, sample.t_readout_ns, t_done)

    def _send(self, commands: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int, t_aux_ns: int) -> int:
        self.counts["commands"] += 1
        if self.native is not None:  # one sender of the stream: the compiled loop's (the caller holds the lock)
            return self.native.emit(commands, frame, t_exposure_ns, t_readout_ns, t_aux_ns)
        return self._command.put(commands, frame, t_exposure_ns, t_readout_ns, t_aux_ns)

    # --- the compiled frame loop (rtc.node.frame_native)
    def attach(self, native: Any) -> None:
        """Hand the frames to the compiled loop ``native``, which from now on drives :meth:`native_turn`."""
        native.warm(self.pipeline.loop_parts(), self.residual_every, self.pipeline.law_parts())
        self.native = native
        self.lock.wake = native.wake
        self.lock.ceiling = native.realtime
        native.start(self.native_turn, self.native_review)

    def native_turn(self, native: Any) -> None:
        """One call of the compiled loop under the frame lock, then what it came back for."""
        with self.lock.for_loop():
            pipe = self.pipeline
            law = pipe.law_parts()
            ready = native.ready(law)  # else serve() would compile for it here, holding the frames meanwhile
            handover = self.measure is not None or not pipe.compiled or not ready
            closed = pipe.closed
            st = native.st
            st[fn.ST_CLOSED] = closed
            st[fn.ST_GENERATION] = pipe.generation
            st[fn.ST_LAST_FRAME] = self.last_frame
            for name, at in fn.COUNTED.items():
                st[at] = self.counts[name]
            handled = int(st[fn.ST_FRAMES])
            why = native.serve(pipe.loop_parts(), self.residual_every, handover, self.lock.wanted,
                               law if ready else ())
            for name, at in fn.COUNTED.items():
                self.counts[name] = int(st[at])
            self.last_frame = int(st[fn.ST_LAST_FRAME])
            if int(st[fn.ST_FRAMES]) != handled:
                pipe.loop_done(int(st[fn.ST_FLIP]), int(st[fn.ST_CLIPPED]), bool(st[fn.ST_DARK]))
            with self.latency_lock:
                self.take_stamps()
            if why == fn.HANDOVER:
                self.on_frame(*native.handed_over())

    def native_review(self, y: np.ndarray, commands: np.ndarray, meta: np.ndarray) -> None:
        """The review of frames the compiled loop handled, from their snapshots (``rtc.node.frame_native.Reviews``,
        on the review thread; one row per frame, oldest first): what :meth:`on_frame` does after the command,
        for all of them at once, the frame lock taken only for a trip. A trip opens the loop only if no
        control verb opened or closed it since that frame; frames after it are not added to the statistics.
        """
        closed = meta[:, fn.RV_CLOSED] != 0
        frames, t_exp, t_read, t_done = (meta[:, c] for c in (fn.RV_FRAME, fn.RV_T_EXP, fn.RV_T_READ, fn.RV_T_DONE))
        with self.lock.review:  # not the frame lock: the loop runs on
            pipe = self.pipeline
            residual, wfe, current, tripped, reason = pipe.review_snapshots(
                y, commands, meta[:, fn.RV_CLIPPED], closed, meta[:, fn.RV_GENERATION])
            counted = len(meta) if tripped < 0 else tripped + 1
            for i in np.flatnonzero(current[:counted]):  # a frame of a generation since ended starts no statistic
                self.stats.add(float(wfe[i]), residual[i], bool(closed[i]) and i != tripped)
        if tripped >= 0:  # first: nothing after this may keep a trip from opening the loop
            self._trip(pipe, int(frames[tripped]), int(t_exp[tripped]), int(t_read[tripped]),
                       int(meta[tripped, fn.RV_GENERATION]), reason)
        self._residual.put_many(residual, frames, t_exp, t_read, t_done)

    def _trip(self, pipe: Pipeline, f: int, t_exposure_ns: int, t_readout_ns: int, generation: int,
              reason: str | None) -> None:
        """Open the loop on the review thread's trip at frame ``f`` and send the flat, unless a control verb
        opened or closed it since that frame."""
        with self.lock:  # the compiled loop comes out; the trip's flat goes as the Python path sends it
            if pipe is not self.pipeline or pipe.generation != generation or not pipe.closed:
                return
            pipe.open(reset=True)
            self._send(pipe.commands, f, t_exposure_ns, t_readout_ns, time.time_ns())
            self.counts["divergences"] += 1
            self.last_divergence = {"frame": f, "reason": reason}
            self.stats.opened()
            self._event("loop_opened", frame=f, reason=reason, divergence=True)

    def take_stamps(self) -> None:
        """The compiled loop's new latency stamps into the log (the caller holds :attr:`latency_lock`)."""
        if self.native is None:
            return
        frames, stamps = self.native.new_stamps()
        if frames.size:
            self.latency.record_many(frames, stamps)

    def local_frame(self) -> int:
        """The next frame counter of a command no WFS frame caused (``RTC_LOCAL_FRAME0`` + n)."""
        self._local_frames += 1
        return RTC_LOCAL_FRAME0 + self._local_frames

    def send_now(self, commands: np.ndarray, frame: int) -> int:
        """Publish commands no frame caused (loop opened, calibration pokes) with this frame counter."""
        if self.native is None:
            return self._command.put(commands, frame, 0, 0, time.time_ns())
        with self.lock:  # the compiled loop is the stream's one sender: it is out while this one sends
            return self.native.emit(commands, frame, 0, 0, time.time_ns())

    def on_dm_states(self, frames: np.ndarray, t_applied: np.ndarray) -> None:
        """DM states (frame counters and applied stamps, ``bus.subscribe_stamps``): the applied stamp of a
        loop command closes its latency chain."""
        self.last_dm_state_ns = time.time_ns()
        loop = (frames >= 0) & (frames < CALIBRATION_FRAME0)  # is_loop_frame
        with self.latency_lock:  # not the frame lock: this runs on Zenoh's thread (see ``latency_lock``)
            self.take_stamps()  # the compiled loop's frames, whose commands these may be
            self.latency.applied_many(frames[loop], t_applied[loop])

    @contextmanager
    def latency_reading(self) -> Iterator[None]:
        """:attr:`latency_lock` for a reader (the status, the telemetry), at the frame lock's ceiling: the
        frame thread takes this lock each time the compiled loop comes back, and Zenoh's thread for every
        batch of DM states. An ordinary state query holding it while preempted kept the loop's commands from
        the DM for 118 ms at 5 kHz (its handler took 5 s), a DM watchdog trip."""
        with sched.raised(self.lock.ceiling), self.latency_lock:
            yield

    def live_counts(self) -> tuple[dict[str, int], int]:
        """The loop's counters and last frame now, without the frame lock: while the compiled loop serves,
        its own (``st``), which it copies into :attr:`counts` only when it comes back; in the Python path,
        :attr:`counts` (``st`` is at most a frame behind them there)."""
        counts, last = dict(self.counts), self.last_frame
        native = self.native
        if native is not None:
            st = native.st
            for name, at in fn.COUNTED.items():
                counts[name] = max(counts[name], int(st[at]))
            last = max(last, int(st[fn.ST_LAST_FRAME]))
        return counts, last

    def reset(self) -> None:
        """Counters and latency back to zero (the caller holds :attr:`lock`; reject counts are cumulative)."""
        with self.latency_lock:
            self.latency.reset()
        self.counts = dict.fromkeys(self.counts, 0)
        if self.native is not None:  # the loop is out of serve (the lock): its own counters too
            for at in fn.COUNTED.values():
                self.native.st[at] = 0
        self.t0_ns = time.time_ns()
