"""Modulated pyramid wavefront sensor (PWFS), behind the same camera interface as the ZWFS.

The entrance field is resampled onto ``n_pix_pupil`` pixels (complex block
average, i.e. the pupil-plane pixel integration of the relay), zero-padded
to ``fft_size``, and for each of ``n_modulation`` points on a circle of
radius ``modulation_lod`` the tilted field is Fourier transformed, multiplied
by the four-faced pyramid phase and the field-stop mask, and transformed
back. The detector sees the incoherent sum of the modulation points: four
pupil images, each ``n_pix_pupil`` across, separated by ``fft_size / 2``
pixels. The field stop is the same focal-plane stop as for the ZWFS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.detector import Detector
from devices.optics import circular_pupil
from devices.zwfs import pupil_field


@dataclass(frozen=True)
class PwfsOptics:
    """Geometry of the modulated PWFS (defaults: 3 lambda/D modulation, 36-px pupils)."""

    modulation_lod: float = 3.0
    n_modulation: int = 16
    n_pix_pupil: int = 36
    fft_size: int = 96
    field_stop_lod: float | None = 35.0

    @property
    def frame_shape(self) -> tuple[int, int]:
        """Detector frame (px): the four pupil images and the gaps between them."""
        m = self.fft_size // 2 + self.n_pix_pupil
        return (m, m)


class PyramidWFS:
    """PWFS camera: incoming phase (rad, propagation grid) -> frame with four pupils."""

    def __init__(
        self,
        optics: PwfsOptics = PwfsOptics(),
        detector: Detector = Detector(),
        photons_per_frame: float = 2.86e6,
        n_pix_prop: int = 72,
        complex64: bool = True,
    ) -> None:
        o = optics
        if n_pix_prop % o.n_pix_pupil:
            raise ValueError("n_pix_prop must be a multiple of the PWFS pupil sampling")
        if o.fft_size < 2 * o.n_pix_pupil + 8:
            raise ValueError("fft_size too small to separate the four pupil images")
        self.optics = o
        self.detector = detector
        self.photons_per_frame = photons_per_frame
        self._ctype = np.complex64 if complex64 else np.complex128
        self.n_pix_prop = n_pix_prop
        self._fine_pupil = circular_pupil(n_pix_prop)
        self._bin = n_pix_prop // o.n_pix_pupil
        n, N = o.n_pix_pupil, o.fft_size
        self._p0 = N // 2 - n // 2
        q = N / n  # focal pixels per lambda/D
        k = np.arange(N)
        # pupil pixel indices; half-pixel tilt puts the PSF between 4 focal pixels (pyramid apex)
        X, Y = np.meshgrid(k, k)
        theta = 2 * np.pi * np.arange(o.n_modulation) / o.n_modulation
        r = o.modulation_lod * q
        tilt = np.exp(
            2j * np.pi * ((0.5 + r * np.cos(theta))[:, None, None] * X + (0.5 + r * np.sin(theta))[:, None, None] * Y) / N
        )
        self._tilts = tilt.astype(self._ctype)
        u = np.fft.fftfreq(N, 1 / N) - 0.5  # focal coordinate (pixels) of unshifted FFT bins
        s = N / 4  # each face shifts its pupil image by N/4 pixels
        mask = np.exp(2j * np.pi * s * (np.abs(u)[None, :] + np.abs(u)[:, None]) / N)
        if o.field_stop_lod is not None:
            mask = mask * (np.hypot(u[None, :], u[:, None]) <= o.field_stop_lod / 2 * q)
        self._mask = mask.astype(self._ctype)
        lo = self._p0 - N // 4
        self._crop = slice(lo, lo + N // 2 + n)
        m = self.frame_shape[0]
        self.valid = np.zeros((m, m), dtype=bool)
        pup = circular_pupil(n) > 0
        for oy in (0, N // 2):
            for ox in (0, N // 2):
                self.valid[oy : oy + n, ox : ox + n] |= pup
        self._norm = None
        self._norm = photons_per_frame / self._raw_intensity(np.zeros((n_pix_prop, n_pix_prop))).sum() * (
            self._throughput_flat()
        )

    @property
    def frame_shape(self) -> tuple[int, int]:
        return self.optics.frame_shape

    def _throughput_flat(self) -> float:
        """Fraction of the light inside the four pupil images for a flat wavefront."""
        i = self._raw_intensity(np.zeros((self.n_pix_prop, self.n_pix_prop)))
        return float(i[self.valid].sum() / i.sum())

    def _coarse_field(self, phase_rad: np.ndarray) -> np.ndarray:
        e = pupil_field(self._fine_pupil, phase_rad, self._ctype)
        n, b = self.optics.n_pix_pupil, self._bin
        return e.reshape(n, b, n, b).mean(axis=(1, 3))

    def _raw_intensity(self, phase_rad: np.ndarray) -> np.ndarray:
        import scipy.fft as sfft  # loads on first use: processes that never make a PWFS frame skip it

        o = self.optics
        n, N = o.n_pix_pupil, o.fft_size
        pad = np.zeros((N, N), dtype=self._ctype)
        pad[self._p0 : self._p0 + n, self._p0 : self._p0 + n] = self._coarse_field(phase_rad)
        f = sfft.fft2(self._tilts * pad, workers=-1)
        f *= self._mask
        g = sfft.ifft2(f, workers=-1)
        inten = (g.real**2 + g.imag**2).sum(axis=0)
        return inten[self._crop, self._crop]

    def expected(self, phase_rad: np.ndarray) -> np.ndarray:
        """Noiseless camera image (electrons per pixel)."""
        return self._raw_intensity(phase_rad) * self._norm

    def expose(self, phase_rad: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """One detector frame (uint16 ADU)."""
        return self.detector.read_out(self.expected(phase_rad), rng)
