"""The node processes of the bench: their names, start order and one process's main.

``ghost node NAME`` (and the supervisor, through ``python -m tools.cli.bench
node NAME``) end in :func:`node_main`: one BLAS thread, SIGTERM/SIGINT stop
the node cleanly, a bad configuration or calibration file is one line on
stderr and exit code 2, not a traceback.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable

from calibration.fits import CalibrationFileError
from rtc.transport.bus import NODE_RUNTIME
from rtc.transport.sched import cpu_plan, pin_process, set_nice
from rtc.transport.shell import Node, NodeContext, Shell, run_node

from tools.assembly.config import ConfigError
from rtc.transport.runtime import isolates_rtc

Factory = Callable[[NodeContext, Shell], Node]

# start order: the recorder first (it sees everything), then the DM (its state is what the
# cameras ask for), the light sources and cameras, the RTC; the lockstep clock last.
START_ORDER = ("recorder", "dm", "slm", "wfs", "sci", "rtc", "clock")
# stop order: the clock and the light first, then the camera, so every stream downstream just ends
# (stopping a consumer first makes its publishers stall on the closing link: a gap in their streams)
STOP_ORDER = ("clock", "slm", "wfs", "rtc", "sci", "dm", "recorder")
DEVICE_NODES = ("dm", "slm", "wfs", "sci")
# the loop's critical path runs at a higher priority, nodes off it yield the CPU (runtime.sched)
CRITICAL_NODES = ("rtc", "dm", "wfs")
BACKGROUND_NODES = ("recorder", "sci")
SWITCH_INTERVAL_S = 1e-4


def _recorder() -> Factory:
    from rtc.recording.node import RecorderNode
    return RecorderNode


def _dm() -> Factory:
    from devices.nodes.dm import DmNode
    return DmNode


def _slm() -> Factory:
    from devices.nodes.slm import SlmNode
    return SlmNode


def _wfs() -> Factory:
    from devices.nodes.wfs import WfsNode
    return WfsNode


def _sci() -> Factory:
    from devices.nodes.sci import SciNode
    return SciNode


def _rtc() -> Factory:
    from rtc.node.rtc_node import RtcNode
    return RtcNode


def _clock() -> Factory:
    from devices.nodes.clock import ClockNode
    return ClockNode


FACTORIES: dict[str, Callable[[], Factory]] = {
    "recorder": _recorder, "dm": _dm, "slm": _slm, "wfs": _wfs, "sci": _sci, "rtc": _rtc, "clock": _clock}


def node_main(name: str, ctx: NodeContext, threads: int = 1) -> int:
    """Run node ``name`` until SIGTERM/SIGINT; return the process exit code."""
    from threadpoolctl import threadpool_limits

    if name not in FACTORIES:
        print(f"ghost node: unknown node {name!r}; one of {', '.join(START_ORDER)}", file=sys.stderr)
        return 2
    threadpool_limits(limits=threads)
    os.environ.setdefault("ZENOH_RUNTIME", NODE_RUNTIME)  # read when the session opens; the user's wins
    sched = ctx.config.runtime.sched
    cpus = cpu_plan(name, isolates_rtc(sched, ctx.config.loop.rate_hz), sched.rtc_cpu)
    if cpus is not None:
        pin_process(cpus)  # before the session opens: zenoh's threads inherit it
    if name in CRITICAL_NODES:
        set_nice(sched.critical_nice)  # before the session opens: zenoh's threads inherit it
    elif name in BACKGROUND_NODES:
        set_nice(sched.background_nice)
    # zenoh delivers samples on its own threads, which need the GIL: with the default 5 ms switch
    # interval a busy node thread would hold a frame back by up to 5 ms
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        critical = name in CRITICAL_NODES
        run_node(FACTORIES[name](), ctx, stop, bus_priority=sched.bus_priority if critical else 0,
                 cpu_latency_us=sched.cpu_latency_us if critical else -1)
    except (CalibrationFileError, ConfigError, FileNotFoundError) as exc:
        print(f"ghost node {name}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug: traceback for the log, then one clear line
        traceback.print_exc()
        print(f"ghost node {name}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0
