"""The DM's watchdog and the RTC's DM-silence test time a silence of the DM, not a delay of their own thread.

Both run on ordinary threads that need the GIL. At 5 kHz the DM's watchdog,
held up between reading the last command's time and the clock, fired for
104 ms of "silence" while the DM applied every command within 0.3 ms
(docs/performance.md). Here the clock read stands for that delay: it takes
0.15 s, while the DM goes on applying.
"""
from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from devices.nodes import dm as dm_node
from devices.nodes.dm import DmNode
from rtc.node import control as rtc_control
from rtc.node.control import ControlVerbs

DELAY_S = 0.15
TIMEOUT_NS = 100e6  # the DM's watchdog_ms


class _HeldUpClock:
    """``time`` for the module under test: its clock read is held up by DELAY_S (the thread waited)."""

    def __init__(self) -> None:
        self.reads = 0

    def time_ns(self) -> int:
        self.reads += 1
        time.sleep(DELAY_S)
        return time.time_ns()


def _applying_now() -> int:
    return time.time_ns()  # a DM that applies all the time: its last command is always just now


def test_the_dm_watchdog_does_not_fire_on_its_own_delay(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _HeldUpClock()
    monkeypatch.setattr(dm_node, "time", clock)
    fired: list[float] = []
    node = SimpleNamespace(loop_closed=True, _closed_at_ns=0, _last_command=_applying_now,
                           _watchdog_fired=fired.append)
    assert DmNode._watch(node, TIMEOUT_NS, -1) == -1
    assert clock.reads == 1 and fired == []


def test_the_dm_watchdog_fires_on_a_dm_that_applies_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    last = time.time_ns() - int(0.3e9)  # the last command 0.3 s ago
    fired: list[float] = []
    node = SimpleNamespace(loop_closed=True, _closed_at_ns=0, _last_command=lambda: last,
                           _watchdog_fired=fired.append)
    assert DmNode._watch(node, TIMEOUT_NS, -1) == last
    assert len(fired) == 1 and fired[0] >= 300
    assert DmNode._watch(node, TIMEOUT_NS, last) == last and len(fired) == 1  # once per silence
    node.loop_closed = False
    assert DmNode._watch(node, TIMEOUT_NS, -1) == -1 and len(fired) == 1  # open loop: no watchdog


@pytest.mark.parametrize("applied_by", ["ring", "zenoh"])
def test_the_rtc_opens_the_loop_for_a_silent_dm_not_for_its_own_delay(monkeypatch: pytest.MonkeyPatch,
                                                                      applied_by: str) -> None:
    monkeypatch.setattr(rtc_control, "time", _HeldUpClock())
    opened: list[str] = []

    def verbs(last_ns) -> SimpleNamespace:
        path = SimpleNamespace(pipeline=SimpleNamespace(closed=True), last_dm_state_ns=0, dm_applied_ns=lambda: 0)
        if applied_by == "ring":
            path.dm_applied_ns = last_ns
        else:  # the Zenoh callback's arrival time, read as an attribute
            path.last_dm_state_ns = last_ns() if callable(last_ns) else last_ns
        return SimpleNamespace(path=path, _closed_at_ns=0, _open_for=lambda reason, **_: opened.append(reason))

    if applied_by == "ring":  # the ring's newest stamp is read after the clock: the DM applied meanwhile
        ControlVerbs.open_if_dm_silent(verbs(_applying_now), TIMEOUT_NS)
        assert opened == []
    old = time.time_ns() - int(2e9)
    ControlVerbs.open_if_dm_silent(verbs(lambda: old), TIMEOUT_NS)
    assert opened == ["dm_silent"]
