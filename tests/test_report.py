"""Report: ReportData from an experiment, every figure and summary.md written, figures as pure functions."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from tools.experiments import figures
from tools.cli.app import app
from tools.assembly.config import BenchConfig
from devices.science import annulus_contrast
from tools.assembly.build import make_pipeline
from tools.assembly.lockstep import LockstepLoop
from tools.experiments.experiment import contrast_floor, run_experiment
from tools.experiments.report import FIGURES, ReportData, modal_psd, summary_numbers, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path, min_bytes: int = 10_000) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > min_bytes, path


@pytest.fixture(scope="module")
def short_run():
    return run_experiment(BenchConfig(), seconds=0.15, settle_s=0.05, floor=True)


@pytest.fixture(scope="module")
def data(short_run):
    return ReportData.from_experiment(short_run)


def test_the_floor_starts_from_the_flat_dm_whatever_the_loop_left(default_config, static_bench, calibration):
    """A loop that ended on a large DM offset (beyond the sensor's capture range) does not carry it into the floor."""
    loop = LockstepLoop(static_bench, make_pipeline(default_config, calibration), 350.0)

    def floor_5(offset_rms: float) -> float:
        tilt = calibration.m2c[:, 0]
        loop.pipeline.close()
        loop.pipeline.offset[:] = offset_rms * tilt / np.sqrt(np.mean(tilt ** 2))
        image = contrast_floor(loop, 0)
        return annulus_contrast(image, static_bench.science.radius_lod, 5)[0]

    assert floor_5(0.1) == pytest.approx(floor_5(0.0), rel=0.05)


def test_a_loop_whose_true_residual_ends_above_the_open_loop_s_diverged_unseen(short_run):
    """The twin's truth flags a loop that stays closed on a false null; a loop that opened is not flagged."""
    assert short_run.diverged_unseen is False and short_run.held  # the nominal loop holds
    assert short_run.truth["wfe_cl_end"] < 0.5 * short_run.truth["wfe_ol"]
    worse = dataclasses.replace(short_run, truth=dict(short_run.truth, wfe_cl_end=1.1 * short_run.truth["wfe_ol"]))
    assert worse.diverged_unseen is True and not worse.held and worse.summary()["diverged_unseen"] is True
    opened = dataclasses.replace(worse, loop_broken=True)
    assert opened.diverged_unseen is False and not opened.held
    assert dataclasses.replace(short_run, truth=None).diverged_unseen is None


def test_report_data_matches_the_experiment(short_run, data):
    n = summary_numbers(data)
    assert data.settle_s == pytest.approx(0.05, abs=1 / 350)
    assert data.rate_hz == pytest.approx(350)
    assert n["n_ol"] == short_run.telemetry["ol"]["t_s"].size
    assert n["n_cl"] == short_run.telemetry["cl"]["t_s"].size
    assert n["wfe_ol"] == pytest.approx(short_run.wfe_ol, rel=1e-6)
    assert n["wfe_cl"] == pytest.approx(short_run.wfe_cl, rel=1e-6)
    s_ol, s_cl = data.modal_sigma()
    np.testing.assert_allclose(s_ol, short_run.sigma_ol, rtol=1e-6)
    np.testing.assert_allclose(s_cl, short_run.sigma_cl, rtol=1e-6)
    for r, c in short_run.contrast.items():
        for q in ("ol", "ol_std", "cl", "cl_std", "gain"):
            assert n["contrast"][r][q] == pytest.approx(c[q])
        assert n["contrast"][r]["floor"] > 0
    assert n["per_mode_gain_min"] <= n["per_mode_gain_median"] <= n["per_mode_gain_max"]
    assert not n["loop_opened"]


def test_write_report_writes_every_figure_and_the_summary(data, tmp_path):
    paths = write_report(data, tmp_path / "report")
    assert sorted(p.name for p in paths) == sorted([*FIGURES, "summary.md"])
    for name in FIGURES:
        assert_png(tmp_path / "report" / name)
    text = (tmp_path / "report" / "summary.md").read_text()
    n = summary_numbers(data)
    for needle in ("residual WFE", f"{n['wfe_ol']:.2e}", f"{n['wfe_cl']:.2e}", f"{n['wfe_reduction']:.2f}",
                   "contrast at 5 λ/D", "contrast at 10 λ/D", "No-turbulence floor", "ZWFS, wind 10 m/s",
                   f"{n['contrast']['5']['gain']:.2f}", f"{n['per_mode_gain_median']:.1f}"):
        assert needle in text, needle


def test_windows_and_a_loop_that_opens():
    rate, n = 100.0, 60
    t = np.arange(n) / rate
    closed = (t >= 0.2) & (t < 0.5)
    rng = np.random.default_rng(0)
    residual = rng.normal(size=(n, 4)) * np.where(closed, 0.1, 1.0)[:, None]
    img = np.ones((9, 9))
    d = ReportData(t, residual, closed, img, img, np.hypot(*np.indices((9, 9)) - 4.0), settle_s=0.1)
    assert d.t_close_s == pytest.approx(0.2)
    assert d.ol_mask.sum() == 20
    assert d.cl_mask.sum() == 20  # closed frames from 0.3 s to the opening at 0.5 s
    assert d.loop_opened
    with pytest.raises(ValueError, match="same frames"):
        ReportData(t[:-1], residual, closed, img, img, img)


def test_modal_psd_integrates_to_the_variance():
    rng = np.random.default_rng(1)
    x = rng.normal(scale=[1.0, 2.0, 0.5], size=(4096, 3))
    f, psd = modal_psd(x, 350.0)
    assert np.trapezoid(psd, f) == pytest.approx(np.sum(x.var(axis=0)), rel=0.05)


def test_figures_are_pure_functions_of_arrays(tmp_path):
    rng = np.random.default_rng(2)
    t = np.arange(400) / 350
    r = np.hypot(*np.indices((65, 65)) - 32.0) / 3.22
    img = 1e-4 * np.exp(-r / 5) + 1e-7
    sep = np.arange(0.25, 10, 0.5)
    prof = 1e-4 * np.exp(-sep / 4)
    made = [
        figures.plot_residual_timeseries(t, rng.random(400), {1: rng.normal(size=400), 2: rng.normal(size=400)},
                                         0.5, tmp_path / "a.png"),
        figures.plot_modal_sigma(rng.random(50) + 1, rng.random(50) + 0.1, tmp_path / "b.png"),
        figures.plot_psd(np.linspace(0, 175, 129), rng.random(129) + 1, rng.random(129) + 0.1, tmp_path / "c.png"),
        figures.plot_images(img, img / 2, r, tmp_path / "d.png"),
        figures.plot_contrast_profiles(sep, prof, prof / 2, tmp_path / "e.png", floor=prof / 10),
        figures.plot_contrast_gain(sep, np.full(sep.size, 2.0), tmp_path / "f.png"),
        figures.plot_campaign([figures.ProfilePair(f"c{i}", sep, prof, prof / (i + 1)) for i in range(3)],
                              tmp_path / "g.png", "test"),
        figures.plot_gain_scan({"ZWFS": ([0.1, 0.5], [1e-5, 2e-5])}, {"ZWFS": 0.1}, tmp_path / "h.png"),
    ]
    for p in made:
        assert_png(p)
    assert figures.image_half_width_lod(r) == pytest.approx(65 / 2 / 3.22)


def test_cli_median_report(tmp_path):
    out = tmp_path / "rep"
    result = CliRunner().invoke(app, ["experiment", "median", "--seconds", "0.15", "--report", str(out),
                                      "--json", str(tmp_path / "m.json")])
    assert result.exit_code == 0, result.output
    for name in FIGURES:
        assert_png(out / name)
    assert "No-turbulence floor" in (out / "summary.md").read_text()
    assert (tmp_path / "m.json").is_file()
