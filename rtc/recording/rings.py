"""The recorder's taps on the loop's shared rings: WFS frames, DM commands and DM states without Zenoh.

The loop's three compiled senders (the WFS camera, the RTC's frame path,
the DM) put every datagram they send into a ring in shared memory that
holds seconds of their stream (``rtc.transport.shared_ring``). Through
Zenoh the recorder got their copies on ordinary threads of the sender, the
hub and its own, which a 5 kHz loop's real-time threads starve: whole
seconds of every stream were lost before they reached the recorder's
queue (docs/performance.md). A :class:`RingTaps` maps each ring read-only
and, every :data:`PERIOD_S`, queues what was put since as one bus batch, so
a recorder held up for less than what a ring holds loses nothing, and a
recorder whose writer is behind leaves the samples in the ring (taking no
more than its queue admits) instead of dropping them.

One stream, one source at a time (:class:`Tap`): its Zenoh copies until its
ring is mapped, then the ring, and Zenoh again once the ring has been silent
for :data:`SILENT_S` and nobody serves one (the sender ended, or came back
without a ring). Each hand-over is cut at a publish stamp (``t_pub``): the
new source's samples are written only if published after the last one the
old source queued, so nothing is written twice, and a ring mapped late gives
what it still holds from before the Zenoh copies stopped.

A ring's samples are logged at their ``t_pub`` (they were put in the ring
as they were sent), the Zenoh copies at their receive time.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

from rtc.transport import wire
from rtc.transport.shared_ring import RingReader

log = logging.getLogger(__name__)

PERIOD_S = 0.02  # how often the rings are read
ATTACH_EVERY_S = 1.0  # how often a ring not mapped yet is asked for
SILENT_S = 1.0  # a mapped ring silent this long is asked for again (or given up for Zenoh)
MAX_TAKE = 2048  # samples per queued batch


def last_t_pub(attachment: bytes) -> int:
    """``t_pub`` of the last sample of a bus message's headers (one header, or a batch's)."""
    return wire.identity(attachment[-wire.HEADER_SIZE:])[1]


class Tap:
    """Where one stream's samples come from now, and the stamp that cuts each hand-over."""

    def __init__(self, key: str, address: bytes, since_ns: int) -> None:
        self.key, self.address = key, address
        self.lock = threading.Lock()
        self.reader: RingReader | None = None
        self.cut_ns = since_ns  # the newest t_pub the current source's predecessor queued
        self.queued_ns = since_ns  # the newest t_pub queued from Zenoh
        self.from_ring = self.superseded = self.lost = self.mapped = 0
        self.silent_since: float | None = None
        self.next_attach = 0.0

    def admit(self, attachment: bytes) -> bool:
        """Whether a Zenoh message of this stream is to be queued (the receiver queues it under :attr:`lock`):
        not while the ring is the source, nor what was published before the ring's last sample."""
        if self.reader is not None:
            self.superseded += 1
            return False
        t_pub = last_t_pub(attachment)
        if t_pub <= self.cut_ns:
            self.superseded += 1
            return False
        self.queued_ns = max(self.queued_ns, t_pub)
        return True

    def describe(self) -> dict[str, int | str]:
        return {"source": "shared ring" if self.reader is not None else "zenoh", "from_ring": self.from_ring,
                "lost": self.lost + (self.reader.lost if self.reader is not None else 0),
                "zenoh_superseded": self.superseded, "mapped": self.mapped}


class RingTaps:
    """A thread that queues what the loop's shared rings hold (see the module docstring).

    Parameters
    ----------
    taps : sequence of (key, address)
        Each stream's key and the address its sender serves its ring at (``shared_ring.ring_address``).
    queue : callable(key, payload, headers, samples, log_ns)
        Queues one batch for the writer (``Recorder._queue_batch``).
    room : callable() -> int
        How many samples the writer's queue takes now (a ring keeps the rest until the next pass).
    since_ns : int
        Nothing published before this is taken (the recording's start).
    """

    def __init__(self, taps: Sequence[tuple[str, bytes]], queue: Callable[[str, bytes, bytes, int, int], None],
                 room: Callable[[], int], since_ns: int) -> None:
        self.taps = {key: Tap(key, address, since_ns) for key, address in taps}
        self._queue, self._room = queue, room
        self._turn = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder rings", daemon=True)
        self._thread.start()

    def get(self, key: str) -> Tap | None:
        return self.taps.get(key)

    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S):
            self.take()
        self.take(final=True)

    def take(self, final: bool = False) -> None:
        """One pass over the rings: map those not mapped, queue what was put since the last pass (each pass
        starts at the next ring, so that a writer with little room is shared among them)."""
        now = time.monotonic()
        taps = list(self.taps.values())
        self._turn = (self._turn + 1) % max(1, len(taps))
        for tap in taps[self._turn:] + taps[:self._turn]:
            try:
                if tap.reader is None:
                    if now >= tap.next_attach and not final:
                        tap.next_attach = now + ATTACH_EVERY_S
                        self._map(tap)
                    continue
                if self._drain(tap, final):
                    tap.silent_since = None
                elif tap.silent_since is None:
                    tap.silent_since = now
                elif now - tap.silent_since > SILENT_S and now >= tap.next_attach and not final:
                    tap.next_attach = now + ATTACH_EVERY_S
                    self._map(tap)  # a new ring (the sender restarted), else Zenoh again
            except Exception:  # noqa: BLE001 - the next pass tries again
                log.exception("recording the shared ring of %s failed", tap.key)

    def _drain(self, tap: Tap, final: bool) -> int:
        """Queue what ``tap``'s ring holds since the last pass, as the writer's queue admits; samples queued."""
        reader = tap.reader
        total = 0
        while reader is not None and reader.pending > 0:
            limit = MAX_TAKE if final else min(MAX_TAKE, self._room())
            if limit <= 0:
                break  # the ring holds them until the writer has caught up
            payload, headers, n, t_last = reader.take_datagrams(limit, tap.cut_ns)
            if n:
                self._queue(tap.key, payload, headers, n, t_last)
                tap.from_ring += n
                tap.cut_ns = t_last
                total += n
            if not final and total >= 4 * MAX_TAKE:
                break  # the other rings' turn
        return total

    def _map(self, tap: Tap) -> None:
        """Map the ring served for ``tap`` now, as its source; with none served and a silent ring mapped,
        give the stream back to Zenoh (from the ring's last sample on)."""
        old = tap.reader
        fresh = RingReader.attach(tap.address, timeout_s=0.2, from_oldest=True, populate=True, same_as=old)
        if fresh is not None and fresh is old:
            return  # the same ring, only quiet (no commands in open loop)
        with tap.lock:
            if fresh is None:
                if old is not None:
                    tap.lost += old.lost
                    tap.reader = None
                    log.info("recording %s from Zenoh again: its shared ring is silent and not served", tap.key)
                return
            if old is not None:
                tap.lost += old.lost
            else:
                tap.cut_ns = max(tap.cut_ns, tap.queued_ns)  # after what Zenoh's copies queued
            tap.reader = fresh
            tap.mapped += 1
            tap.silent_since = None
        if old is None:
            log.info("recording %s from its sender's shared ring", tap.key)

    def describe(self) -> dict[str, dict[str, int | str]]:
        return {key: tap.describe() for key, tap in self.taps.items()}

    def close(self) -> None:
        """Stop after one last pass that queues everything the rings still hold."""
        self._stop.set()
        self._thread.join(5.0)
