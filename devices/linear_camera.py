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

With ``gaussian_noise=True`` (the real-time default) a frame is one compiled
kernel (:func:`expose_gaussian`: the first-order term, then photon and read
noise together as one Gaussian of variance ``E + read_noise^2``, one
standard normal per pixel, drawn by the camera's own ``Generator``
:data:`NORMAL_BLOCK` frames at a time into a kept block, then the ADC),
allocating nothing but the frame; at the tens to thousands of
photo-electrons per pixel of the bench the difference from Poisson noise
is a skewness of 1/sqrt(N) (0.1 at 100 e-). Lockstep runs
keep the detector's exact model.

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
from numba import njit

from calibration.matrices import mvm_f32, mvm_int8, quantise_rows
from devices.bench import WavefrontSensorCamera


NORMAL_BLOCK = 64  # frames of standard normals drawn at once


@njit(nogil=True, cache=True)
def expose_gaussian(e0: np.ndarray, index: np.ndarray, de: np.ndarray, scale_e: float, z: np.ndarray,
                    photon_noise: bool, read_noise_e: float, gain_e_per_adu: float, bias_adu: float,
                    full_scale_adu: float, out: np.ndarray) -> None:
    """One frame (uint16 ADU into ``out``, flattened) of :meth:`LinearisedCamera.expose` with Gaussian noise.

    ``E = e0``, plus ``scale_e * de`` on the valid pixels ``index`` (sorted; ``de = IM @ dc``); then
    ``E + sqrt(E + read_noise^2) z`` (``read_noise z`` without photon noise), ADU
    ``rint(. / gain + bias)`` clipped to ``0..full_scale``; ``z`` holds one standard normal per pixel.
    """
    sf = np.float32(scale_e)
    rn2 = read_noise_e * read_noise_e
    j = 0
    for p in range(e0.size):
        e = e0[p]
        if j < index.size and index[j] == p:
            e += sf * de[j]
            j += 1
        if e < 0.0:
            e = 0.0
        var = rn2 + e if photon_noise else rn2
        noisy = e + np.sqrt(var) * z[p]
        adu = np.rint(noisy / gain_e_per_adu + bias_adu)
        if adu < 0.0:
            adu = 0.0
        elif adu > full_scale_adu:
            adu = full_scale_adu
        out[p] = np.uint16(adu)


@njit(nogil=True, cache=True)
def _response_f32(im: np.ndarray, commands: np.ndarray, c0: np.ndarray, dc: np.ndarray, de: np.ndarray) -> None:
    for a in range(dc.size):
        dc[a] = commands[a] - c0[a]
    mvm_f32(im, dc, de)


@njit(nogil=True, cache=True)
def _response_int8(q: np.ndarray, scale: np.ndarray, commands: np.ndarray, c0: np.ndarray, dc: np.ndarray,
                   de: np.ndarray) -> None:
    for a in range(dc.size):
        dc[a] = commands[a] - c0[a]
    mvm_int8(q, scale, dc, de)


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

    def __init__(self, wfs: WavefrontSensorCamera, zonal_im: np.ndarray, gaussian_noise: bool = False,
                 int8: bool = False, normal_block: int = NORMAL_BLOCK) -> None:
        self.wfs = wfs
        self.detector = wfs.detector  # type: ignore[attr-defined]
        self.gaussian_noise = gaussian_noise
        self._index = np.flatnonzero(np.asarray(wfs.valid, dtype=bool))
        if zonal_im.shape[0] != self._index.size:
            raise ValueError(f"zonal IM has {zonal_im.shape[0]} rows, the camera {self._index.size} valid pixels")
        self._im = np.ascontiguousarray(zonal_im, dtype=np.float32)
        # the real-time frame path's copy of the IM: int8 rows and their scales (a quarter of the bytes per frame)
        self._q = quantise_rows(self._im) if int8 else None
        self._dc = np.empty(self._im.shape[1], np.float32)
        self._de = np.empty(self._index.size, np.float32)
        # standard normals for ``normal_block`` frames at a time: one call of numpy's sampler per block
        # instead of one per frame (the same stream: the generator is consumed in the same order)
        self._z_block = np.empty((normal_block, int(np.prod(wfs.frame_shape))), np.float32)
        self._z_next = normal_block
        self._z_rng: np.random.Generator | None = None

    @property
    def n_act(self) -> int:
        return self._im.shape[1]

    @property
    def float32(self) -> bool:
        """Whether the frames use the float32 interaction matrix (not its int8 rows)."""
        return self._q is None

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
        if not self.gaussian_noise or rng is None:
            return self.detector.read_out(self.expected(ref, commands), rng)
        d = self.detector
        out = np.empty(ref.expected_e.shape, np.uint16)  # the frame goes to the bus: a new array
        if self._z_next == len(self._z_block) or rng is not self._z_rng:  # a new block, of this generator
            rng.standard_normal(dtype=np.float32, out=self._z_block)  # numpy's sampler: faster than numba's
            self._z_next, self._z_rng = 0, rng
        z = self._z_block[self._z_next]
        self._z_next += 1
        c = np.asarray(commands, np.float32)
        if self._q is None:
            _response_f32(self._im, c, ref.commands, self._dc, self._de)
        else:
            _response_int8(self._q[0], self._q[1], c, ref.commands, self._dc, self._de)
        expose_gaussian(ref.expected_e.reshape(-1), self._index, self._de, float(ref.scale_e), z,
                        d.photon_noise, float(d.read_noise_e), float(d.gain_e_per_adu), float(d.bias_adu),
                        float(d.full_scale_adu), out.reshape(-1))
        return out
