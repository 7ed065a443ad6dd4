"""A fast WFS camera: physical at a reference state, first order in the DM around it.

The physical ZWFS model costs a large part of a 1-5 kHz loop's period
(docs/performance.md), so such a loop cannot expose every frame physically
in real time on two shared cores. This camera keeps the physics where it matters and linearises
the rest:

* a *reference* is a full physical, noiseless image E0 (electrons) of the
  current wavefront (SLM screen + static aberration - 2 x DM surface at the
  commands c0 of that moment); the WFS node makes one at every SLM screen
  change (350 Hz), off the exposure path;
* in between, the DM moves by dc = c - c0 and the image is
  ``E = E0 + mean(E0[valid]) * IM @ dc`` on the valid pixels, with IM the
  calibrated zonal interaction matrix (normalised signal per unit command),
  i.e. the response of the calibration's operating point; photon and read
  noise are then drawn as for a physical frame.

With ``gaussian_noise=True`` (the real-time default) photon noise is drawn
as Gaussian with the Poisson variance (2 x 1296 standard normals per frame,
several times cheaper than ``Generator.poisson``; drawn per frame, not in
blocks, which stalled every block's first exposure); at the tens to thousands of photo-electrons per pixel of the
bench the difference is a skewness of 1/sqrt(N) (0.1 at 100 e-). Lockstep runs keep the detector's exact model.

What it gets wrong, knowingly: the sensor's response to DM changes is the
one measured at the calibrated flat rather than at the current aberration
(optical gains are not re-evaluated between screen changes), the total flux
in the valid pixels is taken as constant by the first-order term, and in
real time the turbulence seen lags the SLM by the time of one physical
frame. Between screen changes the DM moves by a few nm, well inside the
ZWFS linear range (+-0.05 lambda), where the first-order term dominates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from devices.bench import WavefrontSensorCamera


@dataclass(frozen=True)
class LinearReference:
    """A physical noiseless image and the DM commands it was made with."""

    expected_e: np.ndarray  # (h, w) electrons per pixel
    commands: np.ndarray  # (n_act,) float32
    scale_e: np.float32  # mean electrons per valid pixel of expected_e


class LinearisedCamera:
    """Frames from a :class:`LinearReference` and the current DM commands.

    Parameters
    ----------
    wfs : WavefrontSensorCamera
        The physical camera (its ``detector`` draws the noise).
    zonal_im : ndarray (n_valid, n_act)
        Zonal interaction matrix, normalised signal per unit command.
    """

    def __init__(self, wfs: WavefrontSensorCamera, zonal_im: np.ndarray, gaussian_noise: bool = False) -> None:
        self.wfs = wfs
        self.detector = wfs.detector  # type: ignore[attr-defined]
        self.gaussian_noise = gaussian_noise
        self._index = np.flatnonzero(np.asarray(wfs.valid, dtype=bool))
        if zonal_im.shape[0] != self._index.size:
            raise ValueError(f"zonal IM has {zonal_im.shape[0]} rows, the camera {self._index.size} valid pixels")
        self._im = np.ascontiguousarray(zonal_im, dtype=np.float32)

    @property
    def n_act(self) -> int:
        return self._im.shape[1]

    def reference(self, phase_rad: np.ndarray, commands: np.ndarray) -> LinearReference:
        """Physical noiseless image of ``phase_rad``, made with the DM at ``commands``."""
        e0 = np.asarray(self.wfs.expected(phase_rad), dtype=np.float64)
        scale = np.float32(e0.ravel()[self._index].mean())
        return LinearReference(e0, np.asarray(commands, dtype=np.float32).copy(), scale)

    def expected(self, ref: LinearReference, commands: np.ndarray) -> np.ndarray:
        """Noiseless image (electrons) with the DM at ``commands``, first order around ``ref``."""
        dc = np.asarray(commands, dtype=np.float32) - ref.commands
        e = ref.expected_e.copy()
        flat = e.reshape(-1)
        flat[self._index] += ref.scale_e * (self._im @ dc)
        return e

    def expose(self, ref: LinearReference, commands: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """One detector frame (uint16 ADU)."""
        expected = self.expected(ref, commands)
        if not self.gaussian_noise or rng is None:
            return self.detector.read_out(expected, rng)
        return self._gaussian_read_out(expected, rng)

    def _gaussian_read_out(self, expected_e: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Detector read-out with Gaussian photon noise of the Poisson variance, then read noise."""
        d = self.detector
        z = rng.standard_normal((2,) + expected_e.shape)
        e = np.maximum(expected_e, 0.0)
        noisy = e + np.sqrt(e) * z[0] if d.photon_noise else e
        if d.read_noise_e > 0:
            noisy = noisy + d.read_noise_e * z[1]
        adu = np.rint(noisy / d.gain_e_per_adu + d.bias_adu)
        return np.clip(adu, 0, d.full_scale_adu).astype(np.uint16)
