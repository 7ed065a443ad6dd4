"""The whole bench configuration: one pydantic model, validated once at the edge.

Defaults are the paper's nominal bench (10 m/s, 0.7", ZWFS with a 35 lambda/D
field stop, 350 KL modes, gain 0.8, leak 0.99, ZWFS-flat reference, 350 Hz).
A TOML file overrides any subset of it; errors name the offending field.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibration.reference import ReferenceKind
from devices.config import (DetectorConfig, DmConfig, ScienceConfig, Sensor, SourceConfig, StaticConfig,
                            WfsConfig)
from devices.first_stage import FirstStageConfig
from rtc.config import LoopConfig, describe_validation_error

from rtc.transport.runtime import RuntimeConfig


class CalibrationConfig(BaseModel):
    """How the loop is calibrated (paper Sect. 2.3)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    reference: ReferenceKind = ReferenceKind.zwfs_flat
    amplitude: float = Field(0.005, gt=0, le=0.1, description="Hadamard poke amplitude, normalised command")
    two_step: bool = True
    null_iterations: int = Field(60, ge=1)
    null_gain: float = Field(0.5, gt=0, le=1)
    rcond: float = Field(1e-4, gt=0, lt=1)


class SlmConfig(BaseModel):
    """The Meadowlark LCoS SLM replaying the residual cube (see devices/slm.py)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(350.0, gt=0, le=1000, description="frames per bench second")
    response_time_ms: float = Field(1.0, ge=0, le=20, description="liquid-crystal time constant (0 = ideal)")


class BenchConfig(BaseModel):
    """Everything that defines a bench run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    source: SourceConfig = SourceConfig()
    wfs: WfsConfig = WfsConfig()
    dm: DmConfig = DmConfig()
    science: ScienceConfig = ScienceConfig()
    static: StaticConfig = StaticConfig()
    slm: SlmConfig = SlmConfig()
    turbulence: FirstStageConfig = FirstStageConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    loop: LoopConfig = LoopConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    seed: int = Field(1, ge=0, description="seed of the noise and of the turbulence")

    def with_changes(self, **sections: dict) -> BenchConfig:
        """A copy with some fields of some sections changed, re-validated."""
        data = self.model_dump()
        for name, changes in sections.items():
            if isinstance(changes, dict):
                data[name] = {**data[name], **changes}
            else:
                data[name] = changes
        return BenchConfig.model_validate(data)


class ConfigError(ValueError):
    """A configuration file or option is invalid; the message names the field."""


def load_config(path: str | Path | None) -> BenchConfig:
    """Read a TOML bench configuration (missing fields take the defaults).

    A ``.json`` file is read as a complete configuration (what the supervisor
    hands to its nodes).
    """
    if path is None:
        return BenchConfig()
    path = Path(path)
    if path.suffix == ".json":
        try:
            return BenchConfig.model_validate_json(path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"configuration file not found: {path}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not UTF-8 text ({exc})") from exc
        except ValidationError as exc:
            raise ConfigError(f"{path}: {describe_validation_error(exc)}") from exc
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"configuration file not found: {path}") from exc
    except UnicodeDecodeError as exc:  # TOML is UTF-8 (found by tests/test_fuzz.py)
        raise ConfigError(f"{path}: not UTF-8 text, as TOML must be ({exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    try:
        return BenchConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {describe_validation_error(exc)}") from exc


__all__ = ["BenchConfig", "CalibrationConfig", "ConfigError", "DetectorConfig", "DmConfig", "LoopConfig",
           "ScienceConfig", "Sensor", "SlmConfig", "SourceConfig", "StaticConfig", "WfsConfig",
           "load_config", "describe_validation_error"]
