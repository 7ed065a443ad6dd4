"""The report data of a bench recording (``ghost report FILE``): ``tools.experiments.report.ReportData`` from MCAP.

What comes from where (read through ``rtc.recording.storage`` only):

* configuration: the ``bench`` metadata (``config_json``), else the defaults;
* ``residual`` and ``t_s``: ``<root>/rtc/residual``, the RTC's per-mode
  residual of each loop frame (WFS residual x command matrix, normalised DM
  command units); bench time ``t_s = (frame - first frame) / loop rate``.
  Frames lost on the bus are filled by holding the previous residual, so
  that the time axis is uniform (Welch PSD); the filled fraction is stated
  in the description;
* the analysed segment: the last OL -> CL cycle of the loop events on
  ``<root>/rtc/events`` (:func:`analysis_segment`), so a bench whose loop
  was toggled by hand reports its last cycle;
* ``closed``: the loop state of each frame, from the ``loop_closed`` /
  ``loop_opened`` events (an event at frame F holds from frame F + 1),
  starting from the state of the first telemetry message;
* ``image_ol`` / ``image_cl``: the mean of the ``<root>/sci/frame`` images
  whose exposure lies wholly in the open-loop window (segment start to the
  close) or in the analysed closed-loop window (``settle_s`` after closing to
  the segment end or the last residual); the windows are mapped to the wall
  clock through the residual frames' exposure stamps, so this works for the
  real-time and the lockstep clock alike;
* ``image_floor``: the science camera model (``tools.assembly.build``) of the
  recorded configuration with the SLM flat and the DM at the recorded
  calibration's flat (attachment ``calibration.fits``): the no-turbulence
  floor of that bench.
"""
from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from calibration.fits import load_calibration

from tools.assembly import build
from tools.assembly.config import BenchConfig
from rtc.recording.storage import Recording, open_recording
from tools.experiments.report import ReportData, describe_config

log = logging.getLogger(__name__)


def recorded_config(recording: Recording) -> BenchConfig:
    """The bench configuration stored in the recording (defaults if it has none)."""
    text = recording.metadata().get("bench", {}).get("config_json")
    if text is None:
        log.warning("%s carries no bench configuration; assuming the defaults", recording.path)
        return BenchConfig()
    return BenchConfig.model_validate(json.loads(text))


def loop_states(frames: np.ndarray, events: list[dict], closed_at_start: bool) -> np.ndarray:
    """Loop closed at each frame, from the loop events (an event at frame F applies from F + 1)."""
    changes = sorted((e["frame"], e["event"] == "loop_closed") for e in events
                     if e.get("event") in ("loop_closed", "loop_opened") and isinstance(e.get("frame"), int))
    closed = np.full(frames.shape, closed_at_start)
    for frame, state in changes:
        closed[frames > frame] = state
    return closed


def uniform(frames: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Values on the full frame grid (most common frame step), gaps filled by the previous value."""
    step = 1
    if frames.size > 1:
        d, n = np.unique(np.diff(frames), return_counts=True)
        step = max(1, int(d[np.argmax(n)]))
    grid = np.arange(frames[0], frames[-1] + 1, step)
    idx = np.searchsorted(frames, grid, side="right") - 1
    return grid, values[idx], int(grid.size - frames.size)


def floor_image(cfg: BenchConfig, recording: Recording) -> tuple[np.ndarray, np.ndarray]:
    """(image, radius map [lambda/D]) of the bench with the SLM flat and the DM at the recorded calibrated flat."""
    dm, science, optics = build.deformable_mirror(cfg), build.science_camera(cfg), build.optical_path(cfg)
    flat = dm.flat
    blob = recording.attachments().get("calibration.fits")
    if blob is not None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "calibration.fits"
            path.write_bytes(blob)
            flat = load_calibration(path).flat
    phase = optics.science_phase(0.0, dm.surface_nm(np.asarray(flat, np.float32)))
    return science.image(phase), science.radius_lod


def analysis_segment(events: list[dict]) -> tuple[float, float | None, float]:
    """Frames (start, close, end) of the last OL -> CL cycle in the loop events.

    ``close`` is the last ``loop_closed`` (None if the loop never closed);
    ``start`` the last ``loop_opened`` before it (-inf: the recording's start);
    ``end`` the first *requested* ``loop_opened`` after it (+inf: the end). A
    loop that opens itself (divergence) stays inside the segment, as in the
    in-process experiment.
    """
    loop = sorted((e["frame"], e["event"], bool(e.get("divergence"))) for e in events
                  if e.get("event") in ("loop_closed", "loop_opened") and isinstance(e.get("frame"), int))
    closes = [f for f, kind, _ in loop if kind == "loop_closed"]
    if not closes:
        return -np.inf, None, np.inf
    close = closes[-1]
    opens_before = [f for f, kind, _ in loop if kind == "loop_opened" and f < close]
    requested_after = [f for f, kind, div in loop if kind == "loop_opened" and not div and f > close]
    return (opens_before[-1] if opens_before else -np.inf), close, (requested_after[0] if requested_after
                                                                      else np.inf)


def _read(rec: Recording) -> tuple[list, list[dict], list, str | None]:
    """(residual messages, events, science frames, loop state of the first telemetry message)."""
    wanted = {("rtc", "residual"), ("rtc", "events"), ("rtc", "telemetry"), ("sci", "frame")}
    topics = [t.name for t in rec.topics() if tuple(t.name.rsplit("/", 2)[-2:]) in wanted]
    residual, events, sci, first_loop = [], [], [], None
    for m in rec.messages(topics):
        kind = tuple(m.topic.rsplit("/", 2)[-2:])
        if kind == ("rtc", "residual") and m.array is not None:
            residual.append((int(m.frame), m.t_exposure_ns, m.array))
        elif kind == ("rtc", "events") and isinstance(m.data, dict):
            events.append(m.data)
        elif kind == ("rtc", "telemetry") and first_loop is None and isinstance(m.data, dict):
            first_loop = m.data.get("loop")
        elif kind == ("sci", "frame") and m.array is not None:
            sci.append((m.t_exposure_ns, m.t_readout_ns, m.array))
    return residual, events, sci, first_loop


def from_recording(path: str | Path, settle_s: float | None = None) -> ReportData:
    """Build the report data of the last OL -> CL cycle of a recording (see module docstring).

    Raises
    ------
    ValueError
        If the recording has no residual frames, or no science frame in the
        open- or the closed-loop window (the message says which).
    """
    rec = open_recording(path)
    cfg = recorded_config(rec)
    rate = cfg.loop.rate_hz
    settle_s = cfg.runtime.rtc.settle_s if settle_s is None else settle_s
    residual, events, sci, first_loop = _read(rec)
    lengths = [r[2].size for r in residual]
    if len(residual) < 2:
        raise ValueError(f"{path}: no residual telemetry (<root>/rtc/residual) to report on")
    n_modes = max(set(lengths), key=lengths.count)  # a run whose mode count changed: the usual one
    by_frame = {f: (t, r) for f, t, r in residual if r.size == n_modes}
    frames = np.asarray(sorted(by_frame), dtype=np.int64)
    t_wall = np.asarray([by_frame[f][0] for f in frames], dtype=np.float64)
    start, close, end = analysis_segment(events)
    inside = (frames > start) & (frames <= end)
    if inside.sum() < 2:
        raise ValueError(f"{path}: no residual frames between frames {start} and {end}")
    seg = frames[inside]
    grid, res, filled = uniform(seg, np.stack([by_frame[f][1] for f in seg]).astype(np.float64))
    closed = loop_states(grid, events, np.isinf(start) and first_loop == "closed")

    def wall(frame: float) -> float:
        return float(np.interp(frame, frames, t_wall)) if np.isfinite(frame) else float(frame)

    ol_window = (wall(start), wall(close) if close is not None else np.inf)
    cl_window = ((wall(close + settle_s * rate), min(wall(end), t_wall[-1] + 1e9 / rate))
                 if close is not None else (np.inf, np.inf))
    image_ol, image_cl = (mean_image(sci, w, name, path) for w, name in ((ol_window, "open-loop"),
                                                                          (cl_window, "closed-loop")))
    floor, radius = floor_image(cfg, rec)
    desc = (f"{describe_config(cfg)}; recording {Path(path).name} ({cfg.runtime.clock.value} clock), last OL -> CL "
            f"cycle, {filled} of {grid.size} residual frames filled ({100 * filled / grid.size:.1f} %); "
            f"floor: model, SLM flat, DM at the calibrated flat")
    return ReportData(t_s=(grid - grid[0]) / rate, residual=res, closed=closed, image_ol=image_ol,
                      image_cl=image_cl, radius_lod=radius, image_floor=floor, settle_s=settle_s, description=desc)


def mean_image(sci: list, window_ns: tuple[float, float], name: str, path: str | Path) -> np.ndarray:
    """Mean of the science frames whose exposure lies wholly in ``window_ns`` (wall clock)."""
    images = [a for t0, t1, a in sci if t0 >= window_ns[0] and t1 <= window_ns[1]]
    if not images:
        raise ValueError(f"{path}: no science frame in the {name} window; record an OL -> CL run "
                         f"(ghost up --loop closed --record FILE) long enough for both")
    return np.mean(images, axis=0, dtype=np.float64)
