"""Frames to PNG for the monitor page: colour maps, scaling and a tiny PNG encoder (pure).

* WFS frame (detector counts): linear, min..max of the frame;
* DM state (24x24 map of normalised commands, absent actuators 0): linear
  over the present actuators' 1st to 99th percentiles, absent ones grey;
* science image (contrast): log10, the top ``SCI_DECADES`` decades below the peak;
* SLM phase (OPD, nm): linear and symmetric about 0, to the 99th percentile of
  its magnitude over the pupil (a few edge pixels would wash the rest out), outside grey.

Each comes with its value range and units, which the page writes beside a
colour bar of the same map (:func:`colorbar`).

Images are enlarged by an integer factor (nearest neighbour) so that pixels
stay square in any browser.
"""
from __future__ import annotations

import struct
import zlib
from functools import lru_cache

import numpy as np

SCI_DECADES = 5.0
UNITS = {"wfs": "ADU", "dm": "normalised command (0..1 = 0..200 V)", "sci": "log10 contrast", "slm": "OPD [nm]"}
CMAPS = {"wfs": "viridis", "dm": "RdBu_r", "sci": "inferno", "slm": "RdBu_r"}
TARGET_PX = 256
ABSENT_RGB = (64, 64, 64)


@lru_cache(maxsize=8)
def colormap(name: str) -> np.ndarray:
    """256 x 3 uint8 lookup table of a matplotlib colour map."""
    import matplotlib

    return (matplotlib.colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (h, w, 3) uint8 image (8-bit RGB, no filtering, zlib level 6)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width, channels = rgb.shape
    if channels != 3:
        raise ValueError(f"expected an RGB image, got {channels} channels")
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rgb.reshape(height, width * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + chunk(b"IEND", b""))


def scale(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Indices 0..255 of ``values`` on [vmin, vmax] (a flat range maps to the middle)."""
    if not vmax > vmin:
        return np.full(values.shape, 128, np.uint8)
    return np.clip((values - vmin) / (vmax - vmin) * 255.0, 0, 255).astype(np.uint8)


def enlarge(rgb: np.ndarray, target_px: int = TARGET_PX) -> np.ndarray:
    """Nearest-neighbour enlargement by the integer factor that brings the long side near ``target_px``."""
    factor = max(1, int(round(target_px / max(rgb.shape[:2]))))
    return np.repeat(np.repeat(rgb, factor, axis=0), factor, axis=1)


def render(name: str, array: np.ndarray) -> tuple[bytes, dict[str, float]]:
    """PNG bytes of a monitor frame and the value range shown.

    Parameters
    ----------
    name : {"wfs", "dm", "sci"}
        Which frame (selects scaling and colour map, see module docstring).
    array : ndarray, 2-D
        The frame as received.

    Returns
    -------
    png : bytes
    info : dict
        ``vmin``, ``vmax`` (in the frame's units; log10 contrast for ``sci``) and ``scale``.
    """
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D frame, got shape {a.shape}")
    finite = np.isfinite(a)
    if name == "sci":
        a = np.log10(np.clip(np.where(finite, a, 0.0), 1e-12, None))
        vmax = float(a.max())
        vmin, kind = vmax - SCI_DECADES, "log10"
        present = np.ones(a.shape, bool)
    elif name == "dm":
        present = finite & (a != 0.0)
        vals = a[present]
        vmin, vmax = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
        kind = "linear"
    elif name == "wfs":
        present = finite
        vals = a[present]
        vmin, vmax = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
        kind = "linear"
    elif name == "slm":
        present = finite & (a != 0.0)
        vals = a[present]
        vmax = float(np.percentile(np.abs(vals), 99)) if vals.size else 1.0
        vmin, kind = -vmax, "linear"
    else:
        raise ValueError(f"unknown frame {name!r}")
    rgb = colormap(CMAPS[name])[scale(np.where(present, a, vmin), vmin, vmax)]
    rgb[~present] = ABSENT_RGB
    return encode_png(enlarge(rgb)), {"vmin": vmin, "vmax": vmax, "scale": kind, "units": UNITS[name]}


@lru_cache(maxsize=8)
def colorbar(name: str, height: int = 256, width: int = 14) -> bytes:
    """PNG of the colour bar of frame ``name``: its map from the top (vmax) to the bottom (vmin)."""
    if name not in CMAPS:
        raise ValueError(f"unknown frame {name!r}")
    ramp = np.linspace(255, 0, height).astype(np.uint8)
    return encode_png(np.repeat(colormap(CMAPS[name])[ramp][:, None, :], width, axis=1))
