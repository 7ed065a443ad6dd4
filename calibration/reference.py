"""Reference signals of the loop.

- ``zwfs-flat``: a flat (uniform) normalised intensity over the valid
  pixels. The loop drives the ZWFS image to uniform intensity, which is not
  the zero-aberration image (Eq. 2), so it leaves a static aberration, but
  keeps the sensor where its response is most uniform (paper, App. A.4).
- ``dm-flat``: the sensor's image of a flat wavefront (Eq. 2 for the ZWFS),
  i.e. what a perfectly flattened bench would show; the loop then converges
  to zero aberration at the sensor.
"""
from __future__ import annotations

from enum import Enum

import numpy as np


class ReferenceKind(str, Enum):
    zwfs_flat = "zwfs-flat"
    dm_flat = "dm-flat"


def flat_intensity_reference(n_valid: int) -> np.ndarray:
    """ZWFS-flat reference: uniform unit intensity (frames are normalised to unit mean)."""
    return np.ones(n_valid)


def normalised(valid_values: np.ndarray) -> np.ndarray:
    """Valid-pixel values scaled to unit mean."""
    v = np.asarray(valid_values, dtype=np.float64)
    return v / v.mean()
