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

import math

import numpy as np
from numba import njit

from devices.optics import bilinear_weights

#: past frames kept when evaluating the relaxation (exp(-4 T / tau) ~ 1e-5 at 350 Hz, 1 ms)
MEMORY_FRAMES = 4


@njit(nogil=True, cache=True)
def _relax(cube: np.ndarray, frames: np.ndarray, beta: np.float32, c_frame: np.ndarray, c_state: np.ndarray,
           out: np.ndarray) -> np.ndarray:
    """The displayed OPD averaged over an exposure (float32).

    ``frames``: the cube's frames from ``MEMORY_FRAMES`` before the exposure's first on (-1: flat); the
    state relaxes through the first ``MEMORY_FRAMES`` + 1 of them, then each of the exposure's frames
    ``k`` adds ``x * c_frame[k] + (state - x) * c_state[k]``. The arithmetic is
    :meth:`SLMPlayer._relaxed_numpy`'s, operation for operation.
    """
    n_q = cube.shape[2]
    state = np.empty(n_q, np.float32)
    acc = np.empty(n_q, np.float32)
    zero = np.float32(0.0)
    for p in range(cube.shape[1]):
        f = frames[0]
        for q in range(n_q):
            state[q] = cube[f, p, q] if f >= 0 else zero
        for m in range(1, MEMORY_FRAMES + 1):
            f = frames[m - 1]
            for q in range(n_q):
                x_prev = cube[f, p, q] if f >= 0 else zero
                state[q] = x_prev + (state[q] - x_prev) * beta
        acc[:] = zero
        for k in range(c_frame.size):
            f, cx, cs = frames[MEMORY_FRAMES + k], c_frame[k], c_state[k]
            for q in range(n_q):
                x = cube[f, p, q] if f >= 0 else zero
                acc[q] += x * cx + (state[q] - x) * cs
                state[q] = x + (state[q] - x) * beta
        for q in range(n_q):  # a loop: a slice assignment compiles numba's error formatting with it
            out[p, q] = acc[q]
    return out


@njit(nogil=True, cache=True)
def _resample(screen: np.ndarray, taps: np.ndarray, weights: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``W @ screen @ W.T`` for a W of at most two taps per row (``taps``, ``weights``: (n_out, 2))."""
    n_out, n_in = out.shape[0], screen.shape[0]
    rows = np.empty((n_in, n_out), np.float32)
    for a in range(n_in):  # along the rows first: rows (n_in, n_out)
        for c in range(n_out):
            rows[a, c] = screen[a, taps[c, 0]] * weights[c, 0] + screen[a, taps[c, 1]] * weights[c, 1]
    for r in range(n_out):
        t0, t1, w0, w1 = taps[r, 0], taps[r, 1], weights[r, 0], weights[r, 1]
        for c in range(n_out):
            out[r, c] = rows[t0, c] * w0 + rows[t1, c] * w1
    return out


def _two_taps(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (at most two) non-zero columns of each row of a bilinear matrix, and their weights."""
    taps = np.zeros((w.shape[0], 2), np.int64)
    weights = np.zeros((w.shape[0], 2), np.float32)
    for r, row in enumerate(w):
        nz = np.flatnonzero(row)
        if nz.size > 2:
            raise ValueError("not a bilinear matrix: more than two taps in a row")
        taps[r, :nz.size], weights[r, :nz.size] = nz, row[nz]
    return taps, weights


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
        self._taps = None if self._w is None else _two_taps(self._w)
        self._zero = np.zeros((self.n_pix, self.n_pix), dtype=cube_opd_nm.dtype)
        self._zero_in = np.zeros(cube_opd_nm.shape[1:], dtype=cube_opd_nm.dtype)
        # the compiled relaxation reads the cube as it is (float32, C order); any other cube: numpy
        self._compiled = cube_opd_nm.dtype == np.float32 and cube_opd_nm.flags.c_contiguous

    def shown(self, opd: np.ndarray) -> np.ndarray:
        """A cube-sampled screen (nm) as the SLM displays it, on its ``n_pix`` pixels (a new array)."""
        if self._w is None:
            return opd
        if self._taps is not None and opd.dtype == np.float32:
            out = _resample(np.ascontiguousarray(opd), *self._taps, np.empty((self.n_pix, self.n_pix), np.float32))
            return out.astype(self.cube.dtype, copy=False)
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

    def _exposure(self, t_s: float, exposure_s: float) -> tuple[int, np.float32, np.ndarray, np.ndarray]:
        """The exposure's first frame ``j``, the per-period relaxation ``beta``, and the weights of its frames
        ``j + k``: the average adds ``x * c_frame[k] + (state - x) * c_state[k]`` (float32)."""
        period, tau = 1.0 / self.rate_hz, self.tau
        j = int(math.floor(t_s * self.rate_hz + 1e-6))
        j_end = int(math.floor((t_s + exposure_s) * self.rate_hz - 1e-6)) if exposure_s > 0 else j
        n = max(j_end, j) - j + 1
        c_frame = np.ones(n, np.float32)
        c_state = np.zeros(n, np.float32)
        for k in range(n):
            t_i = (j + k) * period
            a = max(t_s, t_i) - t_i
            if exposure_s > 0:  # the integral of exp(-u / tau) over [a, b], normalised by the exposure
                b = min(t_s + exposure_s, t_i + period) - t_i
                c_state[k] = tau * (math.exp(-a / tau) - math.exp(-b / tau)) / exposure_s
                c_frame[k] = (b - a) / exposure_s
            else:
                c_state[k] = math.exp(-a / tau)
        return j, np.float32(math.exp(-period / tau)), c_frame, c_state

    def _relaxed(self, t_s: float, exposure_s: float) -> np.ndarray:
        if not self._compiled:
            return self._relaxed_numpy(t_s, exposure_s)
        j, beta, c_frame, c_state = self._exposure(t_s, exposure_s)
        frames = np.array([i % self.n_frames if i >= 0 else -1 for i in range(j - MEMORY_FRAMES, j + c_frame.size)])
        return _relax(self.cube, frames, beta, c_frame, c_state, np.empty(self.cube.shape[1:], np.float32))

    def _relaxed_numpy(self, t_s: float, exposure_s: float) -> np.ndarray:
        """:meth:`_relaxed` in numpy, for any cube (and the compiled kernel's reference)."""
        j, beta, c_frame, c_state = self._exposure(t_s, exposure_s)
        # displayed state at the start of frame j - MEMORY_FRAMES .. j + len(c_frame) - 1
        state = self._frame(j - MEMORY_FRAMES).astype(np.float32)
        for i in range(j - MEMORY_FRAMES + 1, j + 1):
            x_prev = self._frame(i - 1)
            state = x_prev + (state - x_prev) * beta
        acc = np.zeros_like(state)
        for k in range(c_frame.size):
            x = self._frame(j + k)
            acc += x * c_frame[k] + (state - x) * c_state[k]
            state = x + (state - x) * beta
        return acc.astype(self.cube.dtype)
