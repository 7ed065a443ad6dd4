"""Figures in the style of the paper, as pure functions of plain arrays.

Every function takes arrays (no experiment objects), draws one figure with
matplotlib's object-oriented API (no pyplot, so no global state and no
display: the Agg canvas renders it), writes a PNG and returns its path.
Colours follow the paper: open loop blue (C0, dashed in profiles), closed
loop orange (C1, solid), no-turbulence floor black dotted, the focal-mask
area (r < 2 lambda/D) shaded grey. Time and frequency are bench time.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import LogNorm
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
from matplotlib.figure import Figure

OL_COLOUR, CL_COLOUR = "C0", "C1"
FPM_RADIUS_LOD = 2.0  # the 4 lambda/D opaque focal mask
DPI = 110


@dataclass(frozen=True)
class ProfilePair:
    """Open- and closed-loop azimuthal profiles of one configuration (contrast vs lambda/D)."""

    label: str
    sep_lod: np.ndarray
    ol: np.ndarray
    cl: np.ndarray


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    return path


def _shade_mask(ax: Axes, mask_lod: float = FPM_RADIUS_LOD) -> None:
    ax.axvspan(0.0, mask_lod, facecolor="0.85", edgecolor="0.4", hatch="//", linestyle="--", zorder=0)


def _sci_label(y: float, _pos=None) -> str:
    """``2×10⁻⁴`` style tick label."""
    if y <= 0:
        return ""
    e = int(np.floor(np.log10(y) + 1e-9))
    m = y / 10.0**e
    return f"$10^{{{e}}}$" if abs(m - 1) < 1e-6 else f"${m:.0f}\\times10^{{{e}}}$"


def _plain_log_y(ax: Axes) -> None:
    """Log y ticks at 1, 2 and 5 per decade, labelled; unlabelled minor ticks (none crowd a narrow range)."""
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(_sci_label))
    ax.yaxis.set_minor_formatter(NullFormatter())


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Sliding average over ``width`` samples (same length; edges averaged over what exists)."""
    x = np.asarray(x, dtype=float)
    if width <= 1 or x.size < 2:
        return x.copy()
    kernel = np.ones(width)
    return np.convolve(x, kernel, "same") / np.convolve(np.ones_like(x), kernel, "same")


def plot_residual_timeseries(t_s: np.ndarray, wfe: np.ndarray, modes: Mapping[int, np.ndarray],
                             t_close_s: float | None, path: str | Path, offset: float | None = None) -> Path:
    """Residual WFE across the open -> closed transition (paper Fig. 4).

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Bench time of each loop frame [s].
    wfe : ndarray, shape (n,)
        Total residual (quadratic sum over modes) [V, normalised DM command].
    modes : mapping of int to ndarray, shape (n,)
        A few per-mode residual series [V], keyed by 1-based mode number;
        drawn vertically offset for readability.
    t_close_s : float or None
        Bench time of the loop closing (dashed vertical line).
    offset : float, optional
        Vertical spacing of the mode series [V]; default 4 times their largest OL std.
    """
    fig = Figure(figsize=(8, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    if offset is None:
        offset = 4 * max((float(np.std(s)) for s in modes.values()), default=1.0) or 1.0
    for i, (number, series) in enumerate(modes.items()):
        top.plot(t_s, np.asarray(series) + i * offset, lw=0.6, label=f"mode {number}")
    top.set_ylabel("modal residual + offset [V]")
    top.legend(loc="upper right", fontsize="small", ncol=min(len(modes), 5))
    bottom.plot(t_s, wfe, color="k", lw=0.6)
    bottom.set_ylabel("total residual WFE [V]")
    bottom.set_xlabel("bench time [s]")
    for ax in (top, bottom):
        if t_close_s is not None:
            ax.axvline(t_close_s, color="k", ls="--", lw=1)
        ax.grid(alpha=0.3)
    top.set_title("residual wavefront error: open loop (left) -> closed loop (right)")
    return _save(fig, path)


def plot_modal_sigma(sigma_ol: np.ndarray, sigma_cl: np.ndarray, path: str | Path) -> Path:
    """Per-mode temporal std in OL and CL (log y) and their ratio below (paper Fig. 5).

    Parameters
    ----------
    sigma_ol, sigma_cl : ndarray, shape (n_modes,)
        Temporal standard deviation of each mode's residual [V].
    """
    fig = Figure(figsize=(8, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    k = np.arange(1, len(sigma_ol) + 1)
    top.semilogy(k, sigma_ol, ".", ms=3, color=OL_COLOUR, label="open loop")
    top.semilogy(k, sigma_cl, ".", ms=3, color=CL_COLOUR, label="closed loop")
    top.set_ylabel("temporal σ [V]")
    top.legend()
    bottom.plot(k, np.asarray(sigma_ol) / np.asarray(sigma_cl), ".", ms=3, color="k")
    bottom.set_ylabel("gain σ_OL / σ_CL")
    bottom.set_xlabel("KL mode")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_psd(freq_hz: np.ndarray, psd_ol: np.ndarray, psd_cl: np.ndarray, path: str | Path,
             smooth_bins: int = 9) -> Path:
    """Temporal PSD in OL and CL with the smoothed reduction PSD_OL / PSD_CL below (paper Fig. 6).

    Parameters
    ----------
    freq_hz : ndarray
        Frequencies [Hz, bench time]; the zero frequency is not drawn.
    psd_ol, psd_cl : ndarray
        PSD of the residual [V^2 / Hz].
    smooth_bins : int
        Width of the sliding average applied to the reduction curve.
    """
    f = np.asarray(freq_hz)
    ok = f > 0
    fig = Figure(figsize=(8, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.loglog(f[ok], psd_ol[ok], color=OL_COLOUR, label="open loop")
    top.loglog(f[ok], psd_cl[ok], color=CL_COLOUR, label="closed loop")
    top.set_ylabel("PSD [V² / Hz]")
    top.legend()
    ratio = np.asarray(psd_ol)[ok] / np.asarray(psd_cl)[ok]
    bottom.loglog(f[ok], ratio, color="0.75", lw=0.6, label="raw")
    bottom.loglog(f[ok], smooth(ratio, smooth_bins), color="k", label=f"sliding average ({smooth_bins} bins)")
    bottom.axhline(1.0, color="k", ls=":", lw=0.8)
    bottom.set_ylabel("reduction PSD_OL / PSD_CL")
    bottom.set_xlabel("temporal frequency [Hz, bench time]")
    bottom.legend(fontsize="small")
    for ax in (top, bottom):
        ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def image_half_width_lod(radius_lod: np.ndarray) -> float:
    """Half-width [lambda/D] of a square image from its radius map (centre at (n-1)/2)."""
    n = radius_lod.shape[0]
    scale = float(radius_lod[0, 0]) * np.sqrt(2) / (n - 1) if n > 1 else 1.0
    return n / 2 * scale


def plot_images(image_ol: np.ndarray, image_cl: np.ndarray, radius_lod: np.ndarray, path: str | Path,
                dynamic_range: float = 1e4) -> Path:
    """OL and CL coronagraphic images side by side, log scale, axes in lambda/D (paper Fig. 7 top).

    Parameters
    ----------
    image_ol, image_cl : ndarray, shape (n, n)
        Images in contrast units (normalised to the non-coronagraphic peak).
    radius_lod : ndarray, shape (n, n)
        Separation of each pixel [lambda/D].
    dynamic_range : float
        Colour scale from max / dynamic_range to max, shared by both images.
    """
    h = image_half_width_lod(radius_lod)
    vmax = float(max(image_ol.max(), image_cl.max()))
    norm = LogNorm(vmin=vmax / dynamic_range, vmax=vmax)
    fig = Figure(figsize=(10, 4.6))
    axes = fig.subplots(1, 2)
    for ax, img, title in zip(axes, (image_ol, image_cl), ("open loop", "closed loop")):
        shown = ax.imshow(np.clip(img, vmax / dynamic_range, None), norm=norm, cmap="inferno", origin="lower",
                          extent=(-h, h, -h, h))
        ax.set_title(title)
        ax.set_xlabel("x [λ/D]")
    axes[0].set_ylabel("y [λ/D]")
    fig.colorbar(shown, ax=list(axes), label="contrast", shrink=0.9)
    return _save(fig, path)


def plot_contrast_profiles(sep_lod: np.ndarray, ol: np.ndarray, cl: np.ndarray, path: str | Path,
                           floor: np.ndarray | None = None, max_lod: float | None = None) -> Path:
    """Azimuthal contrast profiles: OL dashed, CL solid, floor dotted, mask area shaded (paper Fig. 7 middle).

    Parameters
    ----------
    sep_lod : ndarray
        Bin-centre separations [lambda/D].
    ol, cl : ndarray
        Mean contrast per bin, open and closed loop.
    floor : ndarray, optional
        Profile without turbulence on the SLM (the contrast floor).
    max_lod : float, optional
        Right edge of the plot [lambda/D].
    """
    fig = Figure(figsize=(8, 4.5))
    ax = fig.subplots()
    _shade_mask(ax)
    ax.semilogy(sep_lod, ol, "--", color=OL_COLOUR, label="open loop")
    ax.semilogy(sep_lod, cl, "-", color=CL_COLOUR, label="closed loop")
    if floor is not None:
        ax.semilogy(sep_lod, floor, ":", color="k", label="no turbulence")
    ax.set_xlim(0, max_lod if max_lod is not None else float(np.max(sep_lod)))
    ax.set_xlabel("separation [λ/D]")
    ax.set_ylabel("normalised intensity")
    _plain_log_y(ax)
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_contrast_gain(sep_lod: np.ndarray, gain: np.ndarray, path: str | Path,
                       max_lod: float | None = None) -> Path:
    """Contrast gain OL / CL against separation (paper Fig. 7 bottom)."""
    fig = Figure(figsize=(8, 3.2))
    ax = fig.subplots()
    _shade_mask(ax)
    ax.plot(sep_lod, gain, color="k")
    ax.axhline(1.0, color="k", ls=":", lw=0.8)
    ax.set_xlim(0, max_lod if max_lod is not None else float(np.max(sep_lod)))
    ax.set_xlabel("separation [λ/D]")
    ax.set_ylabel("contrast gain OL / CL")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_campaign(pairs: Sequence[ProfilePair], path: str | Path, title: str = "",
                  max_lod: float | None = None) -> Path:
    """Several configurations on one axes, OL dashed / CL solid per colour, their gains below (paper Figs. 8-15).

    Parameters
    ----------
    pairs : sequence of ProfilePair
        One entry per configuration (its label goes in the legend).
    title : str
        Figure title (the campaign).
    """
    fig = Figure(figsize=(8, 7))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    for ax in (top, bottom):
        _shade_mask(ax)
        ax.grid(alpha=0.3, which="both")
    for i, p in enumerate(pairs):
        colour = f"C{i % 10}"
        top.semilogy(p.sep_lod, p.ol, "--", color=colour, lw=1)
        top.semilogy(p.sep_lod, p.cl, "-", color=colour, lw=1.3, label=p.label)
        bottom.plot(p.sep_lod, np.asarray(p.ol) / np.asarray(p.cl), color=colour, label=p.label)
    top.plot([], [], "k--", label="open loop")
    top.plot([], [], "k-", label="closed loop")
    top.legend(fontsize="small", ncol=2)
    top.set_ylabel("normalised intensity")
    _plain_log_y(top)
    top.set_title(title)
    bottom.axhline(1.0, color="k", ls=":", lw=0.8)
    bottom.set_ylabel("contrast gain OL / CL")
    bottom.set_xlabel("separation [λ/D]")
    xmax = max_lod if max_lod is not None else max(float(np.max(p.sep_lod)) for p in pairs)
    bottom.set_xlim(0, xmax)
    return _save(fig, path)


def plot_gain_scan(scans: Mapping[str, tuple[np.ndarray, np.ndarray]], chosen: Mapping[str, float],
                   path: str | Path, ylabel: str = "CL contrast at 5 λ/D") -> Path:
    """Figure of merit against loop gain for each sensor, the chosen gain marked.

    Parameters
    ----------
    scans : mapping of label to (gains, values)
        The scanned integrator gains and the figure of merit at each.
    chosen : mapping of label to float
        The gain picked for each label.
    """
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for i, (label, (gains, values)) in enumerate(scans.items()):
        colour = f"C{i % 10}"
        ax.semilogy(gains, values, "o-", color=colour, label=label)
        if label in chosen:
            ax.axvline(chosen[label], color=colour, ls="--", lw=0.8)
    ax.set_xscale("log")
    grid = sorted({float(g) for gains, _ in scans.values() for g in gains})
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xticks(grid, [f"{g:g}" for g in grid])
    _plain_log_y(ax)
    ax.set_xlabel("integrator gain")
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)
