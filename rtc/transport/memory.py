"""A node's freed heap memory handed back to the system, now and then (glibc's ``malloc_trim``).

glibc keeps memory that a process freed for its next allocations: in the
main heap above its top chunk, and in the per-thread arenas that Zenoh's
threads and the node's own allocate from. So a burst of queued samples, for
example while the machine is slow, leaves the resident memory at its
high-water mark long after the samples are gone, and a soak counts it as
growth (docs/performance.md). ``malloc_trim(0)`` returns the free pages of
every arena (``MADV_DONTNEED``); the next burst faults them in again. It
takes each arena's lock in turn, so a thread allocating meanwhile waits:
:class:`Trimmer` times every call.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time
from typing import Any


def _malloc_trim() -> Any:
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim  # CDLL: the GIL is released during the call
    except (OSError, AttributeError, TypeError):
        return None  # not glibc: nothing to trim with
    fn.argtypes, fn.restype = (ctypes.c_size_t,), ctypes.c_int
    return fn


_TRIM = _malloc_trim()


def available() -> bool:
    return _TRIM is not None


class Trimmer:
    """Calls ``malloc_trim(0)`` every ``period_s`` on a thread of its own until :meth:`close`."""

    def __init__(self, period_s: float, name: str = "node") -> None:
        self.period_s = period_s
        self.calls = 0
        self.released = 0  # calls that returned memory
        self.worst_us = 0.0
        self.total_us = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{name}-malloc-trim", daemon=True)
        if _TRIM is not None and period_s > 0:
            self._thread.start()

    def trim(self) -> bool:
        """One call; True if it returned memory to the system."""
        if _TRIM is None:
            return False
        t0 = time.perf_counter()
        released = bool(_TRIM(0))
        dt_us = (time.perf_counter() - t0) * 1e6
        self.calls += 1
        self.released += released
        self.total_us += dt_us
        self.worst_us = max(self.worst_us, dt_us)
        return released

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.trim()

    def describe(self) -> dict[str, Any]:
        return {"period_s": self.period_s if _TRIM is not None else 0.0, "calls": self.calls,
                "released": self.released, "worst_us": round(self.worst_us, 1),
                "mean_us": round(self.total_us / self.calls, 1) if self.calls else None}

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
