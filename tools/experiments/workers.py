"""Runs of an experiment fanned out over worker processes, stoppable at once."""
from __future__ import annotations

import multiprocessing
import threading
from collections.abc import Callable, Hashable, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any


def single_threaded() -> None:
    """A worker's BLAS runs one thread (two pools fighting over 2 cores cost 10-100x)."""
    from tools.assembly.blas import blas_threads
    blas_threads(1)


def run_in_workers(calls: Mapping[Hashable, tuple[Callable[..., Any], tuple[Any, ...]]], jobs: int,
                   done: Callable[[Hashable, Any], None], stop: threading.Event | None = None) -> None:
    """Call each ``fn(*args)`` of ``calls`` in ``jobs`` worker processes; ``done(key, result)`` as each ends.

    Workers come from a forkserver, so they inherit none of the caller's threads (a progress bar, BLAS) or
    their locks. When ``stop`` is set, or a call raises, the workers are terminated at once (shutting the
    pool down alone waits for their current runs) and ``RuntimeError("interrupted")`` or the error is raised.
    """
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=single_threaded,
                               mp_context=multiprocessing.get_context("forkserver"))
    pending = {pool.submit(fn, *args): key for key, (fn, args) in calls.items()}
    try:
        while pending:
            finished, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            if stop is not None and stop.is_set():
                raise RuntimeError("interrupted")
            for fut in finished:
                key = pending.pop(fut)
                done(key, fut.result())
    except BaseException:
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
