"""The paper's two-step calibration (Sect. 2.3, App. A.4).

1. Interaction matrix with Hadamard pokes around the DM bias, with the bench
   aberrations present on the mask; modal IM; command matrix for N modes.
2. Close the loop on the static bench (SLM flat) against the chosen
   reference until the signal is nulled: the DM now compensates the bench
   aberrations (for the ZWFS-flat reference: the ZWFS image is flat).
3. Second interaction matrix around that DM position, where the sensor
   works around its operating point. That DM position is the loop's flat.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calibration.interaction import Measure, hadamard_im, modal_im

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass
class Calibration:
    """Calibration products of one sensor, enough to run the loop."""

    valid: np.ndarray  # (h, w) bool
    reference: np.ndarray  # (n_valid,) normalised reference signal
    zonal_im: np.ndarray  # (n_valid, n_act)
    m2c: np.ndarray  # (n_act, n_max)
    modal_im: np.ndarray  # (n_valid, n_max)
    flat: np.ndarray  # (n_act,) DM position the loop works around
    meta: dict = field(default_factory=dict)

    @property
    def n_max_modes(self) -> int:
        return self.m2c.shape[1]


def null_signal(measure: Measure, start: np.ndarray, reference: np.ndarray, cm: np.ndarray,
                m2c_n: np.ndarray, gain: float, n_iter: int) -> tuple[np.ndarray, list[float]]:
    """Integrate on a static bench until the signal minus reference is nulled.

    Returns the final DM commands and the residual (RMS modal, command units) per iteration.
    """
    x = np.zeros(cm.shape[0])
    weights = np.sqrt(np.mean(m2c_n**2, axis=0))
    history = []
    c = start
    for _ in range(n_iter):
        m = cm @ (measure(c) - reference)
        history.append(float(np.sqrt(np.sum((m * weights) ** 2))))
        x -= gain * m
        c = np.clip(start + m2c_n @ x, 0.0, 1.0)
    return c, history


def two_step_calibration(
    measure: Measure,
    valid: np.ndarray,
    bias: np.ndarray,
    m2c: np.ndarray,
    reference: np.ndarray,
    amplitude: float = 0.005,
    n_modes: int = 350,
    two_step: bool = True,
    null_gain: float = 0.5,
    null_iterations: int = 60,
    rcond: float = 1e-4,
    progress: Progress | None = None,
) -> Calibration:
    """Run the calibration through ``measure`` (see module docstring)."""

    def stage(name: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda k, n: progress(name, k, n))

    zonal = hadamard_im(measure, bias, amplitude, stage("interaction matrix 1"))
    modal = modal_im(zonal, m2c)
    meta = {"amplitude": amplitude, "two_step": two_step, "n_modes_null": n_modes,
            "null_gain": null_gain, "null_iterations": null_iterations, "rcond": rcond}
    flat = bias.copy()
    if two_step:
        cm = np.linalg.pinv(modal[:, :n_modes], rcond=rcond)
        flat, history = null_signal(measure, bias, reference, cm, m2c[:, :n_modes], null_gain,
                                    null_iterations)
        meta["null_residual_start"] = history[0]
        meta["null_residual_end"] = history[-1]
        log.info("static loop: residual %.3g -> %.3g", history[0], history[-1])
        zonal = hadamard_im(measure, flat, amplitude, stage("interaction matrix 2"))
        modal = modal_im(zonal, m2c)
    return Calibration(valid=np.asarray(valid, bool), reference=np.asarray(reference, float),
                       zonal_im=zonal, m2c=m2c, modal_im=modal, flat=flat, meta=meta)
