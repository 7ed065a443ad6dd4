"""Von Karman phase screens and frozen-flow turbulence layers.

A layer is one long periodic strip of von Karman turbulence made by the FFT
method (McGlamery 1976): white complex noise shaped by the square root of the
phase PSD, inverse transformed. The strip is long along the wind (so the
pupil does not revisit the same turbulence for many seconds) and at least
``2 L0`` wide across it. No subharmonics are added: with L0 = 25 m the
von Karman spectrum is flat below 1/L0 = 0.04 m^-1, and a strip >= 2 L0 wide
samples that flat core with several frequency bins in both directions. The
expected structure function of the discrete spectrum is then within 0.5 % of
the von Karman one at 1 to 8 m separation (and 3 % low at 0.2 m, the
unavoidable loss of the turbulence beyond the pixel Nyquist frequency). This
holds for finite L0 only; for L0 >> D add subharmonics instead.

The screen is periodic, so a pupil that reaches the end of the strip wraps
around seamlessly (the turbulence then repeats: ``length_m / wind_ms``
seconds of sky time per period).

Conventions: phase in radians at 500 nm, OPD in nm (achromatic);
r0 = 0.98 lambda / seeing at 500 nm; the wind direction is the direction in
which the turbulence moves (0 deg = +x = increasing column index, 90 deg = +y
= increasing row index).
"""
from __future__ import annotations

from collections.abc import Sequence
from math import gamma

import numpy as np

from calibration.kl import von_karman_covariance

ARCSEC_RAD = np.pi / (180.0 * 3600.0)
SEEING_WAVELENGTH_M = 500e-9
#: von Karman phase PSD constant: (24/5 Gamma(6/5))^(5/6) Gamma(11/6)^2 / (2 pi^(11/3)) ~ 0.0229
VK_PSD_CONSTANT = (24 / 5 * gamma(6 / 5)) ** (5 / 6) * gamma(11 / 6) ** 2 / (2 * np.pi ** (11 / 3))


def fried_parameter_m(seeing_arcsec: float, wavelength_m: float = SEEING_WAVELENGTH_M) -> float:
    """Fried parameter r0 (m) at ``wavelength_m`` for a seeing FWHM given at that wavelength.

    r0 = 0.98 lambda / seeing (seeing in rad); 0.7" at 500 nm gives r0 = 0.144 m.
    """
    if seeing_arcsec <= 0:
        raise ValueError(f"seeing must be > 0 arcsec, got {seeing_arcsec}")
    return 0.98 * wavelength_m / (seeing_arcsec * ARCSEC_RAD)


def von_karman_psd(f_per_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase PSD (rad^2 m^2 at the r0 wavelength): 0.0229 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6)."""
    f = np.asarray(f_per_m, dtype=np.float64)
    return VK_PSD_CONSTANT * r0_m ** (-5 / 3) * (f**2 + 1.0 / L0_m**2) ** (-11 / 6)


def von_karman_structure_function(r_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (B(0) - B(r)) in rad^2 at the r0 wavelength.

    Tends to the Kolmogorov 6.88 (r/r0)^(5/3) for r << L0 and to 2 B(0) for r >> L0.
    """
    r = np.atleast_1d(np.asarray(r_m, dtype=np.float64))
    b0 = von_karman_covariance(np.zeros(1), r0_m, L0_m)[0]
    return 2.0 * (b0 - von_karman_covariance(r, r0_m, L0_m))


def rad_to_nm(phase_rad: np.ndarray, wavelength_m: float = SEEING_WAVELENGTH_M) -> np.ndarray:
    """Phase (rad at ``wavelength_m``) -> optical path difference (nm)."""
    return phase_rad * (wavelength_m * 1e9 / (2 * np.pi))


def make_phase_screen(
    shape: tuple[int, int],
    pixel_scale_m: float,
    r0_m: float,
    L0_m: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Periodic von Karman OPD screen (nm, float64) of ``shape`` pixels by the FFT method.

    Each Fourier bin gets a complex Gaussian coefficient of variance
    PSD(f) df_x df_y (piston bin set to zero); the real part of the inverse
    transform then has the phase variance sum PSD df (r0 at 500 nm, so the
    OPD is achromatic and independent of the sensing wavelength).

    Parameters
    ----------
    shape : (n_rows, n_cols)
        Screen size in pixels; both sides should be >= 2 L0 / pixel_scale_m
        for the low orders to be represented (see module docstring).
    pixel_scale_m : float
        Pixel size (m).
    r0_m, L0_m : float
        Fried parameter at 500 nm and outer scale (m).
    rng : numpy.random.Generator
    """
    from scipy import fft  # scipy loads where screens are made, not in every process importing the configs

    n_rows, n_cols = shape
    f_rows = fft.fftfreq(n_rows, pixel_scale_m)
    f_cols = fft.fftfreq(n_cols, pixel_scale_m)
    f = np.hypot(f_rows[:, None], f_cols[None, :])
    df2 = 1.0 / (n_rows * pixel_scale_m * n_cols * pixel_scale_m)
    amplitude = np.sqrt(von_karman_psd(f, r0_m, L0_m) * df2)
    amplitude[0, 0] = 0.0
    noise = rng.standard_normal((2, n_rows, n_cols))
    coeffs = amplitude * (noise[0] + 1j * noise[1])
    phase = fft.ifft2(coeffs, norm="forward").real  # unnormalised sum of the Fourier series
    return rad_to_nm(phase)


def strip_shape(pixel_scale_m: float, L0_m: float, length_m: float, min_width_px: int) -> tuple[int, int]:
    """(n_rows, n_cols) of a strip ``length_m`` long and max(2 L0, min_width_px) wide, FFT-friendly."""
    from scipy import fft

    n_cols = fft.next_fast_len(int(np.ceil(length_m / pixel_scale_m)))
    n_rows = fft.next_fast_len(max(int(np.ceil(2.0 * L0_m / pixel_scale_m)), min_width_px))
    return n_rows, max(n_cols, n_rows)


class FrozenFlowLayer:
    """A periodic OPD strip translated across the pupil at constant wind (Taylor hypothesis).

    The strip's long axis (columns) is taken along the wind; the pupil grid
    is rotated into the strip frame, which is equivalent to rotating an
    isotropic screen. The value seen at sky pixel (x, y) at time t is
    S(u0 + u - v t / dx, w0 + w) with (u, w) the pupil pixel offsets rotated by
    the wind direction and (u0, w0) a seeded random start.

    Sub-pixel positions are read by cubic B-spline interpolation
    (``scipy.ndimage.map_coordinates``, order 3). The strip is spline
    prefiltered once with periodic boundaries, so each frame costs only a
    16-tap interpolation on the sample points, and
    integer-pixel shifts reproduce the strip samples exactly. A Fourier shift
    would be exact in band but needs a periodic window: shifting a 72-pixel
    pupil window by FFT wraps its edges, and shifting the whole strip costs
    two large FFTs per frame.

    Parameters
    ----------
    screen_nm : ndarray (n_rows, n_cols)
        Periodic OPD strip (nm), long axis along the wind.
    pixel_scale_m : float
        Strip and pupil pixel size (m).
    n_pix : int
        Pupil grid size (pixels across).
    wind_ms : float
        Wind speed (m/s), >= 0.
    wind_dir_deg : float
        Direction in which the turbulence moves (deg, 0 = +x, 90 = +y).
    rng : numpy.random.Generator
        Draws the start offset in the strip.
    mask : ndarray of bool (n_pix, n_pix), optional
        Pixels to sample (default: all); ``sample_nm`` returns them in
        ``np.nonzero(mask)`` order.
    """

    def __init__(
        self,
        screen_nm: np.ndarray,
        pixel_scale_m: float,
        n_pix: int,
        wind_ms: float,
        wind_dir_deg: float,
        rng: np.random.Generator,
        mask: np.ndarray | None = None,
    ) -> None:
        if wind_ms < 0:
            raise ValueError(f"wind speed must be >= 0 m/s, got {wind_ms}")
        self.shape = screen_nm.shape
        self.pixel_scale_m = pixel_scale_m
        self.n_pix = n_pix
        self.wind_ms = wind_ms
        self.wind_dir_deg = wind_dir_deg
        self.mask = np.ones((n_pix, n_pix), bool) if mask is None else np.asarray(mask, dtype=bool)
        from scipy import ndimage

        self._map = ndimage.map_coordinates
        self._coeffs = ndimage.spline_filter(screen_nm, order=3, mode="grid-wrap")
        start = rng.uniform(0.0, 1.0, 2) * np.array(self.shape)
        theta = np.deg2rad(wind_dir_deg)
        rows, cols = np.nonzero(self.mask)
        y = rows - (n_pix - 1) / 2
        x = cols - (n_pix - 1) / 2
        u = x * np.cos(theta) + y * np.sin(theta)
        w = -x * np.sin(theta) + y * np.cos(theta)
        self._base = np.stack([start[0] + w, start[1] + u])  # (row, col) in the strip
        self._coords = self._base.copy()
        self._velocity_px_s = wind_ms / pixel_scale_m

    def sample_nm(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """OPD (nm) on the masked pupil pixels at sky time ``t_s`` (s), shape (n_masked,)."""
        shift = (self._velocity_px_s * t_s) % self.shape[1]
        np.subtract(self._base[1], shift, out=self._coords[1])
        return self._map(
            self._coeffs, self._coords, order=3, mode="grid-wrap", prefilter=False, output=out
        )

    def opd_nm(self, t_s: float) -> np.ndarray:
        """OPD (nm) on the (n_pix, n_pix) pupil grid at sky time ``t_s``; zero outside the mask."""
        frame = np.zeros((self.n_pix, self.n_pix))
        frame[self.mask] = self.sample_nm(t_s)
        return frame


def make_frozen_flow_layer(
    n_pix: int,
    pixel_scale_m: float,
    r0_m: float,
    L0_m: float,
    wind_ms: float,
    wind_dir_deg: float,
    rng: np.random.Generator,
    length_m: float = 400.0,
    mask: np.ndarray | None = None,
) -> FrozenFlowLayer:
    """A frozen-flow layer on a fresh strip ``length_m`` long and >= 2 L0 wide (r0 at 500 nm)."""
    shape = strip_shape(pixel_scale_m, L0_m, length_m, min_width_px=2 * n_pix)
    screen = make_phase_screen(shape, pixel_scale_m, r0_m, L0_m, rng)
    return FrozenFlowLayer(screen, pixel_scale_m, n_pix, wind_ms, wind_dir_deg, rng, mask=mask)


class Atmosphere:
    """Sum of frozen-flow layers weighted by their Cn^2 fractions.

    Every layer is generated with the total r0; a layer carrying a fraction
    f_i of the turbulence integral has r0_i = r0 f_i^(-3/5), i.e. its OPD is
    the full-strength one scaled by sqrt(f_i). Fractions are normalised to 1.

    Parameters
    ----------
    layers : sequence of FrozenFlowLayer
        Layers sharing the pupil grid and mask.
    fractions : sequence of float, optional
        Relative Cn^2 weights (default: equal).
    """

    def __init__(self, layers: Sequence[FrozenFlowLayer], fractions: Sequence[float] | None = None) -> None:
        if not layers:
            raise ValueError("an atmosphere needs at least one layer")
        f = np.ones(len(layers)) if fractions is None else np.asarray(fractions, dtype=np.float64)
        if f.shape != (len(layers),) or np.any(f < 0) or f.sum() <= 0:
            raise ValueError(f"fractions must be {len(layers)} non-negative weights, got {fractions}")
        self.layers = list(layers)
        self.fractions = f / f.sum()
        self._weights = np.sqrt(self.fractions)
        self.mask = self.layers[0].mask
        self.n_pix = self.layers[0].n_pix
        if any(not np.array_equal(layer.mask, self.mask) for layer in self.layers):
            raise ValueError("all layers must sample the same pupil mask")

    def sample_nm(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """Total OPD (nm) on the masked pupil pixels at sky time ``t_s``, optionally into ``out``."""
        total = self.layers[0].sample_nm(t_s, out=out)
        if len(self.layers) > 1:
            total *= self._weights[0]
            for weight, layer in zip(self._weights[1:], self.layers[1:]):
                total += weight * layer.sample_nm(t_s)
        return total

    def opd_nm(self, t_s: float) -> np.ndarray:
        """Total OPD (nm) on the (n_pix, n_pix) grid at sky time ``t_s``; zero outside the mask."""
        frame = np.zeros((self.n_pix, self.n_pix))
        frame[self.mask] = self.sample_nm(t_s)
        return frame
