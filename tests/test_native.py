"""The local link's compiled per-message path (rtc.transport.native) against the wire protocol's definition.

``rtc.transport.wire`` defines the format; the compiled receive and send must
agree with it byte for byte and reason for reason, on every input hypothesis
generates (derandomised, as in tests/test_fuzz.py).
"""
from __future__ import annotations

import socket
import struct
import uuid

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtc.transport import local_link, native, wire
from tests.test_fuzz import COMMAND, FUZZ, headers, payload_for


def reason_of(datagram: bytes, expect, nonfinite: bool) -> wire.Reason | None:
    """What wire.decode (and the nonfinite test) say of a datagram: None if it is good."""
    payload, attachment = datagram[wire.HEADER_SIZE:], datagram[:wire.HEADER_SIZE]
    try:
        sample = wire.decode(payload, attachment, expect)
    except wire.WireError as exc:
        return exc.reason
    return wire.Reason.NONFINITE if nonfinite and wire.has_nonfinite(sample.array) else None


@FUZZ
@given(header=st.one_of(headers(), st.binary(max_size=80)), fill=st.binary(max_size=64), sized=st.booleans(),
       expect=st.sampled_from([None, COMMAND, ("<u2", (36, 36)), ("<f8", (2,))]), nonfinite=st.booleans())
def test_the_compiled_check_gives_the_decoders_reason(header: bytes, fill: bytes, sized: bool, expect,
                                                       nonfinite: bool) -> None:
    payload = payload_for(header, fill) if sized and len(header) == wire.HEADER_SIZE else fill
    datagram = header + payload if len(header) == wire.HEADER_SIZE else header
    b = np.frombuffer(datagram, np.uint8).copy()
    code, shape = native.want(expect)
    got = native.check(b, b.size, code, shape, nonfinite)
    want = reason_of(datagram, expect, nonfinite)
    assert (native.REASONS[got] if got != native.GOOD else None) == want


def arrays() -> st.SearchStrategy[np.ndarray]:
    def build(dt: np.dtype, shape: tuple[int, ...], seed: int) -> np.ndarray:
        raw = np.random.default_rng(seed).integers(0, 256, size=int(np.prod(shape)) * dt.itemsize, dtype=np.uint8)
        return raw.view(dt).reshape(shape)
    return st.builds(build, st.sampled_from(list(wire.DTYPE_CODES)),
                     st.lists(st.integers(0, 5), min_size=0, max_size=4).map(tuple), st.integers(0, 2**32))


@pytest.fixture(scope="module")
def link():
    address = local_link.link_address(1, f"native-test-{uuid.uuid4().hex[:8]}")
    rx = local_link.LinkReceiver(address, timeout_s=0.05)
    tx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    yield address, rx, tx
    rx.close()
    tx.close()


@FUZZ
@given(array=arrays(), frame=st.integers(0, 2**64 - 1), stamps=st.lists(st.integers(-2**63, 2**63 - 1),
                                                                         min_size=3, max_size=3))
def test_a_compiled_send_is_the_wire_encoding_and_comes_back_the_same(link, array: np.ndarray, frame: int,
                                                                       stamps: list[int]) -> None:
    address, rx, tx = link
    outbox = native.LinkOutbox(tx.fileno(), address)
    inbox = native.LinkInbox(rx.fileno(), None, False, "k")
    code = wire.DTYPE_CODES[array.dtype]
    sent, t_pub, length = outbox.send(array, code, frame, stamps[0], stamps[1], stamps[2])
    assert sent
    payload, attachment = outbox.encoded(length)
    assert (payload, attachment) == wire.encode(array, frame, stamps[0], stamps[1], t_pub, stamps[2])
    received, n_ids, good, row, _t, woken = inbox.take(True)
    assert (received, n_ids, good, woken) == (1, 1, 1, False) and row >= 0
    assert native.identity(inbox.ids, 0) == wire.identity(attachment) == inbox.kept_identity()
    sample = inbox.sample(row)
    assert (sample.frame, sample.t_exposure_ns, sample.t_readout_ns, sample.t_publish_ns, sample.t_aux_ns) == (
        frame, stamps[0], stamps[1], t_pub, stamps[2])
    assert sample.array.dtype == array.dtype and sample.array.shape == array.shape
    assert sample.array.tobytes() == array.tobytes()


def test_a_take_keeps_the_last_good_datagram_and_counts_the_rest(link) -> None:
    address, rx, tx = link
    inbox = native.LinkInbox(rx.fileno(), COMMAND, True, "k")
    good = np.linspace(0, 1, 492, dtype=np.float32)
    bad = good.copy()
    bad[7] = np.inf
    sent = []
    for frame, array in enumerate([good, good, bad, np.zeros(3, np.float32), good[::-1].copy()]):
        payload, attachment = wire.encode(array, frame, 0, 0)
        tx.sendto(attachment + payload, address)
        sent.append(wire.identity(attachment))
    tx.sendto(b"", address)  # a wake-up
    tx.sendto(b"GHST", address)  # a header cut short: no identity
    received, n_ids, n_good, row, t_receive, woken = inbox.take(True)
    assert (received, n_ids, n_good, woken) == (6, 5, 3, True) and t_receive > 0
    assert [native.identity(inbox.ids, i) for i in range(n_ids)] == sent
    assert sorted(r.value for r in inbox.rejected()) == ["bad_header", "nonfinite", "shape_mismatch"]
    assert inbox.rejected() == []  # taken once
    sample = inbox.sample(row)
    assert sample.frame == 4 and np.array_equal(sample.array, good[::-1])
    assert inbox.take(True)[:4] == (0, 0, 0, -1)  # nothing more: the socket's timeout ends the wait
    assert inbox.take(False)[:4] == (0, 0, 0, -1)


def test_a_compiled_send_with_no_consumer_says_so() -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as tx:
        outbox = native.LinkOutbox(tx.fileno(), local_link.link_address(1, f"nobody-{uuid.uuid4().hex}"))
        sent, t_pub, length = outbox.send(np.zeros(4, np.float32), 1, 0, 0, 0, 0)
    assert not sent and t_pub > 0 and length == wire.HEADER_SIZE + 16


def test_the_compiled_clock_is_the_wall_clock() -> None:
    import time
    ts = np.zeros(2, np.int64)
    before = time.time_ns()
    now = native.now_ns(ts)
    assert before <= now <= time.time_ns()
    assert struct.calcsize(wire.HEADER_FORMAT) == native.HEADER


@FUZZ
@given(n=st.integers(1, 6), flips=st.lists(st.tuples(st.integers(0, 6 * 64 - 1), st.integers(1, 255)), max_size=2),
       cut=st.integers(-3, 0), seed=st.integers(0, 2**32))
def test_stamps_read_from_headers_agree_with_decoding_the_batch(n: int, flips, cut: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    items = [wire.encode(rng.random(int(rng.integers(0, 6))).astype(np.float32), int(rng.integers(0, 2**40)),
                         0, 0, int(rng.integers(0, 2**62)), int(rng.integers(0, 2**62))) for _ in range(n)]
    payload, attachment = wire.encode_batch(items)
    header = bytearray(attachment)
    for at, xor in flips:
        if at < len(header) and not 24 <= at % 64 < 64:  # a field checked (stamps and frames are not)
            header[at] ^= xor
    payload = payload[:len(payload) + cut] if cut else payload
    try:
        decoded = wire.decode_all(payload, bytes(header))
    except wire.WireError:
        decoded = None
    frames, t_aux = np.zeros(8, np.int64), np.zeros(8, np.int64)
    k = native.stamps(np.frombuffer(bytes(header), np.uint8), len(payload), frames, t_aux)
    if decoded is None:
        assert k < 0 and native.REASONS[-1 - k] in wire.Reason
    else:
        assert k == len(decoded)
        assert [(native.unsigned(int(f)), int(t)) for f, t in zip(frames[:k], t_aux[:k])] == [
            (s.frame, s.t_aux_ns) for s in decoded]
