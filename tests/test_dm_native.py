"""The DM's compiled command path (devices.nodes.dm_native): what the Python path did, command for command.

A bench's DM runs it in real time (tests/test_bus_bench.py, tests/test_faults.py); here each rule is
checked on its own: the applied state and its stamps, every reject, commands only Zenoh brings and
Zenoh's copies of linked ones, states no command caused, and the Zenoh copies of the states.
"""
from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
import zenoh

from devices.dm import bmc492_layout
from devices.nodes.dm_native import ST_APPLIED, ST_FRAME, ST_LOCAL, ST_SUPERSEDED, DmNativePath
from rtc.transport import bus, keys, local_link, native, wire
from waiting import wait_until

LAYOUT = bmc492_layout()
N_ACT = int(LAYOUT.sum())
MAX_AGE_NS = 500_000_000


class Rig:
    """A DM command path between a test's RTC (link and Zenoh) and a test's WFS camera (the state's link)."""

    def __init__(self, sessions, window_ns: int = 0) -> None:
        self.a, self.b = sessions
        root = f"t{uuid.uuid4().hex[:10]}"
        self.command_key, self.state_key = keys.key("dm", "command", root=root), keys.key("dm", "state", root=root)
        self.command_link = local_link.link_address(1, self.command_key)
        self.wfs = local_link.LinkReceiver(local_link.link_address(1, self.state_key), timeout_s=5.0)
        # The test's publishers block where the node's drop (zenoh.CongestionControl.DROP): under CPU
        # starvation Zenoh drops a message its transmit queue cannot take within 1 ms, and these tests
        # check the DM's rules, not that QoS.
        block = zenoh.CongestionControl.BLOCK
        self.state_pub = bus.Publisher.declare(self.a, self.state_key, congestion=block, link=local_link.LinkSender(
            local_link.link_address(1, self.state_key)))
        self.copies: list[wire.Sample] = []
        self.copy_sub = bus.subscribe(self.b, self.state_key, lambda s, r: s is not None and self.copies.append(s))
        self.path = DmNativePath(self.a, self.command_key, self.command_link, self.state_pub, N_ACT,
                                 np.flatnonzero(LAYOUT), LAYOUT.shape, MAX_AGE_NS, 0, 0, window_ns, 0)
        self.rtc = local_link.LinkSender(self.command_link)
        self.zenoh_rtc = bus.Publisher.declare(self.b, self.command_key, congestion=block)
        assert self.state_pub.wait_matched(5.0)  # the copies' subscriber

    def command(self, values: np.ndarray, frame: int, t_publish_ns: int | None = None, link: bool = True) -> bytes:
        payload, attachment = wire.encode(np.asarray(values), frame, 0, 0, t_publish_ns)
        if link:
            assert self.rtc.send(attachment, payload)
        else:
            self.zenoh_rtc.put_encoded(payload, attachment)
        return attachment

    def state(self) -> wire.Sample:
        datagram = self.wfs.recv()
        assert datagram is not None, (f"no state on the WFS camera's link: counters {self.path.st.tolist()}, "
                                      f"rejects {self.path.rejected()}, forwarded {self.path.bus.forwarded}")
        payload, attachment = local_link.split(datagram)
        return wire.decode(payload, attachment, ("<f4", LAYOUT.shape))

    def close(self) -> None:
        self.path.close()
        for h in (self.copy_sub, self.zenoh_rtc, self.state_pub, self.rtc, self.wfs):
            h.close()


@pytest.fixture()
def rig(sessions):
    r = Rig(sessions)
    yield r
    r.close()


def test_a_linked_command_is_clipped_applied_and_its_state_sent_with_its_stamps(rig: Rig) -> None:
    values = np.linspace(-0.2, 1.2, N_ACT).astype(np.float32)
    attachment = rig.command(values, 17)
    state = rig.state()
    t_command = wire.decode(b"\0" * 4 * N_ACT, attachment).t_publish_ns
    assert state.frame == 17 and state.t_exposure_ns == t_command
    assert t_command <= state.t_readout_ns <= state.t_aux_ns <= state.t_publish_ns  # sent, received, applied
    clipped = np.clip(values, 0, 1)
    assert np.array_equal(state.array[LAYOUT], clipped) and not state.array[~LAYOUT].any()
    assert np.array_equal(rig.path.commands, clipped)
    assert wait_until(lambda: len(rig.copies) == 1, 5.0)  # the Zenoh copy, from the ring
    assert rig.copies[0].array.tobytes() == state.array.tobytes() and rig.copies[0].frame == 17
    assert wait_until(lambda: rig.path.st[ST_APPLIED] == 1, 2.0)


def test_bad_and_stale_commands_are_counted_and_the_last_good_one_stays(rig: Rig) -> None:
    good = np.full(N_ACT, 0.25, np.float32)
    rig.command(good, 1)
    rig.state()
    bad = good.copy()
    bad[3] = np.nan
    rig.command(bad, 2)
    rig.command(np.zeros(10, np.float32), 3)
    rig.command(good.astype(np.float64), 4)
    rig.command(good, 5, t_publish_ns=time.time_ns() - 2 * MAX_AGE_NS)
    assert wait_until(lambda: sum(rig.path.rejected().values()) == 4, 2.0), rig.path.rejected()
    assert rig.path.rejected() == {"nonfinite": 1, "shape_mismatch": 1, "dtype_mismatch": 1, "stale": 1}
    assert rig.path.st[ST_APPLIED] == 1 and np.array_equal(rig.path.commands, good)


def test_commands_only_zenoh_brings_are_applied_and_copies_of_linked_ones_are_not(rig: Rig) -> None:
    assert rig.zenoh_rtc.wait_matched(5.0)
    attachment = rig.command(np.full(N_ACT, 0.5, np.float32), 1)
    rig.state()
    payload = np.full(N_ACT, 0.5, np.float32).tobytes()
    rig.zenoh_rtc.put_encoded(payload, attachment)  # Zenoh's copy of the linked command
    second = rig.command(np.full(N_ACT, 0.75, np.float32), 2, link=False)  # only on Zenoh (another host)
    assert rig.state().frame == 2
    assert wait_until(lambda: rig.path.via_bus == 1, 2.0)
    assert rig.path.st[ST_APPLIED] == 2 and np.allclose(rig.path.commands, 0.75)
    t_second = wire.decode(payload, second).t_publish_ns
    rig.command(np.full(N_ACT, 0.1, np.float32), 3, t_publish_ns=t_second - 1, link=False)
    assert wait_until(lambda: rig.path.st[ST_SUPERSEDED] == 1, 2.0)  # older than the command applied
    assert rig.path.st[ST_APPLIED] == 2


def test_a_state_no_command_caused_is_applied_by_the_command_thread(rig: Rig) -> None:
    rig.path.apply_local(np.full(N_ACT, 0.5, np.float32), 1 << 49)
    state = rig.state()
    assert state.frame == 1 << 49 and (state.t_exposure_ns, state.t_readout_ns) == (0, 0)
    assert rig.path.st[ST_LOCAL] == 1 and rig.path.st[ST_FRAME] == 1 << 49
    rig.command(np.full(N_ACT, 0.6, np.float32), 9)
    assert rig.state().frame == 9


def test_the_zenoh_copies_of_fast_states_go_in_batches_in_order(sessions) -> None:
    rig = Rig(sessions, window_ns=2_000_000)
    try:
        t0 = time.time_ns()
        for f in range(40):
            rig.command(np.full(N_ACT, f / 40, np.float32), f)
            rig.state()
            time.sleep(0.0002)
        assert wait_until(lambda: len(rig.copies) == 40, 5.0), sorted(set(range(40)) - {c.frame for c in rig.copies})
        assert [s.frame for s in rig.copies] == list(range(40))
        ring = rig.path.ring
        assert ring.samples == 40 and ring.dropped == 0 and ring.messages < 40
        assert (time.time_ns() - t0) / 1e6 / ring.messages >= 1.0  # about one message per window
    finally:
        rig.close()


def test_a_ring_that_falls_behind_counts_what_it_lost() -> None:
    published = []
    ring = native.Ring(lambda p, a: published.append(a), "test", 128, 10**9, slots=8)
    try:
        src = np.zeros(128, np.uint8)
        for i in range(20):  # no wake within the window: the publisher does not run meanwhile
            native.ring_put(ring.slots, ring.lengths, ring.ctl, src, 64 + i, 10**9, 1, ring.signal_fd,
                            ring.signal_address)
        ring.flush()  # the 7 newest; the oldest slot left is the one the sender writes next, maybe being written
        assert ring.dropped == 13 and ring.samples == 7
        assert len(published) == 1 and len(published[0]) == 7 * 64
    finally:
        ring.close()
