"""DM node: the BMC-492 driver. Validates and applies commands, reports the applied state.

* ``<root>/dm/command`` (float32, (492,), normalised 0..1): a sample of the
  wrong shape or dtype, a malformed header or any NaN/Inf is rejected and
  counted; the last good command stays applied. Values outside 0..1 are
  clipped and counted.
* ``<root>/dm/state`` (float32 (24, 24) command map, absent actuators 0):
  published on every apply. Header: frame = frame counter of the command
  (the WFS frame it was computed from), t_exposure = the command's publish
  stamp, t_readout = its receive stamp, t_aux = the applied stamp, from
  which the RTC closes its latency chain. States the RTC did not command
  (start, control, watchdog) carry DM-local frame counters (``rtc.transport.shell``).
* Busy-waiting (real time, ``runtime.sched.dm_poll_us``): the command
  thread polls the link from shortly before each command is due, decoding
  the last command again meanwhile, so that the decoding and checks of the
  real one find their code and data in the CPU's caches (its CPU is shared
  with the other devices; see :data:`POLL_MAX_LEAD`).
* Watchdog (real time): while the loop is closed (``loop_closed`` on the RTC
  events), no command for ``runtime.dm.watchdog_ms`` puts the DM in its safe
  state (calibrated flat, or hold) and says so on ``<root>/dm/events``.
* Control ``<root>/dm/control/{flat,zero}``: the calibrated flat, or the zero
  surface (mid-stroke 0.5); refused while the RTC drives the DM.
  ``set_flat`` ``{"flat": [...]}`` replaces the calibrated flat (the RTC sends
  it after a calibration).

The optical effect of the surface is computed where the light meets it, in
the camera nodes, from the applied state.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from devices.dm import DeformableMirror, apply_to_grid
from devices.nodes.dm_native import ST_LAST_COMMAND_NS, ST_FRAME, ST_APPLIED, ST_CLIPPED_ACTUATORS, \
    ST_CLIPPED_COMMANDS, ST_POLLED, ST_RECEIVED, ST_SUPERSEDED, ST_VIA_BUS, ST_VIA_LINK, DmNativePath
from rtc.transport import bus, inputs, sched, wire
from rtc.transport.inputs import SampleQueue
from rtc.transport.runtime import SafeState
from rtc.transport.shell import DM_LOCAL_FRAME0, NodeContext, Shell, rate_since

CLOSING_GRACE_NS = 500_000_000  # after a closing, the watchdog waits this long more for the first command

log = logging.getLogger(__name__)
POLL_MAX_LEAD = 0.30  # busy-wait from at most this fraction of a period before a command is due
POLL_MIN_LEAD_US = 200  # a shorter window gained nothing: a timed wake-up comes about that late (docs/performance.md)


def poll_lead_ns(poll_us: int, period_ns: int) -> int:
    """How long before a command is due the DM busy-waits: ``poll_us``, capped, or 0 (it blocks).

    At most :data:`POLL_MAX_LEAD` of a period (the DM's CPU is shared), and
    none below :data:`POLL_MIN_LEAD_US`: with 400 us, up to 1.5 kHz.
    """
    return inputs.poll_lead_ns(poll_us, period_ns, POLL_MAX_LEAD, POLL_MIN_LEAD_US)


class DmNode:
    """The DM driver process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles.
    dm : DeformableMirror
        The DM model (actuator layout, stroke, clipping).
    flat : ndarray (n_act,)
        The calibrated flat, applied at start and by ``dm flat``.
    flat_from : str
        Where the flat came from, for ``describe``.
    """

    name = "dm"

    def __init__(self, ctx: NodeContext, shell: Shell, dm: DeformableMirror, flat: np.ndarray,
                 flat_from: str) -> None:
        self.ctx, self.shell = ctx, shell
        self.settings = ctx.runtime.dm
        self.dm = dm
        self.zero = self.dm.flat.astype(np.float32)
        self.flat = np.asarray(flat, dtype=np.float32)
        self.flat_from = flat_from
        self.commands = self.flat.copy()
        self.frame = DM_LOCAL_FRAME0
        self._local_frames = 0
        self.t0_ns = time.time_ns()
        self.counts = {"received": 0, "applied": 0, "clipped_commands": 0, "clipped_actuators": 0,
                       "watchdog": 0}
        self.loop_closed = False
        self._last_command_ns = 0
        self._closed_at_ns = 0  # when the RTC last said the loop closed
        self._lock = threading.Lock()
        self._cells = np.flatnonzero(self.dm.layout)  # the actuators' cells of the published map
        self._grid_2d = np.zeros(self.dm.layout.shape, np.float32)  # the map (0 where no actuator)
        self._grid = self._grid_2d.reshape(-1)
        t = shell.topics
        self._state = shell.publisher(t.dm_state, link=True)  # the WFS camera takes the link
        self._events = shell.publisher(t.dm_events, lossless=True)
        # in real time a command older than the watchdog's limit is refused as stale: after a pause (a
        # stopped or starved DM) the queues hold commands from before it, and one applied then would put an
        # old shape on the mirror (tests/test_faults.py: 189 frames old after a 2 s SIGSTOP). The age is
        # the RTC's publish stamp against this host's clock: across hosts, clocks synchronised (NTP, PTP)
        # well within ``watchdog_ms``.
        self._max_age_ns = None if ctx.lockstep else int(self.settings.watchdog_ms * 1e6)
        self._native: DmNativePath | None = None
        self._commands: SampleQueue | None = None
        if shell.links:  # real time on one host: the command path in compiled code (devices.nodes.dm_native)
            period_ns = int(1e9 / ctx.rate_hz)
            self._native = shell.track(DmNativePath(
                shell.session, t.dm_command, shell.link_address(t.dm_command), self._state, self.dm.n_act,
                self._cells, self.dm.layout.shape, self._max_age_ns or 0, period_ns,
                poll_lead_ns(ctx.runtime.sched.dm_poll_us, period_ns), shell.batch_ns,
                ctx.runtime.sched.rt_priority, cpus=ctx.loop_cpus))
        else:
            self._commands = shell.queue(t.dm_command, self._on_command, expect=("<f4", (self.dm.n_act,)),
                                         reject_nonfinite=True, check=self._fresh,
                                         realtime=ctx.runtime.sched.rt_priority, link=True)
        shell.subscribe_json(t.rtc_events, self._on_rtc_event)
        shell.serve(t.control("dm", "flat"), self._control("flat", lambda: self.flat))
        shell.serve(t.control("dm", "zero"), self._control("zero", lambda: self.zero))
        shell.serve(t.control("dm", "set_flat"), self._set_flat)
        self._loop_state_from_rtc()
        self.apply_local(self.commands)

    def _loop_state_from_rtc(self) -> None:
        try:
            status = bus.query_json(self.shell.session, self.shell.topics.state("rtc"), timeout_s=0.3)
            self.loop_closed = status.get("loop") == "closed"
            self._closed_at_ns = time.time_ns() if self.loop_closed else 0  # armed from the start
        except (TimeoutError, bus.RemoteError, AttributeError):
            self.loop_closed = False

    def apply(self, commands: np.ndarray, frame: int, t_command_ns: int, t_receive_ns: int) -> int:
        """Hold ``commands`` (validated, clipped here to the mirror's range), publish the applied state;
        returns how many actuators were clipped (``devices.dm.apply_to_grid``, one compiled pass)."""
        applied = np.empty(self.dm.n_act, np.float32)  # held: the state query reads it
        with self._lock:
            n_clipped = apply_to_grid(np.asarray(commands, np.float32), self._cells, applied, self._grid)
            self.commands = applied
            self.frame = frame
            t_applied = time.time_ns()
            self._state.put(self._grid_2d, frame, t_command_ns, t_receive_ns, t_applied)
            self.counts["applied"] += 1
        return n_clipped

    def apply_local(self, commands: np.ndarray) -> None:
        """Apply a state the RTC did not command (start, control, watchdog): a DM-local frame."""
        self._local_frames += 1
        if self._native is not None:  # on the command thread, which alone applies
            self._native.apply_local(np.asarray(commands, np.float32), DM_LOCAL_FRAME0 + self._local_frames)
            return
        self.apply(commands, DM_LOCAL_FRAME0 + self._local_frames, 0, 0)

    def _fresh(self, sample: wire.Sample) -> wire.Reason | None:
        """``STALE`` for a command published longer ago than the watchdog's limit (real time only)."""
        if self._max_age_ns is not None and time.time_ns() - sample.t_publish_ns > self._max_age_ns:
            return wire.Reason.STALE
        return None

    def _on_command(self, sample: wire.Sample, t_receive: int) -> None:
        """The newest good command (rejected ones were counted by the queue; the last good one holds)."""
        self.counts["received"] += 1
        self._last_command_ns = t_receive
        n_clipped = self.apply(sample.array, sample.frame, sample.t_publish_ns, t_receive)
        if n_clipped:
            self.counts["clipped_commands"] += 1
            self.counts["clipped_actuators"] += n_clipped

    def _on_rtc_event(self, msg: bus.JsonMessage | None, reason: Any) -> None:
        if msg is None or not isinstance(msg.value, dict):
            return
        if msg.value.get("event") == "loop_closed":
            # the watchdog counts the silence from the closing on, not from the last (open-loop) command:
            # measured from that one it fired at every closing (and now that opens the loop again)
            self._closed_at_ns = time.time_ns() + CLOSING_GRACE_NS  # the first command may take a while
            self.loop_closed = True
        elif msg.value.get("event") == "loop_opened":
            self.loop_closed = False

    def _last_command(self) -> int:
        """When the last command was received (ns), by either path."""
        if self._native is not None:
            return int(self._native.st[ST_LAST_COMMAND_NS])
        return self._last_command_ns

    def _driven(self) -> bool:
        recent_ns = max(5e8, 2e6 * self.settings.watchdog_ms)
        return self.loop_closed and time.time_ns() - self._last_command() < recent_ns

    def _control(self, verb: str, target: Callable[[], np.ndarray]):
        def handler(_key: str, _request: Any) -> dict[str, Any]:
            if self._driven():
                raise RuntimeError(f"refused: the RTC is driving the DM (loop closed); "
                                   f"open the loop before 'dm {verb}'")
            commands = target().copy()
            self.apply_local(commands)
            return {"applied": verb, "rms_from_bias": float(np.sqrt(np.mean((commands - self.zero) ** 2)))}
        return handler

    def _set_flat(self, _key: str, request: Any) -> dict[str, Any]:
        """A new calibrated flat (after a calibration): validated like a command, never applied half."""
        flat = np.asarray(request.get("flat") if isinstance(request, dict) else None, dtype=np.float32)
        if flat.shape != (self.dm.n_act,) or not np.all(np.isfinite(flat)) or flat.min() < 0 or flat.max() > 1:
            raise ValueError(f"refused: a flat is {self.dm.n_act} finite values in 0..1")
        self.flat = flat
        return {"flat_rms_from_bias": float(np.sqrt(np.mean((flat - self.zero) ** 2)))}

    def _watchdog_fired(self, silence_ms: float) -> None:
        self.counts["watchdog"] += 1
        safe = self.settings.safe_state
        if safe is SafeState.flat:
            self.apply_local(self.flat.copy())
        self._events.put_json({"event": "watchdog", "safe_state": safe.value, "silence_ms": silence_ms,
                               "frame": self.frame, "t_publish_ns": time.time_ns()})
        log.warning("DM watchdog: no command for %.0f ms in closed loop -> %s", silence_ms, safe.value)

    def run(self, stop: threading.Event) -> None:
        if self.ctx.lockstep:  # a tick, not the wall clock, paces the loop: no watchdog
            stop.wait()
            return
        timeout_ns = self.settings.watchdog_ms * 1e6
        tripped_at = -1
        while not stop.wait(self.settings.watchdog_ms / 4e3):
            tripped_at = self._watch(timeout_ns, tripped_at)

    def _watch(self, timeout_ns: float, tripped_at: int) -> int:
        """One look of the watchdog: fire if the loop is closed and no command came for ``timeout_ns`` (once per
        silence: ``tripped_at`` is the last command the previous trip was for); returns it."""
        # the clock first, the last command after it: this thread (an ordinary one, needing the GIL) may be
        # held up between the two reads, and read the other way round that delay counted as the DM's silence.
        # At 5 kHz it fired for 104 ms while the DM applied every command within 0.3 ms (docs/performance.md)
        now = time.time_ns()
        last = max(self._last_command(), self._closed_at_ns)
        silence = now - last
        if self.loop_closed and last and silence > timeout_ns and tripped_at != last:
            self._watchdog_fired(silence / 1e6)
            return last
        return tripped_at

    def describe(self) -> dict[str, Any]:
        return {"n_act": self.dm.n_act, "n_side": self.dm.n_side, "stroke_nm": self.dm.stroke_nm,
                "watchdog_ms": self.settings.watchdog_ms, "safe_state": self.settings.safe_state.value,
                "flat_from": self.flat_from}

    def applied_frame(self) -> int:
        """The frame counter of the state on the mirror."""
        return int(self._native.st[ST_FRAME]) if self._native is not None else self.frame

    def state(self) -> dict[str, Any]:
        n = self._native
        if n is not None:
            st = n.st.tolist()
            commands = n.commands.tolist()
            counts = {"received": st[ST_RECEIVED], "applied": st[ST_APPLIED],
                      "clipped_commands": st[ST_CLIPPED_COMMANDS], "clipped_actuators": st[ST_CLIPPED_ACTUATORS],
                      "watchdog": self.counts["watchdog"]}
            queue = {"rejected": n.rejected(), "superseded": st[ST_SUPERSEDED], "frame": st[ST_FRAME],
                     "commands_polled": st[ST_POLLED],
                     "commands_via": {"link": st[ST_VIA_LINK], "zenoh": st[ST_VIA_BUS]},
                     "command_sched": n.policy, "command_path": "compiled",
                     "states_published": {"messages": n.ring.messages, "samples": n.ring.samples,
                                          "dropped": n.ring.dropped}}
        else:
            q = self._commands
            with self._lock:
                commands = self.commands.tolist()
            counts = dict(self.counts)
            queue = {"rejected": q.rejects.as_dict(), "superseded": q.superseded, "frame": self.frame,
                     "commands_polled": q.polled, "commands_via": {"link": q.via_link, "zenoh": q.via_bus},
                     "command_sched": q.policy, "command_path": "python"}
        return {**counts, **queue, "bus_sched": self.shell.bus_sched, "cpus": sched.cpus(),
                "loop_closed": self.loop_closed, "rate_hz": rate_since(counts["applied"], self.t0_ns),
                "commands": commands}

    def close(self) -> None:
        pass
