"""The bench's edges: configuration and calibration errors, the router, deploy files, pure helpers."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from rtc.transport import bus, wire
from rtc.config import LatencyBudget
from rtc.latency import STAGES, LatencyLog, stage_us, summarise_stamps, summarise_us
from tools.cli.bench import register
from tools.assembly.config import BenchConfig, load_config
from tools.replay.info import _missing, _not_applied, _split_residual
from tools.assembly.toml_out import dumps

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


@pytest.fixture(scope="module")
def cli() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def run_cli(app: typer.Typer, *args: str):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize("toml, field", [
    ('[runtime]\nclock = "sometimes"\n', "runtime.clock"),
    ("[loop]\ngain = 5.0\n", "loop.gain"),
    ("[runtime.dm]\nwatchdog_ms = -1\n", "runtime.dm.watchdog_ms"),
    ("[runtime]\nspeed = 3\n", "runtime.speed"),
])
def test_invalid_configuration_is_refused_naming_the_field(cli, tmp_path: Path, toml: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    result = run_cli(cli, "up", "--config", str(path), "--duration", "1")
    assert result.exit_code == 2 and field in result.output, result.output
    assert "Traceback" not in result.output


def test_out_of_range_options_are_refused_naming_the_option(cli) -> None:
    result = run_cli(cli, "up", "--rate", "0", "--duration", "1")
    assert result.exit_code == 2 and "--rate" in result.output, result.output


def node_cmd(name: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "tools.cli.bench", "node", name, "--port", str(bus.free_loopback_port()),
            "--root", "tnocal", *args]


@pytest.mark.parametrize("content, message", [
    (None, "calibration file not found"),
    (b"SIMPLE  = this is not a FITS file" + bytes(100), "calibration"),
])
def test_missing_or_corrupt_calibration_is_a_one_line_error(tmp_path: Path, content: bytes | None,
                                                             message: str) -> None:
    path = tmp_path / "cal.fits"
    if content is not None:
        path.write_bytes(content)
    proc = subprocess.run(node_cmd("rtc", "--calibration", str(path)), cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr, proc.stderr


def test_up_refuses_a_missing_calibration_before_starting_anything(cli, tmp_path: Path) -> None:
    result = run_cli(cli, "up", "--calibration", str(tmp_path / "none.fits"), "--duration", "1",
                     "--port", str(bus.free_loopback_port()), "--run-dir", str(tmp_path / "run"))
    assert result.exit_code == 1 and "calibration file not found" in result.output, result.output


def test_control_verbs_say_when_no_bench_answers(cli) -> None:
    result = run_cli(cli, "loop", "status", "--port", str(bus.free_loopback_port()), "--root", "tnobody")
    assert result.exit_code == 3 and "is the bench up" in result.output, result.output  # 3: no bench answered


def test_router_routes_between_clients(tmp_path: Path) -> None:
    port = bus.free_loopback_port()
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli.bench", "router", "--port", str(port)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    sessions = []
    try:
        client = bus.BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        deadline = time.monotonic() + 30
        while True:
            try:
                sessions.append(bus.open_session(client))
                break
            except Exception:  # noqa: BLE001 - router still starting
                assert time.monotonic() < deadline, "router did not come up"
                time.sleep(0.2)
        sessions.append(bus.open_session(client))
        got = threading.Event()
        sub = bus.subscribe(sessions[1], "trouter/x", lambda s, r: s is not None and got.set())
        pub = bus.Publisher.declare(sessions[0], "trouter/x")
        assert pub.wait_matched(5.0)
        pub.put(np.zeros(3, np.float32), 1, 0, 0)
        assert got.wait(5.0)
        pub.close()
        sub.close()
    finally:
        for s in sessions:
            s.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 130  # interrupted, as every verb


def test_the_router_counts_and_logs_what_its_access_control_refuses(tmp_path: Path) -> None:
    # loopback, no TLS: the subject is the interface (a certs-init hub names certificates; test_netns.py)
    port = bus.free_loopback_port()
    hub = tmp_path / "hub.json5"
    hub.write_text(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "scouting": {"multicast": {"enabled": False}},
        "access_control": {"enabled": True, "default_permission": "allow",
                           "rules": [{"id": "r", "messages": ["put", "query"], "flows": ["ingress"],
                                      "permission": "deny", "key_exprs": ["tacl/dm/**"]}],
                           "subjects": [{"id": "lo", "interfaces": ["lo"]}],
                           "policies": [{"rules": ["r"], "subjects": ["lo"]}]}}))
    log = open(tmp_path / "router.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli.bench", "router", "--zenoh-config", str(hub),
                             "--root", "tacl"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    sessions: list = []
    try:
        client = bus.BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        deadline = time.monotonic() + 30
        while not sessions:
            try:
                sessions.append(bus.open_session(client))
            except Exception:  # noqa: BLE001 - router still starting
                assert time.monotonic() < deadline, (tmp_path / "router.log").read_text()
                time.sleep(0.2)
        sessions.append(bus.open_session(client))
        sender, receiver = sessions  # two clients: what one session sends itself never crosses the router
        got: list[str] = []
        sub = receiver.declare_subscriber("tacl/**", lambda s: got.append(str(s.key_expr)))
        served = bus.serve_json(receiver, "tacl/dm/control/open", lambda _k, _r: {"opened": True})
        deadline = time.monotonic() + 30
        while True:  # the router declares its queryable just after it listens
            try:
                assert bus.query_json(sender, "tacl/hub/refusals", {}, timeout_s=5.0)["refused"] == 0
                break
            except TimeoutError:
                assert time.monotonic() < deadline, (tmp_path / "router.log").read_text()
                time.sleep(0.1)
        for _ in range(20):
            sender.put("tacl/dm/command", b"x")
            sender.put("tacl/ok", b"y")
        with pytest.raises(TimeoutError):  # refused at the router: it never reaches the queryable
            bus.query_json(sender, "tacl/dm/control/open", {}, timeout_s=1.0)

        def counted() -> dict:
            return bus.query_json(sender, "tacl/hub/refusals", {}, timeout_s=5.0)

        deadline = time.monotonic() + 10
        while counted()["refused"] < 21 or got.count("tacl/ok") < 20:
            assert time.monotonic() < deadline, (counted(), got)
            time.sleep(0.1)
        kinds = {(r["action"], r["key"]): r["refused"] for r in counted()["by_kind"]}
        assert kinds == {("put", "tacl/dm/command"): 20, ("query", "tacl/dm/control/open"): 1}, kinds
        assert "tacl/dm/command" not in got, got
        sub.undeclare()
        served.undeclare()
    finally:
        for s in sessions:
            s.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(15)
        log.close()
    text = (tmp_path / "router.log").read_text()
    assert "access control refused" in text and "a put on tacl/dm/command" in text, text[-2000:]
    assert "19 more put on tacl/dm/command" in text, text[-2000:]  # the rest logged as a count at stop


def test_deploy_bench_toml_is_the_default_bench() -> None:
    assert load_config(DEPLOY / "bench.toml") == BenchConfig()


@pytest.mark.parametrize("name", ["zenoh-single-host.json5", "zenoh-multi-host-peer.json5"])
def test_deploy_zenoh_configs_are_loopback_without_multicast(name: str) -> None:
    conf = bus.BusConfig(config_file=DEPLOY / name).to_zenoh()
    for section in ("listen", "connect"):
        assert all(bus.is_loopback_endpoint(e) for e in json.loads(conf.get_json(f"{section}/endpoints")))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_deploy_router_config_is_loopback() -> None:
    from tools.ops.router import router_config

    conf = router_config(7447, DEPLOY / "zenoh-multi-host-router.json5")
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    units = (DEPLOY / "ghost-node@.service").read_text() + (DEPLOY / "ghost-router.service").read_text()
    assert "ghost node run %i" in units and "ghost router" in units
    # each node only its own arguments: the recorder's --record and the clock's --run-s from their env files
    exec_start = "".join(line for line in units.splitlines() if not line.startswith("#"))
    assert "--record" not in exec_start and "$GHOST_NODE_ARGS" in units and "EnvironmentFile=-/etc/ghost/node-%i.env" in units
    assert (DEPLOY / "node-recorder.env").read_text().count("GHOST_NODE_ARGS=--record ") == 1
    assert "--run-s" in (DEPLOY / "node-clock.env").read_text()


def test_toml_writer_round_trips_the_configuration() -> None:
    cfg = BenchConfig().with_changes(runtime={"clock": "lockstep"}, loop={"modal_gains": (1.0, 0.5)})
    assert BenchConfig.model_validate(tomllib.loads(dumps(cfg.model_dump(mode="json")))) == cfg


def test_latency_log_percentiles_and_overruns_match_the_raw_stamps() -> None:
    rng = np.random.default_rng(4)
    log = LatencyLog(LatencyBudget(compute_us=110.0, chain_us=400.0), capacity=256)
    compute_us = rng.gamma(4.0, 20.0, 300)
    t = 10**18
    for f, c in enumerate(compute_us):
        base = t + f * 2_857_000
        stamps = (base, base + 500_000, base + 501_000, base + 560_000)
        done = stamps[3] + int(c * 1000)
        log.record(f, *stamps, done, done + 2_000 if f % 3 else 0)
        if f % 3:
            assert log.applied(f, done + 2_000 + int(rng.uniform(50, 500) * 1000)) is not None
    assert log.overruns["compute"] == int(np.sum(compute_us * 1000 // 1 / 1000 > 110.0))
    frames, stamps = log.rows()
    assert len(frames) == 256 and list(frames) == list(range(44, 300))  # the ring kept the newest
    stats = log.stats()
    for stage in STAGES:
        raw = stage_us(stamps, stage)
        if raw.size:
            assert stats[stage]["n"] == raw.size
            assert stats[stage]["p50_us"] == pytest.approx(np.percentile(raw, 50))
            assert stats[stage]["max_us"] == pytest.approx(raw.max())
    chain = stage_us(log.rows(10**6)[1], "frame_to_dm")
    assert stats["frame_to_dm"]["n"] == chain.size < 256
    assert log.overruns["chain"] >= int(np.sum(chain > 400.0))
    assert log.applied(10**9, t) is None  # an unknown frame is ignored
    log.reset()
    assert log.n_recorded == 0 and log.stats()["compute"]["n"] == 0


@pytest.mark.parametrize("recorded", [0, 5, 63, 64, 65, 100, 128, 130])
def test_the_latency_rings_rows_are_the_newest_oldest_first_across_its_end(recorded: int) -> None:
    # rows() copies two slices when they wrap around the ring's end (the status copies every row kept)
    log = LatencyLog(capacity=64)
    frames = np.arange(recorded, dtype=np.int64)
    log.record_many(frames, 10**18 + np.outer(frames, np.ones(6, np.int64)))
    for last in (None, 0, 1, 10, 63, 64, 1000):
        want = frames[max(0, recorded - min(64, recorded if last is None else last)):]
        got_frames, got_stamps = log.rows(last)
        assert list(got_frames) == list(want)
        assert np.array_equal(got_stamps[:, 0], 10**18 + want) and np.all(got_stamps[:, 6] == 0)


def test_batched_latency_records_are_frame_by_frame_ones_and_a_frames_first_applied_stamp_counts() -> None:
    # record_many / applied_many run compiled (the RTC calls them from Zenoh's thread for every batch of DM
    # states): the same rows, slots, overruns and worst cases as record(), frame by frame
    rng = np.random.default_rng(7)
    budget = LatencyBudget(compute_us=60.0, chain_us=300.0)
    one, many = LatencyLog(budget, capacity=64), LatencyLog(budget, capacity=64)
    base = np.sort(rng.integers(10**18, 10**18 + 200_000, (150, 6)), axis=1)
    base[::4, 5] = 0  # no command published: nothing awaits its applied stamp
    frames = np.arange(150, dtype=np.int64)
    for f in frames:
        one.record(int(f), *(int(x) for x in base[f]))
    for chunk in np.array_split(frames, 7):
        many.record_many(chunk, base[chunk])
    assert np.array_equal(one._t, many._t) and np.array_equal(one._frames, many._frames)
    assert (one.overruns, one.worst_us, one.n_recorded) == (many.overruns, many.worst_us, many.n_recorded)
    late = np.array([141, 142, 142, 10, 148], np.int64)  # 142 twice; 10's row reused by the ring; 148 no command
    t = base[late, 2] + np.array([100_000, 200_000, 900_000, 1000, 50_000])
    assert many.applied_many(late, t) == (2, 0)
    assert many._t[141 % 64, 6] == t[0] and many._t[142 % 64, 6] == t[1]  # the first of 142's two stamps
    assert many.applied_many(np.array([142], np.int64), t[2:3]) == (0, 0)  # its chain is closed
    assert many.worst_us["chain"] == pytest.approx(200.0)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 10, 1001])
def test_compiled_stage_summaries_are_numpys(n: int) -> None:
    # summarise_stamps runs in compiled code (no GIL held): numpy's linear percentiles, the same rows left out
    rng = np.random.default_rng(n)
    stamps = np.cumsum(rng.integers(1, 100_000, (n, 7)), axis=1)
    stamps[::4, 5:] = 0  # frames of an open loop: no command, no applied stamp
    got = summarise_stamps(stamps)
    for stage in STAGES:
        want = summarise_us(stage_us(stamps, stage))
        assert got[stage]["n"] == want["n"]
        for key in ("mean_us", "p50_us", "p99_us", "p999_us", "max_us"):
            assert got[stage][key] == (None if want[key] is None else pytest.approx(want[key], rel=1e-12))


def test_recording_report_counts_missed_frames_and_splits_the_residual() -> None:
    frames = [f for f in range(101) if f not in (10, 11, 50)]  # 3 missed of 101, arriving at 350 Hz
    got = _missing(frames, [int(f * 1e9 / 350) for f in frames])
    assert (got["expected"], got["received"], got["missing"], got["step"]) == (101, 98, 3, 1)
    assert got["missing_fraction"] == pytest.approx(3 / 101)
    assert got["frame_rate_hz"] == pytest.approx(97 / (100 / 350))  # 98 arrivals over 100 periods
    decimated = _missing(list(range(0, 100, 5)), [f * 1_000_000 for f in range(0, 100, 5)])
    assert (decimated["step"], decimated["missing"]) == (5, 0)  # a decimated stream misses nothing
    assert decimated["frame_rate_hz"] == pytest.approx(200.0)
    # DM states missing where the command was recorded: commands the DM superseded, not lost states
    period = 1000
    sent = {f: f * period for f in (1, 2, 3, 4, 5, 6, 8, 9, 10)}  # 7 was never sent
    sent[4] = sent[3] + 300  # 3 and 4 sent 0.3 periods apart: the DM applied 4 only
    # no state for 3, 5 and 7: only 3 was not applied; 5 had its full period (its state was lost)
    assert _not_applied([1, 2, 4, 6, 8, 9], sent, period) == 1
    assert _not_applied([], sent, period) == 0
    residuals = [(f, 1.0 if f < 10 else 0.1) for f in range(30)]
    events = [{"event": "loop_closed", "frame": 9}]
    split = _split_residual(residuals, events, settle_frames=5)
    assert split["n_ol"] == 10 and split["n_cl"] == 30 - 15 and split["reduction"] == pytest.approx(10.0)


def test_linear_camera_is_exact_at_its_reference_and_close_nearby(static_bench, calibration) -> None:
    from devices.linear_camera import LinearisedCamera

    bench = static_bench
    cam = LinearisedCamera(bench.wfs, calibration.zonal_im)
    k = 2 * np.pi / bench.wavelength_nm
    c0 = calibration.flat.astype(np.float32)
    ref = cam.reference(k * bench.wfs_opd_nm(0.0, c0), c0)
    np.testing.assert_allclose(cam.expected(ref, c0), bench.wfs.expected(k * bench.wfs_opd_nm(0.0, c0)))
    dc = np.zeros_like(c0)
    dc[::7] = 0.002  # ~3 nm surface pokes, a loop step's worth
    exact = bench.wfs.expected(k * bench.wfs_opd_nm(0.0, c0 + dc))
    linear = cam.expected(ref, c0 + dc)
    change = exact - ref.expected_e
    assert np.linalg.norm(linear - exact) < 0.2 * np.linalg.norm(change)
    frame = cam.expose(ref, c0, np.random.default_rng(0))
    assert frame.dtype == np.uint16 and frame.shape == bench.wfs.frame_shape
    fast = LinearisedCamera(bench.wfs, calibration.zonal_im, gaussian_noise=True)
    exact = np.array([cam.expose(ref, c0, np.random.default_rng(i)) for i in range(300)], float)
    gauss = np.array([fast.expose(ref, c0, np.random.default_rng(1000 + i)) for i in range(300)], float)
    valid = bench.wfs.valid
    assert abs(gauss.mean(0)[valid].mean() / exact.mean(0)[valid].mean() - 1) < 1e-3
    assert abs(gauss.std(0)[valid].mean() / exact.std(0)[valid].mean() - 1) < 0.03
    with pytest.raises(ValueError, match="valid pixels"):
        LinearisedCamera(bench.wfs, calibration.zonal_im[:10])


def test_wire_reasons_cover_what_the_nodes_count() -> None:
    assert {"shape_mismatch", "dtype_mismatch", "nonfinite", "bad_header"} <= {r.value for r in wire.Reason}


def test_ghost_up_warns_when_the_gain_cannot_hold_the_real_time_delay() -> None:
    """At 5 kHz the real-time bench's delay spans several frames: gain 0.8 opens the loop, and ghost up says so."""
    from tools.cli import bench as cli_bench

    def said(cfg: BenchConfig) -> str:
        with cli_bench.console.capture() as cap:
            cli_bench.warn_unstable_gain(cfg, True)
        return cap.get()

    fast = BenchConfig().with_changes(loop={"rate_hz": 5000.0}, runtime={"clock": "realtime"})
    assert "will likely open" in said(fast)
    assert said(fast.with_changes(loop={"gain": 0.05})) == ""
    assert said(BenchConfig().with_changes(runtime={"clock": "realtime"})) == ""  # 350 Hz, the paper's 0.8
    assert said(fast.with_changes(runtime={"clock": "lockstep"})) == ""  # one frame of delay, by construction


def test_a_node_counter_whose_state_query_failed_is_unknown_not_a_difference() -> None:
    """At 5 kHz a state query can time out: the latency benchmark reported the camera's skipped exposures as
    0 less the window's start (-943), where it did not know them."""
    from tools.ops.up import counter_change

    start, end = {"wfs": {"skipped": 943}, "dm": {"watchdog": 1}}, {"wfs": {"error": "timed out"}, "dm": {"watchdog": 3}}
    assert counter_change(start, end, "wfs", "skipped") is None
    assert counter_change(end, start, "wfs", "skipped") is None
    assert counter_change(start, end, "dm", "watchdog") == 2
    assert counter_change(start, {}, "dm", "watchdog") is None


def test_the_latency_bench_says_how_much_of_a_stream_the_recorder_itself_dropped() -> None:
    from tools.benchmarks.latency import kept

    summary = {"topics": {"g/wfs/frame": {"expected": 1000, "missing": 30, "missing_fraction": 0.03},
                          "g/slm/phase": {"expected": 100, "missing": 2, "missing_fraction": 0.02},
                          "g/rtc/events": {"count": 3}}}
    recorder = {"dropped": {"g/wfs/frame": 20}, "unwritten": {"g/wfs/frame": 4}}  # summarise_recording's
    out = kept({**summary, "recorder": recorder})
    assert set(out) == {"g/wfs/frame", "g/slm/phase"}  # the loop streams, which have frame counters
    assert out["g/wfs/frame"] == {"expected": 1000, "missing": 30, "kept_fraction": 0.97, "recorder_dropped": 24,
                                  "never_reached_recorder": 6}
    assert out["g/slm/phase"]["recorder_dropped"] == 0 and out["g/slm/phase"]["never_reached_recorder"] == 2
    assert "recorder_dropped" not in kept(summary)["g/wfs/frame"]  # no metadata: not said
