"""Bus side of the live monitor: a thin subscriber keeping the latest frames and recent telemetry.

``MonitorModel`` subscribes under one key root to the WFS, DM and science
frames (latest of each), the per-frame residual (a ring buffer of the
residual WFE, the norm of the per-mode vector), the RTC telemetry (latest
status), the raw latency stamps (a ring buffer, histogrammed per stage),
the events and the liveliness tokens. It counts every stream's messages
(rate over the last ``rate_window_s``) and the frames missing from its frame
counter. It works the same on a live bench and on ``ghost replay``: it only
sees the bus. Controls go through the RTC's own queryables
(``<root>/rtc/control/<verb>``), the requests ``ghost loop`` sends.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from devices.dm import bmc492_layout
from rtc.transport import bus, keys, wire
from rtc.latency import STAGES, stage_us
from rtc.transport.shell import is_loop_frame

CONTROL_VERBS = ("open", "close", "set", "status")
IMAGES = ("wfs", "dm", "sci")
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
        return self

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
                    self._residual.append((time.monotonic_ns(), wfe))
        return on_sample

    def _json_callback(self, name: str):
        def on_message(msg: bus.JsonMessage | None, reason: wire.Reason | None) -> None:
            if msg is None or not isinstance(msg.value, dict):
                return
            with self._lock:
                self._count(name, None)
                if name == "telemetry":
                    self.telemetry = msg.value
                elif name == "latency":
                    self._latency.extend(msg.value.get("rows", []))
                else:
                    self.events.append({"source": name, **msg.value})
        return on_message

    def close(self) -> None:
        """Undeclare every subscriber."""
        self._closing.set()
        if self._seeder is not None:
            self._seeder.join(2.0)
        for handle in reversed(self._handles):
            handle.close() if hasattr(handle, "close") else handle.undeclare()
        self._handles.clear()

    # -- views -----------------------------------------------------------------------------------
    def image(self, name: str) -> wire.Sample | None:
        """The latest frame of ``wfs``, ``dm`` or ``sci`` (None before the first one)."""
        with self._lock:
            return self.images.get(name)

    def residual_series(self, max_points: int = 600) -> dict[str, list[float]]:
        """Residual WFE [V] against receive time [s, relative to now], decimated."""
        with self._lock:
            data = np.asarray(self._residual, dtype=np.float64).reshape(-1, 2)
        if data.shape[0] == 0:
            return {"t_s": [], "wfe": []}
        step = max(1, int(np.ceil(data.shape[0] / max_points)))
        data = data[::-1][::step][::-1]
        return {"t_s": ((data[:, 0] - time.monotonic_ns()) / 1e9).tolist(), "wfe": data[:, 1].tolist()}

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
                "residual": self.residual_series(), "histograms": self.latency_histograms()}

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
