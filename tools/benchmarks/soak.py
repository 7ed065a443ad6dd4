"""``ghost bench soak``: the real-time bench closed for a long time, measured interval by interval.

The bench runs as ``ghost up`` runs it (every node, loop closed, the recorder
optional). Every ``interval_s`` the soak takes, per node, the resident memory
and CPU seconds (``/proc``), and from the RTC the frames handled, missed,
overruns, rejects and the latency percentiles of that interval (its counters
are reset at each interval's start), the DM's watchdog trips, and the
supervisor's restarts. The summary gives each node's memory growth from the
end of the warm-up (the first interval) to the end, the restarts, and the
worst interval.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtc.transport import bus
from tools.assembly import memtrace
from tools.assembly.config import BenchConfig
from tools.ops.up import BenchRun, Progress, UpOptions


def _ask(run: BenchRun, verb: str) -> dict[str, Any]:
    return bus.query_json(run.session, run.topics.control("rtc", verb), {}, timeout_s=20.0)


def run_soak(cfg: BenchConfig, duration_s: float, interval_s: float, stop: Any, *, root: str = "ghostsoak",
             record: Any = None, log: Callable[[str], None] = print, progress: Progress | None = None,
             on_row: Callable[[dict[str, Any]], None] | None = None,
             trace_memory: Path | None = None) -> dict[str, Any]:
    """Run the bench closed for ``duration_s``; one row per ``interval_s`` (see the module docstring).

    ``on_row`` gets each row as it is measured (``ghost bench soak`` appends it to a file at once, so an
    interrupted or crashed soak keeps what it measured). ``trace_memory``: every node traces its
    allocations into this directory, a snapshot per interval (:mod:`tools.assembly.memtrace`), and the
    result's ``traced`` gives each node's growth from its first snapshot to its last, by allocation site."""
    c = cfg.with_changes(runtime={"clock": "realtime"})
    before = os.environ.get(memtrace.ENV)
    if trace_memory is not None:  # the nodes inherit it
        os.environ[memtrace.ENV] = memtrace.env_value(Path(trace_memory).resolve(), interval_s)
    try:
        out = _soak(c, cfg, duration_s, interval_s, stop, root, record, log, progress, on_row)
    finally:
        if trace_memory is not None:
            if before is None:
                os.environ.pop(memtrace.ENV, None)
            else:
                os.environ[memtrace.ENV] = before
    if trace_memory is not None:
        names = out["rows"][0]["rss_mb"] if out["rows"] else {}
        out["traced"] = {name: memtrace.growth(Path(trace_memory), name) for name in names}
    return out


def _soak(c: BenchConfig, cfg: BenchConfig, duration_s: float, interval_s: float, stop: Any, root: str, record: Any,
          log: Callable[[str], None], progress: Progress | None,
          on_row: Callable[[dict[str, Any]], None] | None) -> dict[str, Any]:
    opts = UpOptions(c, duration_s=None, loop="closed", root=root, record=record)
    rows: list[dict[str, Any]] = []
    with BenchRun(opts, log, progress) as run:
        run.want_closed = True
        _ask(run, "close")
        _ask(run, "reset")
        t0 = time.monotonic()
        n = max(1, int(round(duration_s / interval_s)))
        for k in range(n):
            if stop.wait(max(0.0, t0 + (k + 1) * interval_s - time.monotonic())):
                break
            status = _ask(run, "status")
            _ask(run, "reset")  # the next interval's counters and latency from zero
            # the states first: a node's first reply is part of its warm-up, not growth
            states = run.states(list(run.pids()))
            usage = run.usage()
            dm = states.get("dm", {})
            restarts = {name: node.restarts for name, node in run.supervisor.nodes.items()}
            lat = status.get("latency") or {}
            rows.append({
                "t_s": round(time.monotonic() - t0, 1), "loop": status.get("loop"),
                "frames": status.get("frames"), "counted_s": status.get("counted_s"),
                "missed": status.get("missed"), "stale": status.get("stale"),
                "overruns": status.get("overruns"), "rejected": status.get("rejected"),
                "divergences": status.get("divergences"),
                "compute_us": {q: lat.get("compute", {}).get(q) for q in ("p50_us", "p99_us", "max_us")},
                "frame_to_dm_us": {q: lat.get("frame_to_dm", {}).get(q) for q in ("p50_us", "p99_us", "max_us")},
                "dm_watchdog": dm.get("watchdog"), "restarts": restarts,
                "rss_mb": {name: u["rss_mb"] for name, u in usage.items()},
                "cpu_s": {name: u["cpu_s"] for name, u in usage.items()},
                "malloc_trim": {name: st.get("malloc_trim") for name, st in states.items()}})
            if on_row is not None:
                on_row(rows[-1])
            if progress is not None:
                progress("soak", k + 1, n)
            if status.get("loop") != "closed":  # it opened itself (reported in the row): measure closed
                log(f"the loop opened itself at {rows[-1]['t_s']} s; closing it again")
                _ask(run, "close")
        run.finish()
    return {"rate_hz": c.loop.rate_hz, "duration_s": duration_s, "interval_s": interval_s, "rows": rows,
            "summary": summarise(rows, cfg.loop.rate_hz, interval_s)}


def handled_fraction(row: dict[str, Any], rate_hz: float, interval_s: float) -> float:
    """The row's frames over the frames due in the RTC's own counting window (reset to status).

    That window is shorter than ``interval_s`` by the time the soak spent reading the nodes' states and
    memory after the reset (a node busy writing a memory snapshot can hold that up by seconds); rows
    from before the RTC reported it fall back to ``interval_s``."""
    window_s = row.get("counted_s") or interval_s
    return row["frames"] / (rate_hz * window_s)


def summarise(rows: list[dict[str, Any]], rate_hz: float, interval_s: float) -> dict[str, Any]:
    """Memory growth per node after the first interval (the warm-up), restarts, the worst interval."""
    if not rows:
        return {}
    first, last = rows[0], rows[-1]
    growth = {name: (None if last["rss_mb"].get(name) is None or first["rss_mb"].get(name) is None
                     else last["rss_mb"][name] - first["rss_mb"][name]) for name in first["rss_mb"]}
    handled = [handled_fraction(r, rate_hz, interval_s) for r in rows if isinstance(r.get("frames"), int)]
    p99 = [r["compute_us"]["p99_us"] for r in rows if r["compute_us"].get("p99_us") is not None]
    return {"intervals": len(rows), "rss_growth_mb_after_warmup": growth,
            "restarts": {name: n for name, n in last["restarts"].items() if n},
            "loop_opened_itself": sum(1 for r in rows if r["loop"] != "closed"),
            "handled_min": min(handled) if handled else None, "handled_mean": sum(handled) / len(handled)
            if handled else None, "compute_p99_us_max": max(p99) if p99 else None,
            "dm_watchdog_trips": last.get("dm_watchdog")}
