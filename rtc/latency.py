"""Latency accounting of the loop: per-frame stamps, per-stage percentiles, budget overruns.

Pure module (no clock, no bus): the RTC node hands in the stamps it has,
in ns since the Unix epoch on one host clock, and asks for statistics.

Stamps of one WFS frame (``STAMPS``)::

    exposure     WFS exposure start             (WFS node, frame header)
    readout      WFS readout end                (WFS node, frame header)
    wfs_publish  WFS frame published            (WFS node, frame header)
    receive      frame received by the RTC      (RTC node)
    compute      commands ready                 (RTC node, "last pixel -> DM voltages")
    command      commands published             (RTC node)
    applied      commands applied by the DM     (DM node, reported on ghost/dm/state)

Stages (``STAGES``) are differences of two stamps, in microseconds. A frame
whose commands are not published (open loop) has no ``command`` and
``applied`` stamps; its stages that need them are left out of the statistics.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

STAMPS = ("exposure", "readout", "wfs_publish", "receive", "compute", "command", "applied")
_COL = {name: i for i, name in enumerate(STAMPS)}
STAGES: dict[str, tuple[str, str]] = {
    "camera": ("exposure", "readout"),
    "wfs_publish": ("readout", "wfs_publish"),
    "transport": ("wfs_publish", "receive"),
    "compute": ("receive", "compute"),
    "publish": ("compute", "command"),
    "dm": ("command", "applied"),
    "frame_to_dm": ("wfs_publish", "applied"),
    "readout_to_dm": ("readout", "applied"),
}
PERCENTILES = (50.0, 99.0, 99.9)
_SLOTS = 4096  # frames whose commands await their applied stamp: the last this many, by frame % _SLOTS



class LatencyBudget(BaseModel):
    """Latency budget of the RTC, in microseconds (COSMIC: 110 us last pixel -> DM voltages).

    ``compute_us`` bounds RTC receive -> commands ready; ``chain_us``, when
    set, bounds WFS frame published -> DM applied. A frame over a budget
    counts as an overrun of that budget.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    compute_us: float = Field(110.0, gt=0.0, description="RTC receive -> commands ready")
    chain_us: float | None = Field(None, gt=0.0, description="WFS frame published -> DM applied")


def stage_us(stamps: np.ndarray, stage: str) -> np.ndarray:
    """Durations (us) of ``stage`` for the rows of ``stamps`` (n, 7) where both stamps are set."""
    a, b = (_COL[s] for s in STAGES[stage])
    ok = (stamps[:, a] > 0) & (stamps[:, b] > 0)
    return (stamps[ok, b] - stamps[ok, a]) / 1e3


def summarise_us(values_us: np.ndarray) -> dict[str, float | int]:
    """n, mean, p50, p99, p99.9 and max of durations in us (NaN-free JSON: None when empty)."""
    if values_us.size == 0:
        return {"n": 0, "mean_us": None, "p50_us": None, "p99_us": None, "p999_us": None, "max_us": None}
    p50, p99, p999 = np.percentile(values_us, PERCENTILES)
    return {"n": int(values_us.size), "mean_us": float(values_us.mean()), "p50_us": float(p50),
            "p99_us": float(p99), "p999_us": float(p999), "max_us": float(values_us.max())}


_STAGE_COLS = np.array([(_COL[a], _COL[b]) for a, b in STAGES.values()], dtype=np.int64)
_QUANTILES = np.array(PERCENTILES) / 100.0


@njit(nogil=True, cache=True)
def _stage_values(stamps: np.ndarray, cols: np.ndarray, values: np.ndarray, counts: np.ndarray) -> None:
    """Per stage ``s`` (row of ``cols``): its durations (us), in row order, into ``values[s, :counts[s]]``; the
    rows where one of its two stamps is unset are left out (as :func:`stage_us`). Compiled, holding no GIL."""
    for s in range(cols.shape[0]):
        a, b = cols[s, 0], cols[s, 1]
        n = 0
        for i in range(stamps.shape[0]):
            if stamps[i, a] > 0 and stamps[i, b] > 0:
                values[s, n] = (stamps[i, b] - stamps[i, a]) / 1e3
                n += 1
        counts[s] = n


def summarise_stamps(stamps: np.ndarray) -> dict[str, dict[str, float | int]]:
    """Per-stage summaries (:func:`summarise_us`) of the rows of ``stamps`` (n, 7), numpy's linear percentiles.

    The RTC's telemetry asks for it ten times a second over the last second of frames, and its status over
    every frame kept (up to 131072). The durations are taken in one compiled pass and sorted by numpy
    (which releases the GIL while it sorts), so the GIL is held for a few dozen small calls, not numpy's
    many calls per stage; numba's own sort took 8.7 times as long over 131072 rows (docs/performance.md).
    """
    stamps = np.ascontiguousarray(stamps, dtype=np.int64)
    values = np.empty((len(STAGES), stamps.shape[0]))
    counts = np.zeros(len(STAGES), np.int64)
    _stage_values(stamps, _STAGE_COLS, values, counts)
    out = {}
    for stage, row, n in zip(STAGES, values, counts.tolist()):
        if n == 0:
            out[stage] = summarise_us(np.zeros(0))
            continue
        v = row[:n]
        v.sort()
        position = _QUANTILES * (n - 1)
        lo = np.floor(position).astype(np.int64)
        hi = np.minimum(lo + 1, n - 1)
        t = position - lo
        d = v[hi] - v[lo]
        p50, p99, p999 = np.where(t >= 0.5, v[hi] - d * (1.0 - t), v[lo] + d * t).tolist()  # numpy's _lerp
        out[stage] = {"n": n, "mean_us": float(v.mean()), "p50_us": p50, "p99_us": p99, "p999_us": p999,
                      "max_us": float(v[-1])}
    return out


@njit(nogil=True, cache=True)
def _record_many(frames: np.ndarray, stamps: np.ndarray, n_recorded: int, log_frames: np.ndarray, t: np.ndarray,
                 slot_frame: np.ndarray, slot_row: np.ndarray, compute_budget_us: float) -> tuple[int, float]:
    """:meth:`LatencyLog.record_many` on its arrays, from row ``n_recorded``: (overruns, worst compute us)."""
    capacity = log_frames.size
    over, worst = 0, 0.0
    for i in range(frames.size):
        row = (n_recorded + i) % capacity
        frame = frames[i]
        log_frames[row] = frame  # a slot still naming this row's old frame no longer matches it
        for c in range(6):
            t[row, c] = stamps[i, c]
        t[row, 6] = 0
        if stamps[i, 5] != 0:  # commands published: they await their applied stamp
            slot = frame % slot_frame.size
            slot_frame[slot] = frame
            slot_row[slot] = row
        compute_us = (stamps[i, 4] - stamps[i, 3]) / 1e3
        worst = max(worst, compute_us)
        if compute_us > compute_budget_us:
            over += 1
    return over, worst


@njit(nogil=True, cache=True)
def _applied_many(frames: np.ndarray, t_applied: np.ndarray, log_frames: np.ndarray, t: np.ndarray,
                  slot_frame: np.ndarray, slot_row: np.ndarray, chain_budget_us: float) -> tuple[int, int, float]:
    """:meth:`LatencyLog.applied_many` on its arrays: (frames known, chain overruns, worst chain us); a
    frame's first stamp counts (its slot is cleared), unknown frames are ignored (``chain_budget_us`` < 0:
    no budget)."""
    known, over, worst = 0, 0, 0.0
    for i in range(frames.size):
        frame = frames[i]
        slot = frame % slot_frame.size
        if slot_frame[slot] != frame:
            continue
        row = slot_row[slot]
        if log_frames[row] != frame:  # the ring has reused the row since
            continue
        slot_frame[slot] = -1
        t[row, 6] = t_applied[i]
        chain_us = (t_applied[i] - t[row, 2]) / 1e3
        worst = max(worst, chain_us)
        known += 1
        if chain_budget_us >= 0 and chain_us > chain_budget_us:
            over += 1
    return known, over, worst


class LatencyLog:
    """Ring buffer of per-frame stamps with budget overrun counters.

    Parameters
    ----------
    budget : LatencyBudget
        Compute and chain budgets (us).
    capacity : int
        Frames kept (the statistics cover at most the last ``capacity`` frames).
    """

    def __init__(self, budget: LatencyBudget = LatencyBudget(), capacity: int = 1 << 17) -> None:
        self.budget = budget
        self.capacity = capacity
        self._frames = np.full(capacity, -1, dtype=np.int64)
        self._t = np.zeros((capacity, len(STAMPS)), dtype=np.int64)
        # the row of a frame whose commands await their applied stamp, at slot frame % _SLOTS (-1: none)
        self._slot_frame = np.full(_SLOTS, -1, dtype=np.int64)
        self._slot_row = np.zeros(_SLOTS, dtype=np.int64)
        self.n_recorded = 0
        self.overruns = {"compute": 0, "chain": 0}
        self.worst_us = {"compute": 0.0, "chain": 0.0}

    def reset(self) -> None:
        """Forget every frame and zero the counters."""
        self._frames[:] = -1
        self._t[:] = 0
        self._slot_frame[:] = -1
        self.n_recorded = 0
        self.overruns = {"compute": 0, "chain": 0}
        self.worst_us = {"compute": 0.0, "chain": 0.0}

    def record(self, frame: int, exposure: int, readout: int, wfs_publish: int, receive: int,
               compute: int, command: int = 0) -> bool:
        """Stamps of one processed frame (``command`` = 0 if none was published); True on overrun."""
        row = self.n_recorded % self.capacity
        self._frames[row] = frame  # a slot still naming this row's old frame no longer matches it
        self._t[row] = (exposure, readout, wfs_publish, receive, compute, command, 0)
        self.n_recorded += 1
        if command:
            slot = frame % _SLOTS
            self._slot_frame[slot] = frame
            self._slot_row[slot] = row
        compute_us = (compute - receive) / 1e3
        self.worst_us["compute"] = max(self.worst_us["compute"], compute_us)
        if compute_us > self.budget.compute_us:
            self.overruns["compute"] += 1
            return True
        return False

    def record_many(self, frames: np.ndarray, stamps: np.ndarray) -> int:
        """:meth:`record` of several frames at once: ``frames`` (n,) int64, ``stamps`` (n, 6) int64 from
        ``exposure`` to ``command``; returns how many were over the compute budget (one compiled pass: the
        RTC calls it from Zenoh's thread for every batch of DM states)."""
        n = frames.size
        if n == 0:
            return 0
        if n > self.capacity:
            frames, stamps = frames[-self.capacity:], stamps[-self.capacity:]
            self.n_recorded += n - self.capacity
            n = self.capacity
        over, worst = _record_many(np.ascontiguousarray(frames, dtype=np.int64),
                                   np.ascontiguousarray(stamps, dtype=np.int64), self.n_recorded, self._frames,
                                   self._t, self._slot_frame, self._slot_row, float(self.budget.compute_us))
        self.n_recorded += n
        self.worst_us["compute"] = max(self.worst_us["compute"], worst)
        self.overruns["compute"] += over
        return over

    def applied_many(self, frames: np.ndarray, t_applied: np.ndarray) -> tuple[int, int]:
        """The DM applied the commands of ``frames`` (int64, >= 0) at ``t_applied``; the first stamp of a frame
        counts, unknown frames are ignored. Returns (frames known, chain overruns among them)."""
        budget = -1.0 if self.budget.chain_us is None else float(self.budget.chain_us)
        known, over, worst = _applied_many(np.ascontiguousarray(frames, dtype=np.int64),
                                           np.ascontiguousarray(t_applied, dtype=np.int64), self._frames, self._t,
                                           self._slot_frame, self._slot_row, budget)
        if known:
            self.worst_us["chain"] = max(self.worst_us["chain"], worst)
            self.overruns["chain"] += over
        return known, over

    def applied(self, frame: int, t_applied: int) -> bool | None:
        """The DM applied the commands of ``frame``; None if unknown, else True on a chain overrun."""
        known, over = self.applied_many(np.array([frame], np.int64), np.array([t_applied], np.int64))
        return None if not known else over > 0

    def rows(self, last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(frames, stamps) of the last ``last`` recorded frames (all kept if None), oldest first."""
        n = min(self.n_recorded, self.capacity)
        if last is not None:
            n = min(n, last)
        end = self.n_recorded % self.capacity
        start = end - n  # negative: the rows wrap around the ring's end (two slices, no index array)
        if start >= 0:
            return self._frames[start:end].copy(), self._t[start:end].copy()
        return (np.concatenate((self._frames[start:], self._frames[:end])),
                np.concatenate((self._t[start:], self._t[:end])))

    def stats(self, last: int | None = None) -> dict[str, dict[str, float | int]]:
        """Per-stage summaries over the last ``last`` frames (see :func:`summarise_us`)."""
        return summarise_stamps(self.rows(last)[1])
