"""Configuration of the distributed bench (the ``[runtime]`` section of the bench TOML).

Physics and loop settings stay in their own sections; this one says how the
processes run: which clock, where they meet on the bus, and the settings of
each node shell. Validated once by pydantic with the rest of ``BenchConfig``.
"""
from __future__ import annotations

import math
from enum import Enum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from rtc.config import LatencyBudget


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Clock(str, Enum):
    """``realtime``: every device on the wall clock; ``lockstep``: a tick drives them in order."""

    realtime = "realtime"
    lockstep = "lockstep"


class CameraMode(str, Enum):
    """How the WFS node makes frames (see ``devices.linear_camera``)."""

    auto = "auto"  # physical up to ``physical_max_hz``, linear above
    physical = "physical"  # full optical model on every frame
    linear = "linear"  # physical on SLM changes, linearised in the DM in between


class SafeState(str, Enum):
    """Where the DM goes when its watchdog fires."""

    flat = "flat"  # the calibrated flat
    hold = "hold"  # keep the last applied command


class BusSection(_Frozen):
    """Where the nodes meet. Loopback only: the bus layer refuses any other address."""

    port: int = Field(7447, ge=1024, le=65535, description="TCP port on 127.0.0.1 of the bench hub")
    zenoh_config: Path | None = Field(None, description="zenoh json5 file (multi-host setups)")


class RtcNodeConfig(_Frozen):
    telemetry_hz: float = Field(10.0, ge=0.5, le=100.0, description="telemetry and latency batches")
    residual_max_hz: float = Field(1000.0, gt=0.0, description="decimate ghost/rtc/residual above this")
    settle_s: float = Field(0.3, ge=0.0, description="closed-loop frames not counted in the CL residual")
    history_frames: int = Field(1 << 17, ge=1024, description="frames kept for latency statistics")
    budget: LatencyBudget = LatencyBudget()


class DmNodeConfig(_Frozen):
    watchdog_ms: float = Field(100.0, gt=0.0, description="no command this long in closed loop -> safe")
    safe_state: SafeState = SafeState.flat


class WfsNodeConfig(_Frozen):
    camera: CameraMode = CameraMode.auto
    physical_max_hz: float = Field(400.0, gt=0.0, description="auto: physical frames up to this rate")


class SciNodeConfig(_Frozen):
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="science frames published per second")
    integrate_hz: float = Field(50.0, gt=0.0, le=1000.0, description="wavefronts integrated per second")


class SupervisorConfig(_Frozen):
    open_loop_s: float = Field(2.0, ge=0.0, description="open loop before closing (--loop closed)")
    start_timeout_s: float = Field(60.0, gt=0.0, description="longest wait for a node's liveliness")
    max_restarts: int = Field(10, ge=0, description="restarts per node before giving up")


class RuntimeConfig(_Frozen):
    """How the distributed bench runs (defaults: real time on one host)."""

    clock: Clock = Clock.realtime
    cube_seconds: float = Field(10.0, gt=0.0, le=600.0, description="SLM cube length (wraps around)")
    bus: BusSection = BusSection()
    rtc: RtcNodeConfig = RtcNodeConfig()
    dm: DmNodeConfig = DmNodeConfig()
    wfs: WfsNodeConfig = WfsNodeConfig()
    sci: SciNodeConfig = SciNodeConfig()
    supervisor: SupervisorConfig = SupervisorConfig()


def cube_frames(runtime: RuntimeConfig, slm_rate_hz: float) -> int:
    """Frames of the residual cube the SLM replays."""
    return max(2, int(math.ceil(runtime.cube_seconds * slm_rate_hz)))


def use_linear_camera(wfs: WfsNodeConfig, rate_hz: float) -> bool:
    """Whether the WFS node runs the linearised camera at this loop rate."""
    if wfs.camera is CameraMode.auto:
        return rate_hz > wfs.physical_max_hz
    return wfs.camera is CameraMode.linear
