"""The host-stall watch of the latency bench (tools.benchmarks.stalls): which misses and overruns a stall explains."""
from __future__ import annotations

import time

import numpy as np

from tools.benchmarks.stalls import StallWatch, attribute

P = 200_000  # a 5 kHz period, ns


def _watch_with(stalls: list[tuple[int, int]]) -> StallWatch:
    w = StallWatch(None)
    for i, (start, late) in enumerate(stalls):
        w._starts[i], w._lates[i] = start, late
    w._counts[:] = (1000, len(stalls), sum(late for _s, late in stalls))
    return w


def _rows(frames: list[int], compute_us: dict[int, float] | None = None) -> np.ndarray:
    """rtc/latency rows (frame, exposure, readout, wfs_publish, receive, compute, command, applied) of frames
    exposed every period from t = 0, received 50 us after exposure, computed in 30 us (or ``compute_us``)."""
    rows = []
    for f in frames:
        t = f * P
        c = (compute_us or {}).get(f, 30.0)
        rows.append([f, t, t + 10_000, t + 20_000, t + 50_000, t + 50_000 + int(c * 1000), t + 90_000, t + 120_000])
    return np.array(rows, np.int64)


def test_misses_and_overruns_inside_a_stall_are_its_own_and_the_others_are_the_loops() -> None:
    watch = _watch_with([(100 * P, 3 * P)])  # the loop's CPU held from frame 100's deadline for 3 periods
    frames = [f for f in range(200) if f not in (99, 100, 101, 102, 150)]  # 4 around the stall, 1 far from it
    rows = _rows(frames, compute_us={103: 400.0, 170: 400.0})  # one overrun just after the stall, one not
    out = attribute(watch, rows, P, compute_budget_us=110.0)
    assert out["rows"] == 195
    assert (out["frames_missed_in_stalls"], out["frames_missed_outside_stalls"]) == (4, 1)
    assert (out["compute_overruns_in_stalls"], out["compute_overruns_outside_stalls"]) == (1, 1)
    assert out["handled_fraction_outside_stalls"] == 195 / 196
    assert watch.frames_due(P) == 3
    quiet = attribute(_watch_with([]), rows, P, 110.0)  # no stall: every miss and overrun is the loop's
    assert (quiet["frames_missed_in_stalls"], quiet["frames_missed_outside_stalls"]) == (0, 5)
    assert quiet["compute_overruns_outside_stalls"] == 2


def test_the_watch_wakes_every_period_on_its_cpu_and_stops() -> None:
    watch = StallWatch(None, threshold_us=200.0).start()
    time.sleep(0.5)
    watch.stop()
    d = watch.describe(P)
    assert 400 <= d["wakeups"] <= 520  # a wake-up a millisecond
    assert d["count"] == len(watch.stalls()) and d["frames_due_in_stalls"] >= d["count"]
    assert not watch._thread.is_alive()
