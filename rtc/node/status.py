"""What the RTC says about its loop: the status (``rtc/control/status``, ``rtc/state``) and the telemetry.

One model: :meth:`Reporter.loop` is what both say about the loop (its state,
settings, counters, rejects and overruns). Neither takes the frame lock, so
the compiled frame loop serves on while they read: the counters are the
loop's live ones (``FramePath.live_counts``), the statistics are read under
the review's lock and the latency under the latency log's own, both at the
loop's priority (``FrameLock.reviewing``, ``FramePath.latency_reading``). At 5 kHz the telemetry under the
frame lock took the loop out of its frames for 5-37 ms ten times a second,
and a state query once for 158 ms, a DM watchdog trip (docs/performance.md).
The counters and the overruns of a report are those of the same frames
(:data:`SNAPSHOT_TRIES`); its other figures may be a frame apart. The
status adds the rest of the node's state and the latency of every frame kept;
the telemetry (``rtc/telemetry`` at ``runtime.rtc.telemetry_hz``) adds the
residual of the last window (and once a second the per-mode RMS of that
second, :data:`MODES_PERIOD_NS`) and the latency of the last second, and the new
rows of raw stamps go out on ``rtc/latency``. Overrun and reject events are
aggregated: at most one of each per second on ``rtc/events``. Percentiles
are computed after the locks are released.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rtc.latency import STAMPS, summarise_stamps
from rtc.node.control import ControlVerbs, describe_modal_gains
from rtc.node.frame_path import Event, FramePath
from rtc.transport import bus, sched
from rtc.transport.inputs import SampleQueue
from rtc.transport.runtime import RtcNodeConfig
from rtc.transport.shell import rate_since

EVENT_PERIOD_NS = 1_000_000_000  # overrun and reject events: at most one of each per second
FINAL_AFTER_NS = 20_000_000  # latency rows this old have all their stamps (the DM's applied one came)
# the per-mode residual RMS goes in one telemetry message a second, over that second (an empty list in the
# others): JSON-encoding its n_modes floats holds the GIL for about a millisecond, which a loop thread that
# needs Python then waits through (docs/performance.md)
MODES_PERIOD_NS = 1_000_000_000
# the loop's counters and its latency log read without the frame lock: every frame handled is in both (its
# stamps first, then its count), so a report takes both again while they disagree, this many times at most
SNAPSHOT_TRIES = 5


class Reporter:
    """Status and telemetry of the RTC node.

    Parameters
    ----------
    path : FramePath
        The loop.
    control : ControlVerbs
        The calibration in force.
    frames : SampleQueue or rtc.node.frame_native.RtcNativePath
        The WFS frames' queue (superseded, rejects, which way they came).
    settings : RtcNodeConfig
        ``runtime.rtc``: the budget.
    rate_hz : float
        The loop rate: one second of frames is the telemetry's latency window.
    telemetry, latency : Publisher
        ``rtc/telemetry`` and ``rtc/latency``.
    event : callable(name, **fields)
        Publishes an ``rtc/events`` message.
    shell_state : callable() -> dict
        The process's scheduling as the shell knows it (``bus_sched``, ``cpu_latency``).
    """

    def __init__(self, path: FramePath, control: ControlVerbs, frames: SampleQueue, settings: RtcNodeConfig,
                 rate_hz: float, telemetry: bus.Publisher, latency: bus.Publisher, event: Event,
                 shell_state: Callable[[], dict[str, Any]]) -> None:
        self.path, self.control, self.frames = path, control, frames
        self.settings = settings
        self.window = max(1, int(rate_hz))
        self._telemetry, self._latency = telemetry, latency
        self._event = event
        self._shell_state = shell_state
        self._last_rows = 0
        self._reported = {"overruns": 0, "rejects": 0}
        self._reported_ns = 0
        self._modes_ns = 0
        summarise_stamps(np.zeros((1, len(STAMPS)), np.int64))  # its kernel loads (or compiles) here, not in a run

    def reset(self) -> None:
        """After the loop's counters were reset (the caller holds the frame lock)."""
        with self.path.latency_reading():
            self._last_rows = 0
        self._reported["overruns"] = 0

    def loop(self) -> dict[str, Any]:
        """What status and telemetry both say about the loop (no lock needed: see the module docstring)."""
        p = self.path
        c = p.pipeline.config
        with p.latency_reading():  # the counters and the overruns of the same frames
            for _ in range(SNAPSHOT_TRIES):  # a frame handled between the two reads: read both again
                p.take_stamps()
                counts, last_frame = p.live_counts()
                if counts["frames"] == p.latency.n_recorded:
                    break
            overruns = dict(p.latency.overruns)
        return {"loop": p.loop_state, "frame": last_frame, "gain": c.gain, "leak": c.leak, "n_modes": c.n_modes,
                "controller": c.controller, **counts, "rejected": self.frames.rejects.as_dict(), "overruns": overruns}

    def status(self) -> dict[str, Any]:
        """The whole state of the node: the loop, the law, rates, residuals, scheduling, latency."""
        p = self.path
        loop = self.loop()
        c = p.pipeline.config
        with p.lock.reviewing():  # the statistics and the law's state: the review's, the loop serves on
            describe = getattr(p.pipeline, "describe", None)
            law_state = describe() if callable(describe) else None
            residuals = {"wfe_ol": p.stats.ol.mean, "wfe_cl": p.stats.cl.mean, "n_ol": p.stats.ol.n,
                         "n_cl": p.stats.cl.n}
        with p.latency_reading():  # copies under the lock, percentiles after it
            p.take_stamps()
            stamps = p.latency.rows()[1]
        status = {**loop, "modal_gains": describe_modal_gains(c), "law": dict(c.law),
                  "modal_gains_factors": None if c.modal_gains is None else list(c.modal_gains[:c.n_modes]),
                  "law_state": law_state,
                  "reconstructor": c.reconstructor.value, "matrix": c.storage.value,
                  "superseded": self.frames.superseded,
                  "frames_via": {"link": self.frames.via_link, "zenoh": self.frames.via_bus},
                  "frames_polled": self.frames.polled, "frame_path": p.frame_path,
                  "frames_before_start": self.frames.queued_at_start,
                  "reviews_lost": getattr(self.frames, "reviews_lost", 0),
                  "review_sched": getattr(self.frames, "review_policy", None),
                  "rate_hz": rate_since(loop["frames"], p.t0_ns),
                  "counted_s": (time.time_ns() - p.t0_ns) / 1e9,  # since the counters' last reset
                  **residuals,
                  "budget_us": self.settings.budget.model_dump(),
                  "calibration": self.control.calibration_source, "frame_sched": self.frames.policy,
                  "frame_cpus": getattr(self.frames, "thread_cpus", None),
                  **self._shell_state(), "cpus": sched.cpus(), "last_divergence": p.last_divergence}
        status["latency"] = summarise_stamps(stamps)
        return status

    def publish_telemetry(self) -> None:
        """One telemetry message, the new latency rows, and overrun/reject events if any."""
        p = self.path
        now = time.time_ns()
        loop = self.loop()
        with p.lock.reviewing():  # the review's statistics: the loop serves on
            modes = now - self._modes_ns >= MODES_PERIOD_NS
            if modes:
                self._modes_ns = now
            wfe_mean, residual_rms, n = p.stats.take_window(modes)
            last_wfe = p.stats.last_wfe
        with p.latency_reading():
            p.take_stamps()
            if p.latency.n_recorded < self._last_rows:  # the log was reset since the last message
                self._last_rows = 0
            frames, stamps = p.latency.rows(p.latency.n_recorded - self._last_rows)
            window_stamps = p.latency.rows(self.window)[1]
            final = stamps[:, STAMPS.index("receive")] < now - FINAL_AFTER_NS
            self._last_rows += int(final.sum())
        message = {**loop, "wfe": last_wfe, "wfe_mean": wfe_mean, "n": n, "residual_rms": residual_rms,
                   "t_publish_ns": now}
        message["latency"] = summarise_stamps(window_stamps)
        self._telemetry.put_json(message)
        if final.any():
            self._latency.put_json({"columns": ["frame", *STAMPS], "rows": np.column_stack(
                [frames[final], stamps[final]]).tolist(), "t_publish_ns": now})
        if now - self._reported_ns < EVENT_PERIOD_NS:
            return
        self._reported_ns = now
        overruns, rejects = sum(p.latency.overruns.values()), self.frames.rejects.total
        if overruns > self._reported["overruns"]:
            self._event("overrun", count=overruns - self._reported["overruns"], total=dict(p.latency.overruns),
                        worst_us=dict(p.latency.worst_us), budget_us=self.settings.budget.model_dump())
        if rejects > self._reported["rejects"]:
            self._event("rejected", count=rejects - self._reported["rejects"], reasons=self.frames.rejects.as_dict())
        self._reported = {"overruns": overruns, "rejects": rejects}
