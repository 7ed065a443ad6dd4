"""Typed configuration of the RTC loop (validated once, at the edge)."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator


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


DEFAULT_CONTROLLER = "rtc.pipeline:Pipeline"  # the paper's leaky integrator


class LoopConfig(BaseModel):
    """Leaky integrator and loop settings (defaults: the paper's nominal loop)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    gain: float = Field(0.8, gt=0.0, le=2.0, description="integrator gain")
    leak: float = Field(0.99, ge=0.0, le=1.0, description="integrator leak (1 = pure integrator)")
    n_modes: int = Field(350, ge=1, description="number of controlled KL modes")
    modal_gains: tuple[float, ...] | None = Field(
        None, description="optional per-mode gain multipliers (length >= n_modes)"
    )
    rate_hz: float = Field(350.0, gt=0.0, le=10000.0, description="loop rate")
    controller: str = Field(DEFAULT_CONTROLLER, description="control law, 'module:Class': a subclass of "
                            "rtc.pipeline.Pipeline (see rtc/controllers.py)")
    safety: SafetyConfig = SafetyConfig()

    @field_validator("controller")
    @classmethod
    def _controller_is_a_pipeline(cls, value: str) -> str:
        from rtc.controllers import resolve  # here: rtc.controllers imports rtc.pipeline, which imports this

        resolve(value)
        return value


class LatencyBudget(BaseModel):
    """Latency budget of the RTC, in microseconds (COSMIC: 110 us last pixel -> DM voltages).

    ``compute_us`` bounds RTC receive -> commands ready; ``chain_us``, when
    set, bounds WFS frame published -> DM applied. A frame over a budget
    counts as an overrun of that budget.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    compute_us: float = Field(110.0, gt=0.0, description="RTC receive -> commands ready")
    chain_us: float | None = Field(None, gt=0.0, description="WFS frame published -> DM applied")
