"""The paper's experiment over the distributed bench: one process per node, lockstep clock.

``ghost experiment median --distributed`` runs the protocol of
``tools.experiments.experiment.run_experiment`` (open loop, close, settle, closed loop)
with ``ghost up --clock lockstep``, records every stream and computes the
same numbers from the recording (``tools.experiments.from_recording``). The lockstep
bench reproduces the in-process loop frame for frame (WFS frames, commands,
residuals) and its science camera integrates the wavefront of every tick,
so the two give the same numbers, up to the float32 that residuals and
science images travel in (measured, 10 s phases: WFE and contrasts within
1e-9 relative, per-mode gains within 3e-7):

* the clock closes the loop before tick ``n_ol`` (the in-process close);
* the run lasts ``2 n_ol + n_settle`` ticks;
* a science read-out covers R ticks, R dividing both ``n_ol`` and
  ``n_settle``, so the open-loop image is the mean of ticks ``0..n_ol-1`` and
  the closed-loop one of the last ``n_ol`` ticks, as in one process.

It is slower (~120 ticks per second of wall time on the 2-core VM, against
~650 steps in one process): it is the check that the campaigns' numbers do not depend on
running in one process, and a way to run a configuration with every node
as on the real bench.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from rtc.transport import keys

from tools.assembly.config import BenchConfig
from tools.experiments.experiment import ExperimentResult, Progress, contrast_table, experiment_frames
from tools.experiments.from_recording import from_recording
from rtc.transport.runtime import MAX_SCI_RATE_HZ, Clock
from tools.ops.supervisor import last_lines
from tools.ops.up import UpOptions, run_up

log = logging.getLogger(__name__)


def readout_ticks(n_ol: int, n_settle: int, loop_hz: float, sci_hz: float) -> int:
    """Ticks per science read-out: the largest divisor of ``n_ol`` and ``n_settle`` not above the
    configured ``loop_hz / sci_hz``, so that the OL and CL windows hold whole read-outs."""
    common = math.gcd(n_ol, n_settle)
    wanted = max(1, int(round(loop_hz / sci_hz)))
    best = max(d for d in range(1, min(common, wanted) + 1) if common % d == 0)
    need = math.ceil(loop_hz / MAX_SCI_RATE_HZ - 1e-9)
    if best < need:
        fits = [d for d in range(need, max(n_settle, wanted, need) + 1) if n_settle % d == 0] or [wanted]
        step = max([d for d in fits if d <= wanted] or fits[:1])
        hint = max(step, round(n_ol / step) * step) / loop_hz
        raise ValueError(f"the open loop ({n_ol} frames) and the settling ({n_settle} frames) share no divisor "
                         f"of at least {need} frames for the science read-outs (at most {MAX_SCI_RATE_HZ:g} per "
                         f"second); choose --seconds so that they do, e.g. {hint:g}")
    return best


def lockstep_config(cfg: BenchConfig, n_ol: int, n_settle: int) -> BenchConfig:
    """``cfg`` on the lockstep clock, with aligned science read-outs and the in-process experiment's cube."""
    rate = cfg.loop.rate_hz
    r = readout_ticks(n_ol, n_settle, rate, cfg.runtime.sci.rate_hz)
    # the SLM node plays the in-process experiment's cube (``experiment_frames``, the same cache entry):
    # long enough never to wrap around
    cube_s = (experiment_frames(cfg, n_ol, n_settle) - 0.5) / cfg.slm.rate_hz
    runtime = cfg.runtime.model_dump()
    runtime.update(clock=Clock.lockstep.value, sci={**runtime["sci"], "rate_hz": rate / r}, cube_seconds=cube_s)
    return cfg.with_changes(runtime=runtime)


def run_experiment_on_bench(cfg: BenchConfig, seconds: float = 10.0, settle_s: float = 0.3,
                            record: Path | None = None, progress: Progress | None = None,
                            stop: threading.Event | None = None, root: str = keys.ROOT) -> ExperimentResult:
    """The OL -> CL experiment over the distributed lockstep bench (see module docstring).

    ``record`` keeps the recording (default: a temporary file, removed); ``root`` is the key root of
    the bench (``ghost up``'s default; tests use their own). Raises ``RuntimeError``
    if a node fails or the run is interrupted, ``ValueError`` for an impossible protocol.
    """
    if seconds <= 0 or settle_s < 0:
        raise ValueError(f"seconds must be > 0 and settle_s >= 0 (got seconds={seconds}, settle_s={settle_s})")
    t0 = time.perf_counter()
    rate = cfg.loop.rate_hz
    n_ol, n_settle = int(round(seconds * rate)), int(round(settle_s * rate))
    bench_cfg = lockstep_config(cfg, n_ol, n_settle)
    stop = stop or threading.Event()
    with tempfile.TemporaryDirectory(prefix="ghost-experiment-") as tmp:
        path = Path(record) if record is not None else Path(tmp) / "experiment.mcap"
        opts = UpOptions(bench_cfg, duration_s=(2 * n_ol + n_settle) / rate, loop="closed", record=path,
                         root=root, run_dir=Path(tmp) / "run", open_loop_s=n_ol / rate)
        summary = run_up(opts, stop, log=log.info, progress=progress)
        if summary["interrupted"]:
            raise RuntimeError("interrupted")
        failed = {n: c for n, c in summary["exit_codes"].items() if c not in (0, None)}
        if failed:
            raise RuntimeError(f"nodes failed: {failed}; {kept_logs(opts.run_dir / 'logs', failed)}")
        r = bench_cfg.loop.rate_hz / bench_cfg.runtime.sci.rate_hz
        want, got = int(round((2 * n_ol + n_settle) / r)), sci_readouts(path)
        if got < want:
            raise RuntimeError(f"the science camera published {got} of its {want} read-outs (it is not in the tick "
                               f"barrier and fell behind); {kept_logs(opts.run_dir / 'logs', ['sci'])}")
        data = from_recording(path, settle_s)
        events = divergences(path, rate)
    # the in-process windows: OL before the close, CL every frame from settle_s after it (a loop that
    # opened itself included, as run_experiment counts it)
    t_close = data.t_close_s
    cl_mask = (np.zeros_like(data.closed) if t_close is None
               else data.t_s >= t_close + settle_s - 0.5 / rate)
    masks = {"ol": data.ol_mask, "settle": ~data.ol_mask & ~cl_mask, "cl": cl_mask}
    telemetry = {name: {"t_s": data.t_s[m], "wfe": data.wfe[m], "residual": data.residual[m],
                        "closed": data.closed[m]} for name, m in masks.items()}
    ol, cl = data.wfe[masks["ol"]], data.wfe[cl_mask]
    sigma_ol, sigma_cl = data.residual[masks["ol"]].std(axis=0), data.residual[cl_mask].std(axis=0)
    return ExperimentResult(
        config=cfg, wfe_ol=float(ol.mean()), wfe_cl=float(cl.mean()) if cl.size else float("nan"),
        wfe_ol_std=float(ol.std()), wfe_cl_std=float(cl.std()) if cl.size else float("nan"),
        sigma_ol=sigma_ol, sigma_cl=sigma_cl,
        contrast=contrast_table(data.image_ol, data.image_cl, data.radius_lod),
        loop_broken=data.loop_opened or bool(events), events=events, seconds=time.perf_counter() - t0,
        image_ol=data.image_ol, image_cl=data.image_cl, radius_lod=data.radius_lod, telemetry=telemetry,
        image_floor=data.image_floor)


def kept_logs(logs: Path, names: Iterable[str], n_lines: int = 8) -> str:
    """Copy the run's node logs out of its temporary directory; their path and the named nodes' last lines."""
    keep = Path(tempfile.mkdtemp(prefix="ghost-experiment-logs-"))
    if logs.is_dir():
        shutil.copytree(logs, keep, dirs_exist_ok=True)
    tails = [f"--- {name}.log (last lines):\n" + "\n".join(last_lines(keep / f"{name}.log", n_lines))
             for name in names if (keep / f"{name}.log").is_file()]
    return "\n".join([f"node logs kept in {keep}", *tails])


def sci_readouts(path: Path) -> int:
    """Science read-outs in a recording."""
    from rtc.recording.storage import open_recording

    return sum(t.count for t in open_recording(path).topics() if t.name.endswith("/sci/frame"))


def divergences(path: Path, rate_hz: float) -> list[tuple[float, str]]:
    """(bench time, "loop opened: reason") of every divergence the RTC reported in a recording."""
    from rtc.recording.storage import open_recording

    rec = open_recording(path)
    topics = [t.name for t in rec.topics() if t.name.endswith("/rtc/events")]
    out = []
    for m in rec.messages(topics):
        e = m.data if isinstance(m.data, dict) else json.loads(bytes(m.data))
        if e.get("event") == "loop_opened" and e.get("divergence"):
            out.append((int(e["frame"]) / rate_hz, str(e.get("reason"))))
    return out
