"""Typed configuration of the bench devices; defaults are the paper's nominal bench.

Photon budget at dmag = 0: ``flux_photons_per_s`` = 1.0e9 photons/s reach
the WFS, i.e. 2.86e6 photons per 350 Hz frame, about 2800 photo-electrons
per valid pixel of the 36-pixel pupil: a camera running at ~30 % of a 10 ke-
full well at the SLED's reference current, the "high flux regime" of the
paper (Sect. 4.3). dmag scales it by 10^(-0.4 dmag); a faster loop gets
proportionally fewer photons per frame.
"""
from __future__ import annotations

from enum import Enum
from math import pi
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from devices.detector import Detector, photons_per_frame
from devices.dm import DeformableMirror, bmc492
from devices.pwfs import PwfsOptics, PyramidWFS
from devices.science import CoronagraphOptics, ScienceCamera
from devices.zwfs import ZernikeWFS, ZwfsOptics


class Sensor(str, Enum):
    zwfs = "zwfs"
    pwfs = "pwfs"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SourceConfig(_Frozen):
    """The SLED source."""

    wavelength_nm: float = Field(770.0, gt=0)
    dmag: float = Field(0.0, ge=-5.0, le=15.0, description="flux relative to the reference, magnitudes")
    flux_photons_per_s: float = Field(1.0e9, gt=0, description="photons/s on the WFS at dmag 0")


class DetectorConfig(_Frozen):
    """WFS camera (Sony IMX CMOS): 2 e- read noise, 12-bit ADC, 10 ke- full well."""

    read_noise_e: float = Field(2.0, ge=0)
    gain_e_per_adu: float = Field(2.5, gt=0)
    bits: int = Field(12, ge=8, le=16)
    bias_adu: float = Field(100.0, ge=0)
    photon_noise: bool = True
    diffusion_px: float = Field(0.0, ge=0, le=2, description="charge diffusion, Gaussian RMS width [pixels]")

    def build(self) -> Detector:
        return Detector(self.read_noise_e, self.gain_e_per_adu, self.bits, self.bias_adu, self.photon_noise,
                        self.diffusion_px)


class WfsConfig(_Frozen):
    """Wavefront-sensing arm (ZWFS by default, modulated PWFS as the alternative)."""

    sensor: Sensor = Sensor.zwfs
    field_stop_lod: float | None = Field(35.0, gt=2.0, le=70.0, description="field stop diameter, lambda/D")
    dot_diameter_lod: float = Field(1.05, gt=0)
    phase_shift_rad: float = Field(pi / 2, gt=0, lt=2 * pi)
    n_pix_prop: int = Field(108, ge=36, description="propagation grid, pixels across the pupil; the field's "
                            "second harmonic of the cube's 36 c/p wraps to n - 72 c/p, outside a 35-63 lambda/D stop "
                            "from 104 on (docs/model.md)")
    n_pix_cam: int = Field(36, ge=8)
    modulation_lod: float = Field(3.0, ge=0)
    n_modulation: int = Field(16, ge=1)
    detector: DetectorConfig = DetectorConfig()


class DmConfig(_Frozen):
    """BMC-492 deformable mirror."""

    coupling: float = Field(0.15, gt=0, lt=1)
    stroke_nm: float = Field(1500.0, gt=0)
    edge_actuators: bool = Field(False, description="outer actuator centres on the pupil edge (pitch D/23) "
                                 "instead of half a pitch inside it (D/24)")
    scale: float = Field(1.0, gt=0.5, lt=2.0, description="actuator grid magnification on the pupil")
    rotation_deg: float = Field(0.0, ge=-45, le=45, description="actuator grid rotation on the pupil")
    controlled: Literal["energy", "all"] = Field(
        "energy", description="actuators the KL basis spans: 'energy', those with at least half their influence "
        "energy in the pupil (448); 'all', the 492 the bench's Hadamard calibration pokes, as OOPAO's GHOST model "
        "(its DM on all 492 coordinates)")

    @property
    def pitch(self) -> float:
        """Actuator pitch in units of D."""
        return self.scale / (23.0 if self.edge_actuators else 24.0)


class ScienceConfig(_Frozen):
    """Science arm: classical Lyot coronagraph and camera."""

    fpm_diameter_lod: float = Field(4.0, gt=0)
    lyot_stop_fraction: float = Field(0.84, gt=0, le=1)
    px_per_lod: float = Field(3.22, gt=0)
    n_pix_image: int = Field(129, ge=16)
    ncpa_rms_nm: float = Field(20.0, ge=0, description="NCPA RMS on the first ncpa_n_zernike Zernikes after "
                               "piston (the paper's Fast & Furious estimate)")
    ncpa_n_zernike: int = Field(36, ge=1)
    ncpa_psd_slope: float | None = Field(3.0, gt=0, le=5, description="NCPA above those Zernikes: a "
                                         "power-law PSD f^-slope continuing them (polished optics: 2-3; None: none)")
    ncpa_tail_rms_nm: float | None = Field(None, ge=0, description="RMS over the pupil of that power-law part; "
                                           "None: the size that continues the Zernikes' spectrum (their RMS sets it)")


class StaticConfig(_Frozen):
    """Static aberration common to both arms (SLM flatness, relay optics), seeded.

    25 nm RMS on the first 36 Zernikes after piston: a flattened LCoS and a
    few relay optics; it is what the first calibration step compensates.
    """

    common_rms_nm: float = Field(25.0, ge=0)
    n_zernike: int = Field(36, ge=1)
    seed: int = 2024


def make_wfs_optics(wfs: WfsConfig) -> ZwfsOptics | PwfsOptics:
    """The configured sensor's geometry (plain data: its frame shape without building the camera)."""
    if wfs.sensor is Sensor.zwfs:
        return ZwfsOptics(wfs.dot_diameter_lod, wfs.phase_shift_rad, wfs.field_stop_lod,
                          wfs.n_pix_prop, wfs.n_pix_cam)
    return PwfsOptics(wfs.modulation_lod, wfs.n_modulation, wfs.n_pix_cam, field_stop_lod=wfs.field_stop_lod)


def make_wfs(wfs: WfsConfig, source: SourceConfig, rate_hz: float) -> ZernikeWFS | PyramidWFS:
    """The configured WFS camera with its photon budget for a loop at ``rate_hz``."""
    n_ph = photons_per_frame(source.flux_photons_per_s, source.dmag, rate_hz)
    det = wfs.detector.build()
    optics = make_wfs_optics(wfs)
    if isinstance(optics, ZwfsOptics):
        return ZernikeWFS(optics, det, n_ph)
    return PyramidWFS(optics, det, n_ph, n_pix_prop=wfs.n_pix_prop)


def make_dm(dm: DmConfig, n_pix: int) -> DeformableMirror:
    return bmc492(n_pix, dm.coupling, dm.stroke_nm, pitch=dm.pitch, rotation_deg=dm.rotation_deg)


def make_science(sci: ScienceConfig, n_pix: int) -> ScienceCamera:
    optics = CoronagraphOptics(sci.fpm_diameter_lod, sci.lyot_stop_fraction, sci.px_per_lod, sci.n_pix_image)
    return ScienceCamera(optics, n_pix)


def valid_actuators(dm: DeformableMirror, pupil: np.ndarray, min_fraction: float = 0.5) -> np.ndarray:
    """Actuators with at least ``min_fraction`` of their influence energy inside the pupil.

    The full energy of an influence function is the largest over the grid
    (an actuator whose IF lies wholly on the grid): all IFs are translates.
    """
    full = dm.influence_matrix()
    inside = full[np.asarray(pupil, bool).ravel()]
    return (inside**2).sum(axis=0) / np.max((full**2).sum(axis=0)) >= min_fraction
