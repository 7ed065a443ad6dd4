"""``ghost loop optimise``: optimised modal gains (``rtc/laws/modal_gains.py``) from a bench's own telemetry.

The telemetry is the RTC's per-mode residual, ``rtc/residual``, one message
per WFS frame: taken live for some seconds, or read from a recording. The
loop settings it was taken with (open or closed, gain, leak, the per-mode
gain factors in force) come from the RTC's status (live) or from the
recording's telemetry, configuration and ``config_changed`` events; the
frames used are the last ``frames`` consecutive ones of one loop state and
one set of settings. The result is ``loop.modal_gains``: per-mode factors of
``loop.gain``, written one per line (``ghost loop set --modal-gains FILE``
reads them, as does ``--modal-gains`` of a configuration).
"""
from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtc.laws.modal_gains import ModalGains, optimise
from rtc.transport import bus, keys, wire

MIN_FRAMES = 256
MAX_FILLED = 0.02  # live: up to this fraction of missing frames is interpolated
MAX_GAP = 3  # live: and at most MAX_GAP - 1 of them in a row


@dataclass(frozen=True)
class LoopTelemetry:
    """Consecutive frames of per-mode residual and the settings they were taken with."""

    residual: np.ndarray  # (T, n)
    closed: bool
    gain: float
    leak: float
    factors: np.ndarray | None  # per-mode factors of ``gain`` in force (None: all 1)
    rate_hz: float
    source: str

    def gains_now(self) -> np.ndarray | float | None:
        if not self.closed:
            return None
        n = self.residual.shape[1]
        return self.gain if self.factors is None else self.gain * np.asarray(self.factors[:n], dtype=float)


def consecutive_tail(frames: list[int], max_frames: int) -> slice:
    """The last run of consecutive frame numbers (at most ``max_frames``), as a slice of ``frames``."""
    end = len(frames)
    start = end - 1
    while start > 0 and frames[start - 1] == frames[start] - 1 and end - start < max_frames:
        start -= 1
    return slice(max(start, 0), end)


def filled_run(frames: np.ndarray) -> tuple[int, int]:
    """The longest run ``frames[lo:hi]`` (sorted frame numbers) whose gaps are all at most ``MAX_GAP``
    and whose missing frames are at most ``MAX_FILLED`` of its span; the latest of equal ones."""
    best, start = (0, 1), 0
    for hi in range(1, frames.size + 1):
        if hi < frames.size and frames[hi] - frames[hi - 1] <= MAX_GAP:
            continue
        lo = start  # a run ends at hi: shrink it from the front until few enough are missing
        while lo < hi - 1 and (frames[hi - 1] - frames[lo] + 1) * (1 - MAX_FILLED) > hi - lo:
            lo += 1
        if frames[hi - 1] - frames[lo] >= frames[best[1] - 1] - frames[best[0]]:
            best = (lo, hi)
        start = hi
    return best


def from_recording(path: Path, max_frames: int = 4096) -> LoopTelemetry:
    """The recording's last ``max_frames`` consecutive residual frames of one loop state and settings."""
    from rtc.recording.storage import open_recording
    from tools.assembly.config import BenchConfig

    rec = open_recording(path)
    names = [t.name for t in rec.topics()]
    residual_key = next((n for n in names if n.endswith("/rtc/residual")), None)
    if residual_key is None:
        raise ValueError(f"{path}: no rtc/residual stream recorded")
    root = residual_key[: -len("/rtc/residual")]
    t = keys.Topics(root)
    cfg = BenchConfig.model_validate_json(rec.metadata()["bench"]["config_json"])
    loop = cfg.loop
    settings = {"gain": loop.gain, "leak": loop.leak, "modal_gains": loop.modal_gains}
    # each residual frame tagged with the settings and loop state in force when it was recorded
    frames: list[int] = []
    rows: list[np.ndarray] = []
    tags: list[tuple] = []
    state = "open"
    for m in rec.messages([residual_key, t.rtc_events]):
        if m.topic == t.rtc_events:
            ev = m.data if isinstance(m.data, dict) else {}
            if ev.get("event") == "config_changed":
                settings.update({k: ev[k] for k in ("gain", "leak", "modal_gains") if k in ev})
            elif ev.get("event") == "loop_closed":
                state = "closed"
            elif ev.get("event") == "loop_opened":
                state = "open"
            continue
        frames.append(int(m.frame))
        rows.append(np.asarray(m.data, dtype=float))
        tags.append((state, settings["gain"], settings["leak"], json.dumps(settings["modal_gains"])))
    if not rows:
        raise ValueError(f"{path}: the rtc/residual stream is empty")
    last = tags[-1]
    k = len(tags)
    while k > 0 and tags[k - 1] == last and rows[k - 1].shape == rows[-1].shape:
        k -= 1
    frames, rows = frames[k:], rows[k:]
    tail = consecutive_tail(frames, max_frames)
    state, gain, leak, mg = last
    mg = json.loads(mg)
    return LoopTelemetry(np.stack(rows[tail]), state == "closed", float(gain), float(leak),
                         None if mg is None else np.asarray(mg, dtype=float), loop.rate_hz, str(path))


def from_live(session: Any, topics: keys.Topics, seconds: float, status: dict[str, Any],
              stop: threading.Event | None = None) -> LoopTelemetry:
    """``seconds`` of ``rtc/residual`` from a running bench, with the settings of its ``status`` (which
    must be those of the whole window: the status is asked again at the end and compared)."""
    got: list[tuple[int, np.ndarray]] = []
    lock = threading.Lock()

    def on_sample(sample: wire.Sample | None, _reason: Any) -> None:
        if sample is not None:
            with lock:
                got.append((sample.frame, np.array(sample.array, dtype=float)))

    sub = bus.subscribe(session, topics.rtc_residual, on_sample)
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            time.sleep(0.05)
    finally:
        sub.close()
    with lock:
        got = sorted(dict(got).items())  # one per frame number, in order
    if not got:
        raise ValueError(f"no rtc/residual within {seconds:g} s: is the loop running?")
    n = got[-1][1].size
    got = [(f, a) for f, a in got if a.size == n]
    frames = np.array([f for f, _ in got])
    if frames.size > 2 and np.median(np.diff(frames)) > 1:
        raise ValueError("the residual stream is decimated (runtime.rtc.residual_max_hz below the loop rate): "
                         "the spectra need every frame")
    lo, hi = filled_run(frames)
    span = np.arange(frames[lo], frames[hi - 1] + 1)
    if span.size < MIN_FRAMES:
        raise ValueError(f"live: received {frames.size} residual frames of {frames[-1] - frames[0] + 1} in "
                         f"{seconds:g} s; their longest run with at most {MAX_GAP - 1} missing in a row and "
                         f"{MAX_FILLED:.0%} missing overall holds {span.size}, and at least {MIN_FRAMES} are "
                         f"needed: the bus drops frames (a loaded machine?) or the loop is slow; take longer")
    values = np.stack([a for _, a in got[lo:hi]])
    residual = np.stack([np.interp(span, frames[lo:hi], values[:, i]) for i in range(n)], axis=1)
    factors = status.get("modal_gains_factors")
    return LoopTelemetry(residual, status["loop"] == "closed", float(status["gain"]), float(status["leak"]),
                         None if factors is None else np.asarray(factors, dtype=float), float(status.get("rate_hz") or 0),
                         "live")


def optimise_telemetry(tel: LoopTelemetry) -> tuple[ModalGains, np.ndarray]:
    """The optimal per-mode gains and, as ``loop.modal_gains``, their factors of the loop's gain."""
    if tel.residual.shape[0] < MIN_FRAMES:
        raise ValueError(f"{tel.source}: {tel.residual.shape[0]} consecutive frames of one loop state; "
                         f"at least {MIN_FRAMES} are needed (more frames: a finer spectrum)")
    result = optimise(tel.residual, tel.leak, tel.gains_now())
    return result, result.factors(tel.gain)


def describe(tel: LoopTelemetry, result: ModalGains, factors: np.ndarray) -> dict[str, Any]:
    g = result.gains
    return {"source": tel.source, "frames": int(tel.residual.shape[0]), "modes": int(g.size),
            "from": "closed loop" if tel.closed else "open loop", "gain": tel.gain, "leak": tel.leak,
            "gains": {"min": float(g.min()), "median": float(np.median(g)), "max": float(g.max())},
            "factors": {"min": float(factors.min()), "median": float(np.median(factors)), "max": float(factors.max())},
            "predicted_residual_ratio": float(result.residual_opt.sum() / max(result.residual_now.sum(), 1e-300))}


def write_factors(path: Path, factors: np.ndarray) -> None:
    path.write_text("\n".join(f"{f:.6g}" for f in factors) + "\n")
