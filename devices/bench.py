"""The optical train of the bench: SLM -> DM -> beam splitter -> WFS arm / science arm.

Phases at the source wavelength (rad) are built from OPDs (nm):

    phi_wfs = 2 pi / lambda * (OPD_slm(t) + OPD_common - 2 * surface_dm)
    phi_sci = phi_wfs + 2 pi / lambda * OPD_ncpa

The DM works in reflection, so its surface counts twice. ``OPD_common`` is
the static bench aberration seen by both arms (the aberration on the Zernike
mask that the first calibration step compensates); ``OPD_ncpa`` is the
science-arm-only aberration (NCPA, ~20 nm RMS on 36 Zernikes).
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from devices.dm import DeformableMirror
from devices.science import ScienceCamera
from devices.slm import SLMPlayer


class WavefrontSensorCamera(Protocol):
    """What the loop needs from a WFS camera (ZWFS and PWFS both provide it)."""

    valid: np.ndarray
    frame_shape: tuple[int, int]

    def expected(self, phase_rad: np.ndarray) -> np.ndarray: ...

    def expose(self, phase_rad: np.ndarray, rng: np.random.Generator | None) -> np.ndarray: ...


class OpticalPath:
    """The static optics between the SLM, the DM and the two cameras: OPDs in, phases out.

    The one place where the bench's wavefront sums are written: the in-process
    bench (:class:`OpticalBench`) and the camera nodes of the distributed bench
    both call it, so the two runtimes agree by construction.

    Parameters
    ----------
    wavelength_nm : float
        Source wavelength (770 nm SLED).
    common_opd_nm, ncpa_opd_nm : ndarray
        Static aberrations (nm) on the propagation grid: common to both arms,
        and the science arm's alone (NCPA).
    """

    def __init__(self, wavelength_nm: float, common_opd_nm: np.ndarray, ncpa_opd_nm: np.ndarray) -> None:
        self.wavelength_nm = wavelength_nm
        self.common_opd_nm = common_opd_nm
        self.ncpa_opd_nm = ncpa_opd_nm
        self.k_rad_per_nm = 2 * np.pi / wavelength_nm

    def wfs_opd_nm(self, slm_opd_nm: np.ndarray, dm_surface_nm: np.ndarray) -> np.ndarray:
        """OPD (nm) reaching the cameras: SLM + common aberration - 2 x DM surface (reflection)."""
        return slm_opd_nm + self.common_opd_nm - 2.0 * dm_surface_nm

    def wfs_phase(self, slm_opd_nm: np.ndarray, dm_surface_nm: np.ndarray) -> np.ndarray:
        """Phase (rad) at the WFS."""
        return self.k_rad_per_nm * self.wfs_opd_nm(slm_opd_nm, dm_surface_nm)

    def science_phase(self, slm_opd_nm: np.ndarray, dm_surface_nm: np.ndarray) -> np.ndarray:
        """Phase (rad) at the science camera: the WFS's OPD plus the NCPA."""
        return self.k_rad_per_nm * (self.wfs_opd_nm(slm_opd_nm, dm_surface_nm) + self.ncpa_opd_nm)


class OpticalBench:
    """Composes the devices; holds no loop logic.

    Parameters
    ----------
    slm, dm, wfs, science :
        The devices.
    path : OpticalPath
        The static optics (wavelength, common and NCPA aberrations).
    rng : numpy.random.Generator
        Noise source of the WFS camera.
    exposure_s : float
        Camera exposure (s): the loop period on the bench.
    """

    def __init__(self, slm: SLMPlayer, dm: DeformableMirror, wfs: WavefrontSensorCamera,
                 science: ScienceCamera, path: OpticalPath, rng: np.random.Generator,
                 exposure_s: float = 0.0) -> None:
        self.slm, self.dm, self.wfs, self.science = slm, dm, wfs, science
        self.path = path
        self.rng = rng
        self.exposure_s = exposure_s

    @property
    def wavelength_nm(self) -> float:
        return self.path.wavelength_nm

    @property
    def common_opd_nm(self) -> np.ndarray:
        return self.path.common_opd_nm

    @property
    def ncpa_opd_nm(self) -> np.ndarray:
        return self.path.ncpa_opd_nm

    def wfs_opd_nm(self, t_s: float, commands: np.ndarray) -> np.ndarray:
        """OPD (nm) reaching the cameras for an exposure starting at bench time t.

        The SLM's displayed phase is averaged over the exposure
        (``exposure_s``, one loop period by default).
        """
        return self.path.wfs_opd_nm(self.slm.opd_nm(t_s, self.exposure_s), self.dm.surface_nm(commands))

    def wfs_frame(self, t_s: float, commands: np.ndarray, noise: bool = True,
                  rng: np.random.Generator | None = None) -> np.ndarray:
        """One WFS detector frame (uint16 ADU); noise from ``rng`` if given, else the bench's."""
        gen = (rng if rng is not None else self.rng) if noise else None
        return self.wfs.expose(self.path.wfs_phase(self.slm.opd_nm(t_s, self.exposure_s),
                                                   self.dm.surface_nm(commands)), gen)

    def science_phase(self, t_s: float, commands: np.ndarray) -> np.ndarray:
        """Phase (rad) at the science camera."""
        return self.path.science_phase(self.slm.opd_nm(t_s, self.exposure_s), self.dm.surface_nm(commands))

    def science_integrate(self, t_s: float, commands: np.ndarray) -> None:
        """Add the current science image to the exposure."""
        self.science.integrate(self.science_phase(t_s, commands))

    def zero_aberration_image(self) -> np.ndarray:
        """Noiseless WFS image of a perfectly flat wavefront (Eq. 2 for the ZWFS)."""
        n = self.common_opd_nm.shape[0]
        return self.wfs.expected(np.zeros((n, n)))
