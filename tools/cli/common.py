"""Shared pieces of the bench CLI verbs: errors, configuration with overrides, bus sessions, options."""
from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Any, Optional

import typer
from pydantic import ValidationError
from rich.console import Console

from rtc.transport import bus, keys

from tools.assembly.config import BenchConfig, ConfigError, describe_validation_error, load_config
from rtc.transport.runtime import BusSection, Clock

console = Console(stderr=True)


class LoopMode(str, Enum):
    open = "open"
    closed = "closed"


EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_NO_BENCH, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_CODES_HELP = ("Exit codes: 0 ok; 1 runtime error; 2 usage or configuration error; 3 no bench answered "
                   "(nothing alive or answering on that port and root); 130 interrupted (Ctrl-C, SIGTERM).")


def fail(message: str, code: int = EXIT_USAGE) -> None:
    console.print(f"[red]error:[/red] {message}")
    raise typer.Exit(code)


def bench_config(config: Optional[Path], rate: Optional[float] = None, clock: Optional[Clock] = None,
                 port: Optional[int] = None) -> BenchConfig:
    """The configuration file with the CLI overrides; errors name the field or the option."""
    try:
        cfg = load_config(config)
        runtime: dict[str, Any] = {}
        if clock is not None:
            runtime["clock"] = clock
        if port is not None:
            runtime["bus"] = {**cfg.runtime.bus.model_dump(), "port": port}
        changes: dict[str, dict] = {"runtime": runtime} if runtime else {}
        if rate is not None:
            changes["loop"] = {"rate_hz": rate}
        return cfg.with_changes(**changes) if changes else cfg
    except ConfigError as exc:
        fail(str(exc))
    except ValidationError as exc:
        fail(describe_validation_error(exc, {"loop.rate_hz": "--rate", "runtime.bus.port": "--port"}))
    raise AssertionError  # unreachable


def bus_config(section: BusSection, zenoh_config: Optional[Path], listen: bool = True) -> bus.BusConfig:
    """How a node or a CLI verb joins the bench: connect to the hub port, or a zenoh json5 file."""
    try:
        if zenoh_config is not None:
            return bus.BusConfig(config_file=zenoh_config, lowlatency=section.lowlatency)
        return bus.BusConfig(listen=["tcp/127.0.0.1:0"] if listen else [], connect=[f"tcp/127.0.0.1:{section.port}"],
                             lowlatency=section.lowlatency)
    except ValidationError as exc:
        fail(describe_validation_error(exc))
    raise AssertionError


PORT = typer.Option(None, "--port", help="loopback port of the bench hub (default: [runtime.bus] port, 7447)")
ROOT = typer.Option(keys.ROOT, "--root", help="key-expression root of the bench")
ZENOH = typer.Option(None, "--zenoh-config", help="zenoh json5 file (multi-host setups)")
CONFIG = typer.Option(None, "--config", help="bench TOML (see deploy/bench.toml)")
JSON_OUT = typer.Option(None, "--json", help="write the result as JSON to this file ('-': stdout, instead of tables)")


def write_json(destination: str | Path, value: Any) -> None:
    """The ``--json`` convention of every verb: a file, or ``-`` for stdout (``value`` may be JSON text)."""
    text = (value if isinstance(value, str) else json.dumps(value, indent=2, default=str)).rstrip("\n") + "\n"
    if str(destination) == "-":
        print(text, end="", flush=True)
    else:
        Path(destination).write_text(text)


@contextmanager
def client(port: Optional[int], root: str, zenoh_config: Optional[Path],
           config: Optional[Path] = None) -> Iterator[tuple[Any, keys.Topics]]:
    """A short-lived session to talk to a running bench."""
    section = bench_config(config, port=port).runtime.bus
    session = bus.open_session(bus_config(section, zenoh_config or section.zenoh_config, listen=False))
    try:
        yield session, keys.Topics(root)
    finally:
        session.close()


def ask(session: Any, key: str, request: Any = None, timeout_s: float = 3.0) -> Any:
    """One control request; retried while nobody answers (a fresh session's routes take a moment)."""
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            try:
                return bus.query_json(session, key, request, max(0.2, deadline - time.monotonic()))
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)
    except TimeoutError:
        fail(f"nobody answered on {key}: is the bench up (ghost up) on this port and root?", code=EXIT_NO_BENCH)
    except bus.RemoteError as exc:
        detail = str(exc).split("failed: ", 1)[-1]
        try:
            detail = json.loads(detail)["error"].split(": ", 1)[-1]
        except (ValueError, KeyError):
            pass
        fail(detail, code=1)


def stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def serving_session(host: str, allow_remote: bool, config: Optional[Path], port: Optional[int],
                    zenoh_config: Optional[Path], verbose: bool) -> tuple[BusSection, Any]:
    """For a verb that serves the bench to clients (``monitor``, ``foxglove``): the host checked (loopback
    unless ``--allow-remote``), logging set, and a session on the bench's bus."""
    import logging

    from tools.ops.monitor_server import check_host

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING)
    try:
        check_host(host, allow_remote)
    except ValueError as exc:
        fail(str(exc))
    section = bench_config(config, port=port).runtime.bus
    return section, bus.open_session(bus_config(section, zenoh_config or section.zenoh_config, listen=False))
