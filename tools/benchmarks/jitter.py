"""Benchmark: how late this machine wakes a real-time thread (a ``cyclictest`` in Python).

A thread at the loop threads' scheduling (``SCHED_FIFO`` where permitted,
see :mod:`rtc.transport.sched`) sleeps to absolute deadlines one ``period`` apart and
records how late each wake-up is. Nothing else of the bench runs, so what it
measures is the floor the machine itself puts under every latency figure:
the kernel's timer slack, other processes and, on a virtual machine, the
hypervisor taking the virtual CPU away. A wake-up later than one loop period
(2.86 ms at 350 Hz) would cost a 350 Hz loop a frame even if the bench took
no time at all; ``ghost bench latency`` runs a short probe first for that
reason, holding the CPU wake-up latency limit the loop nodes will hold.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np

from rtc.transport import sched


MAX_LATE_EVENTS = 200  # wake-ups later than a loop period listed with their time, at most


def measure_wakeups(seconds: float = 10.0, period_s: float = 1e-3, rt_priority: int = 10,
                    loop_rate_hz: float = 350.0, cpu_latency_us: int = -1,
                    cpu: int | None = None) -> dict[str, Any]:
    """Wake-up lateness of a thread sleeping to deadlines ``period_s`` apart for ``seconds``.

    Parameters
    ----------
    seconds : float
        Length of the probe.
    period_s : float
        Time between deadlines (1 ms, as ``cyclictest``'s default).
    rt_priority : int
        ``SCHED_FIFO`` priority of the probe thread (0: normal priority); falls
        back to the normal priority if the system refuses.
    loop_rate_hz : float
        Rate for ``late_over_loop_period``: wake-ups later than one period of
        a loop at that rate.
    cpu_latency_us : int
        CPU wake-up latency limit held during the probe, as the loop nodes
        hold it (:class:`rtc.transport.sched.CpuLatencyRequest`); -1 leaves the system's.
    cpu : int, optional
        Run the probe on this CPU only (as ``isolate_rtc`` pins the RTC);
        None: wherever the scheduler puts it.

    Returns
    -------
    dict
        ``policy``, ``cpu_latency`` (the limit held), ``wakeups``, lateness
        percentiles ``p50_us``, ``p99_us``, ``p999_us``, ``max_us``, counts
        ``late_over_1ms`` and ``late_over_loop_period`` and the latter's rate
        per second; ``cpus`` the probe ran on; ``late_events``: the wall-clock
        time (ns, as recordings stamp their messages) and lateness of each
        wake-up later than a loop period, at most :data:`MAX_LATE_EVENTS`, to
        set beside the gaps of a recording made meanwhile.
    """
    if seconds <= 0 or period_s <= 0:
        raise ValueError("seconds and period_s must be > 0")
    if cpu is not None and cpu not in sched.affinity():
        raise ValueError(f"CPU {cpu} is not one this process may use ({sched.cpus()})")
    result: dict[str, Any] = {}

    def probe() -> None:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})  # this thread only
        sched.set_realtime(rt_priority)
        result["policy"] = sched.policy()
        result["cpus"] = sched.cpus()
        result["wall_minus_monotonic_ns"] = time.time_ns() - time.monotonic_ns()
        n = max(1, int(seconds / period_s))
        late = np.empty(n, dtype=np.int64)
        deadline = time.monotonic_ns()
        step = int(period_s * 1e9)
        for i in range(n):
            deadline += step
            delay = deadline - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            late[i] = time.monotonic_ns() - deadline
        result["late_ns"] = late
        result["first_deadline_ns"] = deadline - (n - 1) * step

    with sched.CpuLatencyRequest(cpu_latency_us) as request:
        held = request.describe()
        thread = threading.Thread(target=probe, name="jitter probe", daemon=True)
        thread.start()
        thread.join()
    if "late_ns" not in result:
        raise RuntimeError("the jitter probe thread failed (see the traceback above)")
    late_us = np.maximum(result.pop("late_ns"), 0) / 1e3
    loop_period_us = 1e6 / loop_rate_hz
    step = int(period_s * 1e9)
    t0_wall = result["first_deadline_ns"] + result["wall_minus_monotonic_ns"]
    stalls = np.flatnonzero(late_us > loop_period_us)[:MAX_LATE_EVENTS]
    late_events = [{"t_ns": int(t0_wall + i * step), "late_us": float(late_us[i])} for i in stalls]
    p50, p99, p999 = np.percentile(late_us, [50, 99, 99.9])
    over_1ms = int(np.count_nonzero(late_us > 1000.0))
    over_period = int(np.count_nonzero(late_us > loop_period_us))
    return {"policy": result["policy"], "cpu_latency": held,
            "seconds": seconds, "period_us": period_s * 1e6,
            "wakeups": int(late_us.size), "p50_us": float(p50), "p99_us": float(p99), "p999_us": float(p999),
            "max_us": float(late_us.max()), "late_over_1ms": over_1ms, "loop_rate_hz": loop_rate_hz,
            "late_over_loop_period": over_period, "late_over_loop_period_per_s": over_period / seconds,
            "cpus": result["cpus"], "late_events": late_events}
