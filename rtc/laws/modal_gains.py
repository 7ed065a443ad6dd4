"""Optimised modal gains for the leaky integrator (Gendron & Léna 1994), from the loop's own telemetry.

Per KL mode, the gain that minimises the closed-loop residual variance
predicted from the mode's turbulence and noise spectra and the loop's
transfer functions. The loop model is ghost's (``tools/assembly/lockstep.py``,
``rtc/laws/modal.py``): one frame of delay, the sensor reads ``m = phi + a + n``
and the integrator commands ``a_{k+1} = leak a_k - g m_k``, so with
``C(z) = g z^-1 / (1 - leak z^-1)``:

- measurement: ``M = S (Phi + N)``, with the rejection ``S = 1 / (1 + C)``;
- true residual: ``E = S Phi - (1 - S) N``.

From closed-loop telemetry at gains ``g0`` the open-loop spectrum plus noise is
``P = PSD(m) / |S(g0)|^2`` (open-loop telemetry: ``P = PSD(m)``); the noise is
white, its level the median of ``P`` over the top quarter of the frequencies
(where the turbulence of the first stage's residual has decayed), and the
turbulence ``P - noise`` (floored at 0). The residual variance for a gain ``g``
is ``sum_f |S(g)|^2 Phi + |1 - S(g)|^2 noise``, minimised per mode over
``GAINS`` (all of them stable: ``|leak - g| < 1``). PSDs by Welch's method
(``scipy.signal.welch``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import welch

GAINS = np.geomspace(0.01, 1.2, 80)  # the candidates, all inside the stability limit 1 + leak
NOISE_BAND = 0.75  # the noise level is read above this fraction of the Nyquist frequency


def rejection(gains: np.ndarray, leak: float, freq_frac: np.ndarray) -> np.ndarray:
    """``S = 1 / (1 + C)`` for ``gains`` (G,) at frequencies ``freq_frac`` (F,) in units of the loop rate:
    (G, F) complex."""
    z1 = np.exp(-2j * np.pi * np.asarray(freq_frac))[None, :]  # z^-1
    den = 1.0 - leak * z1
    return den / (den + np.asarray(gains, dtype=float)[:, None] * z1)  # 1 / (1 + C), finite at leak 1, f 0


@dataclass(frozen=True)
class ModalGains:
    """The optimisation's result: per-mode gains, and what they are predicted to give."""

    gains: np.ndarray  # (n,) the optimal loop gain of each mode
    noise: np.ndarray  # (n,) white-noise level of each mode's spectrum (per frequency bin)
    residual_now: np.ndarray  # (n,) predicted residual variance at the gains of the telemetry
    residual_opt: np.ndarray  # (n,) at the optimal gains

    def factors(self, gain: float) -> np.ndarray:
        """As ``loop.modal_gains``: multipliers of the global ``loop.gain``."""
        return self.gains / gain


def optimise(residual: np.ndarray, leak: float, gains_now: np.ndarray | float | None,
             nperseg: int = 256) -> ModalGains:
    """Per-mode optimal gains from ``residual`` (T frames x n modes, the telemetry's modal residual, any
    per-mode scale), recorded in closed loop at ``gains_now`` (per mode or one) with ``leak``, or in open loop
    (``gains_now`` None)."""
    r = np.asarray(residual, dtype=float)
    if r.ndim != 2 or r.shape[0] < 64:
        raise ValueError(f"need (frames >= 64, modes) telemetry, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        r = r[np.all(np.isfinite(r), axis=1)]
    freq, psd = welch(r - r.mean(axis=0), fs=1.0, nperseg=min(nperseg, r.shape[0]), axis=0)  # (F,), (F, n)
    n = r.shape[1]
    if gains_now is None:
        s0 = np.ones((n, freq.size))
        now = None
    else:
        now = np.broadcast_to(np.asarray(gains_now, dtype=float), (n,))
        s0 = np.abs(rejection(now, leak, freq)) ** 2  # (n, F)
    p = psd.T / np.maximum(s0, 1e-12)  # (n, F): turbulence + noise
    band = freq >= NOISE_BAND * 0.5
    noise = np.median(p[:, band], axis=1)
    phi = np.maximum(p - noise[:, None], 0.0)
    s = np.abs(rejection(GAINS, leak, freq)) ** 2  # (G, F)
    t = np.abs(1.0 - rejection(GAINS, leak, freq)) ** 2
    cost = s @ phi.T + t.sum(axis=1)[:, None] * noise[None, :]  # (G, n)
    best = np.argmin(cost, axis=0)
    opt = GAINS[best]
    if now is None:
        residual_now = phi.sum(axis=1) + 0.0 * noise  # open loop: the turbulence itself
    else:
        s_now = np.abs(rejection(now, leak, freq)) ** 2
        t_now = np.abs(1.0 - rejection(now, leak, freq)) ** 2
        residual_now = (s_now * phi).sum(axis=1) + t_now.sum(axis=1) * noise
    return ModalGains(gains=opt, noise=noise, residual_now=residual_now, residual_opt=cost[best, np.arange(n)])
