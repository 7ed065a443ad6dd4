"""Deformable mirrors with Gaussian influence functions on a square actuator grid.

The BMC-492 of GHOST has 24 actuators across the pupil on a 24x24 grid whose
four corner triangles (21 actuators each) are absent: 576 - 84 = 492.
Commands are normalised 0..1 (= 0..200 V) and clipped; 1.0 is the full
1.5 um surface stroke. The surface is given relative to mid-stroke (0.5), so a
flat command of 0.5 gives a flat, zero surface. A Gaussian influence function
is separable, so the surface is ``Gy @ C @ Gx.T`` with C the command grid:
no dense (pixels x actuators) product on the hot path.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from devices.optics import pupil_coordinates


@njit(nogil=True, cache=True)
def apply_to_grid(commands: np.ndarray, index: np.ndarray, applied: np.ndarray, grid: np.ndarray) -> int:
    """The DM driver's apply in one pass: ``commands`` clipped to 0..1 into ``applied`` and onto the
    flattened map ``grid`` at the actuators' cells ``index`` (the rest of ``grid`` is left as it is);
    returns how many actuators were clipped. A NaN command is clipped to 0 (the driver's inputs are
    checked before; this only keeps the mirror's range)."""
    clipped = 0
    for a in range(commands.size):
        c = commands[a]
        if c > 1.0:
            c = 1.0
            clipped += 1
        elif not c >= 0.0:
            c = 0.0
            clipped += 1
        applied[a] = c
        grid[index[a]] = c
    return clipped


def bmc492_layout(n_side: int = 24, corner: int = 6) -> np.ndarray:
    """Boolean (n_side, n_side) map of present actuators: corners cut.

    An actuator (i, j) is absent when min(i, n-1-i) + min(j, n-1-j) < corner,
    which removes 21 actuators per corner for corner=6 (24x24 -> 492).
    """
    i = np.arange(n_side)
    d = np.minimum(i, n_side - 1 - i)
    return (d[:, None] + d[None, :]) >= corner


def square_layout(n_side: int) -> np.ndarray:
    """Full n_side x n_side grid."""
    return np.ones((n_side, n_side), dtype=bool)


class DeformableMirror:
    """Gaussian-influence DM sampled on a pupil grid.

    Parameters
    ----------
    layout : ndarray of bool, (n_side, n_side)
        Present actuators; the grid spans the pupil with ``n_side`` actuators
        across D.
    n_pix : int
        Pupil sampling (pixels across D) of the surface maps.
    coupling : float
        Inter-actuator coupling: influence of an actuator at its neighbour's
        position (0.15 for the BMC-492).
    stroke_nm : float
        Surface stroke for a 0..1 command swing (1500 nm).
    bias : float
        Command of the flat (zero) surface.
    pitch : float, optional
        Actuator pitch in units of D (default 1 / n_side: the grid spans the pupil, its outer
        actuators half a pitch inside the edge; 1 / (n_side - 1) puts them on the edge).
    rotation_deg : float
        Rotation of the actuator grid about the pupil centre (its influence functions turn with it).
    """

    def __init__(
        self,
        layout: np.ndarray,
        n_pix: int,
        coupling: float = 0.15,
        stroke_nm: float = 1500.0,
        bias: float = 0.5,
        pitch: float | None = None,
        rotation_deg: float = 0.0,
    ) -> None:
        if not 0 < coupling < 1:
            raise ValueError(f"coupling must be in (0, 1), got {coupling}")
        self.layout = np.asarray(layout, dtype=bool)
        self.n_side = self.layout.shape[0]
        self.n_pix = n_pix
        self.coupling = coupling
        self.stroke_nm = stroke_nm
        self.bias = bias
        self.n_act = int(self.layout.sum())
        self.pitch = 1.0 / self.n_side if pitch is None else float(pitch)  # in units of D
        self.rotation_deg = float(rotation_deg)
        a = (np.arange(self.n_side) - (self.n_side - 1) / 2) * self.pitch
        x = pupil_coordinates(n_pix)
        # Gaussian with IF(pitch) = coupling: exp(ln(c) (d/pitch)^2)
        self._g = np.exp(np.log(coupling) * ((x[:, None] - a[None, :]) / self.pitch) ** 2)
        self._g32 = self._g.astype(np.float32)
        self._g32_t = np.ascontiguousarray(self._g32.T)
        self._g_t = np.ascontiguousarray(self._g.T)
        xy = np.stack(np.meshgrid(a, a), axis=-1)[self.layout]  # (n_act, 2) x,y in D
        self._sparse = None
        if self.rotation_deg:
            t = np.deg2rad(self.rotation_deg)
            xy = xy @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
            # not separable on the pixel grid any more: a sparse influence matrix (IFs cut below 1e-7)
            from scipy import sparse
            px, py = np.meshgrid(x, x)
            d2 = ((px.ravel()[:, None] - xy[None, :, 0]) ** 2 + (py.ravel()[:, None] - xy[None, :, 1]) ** 2)
            inf = np.exp(np.log(coupling) * d2 / self.pitch**2)
            inf[inf < 1e-7] = 0.0
            self._sparse = sparse.csr_matrix(inf.astype(np.float32))
        self.actuator_xy = xy
        self._grid = np.zeros((self.n_side, self.n_side), dtype=np.float32)

    @property
    def flat(self) -> np.ndarray:
        """Command vector of the flat (zero) surface."""
        return np.full(self.n_act, self.bias)

    def clip(self, commands: np.ndarray) -> tuple[np.ndarray, int]:
        """Clip commands to 0..1; returns (clipped, number of clipped actuators).

        Commands already in range are returned as they are (two reductions instead of a clip and a
        comparison: the DM driver's path, a few µs less with cold caches).
        """
        if commands.min() >= 0.0 and commands.max() <= 1.0:
            return commands, 0
        clipped = np.clip(commands, 0.0, 1.0)
        return clipped, int(np.count_nonzero(clipped != commands))

    def to_grid(self, commands: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Command vector (n_act,) -> (n_side, n_side) map, ``fill`` where absent."""
        grid = np.full((self.n_side, self.n_side), fill, dtype=np.asarray(commands).dtype)
        grid[self.layout] = commands
        return grid

    def surface_nm(self, commands: np.ndarray) -> np.ndarray:
        """Surface height (nm, float32) on the (n_pix, n_pix) grid for normalised commands."""
        c = (np.asarray(commands, dtype=np.float32) - np.float32(self.bias)) * np.float32(self.stroke_nm)
        if self._sparse is not None:
            return (self._sparse @ c).reshape(self.n_pix, self.n_pix)
        grid = self._grid
        grid[self.layout] = c
        return self._g32 @ grid @ self._g32_t

    def influence_matrix(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Influence functions (n_pix*n_pix or masked pixels, n_act), nm per unit command."""
        if self._sparse is not None:
            inf = self._sparse.toarray().astype(np.float64) * self.stroke_nm
        else:
            rows, cols = np.nonzero(self.layout)
            inf = np.einsum("pa,qa->pqa", self._g[:, rows], self._g[:, cols]) * self.stroke_nm
            inf = inf.reshape(self.n_pix * self.n_pix, self.n_act)
        if mask is not None:
            inf = inf[np.asarray(mask, dtype=bool).ravel()]
        return inf


def bmc492(n_pix: int, coupling: float = 0.15, stroke_nm: float = 1500.0, pitch: float | None = None,
           rotation_deg: float = 0.0) -> DeformableMirror:
    """The GHOST Boston Micromachines 492-1.5 DM sampled with n_pix across the pupil."""
    return DeformableMirror(bmc492_layout(), n_pix, coupling=coupling, stroke_nm=stroke_nm, pitch=pitch,
                            rotation_deg=rotation_deg)
