"""The RTC's compiled frame path: one call from the raw WFS frame to clipped DM commands.

``react`` fuses what ``Pipeline.react`` does for the linear reconstructor
(valid pixels -> flux normalisation and bias -> MVM -> reference ->
leaky integrator -> flat + offset, clipped) into one Numba kernel that
allocates nothing and releases the GIL, so that a WFS frame costs one
pass over its pixels and one over the command matrix. The same kernel runs
in the RTC node and in the in-process lockstep loop, so both runtimes keep
agreeing frame for frame.

The command matrix is stored one of two ways (``loop.matrix``; ``auto``, the
default, picks float32 at loop rates up to the paper's :data:`AUTO_INT8_ABOVE_HZ`,
so that its experiments keep the arithmetic they were measured with, and int8
above, where the matrix's bytes are the largest part of the RTC's frame and
int8 handled more frames at 1 and 5 kHz: docs/performance.md):

* ``float32``: the MVM is a float32 loop four rows at a time
  (``calibration.matrices.mvm_f32``: as fast as BLAS sgemv here, and it brings
  no second BLAS and no BLAS threads into the process);
* ``int8``: each row quantised to int8 with its own float32 scale
  (``max |row| / 127``), accumulated in float32. A quarter of the bytes per
  frame (0.5 MB instead of 2 MB for the default bench), so the matrix can
  stay in a 512 kB L2 cache; the quantisation error is measured in
  docs/performance.md.

No I/O and no Python objects inside the kernels; numba's on-disk cache
(``cache=True``) keeps the compiled code between processes.
"""
from __future__ import annotations

from enum import Enum

import numpy as np
from numba import njit

from calibration.matrices import REASSOCIATE, mvm_f32, mvm_int8, quantise_rows  # noqa: F401 - part of this module's interface


class MatrixStorage(str, Enum):
    """How the frame path stores the command matrix (``loop.matrix``)."""

    float32 = "float32"
    int8 = "int8"
    auto = "auto"


AUTO_INT8_ABOVE_HZ = 350.0  # loop.matrix = auto: int8 above this loop rate (the paper's)


def storage_at(matrix: MatrixStorage, rate_hz: float) -> MatrixStorage:
    """The storage ``matrix`` (``loop.matrix``) means at loop rate ``rate_hz``: float32 or int8."""
    if matrix is MatrixStorage.auto:
        return MatrixStorage.int8 if rate_hz > AUTO_INT8_ABOVE_HZ else MatrixStorage.float32
    return matrix


@njit(nogil=True, cache=True)
def mvm(matrix: np.ndarray, scale: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
    """``y = matrix v`` as stored: float32 (``scale`` empty), or int8 rows and their scales."""
    if scale.size:
        mvm_int8(matrix, scale, v, y)
    else:
        mvm_f32(matrix, v, y)


@njit(nogil=True, cache=True)
def gather(frame: np.ndarray, index: np.ndarray, out: np.ndarray) -> float:
    """``out[i] = frame[index[i]]`` (float32); returns their sum (float64)."""
    s = 0.0
    for i in range(index.size):
        x = np.float32(frame[index[i]])
        out[i] = x
        s += x
    return s


@njit(nogil=True, cache=True)
def finish(y: np.ndarray, k: float, cm_bias: np.ndarray, cm_ref: np.ndarray, u: np.ndarray, leak: float,
           flat: np.ndarray, out: np.ndarray, closed: bool) -> int:
    """``y <- k (y - cm_bias) - cm_ref``; closed loop: ``u <- leak u - y``, ``out = clip(flat + u, 0, 1)``.

    Returns the number of actuators clipped (0 in open loop, where ``u`` and ``out`` are untouched).
    """
    kf = np.float32(k)
    lk = np.float32(leak)
    zero, one = np.float32(0.0), np.float32(1.0)
    if not closed:
        for r in range(y.size):
            y[r] = (y[r] - cm_bias[r]) * kf - cm_ref[r]
        return 0
    n_clipped = 0
    for r in range(y.size):  # branch-free, so that it vectorises
        yr = (y[r] - cm_bias[r]) * kf - cm_ref[r]
        y[r] = yr
        ur = lk * u[r] - yr
        u[r] = ur
        c = flat[r] + ur
        n_clipped += (c < zero) | (c > one)
        out[r] = min(max(c, zero), one)
    return n_clipped


@njit(nogil=True, cache=True)
def react(frame: np.ndarray, index: np.ndarray, v: np.ndarray, matrix: np.ndarray,
          cm_bias: np.ndarray, cm_ref: np.ndarray, n_valid: float, n_bias: float, y: np.ndarray,
          u: np.ndarray, leak: float, flat: np.ndarray, out: np.ndarray, closed: bool) -> int:
    """The linear frame path with a float32 matrix, raw frame (flattened, uint16 or float32) to ``out``.

    ``y = k (M v - M bias 1) - M ref`` with ``k = n_valid / sum(v - bias)`` (the flux normalisation
    folded around the MVM, as ``Pipeline.measure`` documents); then :func:`finish`. Returns the
    number of actuators clipped, or -1 if the frame's valid pixels hold no flux above the bias
    (nothing is changed then).
    """
    s = gather(frame, index, v) - n_bias
    if not s > 0.0:
        return -1
    mvm_f32(matrix, v, y)
    return finish(y, n_valid / s, cm_bias, cm_ref, u, leak, flat, out, closed)


@njit(nogil=True, cache=True)
def react_int8(frame: np.ndarray, index: np.ndarray, v: np.ndarray, q: np.ndarray, scale: np.ndarray,
               cm_bias: np.ndarray, cm_ref: np.ndarray, n_valid: float, n_bias: float, y: np.ndarray,
               u: np.ndarray, leak: float, flat: np.ndarray, out: np.ndarray, closed: bool) -> int:
    """:func:`react` with the matrix stored as int8 rows ``q`` and their scales."""
    s = gather(frame, index, v) - n_bias
    if not s > 0.0:
        return -1
    mvm_int8(q, scale, v, y)
    return finish(y, n_valid / s, cm_bias, cm_ref, u, leak, flat, out, closed)


@njit(nogil=True, cache=True, fastmath=REASSOCIATE)
def bare_leaky_integrator(v: np.ndarray, matrix: np.ndarray, u: np.ndarray, y: np.ndarray, leak: float) -> None:
    """The reference kernel ``ghost bench core`` compares against: pyRTC's leaky integrator, same shape.

    ``y = M v`` (``np.dot``, BLAS) then ``u <- leak u - y``: no pixel extraction, normalisation,
    reference or clipping.
    """
    np.dot(matrix, v, y)
    lk = np.float32(leak)
    for r in range(y.size):
        u[r] = lk * u[r] - y[r]
