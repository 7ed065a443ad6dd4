"""The interaction and command matrices as the frame paths use them: int8 storage and compiled MVMs.

Shared by the WFS camera's linear model (``devices.linear_camera``) and the RTC (``rtc.kernels``);
no I/O, no state.

The per-frame matrix-vector products of the bench (the WFS camera's linear
model, the RTC's command matrix) stream a 492 x 1018 float32 matrix, 2 MB,
on every frame; stored as int8 rows with a float32 scale each it is 0.5 MB,
which stays in a 512 kB-per-core L2 far better (docs/performance.md).
"""
from __future__ import annotations

import numpy as np
from numba import njit

INT8_MAX = 127.0
# the only fast-math licence the sums need: reordering (SIMD); NaN and infinity keep their meaning
REASSOCIATE = {"reassoc", "contract"}


def quantise_rows(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``matrix`` as int8 rows and their float32 scales: ``matrix[r] ~= q[r] * scale[r]``."""
    m = np.asarray(matrix, dtype=np.float64)
    peak = np.abs(m).max(axis=1)
    scale = np.where(peak > 0, peak / INT8_MAX, 1.0)
    q = np.clip(np.rint(m / scale[:, None]), -INT8_MAX, INT8_MAX).astype(np.int8)
    return np.ascontiguousarray(q), scale.astype(np.float32)


@njit(nogil=True, cache=True, fastmath=REASSOCIATE)
def _rows4(m: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
    """``y = m v`` accumulated in float32 (``m`` float32 or int8, widened), four rows per pass over ``v``.

    Each element of ``v`` is loaded once for four rows: as fast as BLAS sgemv at the bench's size.
    """
    n_rows, n_cols = m.shape
    r = 0
    while r + 4 <= n_rows:
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        a3 = np.float32(0.0)
        for j in range(n_cols):
            x = v[j]
            a0 += np.float32(m[r, j]) * x
            a1 += np.float32(m[r + 1, j]) * x
            a2 += np.float32(m[r + 2, j]) * x
            a3 += np.float32(m[r + 3, j]) * x
        y[r] = a0
        y[r + 1] = a1
        y[r + 2] = a2
        y[r + 3] = a3
        r += 4
    while r < n_rows:
        acc = np.float32(0.0)
        for j in range(n_cols):
            acc += np.float32(m[r, j]) * v[j]
        y[r] = acc
        r += 1


@njit(nogil=True, cache=True)
def mvm_f32(m: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
    """``y = m v`` for a float32 ``m``, accumulated in float32.

    Not BLAS: ``np.dot`` in a numba kernel calls SciPy's own OpenBLAS, whose threads (two unless
    ``OPENBLAS_NUM_THREADS`` says otherwise; threadpoolctl does not see a library loaded after it)
    spin after each call and took the CPU from NumPy's: the in-process loop step went from 1.4 to
    8 ms. This loop is single-threaded by construction.
    """
    _rows4(m, v, y)


@njit(nogil=True, cache=True)
def mvm_int8(q: np.ndarray, scale: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
    """``y = diag(scale) q v``: int8 rows ``q`` widened to float32, accumulated in float32, then scaled."""
    _rows4(q, v, y)
    for r in range(y.size):
        y[r] *= scale[r]
