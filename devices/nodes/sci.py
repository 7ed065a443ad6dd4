"""Science camera node: integrates the coronagraphic image, publishes it at a low rate.

The science arm sees the WFS wavefront plus the NCPA (``OpticalPath.science_phase``,
the sum the in-process bench uses): the node takes the newest SLM screen and
DM state (pulled from one-slot ring channels when it integrates: no work per
message) like the WFS node, integrates ``runtime.sci.integrate_hz`` wavefronts per second into the
``ScienceCamera`` core object and publishes the mean image (contrast,
float32 (129, 129)) on ``<root>/sci/frame`` at ``runtime.sci.rate_hz``;
frame = read-out counter, t_exposure = start of the exposure, t_readout =
read-out.

In lockstep it integrates the wavefront of every tick, as
``tools.experiments.experiment`` does at every step: on tick k the SLM screen of tick k
and the DM state of the tick's ``dm_frame`` (command k - 1; the DM's state at
start on tick 0), whatever order they arrive in. A read-out covers
``round(loop.rate_hz / sci.rate_hz)`` ticks (exposure j: ticks jR to
(j + 1)R - 1) and is stamped with the SLM stamps of its first and last
screen (t_exposure, t_readout), so a recording's open- and closed-loop
windows select exactly the read-outs of their ticks. The node is not part
of the tick barrier (the clock does not wait for it); ``state()["tick"]``
says how far it is.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

import numpy as np

from devices.bench import OpticalPath
from devices.dm import DeformableMirror
from devices.nodes.dm_state import dm_state_now
from devices.science import ScienceCamera
from rtc.transport import wire
from rtc.transport.shell import NodeContext, Pacer, Shell, is_loop_frame, rate_since

log = logging.getLogger(__name__)
WAIT_S = 10.0  # lockstep: longest wait for the screen and the DM state of a tick


class SciNode:
    """The science camera process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles.
    science : ScienceCamera
        The coronagraph and camera core object.
    dm : DeformableMirror
        The DM model: the surface of an applied state.
    path : OpticalPath
        The static optics between the SLM, the DM and the camera.
    """

    name = "sci"

    def __init__(self, ctx: NodeContext, shell: Shell, science: ScienceCamera, dm: DeformableMirror,
                 path: OpticalPath) -> None:
        self.ctx = ctx
        self.science, self.dm, self.path = science, dm, path
        n = path.common_opd_nm.shape[0]
        self.settings = ctx.runtime.sci
        self.per_readout = max(1, int(round(self.settings.integrate_hz / self.settings.rate_hz)))
        self._zero_opd = np.zeros((n, n), np.float32)
        self._flat = self.dm.flat.astype(np.float32)
        self.published = 0
        self.integrated = 0
        self.t0_ns = time.time_ns()
        self._t_start_ns = 0
        self._lock = threading.Lock()
        t = shell.topics
        self._pub = shell.publisher(t.sci_frame)
        side = self.dm.n_side
        if ctx.lockstep:
            self.per_readout = max(1, int(round(ctx.rate_hz / self.settings.rate_hz)))
            self.tick = -1  # the last tick integrated
            self._cond = threading.Condition()
            self._screens: dict[int, tuple[int, np.ndarray]] = {}  # tick -> (SLM stamp, OPD)
            self._states: dict[int, np.ndarray] = {}  # command frame -> DM commands
            self._dm_start = dm_state_now(shell, self._flat, timeout_s=2.0)[1]  # what tick 0 sees
            self._ticks: queue.SimpleQueue[dict] = queue.SimpleQueue()
            self._exposure_ns = 0
            shell.subscribe(t.slm_phase, self._on_screen, expect=("<f4", (n, n)))
            shell.subscribe(t.dm_state, self._on_state, expect=("<f4", (side, side)))
            shell.subscribe_json(t.clock_tick, lambda m, r: m is not None and isinstance(m.value, dict)
                                 and self._ticks.put(m.value))
        else:
            self._slm = shell.latest(t.slm_phase, expect=("<f4", (n, n)))
            self._dm = shell.latest(t.dm_state, expect=("<f4", (side, side)))

    def _wavefront(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest SLM OPD and DM commands (zero OPD and the mid-stroke flat before the first)."""
        slm, dm = self._slm.latest(), self._dm.latest()
        opd = self._zero_opd if slm is None else slm.array
        commands = self._flat if dm is None else dm.array[self.dm.layout].astype(np.float32)
        return opd, commands

    def _add(self, opd_slm: np.ndarray, commands: np.ndarray) -> np.ndarray | None:
        """Add one wavefront (``OpticalPath.science_phase``); the image once complete."""
        self.science.integrate(self.path.science_phase(opd_slm, self.dm.surface_nm(commands)))
        self.integrated += 1
        return self.science.read_out().astype(np.float32) if self.science.n_integrated >= self.per_readout else None

    def _publish(self, image: np.ndarray, t_exposure_ns: int, t_readout_ns: int) -> None:
        self._pub.put(image, self.published, t_exposure_ns, t_readout_ns)
        self.published += 1

    def integrate(self) -> None:
        """Add the current wavefront to the exposure; read out and publish when it is complete."""
        with self._lock:
            if self.science.n_integrated == 0:
                self._t_start_ns = time.time_ns()
            image = self._add(*self._wavefront())
            if image is not None:
                self._publish(image, self._t_start_ns, time.time_ns())

    # -- lockstep ----------------------------------------------------------------------------------
    def _on_screen(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is not None:
            with self._cond:
                self._screens[sample.frame] = (sample.t_exposure_ns, sample.array)
                self._cond.notify_all()

    def _on_state(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is None:
            return
        commands = sample.array[self.dm.layout].astype(np.float32)
        with self._cond:
            if is_loop_frame(sample.frame):
                self._states[sample.frame] = commands
            elif not self._states:  # a DM-local state before the loop's first command
                self._dm_start = commands
            self._cond.notify_all()

    def integrate_tick(self, k: int, dm_frame: int | None, stop: threading.Event | None = None) -> bool:
        """Integrate the wavefront of tick k (screen k, DM state ``dm_frame``); read out every ``per_readout``.

        False if they have not arrived within ``WAIT_S`` or ``stop`` was set while waiting."""
        def ready() -> bool:
            return k in self._screens and (dm_frame is None or dm_frame in self._states)
        deadline = time.monotonic() + WAIT_S
        with self._cond:
            while not ready():  # in slices, so that a stop request is not held up for WAIT_S
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.1))
            t_screen, opd_slm = self._screens.pop(k)
            if dm_frame is None:
                commands = self._dm_start
            else:
                commands = self._states[dm_frame]
                for old in [f for f in self._states if f < dm_frame]:
                    del self._states[old]
        if self.science.n_integrated == 0:
            self._exposure_ns = t_screen
        image = self._add(opd_slm, commands)
        self.tick = k
        if image is not None:
            self._publish(image, self._exposure_ns, t_screen)
        return True

    def _run_lockstep(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                tick = self._ticks.get(timeout=0.1)
            except queue.Empty:
                continue
            k = int(tick["tick"])
            if k <= self.tick:
                continue  # a re-sent tick already integrated
            if k != self.tick + 1:
                log.warning("tick %d follows tick %d: the exposures no longer cover whole ticks", k, self.tick)
            dm_frame = tick.get("dm_frame")
            if not self.integrate_tick(k, dm_frame, stop) and not stop.is_set():
                missing = [] if k in self._screens else [f"SLM screen {k}"]
                if dm_frame is not None and dm_frame not in self._states:
                    missing.append(f"DM state {dm_frame}")
                log.error("tick %d: %s did not arrive within %g s", k, " and ".join(missing), WAIT_S)

    def run(self, stop: threading.Event) -> None:
        if self.ctx.lockstep:
            self._run_lockstep(stop)
            return
        pacer = Pacer(self.settings.integrate_hz, self.ctx.epoch_ns)
        while pacer.wait(stop) is not None:
            self.integrate()

    def describe(self) -> dict[str, Any]:
        o = self.science.optics
        return {"rate_hz": self.settings.rate_hz, "integrate_hz": self.settings.integrate_hz,
                "shape": [o.n_pix_image, o.n_pix_image], "px_per_lod": o.px_per_lod,
                "fpm_diameter_lod": o.fpm_diameter_lod, "lyot_stop_fraction": o.lyot_stop_fraction}

    def state(self) -> dict[str, Any]:
        out = {"published": self.published, "integrated": self.integrated,
               "rate_hz": rate_since(self.published, self.t0_ns)}
        if self.ctx.lockstep:
            out["tick"] = self.tick
        return out

    def close(self) -> None:
        pass
