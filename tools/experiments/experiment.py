"""The paper's experiment: open loop, then closed loop, on one bench configuration.

Protocol (paper Sect. 2.3): calibrate with the SLM flat, start the SLM, take
``seconds`` of open loop with the DM at its calibrated flat, close the loop,
let it settle for ``settle_s``, take ``seconds`` of closed loop. The science
camera integrates over each phase. Residuals are the paper's telemetry (WFS
residual x command matrix, normalised DM command units); bench time is used
throughout (one SLM frame = one 2 kHz sky frame, replayed at 350 Hz).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from devices.science import annulus_contrast, radial_profile

from tools.assembly.build import build_bench, calibrate, dm_kl_m2c, make_pipeline, modal_truth, residual_cube
from tools.assembly.config import BenchConfig
from tools.assembly.lockstep import LockstepLoop
from tools.assembly.truth import truth_summary

Progress = Callable[[str, int, int], None]
# 3 lambda/D: where the paper quotes its seeing gains (2 at 0.5", 3.3 at 1.0"); 5 and 10 lambda/D: the
# campaign tables (both inside the 12 lambda/D control radius of the 24-actuator DM)
SEPARATIONS_LOD = (3, 5, 10)


@dataclass
class ExperimentResult:
    """Numbers and data products of one OL -> CL experiment."""

    config: BenchConfig
    wfe_ol: float
    wfe_cl: float
    wfe_ol_std: float
    wfe_cl_std: float
    sigma_ol: np.ndarray  # per-mode temporal std, OL
    sigma_cl: np.ndarray
    contrast: dict  # {"3": {"ol", "cl", "gain", "ol_std", "cl_std"}, "5": ..., "10": ...}
    loop_broken: bool
    events: list
    seconds: float
    image_ol: np.ndarray
    image_cl: np.ndarray
    radius_lod: np.ndarray
    telemetry: dict = field(repr=False, default_factory=dict)
    image_floor: np.ndarray | None = None
    law_state: dict | None = None  # the law's describe() at the end of the closed loop, if it has one
    truth: dict | None = None  # the true modal residual against the sensed one (true_residual_summary)

    @property
    def wfe_reduction(self) -> float:
        return self.wfe_ol / self.wfe_cl if self.wfe_cl > 0 else float("inf")

    @property
    def per_mode_gain(self) -> np.ndarray:
        return self.sigma_ol / self.sigma_cl

    @property
    def diverged_unseen(self) -> bool | None:
        """The loop did not open, but its true residual over the closed loop's last fifth is above the open
        loop's: it diverged where the sensor does not see it (a false null beyond the ZWFS's capture range, or
        noise driving the modes). None without the true residual."""
        if self.truth is None or self.truth.get("wfe_cl_end") is None or self.truth.get("wfe_ol") is None:
            return None
        return not self.loop_broken and self.truth["wfe_cl_end"] > self.truth["wfe_ol"]

    @property
    def held(self) -> bool:
        """The loop stayed closed and did not diverge unseen."""
        return not self.loop_broken and not self.diverged_unseen

    def summary(self) -> dict:
        """The JSON keys of ``ghost experiment median``."""
        g = self.per_mode_gain
        return {
            "wfe_ol": self.wfe_ol,
            "wfe_cl": self.wfe_cl,
            "wfe_reduction": self.wfe_reduction,
            "per_mode_gain_min": float(np.min(g)),
            "per_mode_gain_max": float(np.max(g)),
            "contrast": {k: {"ol": v["ol"], "cl": v["cl"], "gain": v["gain"]} for k, v in self.contrast.items()},
            "loop_broken": self.loop_broken,
            "diverged_unseen": self.diverged_unseen,
            "true": self.truth,
            "seconds": self.seconds,
        }

    def profiles(self, step_lod: float = 0.5) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        out = {"ol": radial_profile(self.image_ol, self.radius_lod, step_lod),
               "cl": radial_profile(self.image_cl, self.radius_lod, step_lod)}
        if self.image_floor is not None:
            out["floor"] = radial_profile(self.image_floor, self.radius_lod, step_lod)
        return out


def contrast_table(image_ol: np.ndarray, image_cl: np.ndarray, radius_lod: np.ndarray) -> dict:
    out = {}
    for r in SEPARATIONS_LOD:
        ol, ol_std = annulus_contrast(image_ol, radius_lod, r)
        cl, cl_std = annulus_contrast(image_cl, radius_lod, r)
        out[str(r)] = {"ol": ol, "cl": cl, "gain": ol / cl, "ol_std": ol_std, "cl_std": cl_std}
    return out


def experiment_frames(cfg: BenchConfig, n_ol: int, n_settle: int) -> int:
    """SLM frames of the residual cube of an experiment of ``n_ol`` OL/CL and ``n_settle`` settling frames."""
    total_s = (2 * n_ol + n_settle) / cfg.loop.rate_hz
    return int(np.ceil(total_s * cfg.slm.rate_hz)) + 2


def contrast_floor(loop: LockstepLoop, n_settle: int) -> np.ndarray:
    """The closed loop's science image on a flat SLM, from the flat DM: the contrast floor.

    The loop restarts from the calibrated flat (the pipeline's ``open(reset=True)``), not from the state the
    turbulence left: a loop that ended beyond the sensor's capture range (a false null) would
    otherwise carry that offset into the floor. ``n_settle`` frames settle, then at least 20 are
    integrated.
    """
    bench, pipe = loop.bench, loop.pipeline
    bench.slm.flat = True
    try:
        pipe.open(reset=True)
        pipe.close()
        loop.run(n_settle)
        loop.run(max(n_settle, 20), science=True)
        return bench.science.read_out()
    finally:
        bench.slm.flat = False


def run_experiment(cfg: BenchConfig, seconds: float = 10.0, settle_s: float = 0.3, floor: bool = False,
                   progress: Progress | None = None, use_cache: bool = True, truth_every: int = 25) -> ExperimentResult:
    """Run one open-loop then closed-loop experiment (see module docstring).

    Parameters
    ----------
    cfg : BenchConfig
    seconds : float
        Bench seconds of each of the open- and closed-loop phases.
    settle_s : float
        Bench seconds after closing the loop that are not analysed.
    floor : bool
        Also take a closed-loop science image with the SLM flat (contrast floor).
    truth_every : int
        Record the true modal residual (``tools/assembly/truth.py``) every this many steps, 0 for never.
    """
    if seconds <= 0 or settle_s < 0:
        raise ValueError(f"seconds must be > 0 and settle_s >= 0 (got seconds={seconds}, settle_s={settle_s})")
    t0 = time.perf_counter()
    n_max = dm_kl_m2c(cfg, use_cache).shape[1]
    if cfg.loop.n_modes > n_max:
        raise ValueError(f"n_modes={cfg.loop.n_modes} exceeds the {n_max} KL modes of the DM")
    rate = cfg.loop.rate_hz
    n_ol = int(round(seconds * rate))
    n_settle = int(round(settle_s * rate))
    cube = residual_cube(cfg.turbulence, experiment_frames(cfg, n_ol, n_settle), cfg.seed, use_cache, progress)
    bench = build_bench(cfg, cube)
    cal = calibrate(cfg, bench, progress, use_cache)
    pipe = make_pipeline(cfg, cal, bench.wfs.detector.bias_adu)
    truth = modal_truth(cfg, bench, cal, use_cache) if truth_every > 0 else None
    loop = LockstepLoop(bench, pipe, rate, truth, max(truth_every, 1))

    def stage(name: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda k, n: progress(name, k, n))

    tel_ol = loop.run(n_ol, science=True, progress=stage("open loop"))
    image_ol = bench.science.read_out()
    pipe.close(open_loop_level=float(np.median(tel_ol.wfe)))
    tel_settle = loop.run(n_settle, progress=stage("closing"))
    tel_cl = loop.run(n_ol, science=True, progress=stage("closed loop"))
    image_cl = bench.science.read_out()
    describe = getattr(pipe, "describe", None)
    law_state = describe() if callable(describe) else None
    events = tel_settle.events + tel_cl.events
    broken = any("loop opened" in e for _, e in events)
    loop.truth = None  # the floor's closed loop is no experiment phase
    image_floor = contrast_floor(loop, n_settle) if floor else None
    ol = tel_ol.arrays()
    cl = tel_cl.arrays()
    return ExperimentResult(
        config=cfg,
        wfe_ol=float(np.mean(ol["wfe"])),
        wfe_cl=float(np.mean(cl["wfe"])),
        wfe_ol_std=float(np.std(ol["wfe"])),
        wfe_cl_std=float(np.std(cl["wfe"])),
        sigma_ol=ol["residual"].std(axis=0),
        sigma_cl=cl["residual"].std(axis=0),
        contrast=contrast_table(image_ol, image_cl, bench.science.radius_lod),
        loop_broken=broken,
        events=[(float(t), e) for t, e in events],
        seconds=time.perf_counter() - t0,
        image_ol=image_ol,
        image_cl=image_cl,
        radius_lod=bench.science.radius_lod,
        telemetry={"ol": ol, "settle": tel_settle.arrays(), "cl": cl},
        image_floor=image_floor,
        law_state=law_state,
        truth=true_residual_summary(ol, cl) if truth is not None else None,
    )


def true_residual_summary(ol: dict[str, np.ndarray], cl: dict[str, np.ndarray]) -> dict[str, float | None]:
    """The true residual's RMS, the sensor's slope on it and the OPD error inside the Lyot stop and on the edge
    (``tools.assembly.truth.truth_summary``) in open loop, in closed loop, and over the closed loop's last fifth
    (where a loop on a false null shows)."""
    out: dict[str, float | None] = {}
    for name, tel, start in (("ol", ol, 0.0), ("cl", cl, 0.0), ("cl_end", cl, 0.8)):
        true, index = tel["true_residual"], tel["true_index"]
        keep = index >= int(start * len(tel["wfe"]))
        if len(index) and not keep.any():  # a phase too short for a sample in its last fifth: its last one
            keep[-1] = True
        s = truth_summary(true[keep], tel["residual"][index[keep]], tel["true_opd_rms"][keep])
        for key, value in s.items():
            out[f"{key}_{name}"] = value
    out["wfe_reduction"] = out["wfe_ol"] / out["wfe_cl"] if out["wfe_cl"] > 0 else float("nan")
    return {k: (None if v != v else v) for k, v in out.items()}  # NaN (no sample) as None: JSON has no NaN
