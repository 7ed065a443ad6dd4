"""The RTC process: WFS frames in, DM commands out, telemetry, events and control on the bus.

The node only joins its parts to the bus:

- the frame path (``rtc.node.frame_path``) on the WFS frames' queue thread,
  at the loop's priority;
- the control verbs (``rtc.node.control``) on a worker thread of their own;
- the status and the telemetry (``rtc.node.status``): ``status`` is answered
  at once, the telemetry published by :meth:`RtcNode.run`.

Streams: ``rtc/residual`` (float32 per-mode residual, frame = WFS frame,
t_aux = commands ready), ``rtc/telemetry`` (JSON at ``runtime.rtc.telemetry_hz``),
``rtc/latency`` (JSON batches of raw stamps), ``rtc/events`` (JSON: loop
opened/closed, divergence, overruns and rejects aggregated per second,
calibration).

Control ``rtc/control/<verb>``: ``open``, ``close``, ``set`` (gain, leak,
n_modes, modal_gains; validated and atomic), ``status``, ``reset`` (counters
and latency; reject counts are cumulative), ``calibrate`` (over the bus, in
the background). A refused request is answered with an error naming the
reason; nothing is half-applied.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from calibration.two_step import Calibration
from rtc.node.calibration import BusCalibrationPlan
from rtc.node.control import ControlVerbs, PipelineFor
from rtc.node.dm_states import DmStates
from rtc.node.frame_native import RtcNativePath
from rtc.node.frame_path import FramePath
from rtc.node.status import Reporter
from rtc.pipeline import Pipeline
from rtc.transport import bus, sched, shared_ring
from rtc.transport.inputs import poll_lead_ns
from rtc.transport.runtime import isolates_rtc
from rtc.transport.shell import NodeContext, Shell

log = logging.getLogger(__name__)

POLL_MAX_LEAD = 0.4  # busy-waiting starts at most this fraction of a frame period before a frame is due


class RtcNode:
    """The RTC process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles.
    calibration : Calibration
        The calibration the loop starts with, and ``calibration_source`` where it came from.
    pipeline : Pipeline
        The control law built for it (``loop.controller``).
    pipeline_for : callable(calibration, loop) -> Pipeline
        Builds the law for a new calibration (after ``calibrate``) with the loop settings in force.
    plan : callable() -> BusCalibrationPlan
        What a calibration over the bus needs; asked for when one starts.
    frame_shape : tuple of int
        The WFS frame (px); other shapes are rejected.
    bias_adu : float
        The WFS camera's bias.
    two_step : bool
        Whether ``calibrate`` runs the paper's two steps unless the request says.
    """

    name = "rtc"

    def __init__(self, ctx: NodeContext, shell: Shell, calibration: Calibration, calibration_source: str,
                 pipeline: Pipeline, pipeline_for: PipelineFor, plan: Callable[[], BusCalibrationPlan],
                 frame_shape: tuple[int, int], bias_adu: float, two_step: bool) -> None:
        self.ctx, self.shell = ctx, shell
        self.settings = ctx.runtime.rtc
        t = shell.topics
        command = shell.publisher(t.dm_command, link=True)
        residual = shell.publisher(t.rtc_residual)
        telemetry = shell.publisher(t.rtc_telemetry, lossless=True)
        latency = shell.publisher(t.rtc_latency, lossless=True)
        # events come from the frame path and the control verbs: neither waits on a slow subscriber
        self._events = shell.outbox(t.rtc_events)
        self.path = FramePath(pipeline, frame_shape, ctx.rate_hz, self.settings, ctx.lockstep, command, residual,
                              self._event)
        self.control = ControlVerbs(self.path, self._event, shell.session, t, calibration, calibration_source,
                                    pipeline_for, plan, bias_adu, two_step, on_reset=lambda: self.reporter.reset(),
                                    flush_events=self._events.flush)
        self.path.warm_up(bias_adu)
        native = None
        if shell.links:  # real time on one host: the frame path in compiled code (rtc.node.frame_native)
            period_ns = int(1e9 / ctx.rate_hz)
            native = frames = shell.track(RtcNativePath(
                shell.session, t.wfs_frame, shell.link_address(t.wfs_frame), command, frame_shape,
                int(calibration.flat.size), period_ns, self._poll_lead_ns(), shell.batch_ns,
                ctx.runtime.sched.rt_priority, cpus=ctx.loop_cpus))
        else:
            frames = shell.queue(t.wfs_frame, self.path.on_frame, reject_nonfinite=True, check=self.path.check,
                                 realtime=ctx.runtime.sched.rt_priority)  # lockstep, or no local link
        # the DM's applied states: from its shared ring where it serves one (real time, one host), else Zenoh
        ring = shared_ring.ring_address(shell.link_address(t.dm_state)) if shell.links else None
        self.dm_states = shell.track(DmStates(
            self.path.on_dm_states, lambda callback: bus.subscribe_stamps(shell.session, t.dm_state, callback),
            ring, priority=max(0, ctx.runtime.sched.bus_priority - 1)))
        self.path.dm_applied_ns = self.dm_states.newest_applied_ns
        self.reporter = Reporter(self.path, self.control, frames, self.settings, ctx.rate_hz, telemetry, latency,
                                 self._event, lambda: {"bus_sched": shell.bus_sched,
                                                       "cpu_latency": shell.cpu_latency,
                                                       "dm_states": self.dm_states.describe()})
        # the verbs' thread runs below the loop and Zenoh's threads, above every ordinary thread: on a
        # full CPU an ordinary thread waited for a CPU far longer than the change took (docs/performance.md)
        worker = shell.worker("rtc-control", priority=max(0, ctx.runtime.sched.bus_priority - 1))
        for verb, handler in self.control.verbs.items():
            shell.serve(t.control("rtc", verb), lambda _k, req, h=handler: h(req if req is not None else {}),
                        worker=worker)
        # a DM that fell to its safe state (watchdog) opens the loop: the RTC's integrator still holds the shape
        # from before the silence, and closing again is the operator's call (tests/test_faults.py)
        if not ctx.lockstep:
            def on_dm_event(msg: Any, _reason: Any) -> None:
                if msg is not None and isinstance(msg.value, dict) and msg.value.get("event") == "watchdog":
                    worker.submit(self.control.open_after_watchdog, msg.value)

            shell.subscribe_json(t.dm_events, on_dm_event)

            # a DM process that ended (its liveliness token gone) opens the loop at once: a DM restarted
            # within the silence test's second was back before that test could see it, and the loop stayed
            # closed against a mirror that had started again from its flat (tests/test_faults.py)
            def on_dm_gone() -> None:
                self.dm_states.dm_gone()
                worker.submit(self.control.open_after_dm_lost)

            shell.on_node_gone("dm", on_dm_gone)
        # the status takes the frame lock: answered on a thread of its own, never on Zenoh's (frame_path)
        shell.serve(t.control("rtc", "status"), lambda _k, _req: self.reporter.status(),
                    worker=shell.worker("rtc-status", priority=max(0, ctx.runtime.sched.bus_priority - 1)))
        if native is not None:
            self.path.attach(native)

    def _poll_lead_ns(self) -> int:
        """How long before a frame is due the frame thread busy-waits (``runtime.sched.rtc_poll_us``): only in
        real time, on a CPU of its own; 0: it blocks."""
        sched_cfg = self.ctx.runtime.sched
        own_cpu = isolates_rtc(sched_cfg, self.ctx.rate_hz) and len(sched.affinity()) == 1
        lead_ns = poll_lead_ns(sched_cfg.rtc_poll_us, int(1e9 / self.ctx.rate_hz), POLL_MAX_LEAD)
        return lead_ns if not self.ctx.lockstep and self.shell.links and own_cpu else 0

    def _event(self, name: str, **fields: Any) -> None:
        self._events.put_json({"event": name, "t_publish_ns": time.time_ns(), **fields})
        if name == "loop_opened" and fields.get("reason") != "requested":  # in the node's log too
            log.warning("the loop opened itself: %s", ", ".join(f"{k} {v}" for k, v in fields.items()))

    @property
    def pipeline(self) -> Pipeline:
        return self.path.pipeline

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.settings.telemetry_hz
        # twice the DM's own watchdog, and 1 s at least: right after a closing, on a loaded machine, the first
        # DM state has taken longer than 200 ms (CI's clean-clone run)
        silent_ns = max(2e6 * self.ctx.runtime.dm.watchdog_ms, 1e9)
        while not stop.wait(period):
            self.reporter.publish_telemetry()
            if not self.ctx.lockstep:
                self.control.open_if_dm_silent(silent_ns)

    def describe(self) -> dict[str, Any]:
        p = self.path.pipeline
        return {"frame_shape": list(self.path.frame_shape), "n_act": int(self.control.calibration.flat.size),
                "n_max_modes": p.n_max_modes, "rate_hz": self.ctx.rate_hz,
                "calibration": self.control.calibration_source, "budget_us": self.settings.budget.model_dump(),
                "clock": self.ctx.runtime.clock.value, "loop": p.config.model_dump()}

    def state(self) -> dict[str, Any]:
        return self.reporter.status()

    def close(self) -> None:
        pass
