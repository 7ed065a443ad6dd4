"""Detector model: photon noise, read noise, gain and ADC quantisation.

``expected`` images are in photo-electrons per pixel (quantum efficiency is
folded into the photon budget). ``read_out`` draws a noisy frame and returns
ADU as uint16 with a bias offset, as a real CMOS camera does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@njit(nogil=True, cache=True)
def _digitise(electrons: np.ndarray, read_e: np.ndarray, gain: float, bias: float, full_scale: int,
              out: np.ndarray) -> np.ndarray:
    """``clip(rint((electrons + read_e) / gain + bias), 0, full_scale)`` as uint16, in one pass (float64)."""
    e, r, o = electrons.ravel(), read_e.ravel(), out.ravel()
    for i in range(e.size):
        adu = np.rint((np.float64(e[i]) + r[i]) / gain + bias)
        o[i] = 0 if adu < 0 else (full_scale if adu > full_scale else np.uint16(adu))
    return out


@dataclass(frozen=True)
class Detector:
    """A camera's noise and digitisation.

    Parameters
    ----------
    read_noise_e : float
        Read noise, electrons RMS per pixel.
    gain_e_per_adu : float
        Conversion gain, electrons per ADU.
    bits : int
        ADC resolution; values saturate at 2**bits - 1.
    bias_adu : float
        Offset added before quantisation (so read noise is not clipped at 0).
    photon_noise : bool
        Draw Poisson photon noise.
    diffusion_px : float
        Charge diffusion between neighbouring pixels, as a Gaussian of this RMS width (pixels);
        0: none.
    """

    read_noise_e: float = 2.0
    gain_e_per_adu: float = 2.5
    bits: int = 12
    bias_adu: float = 100.0
    photon_noise: bool = True
    diffusion_px: float = 0.0

    def diffuse(self, expected_e: np.ndarray) -> np.ndarray:
        """The expected image after charge diffusion (charge kept; the image edge loses what leaves it)."""
        if self.diffusion_px <= 0:
            return expected_e
        from scipy.ndimage import gaussian_filter
        return gaussian_filter(np.asarray(expected_e, np.float64), self.diffusion_px, mode="constant")

    @property
    def full_scale_adu(self) -> int:
        return 2**self.bits - 1

    def read_out(self, expected_e: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Noisy, quantised frame (uint16 ADU) from expected electrons per pixel.

        With ``rng=None`` no random noise is drawn (quantisation only).
        """
        e = np.asarray(expected_e, dtype=np.float64)
        if rng is not None and self.photon_noise:
            e = rng.poisson(np.maximum(e, 0.0))
        e = np.ascontiguousarray(e)
        read = (rng.normal(0.0, self.read_noise_e, size=e.shape) if rng is not None and self.read_noise_e > 0
                else np.zeros(e.shape))
        return _digitise(e, read, float(self.gain_e_per_adu), float(self.bias_adu), self.full_scale_adu,
                         np.empty(e.shape, np.uint16))

    def to_electrons(self, frame_adu: np.ndarray) -> np.ndarray:
        """Bias-subtracted frame in electrons (float32)."""
        return (frame_adu.astype(np.float32) - np.float32(self.bias_adu)) * np.float32(self.gain_e_per_adu)


def photons_per_frame(flux_photons_per_s: float, dmag: float, rate_hz: float) -> float:
    """Photons reaching the WFS in one frame: F0 10^(-0.4 dmag) / rate."""
    return flux_photons_per_s * 10 ** (-0.4 * dmag) / rate_hz
