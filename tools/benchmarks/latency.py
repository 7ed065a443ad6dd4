"""``ghost bench latency``: the distributed bench in real time at several loop rates.

For each rate: start the bench (real-time clock, no recording), close the
loop (at a gain that keeps it stable with the loop delay of that rate, see
:func:`stable_gain`), let it settle for ``warmup_s``, reset the RTC's counters and latency
log, run ``duration_s``, read the RTC status. Reported per rate: p50, p99,
p99.9 and max of every latency stage (``rtc.latency.STAGES``), the achieved
loop rate, the frames handled and dropped against the nominal rate, budget
overruns, the WFS camera mode, and each node's resident memory (VmRSS) at
the start and the end of the measured window. Before the first rate, with
no node running, a ``jitter_probe_s`` probe of the machine's own wake-up
lateness (:mod:`tools.benchmarks.jitter`) goes into ``machine_jitter``, and the
cold bare MVM and one local-link hop into ``floor`` (:mod:`tools.benchmarks.floor`):
the floor under every figure, which on a virtual machine changes from host to
host; each rate carries its figures as ``ratios`` to that floor. With
``record`` each rate's run is recorded (the recorder runs, as in a user's run)
and ``recording`` gives, per loop stream, the fraction of its frames the
recording kept (``ghost info``'s table). With ``monitor`` a ``ghost monitor``
and headless Chromium on its page run beside each rate, and the DM's
watchdog trips are counted (``dm_watchdog_trips``). Through each measured
window a compiled thread at the top real-time priority watches the loop's
CPU for the host's stalls (:mod:`tools.benchmarks.stalls`): ``host_stalls``
says how many and how long, and which of the frames not handled and of the
compute overruns they explain, from the window's ``rtc/latency`` rows. Prints JSON.
"""
from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rtc.transport import bus, sched
from rtc.transport.runtime import isolates_rtc, shares_loop_cpu

from tools.benchmarks.floor import measure_floor, ratios
from tools.benchmarks.jitter import measure_wakeups
from tools.benchmarks.stalls import StallWatch, attribute
from tools.benchmarks.monitor_load import MonitorUnavailable, attached_monitor
from tools.assembly.config import BenchConfig
from tools.ops.up import STATE_TIMEOUT_S, BenchRun, Progress, UpOptions, counter_change, rss_mb, state_errors

Log = Callable[[str], None]
FINAL_ROWS_S = 0.5  # after the window, the wait for its last rtc/latency rows (published once final)


def integrator_limit(rate_hz: float, chain_s: float) -> float:
    """The gain above which an integrator with a loop delay of ``chain_s`` at ``rate_hz`` is unstable.

    An integrator with a d-frame loop delay is stable for g < 2 sin(pi / (4 d - 2))
    (2, 1, 0.62, 0.45 ... for d = 1, 2, 3, 4), with d = 1 + ceil(chain_s x rate).
    """
    d = 1 + math.ceil(chain_s * rate_hz)
    return 2 * math.sin(math.pi / (4 * d - 2))


def stable_gain(rate_hz: float, gain: float, chain_s: float = 3e-3) -> float:
    """The configured gain, or less above 350 Hz where the loop delay spans several frames.

    Taking 3 ms for the camera model, bus, RTC and DM chain with its tail on a
    shared machine, above 350 Hz the benchmark takes half of
    :func:`integrator_limit` so that the loop stays closed and the whole chain
    is measured: it measures time, not correction.
    """
    if rate_hz <= 350.0:
        return gain
    return min(gain, integrator_limit(rate_hz, chain_s) / 2)


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def kept(summary: dict[str, Any]) -> dict[str, Any]:
    """Per loop stream of a recording's summary (``summarise_recording``): frames expected, missing, and the
    fraction kept; where the summary has the recorder's counts, how many of the missing the recorder itself
    dropped (it fell behind, or stopped writing at the end) and how many never reached it (never sent, or
    lost on the way)."""
    recorder = summary.get("recorder")
    lost: dict[str, int] = {}
    for name in ("dropped", "unwritten"):
        for key, n in ((recorder or {}).get(name) or {}).items():
            lost[key] = lost.get(key, 0) + int(n)
    out = {}
    for topic, entry in summary["topics"].items():
        if "expected" in entry:
            out[topic] = {"expected": entry["expected"], "missing": entry["missing"],
                          "kept_fraction": 1.0 - entry["missing_fraction"]}
            if recorder is not None:
                dropped = min(lost.get(topic, 0), entry["missing"])
                out[topic] |= {"recorder_dropped": dropped, "never_reached_recorder": entry["missing"] - dropped}
    return out


def _ask(run: BenchRun, verb: str, tries: int = 3, timeout_s: float = 10.0) -> Any:
    """A control query to the RTC, asked again when a loaded machine leaves it unanswered."""
    for _ in range(tries - 1):
        with contextlib.suppress(TimeoutError, bus.RemoteError):
            return run.control(verb, timeout_s=timeout_s)
    return run.control(verb, timeout_s=timeout_s)


def stall_cpu(cfg: BenchConfig, rate_hz: float) -> int | None:
    """The CPU the host-stall watch runs on: the isolated RTC's, or the loop threads' (None: any)."""
    s = cfg.runtime.sched
    if isolates_rtc(s, rate_hz) or shares_loop_cpu(s, rate_hz):
        return sched.chosen_cpu(s.rtc_cpu)
    return None


def measure_rate(cfg: BenchConfig, rate_hz: float, duration_s: float, warmup_s: float, stop: threading.Event,
                 root: str, log: Log, progress: Progress | None = None,
                 record: Path | None = None, monitor: bool = False, stall_watch: bool = True) -> dict[str, Any]:
    """One rate: the bench up, loop closed, ``duration_s`` measured after ``warmup_s``.

    ``monitor``: ``ghost monitor`` and headless Chromium on its page run through the warm-up and
    the measured window (:mod:`tools.benchmarks.monitor_load`). ``stall_watch``: the host's stalls
    watched on the loop's CPU through the window, and the misses and overruns they explain counted apart
    (:mod:`tools.benchmarks.stalls`).
    """
    gain = stable_gain(rate_hz, cfg.loop.gain)
    c = cfg.with_changes(loop={"rate_hz": rate_hz, "gain": gain}, runtime={"clock": "realtime"})
    opts = UpOptions(c, duration_s=duration_s, loop="closed", root=root, record=record)
    with BenchRun(opts, log, progress) as run, contextlib.ExitStack() as attached:
        camera = bus.query_json(run.session, run.topics.config("wfs"))["camera"]
        monitor_info = None
        if monitor:
            monitor_info = attached.enter_context(attached_monitor(c.runtime.bus.port, root, run.run_dir / "logs"))
        stop.wait(0.5)
        run.want_closed = True
        _ask(run, "close")
        stop.wait(warmup_s)
        opened_in_warmup = _ask(run, "status")["loop"] != "closed"
        if opened_in_warmup:  # it diverged (reported below); measure the closed loop anyway
            _ask(run, "close")
        _ask(run, "reset")
        rows: list[list[int]] = []  # the frames' stamps (rtc/latency), for what the host's stalls explain
        t_window_ns = time.time_ns()

        def on_rows(message: bus.JsonMessage | None, _reason: Any) -> None:
            value = message.value if message is not None else None
            if isinstance(value, dict) and isinstance(value.get("rows"), list):
                rows.extend(value["rows"])

        latency_rows = bus.subscribe_json(run.session, run.topics.rtc_latency, on_rows) if stall_watch else None
        pids = run.pids()
        # states first: a node's first reply to the supervisor's session grows its RSS once (~10 MB
        # for the DM, zenoh's buffers for that link), which is not the run's memory behaviour
        before, t0 = run.states(timeout_s=STATE_TIMEOUT_S), time.monotonic()
        rss_start = {n: rss_mb(p) for n, p in pids.items()}
        load_start = _loadavg()
        watch = StallWatch(stall_cpu(c, rate_hz)).start() if stall_watch else None
        stop.wait(duration_s)
        if watch is not None:
            watch.stop()
        status = _ask(run, "status")
        after, dt = run.states(timeout_s=STATE_TIMEOUT_S), time.monotonic() - t0
        rss_end = {n: rss_mb(p) for n, p in pids.items()}
        if latency_rows is not None:
            stop.wait(FINAL_ROWS_S)  # the window's last rows (published once final)
            latency_rows.close()
        run.finish()  # the loop opened before the nodes stop: the camera stops first, and the DM's watchdog
        # would fire in closed loop (a trip at the end of every run's log and recording)
    # the frames the RTC counted since its reset, against the time it counted them over (its own clock): the
    # window between the two state queries here is longer or shorter by their replies' times
    counted_s = status.get("counted_s") or dt
    expected = rate_hz * counted_s
    stalls = None
    if watch is not None:
        period_ns = int(round(1e9 / rate_hz))
        window = [r for r in rows if len(r) == 8 and r[4] >= t_window_ns and r[4] <= t_window_ns + dt * 1e9]
        stalls = {**watch.describe(period_ns),
                  **attribute(watch, np.array(window, np.int64), period_ns, status["budget_us"]["compute_us"])}
    recording = None
    if record is not None:
        from tools.replay.info import summarise_recording

        recording = {"path": str(record), "streams": kept(summarise_recording(record))}
    failed = {f"{when} {name}": error for when, states in (("start", before), ("end", after))
              for name, error in state_errors(states).items()}
    return {
        "rate_hz": rate_hz, "gain": gain, "window_s": dt, "camera": camera,
        "superseded_frames": status.get("superseded"),
        "achieved_rate_hz": status["frames"] / counted_s, "expected_frames": int(round(expected)),
        "handled_frames": status["frames"], "handled_fraction": status["frames"] / expected,
        "host_stalls": stalls,
        "frames_dropped": max(0, int(round(expected)) - status["frames"]),
        "wfs_skipped": counter_change(before, after, "wfs", "skipped"),
        "rtc_missed": status["missed"], "rtc_stale": status["stale"],
        "rejected": status["rejected"], "overruns": status["overruns"], "budget_us": status["budget_us"],
        "loop": status["loop"], "divergences": status["divergences"], "opened_in_warmup": opened_in_warmup,
        "rtc_frame_thread": status.get("frame_sched"),
        "rtc_frame_cpus": status.get("frame_cpus"),
        "rtc_matrix": status.get("matrix"),
        "rtc_bus_threads": status.get("bus_sched"),
        "cpu_latency_limit": status.get("cpu_latency"),
        "rtc_cpus": status.get("cpus"),
        "rtc_frames_via": status.get("frames_via"),
        "rtc_frames_polled": status.get("frames_polled"),
        "dm_commands_via": after.get("dm", {}).get("commands_via"),
        "dm_commands_polled": after.get("dm", {}).get("commands_polled"),
        "last_divergence": status.get("last_divergence"),
        "rtc_dm_states": status.get("dm_states"),
        "wfe_cl": status["wfe_cl"], "latency": status["latency"],
        "rss_mb": {n: {"start": rss_start[n], "end": rss_end[n]} for n in pids},
        "loadavg": {"start": load_start, "end": _loadavg()}, "run_dir": str(run.run_dir),
        "recording": recording,
        "monitor": monitor_info,
        "dm_watchdog_trips": counter_change(before, after, "dm", "watchdog"),
        "dm_watchdog_trips_since_start": after.get("dm", {}).get("watchdog"),  # the warm-up's too
        "node_state_errors": failed,  # the counters above that need them are null
    }


def run_latency_bench(cfg: BenchConfig, rates: tuple[float, ...] = (350.0, 1000.0, 5000.0),
                      duration_s: float = 10.0, warmup_s: float = 2.0, stop: threading.Event | None = None,
                      root: str = "ghostlat", log: Log = print, progress: Progress | None = None,
                      jitter_probe_s: float = 3.0, record_dir: Path | None = None,
                      floor: bool = True, monitor: bool = False, stall_watch: bool = True) -> dict[str, Any]:
    """All rates, one after the other (see module docstring); ``jitter_probe_s`` 0 skips the probe.

    ``record_dir``: record each rate to ``latency-<rate>Hz.mcap`` there. ``floor``: measure the floor.
    ``monitor``: the live monitor and a browser attached during each rate.
    """
    stop = stop or threading.Event()
    out: dict[str, Any] = {"clock": "realtime (wall clock)", "duration_s": duration_s, "warmup_s": warmup_s,
                           "cpus": os.cpu_count(), "budget_us": cfg.runtime.rtc.budget.model_dump(),
                           "controller": cfg.loop.controller, "law": dict(cfg.loop.law), "rates": {}}
    if jitter_probe_s > 0:
        log(f"machine wake-up jitter, {jitter_probe_s:g} s with no node running")
        out["machine_jitter"] = measure_wakeups(jitter_probe_s, rt_priority=cfg.runtime.sched.rt_priority,
                                                loop_rate_hz=cfg.loop.rate_hz,
                                                cpu_latency_us=cfg.runtime.sched.cpu_latency_us)
    if floor:
        log("floor: the bare MVM on a cold cache, one local-link hop")
        out["floor"] = measure_floor()
    for rate in rates:
        if stop.is_set():
            break
        log(f"latency bench at {rate:g} Hz")
        record = None if record_dir is None else Path(record_dir) / f"latency-{rate:g}Hz.mcap"
        try:
            r = measure_rate(cfg, rate, duration_s, warmup_s, stop, f"{root}{int(rate)}", log, progress, record,
                             monitor, stall_watch)
        except (TimeoutError, bus.RemoteError, MonitorUnavailable) as exc:  # say so, go on with the next rate
            what = ("the monitor could not be attached" if isinstance(exc, MonitorUnavailable)
                    else "the RTC did not answer its control queries")
            log(f"{rate:g} Hz: no measurement, {what} ({exc})")
            out["rates"][f"{rate:g}"] = {"rate_hz": rate, "error": str(exc)}
            continue
        if floor:
            r["ratios"] = ratios(r, out["floor"])
        out["rates"][f"{rate:g}"] = r
    return out
