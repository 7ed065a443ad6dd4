"""ZWFS reconstructors for ``loop.reconstructor``: what the RTC does to a normalised frame before the MVM.

- ``linear`` (the paper's): the normalised intensity itself is the signal;
  the command matrix, the pseudo-inverse of the measured interaction matrix,
  does the rest. Its range is the ZWFS's linear range, about +-0.05 lambda
  of OPD (paper Sect. 2.1).
- ``arcsin``: each valid pixel's intensity is turned into a phase by
  inverting Eq. 1 of the paper exactly for a known diffracted wave b,
  ``I = A + 2 B2 (1 - cos t) + 4 PB sin(t/2) sin(phi - t/2)``, so
  ``phi = t/2 + arcsin((I - A - 2 B2 (1 - cos t)) / (4 PB sin(t/2)))``
  (the sin/cos form of Eq. 1 written as one sine; the arcsin reconstructors
  of FALCO's ``falco_zwfs_reconstructor`` and of Haffert et al. 2024 are the
  same inversion). Monotonic for phi in [t/2 - pi/2, t/2 + pi/2], i.e.
  [-pi/4, 3 pi/4] for the pi/2 mask: the ZWFS's asymmetric capture range.
- ``second-order``: the analytic inversion of the second-order expansion of
  Eq. 1 (sin phi ~ phi, cos phi ~ 1 - phi^2 / 2), a quadratic in phi per pixel,
  as N'Diaye et al. 2013 (A&A 555, A94) derive it and pyZELDA implements it
  (``Sensor.analyze``). Monotonic for phi > -sin t / (1 - cos t) (-1 rad for
  pi/2); below, the vertex is returned.

``A`` (the clear-pupil image), ``B2`` and ``PB`` (b^2 and P b on the
detector's pixels) come from the sensor model, as pyZELDA computes b from the
pupil and the mask (``ZwfsTerms``); they are the model's, not fitted to
frames. Both non-linear reconstructors assume b does not change with the
aberration (it shrinks as the Strehl ratio falls: their optical gain).

The phase map then goes through the same MVM as the linear signal: the
interaction matrix in phase units is the measured one times the derivative
of the transform at the reference (where the closed loop works: the
calibration's second step nulls the signal onto the reference), so the
measured calibration is reused, not re-measured.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


class ReconstructorKind(str, Enum):
    linear = "linear"
    arcsin = "arcsin"
    second_order = "second-order"


@dataclass(frozen=True)
class ZwfsTerms:
    """The terms of Eq. 1 on the detector's valid pixels, in units of the clear pupil's |P|^2 per pixel.

    ``clear`` (A): the clear-pupil image (dot out, field stop in); ``b2``: b^2 binned;
    ``pb``: P b binned; ``flux``: the mean over valid pixels of the unaberrated ZWFS image
    (what a frame normalised to unit mean is multiplied by to be in these units);
    ``theta``: the dot's phase shift [rad].
    """

    clear: np.ndarray
    b2: np.ndarray
    pb: np.ndarray
    flux: float
    theta: float

    def __post_init__(self) -> None:
        n = self.clear.shape
        if self.b2.shape != n or self.pb.shape != n:
            raise ValueError("ZWFS terms must all have one value per valid pixel")


class PixelPhase:
    """One non-linear reconstructor: normalised intensity (unit mean) -> phase [rad], pixel by pixel.

    ``apply`` writes into a buffer of its own and allocates nothing.
    """

    def __init__(self, kind: ReconstructorKind, terms: ZwfsTerms) -> None:
        if kind is ReconstructorKind.linear:
            raise ValueError("the linear reconstructor has no pixel transform")
        self.kind = kind
        t = terms.theta
        f32 = np.float32
        self._scale = f32(terms.flux)
        # the part of Eq. 1 that does not depend on phi
        self._offset = (terms.clear + 2 * terms.b2 * (1 - np.cos(t))).astype(f32)
        if kind is ReconstructorKind.arcsin:
            self._inv = (1.0 / (4 * terms.pb * np.sin(t / 2))).astype(f32)
            self._half = f32(t / 2)
            # per frame: x = s flux inv - offset inv
            self._gain = (terms.flux * self._inv.astype(np.float64)).astype(f32)
            self._shift = (self._offset.astype(np.float64) * self._inv).astype(f32)
        else:
            # a phi^2 + q phi + c = 0, c = offset - 2 PB (1 - cos t) - I
            self._a = (terms.pb * (1 - np.cos(t))).astype(f32)
            self._q = (2 * terms.pb * np.sin(t)).astype(f32)
            self._c0 = (self._offset - 2 * terms.pb * (1 - np.cos(t))).astype(f32)
            # per frame: phi = (sqrt(disc0 + 4 a flux s) - q) / (2 a)
            self._gain = (4 * self._a.astype(np.float64) * terms.flux).astype(f32)
            self._disc0 = (self._q.astype(np.float64) ** 2 - 4 * self._a * self._c0.astype(np.float64)).astype(f32)
            self._inv_two_a = (1 / (2 * self._a.astype(np.float64))).astype(f32)
        self._x = np.empty(terms.clear.size, f32)
        self._out = np.empty(terms.clear.size, f32)

    def apply(self, s: np.ndarray, norm: float = 1.0) -> np.ndarray:
        """Phase [rad] of the valid pixels for the intensity ``s`` whose mean ``norm`` scales to 1 (a view, reused).

        ``norm`` lets the RTC hand over bias-subtracted pixels and their normalisation without scaling them first.
        """
        x, out = self._x, self._out
        np.multiply(s, np.float32(norm), out=x)
        x *= self._gain
        if self.kind is ReconstructorKind.arcsin:
            x -= self._shift
            np.clip(x, -1.0, 1.0, out=x)
            np.arcsin(x, out=out)
            out += self._half
            return out
        # discriminant q^2 - 4 a c with c = c0 - I: q^2 - 4 a c0 + 4 a I
        x += self._disc0
        np.maximum(x, 0.0, out=x)
        np.sqrt(x, out=x)
        x -= self._q
        np.multiply(x, self._inv_two_a, out=out)
        return out

    def derivative(self, s: np.ndarray) -> np.ndarray:
        """d phase / d s at ``s`` (float64), for the interaction matrix in phase units."""
        n = np.asarray(s, np.float64) * float(self._scale)
        if self.kind is ReconstructorKind.arcsin:
            x = (n - self._offset) * self._inv
            if np.any(np.abs(x) >= 0.999):
                raise ValueError("the reference lies outside the arcsin reconstructor's range on some pixels")
            return float(self._scale) * self._inv / np.sqrt(1 - x * x)
        disc = self._q.astype(np.float64) ** 2 - 4 * self._a * (self._c0 - n)
        if np.any(disc <= 0):
            raise ValueError("the reference lies outside the second-order reconstructor's range on some pixels")
        return float(self._scale) / np.sqrt(disc)


def pixel_phase(kind: ReconstructorKind | str, terms: ZwfsTerms | None) -> PixelPhase | None:
    """The transform of ``kind`` (None for the linear reconstructor); the terms are required otherwise."""
    kind = ReconstructorKind(kind)
    if kind is ReconstructorKind.linear:
        return None
    if terms is None:
        raise ValueError(f"reconstructor {kind.value!r} needs the ZWFS model's terms (it applies to the ZWFS only)")
    return PixelPhase(kind, terms)
