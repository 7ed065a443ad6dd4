"""``ghost bench soak``, short (CI's run): the bench closed, one row per interval, memory per node.

The one-hour figures are in docs/performance.md; this checks that the soak
runs, measures every node and interval, and that nothing restarts in it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

from rtc.transport import bus
from tools.assembly import memtrace
from tools.benchmarks.soak import summarise

REPO = Path(__file__).resolve().parents[1]
SMALL = """
[turbulence]
n_act = 16
n_modes = 120
seeing_arcsec = 0.3
[loop]
gain = 0.3
[runtime]
cube_seconds = 0.5
"""


def test_a_short_soak_reports_every_interval_and_node(tmp_path: Path) -> None:
    """With ``--trace-memory``: every Python node writes tracemalloc snapshots, and the result compares them."""
    config = tmp_path / "small.toml"
    config.write_text(SMALL)
    traces = tmp_path / "traces"
    argv = [sys.executable, "-m", "tools.cli.app", "bench", "soak", "--duration", "6", "--interval", "2",
            "--rate", "100", "--config", str(config), "--port", str(bus.free_loopback_port()),
            "--root", f"soak{uuid.uuid4().hex[:8]}", "--rows", str(tmp_path / "rows.jsonl"),
            "--trace-memory", str(traces), "--json", "-"]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    rows = out["rows"]
    assert len(rows) == 3 and [r["t_s"] for r in rows] == sorted(r["t_s"] for r in rows)
    nodes = {"recorder", "dm", "slm", "wfs", "sci", "rtc"} - {"recorder"}  # no --record: no recorder
    for r in rows:
        assert nodes <= set(r["rss_mb"]) and all(r["rss_mb"][n] > 10 for n in nodes), r["rss_mb"]
        # the loop ran in every interval; how much of it is load (six traced nodes on two cores), not asserted
        assert r["frames"] > 0 and r["compute_us"]["p50_us"] is not None
        assert 0 < r["counted_s"] <= 2 + 2, r  # the RTC's counting window: reset to status, inside an interval
        # a node busy writing its tracemalloc snapshot may not answer its state in time: None in that row
        assert all(r["malloc_trim"][n] is None or r["malloc_trim"][n]["period_s"] == 10.0 for n in nodes)
    kept = [json.loads(line) for line in (tmp_path / "rows.jsonl").read_text().splitlines()]
    assert kept == json.loads(json.dumps(rows))  # each row on disk as it was measured
    summary = out["summary"]
    assert summary["intervals"] == 3 and summary["restarts"] == {}
    assert summary["handled_min"] == min(r["frames"] / (100 * r["counted_s"]) for r in rows)
    assert set(summary["rss_growth_mb_after_warmup"]) >= nodes
    assert all(any(r["malloc_trim"][n] for r in rows) for n in nodes), [r["malloc_trim"] for r in rows]
    for node in nodes:
        traced = out["traced"][node]
        assert traced is not None, (node, sorted(p.name for p in traces.iterdir()))
        assert all(name.startswith(f"{node}.{traced['pid']}-") for name in traced["snapshots"])
        assert isinstance(traced["traced_growth_mb"], float)
        assert all(s["where"] and s["grew_kb"] > 0 for s in traced["sites"])
    assert memtrace.ENV not in os.environ  # the soak left the caller's environment as it was


def test_handled_is_counted_over_the_rtc_s_own_window() -> None:
    """A row whose reset-to-status window was cut short by slow state queries is not read as dropped frames."""
    row = {"t_s": 4.0, "loop": "closed", "frames": 200, "counted_s": 2.0, "compute_us": {"p99_us": 100.0},
           "rss_mb": {"rtc": 50.0}, "restarts": {"rtc": 0}, "dm_watchdog": 0}
    old = {**row, "t_s": 8.0, "frames": 380}
    del old["counted_s"]  # a row written before the RTC reported its window: the nominal interval
    summary = summarise([row, old], rate_hz=100.0, interval_s=4.0)
    assert summary["handled_min"] == 0.95 and summary["handled_mean"] == (1.0 + 0.95) / 2
