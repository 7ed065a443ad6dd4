"""Spatial light modulator replaying a cube of first-stage residual phase screens.

The cube holds residual OPD (nm) sampled at the first stage's turbulence
rate (2 kHz sky time). The SLM shows frame ``floor(t * rate_hz)`` at bench
time t (350 Hz nominal), wrapping around at the end of the cube, whatever
the loop rate. With ``flat=True`` it shows a flat screen (calibration).
"""
from __future__ import annotations

import numpy as np


class SLMPlayer:
    """Replays residual OPD frames at its own rate as a function of bench time.

    Parameters
    ----------
    cube_opd_nm : ndarray (n_frames, n, n)
        Residual OPD screens (nm).
    rate_hz : float
        Replay rate (frames per bench second).
    """

    def __init__(self, cube_opd_nm: np.ndarray, rate_hz: float = 350.0) -> None:
        if cube_opd_nm.ndim != 3 or len(cube_opd_nm) == 0:
            raise ValueError("cube must be (n_frames, n, n) with at least one frame")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.cube = cube_opd_nm
        self.rate_hz = rate_hz
        self.flat = False
        self._zero = np.zeros(cube_opd_nm.shape[1:], dtype=cube_opd_nm.dtype)

    @property
    def n_frames(self) -> int:
        return len(self.cube)

    @property
    def duration_s(self) -> float:
        """Bench seconds before the cube wraps around."""
        return self.n_frames / self.rate_hz

    def frame_index(self, t_s: float) -> int:
        """Index of the screen shown at bench time t (1e-9 s tolerance on edges)."""
        return int(np.floor(t_s * self.rate_hz + 1e-6)) % self.n_frames

    def opd_nm(self, t_s: float) -> np.ndarray:
        """The OPD (nm) on the SLM at bench time t."""
        if self.flat:
            return self._zero
        return self.cube[self.frame_index(t_s)]
