"""Zernike polynomials (Noll ordering) and seeded static aberrations."""
from __future__ import annotations

from math import factorial

import numpy as np

from devices.optics import pupil_coordinates


def noll_to_nm(j: int) -> tuple[int, int]:
    """Noll index j (1 = piston) -> radial order n and signed azimuthal order m."""
    if j < 1:
        raise ValueError(f"Noll index must be >= 1, got {j}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    k = j - n * (n + 1) // 2 - 1  # 0-based position in the row
    ms = [m for m in range(-n, n + 1, 2)]
    # Noll ordering: |m| increasing; even j -> cosine (m>0), odd j -> sine (m<0)
    abs_m = sorted({abs(m) for m in ms})
    order = []
    for am in abs_m:
        if am == 0:
            order.append(0)
        else:
            order.extend([am, -am])
    m_abs = abs(order[k])
    if m_abs == 0:
        return n, 0
    return n, (m_abs if j % 2 == 0 else -m_abs)


def zernike(j: int, n_pix: int) -> np.ndarray:
    """Noll-normalised Zernike j on an n_pix disc (unit RMS over the disc, 0 outside)."""
    n, m = noll_to_nm(j)
    x = pupil_coordinates(n_pix) * 2
    xx, yy = np.meshgrid(x, x)
    rho = np.hypot(xx, yy)
    theta = np.arctan2(yy, xx)
    radial = np.zeros_like(rho)
    am = abs(m)
    for s in range((n - am) // 2 + 1):
        c = (-1) ** s * factorial(n - s) / (
            factorial(s) * factorial((n + am) // 2 - s) * factorial((n - am) // 2 - s)
        )
        radial += c * rho ** (n - 2 * s)
    if m == 0:
        z = np.sqrt(n + 1) * radial
    elif m > 0:
        z = np.sqrt(2 * (n + 1)) * radial * np.cos(am * theta)
    else:
        z = np.sqrt(2 * (n + 1)) * radial * np.sin(am * theta)
    return np.where(rho <= 1.0, z, 0.0)


def random_static_aberration(
    n_pix: int, rms_nm: float, n_modes: int, rng: np.random.Generator, first: int = 2
) -> np.ndarray:
    """Seeded static OPD map (nm) on Zernikes ``first .. first+n_modes-1``.

    Coefficient variances fall as 1/n^2 with the radial order n (a typical
    polishing/alignment spectrum), then the map is scaled to ``rms_nm`` over
    the pupil exactly.
    """
    mask = zernike(1, n_pix) != 0
    opd = np.zeros((n_pix, n_pix))
    for j in range(first, first + n_modes):
        n, _ = noll_to_nm(j)
        opd += rng.normal() / n * zernike(j, n_pix)
    opd -= opd[mask].mean()
    opd[~mask] = 0.0
    rms = np.sqrt(np.mean(opd[mask] ** 2))
    return opd * (rms_nm / rms) if rms > 0 else opd


def power_law_tail(n_pix: int, low_order_rms_nm: float, n_modes: int, slope: float, rng: np.random.Generator,
                   first: int = 2, oversample: int = 4) -> np.ndarray:
    """The part above Zernike ``first + n_modes - 1`` of a static OPD map (nm) with a power-law PSD.

    A random screen with PSD proportional to f^-``slope`` (f in cycles per pupil, from 1/``oversample``
    c/p to the grid's Nyquist frequency) is scaled so that its projection on Zernikes ``first ..
    first+n_modes-1`` has ``low_order_rms_nm`` RMS over the pupil, and that projection is removed: what
    remains is the mid- and high-frequency continuation of a low-order aberration of that size which a
    modal measurement on those Zernikes (e.g. phase diversity) does not see.
    """
    m = n_pix * oversample
    f = np.fft.fftfreq(m) * n_pix  # cycles per pupil
    fr = np.hypot(f[:, None], f[None, :])
    amp = np.zeros_like(fr)
    amp[fr > 0] = fr[fr > 0] ** (-slope / 2)
    noise = rng.normal(size=(m, m)) + 1j * rng.normal(size=(m, m))
    screen = np.real(np.fft.ifft2(noise * amp))[:n_pix, :n_pix]
    mask = zernike(1, n_pix) != 0
    basis = np.stack([zernike(j, n_pix)[mask] for j in range(first, first + n_modes)], axis=1)
    values = screen[mask] - screen[mask].mean()
    coef, *_ = np.linalg.lstsq(basis, values, rcond=None)
    low = basis @ coef
    scale = low_order_rms_nm / np.sqrt(np.mean(low**2))
    out = np.zeros((n_pix, n_pix))
    out[mask] = (values - low) * scale
    return out
