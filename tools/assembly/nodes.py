"""The node processes of the bench: their names, start order, how each is built, and one process's main.

Each factory builds the one device its node runs, through ``tools.assembly.build``
(the composition root), and hands it to the node's constructor.

``ghost node run NAME`` (and the supervisor, through ``python -m tools.cli.bench
node NAME``) end in :func:`node_main`: one BLAS thread, SIGTERM/SIGINT stop
the node cleanly, a bad configuration or calibration file is one line on
stderr and exit code 2, not a traceback.
"""
from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from pathlib import Path

from calibration.fits import CalibrationFileError
from devices.config import make_wfs_optics
from rtc.transport.bus import NODE_RUNTIME, BusConfig
from rtc.transport.runtime import cube_frames, isolates_rtc, shares_loop_cpu, use_linear_camera
from rtc.transport.sched import cpu_plan, pin_process, set_idle, set_nice
from rtc.transport.shell import STACKS_SIGNAL, Node, NodeContext, Shell, run_node
from tools.assembly import build, memtrace
from tools.assembly.config import BenchConfig, ConfigError
from tools.assembly.toml_out import dumps

Factory = Callable[[NodeContext, Shell], Node]

# start order, in waves (each wave's nodes start together, the next once they are all alive): the recorder
# first (it sees everything), then the DM (its state is what the cameras ask for as they start), then the
# light source, the cameras, the policy and the RTC, which wait for nothing of each other's at start-up
# (a link whose consumer is not bound yet falls back to Zenoh; the RTC commands only once the loop closes);
# the lockstep clock last.
START_WAVES = (("recorder",), ("dm",), ("slm", "wfs", "sci", "policy", "rtc"), ("clock",))
START_ORDER = tuple(name for wave in START_WAVES for name in wave)
# stop order: the clock and the light first, then the camera, so every stream downstream just ends
# (stopping a consumer first makes its publishers stall on the closing link: a gap in their streams)
STOP_ORDER = ("clock", "slm", "wfs", "rtc", "policy", "sci", "dm", "recorder")
DEVICE_NODES = ("dm", "slm", "wfs", "sci")
# the loop's critical path runs at a higher priority, nodes off it yield the CPU (runtime.sched)
CRITICAL_NODES = ("rtc", "dm", "wfs")
BACKGROUND_NODES = ("recorder", "sci")
SWITCH_INTERVAL_S = 1e-4


def _recorder(cfg: BenchConfig) -> Factory:
    from rtc.recording.node import RecorderNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        return RecorderNode(ctx, shell, config_json=cfg.model_dump_json(),
                            config_toml=dumps(cfg.model_dump(mode="json")))
    return make


def _dm(cfg: BenchConfig) -> Factory:
    from devices.nodes.dm import DmNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        cal, _ = build.calibration_for(cfg, ctx.calibration)
        flat_from = str(ctx.calibration) if ctx.calibration else "cached calibration"
        return DmNode(ctx, shell, dm=build.deformable_mirror(cfg), flat=cal.flat, flat_from=flat_from)
    return make


def _slm(cfg: BenchConfig) -> Factory:
    from devices.nodes.slm import SlmNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        cube = build.residual_cube(cfg.turbulence, cube_frames(cfg.runtime, cfg.slm.rate_hz), cfg.seed)
        return SlmNode(ctx, shell, player=build.slm_player(cfg, cube))
    return make


def _wfs(cfg: BenchConfig) -> Factory:
    from devices.linear_camera import LinearisedCamera
    from devices.nodes.wfs import WfsNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        camera = build.wfs_camera(cfg)
        linear = None
        if use_linear_camera(cfg.runtime):
            cal, _ = build.calibration_for(cfg, ctx.calibration)
            linear = LinearisedCamera(camera, cal.zonal_im, gaussian_noise=not ctx.lockstep,
                                      int8=cfg.runtime.wfs.linear_int8)
        return WfsNode(ctx, shell, camera=camera, dm=build.deformable_mirror(cfg), path=build.optical_path(cfg),
                       rng=build.wfs_noise(cfg), linear=linear, sensor=cfg.wfs.sensor.value)
    return make


def _sci(cfg: BenchConfig) -> Factory:
    from devices.nodes.sci import SciNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        return SciNode(ctx, shell, science=build.science_camera(cfg), dm=build.deformable_mirror(cfg),
                       path=build.optical_path(cfg))
    return make


def _rtc(cfg: BenchConfig) -> Factory:
    from rtc.laws.policy import PolicyLaw
    from rtc.node.policy import BusPolicy
    from rtc.node.rtc_node import RtcNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        cal, source = build.calibration_for(cfg, ctx.calibration)
        bias = cfg.wfs.detector.bias_adu
        terms = build.zwfs_terms(cfg)

        def pipeline_for(c, loop):
            pipeline = build.pipeline_for(c, loop, bias, cfg.calibration.rcond, terms)
            if isinstance(pipeline, PolicyLaw) and pipeline.params.remote:  # the learning hook, over the bus
                pipeline.attach(BusPolicy(shell.session, shell.topics.policy_act, pipeline.params.timeout_ms,
                                          ctx.lockstep))
            return pipeline

        return RtcNode(ctx, shell, calibration=cal, calibration_source=source,
                       pipeline=pipeline_for(cal, cfg.loop), pipeline_for=pipeline_for,
                       plan=lambda: build.bus_calibration_plan(cfg),
                       frame_shape=make_wfs_optics(cfg.wfs).frame_shape, bias_adu=bias,
                       two_step=cfg.calibration.two_step)
    return make


def _policy(cfg: BenchConfig) -> Factory:
    from rtc.laws.policy import PolicyParams, PolicyRunner, build_policy
    from rtc.node.policy import PolicyNode

    def make(ctx: NodeContext, shell: Shell) -> Node:
        params = PolicyParams.model_validate(dict(cfg.loop.law))
        return PolicyNode(ctx, shell, PolicyRunner(build_policy(params)), params.policy)
    return make


def uses_policy_node(cfg: BenchConfig) -> bool:
    """Whether the bench runs the policy node: ``loop.controller = "policy"`` with ``loop.law.remote``."""
    from rtc.laws.policy import PolicyLaw
    return issubclass(build.resolve_controller(cfg.loop.controller), PolicyLaw) and bool(cfg.loop.law.get("remote"))


def _clock(cfg: BenchConfig) -> Factory:
    from devices.nodes.clock import ClockNode
    return ClockNode


FACTORIES: dict[str, Callable[[BenchConfig], Factory]] = {
    "recorder": _recorder, "dm": _dm, "slm": _slm, "wfs": _wfs, "sci": _sci, "policy": _policy, "rtc": _rtc,
    "clock": _clock}


def preload() -> None:
    """What every node process loads before it builds anything, once, in the supervisor's fork server
    (``tools.ops.zygote``): the node classes' modules, numba's registries and the local link's kernels."""
    import importlib

    from rtc.transport import native

    for module in ("rtc.recording.node", "devices.nodes.dm", "devices.nodes.slm", "devices.nodes.wfs",
                   "devices.nodes.sci", "devices.nodes.clock", "rtc.node.rtc_node", "rtc.node.policy",
                   "rtc.laws.policy", "devices.linear_camera"):
        importlib.import_module(module)
    native.warm_up("link")


def node_context(cfg: BenchConfig, bus: BusConfig, root: str, calibration: Path | None = None, epoch_ns: int = 0,
                 run_s: float | None = None, close_at_s: float | None = None,
                 record: Path | None = None) -> NodeContext:
    """What every node process starts with, from the bench configuration and the command line."""
    return NodeContext(cfg.runtime, cfg.loop.rate_hz, bus, root, calibration, epoch_ns, run_s, close_at_s, record)


def node_main(name: str, cfg: BenchConfig, ctx: NodeContext, threads: int = 1) -> int:
    """Run node ``name`` of the bench ``cfg`` until SIGTERM/SIGINT; return the process exit code."""
    from tools.assembly.blas import blas_threads

    if name not in FACTORIES:
        print(f"ghost node: unknown node {name!r}; one of {', '.join(START_ORDER)}", file=sys.stderr)
        return 2
    blas_threads(threads)
    os.environ.setdefault("ZENOH_RUNTIME", NODE_RUNTIME)  # read when the session opens; the user's wins
    sched = cfg.runtime.sched
    cpus = cpu_plan(name, isolates_rtc(sched, cfg.loop.rate_hz), sched.rtc_cpu,
                    shares_loop_cpu(sched, cfg.loop.rate_hz) and not ctx.lockstep)
    if name == "recorder" and sched.recorder_idle:
        cpus = None  # every CPU, the RTC's too, at SCHED_IDLE (set below)
    if cpus is not None:
        pin_process(cpus)  # before the session opens: zenoh's threads inherit it
    if name in CRITICAL_NODES:
        set_nice(sched.critical_nice)  # before the session opens: zenoh's threads inherit it
    elif name == "recorder" and sched.recorder_idle:
        set_idle()
    elif name in BACKGROUND_NODES:
        set_nice(sched.background_nice)
    # zenoh delivers samples on its own threads, which need the GIL: with the default 5 ms switch
    # interval a busy node thread would hold a frame back by up to 5 ms
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # every thread's stack to the node's log: the supervisor asks for it before it kills a node that did not
    # stop on SIGTERM (STACKS_SIGNAL), and anyone may (`kill -USR1 PID`)
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    faulthandler.enable(all_threads=True)  # and on a fatal signal (an abort, a segfault), before the process dies
    try:
        memtrace.check_env()
    except (ValueError, OSError) as exc:
        print(f"ghost node {name}: error: {exc}", file=sys.stderr)
        return 2
    tracers: list[memtrace.Tracer] = []

    def built() -> None:  # the running node's allocations are traced, not its start-up (loading compiled code)
        tracer = memtrace.start_from_env(name)
        if tracer is not None:
            tracers.append(tracer)

    try:
        critical = name in CRITICAL_NODES
        run_node(FACTORIES[name](cfg), ctx, stop, bus_priority=sched.bus_priority if critical else 0,
                 cpu_latency_us=sched.cpu_latency_us if critical else -1, built=built)
    except (CalibrationFileError, ConfigError, FileNotFoundError) as exc:
        print(f"ghost node {name}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug: traceback for the log, then one clear line
        traceback.print_exc()
        print(f"ghost node {name}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        for tracer in tracers:
            tracer.stop()
    return 0
