"""Campaigns: the paper's grids as data, every campaign end to end in a shortened form, rows, JSON and CSV."""
from __future__ import annotations

import csv
import dataclasses
import json

import pytest
from typer.testing import CliRunner

from tools.experiments.campaigns import ALL, CAMPAIGNS, Campaign, campaign_names, count_runs, expand, run_campaign
from tools.cli.app import app
from tools.assembly.config import BenchConfig
from tools.experiments.rows import (CONTRAST_KEYS, ROW_KEYS, TRUE_KEYS, csv_columns, describe_row, flatten_row, seed_summary, write_csv,
                        write_json)

# The lengths of tests/test_experiment.py, so that every test shares the nominal turbulence cube (its
# generation, not the loop, is what costs: ~8 s per cube).
TINY = 0.15  # bench seconds per phase
SETTLE = 0.05
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def shortened(camp: Campaign) -> Campaign:
    """Two settings of a campaign (the nominal one if it has it, and the last), a two-point gain scan, and
    full-length scans and phases: the same code path with fewer runs and fewer turbulence cubes."""
    nominal = BenchConfig()
    first = next((s for s in camp.settings if s.config(nominal) == nominal), camp.settings[0])
    keep = (first, camp.settings[-1]) if len(camp.settings) > 2 else camp.settings
    keep = tuple(dataclasses.replace(s, scan_gains=s.scan_gains[::3]) if s.scan_gains else s for s in keep)
    return dataclasses.replace(camp, settings=keep, phase_fraction=1.0, scan_fraction=1.0)


def values(name: str, pick) -> list:
    base = BenchConfig()
    return [pick(s.config(base)) for s in CAMPAIGNS[name].settings]


def test_the_paper_grids():
    assert values("wind", lambda c: c.turbulence.wind_ms) == [5, 10, 24, 34]
    assert values("seeing", lambda c: (c.turbulence.seeing_arcsec, c.turbulence.wind_ms, c.loop.n_modes)) == [
        (0.5, 10, 350), (0.7, 10, 350), (1.0, 10, 350), (1.0, 10, 300), (1.0, 34, 350), (1.0, 34, 250)]
    assert values("reconstructor", lambda c: c.loop.reconstructor.value) == [
        "linear", "arcsin", "second-order"] * 4
    assert values("flux", lambda c: (c.source.dmag, c.loop.gain)) == [
        (0, 0.8), (0.7, 0.8), (1.5, 0.8), (2.9, 0.8), (4.5, 0.8), (5.0, 0.8), (5.0, 0.15)]
    assert values("modes", lambda c: c.loop.n_modes) == [150, 200, 250, 300, 350, 380]
    assert values("gain", lambda c: c.loop.gain) == [0.25, 0.5, 0.8, 1.0]
    assert values("fieldstop", lambda c: c.wfs.field_stop_lod) == [35, 49]
    assert values("reference", lambda c: c.calibration.reference.value) == ["zwfs-flat", "dm-flat"]
    assert values("pwfs", lambda c: (c.wfs.sensor.value, c.source.dmag)) == [("zwfs", 5.0), ("pwfs", 5.0)]
    assert all(s.scan_gains for s in CAMPAIGNS["pwfs"].settings)
    assert values("speed", lambda c: (c.turbulence.wind_ms, c.loop.rate_hz, c.slm.rate_hz)) == [
        (34, 350, 350), (34, 5000, 350)]
    assert CAMPAIGNS["speed"].phase_fraction < 1
    assert campaign_names()[-1] == ALL and set(campaign_names()[:-1]) == set(CAMPAIGNS)
    assert expand(ALL) == list(CAMPAIGNS.values())
    assert count_runs(expand(ALL)) == sum(count_runs([c]) for c in CAMPAIGNS.values())
    with pytest.raises(ValueError, match="unknown campaign"):
        expand("weather")


def check_rows(rows, camp: Campaign) -> None:
    assert len(rows) == len(camp.settings)
    for row in rows:
        assert tuple(row) == ROW_KEYS
        assert row["campaign"] == camp.name
        assert set(row["contrast"]) == {"3", "5", "10"}
        for c in row["contrast"].values():
            assert tuple(c) == CONTRAST_KEYS and c["ol_std"] >= 0 and c["cl_std"] >= 0
        assert row["phase_s"] == pytest.approx(TINY * camp.phase_fraction)
        assert set(row["true"]) == set(TRUE_KEYS) and row["true"]["wfe_ol"] > 0
        json.dumps(row, allow_nan=False)


@pytest.mark.parametrize("name", list(CAMPAIGNS))
def test_every_campaign_runs_end_to_end(name, tmp_path):
    camp = shortened(CAMPAIGNS[name])
    seen = []
    rows = run_campaign(camp, seconds=TINY, settle_s=SETTLE, out_dir=tmp_path,
                        progress=lambda stage, k, n: seen.append((k, n)) if stage == "configurations" else None)
    check_rows(rows, camp)
    assert seen[-1] == (count_runs([camp]), count_runs([camp]))
    fig = tmp_path / f"campaign_{name}.png"
    assert fig.read_bytes()[:8] == PNG_MAGIC and fig.stat().st_size > 10_000
    for row, setting in zip(rows, camp.settings):
        cfg = setting.config(BenchConfig())
        assert (row["sensor"], row["dmag"], row["rate_hz"]) == (cfg.wfs.sensor.value, cfg.source.dmag,
                                                                cfg.loop.rate_hz)
        if not setting.scan_gains:
            assert row["gain"] == cfg.loop.gain
    if name == "pwfs":
        scan = json.loads((tmp_path / "pwfs_gain_scan.json").read_text())
        assert set(scan["chosen"]) == {"ZWFS", "PWFS"}
        assert [r["gain"] for r in rows] == [scan["chosen"]["ZWFS"], scan["chosen"]["PWFS"]]
        assert (tmp_path / "pwfs_gain_scan.png").stat().st_size > 10_000


def test_a_repeated_configuration_runs_once():
    nominal = CAMPAIGNS["gain"].settings[2]  # gain 0.8: the nominal bench
    camp = Campaign("twice", "the same configuration twice", (nominal, nominal))
    rows = run_campaign(camp, seconds=TINY, settle_s=SETTLE)
    assert rows[0] == rows[1] and describe_row(rows[0]) == "nominal"


def test_the_gain_scan_never_picks_a_loop_that_diverged_unseen():
    from tools.experiments import campaigns

    class Fake:  # the deepest contrast on the loop that sat on a false null
        def run(self, cfg, phase_s):
            g = cfg.loop.gain
            return dataclasses.make_dataclass("R", ["contrast", "wfe_cl", "loop_broken", "diverged_unseen", "held"])(
                {"5": {"cl": {0.3: 3e-5, 0.5: 1e-5, 0.8: 2e-5}[g]}}, 1e-3, g == 0.3, g == 0.5, g == 0.8)

    gain, points = campaigns._scan_gain(Fake(), BenchConfig(), (0.3, 0.5, 0.8), 1.0)
    assert gain == 0.8 and [p["diverged_unseen"] for p in points] == [False, True, False]


def test_json_and_csv_agree(tmp_path):
    rows = run_campaign(shortened(CAMPAIGNS["fieldstop"]), seconds=TINY, settle_s=SETTLE)
    assert json.loads(write_json(rows, tmp_path / "r.json").read_text()) == rows
    with write_csv(rows, tmp_path / "r.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == csv_columns() and "contrast_5_cl_std" in table[0]
    for row, line in zip(rows, table):
        for key, value in flatten_row(row).items():
            got = line[key]
            if isinstance(value, bool):
                assert got == str(value)
            elif isinstance(value, (int, float)):
                assert float(got) == pytest.approx(value, rel=1e-12)
            else:
                assert got == ("" if value is None else str(value))


def test_cli_campaign_writes_json_csv_and_figures(tmp_path, monkeypatch):
    import tools.experiments.campaigns as campaigns

    monkeypatch.setitem(campaigns.CAMPAIGNS, "reference", shortened(CAMPAIGNS["reference"]))
    out = tmp_path / "figs"
    result = CliRunner().invoke(app, ["experiment", "reference", "--seconds", str(TINY), "--settle", str(SETTLE),
                                      "--json",
                                      str(tmp_path / "r.json"), "--csv", str(tmp_path / "r.csv"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "r.json").read_text())
    assert [r["reference"] for r in rows] == ["zwfs-flat", "dm-flat"]
    assert len((tmp_path / "r.csv").read_text().splitlines()) == 3
    assert (out / "campaign_reference.png").stat().st_size > 10_000
    assert "dm-flat" in result.output



def test_cli_campaign_applies_its_settings_on_the_config_file(tmp_path, monkeypatch):
    import tools.experiments.campaigns as campaigns

    monkeypatch.setitem(campaigns.CAMPAIGNS, "reference", shortened(CAMPAIGNS["reference"]))
    config = tmp_path / "bench.toml"
    law = "rtc.controllers:AveragingIntegrator"
    config.write_text(f'seed = 2\n[loop]\ngain = 0.5\ncontroller = "{law}"\n')
    result = CliRunner().invoke(app, ["experiment", "reference", "--seconds", str(TINY), "--settle", str(SETTLE),
                                      "--config", str(config), "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "r.json").read_text())
    assert [(r["seed"], r["gain"], r["reference"], r["controller"]) for r in rows] == [
        (2, 0.5, "zwfs-flat", law), (2, 0.5, "dm-flat", law)]
    config.write_text("[loop]\ngian = 0.5\n")
    result = CliRunner().invoke(app, ["experiment", "reference", "--config", str(config)])
    assert result.exit_code != 0 and "loop.gian" in result.output

def test_cli_all_runs_every_campaign(tmp_path, monkeypatch):
    import tools.experiments.campaigns as campaigns

    for name, camp in CAMPAIGNS.items():  # the last setting of each: `all` goes through every campaign once
        short = shortened(camp)
        monkeypatch.setitem(campaigns.CAMPAIGNS, name, dataclasses.replace(short, settings=short.settings[-1:]))
    result = CliRunner().invoke(app, ["experiment", "all", "--seconds", str(TINY), "--settle", str(SETTLE),
                                      "--json", str(tmp_path / "all.json")])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "all.json").read_text())
    assert [r["campaign"] for r in rows] == list(CAMPAIGNS)


def test_several_seeds_give_one_row_each_and_a_summary_over_them(tmp_path):
    camp = Campaign("two", "nominal and 24 m/s", (CAMPAIGNS["wind"].settings[1], CAMPAIGNS["wind"].settings[2]))
    rows = run_campaign(camp, seconds=TINY, settle_s=SETTLE, seeds=[1, 2], out_dir=tmp_path)
    assert [(r["seed"], r["wind"]) for r in rows] == [(1, 10.0), (1, 24.0), (2, 10.0), (2, 24.0)]
    default = run_campaign(camp, seconds=TINY, settle_s=SETTLE)[0]  # seed 1 is the default run
    assert {k: v for k, v in rows[0].items() if k != "seconds"} == {k: v for k, v in default.items() if k != "seconds"}
    assert rows[0]["wfe_ol"] != rows[2]["wfe_ol"]  # another seed, other turbulence
    assert describe_row(rows[2]) == "seed=2" and describe_row(rows[3]) == "wind=24 seed=2"
    for seed in (1, 2):
        assert (tmp_path / f"seed_{seed}" / "campaign_two.png").read_bytes()[:8] == PNG_MAGIC
    summary = seed_summary(rows)
    assert [(e["setting"], e["seeds"]) for e in summary] == [("nominal", [1, 2]), ("wind=24", [1, 2])]
    g = summary[1]["gain"]["5"]
    values = [rows[1]["contrast"]["5"]["gain"], rows[3]["contrast"]["5"]["gain"]]
    assert g["values"] == values and g["mean"] == pytest.approx(sum(values) / 2)
    assert g["std"] == pytest.approx(abs(values[0] - values[1]) / 2)
    assert summary[0]["broken"] == sum(r["loop_broken"] for r in rows[::2])
    with pytest.raises(ValueError, match="distinct"):
        run_campaign(camp, seconds=TINY, seeds=[1, 1])


def test_the_seeds_option_parses_ranges_and_refuses_nonsense():
    from tools.cli.app import parse_seeds

    assert parse_seeds("1-3,7") == [1, 2, 3, 7] and parse_seeds(None) is None
    result = CliRunner().invoke(app, ["experiment", "wind", "--seeds", "one"])
    assert result.exit_code != 0 and "1,2,3 or 1-3" in result.output


def test_controllers_experiment_hands_law_parameters_to_the_predictive_run_only(monkeypatch) -> None:
    from tools.experiments import controllers
    from tools.experiments.controllers import run_controllers
    monkeypatch.setattr(controllers, "SCAN_GAINS", (0.5,))  # a one-point scan: the same code path
    monkeypatch.setattr(controllers, "SCAN_LEAKS", (0.99,))
    rows = run_controllers(BenchConfig(), ["10 m/s"], [1], seconds=TINY, settle_s=SETTLE, scan_fraction=1.0,
                           laws=["integrator", "predictive"], law_params={"predictive": {"dither": 0.1}})
    laws = rows[0]["laws"]
    assert laws["predictive"]["controller"] == "predictive" and laws["predictive"]["law"] == {"dither": 0.1}
    assert laws["integrator"]["law"] == {} and "optical_gain" in laws["predictive"]["law_state"]
    with pytest.raises(ValueError, match="dither"):
        run_controllers(BenchConfig(), ["10 m/s"], [1], laws=["predictive"], law_params={"predictive": {"dither": 2}})
    with pytest.raises(ValueError, match="only predictive, spc, policy"):
        run_controllers(BenchConfig(), ["10 m/s"], [1], law_params={"integrator": {"gain": 1}})


def test_controllers_cli_refuses_a_malformed_law_parameter() -> None:
    result = CliRunner().invoke(app, ["experiment", "controllers", "--law-param", "dither=0.1"])
    assert result.exit_code == 2 and "LAW.KEY=VALUE" in result.output
