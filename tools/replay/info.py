"""What a recording of the bench says: topics, rates, missed frames, OL/CL residual.

Missed frames come from the frame counters: a stream whose counter
advances by ``step`` (its most common increment; e.g. a decimated residual)
misses ``span / step + 1 - received`` frames over its span. ``rate_hz`` is
the mean over the whole topic, ``frame_rate_hz`` the rate of the loop frames
over their own span: the two differ for the DM state, which also reports
the start, control and stop states around the closed loop. The residual
comes from ``rtc/residual`` (per-mode vector of each frame; its norm is the
frame's residual WFE) split by the loop events on ``rtc/events``: open loop
before the first close, closed loop from ``settle_s`` after it, the
definitions of the in-process experiment.

A DM state missing though its command was recorded, and the next command
was published less than half a loop period after it, is a command the DM
never applied: after a late frame the RTC sends two within a fraction of a
millisecond, and the DM applies the newest. Those are counted apart, as
``not_applied``, not as missed frames of the ``dm/state`` stream.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rtc.transport.shell import is_loop_frame

from rtc.recording.storage import open_recording


def _missing(frames: list[int], log_ns: list[int]) -> dict[str, Any]:
    t = np.asarray(log_ns, dtype=np.int64)
    span_s = (int(t.max()) - int(t.min())) / 1e9 if t.size else 0.0
    rate = {"frame_rate_hz": (t.size - 1) / span_s if span_s > 0 else 0.0}
    f = np.unique(np.asarray(frames, dtype=np.int64))
    if f.size < 2:
        return {"received": int(f.size), "expected": int(f.size), "missing": 0, "missing_fraction": 0.0,
                "step": 1, **rate}
    diffs = np.diff(f)
    values, counts = np.unique(diffs, return_counts=True)
    step = int(values[np.argmax(counts)])
    expected = int((f[-1] - f[0]) // step + 1)
    missing = max(0, expected - int(f.size))
    return {"received": int(f.size), "expected": expected, "missing": missing,
            "missing_fraction": missing / expected, "step": step, **rate}


def _not_applied(state_frames: list[int], commands: dict[int, int], period_ns: int) -> int:
    """Commands with no DM state whose successor was published within half a loop period.

    ``commands`` maps each recorded command's frame to its publish time. Such a command met a newer
    one at the DM, which applies the newest; a state missing after a command that had its full
    period is a lost state, and stays counted as missed.
    """
    states = set(state_frames)
    if not states:
        return 0
    lo, hi = min(states), max(states)
    return sum(1 for f, t in commands.items()
               if lo < f < hi and f not in states and f + 1 in commands and commands[f + 1] - t < period_ns // 2)


def _split_residual(residuals: list[tuple[int, float]], events: list[dict], settle_frames: int
                    ) -> dict[str, Any]:
    """OL/CL mean residual from per-frame (frame, wfe) and the loop events."""
    changes = sorted((e["frame"], e["event"]) for e in events
                     if e.get("event") in ("loop_closed", "loop_opened") and isinstance(e.get("frame"), int))
    ol, cl = [], []
    closed, closed_at = False, None
    i = 0
    for frame, wfe in sorted(residuals):
        while i < len(changes) and changes[i][0] < frame:
            closed = changes[i][1] == "loop_closed"
            closed_at = changes[i][0] if closed else None
            i += 1
        if not closed:
            if closed_at is None and not cl:  # the open loop before the (first) close
                ol.append(wfe)
        elif frame > closed_at + settle_frames:
            cl.append(wfe)
    out: dict[str, Any] = {"n_ol": len(ol), "n_cl": len(cl),
                           "wfe_ol": float(np.mean(ol)) if ol else None,
                           "wfe_cl": float(np.mean(cl)) if cl else None}
    if ol and cl:
        out["reduction"] = out["wfe_ol"] / out["wfe_cl"]
    return out


def summarise_recording(path: str | Path, settle_s: float = 0.3) -> dict[str, Any]:
    """Topics (count, rate, schema, missed frames), metadata names, attachments, OL/CL residual."""
    rec = open_recording(path)
    topics = rec.topics()
    metadata = rec.metadata()
    bench = metadata.get("bench", {})
    rate = float(bench.get("loop_rate_hz", "350"))
    frames: dict[str, list[int]] = {t.name: [] for t in topics}
    frame_times: dict[str, list[int]] = {t.name: [] for t in topics}
    residuals: list[tuple[int, float]] = []
    events: list[dict] = []
    commands: dict[int, int] = {}  # dm/command: frame -> publish time
    for m in rec.messages():
        if m.frame is not None and is_loop_frame(m.frame):
            frames[m.topic].append(m.frame)
            frame_times[m.topic].append(m.log_time_ns)
            if m.topic.endswith("/dm/command"):
                commands[int(m.frame)] = int(m.t_publish_ns)
        if m.topic.endswith("/rtc/residual") and m.array is not None:
            residuals.append((int(m.frame), float(np.sqrt(np.sum(np.square(m.array, dtype=np.float64))))))
        elif m.topic.endswith("/rtc/events") and isinstance(m.data, dict):
            events.append(m.data)
    table = {}
    for t in topics:
        entry: dict[str, Any] = {"count": t.count, "rate_hz": t.rate_hz, "schema": t.schema,
                                 "span_s": (t.last_ns - t.first_ns) / 1e9}
        if frames[t.name]:
            entry.update(_missing(frames[t.name], frame_times[t.name]))
        table[t.name] = entry
    state = next((t.name for t in topics if t.name.endswith("/dm/state")), None)
    if state is not None and commands and "missing" in table[state]:
        entry = table[state]
        skipped = min(entry["missing"], _not_applied(frames[state], commands, int(1e9 / rate)))
        entry["not_applied"] = skipped
        entry["missing"] -= skipped
        entry["missing_fraction"] = entry["missing"] / entry["expected"]
    rec_meta = metadata.get("recorder", {})
    recorder = None
    if rec_meta:  # what the recorder itself dropped (behind) or refused (malformed), written at its close
        recorder = {k.removesuffix("_json"): json.loads(v) for k, v in rec_meta.items() if k.endswith("_json")}
    return {"path": str(path), "truncated": rec.truncated, "topics": table, "recorder": recorder,
            "metadata": sorted(metadata), "attachments": sorted(rec.attachments()),
            "software": metadata.get("software"),
            "config": json.loads(bench["config_json"]) if "config_json" in bench else None,
            "residual": _split_residual(residuals, events, int(round(settle_s * rate))),
            "events": [e.get("event") for e in events]}


def index_of_recording(path: str | Path) -> dict[str, Any]:
    """What the file's summary and indexes say (counts, rates, schemas, metadata, attachments), instantly.

    Falls back to :func:`summarise_recording` (which reads every message) for a file without a summary,
    e.g. one whose recorder was killed; ``"full"`` says which it is.
    """
    rec = open_recording(path)
    indexed = rec.indexed()
    if indexed is None:
        return {**summarise_recording(path), "full": True, "indexed": False}
    topics, metadata, attachments = indexed
    rec_meta = metadata.get("recorder", {})
    bench = metadata.get("bench", {})
    return {"path": str(path), "truncated": False, "full": False, "indexed": True,
            "topics": {t.name: {"count": t.count, "rate_hz": t.rate_hz, "schema": t.schema,
                                "span_s": (t.last_ns - t.first_ns) / 1e9} for t in topics},
            "recorder": {k.removesuffix("_json"): json.loads(v) for k, v in rec_meta.items() if k.endswith("_json")}
            or None, "metadata": sorted(metadata), "attachments": attachments, "software": metadata.get("software"),
            "config": json.loads(bench["config_json"]) if "config_json" in bench else None,
            "residual": {}, "events": []}
