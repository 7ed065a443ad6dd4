"""The RTC process: WFS frames in, DM commands out, telemetry, events and control on the bus.

Frame path (the queue thread of ``rtc.transport.shell.SampleQueue``, under the
pipeline lock): check every frame (shape, dtype, NaN: rejected and counted,
the last good command stays on the DM), act on the newest one only (older
queued frames count as superseded), drop stale ones, ``Pipeline.react``
(the critical path), publish the command (closed loop), then
``Pipeline.review`` (telemetry and the safety test; a trip opens the loop
and sends the flat; above ``runtime.rtc.residual_max_hz``, 1 kHz, on every
n-th frame only), stamp the latency log, publish the per-mode residual.
In lockstep it runs ``Pipeline.step`` whole and commands on every frame,
exactly as ``LockstepLoop`` applies every result. The DM's ``ghost/dm/state``
closes the latency chain.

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
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from calibration.fits import save_calibration
from calibration.two_step import Calibration
from rtc.config import LoopConfig, describe_validation_error
from rtc.node.calibration import BusCalibrationPlan, BusMeasure, calibrate_bench
from rtc.pipeline import Pipeline
from rtc.transport import bus, sched, wire
from rtc.transport.runtime import isolates_rtc
from rtc.transport.inputs import Poll, poll_lead_ns
from rtc.latency import STAMPS, LatencyLog, summarise_stamps
from rtc.transport.shell import NodeContext, Shell, is_loop_frame, rate_since
from rtc.telemetry import LoopStats

log = logging.getLogger(__name__)
SETTABLE = ("gain", "leak", "n_modes", "modal_gains")
FRAME_DTYPES = (np.dtype("<u2"), np.dtype("<f4"))
EVENT_PERIOD_NS = 1_000_000_000  # overrun and reject events: at most one of each per second
POLL_MAX_LEAD = 0.4  # busy-waiting starts at most this fraction of a frame period before a frame is due


def describe_modal_gains(config: LoopConfig) -> dict[str, float] | None:
    """The per-mode gain factors of the controlled modes in brief (None: every mode at ``gain``)."""
    if config.modal_gains is None:
        return None
    g = np.asarray(config.modal_gains[:config.n_modes])
    return {"n": int(g.size), "min": float(g.min()), "max": float(g.max()), "mean": float(g.mean())}


PipelineFor = Callable[[Calibration, LoopConfig], Pipeline]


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
        self.rate_hz = ctx.rate_hz
        self.bias_adu = bias_adu
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.pipeline = pipeline
        self._pipeline_for = pipeline_for
        self._plan = plan
        self._two_step = two_step
        self.frame_shape = tuple(frame_shape)
        self.latency = LatencyLog(self.settings.budget, self.settings.history_frames)
        self.stats = LoopStats(int(round(self.settings.settle_s * self.rate_hz)))
        self.residual_every = max(1, int(round(self.rate_hz / self.settings.residual_max_hz)))
        self.counts = {"frames": 0, "commands": 0, "stale": 0, "missed": 0, "divergences": 0}
        self._lock = threading.RLock()  # the frame path's: held only for short, bounded work
        self._set_lock = threading.Lock()  # one change of loop settings or pipeline at a time
        self._last_frame = -1
        self.last_divergence: dict[str, Any] | None = None  # frame and reason of the last self-opening
        self._measure: BusMeasure | None = None
        self._calibrating = False
        self._last_rows = 0
        self._reported = {"overruns": 0, "rejects": 0}
        self._reported_ns = 0
        self.t0_ns = time.time_ns()
        t = shell.topics
        self._command = shell.publisher(t.dm_command, link=True)
        self._residual = shell.publisher(t.rtc_residual)
        self._telemetry = shell.publisher(t.rtc_telemetry, lossless=True)
        self._latency_pub = shell.publisher(t.rtc_latency, lossless=True)
        self._events = shell.publisher(t.rtc_events, lossless=True)
        self._warm_up()
        self._frames = shell.queue(t.wfs_frame, self._on_frame, reject_nonfinite=True, check=self._check_frame,
                                   realtime=ctx.runtime.sched.rt_priority, link=True, poll=self._poll())
        shell.subscribe(t.dm_state, self._on_dm_state)
        handlers = {"open": self._open, "close": self._close, "set": self._set, "status": self._status,
                    "reset": self._reset, "calibrate": self._calibrate}
        for verb, handler in handlers.items():
            shell.serve(t.control("rtc", verb), lambda _k, req, h=handler: h(req if req is not None else {}))

    def _warm_up(self, n: int = 20) -> None:
        """Run the open-loop frame path on a uniform frame before frames arrive (no state changes).

        The first calls of each numpy and BLAS kernel are slow (lazy set-up, cold code); without this
        the first frames of a starting RTC queued up and were superseded.
        """
        frame = np.full(self.frame_shape, self.bias_adu + 1000.0, dtype=np.uint16)
        for _ in range(n):
            self.pipeline.review(self.pipeline.react(frame), False)

    def _poll(self) -> Poll | None:
        """Busy-wait for frames (``runtime.sched.rtc_poll_us``) only in real time, on a CPU of its own."""
        sched_cfg = self.ctx.runtime.sched
        own_cpu = isolates_rtc(sched_cfg, self.rate_hz) and len(sched.affinity()) == 1
        period_ns = int(1e9 / self.rate_hz)
        lead_ns = poll_lead_ns(sched_cfg.rtc_poll_us, period_ns, POLL_MAX_LEAD)
        if self.ctx.lockstep or not self.shell.links or lead_ns == 0 or not own_cpu:
            return None
        return Poll(period_ns, lead_ns, lambda: self.pipeline.prime())

    # -- frame path --------------------------------------------------------------------------------
    def _check_frame(self, sample: wire.Sample) -> wire.Reason | None:
        if sample.shape != self.frame_shape:
            return wire.Reason.SHAPE_MISMATCH
        return None if sample.dtype in FRAME_DTYPES else wire.Reason.DTYPE_MISMATCH

    def _on_frame(self, sample: wire.Sample, t_receive: int) -> None:
        """The newest good frame (bad ones were counted by the queue; the DM holds the last command)."""
        if self._measure is not None:
            self._measure.on_frame(sample)
            return
        with self._lock:
            f = sample.frame
            if f <= self._last_frame:
                self.counts["stale"] += 1
                return
            if self._last_frame >= 0:
                self.counts["missed"] += f - self._last_frame - 1
            self._last_frame = f
            t_command = 0
            reviewed = self.ctx.lockstep or f % self.residual_every == 0
            if self.ctx.lockstep:  # exactly LockstepLoop: every result is applied, trips included
                result = self.pipeline.step(sample.array)
                t_done = time.time_ns()
                t_command = self._send(result.commands, sample, t_done)
            else:  # critical path first, telemetry and the safety test after the command is out
                was_closed = self.pipeline.closed
                commands = self.pipeline.react(sample.array)
                t_done = time.time_ns()
                if was_closed:
                    t_command = self._send(commands, sample, t_done)
                if reviewed:  # above residual_max_hz: every n-th frame
                    result = self.pipeline.review(commands, was_closed)
                    if result.event:
                        self._send(result.commands, sample, time.time_ns())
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

    def _send(self, commands: np.ndarray, sample: wire.Sample, t_done: int) -> int:
        self.counts["commands"] += 1
        return self._command.put(commands, sample.frame, sample.t_exposure_ns, sample.t_readout_ns, t_done)

    def _on_dm_state(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is not None and is_loop_frame(sample.frame):
            with self._lock:
                self.latency.applied(sample.frame, sample.t_aux_ns)

    def _event(self, name: str, **fields: Any) -> None:
        self._events.put_json({"event": name, "t_publish_ns": time.time_ns(), **fields})

    # -- control -----------------------------------------------------------------------------------
    def _require_idle(self, verb: str) -> None:
        if self._calibrating:
            raise RuntimeError(f"refused: '{verb}' while a calibration runs")

    def _open(self, request: dict) -> dict:
        self._require_idle("open")
        with self._lock:
            was_closed = self.pipeline.closed
            self.pipeline.open(reset=True)
            self.stats.opened()
            if not self.ctx.lockstep:
                self._command.put(self.pipeline.commands, max(self._last_frame, 0), 0, 0, time.time_ns())
        self._event("loop_opened", frame=self._last_frame, reason="requested")
        return {"loop": "open", "was_closed": was_closed}

    def _close(self, request: dict) -> dict:
        self._require_idle("close")
        level = request.get("open_loop_level")
        if level is not None and not (isinstance(level, (int, float)) and level > 0):
            raise ValueError(f"refused: open_loop_level must be a positive number, got {level!r}")
        with self._lock:
            level = float(level) if level is not None else self.stats.open_loop_level()
            self.pipeline.close(open_loop_level=level)
            self.stats.closed()
        self._event("loop_closed", frame=self._last_frame, open_loop_level=level)
        return {"loop": "closed", "open_loop_level": level}

    def _set(self, request: dict) -> dict:
        """Compile the new matrices outside the frame lock, then swap them in under it.

        A new number of modes takes two pseudo-inverses (~0.1 s here), a new gain or leak ~15 ms:
        held, the frame lock would stop the loop that long (35-60 frames at 350 Hz for the
        first). ``_set_lock`` keeps two changes, or a change and a calibration's new pipeline,
        from racing each other instead.
        """
        unknown = sorted(set(request) - set(SETTABLE))
        if unknown or not request:
            raise ValueError(f"refused: settable fields are {', '.join(SETTABLE)}; got {unknown or 'nothing'}")
        with self._set_lock:
            pipeline = self.pipeline
            try:
                control = pipeline.prepare(**request)
            except ValidationError as exc:
                raise ValueError("refused: " + describe_validation_error(exc).replace("\n", " ")) from None
            except ValueError as exc:
                raise ValueError(f"refused: {exc}") from None
            with self._lock:
                pipeline.install(control)
        config = control.config
        self._event("config_changed", frame=self._last_frame, **request)
        return {"gain": config.gain, "leak": config.leak, "n_modes": config.n_modes,
                "modal_gains": describe_modal_gains(config)}

    def _reset(self, request: dict) -> dict:
        with self._lock:
            self.latency.reset()
            self._last_rows = 0
            self._reported["overruns"] = 0
            self.counts = dict.fromkeys(self.counts, 0)
            self.t0_ns = time.time_ns()
        return {"reset": True}

    def _status(self, request: dict) -> dict:
        with self._lock:  # copies under the lock, percentiles after it
            c = self.pipeline.config
            stamps = self.latency.rows()[1]
            status = {"loop": self.loop_state, "gain": c.gain, "leak": c.leak, "n_modes": c.n_modes,
                      "modal_gains": describe_modal_gains(c), "controller": c.controller,
                      "frame": self._last_frame, **self.counts, "superseded": self._frames.superseded,
                      "rejected": self._frames.rejects.as_dict(),
                      "frames_via": {"link": self._frames.via_link, "zenoh": self._frames.via_bus},
                      "frames_polled": self._frames.polled,
                      "rate_hz": rate_since(self.counts["frames"], self.t0_ns),
                      "wfe_ol": self.stats.ol.mean, "wfe_cl": self.stats.cl.mean,
                      "n_ol": self.stats.ol.n, "n_cl": self.stats.cl.n,
                      "overruns": dict(self.latency.overruns), "budget_us": self.settings.budget.model_dump(),
                      "calibration": self.calibration_source, "frame_sched": self._frames.policy,
                      "bus_sched": self.shell.bus_sched,
                      "cpu_latency": self.shell.cpu_latency, "cpus": sched.cpus(),
                      "last_divergence": self.last_divergence}
        status["latency"] = summarise_stamps(stamps)
        return status

    @property
    def loop_state(self) -> str:
        return "calibrating" if self._calibrating else ("closed" if self.pipeline.closed else "open")

    def _calibrate(self, request: dict) -> dict:
        if self.ctx.lockstep:
            raise RuntimeError("refused: calibration over the bus needs the realtime clock")
        with self._lock:
            if self._calibrating or self.pipeline.closed:
                raise RuntimeError(f"refused: the loop is {self.loop_state}; open it first")
            self._calibrating = True
        two_step = bool(request.get("two_step", self._two_step))
        out = Path(request.get("out") or "calibration.fits").expanduser().resolve()
        threading.Thread(target=self._run_calibration, args=(two_step, out), name="rtc-calibration",
                         daemon=True).start()
        return {"started": True, "two_step": two_step, "out": str(out)}

    def _run_calibration(self, two_step: bool, out: Path) -> None:
        session, topics = self.shell.session, self.shell.topics
        measure = BusMeasure(lambda cmd, f: self._command.put(cmd, f, 0, 0, time.time_ns()),
                             self.calibration.valid, self.bias_adu)
        self._measure = measure  # frames now go to the calibration, not the pipeline
        try:
            self._event("calibration_started", two_step=two_step, out=str(out))
            cal = calibrate_bench(self._plan(), measure, session, topics, two_step,
                                  lambda stage, k, n: self._event("calibration_progress", stage=stage, k=k, n=n))
            save_calibration(out, cal)
            with self._set_lock:  # the new pipeline keeps the loop settings of the moment
                pipeline = self._pipeline_for(cal, self.pipeline.config)
                with self._lock:
                    self.pipeline = pipeline
                    self.calibration, self.calibration_source = cal, str(out)
            try:
                bus.query_json(session, topics.control("dm", "set_flat"), {"flat": cal.flat})
            except (TimeoutError, bus.RemoteError) as exc:
                log.warning("the DM did not take the new flat: %s", exc)
            self._event("calibration_done", out=str(out), measurements=measure.measurements,
                        null_residual_start=cal.meta.get("null_residual_start"),
                        null_residual_end=cal.meta.get("null_residual_end"))
        except Exception as exc:  # noqa: BLE001 - reported on the events topic
            log.exception("calibration failed")
            self._event("calibration_failed", reason=f"{type(exc).__name__}: {exc}")
        finally:
            self._measure = None
            self._calibrating = False

    # -- telemetry ---------------------------------------------------------------------------------
    def publish_telemetry(self) -> None:
        """One telemetry message, the new latency rows, and overrun/reject events if any.

        Only copies are made under the pipeline lock (the frame path waits on it); the percentiles
        are computed after it is released.
        """
        now = time.time_ns()
        window = max(1, int(self.rate_hz))
        with self._lock:
            wfe_mean, residual_rms, n = self.stats.take_window()
            frames, stamps = self.latency.rows(self.latency.n_recorded - self._last_rows)
            window_stamps = self.latency.rows(window)[1]
            final = stamps[:, STAMPS.index("receive")] < now - 20_000_000
            self._last_rows += int(final.sum())
            status = {"loop": self.loop_state, "frame": self._last_frame, "wfe": self.stats.last_wfe,
                      "wfe_mean": wfe_mean, "n": n, "residual_rms": residual_rms,
                      "gain": self.pipeline.config.gain, "leak": self.pipeline.config.leak,
                      "n_modes": self.pipeline.n_modes, **self.counts,
                      "rejected": self._frames.rejects.as_dict(), "overruns": dict(self.latency.overruns),
                      "t_publish_ns": now}
        status["latency"] = summarise_stamps(window_stamps)
        self._telemetry.put_json(status)
        if final.any():
            self._latency_pub.put_json({"columns": ["frame", *STAMPS], "rows": np.column_stack(
                [frames[final], stamps[final]]).tolist(), "t_publish_ns": now})
        if now - self._reported_ns < EVENT_PERIOD_NS:
            return
        self._reported_ns = now
        overruns, rejects = sum(self.latency.overruns.values()), self._frames.rejects.total
        if overruns > self._reported["overruns"]:
            self._event("overrun", count=overruns - self._reported["overruns"], total=dict(self.latency.overruns),
                        worst_us=dict(self.latency.worst_us), budget_us=self.settings.budget.model_dump())
        if rejects > self._reported["rejects"]:
            self._event("rejected", count=rejects - self._reported["rejects"],
                        reasons=self._frames.rejects.as_dict())
        self._reported = {"overruns": overruns, "rejects": rejects}

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.settings.telemetry_hz
        while not stop.wait(period):
            self.publish_telemetry()

    def describe(self) -> dict[str, Any]:
        return {"frame_shape": list(self.frame_shape), "n_act": int(self.calibration.flat.size),
                "n_max_modes": self.pipeline.n_max_modes, "rate_hz": self.rate_hz,
                "calibration": self.calibration_source, "budget_us": self.settings.budget.model_dump(),
                "clock": self.ctx.runtime.clock.value, "loop": self.pipeline.config.model_dump()}

    def state(self) -> dict[str, Any]:
        return self._status({})

    def close(self) -> None:
        pass
