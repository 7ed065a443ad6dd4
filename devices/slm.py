"""Spatial light modulator replaying a cube of first-stage residual phase screens.

The cube holds residual OPD (nm) sampled at the first stage's turbulence
rate (2 kHz sky time). The SLM is commanded with frame ``j = floor(t *
rate_hz)`` at bench time t (350 Hz nominal), wrapping around at the end of
the cube, whatever the loop rate. With ``flat=True`` it shows a flat screen
(calibration). Before t = 0 it shows the flat screen too (the experiment
calibrates with the SLM flat just before it starts the cube), so frame 0
relaxes from the flat, and what it shows from t = 0 on does not depend on
how long the cube is.

Liquid-crystal response. A nematic LCoS does not switch instantly: the
displayed phase relaxes towards each new frame with a time constant tau,

    d(t) = x_j + (d(t_j) - x_j) exp(-(t - t_j) / tau),   t_j <= t < t_(j+1).

tau = 1.0 ms (10-90 % rise of 2.2 ms) is what lets the Meadowlark LCoS of
GHOST be driven at up to 400 Hz (paper Sect. 2.3) with each frame settled to
~90 %. A camera exposure averages d(t) over the exposure, so the SLM
attenuates the frame-to-frame alternation of the first stage's 1 kHz
corrections (about 0.4x at 175 Hz for tau = 1 ms at 350 Hz) while leaving the
slow turbulence untouched. ``response_time_s = 0`` gives an ideal SLM.

Resampling. The cube is shown on many more SLM pixels than it has (about
1152 across the pupil on GHOST); OOPAO's resampler, ``interpolate_cube``, is
bilinear by default (``order=1``). With ``n_pix`` different from the
cube's sampling, each displayed screen is resampled bilinearly onto
``n_pix`` pixels across the pupil (the bench's propagation grid): the
interpolation's smoothing of the cube's highest frequencies is then modelled,
and the optics that follow sample the smooth screen finely.
"""
from __future__ import annotations

import numpy as np

from devices.optics import bilinear_weights

#: past frames kept when evaluating the relaxation (exp(-4 T / tau) ~ 1e-5 at 350 Hz, 1 ms)
MEMORY_FRAMES = 4


class SLMPlayer:
    """Replays residual OPD frames at its own rate as a function of bench time.

    Parameters
    ----------
    cube_opd_nm : ndarray (n_frames, n, n)
        Residual OPD screens (nm).
    rate_hz : float
        Replay rate (frames per bench second).
    response_time_s : float
        Liquid-crystal time constant tau (s); 0 for an ideal SLM.
    n_pix : int, optional
        Pixels across the pupil of the displayed screens (default: the cube's); bilinear resampling.
    """

    def __init__(self, cube_opd_nm: np.ndarray, rate_hz: float = 350.0, response_time_s: float = 1.0e-3,
                 n_pix: int | None = None) -> None:
        if cube_opd_nm.ndim != 3 or len(cube_opd_nm) == 0:
            raise ValueError("cube must be (n_frames, n, n) with at least one frame")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if response_time_s < 0:
            raise ValueError(f"response_time_s must be >= 0, got {response_time_s}")
        self.cube = cube_opd_nm
        self.rate_hz = rate_hz
        self.tau = response_time_s
        self.flat = False
        n_in = cube_opd_nm.shape[-1]
        self.n_pix = n_in if n_pix is None else int(n_pix)
        self._w = None if self.n_pix == n_in else bilinear_weights(n_in, self.n_pix).astype(np.float32)
        self._zero = np.zeros((self.n_pix, self.n_pix), dtype=cube_opd_nm.dtype)
        self._zero_in = np.zeros(cube_opd_nm.shape[1:], dtype=cube_opd_nm.dtype)

    def shown(self, opd: np.ndarray) -> np.ndarray:
        """A cube-sampled screen (nm) as the SLM displays it, on its ``n_pix`` pixels."""
        if self._w is None:
            return opd
        return (self._w @ opd.astype(np.float32) @ self._w.T).astype(self.cube.dtype)

    @property
    def n_frames(self) -> int:
        return len(self.cube)

    @property
    def duration_s(self) -> float:
        """Bench seconds before the cube wraps around."""
        return self.n_frames / self.rate_hz

    def frame_index(self, t_s: float) -> int:
        """Index of the frame commanded at bench time t (1e-6 frame tolerance on edges)."""
        return int(np.floor(t_s * self.rate_hz + 1e-6)) % self.n_frames

    def commanded_nm(self, t_s: float) -> np.ndarray:
        """The frame the SLM is commanded to show at bench time t."""
        if self.flat:
            return self._zero
        return self.shown(self.cube[self.frame_index(t_s)])

    def _frame(self, j: int) -> np.ndarray:
        return self.cube[j % self.n_frames] if j >= 0 else self._zero_in

    def opd_nm(self, t_s: float, exposure_s: float = 0.0) -> np.ndarray:
        """OPD (nm) displayed at bench time t, averaged over ``[t, t + exposure_s]``."""
        if self.flat:
            return self._zero
        if self.tau == 0:
            return self.commanded_nm(t_s)
        if self._w is not None:  # the relaxation is linear: resample its result
            return self.shown(self._relaxed(t_s, exposure_s))
        return self._relaxed(t_s, exposure_s)

    def _relaxed(self, t_s: float, exposure_s: float) -> np.ndarray:
        period = 1.0 / self.rate_hz
        j = int(np.floor(t_s * self.rate_hz + 1e-6))
        j_end = int(np.floor((t_s + exposure_s) * self.rate_hz - 1e-6)) if exposure_s > 0 else j
        j_end = max(j_end, j)
        # displayed state at the start of frame j - MEMORY_FRAMES .. j_end
        state = self._frame(j - MEMORY_FRAMES).astype(np.float32)
        beta = np.float32(np.exp(-period / self.tau))
        for i in range(j - MEMORY_FRAMES + 1, j + 1):
            x_prev = self._frame(i - 1)
            state = x_prev + (state - x_prev) * beta
        acc = np.zeros_like(state)
        t_end = t_s + exposure_s
        for i in range(j, j_end + 1):
            x = self._frame(i)
            t_i = i * period
            a = max(t_s, t_i) - t_i
            b = min(t_end, t_i + period) - t_i if exposure_s > 0 else a
            if exposure_s > 0:
                # integral of exp(-u/tau) over [a, b], normalised by the exposure
                w = np.float32(self.tau * (np.exp(-a / self.tau) - np.exp(-b / self.tau)) / exposure_s)
                acc += x * np.float32((b - a) / exposure_s) + (state - x) * w
            else:
                acc = x + (state - x) * np.float32(np.exp(-a / self.tau))
            state = x + (state - x) * beta
        return acc.astype(self.cube.dtype)
