"""Science camera node: integrates the coronagraphic image, publishes it at a low rate.

The science arm sees the WFS wavefront plus the NCPA (``OpticalBench.science_phase``):
the node takes the newest SLM screen and DM state (pulled from one-slot
ring channels when it integrates: no work per message) like the WFS node,
integrates ``runtime.sci.integrate_hz`` wavefronts per second into the
``ScienceCamera`` core object and publishes the mean image (contrast,
float32 (129, 129)) on ``<root>/sci/frame`` at ``runtime.sci.rate_hz``;
frame = read-out counter, t_exposure = start of the exposure, t_readout =
read-out. In lockstep it integrates every ``loop.rate_hz / integrate_hz``
ticks the latest wavefront it holds; it is not part of the tick barrier.
"""
from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from rtc.shell import NodeContext, Pacer, Shell, rate_since
from tools.build import build_bench


class SciNode:
    name = "sci"

    def __init__(self, ctx: NodeContext, shell: Shell) -> None:
        cfg = ctx.config
        self.ctx = ctx
        n = cfg.wfs.n_pix_prop
        self.bench = build_bench(cfg, np.zeros((1, n, n), np.float32))
        self.k_rad_per_nm = 2 * np.pi / cfg.source.wavelength_nm
        self.settings = cfg.runtime.sci
        self.per_readout = max(1, int(round(self.settings.integrate_hz / self.settings.rate_hz)))
        self.ticks_per_integration = max(1, int(round(cfg.loop.rate_hz / self.settings.integrate_hz)))
        self._zero_opd = np.zeros((n, n), np.float32)
        self._flat = self.bench.dm.flat.astype(np.float32)
        self.published = 0
        self.integrated = 0
        self.t0_ns = time.time_ns()
        self._t_start_ns = 0
        self._lock = threading.Lock()
        t = shell.topics
        self._pub = shell.publisher(t.sci_frame)
        side = self.bench.dm.n_side
        self._slm = shell.latest(t.slm_phase, expect=("<f4", (n, n)))
        self._dm = shell.latest(t.dm_state, expect=("<f4", (side, side)))
        if ctx.lockstep:
            shell.subscribe_json(t.clock_tick, self._on_tick)

    def _wavefront(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest SLM OPD and DM commands (zero OPD and the mid-stroke flat before the first)."""
        slm, dm = self._slm.latest(), self._dm.latest()
        opd = self._zero_opd if slm is None else slm.array
        commands = self._flat if dm is None else dm.array[self.bench.dm.layout].astype(np.float32)
        return opd, commands

    def integrate(self) -> None:
        """Add the current wavefront to the exposure; read out and publish when it is complete."""
        with self._lock:
            if self.bench.science.n_integrated == 0:
                self._t_start_ns = time.time_ns()
            b = self.bench
            opd_slm, commands = self._wavefront()
            opd = opd_slm + b.common_opd_nm - 2.0 * b.dm.surface_nm(commands)
            b.science.integrate(self.k_rad_per_nm * (opd + b.ncpa_opd_nm))
            self.integrated += 1
            if b.science.n_integrated >= self.per_readout:
                image = b.science.read_out().astype(np.float32)
                self._pub.put(image, self.published, self._t_start_ns, time.time_ns())
                self.published += 1

    def _on_tick(self, msg: Any, reason: Any) -> None:
        if msg is not None and isinstance(msg.value, dict) and msg.value["tick"] % self.ticks_per_integration == 0:
            self.integrate()

    def run(self, stop: threading.Event) -> None:
        if self.ctx.lockstep:
            stop.wait()
            return
        pacer = Pacer(self.settings.integrate_hz, self.ctx.epoch_ns)
        while pacer.wait(stop) is not None:
            self.integrate()

    def describe(self) -> dict[str, Any]:
        o = self.bench.science.optics
        return {"rate_hz": self.settings.rate_hz, "integrate_hz": self.settings.integrate_hz,
                "shape": [o.n_pix_image, o.n_pix_image], "px_per_lod": o.px_per_lod,
                "fpm_diameter_lod": o.fpm_diameter_lod, "lyot_stop_fraction": o.lyot_stop_fraction}

    def state(self) -> dict[str, Any]:
        return {"published": self.published, "integrated": self.integrated,
                "rate_hz": rate_since(self.published, self.t0_ns)}

    def close(self) -> None:
        pass
