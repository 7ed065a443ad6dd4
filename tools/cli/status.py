"""``ghost status``: the monitor's facts, once, in the terminal.

:func:`collect_status` asks the bench over the bus (liveliness tokens, every
live node's ``state`` queryable twice ``interval_s`` apart for the current
stream rates, the RTC's ``status`` control); :func:`status_tables` lays the
answer out as rich tables. The library never prints.
"""
from __future__ import annotations

import time
from typing import Any

import zenoh
from rich.table import Table

from rtc.transport import bus, keys

from tools.cli.tables import latency_table
from tools.ops.up import stream_rates

NODE_COUNTERS = ("published", "applied", "received", "commands_polled", "frames", "commands", "written", "tick")
DROP_FIELDS = ("missed", "stale", "skipped", "clipped_commands", "watchdog", "divergences")


def _states(session: zenoh.Session, topics: keys.Topics, names: list[str], timeout_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in names:
        try:
            state = bus.query_json(session, topics.state(name), timeout_s=timeout_s)
            # the DM's applied commands (a list) are too long for a table; the RTC's command count stays
            out[name] = ({k: v for k, v in state.items() if not (k == "commands" and isinstance(v, list))}
                         if isinstance(state, dict) else state)
        except (TimeoutError, bus.RemoteError) as exc:
            out[name] = {"error": str(exc)}
    return out


def collect_status(session: zenoh.Session, root: str = keys.ROOT, interval_s: float = 1.0,
                   timeout_s: float = 3.0) -> dict[str, Any]:
    """Alive nodes, their states, stream rates over ``interval_s`` and the RTC status.

    The RTC entry is ``{"error": ...}`` when no RTC answers (no bench, or
    another root).
    """
    topics = keys.Topics(root)
    deadline = time.monotonic() + timeout_s
    alive = bus.alive_nodes(session, root, timeout_s)
    while not alive and time.monotonic() < deadline:  # a fresh session may not have met the peers yet
        time.sleep(0.1)
        alive = bus.alive_nodes(session, root, timeout_s)
    before, t0 = _states(session, topics, alive, timeout_s), time.monotonic()
    if interval_s > 0:
        time.sleep(interval_s)
    after, dt = _states(session, topics, alive, timeout_s), time.monotonic() - t0
    try:
        rtc = bus.query_json(session, topics.control("rtc", "status"), {}, timeout_s)
    except (TimeoutError, bus.RemoteError) as exc:
        rtc = {"error": str(exc)}
    return {"root": root, "alive": alive, "nodes": after, "rates": stream_rates(before, after, dt),
            "interval_s": dt, "rtc": rtc}


def _via(via: dict | None) -> str | None:
    return None if not via else f"{via.get('link', 0)} / {via.get('zenoh', 0)}"


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.3g}" if 1e-2 <= abs(x) < 1e5 or x == 0 else f"{x:.2e}"
    if isinstance(x, dict):
        return ", ".join(f"{k} {v}" for k, v in x.items()) or "0"
    return str(x)


def law_text(rtc: dict) -> str:
    """The RTC's control law and its per-mode gain factors, if any."""
    text = str(rtc.get("controller", "-"))
    g = rtc.get("modal_gains")
    return text if not g else f"{text}, modal gains {g['min']:.2g}..{g['max']:.2g} (mean {g['mean']:.2g})"


def status_tables(status: dict[str, Any]) -> list[Table]:
    """Nodes, loop and latency tables of a :func:`collect_status` result."""
    nodes = Table(title=f"bench '{status['root']}': {len(status['alive'])} nodes alive")
    for col in ("node", "mean rate [Hz]", "counter", "drops", "rejected"):
        nodes.add_column(col, justify="left" if col == "node" else "right")
    for name, state in status["nodes"].items():
        if "error" in state:
            nodes.add_row(name, "-", "-", "-", state["error"])
            continue
        counters = ", ".join(f"{k} {state[k]}" for k in NODE_COUNTERS if k in state)
        drops = ", ".join(f"{k} {state[k]}" for k in DROP_FIELDS if state.get(k))
        nodes.add_row(name, _fmt(state.get("rate_hz")), counters or "-", drops or "0",
                      _fmt(state.get("rejected", {})))
    rates = Table(title=f"stream rates over the last {status['interval_s']:.1f} s")
    rates.add_column("stream")
    rates.add_column("messages", justify="right")
    rates.add_column("rate [Hz]", justify="right")
    for name, r in status["rates"].items():
        rates.add_row(name, str(r["count"]), f"{r['rate_hz']:.1f}")
    rtc = status["rtc"]
    loop = Table(title="loop (RTC)", show_header=False)
    loop.add_column("quantity")
    loop.add_column("value", justify="right")
    if "error" in rtc:
        loop.add_row("RTC", f"not answering: {rtc['error']}")
        return [nodes, rates, loop]
    ol, cl = rtc.get("wfe_ol"), rtc.get("wfe_cl")
    rows = [("state", rtc.get("loop")), ("gain / leak / modes", f"{rtc.get('gain')} / {rtc.get('leak')} / "
                                                               f"{rtc.get('n_modes')}"),
            ("control law", law_text(rtc)),
            ("frames / commands", f"{rtc.get('frames')} / {rtc.get('commands')}"),
            ("loop rate [Hz] (mean)", rtc.get("rate_hz")), ("missed / stale frames",
                                                            f"{rtc.get('missed')} / {rtc.get('stale')}"),
            ("rejected", rtc.get("rejected")), ("budget overruns", rtc.get("overruns")),
            ("divergences", rtc.get("divergences")),
            ("last divergence", (rtc.get("last_divergence") or {}).get("reason")),
            ("residual WFE OL [V]", ol), ("residual WFE CL [V]", cl),
            ("reduction OL/CL", ol / cl if ol and cl else None), ("calibration", rtc.get("calibration")),
            ("frame thread / zenoh threads", f"{rtc.get('frame_sched')} / {rtc.get('bus_sched')}"),
            ("CPU wake-up latency limit", rtc.get("cpu_latency")), ("RTC's CPUs", rtc.get("cpus")),
            ("frames by local link / by Zenoh", _via(rtc.get("frames_via"))),
            ("frames caught busy-waiting", rtc.get("frames_polled"))]
    for name, value in rows:
        loop.add_row(name, _fmt(value))
    return [nodes, rates, loop, latency_table(rtc.get("latency"), "latency (RTC, us)")]
