"""Simulated first-stage XAO loop: the source of the residual screens the SLM replays.

The paper's residuals came from an OOPAO end-to-end simulation of a
VLT/SPHERE-like XAO system (Sect. 2.3): 8 m pupil, a pyramid WFS on a
6-mag NGS, a 40x40 DM controlling 800 KL modes, turbulence updated at 2 kHz,
the loop at 1 kHz on the average of two WFS frames, a two-frame delay. This
module reproduces that loop with an idealised sensor:

- turbulence: frozen-flow von Karman layers (``devices.phase_screen``),
  sampled every 1/2000 s of sky time;
- sensor: an "ideal modal" PWFS by default. The residual OPD, averaged over
  the two 2 kHz frames of a 1 kHz WFS frame, is projected on the 800 KL
  modes of the DM (least-squares projection = pseudo-inverse of the KL modes
  on the pupil), and white Gaussian modal noise from the NGS photon budget
  is added. With ``wfs_subapertures = N`` the sensor sees the residual
  averaged over N x N sub-apertures and fits the modes to those averages,
  which aliases the uncorrectable high orders into the controlled modes as a
  real WFS does;
- controller: modal leaky integrator c_j = leak c_(j-1) + gain m_j; the
  command computed from WFS frame j is applied during loop frame j + delay
  and held over its two turbulence frames;
- output: residual = turbulence - DM, piston removed, zero outside the pupil.

Simplified with respect to OOPAO: there is no optical PWFS model (no
modulation, no detector, no optical gains or their variation), so no
non-linearity and no pyramid-specific noise propagation or filtering across
modes; noise is modelled modally with one coefficient for all modes. The DM
is a Gaussian influence-function model and its OPD is used directly (no
factor 2 for reflection: the command unit is nm of OPD). By default the
residual therefore has the fitting and servo-lag errors of the real loop, a
small noise term, and none of the aliasing error: it is a lower bound of
what OOPAO gives. With 40 x 40 sub-apertures (0.7", 10 m/s) the in-band
part of the residual (800 KL modes) grows from 20 to 36 nm and the total
from 80 to 85 nm RMS; the second-stage loop then diverges in the median
case (README, "Why some loops open"), so the default stays the ideal sensor.

The DM's geometry is OOPAO's (``dm_geometry = "fried"``, the default): a
40-sub-aperture system's 41 x 41 grid at pitch D/40, its outer actuators on
the pupil's edge and kept out to D/2 + 0.7533 pitch, as OOPAO's
DeformableMirror does. A grid whose outer actuators sit half a pitch inside
the edge (``"inside"``, the default until 2026-12-24) leaves the rim's
turbulence largely uncorrected: 150-250 nm RMS in the outer 0.03 D against
52 nm inside, which the ZWFS reads as DM modes on the pupil's edge
(docs/model.md, "The first stage's DM geometry").

Orders of magnitude (default config, 72 pixels across 8 m, seed 0): 1353
valid actuators; at 0.7" and 10 m/s the residual is ~54 nm RMS, of which
~50 nm lies outside the 800 KL modes (fitting) and ~22 nm inside them
(servo lag, noise); the in-band part reaches ~75 nm at 34 m/s. Turbulence
beyond the grid's Nyquist frequency (36 cycles/pupil, 0.11 m pixels) is
absent: ~31 nm RMS at 0.7" (the von Karman integral outside the grid's
+-36 c/p square), which a continuous pupil would add in quadrature to the
fitting error (docs/model.md, "The first stage's sampling"). The figures
above on the sub-aperture sensor were measured with the "inside" geometry.
"""
from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from calibration.kl import KLBasis, make_kl_basis
from devices.config import valid_actuators
from devices.dm import DeformableMirror, square_layout
from devices.optics import circular_pupil
from devices.phase_screen import Atmosphere, fried_parameter_m, make_frozen_flow_layer

logger = logging.getLogger(__name__)


def subaperture_averages(pupil: np.ndarray, n_sub: int, min_fraction: float = 0.5) -> np.ndarray:
    """Operator (n_valid_subapertures, n_pupil_px): mean of the pupil pixels over each sub-aperture.

    The pupil square is cut into ``n_sub`` x ``n_sub`` cells; a pixel contributes to each cell in
    proportion to its area inside it (cells need not hold a whole number of pixels). Cells with at
    least ``min_fraction`` of their area in the pupil are valid (the usual WFS rule).
    """
    n = pupil.shape[0]
    edges = np.linspace(0.0, n, n_sub + 1)
    lo, hi = np.arange(n), np.arange(n) + 1.0
    # overlap (in pixels) of pixel j with cell i along one axis
    overlap = np.clip(np.minimum(hi[None, :], edges[1:, None]) - np.maximum(lo[None, :], edges[:-1, None]), 0, None)
    weights = np.einsum("ai,bj->abij", overlap, overlap).reshape(n_sub * n_sub, n * n)
    inside = pupil.ravel().astype(bool)
    cell_area = (n / n_sub) ** 2
    w = weights[:, inside]
    valid = w.sum(axis=1) >= min_fraction * cell_area
    w = w[valid]
    return w / w.sum(axis=1, keepdims=True)


class FirstStageConfig(BaseModel):
    """Configuration of the simulated first-stage XAO loop (defaults: paper's median case)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    diameter_m: float = Field(8.0, gt=0, description="Telescope pupil diameter (m), VLT UT.")
    n_pix: int = Field(72, ge=8, description="Pupil sampling of the simulated OPD (pixels across D).")
    obstruction: float = Field(0.0, ge=0, lt=1, description="Central obstruction (fraction of D).")
    seeing_arcsec: float = Field(0.7, gt=0, description="Seeing FWHM at 500 nm (arcsec).")
    wind_ms: float = Field(10.0, ge=0, description="Wind speed of the single frozen-flow layer (m/s).")
    wind_dir_deg: float = Field(0.0, description="Direction the turbulence moves to (deg, 0 = +x).")
    L0_m: float = Field(25.0, gt=0, description="Von Karman outer scale (m).")
    screen_length_m: float = Field(
        400.0, gt=0, description="Length of the periodic turbulence strip along the wind (m)."
    )
    n_act: int = Field(40, ge=4, description="DM pitches across the pupil: D / pitch (square grid).")
    coupling: float = Field(
        0.35, gt=0, lt=1, description="DM mechanical coupling: IF value at the neighbour (OOPAO default)."
    )
    min_energy_fraction: float = Field(
        0.5, gt=0, le=1, description="Valid actuators keep at least this IF energy fraction in the pupil "
        "(dm_geometry 'inside').",
    )
    dm_geometry: Literal["inside", "fried"] = Field(
        "fried", description="'inside': n_act actuators across, the outer ones half a pitch inside the "
        "pupil's edge, valid by min_energy_fraction; 'fried': n_act + 1 across at pitch D / n_act, the outer "
        "ones on the edge, valid out to D/2 + 0.7533 pitch (OOPAO's DeformableMirror(nSubap=n_act) default).",
    )
    n_modes: int = Field(800, ge=1, description="Controlled KL modes.")
    turbulence_rate_hz: float = Field(2000.0, gt=0, description="Turbulence (and output) frame rate (Hz).")
    loop_rate_hz: float = Field(
        1000.0, gt=0, description="WFS/loop frame rate (Hz); a WFS frame averages the turbulence frames."
    )
    delay_frames: int = Field(2, ge=1, description="Loop frames between a WFS frame and its command.")
    gain: float = Field(0.5, gt=0, lt=2, description="Integrator gain.")
    leak: float = Field(1.0, gt=0, le=1, description="Integrator leak (1 = pure integrator).")
    warmup_s: float = Field(0.1, ge=0, description="Sky time run before the first returned frame (s).")
    ngs_mag: float = Field(6.0, description="NGS magnitude in the WFS band.")
    wfs_wavelength_m: float = Field(640e-9, gt=0, description="WFS central wavelength (m), R band.")
    zero_point_ph_s_m2: float = Field(
        1.09e10,
        gt=0,
        description=(
            "Photon flux of a mag-0 star in the WFS band (photons/s/m^2): R band "
            "(640 nm, 150 nm wide), Bessell; OOPAO's R entry 4.01e12/368."
        ),
    )
    throughput: float = Field(
        0.5, gt=0, le=1, description="Telescope + WFS transmission times detector QE to the WFS."
    )
    wfs_subapertures: int | None = Field(
        None,
        ge=4,
        description=(
            "None: an ideal modal sensor (no aliasing). N: the sensor sees the residual averaged over "
            "N x N sub-apertures (40 for the paper's system), so the uncorrectable high orders alias "
            "into the controlled modes as with a real WFS."
        ),
    )
    noise_coefficient: float = Field(
        2.0,
        gt=0,
        description=(
            "PWFS noise propagation xi: sigma_i^2 = xi / N_ph rad^2 (WFS wavelength) per unit-RMS mode."
        ),
    )

    @model_validator(mode="after")
    def _rates_commensurate(self) -> FirstStageConfig:
        ratio = self.turbulence_rate_hz / self.loop_rate_hz
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"turbulence_rate_hz / loop_rate_hz must be a positive integer, got {ratio}"
            )
        return self

    @property
    def r0_m(self) -> float:
        """Fried parameter at 500 nm (m)."""
        return fried_parameter_m(self.seeing_arcsec)

    @property
    def pixel_scale_m(self) -> float:
        return self.diameter_m / self.n_pix

    @property
    def frames_per_loop(self) -> int:
        """Turbulence frames averaged in one WFS frame."""
        return int(round(self.turbulence_rate_hz / self.loop_rate_hz))

    @property
    def photons_per_wfs_frame(self) -> float:
        """NGS photons detected by the WFS in one loop frame."""
        area_m2 = np.pi * (self.diameter_m / 2) ** 2 * (1 - self.obstruction**2)
        flux = self.zero_point_ph_s_m2 * 10 ** (-0.4 * self.ngs_mag)
        return flux * self.throughput * area_m2 / self.loop_rate_hz

    @property
    def modal_noise_nm(self) -> float:
        """RMS measurement noise per KL mode (nm OPD) in one WFS frame.

        sigma^2 = xi / N_ph rad^2 at the WFS wavelength for a unit-RMS mode,
        the photon-noise law of a sensor with sensitivity 1/sqrt(xi) relative
        to the ideal (Guyon 2005, ApJ 629, 592: sigma = beta / sqrt(N_ph), here
        xi = beta^2). A modulated PWFS behaves like a Shack-Hartmann at low
        spatial frequencies and approaches the ideal sensor beyond the
        modulation radius; xi ~ 2 is a mode-averaged value. At 6 mag,
        N_ph ~ 1e6 per frame and the noise is ~0.15 nm per mode: negligible
        against fitting and servo lag, so the exact xi hardly matters.
        """
        sigma_rad = np.sqrt(self.noise_coefficient / self.photons_per_wfs_frame)
        return float(sigma_rad * self.wfs_wavelength_m * 1e9 / (2 * np.pi))


# the fields of FirstStageConfig its KL basis depends on (first_stage_kl)
KL_FIELDS = ("diameter_m", "n_pix", "obstruction", "seeing_arcsec", "L0_m", "n_act", "coupling",
             "min_energy_fraction", "dm_geometry", "n_modes")
# OOPAO's DeformableMirror keeps the actuators of its (nSubap + 1)^2 grid whose centre is within
# D/2 + 0.7533 pitch of the pupil's centre (OOPAO/DeformableMirror.py, validActOuter)
OOPAO_VALID_RADIUS_PITCH = 0.7533


def first_stage_dm(config: FirstStageConfig) -> tuple[np.ndarray, DeformableMirror]:
    """The pupil (bool) and the first stage's DM: the valid actuators of its square grid."""
    pupil = circular_pupil(config.n_pix, config.obstruction).astype(bool)
    if config.dm_geometry == "fried":
        pitch = 1.0 / config.n_act
        full = DeformableMirror(square_layout(config.n_act + 1), config.n_pix, coupling=config.coupling,
                                stroke_nm=1.0, bias=0.0, pitch=pitch)
        r = np.hypot(full.actuator_xy[:, 0], full.actuator_xy[:, 1])
        valid = (r <= 0.5 + OOPAO_VALID_RADIUS_PITCH * pitch) & (r > config.obstruction / 2 - 0.5 * pitch)
    else:
        pitch = None
        full = DeformableMirror(square_layout(config.n_act), config.n_pix, coupling=config.coupling, stroke_nm=1.0,
                                bias=0.0)
        valid = valid_actuators(full, pupil, config.min_energy_fraction)
    layout = full.to_grid(valid, fill=False)
    return pupil, DeformableMirror(layout, config.n_pix, coupling=config.coupling, stroke_nm=1.0, bias=0.0,
                                   pitch=pitch)


def first_stage_kl(config: FirstStageConfig, pupil: np.ndarray | None = None,
                   influence: np.ndarray | None = None) -> KLBasis:
    """The first stage's controlled KL basis, a function of :data:`KL_FIELDS` alone (a composition root can
    keep it for every wind speed); ``pupil`` and ``influence`` (pupil pixels x actuators), if the caller
    has them (:func:`first_stage_dm`)."""
    if pupil is None or influence is None:
        pupil, dm = first_stage_dm(config)
        influence = dm.influence_matrix(pupil)
    return make_kl_basis(influence, pupil, config.pixel_scale_m, config.r0_m, config.L0_m, config.n_modes)


class FirstStage:
    """Closed first-stage XAO loop producing residual OPD frames at the turbulence rate.

    Parameters
    ----------
    config : FirstStageConfig
    rng : numpy.random.Generator
        Seeds the turbulence strip, its start offset and the WFS noise.
    kl : KLBasis, optional
        The controlled modes, :func:`first_stage_kl` of ``config`` (made here if not given).

    Attributes
    ----------
    pupil : ndarray (n_pix, n_pix) of bool
    dm : DeformableMirror
        The valid actuators of the 40x40 DM; commands in nm of OPD.
    kl : KLBasis
        The controlled KL modes (``kl.m2c`` is n_valid x n_modes).
    atmosphere : Atmosphere
    modes_nm : ndarray (n_pupil_px, n_modes), float32
        KL modes on the pupil pixels (nm per unit coefficient, unit RMS).
    projector : ndarray (n_modes, n_pupil_px), float32
        Pseudo-inverse of ``modes_nm``: residual OPD -> modal coefficients (nm).
    """

    def __init__(self, config: FirstStageConfig, rng: np.random.Generator, kl: KLBasis | None = None) -> None:
        self.config = config
        turb_rng, noise_rng = rng.spawn(2)
        self._noise_rng = noise_rng
        self.pupil, self.dm = first_stage_dm(config)
        influence = self.dm.influence_matrix(self.pupil)
        if kl is None:
            kl = first_stage_kl(config, self.pupil, influence)
        elif kl.m2c.shape != (self.dm.n_act, config.n_modes):
            raise ValueError(f"KL basis of shape {kl.m2c.shape}, expected ({self.dm.n_act}, {config.n_modes})")
        self.kl: KLBasis = kl
        modes = influence @ self.kl.m2c
        self.projector = np.linalg.solve(modes.T @ modes, modes.T).astype(np.float32)
        self.modes_nm = modes.astype(np.float32)
        self.wfs_projector = self.projector
        if config.wfs_subapertures is not None:
            sampling = subaperture_averages(self.pupil, config.wfs_subapertures)
            sampled = sampling @ modes
            self.wfs_projector = (np.linalg.pinv(sampled) @ sampling).astype(np.float32)
        self._m2c = self.kl.m2c.astype(np.float32)
        layer = make_frozen_flow_layer(
            config.n_pix,
            config.pixel_scale_m,
            config.r0_m,
            config.L0_m,
            config.wind_ms,
            config.wind_dir_deg,
            turb_rng,
            length_m=config.screen_length_m,
            mask=self.pupil,
        )
        self.atmosphere = Atmosphere([layer])
        self.frame_period_s = 1.0 / config.turbulence_rate_hz
        self.n_warmup_frames = int(round(config.warmup_s * config.turbulence_rate_hz))
        self._frames = self._simulate()
        self._n_simulated = 0
        logger.info(
            "first stage: %d valid actuators, %d KL modes, r0 %.3f m, %.2e photons/frame, noise %.3f nm/mode",
            self.dm.n_act,
            self.kl.n_modes,
            config.r0_m,
            config.photons_per_wfs_frame,
            config.modal_noise_nm,
        )

    @property
    def n_pupil_pixels(self) -> int:
        return int(self.pupil.sum())

    def _simulate(self) -> Iterator[np.ndarray]:
        """Endless loop: yields the residual on the pupil pixels (float32, piston removed)."""
        cfg = self.config
        n_sub = cfg.frames_per_loop
        noise_nm = np.float32(cfg.modal_noise_nm)
        gain, leak = np.float32(cfg.gain), np.float32(cfg.leak)
        command = np.zeros(cfg.n_modes, np.float32)  # integrator state (modal, nm)
        pending = deque(np.zeros(cfg.n_modes, np.float32) for _ in range(cfg.delay_frames - 1))
        applied = np.zeros(cfg.n_modes, np.float32)
        turb = np.empty(self.n_pupil_pixels, np.float32)
        k = 0  # turbulence frame index
        while True:
            dm_opd = self.dm.surface_nm(self._m2c @ applied)[self.pupil].astype(np.float32)
            wfs = np.zeros(self.n_pupil_pixels, np.float32)
            for _ in range(n_sub):
                self.atmosphere.sample_nm(k * self.frame_period_s, out=turb)
                residual = turb - dm_opd
                wfs += residual
                k += 1
                residual -= residual.mean()
                yield residual
            measurement = self.wfs_projector @ (wfs / n_sub)
            measurement += noise_nm * self._noise_rng.standard_normal(cfg.n_modes, dtype=np.float32)
            command = leak * command + gain * measurement
            pending.append(command)
            applied = pending.popleft()

    @property
    def sky_time_s(self) -> float:
        """Sky time (s) of the next frame ``run``/``iter_frames`` will return (warm-up counted)."""
        return max(self._n_simulated, self.n_warmup_frames) * self.frame_period_s

    def _next_pupil_frame(self) -> np.ndarray:
        if self._n_simulated == 0:
            for _ in range(self.n_warmup_frames):
                next(self._frames)
            self._n_simulated = self.n_warmup_frames
        self._n_simulated += 1
        return next(self._frames)

    def iter_frames(self, n_frames: int | None = None) -> Iterator[np.ndarray]:
        """Yield residual OPD frames (nm, float32, (n_pix, n_pix)) one at a time.

        Continues the simulation where the last call stopped; endless when
        ``n_frames`` is None. The warm-up (``warmup_s`` of sky time) runs
        before the first frame ever returned.
        """
        count = 0
        while n_frames is None or count < n_frames:
            frame = np.zeros((self.config.n_pix, self.config.n_pix), np.float32)
            frame[self.pupil] = self._next_pupil_frame()
            yield frame
            count += 1

    def run(self, n_frames: int) -> np.ndarray:
        """The next ``n_frames`` residual OPD frames (nm), float32 (n_frames, n_pix, n_pix).

        Frames are 1 / turbulence_rate_hz of sky time apart, piston removed
        on the pupil, zero outside it.
        """
        out = np.zeros((n_frames, self.config.n_pix, self.config.n_pix), np.float32)
        for i in range(n_frames):
            out[i][self.pupil] = self._next_pupil_frame()
        return out
