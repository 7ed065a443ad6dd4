"""The RTC's control verbs: ``rtc/control/<verb>`` = open, close, set, reset, calibrate.

Each verb validates its request and changes the loop as a whole or not at
all; a refused request is answered with an error naming the reason. The
node answers them on a worker thread of their own, in the order they came
(``rtc.transport.bus.SerialWorker``): a slow verb never holds up Zenoh's
receive threads, nor the status queries that they answer at once. That
thread runs ``SCHED_FIFO`` one below Zenoh's threads where permitted
(``runtime.sched.bus_priority`` - 1): below the loop and the bus, above every
ordinary thread, as the receive thread that used to answer them; its long
computations (a ``set``'s pseudo-inverses, a new law's build) run as an
ordinary thread (``sched.ordinary``), so that they never keep a CPU from the
device nodes' threads.

``set`` compiles the new matrices outside the frame lock and swaps them in
under it, so a change of modes does not stop the loop; ``calibrate`` runs
the calibration over the bus in the background (``rtc.node.calibration``)
and installs the new pipeline with the loop settings of that moment.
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
from rtc.node.frame_path import Event, FramePath
from rtc.pipeline import Pipeline
from rtc.transport import bus, keys, sched

log = logging.getLogger(__name__)
SETTABLE = ("gain", "leak", "n_modes", "modal_gains", "reconstructor", "controller", "law")
LAW_FIELDS = ("controller", "law")  # a change of law builds a new pipeline
PipelineFor = Callable[[Calibration, LoopConfig], Pipeline]


def describe_modal_gains(config: LoopConfig) -> dict[str, float] | None:
    """The per-mode gain factors of the controlled modes in brief (None: every mode at ``gain``)."""
    if config.modal_gains is None:
        return None
    g = np.asarray(config.modal_gains[:config.n_modes])
    return {"n": int(g.size), "min": float(g.min()), "max": float(g.max()), "mean": float(g.mean())}


class ControlVerbs:
    """What ``rtc/control/<verb>`` does to the loop.

    Parameters
    ----------
    path : FramePath
        The loop being controlled.
    event : callable(name, **fields)
        Publishes an ``rtc/events`` message.
    session, topics :
        The bus, for the calibration's queries to the SLM and the DM.
    calibration : Calibration
        The calibration in force, and ``calibration_source`` where it came from.
    pipeline_for : callable(calibration, loop) -> Pipeline
        Builds the law for a new calibration.
    plan : callable() -> BusCalibrationPlan
        What a calibration over the bus needs; asked for when one starts.
    bias_adu : float
        The WFS camera's bias.
    two_step : bool
        The calibration's default (``calibration.two_step``).
    on_reset : callable()
        Called by ``reset`` after the loop's counters (the telemetry's own).
    """

    def __init__(self, path: FramePath, event: Event, session: Any, topics: keys.Topics, calibration: Calibration,
                 calibration_source: str, pipeline_for: PipelineFor, plan: Callable[[], BusCalibrationPlan],
                 bias_adu: float, two_step: bool, on_reset: Callable[[], None],
                 flush_events: Callable[[], object] = lambda: None) -> None:
        self.path = path
        # open and close answer once their event is out: published after the reply, a loop_closed reached the
        # recorder after the residual of the lockstep tick that followed (a recording's first closed frame
        # tagged open; CI-like suite run)
        self._flush_events = flush_events
        self.calibration, self.calibration_source = calibration, calibration_source
        self._event = event
        self._session, self._topics = session, topics
        self._pipeline_for, self._plan = pipeline_for, plan
        self._bias_adu, self._two_step = bias_adu, two_step
        self._on_reset = on_reset
        self._set_lock = threading.Lock()  # one change of loop settings or pipeline at a time
        self._closed_at_ns = 0  # when the loop last closed

    @property
    def verbs(self) -> dict[str, Callable[[dict], dict]]:
        return {"open": self.open, "close": self.close, "set": self.set, "reset": self.reset,
                "calibrate": self.calibrate}

    def _require_idle(self, verb: str) -> None:
        if self.path.calibrating:
            raise RuntimeError(f"refused: '{verb}' while a calibration runs")

    def open(self, request: dict) -> dict:
        self._require_idle("open")
        p = self.path
        with p.lock:
            was_closed = p.pipeline.closed
            p.pipeline.open(reset=True)
            p.stats.opened()
            if not p.lockstep:
                # a frame counter of its own: the last WFS frame already has its command (up to
                # 2026-12-17 this one reused it, so two commands shared a frame on the wire)
                p.send_now(p.pipeline.commands, p.local_frame())
        self._event("loop_opened", frame=p.last_frame, reason="requested")
        self._flush_events()
        return {"loop": "open", "was_closed": was_closed}

    def open_after_watchdog(self, event: dict) -> None:
        """The DM went to its safe state (no command for its watchdog's time): open the loop if it is closed."""
        self._open_for("dm_watchdog", silence_ms=event.get("silence_ms"))

    def open_after_dm_lost(self) -> None:
        """The DM's process ended (its liveliness token went away): open the loop if it is closed; the DM the
        supervisor restarts starts from its flat."""
        self._open_for("dm_lost")

    def open_if_dm_silent(self, silent_ns: float) -> None:
        """No DM state for ``silent_ns`` while closed (a dead or stopped DM): open the loop, so the integrator
        does not wind up against a mirror that does not move, and a restarted DM starts from a loop open."""
        p = self.path
        # the clock first, the DM's last state after it: a delay of this thread between the two reads then
        # shortens the silence it sees instead of lengthening it (the DM's watchdog fired on its own delays)
        now = time.time_ns()
        last = max(p.last_dm_state_ns, p.dm_applied_ns())  # the DM's own stamp: its states' ring, if mapped
        if p.pipeline.closed and last and now - max(last, self._closed_at_ns) > silent_ns:
            self._open_for("dm_silent", silence_ms=(now - last) / 1e6)

    def _open_for(self, reason: str, **fields: Any) -> None:
        p = self.path
        with p.lock:
            if not p.pipeline.closed or p.calibrating:
                return
            p.pipeline.open(reset=True)
            p.stats.opened()
        self._event("loop_opened", frame=p.last_frame, reason=reason, **fields)

    def close(self, request: dict) -> dict:
        self._require_idle("close")
        level = request.get("open_loop_level")
        if level is not None and not (isinstance(level, (int, float)) and level > 0):
            raise ValueError(f"refused: open_loop_level must be a positive number, got {level!r}")
        p = self.path
        with p.lock:
            level = float(level) if level is not None else p.stats.open_loop_level()
            p.pipeline.close(open_loop_level=level)
            p.stats.closed()
            self._closed_at_ns = time.time_ns()  # the DM's silence counts from here (open_if_dm_silent)
        self._event("loop_closed", frame=p.last_frame, open_loop_level=level)
        self._flush_events()
        return {"loop": "closed", "open_loop_level": level}

    def set(self, request: dict) -> dict:
        """Compile the new matrices outside the frame lock, then swap them in under it.

        Held, the frame lock would stop the loop for as long as the pseudo-inverses take.
        ``_set_lock`` keeps two changes, or a change and a calibration's new pipeline, from
        racing each other instead.
        """
        unknown = sorted(set(request) - set(SETTABLE))
        if unknown or not request:
            raise ValueError(f"refused: settable fields are {', '.join(SETTABLE)}; got {unknown or 'nothing'}")
        if any(k in request for k in LAW_FIELDS):
            return self._switch_law(request)
        with self._set_lock:
            pipeline = self.path.pipeline
            try:
                with sched.ordinary():  # the pseudo-inverses: not at the worker's real-time priority
                    control = pipeline.prepare(**request)
            except ValidationError as exc:
                raise ValueError("refused: " + describe_validation_error(exc).replace("\n", " ")) from None
            except ValueError as exc:
                raise ValueError(f"refused: {exc}") from None
            with self.path.lock:
                pipeline.install(control)
        config = control.config
        self._event("config_changed", frame=self.path.last_frame, **request)
        return {"gain": config.gain, "leak": config.leak, "n_modes": config.n_modes,
                "modal_gains": describe_modal_gains(config), "reconstructor": config.reconstructor.value}

    def _switch_law(self, request: dict) -> dict:
        """A new control law (``controller``, ``law``, with any other settings): built outside the frame lock
        from the calibration in force, then swapped in under it. A closed loop is opened (the old law's DM
        offset is dropped: the laws keep different states) and closed again with the new law at once, with the
        divergence test armed at the same open-loop level."""
        self._require_idle("set")
        changes = dict(request)
        if "controller" in changes and "law" not in changes:
            changes["law"] = {}  # another law's parameters do not carry over
        with self._set_lock:
            old = self.path.pipeline.config
            try:
                loop = LoopConfig.model_validate({**old.model_dump(), **changes})
                with sched.ordinary():  # building the law: not at the worker's real-time priority
                    pipeline = self._pipeline_for(self.calibration, loop)
                    self.path.warm_up(self._bias_adu, pipeline=pipeline)
            except ValidationError as exc:
                raise ValueError("refused: " + describe_validation_error(exc).replace("\n", " ")) from None
            except (ValueError, ImportError) as exc:
                raise ValueError(f"refused: {exc}") from None
            p = self.path
            with p.lock:
                was_closed = p.pipeline.closed
                level = p.stats.open_loop_level()
                p.pipeline.open(reset=True)
                p.pipeline = pipeline
                if was_closed:
                    pipeline.close(open_loop_level=level)
                    self._closed_at_ns = time.time_ns()
        self._event("config_changed", frame=p.last_frame, **request, reclosed=was_closed)
        return {"controller": loop.controller, "law": dict(loop.law), "gain": loop.gain, "leak": loop.leak,
                "n_modes": loop.n_modes, "modal_gains": describe_modal_gains(loop), "loop": p.loop_state}

    def reset(self, request: dict) -> dict:
        with self.path.lock:
            self.path.reset()
            self._on_reset()
        return {"reset": True}

    def calibrate(self, request: dict) -> dict:
        p = self.path
        if p.lockstep:
            raise RuntimeError("refused: calibration over the bus needs the realtime clock")
        with p.lock:
            if p.calibrating or p.pipeline.closed:
                raise RuntimeError(f"refused: the loop is {p.loop_state}; open it first")
            p.calibrating = True
        two_step = bool(request.get("two_step", self._two_step))
        out = Path(request.get("out") or "calibration.fits").expanduser().resolve()
        threading.Thread(target=self._run_calibration, args=(two_step, out), name="rtc-calibration",
                         daemon=True).start()
        return {"started": True, "two_step": two_step, "out": str(out)}

    def _run_calibration(self, two_step: bool, out: Path) -> None:
        p = self.path
        measure = BusMeasure(p.send_now, self.calibration.valid, self._bias_adu)
        with p.lock:  # frames now go to the calibration, not the pipeline (the compiled loop hands them over)
            p.measure = measure
        try:
            self._event("calibration_started", two_step=two_step, out=str(out))
            cal = calibrate_bench(self._plan(), measure, self._session, self._topics, two_step,
                                  lambda stage, k, n: self._event("calibration_progress", stage=stage, k=k, n=n))
            save_calibration(out, cal)
            with self._set_lock:  # the new pipeline keeps the loop settings of the moment
                pipeline = self._pipeline_for(cal, p.pipeline.config)
                with p.lock:
                    p.pipeline = pipeline
                    self.calibration, self.calibration_source = cal, str(out)
            try:
                bus.query_json(self._session, self._topics.control("dm", "set_flat"), {"flat": cal.flat})
            except (TimeoutError, bus.RemoteError) as exc:
                log.warning("the DM did not take the new flat: %s", exc)
            self._event("calibration_done", out=str(out), measurements=measure.measurements,
                        null_residual_start=cal.meta.get("null_residual_start"),
                        null_residual_end=cal.meta.get("null_residual_end"))
        except Exception as exc:  # noqa: BLE001 - reported on the events topic
            log.exception("calibration failed")
            self._event("calibration_failed", reason=f"{type(exc).__name__}: {exc}")
        finally:
            with p.lock:
                p.measure = None
                p.calibrating = False
