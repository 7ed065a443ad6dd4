"""Introspection verbs, in the habits of ROS 2 and the ``mcap`` CLI; :func:`register` adds them to ``ghost``.

``ghost topic list|echo|hz``, ``ghost node list|info|run``, ``ghost param dump``,
``ghost record``, ``ghost cat`` and ``ghost foxglove``. Thin verbs: arguments ->
one library call (``tools.ops.introspect``, ``rtc.recording``) -> a table or JSON.
"""
from __future__ import annotations

import json
import queue
import sys
import time
from pathlib import Path
from typing import Any, Optional

import typer
from rich.console import Console
from rich.table import Table

from rtc.transport import bus, keys
from tools.cli.common import (CONFIG, EXIT_INTERRUPTED, EXIT_NO_BENCH, JSON_OUT, PORT, ROOT, ZENOH, client, console,
                              fail, serving_session, stop_on_signals, write_json)

topic_app = typer.Typer(help="Streams of a running bench: list, echo, hz (like ros2 topic).", no_args_is_help=True)
node_app = typer.Typer(help="Nodes of a running bench: list, info; run one alone.", no_args_is_help=True)
param_app = typer.Typer(help="Node parameters: dump (the node's configuration).", no_args_is_help=True)
WINDOW = typer.Option(1.0, "--window", min=0.1, help="seconds to listen for streams")


def alive(session: Any, root: str, timeout_s: float = 3.0) -> list[str]:
    """The nodes alive under ``root``, waiting a little for them (a fresh session's routes take a moment)."""
    deadline = time.monotonic() + timeout_s
    while True:
        names = bus.alive_nodes(session, root, timeout_s=1.0)
        if names or time.monotonic() >= deadline:
            return names
        time.sleep(0.2)


def full_key(key: str, root: str) -> str:
    """``wfs/frame`` and ``ghost/wfs/frame`` both name ``<root>/wfs/frame``."""
    return key if key == root or key.startswith(root + "/") else f"{root}/{key.lstrip('/')}"


def _describe(session: Any, topics: keys.Topics) -> Any:
    def describe(node: str) -> dict[str, Any] | None:
        try:
            return bus.query_json(session, topics.config(node), timeout_s=2.0)
        except (TimeoutError, bus.RemoteError):
            return None
    return describe


@topic_app.command("list")
def topic_list(port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
               window: float = WINDOW, json_out: Optional[str] = JSON_OUT) -> None:
    """Every key of the wire table, with what published in the window, and each node's queryables."""
    from tools.ops.introspect import topic_table

    with client(port, root, zenoh_config) as (session, topics):
        rows = topic_table(session, root, window, _describe(session, topics))
    if json_out is not None:
        write_json(json_out, [r.__dict__ for r in rows])
    else:
        from tools.cli.progress import print_wide

        t = Table(title=f"bench '{root}': streams seen in {window:g} s, nodes alive and their queryables")
        for col in ("key", "what", "from", "payload", "samples", "rate [Hz]"):
            t.add_column(col, justify="right" if col in ("samples", "rate [Hz]") else "left", no_wrap=True)
        for r in rows:
            stream = r.what == "stream"
            rate = "" if not stream or not r.samples else ("-" if r.samples < 2 else f"{r.rate_hz:.1f}")
            t.add_row(r.key, r.what, r.node, r.kind, str(r.samples) if stream else "", rate)
        print_wide(t)
    if not any(r.what == "liveliness" for r in rows):
        fail(f"no node alive under root '{root}': is the bench up (ghost up) on this port?", code=EXIT_NO_BENCH)


def _subscribe(session: Any, key: str) -> tuple[Any, queue.SimpleQueue]:
    from tools.ops.introspect import values_of

    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(sample: Any) -> None:
        try:
            inbox.put((str(sample.key_expr), values_of(sample)))
        except Exception as exc:  # noqa: BLE001 - a malformed message is shown, not fatal
            inbox.put((str(sample.key_expr), exc))

    return session.declare_subscriber(key, on_sample), inbox


@topic_app.command("echo")
def topic_echo(key: str = typer.Argument(..., help="key expression, e.g. ghost/wfs/frame or wfs/frame"),
               count: Optional[int] = typer.Option(None, "--count", "-n", min=1, help="stop after N messages"),
               port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH) -> None:
    """Print a stream: arrays summarised (frame, shape, dtype, min/mean/max, stamps), JSON pretty-printed."""
    from tools.ops.introspect import summarise

    key = full_key(key, root)
    stop, shown = stop_on_signals(), 0
    with client(port, root, zenoh_config) as (session, _topics):
        sub, inbox = _subscribe(session, key)
        console.print(f"echoing {key} ({'Ctrl-C to stop' if count is None else f'{count} messages'})")
        try:
            while not stop.is_set() and (count is None or shown < count):
                try:
                    got, values = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                if isinstance(values, Exception):
                    console.print(f"[yellow]{got}: malformed message: {values}[/yellow]")
                    continue
                for value, _stamp in values:
                    if count is not None and shown >= count:
                        break
                    body = summarise(value)
                    print(json.dumps({"key": got, **body} if isinstance(body, dict) else {"key": got, "value": body},
                                     indent=1, default=str), flush=True)
                    shown += 1
        finally:
            sub.undeclare()
    if stop.is_set():
        raise typer.Exit(EXIT_INTERRUPTED)


@topic_app.command("hz")
def topic_hz(key: str = typer.Argument(..., help="key expression, e.g. ghost/wfs/frame or wfs/frame"),
             window: int = typer.Option(1000, "--window", min=2, help="samples the statistics are over"),
             duration: Optional[float] = typer.Option(None, "--duration", min=0.1,
                                                      help="seconds to measure (default: until Ctrl-C)"),
             port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
             json_out: Optional[str] = JSON_OUT) -> None:
    """Rate of a stream and its period's min/max/std, every second, from the samples' publish stamps."""
    from tools.ops.introspect import RateMeter

    key = full_key(key, root)
    stop, meter = stop_on_signals(), RateMeter(window)
    t_end = None if duration is None else time.monotonic() + duration
    next_print = time.monotonic() + 1.0
    with client(port, root, zenoh_config) as (session, _topics):
        sub, inbox = _subscribe(session, key)
        console.print(f"rate of {key} ({'Ctrl-C to stop' if duration is None else f'{duration:g} s'})")
        try:
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    _got, values = inbox.get(timeout=0.1)
                    if not isinstance(values, Exception):
                        meter.add(stamp for _value, stamp in values)
                except queue.Empty:
                    pass
                if time.monotonic() >= next_print:
                    next_print += 1.0
                    r = meter.report()
                    if r["rate_hz"] is None:
                        console.print(f"no samples on {key} yet")
                    elif json_out is None:
                        print(f"{key}: average rate {r['rate_hz']:.2f} Hz   period min {1e3 * r['min_s']:.3f} ms  "
                              f"max {1e3 * r['max_s']:.3f} ms  std {1e3 * r['std_s']:.3f} ms   window {r['window']}",
                              flush=True)
        finally:
            sub.undeclare()
    report = {"key": key, **meter.report()}
    if json_out is not None:
        write_json(json_out, report)
    if stop.is_set():
        raise typer.Exit(EXIT_INTERRUPTED)
    if not report["total"]:
        fail(f"no sample on {key} in {duration:g} s: is the bench up, and is the key right (ghost topic list)?",
             code=EXIT_NO_BENCH)


@node_app.command("list")
def node_list(port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
              json_out: Optional[str] = JSON_OUT) -> None:
    """The nodes whose liveliness token is present, with their rate and scheduling."""
    with client(port, root, zenoh_config) as (session, topics):
        names = alive(session, root)
        states = {}
        for name in names:
            try:
                states[name] = bus.query_json(session, topics.state(name), timeout_s=2.0)
            except (TimeoutError, bus.RemoteError) as exc:
                states[name] = {"error": str(exc)}
    if json_out is not None:
        write_json(json_out, states)
    else:
        t = Table(title=f"nodes alive under '{root}'")
        for col in ("node", "rate [Hz]", "scheduling", "CPUs"):
            t.add_column(col, justify="right" if col == "rate [Hz]" else "left")
        for name, s in states.items():
            rate = s.get("rate_hz")
            t.add_row(name, "-" if not isinstance(rate, (int, float)) else f"{rate:.1f}",
                      str(s.get("frame_sched") or s.get("sched") or "-"), str(s.get("cpus", "-")))
        Console().print(t)
    if not names:
        fail(f"no node alive under root '{root}': is the bench up (ghost up) on this port?", code=EXIT_NO_BENCH)


def _query(session: Any, key: str) -> Any:
    try:
        return bus.query_json(session, key, timeout_s=3.0)
    except TimeoutError:
        fail(f"nobody answered on {key}: is the node up (ghost node list)?", code=EXIT_NO_BENCH)
    except bus.RemoteError as exc:
        fail(str(exc), code=1)


@node_app.command("info")
def node_info(name: str = typer.Argument(..., help="a node: ghost node list names them"),
              port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
              json_out: Optional[str] = JSON_OUT) -> None:
    """A node's liveliness, configuration (with its queryables) and live state."""
    with client(port, root, zenoh_config) as (session, topics):
        is_alive = name in alive(session, root)
        config = _query(session, topics.config(name))
        state = _query(session, topics.state(name))
    info = {"node": name, "alive": is_alive, "config": config, "state": state}
    if json_out is not None:
        write_json(json_out, info)
    else:
        print(json.dumps(info, indent=1, default=str))


@param_app.command("dump")
def param_dump(name: str = typer.Argument(..., help="a node: ghost node list names them"),
               port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH) -> None:
    """A node's configuration as JSON (its ``config`` queryable; ``ghost loop set`` changes the RTC's)."""
    with client(port, root, zenoh_config) as (session, topics):
        print(json.dumps(_query(session, topics.config(name)), indent=1, default=str))


def record(path: Path = typer.Argument(..., help="MCAP file to write (replaced if it exists)"),
           topics: Optional[list[str]] = typer.Option(None, "--topics", "-t",
                                                      help="keys to record (repeatable; default: every stream)"),
           duration: Optional[float] = typer.Option(None, "--duration", min=0.1,
                                                    help="seconds to record (default: until Ctrl-C)"),
           port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH) -> None:
    """Join a running bench and record its streams to one MCAP file (as ghost up --record does)."""
    from rtc.recording.recorder import Recorder
    from rtc.recording.storage import RecordingWriter

    key_exprs = [full_key(k, root) for k in topics] if topics else [keys.everything(root)]
    stop = stop_on_signals()
    recorder = Recorder(RecordingWriter(path), flush_interval_s=0.5)
    recorder.add_metadata("bench", {"root": root, "recorded_by": "ghost record", "started_ns": str(time.time_ns())})
    with client(port, root, zenoh_config) as (session, _t):
        if not alive(session, root):
            fail(f"no node alive under root '{root}': is the bench up (ghost up) on this port?", code=EXIT_NO_BENCH)
        recorder.start(session, key_exprs)
        console.print(f"recording {', '.join(key_exprs)} to {path} ({'Ctrl-C' if duration is None else f'{duration:g} s'})")
        try:
            stop.wait(duration)
        finally:
            recorder.close()
    stats = recorder.stats()
    console.print(f"wrote {stats['written']} messages; dropped {stats['dropped'] or 'none'}, "
                  f"rejected {stats['rejected'] or 'none'}")
    if stop.is_set():
        raise typer.Exit(EXIT_INTERRUPTED)


def cat(path: Path = typer.Argument(..., help="an MCAP recording"),
        topic: Optional[list[str]] = typer.Option(None, "--topic", "-t", help="only these topics (repeatable)"),
        count: Optional[int] = typer.Option(None, "--count", "-n", min=1, help="stop after N messages"),
        arrays: bool = typer.Option(False, "--arrays", help="print arrays whole instead of summarised")) -> None:
    """Print a recording's messages in file order, one JSON object each (like mcap cat --json)."""
    import numpy as np

    from rtc.recording.storage import open_recording
    from rtc.transport import wire
    from tools.ops.introspect import summarise

    try:
        rec = open_recording(path)
    except FileNotFoundError as exc:
        fail(str(exc))
    for n, m in enumerate(rec.messages(topic or None)):
        if count is not None and n >= count:
            break
        head = {"topic": m.topic, "log_time_ns": m.log_time_ns, "publish_time_ns": m.publish_time_ns,
                "schema": m.schema}
        if m.array is not None:
            sample = wire.Sample(m.array, m.frame or 0, m.t_exposure_ns or 0, m.t_readout_ns or 0,
                                 m.t_publish_ns or 0, m.t_aux_ns or 0)
            body = summarise(sample)
            if arrays:
                body["data"] = np.asarray(m.array).tolist()
        else:
            body = {"value": m.data}
        try:
            print(json.dumps({**head, **body}, default=str), flush=True)
        except BrokenPipeError:  # | head
            sys.stderr.close()
            return


def foxglove(ws_port: int = typer.Option(8765, "--ws-port", help="port of the Foxglove WebSocket server"),
             host: str = typer.Option("127.0.0.1", "--host", help="address to serve on (loopback)"),
             allow_remote: bool = typer.Option(False, "--allow-remote", help="allow a non-loopback --host"),
             topics: Optional[list[str]] = typer.Option(None, "--topics", "-t",
                                                        help="keys to serve (repeatable; default: every stream)"),
             port: Optional[int] = PORT, root: str = ROOT, zenoh_config: Optional[Path] = ZENOH,
             config: Optional[Path] = CONFIG, verbose: bool = typer.Option(False, "-v", help="info logging")) -> None:
    """Serve the bench live over the Foxglove WebSocket protocol: Foxglove or Lichtblick attach to it."""
    from rtc.recording.live import LiveServer
    from rtc.recording.recorder import Recorder
    from tools.ops.foxglove_services import control_services

    section, session = serving_session(host, allow_remote, config, port, zenoh_config, verbose)
    server = LiveServer(host, ws_port, control_services(session, keys.Topics(root)), name=f"ghost bench '{root}'")
    live = Recorder(server, flush_interval_s=1.0)
    stop = stop_on_signals()
    try:
        try:
            live.start(session, [full_key(k, root) for k in topics] if topics else [keys.everything(root)])
        except (RuntimeError, OSError) as exc:
            fail(f"cannot serve on {host}:{ws_port}: {exc}", code=1)
        console.print(f"bench '{root}' (bus 127.0.0.1:{section.port}) for Foxglove on {server.path}: open "
                      f"Foxglove or Lichtblick, 'Open connection', Foxglove WebSocket, this URL  (Ctrl-C to stop)")
        stop.wait()
    finally:
        live.close()
        session.close()
    raise typer.Exit(EXIT_INTERRUPTED)


certs_app = typer.Typer(help="Certificates and Zenoh files of a bench over mutual TLS (several hosts).",
                        no_args_is_help=True)


@certs_app.command("init")
def certs_init(directory: Path = typer.Argument(..., help="new directory for the CA, keys, certificates, zenoh files"),
               hub: str = typer.Option(..., "--hub", help="the hub's endpoint, e.g. tls/10.0.0.1:7447"),
               operator: Optional[list[str]] = typer.Option(None, "--operator", help="operator names (repeatable; "
                                                            "default one, 'operator')"),
               host: Optional[list[str]] = typer.Option(None, "--host", help="host names or addresses the "
                                                        "certificates name (repeatable; localhost always)"),
               root: str = ROOT) -> None:
    """A CA, a key and certificate per node and operator, and their Zenoh files: the hub a router with mutual
    TLS and the bench's access control, every node and operator a client of it."""
    from rtc.transport import certs

    if not hub.startswith("tls/"):
        fail(f"--hub {hub}: the hub of a remote bench listens on tls/ (mutual TLS)")
    try:
        identities = certs.init(directory, operators=operator or ["operator"], hosts=host or [])
    except FileExistsError as exc:
        fail(str(exc), code=1)
    files = certs.write_zenoh_configs(directory, identities, hub, root)
    for name, path in files.items():
        print(f"{name:20s} {path}")
    console.print(f"CA and {len(identities)} identities in {directory}; keys are mode 0600, keep ca-key.pem offline. "
                  "Start the hub with `ghost router --zenoh-config DIR/zenoh-hub.json5`, each node with "
                  "`ghost node run NAME --zenoh-config DIR/zenoh-NAME.json5`; an operator's verbs take "
                  "--zenoh-config DIR/zenoh-operator-NAME.json5.")


def register(app: typer.Typer) -> None:
    """Add ``topic``, ``node``, ``param``, ``record``, ``cat`` and ``foxglove`` to ``app``."""
    from tools.cli.bench import node

    node_app.command("run")(node)
    app.add_typer(topic_app, name="topic")
    app.add_typer(node_app, name="node")
    app.add_typer(param_app, name="param")
    app.add_typer(certs_app, name="certs")
    app.command("record")(record)
    app.command("cat")(cat)
    app.command("foxglove")(foxglove)
