"""Result rows of the campaigns: one per configuration, written as JSON and CSV.

A row has the configuration keys ``campaign, wind, seeing, dmag, modes,
gain, leak, fieldstop, reference, sensor, rate_hz``, ``controller`` (the
control law, ``loop.controller``), ``reconstructor`` (``loop.reconstructor``), ``seed`` (of the
turbulence and the noise), ``phase_s`` (bench
seconds of each of the OL and CL phases of that run), and the result fields
of ``ghost experiment median`` (``ExperimentResult.summary()``), with the
contrast at each separation as mean and std over the 1 lambda/D annulus:
``contrast = {"3": {"ol", "ol_std", "cl", "cl_std", "gain"}, "5": {...}, "10": {...}}``,
and ``true``, the twin's true residual (``ExperimentResult.truth``; None where
the run did not record it, as over the distributed bench).
CSV flattens them to ``contrast_3_ol``, ``contrast_3_ol_std``, ... and
``true_wfe_ol``, ... (empty where there is none).
"""
from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TypedDict

import numpy as np

from tools.assembly.config import BenchConfig
from tools.experiments.experiment import SEPARATIONS_LOD, ExperimentResult

CONFIG_KEYS = ("campaign", "wind", "seeing", "dmag", "modes", "gain", "leak", "fieldstop", "reference", "sensor",
               "rate_hz", "controller", "reconstructor", "seed", "phase_s")
RESULT_KEYS = ("wfe_ol", "wfe_cl", "wfe_reduction", "per_mode_gain_min", "per_mode_gain_max", "contrast",
               "loop_broken", "diverged_unseen", "true", "seconds")
TRUE_KEYS = tuple(f"{k}_{p}" for k in ("wfe", "sensed_over_true", "opd_lyot_nm", "opd_edge_nm")
                  for p in ("ol", "cl", "cl_end")) + ("wfe_reduction",)  # true_residual_summary's
CONTRAST_KEYS = ("ol", "ol_std", "cl", "cl_std", "gain")
ROW_KEYS = CONFIG_KEYS + RESULT_KEYS


class Contrast(TypedDict):
    ol: float
    ol_std: float
    cl: float
    cl_std: float
    gain: float


class Row(TypedDict):
    """One configuration of a campaign and its result (see the module docstring)."""

    campaign: str
    wind: float  # first-stage wind speed [m/s]
    seeing: float  # seeing at 500 nm [arcsec]
    dmag: float  # source flux relative to the reference [mag]
    modes: int  # controlled KL modes
    gain: float  # integrator gain
    leak: float  # integrator leak
    fieldstop: float | None  # field stop diameter [lambda/D]
    reference: str  # zwfs-flat | dm-flat
    sensor: str  # zwfs | pwfs
    rate_hz: float  # loop rate [Hz]
    controller: str  # the control law, "module:Class"
    reconstructor: str  # linear | arcsin | second-order
    seed: int  # of the turbulence and the noise
    phase_s: float  # bench seconds of open loop and of closed loop
    wfe_ol: float  # mean residual WFE [V]
    wfe_cl: float
    wfe_reduction: float
    per_mode_gain_min: float
    per_mode_gain_max: float
    contrast: dict[str, Contrast]  # keyed by separation in lambda/D ("3", "5", "10")
    loop_broken: bool  # the loop opened itself (a safety trip)
    diverged_unseen: bool | None  # did not open, but the true residual ended above the open loop's; None: no truth
    true: dict[str, float | None] | None  # the true residual (TRUE_KEYS), None if not recorded
    seconds: float  # wall time of the run [s]


def config_fields(cfg: BenchConfig) -> dict:
    """The configuration keys of a row (all but ``campaign`` and ``phase_s``)."""
    return {"wind": cfg.turbulence.wind_ms, "seeing": cfg.turbulence.seeing_arcsec, "dmag": cfg.source.dmag,
            "modes": cfg.loop.n_modes, "gain": cfg.loop.gain, "leak": cfg.loop.leak,
            "fieldstop": cfg.wfs.field_stop_lod, "reference": cfg.calibration.reference.value,
            "sensor": cfg.wfs.sensor.value, "rate_hz": cfg.loop.rate_hz, "controller": cfg.loop.controller,
            "reconstructor": cfg.loop.reconstructor.value,
            "seed": cfg.seed}


def make_row(campaign: str, cfg: BenchConfig, result: ExperimentResult, phase_s: float) -> Row:
    """The row of one run."""
    s = result.summary()
    contrast = {k: Contrast(**{q: float(v[q]) for q in CONTRAST_KEYS}) for k, v in result.contrast.items()}
    return Row(campaign=campaign, **config_fields(cfg), phase_s=phase_s, wfe_ol=s["wfe_ol"], wfe_cl=s["wfe_cl"],
               wfe_reduction=s["wfe_reduction"], per_mode_gain_min=s["per_mode_gain_min"], per_mode_gain_max=s["per_mode_gain_max"],
               contrast=contrast, loop_broken=s["loop_broken"], diverged_unseen=s["diverged_unseen"], true=s["true"], seconds=s["seconds"])


def csv_columns() -> list[str]:
    cols = [k for k in ROW_KEYS if k not in ("contrast", "true")]
    at = cols.index("loop_broken")
    flat = [f"contrast_{r}_{q}" for r in SEPARATIONS_LOD for q in CONTRAST_KEYS]
    true = [f"true_{k}" for k in TRUE_KEYS]
    return cols[:at] + flat + cols[at:at + 2] + true + cols[at + 2:]


def flatten_row(row: Row) -> dict:
    """The CSV form of a row: ``contrast`` expanded to ``contrast_<sep>_<quantity>`` columns, ``true`` to
    ``true_<key>`` (None without it)."""
    flat = {k: v for k, v in row.items() if k not in ("contrast", "true")}
    for r, values in row["contrast"].items():
        for q in CONTRAST_KEYS:
            flat[f"contrast_{r}_{q}"] = values[q]
    true = row.get("true") or {}
    for k in TRUE_KEYS:
        flat[f"true_{k}"] = true.get(k)
    return {c: flat[c] for c in csv_columns()}


def write_json(rows: Sequence[Row], path: str | Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(list(rows), indent=1) + "\n")
    return path


def write_csv(rows: Sequence[Row], path: str | Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=csv_columns())
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in flatten_row(row).items()})
    return path


def describe_row(row: Row) -> str:
    """The configuration keys that differ from the paper's nominal bench, e.g. ``wind=24 modes=250``."""
    nominal = config_fields(BenchConfig())
    diff = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in row.items() if k in nominal and v != nominal[k]]
    return " ".join(diff) or "nominal"


def seed_summary(rows: Sequence[Row]) -> list[dict]:
    """Rows of several seeds grouped by configuration: mean and std over the seeds of each figure.

    Rows are grouped by campaign and by their place among that campaign's
    rows of their seed (``run_campaign`` writes every seed's rows in the same
    order), so a configuration whose gain a scan chose per seed stays one
    group. One entry per group, in order: ``campaign``, ``setting`` (the
    ``describe_row`` words all its rows share, the seed left out), ``seeds``,
    ``broken`` (how many loops opened), ``diverged_unseen`` (how many did not open but ended with a true
    residual above the open loop's), ``wfe_reduction`` and the contrast
    gain at each separation as ``{"mean", "std", "values"}``.
    """
    groups: dict[tuple[str, int], list[Row]] = {}
    place: dict[tuple[str, int], int] = {}
    for row in rows:
        k = place.get((row["campaign"], row["seed"]), 0)
        place[(row["campaign"], row["seed"])] = k + 1
        groups.setdefault((row["campaign"], k), []).append(row)

    def stats(values: list[float]) -> dict:
        return {"mean": float(np.mean(values)), "std": float(np.std(values)), "values": values}

    out = []
    for (campaign, _), group in groups.items():
        words = [describe_row(r).split() for r in group]
        shared = [w for w in words[0] if not w.startswith("seed=") and all(w in ws for ws in words[1:])]
        entry = {"campaign": campaign, "setting": " ".join(shared) or "nominal", "seeds": [r["seed"] for r in group],
                 "broken": sum(bool(r["loop_broken"]) for r in group),
                 "diverged_unseen": sum(bool(r.get("diverged_unseen")) for r in group),
                 "wfe_reduction": stats([r["wfe_reduction"] for r in group]),
                 "gain": {sep: stats([r["contrast"][sep]["gain"] for r in group]) for sep in group[0]["contrast"]}}
        out.append(entry)
    return out
