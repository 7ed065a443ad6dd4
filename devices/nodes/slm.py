"""SLM node: replays the first-stage residual cube on ``<root>/slm/phase``.

Real time: screen k is commanded at ``epoch + k / slm.rate_hz`` (350 Hz,
whatever the loop rate); the node publishes the OPD the liquid crystal
displays, averaged over that SLM frame, as a float32 map (nm) with frame = k.
Lockstep: on tick k it publishes ``SLMPlayer.opd_nm`` averaged over the
exposure of step k (bench time ``k / loop.rate_hz``, one loop period), which
is what the in-process loop's WFS sees, with frame = k. At loop rates above
the SLM rate the real-time cameras thus see the SLM-frame average.

Control ``<root>/slm/control/flat`` ``{"flat": bool}`` shows a flat screen
(calibration) or resumes the replay.
"""
from __future__ import annotations

import threading
import time
from typing import Any

from devices.slm import SLMPlayer
from rtc.transport import sched
from rtc.transport.shell import NodeContext, Pacer, Shell, rate_since


class SlmNode:
    """The SLM process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles.
    player : SLMPlayer
        The SLM replaying the first-stage residual cube.
    """

    name = "slm"

    def __init__(self, ctx: NodeContext, shell: Shell, player: SLMPlayer) -> None:
        self.ctx = ctx
        self.policy = sched.policy()
        self.player = player
        self.n_frames = player.cube.shape[0]
        self.loop_rate_hz = ctx.rate_hz
        self.exposure_s = 1.0 / ctx.rate_hz  # lockstep: one loop period, as the in-process bench
        self.published = 0
        self._last_tick = -1
        self._pacer = Pacer(player.rate_hz, ctx.epoch_ns)
        player.opd_nm(0.0, 1.0 / player.rate_hz)  # its compiled kernels load (or compile) here, not in a frame
        self.t0_ns = time.time_ns()
        self._pub = shell.publisher(shell.topics.slm_phase)
        shell.serve(shell.topics.control("slm", "flat"), self._control_flat)
        if ctx.lockstep:
            shell.subscribe_json(shell.topics.clock_tick, self._on_tick)

    def show(self, frame: int, t_s: float, average_s: float) -> None:
        """Publish the OPD displayed over ``[t_s, t_s + average_s]`` (liquid-crystal response included)."""
        opd = self.player.opd_nm(t_s, average_s)
        now = time.time_ns()
        self._pub.put(opd, frame, now, now)
        self.published += 1

    def _on_tick(self, msg: Any, reason: Any) -> None:
        if msg is None or not isinstance(msg.value, dict):
            return
        k = int(msg.value["tick"])
        if k > self._last_tick:
            self._last_tick = k
            self.show(k, k / self.loop_rate_hz, self.exposure_s)

    def _control_flat(self, _key: str, request: Any) -> dict[str, Any]:
        if not isinstance(request, dict) or not isinstance(request.get("flat"), bool):
            raise ValueError('expected {"flat": true|false}')
        self.player.flat = request["flat"]
        return {"flat": self.player.flat, "t_ns": time.time_ns()}

    def run(self, stop: threading.Event) -> None:
        if self.ctx.lockstep:
            stop.wait()
            return
        # the display clock, like the camera's exposure clock: a late wake-up is a dropped screen
        sched.set_realtime(self.ctx.runtime.sched.rt_priority)
        self.policy = sched.policy()
        while (k := self._pacer.wait(stop)) is not None:
            self.show(k, k / self.player.rate_hz, 1.0 / self.player.rate_hz)
        sched.set_normal()  # closing the session must not hold a CPU the camera's clock shares

    def describe(self) -> dict[str, Any]:
        return {"rate_hz": self.player.rate_hz, "n_frames": self.n_frames,
                "duration_s": self.player.duration_s, "shape": [self.player.n_pix, self.player.n_pix],
                "clock": self.ctx.runtime.clock.value}

    def state(self) -> dict[str, Any]:
        return {"published": self.published, "rate_hz": rate_since(self.published, self.t0_ns),
                "skipped": self._pacer.skipped, "flat": self.player.flat, "display_sched": self.policy}

    def close(self) -> None:
        pass
