"""Configuration of the distributed bench (the ``[runtime]`` section of the bench TOML).

Physics and loop settings stay in their own sections; this one says how the
processes run: which clock, where they meet on the bus, and the settings of
each node shell. Validated once by pydantic with the rest of ``BenchConfig``.
"""
from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from rtc.latency import LatencyBudget


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Clock(str, Enum):
    """``realtime``: every device on the wall clock; ``lockstep``: a tick drives them in order."""

    realtime = "realtime"
    lockstep = "lockstep"


class CameraMode(str, Enum):
    """How the WFS node makes frames (see ``devices.linear_camera`` and ``devices.nodes.wfs``).

    ``physical`` runs the full optical model on the exposure path, which adds
    its cost to the loop delay (at 350 Hz the command then often misses the
    next exposure, and at gain 0.8 a two- or three-frame delay is at or past
    the stability limit). ``linear`` keeps the physical model off the
    exposure path: a worker thread makes a physical image of every new SLM
    screen, and each exposure adds the calibrated linear response to the
    DM's change since that image, a fraction of the model's cost
    (docs/performance.md). ``auto``:
    physical in lockstep (exactly the in-process loop), linear in real time.
    """

    auto = "auto"
    physical = "physical"
    linear = "linear"


class SafeState(str, Enum):
    """Where the DM goes when its watchdog fires."""

    flat = "flat"  # the calibrated flat
    hold = "hold"  # keep the last applied command


class BusSection(_Frozen):
    """Where the nodes meet. Loopback only, unless ``zenoh_config`` enables mutual TLS (then ``tls/`` endpoints
    may leave it: ``ghost certs init``).

    ``local_link`` sends the two hops of the loop's critical path (WFS frame
    -> RTC, command -> DM) also as Unix datagrams between the nodes of one
    host, which a consumer takes if they come first (``rtc.transport.local_link``);
    nodes on other hosts get them by Zenoh as before.

    ``lowlatency`` (zenoh's low-latency unicast transport) makes each hop
    faster (docs/performance.md), but with zenoh 1.10 a peer joining through the hub then often
    fails to link to some of the other peers (gossip auto-connect), so
    queries and streams between them are lost: off by default.

    ``batch_us``: where the link carries a stream, Zenoh's copy only feeds
    the other subscribers (the monitor, a recorder on another host); at rates
    whose period is at most half this window those copies go as batches
    (``rtc.transport.bus.Batch``), one Zenoh message per window instead of
    one per frame (docs/performance.md, "Batched Zenoh copies"). ``auto``
    (:func:`batch_window_us`) is 2 ms up to 1 kHz and 20 ms above: at 5 kHz
    the copies' publishers, the hub and their receivers woke 500 times a
    second per stream for 10 samples each, the CPU a recording needs.
    """

    port: int = Field(7447, ge=1024, le=65535, description="TCP port on 127.0.0.1 of the bench hub")
    zenoh_config: Path | None = Field(None, description="zenoh json5 file (multi-host setups)")
    lowlatency: bool = Field(False, description="zenoh low-latency transport (QoS off); same on every node")
    local_link: bool = Field(True, description="real time: WFS frames and DM commands also go as Unix "
                                               "datagrams between nodes on one host (rtc.transport.local_link)")
    batch_us: int | Literal["auto"] = Field("auto", description="real time: the Zenoh copies of the linked "
                                            "streams go in batches of this window [us] where it holds two frames "
                                            "or more (0: every sample at once; auto: 2000 up to 1 kHz, 20000 "
                                            "above)")

    @field_validator("batch_us")
    @classmethod
    def _batch_range(cls, v: int | str) -> int | str:
        if v != "auto" and not 0 <= v <= 100_000:
            raise ValueError("batch_us must be 'auto' or 0 to 100000")
        return v


AUTO_BATCH_US, AUTO_BATCH_FAST_US, AUTO_BATCH_SLOW_MAX_HZ = 2000, 20000, 1000.0


def batch_window_us(bus_section: BusSection, rate_hz: float) -> int:
    """The linked streams' Zenoh copies' batch window at loop rate ``rate_hz`` (``batch_us``, or auto's)."""
    if bus_section.batch_us == "auto":
        return AUTO_BATCH_US if rate_hz <= AUTO_BATCH_SLOW_MAX_HZ else AUTO_BATCH_FAST_US
    return int(bus_section.batch_us)


class RtcNodeConfig(_Frozen):
    telemetry_hz: float = Field(10.0, ge=0.5, le=100.0, description="telemetry and latency batches")
    residual_max_hz: float = Field(1000.0, gt=0.0, description="residual, telemetry and safety test rate cap")
    settle_s: float = Field(0.3, ge=0.0, description="closed-loop frames not counted in the CL residual")
    history_frames: int = Field(1 << 17, ge=1024, description="frames kept for latency statistics")
    budget: LatencyBudget = LatencyBudget()


class DmNodeConfig(_Frozen):
    watchdog_ms: float = Field(100.0, gt=0.0, description="no command this long in closed loop -> safe")
    safe_state: SafeState = SafeState.flat


class WfsNodeConfig(_Frozen):
    camera: CameraMode = Field(CameraMode.auto, description="auto: physical in lockstep, linear in real time")
    linear_int8: bool = Field(False, description="the linear camera's interaction matrix as int8 rows with float32 "
                              "scales (a quarter of the memory traffic per frame; calibration/matrices.py)")


MAX_SCI_RATE_HZ = 100.0  # science read-outs per second, at most


class SciNodeConfig(_Frozen):
    rate_hz: float = Field(10.0, gt=0.0, le=MAX_SCI_RATE_HZ, description="science frames published per second")
    integrate_hz: float = Field(20.0, gt=0.0, le=1000.0,
                                description="wavefronts integrated per second (real time; lockstep: every tick)")


class Compression(str, Enum):
    """The recording's chunk compression (``runtime.recorder.compression``)."""

    auto = "auto"
    lz4 = "lz4"
    zstd = "zstd"
    none = "none"


AUTO_COMPRESSION_MAX_HZ = 1000.0


class RecorderNodeConfig(_Frozen):
    """How the recorder node writes.

    ``compression``: ``auto`` is lz4 at loop rates up to :data:`AUTO_COMPRESSION_MAX_HZ` and none above.
    On the loop's streams (photon-noise frames, float32 commands and states) lz4 saves about a quarter of
    the file and costs 1.6 times the writer's time per sample; at 5 kHz on two cores that time decides
    whether the recorder keeps every frame (docs/performance.md).
    """

    compression: Compression = Field(Compression.auto, description="chunk compression: auto (lz4 up to 1 kHz, "
                                                                   "none above), lz4, zstd or none")


def recording_compression(recorder: RecorderNodeConfig, rate_hz: float) -> str:
    """The compression a recording at loop rate ``rate_hz`` is written with."""
    if recorder.compression is Compression.auto:
        return "lz4" if rate_hz <= AUTO_COMPRESSION_MAX_HZ else "none"
    return recorder.compression.value


class SupervisorConfig(_Frozen):
    open_loop_s: float = Field(2.0, ge=0.0, description="open loop before closing (--loop closed)")
    start_timeout_s: float = Field(60.0, gt=0.0, description="longest wait for a node's liveliness (up to 5 times "
                                   "longer while the node keeps a CPU busy: compiling, on a first start)")
    max_restarts: int = Field(10, ge=0, description="restarts per node before giving up")


class Isolation(str, Enum):
    """Whether the RTC gets a CPU of its own (``SchedConfig.isolate_rtc``); also whether the loop's threads
    share one (``SchedConfig.share_loop_cpu``).

    ``auto`` isolates it at loop rates up to :data:`AUTO_ISOLATION_MAX_HZ`. On
    2 CPUs the other nodes then share one. Measured on the 2-CPU development
    VM: at 350 Hz and at 1 kHz the compute stage and frame -> DM get faster
    and every frame is handled (1 kHz: the loop closed in 7 of 7 runs); at
    5 kHz the real-time camera thread alone fills the other CPU and starves
    the nodes on it. (At 1 kHz the loop used to open itself when isolated,
    while the camera took the DM's state from Zenoh, ~3 frames late; the
    local link fixed that.)
    """

    auto = "auto"
    on = "on"
    off = "off"


AUTO_ISOLATION_MAX_HZ = 1000.0


def isolates_rtc(sched: SchedConfig, rate_hz: float) -> bool:
    """Whether the RTC runs on a CPU of its own at this loop rate."""
    return sched.isolate_rtc is Isolation.on or (sched.isolate_rtc is Isolation.auto
                                                 and rate_hz <= AUTO_ISOLATION_MAX_HZ)


def shares_loop_cpu(sched: SchedConfig, rate_hz: float) -> bool:
    """Whether the loop's three compiled threads share one CPU at this loop rate (never with the RTC isolated)."""
    return sched.share_loop_cpu is not Isolation.off and not isolates_rtc(sched, rate_hz)


class SchedConfig(_Frozen):
    """How the node processes share the cores (Linux; applied where the user may, else logged and skipped).

    The loop's critical path is the WFS exposure, the RTC's frame thread and
    the DM's command thread: they run ``SCHED_FIFO`` at ``rt_priority`` (as
    real RTCs pin their loop threads), so a busy core hands them the CPU at
    once instead of after the scheduler's time slice. Zenoh's worker threads
    in those processes, which carry every frame and command between them,
    run ``SCHED_FIFO`` at ``bus_priority``, below the loop threads so that a
    frame in hand is finished first. The rest of those processes run at
    ``critical_nice``; the recorder and the science camera, off the critical
    path, at ``background_nice``. Raising a priority needs root or
    CAP_SYS_NICE; a node that may not keeps its normal priority and says so
    in its log.

    With ``isolate_rtc`` the RTC process runs alone on one CPU (``rtc_cpu``)
    and every other node on the others, so that between two frames nothing
    else evicts the command matrix from that CPU's caches (a real RTC has
    cores of its own); see :class:`Isolation`. There its frame thread
    busy-waits for each frame from ``rtc_poll_us`` before it is due
    (``rtc.node.frame_native``), running the frame kernel on the last frame into scratch
    buffers meanwhile, as polling RTC cores do: on this kind of
    virtual machine, code and data left alone for one frame period come back
    several times slower (the CPU's caches are shared with the host's other
    work). The DM's command thread can do the same from ``dm_poll_us`` before
    each command is due, for at most 30 % of a period since its CPU is shared
    (:data:`devices.nodes.dm.POLL_MAX_LEAD`); it is off by default: on two
    cores the CPU it burns is the one the other devices and the recorder need,
    and the DM stage's tail is as short without it (docs/performance.md).

    While the rtc, dm and wfs nodes run they hold the machine's CPU wake-up
    latency limit at ``cpu_latency_us`` (``/dev/cpu_dma_latency``, root
    only): at 0 an idle CPU polls instead of halting, so a loop thread wakes
    at once (on a virtual machine a halt hands the core back to the host), as
    ``cyclictest`` and real-time tuning profiles do, at the cost of idle CPUs
    running hot while the bench is up.

    With ``share_loop_cpu`` (at rates where the RTC is not isolated) the
    loop's three compiled threads, the WFS exposure, the RTC's frame thread
    and the DM's command thread, run together on ``rtc_cpu``. They hand each
    frame on in turn (frame, command, state), so they need one CPU, not
    three; on one CPU each hand-over wakes a thread there instead of
    interrupting another CPU, which on this kind of virtual machine is much
    of a hand-over's cost. The SLM, whose thread runs at the loop's priority,
    runs on the other CPUs; every other thread may use the loop CPU's idle
    time, which the loop's threads take back at once. At 5 kHz on 2 CPUs that
    left the recorder enough CPU to keep the loop's streams (docs/performance.md).

    With ``recorder_idle`` the recorder runs ``SCHED_IDLE`` on every CPU,
    the RTC's included: it takes only CPU time no other thread of the
    machine wants, and it uses the idle time an isolated RTC leaves on its
    CPU. Off by default (the recorder then runs at ``background_nice`` on the
    CPUs of the other nodes): since the RTC's frame path is compiled, a
    recorder on the RTC's CPU made the frames' transport p99 several times
    longer (docs/performance.md).
    """

    rt_priority: int = Field(10, ge=0, le=99, description="SCHED_FIFO priority of the loop threads; 0 = off")
    bus_priority: int = Field(9, ge=0, le=99, description="SCHED_FIFO priority of zenoh's threads in the rtc, "
                                                          "dm and wfs processes; 0 = off")
    cpu_latency_us: int = Field(0, ge=-1, description="CPU wake-up latency limit held by the rtc, dm and wfs "
                                                      "nodes; -1 = system default")
    isolate_rtc: Isolation = Field(Isolation.auto, description="the RTC process alone on rtc_cpu, every other "
                                                               "node on the other CPUs (auto: at loop rates up "
                                                               "to 1 kHz)")
    share_loop_cpu: Isolation = Field(Isolation.auto, description="where the RTC is not isolated: the loop's "
                                                                  "three compiled threads together on rtc_cpu, "
                                                                  "the SLM on the other CPUs (auto: on; off: "
                                                                  "every thread on every CPU)")
    rtc_cpu: int = Field(-1, ge=-1, description="CPU of the RTC when isolated, and of the loop's threads when "
                                                "they share one; -1 = the highest one")
    rtc_poll_us: int = Field(400, ge=0, le=100_000,
                             description="RTC isolated: busy-wait for each WFS frame from this long before "
                                         "it is due (at most 40 % of a period), keeping the command "
                                         "matrix in cache; 0 = block")
    dm_poll_us: int = Field(0, ge=0, le=100_000,
                            description="busy-wait for each DM command from this long before it is due (at "
                                        "most 30 % of a period, none if that is under 200 us, i.e. above "
                                        "1.5 kHz: the DM shares its CPU); 0 = block")
    critical_nice: int = Field(-10, ge=-20, le=0, description="nice of the rtc, dm and wfs processes")
    background_nice: int = Field(10, ge=0, le=19, description="nice of the recorder and sci processes")
    recorder_idle: bool = Field(False, description="the recorder runs SCHED_IDLE on every CPU, the RTC's "
                                                   "included: only on CPU time no other thread wants (off: at "
                                                   "background_nice, beside the other nodes)")


class RuntimeConfig(_Frozen):
    """How the distributed bench runs (defaults: real time on one host)."""

    clock: Clock = Clock.realtime
    cube_seconds: float = Field(10.0, gt=0.0, le=600.0, description="SLM cube length (wraps around)")
    bus: BusSection = BusSection()
    rtc: RtcNodeConfig = RtcNodeConfig()
    dm: DmNodeConfig = DmNodeConfig()
    wfs: WfsNodeConfig = WfsNodeConfig()
    sci: SciNodeConfig = SciNodeConfig()
    recorder: RecorderNodeConfig = RecorderNodeConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    sched: SchedConfig = SchedConfig()
    malloc_trim_s: float = Field(10.0, ge=0.0, description="every this many seconds each node hands its freed "
                                 "heap memory back to the system (glibc malloc_trim; 0: never)")


def cube_frames(runtime: RuntimeConfig, slm_rate_hz: float) -> int:
    """Frames of the residual cube the SLM replays."""
    return max(2, int(math.ceil(runtime.cube_seconds * slm_rate_hz)))


def use_linear_camera(runtime: RuntimeConfig) -> bool:
    """Whether the WFS node runs the linearised camera (see :class:`CameraMode`)."""
    if runtime.wfs.camera is CameraMode.auto:
        return runtime.clock is Clock.realtime
    return runtime.wfs.camera is CameraMode.linear
