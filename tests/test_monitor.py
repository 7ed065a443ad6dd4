"""The live monitor, ``ghost status`` and ``ghost report``, against one real-time bench on loopback.

One bench (``tools.ops.up.BenchRun``: the supervisor of ``ghost up``, recording)
is shared by the module; the monitor (``MonitorModel`` + ``MonitorHttpServer``)
runs in this process and headless Chromium (Debian's ``chromium`` and
``chromium-driver``, see ``deploy/install-test-deps.sh``) drives its page
through selenium with the system chromedriver (never selenium-manager).
Every test sets the loop state it needs, so the order does not matter; every
process started here is stopped here.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from rtc.transport import bus
from tools.ops.monitor_model import MonitorModel
from tools.ops.monitor_server import MonitorHttpServer, check_host
from rtc.recording.storage import open_recording
from tools.replay.replay import ReplayOptions, run_replay
from tools.experiments.report import FIGURES
from tools.ops.up import BenchRun
from tools.benchmarks.monitor_load import CHROME_FLAGS, CHROMIUM
from benches import GAIN, RATE_HZ, small_bench
from waiting import wait_until

REPO = Path(__file__).resolve().parents[1]
# Loop and SLM rate of this module's bench. At 350 Hz the recorder (nice 10) does not keep up on a
# 2-core VM whose host steals CPU: it wrote 73-530 of ~1800 messages/s, 6-18 s behind, so a copy of
# the live file ended before the closed loop (docs/performance.md). These tests are about the monitor,
# status and report plumbing; at 100 Hz the recorder keeps up (0.35 s behind, measured the same way).
CHROMEDRIVER = Path("/usr/bin/chromedriver")
# The bench's real-time threads, Chromium and the monitor fill both cores of a 2-core machine: there
# the RTC's control thread (an ordinary one) has waited over 5 s for a CPU. These tests are about
# what a request does, not how fast the answer comes.
CONTROL_TIMEOUT_S = 20.0



def connect(port: int, lowlatency: bool) -> bus.BusConfig:
    return bus.BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"], lowlatency=lowlatency)


def rtc(live: BenchRun, verb: str, request: dict | None = None):
    """One control request to the live bench's RTC, with the CI-safe wait for its answer."""
    return live.control(verb, request, timeout_s=CONTROL_TIMEOUT_S)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A real-time bench at RATE_HZ, recording, loop open (a low gain: plumbing, not performance)."""
    opts = small_bench(tmp_path_factory.mktemp("monitor"), "monitor", 120, "open")
    with BenchRun(opts, log=lambda m: None) as run:
        time.sleep(1.0)
        yield run


@pytest.fixture(scope="module")
def monitor(live: BenchRun):
    """The monitor of the live bench, served on a free loopback port; its URL."""
    bus_cfg = live.cfg.runtime.bus
    session = bus.open_session(connect(bus_cfg.port, bus_cfg.lowlatency))
    model = server = None
    try:
        model = MonitorModel(session, live.opts.root).start()
        server = MonitorHttpServer(model, "127.0.0.1", bus.free_loopback_port()).start()
        assert wait_until(lambda: all(model.image(n) is not None for n in ("wfs", "dm", "sci")), 20.0)
        yield server
    finally:
        if server is not None:
            server.close()
        if model is not None:
            model.close()
        session.close()


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium through the system chromedriver; quit (and its processes gone) afterwards."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is a test dependency")
    from selenium.webdriver.chrome.service import Service

    if not (CHROMIUM.is_file() and CHROMEDRIVER.is_file()):
        pytest.skip("Debian's chromium and chromium-driver are needed (deploy/install-test-deps.sh)")
    profile = tempfile.mkdtemp(prefix="ghost-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROME_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    service = Service(executable_path=str(CHROMEDRIVER))
    driver = webdriver.Chrome(service=service, options=options)
    try:
        driver.set_page_load_timeout(30)
        yield driver
    finally:
        driver.quit()
        proc = getattr(service, "process", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)


def page(driver, server: MonitorHttpServer):
    from selenium.webdriver.support.ui import WebDriverWait

    if driver.current_url != server.url:
        driver.get(server.url)
    WebDriverWait(driver, 20).until(lambda d: d.find_element("id", "loop-state").text in ("open", "closed"))
    return driver


def text(driver, element_id: str) -> str:
    return driver.find_element("id", element_id).text


DISTINCT_PIXELS_JS = """
const img = document.getElementById(arguments[0]);
if (!img.complete || !img.naturalWidth) return 0;
const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);
const d = ctx.getImageData(0, 0, c.width, c.height).data, seen = new Set();
for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
return seen.size;
"""


STREAM_RATE_JS = """
for (const row of document.querySelectorAll('#tbl-streams tr')) {
  const cells = row.querySelectorAll('td');
  if (cells.length && cells[0].textContent === arguments[0]) return cells[1].textContent;
}
return null;
"""


# The tests that read the bench's own recording come first: it grows while the module runs (a minute of
# it by the browser tests' end) and they decode all of it.


def closed_loop_recording(live: BenchRun, dest: Path, closed_s: float = 3.0) -> Path:
    """Open loop, then ``closed_s`` of closed loop, then a copy of the live recording (last flushed chunk)."""
    rtc(live, "open")
    time.sleep(1.5)
    rtc(live, "close")
    time.sleep(closed_s)
    time.sleep(0.6)  # the recorder ends a chunk every 0.5 s
    shutil.copyfile(live.opts.record, dest)
    return dest


def test_ghost_report_on_a_recording_of_the_bench(live: BenchRun, tmp_path: Path) -> None:
    path = closed_loop_recording(live, tmp_path / "run.mcap")
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "tools.cli.monitor", "report", str(path), "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    for name in (*FIGURES, "summary.md"):
        assert (out / name).stat().st_size > 1000 if name.endswith(".png") else (out / name).is_file(), name
    summary = (out / "summary.md").read_text()
    assert "residual WFE" in summary and "contrast at 5 λ/D" in summary
    if "opened itself during the closed loop: no" in summary:  # a loop starved of CPU may break: then CL is nan
        assert "nan" not in summary.lower()


def flushed_messages(path: Path):
    """(schema, channel, message) records of an MCAP file, up to its last complete record (a live copy)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels = {}, {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    yield schemas[channel.schema_id], channel, record
        except (McapError, EOFError, ValueError, RuntimeError):
            return


def foxglove_accepts(schema: dict, where: str = "schema") -> None:
    """The accept rules of Foxglove's and Lichtblick's JSON-schema parser (``parseJsonSchema.ts`` of
    ``packages/mcap-support``), in Python: an object with ``properties`` whose fields are booleans,
    strings, numbers, objects, or arrays of those; anything else makes the channel fail to load."""
    assert schema.get("type") == "object", f"{where}: not an object schema"
    assert isinstance(schema.get("properties"), dict), f"{where}: no properties"
    for name, field in schema["properties"].items():
        kind = field.get("type")
        if kind == "object":
            foxglove_accepts(field, f"{where}.{name}")
        elif kind == "array":
            item = field["items"]
            assert item.get("type") in ("boolean", "string", "number", "integer", "object"), f"{where}.{name}[]"
            assert "contentEncoding" not in item, f"{where}.{name}[]"
            if item["type"] == "object":
                foxglove_accepts(item, f"{where}.{name}[]")
        else:
            assert kind in ("boolean", "string", "number", "integer"), f"{where}.{name}: {kind!r}"


def test_every_channel_of_a_bench_recording_decodes_with_foxglove_s_schemas(live: BenchRun, tmp_path: Path) -> None:
    import jsonschema
    import numpy as np
    from google.protobuf import descriptor_pb2, message_factory
    import foxglove.messages
    from devices.dm import bmc492_layout

    path = closed_loop_recording(live, tmp_path / "run.mcap", closed_s=1.5)
    stock = {name: message_factory.GetMessages(descriptor_pb2.FileDescriptorSet.FromString(
        getattr(foxglove.messages, name).get_schema().data).file)[f"foxglove.{name}"] for name in ("RawImage", "Grid")}
    classes: dict[int, type] = {}
    validators: dict[int, jsonschema.protocols.Validator] = {}  # one per schema: checked once, not per message
    decoded: dict[str, list] = {}
    for schema, channel, message in flushed_messages(path):
        if schema.encoding == "protobuf":
            if schema.id not in classes:
                files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
                classes[schema.id] = message_factory.GetMessages(files)[schema.name]
                assert schema.name == "ghost.Table" or channel.metadata["ghost.units"], channel.topic
            m = classes[schema.id].FromString(message.data)
            if schema.name in ("foxglove.RawImage", "foxglove.Grid"):  # what Foxglove itself decodes
                m = stock[schema.name.removeprefix("foxglove.")].FromString(message.data)
            decoded.setdefault(channel.topic, []).append(m)
        else:
            assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
            if schema.id not in validators:
                body = json.loads(schema.data)
                foxglove_accepts(body, channel.topic)
                kind = jsonschema.validators.validator_for(body)
                kind.check_schema(body)
                validators[schema.id] = kind(body)
            value = json.loads(message.data)
            validators[schema.id].validate(value)
            decoded.setdefault(channel.topic, []).append(value)
    root = live.opts.root
    assert {f"{root}/{k}" for k in ("wfs/frame", "dm/command", "dm/state", "slm/phase", "sci/frame", "rtc/residual",
                                    "rtc/telemetry", "rtc/latency")} <= set(decoded)
    ours = {}
    for m in open_recording(path).messages():
        ours.setdefault(m.topic, []).append(m)
    for image, mine in zip(decoded[f"{root}/wfs/frame"], ours[f"{root}/wfs/frame"], strict=True):
        assert (image.encoding, image.height, image.width) == ("mono16", *mine.array.shape)
        np.testing.assert_array_equal(np.frombuffer(image.data, "<u2").reshape(mine.array.shape), mine.array)
    commands = {m.frame: m.array for m in ours[f"{root}/dm/command"]}
    assert len(commands) == len(ours[f"{root}/dm/command"])  # one command per frame counter, the loop-open hold too
    layout, compared = bmc492_layout(), 0
    for grid, mine in zip(decoded[f"{root}/dm/state"], ours[f"{root}/dm/state"], strict=True):
        values = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count)
        assert grid.fields[0].name == "command" and values.shape == layout.shape
        if mine.frame in commands:  # a state the RTC commanded: the command on the actuators' cells
            expected = np.zeros(layout.shape, np.float32)
            expected[layout] = np.clip(commands[mine.frame], 0.0, 1.0)
            np.testing.assert_array_equal(values, expected)
            compared += 1
    assert compared > 20
    for grid in decoded[f"{root}/sci/frame"]:
        cells = np.frombuffer(grid.data, "<f4").reshape(-1, grid.column_count, 2)
        np.testing.assert_allclose(cells[..., 1], np.log10(np.maximum(cells[..., 0], 1e-10)), rtol=1e-5)
    for table, mine in zip(decoded[f"{root}/rtc/latency"], ours[f"{root}/rtc/latency"], strict=True):
        rows = np.array(table.values, np.int64).reshape(-1, len(table.columns))
        assert rows.tolist() == mine.data["rows"] and rows[:, 1].min() > 2**53  # nanoseconds, exact
    for command in decoded[f"{root}/dm/command"]:
        assert len(command.values_f32) == 492  # plottable numbers, not bytes


def test_a_replayed_bench_recording_shows_in_the_monitor(live: BenchRun, tmp_path: Path) -> None:
    path = closed_loop_recording(live, tmp_path / "run.mcap", closed_s=1.0)
    root, port = f"replay{uuid.uuid4().hex[:8]}", bus.free_loopback_port()
    lowlatency = live.cfg.runtime.bus.lowlatency
    stop, result = threading.Event(), {}
    thread = threading.Thread(target=lambda: result.update(run_replay(
        bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"], lowlatency=lowlatency), open_recording(path),
        ReplayOptions(speed=2.0, loop=True, root=root), stop)), daemon=True)
    thread.start()
    session = bus.open_session(connect(port, lowlatency))
    model = server = None
    try:
        model = MonitorModel(session, root).start()
        server = MonitorHttpServer(model, "127.0.0.1", bus.free_loopback_port()).start()
        assert wait_until(lambda: all(model.image(n) is not None for n in ("wfs", "dm", "sci"))
                          and model.snapshot()["rtc"]["loop"] is not None, 30.0)
        # the file starts with the DM's first state, seconds before the other nodes came up: the looped replay
        # passes that gap once per turn, so the WFS stream's rate is asked for until a turn's frames play
        assert wait_until(lambda: model.snapshot()["streams"]["wfs"]["rate_hz"] > 50, 30.0), model.snapshot()["streams"]
        assert model.snapshot()["residual"]["wfe"]
        with urllib.request.urlopen(server.url + "api/image/sci.png", timeout=5) as reply:
            assert reply.read(8) == b"\x89PNG\r\n\x1a\n"
    finally:
        stop.set()
        thread.join(10.0)
        if server is not None:
            server.close()
        if model is not None:
            model.close()
        session.close()
    assert not thread.is_alive() and result["messages"] > 0


def test_the_page_loads_and_its_images_are_not_blank(monitor, browser) -> None:
    driver = page(browser, monitor)
    for name in ("img-wfs", "img-dm", "img-sci"):
        assert wait_until(lambda n=name: driver.execute_script(DISTINCT_PIXELS_JS, n) > 16, 15.0), name
    assert "rtc" in text(driver, "val-alive") and "wfs" in text(driver, "val-alive")
    assert driver.execute_script("return document.querySelectorAll('script[src], link[href]').length") == 0


def test_numbers_change_while_the_bench_runs(monitor, browser) -> None:
    driver = page(browser, monitor)
    assert wait_until(lambda: text(driver, "val-frame") not in ("", "-"), 10.0)
    first, captions = int(text(driver, "val-frame")), text(driver, "cap-wfs")
    assert wait_until(lambda: int(text(driver, "val-frame")) > first, 5.0)
    assert wait_until(lambda: text(driver, "cap-wfs") != captions, 5.0)
    rate = driver.execute_script(STREAM_RATE_JS, "wfs")
    assert rate is not None and float(rate) > 50  # Hz, as received by the monitor
    assert "compute" in text(driver, "cap-latency")


def test_control_clicks_reach_the_rtc(monitor, browser, live: BenchRun) -> None:
    driver = page(browser, monitor)
    rtc(live, "open")
    driver.find_element("id", "btn-close").click()
    assert wait_until(lambda: rtc(live, "status")["loop"] == "closed", 10.0)
    assert wait_until(lambda: text(driver, "loop-state") == "closed", 5.0)
    gain = driver.find_element("id", "in-gain")
    gain.clear()
    gain.send_keys("0.35")
    driver.find_element("id", "btn-set").click()
    assert wait_until(lambda: abs(rtc(live, "status")["gain"] - 0.35) < 1e-9, 10.0)
    gain.clear()
    gain.send_keys("7")  # out of range: refused by the RTC, the reason shown, nothing applied
    driver.find_element("id", "btn-set").click()
    assert wait_until(lambda: "refused" in text(driver, "control-msg"), 10.0)
    assert abs(rtc(live, "status")["gain"] - 0.35) < 1e-9
    driver.find_element("id", "btn-open").click()
    assert wait_until(lambda: rtc(live, "status")["loop"] == "open", 10.0)
    rtc(live, "set", {"gain": GAIN})


CANVAS_COLOURS_JS = """
const c = document.getElementById(arguments[0]);
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data, seen = new Set();
for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
return seen.size;
"""


def test_the_operator_panels_are_present_and_not_blank(monitor, browser) -> None:
    driver = page(browser, monitor)
    units = {"wfs": "ADU", "dm": "normalised command", "sci": "log10 contrast", "slm": "OPD [nm]"}
    for name, unit in units.items():
        assert wait_until(lambda n=name: driver.execute_script(DISTINCT_PIXELS_JS, f"img-{n}") > 16, 15.0), name
        assert driver.execute_script(DISTINCT_PIXELS_JS, f"cbar-{name}") > 16, f"colour bar of {name}"
        assert wait_until(lambda n=name, u=unit: u in text(driver, f"units-{n}"), 10.0), text(driver, f"units-{name}")
        low, high = float(text(driver, f"vmin-{name}")), float(text(driver, f"vmax-{name}"))
        assert low < high, (name, low, high)
    # the residual in bench time, the per-mode RMS (the bench starts in open loop), the radial profile
    for canvas in ("plot-residual", "plot-modes", "plot-profile"):
        assert wait_until(lambda c=canvas: driver.execute_script(CANVAS_COLOURS_JS, c) > 8, 15.0), canvas
    assert wait_until(lambda: "5 λ/D" in text(driver, "tbl-contrast"), 15.0)
    contrast = dict(driver.execute_script(
        "return [...document.querySelectorAll('#tbl-contrast tr')].map((r) => [...r.querySelectorAll('td')]"
        ".map((c) => c.textContent)).filter((r) => r.length == 2)"))
    assert all(0 < float(contrast[f"{r} λ/D"]) < 1 for r in (3, 5, 10)), contrast
    assert "stroke used" in text(driver, "tbl-dm") and "on a rail" in text(driver, "tbl-dm")
    for button in ("btn-modal", "btn-reset", "btn-calibrate", "btn-dm-flat", "btn-dm-zero", "btn-rec-start",
                   "btn-rec-stop"):
        assert driver.find_element("id", button).is_displayed(), button


def test_record_reset_modal_gains_and_dm_flat_from_the_page(monitor, browser, live: BenchRun, tmp_path: Path) -> None:
    driver = page(browser, monitor)
    rtc(live, "open")
    monitor.record_dir = tmp_path
    name = driver.find_element("id", "in-rec")
    name.clear()
    name.send_keys("from-page.mcap")
    driver.find_element("id", "btn-rec-start").click()
    assert wait_until(lambda: "recording" in text(driver, "rec-state") and "written" in text(driver, "rec-state"),
                      10.0), text(driver, "control-msg")
    time.sleep(1.5)
    driver.find_element("id", "btn-rec-stop").click()
    assert wait_until(lambda: text(driver, "rec-state") == "not recording", 10.0), text(driver, "control-msg")
    recorded = {t.name: t.count for t in open_recording(tmp_path / "from-page.mcap").topics()}
    assert recorded.get(f"{live.opts.root}/wfs/frame", 0) > 50, recorded
    modal = driver.find_element("id", "in-modal")
    modal.clear()
    modal.send_keys("none")
    driver.find_element("id", "btn-modal").click()
    assert wait_until(lambda: text(driver, "control-msg").startswith("set:"), 30.0), text(driver, "control-msg")
    assert rtc(live, "status")["modal_gains"] is None
    driver.find_element("id", "btn-reset").click()
    assert wait_until(lambda: text(driver, "control-msg").startswith("reset:"), 10.0), text(driver, "control-msg")
    driver.find_element("id", "btn-dm-flat").click()
    assert wait_until(lambda: text(driver, "control-msg").startswith("flat:"), 10.0), text(driver, "control-msg")
    # a path, not a file name, is refused: the page cannot write outside the record directory
    name.clear()
    name.send_keys("../escape.mcap")
    driver.find_element("id", "btn-rec-start").click()
    assert wait_until(lambda: "refused" in text(driver, "control-msg"), 10.0)
    assert not (tmp_path.parent / "escape.mcap").exists()


def test_control_endpoint_refuses_cross_site_requests(monitor) -> None:
    req = urllib.request.Request(monitor.url + "api/control/open", data=b"gain=1", method="POST",
                                 headers={"Content-Type": "application/x-www-form-urlencoded"})
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(req, timeout=5)
    assert info.value.code == 403
    with pytest.raises(ValueError, match="allow-remote"):
        check_host("192.0.2.1", allow_remote=False)


def test_ghost_status_prints_the_bench(live: BenchRun) -> None:
    argv = [sys.executable, "-m", "tools.cli.monitor", "status", "--port", str(live.cfg.runtime.bus.port),
            "--root", live.opts.root, "--interval", "0.5"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "COLUMNS": "160"})
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 0, err
    for fact in ("nodes alive", "rtc", "wfs", "gain / leak / modes", "residual WFE OL", "compute", "rate [Hz]",
                 "frame thread / zenoh threads", "CPU wake-up latency limit", "control law"):
        assert fact in out, fact
    assert re.search(r"frames \d+, commands \d+", out), out  # the RTC's counts; the DM's command list is not shown


def test_ghost_monitor_serves_the_page_and_stops_on_sigterm() -> None:
    """The CLI verb as a process (no bench needed: it keeps trying to reach the hub)."""
    web, hub = bus.free_loopback_port(), bus.free_loopback_port()
    argv = [sys.executable, "-m", "tools.cli.monitor", "monitor", "--http-port", str(web), "--port", str(hub),
            "--root", f"m{uuid.uuid4().hex[:8]}"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        def page_served() -> bool:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as reply:
                    return b"GHOST monitor" in reply.read()
            except OSError:
                return False

        assert wait_until(page_served, 30.0), proc.stderr.read() if proc.poll() is not None else "no page"
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/api/state", timeout=5) as reply:
            assert reply.headers["Content-Type"] == "application/json"
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(15) == 130  # interrupted, as every verb
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    refused = subprocess.run([sys.executable, "-m", "tools.cli.monitor", "monitor", "--host", "0.0.0.0"], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--allow-remote" in refused.stderr


def ghost_cli(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli.app", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "COLUMNS": "200"})


def test_topic_list_hz_node_info_record_and_cat_on_the_running_bench(live: BenchRun, tmp_path: Path) -> None:
    from rtc.transport import keys
    from tools.ops.introspect import stream_keys

    where = ["--port", str(live.cfg.runtime.bus.port), "--root", live.opts.root]
    path = tmp_path / "joined.mcap"
    # four observers of the bench at once, each a process of its own (as four users' terminals would be)
    with ThreadPoolExecutor(4) as pool:
        listed, hz, info, record = pool.map(lambda args: ghost_cli(*args), [
            ("topic", "list", "--window", "1.5", "--json", "-", *where),
            ("topic", "hz", "wfs/frame", "--duration", "4", "--json", "-", *where),
            ("node", "info", "rtc", "--json", "-", *where),
            ("record", str(path), "--duration", "2", "-t", "wfs/frame", "-t", "rtc/telemetry", *where)])
    assert listed.returncode == 0, listed.stderr
    rows = {(r["key"], r["what"]): r for r in json.loads(listed.stdout)}
    topics = keys.Topics(live.opts.root)
    assert {k for k, what in rows if what == "stream"} >= set(stream_keys(topics))  # every key of the wire table
    assert rows[(topics.wfs_frame, "stream")]["kind"] == "array uint16 36x36"
    assert (topics.control("rtc", "open"), "queryable") in rows and (topics.alive("rtc"), "liveliness") in rows
    assert rows[(topics.dm_command, "stream")]["node"] == "rtc"

    assert hz.returncode == 0, hz.stderr
    rate = json.loads(hz.stdout[hz.stdout.index("{"):])  # after the once-a-second lines
    assert rate["key"] == topics.wfs_frame and abs(rate["rate_hz"] - RATE_HZ) < 0.1 * RATE_HZ, rate

    assert info.returncode == 0, info.stderr
    node = json.loads(info.stdout)
    assert node["alive"] and topics.control("rtc", "set") in node["config"]["serves"] and "loop" in node["state"]

    assert record.returncode == 0, record.stderr
    summary = ghost_cli("info", str(path), "--json", "-")
    assert summary.returncode == 0, summary.stderr
    counted = json.loads(summary.stdout)["topics"]
    assert set(counted) == {topics.wfs_frame, topics.rtc_telemetry} and counted[topics.wfs_frame]["count"] > 100
    cat = ghost_cli("cat", str(path), "-t", topics.wfs_frame, "-n", "3")
    lines = [json.loads(line) for line in cat.stdout.splitlines()]
    assert len(lines) == 3 and all(m["shape"] == [36, 36] and m["schema"] == "foxglove.RawImage" for m in lines)


def test_a_foxglove_client_subscribes_to_the_wfs_frames_and_calls_a_service(live: BenchRun) -> None:
    """``ghost foxglove`` as a process, and a client speaking the Foxglove WebSocket protocol
    (https://github.com/foxglove/foxglove-sdk, ``foxglove.sdk.v1``) with the ``websockets`` library."""
    import base64
    import json as _json
    import struct

    import numpy as np
    from google.protobuf import descriptor_pb2, message_factory
    from websockets.sync.client import connect

    ws_port = bus.free_loopback_port()
    argv = [sys.executable, "-m", "tools.cli.app", "foxglove", "--ws-port", str(ws_port),
            "--port", str(live.cfg.runtime.bus.port), "--root", live.opts.root]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "COLUMNS": "300"})
    topic = f"{live.opts.root}/wfs/frame"
    try:
        assert "Ctrl-C to stop" in proc.stderr.readline()
        with connect(f"ws://127.0.0.1:{ws_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10,
                     max_size=None) as ws:
            channels, services = {}, {}
            deadline = time.monotonic() + 20
            while (topic not in channels or not services) and time.monotonic() < deadline:
                m = _json.loads(ws.recv(timeout=20))
                if m["op"] == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
                elif m["op"] == "advertiseServices":
                    services.update({s["name"]: s for s in m["services"]})
            channel = channels[topic]
            assert (channel["encoding"], channel["schemaName"]) == ("protobuf", "foxglove.RawImage")
            ws.send(_json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": channel["id"]}]}))
            seen: list = []  # what came instead, for the failure message
            deadline = time.monotonic() + 30
            while True:
                assert time.monotonic() < deadline, f"no messageData in 30 s; got {seen[-20:]}"
                m = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(m, bytes) and m[0] == 0x01:  # messageData: subscription, log time, payload
                    subscription, _log_time = struct.unpack_from("<IQ", m, 1)
                    payload = m[13:]
                    break
                seen.append(m[0] if isinstance(m, bytes) else _json.loads(m).get("op"))
            assert subscription == 3
            files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file
            frame = message_factory.GetMessages(files)["foxglove.RawImage"].FromString(payload)
            image = np.frombuffer(frame.data, "<u2").reshape(frame.height, frame.width)
            assert image.shape == (36, 36) and frame.encoding == "mono16" and image.max() > 0
            assert frame.ghost.frame > 0 and frame.ghost.t_publish_ns > 2**60  # exact nanoseconds
            status = services[f"{live.opts.root}/rtc/control/status"]
            ws.send(b"\x02" + struct.pack("<III", status["id"], 7, 4) + b"json" + b"{}")  # serviceCallRequest
            while True:
                m = ws.recv(timeout=30)
                if isinstance(m, bytes) and m[0] == 0x03:  # serviceCallResponse
                    _sid, call, n = struct.unpack_from("<III", m, 1)
                    reply = _json.loads(m[13 + n:])
                    break
                assert not (isinstance(m, str) and _json.loads(m)["op"] == "serviceCallFailure"), m
            assert call == 7 and reply["loop"] in ("open", "closed") and "gain" in reply
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(15) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
