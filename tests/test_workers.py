"""Experiment runs fanned out over worker processes: every result, errors raised, a stop obeyed at once."""
from __future__ import annotations

import math
import threading
import time

import pytest

from tools.assembly.blas import threads_in_use
from tools.experiments.workers import run_in_workers


def test_every_call_reports_its_result_under_its_key() -> None:
    got: dict[int, float] = {}
    run_in_workers({i: (math.sqrt, (float(i * i),)) for i in range(5)}, 2, got.__setitem__)
    assert got == {i: float(i) for i in range(5)}


def test_a_failing_call_raises_its_error() -> None:
    with pytest.raises(ValueError, match="math domain error"):
        run_in_workers({"bad": (math.sqrt, (-1.0,))}, 2, lambda k, v: None)


def test_a_stop_terminates_the_running_workers_at_once() -> None:
    stop = threading.Event()
    threading.Timer(1.0, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="interrupted"):
        run_in_workers({i: (time.sleep, (60.0,)) for i in range(2)}, 2, lambda k, v: None, stop)
    assert time.monotonic() - t0 < 30.0  # the workers' 60 s calls were cut short


def test_a_worker_runs_one_blas_thread_in_numpy_s_and_scipy_s_blas_alike() -> None:
    """The limit is set before the worker imports numpy or scipy: it must still cover the BLAS they load."""
    got: dict[int, dict[str, int]] = {}
    run_in_workers({i: (threads_in_use, ()) for i in range(2)}, 2, got.__setitem__)
    for libs in got.values():
        assert len(libs) >= 2 and set(libs.values()) == {1}, libs  # numpy's OpenBLAS and scipy's
