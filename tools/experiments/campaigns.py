"""Every campaign of the paper as data, and the runner that turns one into rows and figures.

A campaign is a list of named settings, each a set of overrides on the
nominal ``BenchConfig`` (10 m/s, 0.7", ZWFS, 35 lambda/D, 350 modes, gain
0.8, leak 0.99, ZWFS-flat reference, loop and SLM at 350 Hz). Each setting
is one OL -> CL run of ``tools.experiments.experiment.run_experiment`` (in-process
lockstep loop) with ``seconds`` of open and of closed loop (bench time),
scaled by the campaign's ``phase_fraction``.

Two campaigns need more than overrides:

- ``pwfs`` (paper Sect. 5.1): each sensor runs at its best gain. A short
  scan (``scan_fraction`` of the phase length) over ``PWFS_GAIN_GRID`` picks
  the gain whose closed loop gives the deepest mean contrast at 5 lambda/D
  (the paper's criterion: no noise amplification in the controlled region;
  the WFS telemetry is not used because at low flux it is dominated by the
  measurement noise it propagates); then the full run at that gain.
- ``speed`` (paper Sect. 5.2): the loop at 5 kHz takes 14.3 times more
  steps per bench second, so both rates run ``phase_fraction`` = 0.2 of the
  campaign length (2 bench s of each phase by default), on the same
  turbulence, so the comparison stays paired.

Runs are deterministic for a configuration and seed, so within one call a
configuration that appears twice (the nominal point is in several
campaigns) is run once and its result reused. With ``jobs`` > 1 the runs
that do not wait on a gain scan are made first, ``jobs`` processes at a time
(the rows come out the same, in the same order: each run is deterministic and
single-threaded); a scan's chosen gain is then run in the calling process.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtc.reconstructors import ReconstructorKind

from tools.assembly.config import BenchConfig
from tools.experiments.experiment import ExperimentResult, run_experiment
from tools.experiments.rows import Row, make_row
from tools.experiments.workers import run_in_workers

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
DEFAULT_SECONDS = 10.0
PWFS_GAIN_GRID = (0.03, 0.08, 0.15, 0.3, 0.5, 0.8)
ALL = "all"


@dataclass(frozen=True)
class Setting:
    """One configuration of a campaign: a legend label and ``BenchConfig.with_changes`` overrides."""

    label: str
    changes: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    scan_gains: tuple[float, ...] = ()  # non-empty: pick the loop gain by a short scan first

    def config(self, base: BenchConfig) -> BenchConfig:
        return base.with_changes(**{k: dict(v) for k, v in self.changes.items()}) if self.changes else base


@dataclass(frozen=True)
class Campaign:
    """A named list of settings (one paper figure)."""

    name: str
    title: str
    settings: tuple[Setting, ...]
    phase_fraction: float = 1.0  # of the campaign's seconds per phase
    scan_fraction: float = 0.4  # of the phase length, for gain scans


def _sweep(section: str, key: str, values, label: Callable[[Any], str]) -> tuple[Setting, ...]:
    return tuple(Setting(label(v), {section: {key: v}}) for v in values)


_PWFS = {"wfs": {"sensor": "pwfs"}, "calibration": {"reference": "dm-flat"}}
RECONSTRUCTORS = tuple(k.value for k in ReconstructorKind)
# where the paper's loop held and a model's may not (issue 16): the reconstructor campaign's conditions
HARD_CASES: tuple[tuple[str, dict], ...] = (
    ("34 m/s", {"turbulence": {"wind_ms": 34.0}}),
    ("49 λ/D", {"wfs": {"field_stop_lod": 49.0}}),
    ("1.0\", 300 modes", {"turbulence": {"seeing_arcsec": 1.0}, "loop": {"n_modes": 300}}),
    ("1.0\", 34 m/s, 250 modes", {"turbulence": {"seeing_arcsec": 1.0, "wind_ms": 34.0}, "loop": {"n_modes": 250}}),
)

CAMPAIGNS: dict[str, Campaign] = {c.name: c for c in (
    Campaign("wind", "wind speed (seeing 0.7\")",
             _sweep("turbulence", "wind_ms", (5.0, 10.0, 24.0, 34.0), lambda v: f"{v:g} m/s")),
    Campaign("seeing", "seeing (wind 10 m/s), and the paper's remedies at 1.0\": fewer modes",
             _sweep("turbulence", "seeing_arcsec", (0.5, 0.7, 1.0), lambda v: f"{v:g}\"")
             + (Setting("1.0\", 300 modes", {"turbulence": {"seeing_arcsec": 1.0}, "loop": {"n_modes": 300}}),)
             + tuple(Setting(f"1.0\", 34 m/s, {m} modes", {"turbulence": {"seeing_arcsec": 1.0, "wind_ms": 34.0},
                                                          "loop": {"n_modes": m}}) for m in (350, 250))),
    Campaign("flux", "source flux (gain 0.8; and Δmag 5 at gain 0.15)",
             _sweep("source", "dmag", (0.0, 0.7, 1.5, 2.9, 4.5, 5.0), lambda v: f"Δmag {v:g}")
             + (Setting("Δmag 5, gain 0.15", {"source": {"dmag": 5.0}, "loop": {"gain": 0.15}}),)),
    Campaign("modes", "number of controlled KL modes",
             _sweep("loop", "n_modes", (150, 200, 250, 300, 350, 380), lambda v: f"{v} modes")),
    Campaign("gain", "integrator gain", _sweep("loop", "gain", (0.25, 0.5, 0.8, 1.0), lambda v: f"gain {v:g}")),
    Campaign("fieldstop", "field stop diameter",
             _sweep("wfs", "field_stop_lod", (35.0, 49.0), lambda v: f"{v:g} λ/D")),
    Campaign("reference", "loop reference",
             _sweep("calibration", "reference", ("zwfs-flat", "dm-flat"), lambda v: f"{v}")),
    Campaign("pwfs", "ZWFS vs modulated PWFS at Δmag 5, each at its best gain",
             (Setting("ZWFS", {"source": {"dmag": 5.0}}, scan_gains=PWFS_GAIN_GRID),
              Setting("PWFS", {"source": {"dmag": 5.0}, **_PWFS}, scan_gains=PWFS_GAIN_GRID))),
    Campaign("reconstructor", "ZWFS reconstructor in the hard cases",
             tuple(Setting(f"{label}, {rec}", {**changes, "loop": {**changes.get("loop", {}), "reconstructor": rec}})
                   for label, changes in HARD_CASES for rec in RECONSTRUCTORS)),
    Campaign("speed", "loop rate at 34 m/s (SLM at 350 Hz)",
             tuple(Setting(f"loop {r:g} Hz", {"turbulence": {"wind_ms": 34.0}, "loop": {"rate_hz": r}})
                   for r in (350.0, 5000.0)),
             phase_fraction=0.2),
)}


def campaign_names() -> list[str]:
    """Every campaign name, then ``all``."""
    return [*CAMPAIGNS, ALL]


def expand(name: str | Campaign) -> list[Campaign]:
    """The campaigns a name stands for (``all`` is every campaign, in the paper's order).

    A ``Campaign`` stands for itself (a custom or shortened campaign).
    """
    if isinstance(name, Campaign):
        return [name]
    if name == ALL:
        return list(CAMPAIGNS.values())
    if name not in CAMPAIGNS:
        raise ValueError(f"unknown campaign {name!r}; choose one of {', '.join(campaign_names())}")
    return [CAMPAIGNS[name]]


def count_runs(campaigns: list[Campaign]) -> int:
    """Runs a list of campaigns takes (scan points included)."""
    return sum(len(s.scan_gains) + 1 for c in campaigns for s in c.settings)


class _Runner:
    """Runs configurations once each (results are deterministic) and counts progress."""

    def __init__(self, settle_s: float, total: int, progress: Progress | None, distributed: bool = False,
                 stop: threading.Event | None = None) -> None:
        self.settle_s = settle_s
        self.total = total
        self.progress = progress
        self.distributed = distributed
        self.stop = stop
        self.done = 0
        self.memo: dict[tuple[str, float], ExperimentResult] = {}

    def prefetch(self, planned: list[tuple[BenchConfig, float]], jobs: int) -> None:
        """Run the planned configurations in ``jobs`` processes, into the memo (``run`` then finds them)."""
        todo = {}
        for cfg, phase_s in planned:
            todo.setdefault((cfg.model_dump_json(), phase_s), (cfg, phase_s))
        todo = {k: v for k, v in todo.items() if k not in self.memo}
        if not todo:
            return

        def done(key: Any, res: ExperimentResult) -> None:
            self.memo[key] = res
            if self.progress is not None:
                self.progress("prepared runs", sum(k in self.memo for k in todo), len(todo))

        run_in_workers({key: (_run_stripped, (cfg, phase_s, self.settle_s)) for key, (cfg, phase_s) in todo.items()},
                       jobs, done, self.stop)

    def run(self, cfg: BenchConfig, phase_s: float) -> ExperimentResult:
        key = (cfg.model_dump_json(), phase_s)
        if key not in self.memo:
            if self.stop is not None and self.stop.is_set():
                raise RuntimeError("interrupted")
            if self.distributed:
                from tools.experiments.distributed import run_experiment_on_bench
                res = run_experiment_on_bench(cfg, seconds=phase_s, settle_s=self.settle_s, progress=self.progress,
                                              stop=self.stop)
            else:
                res = run_experiment(cfg, seconds=phase_s, settle_s=self.settle_s, progress=self.progress)
            self.memo[key] = dataclasses.replace(res, telemetry={})  # keep the numbers and images only
        self.done += 1
        if self.progress is not None:
            self.progress("configurations", self.done, self.total)
        return self.memo[key]


def _run_stripped(cfg: BenchConfig, phase_s: float, settle_s: float) -> ExperimentResult:
    """One run in a worker process: its numbers and images, without the telemetry."""
    return dataclasses.replace(run_experiment(cfg, seconds=phase_s, settle_s=settle_s), telemetry={})


def _planned(campaigns: list[Campaign], seconds: float, base: BenchConfig) -> list[tuple[BenchConfig, float]]:
    """Every run of the campaigns that does not wait on a gain scan (the scan points included)."""
    out = []
    for camp in campaigns:
        phase_s = seconds * camp.phase_fraction
        for setting in camp.settings:
            cfg = setting.config(base)
            if setting.scan_gains:
                out += [(cfg.with_changes(loop={"gain": g}), phase_s * camp.scan_fraction) for g in setting.scan_gains]
            else:
                out.append((cfg, phase_s))
    return out


def _scan_gain(runner: _Runner, cfg: BenchConfig, gains: tuple[float, ...], phase_s: float
               ) -> tuple[float, list[dict]]:
    """The gain with the deepest closed-loop mean contrast at 5 lambda/D (loops that opened, or diverged unseen,
    never win)."""
    points, ok = [], []
    for g in gains:
        res = runner.run(cfg.with_changes(loop={"gain": g}), phase_s)
        points.append({"gain": g, "cl_5": res.contrast["5"]["cl"], "wfe_cl": res.wfe_cl,
                       "loop_broken": res.loop_broken, "diverged_unseen": res.diverged_unseen})
        if res.held:
            ok.append(points[-1])
    return min(ok or points, key=lambda p: p["cl_5"])["gain"], points


def run_campaign(name: str | Campaign, seconds: float = DEFAULT_SECONDS, progress: Progress | None = None,
                 out_dir: str | Path | None = None, settle_s: float = 0.3,
                 base: BenchConfig | None = None, seeds: Sequence[int] | None = None,
                 distributed: bool = False, stop: threading.Event | None = None, jobs: int = 1) -> list[Row]:
    """Run a campaign (or ``all``): one row per configuration, and its figures in ``out_dir``.

    Parameters
    ----------
    name : str or Campaign
        A name of ``campaign_names()``, or a campaign of one's own.
    seconds : float
        Bench seconds of each OL and CL phase (times the campaign's ``phase_fraction``).
    progress : callable(stage, k, n), optional
        Called with ``"configurations"`` after each run and with the stages of each run.
    out_dir : path, optional
        Where to write ``campaign_<name>.png`` (profiles OL dashed / CL solid, gains below) and,
        for gain scans, ``<name>_gain_scan.png`` and ``.json``.
    settle_s : float
        Bench seconds after closing that are not analysed.
    base : BenchConfig, optional
        The nominal configuration the overrides apply to (default ``BenchConfig()``).
    seeds : sequence of int, optional
        Run everything once per seed (turbulence and noise), the rows of each
        seed in turn; default: the base's seed. With several seeds the figures
        go to ``out_dir/seed_<n>/``; see :func:`tools.experiments.rows.seed_summary`.
    distributed : bool
        Run each configuration over the distributed lockstep bench
        (``tools.experiments.distributed``) instead of in one process: the same numbers, slower.
    stop : threading.Event, optional
        Setting it stops the run and raises ``RuntimeError("interrupted")``; with ``distributed``
        it stops the running bench's nodes (the CLI sets it on SIGINT and SIGTERM).
    jobs : int
        In-process runs made at once, each in a process of its own (see the module docstring);
        ``distributed`` runs one bench at a time.
    """
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0 (got {seconds})")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1 (got {jobs})")
    campaigns = expand(name)
    base = BenchConfig() if base is None else base
    seeds = [base.seed] if not seeds else list(seeds)
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds must be distinct and >= 0 (got {seeds})")
    runner = _Runner(settle_s, count_runs(campaigns) * len(seeds), progress, distributed, stop)
    if progress is not None:
        progress("configurations", 0, runner.total)
    if jobs > 1 and not distributed:
        runner.prefetch([p for seed in seeds for p in _planned(campaigns, seconds, base.with_changes(seed=seed))],
                        jobs)
    rows: list[Row] = []
    for seed in seeds:
        seed_out = out_dir
        if out_dir is not None and len(seeds) > 1:
            seed_out = Path(out_dir) / f"seed_{seed}"
        rows += _run_campaigns(campaigns, runner, seconds, seed_out, base.with_changes(seed=seed))
    return rows


def _run_campaigns(campaigns: list[Campaign], runner: _Runner, seconds: float, out_dir: str | Path | None,
                   base: BenchConfig) -> list[Row]:
    rows: list[Row] = []
    for camp in campaigns:
        phase_s = seconds * camp.phase_fraction
        shown, scans, chosen = [], {}, {}
        for setting in camp.settings:
            cfg = setting.config(base)
            label = setting.label
            if setting.scan_gains:
                gain, points = _scan_gain(runner, cfg, setting.scan_gains, phase_s * camp.scan_fraction)
                log.info("%s %s: gain scan %s -> %g", camp.name, label, points, gain)
                scans[label], chosen[label] = points, gain
                cfg = cfg.with_changes(loop={"gain": gain})
                label = f"{label}, gain {gain:g}"
            res = runner.run(cfg, phase_s)
            if res.loop_broken:
                log.warning("%s, %s (seed %d): %s", camp.name, label, base.seed,
                            "; ".join(f"{e} at {t:.2f} s" for t, e in res.events))
            elif res.diverged_unseen:
                log.warning("%s, %s (seed %d): the loop stayed closed, but its true residual ended at %.2e, above "
                            "the open loop's %.2e (a divergence the sensor does not see)", camp.name, label,
                            base.seed, res.truth["wfe_cl_end"], res.truth["wfe_ol"])
            rows.append(make_row(camp.name, cfg, res, phase_s))
            shown.append((label, res))
        if out_dir is not None:
            _write_figures(Path(out_dir), camp, shown, scans, chosen, phase_s)
    return rows


def _write_figures(out: Path, camp: Campaign, shown: list[tuple[str, ExperimentResult]], scans: dict,
                   chosen: dict, phase_s: float) -> None:
    # matplotlib is imported only when figures are written: importing it slows every CLI start-up
    from tools.experiments.figures import ProfilePair, image_half_width_lod, plot_campaign, plot_gain_scan

    pairs = []
    for label, res in shown:
        prof = res.profiles()
        pairs.append(ProfilePair(label, prof["ol"][0], prof["ol"][1], prof["cl"][1]))
    max_lod = image_half_width_lod(shown[0][1].radius_lod)
    out.mkdir(parents=True, exist_ok=True)
    plot_campaign(pairs, out / f"campaign_{camp.name}.png", f"{camp.title}; {phase_s:g} bench s per phase",
                  max_lod=max_lod)
    if scans:
        series = {k: ([p["gain"] for p in v], [p["cl_5"] for p in v]) for k, v in scans.items()}
        plot_gain_scan(series, chosen, out / f"{camp.name}_gain_scan.png",
                       ylabel="CL mean contrast at 5 λ/D (scan)")
        (out / f"{camp.name}_gain_scan.json").write_text(
            json.dumps({"criterion": "deepest closed-loop mean contrast at 5 lambda/D",
                        "phase_s": phase_s * camp.scan_fraction, "chosen": chosen, "points": scans}, indent=1))
