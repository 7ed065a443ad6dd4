"""The live monitor attached as a user attaches it, for ``ghost bench latency --monitor``.

A ``ghost monitor`` process on a free loopback port, subscribed to the bench, and headless
Chromium (Debian's ``/usr/bin/chromium``, as the monitor's page test drives it) showing its page,
so that the page's polling, the monitor's image rendering and the browser all run beside the
loop while it is measured. Both are stopped, and the browser's profile removed, on leaving.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rtc.transport import bus

CHROMIUM = Path("/usr/bin/chromium")
# no network beyond loopback, no sandbox (root), no GPU; the monitor's page test uses them too
CHROME_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--window-size=1300,1100")


class MonitorUnavailable(RuntimeError):
    """The browser is not installed, or the monitor did not start."""


def _stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM to the process (Chromium then ends and reaps its own children), SIGKILL to its group if it hangs."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # whatever of its session is left
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout_s)


@contextlib.contextmanager
def attached_monitor(bus_port: int, root: str, log_dir: Path, timeout_s: float = 30.0) -> Iterator[dict[str, Any]]:
    """``ghost monitor`` and a headless browser on its page for the ``with`` block; yields what was started."""
    if not CHROMIUM.is_file():
        raise MonitorUnavailable(f"{CHROMIUM} is missing (apt-get install chromium; deploy/install-test-deps.sh)")
    port = bus.free_loopback_port()
    url = f"http://127.0.0.1:{port}/"
    log_dir.mkdir(parents=True, exist_ok=True)
    monitor_log = open(log_dir / "monitor.log", "wb")  # noqa: SIM115 - closed below
    monitor = subprocess.Popen([sys.executable, "-m", "tools.cli.app", "monitor", "--http-port", str(port),
                                "--port", str(bus_port), "--root", root],
                               stdout=monitor_log, stderr=subprocess.STDOUT, start_new_session=True)
    profile = tempfile.mkdtemp(prefix="ghost-bench-chromium-")
    browser: subprocess.Popen | None = None
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(url, timeout=2.0) as reply:
                    if reply.status == 200:
                        break
            except OSError:
                pass
            if monitor.poll() is not None or time.monotonic() > deadline:
                raise MonitorUnavailable(f"ghost monitor did not serve {url} (log: {log_dir / 'monitor.log'})")
            time.sleep(0.2)
        browser = subprocess.Popen([str(CHROMIUM), *CHROME_FLAGS, f"--user-data-dir={profile}", url],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(2.0)  # the page loaded and polling
        if browser.poll() is not None:
            raise MonitorUnavailable(f"chromium exited with {browser.returncode} on {url}")
        yield {"page": url, "browser": str(CHROMIUM), "monitor_pid": monitor.pid, "browser_pid": browser.pid}
    finally:
        if browser is not None:
            _stop(browser)
        _stop(monitor)
        monitor_log.close()
        shutil.rmtree(profile, ignore_errors=True)
