"""Science camera behind a classical Lyot coronagraph (CLC).

Field in the Lyot plane, by Babinet's principle for an opaque focal mask M:

    E_L = LS * ( E - F^-1[ M * F[E] ] )

with the mask term on a small MFT grid across the 4 lambda/D mask, then an
MFT to the detector at 3.22 pixels per lambda/D. Images are normalised to
the peak of the non-coronagraphic PSF (focal mask removed, Lyot stop in place,
flat wavefront), so pixel values are contrast. The camera integrates over
loop steps (``integrate``) and ``read_out`` returns the mean image of the
exposure. It is noiseless: contrast is averaged over many frames, and the
paper's science frames are long exposures at high flux.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.optics import MFT, circular_pupil, focal_coordinates, pupil_coordinates
from devices.zwfs import disc_coverage, pupil_field


@dataclass(frozen=True)
class CoronagraphOptics:
    """Geometry of the GHOST science arm."""

    fpm_diameter_lod: float = 4.0
    lyot_stop_fraction: float = 0.84
    px_per_lod: float = 3.22
    n_pix_image: int = 129
    n_pix_fpm: int = 32
    coronagraph: bool = True


class ScienceCamera:
    """Coronagraphic science camera: incoming phase (rad) -> contrast image."""

    def __init__(self, optics: CoronagraphOptics = CoronagraphOptics(), n_pix_prop: int = 72,
                 complex64: bool = True) -> None:
        self.optics = optics
        self._ctype = np.complex64 if complex64 else np.complex128
        self.pupil = circular_pupil(n_pix_prop)
        self._pupil_f = self.pupil.astype(np.float32 if complex64 else np.float64)  # pupil_field's precision
        x = pupil_coordinates(n_pix_prop)
        self.lyot = (np.hypot(x[None, :], x[:, None]) <= optics.lyot_stop_fraction / 2).astype(np.float64)
        self._lyot32 = self.lyot.astype(np.float32)
        ext_fpm = optics.fpm_diameter_lod * 1.1
        self._mft_fpm = MFT(n_pix_prop, optics.n_pix_fpm, ext_fpm, self._ctype)
        self._fpm = disc_coverage(optics.n_pix_fpm, ext_fpm, optics.fpm_diameter_lod).astype(self._ctype)
        ext_img = optics.n_pix_image / optics.px_per_lod
        inside = np.flatnonzero(self.lyot.any(axis=0))  # the Lyot stop's pixels: the image's field is zero elsewhere
        self._mft_img = MFT(n_pix_prop, optics.n_pix_image, ext_img, self._ctype,
                            window=(int(inside[0]), int(inside[-1]) + 1))
        u = focal_coordinates(optics.n_pix_image, ext_img)
        self.radius_lod = np.hypot(u[None, :], u[:, None])
        ref = self._mft_img.forward((self.pupil * self.lyot).astype(self._ctype))
        self._peak = float(np.max(np.abs(ref) ** 2))
        self._acc = np.zeros((optics.n_pix_image, optics.n_pix_image))
        self._n = 0

    def image(self, phase_rad: np.ndarray) -> np.ndarray:
        """Instantaneous image in contrast units for the incoming phase."""
        e = pupil_field(self._pupil_f, phase_rad, self._ctype)
        if self.optics.coronagraph:
            e = e - self._mft_fpm.backward(self._fpm * self._mft_fpm.forward(e))
        f = self._mft_img.forward(e * (self._lyot32 if e.dtype == np.complex64 else self.lyot))
        return (f.real**2 + f.imag**2).astype(np.float64) / self._peak

    def integrate(self, phase_rad: np.ndarray) -> None:
        """Add one loop step to the current exposure."""
        self._acc += self.image(phase_rad)
        self._n += 1

    @property
    def n_integrated(self) -> int:
        return self._n

    def read_out(self) -> np.ndarray:
        """Mean image of the exposure (contrast); starts a new exposure."""
        if self._n == 0:
            raise RuntimeError("read_out with nothing integrated")
        out = self._acc / self._n
        self._acc = np.zeros_like(self._acc)
        self._n = 0
        return out


def annulus_contrast(image: np.ndarray, radius_lod: np.ndarray, r_lod: float, width_lod: float = 1.0
                     ) -> tuple[float, float]:
    """Mean and standard deviation of the contrast in an annulus [r - w/2, r + w/2)."""
    sel = (radius_lod >= r_lod - width_lod / 2) & (radius_lod < r_lod + width_lod / 2)
    vals = image[sel]
    return float(vals.mean()), float(vals.std())


def radial_profile(image: np.ndarray, radius_lod: np.ndarray, step_lod: float = 0.5
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthally averaged profile: (bin-centre separations in lambda/D, mean contrast)."""
    n_bins = int(np.ceil(radius_lod.max() / step_lod)) + 1
    idx = np.minimum((radius_lod.ravel() / step_lod).astype(int), n_bins - 1)
    sums = np.bincount(idx, weights=image.ravel(), minlength=n_bins)
    counts = np.bincount(idx, minlength=n_bins)
    ok = counts > 0
    centres = (np.arange(n_bins) + 0.5) * step_lod
    return centres[ok], sums[ok] / counts[ok]
