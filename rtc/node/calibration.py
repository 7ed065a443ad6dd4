"""Calibration through the bus: the device interface ``measure(commands)`` of ``calibration``.

``BusMeasure`` publishes a poke as a DM command with its own frame counter
(from ``rtc.transport.shell.CALIBRATION_FRAME0``) and returns the normalised signal of
the first WFS frame whose header says it was exposed with that DM state
(the WFS puts the frame counter of the DM state it saw in ``t_aux``). No
sleeps: the frame counters order the poke, its application and the exposure.
``calibrate_over_bus`` hands it to the paper's two-step calibration, and
``calibrate_bench`` wraps that with a :class:`BusCalibrationPlan` (what the
composition root computed from the configuration), showing a flat screen on
the SLM meanwhile.
"""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.reference import normalised
from calibration.two_step import Calibration, Progress, two_step_calibration

from rtc.transport import bus, keys, wire
from rtc.transport.shell import CALIBRATION_FRAME0

log = logging.getLogger(__name__)

PublishCommand = Callable[[np.ndarray, int], None]


class BusMeasure:
    """``measure(commands) -> normalised valid-pixel signal`` over the bus.

    Parameters
    ----------
    publish : callable(commands, frame)
        Publishes a DM command with the given frame counter.
    valid : ndarray of bool
        Valid pixels of the WFS frame.
    bias_adu : float
        Camera bias subtracted before normalising.
    timeout_s : float
        Longest wait for the frame that saw a poke.
    """

    def __init__(self, publish: PublishCommand, valid: np.ndarray, bias_adu: float,
                 timeout_s: float = 5.0) -> None:
        self._publish = publish
        self._index = np.flatnonzero(np.asarray(valid, dtype=bool))
        self._bias = bias_adu
        self._timeout_s = timeout_s
        self._cond = threading.Condition()
        self._waiting = -1
        self._frame: np.ndarray | None = None
        self.next_frame = CALIBRATION_FRAME0
        self.measurements = 0

    def on_frame(self, sample: wire.Sample) -> None:
        """Feed every WFS frame received while calibrating."""
        with self._cond:
            if sample.t_aux_ns == self._waiting and self._frame is None:
                self._frame = sample.array
                self._cond.notify_all()

    def __call__(self, commands: np.ndarray) -> np.ndarray:
        self.next_frame += 1
        with self._cond:
            self._waiting, self._frame = self.next_frame, None
        self._publish(np.asarray(commands, dtype=np.float32), self.next_frame)
        with self._cond:
            if not self._cond.wait_for(lambda: self._frame is not None, self._timeout_s):
                raise TimeoutError(f"no WFS frame exposed with poke {self.next_frame} within {self._timeout_s} s")
            frame = self._frame
        self.measurements += 1
        v = frame.ravel()[self._index].astype(np.float64) - self._bias
        return normalised(v)


def calibrate_over_bus(measure: BusMeasure, valid: np.ndarray, bias: np.ndarray, m2c: np.ndarray,
                       reference: np.ndarray, *, amplitude: float, n_modes: int, two_step: bool,
                       null_gain: float, null_iterations: int, rcond: float,
                       progress: Progress | None = None) -> Calibration:
    """The paper's (two-step) calibration with pokes and frames going over the bus."""
    measure(bias)  # one exposure with the DM at the bias and a flat SLM before the first poke
    cal = two_step_calibration(measure, valid, bias, m2c, reference, amplitude=amplitude, n_modes=n_modes,
                               two_step=two_step, null_gain=null_gain, null_iterations=null_iterations,
                               rcond=rcond, progress=progress)
    cal.meta["source"] = "bus"
    cal.meta["measurements"] = measure.measurements
    return cal


@dataclass(frozen=True)
class BusCalibrationPlan:
    """Everything a calibration over the bus needs besides the light (built by ``tools.assembly.build``).

    Attributes
    ----------
    valid : ndarray of bool
        Valid pixels of the WFS frame (the camera model's).
    bias : ndarray (n_act,)
        The DM command the pokes are around at first (mid-stroke).
    m2c : ndarray (n_act, n_max)
        KL modes to commands.
    reference : ndarray (n_valid,)
        The loop's reference signal.
    amplitude, n_modes, null_gain, null_iterations, rcond :
        The ``[calibration]`` settings and the number of modes nulled.
    """

    valid: np.ndarray
    bias: np.ndarray
    m2c: np.ndarray
    reference: np.ndarray
    amplitude: float
    n_modes: int
    null_gain: float
    null_iterations: int
    rcond: float


def calibrate_bench(plan: BusCalibrationPlan, measure: BusMeasure, session: Any, topics: keys.Topics,
                    two_step: bool, progress: Progress | None = None) -> Calibration:
    """Calibrate the running bench as ``plan`` says, the SLM flat meanwhile."""
    slm_flat = topics.control("slm", "flat")
    bus.query_json(session, slm_flat, {"flat": True})
    try:
        def every_64(stage: str, k: int, n: int) -> None:
            if progress is not None and (k % 64 == 0 or k == n):
                progress(stage, k, n)

        return calibrate_over_bus(measure, plan.valid, plan.bias, plan.m2c, plan.reference,
                                  amplitude=plan.amplitude, n_modes=plan.n_modes, two_step=two_step,
                                  null_gain=plan.null_gain, null_iterations=plan.null_iterations,
                                  rcond=plan.rcond, progress=every_64)
    finally:
        try:
            bus.query_json(session, slm_flat, {"flat": False})
        except (TimeoutError, bus.RemoteError):
            log.warning("could not resume the SLM replay")
