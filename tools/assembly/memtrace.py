"""Where a node's memory goes: ``tracemalloc`` snapshots taken while it runs, and what grew between them.

A node started with ``GHOST_TRACEMALLOC=DIR`` (or ``DIR,PERIOD_S``; ``ghost bench
soak --trace-memory DIR`` sets it for every node) traces its Python
allocations, numpy's arrays among them, and writes ``DIR/<node>.<pid>-<k>.tmsnap``
every period (default 60 s) and once more when it stops (a restarted node is
another pid). :func:`growth`
compares a node's first snapshot with its last: the allocation sites that grew
most, and how much the traced total grew. When the resident memory grows and
the traced total does not, the growth is outside Python's allocations (the
allocator's arenas, Zenoh's Rust side).

Tracing costs every allocation a lookup, and a snapshot holds the GIL while it
is taken: a traced node is slower, so use it to find a leak, not to time one.
"""
from __future__ import annotations

import os
import threading
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

ENV = "GHOST_TRACEMALLOC"
DEFAULT_PERIOD_S = 60.0
FRAMES = 4  # frames of traceback per allocation: enough to name the caller of a library's allocation
SUFFIX = ".tmsnap"


def env_value(directory: Path, period_s: float) -> str:
    """The ``GHOST_TRACEMALLOC`` value that traces into ``directory`` every ``period_s``."""
    return f"{directory},{period_s:g}"


def parse(value: str) -> tuple[Path, float]:
    """``DIR`` or ``DIR,PERIOD_S`` -> (directory, period); ValueError with the reason if it is neither."""
    directory, sep, period = value.rpartition(",") if "," in value else (value, "", "")
    try:
        period_s = float(period) if sep else DEFAULT_PERIOD_S
    except ValueError:
        raise ValueError(f"{ENV}={value!r}: the period after the comma is not a number") from None
    if not directory or period_s <= 0:
        raise ValueError(f"{ENV}={value!r}: needs a directory and a positive period (DIR or DIR,PERIOD_S)")
    return Path(directory), period_s


class Tracer:
    """Traces this process's allocations and writes a snapshot every ``period_s`` and at :meth:`stop`."""

    def __init__(self, name: str, directory: Path, period_s: float) -> None:
        self.name, self.directory, self.period_s = name, directory, period_s
        self.written: list[Path] = []
        self._stop = threading.Event()
        directory.mkdir(parents=True, exist_ok=True)
        tracemalloc.start(FRAMES)
        self._thread = threading.Thread(target=self._run, name=f"{name}-tracemalloc", daemon=True)
        self._thread.start()

    def snapshot(self) -> Path:
        path = self.directory / f"{self.name}.{os.getpid()}-{len(self.written):04d}{SUFFIX}"
        snap = tracemalloc.take_snapshot().filter_traces((tracemalloc.Filter(False, tracemalloc.__file__),))
        snap.dump(str(path))
        self.written.append(path)
        return path

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.snapshot()

    def stop(self) -> None:
        """The last snapshot, then tracing off."""
        self._stop.set()
        self._thread.join()
        self.snapshot()
        tracemalloc.stop()


def check_env() -> None:
    """Raise ``ValueError`` (malformed) or ``OSError`` (no directory can be made) if ``GHOST_TRACEMALLOC`` is
    set and cannot be traced into: before the node starts, where :func:`start_from_env` starts tracing later."""
    value = os.environ.get(ENV)
    if value:
        parse(value)[0].mkdir(parents=True, exist_ok=True)


def start_from_env(name: str) -> Tracer | None:
    """A :class:`Tracer` for node ``name`` if ``GHOST_TRACEMALLOC`` asks for one."""
    value = os.environ.get(ENV)
    if not value:
        return None
    directory, period_s = parse(value)
    return Tracer(name, directory, period_s)


@dataclass(frozen=True)
class Site:
    """One allocation site's growth between two snapshots."""

    where: str  # file:line of the allocation, innermost frame first
    grew_kb: float
    count_diff: int


def growth(directory: Path, name: str, top: int = 8, first: int = 0) -> dict[str, object] | None:
    """Node ``name``'s traced growth from its snapshot ``first`` (0: after one period, the warm-up) to its last.

    Of a node that restarted, the process that wrote the most snapshots. None if it wrote fewer than two
    from ``first`` on.
    """
    by_pid: dict[str, list[Path]] = {}
    for path in sorted(directory.glob(f"{name}.*{SUFFIX}")):
        by_pid.setdefault(path.name[len(name) + 1:].partition("-")[0], []).append(path)
    if not by_pid:
        return None
    pid, paths = max(by_pid.items(), key=lambda kv: len(kv[1]))
    paths = paths[first:]
    if len(paths) < 2:
        return None
    a, b = tracemalloc.Snapshot.load(str(paths[0])), tracemalloc.Snapshot.load(str(paths[-1]))
    stats = b.compare_to(a, "traceback")
    total = sum(t.size for t in b.traces) - sum(t.size for t in a.traces)
    sites = [Site(" < ".join(f"{Path(f.filename).name}:{f.lineno}" for f in reversed(list(s.traceback))),
                  round(s.size_diff / 1024, 1), s.count_diff)
             for s in sorted(stats, key=lambda s: -s.size_diff)[:top] if s.size_diff > 0]
    return {"pid": int(pid), "snapshots": [p.name for p in (paths[0], paths[-1])],
            "traced_growth_mb": round(total / 2**20, 3), "sites": [vars(s) for s in sites]}
