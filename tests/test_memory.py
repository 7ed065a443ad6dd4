"""Freed heap memory handed back to the system: every call timed and counted, a period honoured."""
from __future__ import annotations

import time

import numpy as np
import pytest

from rtc.transport import memory

pytestmark = pytest.mark.skipif(not memory.available(), reason="needs glibc's malloc_trim")


def rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def test_a_trim_returns_what_was_freed_to_the_system() -> None:
    """Blocks freed between live ones stay resident (glibc trims only the heap's top) until a trim."""
    trimmer = memory.Trimmer(0.0)  # no thread: called by hand
    trimmer.trim()
    blocks = [np.ones(4096) for _ in range(4000)]  # 32 kB each, below the mmap threshold: in the heap
    before = rss_kb()
    del blocks[::2]  # 64 MB freed, each block between two live ones
    kept = rss_kb()
    assert trimmer.trim()
    after = rss_kb()
    assert before - kept < 16_000 and kept - after > 48_000, (before, kept, after)
    d = trimmer.describe()
    assert d["calls"] == 2 and d["released"] >= 1 and d["worst_us"] > 0
    del blocks


def test_a_trimmer_calls_every_period_until_closed() -> None:
    trimmer = memory.Trimmer(0.05, "test")
    time.sleep(0.5)
    trimmer.close()
    calls = trimmer.calls
    assert 3 <= calls <= 11, calls
    time.sleep(0.2)
    assert trimmer.calls == calls
