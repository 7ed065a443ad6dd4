"""``ghost experiment controllers``: every control law on the same turbulence, in the hardest settings.

Per setting (the wind campaign's 10, 24 and 34 m/s, and Δmag 4.5) and seed,
in the in-process lockstep loop (each run the paper's OL -> CL protocol,
``tools.experiments.experiment.run_experiment``):

1. **the integrator at its best gain and leak**: a scan over ``SCAN_GAINS``
   x ``SCAN_LEAKS`` with phases of ``scan_fraction`` of the full length; the
   best is the deepest closed-loop contrast at 5 lambda/D among the runs whose
   loop held (the paper's criterion, as the ``pwfs`` campaign's): it neither
   opened itself nor diverged unseen, its true residual ending above the open
   loop's (``ExperimentResult.diverged_unseen``).
   Then the full run at that gain and leak, with the contrast floor (the
   closed loop on a flat SLM: what no law can go below);
2. **optimised modal gains** (``rtc/laws/modal_gains.py``) from that full
   run's closed-loop telemetry, run at the same leak;
3. **the predictive law** (``rtc/laws/predictive.py``, its default
   parameters; the best integrator's gain and leak while it warms up), and
   the data-driven one (``rtc/laws/spc.py``, the same parameters);
4. **the learning hook's example policy** (``rtc/laws/policy.py``: by
   default the integrator again, through the observation and action of the
   hook; its numbers should be the integrator's).

Every full run has the same turbulence and noise draws (one seed). Each law's
row gives the closed-loop contrast at 3, 5 and 10 lambda/D, also with the
floor subtracted (the part of the halo the turbulence leaves), the residual
WFE and the per-mode rejection (sigma OL / sigma CL); the modal gains' row
the gains themselves. Runs go ``jobs`` (setting, seed) units at a time, a
process each.
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from pydantic import ValidationError

from devices.science import annulus_contrast
from rtc.config import LoopConfig, describe_validation_error
from rtc.laws.modal_gains import optimise

from tools.assembly.config import BenchConfig
from tools.experiments.experiment import SEPARATIONS_LOD, ExperimentResult, run_experiment
from tools.experiments.workers import run_in_workers

Progress = Callable[[str, int, int], None]
SETTINGS: tuple[tuple[str, dict], ...] = (
    ("10 m/s", {"turbulence": {"wind_ms": 10.0}}),
    ("24 m/s", {"turbulence": {"wind_ms": 24.0}}),
    ("34 m/s", {"turbulence": {"wind_ms": 34.0}}),
    ("Δmag 4.5", {"source": {"dmag": 4.5}}),
)
SCAN_GAINS = (0.3, 0.5, 0.8, 1.0)
SCAN_LEAKS = (0.99, 0.999)
LAWS = ("integrator", "modal-gains", "predictive", "spc", "policy")
TUNABLE = ("predictive", "spc", "policy")  # the laws whose loop.law --law-param sets
DEFAULT_SECONDS = 3.0
SCAN_FRACTION = 0.4


def setting_names() -> list[str]:
    return [name for name, _ in SETTINGS]


def _law_row(res: ExperimentResult, floor: dict[str, float]) -> dict[str, Any]:
    rejection = res.per_mode_gain
    contrast = {k: {"ol": v["ol"], "cl": v["cl"], "gain": v["gain"], "cl_minus_floor": v["cl"] - floor[k]}
                for k, v in res.contrast.items()}
    return {"contrast": contrast, "wfe_ol": res.wfe_ol, "wfe_cl": res.wfe_cl, "wfe_reduction": res.wfe_reduction,
            "loop_broken": res.loop_broken, "diverged_unseen": res.diverged_unseen,
            "events": [e for _, e in res.events][:5],
            "rejection": {"min": float(np.min(rejection)), "median": float(np.median(rejection)),
                          "max": float(np.max(rejection))},
            "controller": res.config.loop.controller, "law": dict(res.config.loop.law),
            "gain": res.config.loop.gain, "leak": res.config.loop.leak, "seconds": res.seconds,
            "law_state": res.law_state}


def run_unit(base: BenchConfig, setting: str, seed: int, seconds: float, settle_s: float,
             scan_fraction: float, laws: Sequence[str] = LAWS, progress: Progress | None = None,
             law_params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Every law of ``laws`` on one setting and seed (module docstring); the JSON row. ``law_params``: the
    ``loop.law`` of the predictive, spc and policy laws, by name (default: their defaults)."""
    changes = dict(SETTINGS)[setting]
    cfg = base.with_changes(**changes).with_changes(seed=seed)
    steps = len(SCAN_GAINS) * len(SCAN_LEAKS) + len(laws)
    done = 0

    def tick(what: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(f"{setting}, seed {seed}: {what}", done, steps)

    scan, held = [], []
    for gain in SCAN_GAINS:
        for leak in SCAN_LEAKS:
            r = run_experiment(cfg.with_changes(loop={"gain": gain, "leak": leak}), seconds=seconds * scan_fraction,
                               settle_s=settle_s)
            scan.append({"gain": gain, "leak": leak, "cl_5": r.contrast["5"]["cl"], "loop_broken": r.loop_broken,
                         "diverged_unseen": r.diverged_unseen})
            if r.held:
                held.append(scan[-1])
            tick(f"scan gain {gain:g}, leak {leak:g}")
    best = min(held or scan, key=lambda s: s["cl_5"])
    best_cfg = cfg.with_changes(loop={"gain": best["gain"], "leak": best["leak"]})
    integ = run_experiment(best_cfg, seconds=seconds, settle_s=settle_s, floor=True)
    tick("integrator")
    radius = integ.radius_lod
    floor = {str(r): annulus_contrast(integ.image_floor, radius, r)[0] for r in SEPARATIONS_LOD}
    rows: dict[str, Any] = {"integrator": _law_row(integ, floor)}
    if "modal-gains" in laws:
        mg = optimise(integ.telemetry["cl"]["residual"], best["leak"], best["gain"])
        factors = mg.factors(best["gain"])
        n_max = integ.telemetry["cl"]["residual"].shape[1]
        res = run_experiment(best_cfg.with_changes(loop={"modal_gains": [float(f) for f in factors[:n_max]]}),
                             seconds=seconds, settle_s=settle_s)
        row = _law_row(res, floor)
        g = mg.gains
        row["modal_gains"] = {"min": float(g.min()), "median": float(np.median(g)), "max": float(g.max()),
                              "first_10": [round(float(x), 3) for x in g[:10]],
                              "predicted_residual_ratio": float(mg.residual_opt.sum() / mg.residual_now.sum())}
        rows["modal-gains"] = row
        tick("modal gains")
    for law in TUNABLE:
        if law in laws:
            loop = {"controller": law, "law": dict((law_params or {}).get(law, {}))}
            rows[law] = _law_row(run_experiment(best_cfg.with_changes(loop=loop), seconds=seconds,
                                                settle_s=settle_s), floor)
            tick(law)
    return {"setting": setting, "seed": seed, "seconds": seconds, "scan": scan,
            "best": {"gain": best["gain"], "leak": best["leak"], "held": bool(held)}, "floor": floor, "laws": rows}


def run_controllers(base: BenchConfig, settings: Sequence[str], seeds: Sequence[int], seconds: float = DEFAULT_SECONDS,
                    settle_s: float = 0.3, scan_fraction: float = SCAN_FRACTION, laws: Sequence[str] = LAWS,
                    jobs: int = 1, progress: Progress | None = None,
                    stop: threading.Event | None = None,
                    law_params: Mapping[str, Mapping[str, Any]] | None = None) -> list[dict[str, Any]]:
    """:func:`run_unit` for every setting and seed, ``jobs`` at a time; the rows in setting, seed order."""
    unknown = [s for s in settings if s not in dict(SETTINGS)]
    if unknown:
        raise ValueError(f"unknown setting {unknown[0]!r}; choose among {', '.join(setting_names())}")
    bad = [law for law in laws if law not in LAWS]
    if bad:
        raise ValueError(f"unknown law {bad[0]!r}; choose among {', '.join(LAWS)}")
    odd = [name for name in (law_params or {}) if name not in TUNABLE]
    if odd:
        raise ValueError(f"no parameters for law {odd[0]!r}; only {', '.join(TUNABLE)} take them")
    law_params = {name: dict(p) for name, p in (law_params or {}).items()}
    for name, params in law_params.items():  # refused here, before any worker starts
        try:
            LoopConfig(controller=name, law=params)
        except ValidationError as exc:
            raise ValueError(f"{name} law: {describe_validation_error(exc)}") from None
    units = [(s, seed) for s in settings for seed in seeds]
    if jobs <= 1:
        out = []
        for k, (s, seed) in enumerate(units):
            if stop is not None and stop.is_set():
                raise RuntimeError("interrupted")
            out.append(run_unit(base, s, seed, seconds, settle_s, scan_fraction, laws, progress, law_params))
            if progress is not None:
                progress("settings x seeds", k + 1, len(units))
        return out
    results: dict[tuple[str, int], dict] = {}

    def done(unit: Any, row: dict) -> None:
        results[unit] = row
        if progress is not None:
            progress("settings x seeds", len(results), len(units))

    run_in_workers({(s, seed): (run_unit, (base, s, seed, seconds, settle_s, scan_fraction, laws, None, law_params))
                    for s, seed in units},
                   jobs, done, stop)
    return [results[u] for u in units]


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def _lost(row: dict[str, Any]) -> bool:
    """A law's row whose loop opened or diverged unseen (``ExperimentResult.held`` is the opposite)."""
    return bool(row["loop_broken"] or row.get("diverged_unseen"))


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per setting and law, over the seeds: contrast at 5 lambda/D (raw and above the floor), its ratio to the
    best integrator's, the WFE, and how many loops opened."""
    out = []
    for setting in dict.fromkeys(r["setting"] for r in rows):
        mine = [r for r in rows if r["setting"] == setting]
        for law in mine[0]["laws"]:
            per = [(r["laws"][law], r["laws"]["integrator"]) for r in mine if law in r["laws"]]
            entry = {"setting": setting, "law": law, "seeds": [r["seed"] for r in mine], "opened":
                     sum(bool(x["loop_broken"]) for x, _ in per),
                     "opened_where_integrator_held": sum(bool(x["loop_broken"] and not i["loop_broken"]) for x, i in per),
                     "diverged_unseen": sum(bool(x.get("diverged_unseen")) for x, _ in per),
                     "lost_where_integrator_held": sum(_lost(x) and not _lost(i) for x, i in per),
                     "fell_back": sum(bool((x.get("law_state") or {}).get("fell_back")) for x, _ in per),
                     "wfe_cl": _stats([x["wfe_cl"] for x, _ in per])}
            for sep in ("3", "5", "10"):
                entry[f"cl_{sep}"] = _stats([x["contrast"][sep]["cl"] for x, _ in per])
                entry[f"gain_vs_integrator_{sep}"] = _stats([i["contrast"][sep]["cl"] / x["contrast"][sep]["cl"]
                                                             for x, i in per])
                entry[f"gain_vs_integrator_{sep}_above_floor"] = _stats(
                    [i["contrast"][sep]["cl_minus_floor"] / x["contrast"][sep]["cl_minus_floor"]
                     if x["contrast"][sep]["cl_minus_floor"] > 0 else float("nan") for x, i in per])
            entry["floor_5"] = _stats([r["floor"]["5"] for r in mine])
            entry["best_integrator"] = [f"{r['best']['gain']:g}/{r['best']['leak']:g}" for r in mine]
            out.append(entry)
    return out
