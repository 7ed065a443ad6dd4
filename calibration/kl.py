"""Karhunen-Loeve modal basis of a deformable mirror by double diagonalisation.

1. Geometric diagonalisation: the influence functions B (pixels x actuators)
   are orthonormalised on the pupil, ``Phi = B M1`` with ``Phi.T Phi / n = I``.
2. Piston removal: the piston direction of that space is projected out, so
   every remaining mode has exactly zero mean on the pupil.
3. Statistical diagonalisation: the von Karman phase covariance projected on
   the orthonormal modes is diagonalised; modes are sorted by decreasing
   variance.

The result is the modes-to-commands matrix ``m2c`` (actuators x modes); the
modes ``B @ m2c`` are orthonormal on the pupil (unit RMS, zero mean).
"""
from __future__ import annotations

from dataclasses import dataclass
from math import gamma

import numpy as np


def von_karman_covariance(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase covariance (rad^2 at the r0 wavelength) at separations ``r_m``.

    B(r) = c (L0/r0)^(5/3) x^(5/6) K_5/6(x), x = 2 pi r / L0, with
    c = (24/5 Gamma(6/5))^(5/6) Gamma(11/6) / (2^(5/6) pi^(8/3)).
    """
    from scipy.special import kv  # scipy.special loads here, not in every process that imports this module

    c = (24 / 5 * gamma(6 / 5)) ** (5 / 6) * gamma(11 / 6) / (2 ** (5 / 6) * np.pi ** (8 / 3))
    x = 2 * np.pi * np.asarray(r_m, dtype=np.float64) / L0_m
    out = np.empty_like(x)
    small = x < 1e-10
    out[small] = 2 ** (-1 / 6) * gamma(5 / 6)
    out[~small] = x[~small] ** (5 / 6) * kv(5 / 6, x[~small])
    return c * (L0_m / r0_m) ** (5 / 3) * out


def pupil_covariance(
    pupil_mask: np.ndarray, pixel_scale_m: float, r0_m: float, L0_m: float
) -> np.ndarray:
    """Von Karman covariance matrix between the pupil pixels of a regular grid.

    The grid is regular, so the covariance depends only on the integer offset
    between two pixels: it is tabulated once on the (2n-1)^2 offsets.
    """
    n = pupil_mask.shape[0]
    iy, ix = np.nonzero(pupil_mask)
    off = np.arange(-(n - 1), n) * pixel_scale_m
    table = von_karman_covariance(np.hypot(off[:, None], off[None, :]), r0_m, L0_m)
    return table[(iy[:, None] - iy[None, :]) + n - 1, (ix[:, None] - ix[None, :]) + n - 1]


@dataclass(frozen=True)
class KLBasis:
    """A KL basis: ``m2c`` (n_act x n_modes) and each mode's variance (sorted, decreasing)."""

    m2c: np.ndarray
    variance: np.ndarray

    @property
    def n_modes(self) -> int:
        return self.m2c.shape[1]


def make_kl_basis(
    influence: np.ndarray,
    pupil_mask: np.ndarray,
    pixel_scale_m: float,
    r0_m: float = 0.144,
    L0_m: float = 25.0,
    n_modes: int | None = None,
) -> KLBasis:
    """KL basis of a DM by double diagonalisation (see module docstring).

    Parameters
    ----------
    influence : ndarray (n_px, n_act)
        Influence functions on the pupil pixels (any units: modes are
        normalised to unit RMS of that unit per unit modal coefficient).
    pupil_mask : ndarray of bool (n, n)
        The pupil pixels of the regular grid the influence rows are sampled on
        (row order = ``np.nonzero(mask)`` order).
    pixel_scale_m : float
        Pixel size in metres (sets the L0/D ratio of the covariance).
    r0_m, L0_m : float
        Fried parameter and outer scale; only L0/D changes the modes.
    n_modes : int, optional
        Number of modes to keep (default: all, i.e. n_act - 1).
    """
    n_px, n_act = influence.shape
    gram = influence.T @ influence / n_px
    s, u = np.linalg.eigh(gram)
    if s.min() <= s.max() * 1e-12:
        raise ValueError("influence functions are linearly dependent on the pupil")
    m1 = u / np.sqrt(s)  # Phi = B m1 orthonormal
    phi = influence @ m1
    alpha = phi.mean(axis=0)  # piston direction in the orthonormal space
    alpha /= np.linalg.norm(alpha)
    q, _ = np.linalg.qr(np.eye(n_act) - np.outer(alpha, alpha))
    q = q[:, : n_act - 1]
    # the QR of a rank-(n-1) projector: keep the columns orthogonal to alpha
    q -= np.outer(alpha, alpha @ q)
    q, _ = np.linalg.qr(q)
    cov = pupil_covariance(pupil_mask, pixel_scale_m, r0_m, L0_m)
    phi_q = phi @ q
    c_modal = phi_q.T @ (cov @ phi_q) / n_px**2
    var, v = np.linalg.eigh(c_modal)
    order = np.argsort(var)[::-1]
    var, v = var[order], v[:, order]
    m2c = m1 @ q @ v
    keep = n_act - 1 if n_modes is None else n_modes
    if keep > n_act - 1:
        raise ValueError(f"n_modes={keep} exceeds the {n_act - 1} modes this DM supports")
    return KLBasis(m2c=m2c[:, :keep], variance=var[:keep])
