"""Loop safety: divergence detection (pure; the pipeline decides what to do)."""
from __future__ import annotations

from collections import deque

import numpy as np

from pydantic import BaseModel, ConfigDict, Field


class SafetyConfig(BaseModel):
    """When the loop counts as broken and opens itself.

    The loop is declared broken when, over ``window`` consecutive frames,
    the mean residual exceeds ``divergence_factor`` times the open-loop
    residual measured just before closing, or more than
    ``max_clipped_fraction`` of the actuators sit on a stroke limit, or the
    RMS command offset from the flat exceeds ``max_command_rms`` (normalised
    units; 0.1 = 150 nm surface, several times the ZWFS capture range), or a
    non-finite value appears.

    The command limit is consistent with the physics: the DM command that
    best fits the hardest first-stage residuals of the paper (seeing 1.0",
    wind 34 m/s) on the 350 controlled modes has an RMS of 0.009-0.012 and
    0.020-0.024 (tests/test_zwfs_loop_physics.py checks < 0.1 / 3), so a
    loop that reaches 0.1 has truly diverged: when it trips, the residual
    OPD at the sensor is 260-410 nm RMS (Strehl ~0 at 770 nm).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    window: int = Field(50, ge=1, description="frames averaged by the divergence test")
    divergence_factor: float = Field(2.0, gt=1.0)
    max_clipped_fraction: float = Field(0.05, gt=0.0, le=1.0)
    max_command_rms: float = Field(0.1, gt=0.0)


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
