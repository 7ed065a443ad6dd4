"""The report of one OL -> CL run: figures in the style of the paper and ``summary.md``.

``ReportData`` holds exactly the arrays the figures need, so that any source
of data can feed ``write_report``:

- ``ReportData.from_experiment(result)``: an in-process lockstep run
  (``tools.experiments.experiment.run_experiment``).
- ``tools.experiments.from_recording.from_recording(path)``: a recording of the
  distributed bench (that module says what comes from which topic).

Analysis windows (the same as ``run_experiment``): open loop = frames before
the first closed frame; closed loop = closed frames from ``settle_s`` after
the loop closed. Everything is in bench time.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import welch

from devices.science import annulus_contrast, radial_profile

from tools.experiments import figures
from tools.experiments.experiment import SEPARATIONS_LOD, ExperimentResult

FIGURES = ("residual_timeseries.png", "modal_sigma.png", "psd.png", "images.png", "contrast_profiles.png",
           "contrast_gain.png")
SHOWN_MODES = (1, 2, 10, 50, 200)  # 1-based KL modes in the time-series figure
PROFILE_STEP_LOD = 0.5


@dataclass
class ReportData:
    """What a report needs from a run.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Bench time of each loop frame [s].
    residual : ndarray, shape (n, n_modes)
        Per-mode residual of each frame [V, normalised DM command].
    closed : ndarray of bool, shape (n,)
        Loop closed at that frame.
    image_ol, image_cl : ndarray, shape (m, m)
        Mean science images over the open- and closed-loop windows [contrast].
    radius_lod : ndarray, shape (m, m)
        Separation of each science pixel [lambda/D].
    image_floor : ndarray, optional
        Closed-loop image with the SLM flat (no-turbulence contrast floor).
    settle_s : float
        Bench seconds after closing that are not analysed.
    description : str
        One line saying what was run (configuration).
    """

    t_s: np.ndarray
    residual: np.ndarray
    closed: np.ndarray
    image_ol: np.ndarray
    image_cl: np.ndarray
    radius_lod: np.ndarray
    image_floor: np.ndarray | None = None
    settle_s: float = 0.3
    description: str = ""

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.residual = np.asarray(self.residual, dtype=float)
        self.closed = np.asarray(self.closed, dtype=bool)
        n = self.t_s.size
        if self.residual.ndim != 2 or self.residual.shape[0] != n or self.closed.shape != (n,):
            raise ValueError(f"t_s {self.t_s.shape}, residual {self.residual.shape} and closed "
                             f"{self.closed.shape} must describe the same frames")
        if self.image_ol.shape != self.radius_lod.shape or self.image_cl.shape != self.radius_lod.shape:
            raise ValueError("images and radius map must have the same shape")

    @classmethod
    def from_experiment(cls, result: ExperimentResult, settle_s: float | None = None) -> ReportData:
        """The report data of an in-process experiment (open loop, settling, closed loop concatenated)."""
        phases = [result.telemetry[p] for p in ("ol", "settle", "cl") if p in result.telemetry]
        if not phases:
            raise ValueError("the experiment result carries no telemetry")
        if settle_s is None:
            settle = result.telemetry.get("settle", {}).get("t_s", np.empty(0))
            settle_s = settle.size / result.config.loop.rate_hz
        residual = [np.asarray(p["residual"]).reshape(len(p["t_s"]), -1) for p in phases]
        return cls(t_s=np.concatenate([p["t_s"] for p in phases]), residual=np.concatenate(residual),
                   closed=np.concatenate([p["closed"] for p in phases]), image_ol=result.image_ol,
                   image_cl=result.image_cl, radius_lod=result.radius_lod, image_floor=result.image_floor,
                   settle_s=settle_s, description=describe_config(result.config))

    # analysis -----------------------------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        """Loop rate from the time axis [Hz]."""
        return 1.0 / float(np.median(np.diff(self.t_s))) if self.t_s.size > 1 else 1.0

    @property
    def wfe(self) -> np.ndarray:
        """Total residual of each frame: quadratic sum over the modes [V]."""
        return np.sqrt(np.sum(self.residual**2, axis=1))

    @property
    def t_close_s(self) -> float | None:
        """Bench time of the first closed frame, or None if the loop never closed."""
        idx = np.flatnonzero(self.closed)
        return float(self.t_s[idx[0]]) if idx.size else None

    @property
    def ol_mask(self) -> np.ndarray:
        t = self.t_close_s
        return np.ones_like(self.closed) if t is None else self.t_s < t

    @property
    def cl_mask(self) -> np.ndarray:
        t = self.t_close_s
        if t is None:
            return np.zeros_like(self.closed)
        half_frame = 0.5 / self.rate_hz
        return self.closed & (self.t_s >= t + self.settle_s - half_frame)

    @property
    def loop_opened(self) -> bool:
        """The loop opened again after closing (a broken loop)."""
        t = self.t_close_s
        return t is not None and bool(np.any(~self.closed[self.t_s >= t]))

    def modal_sigma(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-mode temporal std over the OL and CL windows [V]."""
        return self.residual[self.ol_mask].std(axis=0), self.residual[self.cl_mask].std(axis=0)

    def profiles(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        out = {"ol": radial_profile(self.image_ol, self.radius_lod, PROFILE_STEP_LOD),
               "cl": radial_profile(self.image_cl, self.radius_lod, PROFILE_STEP_LOD)}
        if self.image_floor is not None:
            out["floor"] = radial_profile(self.image_floor, self.radius_lod, PROFILE_STEP_LOD)
        return out


def modal_psd(residual: np.ndarray, rate_hz: float, nperseg: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Temporal PSD of the residual wavefront: Welch PSD of each mode, summed over modes.

    The sum over modes integrates to the total residual variance (Parseval),
    so it is the PSD of the wavefront error, in V^2/Hz of bench time.
    """
    n = residual.shape[0]
    freq, psd = welch(residual, fs=rate_hz, nperseg=min(nperseg, n), axis=0, detrend="constant")
    return freq, psd.sum(axis=1)


def describe_config(cfg) -> str:
    """The configuration in one line (the paper's parameters)."""
    fs = cfg.wfs.field_stop_lod
    return (f"{cfg.wfs.sensor.value.upper()}, wind {cfg.turbulence.wind_ms:g} m/s, seeing "
            f"{cfg.turbulence.seeing_arcsec:g}\", Δmag {cfg.source.dmag:g}, {cfg.loop.n_modes} modes, gain "
            f"{cfg.loop.gain:g}, leak {cfg.loop.leak:g}, field stop {'none' if fs is None else f'{fs:g}'} λ/D, "
            f"reference {cfg.calibration.reference.value}, loop {cfg.loop.rate_hz:g} Hz, SLM "
            f"{cfg.slm.rate_hz:g} Hz, seed {cfg.seed}")


def summary_numbers(data: ReportData) -> dict:
    """The numbers of ``summary.md`` (WFE, reduction, per-mode gain, contrast at 5 and 10 lambda/D)."""
    wfe = data.wfe
    ol, cl = wfe[data.ol_mask], wfe[data.cl_mask]
    s_ol, s_cl = data.modal_sigma()
    out = {"wfe_ol": float(ol.mean()), "wfe_ol_std": float(ol.std()),
           "wfe_cl": float(cl.mean()) if cl.size else float("nan"),
           "wfe_cl_std": float(cl.std()) if cl.size else float("nan"),
           "n_ol": int(ol.size), "n_cl": int(cl.size), "loop_opened": data.loop_opened, "contrast": {}}
    out["wfe_reduction"] = out["wfe_ol"] / out["wfe_cl"] if cl.size else float("nan")
    gain = s_ol / s_cl if cl.size else np.full(s_ol.shape, np.nan)
    out.update(per_mode_gain_min=float(np.min(gain)), per_mode_gain_median=float(np.median(gain)),
               per_mode_gain_max=float(np.max(gain)))
    for r in SEPARATIONS_LOD:
        c_ol, c_ol_std = annulus_contrast(data.image_ol, data.radius_lod, r)
        c_cl, c_cl_std = annulus_contrast(data.image_cl, data.radius_lod, r)
        entry = {"ol": c_ol, "ol_std": c_ol_std, "cl": c_cl, "cl_std": c_cl_std, "gain": c_ol / c_cl}
        if data.image_floor is not None:
            entry["floor"], entry["floor_std"] = annulus_contrast(data.image_floor, data.radius_lod, r)
        out["contrast"][str(r)] = entry
    return out


def summary_markdown(data: ReportData, numbers: dict) -> str:
    n = numbers
    lines = ["# OL -> CL report", "", data.description, "",
             f"Bench time; loop {data.rate_hz:.0f} Hz; open loop {n['n_ol']} frames, closed loop {n['n_cl']} "
             f"frames (from {data.settle_s:g} s after closing).", "",
             "| quantity | open loop | closed loop | gain |", "|---|---|---|---|",
             f"| residual WFE [V] (mean ± temporal std) | {n['wfe_ol']:.2e} ± {n['wfe_ol_std']:.1e} | "
             f"{n['wfe_cl']:.2e} ± {n['wfe_cl_std']:.1e} | {n['wfe_reduction']:.2f} |",
             f"| per-mode gain σ_OL/σ_CL (min / median / max) | | | {n['per_mode_gain_min']:.1f} / "
             f"{n['per_mode_gain_median']:.1f} / {n['per_mode_gain_max']:.1f} |"]
    for r, c in n["contrast"].items():
        lines.append(f"| contrast at {r} λ/D (mean ± std over a 1 λ/D annulus) | {c['ol']:.2e} ± {c['ol_std']:.1e} "
                     f"| {c['cl']:.2e} ± {c['cl_std']:.1e} | {c['gain']:.2f} |")
    floors = [f"{r} λ/D: {c['floor']:.2e} ± {c['floor_std']:.1e}" for r, c in n["contrast"].items() if "floor" in c]
    if floors:
        lines += ["", "No-turbulence floor (SLM flat, loop closed): " + "; ".join(floors) + "."]
    lines += ["", f"Loop opened itself during the closed loop: {'yes' if n['loop_opened'] else 'no'}.", "",
              "Figures: " + ", ".join(f"[{f}]({f})" for f in FIGURES), ""]
    return "\n".join(lines)


def write_report(data: ReportData, out_dir: str | Path) -> list[Path]:
    """Write every figure and ``summary.md`` into ``out_dir``; return the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = dict(zip(("series", "sigma", "psd", "images", "profiles", "gain"), FIGURES))
    wfe = data.wfe
    shown = {m: data.residual[:, m - 1] for m in SHOWN_MODES if m <= data.residual.shape[1]}
    paths = [figures.plot_residual_timeseries(data.t_s, wfe, shown, data.t_close_s, out / names["series"])]
    s_ol, s_cl = data.modal_sigma()
    paths.append(figures.plot_modal_sigma(s_ol, s_cl, out / names["sigma"]))
    n_cl = int(data.cl_mask.sum())
    n_seg = int(min(256, data.ol_mask.sum(), n_cl if n_cl > 1 else 256))  # one frequency axis for OL and CL
    f, p_ol = modal_psd(data.residual[data.ol_mask], data.rate_hz, n_seg)
    _, p_cl = modal_psd(data.residual[data.cl_mask], data.rate_hz, n_seg) if n_cl > 1 else (f, p_ol * np.nan)
    paths.append(figures.plot_psd(f, p_ol, p_cl, out / names["psd"]))
    paths.append(figures.plot_images(data.image_ol, data.image_cl, data.radius_lod, out / names["images"]))
    prof = data.profiles()
    sep, ol = prof["ol"]
    cl = prof["cl"][1]
    max_lod = figures.image_half_width_lod(data.radius_lod)
    paths.append(figures.plot_contrast_profiles(sep, ol, cl, out / names["profiles"],
                                                floor=prof["floor"][1] if "floor" in prof else None,
                                                max_lod=max_lod))
    paths.append(figures.plot_contrast_gain(sep, ol / cl, out / names["gain"], max_lod=max_lod))
    summary = out / "summary.md"
    summary.write_text(summary_markdown(data, summary_numbers(data)))
    return [*paths, summary]
