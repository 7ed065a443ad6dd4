"""The DM's applied states, as the RTC hears them: from the DM's shared ring on one host, else from Zenoh.

The RTC needs two things from the DM's states: the applied stamp that
closes each loop frame's latency chain (``FramePath.on_dm_states``), and
that the DM is applying at all (the loop opens after a DM silence,
``ControlVerbs.open_if_dm_silent``). Through Zenoh both came on ordinary
threads: the DM's ring publisher, the hub and the RTC's callback. At 5 kHz
the loop's real-time threads left those threads without a CPU for a second
and more, and the RTC opened the loop for a DM that had gone on applying
(``dm_silent``, docs/performance.md).

Where the DM's compiled command path serves its states' ring in shared
memory (:mod:`rtc.transport.shared_ring`), :class:`DmStates` maps it and
reads the stamps every :data:`PERIOD_S` on a thread of its own, and the
silence test reads the newest applied stamp from it when it tests: it
depends on no thread of the DM's and on no message. Zenoh's copies are then
not subscribed to. Until the ring is found (a DM not yet started, on
another host, or in its Python path) and after the DM's process ended, the
states come from Zenoh as before.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from rtc.transport import bus, sched
from rtc.transport.shared_ring import RingReader

log = logging.getLogger(__name__)

PERIOD_S = 0.02  # how often the ring is read (the DM's ring holds 3.3 s of states at 5 kHz: shared_ring.slots_for)
ATTACH_EVERY_S = 1.0  # how often a ring not found yet is asked for


class DmStates:
    """The DM's states for the RTC (see the module docstring).

    Parameters
    ----------
    on_states : callable(frames, t_applied)
        ``FramePath.on_dm_states``: int64 arrays of frame counters and applied stamps.
    subscribe : callable(callback) -> Subscription
        Subscribes ``callback`` to the states' stamps on Zenoh (``Shell.subscribe_stamps``).
    address : bytes, optional
        Where the DM serves its states' ring (``shared_ring.ring_address``); None: Zenoh only.
    priority : int
        ``SCHED_FIFO`` priority of the thread that reads the ring (0: ordinary). It does little (a pass every
        :data:`PERIOD_S`); as an ordinary thread it fell behind by the whole ring (then 0.2 s) in some 5 kHz runs.
    """

    def __init__(self, on_states: Callable[[np.ndarray, np.ndarray], None],
                 subscribe: Callable[[Callable[[np.ndarray, np.ndarray], None]], bus.Subscription],
                 address: bytes | None = None, priority: int = 0) -> None:
        self._on_states, self._subscribe, self.address = on_states, subscribe, address
        self.priority = priority
        self._lock = threading.Lock()
        self._reader: RingReader | None = None
        self._zenoh: bus.Subscription | None = subscribe(on_states)
        self.attached = 0  # times the ring was mapped
        self.from_ring = 0  # states taken from it
        self._lost = 0
        self._stop = threading.Event()
        self._resubscribe = threading.Event()
        self._thread = None
        if address is not None:
            self._thread = threading.Thread(target=self._run, name="dm states", daemon=True)
            self._thread.start()

    @property
    def source(self) -> str:
        """Where the states come from now: ``"shared ring"`` or ``"zenoh"``."""
        return "shared ring" if self._reader is not None else "zenoh"

    @property
    def lost(self) -> int:
        """States the ring's reader fell behind on (their stamps are missing from the latency)."""
        reader = self._reader
        return self._lost + (reader.lost if reader is not None else 0)

    def describe(self) -> dict[str, int | str]:
        """For the node's status: where the states come from, how many came from the ring, how many it lost."""
        return {"source": self.source, "from_ring": self.from_ring, "ring_lost": self.lost}

    def newest_applied_ns(self) -> int:
        """When the DM last applied a state, by its own stamp in the ring (0: no ring, or nothing yet)."""
        reader = self._reader
        return reader.newest_t_aux() if reader is not None else 0

    def _run(self) -> None:
        if self.priority:
            sched.set_realtime(self.priority)
        next_attach = 0.0
        stalled_since: float | None = None
        while not self._stop.wait(PERIOD_S):
            if self._resubscribe.is_set():
                self._resubscribe.clear()
                with self._lock:
                    if self._zenoh is None and self._reader is None:
                        self._zenoh = self._subscribe(self._on_states)
                next_attach = time.monotonic() + ATTACH_EVERY_S
            reader = self._reader
            if reader is None:
                if time.monotonic() >= next_attach:
                    next_attach = time.monotonic() + ATTACH_EVERY_S
                    self._map(None)
                continue
            frames, t_applied = reader.take()
            if frames.size:
                stalled_since = None
            elif stalled_since is None:
                stalled_since = time.monotonic()
            elif time.monotonic() - stalled_since > ATTACH_EVERY_S and time.monotonic() >= next_attach:
                # nothing for a second: a DM restarted without its end reaching this node (its liveliness),
                # whose ring is a new one, or a stopped DM (whose server does not answer either)
                next_attach = time.monotonic() + ATTACH_EVERY_S
                self._map(reader)
            if frames.size:
                self.from_ring += int(frames.size)
                try:
                    self._on_states(frames, t_applied)
                except Exception:  # noqa: BLE001 - the next pass tries again
                    log.exception("taking the DM's states failed")

    def _map(self, replacing: RingReader | None) -> None:
        """Map the ring the DM serves now in place of ``replacing`` (None: Zenoh's), if it serves one and
        ``replacing`` is still the reader (``dm_gone`` may have dropped it meanwhile)."""
        fresh = RingReader.attach(self.address, same_as=replacing)
        if fresh is None or fresh is replacing:
            return  # nobody serves one, or the same ring (a DM that only went quiet)
        with self._lock:
            if self._reader is not replacing:
                return
            if replacing is not None:
                self._lost += replacing.lost
            self._reader = fresh
            zenoh_sub, self._zenoh = self._zenoh, None
        self.attached += 1
        if zenoh_sub is not None:
            zenoh_sub.close()
            log.info("DM states: from the DM's shared ring (Zenoh's copies no longer subscribed to)")

    def dm_gone(self) -> None:
        """The DM's process ended, and its ring with it: Zenoh again (subscribed to by this object's thread,
        since this may be called on one of Zenoh's), until a new DM serves a ring."""
        with self._lock:
            reader, self._reader = self._reader, None
        if reader is not None:
            self._lost += reader.lost
            self._resubscribe.set()
            log.info("DM states: the DM's process ended; from Zenoh until a DM serves its ring again")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            zenoh_sub, self._zenoh = self._zenoh, None
        if zenoh_sub is not None:
            zenoh_sub.close()
