"""Loop safety: divergence detection (pure; the pipeline decides what to do)."""
from __future__ import annotations

from collections import deque

import numpy as np

from .config import SafetyConfig


class DivergenceDetector:
    """Watches residuals and commands; ``update`` returns a reason string when broken.

    ``arm(open_loop_level)`` is called when the loop closes, with the residual
    level measured in open loop just before.
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._res: deque[float] = deque(maxlen=config.window)
        self._clip: deque[float] = deque(maxlen=config.window)
        self._ol_level: float | None = None

    def arm(self, open_loop_level: float | None) -> None:
        self._res.clear()
        self._clip.clear()
        self._ol_level = open_loop_level

    def update(self, residual: float, clipped_fraction: float, command_rms: float) -> str | None:
        c = self.config
        if not np.isfinite(residual) or not np.isfinite(command_rms):
            return "non-finite residual or command"
        self._res.append(residual)
        self._clip.append(clipped_fraction)
        if command_rms > c.max_command_rms:
            return f"command RMS {command_rms:.3g} above {c.max_command_rms:g}"
        if len(self._res) < c.window:
            return None
        if min(self._clip) > c.max_clipped_fraction:
            return f"more than {c.max_clipped_fraction:.0%} of actuators clipped for {c.window} frames"
        if self._ol_level and np.mean(self._res) > c.divergence_factor * self._ol_level:
            return (
                f"residual {np.mean(self._res):.3g} above {c.divergence_factor:g}x "
                f"the open-loop level {self._ol_level:.3g}"
            )
        return None
