"""Host stalls while the bench runs: a watch on the loop's CPU, so that what the machine took is counted apart.

On a virtual machine the host takes a virtual CPU away now and then, for
milliseconds (the wake-up probe of :mod:`tools.benchmarks.jitter`, run with no
node, sees several a second later than a 350 Hz period in some hours). A
stall costs the loop frames, and makes the stages it falls in overrun their
budget, however little the bench itself takes. :class:`StallWatch` runs,
through the measured window, a compiled thread holding no GIL at the top
``SCHED_FIFO`` priority, on the CPU the loop's critical threads run on, that
sleeps to deadlines :data:`PERIOD_NS` apart on the wall clock and notes every
wake-up later than a threshold. Nothing of the bench can hold such a thread
up, so each of those is the host's (or the kernel's) and so is the frames'
delay at that moment: the latency bench reports them (``host_stalls``), the
frames that fell due inside them, and the loop's figures outside them.

It costs the loop's CPU one short wake-up per period (1 kHz). It sees every
stall longer than a period, and a shorter one only if one of its wake-ups
falls in it: a compute overrun "outside stalls" may still be a short one.
"""
from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from numba import njit

from rtc.transport import native, sched

PERIOD_NS = 1_000_000
THRESHOLD_US = 200.0  # a wake-up this late is a stall: one 5 kHz period
PRIORITY = 99
MAX_EVENTS = 4096


@njit(nogil=True, cache=True)
def _watch(stop: np.ndarray, period_ns: int, threshold_ns: int, starts: np.ndarray, lates: np.ndarray,
           counts: np.ndarray, ts: np.ndarray, sleep_ts: np.ndarray) -> None:
    """Until ``stop[0]``: sleep to each deadline, note (deadline, lateness) of each wake-up later than
    ``threshold_ns`` (the first ``len(starts)``; ``counts``: wake-ups, stalls, ns stalled); after a stall
    longer than a period the next deadline is a period after the wake-up."""
    deadline = native.now_ns(ts) + period_ns
    while stop[0] == 0:
        native.sleep_until(deadline, sleep_ts)
        now = native.now_ns(ts)
        late = now - deadline
        counts[0] += 1
        if late > threshold_ns:
            i = counts[1]
            if i < starts.size:
                starts[i] = deadline
                lates[i] = late
            counts[1] += 1
            counts[2] += late
        deadline += period_ns
        if deadline <= now:
            deadline = now + period_ns


class StallWatch:
    """The watch thread (see the module docstring), from :meth:`start` to :meth:`stop`.

    Parameters
    ----------
    cpu : int, optional
        The CPU to watch (the loop's: ``sched.chosen_cpu``); None: wherever the scheduler puts it.
    threshold_us : float
        A wake-up later than this is a stall.
    """

    def __init__(self, cpu: int | None, threshold_us: float = THRESHOLD_US, period_ns: int = PERIOD_NS) -> None:
        self.cpu, self.threshold_us, self.period_ns = cpu, threshold_us, period_ns
        self._stop = np.zeros(1, np.int64)
        self._starts = np.zeros(MAX_EVENTS, np.int64)
        self._lates = np.zeros(MAX_EVENTS, np.int64)
        self._counts = np.zeros(3, np.int64)
        self.policy = "not started"
        self._thread: threading.Thread | None = None
        self._t0_ns = self._t1_ns = 0

    def start(self) -> StallWatch:
        ts = np.zeros(2, np.int64)
        _watch(np.ones(1, np.int64), self.period_ns, 0, self._starts[:0], self._lates[:0], np.zeros(3, np.int64),
               ts, np.zeros(2, np.int64))  # compiled (or loaded) before the window starts: returns at once
        ready = threading.Event()

        def run() -> None:
            sched.set_realtime(PRIORITY)
            if self.cpu is not None:
                sched.pin_thread({self.cpu})
            self.policy = f"{sched.policy()} on CPU {sched.cpus()}"
            ready.set()
            _watch(self._stop, self.period_ns, int(self.threshold_us * 1000), self._starts, self._lates,
                   self._counts, np.zeros(2, np.int64), np.zeros(2, np.int64))

        self._t0_ns = time.time_ns()
        self._thread = threading.Thread(target=run, name="stall watch", daemon=True)
        self._thread.start()
        ready.wait(2.0)
        return self

    def stop(self) -> None:
        self._stop[0] = 1
        if self._thread is not None:
            self._thread.join(2.0)
        self._t1_ns = time.time_ns()

    def stalls(self) -> list[tuple[int, int]]:
        """(deadline, lateness) in ns of each stall noted, oldest first."""
        n = min(int(self._counts[1]), MAX_EVENTS)
        return list(zip(self._starts[:n].tolist(), self._lates[:n].tolist()))

    def frames_due(self, loop_period_ns: int) -> int:
        """Loop frames whose deadlines fell inside a stall (a stall of ``d`` holds up ``ceil(d / period)``
        of them): frames the loop could not have handled in time, whatever it takes itself."""
        return int(sum(-(-late // loop_period_ns) for _t, late in self.stalls()))

    def in_stall(self, t_ns: np.ndarray, margin_ns: int) -> np.ndarray:
        """For each wall-clock time, whether it lies in a stall or within ``margin_ns`` after its end."""
        t_ns = np.asarray(t_ns, np.int64)
        hit = np.zeros(t_ns.shape, bool)
        for start, late in self.stalls():
            hit |= (t_ns >= start) & (t_ns <= start + late + margin_ns)
        return hit

    def describe(self, loop_period_ns: int) -> dict[str, Any]:
        stalls = self.stalls()
        seconds = max(1e-9, (self._t1_ns - self._t0_ns) / 1e9)
        lates_us = [late / 1e3 for _t, late in stalls]
        return {"watch": self.policy, "threshold_us": self.threshold_us, "period_us": self.period_ns / 1e3,
                "wakeups": int(self._counts[0]), "count": int(self._counts[1]),
                "per_s": int(self._counts[1]) / seconds, "longest_us": max(lates_us, default=0.0),
                "stalled_ms": int(self._counts[2]) / 1e6, "frames_due_in_stalls": self.frames_due(loop_period_ns),
                "longest": sorted(({"t_ns": t, "late_us": late / 1e3} for t, late in stalls),
                                  key=lambda e: -e["late_us"])[:10]}


def attribute(watch: StallWatch, rows: np.ndarray, period_ns: int, compute_budget_us: float) -> dict[str, Any]:
    """The loop's misses and compute overruns in the rows of ``rtc/latency`` (columns ``frame`` then
    ``rtc.latency.STAMPS``), split by whether a stall of ``watch`` explains them.

    A frame counter missing between two rows is a frame not handled (never exposed, or missed by the RTC);
    it falls due a period per count after the row before it, and is a stall's if that is within two periods
    of one (the frame before a stall is superseded by the one the stall held up). An overrun is a stall's if
    a stall overlaps its frame's compute stage or the period before it."""
    rows = np.asarray(rows, np.int64).reshape(-1, 8)
    rows = rows[np.argsort(rows[:, 0], kind="stable")] if rows.size else rows
    out: dict[str, Any] = {"rows": int(rows.shape[0])}
    if rows.shape[0] < 2:
        return out
    frames, exposure, receive, compute = rows[:, 0], rows[:, 1], rows[:, 4], rows[:, 5]
    gaps = np.diff(frames) - 1
    at = np.flatnonzero(gaps > 0)
    due = np.concatenate([exposure[i] + period_ns * np.arange(1, gaps[i] + 1) for i in at]) if at.size else \
        np.zeros(0, np.int64)
    missed_in = int(watch.in_stall(due + 2 * period_ns, 4 * period_ns).sum()) if due.size else 0
    compute_us = (compute - receive) / 1e3
    over = np.flatnonzero(compute_us > compute_budget_us)
    over_in = 0
    for i in over:
        lo, hi = receive[i] - period_ns, compute[i]
        if any(start <= hi and start + late >= lo for start, late in watch.stalls()):
            over_in += 1
    handled = int(rows.shape[0])
    return {**out, "frames_missed_in_stalls": missed_in, "frames_missed_outside_stalls": int(due.size) - missed_in,
            "compute_overruns_in_stalls": over_in, "compute_overruns_outside_stalls": int(over.size) - over_in,
            "handled_fraction_outside_stalls": handled / max(1, handled + int(due.size) - missed_in)}
