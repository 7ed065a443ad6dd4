"""The residual the sensor should read, which only a twin knows.

The RTC sees the turbulence through the ZWFS alone, and its telemetry is
what the sensor reports. In the in-process bench the wavefront itself is
known: :class:`ModalTruth` low-passes the WFS beam's OPD to the DM's band
(spatial frequencies up to its Nyquist frequency, ``n_side / 2`` cycles per
pupil: a least-squares fit would otherwise take part of the light beyond it
into the modes, which no correction of the DM removes), projects it on the
controlled KL modes (least squares over the pupil, the DM's own modal
surfaces) and gives it in the telemetry's units (modal coefficient x the RMS over actuators of
the mode's command vector), relative to the calibrated DM flat on a flat
SLM, the state in which the telemetry reads zero. Where the two disagree the
sensor is out of its linear regime or reads light the DM cannot correct as
DM modes; a loop can sit on a false null, its measured residual flat while
the true one is back at its open-loop level (docs/model.md).
"""
from __future__ import annotations

import numpy as np

from calibration.matrices import mvm_f32
from calibration.two_step import Calibration
from devices.bench import OpticalBench
from devices.dm import DeformableMirror
from devices.optics import circular_pupil


class ModalTruth:
    """The true modal residual of the controlled modes (module docstring).

    Parameters
    ----------
    bench : OpticalBench
    cal : Calibration
        Its ``m2c`` and ``flat``.
    n_modes : int
        Controlled modes.
    """

    def __init__(self, bench: OpticalBench, cal: Calibration, n_modes: int,
                 project: np.ndarray | None = None) -> None:
        n = bench.dm.n_pix
        self.pupil = circular_pupil(n) > 0  # the pixels projected
        fx = np.fft.fftfreq(n, 1.0 / n)  # cycles per pupil (the pupil spans the grid)
        fy = np.fft.rfftfreq(n, 1.0 / n)
        self.cutoff_cpp = 0.5 / bench.dm.pitch
        self._band = np.hypot(fx[:, None], fy[None, :]) <= self.cutoff_cpp
        if project is None:
            project = projector(bench.dm, self.pupil, cal.m2c[:, :n_modes])
        if project.shape != (n_modes, int(self.pupil.sum())):
            raise ValueError(f"a projector of {project.shape} for {n_modes} modes on {int(self.pupil.sum())} pixels")
        self._project = np.ascontiguousarray(project, dtype=np.float32)
        self._v = np.empty(project.shape[1], np.float32)
        lyot = getattr(bench.science, "lyot", None)
        if lyot is None or lyot.shape != (n, n):
            raise ValueError("the science camera's Lyot stop is not on the DM's grid")
        self.lyot = self.pupil & (lyot > 0)  # what the science camera sees of the pupil
        self.edge = self.pupil & ~self.lyot  # and what it does not
        flat, bench.slm.flat = bench.slm.flat, True
        try:
            self._base_opd = self._in_band_opd(bench, 0.0, cal.flat)
        finally:
            bench.slm.flat = flat

    def of_opd(self, opd_nm: np.ndarray) -> np.ndarray:
        """The modal content of an OPD map (nm, on the propagation grid), in telemetry units (no zero offset)."""
        self._v[:] = np.asarray(opd_nm)[self.pupil]
        out = np.empty(self._project.shape[0], np.float32)
        mvm_f32(self._project, self._v, out)  # one thread, whatever BLAS would take
        return out

    def in_band(self, opd_nm: np.ndarray) -> np.ndarray:
        """``opd_nm`` on the pupil (zero outside it: what lies beyond the pupil is no part of the beam) with its
        spatial frequencies above the DM's Nyquist frequency removed. The pupil's edge cuts the OPD, and the
        filter rings there: a unit cosine of 1-9 c/p comes out with an error of 0.02-0.04 RMS inside the Lyot
        stop and 0.12-0.17 on the edge outside it, alike in open and closed loop."""
        import scipy.fft  # here, not at import: every node imports this module, and scipy.fft is slow to load

        opd = np.where(self.pupil, np.asarray(opd_nm, np.float32), np.float32(0.0))
        return scipy.fft.irfft2(scipy.fft.rfft2(opd, workers=1) * self._band, s=opd.shape, workers=1)

    def residual(self, bench: OpticalBench, t_s: float, commands: np.ndarray) -> np.ndarray:
        """The true modal residual of the exposure at ``t_s`` with ``commands`` on the DM (in the DM's band)."""
        return self.sample(bench, t_s, commands)[0]

    def sample(self, bench: OpticalBench, t_s: float, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`residual`, and the RMS (nm) of the in-band OPD error, piston removed, inside the Lyot stop and
        on the pupil's edge outside it (a loop on a false null shows there: the science camera does not see it,
        and the ZWFS barely)."""
        opd = self._in_band_opd(bench, t_s, commands) - self._base_opd
        opd -= opd[self.pupil].mean()
        rms = np.array([np.sqrt(np.mean(opd[self.lyot] ** 2)), np.sqrt(np.mean(opd[self.edge] ** 2))])
        return self.of_opd(opd), rms

    def _in_band_opd(self, bench: OpticalBench, t_s: float, commands: np.ndarray) -> np.ndarray:
        """The beam's OPD in the DM's band, its piston on the pupil removed first (the filter would ring on it)."""
        opd = bench.wfs_opd_nm(t_s, commands)
        return self.in_band(opd - opd[self.pupil].mean())


def projector(dm: DeformableMirror, pupil: np.ndarray, m2c: np.ndarray) -> np.ndarray:
    """Least squares over the pupil's pixels onto the modes ``m2c`` (actuators x modes), in telemetry units
    (modal coefficient x the RMS over actuators of the mode's command vector): (n_modes, n_pupil) float32."""
    modes_opd = -2.0 * dm.influence_matrix(pupil) @ m2c  # OPD per unit modal command
    weights = np.sqrt(np.mean(m2c**2, axis=0))
    # the normal equations: the KL modes are orthogonal on the pupil, so they are well conditioned
    return (np.linalg.solve(modes_opd.T @ modes_opd, modes_opd.T) * weights[:, None]).astype(np.float32)


def truth_summary(true: np.ndarray, sensed: np.ndarray, opd_rms: np.ndarray | None = None) -> dict[str, float]:
    """RMS of the true residual, the sensor's slope on it (least squares of sensed on true over the frames and
    modes: 1 for a calibrated linear sensor, the optical gain below it, ~0 on a false null), and the in-band
    OPD error's RMS inside the Lyot stop and on the edge outside it (:meth:`ModalTruth.sample`)."""
    if len(true) == 0:
        return {"wfe": float("nan"), "sensed_over_true": float("nan"), "opd_lyot_nm": float("nan"),
                "opd_edge_nm": float("nan")}
    t = np.asarray(true, np.float64)
    s = np.asarray(sensed, np.float64)
    rms = np.full((len(t), 2), np.nan) if opd_rms is None else np.asarray(opd_rms, np.float64)
    return {"wfe": float(np.mean(np.sqrt(np.sum(t**2, axis=1)))),
            "sensed_over_true": float(np.sum(s * t) / max(np.sum(t * t), 1e-300)),
            "opd_lyot_nm": float(np.sqrt(np.mean(rms[:, 0] ** 2))), "opd_edge_nm": float(np.sqrt(np.mean(rms[:, 1] ** 2)))}
