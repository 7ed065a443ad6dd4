"""Loop safety: divergence detection (pure; the pipeline decides what to do)."""
from __future__ import annotations

from collections import deque

import numpy as np

from rtc.config import SafetyConfig


class DivergenceDetector:
    """Watches residuals and commands; ``update`` returns a reason string when broken.

    ``arm(open_loop_level)`` is called when the loop closes, with the residual
    level measured in open loop just before.
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._res: deque[float] = deque(maxlen=config.window)
        self._res_sum = 0.0
        self._clipping_run = 0  # consecutive frames above the clipped fraction
        self._ol_level: float | None = None

    def arm(self, open_loop_level: float | None) -> None:
        self._res.clear()
        self._res_sum = 0.0
        self._clipping_run = 0
        self._ol_level = open_loop_level

    def update(self, residual: float, clipped_fraction: float, command_rms: float) -> str | None:
        c = self.config
        if not np.isfinite(residual) or not np.isfinite(command_rms):
            return "non-finite residual or command"
        if len(self._res) == c.window:
            self._res_sum -= self._res[0]
        self._res.append(residual)
        self._res_sum += residual
        self._clipping_run = self._clipping_run + 1 if clipped_fraction > c.max_clipped_fraction else 0
        if command_rms > c.max_command_rms:
            return f"command RMS {command_rms:.4g} above {c.max_command_rms:g}"
        if self._clipping_run >= c.window:
            return f"more than {c.max_clipped_fraction:.0%} of actuators clipped for {c.window} frames"
        if len(self._res) < c.window:
            return None
        mean = self._res_sum / c.window
        if self._ol_level and mean > c.divergence_factor * self._ol_level:
            return f"residual {mean:.3g} above {c.divergence_factor:g}x the open-loop level {self._ol_level:.3g}"
        return None
