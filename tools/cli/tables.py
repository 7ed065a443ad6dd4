"""The terminal side of the bench CLI: progress bars, summary tables, waiting on events."""
from __future__ import annotations

import threading
from typing import Any

from rich.console import Console
from rich.table import Table

from rtc.transport import bus, keys
from rtc.latency import STAGES

from tools.cli.progress import print_wide

SUMMARY_STAGES = ("camera", "transport", "compute", "publish", "dm", "frame_to_dm", "readout_to_dm")


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def latency_table(latency: dict[str, dict] | None, title: str) -> Table:
    t = Table(title=title)
    for col in ("stage", "from -> to", "n", "p50 [us]", "p99 [us]", "p99.9 [us]", "max [us]"):
        t.add_column(col, justify="left" if col in ("stage", "from -> to") else "right")
    for stage in SUMMARY_STAGES:
        s = (latency or {}).get(stage)
        if s:
            a, b = STAGES[stage]
            t.add_row(stage, f"{a} -> {b}", str(s["n"]), _us(s["p50_us"]), _us(s["p99_us"]), _us(s["p999_us"]),
                      _us(s["max_us"]))
    return t


def print_summary(summary: dict[str, Any]) -> None:
    out = Console()
    t = Table(title=f"ghost up: {summary['clock']} clock, loop {summary['rate_hz']:g} Hz, "
                    f"{summary['duration_s']:.1f} s")
    t.add_column("stream")
    t.add_column("messages", justify="right")
    t.add_column("rate [Hz]", justify="right")
    for name, s in summary["streams"].items():
        t.add_row(name, str(s["count"]), f"{s['rate_hz']:.1f}")
    out.print(t)
    out.print(latency_table(summary.get("latency"), "latency (RTC stamps, wall clock)"))
    r = summary["residual"]
    red = f"   reduction x{r['reduction']:.2f}" if r.get("reduction") else ""
    fmt = lambda x: "-" if x is None else f"{x:.2e}"  # noqa: E731
    out.print(f"residual WFE [V]: open loop {fmt(r['wfe_ol'])}   closed loop {fmt(r['wfe_cl'])}{red}")
    for name, error in (summary.get("state_errors") or {}).items():
        out.print(f"[yellow]{name}: no answer to the state query at the end ({error}): its counters are unknown[/yellow]")
    out.print(f"rtc: {summary['rtc']}")
    if summary.get("restarts"):
        out.print(f"restarts: {summary['restarts']}")
    if summary.get("recording_report"):
        print_info(summary["recording_report"])
    out.print(f"run directory (logs): {summary['run_dir']}")
    if summary.get("recording"):
        out.print(f"recording: {summary['recording']}")


def print_info(report: dict[str, Any]) -> None:
    out = Console()
    t = Table(title=f"{report['path']}" + ("  (truncated: read up to the last complete chunk)"
                                          if report["truncated"] else ""))
    for col in ("topic", "schema", "messages", "rate [Hz]", "loop frames [Hz]", "missed", "missed [%]"):
        t.add_column(col, justify="left" if col in ("topic", "schema") else "right", no_wrap=True)
    for name, s in report["topics"].items():
        missed = s.get("missing")
        frame_rate = s.get("frame_rate_hz")
        t.add_row(name, s["schema"], str(s["count"]), f"{s['rate_hz']:.1f}",
                  "-" if frame_rate is None else f"{frame_rate:.1f}", "-" if missed is None else str(missed),
                  "-" if missed is None else f"{100 * s['missing_fraction']:.3f}")
    print_wide(t)
    if report.get("full") is False:
        out.print("from the file's index (rates good to a chunk's span); --full reads every message for the "
                  "missed frames and the OL/CL residual")
    elif report.get("indexed") is False:
        out.print("this file has no index (its recorder did not close it): every message was read")
    for name, s in report["topics"].items():
        if s.get("not_applied"):
            n = s["not_applied"]
            out.print(f"{name}: {n} command{'s' if n > 1 else ''} not applied (not missed): a newer one came "
                      "first, and the DM applies the newest")
    lost = report.get("recorder") or {}
    if lost.get("dropped"):
        out.print("[yellow]the recorder fell behind and dropped: " + ", ".join(
            f"{k} {n}" for k, n in lost["dropped"].items()) + "[/yellow]")
    if lost.get("unwritten"):
        out.print("[yellow]the recorder was stopped with these still queued, and did not write them: " + ", ".join(
            f"{k} {n}" for k, n in lost["unwritten"].items()) + "[/yellow]")
    if lost.get("rejected"):
        out.print("the recorder refused malformed messages: " + ", ".join(f"{k} {n}" for k, n in lost["rejected"].items()))
    r = report.get("residual") or {}
    if r.get("wfe_ol") is not None or r.get("wfe_cl") is not None:
        fmt = lambda x: "-" if x is None else f"{x:.2e}"  # noqa: E731
        red = f"   reduction x{r['reduction']:.2f}" if r.get("reduction") else ""
        out.print(f"residual WFE [V]: open loop {fmt(r['wfe_ol'])} ({r['n_ol']} frames)   "
                  f"closed loop {fmt(r['wfe_cl'])} ({r['n_cl']} frames){red}")
    out.print(f"metadata: {', '.join(report['metadata']) or '-'}   attachments: "
              f"{', '.join(report['attachments']) or '-'}")
    sw = report.get("software")
    out.print("written by " + (f"{sw.get('package')} {sw.get('version')}, commit {sw.get('commit')}"
                               + (" (with uncommitted changes)" if sw.get("dirty") == "true" else "")
                               if sw else "a ghost older than 2026-12-17 (no software record)"))


def print_latency_bench(result: dict[str, Any]) -> None:
    out = Console(stderr=True)
    j = result.get("machine_jitter")
    if j:
        out.print(f"machine alone ({j['policy']}, CPU latency limit {j.get('cpu_latency')}, {j['seconds']:g} s): "
                  f"wake-up late p50 {j['p50_us']:.0f} us, "
                  f"p99.9 {j['p999_us']:.0f} us, max {j['max_us']:.0f} us, "
                  f"{j['late_over_loop_period_per_s']:.1f}/s later than a {j['loop_rate_hz']:g} Hz period")
    f = result.get("floor")
    if f:
        m, h = f["cold_mvm"], f["link_hop"]
        out.print(f"floor: bare MVM + leak on a cold cache p50 {m['p50_us']:.0f} / p99 {m['p99_us']:.0f} us, "
                  f"one local-link hop p50 {h['p50_us']:.0f} / p99 {h['p99_us']:.0f} us")
    for rate, r in result["rates"].items():
        if "error" in r:
            out.print(f"[red]{rate} Hz: not measured: {r['error']}[/red]")
            continue
        out.print(latency_table(r["latency"], f"{rate} Hz: {r['achieved_rate_hz']:.0f} Hz achieved, "
                                              f"{100 * r['handled_fraction']:.2f} % handled, camera {r['camera']}"))
        rss = ", ".join(f"{n} {v['start']:.0f}->{v['end']:.0f}" for n, v in r["rss_mb"].items()
                        if v["start"] is not None and v["end"] is not None)
        out.print(f"RSS [MB]: {rss}")
        s = r.get("host_stalls")
        if s:
            line = (f"host stalls ({s['watch']}, later than {s['threshold_us']:g} us): {s['count']} "
                    f"({s['per_s']:.1f}/s, longest {s['longest_us']:.0f} us, {s['stalled_ms']:.1f} ms in all)")
            if "frames_missed_outside_stalls" in s:
                line += (f"; frames not handled {s['frames_missed_in_stalls']} in them, "
                         f"{s['frames_missed_outside_stalls']} outside "
                         f"({100 * s['handled_fraction_outside_stalls']:.2f} % handled outside); compute overruns "
                         f"{s['compute_overruns_in_stalls']} in them, {s['compute_overruns_outside_stalls']} outside")
            out.print(line)
        if r.get("monitor"):
            trips = r.get("dm_watchdog_trips")
            out.print(f"monitor and browser attached ({r['monitor']['page']}): DM watchdog trips "
                      f"{'unknown (the DM did not answer)' if trips is None else trips}")
        for what, error in (r.get("node_state_errors") or {}).items():
            out.print(f"[yellow]state query at the window's {what}: {error}[/yellow]")
        q = r.get("ratios")
        if q:
            out.print("over the floor: compute p50 {0} p99 {1}; frame -> DM p50 {2} p99 {3}".format(
                *(f"{v:.1f}x" if v is not None else "-" for v in (
                    q["compute_p50_over_cold_mvm"], q["compute_p99_over_cold_mvm"],
                    q["frame_to_dm_p50_over_chain_floor"], q["frame_to_dm_p99_over_chain_floor"]))))
        rec = r.get("recording")
        if rec:
            low = min((v["kept_fraction"] for v in rec["streams"].values()), default=None)
            kept = ", ".join(f"{t.split('/', 1)[-1]} {100 * v['kept_fraction']:.2f} %" for t, v in rec["streams"].items())
            out.print(f"recorded ({rec['path']}): {kept}" + ("" if low is None else f"; lowest {100 * low:.2f} %"))
        frames, commands = r.get("rtc_frames_via"), r.get("dm_commands_via")
        if frames and commands:
            out.print(f"by local link / by Zenoh since the nodes started: frames {frames['link']} / "
                      f"{frames['zenoh']}, commands {commands['link']} / {commands['zenoh']}; "
                      f"caught busy-waiting: frames {r.get('rtc_frames_polled') or 0}, "
                      f"commands {r.get('dm_commands_polled') or 0}")
        if r.get("loop") != "closed":
            why = (r.get("last_divergence") or {}).get("reason", "unknown")
            when = "during the warm-up" if r.get("opened_in_warmup") else "during the measured window"
            out.print(f"[yellow]the loop opened itself {when} ({why}): the RTC then sends no commands, so "
                      f"these figures are not those of a closed loop[/yellow]")


class CalibrationWaiter:
    """Waits on the RTC events for the end of a calibration (``calibration_done|failed``)."""

    def __init__(self, session: Any, topics: keys.Topics, console: Console | None = None) -> None:
        self.result: dict | None = None
        self.console = console or Console(stderr=True)
        self._done = threading.Event()
        self._sub = bus.subscribe_json(session, topics.rtc_events, self._on_event)

    def _on_event(self, msg: bus.JsonMessage | None, reason: Any) -> None:
        if msg is None or not isinstance(msg.value, dict):
            return
        event = msg.value.get("event", "")
        if event == "calibration_progress":
            v = msg.value
            self.console.print(f"  {v['stage']}: {v['k']}/{v['n']}")
        elif event in ("calibration_done", "calibration_failed"):
            self.result = msg.value
            self._done.set()

    def wait(self, timeout_s: float) -> dict | None:
        self._done.wait(timeout_s)
        self._sub.close()
        return self.result


def wait_calibration(session: Any, topics: keys.Topics) -> CalibrationWaiter:
    return CalibrationWaiter(session, topics)
