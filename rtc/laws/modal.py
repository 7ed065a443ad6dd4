"""The base of modal laws: the frame's KL-mode residual in, the modes' new commands out.

The integrator's frame path (``rtc.kernels.react``) multiplies the pixels by
``M2C_N diag(g) CM_N`` and integrates in actuator space. A modal law needs the
modes themselves, so :class:`ModalLaw` multiplies by ``diag(g) CM_N``
(``n_modes x n_valid``, smaller than the actuator matrix), hands the gained
modal residual ``y_m`` to :meth:`ModalLaw.control`, and turns the modal
command it returns into actuators with ``M2C_N`` (``n_act x n_modes``). The
two products together move about as many bytes as the integrator's one.
Bias, flux normalisation and reference are folded around the MVM as in
:meth:`rtc.pipeline.Pipeline.measure`; the telemetry's residual is ``y_m``
itself (no projection back from the actuators).

Sign convention, as the integrator's: the sensor reads ``m = phi + a`` (the
turbulence plus what the DM's modal offset ``a`` adds), and the
integrator is ``a <- leak a - g m``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
from pydantic import BaseModel, ConfigDict

from rtc import kernels
from rtc.kernels import MatrixStorage
from rtc.pipeline import NO_SCALE, Control, Pipeline


@dataclass(frozen=True)
class ModalControl(Control):
    """:class:`rtc.pipeline.Control` plus the modal matrices."""

    modal: np.ndarray | None = None  # (n_modes, n_valid) float32: diag(g) CM_N (int8 rows with loop.matrix int8)
    modal_bias: np.ndarray | None = None  # (n_modes,) modal @ (bias * 1), of the matrix as stored
    modal_ref: np.ndarray | None = None  # (n_modes,) modal @ reference, of the matrix as stored
    m2c_n: np.ndarray | None = None  # (n_act, n_modes) float32 (int8 rows with loop.matrix int8)
    gains: np.ndarray | None = None  # (n_modes,) float32: gain x modal gain of each mode
    modal_scale: np.ndarray = field(default_factory=lambda: NO_SCALE)  # int8 storage: row scales (none: float32)
    m2c_scale: np.ndarray = field(default_factory=lambda: NO_SCALE)


class NoParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModalLaw(Pipeline):
    """A law in KL-mode space; subclasses implement :meth:`control` (and :meth:`reset_law`).

    ``Params`` (a pydantic model) validates ``loop.law`` for the subclass; :attr:`params` holds it.
    """

    Params: type[BaseModel] = NoParams

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.params = self.Params.model_validate(dict(self.config.law))
        n = self.config.n_modes
        self._mode_buffers(n)
        self._scratch = np.zeros(self.flat.size, np.float32)
        self.reset_law(n)

    def _mode_buffers(self, n: int) -> None:
        if n > self._y.size:
            raise ValueError(f"{n} modes, more than the {self._y.size} actuators")
        # the gained modal residual lives in the pipeline's correction buffer, which a compiled frame loop
        # snapshots for the review (review_snapshots reads its first n entries); a rehearsal's in its scratch
        self._ym = self._y[:n]
        self._dry_ym = self._dry[0][:n]
        self._a = np.zeros(n, np.float32)  # the modal offset applied now (what the last command asked for)

    # --- what a subclass provides -------------------------------------------------------------------------
    def reset_law(self, n_modes: int) -> None:
        """(Re)initialise the law's own state for ``n_modes`` modes (at start, on ``open``, on a new N)."""

    def control(self, ym: np.ndarray, closed: bool) -> np.ndarray | None:
        """This frame's gained modal residual ``ym`` (``g m``) -> the new modal offset ``a`` (closed loop).

        Called on every frame, open loop too (``closed`` False: the law may learn; its return is ignored).
        """
        raise NotImplementedError

    # --- the frame path ------------------------------------------------------------------------------------
    def _compile(self, config):  # type: ignore[no-untyped-def]
        control = super()._compile(config)
        n = config.n_modes
        cm, m2c_n, _ = self._inverses(n, control.transform)
        g = np.full(n, config.gain)
        if config.modal_gains is not None:
            g = g * np.asarray(config.modal_gains[:n], dtype=np.float64)
        modal = np.ascontiguousarray(g[:, None] * cm, dtype=np.float32)
        m2c32 = np.ascontiguousarray(m2c_n, dtype=np.float32)
        if control.transform is None:
            ref, bias = self.reference.astype(np.float64), float(self.bias)
        else:
            ref, bias = control.transform.apply(self.reference.astype(np.float32)).astype(np.float64), 0.0
        scales = {}
        stored = modal.astype(np.float64)
        if config.storage is MatrixStorage.int8:  # both products, as the integrator's matrix (rtc.kernels)
            modal, scales["modal_scale"] = kernels.quantise_rows(modal)
            m2c32, scales["m2c_scale"] = kernels.quantise_rows(m2c32)
            stored = modal.astype(np.float64) * scales["modal_scale"][:, None]  # bias and reference terms of it
        return ModalControl(**{f.name: getattr(control, f.name) for f in fields(Control)},
                            modal=modal, modal_bias=(stored.sum(axis=1) * bias).astype(np.float32),
                            modal_ref=(stored @ ref).astype(np.float32), m2c_n=m2c32, gains=g.astype(np.float32),
                            **scales)

    def install(self, control: Control) -> None:
        n_before = self.config.n_modes
        super().install(control)
        if control.config.n_modes != n_before:  # the law's state is per mode: start it again
            self._mode_buffers(control.config.n_modes)
            self._u[:] = 0
            self.reset_law(control.config.n_modes)

    def measure_modes(self, frame: np.ndarray) -> np.ndarray:
        """The frame's gained modal residual ``diag(g) CM_N s`` (a reused buffer); sets :attr:`dark`."""
        m = self._control
        v, ym = self._sig, self._ym
        s = kernels.gather(frame.reshape(-1), self._index, v) - self._n_bias
        self.dark = not s > 0.0
        if self.dark:
            return ym
        if m.transform is not None:
            v -= self.bias
            v = m.transform.apply(v, self._n_valid / s)
            k = 1.0
        else:
            k = self._n_valid / s
        kernels.mvm(m.modal, m.modal_scale, v, ym)
        kernels.finish(ym, k, m.modal_bias, m.modal_ref, ym, 1.0, ym, ym, False)  # open-loop branch: ym only
        return ym

    def react(self, frame: np.ndarray) -> np.ndarray:
        ym = self.measure_modes(frame)
        if self.dark:
            return self._commands
        a = self.control(ym, self.closed)
        if self.closed and a is not None:
            self._a[:] = a
            kernels.mvm(self._control.m2c_n, self._control.m2c_scale, self._a, self._u)
            self._commands = self.clip(self._u)
        else:
            self._a[:] = 0.0
        return self._commands

    def rehearse(self, frame: np.ndarray) -> None:
        """The measurement and telemetry alone: the law does not see the frame (it would learn from it)."""
        self.measure_modes(frame)
        self.telemetry()

    def telemetry(self) -> tuple[np.ndarray, float]:
        m = self._control
        residual = self._ym / m.gains * m.weights
        return residual, float(np.sqrt(residual @ residual))

    def residuals(self, y: np.ndarray) -> np.ndarray:
        """:meth:`telemetry`'s per-mode residuals of snapshots of the correction buffer (one row each)."""
        m = self._control
        return y[:, :m.gains.size] / m.gains * m.weights

    def open(self, reset: bool = True) -> None:
        super().open(reset)
        if reset:
            self._a[:] = 0.0
            self.reset_law(self.config.n_modes)


class ModalIntegrator(ModalLaw):
    """The leaky integrator written as a modal law: ``a <- leak a - g m``.

    The same law as the default pipeline, through the modal path (two MVMs): the reference that a modal
    law's cost and numbers are weighed against, and the simplest example of :meth:`ModalLaw.control`.
    """

    def control(self, ym: np.ndarray, closed: bool) -> np.ndarray | None:
        if not closed:
            return None
        a = self._a * self.leak
        a -= ym
        return a
