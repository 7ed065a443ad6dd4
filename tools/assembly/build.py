"""The composition root: every device, calibration and pipeline is built here from a BenchConfig.

Both runtimes build their objects through these functions: the in-process
bench (``build_bench``) and each node of the distributed bench, which builds
only the device it runs (``tools.assembly.nodes``). Expensive generated data
(residual cubes, KL bases, calibrations) is cached on disk keyed by the
parameters that made it.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tools.assembly.blas import blas_threads

from calibration.fits import load_calibration
from calibration.kl import KLBasis, make_kl_basis
from calibration.reference import ReferenceKind, flat_intensity_reference, normalised
from calibration.two_step import Calibration, two_step_calibration
from devices.bench import OpticalBench, OpticalPath, WavefrontSensorCamera
from devices.dm import DeformableMirror
from devices.config import Sensor, make_dm, make_science, make_wfs, valid_actuators
from devices.first_stage import KL_FIELDS, FirstStage, FirstStageConfig, first_stage_kl
from devices.science import ScienceCamera
from devices.optics import circular_pupil
from devices.slm import SLMPlayer
from devices.zernike import power_law_tail, random_static_aberration, zernike
from rtc.config import LoopConfig
from rtc.controllers import resolve as resolve_controller
from rtc.node.calibration import BusCalibrationPlan
from rtc.pipeline import Pipeline
from rtc.reconstructors import ZwfsTerms

from tools.assembly.cache import cached_arrays
from tools.assembly.config import BenchConfig
from tools.assembly.truth import ModalTruth, projector

log = logging.getLogger(__name__)

CUBE_VERSION = 1
#: bump when the calibration's physics changes (2: ZWFS-flat reference = clear-pupil image)
CALIBRATION_VERSION = 2
Progress = Callable[[str, int, int], None]


def residual_cube(turb: FirstStageConfig, n_frames: int, seed: int, use_cache: bool = True,
                  progress: Progress | None = None) -> np.ndarray:
    """First-stage residual OPD cube (nm, float32, (n_frames, n, n)) at 2 kHz sky time."""

    def make() -> dict[str, np.ndarray]:
        stage = FirstStage(turb, np.random.default_rng([seed, 7]), first_stage_basis(turb, use_cache))
        out = np.zeros((n_frames, turb.n_pix, turb.n_pix), np.float32)
        for i, frame in enumerate(stage.iter_frames(n_frames)):
            out[i] = frame
            if progress is not None and (i % 50 == 0 or i == n_frames - 1):
                progress("first-stage residuals", i + 1, n_frames)
        return {"cube": out}

    params = {"turbulence": turb.model_dump(), "n_frames": n_frames, "seed": seed, "version": CUBE_VERSION}
    return cached_arrays("cube", params, make, use_cache)["cube"]


def first_stage_basis(turb: FirstStageConfig, use_cache: bool = True) -> KLBasis:
    """The first stage's KL basis, kept in the cache by the fields it depends on (one for every wind speed,
    Δmag, rate or seed of a geometry and seeing: most of a cube's set-up otherwise)."""

    def make() -> dict[str, np.ndarray]:
        kl = first_stage_kl(turb)
        return {"m2c": kl.m2c, "variance": kl.variance}

    params = {k: getattr(turb, k) for k in KL_FIELDS}
    arrays = cached_arrays("first-stage-kl", params, make, use_cache)
    return KLBasis(m2c=arrays["m2c"], variance=arrays["variance"])


def dm_kl_m2c(cfg: BenchConfig, use_cache: bool = True) -> np.ndarray:
    """M2C (492 x n_max) of the BMC-492's KL basis over its valid actuators."""
    n = cfg.wfs.n_pix_prop

    def make() -> dict[str, np.ndarray]:
        dm = make_dm(cfg.dm, n)
        pupil = circular_pupil(n) > 0
        valid = valid_actuators(dm, pupil) if cfg.dm.controlled == "energy" else np.ones(dm.n_act, bool)
        influence = dm.influence_matrix(pupil)[:, valid]
        turb = cfg.turbulence
        kl = make_kl_basis(influence, pupil, turb.diameter_m / n, turb.r0_m, turb.L0_m)
        m2c = np.zeros((dm.n_act, kl.n_modes))
        m2c[valid] = kl.m2c
        return {"m2c": m2c}

    params = {"dm": cfg.dm.model_dump(), "n_pix": n, "L0_m": cfg.turbulence.L0_m,
              "D": cfg.turbulence.diameter_m}
    return cached_arrays("kl", params, make, use_cache)["m2c"]


def modal_truth(cfg: BenchConfig, bench: OpticalBench, cal: Calibration, use_cache: bool = True) -> ModalTruth:
    """The true modal residual of ``bench`` (``tools/assembly/truth.py``), its projector cached per DM and
    KL basis (a pseudo-inverse over the pupil's pixels: a second or two to make)."""
    n_modes = cfg.loop.n_modes

    def make() -> dict[str, np.ndarray]:
        return {"project": projector(bench.dm, circular_pupil(bench.dm.n_pix) > 0, cal.m2c[:, :n_modes])}

    params = {"dm": cfg.dm.model_dump(), "n_pix": cfg.wfs.n_pix_prop, "L0_m": cfg.turbulence.L0_m,
              "D": cfg.turbulence.diameter_m, "n_modes": n_modes, "version": 1}
    return ModalTruth(bench, cal, n_modes, cached_arrays("truth", params, make, use_cache)["project"])


def optical_path(cfg: BenchConfig) -> OpticalPath:
    """The static optics: the common aberration, then the NCPA, drawn in that order from one seeded generator."""
    n = cfg.wfs.n_pix_prop
    srng = np.random.default_rng(cfg.static.seed)
    common = random_static_aberration(n, cfg.static.common_rms_nm, cfg.static.n_zernike, srng)
    ncpa = random_static_aberration(n, cfg.science.ncpa_rms_nm, cfg.science.ncpa_n_zernike, srng)
    sci = cfg.science
    if sci.ncpa_psd_slope is not None:  # its own generator: the low orders above stay the same draws
        tail = power_law_tail(n, sci.ncpa_rms_nm, sci.ncpa_n_zernike, sci.ncpa_psd_slope,
                              np.random.default_rng([cfg.static.seed, 3]))
        if sci.ncpa_tail_rms_nm is not None:  # the tail's own size, not the one its low orders imply
            inside = tail[zernike(1, n) != 0]
            tail = tail * (sci.ncpa_tail_rms_nm / np.sqrt(np.mean(inside**2)))
        ncpa = ncpa + tail
    return OpticalPath(cfg.source.wavelength_nm, common, ncpa)


def wfs_camera(cfg: BenchConfig) -> WavefrontSensorCamera:
    """The WFS camera (ZWFS or PWFS) with its photon budget at the loop rate."""
    return make_wfs(cfg.wfs, cfg.source, cfg.loop.rate_hz)


def deformable_mirror(cfg: BenchConfig) -> DeformableMirror:
    """The BMC-492 on the propagation grid."""
    return make_dm(cfg.dm, cfg.wfs.n_pix_prop)


def science_camera(cfg: BenchConfig) -> ScienceCamera:
    """The coronagraphic science camera on the propagation grid."""
    return make_science(cfg.science, cfg.wfs.n_pix_prop)


def wfs_noise(cfg: BenchConfig) -> np.random.Generator:
    """The WFS camera's noise generator: the same stream in both runtimes."""
    return np.random.default_rng([cfg.seed, 11])


def slm_player(cfg: BenchConfig, cube: np.ndarray) -> SLMPlayer:
    """The SLM replaying ``cube`` (nm) at its rate, with its liquid-crystal response."""
    return SLMPlayer(cube, cfg.slm.rate_hz, cfg.slm.response_time_ms * 1e-3, n_pix=cfg.wfs.n_pix_prop)


def build_bench(cfg: BenchConfig, cube: np.ndarray | None = None) -> OpticalBench:
    """The in-process optical bench replaying ``cube`` on the SLM (None: one flat screen)."""
    n = cfg.wfs.n_pix_prop
    if cube is None:
        cube = np.zeros((1, n, n), np.float32)
    if cube.shape[1] != cube.shape[2]:
        raise ValueError(f"residual cube frames are {cube.shape[1:]}, not square")
    return OpticalBench(slm=slm_player(cfg, cube), dm=deformable_mirror(cfg), wfs=wfs_camera(cfg),
                        science=science_camera(cfg), path=optical_path(cfg), rng=wfs_noise(cfg),
                        exposure_s=1.0 / cfg.loop.rate_hz)


def reference_signal(cfg: BenchConfig, wfs: WavefrontSensorCamera) -> np.ndarray:
    """The loop's reference signal for the configured reference kind."""
    valid = wfs.valid
    kind = cfg.calibration.reference
    if kind is ReferenceKind.zwfs_flat:
        if cfg.wfs.sensor is not Sensor.zwfs:
            raise ValueError("reference 'zwfs-flat' only applies to the ZWFS; use 'dm-flat' for the PWFS")
        return flat_intensity_reference(wfs.clear_pupil_image()[valid])
    n = cfg.wfs.n_pix_prop
    return normalised(wfs.expected(np.zeros((n, n)))[valid])


def bench_measure(bench: OpticalBench, rng: np.random.Generator, t_s: float = 0.0
                  ) -> Callable[[np.ndarray], np.ndarray]:
    """The calibration's device interface on the in-process bench: commands -> normalised signal.

    Calibration frames draw their noise from ``rng``, not from the bench's
    generator, so a run is the same whether its calibration came from the
    cache or was measured.
    """
    valid = bench.wfs.valid
    bias = bench.wfs.detector.bias_adu

    def measure(commands: np.ndarray) -> np.ndarray:
        clipped, _ = bench.dm.clip(commands)
        frame = bench.wfs_frame(t_s, clipped, rng=rng).astype(np.float64) - bias
        return normalised(frame[valid])

    return measure


def calibrate(cfg: BenchConfig, bench: OpticalBench | None = None, progress: Progress | None = None,
              use_cache: bool = True) -> Calibration:
    """Two-step calibration with the SLM flat (cached per bench configuration).

    ``bench`` is the in-process bench to measure it on; without one, a bench is built only if the
    cache has no entry (a cached calibration needs the WFS camera alone: its valid pixels and the
    reference).
    """
    c = cfg.calibration
    m2c = dm_kl_m2c(cfg, use_cache)
    wfs = bench.wfs if bench is not None else wfs_camera(cfg)
    with blas_threads(1):  # what the cached entry is made from: the same whatever the caller's threads
        reference = reference_signal(cfg, wfs)

    def make() -> dict[str, np.ndarray]:
        on = bench if bench is not None else build_bench(cfg)
        on.slm.flat = True
        try:
            cal = two_step_calibration(
                bench_measure(on, np.random.default_rng([cfg.seed, 13])), on.wfs.valid, on.dm.flat, m2c, reference,
                amplitude=c.amplitude, n_modes=min(cfg.loop.n_modes, m2c.shape[1]), two_step=c.two_step,
                null_gain=c.null_gain, null_iterations=c.null_iterations, rcond=c.rcond, progress=progress)
        finally:
            on.slm.flat = False
        return {"zonal_im": cal.zonal_im, "modal_im": cal.modal_im, "flat": cal.flat}

    params = {k: getattr(cfg, k).model_dump() for k in ("source", "wfs", "dm", "static", "calibration")}
    params.update(n_modes=cfg.loop.n_modes, rate=cfg.loop.rate_hz, seed=cfg.seed,
                  L0=cfg.turbulence.L0_m, version=CALIBRATION_VERSION)
    arrays = cached_arrays("calibration", params, make, use_cache)
    meta = {"sensor": cfg.wfs.sensor.value, "reference": c.reference.value, "amplitude": c.amplitude,
            "two_step": c.two_step, "n_modes_null": cfg.loop.n_modes, "seed": cfg.seed,
            "field_stop_lod": cfg.wfs.field_stop_lod if cfg.wfs.field_stop_lod is not None else "none",
            "dmag": cfg.source.dmag}
    return Calibration(valid=wfs.valid, reference=reference, m2c=m2c, meta=meta, **arrays)


def calibration_for(cfg: BenchConfig, path: Path | None) -> tuple[Calibration, str]:
    """The calibration a node runs with, and where it came from: the FITS file given, else the cache.

    A cache miss measures it on the in-process bench (with the SLM flat), as ``ghost up`` does first.
    """
    if path is not None:
        return load_calibration(path), str(path)
    return calibrate(cfg), "cache"


def zwfs_terms(cfg: BenchConfig) -> ZwfsTerms | None:
    """The ZWFS model's terms of Eq. 1 that a non-linear ``loop.reconstructor`` reads (None for the PWFS)."""
    if cfg.wfs.sensor is not Sensor.zwfs:
        return None
    return ZwfsTerms(**wfs_camera(cfg).reconstruction_terms())


def make_pipeline(cfg: BenchConfig, cal: Calibration, bias_adu: float | None = None) -> Pipeline:
    """The RTC pipeline (``loop.controller``'s class) for a calibration and the loop configuration."""
    return pipeline_for(cal, cfg.loop, cfg.wfs.detector.bias_adu if bias_adu is None else bias_adu,
                        cfg.calibration.rcond, zwfs_terms(cfg))


def pipeline_for(cal: Calibration, loop: LoopConfig, bias_adu: float, rcond: float,
                 terms: ZwfsTerms | None = None) -> Pipeline:
    """The pipeline of ``loop.controller`` for ``cal`` with the loop settings ``loop`` (and the sensor's terms)."""
    if loop.n_modes > cal.n_max_modes:
        raise ValueError(f"loop.n_modes={loop.n_modes} exceeds the {cal.n_max_modes} KL modes of the DM")
    controller = resolve_controller(loop.controller)
    return controller(cal.valid, cal.reference, cal.modal_im, cal.m2c, cal.flat, loop, bias_adu, rcond,
                      zwfs_terms=terms)


def bus_calibration_plan(cfg: BenchConfig) -> BusCalibrationPlan:
    """What a calibration over the bus needs: the model's valid pixels and reference, the DM's bias, the KL M2C."""
    wfs = wfs_camera(cfg)
    m2c = dm_kl_m2c(cfg)
    c = cfg.calibration
    return BusCalibrationPlan(valid=wfs.valid, bias=deformable_mirror(cfg).flat, m2c=m2c,
                              reference=reference_signal(cfg, wfs), amplitude=c.amplitude, n_modes=min(cfg.loop.n_modes, m2c.shape[1]),
                              null_gain=c.null_gain, null_iterations=c.null_iterations, rcond=c.rcond)
