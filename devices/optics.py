"""Pupil geometry and matrix Fourier transforms (MFT).

The MFT (Soummer et al. 2007) computes a sampled Fourier transform between a
pupil grid and a focal grid of arbitrary extent and sampling with two matrix
products. The matrices are precomputed once; a transform is then
``A @ E @ B``. Focal coordinates are in units of lambda/D, pupil coordinates in
units of the pupil diameter D.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


def pupil_coordinates(n_pix: int) -> np.ndarray:
    """Pixel-centre coordinates across a pupil sampled with ``n_pix`` pixels.

    Returns coordinates in units of the pupil diameter, centred on zero,
    spanning [-0.5 + 0.5/n, 0.5 - 0.5/n].
    """
    return (np.arange(n_pix) - (n_pix - 1) / 2) / n_pix


def circular_pupil(n_pix: int, obstruction: float = 0.0) -> np.ndarray:
    """Binary disc (optionally annular) pupil of diameter ``n_pix`` pixels.

    A pixel is inside when its centre is inside the disc. With 36 pixels this
    gives the 1018 valid pixels of the GHOST WFS camera.

    Parameters
    ----------
    n_pix : int
        Pixels across the pupil diameter (grid is n_pix x n_pix).
    obstruction : float
        Central obstruction diameter as a fraction of D.
    """
    x = pupil_coordinates(n_pix)
    r = np.hypot(x[None, :], x[:, None])
    pupil = r <= 0.5
    if obstruction > 0:
        pupil &= r >= obstruction / 2
    return pupil.astype(np.float64)


def focal_coordinates(n_pix: int, extent_lod: float) -> np.ndarray:
    """Pixel-centre coordinates of a focal grid in lambda/D."""
    return (np.arange(n_pix) - (n_pix - 1) / 2) * (extent_lod / n_pix)


@dataclass(frozen=True)
class MFT:
    """Precomputed matrix Fourier transform pupil <-> focal plane.

    Parameters
    ----------
    n_pupil : int
        Pupil grid size (pixels across D).
    n_focal : int
        Focal grid size (pixels).
    extent_lod : float
        Full width of the focal grid in lambda/D.
    dtype : numpy dtype
        complex128 or complex64.

    Notes
    -----
    ``forward`` is normalised so that a uniform pupil of unit amplitude gives
    a focal field whose squared modulus integrates (over the full plane) to
    the pupil's energy: with focal pixel area ``(extent/n)^2`` in (lambda/D)^2
    and pupil pixel area ``1/n_pupil^2`` in D^2, the continuous transform
    ``E_f(u) = int E_p(x) exp(-2 i pi u.x) dx`` is sampled exactly.
    ``backward`` is the adjoint continuous transform, so
    ``backward(forward(E))`` over an infinite focal plane would return E.
    """

    n_pupil: int
    n_focal: int
    extent_lod: float
    dtype: type = np.complex128
    #: pupil pixels ``lo:hi`` of each axis outside which every field ``forward`` is given is zero (None: all):
    #: the products then skip the rest (the same sums, a smaller product)
    window: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        lo, hi = (0, self.n_pupil) if self.window is None else self.window
        if not 0 <= lo < hi <= self.n_pupil:
            raise ValueError(f"window {self.window} outside 0..{self.n_pupil}")
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", hi)
        x = pupil_coordinates(self.n_pupil)[lo:hi]
        u = focal_coordinates(self.n_focal, self.extent_lod)
        dx = 1.0 / self.n_pupil
        du = self.extent_lod / self.n_focal
        fwd = np.exp(-2j * np.pi * np.outer(u, x)) * dx
        bwd = np.exp(2j * np.pi * np.outer(x, u)) * du
        object.__setattr__(self, "_fwd", fwd.astype(self.dtype))
        object.__setattr__(self, "_fwd_t", np.ascontiguousarray(fwd.T).astype(self.dtype))
        object.__setattr__(self, "_bwd", bwd.astype(self.dtype))
        object.__setattr__(self, "_bwd_t", np.ascontiguousarray(bwd.T).astype(self.dtype))

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Pupil field (n_pupil, n_pupil) -> focal field (n_focal, n_focal)."""
        if self.window is not None:
            field = field[self._lo:self._hi, self._lo:self._hi]
        return self._fwd @ field @ self._fwd_t

    def backward(self, field: np.ndarray) -> np.ndarray:
        """Focal field (n_focal, n_focal) -> pupil field (n_pupil, n_pupil); zero outside the window."""
        inner = self._bwd @ field @ self._bwd_t
        if self.window is None:
            return inner
        out = np.zeros((self.n_pupil, self.n_pupil), inner.dtype)
        out[self._lo:self._hi, self._lo:self._hi] = inner
        return out

    @property
    def focal_radius_lod(self) -> np.ndarray:
        """Radius of each focal pixel in lambda/D, shape (n_focal, n_focal)."""
        u = focal_coordinates(self.n_focal, self.extent_lod)
        return np.hypot(u[None, :], u[:, None])


@njit(nogil=True, cache=True)
def _bin_sum(image: np.ndarray, factor: int, out: np.ndarray) -> np.ndarray:
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            s = 0.0
            for a in range(i * factor, (i + 1) * factor):
                for b in range(j * factor, (j + 1) * factor):
                    s += image[a, b]
            out[i, j] = s
    return out


@njit(nogil=True, cache=True)
def _bin_intensity(field: np.ndarray, factor: int, out: np.ndarray) -> np.ndarray:
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            s = 0.0
            for a in range(i * factor, (i + 1) * factor):
                for b in range(j * factor, (j + 1) * factor):
                    f = field[a, b]
                    s += f.real * f.real + f.imag * f.imag  # in the field's precision, summed in float64
            out[i, j] = s
    return out


def bin_image(image: np.ndarray, factor: int) -> np.ndarray:
    """Sum ``factor x factor`` blocks of a square image (detector binning)."""
    if factor == 1:
        return image
    n = image.shape[0] // factor
    if image.dtype == np.float64:  # the cameras' images: compiled (numpy's reduction over two short axes is slow)
        return _bin_sum(image, factor, np.empty((n, n)))
    return image[: n * factor, : n * factor].reshape(n, factor, n, factor).sum(axis=(1, 3))


def binned_intensity(field: np.ndarray, factor: int) -> np.ndarray:
    """``bin_image(|field|^2, factor)`` in float64, the squared modulus in the field's own precision."""
    if factor == 1:
        return (field.real**2 + field.imag**2).astype(np.float64)
    n = field.shape[0] // factor
    return _bin_intensity(field, factor, np.empty((n, n)))


def bilinear_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) bilinear interpolation weights between pixel-centred grids spanning the same width.

    A map resamples as ``W @ m @ W.T``; outside the outer pixel centres the edge value is held.
    """
    u = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    i0 = np.clip(np.floor(u).astype(int), 0, n_in - 1)
    i1 = np.clip(i0 + 1, 0, n_in - 1)
    w = np.where(u < 0, 0.0, np.clip(u - np.floor(u), 0.0, 1.0))
    out = np.zeros((n_out, n_in))
    np.add.at(out, (np.arange(n_out), i0), 1 - w)
    np.add.at(out, (np.arange(n_out), i1), w)
    return out
