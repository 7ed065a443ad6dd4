"""The RTC pipeline: frame -> signal -> modal residual -> leaky integrator -> DM commands.

The critical path, ``react`` (COSMIC's "last pixel to DM voltages"):

1. valid-pixel extraction and bias subtraction,
2. flux normalisation (mean over valid pixels = 1) and reference subtraction
   (with a non-linear ``loop.reconstructor``: the pixels turned into phases
   first, ``rtc/reconstructors.py``),
3. one MVM, ``y = M2C_N diag(g) CM_N s``, with CM_N the pseudo-inverse of
   the modal IM truncated to N modes (the gains folded in),
4. leaky integrator on the DM offset from the flat, ``u <- leak u - y``,
5. commands = flat + u, clipped to 0..1.

Then, off the critical path, ``telemetry``: the paper's residual, the WFS
residual times the command matrix, in normalised DM command units. The modal
residual is recovered exactly from y, ``m = pinv(M2C_N) y / g``; each mode's
value is m_i times the RMS over actuators of its command vector, the total
their quadratic sum. ``step`` = ``react`` + ``telemetry`` + the safety test.
Leaking the actuator offsets is the same as leaking every KL mode, so modes
dropped when N decreases decay away. A change of gain, leak, modes or modal
gains is compiled by ``prepare`` into new matrices without touching the
running state (a new number of modes takes two pseudo-inverses; the other
changes reuse them), so the RTC node does it outside its
frame lock, and ``install`` swaps them in with one assignment.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from rtc import kernels
from rtc.kernels import MatrixStorage
from rtc.reconstructors import PixelPhase, ZwfsTerms, pixel_phase
from rtc.safety import DivergenceDetector

NO_SCALE = np.zeros(0, np.float32)  # the row scales of a float32 matrix (Pipeline.loop_parts): none
# review_snapshots: from this many frames one matrix product; below it one matrix-vector product each,
# since OpenBLAS's sgemm on 2-5 rows of the residuals' projection took 2-5x as long as that many
# sgemv (docs/performance.md, "The review's residuals")
REVIEW_GEMM_ROWS = 8


def command_matrix(modal_im: np.ndarray, n_modes: int, rcond: float = 1e-4) -> np.ndarray:
    """Pseudo-inverse of the modal IM truncated to its first ``n_modes`` columns."""
    if not 1 <= n_modes <= modal_im.shape[1]:
        raise ValueError(f"n_modes={n_modes} outside 1..{modal_im.shape[1]} (modes of this calibration)")
    return np.linalg.pinv(modal_im[:, :n_modes], rcond=rcond)


@dataclass(frozen=True)
class Control:
    """What a :class:`LoopConfig` compiles to: the matrices ``react`` and ``telemetry`` use."""

    config: LoopConfig
    cm_act: np.ndarray  # (n_act, n_valid) float32: M2C_N diag(g) CM_N
    cm_bias: np.ndarray  # (n_act,) cm_act @ (bias * 1)
    cm_ref: np.ndarray  # (n_act,) cm_act @ reference
    proj: np.ndarray  # (n_modes, n_act) pinv(M2C_N) / g
    weights: np.ndarray  # (n_modes,) RMS over actuators of each mode's command vector
    leak: np.float32
    transform: PixelPhase | None = None  # the non-linear reconstructor's pixel transform (None: linear)
    matrix: np.ndarray | None = None  # what the frame path multiplies by: cm_act, or its int8 rows (loop.matrix)
    scale: np.ndarray | None = None  # (n_act,) float32 row scales of an int8 ``matrix``


_GENERATIONS = itertools.count(1)


@dataclass(frozen=True)
class StepResult:
    """What one pipeline step produced."""

    commands: np.ndarray  # (n_act,) float32, clipped
    residual: np.ndarray  # (n_modes,) per-mode residual, command units
    wfe: float  # quadratic sum of ``residual``
    n_clipped: int
    closed: bool
    event: str | None  # set when the loop opened itself, or a frame was rejected


class Pipeline:
    """Stateful RTC pipeline for one sensor and one calibration.

    Parameters
    ----------
    valid : ndarray of bool
        Valid-pixel mask of the camera frame.
    reference : ndarray (n_valid,)
        Reference normalised signal.
    modal_im : ndarray (n_valid, n_max)
        Modal interaction matrix (normalised signal per modal unit).
    m2c : ndarray (n_act, n_max)
        Modes-to-commands matrix.
    flat : ndarray (n_act,)
        Command vector around which the integrator works (calibrated flat).
    config : rtc.config.LoopConfig
        Gain, leak, modes, safety (the module that configures the laws sits above them).
    bias_adu : float
        Camera bias subtracted from frames.
    rcond : float
        Relative singular-value cut-off of the pseudo-inverse.
    zwfs_terms : rtc.reconstructors.ZwfsTerms, optional
        The sensor model's terms of Eq. 1, which a non-linear ``loop.reconstructor`` needs.
    """

    def __init__(self, valid: np.ndarray, reference: np.ndarray, modal_im: np.ndarray, m2c: np.ndarray,
                 flat: np.ndarray, config: LoopConfig, bias_adu: float = 0.0,
                 rcond: float = 1e-4, zwfs_terms: ZwfsTerms | None = None) -> None:
        self._index = np.flatnonzero(np.asarray(valid, dtype=bool))
        if reference.shape != (self._index.size,):
            raise ValueError(f"reference has shape {reference.shape}, expected ({self._index.size},)")
        if modal_im.shape[0] != self._index.size or m2c.shape[1] != modal_im.shape[1]:
            raise ValueError("modal IM, M2C and valid pixels do not match")
        self.n_max_modes = modal_im.shape[1]
        self.reference = reference.astype(np.float32)
        self.modal_im = modal_im
        self.m2c = m2c.astype(np.float32)
        self.flat = flat.astype(np.float32)
        self._weights_all = np.sqrt(np.mean(m2c**2, axis=0)).astype(np.float32)
        self.bias = np.float32(bias_adu)
        self.rcond = rcond
        self.safety = DivergenceDetector(config.safety)
        self.closed = False
        # every close and open starts a new generation (unique across pipelines); a compiled loop's review,
        # which runs on a thread of its own (review_snapshots), tests safety only for the generation in force
        self.generation = next(_GENERATIONS)
        self._u = np.zeros(self.flat.size, dtype=np.float32)
        self._y = np.zeros(self.flat.size, dtype=np.float32)
        self._commands = self.flat.copy()
        self._n_clipped = 0
        self._sig = np.zeros(self._index.size, dtype=np.float32)
        self._out = np.empty((2, self.flat.size), np.float32)  # commands, two in turn (no allocation)
        self._flip = 0
        self.dark = False  # the last frame had no flux above the bias
        self._own_law = type(self).integrate is Pipeline.integrate
        self._dry = (np.empty_like(self._y), np.empty_like(self._sig), np.empty_like(self.flat))
        self._n_valid = float(self._index.size)
        self._n_bias = self._n_valid * float(self.bias)
        # |u| below this cannot take any actuator out of 0..1: skip the clip test
        self._margin = float(np.min(np.minimum(self.flat, 1.0 - self.flat)))
        self.zwfs_terms = zwfs_terms
        self._inverted: tuple[tuple[int, str], np.ndarray, np.ndarray, np.ndarray] | None = None
        self._control = self._compile(config)

    @property
    def n_modes(self) -> int:
        return self.config.n_modes

    @property
    def commands(self) -> np.ndarray:
        """Last commands sent (held when a frame is rejected)."""
        return self._commands

    @property
    def offset(self) -> np.ndarray:
        """The DM offset from the flat that the law integrates, ``u`` (updated in place; zeroed by ``open``)."""
        return self._u

    @property
    def leak(self) -> np.float32:
        """The leak in force (``loop set`` changes it)."""
        return self._control.leak

    def _compile(self, config: LoopConfig) -> Control:
        n = config.n_modes
        if n > self.n_max_modes:
            raise ValueError(f"n_modes={n} exceeds the {self.n_max_modes} modes of this calibration")
        if config.modal_gains is not None and len(config.modal_gains) < n:
            raise ValueError(f"modal_gains has {len(config.modal_gains)} entries, needs >= n_modes={n}")
        g = np.full(n, config.gain)
        if config.modal_gains is not None:
            g = g * np.asarray(config.modal_gains[:n], dtype=np.float64)
        if np.any(g <= 0):
            raise ValueError("modal_gains must make every controlled mode's gain > 0")
        transform = pixel_phase(config.reconstructor, self.zwfs_terms)
        cm, m2c_n, m2c_pinv = self._inverses(n, transform)
        cm_act = (m2c_n * g) @ cm
        if transform is None:
            ref = self.reference.astype(np.float64)
        else:  # the reference's phase; bias and normalisation are applied to the pixels before the transform
            ref = transform.apply(self.reference.astype(np.float32)).astype(np.float64)
        # linear: folded into the MVM, y = k (CM v - bias CM 1) - CM ref, k = n / sum(v - bias)
        cm32 = np.ascontiguousarray(cm_act, dtype=np.float32)
        if config.storage is MatrixStorage.int8:
            matrix, scale = kernels.quantise_rows(cm32)
            stored = matrix.astype(np.float64) * scale[:, None]  # bias and reference terms of the stored matrix
        else:
            matrix, scale, stored = cm32, None, cm_act
        return Control(config=config,
                       cm_act=cm32,
                       cm_bias=(stored.sum(axis=1) * (float(self.bias) if transform is None else 0.0)).astype(np.float32),
                       cm_ref=(stored @ ref).astype(np.float32),
                       proj=np.ascontiguousarray(m2c_pinv / g[:, None], dtype=np.float32),
                       weights=self._weights_all[:n], leak=np.float32(config.leak), transform=transform,
                       matrix=matrix, scale=scale)

    def _inverses(self, n: int, transform: PixelPhase | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CM_N, M2C_N and pinv(M2C_N) for ``n`` modes and the reconstructor; the last ones are kept.

        The two pseudo-inverses are most of a change's cost, and a change of gain, modal gains or
        leak keeps them. A non-linear reconstructor's IM is the measured one in phase units: times
        the transform's derivative at the reference, where the closed loop works.
        """
        key = (n, "linear" if transform is None else transform.kind.value)
        if self._inverted is None or self._inverted[0] != key:
            m2c_n = self.m2c[:, :n].astype(np.float64)
            im = self.modal_im if transform is None else transform.derivative(self.reference)[:, None] * self.modal_im
            self._inverted = (key, command_matrix(im, n, self.rcond), m2c_n, np.linalg.pinv(m2c_n))
        return self._inverted[1:]

    @property
    def config(self) -> LoopConfig:
        return self._control.config

    def prepare(self, **changes: object) -> Control:
        """The current settings with ``changes``, validated and compiled; the pipeline is not touched.

        Raises ``pydantic.ValidationError`` or ``ValueError`` (naming the field) for a refused change.
        """
        merged = self.config.model_dump()
        merged.update(changes)
        return self._compile(type(self.config).model_validate(merged))

    def install(self, control: Control) -> None:
        """Swap in ``control`` (from this pipeline's :meth:`prepare`): one assignment, nothing half-applied."""
        if control.cm_act.shape != (self.flat.size, self._index.size):
            raise ValueError("these matrices were compiled for another calibration")
        self._control = control

    def configure(self, **changes: object) -> LoopConfig:
        """Change gain, leak, n_modes, modal_gains while running; validated, atomic."""
        self.install(self.prepare(**changes))
        return self.config

    def close(self, open_loop_level: float | None = None) -> None:
        """Close the loop; ``open_loop_level`` arms the divergence test."""
        self.generation = next(_GENERATIONS)
        self.safety.arm(open_loop_level)
        self.closed = True

    def open(self, reset: bool = True) -> None:
        """Open the loop; with ``reset`` the DM goes back to the flat."""
        self.generation = next(_GENERATIONS)
        self.closed = False
        if reset:
            self._u[:] = 0
            self._commands = self.flat.copy()

    def react(self, frame: np.ndarray) -> np.ndarray:
        """Critical path: frame -> new commands (unchanged in open loop). No telemetry.

        With this class's own law (the leaky integrator) and the linear reconstructor it is one
        compiled kernel, ``rtc.kernels.react``; a law of its own (``integrate`` overridden) or a
        non-linear reconstructor runs :meth:`measure` then :meth:`integrate`. A frame whose valid
        pixels hold no flux above the bias changes nothing (:attr:`dark` is set).
        """
        m = self._control
        if m.transform is None and self._own_law:
            frame = frame.reshape(-1)
            out = self._out[self._flip]
            closed = self.closed
            return self.reacted(self._kernel(m, frame, self._sig, self._y, out, closed), out, closed)
        y = self.measure(frame)
        if self.closed and not self.dark:
            self._commands = self.integrate(y)
        return self._commands

    def reacted(self, n: int, out: np.ndarray, closed: bool) -> np.ndarray:
        """After a compiled frame wrote ``out`` (``self._out[self._flip]``) and returned ``n`` (actuators
        clipped, -1 for a dark frame): the commands in force, and the buffers' turn."""
        self.dark = n < 0
        if closed and n >= 0:
            self._n_clipped = n
            self._commands = out
            self._flip ^= 1
        return self._commands

    @property
    def compiled(self) -> bool:
        """Whether :meth:`react` is the compiled linear path alone (this class's law, the linear reconstructor),
        which a compiled frame loop (``rtc.node.frame_native``) can run itself."""
        return self._control.transform is None and self._own_law and type(self).react is Pipeline.react

    def loop_parts(self) -> tuple:
        """What a compiled frame loop runs ``rtc.kernels.react`` (or ``react_int8``) with, for the settings in
        force, after the commands in force were copied into ``outs[1 - flip]`` (see :meth:`loop_done`):
        ``(index, v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, outs, flip, dry)``,
        ``scale`` empty for a float32 matrix, ``dry`` the (y, v, out) scratch of a rehearsal."""
        m = self._control
        current = self._out[1 - self._flip]
        if self._commands is not current:
            current[:] = self._commands
            self._commands = current
        scale = m.scale if m.scale is not None else NO_SCALE
        return (self._index, self._sig, m.matrix, scale, m.cm_bias, m.cm_ref, self._n_valid, self._n_bias,
                self._y, self._u, np.float32(m.leak), self.flat, self._out, self._flip, self._dry)

    def law_parts(self) -> tuple:
        """A law's own state and matrices, which a compiled frame loop runs it with (``rtc.node.frame_native``
        tells the laws apart by their types): ``()`` for the integrator, whose are :meth:`loop_parts`."""
        return ()

    def loop_done(self, flip: int, n_clipped: int, dark: bool) -> None:
        """After a compiled frame loop ran :meth:`loop_parts`: its buffer turn, the last frame's clipped
        actuators and darkness; the commands in force are ``outs[1 - flip]``."""
        self._flip = flip
        self._commands = self._out[1 - flip]
        self._n_clipped = n_clipped
        self.dark = dark

    def _kernel(self, m: Control, frame: np.ndarray, v: np.ndarray, y: np.ndarray, out: np.ndarray,
                closed: bool) -> int:
        """The compiled linear frame path for ``m``'s matrix storage (``rtc.kernels``); its return value."""
        if m.scale is None:
            return kernels.react(frame, self._index, v, m.matrix, m.cm_bias, m.cm_ref, self._n_valid, self._n_bias,
                                 y, self._u, m.leak, self.flat, out, closed)
        return kernels.react_int8(frame, self._index, v, m.matrix, m.scale, m.cm_bias, m.cm_ref, self._n_valid,
                                  self._n_bias, y, self._u, m.leak, self.flat, out, closed)

    def measure(self, frame: np.ndarray) -> np.ndarray:
        """This frame's correction in actuator space, ``y = M2C_N diag(g) CM_N s`` (a view, reused).

        Same arithmetic as ``cm_act @ signal(frame)``, with the bias, the
        normalisation and the reference folded around the MVM so that only
        the raw valid pixels are touched; a non-linear reconstructor
        normalises the pixels and turns them into phases before the MVM.
        A dark frame (no flux above the bias) leaves ``y`` as it was and sets :attr:`dark`.
        """
        m = self._control
        v, y = self._sig, self._y
        s = kernels.gather(frame.reshape(-1), self._index, v) - self._n_bias
        self.dark = not s > 0.0
        if self.dark:
            return y
        if m.transform is not None:
            v -= self.bias
            v = m.transform.apply(v, self._n_valid / s)
            k = 1.0
        else:
            k = self._n_valid / s
        if m.scale is None:
            kernels.mvm_f32(m.matrix, v, y)
        else:
            kernels.mvm_int8(m.matrix, m.scale, v, y)
        kernels.finish(y, k, m.cm_bias, m.cm_ref, self._u, m.leak, self.flat, self._out[0], False)
        return y

    def integrate(self, y: np.ndarray) -> np.ndarray:
        """The control law, closed loop only: ``u <- leak u - y``, commands = flat + u, clipped.

        A subclass named by ``loop.controller`` overrides this (and :meth:`open`, to reset
        state of its own) to try another law; the measurement, telemetry and safety stay.
        """
        u = self._u
        u *= self.leak
        u -= y
        return self.clip(u)

    def clip(self, u: np.ndarray) -> np.ndarray:
        """New commands ``flat + u``, limited to the stroke (0..1); counts the actuators clipped."""
        commands = self.flat + u
        if float(np.abs(u).max()) > self._margin and (commands.min() < 0.0 or commands.max() > 1.0):
            self._n_clipped = int(np.count_nonzero((commands < 0.0) | (commands > 1.0)))
            np.clip(commands, 0.0, 1.0, out=commands)
        else:
            self._n_clipped = 0
        return commands

    def rehearse(self, frame: np.ndarray) -> None:
        """The open-loop frame path and telemetry on ``frame``, changing no state of the law (the RTC
        node warms its code and caches with it before frames arrive)."""
        closed = self.closed
        self.closed = False
        try:
            self.review(self.react(frame), False)
        finally:
            self.closed = closed

    def telemetry(self) -> tuple[np.ndarray, float]:
        """Per-mode residual (command units) and its quadratic sum for the last ``react``."""
        m = self._control
        residual = (m.proj @ self._y) * m.weights
        return residual, float(np.sqrt(residual @ residual))

    def step(self, frame: np.ndarray) -> StepResult:
        """Process one WFS frame: react, telemetry, safety."""
        if frame.dtype.kind == "f" and not np.all(np.isfinite(frame)):
            return StepResult(self._commands, np.full(self.n_modes, np.nan, np.float32), float("nan"),
                              0, self.closed, "non-finite frame rejected; last command held")
        was_closed = self.closed
        commands = self.react(frame)
        if self.dark:
            return StepResult(commands, np.full(self.n_modes, np.nan, np.float32), float("nan"), 0, self.closed,
                              "frame without flux above the bias rejected; last command held")
        return self.review(commands, was_closed)

    def review(self, commands: np.ndarray, was_closed: bool) -> StepResult:
        """After ``react`` (off the critical path): telemetry and the safety test.

        ``commands`` are what ``react`` returned, ``was_closed`` the loop state
        before it. On a safety trip the loop opens and the result carries the
        flat (the RTC node, which has already sent ``commands``, sends it too).
        """
        residual, wfe = self.telemetry()
        if not was_closed:
            return StepResult(commands, residual, wfe, 0, False, None)
        reason = self._safety_test(commands, wfe, self._n_clipped)
        if reason is not None:
            self.open(reset=True)
            return StepResult(self._commands, residual, wfe, self._n_clipped, False, reason)
        return StepResult(commands, residual, wfe, self._n_clipped, True, None)

    def review_snapshots(self, y: np.ndarray, commands: np.ndarray, n_clipped: np.ndarray, was_closed: np.ndarray,
                         generation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, str | None]:
        """:meth:`review` of frames a compiled loop handled, from their snapshots, on another thread.

        One row per frame, oldest first: ``y`` its correction (:meth:`measure`'s), ``commands`` those in
        force after it, ``n_clipped`` its clipped actuators, ``was_closed`` the loop state it was handled
        in, ``generation`` the :attr:`generation` it was handled in. Returns the per-mode residuals (one
        row per frame), their quadratic sums, which frames are of the generation still in force, and the
        first frame that tripped the safety test with its reason (-1, None: none). Only a closed loop's
        frames of the generation in force go through the safety test, up to the first trip. A trip does
        not open the loop here (the loop's state is the frame lock's): the caller opens it under the lock.
        The caller also keeps this from running beside :meth:`close` or :meth:`open` (the RTC's review
        lock), which start a new generation and re-arm the safety test.
        """
        residual = self.residuals(y)
        wfe = np.sqrt(np.einsum("ij,ij->i", residual, residual, dtype=np.float64))
        tripped, reason = -1, None
        current = generation == self.generation
        for i in np.flatnonzero(current & was_closed):
            reason = self._safety_test(commands[i], float(wfe[i]), int(n_clipped[i]))
            if reason is not None:
                tripped = int(i)
                break
        return residual, wfe, current, tripped, reason

    def residuals(self, y: np.ndarray) -> np.ndarray:
        """:meth:`telemetry`'s per-mode residuals of corrections ``y`` (one row each)."""
        m = self._control
        residual = np.empty((len(y), m.proj.shape[0]), np.float32)
        if len(y) < REVIEW_GEMM_ROWS:  # one matrix-vector product per frame, as review() computes it
            for i in range(len(y)):
                np.dot(m.proj, y[i], out=residual[i])
        else:
            np.matmul(y, m.proj.T, out=residual)
        residual *= m.weights
        return residual

    def _safety_test(self, commands: np.ndarray, wfe: float, n_clipped: int) -> str | None:
        """The divergence detector on one closed-loop frame."""
        offset = commands - self.flat
        reason = self.safety.update(wfe, n_clipped / commands.size, float(np.sqrt(offset @ offset / offset.size)))
        return None if reason is None else f"loop opened: {reason}"
