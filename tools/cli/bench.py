"""CLI verbs of the distributed bench; :func:`register` adds them to the ``ghost`` app.

``ghost up``, ``ghost node NAME``, ``ghost info FILE``, ``ghost bench latency``
here; ``ghost loop open|close|set|status``, ``ghost calibrate``, ``ghost dm
flat|zero`` and ``ghost router`` in ``tools.cli.control``. Thin verbs:
arguments -> options -> one library call; the library never prints. Also
runnable on its own as ``python -m tools.cli.bench`` (what the supervisor
uses to start nodes).
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Optional

import typer

from tools.cli.tables import print_info, print_latency_bench, print_summary
from tools.cli.progress import StageProgress, progress_bar
from tools.cli.common import (CONFIG, EXIT_INTERRUPTED, JSON_OUT, PORT, ROOT, ZENOH, write_json, LoopMode, bench_config, bus_config, console, fail,
                         stop_on_signals)
from tools.cli.control import calibrate, dm_app, loop_app, router
from tools.assembly.config import BenchConfig
from rtc.transport.runtime import Clock


def warn_unstable_gain(cfg: BenchConfig, closing: bool) -> None:
    """Say so when a real-time loop's gain is above what its expected loop delay allows (it will open)."""
    from tools.benchmarks.latency import integrator_limit, stable_gain

    rate, gain = cfg.loop.rate_hz, cfg.loop.gain
    if not closing or cfg.runtime.clock is not Clock.realtime or rate <= 350.0:
        return
    limit = integrator_limit(rate, chain_s=1e-3)  # frame -> DM p99 of the real-time bench on 2 cores
    if gain > limit:
        console.print(f"[yellow]warning: loop gain {gain:g} at {rate:g} Hz is above {limit:.2f}, the stability "
                      f"limit of an integrator with the real-time bench's loop delay at this rate (frame -> DM "
                      f"up to ~1 ms on a 2-core machine): the loop will likely open itself. Set [loop] gain "
                      f"(ghost bench latency uses {stable_gain(rate, gain):.2f}).[/yellow]")


def up(config: Optional[Path] = CONFIG,
       duration: Optional[float] = typer.Option(None, "--duration", min=0.5,
                                                help="seconds (bench seconds in lockstep); default: until Ctrl-C"),
       loop: LoopMode = typer.Option(LoopMode.closed, "--loop", help="close the loop after the open-loop phase"),
       record: Optional[Path] = typer.Option(None, "--record", help="record every stream to this MCAP file"),
       rate: Optional[float] = typer.Option(None, "--rate", help="loop rate [Hz] (default 350; SLM stays 350)"),
       clock: Optional[Clock] = typer.Option(None, "--clock", help="realtime (wall clock) or lockstep (ticks)"),
       port: Optional[int] = PORT, root: str = ROOT,
       run_dir: Optional[Path] = typer.Option(None, "--run-dir", help="where logs and shared files go"),
       calibration: Optional[Path] = typer.Option(None, "--calibration", help="calibration FITS to use"),
       json_out: Optional[str] = JSON_OUT,
       verbose: bool = typer.Option(False, "-v", help="log supervisor details")) -> None:
    """Start every node under the supervisor, run the loop, print rates, latency and OL/CL residual."""
    from calibration.fits import CalibrationFileError

    from tools.ops.up import BenchError, UpOptions, run_up

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING)
    cfg = bench_config(config, rate, clock, port)
    warn_unstable_gain(cfg, loop.value == "closed")
    stop = stop_on_signals()
    opts = UpOptions(cfg, duration_s=duration, loop=loop.value, record=record, root=root, run_dir=run_dir,
                     calibration=calibration)
    if duration is None:
        console.print("running until Ctrl-C (or SIGTERM); --duration S stops after S seconds")
    try:
        with progress_bar(console, transient=True) as bar:
            summary = run_up(opts, stop, log=lambda m: console.log(m) if verbose else None,
                             progress=StageProgress(bar))
    except (BenchError, CalibrationFileError, RuntimeError) as exc:
        fail(str(exc), code=1)
    if json_out != "-":
        print_summary(summary)
    if json_out is not None:
        write_json(json_out, summary)
    if any(code not in (0, None) for code in summary["exit_codes"].values()):
        fail(f"some nodes did not stop cleanly: {summary['exit_codes']} (logs in {summary['run_dir']}/logs)", 1)
    if summary["interrupted"]:
        raise typer.Exit(EXIT_INTERRUPTED)


def node(name: str = typer.Argument(..., help="recorder, dm, slm, wfs, sci, policy, rtc or clock"),
         config: Optional[Path] = CONFIG, port: Optional[int] = PORT, root: str = ROOT,
         zenoh_config: Optional[Path] = ZENOH,
         calibration: Optional[Path] = typer.Option(None, "--calibration", help="calibration FITS file"),
         epoch_ns: int = typer.Option(0, "--epoch-ns", help="origin of the frame counters (0: now)"),
         run_s: Optional[float] = typer.Option(None, "--run-s", help="clock: bench seconds to run"),
         close_at_s: Optional[float] = typer.Option(None, "--close-at-s", help="clock: close the loop then"),
         record: Optional[Path] = typer.Option(None, "--record", help="recorder: the MCAP file"),
         threads: int = typer.Option(1, "--threads", min=1, help="BLAS threads"),
         verbose: bool = typer.Option(False, "-v", help="info logging")) -> None:
    """Run one node alone (what the supervisor starts; for running nodes on several hosts)."""
    from tools.assembly.nodes import node_context, node_main

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    cfg = bench_config(config, port=port)
    ctx = node_context(cfg, bus_config(cfg.runtime.bus, zenoh_config or cfg.runtime.bus.zenoh_config),
                       root, calibration, epoch_ns, run_s, close_at_s, record)
    raise typer.Exit(node_main(name, cfg, ctx, threads))


def info(path: Path = typer.Argument(..., help="an MCAP recording of the bench"),
         full: bool = typer.Option(False, "--full", help="read every message: missed frames, OL/CL residual"),
         json_out: Optional[str] = JSON_OUT) -> None:
    """Every topic of a recording with its message count and rate, from the file's index (instant);
    --full adds the missed frames and the OL/CL residual."""
    from tools.replay.info import index_of_recording, summarise_recording

    try:
        report = {**summarise_recording(path), "full": True} if full else index_of_recording(path)
    except FileNotFoundError as exc:
        fail(str(exc))
    if json_out != "-":
        print_info(report)
    if json_out is not None:
        write_json(json_out, report)


def bench_latency(json_out: Optional[str] = JSON_OUT,
                  rates: list[float] = typer.Option([350.0, 1000.0, 5000.0], "--rate", help="loop rates [Hz]"),
                  duration: float = typer.Option(10.0, "--duration", min=1.0, help="measured seconds per rate"),
                  warmup: float = typer.Option(2.0, "--warmup", min=0.0, help="closed-loop seconds first"),
                  config: Optional[Path] = CONFIG, port: Optional[int] = PORT,
                  record: Optional[Path] = typer.Option(
                      None, "--record", help="record every rate's run as latency-<rate>Hz.mcap in this directory "
                      "and report the fraction of each loop stream kept"),
                  floor: bool = typer.Option(True, help="measure the floor (cold bare MVM, local-link hop) and "
                                             "report every rate as ratios to it"),
                  monitor: bool = typer.Option(False, "--monitor", help="run ghost monitor and headless Chromium on "
                                               "its page beside each rate (a user watching the bench)"),
                  stall_watch: bool = typer.Option(True, help="watch the loop's CPU for the host's stalls and "
                                                   "count the misses and overruns they explain apart"),
                  controller: Optional[str] = typer.Option(None, "--controller", help="the control law timed "
                                                           "(rtc/controllers.py's names or 'module:Class')"),
                  law: Optional[list[str]] = typer.Option(None, "--law", help="a parameter of the law, KEY=VALUE "
                                                          "(repeat it)")) -> None:
    """The bench in real time at 350 Hz, 1 kHz and 5 kHz: latency per stage, rate, drops, memory."""
    from pydantic import ValidationError

    from tools.assembly.config import describe_validation_error
    from tools.benchmarks.latency import run_latency_bench
    from tools.cli.control import parse_law

    cfg = bench_config(config, port=port)
    if controller is not None or law:
        try:
            cfg = cfg.with_changes(loop={"controller": controller or cfg.loop.controller,
                                         "law": parse_law(law) if law else {}})
        except ValidationError as exc:
            fail(describe_validation_error(exc, {"loop.controller": "--controller", "loop.law": "--law"}))
    if monitor:
        from tools.benchmarks.monitor_load import CHROMIUM

        if not CHROMIUM.is_file():
            fail(f"--monitor needs headless Chromium at {CHROMIUM}: apt-get install chromium "
                 "(deploy/install-test-deps.sh does it)", code=2)
    if record is not None:
        record.mkdir(parents=True, exist_ok=True)
    stop = stop_on_signals()
    with progress_bar(console, transient=True) as bar:
        out = run_latency_bench(cfg, tuple(rates), duration, warmup, stop, log=console.log,
                                progress=StageProgress(bar), record_dir=record, floor=floor, monitor=monitor,
                                stall_watch=stall_watch)
    print_latency_bench(out)
    text = json.dumps(out, indent=2)
    if json_out != "-":  # a benchmark prints its JSON; --json - prints it once
        print(text)
    if json_out is not None:
        write_json(json_out, text)
    if any("error" in r for r in out["rates"].values()):
        raise typer.Exit(1)


def bench_soak(duration: float = typer.Option(3600.0, "--duration", min=1.0, help="seconds of closed loop"),
               interval: float = typer.Option(60.0, "--interval", min=1.0, help="seconds per row"),
               rate: Optional[float] = typer.Option(None, "--rate", help="loop rate [Hz] (default 350)"),
               config: Optional[Path] = CONFIG, port: Optional[int] = PORT, root: str = typer.Option(
                   "ghostsoak", "--root", help="key-expression root of the soaked bench"),
               record: Optional[Path] = typer.Option(None, "--record", help="record the run to this MCAP file "
                                                     "(about 16 MB/s at 350 Hz, mostly the SLM phase)"),
               rows_out: Optional[Path] = typer.Option(None, "--rows", help="append each interval's row to this "
                                                       "JSON-lines file as it is measured"),
               trace_memory: Optional[Path] = typer.Option(
                   None, "--trace-memory", help="every node traces its Python allocations and writes a snapshot "
                   "per interval into this directory; the result names the sites that grew (slows the nodes)"),
               json_out: Optional[str] = JSON_OUT) -> None:
    """The bench closed for a long time: per interval, each node's memory and CPU, the RTC's frames, drops,
    overruns and latency, DM watchdog trips and restarts; then memory growth per node."""
    from tools.benchmarks.soak import run_soak

    cfg = bench_config(config, rate=rate, port=port)
    stop = stop_on_signals()
    console.print(f"soaking the bench for {duration:g} s, a row every {interval:g} s (Ctrl-C stops early)")
    def keep(row: dict) -> None:
        if rows_out is not None:
            with rows_out.open("a") as f:
                f.write(json.dumps(row, default=str) + "\n")

    with progress_bar(console, transient=True) as bar:
        out = run_soak(cfg, duration, interval, stop, root=root, record=record, log=console.log,
                       progress=StageProgress(bar), on_row=keep, trace_memory=trace_memory)
    for r in out["rows"]:
        rss = " ".join(f"{n} {v:.0f}" for n, v in r["rss_mb"].items() if v is not None)
        console.print(f"{r['t_s']:7.1f} s  {r['loop']:6s} frames {r['frames']} missed {r['missed']} overruns "
                      f"{r['overruns']} compute p99 {r['compute_us']['p99_us']} us  frame->DM p99 "
                      f"{r['frame_to_dm_us']['p99_us']} us  watchdog {r['dm_watchdog']}  RSS MB: {rss}")
    for name, traced in (out.get("traced") or {}).items():
        if traced is None:
            console.print(f"{name}: no traced growth (not a Python node, or fewer than two snapshots after the first interval)")
            continue
        console.print(f"{name}: traced Python memory {traced['traced_growth_mb']:+.3f} MB from {traced['snapshots'][0]}"
                      f" to {traced['snapshots'][1]}")
        for site in traced["sites"][:5]:
            console.print(f"    {site['grew_kb']:+9.1f} kB {site['count_diff']:+7d} blocks  {site['where']}")
    text = json.dumps(out, indent=2, default=str)
    if json_out != "-":  # a benchmark prints its JSON; --json - prints it once
        print(text)
    if json_out is not None:
        write_json(json_out, text)
    if stop.is_set():
        raise typer.Exit(EXIT_INTERRUPTED)


def register(app: typer.Typer) -> None:
    """Add the distributed-bench verbs to ``app`` (and ``latency`` to its ``bench`` group)."""
    app.command("up")(up)
    app.command("info")(info)
    app.command("calibrate")(calibrate)
    app.command("router")(router)
    app.add_typer(loop_app, name="loop")
    app.add_typer(dm_app, name="dm")
    groups = {g.name: g.typer_instance for g in app.registered_groups}
    bench = groups.get("bench")
    if bench is None:
        bench = typer.Typer(help="Benchmarks; they print JSON.", no_args_is_help=True)
        app.add_typer(bench, name="bench")
    bench.command("latency")(bench_latency)
    bench.command("soak")(bench_soak)


def main() -> None:  # pragma: no cover
    """``python -m tools.cli.bench``: what the supervisor runs; ``node NAME`` here is ``ghost node run NAME``."""
    app = typer.Typer(help="GHOST distributed bench.", no_args_is_help=True, add_completion=False)
    register(app)
    app.command("node")(node)
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
