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
the calibrated interaction matrix, i.e. a linear, calibrated sensor. The
ZWFS in closed loop is not: its reference wave, and so its response, shrinks
with the residual (its optical gain ``g`` < 1, N'Diaye et al. 2013), it reads
``m = g (phi + a)``, and ``m - a`` keeps ``(1 - g) a`` of the DM's own offset,
which the predictor then re-applies.

With ``dither`` > 0 the law measures ``g`` in closed loop, as optical gains
of pyramid sensors are tracked on sky with probe signals (Deo et al. 2019,
A&A 629 A107), and reconstructs ``phi = m / g - a``. Every closed-loop
command carries a dither ``d``: on each mode, a random sign (seeded, so runs
repeat) times ``dither`` times that mode's RMS residual. The sign is white,
so the law's own command, computed from earlier frames, is uncorrelated
with the dither now on the DM, and so is the turbulence: the dither is an
instrument, and ``g = <m . d> / <a . d>``, with ``a`` the offset on the DM
(dither included), summed over the last ``gain_memory`` frames and over the
modes of each of ``gain_bins`` groups of consecutive modes (one gain per
group: a mode alone is too noisy). The dither adds about ``dither**2`` of
the residual power; the integrator's state leaves it out (it would
integrate it). On the bench it did not pay for itself, so it is off by
default (docs/results.md, "Control laws").
"""
from __future__ import annotations

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from rtc import kernels
from rtc.laws.modal import ModalLaw


GUARD_FRAMES = 25  # the guard's average of the residual and command powers while predicting
DITHER_SEED = 20  # the seed of the dither's signs (the same signs in every run: runs repeat)
GAIN_MIN_FRAMES = 50  # dithered frames before the optical-gain estimate replaces 1
GAIN_RANGE = (0.05, 2.0)  # the estimate is clipped to this range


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
    dither: float = Field(0.0, ge=0.0, le=0.5, description="closed-loop dither, times each mode's RMS residual, "
                          "that measures the sensor's optical gain (0: none, the gain is taken as 1)")
    learn_closed: bool = Field(True, description="learn in closed loop too (False: the filters learned in open "
                               "loop are kept while the loop is closed)")
    gain_memory: int = Field(1000, ge=10, description="frames of the optical-gain estimate's memory")
    gain_bins: int = Field(7, ge=1, description="groups of consecutive modes, one optical gain each")


@njit(nogil=True, cache=True)
def learn_and_predict(m: np.ndarray, a_now: np.ndarray, hist: np.ndarray, rr: np.ndarray, rb: np.ndarray,
                      w: np.ndarray, forget: float, learn: bool, pred: np.ndarray, with_commands: bool) -> None:
    """One frame of the predictor, every mode: POL ``phi = m - a_now``; the normal equations take the old
    history as regressor and ``phi`` as target; the history shifts ``phi`` in; ``pred = w . hist``.

    ``with_commands``: the history's second half holds the past commands, and ``a_now`` shifts in there
    (``rtc/laws/spc.py``)."""
    n, q = hist.shape
    p = q // 2 if with_commands else q
    lam = np.float32(forget)
    for i in range(n):
        phi = m[i] - a_now[i]
        if learn:
            for j in range(q):
                hj = hist[i, j]
                rb[i, j] = lam * rb[i, j] + hj * phi
                for r in range(q):
                    rr[i, j, r] = lam * rr[i, j, r] + hj * hist[i, r]
        for j in range(p - 1, 0, -1):
            hist[i, j] = hist[i, j - 1]
            if with_commands:
                hist[i, p + j] = hist[i, p + j - 1]
        hist[i, 0] = phi
        if with_commands:
            hist[i, p] = a_now[i]
        acc = np.float32(0.0)
        for j in range(q):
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


# the law's parameters and state, as the compiled frame (:func:`react`) reads and writes them
(P_ORDER, P_FORGET, P_RIDGE, P_WARMUP, P_REFIT, P_GAIN, P_REFERENCE, P_FALLBACK, P_LEARN_CLOSED,
 P_WITH_COMMANDS) = range(10)
(S_LEARNED, S_NEXT_FIT, S_CLOSED_FRAMES, S_FELL_BACK, S_FALLBACKS, S_FELL_BACK_AFTER, S_REF_POWER, _S_REF_POWER_2,
 S_POWER, _S_POWER_2, S_FELL_BACK_POWER, _S_FELL_BACK_POWER_2) = range(12)
S_LEN = 12


@njit(nogil=True, cache=True)
def learn(pol_m: np.ndarray, a: np.ndarray, hist: np.ndarray, rr: np.ndarray, rb: np.ndarray, w: np.ndarray,
          pred: np.ndarray, par: np.ndarray, s: np.ndarray, closed: bool) -> None:
    """One frame of learning: :func:`learn_and_predict` on the POL input ``pol_m - a``, then the refit of the
    next ``refit_modes`` modes (bounded work per frame)."""
    order = par[P_ORDER]
    real = s[S_LEARNED] >= order and (par[P_LEARN_CLOSED] != 0.0 or not closed)  # real values from here on
    learn_and_predict(pol_m, a, hist, rr, rb, w, par[P_FORGET], real, pred, par[P_WITH_COMMANDS] != 0.0)
    s[S_LEARNED] += 1
    if s[S_LEARNED] <= order:
        return
    n = w.shape[0]
    i = np.int64(s[S_NEXT_FIT])
    j = min(n, i + np.int64(par[P_REFIT]))
    refit(rr, rb, w, i, j, par[P_RIDGE])
    s[S_NEXT_FIT] = 0 if j >= n else j


@njit(nogil=True, cache=True)
def command(m: np.ndarray, ym: np.ndarray, a: np.ndarray, d: np.ndarray, pred: np.ndarray, leak: float,
            par: np.ndarray, s: np.ndarray) -> None:
    """This closed-loop frame's modal command, before the dither, into ``a`` (the offset on the DM now, with
    the dither ``d`` in it): the integrator, or the prediction once trusted, with the guard (module docstring).
    """
    s[S_CLOSED_FRAMES] += 1
    p_m, p_a = 0.0, 0.0  # the residual's power, the command's
    for i in range(m.size):
        p_m += np.float64(m[i]) * m[i]
        p_a += np.float64(a[i]) * a[i]
    reference = np.int64(par[P_REFERENCE])
    half = reference // 2
    cf = s[S_CLOSED_FRAMES]
    if cf <= reference:  # the integrator, and the guard's reference
        if cf > half:
            s[S_REF_POWER] += p_m / (reference - half)
            s[S_REF_POWER + 1] += p_a / (reference - half)
    elif s[S_LEARNED] >= par[P_WARMUP] and s[S_FELL_BACK] == 0.0:
        if s[S_POWER] == 0.0 and s[S_POWER + 1] == 0.0:  # the first frame predicted
            s[S_POWER], s[S_POWER + 1] = p_m, p_a
        s[S_POWER] += (p_m - s[S_POWER]) / GUARD_FRAMES
        s[S_POWER + 1] += (p_a - s[S_POWER + 1]) / GUARD_FRAMES
        fb = par[P_FALLBACK]
        if s[S_POWER] <= fb * s[S_REF_POWER] and s[S_POWER + 1] <= fb * s[S_REF_POWER + 1]:
            g = np.float32(-par[P_GAIN])
            for i in range(a.size):
                a[i] = pred[i] * g
            return
        s[S_FELL_BACK] = 1.0
        s[S_FALLBACKS] += 1
        s[S_FELL_BACK_AFTER] = cf
        for k in range(2):
            s[S_FELL_BACK_POWER + k] = s[S_POWER + k] / max(s[S_REF_POWER + k], 1e-30)
    lk = np.float32(leak)
    for i in range(a.size):  # the integrator's state, without the dither on the DM now
        a[i] = (a[i] - d[i]) * lk - ym[i]


@njit(nogil=True, cache=True)
def measure(frame: np.ndarray, index: np.ndarray, v: np.ndarray, modal: np.ndarray, modal_scale: np.ndarray,
            modal_bias: np.ndarray, modal_ref: np.ndarray, n_valid: float, n_bias: float, ym: np.ndarray) -> bool:
    """The gained modal residual into ``ym`` (``ModalLaw.measure_modes``; alone, a rehearsal: no state of the
    law changes); False for a frame without flux above the bias."""
    sm = kernels.gather(frame, index, v) - n_bias
    if not sm > 0.0:
        return False
    kernels.mvm(modal, modal_scale, v, ym)
    kernels.finish(ym, n_valid / sm, modal_bias, modal_ref, ym, 1.0, ym, ym, False)
    return True


@njit(nogil=True, cache=True)
def react(frame: np.ndarray, index: np.ndarray, v: np.ndarray, modal: np.ndarray, modal_scale: np.ndarray,
          modal_bias: np.ndarray, modal_ref: np.ndarray, gains: np.ndarray, n_valid: float, n_bias: float,
          ym: np.ndarray, m: np.ndarray, a: np.ndarray, d: np.ndarray, hist: np.ndarray, rr: np.ndarray,
          rb: np.ndarray, w: np.ndarray, pred: np.ndarray, m2c_n: np.ndarray, m2c_scale: np.ndarray,
          par: np.ndarray, s: np.ndarray, u: np.ndarray, leak: float, flat: np.ndarray, out: np.ndarray,
          closed: bool) -> int:
    """The law's whole frame without a dither, raw frame (flattened, uint16 or float32) to ``out``, as
    ``PredictiveLaw.react`` does it in Python with the dither: the gained modal residual ``ym``
    (``ModalLaw.measure_modes``), the residual ``m = ym / gains``, :func:`learn`, and in closed loop
    :func:`command`, ``u = M2C_N a``, ``out = clip(flat + u, 0, 1)``. Returns the number of actuators
    clipped (0 in open loop, where ``a`` is set to 0 and ``u``, ``out`` are untouched), or -1 for a frame
    without flux above the bias (nothing changed). The two matrices as ``ModalControl`` stores them (int8 rows
    with their scales, or float32 with empty scales)."""
    if not measure(frame, index, v, modal, modal_scale, modal_bias, modal_ref, n_valid, n_bias, ym):
        return -1
    for i in range(m.size):
        m[i] = ym[i] / gains[i]
    learn(m, a, hist, rr, rb, w, pred, par, s, closed)
    if not closed:
        a[:] = 0.0
        return 0
    command(m, ym, a, d, pred, leak, par, s)
    kernels.mvm(m2c_n, m2c_scale, a, u)
    zero, one = np.float32(0.0), np.float32(1.0)
    n_clipped = 0
    for r in range(u.size):
        c = flat[r] + u[r]
        n_clipped += (c < zero) | (c > one)
        out[r] = min(max(c, zero), one)
    return n_clipped


class PredictiveLaw(ModalLaw):
    """Per-mode LMMSE prediction of the pseudo-open-loop turbulence (module docstring); ``loop.law`` sets
    :class:`PredictiveParams`.

    Without a dither (the default) a frame is one compiled call, :func:`react`, which the RTC's compiled frame
    loop runs too (:meth:`law_parts`); with one, the dither's steps run in Python around the same compiled
    :func:`learn` and :func:`command`.

    A subclass may widen the regressor to the past commands too (:attr:`regressors` = 2), as
    ``rtc/laws/spc.py`` does."""

    Params = PredictiveParams
    regressors = 1  # values per past frame in a mode's history: its POL value (2: and its command)

    def reset_law(self, n_modes: int) -> None:
        p = self.params.order * self.regressors
        self._hist = np.zeros((n_modes, p), np.float32)
        self._rr = np.zeros((n_modes, p, p), np.float32)
        self._rb = np.zeros((n_modes, p), np.float32)
        self._w = np.zeros((n_modes, p), np.float32)
        self._pred = np.zeros(n_modes, np.float32)
        self._m = np.zeros(n_modes, np.float32)
        prm = self.params
        self._par = np.array([prm.order, prm.forget, prm.ridge, prm.warmup, prm.refit_modes, prm.gain,
                              prm.reference, prm.fallback, prm.learn_closed, self.regressors > 1], np.float64)
        # frames in the normal equations, the next mode to refit, closed-loop frames since the last closing;
        # the guard's fallback state, its reference (the integrator's mean residual and command powers after
        # closing), those powers while predicting (averaged over GUARD_FRAMES) and over their reference at
        # the last fallback
        self._s = np.zeros(S_LEN, np.float64)
        # the optical-gain tracking (``dither``): the signs, the dither on the DM now and next, each mode's
        # residual power, the instrument's sums <m . d> and <a . d>, and the estimate
        self._signs = np.random.default_rng(DITHER_SEED)
        self._coin = np.zeros(n_modes, np.float32)
        self._d = np.zeros(n_modes, np.float32)
        self._m2 = np.zeros(n_modes, np.float32)
        self._pol = np.zeros(n_modes, np.float32)
        bins = min(self.params.gain_bins, n_modes)
        self._bin_starts = np.linspace(0, n_modes, bins + 1).astype(np.int64)[:-1]
        self._gain_sums = np.zeros((2, bins))
        self._dithered = 0
        self.optical_gain = np.ones(n_modes, np.float32)  # per mode, the estimate of its bin

    # --- the state, as attributes
    @property
    def learned(self) -> int:
        """Frames in the normal equations."""
        return int(self._s[S_LEARNED])

    @property
    def fell_back(self) -> bool:
        """Whether the guard handed the loop back to the integrator since the last closing."""
        return bool(self._s[S_FELL_BACK])

    @property
    def fallbacks(self) -> int:
        return int(self._s[S_FALLBACKS])

    @property
    def fell_back_after(self) -> int:
        """Closed-loop frames before the last fallback."""
        return int(self._s[S_FELL_BACK_AFTER])

    @property
    def fell_back_power(self) -> list[float]:
        """The residual and command powers at the last fallback, over their reference."""
        return [round(float(x), 2) for x in self._s[S_FELL_BACK_POWER:S_FELL_BACK_POWER + 2]]

    @property
    def compiled(self) -> bool:
        return self._control.transform is None and self.params.dither <= 0.0

    def law_parts(self) -> tuple:
        """What ``rtc.node.frame_native`` runs :func:`react` with (and :func:`measure`, in a rehearsal)."""
        m = self._control
        return (m.modal, m.modal_scale, m.modal_bias, m.modal_ref, m.gains, self._ym, self._m, self._a, self._d,
                self._hist, self._rr, self._rb, self._w, self._pred, m.m2c_n, m.m2c_scale, self._par, self._s,
                self._dry_ym)

    def react(self, frame: np.ndarray) -> np.ndarray:
        if not self.compiled:
            return super().react(frame)
        out = self._out[self._flip]
        closed = self.closed
        m = self._control
        n = react(frame.reshape(-1), self._index, self._sig, m.modal, m.modal_scale, m.modal_bias, m.modal_ref,
                  m.gains, self._n_valid, self._n_bias, self._ym, self._m, self._a, self._d, self._hist, self._rr,
                  self._rb, self._w, self._pred, m.m2c_n, m.m2c_scale, self._par, self._s, self._u, self.leak,
                  self.flat, out, closed)
        return self.reacted(n, out, closed)

    def rehearse(self, frame: np.ndarray) -> None:
        """:meth:`ModalLaw.rehearse`, then the predictor's compiled kernels on copies of its state: a first
        call on the loop's thread compiled them, or loaded them from numba's cache, holding the GIL for
        longer than the DM's watchdog (a live switch to this law opened the loop so, in CI)."""
        super().rehearse(frame)
        m = self._control
        c = [x.copy() for x in (self._ym, self._m, self._a, self._d, self._hist, self._rr, self._rb, self._w,
                                self._pred, self._s, self._u)]
        read_only = frame.reshape(-1).copy()  # as frames from the bus come: numba compiles each kind apart
        read_only.flags.writeable = False
        for f, closed in ((frame.reshape(-1), False), (read_only, True)):
            react(f, self._index, self._sig.copy(), m.modal, m.modal_scale, m.modal_bias, m.modal_ref, m.gains,
                  self._n_valid, self._n_bias, *c[:9], m.m2c_n, m.m2c_scale, self._par, c[9], c[10], self.leak,
                  self.flat, self._dry[2], closed)
        measure(frame.reshape(-1), self._index, self._dry[1], m.modal, m.modal_scale, m.modal_bias, m.modal_ref,
                self._n_valid, self._n_bias, self._dry_ym)

    def open(self, reset: bool = True) -> None:
        """Open the loop; the predictor keeps what it learned (only a new number of modes starts it again)."""
        hist, rr, rb, w, s = self._hist, self._rr, self._rb, self._w, self._s
        og, og_sums, dithered, m2 = self.optical_gain, self._gain_sums, self._dithered, self._m2
        super().open(reset)
        if hist.shape[0] == self.config.n_modes:
            self._hist, self._rr, self._rb, self._w = hist, rr, rb, w
            self.optical_gain, self._gain_sums, self._dithered, self._m2 = og, og_sums, dithered, m2
            self._s[S_LEARNED], self._s[S_NEXT_FIT] = s[S_LEARNED], s[S_NEXT_FIT]
        self._s[S_FALLBACKS:S_FELL_BACK_POWER + 2] = s[S_FALLBACKS:S_FELL_BACK_POWER + 2]
        # a new closing: the guard's count, reference and powers start again
        self._s[S_CLOSED_FRAMES] = self._s[S_FELL_BACK] = 0.0
        self._s[S_REF_POWER:S_POWER + 2] = 0.0

    def control(self, ym: np.ndarray, closed: bool) -> np.ndarray | None:
        """The Python frame (with the dither; :func:`react` does the same without one)."""
        prm = self.params
        m = self._m
        np.divide(ym, self._control.gains, out=m)  # the modal residual itself
        pol_m = m
        if prm.dither > 0.0:
            if closed:
                self._track_gain(m)
            else:
                self._d[:] = 0.0  # the DM is at the flat: no dither on it
            pol_m = np.divide(m, self.optical_gain, out=self._pol)
        learn(pol_m, self._a, self._hist, self._rr, self._rb, self._w, self._pred, self._par, self._s, closed)
        if not closed:
            return None
        a = self._a.copy()
        command(m, ym, a, self._d, self._pred, self.leak, self._par, self._s)
        return self._dithered_command(a)

    def _track_gain(self, m: np.ndarray) -> None:
        """One closed-loop frame of the optical-gain estimate: the residual ``m`` was read with the dither
        ``self._d`` in the offset ``self._a`` on the DM."""
        keep = 1.0 - 1.0 / self.params.gain_memory
        if not self._m2.any():
            self._m2[:] = m * m
        else:
            self._m2 += (1.0 - keep) * (m * m - self._m2)
        if self._d.any():
            self._gain_sums *= keep
            self._gain_sums[0] += np.add.reduceat(m * self._d, self._bin_starts)
            self._gain_sums[1] += np.add.reduceat(self._a * self._d, self._bin_starts)
            self._dithered += 1
            num, den = self._gain_sums
            if self._dithered >= GAIN_MIN_FRAMES and np.all(den > 0.0):
                per_bin = np.clip(num / den, *GAIN_RANGE)
                self.optical_gain[:] = np.repeat(per_bin, np.diff(np.append(self._bin_starts, m.size)))

    def _dithered_command(self, a: np.ndarray) -> np.ndarray:
        """The command plus the next dither (kept: it is on the DM during the next frame)."""
        if self.params.dither <= 0.0:
            return a
        np.sqrt(self._m2, out=self._d)
        self._d /= self.optical_gain  # the residual's RMS, not the reading's
        self._d *= np.float32(self.params.dither)
        self._signs.random(dtype=np.float32, out=self._coin)
        self._coin -= np.float32(0.5)
        np.copysign(self._d, self._coin, out=self._d)
        a += self._d
        return a

    def describe(self) -> dict:
        """What the law has learned, in brief (for status and recordings)."""
        w = self._w
        predicting = (self.learned >= self.params.warmup and self._s[S_CLOSED_FRAMES] > self.params.reference
                      and not self.fell_back)
        return {"learned_frames": int(self.learned), "predicting": bool(predicting), "fell_back": self.fell_back,
                "fallbacks": int(self.fallbacks), "fell_back_after": int(self.fell_back_after),
                "fell_back_power": self.fell_back_power, "optical_gain": [round(float(g), 4) for g in
                                                                     self.optical_gain[self._bin_starts]],
                "filter_sum_mean": float(w.sum(axis=1).mean()) if w.size else 0.0}
