"""Shared fixtures: a private cache directory, one BLAS thread, a small default bench, two bus sessions."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

# Files whose tests may run two at a time, each in a process of its own (`make test` runs them first under
# pytest-xdist, then everything else one test at a time): no node processes, sockets, Zenoh sessions,
# real-time threads or timing in them. A file not listed runs alone, so a new test is safe by default.
PARALLEL = frozenset({
    "test_calibration.py", "test_campaigns.py", "test_docs.py", "test_experiment.py", "test_first_stage.py",
    "test_fuzz.py", "test_kernels.py", "test_laws.py", "test_layers.py", "test_memtrace.py", "test_optics.py",
    "test_optics_crosscheck.py", "test_reconstructors.py", "test_recording_batches.py", "test_report.py",
    "test_rtc.py", "test_truth.py", "test_zwfs_loop_physics.py",
})


def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.name in PARALLEL:
            item.add_marker(pytest.mark.parallel)


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Generated data goes to a cache of the test run, never the user's: ``GHOST_TEST_CACHE_DIR`` (which
    ``make test`` sets for both of its passes), else one per session (shared by pytest-xdist's workers; the
    cache's writes are atomic)."""
    shared = os.environ.get("GHOST_TEST_CACHE_DIR")
    if shared:
        path = Path(shared)
    elif os.environ.get("PYTEST_XDIST_WORKER"):
        path = tmp_path_factory.getbasetemp().parent / "ghost-cache"
    else:
        path = tmp_path_factory.mktemp("ghost-cache")
    path.mkdir(parents=True, exist_ok=True)
    old = os.environ.get("GHOST_CACHE_DIR")
    os.environ["GHOST_CACHE_DIR"] = str(path)
    from tools.assembly.blas import blas_threads

    with blas_threads(1):
        yield path
    if old is None:
        os.environ.pop("GHOST_CACHE_DIR", None)
    else:
        os.environ["GHOST_CACHE_DIR"] = old


@pytest.fixture()
def sessions():
    """Two Zenoh sessions on loopback, the second connected to the first."""
    from rtc.transport import bus

    port = bus.free_loopback_port()
    a = bus.open_session(bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    b = bus.open_session(bus.BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
    yield a, b
    b.close()
    a.close()


@pytest.fixture(scope="session")
def default_config():
    from tools.assembly.config import BenchConfig

    return BenchConfig()


@pytest.fixture(scope="session")
def static_bench(default_config):
    """The default bench with a flat SLM (zero residual cube)."""
    from tools.assembly.build import build_bench

    n = default_config.wfs.n_pix_prop
    return build_bench(default_config, np.zeros((2, n, n), np.float32))


@pytest.fixture(scope="session")
def calibration(default_config, static_bench):
    from tools.assembly.build import calibrate

    return calibrate(default_config, static_bench)
