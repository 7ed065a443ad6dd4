"""The floor under the real-time figures, measured in the same run (``ghost bench latency``).

Three figures that the bench cannot beat on this machine, whatever its code:

* ``cold_mvm``: pyRTC's bare leaky-integrator kernel (``rtc.kernels.bare_leaky_integrator``, the
  BLAS MVM of the default bench's command-matrix shape, then the leak) with the thread asleep one
  350 Hz period between calls, so that the matrix is out of the caches as in a paced RTC that
  does not busy-wait;
* ``link_hop``: one local-link datagram between two idle processes (half the round trip of an echo
  through ``rtc.transport.local_link``, at 1 kHz);
* the machine's wake-up jitter (``tools.benchmarks.jitter``), already in ``machine_jitter``.

:func:`ratios` turns a rate's latency figures into multiples of these, so that the numbers read the
same on a faster or a slower machine.
"""
from __future__ import annotations

import multiprocessing
import os
import time
from typing import Any

import numpy as np

from rtc import kernels
from rtc.transport.local_link import LinkReceiver, LinkSender
from tools.assembly.blas import blas_threads

SHAPE = (492, 1018)  # the default bench: actuators x valid pixels
COLD_PAUSE_S = 1.0 / 350.0


def _percentiles(samples_us: np.ndarray) -> dict[str, float]:
    return {"p50_us": float(np.percentile(samples_us, 50)), "p99_us": float(np.percentile(samples_us, 99)),
            "n": int(samples_us.size)}


def cold_mvm(n: int = 400, shape: tuple[int, int] = SHAPE, pause_s: float = COLD_PAUSE_S) -> dict[str, Any]:
    """The bare MVM + leak kernel, ``pause_s`` asleep before each call (cold caches)."""
    rng = np.random.default_rng(0)
    m = rng.normal(0, 1e-3, shape).astype(np.float32)
    v = rng.random(shape[1], dtype=np.float32)
    u, y = np.zeros(shape[0], np.float32), np.zeros(shape[0], np.float32)
    blas_threads(1)  # numba's np.dot is SciPy's BLAS: one thread, as pyRTC runs it
    kernels.bare_leaky_integrator(v, m, u, y, 0.99)  # compiled
    out = np.empty(n)
    for i in range(n):
        time.sleep(pause_s)
        t = time.perf_counter_ns()
        kernels.bare_leaky_integrator(v, m, u, y, 0.99)
        out[i] = (time.perf_counter_ns() - t) / 1e3
    return {**_percentiles(out), "shape": list(shape), "pause_s": pause_s}


def _echo(address: bytes, back: bytes, ready, n: int) -> None:
    rx = LinkReceiver(address, timeout_s=5.0)
    tx = LinkSender(back)
    ready.set()
    for _ in range(n):
        got = rx.recv()
        if got is None:
            break
        tx.send(got[:64], got[64:])
    rx.close()
    tx.close()


def link_hop(n: int = 1000, payload_bytes: int = 2592, period_s: float = 1e-3) -> dict[str, Any]:
    """One-way time of a local-link datagram (a WFS frame's size) between two idle processes: RTT / 2."""
    tag = f"floor-{os.getpid()}-{time.monotonic_ns()}"
    there, back = (b"\0ghost-floor:" + tag.encode() + suffix for suffix in (b":a", b":b"))
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    rx = LinkReceiver(back, timeout_s=2.0)
    child = ctx.Process(target=_echo, args=(there, back, ready, n + 20), daemon=True)
    child.start()
    try:
        if not ready.wait(30.0):
            raise RuntimeError("the echo process did not start")
        tx = LinkSender(there)
        header, payload = bytes(64), bytes(payload_bytes)
        out = np.empty(n)
        for i in range(n + 20):
            time.sleep(period_s)
            t = time.perf_counter_ns()
            if not tx.send(header, payload) or rx.recv() is None:
                raise RuntimeError("the link echo lost a datagram")
            if i >= 20:
                out[i - 20] = (time.perf_counter_ns() - t) / 2e3
        tx.close()
    finally:
        rx.close()
        child.join(5.0)
        if child.is_alive():
            child.kill()
    return {**_percentiles(out), "payload_bytes": payload_bytes, "period_s": period_s}


def measure_floor() -> dict[str, Any]:
    """Both figures, one after the other, with nothing of the bench running."""
    return {"cold_mvm": cold_mvm(), "link_hop": link_hop()}


def ratios(rate: dict[str, Any], floor: dict[str, Any]) -> dict[str, float | None]:
    """A rate's compute and frame -> DM percentiles over the floor's.

    ``compute`` against the cold bare kernel; ``frame_to_dm`` against the shortest chain of the
    loop: two link hops (frame to the RTC, command to the DM) and the cold kernel.
    """
    lat = rate.get("latency") or {}
    mvm, hop = floor["cold_mvm"], floor["link_hop"]
    out: dict[str, float | None] = {}
    for q in ("p50", "p99"):
        chain = 2 * hop[f"{q}_us"] + mvm[f"{q}_us"]
        c = (lat.get("compute") or {}).get(f"{q}_us")
        d = (lat.get("frame_to_dm") or {}).get(f"{q}_us")
        out[f"compute_{q}_over_cold_mvm"] = c / mvm[f"{q}_us"] if c is not None else None
        out[f"frame_to_dm_{q}_over_chain_floor"] = d / chain if d is not None else None
    return out
