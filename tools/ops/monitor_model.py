"""Bus side of the live monitor: a thin subscriber keeping the latest frames and recent telemetry.

``MonitorModel`` subscribes under one key root to the WFS, DM, science
and SLM frames (latest of each), the per-frame residual (a ring buffer of
the residual WFE, the norm of the per-mode vector, in bench time), the RTC
telemetry (latest status, and the latest per-mode residual RMS seen in open
and in closed loop), the raw latency stamps (a ring buffer, histogrammed per
stage), the events (loop openings and closings marked on the residual's time
axis) and the liveliness tokens. From the science frames it measures the
contrast at 3, 5 and 10 λ/D and the radial profile (the science camera's
``px_per_lod`` from its ``config``); from the DM map, the stroke used and the
actuators on a rail, beside the DM node's own clipping counters (polled from
its ``state``). It counts every stream's messages (rate over the last
``rate_window_s``) and the frames missing from its frame counter. It works
the same on a live bench and on ``ghost replay``: it only sees the bus.
Controls go through the nodes' own queryables (``<root>/rtc/control/<verb>``,
``<root>/dm/control/<verb>``), the requests ``ghost loop`` and ``ghost dm``
send; a recording started from the page is a :class:`rtc.recording.recorder.Recorder`
on the monitor's own session.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from devices.dm import bmc492_layout
from devices.optics import focal_coordinates
from devices.science import annulus_contrast, radial_profile
from rtc.transport import bus, keys, wire
from rtc.latency import STAGES, stage_us
from rtc.transport.shell import is_loop_frame

CONTROL_VERBS = ("open", "close", "set", "status", "reset", "calibrate")
DM_VERBS = ("flat", "zero")
IMAGES = ("wfs", "dm", "sci", "slm")
CONTRAST_AT_LOD = (3.0, 5.0, 10.0)
POLL_PERIOD_S = 1.0  # the DM's counters
HIST_EDGES_US = np.logspace(0, 5, 41)  # 1 us .. 100 ms, 8 bins per decade
SEED_PERIOD_S = 1.0


class StreamCounter:
    """Messages of one stream: total, recent receive times (rate), frame-counter gaps."""

    def __init__(self, window_s: float) -> None:
        self.window_ns = int(window_s * 1e9)
        self.count = 0
        self.missed = 0
        self.last_frame: int | None = None
        self._times: deque[int] = deque()

    def add(self, frame: int | None, now_ns: int) -> None:
        self.count += 1
        self._times.append(now_ns)
        if frame is not None and is_loop_frame(frame):
            if self.last_frame is not None and frame > self.last_frame + 1:
                self.missed += frame - self.last_frame - 1
            if self.last_frame is None or frame > self.last_frame:
                self.last_frame = frame

    def rate_hz(self, now_ns: int) -> float:
        while self._times and self._times[0] < now_ns - self.window_ns:
            self._times.popleft()
        return len(self._times) / (self.window_ns / 1e9)


class MonitorModel:
    """Latest frames and a ring buffer of telemetry of one bench (see module docstring).

    Parameters
    ----------
    session : zenoh.Session
        An open session on the bench's bus.
    root : str
        Key-expression root of the bench (or of the replay).
    history : int
        Residual samples kept for the time series.
    latency_rows : int
        Latency stamp rows kept for the histograms.
    """

    def __init__(self, session: zenoh.Session, root: str = keys.ROOT, *, history: int = 4096,
                 latency_rows: int = 4096, rate_window_s: float = 2.0) -> None:
        self.session, self.topics = session, keys.Topics(root)
        self._lock = threading.Lock()
        self._window_s = rate_window_s
        self.counters: dict[str, StreamCounter] = {}
        self.images: dict[str, wire.Sample] = {}
        self.telemetry: dict[str, Any] | None = None
        self.events: deque[dict] = deque(maxlen=20)
        self.alive: set[str] = set()
        self._residual: deque[tuple[int, float]] = deque(maxlen=history)
        self._latency: deque[list[int]] = deque(maxlen=latency_rows)
        self.rejects = wire.RejectCounter()
        self._handles: list[Any] = []
        self._closing = threading.Event()
        self._seeder: threading.Thread | None = None
        self._poller: threading.Thread | None = None
        self._modal: dict[str, list[float] | None] = {"open": None, "closed": None}
        self._loop_marks: deque[tuple[int, str]] = deque(maxlen=64)  # (t ns, "loop_opened" | "loop_closed")
        self._radius_lod: np.ndarray | None = None  # of the science frames, once the camera's config is known
        self.dm_counts: dict[str, Any] = {}
        self._recorder: Any = None  # a recording started from the page (rtc.recording.recorder.Recorder)
        self._recording_path: str | None = None

    # -- subscriptions ---------------------------------------------------------------------------
    def start(self) -> MonitorModel:
        """Declare every subscriber (returns ``self``)."""
        t = self.topics
        arrays = {t.wfs_frame: "wfs", t.dm_state: "dm", t.sci_frame: "sci", t.slm_phase: "slm",
                  t.dm_command: "dm_command", t.rtc_residual: "residual"}
        for key, name in arrays.items():
            self._handles.append(bus.subscribe(self.session, key, self._array_callback(name), rejects=self.rejects))
        for key, name in ((t.rtc_telemetry, "telemetry"), (t.rtc_latency, "latency"), (t.rtc_events, "events"),
                          (t.dm_events, "dm_events")):
            self._handles.append(bus.subscribe_json(self.session, key, self._json_callback(name),
                                                    rejects=self.rejects))
        prefix = keys.key("alive", root=t.root) + "/"

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            with self._lock:
                (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(name)

        self._handles.append(self.session.liveliness().declare_subscriber(t.alive("*"), on_token, history=True))
        self._seeder = threading.Thread(target=self._seed_dm, name="monitor-dm-seed", daemon=True)
        self._seeder.start()
        self._poller = threading.Thread(target=self._poll, name="monitor-poll", daemon=True)
        self._poller.start()
        return self

    def _poll(self) -> None:
        """Every second: the DM's counters; until known, the science camera's sampling."""
        while not self._closing.wait(POLL_PERIOD_S):
            if self._radius_lod is None:
                try:
                    sci = bus.query_json(self.session, self.topics.config("sci"), timeout_s=0.5)
                    n, px_per_lod = int(sci["shape"][0]), float(sci["px_per_lod"])
                    u = focal_coordinates(n, n / px_per_lod)
                    self._radius_lod = np.hypot(u[None, :], u[:, None])
                except (TimeoutError, bus.RemoteError, KeyError, TypeError, ValueError, IndexError):
                    pass
            try:
                state = bus.query_json(self.session, self.topics.state("dm"), timeout_s=0.5)
            except (TimeoutError, bus.RemoteError):
                continue
            counts = state.get("counts", state) if isinstance(state, dict) else {}
            with self._lock:
                self.dm_counts = {k: counts.get(k) for k in ("applied", "received", "clipped_commands",
                                                              "clipped_actuators") if k in counts}

    def _seed_dm(self) -> None:
        """Until a ``dm/state`` frame arrives, take the DM's applied commands from its state queryable."""
        while self.image("dm") is None and not self._closing.wait(SEED_PERIOD_S):
            try:
                n_side = int(bus.query_json(self.session, self.topics.config("dm"), timeout_s=0.5)["n_side"])
                state = bus.query_json(self.session, self.topics.state("dm"), timeout_s=0.5)
                commands = np.asarray(state["commands"], dtype=np.float32)
                layout = bmc492_layout(n_side)
                if layout.sum() != commands.size:
                    return  # not a BMC-492 layout: wait for a dm/state frame
            except (TimeoutError, bus.RemoteError, KeyError, TypeError, ValueError):
                continue
            grid = np.zeros(layout.shape, np.float32)
            grid[layout] = commands
            with self._lock:
                self.images.setdefault("dm", wire.Sample(grid, int(state.get("frame", 0)), 0, 0, 0))

    def _count(self, name: str, frame: int | None) -> None:
        counter = self.counters.get(name)
        if counter is None:
            counter = self.counters[name] = StreamCounter(self._window_s)
        counter.add(frame, time.monotonic_ns())

    def _array_callback(self, name: str):
        def on_sample(sample: wire.Sample | None, reason: wire.Reason | None) -> None:
            if sample is None:
                return
            with self._lock:
                self._count(name, sample.frame)
                if name in IMAGES:
                    self.images[name] = sample
                elif name == "residual":
                    wfe = float(np.sqrt(np.sum(np.square(sample.array, dtype=np.float64))))
                    # bench time: the frame's exposure (a replay's frames keep their recorded stamps)
                    self._residual.append((sample.t_exposure_ns or time.time_ns(), wfe))
        return on_sample

    def _json_callback(self, name: str):
        def on_message(msg: bus.JsonMessage | None, reason: wire.Reason | None) -> None:
            if msg is None or not isinstance(msg.value, dict):
                return
            with self._lock:
                self._count(name, None)
                if name == "telemetry":
                    self.telemetry = msg.value
                    loop, rms = msg.value.get("loop"), msg.value.get("residual_rms")
                    if loop in self._modal and isinstance(rms, list) and rms:
                        self._modal[loop] = rms
                elif name == "latency":
                    self._latency.extend(msg.value.get("rows", []))
                else:
                    self.events.append({"source": name, **msg.value})
                    event = msg.value.get("event")
                    if event in ("loop_opened", "loop_closed"):
                        stamp = msg.value.get("t_publish_ns")
                        self._loop_marks.append((stamp if isinstance(stamp, int) else time.time_ns(), event))
        return on_message

    def close(self) -> None:
        """Stop a recording started from the page, undeclare every subscriber."""
        if self._recorder is not None:
            self.stop_recording()
        self._closing.set()
        for thread in (self._seeder, self._poller):
            if thread is not None:
                thread.join(2.0)
        for handle in reversed(self._handles):
            handle.close() if hasattr(handle, "close") else handle.undeclare()
        self._handles.clear()

    # -- views -----------------------------------------------------------------------------------
    def image(self, name: str) -> wire.Sample | None:
        """The latest frame of ``wfs``, ``dm`` or ``sci`` (None before the first one)."""
        with self._lock:
            return self.images.get(name)

    def residual_series(self, max_points: int = 600) -> dict[str, Any]:
        """Residual WFE [V] against bench time [s, relative to the newest frame], decimated, with the
        loop's openings and closings on the same axis."""
        with self._lock:
            data = np.asarray(self._residual, dtype=np.float64).reshape(-1, 2)
            marks = list(self._loop_marks)
        if data.shape[0] == 0:
            return {"t_s": [], "wfe": [], "marks": []}
        step = max(1, int(np.ceil(data.shape[0] / max_points)))
        data = data[::-1][::step][::-1]
        t_end = data[-1, 0]
        return {"t_s": ((data[:, 0] - t_end) / 1e9).tolist(), "wfe": data[:, 1].tolist(),
                "marks": [{"t_s": (t - t_end) / 1e9, "event": e} for t, e in marks if t >= data[0, 0]]}

    def contrast(self) -> dict[str, Any] | None:
        """Contrast of the latest science frame at :data:`CONTRAST_AT_LOD` (1 λ/D annuli) and its radial profile."""
        with self._lock:
            sample, radius = self.images.get("sci"), self._radius_lod
        if sample is None or radius is None or radius.shape != sample.array.shape:
            return None
        image = np.asarray(sample.array, dtype=np.float64)
        at = {f"{r:g}": annulus_contrast(image, radius, r)[0] for r in CONTRAST_AT_LOD if r < radius.max()}
        r, c = radial_profile(image, radius)
        return {"frame": sample.frame, "at_lod": at, "profile": {"r_lod": r.tolist(), "contrast": c.tolist()}}

    def dm_usage(self) -> dict[str, Any] | None:
        """Stroke used by the latest DM map (present actuators, normalised 0..1) and actuators on a rail."""
        with self._lock:
            sample, counts = self.images.get("dm"), dict(self.dm_counts)
        if sample is None:
            return None
        grid = np.asarray(sample.array, dtype=np.float64)
        layout = bmc492_layout(grid.shape[0]) if grid.shape[0] == grid.shape[1] else None
        values = grid[layout] if layout is not None and layout.sum() else grid.ravel()
        return {"frame": sample.frame, "min": float(values.min()), "max": float(values.max()),
                "pv": float(values.max() - values.min()), "at_rails": int(np.count_nonzero((values <= 0.0) | (values >= 1.0))), "n_act": int(values.size),
                **counts}

    def modal_rms(self) -> dict[str, list[float] | None]:
        """The latest per-mode residual RMS [V] of the RTC's telemetry in open and in closed loop."""
        with self._lock:
            return dict(self._modal)

    def latency_histograms(self) -> dict[str, Any]:
        """Counts per stage over :data:`HIST_EDGES_US` from the recent raw stamps."""
        with self._lock:
            rows = np.asarray(self._latency, dtype=np.int64).reshape(-1, 8)
        stamps = rows[:, 1:]
        out: dict[str, Any] = {"edges_us": HIST_EDGES_US.tolist(), "stages": {}}
        for stage in STAGES:
            values = stage_us(stamps, stage)
            counts, _ = np.histogram(np.clip(values, HIST_EDGES_US[0], HIST_EDGES_US[-1]), HIST_EDGES_US)
            out["stages"][stage] = {"counts": counts.tolist(), "n": int(values.size),
                                    "p50_us": float(np.median(values)) if values.size else None}
        return out

    def snapshot(self) -> dict[str, Any]:
        """Everything the page and ``ghost status`` show, as plain JSON values."""
        now = time.monotonic_ns()
        with self._lock:
            tel = dict(self.telemetry or {})
            streams = {name: {"count": c.count, "rate_hz": c.rate_hz(now), "missed": c.missed,
                              "frame": c.last_frame} for name, c in sorted(self.counters.items())}
            frames = {name: {"frame": s.frame, "shape": list(s.shape), "dtype": s.dtype.name}
                      for name, s in self.images.items()}
            events = list(self.events)[-8:]
            alive = sorted(self.alive)
        keep = ("loop", "frame", "wfe", "wfe_mean", "gain", "leak", "n_modes", "frames", "commands", "stale",
                "missed", "divergences", "rejected", "overruns", "latency")
        return {"root": self.topics.root, "alive": alive, "rtc": {k: tel.get(k) for k in keep},
                "streams": streams, "frames": frames, "events": events, "rejected_here": self.rejects.as_dict(),
                "residual": self.residual_series(), "histograms": self.latency_histograms(),
                "modal": self.modal_rms(), "contrast": self.contrast(), "dm": self.dm_usage(),
                "recording": self.recording()}

    # -- control ---------------------------------------------------------------------------------
    def control(self, verb: str, request: dict | None = None, timeout_s: float = 3.0) -> Any:
        """Send a control request to the RTC (the same as ``ghost loop VERB``).

        Raises
        ------
        ValueError
            For a verb other than :data:`CONTROL_VERBS`.
        TimeoutError, rtc.transport.bus.RemoteError
            If the RTC does not answer, or refuses (the message says why).
        """
        if verb not in CONTROL_VERBS:
            raise ValueError(f"unknown control {verb!r}; one of {', '.join(CONTROL_VERBS)}")
        return bus.query_json(self.session, self.topics.control("rtc", verb), request or {}, timeout_s)

    def start_recording(self, path: str) -> dict[str, Any]:
        """Record every stream of the bench to ``path`` (as ``ghost record``), until :meth:`stop_recording`."""
        from rtc.recording.recorder import Recorder
        from rtc.recording.storage import RecordingWriter

        with self._lock:
            if self._recorder is not None:
                raise ValueError(f"refused: already recording to {self._recording_path}")
            recorder = Recorder(RecordingWriter(path), flush_interval_s=0.5)
            recorder.add_metadata("bench", {"root": self.topics.root, "recorded_by": "ghost monitor",
                                            "started_ns": str(time.time_ns())})
            recorder.start(self.session, [self.topics.everything])
            self._recorder, self._recording_path = recorder, path
        return {"recording": path}

    def stop_recording(self) -> dict[str, Any]:
        """Close the recording started from the page; its counts (written, dropped)."""
        with self._lock:
            recorder, path = self._recorder, self._recording_path
            self._recorder = self._recording_path = None
        if recorder is None:
            raise ValueError("refused: not recording")
        recorder.close()
        stats = recorder.stats()
        return {"recording": path, "written": stats["written"], "dropped": stats["dropped"]}

    def recording(self) -> dict[str, Any] | None:
        """The recording in progress: its path and counts so far."""
        with self._lock:
            recorder, path = self._recorder, self._recording_path
        if recorder is None:
            return None
        stats = recorder.stats()
        return {"path": path, "written": stats["written"], "received": stats["received"],
                "dropped": sum(stats["dropped"].values())}

    def dm_control(self, verb: str, timeout_s: float = 3.0) -> Any:
        """Put the DM in a reference state (``ghost dm flat|zero``; the DM refuses while the loop is closed)."""
        if verb not in DM_VERBS:
            raise ValueError(f"unknown DM control {verb!r}; one of {', '.join(DM_VERBS)}")
        return bus.query_json(self.session, self.topics.control("dm", verb), {}, timeout_s)
