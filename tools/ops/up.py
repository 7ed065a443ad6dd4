"""``ghost up``: prepare a run, start the bench under the supervisor, run the loop, summarise.

A run directory holds what the nodes share: ``bench.json`` (the validated
configuration every node loads), ``calibration.fits`` (from the cache, or
the file given) and ``logs/<node>.log``. The supervisor's own session listens
on ``127.0.0.1:<runtime.bus.port>`` in zenoh *router* mode; every node
connects to it as a peer, the peers then mesh directly (gossip, loopback
only) and the router carries whatever has no direct link yet (a CLI verb's
short-lived session, a node that just restarted).
"""
from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from calibration.fits import load_calibration, save_calibration
from rtc.transport import bus, keys

from tools.assembly.build import calibrate, residual_cube
from tools.assembly.config import BenchConfig
from tools.assembly.nodes import START_ORDER, START_WAVES, STOP_ORDER, uses_policy_node
from tools.ops.router import router_config
from rtc.transport.runtime import Clock, cube_frames
from tools.ops.supervisor import Supervisor, Zygote, node_env

LAST_TICK_WAIT_S = 10.0
Log = Callable[[str], None]
Progress = Callable[[str, int, int], None]
# the state queries that end a run: at 5 kHz a loaded node takes seconds to answer (docs/performance.md); a
# node that does not answer within this is reported as such, its counters unknown
STATE_TIMEOUT_S = 10.0
# every node runs `python -m NODE_MODULE node NAME ...`, forked by the bench's fork server, which loads first
# what every node loads (tools.ops.zygote)
NODE_MODULE = "tools.cli.bench"
NODE_PRELOAD = (NODE_MODULE, "tools.assembly.nodes:preload")


class BenchError(RuntimeError):
    """The bench could not be prepared or started (the message says why)."""


@dataclass(frozen=True)
class UpOptions:
    config: BenchConfig
    duration_s: float | None = 20.0  # None: until stopped (Ctrl-C)
    loop: str = "closed"
    record: Path | None = None
    root: str = keys.ROOT
    run_dir: Path | None = None
    calibration: Path | None = None
    open_loop_s: float | None = None  # before closing; default runtime.supervisor.open_loop_s, at most 1/3 of the run


def prepare(cfg: BenchConfig, run_dir: Path, calibration: Path | None, progress: Progress | None = None) -> Path:
    """Warm the cube cache for the SLM node and provide the calibration file of the run.

    A given calibration file is read first: a missing or corrupt one is a clear error before the cube
    (seconds of work on a cold cache) is made."""
    if calibration is not None:
        load_calibration(calibration)
    residual_cube(cfg.turbulence, cube_frames(cfg.runtime, cfg.slm.rate_hz), cfg.seed, progress=progress)
    if calibration is not None:
        return Path(calibration).resolve()
    cal = calibrate(cfg, progress=progress)
    return save_calibration(run_dir / "calibration.fits", cal)


def rss_mb(pid: int | None) -> float | None:
    """Resident memory of a process (MB) from /proc/<pid>/status."""
    if pid is None:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of a process from /proc/<pid>/stat."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class BenchRun:
    """A running bench (context manager): nodes up on enter, all stopped on exit."""

    def __init__(self, opts: UpOptions, log: Log = print, progress: Progress | None = None) -> None:
        self.opts, self.cfg, self.log, self.progress = opts, opts.config, log, progress
        self.topics = keys.Topics(opts.root)
        self.lockstep = self.cfg.runtime.clock is Clock.lockstep
        self.run_dir = Path(opts.run_dir or tempfile.mkdtemp(prefix="ghost-run-")).resolve()
        self.session: Any = None
        self.supervisor: Supervisor | None = None
        self.events: list[dict] = []
        self.want_closed = False
        self.exit_codes: dict[str, int | None] = {}

    def _argv(self, name: str, calibration: Path, epoch_ns: int) -> list[str]:
        argv = [sys.executable, "-m", NODE_MODULE, "node", name, "--config", str(self.run_dir / "bench.json"),
                "--port", str(self.cfg.runtime.bus.port), "--root", self.opts.root,
                "--calibration", str(calibration), "--epoch-ns", str(epoch_ns)]
        if name == "recorder":
            argv += ["--record", str(Path(self.opts.record).resolve())]
        if name == "clock" and self.opts.duration_s is not None:
            argv += ["--run-s", repr(self.opts.duration_s)]
            if self.opts.loop == "closed":
                argv += ["--close-at-s", repr(self.open_loop_s)]
        return argv

    @property
    def open_loop_s(self) -> float:
        if self.opts.open_loop_s is not None:
            return self.opts.open_loop_s
        if self.opts.duration_s is None:
            return self.cfg.runtime.supervisor.open_loop_s
        return min(self.cfg.runtime.supervisor.open_loop_s, self.opts.duration_s / 3)

    @property
    def n_ticks(self) -> int | None:
        """Ticks of a lockstep run (the clock's ``--run-s``; ``None``: until stopped)."""
        if self.opts.duration_s is None:
            return None
        return int(round(self.opts.duration_s * self.cfg.loop.rate_hz))

    def run_lockstep(self, stop: threading.Event) -> None:
        """Wait for the clock's last tick (progress from its state), then for the science camera's."""
        n = self.n_ticks
        while not self.supervisor.wait_finished("clock", stop, timeout_s=0.5):
            if stop.is_set():
                return
            if self.progress is not None and n is not None:
                tick = self.states(["clock"], timeout_s=0.5)["clock"].get("tick")
                if isinstance(tick, int):
                    self.progress("lockstep ticks", tick + 1, n)
        if n is None:  # until stopped: the clock never finishes by itself
            return
        if self.progress is not None:
            self.progress("lockstep ticks", n, n)
        if "sci" not in self.supervisor.nodes:
            return
        deadline = time.monotonic() + LAST_TICK_WAIT_S  # it is not in the tick barrier: let it catch up
        while not stop.is_set() and time.monotonic() < deadline:
            tick = self.states(["sci"])["sci"].get("tick")
            if isinstance(tick, int) and tick >= n - 1:
                return
            stop.wait(0.05)
        self.log(f"the science camera did not integrate the last tick {n - 1} within {LAST_TICK_WAIT_S} s")

    def node_names(self) -> list[str]:
        return [n for n in START_ORDER if (n != "recorder" or self.opts.record) and (n != "clock" or self.lockstep)
                and (n != "policy" or uses_policy_node(self.cfg))]

    def __enter__(self) -> BenchRun:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.opts.record is not None:  # --record FILE overwrites FILE (a restarted recorder never does)
            Path(self.opts.record).unlink(missing_ok=True)
        (self.run_dir / "bench.json").write_text(self.cfg.model_dump_json(indent=1))
        # the nodes' code loads in the fork server while the calibration is prepared
        zygote = Zygote(NODE_PRELOAD, self.run_dir / "logs" / "zygote.log", node_env())
        try:
            calibration = prepare(self.cfg, self.run_dir, self.opts.calibration, self.progress)
            port = self.cfg.runtime.bus.port
            try:
                self.session = zenoh.open(router_config(port, None, self.cfg.runtime.bus.lowlatency))
            except Exception as exc:  # noqa: BLE001 - zenoh reports a busy port as a generic error
                raise BenchError(f"cannot listen on 127.0.0.1:{port} ({exc}); another bench running? "
                                 f"set [runtime.bus] port or --port") from None
        except BaseException:
            zygote.close()
            raise
        sv = self.cfg.runtime.supervisor
        self.supervisor = Supervisor(self.session, self.opts.root, self.run_dir / "logs",
                                     max_restarts=sv.max_restarts, start_timeout_s=sv.start_timeout_s,
                                     on_event=self._on_supervisor_event, zygote=zygote)
        epoch_ns = time.time_ns()
        try:
            names = self.node_names()
            self.supervisor.start([[(n, self._argv(n, calibration, epoch_ns), n != "clock") for n in wave if n in names]
                                   for wave in START_WAVES])
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _on_supervisor_event(self, event: dict) -> None:
        self.events.append(event)
        self.log(f"supervisor: {event}")
        if event["event"] == "restarted" and event["node"] == "rtc" and self.want_closed:
            # a restarted RTC comes back with the loop open, and stays so: closing a loop after a crash is
            # the operator's call (up to 2026-12-17 ghost up closed it again by itself)
            self.want_closed = False
            self.log("the RTC restarted with the loop open; `ghost loop close` closes it")

    def control(self, verb: str, request: dict | None = None, timeout_s: float = 5.0) -> Any:
        return bus.query_json(self.session, self.topics.control("rtc", verb), request or {}, timeout_s=timeout_s)

    def states(self, names: list[str] | None = None, timeout_s: float = 2.0) -> dict[str, Any]:
        out = {}
        for name in names or self.node_names():
            try:
                out[name] = bus.query_json(self.session, self.topics.state(name), timeout_s=timeout_s)
            except (TimeoutError, bus.RemoteError) as exc:
                out[name] = {"error": str(exc)}
        return out

    def usage(self) -> dict[str, dict[str, float | None]]:
        """Resident memory (MB) and CPU seconds so far of every node process."""
        return {n: {"rss_mb": rss_mb(p), "cpu_s": cpu_s(p)} for n, p in self.pids().items()}

    def pids(self) -> dict[str, int | None]:
        return {n: p.pid for n, p in self.supervisor.nodes.items()} if self.supervisor else {}

    def finish(self) -> None:
        """Open the loop (the DM goes to its flat) before the nodes stop, so no watchdog fires."""
        self.want_closed = False
        try:
            if not self.lockstep and self.control("status").get("loop") == "closed":
                self.control("open")
        except (TimeoutError, bus.RemoteError):
            pass

    def __exit__(self, *exc: object) -> None:
        if self.supervisor is not None:
            self.exit_codes = self.supervisor.stop(STOP_ORDER)
            self.supervisor = None
        if self.session is not None:
            self.session.close()
            self.session = None


STREAM_COUNTERS = {"slm_phase": ("slm", "published"), "wfs_frame": ("wfs", "published"),
                   "dm_command": ("rtc", "commands"), "dm_state": ("dm", "applied"),
                   "sci_frame": ("sci", "published"), "rtc_frames": ("rtc", "frames")}


def counter_change(before: dict, after: dict, node: str, field: str) -> int | None:
    """A node's counter in ``after`` less in ``before`` (two snapshots of the node states, ``BenchRun.states``);
    None where either snapshot lacks it (the node's state query failed)."""
    a, b = before.get(node, {}).get(field), after.get(node, {}).get(field)
    return b - a if isinstance(a, int) and isinstance(b, int) else None


def state_errors(states: dict) -> dict[str, str]:
    """The nodes whose state query failed in a snapshot of the node states, with why."""
    return {name: st["error"] for name, st in states.items() if "error" in st}


def stream_rates(before: dict, after: dict, dt_s: float) -> dict[str, dict[str, float]]:
    """Messages and rate per stream between two snapshots of the node states."""
    out = {}
    for stream, (node, field) in STREAM_COUNTERS.items():
        n = counter_change(before, after, node, field)
        if n is not None:
            out[stream] = {"count": n, "rate_hz": n / dt_s if dt_s > 0 else 0.0}
    return out


def run_up(opts: UpOptions, stop: threading.Event, log: Log = print, progress: Progress | None = None
           ) -> dict[str, Any]:
    """Run the bench for ``opts.duration_s`` (closing the loop if asked) and return the summary."""
    run = BenchRun(opts, log, progress)
    with run:
        before, t0 = run.states(), time.monotonic()
        if run.lockstep:
            run.want_closed = opts.loop == "closed"
            run.run_lockstep(stop)
        else:
            if opts.loop == "closed" and not stop.wait(run.open_loop_s):
                run.want_closed = True
                log(f"closing the loop: {run.control('close')}")
            stop.wait(None if opts.duration_s is None else max(0.0, opts.duration_s - (time.monotonic() - t0)))
        dt = time.monotonic() - t0
        after = run.states(timeout_s=STATE_TIMEOUT_S)
        status = after.get("rtc", {})
        run.finish()
    summary = {"clock": opts.config.runtime.clock.value, "rate_hz": opts.config.loop.rate_hz,
               "duration_s": dt, "run_dir": str(run.run_dir), "loop": opts.loop,
               "streams": stream_rates(before, after, dt), "latency": status.get("latency"),
               "residual": {"wfe_ol": status.get("wfe_ol"), "wfe_cl": status.get("wfe_cl")},
               "rtc": {k: status.get(k) for k in ("frames", "commands", "missed", "stale", "rejected",
                                                     "overruns", "divergences", "loop", "frame_sched",
                                                     "bus_sched")},
               "restarts": {e["node"]: e["restarts"] for e in run.events if e["event"] == "restarted"},
               "exit_codes": run.exit_codes, "interrupted": stop.is_set(),
               "state_errors": state_errors(after),
               "recording": str(Path(opts.record).resolve()) if opts.record else None}
    ol, cl = summary["residual"]["wfe_ol"], summary["residual"]["wfe_cl"]
    if ol and cl:
        summary["residual"]["reduction"] = ol / cl
    if opts.record:
        from tools.replay.info import summarise_recording
        summary["recording_report"] = summarise_recording(opts.record, opts.config.runtime.rtc.settle_s)
    return summary
