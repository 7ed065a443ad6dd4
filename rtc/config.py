"""Typed configuration of the RTC loop (validated once, at the edge).

It sits above the laws it names: ``loop.controller`` is checked by resolving it
(``rtc.controllers.resolve``), so a configuration that loads names a law that runs.
The settings of the parts below (``SafetyConfig``, ``LatencyBudget``) live beside
the code they configure and are re-exported here.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rtc.controllers import DEFAULT_CONTROLLER, resolve
from rtc.kernels import MatrixStorage, storage_at
from rtc.latency import LatencyBudget
from rtc.reconstructors import ReconstructorKind
from rtc.safety import SafetyConfig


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
    controller: str = Field(DEFAULT_CONTROLLER, description="control law: a name of rtc.controllers.NAMES "
                            "(integrator, averaging, modal-integrator, predictive, spc, policy) or 'module:Class', a "
                            "subclass of rtc.pipeline.Pipeline (see rtc/controllers.py)")
    law: dict[str, float | int | bool | str] = Field(
        default_factory=dict, description="the control law's own parameters (its Params model validates them)")
    reconstructor: ReconstructorKind = Field(
        ReconstructorKind.linear, description="ZWFS reconstruction before the MVM: linear (the paper's), arcsin "
        "(exact inversion of Eq. 1) or second-order (N'Diaye et al. 2013); see rtc/reconstructors.py")
    matrix: MatrixStorage = Field(
        MatrixStorage.auto, description="command matrix in the frame path: float32, or int8 rows with float32 "
        "scales and float32 accumulation (a quarter of the memory traffic); auto: float32 up to the "
        "paper's 350 Hz, int8 above; see rtc/kernels.py")
    safety: SafetyConfig = SafetyConfig()

    @property
    def storage(self) -> MatrixStorage:
        """The command matrix's storage at this loop's rate (``matrix``, ``auto`` resolved): float32 or int8."""
        return storage_at(self.matrix, self.rate_hz)

    @field_validator("controller")
    @classmethod
    def _controller_is_a_pipeline(cls, value: str) -> str:
        resolve(value)
        return value

    @model_validator(mode="after")
    def _law_params_fit_the_law(self) -> LoopConfig:
        params = getattr(resolve(self.controller), "Params", None)
        if params is None:
            if self.law:
                raise ValueError(f"loop.law: the law {self.controller!r} takes no parameters (got {dict(self.law)})")
        else:
            params.model_validate(dict(self.law))
        return self


def describe_validation_error(exc: ValidationError, aliases: dict[str, str] | None = None) -> str:
    """One line per error, each naming the field (and its CLI option when ``aliases`` has it)."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(root)"
        if aliases and loc in aliases:
            loc = f"{aliases[loc]} ({loc})"
        lines.append(f"{loc}: {err['msg']}")
    return "; ".join(lines)


__all__ = ["DEFAULT_CONTROLLER", "LatencyBudget", "LoopConfig", "MatrixStorage", "ReconstructorKind", "SafetyConfig", "describe_validation_error"]
