"""Zernike wavefront sensor (ZWFS) with focal field stop and detector binning.

The relayed-pupil field is (N'Diaye et al. 2013; paper Eq. 1)

    E_C = F^-1[ FS * (1 + (e^{i theta} - 1) * dot) * F[E_A] ]
        = F^-1[ FS * F[E_A] ] + (e^{i theta} - 1) F^-1[ dot * F[E_A] ]

since the dot lies inside the field stop FS. Both terms use precomputed
MFTs: the field-stop term on a focal grid that just covers the stop, sampled
at ``focal_sampling`` pixels per lambda/D (2 by default: the inverse transform
is then periodic over 2 D, so the filtered field's ringing does not wrap onto
the pupil), the dot term on a fine grid across the dot. Without a field stop
the first term is E_A itself (exact). Propagation is done at ``n_pix_prop``
pixels across the pupil and the intensity is binned onto the ``n_pix_cam`` =
36 pixel camera. The bench's configuration propagates at 108 pixels: a grid
of n pixels wraps the field's spectrum with a period of n cycles/pupil, and
the second harmonic (72 c/p) of a 36 c/p screen must wrap to outside the
field stop (docs/model.md, "Propagation sampling").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.detector import Detector
from devices.optics import MFT, bin_image, binned_intensity, circular_pupil, focal_coordinates


def disc_coverage(n_pix: int, extent_lod: float, diameter_lod: float, oversample: int = 8) -> np.ndarray:
    """Fractional coverage of each focal pixel by a centred disc (anti-aliased mask)."""
    fine = n_pix * oversample
    u = focal_coordinates(fine, extent_lod)
    inside = (np.hypot(u[None, :], u[:, None]) <= diameter_lod / 2).astype(np.float64)
    return bin_image(inside, oversample) / oversample**2


def pupil_field(pupil: np.ndarray, phase_rad: np.ndarray, ctype: type) -> np.ndarray:
    """P exp(i phi) in the requested complex precision (cos/sin in that precision)."""
    ftype = np.float32 if ctype == np.complex64 else np.float64
    ph = np.asarray(phase_rad, dtype=ftype)
    e = np.empty(ph.shape, dtype=ctype)
    np.cos(ph, out=e.real)
    np.sin(ph, out=e.imag)
    e *= pupil if pupil.dtype == ftype else pupil.astype(ftype)
    return e


@dataclass(frozen=True)
class ZwfsOptics:
    """Geometry of the ZWFS (defaults: the GHOST mask at 770 nm)."""

    dot_diameter_lod: float = 1.05
    phase_shift_rad: float = np.pi / 2
    field_stop_lod: float | None = 35.0
    n_pix_prop: int = 72
    n_pix_cam: int = 36
    focal_sampling: float = 2.0
    n_pix_dot: int = 16

    @property
    def frame_shape(self) -> tuple[int, int]:
        """Detector frame (px): the pupil image."""
        return (self.n_pix_cam, self.n_pix_cam)


class ZernikeWFS:
    """ZWFS camera: incoming phase (rad, on the propagation grid) -> detector frame.

    Parameters
    ----------
    optics : ZwfsOptics
        Mask and sampling.
    detector : Detector
        Camera noise model.
    photons_per_frame : float
        Photons in the entrance pupil per frame (before the field stop).
    complex64 : bool
        Propagate in single precision (faster; ~1e-6 relative error).
    """

    def __init__(
        self,
        optics: ZwfsOptics = ZwfsOptics(),
        detector: Detector = Detector(),
        photons_per_frame: float = 2.86e6,
        complex64: bool = True,
    ) -> None:
        if optics.n_pix_prop % optics.n_pix_cam:
            raise ValueError("n_pix_prop must be a multiple of n_pix_cam")
        if optics.field_stop_lod is not None and optics.field_stop_lod > optics.n_pix_prop:
            raise ValueError(
                f"field_stop_lod={optics.field_stop_lod} needs at least that many pixels across the pupil"
            )
        self.optics = optics
        self.detector = detector
        self.photons_per_frame = photons_per_frame
        dtype = np.complex64 if complex64 else np.complex128
        self._ctype = dtype
        n = optics.n_pix_prop
        self.pupil = circular_pupil(n)
        self._pupil_f = self.pupil.astype(np.float32 if complex64 else np.float64)  # pupil_field's precision
        self.valid = circular_pupil(optics.n_pix_cam) > 0
        self.bin = n // optics.n_pix_cam
        ext_dot = optics.dot_diameter_lod * 1.1
        self._mft_dot = MFT(n, optics.n_pix_dot, ext_dot, dtype)
        self._dot = disc_coverage(optics.n_pix_dot, ext_dot, optics.dot_diameter_lod).astype(dtype)
        self._dot *= np.exp(1j * optics.phase_shift_rad) - 1
        if optics.field_stop_lod is None:
            self._mft_fs = None
        else:
            n_fs = int(np.ceil(optics.field_stop_lod * optics.focal_sampling / 2)) * 2
            ext_fs = n_fs / optics.focal_sampling
            self._mft_fs = MFT(n, n_fs, ext_fs, dtype)
            self._fs = disc_coverage(n_fs, ext_fs, optics.field_stop_lod).astype(dtype)
        # electrons per propagation pixel for unit intensity
        self._e_per_unit = photons_per_frame / self.pupil.sum()

    @property
    def frame_shape(self) -> tuple[int, int]:
        return self.optics.frame_shape

    def field(self, phase_rad: np.ndarray, dot: bool = True) -> np.ndarray:
        """Complex field in the relayed pupil plane C (propagation grid).

        With ``dot=False`` the phase dot is out of the beam (the field stop
        stays): the clear-pupil field.
        """
        e = pupil_field(self._pupil_f, phase_rad, self._ctype)
        if self._mft_fs is None:
            out = e.copy()
        else:
            out = self._mft_fs.backward(self._fs * self._mft_fs.forward(e))
        if dot:
            out += self._mft_dot.backward(self._dot * self._mft_dot.forward(e))
        return out

    def intensity(self, phase_rad: np.ndarray) -> np.ndarray:
        """Noiseless intensity on the propagation grid, unit = |P|^2."""
        f = self.field(phase_rad)
        return (f.real**2 + f.imag**2).astype(np.float64)

    def expected(self, phase_rad: np.ndarray) -> np.ndarray:
        """Noiseless camera image in electrons per pixel (n_pix_cam square)."""
        return self.detector.diffuse(binned_intensity(self.field(phase_rad), self.bin) * self._e_per_unit)

    def clear_pupil_image(self) -> np.ndarray:
        """Noiseless camera image (electrons) of a flat wavefront with the dot out of the beam.

        This is the flat illumination of the pupil as this camera sees it:
        |P|^2 binned onto the camera (edge pixels only partly lit), filtered
        by the field stop. A ZWFS image is read against it (pyZELDA's
        clear-pupil normalisation); it is what "flat intensity" means for
        the ZWFS-flat reference.
        """
        n = self.optics.n_pix_prop
        f = self.field(np.zeros((n, n)), dot=False)
        return self.detector.diffuse(bin_image((f.real**2 + f.imag**2).astype(np.float64), self.bin) * self._e_per_unit)

    def expose(self, phase_rad: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """One detector frame (uint16 ADU) for the incoming phase."""
        return self.detector.read_out(self.expected(phase_rad), rng)

    def diffracted_wave(self) -> np.ndarray:
        """b of Eq. 1: the (real) wave diffracted by the dot for the unaberrated pupil."""
        e = self.pupil.astype(self._ctype)
        unit_dot = self._dot / (np.exp(1j * self.optics.phase_shift_rad) - 1)
        return np.real(self._mft_dot.backward(unit_dot * self._mft_dot.forward(e)))

    def reconstruction_terms(self) -> dict[str, np.ndarray | float]:
        """The terms of Eq. 1 on the camera's valid pixels, for a non-linear reconstructor.

        ``clear``: the clear-pupil image (the field stop's filtered pupil wave P squared), ``b2``: b^2,
        ``pb``: P b, each summed over the pixel's propagation pixels, in units of |P|^2;
        ``flux``: the mean over valid pixels of the unaberrated ZWFS image in the same units;
        ``theta``: the dot's phase shift. pyZELDA computes b the same way, from the pupil and the mask.
        """
        n = self.optics.n_pix_prop
        p = np.real(self.field(np.zeros((n, n)), dot=False)).astype(np.float64)
        b = self.diffracted_wave().astype(np.float64)
        unaberrated = bin_image(self.intensity(np.zeros((n, n))), self.bin)
        v = self.valid
        return {"clear": bin_image(p * p, self.bin)[v], "b2": bin_image(b * b, self.bin)[v],
                "pb": bin_image(p * b, self.bin)[v], "flux": float(unaberrated[v].mean()),
                "theta": float(self.optics.phase_shift_rad)}


def zwfs_intensity_eq1(P: np.ndarray, b: np.ndarray, phase: np.ndarray, theta: float) -> np.ndarray:
    """Paper Eq. 1: I_C = P^2 + 2b^2 (1 - cos t) + 2Pb [sin(phi) sin t - cos(phi) (1 - cos t)]."""
    return P**2 + 2 * b**2 * (1 - np.cos(theta)) + 2 * P * b * (
        np.sin(phase) * np.sin(theta) - np.cos(phase) * (1 - np.cos(theta))
    )
