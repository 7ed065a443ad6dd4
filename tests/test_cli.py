"""The ``ghost`` command line as a user meets it: ``--version``, one exit code per kind of failure, Ctrl-C.

Exit codes (``ghost --help``): 0 ok, 1 runtime error, 2 usage or configuration
error, 3 no bench answered, 130 interrupted. No bench runs here: every "no
bench" case points at a free loopback port.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from rtc.transport import bus

REPO = Path(__file__).resolve().parents[1]


def ghost(*args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli.app", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "COLUMNS": "200"})


def ghost_here(*args: str):
    """The same app in this process (typer's runner: the exit code a process would get, no interpreter start)."""
    from typer.testing import CliRunner

    from tools.cli.app import app

    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200"})


def nowhere() -> list[str]:
    """Options that point a verb at a bench that is not there."""
    return ["--port", str(bus.free_loopback_port()), "--root", f"none{uuid.uuid4().hex[:8]}"]


def test_version_and_the_exit_codes_in_the_help() -> None:
    version = ghost("--version")
    assert version.returncode == 0 and version.stdout.startswith("ghost ") and "commit" in version.stdout
    help_text = ghost("--help")
    assert help_text.returncode == 0
    for code in ("0 ok", "1 runtime error", "2 usage", "3 no bench answered", "130 interrupted"):
        assert code in " ".join(help_text.stdout.split()), code


@pytest.mark.parametrize("args", [["nosuchverb"], ["up", "--duration", "0.1"], ["info", "/nonexistent.mcap"],
                                  ["topic", "hz"], ["status", "--interval", "-1"]])
def test_usage_errors_exit_2(args: list[str]) -> None:
    result = ghost_here(*args)
    assert result.exit_code == 2, (args, result.output)


NO_BENCH_VERBS = (["status", "--interval", "0.2"], ["loop", "open"], ["node", "list"],
                  ["topic", "list", "--window", "0.2"], ["topic", "hz", "wfs/frame", "--duration", "1"],
                  ["node", "info", "rtc"], ["record", "/tmp/never-written.mcap", "--duration", "1"])


def test_no_bench_answered_exits_3_in_every_verb() -> None:
    """Every verb at once, a process each on a port and root of its own: each waits out its own timeout."""
    procs = [(args, subprocess.Popen([sys.executable, "-m", "tools.cli.app", *args, *nowhere()], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "COLUMNS": "200"})) for args in NO_BENCH_VERBS]
    for args, proc in procs:
        output, _ = proc.communicate(timeout=90)
        assert proc.returncode == 3, (args, output)
        assert "bench" in output or "answered" in output or "alive" in output, (args, output)


def test_a_runtime_error_exits_1(tmp_path: Path) -> None:
    from rtc.recording.storage import RecordingWriter

    path = tmp_path / "empty.mcap"  # a valid recording with nothing a report can use
    writer = RecordingWriter(path)
    writer.open()
    writer.close()
    result = ghost_here("report", str(path), "--out", str(tmp_path / "r"))
    assert result.exit_code == 1, result.output


@pytest.mark.parametrize("args", [["topic", "echo", "wfs/frame"], ["topic", "hz", "wfs/frame"]])
def test_ctrl_c_exits_130(args: list[str]) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli.app", *args, *nowhere()], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "COLUMNS": "200"})
    try:
        # the verb says when it listens; a SIGINT before (during the imports) would be Python's own
        first = proc.stderr.readline()
        assert "Ctrl-C to stop" in first, first
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(30) == 130, proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
