"""The distributed bench: node processes on loopback, lockstep equivalence, real-time run and faults.

Each test starts its bench through ``tools.ops.up.BenchRun`` (the supervisor of
``ghost up``) on a free port and a unique key root, and stops every process
it started when it leaves the ``with`` block, whatever happens.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import typer
import zenoh

from rtc import controllers
from rtc.transport import bus, keys, sched
from rtc.latency import STAGES, stage_us, summarise_us
from tools.assembly.build import build_bench, calibrate, make_pipeline, residual_cube
from tools.assembly.config import BenchConfig
from tools.experiments.experiment import run_experiment
from tools.experiments.distributed import readout_ticks, run_experiment_on_bench
from tools.assembly.lockstep import LockstepLoop
from rtc.recording.storage import open_recording
from tools.replay.info import summarise_recording
from rtc.transport.runtime import cube_frames
from tools.assembly.toml_out import dumps
from tools.ops import modal_gains
from tools.ops.up import BenchRun, UpOptions, run_up
from waiting import wait_until

# a cheap first stage (4 s to set up instead of 30) whose residual (~70 nm) the ZWFS loop still closes on
SMALL_TURBULENCE = {"n_act": 16, "n_modes": 120, "seeing_arcsec": 0.3}
RATE_HZ = 350.0
BLOCK = zenoh.CongestionControl.BLOCK


def unique_root() -> str:
    return f"t{uuid.uuid4().hex[:10]}"


def bench_config(clock: str, gain: float = 0.8, **runtime: object) -> BenchConfig:
    rt = {"clock": clock, "cube_seconds": 0.5, "bus": {"port": bus.free_loopback_port()}, **runtime}
    return BenchConfig().with_changes(turbulence=SMALL_TURBULENCE, runtime=rt, loop={"gain": gain})



def realtime_permitted() -> bool:
    """Whether this process may make a thread SCHED_FIFO (tried in a throw-away thread)."""
    out: list[bool] = []
    t = threading.Thread(target=lambda: out.append(sched.set_realtime(10)))
    t.start()
    t.join()
    return out[0]


# On a full 2-core machine (the bench's real-time threads, the test process, the host's steal) a
# control answer has taken more than 5 s to come back, in the CI run of the issue 15 layout and at
# 8f5e18d alike (docs/performance.md). These tests are about what a request does, not how fast the
# answer comes: they wait as long as the monitor tests do.
CONTROL_TIMEOUT_S = 20.0


def control(run: BenchRun, verb: str, request: dict | None = None):
    """One control request to the bench's RTC, with the CI-safe wait for its answer."""
    return run.control(verb, request, timeout_s=CONTROL_TIMEOUT_S)


def ensure_closed(run: BenchRun) -> None:
    """Close the loop again if it opened itself (on a loaded CI machine the loop delay can exceed
    what the integrator tolerates and the divergence test opens it, as it should)."""
    if control(run, "status")["loop"] != "closed":
        control(run, "close")


def ghost(live: BenchRun, *args: str):
    """Run ``ghost ARGS --port P --root R`` against the live bench in this process (typer's runner)."""
    from typer.testing import CliRunner

    from tools.cli.bench import register

    app = typer.Typer()
    register(app)
    return CliRunner().invoke(app, [*args, "--port", str(live.cfg.runtime.bus.port), "--root", live.opts.root])


def in_process_run(cfg: BenchConfig, n_ol: int, n_cl: int) -> tuple[list, list, list]:
    """WFS frames, commands and residuals of the in-process LockstepLoop (OL then CL)."""
    cube = residual_cube(cfg.turbulence, cube_frames(cfg.runtime, cfg.slm.rate_hz), cfg.seed)
    bench = build_bench(cfg, cube)
    pipe = make_pipeline(cfg, calibrate(cfg, bench), bench.wfs.detector.bias_adu)
    loop = LockstepLoop(bench, pipe, cfg.loop.rate_hz)
    frames: list[np.ndarray] = []
    expose = bench.wfs_frame
    bench.wfs_frame = lambda t, c, noise=True, rng=None: frames.append(expose(t, c, noise, rng)) or frames[-1]
    tel = loop.run(n_ol)
    pipe.close(open_loop_level=float(np.median(tel.wfe)))
    commands: list[np.ndarray] = []
    residuals = list(tel.residual)
    for _ in range(n_cl):
        r = loop.step()
        commands.append(r.commands.copy())
        residuals.append(r.residual.copy())
    return frames, commands, residuals


@pytest.mark.parametrize("controller,law", [(controllers.DEFAULT_CONTROLLER, {}),
                                            ("rtc.controllers:AveragingIntegrator", {}),
                                            ("predictive", {"warmup": 25, "refit_modes": 60}),
                                            ("policy", {"remote": True, "weights": "two-tap.npz"})])
def test_lockstep_bench_matches_the_in_process_loop_frame_for_frame(tmp_path: Path, controller: str, law: dict) -> None:
    """Also with another control law (``loop.controller``, ``loop.law``): the RTC node runs the class the
    configuration names (the predictive law predicts from the 26th frame: 15 of open loop learned, then 10).
    The learning hook's example runs in the policy node over the bus, against the in-process policy."""
    n_ol, n_cl = 15, 30
    cfg = bench_config("lockstep", supervisor={"open_loop_s": n_ol / RATE_HZ})
    if "weights" in law:  # a two-tap filter per mode: not the integrator
        n = cfg.loop.n_modes
        law = {**law, "weights": str(tmp_path / law["weights"])}
        np.savez(law["weights"], a=np.tile(np.float32([0.9, 0.09]), (n, 1)),
                 b=np.tile(np.float32([0.6, 0.2]), (n, 1)) * cfg.loop.gain)
    cfg = cfg.with_changes(loop={"controller": controller, "law": law})
    here = cfg.with_changes(loop={"law": {**law, "remote": False}}) if law.get("remote") else cfg
    frames, commands, residuals = in_process_run(here, n_ol, n_cl)
    root, record = unique_root(), tmp_path / "lockstep.mcap"
    opts = UpOptions(cfg, duration_s=(n_ol + n_cl) / RATE_HZ, loop="closed", record=record, root=root,
                     run_dir=tmp_path / "run")
    said: list[str] = []
    summary = run_up(opts, threading.Event(), log=said.append)
    codes = summary["exit_codes"]
    # which node did not exit cleanly, what the run said, and that node's log
    assert all(code == 0 for code in codes.values()), ({k: v for k, v in codes.items() if v != 0}, said, {
        k: (tmp_path / "run" / "logs" / f"{k}.log").read_text()[-2000:] for k, v in codes.items() if v != 0
        and (tmp_path / "run" / "logs" / f"{k}.log").exists()})
    assert ("policy" in codes) == bool(law.get("remote"))  # the policy ran in its own process

    rec = open_recording(record)
    t = keys.Topics(root)
    got_frames = {m.frame: m for m in rec.messages([t.wfs_frame])}
    got_commands = {m.frame: m.array for m in rec.messages([t.dm_command])}
    got_residuals = {m.frame: m.array for m in rec.messages([t.rtc_residual])}
    assert sorted(got_frames) == list(range(n_ol + n_cl))
    for k, frame in enumerate(frames):
        assert got_frames[k].array.dtype == np.uint16
        np.testing.assert_array_equal(got_frames[k].array, frame)  # same photons, same noise draws
        np.testing.assert_array_equal(got_residuals[k], residuals[k])
    for j, command in enumerate(commands):  # the closed-loop commands, bit for bit
        np.testing.assert_array_equal(got_commands[n_ol + j], command)
    if controller != controllers.DEFAULT_CONTROLLER:  # and they are another law's
        default_commands = in_process_run(cfg.with_changes(loop={"controller": controllers.DEFAULT_CONTROLLER, "law": {}}),
                                          n_ol, n_cl)[1]
        assert not np.allclose(default_commands[-1], commands[-1], rtol=0, atol=1e-6)
    # the recording explains itself
    assert rec.attachments()["calibration.fits"] == (tmp_path / "run" / "calibration.fits").read_bytes()
    assert BenchConfig.model_validate_json(rec.metadata()["bench"]["config_json"]) == cfg
    report = summarise_recording(record)
    assert report["topics"][t.wfs_frame]["missing"] == 0
    assert report["residual"]["n_ol"] == n_ol
    # ghost loop optimise --recording finds the closed-loop frames and the settings they ran with
    tel = modal_gains.from_recording(record)
    assert tel.closed and tel.residual.shape == (n_cl, cfg.loop.n_modes) and tel.gain == cfg.loop.gain
    np.testing.assert_array_equal(tel.residual, np.stack(residuals[n_ol:]))
    with pytest.raises(ValueError, match="at least 256"):
        modal_gains.optimise_telemetry(tel)


def test_an_experiment_over_the_distributed_bench_gives_the_in_process_numbers() -> None:
    """``ghost experiment median --distributed``: every node a process, lockstep clock, the numbers
    computed from the recording; the in-process experiment's, up to the float32 of the wire."""
    cfg = bench_config("lockstep")
    seconds = 0.2  # 70 frames of OL and of CL, 105 of settling: science read-outs of 35 frames
    here = run_experiment(cfg, seconds=seconds)
    there = run_experiment_on_bench(cfg, seconds=seconds, root=unique_root())
    a, b = here.summary(), there.summary()
    for key in ("wfe_ol", "wfe_cl", "wfe_reduction", "per_mode_gain_min", "per_mode_gain_max"):
        assert b[key] == pytest.approx(a[key], rel=1e-6), key
    assert b["loop_broken"] == a["loop_broken"] is False
    for r in a["contrast"]:
        for q in ("ol", "cl", "gain"):
            assert b["contrast"][r][q] == pytest.approx(a["contrast"][r][q], rel=1e-6), (r, q)
    for name in ("image_ol", "image_cl"):  # the science camera integrated the same ticks
        x, y = getattr(here, name), getattr(there, name)
        assert np.max(np.abs(x - y)) <= 1e-6 * np.max(x), name
    assert a["wfe_reduction"] > 2  # a real closed loop, not two empty runs
    np.testing.assert_allclose(there.telemetry["cl"]["residual"], here.telemetry["cl"]["residual"],
                               rtol=0, atol=1e-7)


def test_a_failed_distributed_run_keeps_its_node_logs(tmp_path: Path) -> None:
    from tools.experiments.distributed import kept_logs

    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "sci.log").write_text("".join(f"line {i}\n" for i in range(20)))
    (logs / "dm.log").write_text("fine\n")
    message = kept_logs(logs, ["sci"])
    kept = Path(message.splitlines()[0].removeprefix("node logs kept in "))
    try:
        assert (kept / "sci.log").read_text() == (logs / "sci.log").read_text() and (kept / "dm.log").is_file()
        assert "line 19" in message and "line 11" not in message and "fine" not in message
    finally:
        for f in kept.iterdir():
            f.unlink()
        kept.rmdir()


def descendants(pid: int) -> list[int]:
    """Processes below ``pid``: its children (the fork server) and theirs (the nodes, in sessions of their own)."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, level = [], [pid]
    while level:
        level = [p for p, parent in parents.items() if parent in level]
        out += level
    return out


def test_sigterm_to_a_distributed_campaign_stops_its_nodes(tmp_path: Path) -> None:
    """``kill PID`` of ``ghost experiment CAMPAIGN --distributed`` stops the bench's node processes."""
    config = tmp_path / "bench.toml"
    config.write_text(dumps(bench_config("lockstep").model_dump(mode="json")))
    cmd = [sys.executable, "-m", "tools.cli.app", "experiment", "reference", "--distributed", "--seconds", "2",
           "--config", str(config)]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    nodes: list[int] = []
    try:
        # the fork server, and the recorder, dm, slm, wfs, sci, rtc and the lockstep clock
        assert wait_until(lambda: len(descendants(proc.pid)) >= 8, 180, 0.2), "the bench's nodes did not start"
        time.sleep(1.0)  # the clock ticks
        nodes = descendants(proc.pid)
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0].decode()
        assert proc.returncode == 1, out
        assert "error: interrupted" in out and "Traceback" not in out, out
        assert wait_until(lambda: not any(Path(f"/proc/{p}").exists() for p in nodes), 30), "nodes left running"
    finally:
        if proc.poll() is None:
            nodes += descendants(proc.pid)
        for p in [*nodes, proc.pid]:
            try:
                os.killpg(p, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        proc.wait(10)


def test_science_read_outs_are_aligned_with_the_experiment_windows() -> None:
    assert readout_ticks(70, 105, 350.0, 10.0) == 35
    assert readout_ticks(3500, 105, 350.0, 10.0) == 35
    assert readout_ticks(140, 105, 350.0, 20.0) == 7  # 17.5 wanted: the largest common divisor below
    with pytest.raises(ValueError, match="share no divisor"):
        readout_ticks(71, 105, 350.0, 10.0)


# -- one real-time bench shared by the tests below (they run in file order) ------------------------


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A real-time bench at 350 Hz, recording; the compute budget is 1 us so every frame overruns.

    Gain 0.4: on a CI machine shared with other jobs the loop delay can reach several frames, past
    the stability limit of gain 0.8; these tests are about the plumbing, not the loop's performance.
    The DM's watchdog at 300 ms (100 ms by default), as for the plumbing benches of ``benches.py``: in
    two full runs of the suite, the law switched live to a Python law (predictive) held the loop's
    commands back for longer than 100 ms, and the DM's safe state opened the loop (docs/performance.md).
    """
    tmp = tmp_path_factory.mktemp("live")
    cfg = bench_config("realtime", gain=0.4, rtc={"budget": {"compute_us": 1.0, "chain_us": 1e6}},
                       dm={"watchdog_ms": 300.0}, sched={"dm_poll_us": 400})  # the DM's busy-wait, tested below
    root = unique_root()
    opts = UpOptions(cfg, duration_s=60, loop="closed", record=tmp / "live.mcap", root=root, run_dir=tmp / "run")
    with BenchRun(opts, log=lambda m: None) as run:
        run.rtc_events = []

        def on_event(msg: bus.JsonMessage | None, reason: object) -> None:
            if msg is not None and msg.value.get("event") != "overrun":
                run.rtc_events.append(msg.value)

        sub = bus.subscribe_json(run.session, run.topics.rtc_events, on_event)
        time.sleep(1.0)  # open loop first: the divergence test is armed with its residual
        run.want_closed = True
        control(run, "close")
        nodes = run.supervisor.nodes
        try:
            yield run
        finally:
            sub.close()
    assert all(p.proc is None or p.proc.poll() is not None for p in nodes.values())  # every process stopped


def test_the_latency_benchmark_measures_one_rate_and_opens_the_loop_before_the_nodes_stop() -> None:
    """``ghost bench latency``'s one rate: the loop closed through its window, the frames counted, and the loop
    opened before the camera stops, so the DM's watchdog does not fire at the end (it did in every run)."""
    from tools.benchmarks.latency import measure_rate

    r = measure_rate(bench_config("realtime"), 100.0, duration_s=2.0, warmup_s=1.0, stop=threading.Event(),
                     root=unique_root(), log=lambda *a, **k: None)
    assert r["loop"] == "closed" and r["handled_frames"] > 0 and 0 < r["handled_fraction"] <= 1.05, r
    assert r["latency"]["compute"]["p50_us"] > 0
    log = (Path(r["run_dir"]) / "logs" / "dm.log").read_text()
    assert log.count("DM watchdog") == r["dm_watchdog_trips_since_start"], log  # none after the window


def test_realtime_run_stamps_every_stage_and_counts_overruns(live: BenchRun) -> None:
    rows: list[list[int]] = []
    sub = bus.subscribe_json(live.session, live.topics.rtc_latency, lambda m, r: m and rows.extend(m.value["rows"]))
    events: list[dict] = []
    ev = bus.subscribe_json(live.session, live.topics.rtc_events, lambda m, r: m and events.append(m.value))
    try:
        time.sleep(1.0)
        ensure_closed(live)
        control(live, "reset")
        rows.clear()
        time.sleep(2.5)
        status = control(live, "status")
    finally:
        sub.close()
        ev.close()
    assert status["frames"] > 0.5 * 2.5 * RATE_HZ
    latency = status["latency"]
    assert set(latency) == set(STAGES) and all(latency[s]["n"] > 0 for s in STAGES)
    raw = np.asarray([r[1:] for r in rows if r[0] >= 0], dtype=np.int64)
    assert len(raw) > 0.5 * 2 * RATE_HZ
    closed = raw[raw[:, 6] > 0]  # frames whose commands the DM applied
    assert len(closed) > 0.2 * len(raw), live.rtc_events
    steps = np.diff(closed, axis=1)
    assert np.all(steps >= 0), closed[np.any(steps < 0, axis=1)][:3]  # exposure <= readout <= ... <= applied
    for stage in ("compute", "frame_to_dm"):
        mine, theirs = summarise_us(stage_us(raw, stage)), latency[stage]
        assert abs(mine["p50_us"] - theirs["p50_us"]) <= 0.15 * theirs["p50_us"] + 30, (stage, mine, theirs)
    assert latency["compute"]["p50_us"] < 2000  # CI-safe bound; the benchmark reports the real figure
    assert latency["frame_to_dm"]["p50_us"] < 20000
    assert status["overruns"]["compute"] == status["frames"]  # every frame is over a 1 us budget
    assert status["overruns"]["chain"] == 0
    assert any(e["event"] == "overrun" for e in events)
    # the loop threads run at the real-time priority where this machine allows it, else normally
    expected = "fifo:10" if realtime_permitted() else "other"
    dm = bus.query_json(live.session, live.topics.state("dm"))
    assert status["frame_sched"].startswith(expected) and dm["command_sched"].startswith(expected)
    # the RTC has a CPU of its own where the machine has two or more (runtime.sched.isolate_rtc)
    available = sorted(os.sched_getaffinity(0))
    if len(available) >= 2:
        assert status["cpus"] == str(available[-1]) and status["cpus"] not in dm["cpus"].split(","), dm["cpus"]
        # there it busy-waits for each frame (runtime.sched.rtc_poll_us): frames are caught polling.
        # How many depends on the machine's jitter (12-48 % on the AMD EPYC VM, docs/performance.md):
        # a benchmark's figure (ghost bench latency: rtc_frames_polled), not a test's
        assert status["frames_polled"] > 0, status["frames_polled"]
    # on one host the loop's two hops go by the local link: the Zenoh copies are dropped unread
    via, dm_via = status["frames_via"], dm["commands_via"]
    assert via["link"] > 0.9 * (via["link"] + via["zenoh"]), via
    assert dm_via["link"] > 0.9 * (dm_via["link"] + dm_via["zenoh"]), dm_via
    # the DM busy-waits for each command (runtime.sched.dm_poll_us, on here): commands are caught polling
    # (how many: ghost bench latency's dm_commands_polled, as for the RTC above)
    assert dm["commands_polled"] > 0, (dm["commands_polled"], dm_via)


def test_loop_reset_from_the_cli_starts_a_new_measurement_window(live: BenchRun) -> None:
    time.sleep(0.5)
    before = control(live, "status")["frames"]
    result = ghost(live, "loop", "reset")
    assert result.exit_code == 0 and '"reset": true' in result.output, result.output
    after = control(live, "status")
    assert before > 50 and after["frames"] < before and after["latency"]["compute"]["n"] <= after["frames"] + 1


def test_out_of_range_control_requests_are_refused_and_nothing_half_applied(live: BenchRun) -> None:
    for request, word in (({"gain": 5.0}, "gain"), ({"n_modes": 10**6}, "n_modes"), ({"leak": -1}, "leak"),
                          ({"gain": 0.5, "n_modes": 10**6}, "n_modes"), ({"speed": 1}, "settable"),
                          ({"reconstructor": "cubic"}, "reconstructor")):
        with pytest.raises(bus.RemoteError, match=word):
            control(live, "set", request)
    status = control(live, "status")
    assert (status["gain"], status["leak"], status["n_modes"]) == (0.4, 0.99, 350)
    assert control(live, "set", {"gain": 0.3}) == {"gain": 0.3, "leak": 0.99, "n_modes": 350, "modal_gains": None,
                                                   "reconstructor": "linear"}
    assert control(live, "set", {"reconstructor": "arcsin"})["reconstructor"] == "arcsin"
    assert control(live, "status")["reconstructor"] == "arcsin"
    assert control(live, "status")["matrix"] == live.cfg.loop.storage.value  # loop.matrix at this rate
    assert control(live, "set", {"gain": 0.4, "reconstructor": "linear"})["gain"] == 0.4
    ensure_closed(live)
    # the DM learns of the closing from the RTC's event, after the close request returned: wait for it (and
    # close again if the loop opened itself meanwhile, as a loaded machine's loop may)
    assert wait_until(lambda: bus.query_json(live.session, live.topics.state("dm"))["loop_closed"]
                      or ensure_closed(live), 10.0)
    with pytest.raises(bus.RemoteError, match="driving the DM"):
        bus.query_json(live.session, live.topics.control("dm", "flat"), {})
    with pytest.raises(bus.RemoteError, match="open it first"):
        control(live, "calibrate", {})


def test_per_mode_gains_are_set_from_a_file_with_the_cli(live: BenchRun, tmp_path: Path) -> None:
    gains = tmp_path / "gains.txt"
    gains.write_text("\n".join(["1.0"] * 300 + ["0.5"] * 50))
    result = ghost(live, "loop", "set", "--modal-gains", str(gains))
    assert result.exit_code == 0, result.output
    assert control(live, "status")["modal_gains"] == {"n": 350, "min": 0.5, "max": 1.0, "mean": pytest.approx(
        (300 + 25) / 350)}
    gains.write_text("1, 1, 1")  # fewer than the 350 controlled modes: refused, nothing applied
    result = ghost(live, "loop", "set", "--modal-gains", str(gains))
    assert result.exit_code == 1 and "modal_gains" in result.output, result.output
    assert control(live, "status")["modal_gains"]["n"] == 350
    result = ghost(live, "loop", "set", "--modal-gains", "none")
    assert result.exit_code == 0 and control(live, "status")["modal_gains"] is None, result.output


def test_the_control_law_is_switched_live_and_reclosed(live: BenchRun) -> None:
    ensure_closed(live)
    result = ghost(live, "loop", "set", "--controller", "predictive", "--law", "order=0")
    assert result.exit_code == 1 and "order" in result.output, result.output  # refused, nothing changed
    assert control(live, "status")["controller"] == controllers.DEFAULT_CONTROLLER
    result = ghost(live, "loop", "set", "--controller", "predictive", "--law", "warmup=50", "--law", "order=3")
    assert result.exit_code == 0, result.output
    assert '"controller": "predictive"' in result.output and '"loop": "closed"' in result.output, result.output
    # the prediction took over after its reference frames (and may have handed back to the integrator since:
    # a loaded machine misses frames, which the guard can take for a diverging prediction)
    assert wait_until(lambda: (lambda s: s.get("predicting") or s.get("fallbacks", 0) > 0)(
        control(live, "status")["law_state"] or {}), CONTROL_TIMEOUT_S, period_s=0.2), (
        {k: control(live, "status")[k] for k in ("law_state", "loop", "last_divergence", "frame_path")},
        [e for e in live.rtc_events if e.get("event") in ("loop_opened", "loop_closed")][-3:])
    status = control(live, "status")
    assert status["law"] == {"warmup": 50, "order": 3} and status["loop"] in ("closed", "open")
    changed = [e for e in live.rtc_events if e.get("event") == "config_changed" and e.get("controller") == "predictive"]
    assert changed and changed[-1]["law"] == {"warmup": 50, "order": 3}  # the events (and the recording) say so
    assert control(live, "set", {"controller": "integrator"})["law"] == {}
    assert control(live, "status")["controller"] == "integrator"
    ensure_closed(live)


def test_modal_gains_are_optimised_from_live_telemetry_and_applied(live: BenchRun, tmp_path: Path) -> None:
    ensure_closed(live)
    out = tmp_path / "mg.txt"
    result = ghost(live, "loop", "optimise", "--seconds", "3", "--apply", "--out", str(out))
    if result.exit_code == 1 and "changed while" in result.output:  # the loop opened itself meanwhile (CI load)
        ensure_closed(live)
        result = ghost(live, "loop", "optimise", "--seconds", "3", "--apply", "--out", str(out))
    assert result.exit_code == 0, result.output
    factors = np.loadtxt(out)
    assert factors.shape == (350,) and np.all(factors > 0)
    summary = json.loads(result.output.splitlines()[-1])
    assert summary["from"] == "closed loop" and summary["frames"] >= 256 and summary["predicted_residual_ratio"] <= 1
    got = control(live, "status")["modal_gains_factors"]
    np.testing.assert_allclose(got, factors, rtol=1e-5)
    control(live, "set", {"modal_gains": None})


def test_changing_the_loop_settings_does_not_stop_the_loop(live: BenchRun) -> None:
    """A ``set`` compiles its matrices outside the frame path's lock.

    A new number of modes takes two pseudo-inverses (~0.1 s here): under the lock, each of these
    four changes held the loop for 35-60 frames at 350 Hz.
    """
    ensure_closed(live)
    before, t0 = control(live, "status")["frames"], time.monotonic()
    for modes in (340, 350, 340, 350):
        assert control(live, "set", {"n_modes": modes})["n_modes"] == modes
    after, t1 = control(live, "status")["frames"], time.monotonic()
    rate = (after - before) / (t1 - t0)
    assert rate > 0.5 * live.cfg.loop.rate_hz, f"{rate:.0f} frames/s handled while the settings changed"


def test_bad_samples_are_rejected_and_never_reach_the_dm(live: BenchRun) -> None:
    states: list[np.ndarray] = []
    sub = bus.subscribe(live.session, live.topics.dm_state, lambda s, r: s is not None and states.append(s.array))
    wfs = bus.Publisher.declare(live.session, live.topics.wfs_frame, congestion=BLOCK)
    dm = bus.Publisher.declare(live.session, live.topics.dm_command, congestion=BLOCK)
    before_rtc, before_dm = control(live, "status")["rejected"], live.states(["dm"])["dm"]
    try:
        assert wfs.wait_matched(5) and dm.wait_matched(5)
        frame_nan = np.full((36, 36), np.nan, np.float32)
        wfs.put(np.zeros((30, 36), np.uint16), 10**9, 0, 0)         # wrong shape
        wfs.put(frame_nan, 10**9 + 1, 0, 0)                          # NaN frame
        wfs.put_encoded(b"\x00" * 100, b"GHST" + b"\x00" * 10)       # malformed header
        dm.put(np.full(492, np.nan, np.float32), 10**9 + 2, 0, 0)    # NaN command
        dm.put(np.full(491, 0.5, np.float32), 10**9 + 3, 0, 0)       # wrong shape
        dm.put(np.full(492, 0.5, np.float64), 10**9 + 4, 0, 0)       # wrong dtype
        # open loop for this one: an RTC command arriving with it would supersede it in the DM's queue
        control(live, "open")
        time.sleep(0.2)
        far = live.states(["dm"])["dm"]["commands"]
        far[0], far[1] = 1.5, -0.2
        dm.put(np.asarray(far, np.float32), 10**9 + 5, 0, 0)         # two actuators out of range: clipped
        time.sleep(1.0)
        after_rtc, after_dm = control(live, "status")["rejected"], live.states(["dm"])["dm"]
    finally:
        wfs.close()
        dm.close()
        sub.close()
        ensure_closed(live)

    def grew(before: dict, after: dict, reason: str) -> bool:
        return after.get(reason, 0) > before.get(reason, 0)

    assert grew(before_rtc, after_rtc, "shape_mismatch") and grew(before_rtc, after_rtc, "nonfinite")
    assert grew(before_rtc, after_rtc, "bad_header")
    for reason in ("nonfinite", "shape_mismatch", "dtype_mismatch"):
        assert grew(before_dm["rejected"], after_dm["rejected"], reason), (reason, after_dm)
    assert after_dm["clipped_actuators"] >= before_dm["clipped_actuators"] + 2
    assert states and all(np.all(np.isfinite(s)) and s.min() >= 0 and s.max() <= 1 for s in states)


def test_a_killed_device_node_is_restarted_and_the_loop_resumes(live: BenchRun) -> None:
    dm_events: list[dict] = []
    sub = bus.subscribe_json(live.session, live.topics.dm_events, lambda m, r: m and dm_events.append(m.value))
    wfs = live.supervisor.nodes["wfs"]
    ensure_closed(live)
    time.sleep(0.5)
    old_pid, frames0 = wfs.pid, control(live, "status")["frames"]
    try:
        os.killpg(old_pid, signal.SIGKILL)
        assert wait_until(lambda: wfs.restarts == 1 and live.supervisor.is_alive("wfs"), 15.0)
        assert wfs.pid != old_pid
        assert wait_until(lambda: control(live, "status")["frames"] > frames0 + RATE_HZ, 10.0)
        ensure_closed(live)  # the loop resumes: frames in, commands out
        commands0 = control(live, "status")["commands"]
        assert wait_until(lambda: control(live, "status")["commands"] > commands0 + RATE_HZ / 2, 5.0)
    finally:
        sub.close()
    assert any(e["event"] == "watchdog" for e in dm_events)  # commands stopped while closed -> safe flat
    print(f"wfs restarted in {wfs.restart_s[-1]:.2f} s")
    assert wfs.restart_s[-1] < 10.0  # CI-safe; the measured value is printed (target 2 s)


def test_a_sigkilled_recorder_leaves_a_readable_file(live: BenchRun) -> None:
    recorder = live.supervisor.nodes["recorder"]
    path = Path(live.opts.record)
    time.sleep(1.5)  # a few flushes (every 0.5 s)
    os.killpg(recorder.pid, signal.SIGKILL)
    assert wait_until(lambda: recorder.restarts == 1 and live.supervisor.is_alive("recorder"), 15.0)
    rec = open_recording(path)
    frames = [m.frame for m in rec.messages([live.topics.wfs_frame]) if m.frame < 10**9]  # not the test's fakes
    assert rec.truncated and len(frames) > RATE_HZ and frames == sorted(frames)
    assert "calibration.fits" in rec.attachments()
    part = path.with_name(f"{path.stem}.part1{path.suffix}")
    assert wait_until(lambda: part.exists() and part.stat().st_size > 0, 5.0)  # restarted: a new file


def test_calibration_over_the_bus_matches_the_in_process_one(live: BenchRun, tmp_path: Path) -> None:
    from calibration.fits import load_calibration

    assert ghost(live, "loop", "open").exit_code == 0
    out = tmp_path / "bus.fits"
    result = ghost(live, "calibrate", "--one-step", "--out", str(out), "--timeout", "300")
    assert result.exit_code == 0, result.output
    bus_cal = load_calibration(out)
    cached = load_calibration(Path(live.run_dir) / "calibration.fits")
    assert bus_cal.meta["source"] == "bus" and bus_cal.meta["measurements"] == 1025  # 1 + 2 x 512 pokes
    corr = np.corrcoef(bus_cal.zonal_im.ravel(), cached.zonal_im.ravel())[0, 1]
    assert corr > 0.98, corr  # the same sensor measured with other noise draws
    assert control(live, "status")["calibration"] == str(out)
