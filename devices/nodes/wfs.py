"""WFS camera node: exposes the wavefront the SLM and the DM make, publishes frames.

On each exposure the node combines the latest SLM screen (``<root>/slm/phase``)
with the DM surface of the latest applied state (``<root>/dm/state``; in real
time the exposure thread takes the newest state as each exposure starts, from
the local link, ``rtc.transport.inputs.PulledLink``: light meets the mirror
at once, while through Zenoh the state came late; no thread wakes per state) through
``OpticalPath.wfs_phase``, the sum the in-process bench uses, and calls the
WFS camera core object (ZWFS or PWFS) with the noise generator of the
in-process bench (``tools.assembly.build.wfs_noise``). The composition root
(``tools.assembly.nodes``) builds the camera, the DM model and the path.

Frames go out on ``<root>/wfs/frame`` (uint16) with frame = exposure index,
t_exposure = exposure start, t_readout = frame ready, t_aux = the frame
counter of the DM state seen (the RTC's calibration waits on it).

Clocks: real time exposes at ``epoch + (k + 1/2) / loop.rate_hz`` (half a
period after the SLM's frames); lockstep exposes on tick k once it holds SLM
screen k and the DM state named by the tick.

Camera modes (``runtime.wfs.camera``, see ``rtc.transport.runtime.CameraMode``):
physical frames on the exposure path (lockstep default: bit-identical to the
in-process loop), or ``devices.linear_camera`` frames (real-time default): a
worker thread makes the physical image of each new SLM screen with the DM
state of that moment, and every exposure adds the calibrated linear response
to the DM's change since then, so the exposure is a fraction of the optical
model's cost and the loop delay stays one frame (docs/performance.md). In lockstep a linear
camera makes its references synchronously (deterministic).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

import numpy as np

from devices.bench import OpticalPath, WavefrontSensorCamera
from devices.dm import DeformableMirror
from devices.linear_camera import LinearisedCamera, LinearReference
from devices.nodes.dm_state import dm_state_now
from devices.nodes.wfs_native import ST_DM_FRAME, ST_PUBLISHED, ST_SKIPPED, ST_SUPERSEDED, ST_VIA_LINK, WfsNativePath
from rtc.transport import sched, wire
from rtc.transport.inputs import PulledLink
from rtc.transport.shell import NodeContext, Pacer, Shell, rate_since

log = logging.getLogger(__name__)
WAIT_S = 10.0
REFERENCE_NICE = 10  # nice of the reference worker thread (absolute)
REFERENCE_JOIN_S = 5.0  # at the end of the run, how long to wait for the reference being made


class WfsNode:
    """The WFS camera process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles.
    camera : WavefrontSensorCamera
        The camera core object (ZWFS or PWFS).
    dm : DeformableMirror
        The DM model: the surface of an applied state.
    path : OpticalPath
        The static optics between the SLM, the DM and the camera.
    rng : numpy.random.Generator
        The camera's noise.
    linear : LinearisedCamera, optional
        Given: exposures from the calibrated linear model (``runtime.wfs.camera``).
    sensor : str
        The sensor's name, for ``describe``.
    """

    name = "wfs"

    def __init__(self, ctx: NodeContext, shell: Shell, camera: WavefrontSensorCamera, dm: DeformableMirror,
                 path: OpticalPath, rng: np.random.Generator, linear: LinearisedCamera | None,
                 sensor: str) -> None:
        self.ctx, self.shell = ctx, shell
        self.camera, self.dm, self.path, self.rng, self.sensor = camera, dm, path, rng, sensor
        n = path.common_opd_nm.shape[0]
        self.rate_hz = ctx.rate_hz
        self.linear = linear
        self._cond = threading.Condition()
        self._slm: tuple[int, np.ndarray] = (-1, np.zeros((n, n), np.float32))
        self._dm: tuple[int, np.ndarray] = dm_state_now(shell, self.dm.flat)
        self._dm_sample: wire.Sample | None = None
        self._surface: tuple[np.ndarray, np.ndarray] | None = None
        self._ref: LinearReference | None = None
        self._ref_lock = threading.Lock()
        self._new_screen = threading.Event()
        self._ticks: queue.SimpleQueue[dict] = queue.SimpleQueue()
        self.published = 0
        self.references = 0
        self.policy = sched.policy()
        self.t0_ns = time.time_ns()
        # real time: exposures start half a period after the SLM's frames (same epoch), time for the
        # worker to have the physical image of the new screen ready
        self._pacer = Pacer(self.rate_hz, ctx.epoch_ns + int(5e8 / self.rate_hz))
        t = shell.topics
        self._pub = shell.publisher(t.wfs_frame, link=True)
        shell.subscribe(t.slm_phase, self._on_slm, expect=("<f4", (n, n)), reject_nonfinite=True)
        side = self.dm.n_side
        dm_expect = ("<f4", (side, side))
        self._dm_in: PulledLink | None = None
        self._native: WfsNativePath | None = None
        if ctx.lockstep:  # lockstep waits for the very state a tick names: every one, in order
            shell.subscribe(t.dm_state, self._on_dm, expect=dm_expect, reject_nonfinite=True)
        elif shell.links and linear is not None and linear.gaussian_noise and linear.float32:
            # real time on one host, the linear camera: the exposure path in compiled code (wfs_native)
            self._native = shell.track(WfsNativePath(
                shell.session, t.dm_state, shell.link_address(t.dm_state), self._pub, linear,
                np.flatnonzero(self.dm.layout), self.dm.layout.shape, self._dm[1], self.rate_hz,
                self._pacer.epoch_ns, shell.batch_ns, realtime=ctx.runtime.sched.rt_priority, cpus=ctx.loop_cpus))
            self._native.warm_up()
        else:  # the state as each exposure starts: by the local link, read by the exposure thread itself
            self._dm_in = shell.pulled(t.dm_state, expect=dm_expect, reject_nonfinite=True)
        if ctx.lockstep:
            shell.subscribe_json(t.clock_tick, lambda m, r: m is not None and self._ticks.put(m.value))
        camera.expose(np.zeros((n, n)), None)  # the optics' compiled kernels load (or compile) here, not in a frame

    def _on_slm(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is None:
            return
        with self._cond:
            new = not np.array_equal(sample.array, self._slm[1])
            self._slm = (sample.frame, sample.array)
            self._cond.notify_all()
        if new:
            self._new_screen.set()

    def _on_dm(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is None:
            return
        commands = sample.array[self.dm.layout].astype(np.float32)
        with self._cond:
            self._dm = (sample.frame, commands)
            self._cond.notify_all()

    def _phase(self, opd_slm: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Phase (rad) at the WFS (``OpticalPath.wfs_phase``); the DM surface is kept per state."""
        surface = self._surface
        if surface is None or surface[0] is not commands:
            surface = (commands, self.dm.surface_nm(commands))
            self._surface = surface
        return self.path.wfs_phase(opd_slm, surface[1])

    def _make_reference(self) -> None:
        with self._ref_lock:  # the DM model's surface buffer is not shared between threads
            _, opd = self._slm
            commands = self._dm[1] if self._native is None else self._native.current_commands()
            self._ref = self.linear.reference(self._phase(opd, commands), commands)
            if self._native is not None:
                self._native.set_reference(self._ref)
            self.references += 1

    def expose(self, k: int) -> None:
        """Expose frame k with the current SLM screen and DM state, publish it."""
        t_exposure = time.time_ns()
        if self._dm_in is not None:
            state = self._dm_in.latest()
            if state is not None and state is not self._dm_sample:
                self._dm_sample = state
                self._on_dm(state, None)
        _, opd = self._slm
        dm_frame, commands = self._dm
        if self.linear is None:
            frame = self.camera.expose(self._phase(opd, commands), self.rng)
        else:
            if self._ref is None or self.ctx.lockstep and self._new_screen.is_set():
                self._new_screen.clear()
                self._make_reference()
            frame = self.linear.expose(self._ref, commands, self.rng)
        self._pub.put(frame, k, t_exposure, time.time_ns(), max(dm_frame, 0))
        self.published += 1

    def _reference_worker(self, stop: threading.Event) -> None:
        sched.set_normal(REFERENCE_NICE)  # the exposures come first: this thread yields the CPU to them
        while not stop.is_set():
            if self._new_screen.wait(0.1):
                self._new_screen.clear()
                self._make_reference()

    def _wait_inputs(self, k: int, dm_frame: int | None) -> bool:
        def ready() -> bool:
            return self._slm[0] == k and (dm_frame is None or self._dm[0] == dm_frame)
        with self._cond:
            return self._cond.wait_for(ready, WAIT_S)

    def run(self, stop: threading.Event) -> None:
        if self.ctx.lockstep:
            while not stop.is_set():
                try:
                    tick = self._ticks.get(timeout=0.1)
                except queue.Empty:
                    continue
                k = int(tick["tick"])
                if k <= self._pacer.last:
                    continue  # a re-sent tick already exposed
                self._pacer.last = k
                if not self._wait_inputs(k, tick.get("dm_frame")):
                    log.error("tick %d: SLM screen or DM state %s did not arrive", k, tick.get("dm_frame"))
                self.expose(k)
            return
        worker = None
        if self.linear is not None:
            if self._native is not None:
                self._make_reference()  # the first exposure's
            worker = threading.Thread(target=self._reference_worker, args=(stop,), name="wfs-reference", daemon=True)
            worker.start()
        sched.set_realtime(self.ctx.runtime.sched.rt_priority)  # the exposure clock
        self.policy = sched.policy()
        try:
            if self._native is not None:
                self._native.run(self.rng, stop)
            else:
                while (k := self._pacer.wait(stop)) is not None:
                    self.expose(k)
        finally:
            if worker is not None:  # not left running at interpreter exit (an abort at exit: docs/performance.md)
                stop.set()
                worker.join(REFERENCE_JOIN_S)

    def describe(self) -> dict[str, Any]:
        wfs = self.camera
        return {"sensor": self.sensor, "frame_shape": list(wfs.frame_shape),
                "dtype": "uint16", "rate_hz": self.rate_hz,
                "camera": "linear" if self.linear is not None else "physical",
                "photons_per_frame": float(getattr(wfs, "photons_per_frame", 0.0)),
                "clock": self.ctx.runtime.clock.value}

    def state(self) -> dict[str, Any]:
        n = self._native
        if n is not None:
            st = n.st.tolist()
            published, skipped, dm_frame = st[ST_PUBLISHED], st[ST_SKIPPED], st[ST_DM_FRAME]
            via = {"dm_states_via": {"link": st[ST_VIA_LINK], "zenoh": n.via_bus,
                                     "superseded": st[ST_SUPERSEDED], "rejected": sum(n.rejected().values())},
                   "exposure_path": "compiled",
                   "frames_published": {"messages": n.ring.messages, "samples": n.ring.samples,
                                        "dropped": n.ring.dropped}}
        else:
            published, skipped, dm_frame = self.published, self._pacer.skipped, self._dm[0]
            via = {"exposure_path": "python"}
            if self._dm_in is not None:
                via["dm_states_via"] = {"link": self._dm_in.via_link, "zenoh": self._dm_in.via_bus,
                                        "superseded": self._dm_in.superseded, "rejected": self._dm_in.rejects.total}
        return {"published": published, "rate_hz": rate_since(published, self.t0_ns),
                "skipped": skipped, "references": self.references,
                "slm_frame": self._slm[0], "dm_frame": dm_frame, "exposure_sched": self.policy,
                "bus_sched": self.shell.bus_sched, **via}

    def close(self) -> None:
        pass
