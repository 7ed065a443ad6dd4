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
latency chain.

Everything the control verbs and the status change or read is here too, and
they take :attr:`FramePath.lock` for it: held only for short, bounded work.
No Zenoh thread ever waits for that lock (the frame thread publishes while
holding it): the DM states take :attr:`FramePath.latency_lock`, and the
status queryable runs on a worker of its own.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rtc.latency import LatencyLog
from rtc.node.calibration import BusMeasure
from rtc.pipeline import Pipeline
from rtc.telemetry import LoopStats
from rtc.transport import bus, wire
from rtc.transport.runtime import RtcNodeConfig
from rtc.transport.shell import CALIBRATION_FRAME0, RTC_LOCAL_FRAME0

FRAME_DTYPES = (np.dtype("<u2"), np.dtype("<f4"))
Event = Callable[..., None]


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
        self.lock = threading.RLock()
        # the latency log's own lock, for the DM states that close its chains on Zenoh's receive thread:
        # that thread must never wait for the frame lock, which the frame thread holds while it publishes
        # on Zenoh (a publication that can need Zenoh's thread: with a slow subscriber the two held each
        # other up, docs/performance.md)
        self.latency_lock = threading.Lock()
        self.last_frame = -1
        self._local_frames = 0
        self.last_dm_state_ns = 0  # when a DM state last arrived (the DM is alive and applying)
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

    def warm_up(self, bias_adu: float, n: int = 20, pipeline: Pipeline | None = None) -> None:
        """Run the open-loop frame path on a uniform frame before frames arrive (no state changes).

        The first calls of each numpy and BLAS kernel are slow (lazy set-up, cold code); without this
        the first frames of a starting RTC queued up and were superseded.
        """
        frame = np.full(self.frame_shape, bias_adu + 1000.0, dtype=np.uint16)
        for _ in range(n):
            (pipeline or self.pipeline).rehearse(frame)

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
                    result = self.pipeline.review(commands, was_closed)
                    if result.event:
                        self.send(result.commands, sample, time.time_ns())
            with self.latency_lock:
                self.latency.record(f, sample.t_exposure_ns, sample.t_readout_ns, sample.t_publish_ns, t_receive,
                                    t_done, t_command)
            self.counts["frames"] += 1
            if not reviewed:
                return
            self.stats.add(result.wfe, result.residual, result.closed)
            self._residual.put(result.residual, f, sample.t_exposure_ns, sample.t_readout_ns, t_done)
            if result.event:
                self.counts["divergences"] += 1
                self.last_divergence = {"frame": f, "reason": result.event}
                self.stats.opened()
                self._event("loop_opened", frame=f, reason=result.event, divergence=True)

    def send(self, commands: np.ndarray, sample: wire.Sample, t_done: int) -> int:
        """Publish the commands computed from ``sample``; returns the publish stamp."""
        self.counts["commands"] += 1
        return self._command.put(commands, sample.frame, sample.t_exposure_ns, sample.t_readout_ns, t_done)

    def local_frame(self) -> int:
        """The next frame counter of a command no WFS frame caused (``RTC_LOCAL_FRAME0`` + n)."""
        self._local_frames += 1
        return RTC_LOCAL_FRAME0 + self._local_frames

    def send_now(self, commands: np.ndarray, frame: int) -> int:
        """Publish commands no frame caused (loop opened, calibration pokes) with this frame counter."""
        return self._command.put(commands, frame, 0, 0, time.time_ns())

    def on_dm_states(self, frames: np.ndarray, t_applied: np.ndarray) -> None:
        """DM states (frame counters and applied stamps, ``bus.subscribe_stamps``): the applied stamp of a
        loop command closes its latency chain."""
        self.last_dm_state_ns = time.time_ns()
        loop = (frames >= 0) & (frames < CALIBRATION_FRAME0)  # is_loop_frame
        with self.latency_lock:  # not the frame lock: this runs on Zenoh's thread (see ``latency_lock``)
            self.latency.applied_many(frames[loop], t_applied[loop])

    def reset(self) -> None:
        """Counters and latency back to zero (the caller holds :attr:`lock`; reject counts are cumulative)."""
        with self.latency_lock:
            self.latency.reset()
        self.counts = dict.fromkeys(self.counts, 0)
        self.t0_ns = time.time_ns()
