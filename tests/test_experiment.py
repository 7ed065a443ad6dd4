"""The in-process lockstep experiment: determinism, JSON keys, robustness, CLI argument errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tools.cli.app import app
from tools.assembly.config import BenchConfig
from tools.experiments.experiment import run_experiment

SHORT = 0.15  # bench seconds per phase: enough to exercise everything


@pytest.fixture(scope="module")
def short_run():
    return run_experiment(BenchConfig(), seconds=SHORT, settle_s=0.05)


def test_same_seed_is_bit_for_bit_identical(short_run):
    again = run_experiment(BenchConfig(), seconds=SHORT, settle_s=0.05)
    for phase in ("ol", "settle", "cl"):
        for name, arr in short_run.telemetry[phase].items():
            assert np.array_equal(arr, again.telemetry[phase][name]), (phase, name)
    assert np.array_equal(short_run.image_cl, again.image_cl)


def test_another_seed_changes_the_run(short_run):
    other = run_experiment(BenchConfig(seed=2), seconds=SHORT, settle_s=0.05)
    assert not np.array_equal(short_run.telemetry["ol"]["wfe"], other.telemetry["ol"]["wfe"])


def test_closed_loop_reduces_the_residual(short_run):
    assert short_run.wfe_cl < short_run.wfe_ol / 2
    assert not short_run.loop_broken


def test_summary_has_exactly_the_documented_keys(short_run):
    s = short_run.summary()
    assert set(s) == {"wfe_ol", "wfe_cl", "wfe_reduction", "per_mode_gain_min", "per_mode_gain_max", "contrast",
                      "loop_broken", "diverged_unseen", "true", "seconds"}
    assert set(s["contrast"]) == {"3", "5", "10"}
    for v in s["contrast"].values():
        assert set(v) == {"ol", "cl", "gain"}
    assert set(s["true"]) == {f"{k}_{p}" for k in ("wfe", "sensed_over_true", "opd_lyot_nm", "opd_edge_nm") for p in ("ol", "cl", "cl_end")} | {
        "wfe_reduction"}
    json.dumps(s)


def test_the_true_residual_is_recorded_every_25th_step_and_read_by_the_sensor_in_open_loop(short_run):
    """The twin's true modal residual beside the sensed one: in open loop the ZWFS reads it with its optical
    gain (below 1 and well above 0 in the median case, N'Diaye et al. 2013)."""
    ol = short_run.telemetry["ol"]
    assert np.array_equal(ol["true_index"], np.arange(0, len(ol["wfe"]), 25))
    assert ol["true_residual"].shape == (len(ol["true_index"]), 350)
    t = short_run.truth
    assert 0.5 < t["sensed_over_true_ol"] < 1.0, t
    assert 0.5 < t["wfe_ol"] / short_run.wfe_ol < 2 and np.isfinite(t["wfe_cl"]), t  # the same turbulence
    assert 10 < t["opd_lyot_nm_ol"] < 60 and 10 < t["opd_edge_nm_ol"] < 60, t  # first stage in band: ~20 nm
    off = run_experiment(BenchConfig(), seconds=SHORT, settle_s=0.05, truth_every=0)
    assert off.truth is None and off.telemetry["ol"]["true_residual"].size == 0
    assert np.array_equal(off.telemetry["cl"]["wfe"], short_run.telemetry["cl"]["wfe"])  # it only watches


def test_strong_wind_with_350_modes_never_raises():
    cfg = BenchConfig().with_changes(turbulence={"wind_ms": 34.0})
    res = run_experiment(cfg, seconds=SHORT, settle_s=0.05)
    assert res.loop_broken or res.wfe_cl < res.wfe_ol


def test_pwfs_loop_runs():
    cfg = BenchConfig().with_changes(wfs={"sensor": "pwfs"}, calibration={"reference": "dm-flat"})
    res = run_experiment(cfg, seconds=0.05, settle_s=0.02)
    assert np.isfinite(res.wfe_ol) and res.sigma_ol.shape == (350,)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--gain", "-0.5"], "--gain"),
        (["--leak", "2"], "--leak"),
        (["--modes", "1000"], "n_modes"),
        (["--sensor", "shack-hartmann"], "--sensor"),
        (["--seeing", "0"], "--seeing"),
        (["--sensor", "pwfs", "--reference", "zwfs-flat"], "--reference"),
        (["--record", "run.mcap"], "--record needs --distributed"),
        # 18 open-loop frames and 105 settling ones: no whole science read-outs (refused before any node starts)
        (["--distributed"], "(18 frames)"),
    ],
)
def test_bad_arguments_are_rejected_naming_the_argument(args, needle):
    result = CliRunner().invoke(app, ["experiment", "median", "--seconds", "0.05", *args])
    assert result.exit_code != 0
    assert needle in result.output


def test_cli_writes_the_json_and_prints_the_table(tmp_path):
    out = tmp_path / "median.json"
    result = CliRunner().invoke(app, ["experiment", "median", "--seconds", str(SHORT), "--json", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["wfe_reduction"] > 1 and "5" in data["contrast"]
    assert data["diverged_unseen"] is False and data["true"]["wfe_cl"] < data["true"]["wfe_ol"]
    # the table beside the file shows the true residual too
    assert "true residual [V]" in result.output and "true residual at the end" in result.output
    assert "DIVERGED UNSEEN" not in result.output
