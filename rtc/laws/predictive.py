"""A predictive law: each KL mode's pseudo-open-loop turbulence predicted one frame ahead, learned online.

The loop has one frame of delay (a command computed from frame k is on the DM
for frame k+1), so the integrator always corrects the turbulence of a frame
ago. :class:`PredictiveLaw` instead:

1. reconstructs the pseudo-open-loop (POL) modal turbulence of frame ``k``,
   ``phi_k = m_k - a_k`` (the measured residual minus the DM's own modal
   offset during that frame: ``m = phi + a``, ``rtc/laws/modal.py``);
2. predicts ``phi_{k+1}`` per mode with a linear filter of order ``order``
   over the last POL values, ``phi_{k+1} ~ w . (phi_k, ..., phi_{k-p+1})``:
   the LMMSE (least-squares) predictor, the per-mode form of the
   "empirical orthogonal functions" of Guyon & Males (2017) and of CACAO's
   predictive filters;
3. commands ``a_{k+1} = -gain_p phi_{k+1}``.

It learns from the loop's own telemetry, in open loop as in closed loop (in
open loop the DM sits at the flat: POL is the measurement): every frame adds
its regressor to exponentially forgotten normal equations (``forget``, the
memory is 1 / (1 - forget) frames), and a block of ``refit_modes`` modes is
re-solved per frame, with a ridge of ``ridge`` times the regressor's mean
power. So a frame costs the same work whatever happened before, and a full
refit takes ``n_modes / refit_modes`` frames. Until ``warmup`` frames are
learned the law is the leaky integrator (``loop.gain``, ``loop.leak``), so
a loop closed before the predictor has data still corrects.

A guard keeps the loop where the integrator would hold it. For the first
``reference`` frames after each closing the law is the integrator, and the
mean modal residual power and command power (``|m|^2``, ``|a|^2``) of the
second half of them are the reference; then the prediction takes over, and
if either power (averaged over 25 frames) ever exceeds ``fallback`` times
its reference, the law falls back to the integrator until the loop is
opened again (counted in ``fallbacks``; ``describe()``). The guard is there
because the POL reconstruction below can be wrong: measured at 34 m/s, an
unguarded predictor opened every loop the integrator held, though the same
runs with a sensor linear in the DM held; its residual stayed below the
integrator's while its command power grew 80-fold in some 300 frames, in
directions the ZWFS barely sees (docs/results.md, "Control laws"). So the
command is what the guard must watch.

The POL reconstruction assumes the sensor reads the DM's modal offset with
the calibrated interaction matrix, i.e. a linear, calibrated sensor: the
ZWFS in closed loop. An optical gain below 1 leaves a share of the DM's
offset in the POL estimate, which the predictor then partly re-applies (it
converges like an integrator of that gain).
"""
from __future__ import annotations

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from rtc.laws.modal import ModalLaw


GUARD_FRAMES = 25  # the guard's average of the residual and command powers while predicting


class PredictiveParams(BaseModel):
    """``loop.law`` of the predictive law."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    order: int = Field(4, ge=1, le=16, description="past POL values per prediction")
    forget: float = Field(0.999, gt=0.9, le=1.0, description="forgetting factor of the normal equations")
    ridge: float = Field(1e-3, ge=0.0, le=1.0, description="ridge, relative to the regressor's mean power")
    warmup: int = Field(700, ge=1, description="frames learned before the predictor replaces the integrator")
    refit_modes: int = Field(35, ge=1, description="modes whose filter is re-solved per frame")
    gain: float = Field(1.0, gt=0.0, le=1.5, description="fraction of the predicted turbulence corrected")
    reference: int = Field(100, ge=2, description="closed-loop frames of the integrator after each closing, "
                           "whose residual and command powers are the guard's reference")
    fallback: float = Field(2.0, gt=1.0, description="back to the integrator when the residual or command power "
                            "exceeds this times its reference")


@njit(nogil=True, cache=True)
def learn_and_predict(m: np.ndarray, a_now: np.ndarray, hist: np.ndarray, rr: np.ndarray, rb: np.ndarray,
                      w: np.ndarray, forget: float, learn: bool, pred: np.ndarray) -> None:
    """One frame of the predictor, every mode: POL ``phi = m - a_now``; the normal equations take the old
    history as regressor and ``phi`` as target; the history shifts ``phi`` in; ``pred = w . hist``."""
    n, p = hist.shape
    lam = np.float32(forget)
    for i in range(n):
        phi = m[i] - a_now[i]
        if learn:
            for j in range(p):
                hj = hist[i, j]
                rb[i, j] = lam * rb[i, j] + hj * phi
                for q in range(p):
                    rr[i, j, q] = lam * rr[i, j, q] + hj * hist[i, q]
        for j in range(p - 1, 0, -1):
            hist[i, j] = hist[i, j - 1]
        hist[i, 0] = phi
        acc = np.float32(0.0)
        for j in range(p):
            acc += w[i, j] * hist[i, j]
        pred[i] = acc


@njit(nogil=True, cache=True)
def refit(rr: np.ndarray, rb: np.ndarray, w: np.ndarray, i: int, j: int, ridge: float) -> None:
    """Solve ``(R + ridge tr(R)/p I) w = b`` for modes ``i..j`` by Cholesky, in float64 (``p`` x ``p`` each).

    A mode whose matrix is not positive definite (no data yet) keeps its filter."""
    p = rr.shape[1]
    a = np.empty((p, p))
    y = np.empty(p)
    for m in range(i, j):
        power = 0.0
        for q in range(p):
            power += rr[m, q, q]
        power /= p
        for r in range(p):
            for c in range(p):
                a[r, c] = rr[m, r, c]
            a[r, r] += ridge * power + 1e-30
        ok = True
        for c in range(p):  # a = L L^T, L in the lower triangle
            d = a[c, c]
            for k in range(c):
                d -= a[c, k] * a[c, k]
            if d <= 0.0:
                ok = False
                break
            d = np.sqrt(d)
            a[c, c] = d
            for r in range(c + 1, p):
                v = a[r, c]
                for k in range(c):
                    v -= a[r, k] * a[c, k]
                a[r, c] = v / d
        if not ok:
            continue
        for r in range(p):  # L y = b
            v = rb[m, r]
            for k in range(r):
                v -= a[r, k] * y[k]
            y[r] = v / a[r, r]
        for r in range(p - 1, -1, -1):  # L^T w = y
            v = y[r]
            for k in range(r + 1, p):
                v -= a[k, r] * y[k]
            y[r] = v / a[r, r]
        for r in range(p):
            w[m, r] = y[r]


class PredictiveLaw(ModalLaw):
    """Per-mode LMMSE prediction of the pseudo-open-loop turbulence (module docstring); ``loop.law`` sets
    :class:`PredictiveParams`."""

    Params = PredictiveParams

    def reset_law(self, n_modes: int) -> None:
        p = self.params.order
        self._hist = np.zeros((n_modes, p), np.float32)
        self._rr = np.zeros((n_modes, p, p), np.float32)
        self._rb = np.zeros((n_modes, p), np.float32)
        self._w = np.zeros((n_modes, p), np.float32)
        self._pred = np.zeros(n_modes, np.float32)
        self._m = np.zeros(n_modes, np.float32)
        self.learned = 0  # frames in the normal equations
        self._next_fit = 0
        self._closed_frames = 0  # since the last closing
        # the guard's reference, the integrator's mean residual and command powers after closing, and those
        # powers while predicting, averaged over GUARD_FRAMES
        self._ref_power = np.zeros(2)
        self._power = np.zeros(2)
        self.fell_back = False
        self.fallbacks = 0

    def open(self, reset: bool = True) -> None:
        """Open the loop; the predictor keeps what it learned (only a new number of modes starts it again)."""
        hist, rr, rb, w, learned, fallbacks = self._hist, self._rr, self._rb, self._w, self.learned, self.fallbacks
        super().open(reset)
        if hist.shape[0] == self.config.n_modes:
            self._hist, self._rr, self._rb, self._w, self.learned = hist, rr, rb, w, learned
        self.fallbacks = fallbacks
        self._closed_frames, self._ref_power, self._power, self.fell_back = 0, np.zeros(2), np.zeros(2), False

    def control(self, ym: np.ndarray, closed: bool) -> np.ndarray | None:
        prm = self.params
        m = self._m
        np.divide(ym, self._control.gains, out=m)  # the modal residual itself
        learn = self.learned >= prm.order  # the history holds real values from here
        learn_and_predict(m, self._a, self._hist, self._rr, self._rb, self._w, prm.forget, learn, self._pred)
        self.learned += 1
        self._refit()
        if not closed:
            return None
        self._closed_frames += 1
        power = np.array((np.dot(m, m), np.dot(self._a, self._a)))  # the residual's, the command's
        half = prm.reference // 2
        if self._closed_frames <= prm.reference:  # the integrator, and the guard's reference
            if self._closed_frames > half:
                self._ref_power += power / (prm.reference - half)
        elif self.learned >= prm.warmup and not self.fell_back:
            if not self._power.any():  # the first frame predicted
                self._power[:] = power
            self._power += (power - self._power) / GUARD_FRAMES
            if np.all(self._power <= prm.fallback * self._ref_power):
                return self._pred * np.float32(-prm.gain)
            self.fell_back = True
            self.fallbacks += 1
        a = self._a * self.leak
        a -= ym
        return a

    def _refit(self) -> None:
        """Re-solve the filters of the next ``refit_modes`` modes (bounded work per frame)."""
        if self.learned <= self.params.order:
            return
        n = self._w.shape[0]
        i = self._next_fit
        j = min(n, i + self.params.refit_modes)
        refit(self._rr, self._rb, self._w, i, j, self.params.ridge)
        self._next_fit = 0 if j >= n else j

    def describe(self) -> dict:
        """What the law has learned, in brief (for status and recordings)."""
        w = self._w
        predicting = (self.learned >= self.params.warmup and self._closed_frames > self.params.reference
                      and not self.fell_back)
        return {"learned_frames": int(self.learned), "predicting": bool(predicting), "fell_back": self.fell_back,
                "fallbacks": int(self.fallbacks),
                "filter_sum_mean": float(w.sum(axis=1).mean()) if w.size else 0.0}
