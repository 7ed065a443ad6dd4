"""CLI verbs for watching and analysing the bench; :func:`register` adds them to the ``ghost`` app.

``ghost replay FILE``, ``ghost monitor``, ``ghost status`` and ``ghost report
FILE``. Thin verbs: arguments -> options -> one library call. The bus
options (``--port``, ``--root``, ``--zenoh-config``, ``--config``) are those
of the bench verbs (``tools.cli.common``). Also runnable on its own as
``python -m tools.cli.monitor``.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from rtc.transport import bus

from tools.cli.common import (CONFIG, EXIT_INTERRUPTED, EXIT_NO_BENCH, JSON_OUT, PORT, ROOT, ZENOH, bench_config,
                              bus_config, client, console, fail, serving_session, stop_on_signals, write_json)


def replay(path: Path = typer.Argument(..., help="an MCAP recording of the bench"),
           speed: float = typer.Option(1.0, "--speed", help="time scale (2 = twice as fast)"),
           loop: bool = typer.Option(False, "--loop", help="start again at the end, until Ctrl-C"),
           topics: Optional[list[str]] = typer.Option(None, "--topics", help="only these topics (full or "
                                                      "root-relative, e.g. wfs/frame); repeat or comma-separate"),
           root: Optional[str] = typer.Option(None, "--root", help="publish under this key root (default: "
                                              "the recording's)"),
           lossless: bool = typer.Option(False, "--lossless", help="block instead of dropping when congested"),
           port: Optional[int] = PORT, zenoh_config: Optional[Path] = ZENOH, config: Optional[Path] = CONFIG,
           verbose: bool = typer.Option(False, "-v", help="info logging")) -> None:
    """Republish a recording on the bus with its original timing, keys and bytes."""
    from rtc.recording.storage import open_recording
    from tools.replay.replay import ReplayOptions, recorded_root as replay_root, run_replay

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING)
    try:
        rec = open_recording(path)
        names = tuple(n for arg in topics or () for n in arg.split(",") if n)
        opts = ReplayOptions(speed=speed, loop=loop, topics=names, root=root, lossless=lossless)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    section = bench_config(config, port=port).runtime.bus
    zconf = zenoh_config or section.zenoh_config
    # the replay is the hub a monitor connects to, as to `ghost up`; if a bench holds the port, join it
    hub = bus.BusConfig(listen=[f"tcp/127.0.0.1:{section.port}"], lowlatency=section.lowlatency)
    config_bus = bus_config(section, zconf) if zconf else hub
    if zconf is None and not _port_free(section.port):
        config_bus = bus_config(section, None)
        target = root or replay_root(rec)
        live = _alive(config_bus, target)
        if live:
            fail(f"a live bench uses root '{target}' on port {section.port} ({', '.join(live)}): replaying into it "
                 "would feed recorded frames to its nodes; pass --root NAME")
        console.print(f"port {section.port} is taken: joining it instead of listening")
    stop = stop_on_signals()

    def ready(replayer) -> None:
        keys = ", ".join(sorted(set(replayer.keys.values())))
        console.print(f"replaying {path} x{speed:g}{' (loop)' if loop else ''} on 127.0.0.1:{section.port}: {keys}")

    try:
        stats = run_replay(config_bus, rec, opts, stop, on_ready=ready)
    except ValueError as exc:
        fail(str(exc))
    print(json.dumps(stats))
    if stop.is_set():
        raise typer.Exit(EXIT_INTERRUPTED)


def _alive(config: bus.BusConfig, root: str) -> list[str]:
    """Nodes alive under ``root`` as seen through ``config`` (a short-lived session)."""
    session = bus.open_session(config)
    try:
        return bus.alive_nodes(session, root, 1.0)
    finally:
        session.close()


def _port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def monitor(host: str = typer.Option("127.0.0.1", "--host", help="address to serve the page on (loopback)"),
            http_port: int = typer.Option(8050, "--http-port", help="port of the page"),
            allow_remote: bool = typer.Option(False, "--allow-remote", help="allow a non-loopback --host"),
            bus_port: Optional[int] = PORT,
            record_dir: Path = typer.Option(Path("."), "--record-dir", help="where the page's Record button writes"),
            root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
            config: Optional[Path] = CONFIG, verbose: bool = typer.Option(False, "-v", help="info logging")
            ) -> None:
    """Serve a live web page of a bench or a replay: frames, residual, latency, counters, loop controls."""
    from tools.ops.monitor_model import MonitorModel
    from tools.ops.monitor_server import MonitorHttpServer

    section, session = serving_session(host, allow_remote, config, bus_port, zenoh_config, verbose)
    model = MonitorModel(session, root).start()
    try:
        server = MonitorHttpServer(model, host, http_port, allow_remote, record_dir).start()
    except OSError as exc:
        model.close()
        session.close()
        fail(f"cannot serve on {host}:{http_port}: {exc}")
    stop = stop_on_signals()
    console.print(f"monitor of bench '{root}' (bus 127.0.0.1:{section.port}) on {server.url}  (Ctrl-C to stop)")
    try:
        stop.wait()
    finally:
        server.close()
        model.close()
        session.close()
    raise typer.Exit(EXIT_INTERRUPTED)


def status(port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
           interval: float = typer.Option(1.0, "--interval", min=0.0, help="seconds over which rates are measured"),
           json_out: Optional[str] = JSON_OUT) -> None:
    """Nodes alive, loop state, gain/leak/modes, rates, drops and rejects, latency, residual OL/CL."""
    from tools.cli.status import collect_status, status_tables

    with client(port, root, zenoh_config) as (session, _topics):
        facts = collect_status(session, root, interval)
    if json_out is not None:
        write_json(json_out, facts)
    if json_out != "-":
        out = Console()
        for table in status_tables(facts):
            out.print(table)
    if not facts["alive"]:
        fail(f"no node alive under root '{root}': is the bench up (ghost up) on this port?", code=EXIT_NO_BENCH)


def report(path: Path = typer.Argument(..., help="an MCAP recording of an OL -> CL run"),
           out: Path = typer.Option(Path("report"), "--out", help="directory for the figures and summary.md"),
           settle: Optional[float] = typer.Option(None, "--settle", help="closed-loop seconds not analysed "
                                                  "(default: the recording's runtime.rtc.settle_s)")) -> None:
    """Figures in the style of the paper and summary.md from a recording (ghost up --record)."""
    from tools.experiments.from_recording import from_recording
    from tools.experiments.report import write_report

    try:
        data = from_recording(path, settle)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc), code=1)
    paths = write_report(data, out)
    console.print(f"wrote {len(paths)} files into {out}")
    print((out / "summary.md").read_text())


def register(app: typer.Typer) -> None:
    """Add ``replay``, ``monitor``, ``status`` and ``report`` to ``app``."""
    app.command("replay")(replay)
    app.command("monitor")(monitor)
    app.command("status")(status)
    app.command("report")(report)


def main() -> None:  # pragma: no cover
    app = typer.Typer(help="GHOST monitor, replay and reports.", no_args_is_help=True, add_completion=False)
    register(app)
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
