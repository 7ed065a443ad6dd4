"""The in-process lockstep loop: one thread calls the parts in order, deterministic for a seed.

Step k at bench time t_k = k / rate:

1. the WFS exposes with the DM holding the commands of step k-1,
2. the science camera integrates the same wavefront (if asked),
3. the RTC pipeline turns the frame into the commands applied at step k+1.

That is a one-frame loop delay, as on the bench (COSMIC's 110 us compute is
far below one 2.9 ms frame).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from devices.bench import OpticalBench
from rtc.pipeline import Pipeline
from tools.assembly.truth import ModalTruth


@dataclass
class Telemetry:
    """Per-step records of a run (lists while running, arrays after ``freeze``)."""

    t_s: list = field(default_factory=list)
    wfe: list = field(default_factory=list)
    residual: list = field(default_factory=list)
    closed: list = field(default_factory=list)
    n_clipped: list = field(default_factory=list)
    events: list = field(default_factory=list)
    true_residual: list = field(default_factory=list)  # the true modal residual of every ``truth_every``-th step
    true_index: list = field(default_factory=list)  # the steps (indices into the lists above) they belong to
    true_opd_rms: list = field(default_factory=list)  # their in-band OPD error (nm RMS) inside the Lyot stop, outside

    def arrays(self) -> dict[str, np.ndarray]:
        return {"t_s": np.asarray(self.t_s), "wfe": np.asarray(self.wfe),
                "residual": np.asarray(self.residual), "closed": np.asarray(self.closed),
                "n_clipped": np.asarray(self.n_clipped), "true_residual": np.asarray(self.true_residual),
                "true_index": np.asarray(self.true_index, dtype=np.int64),
                "true_opd_rms": np.asarray(self.true_opd_rms).reshape(-1, 2)}


class LockstepLoop:
    """Runs a bench and a pipeline in lockstep.

    Parameters
    ----------
    bench : OpticalBench
    pipeline : Pipeline
    rate_hz : float
        Loop rate; the SLM keeps its own rate.
    truth : ModalTruth, optional
        Records the true modal residual (``tools/assembly/truth.py``) of every ``truth_every``-th step in the
        telemetry (a filter and a projection of the beam on the modes, each time).
    """

    def __init__(self, bench: OpticalBench, pipeline: Pipeline, rate_hz: float, truth: ModalTruth | None = None,
                 truth_every: int = 25) -> None:
        if truth_every < 1:
            raise ValueError(f"truth_every must be >= 1 (got {truth_every})")
        self.bench = bench
        self.pipeline = pipeline
        self.rate_hz = rate_hz
        self.truth = truth
        self.truth_every = truth_every
        self.k = 0
        self.applied = pipeline.commands.copy()

    @property
    def t_s(self) -> float:
        return self.k / self.rate_hz

    def step(self, science: bool = False):
        """One loop step; returns the pipeline's StepResult."""
        t = self.t_s
        frame = self.bench.wfs_frame(t, self.applied)
        if science:
            self.bench.science_integrate(t, self.applied)
        result = self.pipeline.step(frame)
        self.applied = result.commands
        self.k += 1
        return result

    def run(self, n_steps: int, telemetry: Telemetry | None = None, science: bool = False,
            progress: Callable[[int, int], None] | None = None) -> Telemetry:
        """Run ``n_steps`` steps, recording telemetry."""
        tel = telemetry if telemetry is not None else Telemetry()
        for i in range(n_steps):
            t = self.t_s
            if self.truth is not None and self.k % self.truth_every == 0:
                tel.true_index.append(len(tel.t_s))
                true, rms = self.truth.sample(self.bench, t, self.applied)
                tel.true_residual.append(true)
                tel.true_opd_rms.append(rms)
            r = self.step(science)
            tel.t_s.append(t)
            tel.wfe.append(r.wfe)
            tel.residual.append(r.residual)
            tel.closed.append(r.closed)
            tel.n_clipped.append(r.n_clipped)
            if r.event:
                tel.events.append((t, r.event))
            if progress is not None and (i % 25 == 0 or i == n_steps - 1):
                progress(i + 1, n_steps)
        return tel
