"""On-disk cache of generated data (residual cubes, KL bases, calibrations).

Entries are keyed by a hash of the parameters that made them plus a format
version, so a change of parameters or of the generating code's version never
reuses a stale entry. The directory is ``$GHOST_CACHE_DIR``, else
``$XDG_CACHE_HOME/ghost``, else ``~/.cache/ghost``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tools.assembly.blas import blas_threads

log = logging.getLogger(__name__)

CACHE_VERSION = 1


def cache_dir() -> Path:
    env = os.environ.get("GHOST_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ghost"


def cache_key(kind: str, params: dict) -> str:
    blob = json.dumps({"kind": kind, "v": CACHE_VERSION, **params}, sort_keys=True, default=str)
    return f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def cached_arrays(kind: str, params: dict, make: Callable[[], dict[str, np.ndarray]],
                  use_cache: bool = True) -> dict[str, np.ndarray]:
    """Load the arrays for (kind, params) from the cache, or make and store them.

    Writes are atomic (temporary file then rename), so concurrent runs never
    read a half-written entry.
    """
    if not use_cache:
        with blas_threads(1):
            return make()
    root = cache_dir()
    key = cache_key(kind, params)
    path = root / f"{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as data:
                log.debug("cache hit %s", path)
                return {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            log.warning("cache entry %s unreadable (%s); rebuilding", path, exc)
    # one BLAS thread, whatever the caller's setting: an entry must not depend on it (a calibration's
    # Poisson draws follow its expected images, and a summation order that moves one by 1e-16 can
    # change which numbers a draw consumes, so two threads gave another, equally valid, calibration)
    with blas_threads(1):
        arrays = make()
    root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=root, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)
    (root / f"{key}.json").write_text(json.dumps({"kind": kind, **params}, indent=1, default=str))
    return arrays
