"""A node's memory traced: snapshots per period and at stop, and the site that grew named."""
from __future__ import annotations

import tracemalloc
from pathlib import Path

import pytest

from tools.assembly import memtrace

_kept: list[bytearray] = []


def _leak(n: int) -> None:
    for _ in range(n):
        _kept.append(bytearray(10_000))  # the growing site


def test_the_site_that_grew_is_named_with_its_growth(tmp_path: Path) -> None:
    assert not tracemalloc.is_tracing()
    tracer = memtrace.Tracer("rtc", tmp_path, period_s=3600.0)  # no periodic snapshot in this test
    try:
        tracer.snapshot()
        _leak(50)
        tracer.snapshot()
    finally:
        tracer.stop()
        _kept.clear()
    assert not tracemalloc.is_tracing() and len(tracer.written) == 3
    grew = memtrace.growth(tmp_path, "rtc")
    assert grew is not None and grew["snapshots"] == [tracer.written[0].name, tracer.written[-1].name]
    top = grew["sites"][0]
    assert "test_memtrace.py" in top["where"].split(" < ")[0] and top["count_diff"] >= 50
    assert 450 < top["grew_kb"] < 600  # 50 blocks of 10 kB and their list
    assert grew["traced_growth_mb"] > 0.45
    assert memtrace.growth(tmp_path, "dm") is None  # no snapshots of that node


@pytest.mark.parametrize("value, expected", [("/x", (Path("/x"), 60.0)), ("/x,5", (Path("/x"), 5.0)),
                                             ("/a,b,2.5", (Path("/a,b"), 2.5))])
def test_the_setting_names_a_directory_and_a_period(value: str, expected: tuple[Path, float]) -> None:
    assert memtrace.parse(value) == expected
    assert memtrace.parse(memtrace.env_value(*expected)) == expected


@pytest.mark.parametrize("value", [",5", "/x,0", "/x,soon"])
def test_a_bad_setting_says_why(value: str) -> None:
    with pytest.raises(ValueError, match=memtrace.ENV):
        memtrace.parse(value)
