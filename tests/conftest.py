"""Shared fixtures: a private cache directory, one BLAS thread, a small default bench, two bus sessions."""
from __future__ import annotations

import os

import numpy as np
import pytest


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Generated data goes to a per-session cache, never the user's."""
    path = tmp_path_factory.mktemp("ghost-cache")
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
