"""The small real-time bench the plumbing tests run (monitor, faults): cheap first stage, low rate and gain."""
from __future__ import annotations

import uuid
from pathlib import Path

from rtc.transport import bus
from tools.assembly.config import BenchConfig
from tools.ops.up import UpOptions

SMALL_TURBULENCE = {"n_act": 16, "n_modes": 120, "seeing_arcsec": 0.3}  # cheap first stage (test_bus_bench)
RATE_HZ = 100.0
GAIN = 0.3  # stable with the 3-4 frame delays of a loaded 2-core machine


def small_bench(tmp: Path, name: str, duration_s: float | None, loop: str) -> UpOptions:
    """A recording real-time bench at :data:`RATE_HZ` on a free port and a root of its own."""
    # the DM's watchdog at 300 ms (100 ms by default): these tests are about plumbing, and on a loaded 2-core
    # machine with Chromium the loop's chain has stalled for longer than 100 ms (a real trip opens the loop)
    rt = {"clock": "realtime", "cube_seconds": 0.5, "bus": {"port": bus.free_loopback_port()},
          "dm": {"watchdog_ms": 300.0}}
    cfg = BenchConfig().with_changes(turbulence=SMALL_TURBULENCE, runtime=rt, loop={"gain": GAIN, "rate_hz": RATE_HZ},
                                     slm={"rate_hz": RATE_HZ})
    return UpOptions(cfg, duration_s=duration_s, loop=loop, record=tmp / f"{name}.mcap",
                     root=f"{name[0]}{uuid.uuid4().hex[:10]}", run_dir=tmp / "run")
