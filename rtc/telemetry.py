"""Residual statistics of the running loop (pure): open- and closed-loop means, per-mode RMS.

The residual is the pipeline's (WFS residual x command matrix, normalised
DM command units). ``wfe_ol`` is the mean over the open-loop frames since
the loop was last opened; ``wfe_cl`` the mean over the closed-loop frames
after the first ``settle_frames`` since it was last closed: the definitions
of the in-process experiment (``tools.experiments.experiment``).
"""
from __future__ import annotations

from collections import deque

import numpy as np


class RunningMean:
    def __init__(self) -> None:
        self.n = 0
        self.total = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        self.total += x

    @property
    def mean(self) -> float | None:
        return self.total / self.n if self.n else None


class LoopStats:
    """Accumulates per-frame residuals; see module docstring."""

    def __init__(self, settle_frames: int, history: int = 1 << 16) -> None:
        self.settle_frames = settle_frames
        self.ol = RunningMean()
        self.cl = RunningMean()
        self._ol_history: deque[float] = deque(maxlen=history)
        self._closed_frames = 0
        self._sq: np.ndarray | None = None
        self._n_window = 0
        self._n_modes = 0  # frames in the per-mode window (it may span several mean-wfe windows)
        self._wfe_window = 0.0
        self.last_wfe: float | None = None

    def opened(self) -> None:
        self.ol = RunningMean()
        self._ol_history.clear()

    def closed(self) -> None:
        self.cl = RunningMean()
        self._closed_frames = 0

    def add(self, wfe: float, residual: np.ndarray, closed: bool) -> None:
        self.last_wfe = wfe
        if closed:
            self._closed_frames += 1
            if self._closed_frames > self.settle_frames:
                self.cl.add(wfe)
        else:
            self.ol.add(wfe)
            self._ol_history.append(wfe)
        r2 = np.square(residual, dtype=np.float64)
        if self._sq is None or self._sq.shape != r2.shape:
            self._sq, self._n_window, self._n_modes, self._wfe_window = np.zeros_like(r2), 0, 0, 0.0
        self._sq += r2
        self._n_window += 1
        self._n_modes += 1
        self._wfe_window += wfe

    def open_loop_level(self) -> float | None:
        """Median open-loop residual since the loop was opened (arms the divergence test)."""
        return float(np.median(self._ol_history)) if self._ol_history else None

    def take_window(self, modes: bool = True) -> tuple[float | None, list[float], int]:
        """(mean wfe, per-mode RMS, frames) since the last call; starts a new window.

        With ``modes`` False the per-mode RMS is ``[]`` and its window goes on: the next call with
        ``modes`` gives the RMS over every frame since the last one that did.
        """
        if not self._n_window or self._sq is None:
            return None, [], 0
        n = self._n_window
        rms: list[float] = []
        if modes:
            rms = np.sqrt(self._sq / self._n_modes).tolist()
            self._sq[:] = 0
            self._n_modes = 0
        out = (self._wfe_window / n, rms, n)
        self._n_window, self._wfe_window = 0, 0.0
        return out
