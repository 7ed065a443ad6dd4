"""Lockstep clock: ticks ``<root>/clock/tick`` so the devices run in the in-process loop's order.

Tick k (JSON ``{"tick": k, "t_s": k / loop.rate_hz, "dm_frame": k - 1}``):

1. the SLM publishes screen k (bench time t_s);
2. the WFS waits for that screen and for the DM state of command k - 1
   (the initial state on tick 0), exposes frame k and publishes it;
3. the RTC turns frame k into command k (in lockstep it commands on every
   frame, open loop included, as ``LockstepLoop`` applies every result);
4. the DM applies command k and publishes its state with frame k.

The clock publishes tick k + 1 only once it has seen DM state k: one step
at a time, as fast as the slowest node. A tick is sent again every second
until it completes (the SLM and the WFS ignore ticks they have done), so a
lost message delays the run instead of stalling it. With ``close_at_s`` it asks the RTC
to close the loop between two ticks, at the same step as the in-process
experiment. It stops after ``run_s`` bench seconds; the process then exits.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

from rtc.transport import bus, wire
from rtc.transport.shell import NodeContext, Shell, is_loop_frame, rate_since

log = logging.getLogger(__name__)
STEP_TIMEOUT_S = 10.0
RESEND_S = 1.0
PEERS = ("dm", "slm", "wfs", "rtc")


class LockstepStall(RuntimeError):
    """A tick did not complete within the step timeout."""


class ClockNode:
    name = "clock"

    def __init__(self, ctx: NodeContext, shell: Shell) -> None:
        if not ctx.lockstep:
            raise ValueError("the clock node only runs with runtime.clock = 'lockstep'")
        self.ctx, self.shell = ctx, shell
        self.rate_hz = ctx.rate_hz
        self.n_ticks = None if ctx.run_s is None else int(round(ctx.run_s * self.rate_hz))
        self.close_tick = None if ctx.close_at_s is None else int(round(ctx.close_at_s * self.rate_hz))
        self.tick = -1
        self._applied = -1
        self._cond = threading.Condition()
        self.t0_ns = time.time_ns()
        t = shell.topics
        self._pub = shell.publisher(t.clock_tick, lossless=True)
        shell.subscribe(t.dm_state, self._on_dm_state)

    def _on_dm_state(self, sample: wire.Sample | None, reason: Any) -> None:
        if sample is not None and is_loop_frame(sample.frame):
            with self._cond:
                self._applied = max(self._applied, sample.frame)
                self._cond.notify_all()

    def _close_loop(self) -> None:
        reply = bus.query_json(self.shell.session, self.shell.topics.control("rtc", "close"), {},
                               timeout_s=STEP_TIMEOUT_S)
        log.info("loop closed at tick %d: %s", self.tick + 1, reply)

    def step(self, k: int) -> None:
        """Publish tick k and wait until the DM has applied command k."""
        if k == self.close_tick:
            self._close_loop()
        tick = {"tick": k, "t_s": k / self.rate_hz, "dm_frame": k - 1 if k > 0 else None}
        deadline = time.monotonic() + STEP_TIMEOUT_S
        with self._cond:
            while self._applied < k:  # re-sent if lost: the nodes ignore a tick they have done
                if time.monotonic() > deadline:
                    raise LockstepStall(f"tick {k}: no DM state for command {k} within {STEP_TIMEOUT_S} s")
                self._pub.put_json(tick)
                self._cond.wait_for(lambda: self._applied >= k, RESEND_S)
        self.tick = k

    def _wait_peers(self, stop: threading.Event) -> None:
        """Every node of the tick chain answers a query: its declarations have reached this session."""
        for name in PEERS:
            deadline = time.monotonic() + STEP_TIMEOUT_S
            while not stop.is_set():
                try:
                    bus.query_json(self.shell.session, self.shell.topics.state(name), timeout_s=1.0)
                    break
                except (TimeoutError, bus.RemoteError):
                    if time.monotonic() > deadline:
                        raise LockstepStall(f"node {name} does not answer") from None

    def run(self, stop: threading.Event) -> None:
        if not self._pub.wait_matched(STEP_TIMEOUT_S):
            raise LockstepStall("nobody subscribes to the clock")
        self._wait_peers(stop)
        k = 0
        while not stop.is_set() and (self.n_ticks is None or k < self.n_ticks):
            self.step(k)
            k += 1
        log.info("lockstep clock done: %d ticks", k)

    def describe(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "n_ticks": self.n_ticks, "close_tick": self.close_tick}

    def state(self) -> dict[str, Any]:
        return {"tick": self.tick, "ticks_per_s": rate_since(self.tick + 1, self.t0_ns)}

    def close(self) -> None:
        pass
