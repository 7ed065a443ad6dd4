"""Interaction matrices: Hadamard and zonal push-pull pokes, modal IM.

A measurement goes through the device interface only: ``measure(commands)``
returns the normalised WFS signal (valid pixels, unit mean) for DM commands,
so the same code calibrates the in-process bench and the distributed one.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

Measure = Callable[[np.ndarray], np.ndarray]


def hadamard_patterns(n_act: int) -> np.ndarray:
    """Hadamard poke patterns (n_patterns, n_act): rows of H_N restricted to n_act columns.

    N is the next power of two >= n_act; the columns are orthogonal,
    ``P.T @ P = N I``, so the zonal IM is recovered exactly from the
    pattern IM (Kasper et al. 2004).
    """
    from scipy.linalg import hadamard  # scipy.linalg loads for a calibration, not in every node

    n = 1 << int(np.ceil(np.log2(n_act)))
    return hadamard(n)[:, :n_act].astype(np.float64)


def push_pull(measure: Measure, flat: np.ndarray, pokes: np.ndarray, amplitude: float,
              progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Signals (n_signal, n_pokes) per unit command for each poke row, by push-pull.

    s_k = (measure(flat + a p_k) - measure(flat - a p_k)) / (2 a)
    """
    cols = []
    for k, p in enumerate(pokes):
        cols.append((measure(flat + amplitude * p) - measure(flat - amplitude * p)) / (2 * amplitude))
        if progress is not None:
            progress(k + 1, len(pokes))
    return np.stack(cols, axis=1)


def hadamard_im(measure: Measure, flat: np.ndarray, amplitude: float,
                progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Zonal IM (n_signal, n_act) measured with Hadamard push-pull patterns."""
    patterns = hadamard_patterns(flat.size)
    s = push_pull(measure, flat, patterns, amplitude, progress)
    return s @ patterns / patterns.shape[0]


def zonal_im(measure: Measure, flat: np.ndarray, amplitude: float,
             progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Zonal IM by poking one actuator at a time (reference method)."""
    return push_pull(measure, flat, np.eye(flat.size), amplitude, progress)


def modal_im(zonal: np.ndarray, m2c: np.ndarray) -> np.ndarray:
    """Modal IM (n_signal, n_modes) = zonal IM @ M2C (linear regime)."""
    return zonal @ m2c
