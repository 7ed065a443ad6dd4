"""The ``ghost`` command line. Verbs are thin: arguments -> options model -> one library call."""
from __future__ import annotations

import json
import logging
import os
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from calibration.reference import ReferenceKind
from devices.config import Sensor
from rtc.reconstructors import ReconstructorKind

from tools.experiments.campaigns import ALL, CAMPAIGNS, DEFAULT_SECONDS as DEFAULT_CAMPAIGN_SECONDS
from tools.assembly.config import BenchConfig, ConfigError, describe_validation_error, load_config
from tools.cli.common import EXIT_CODES_HELP, EXIT_INTERRUPTED, JSON_OUT, fail, stop_on_signals, write_json
from tools.cli.progress import StageProgress, print_wide, progress_bar

app = typer.Typer(help="GHOST twin: a ZWFS second-stage AO bench with a COSMIC-like RTC.",
                  epilog=EXIT_CODES_HELP, no_args_is_help=True, add_completion=False)


def _version(value: bool) -> None:
    if value:
        from rtc.recording.storage import software

        sw = software()
        dirty = " (with uncommitted changes)" if sw["dirty"] == "true" else ""
        print(f"ghost {sw['version']} (ghost-bench), commit {sw['commit']}{dirty}")
        raise typer.Exit(0)


@app.callback()
def _ghost(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                        help="print the version and commit, and exit")) -> None:
    """GHOST twin: a ZWFS second-stage AO bench with a COSMIC-like RTC."""
experiment_app = typer.Typer(
    help="Run the paper's experiments in the in-process lockstep loop, or over the nodes (--distributed).",
    no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks; they print JSON.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")
app.add_typer(bench_app, name="bench")
console = Console(stderr=True)


class FieldStop(str, Enum):
    fs35 = "35"
    fs49 = "49"
    fs63 = "63"
    none = "none"


DEFAULT_JOBS = max(1, min(2, os.cpu_count() or 1))


def limit_threads(n: int) -> None:
    """BLAS threads per process (1 by default: on 2 cores, pools fighting cost 10-100x)."""
    from tools.assembly.blas import blas_threads

    blas_threads(n)


OPTION_NAMES = {"turbulence.wind_ms": "--wind", "turbulence.seeing_arcsec": "--seeing", "source.dmag": "--dmag",
                "loop.n_modes": "--modes", "loop.gain": "--gain", "loop.leak": "--leak", "loop.rate_hz": "--rate",
                "wfs.field_stop_lod": "--field-stop", "wfs.sensor": "--sensor",
                "calibration.reference": "--reference", "seed": "--seed", "loop.controller": "--controller",
                "loop.reconstructor": "--reconstructor"}


def bench_config(config: Optional[Path], wind: Optional[float], seeing: Optional[float], dmag: Optional[float],
                 modes: Optional[int], gain: Optional[float], leak: Optional[float],
                 field_stop: Optional[FieldStop], reference: Optional[ReferenceKind], sensor: Optional[Sensor],
                 rate: Optional[float], seed: Optional[int], controller: Optional[str] = None,
                 reconstructor: Optional[ReconstructorKind] = None) -> BenchConfig:
    """Options on top of a configuration file on top of the defaults; errors name the option."""
    try:
        cfg = load_config(config)
    except ConfigError as exc:
        fail(str(exc))
    changes: dict[str, dict] = {"turbulence": {}, "source": {}, "loop": {}, "wfs": {}, "calibration": {}}
    if wind is not None:
        changes["turbulence"]["wind_ms"] = wind
    if seeing is not None:
        changes["turbulence"]["seeing_arcsec"] = seeing
    if dmag is not None:
        changes["source"]["dmag"] = dmag
    if modes is not None:
        changes["loop"]["n_modes"] = modes
    if gain is not None:
        changes["loop"]["gain"] = gain
    if leak is not None:
        changes["loop"]["leak"] = leak
    if rate is not None:
        changes["loop"]["rate_hz"] = rate
    if controller is not None:
        changes["loop"]["controller"] = controller
    if reconstructor is not None:
        changes["loop"]["reconstructor"] = reconstructor
    if field_stop is not None:
        changes["wfs"]["field_stop_lod"] = None if field_stop is FieldStop.none else float(field_stop.value)
    if sensor is not None:
        changes["wfs"]["sensor"] = sensor
        if sensor is Sensor.pwfs and reference is None:
            changes["calibration"]["reference"] = ReferenceKind.dm_flat
    if reference is not None:
        changes["calibration"]["reference"] = reference
    try:
        cfg = cfg.with_changes(**{k: v for k, v in changes.items() if v})
        if seed is not None:
            cfg = cfg.model_copy(update={"seed": seed})
    except ValidationError as exc:
        fail(describe_validation_error(exc, OPTION_NAMES))
    if cfg.calibration.reference is ReferenceKind.zwfs_flat and cfg.wfs.sensor is Sensor.pwfs:
        fail("--reference zwfs-flat only applies to --sensor zwfs; the PWFS uses dm-flat")
    return cfg


def print_result_table(res) -> None:
    s = res.summary()
    t = Table(title="open loop -> closed loop")
    t.add_column("quantity")
    t.add_column("open loop", justify="right")
    t.add_column("closed loop", justify="right")
    t.add_column("gain", justify="right")
    t.add_row("residual WFE [V]", f"{res.wfe_ol:.2e} ± {res.wfe_ol_std:.1e}",
              f"{res.wfe_cl:.2e} ± {res.wfe_cl_std:.1e}", f"{s['wfe_reduction']:.2f}")
    t.add_row("per-mode gain (min..max)", "", "", f"{s['per_mode_gain_min']:.1f} .. {s['per_mode_gain_max']:.1f}")
    true = s.get("true") or {}
    if true.get("wfe_ol") is not None and true.get("wfe_cl") is not None:
        t.add_row("true residual [V]", f"{true['wfe_ol']:.2e}", f"{true['wfe_cl']:.2e}", f"{true['wfe_reduction']:.2f}")
    for r, c in res.contrast.items():
        t.add_row(f"contrast at {r} λ/D", f"{c['ol']:.2e}", f"{c['cl']:.2e}", f"{c['gain']:.2f}")
    end = f"   true residual at the end: {true['wfe_cl_end']:.2e}" if true.get("wfe_cl_end") is not None else ""
    if s.get("diverged_unseen"):
        end += " (DIVERGED UNSEEN: above the open loop's)"
    t.caption = (f"loop broken: {s['loop_broken']}{end}   wall time {s['seconds']:.1f} s   "
                 + ("events: " + "; ".join(e for _, e in res.events) if res.events else ""))
    Console().print(t)


@experiment_app.command("median")
def experiment_median(
    json_out: Optional[str] = JSON_OUT,
    report: Optional[Path] = typer.Option(None, "--report", help="write the figures and summary.md of the run "
                                          "(with the no-turbulence floor) into this directory"),
    seconds: float = typer.Option(10.0, help="bench seconds of open loop and of closed loop", min=0.05),
    seed: int = typer.Option(1, help="seed of turbulence and noise", min=0),
    config: Optional[Path] = typer.Option(None, help="TOML bench configuration"),
    wind: Optional[float] = typer.Option(None, help="first-stage wind speed [m/s] (default 10)"),
    seeing: Optional[float] = typer.Option(None, help="seeing at 500 nm [arcsec] (default 0.7)"),
    dmag: Optional[float] = typer.Option(None, help="source flux relative to the reference [mag] (default 0)"),
    modes: Optional[int] = typer.Option(None, help="controlled KL modes (default 350)"),
    gain: Optional[float] = typer.Option(None, help="integrator gain (default 0.8)"),
    leak: Optional[float] = typer.Option(None, help="integrator leak (default 0.99)"),
    field_stop: Optional[FieldStop] = typer.Option(None, help="field stop diameter [λ/D] (default 35)"),
    reference: Optional[ReferenceKind] = typer.Option(None, help="loop reference (default zwfs-flat)"),
    sensor: Optional[Sensor] = typer.Option(None, help="wavefront sensor (default zwfs)"),
    rate: Optional[float] = typer.Option(None, help="loop rate [Hz] (default 350)"),
    controller: Optional[str] = typer.Option(None, help="control law, 'module:Class' (default the leaky "
                                             "integrator, rtc.pipeline:Pipeline; see rtc/controllers.py)"),
    reconstructor: Optional[ReconstructorKind] = typer.Option(
        None, help="ZWFS reconstruction before the MVM (default linear, the paper's; see rtc/reconstructors.py)"),
    threads: int = typer.Option(1, help="BLAS threads", min=1),
    no_cache: bool = typer.Option(False, "--no-cache", help="regenerate cubes and calibrations"),
    distributed: bool = typer.Option(False, "--distributed", help="run it over the distributed bench (a process "
                                     "per node, lockstep clock, recorded): the same numbers, slower"),
    record: Optional[Path] = typer.Option(None, "--record", help="with --distributed: keep the recording here"),
    verbose: bool = typer.Option(False, "-v", help="log progress details"),
) -> None:
    """The paper's nominal case (10 m/s, 0.7", 350 modes, gain 0.8, leak 0.99, 35 λ/D, ZWFS flat): OL then CL."""
    from tools.experiments.experiment import run_experiment

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING)
    limit_threads(threads)
    if record is not None and not distributed:
        fail("--record needs --distributed (the in-process experiment has no bus to record)")
    if no_cache and distributed:
        fail("--no-cache applies to the in-process run; the distributed bench uses the cache as ghost up does")
    cfg = bench_config(config, wind, seeing, dmag, modes, gain, leak, field_stop, reference, sensor, rate, seed,
                       controller, reconstructor)
    with progress_bar(console) as bar:
        try:
            if distributed:
                from tools.experiments.distributed import run_experiment_on_bench

                res = run_experiment_on_bench(cfg, seconds=seconds, record=record, progress=StageProgress(bar),
                                              stop=stop_on_signals())
            else:
                res = run_experiment(cfg, seconds=seconds, floor=report is not None, progress=StageProgress(bar),
                                     use_cache=not no_cache)
        except ValueError as exc:
            fail(str(exc))
        except RuntimeError as exc:
            fail(str(exc), code=1)
    print_result_table(res)
    if json_out is not None:
        write_json(json_out, res.summary())
    if record is not None:
        console.print(f"recording: {record}")
    if report is not None:
        from tools.experiments.report import ReportData, write_report

        paths = write_report(ReportData.from_experiment(res), report)
        console.print(f"wrote {len(paths)} files into {report}")


def print_rows_table(rows: list, title: str) -> None:
    from tools.experiments.rows import describe_row

    t = Table(title=title, caption="contrast: mean over a 1 λ/D annulus (std in the JSON/CSV); gain = OL / CL; "
              "broken: the loop opened itself (yes), or stayed closed while its true residual ended above the "
              "open loop's (unseen)")
    for col in ("campaign", "setting", "WFE OL [V]", "WFE CL [V]", "red.", "gain 3", "C5 OL", "C5 CL", "gain 5",
                "C10 OL", "C10 CL", "gain 10", "broken"):
        t.add_column(col, justify="left" if col in ("campaign", "setting") else "right",
                     no_wrap=col != "setting", overflow="fold")
    for r in rows:
        c3, c5, c10 = r["contrast"]["3"], r["contrast"]["5"], r["contrast"]["10"]
        t.add_row(r["campaign"], describe_row(r), f"{r['wfe_ol']:.2e}", f"{r['wfe_cl']:.2e}",
                  f"{r['wfe_reduction']:.1f}", f"{c3['gain']:.2f}", f"{c5['ol']:.1e}", f"{c5['cl']:.1e}",
                  f"{c5['gain']:.2f}", f"{c10['ol']:.1e}", f"{c10['cl']:.1e}", f"{c10['gain']:.2f}",
                  "yes" if r["loop_broken"] else ("unseen" if r.get("diverged_unseen") else ""))
    print_wide(t, 160)


def parse_seeds(text: str | None) -> list[int] | None:
    """``"1,2,3"`` or ``"1-3"`` (or a mix) -> [1, 2, 3]; None -> None."""
    if text is None:
        return None
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give seeds as 1,2,3 or 1-3", param_hint="--seeds") from None
    if not seeds:
        raise typer.BadParameter("no seed given", param_hint="--seeds")
    return seeds


UNSEEN = "stayed closed while their true residual ended above the open loop's"


def _unseen(entry: dict) -> str:
    """" +N unseen" for a summary entry with N loops that diverged unseen, else ""."""
    return f" +{entry['diverged_unseen']} unseen" if entry.get("diverged_unseen") else ""


def print_seed_summary(summary: list[dict]) -> None:
    t = Table(title="over the seeds: mean ± std (gain = OL / CL contrast)",
              caption="opened: loops that opened themselves; +N unseen: loops that " + UNSEEN)
    for col in ("campaign", "setting", "seeds", "opened", "reduction", "gain 3", "gain 5", "gain 10"):
        t.add_column(col, justify="left" if col in ("campaign", "setting") else "right")
    fmt = lambda s: f"{s['mean']:.2f} ± {s['std']:.2f}"  # noqa: E731
    for e in summary:
        t.add_row(e["campaign"], e["setting"], ",".join(map(str, e["seeds"])), str(e["broken"]) + _unseen(e),
                  fmt(e["wfe_reduction"]), fmt(e["gain"]["3"]), fmt(e["gain"]["5"]), fmt(e["gain"]["10"]))
    print_wide(t)


def run_campaign_command(name: str, json_out: Optional[str], csv_out: Optional[Path], out: Optional[Path],
                         seconds: float, settle: float, threads: int, verbose: bool,
                         seeds: list[int] | None = None, summary_out: Optional[Path] = None,
                         distributed: bool = False, config: Optional[Path] = None, jobs: int = 1) -> None:
    """Arguments -> one ``run_campaign`` call -> table and files."""
    from tools.experiments.campaigns import run_campaign
    from tools.experiments.rows import seed_summary, write_csv

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING)
    limit_threads(threads)
    try:
        base = load_config(config)
    except ConfigError as exc:
        fail(str(exc))
    with progress_bar(console) as bar:
        try:
            rows = run_campaign(name, seconds=seconds, progress=StageProgress(bar), out_dir=out, settle_s=settle,
                                base=base, seeds=seeds, distributed=distributed,
                                stop=stop_on_signals() if distributed or jobs > 1 else None, jobs=jobs)
        except ValueError as exc:
            fail(str(exc))
        except RuntimeError as exc:
            fail(str(exc), code=1)
    print_rows_table(rows, f"campaign {name}: {seconds:g} bench s per phase (times the campaign's fraction)")
    summary = seed_summary(rows)
    if seeds is not None and len(seeds) > 1:
        print_seed_summary(summary)
    if summary_out is not None:
        summary_out.write_text(json.dumps(summary, indent=1) + "\n")
        console.print(f"wrote {summary_out}")
    if json_out is not None:
        write_json(json_out, list(rows))
    if csv_out is not None:
        write_csv(rows, csv_out)
        console.print(f"wrote {csv_out}")
    if out is not None:
        console.print(f"wrote the figures into {out}")


def campaign_command(name: str, summary: str):
    """The typer command of one campaign (every campaign takes the same options)."""

    def command(
        json_out: Optional[str] = JSON_OUT,
        csv_out: Optional[Path] = typer.Option(None, "--csv", help="write the rows to this CSV file"),
        out: Optional[Path] = typer.Option(None, "--out", help="write the campaign figures into this directory"),
        seconds: float = typer.Option(DEFAULT_CAMPAIGN_SECONDS, help="bench seconds of open loop and of closed "
                                      "loop per configuration", min=0.01),
        settle: float = typer.Option(0.3, help="bench seconds after closing the loop that are not analysed", min=0),
        threads: int = typer.Option(1, help="BLAS threads", min=1),
        verbose: bool = typer.Option(False, "-v", help="log progress details (and the gain scans)"),
        seeds: Optional[str] = typer.Option(None, "--seeds", help="run once per seed of the turbulence and "
                                            "noise, e.g. 1-3 or 1,4 (default: the bench's seed, 1)"),
        summary_out: Optional[Path] = typer.Option(None, "--summary", help="write the mean ± std over the seeds "
                                                   "of each configuration to this JSON file"),
        distributed: bool = typer.Option(False, "--distributed", help="run every configuration over the "
                                         "distributed bench (lockstep clock): the same numbers, slower"),
        config: Optional[Path] = typer.Option(None, help="TOML bench configuration the campaign's settings "
                                              "apply to (default: the paper's nominal bench)"),
        jobs: int = typer.Option(DEFAULT_JOBS, "--jobs", "-j", min=1, help="in-process runs at once, a process "
                                 "each (the same rows; default: the machine's cores, at most 2)"),
    ) -> None:
        run_campaign_command(name, json_out, csv_out, out, seconds, settle, threads, verbose,
                             parse_seeds(seeds), summary_out, distributed, config, jobs)

    command.__doc__ = summary
    return command


for _campaign in CAMPAIGNS.values():
    experiment_app.command(_campaign.name)(campaign_command(
        _campaign.name, f"Campaign: {_campaign.title} ({len(_campaign.settings)} configurations)."))
experiment_app.command(ALL)(campaign_command(ALL, "Every campaign of the paper, one after the other."))


@experiment_app.command("controllers")
def experiment_controllers(
    json_out: Optional[str] = JSON_OUT,
    summary_out: Optional[Path] = typer.Option(None, "--summary", help="write the per-setting, per-law mean ± std "
                                               "over the seeds to this JSON file"),
    settings: Optional[str] = typer.Option(None, "--settings", help="comma-separated, among: 10 m/s, 24 m/s, "
                                           "34 m/s, Δmag 4.5 (default: all four)"),
    laws: Optional[str] = typer.Option(None, "--laws", help="comma-separated, among: integrator, modal-gains, "
                                       "predictive, spc, policy (default: all; the integrator always runs)"),
    seeds: Optional[str] = typer.Option("1", "--seeds", help="seeds of the turbulence and noise, e.g. 1-3"),
    seconds: float = typer.Option(3.0, help="bench seconds of open loop and of closed loop per run", min=0.1),
    scan_fraction: float = typer.Option(0.4, help="the integrator's gain x leak scan runs this fraction of "
                                        "--seconds", min=0.05, max=1.0),
    settle: float = typer.Option(0.3, help="bench seconds after closing the loop that are not analysed", min=0),
    config: Optional[Path] = typer.Option(None, help="TOML bench configuration the settings apply to"),
    jobs: int = typer.Option(DEFAULT_JOBS, "--jobs", "-j", min=1, help="(setting, seed) units at once, a process "
                             "each (the same numbers)"),
    law_param: Optional[list[str]] = typer.Option(None, "--law-param", help="LAW.KEY=VALUE, a parameter of the "
                                                  "predictive, spc or policy law (repeatable), e.g. predictive.dither=0.1"),
) -> None:
    """Every control law on the same turbulence: the integrator at its best gain and leak, optimised modal
    gains, the predictive law and its data-driven variant (spc), the learning hook's example policy; contrast,
    WFE, per-mode gains."""
    from tools.cli.control import parse_law
    from tools.experiments.controllers import LAWS, run_controllers, setting_names, summarise

    try:
        base = load_config(config)
    except ConfigError as exc:
        fail(str(exc))
    chosen = [s.strip() for s in settings.split(",")] if settings else setting_names()
    law_list = ["integrator", *[x.strip() for x in laws.split(",") if x.strip() != "integrator"]] if laws else list(LAWS)
    law_params: dict[str, dict] = {}
    for item in law_param or []:
        name, dot, rest = item.partition(".")
        if not (dot and "=" in rest and name.strip()):
            fail(f"--law-param {item!r}: expected LAW.KEY=VALUE, e.g. predictive.dither=0.1")
        law_params.setdefault(name.strip(), {}).update(parse_law([rest]))
    with progress_bar(console) as bar:
        try:
            rows = run_controllers(base, chosen, parse_seeds(seeds) or [1], seconds=seconds, settle_s=settle,
                                   scan_fraction=scan_fraction, laws=law_list, jobs=jobs,
                                   progress=StageProgress(bar), stop=stop_on_signals(), law_params=law_params)
        except ValueError as exc:
            fail(str(exc))
        except RuntimeError as exc:
            fail(str(exc), code=1)
    summary = summarise(rows)
    t = Table(title=f"control laws: {seconds:g} bench s per phase; contrast at 5 λ/D, mean over the seeds",
              caption="× integ.: the best integrator's CL contrast / the law's (> 1: deeper); above floor: with the "
              "flat-SLM floor subtracted from both; opened (fell back): loops that opened themselves (that a law's "
              "guard handed back to the integrator); +N unseen: loops that " + UNSEEN)
    for col in ("setting", "law", "best integ. g/leak", "opened", "WFE CL", "C3 CL", "C5 CL", "C10 CL",
                "× integ. 5", "× integ. 5 above floor", "floor 5"):
        t.add_column(col, justify="left" if col in ("setting", "law") else "right")
    for e in summary:
        t.add_row(e["setting"], e["law"], ",".join(e["best_integrator"]), f"{e['opened']}/{len(e['seeds'])}" + (f" ({e['fell_back']})" if e.get("fell_back") else "")
                  + _unseen(e),
                  f"{e['wfe_cl']['mean']:.2e}", f"{e['cl_3']['mean']:.2e}", f"{e['cl_5']['mean']:.2e}",
                  f"{e['cl_10']['mean']:.2e}",
                  f"{e['gain_vs_integrator_5']['mean']:.2f} ± {e['gain_vs_integrator_5']['std']:.2f}",
                  f"{e['gain_vs_integrator_5_above_floor']['mean']:.2f} ± "
                  f"{e['gain_vs_integrator_5_above_floor']['std']:.2f}", f"{e['floor_5']['mean']:.2e}")
    print_wide(t, 170)
    if summary_out is not None:
        summary_out.write_text(json.dumps(summary, indent=1) + "\n")
        console.print(f"wrote {summary_out}")
    if json_out is not None:
        write_json(json_out, rows)


@experiment_app.command("capture")
def experiment_capture(
    json_out: Optional[str] = JSON_OUT,
    config: Optional[Path] = typer.Option(None, help="TOML bench configuration"),
    wind: Optional[float] = typer.Option(None, help="first-stage wind speed [m/s] (default 10)"),
    seeing: Optional[float] = typer.Option(None, help="seeing at 500 nm [arcsec] (default 0.7)"),
    modes: Optional[int] = typer.Option(None, help="controlled KL modes (default 350)"),
    field_stop: Optional[FieldStop] = typer.Option(None, help="field stop diameter [λ/D] (default 35)"),
    seed: int = typer.Option(1, help="seed of the turbulence", min=0),
    frames: int = typer.Option(8, help="open-loop frames of the cube (100 SLM frames apart)", min=1),
) -> None:
    """Capture range of each ZWFS reconstructor: reconstruction error against the residual's size."""
    from tools.experiments.capture import capture_range

    limit_threads(1)
    cfg = bench_config(config, wind, seeing, None, modes, None, None, field_stop, None, None, None, seed)
    if cfg.wfs.sensor is not Sensor.zwfs:
        fail("the reconstructors apply to the ZWFS")
    with progress_bar(console) as bar:
        curves = capture_range(cfg, n_frames=frames, progress=StageProgress(bar))
    t = Table(title="reconstruction error (after the best scalar gain) against the input residual",
              caption="capture range: the residual at which that error doubles from its smallest-residual value")
    t.add_column("residual RMS [nm]", justify="right")
    for c in curves:
        t.add_column(c.reconstructor, justify="right")
    for i, rms in enumerate(curves[0].rms_nm):
        t.add_row(f"{rms:.0f}", *(f"{c.shape_error[i]:.3f}" for c in curves))
    t.add_row("capture range [nm]", *("beyond" if c.capture_nm is None else f"{c.capture_nm:.0f}" for c in curves))
    Console().print(t)
    if json_out is not None:
        write_json(json_out, [c.as_dict() for c in curves])


@bench_app.command("core")
def bench_core(
    json_out: Optional[str] = JSON_OUT,
    repeats: int = typer.Option(300, help="timed repetitions per item", min=10),
    threads: int = typer.Option(1, help="BLAS threads", min=1),
    residual_seconds: float = typer.Option(10.0, help="bench seconds of residuals to generate (no cache)"),
    memory: bool = typer.Option(True, help="also measure peak memory of a short median experiment"),
) -> None:
    """Median and p99 microseconds of the core kernels, residual generation time, peak memory."""
    from tools.benchmarks.core import run_core_bench

    limit_threads(threads)
    out = run_core_bench(repeats=repeats, residual_seconds=residual_seconds, memory=memory,
                         log=lambda msg: console.print(msg))
    text = json.dumps(out, indent=2)
    if json_out != "-":  # a benchmark prints its JSON; --json - prints it once
        print(text)
    if json_out is not None:
        write_json(json_out, text)


@bench_app.command("transport")
def bench_transport(
    json_out: Optional[str] = JSON_OUT,
    rate: float = typer.Option(5000.0, "--rate", min=10.0, max=20000.0, help="messages per second"),
    seconds: float = typer.Option(3.0, "--seconds", min=0.5, help="length of each probe"),
    port: int = typer.Option(7990, "--port", min=1024, max=65000, help="first loopback port of the probes"),
) -> None:
    """CPU microseconds per message on each side: Zenoh (callback, ring, nobody listening) and the local link."""
    from tools.benchmarks.transport import run_transport_bench

    console.print(f"one 2.6 kB message {rate:g} times a second, {seconds:g} s per transport")
    out = run_transport_bench(rate, seconds, port)
    for kind, r in out["kinds"].items():
        recv = r.get("receiver_cpu_us_per_msg")
        console.print(f"{kind:15s} sender {r['sender_cpu_us_per_msg']:6.1f} us"
                      + ("" if recv is None else f"   receiver {recv:6.1f} us ({r['received']} of {r['messages']})"))
    text = json.dumps(out, indent=2)
    if json_out != "-":  # a benchmark prints its JSON; --json - prints it once
        print(text)
    if json_out is not None:
        write_json(json_out, text)


@bench_app.command("jitter")
def bench_jitter(
    json_out: Optional[str] = JSON_OUT,
    seconds: float = typer.Option(10.0, "--seconds", min=0.1, help="length of the probe"),
    period_us: float = typer.Option(1000.0, "--period-us", min=50.0, help="time between wake-up deadlines"),
    priority: int = typer.Option(10, "--priority", min=0, max=99, help="SCHED_FIFO priority (0: normal)"),
    rate: float = typer.Option(350.0, "--rate", min=1.0, help="loop rate whose period counts as a lost frame"),
    cpu_latency_us: int = typer.Option(-1, "--cpu-latency-us", min=-1,
                                       help="hold this CPU wake-up latency limit, as the loop nodes do (0); "
                                            "-1: the system's"),
    cpu: Optional[int] = typer.Option(None, "--cpu", min=0, help="probe on this CPU only (the RTC's, say)"),
) -> None:
    """How late this machine wakes a real-time thread (cyclictest-like): the floor under the latency figures.

    Wake-ups later than one loop period are listed with their wall-clock time (``late_events``), to set
    beside the gaps of a recording made at the same time.
    """
    from tools.benchmarks.jitter import measure_wakeups

    console.print(f"probing wake-ups every {period_us:g} us for {seconds:g} s")
    try:
        out = measure_wakeups(seconds, period_us / 1e6, priority, rate, cpu_latency_us, cpu)
    except (RuntimeError, ValueError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from None
    console.print(f"{out['policy']}, CPU latency limit {out['cpu_latency']}: late p50 {out['p50_us']:.0f} us, "
                  f"p99 {out['p99_us']:.0f} us, p99.9 {out['p999_us']:.0f} us, max {out['max_us']:.0f} us; "
                  f"{out['late_over_loop_period']} wake-ups later than a {rate:g} Hz period (CPUs {out['cpus']})")
    text = json.dumps(out, indent=2)
    if json_out != "-":  # a benchmark prints its JSON; --json - prints it once
        print(text)
    if json_out is not None:
        write_json(json_out, text)


def _register_bench_commands() -> None:
    """The distributed bench (up, node, loop, calibrate, dm, router, info, bench latency) and the
    live tools (replay, monitor, status, report) live in their own modules."""
    from tools.cli.bench import register as register_bench
    from tools.cli.introspect import register as register_introspect
    from tools.cli.monitor import register as register_monitor

    register_bench(app)
    register_monitor(app)
    register_introspect(app)


_register_bench_commands()


def main() -> None:
    """The ``ghost`` entry point (typer turns Ctrl-C inside a verb into exit code 130; so does this, before)."""
    try:
        app(prog_name="ghost")
    except KeyboardInterrupt:
        raise SystemExit(EXIT_INTERRUPTED) from None


if __name__ == "__main__":  # pragma: no cover
    main()
