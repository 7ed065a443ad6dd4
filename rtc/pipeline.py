"""The RTC pipeline: frame -> signal -> modal residual -> leaky integrator -> DM commands.

One ``step`` (COSMIC's "last pixel to DM voltages"):

1. valid-pixel extraction and bias subtraction,
2. flux normalisation (mean over valid pixels = 1) and reference subtraction,
3. MVM with the modal command matrix (pseudo-inverse of the modal IM
   truncated to N modes): modal residual m,
4. leaky integrator in modal space, ``x <- leak x - g m`` (per-mode gains),
5. commands = flat + M2C x, clipped to 0..1.

The residual telemetry is the paper's: the WFS residual times the command
matrix, in normalised DM command units. Each mode's value is its modal
coefficient times the RMS over actuators of its command vector; the total
is their quadratic sum. The state is held in float32; the matrices are
rebuilt off the hot path when the number of modes changes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import LoopConfig
from .safety import DivergenceDetector


def command_matrix(modal_im: np.ndarray, n_modes: int, rcond: float = 1e-4) -> np.ndarray:
    """Pseudo-inverse of the modal IM truncated to its first ``n_modes`` columns."""
    if not 1 <= n_modes <= modal_im.shape[1]:
        raise ValueError(f"n_modes={n_modes} outside 1..{modal_im.shape[1]} (modes of this calibration)")
    return np.linalg.pinv(modal_im[:, :n_modes], rcond=rcond)


@dataclass(frozen=True)
class StepResult:
    """What one pipeline step produced."""

    commands: np.ndarray  # (n_act,) float32, clipped
    residual: np.ndarray  # (n_modes,) per-mode residual, command units
    wfe: float  # quadratic sum of ``residual``
    n_clipped: int
    closed: bool
    event: str | None  # set when the loop opened itself, or a frame was rejected


class Pipeline:
    """Stateful RTC pipeline for one sensor and one calibration.

    Parameters
    ----------
    valid : ndarray of bool
        Valid-pixel mask of the camera frame.
    reference : ndarray (n_valid,)
        Reference normalised signal.
    modal_im : ndarray (n_valid, n_max)
        Modal interaction matrix (normalised signal per modal unit).
    m2c : ndarray (n_act, n_max)
        Modes-to-commands matrix.
    flat : ndarray (n_act,)
        Command vector around which the integrator works (calibrated flat).
    config : LoopConfig
        Gain, leak, modes, safety.
    bias_adu : float
        Camera bias subtracted from frames.
    rcond : float
        Relative singular-value cut-off of the pseudo-inverse.
    """

    def __init__(self, valid: np.ndarray, reference: np.ndarray, modal_im: np.ndarray, m2c: np.ndarray,
                 flat: np.ndarray, config: LoopConfig = LoopConfig(), bias_adu: float = 0.0,
                 rcond: float = 1e-4) -> None:
        self._index = np.flatnonzero(np.asarray(valid, dtype=bool))
        if reference.shape != (self._index.size,):
            raise ValueError(f"reference has shape {reference.shape}, expected ({self._index.size},)")
        if modal_im.shape[0] != self._index.size or m2c.shape[1] != modal_im.shape[1]:
            raise ValueError("modal IM, M2C and valid pixels do not match")
        self.n_max_modes = modal_im.shape[1]
        self.reference = reference.astype(np.float32)
        self.modal_im = modal_im
        self.m2c = m2c.astype(np.float32)
        self.flat = flat.astype(np.float32)
        self._weights_all = np.sqrt(np.mean(m2c**2, axis=0)).astype(np.float32)
        self.bias = np.float32(bias_adu)
        self.rcond = rcond
        self.safety = DivergenceDetector(config.safety)
        self.closed = False
        self._x = np.zeros(self.n_max_modes, dtype=np.float32)
        self._commands = self.flat.copy()
        self.config = config
        self._apply_config(config)

    @property
    def n_modes(self) -> int:
        return self.config.n_modes

    @property
    def commands(self) -> np.ndarray:
        """Last commands sent (held when a frame is rejected)."""
        return self._commands

    def _apply_config(self, config: LoopConfig) -> None:
        n = config.n_modes
        if n > self.n_max_modes:
            raise ValueError(f"n_modes={n} exceeds the {self.n_max_modes} modes of this calibration")
        if config.modal_gains is not None and len(config.modal_gains) < n:
            raise ValueError(f"modal_gains has {len(config.modal_gains)} entries, needs >= n_modes={n}")
        cm = command_matrix(self.modal_im, n, self.rcond).astype(np.float32)
        g = np.full(n, config.gain, dtype=np.float32)
        if config.modal_gains is not None:
            g *= np.asarray(config.modal_gains[:n], dtype=np.float32)
        # swap everything at once: nothing half-applied
        self._cm, self._g, self._w = cm, g, self._weights_all[:n]
        self._leak = np.float32(config.leak)
        self.config = config

    def configure(self, **changes: object) -> LoopConfig:
        """Change gain, leak, n_modes, modal_gains while running; validated, atomic."""
        merged = self.config.model_dump()
        merged.update(changes)
        config = LoopConfig.model_validate(merged)
        self._apply_config(config)
        return config

    def signal(self, frame: np.ndarray) -> np.ndarray:
        """Valid pixels, bias-subtracted, normalised to unit mean, minus the reference."""
        v = frame.ravel()[self._index].astype(np.float32) - self.bias
        return v * (np.float32(v.size) / v.sum()) - self.reference

    def close(self, open_loop_level: float | None = None) -> None:
        """Close the loop; ``open_loop_level`` arms the divergence test."""
        self.safety.arm(open_loop_level)
        self.closed = True

    def open(self, reset: bool = True) -> None:
        """Open the loop; with ``reset`` the DM goes back to the flat."""
        self.closed = False
        if reset:
            self._x[:] = 0
            self._commands = self.flat.copy()

    def step(self, frame: np.ndarray) -> StepResult:
        """Process one WFS frame."""
        if frame.dtype.kind == "f" and not np.all(np.isfinite(frame)):
            return StepResult(self._commands, np.full(self.n_modes, np.nan, np.float32), float("nan"),
                              0, self.closed, "non-finite frame rejected; last command held")
        s = self.signal(frame)
        m = self._cm @ s
        residual = m * self._w
        wfe = float(np.sqrt(residual @ residual))
        if not self.closed:
            return StepResult(self._commands, residual, wfe, 0, False, None)
        n = self.n_modes
        x = self._x
        x *= self._leak
        x[:n] -= self._g * m
        raw = self.flat + self.m2c @ x
        commands = np.clip(raw, 0.0, 1.0)
        n_clipped = int(np.count_nonzero(commands != raw))
        offset = commands - self.flat
        reason = self.safety.update(wfe, n_clipped / commands.size, float(np.sqrt(offset @ offset / offset.size)))
        if reason is not None:
            self.open(reset=True)
            return StepResult(self._commands, residual, wfe, n_clipped, False, f"loop opened: {reason}")
        self._commands = commands
        return StepResult(commands, residual, wfe, n_clipped, True, None)
