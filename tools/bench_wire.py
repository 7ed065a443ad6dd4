"""Benchmark: one-way Zenoh latency of wire samples between two processes.

A child process publishes paced wire samples of each size on loopback; this
process subscribes and measures ``t_receive - t_publish_ns`` at the entry of
the subscriber callback (both stamps are ``time.time_ns()`` on the same host,
so the difference is a true one-way latency). Run as a script it prints JSON::

    python -m tools.bench_wire --sizes 5000 50000 --n 2000
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from rtc import bus, keys, wire

log = logging.getLogger(__name__)

_SPIN_S = 200e-6  # pacing: sleep until this close to the deadline, then spin


def _publisher_main(port: int, root: str, sizes: Sequence[int], n: int, warmup: int,
                    rate_hz: float, priority: str, congestion: str) -> None:
    """Child process: connect, wait for the subscriber, publish paced samples."""
    session = bus.open_session(bus.BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        for size in sizes:
            pub = bus.Publisher.declare(
                session, keys.key("bench", str(size), root=root),
                priority=getattr(zenoh.Priority, priority),
                congestion=getattr(zenoh.CongestionControl, congestion))
            if not pub.wait_matched(10.0):
                log.error("no subscriber for %s", pub.key)
            array = np.zeros(size // 4, dtype=np.float32)
            period_ns = int(1e9 / rate_hz)
            next_ns = time.perf_counter_ns()
            for frame in range(n + warmup):
                sleep_s = (next_ns - time.perf_counter_ns()) / 1e9 - _SPIN_S
                if sleep_s > 0:
                    time.sleep(sleep_s)
                while time.perf_counter_ns() < next_ns:
                    pass
                next_ns += period_ns
                now = time.time_ns()
                pub.put(array, frame, now, now)
            pub.close()
    finally:
        session.close()


def _percentiles(latency_us: np.ndarray) -> dict[str, float]:
    if latency_us.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    p50, p90, p99 = np.percentile(latency_us, [50, 90, 99])
    return {"p50_us": float(p50), "p90_us": float(p90), "p99_us": float(p99),
            "max_us": float(latency_us.max()), "mean_us": float(latency_us.mean())}


def run_wire_bench(sizes: Sequence[int] = (5_000, 50_000), n: int = 2000, *,
                   warmup: int = 100, rate_hz: float = 1000.0, priority: str = "REAL_TIME",
                   congestion: str = "DROP", timeout_s: float = 60.0) -> dict[str, Any]:
    """Measure one-way publish-to-callback latency between two processes.

    Parameters
    ----------
    sizes : sequence of int
        Payload sizes in bytes (float32 arrays of ``size // 4`` elements).
    n : int
        Samples measured per size, after ``warmup`` discarded ones.
    rate_hz : float
        Publication rate (paced, not a throughput flood).
    priority, congestion : str
        ``zenoh.Priority`` and ``zenoh.CongestionControl`` member names.

    Returns
    -------
    dict
        ``{"<size>": {"n", "lost", "p50_us", "p90_us", "p99_us", "max_us", ...}, "config": {...}}``.
    """
    root = f"bench{time.time_ns()}"
    port = bus.free_loopback_port()
    received: dict[int, list[int]] = {size: [] for size in sizes}
    done = threading.Event()
    total = len(sizes) * (n + warmup)
    count = [0]

    def on_sample(size: int):
        def callback(zs: zenoh.Sample) -> None:
            t_recv = time.time_ns()
            att = zs.attachment
            sample = wire.decode(zs.payload.to_bytes(), None if att is None else att.to_bytes())
            if sample.frame >= warmup:
                received[size].append(t_recv - sample.t_publish_ns)
            count[0] += 1
            if count[0] >= total:
                done.set()
        return callback

    session = bus.open_session(bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    subs = [session.declare_subscriber(keys.key("bench", str(s), root=root), on_sample(s))
            for s in sizes]
    child = mp.get_context("spawn").Process(
        target=_publisher_main, args=(port, root, list(sizes), n, warmup, rate_hz, priority, congestion))
    child.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not done.is_set() and child.is_alive() and time.monotonic() < deadline:
            done.wait(0.2)
        done.wait(0.5)
    finally:
        child.join(5.0)
        if child.is_alive():
            child.kill()
            child.join()
        for sub in subs:
            sub.undeclare()
        session.close()
    result: dict[str, Any] = {"config": {"n": n, "warmup": warmup, "rate_hz": rate_hz,
                                         "priority": priority, "congestion": congestion,
                                         "clock": "time.time_ns (wall), same host"}}
    for size in sizes:
        lat_us = np.asarray(received[size], dtype=np.float64) / 1e3
        result[str(size)] = {"n": int(lat_us.size), "lost": n - int(lat_us.size), **_percentiles(lat_us)}
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: run the benchmark and write JSON to stdout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5_000, 50_000])
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--priority", default="REAL_TIME")
    parser.add_argument("--congestion", default="DROP")
    args = parser.parse_args(argv)
    result = run_wire_bench(args.sizes, args.n, rate_hz=args.rate_hz,
                            priority=args.priority, congestion=args.congestion)
    sys.stdout.write(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
