"""The DM driver's command path in compiled code: from the link's datagram to the applied state, no Python.

In real time on one host (the local link), every command goes through
:func:`serve`, one compiled loop on the DM's command thread that holds no
GIL: it waits for the link's datagrams (busy-waiting around the time the
next one is due where ``runtime.sched.dm_poll_us`` allows, rehearsing the
apply on scratch buffers meanwhile), checks each as
:func:`rtc.transport.wire.decode` does, refuses a stale one, applies the
newest (``devices.dm.apply_to_grid``), sends the applied state to the WFS
camera's link and puts it on the state's :class:`rtc.transport.native.Ring`,
whose thread publishes the Zenoh copies. Everything else stays Python and
reaches the loop through the same socket, so one thread alone ever applies:

* commands that only Zenoh brings (another host, a test's injection) are
  forwarded by :class:`DmNativePath`'s Zenoh thread as datagrams (the
  copies of what the link brought are dropped by identity first);
* states the RTC did not command (start, ``dm flat``, the watchdog) go into
  a mailbox, and an empty datagram wakes the loop to apply them.

Counters live in the int64 array ``st`` (``ST_*``), read by the node's state query.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import zenoh
from numba import njit

from devices.dm import apply_to_grid
from rtc.transport import local_link, native, shared_ring, wire
from rtc.transport.inputs import Forwarder

# st: the loop's state and counters
(ST_FLIP, ST_FRAME, ST_LAST_T_PUB, ST_LAST_COMMAND_NS, ST_RECEIVED, ST_APPLIED, ST_CLIPPED_COMMANDS,
 ST_CLIPPED_ACTUATORS, ST_SUPERSEDED, ST_POLLED, ST_DUE_NS, ST_LOCAL, ST_VIA_LINK, ST_VIA_BUS, ST_IDS) = range(15)
ST_LEN = 15
SILENCE_NS = 20_000_000  # serve() comes back to Python after this long with nothing on either socket
# mailbox: a state to apply that no command caused
MB_FLAG, MB_FRAME = 0, 1
# rejects: native.REASONS, then the stale ones
REJECT_REASONS = (*native.REASONS, wire.Reason.STALE)
_STALE = len(native.REASONS)
# serve()'s return: why it came back
STOPPED, SILENT = 0, 1
IDS = 64  # identities of the last datagrams, for the Zenoh thread's claims


@njit(nogil=True, cache=True)
def _publish_state(frame: int, t_command: int, t_receive: int, grid: np.ndarray, state_shape: np.ndarray,
                   out: np.ndarray, out_fd: int, out_address: np.ndarray, ring_slots: np.ndarray,
                   ring_lengths: np.ndarray, ring_ctl: np.ndarray, window_ns: int, signal_fd: int,
                   signal_address: np.ndarray, ts: np.ndarray) -> None:
    """The applied state as a datagram: to the WFS camera's link, and onto the Zenoh copies' ring."""
    t_applied = native.now_ns(ts)
    sent, t_pub, n = native.send(out_fd, out_address, out, grid.view(np.uint8), native.F4, state_shape, frame,
                                 t_command, t_receive, t_applied, ts)
    # the Zenoh copy: in the window's batch, or at once where the link did not deliver the state
    native.ring_put(ring_slots, ring_lengths, ring_ctl, out, n, window_ns if sent else 0, t_pub, signal_fd,
                    signal_address)


@njit(nogil=True, cache=True)
def apply_local(mailbox: np.ndarray, commands: np.ndarray, cells: np.ndarray, applied: np.ndarray,
                grid: np.ndarray, st: np.ndarray, state_shape: np.ndarray, out: np.ndarray, out_fd: int,
                out_address: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray, ring_ctl: np.ndarray,
                window_ns: int, signal_fd: int, signal_address: np.ndarray, ts: np.ndarray) -> None:
    """Apply the mailbox's ``commands`` (a state no command caused) and publish it."""
    flip = 1 - st[ST_FLIP]
    apply_to_grid(commands, cells, applied[flip], grid)
    st[ST_FLIP] = flip
    st[ST_FRAME] = mailbox[MB_FRAME]
    st[ST_LOCAL] += 1
    st[ST_APPLIED] += 1
    _publish_state(mailbox[MB_FRAME], 0, 0, grid, state_shape, out, out_fd, out_address, ring_slots,
                   ring_lengths, ring_ctl, window_ns, signal_fd, signal_address, ts)
    mailbox[MB_FLAG] = 0


@njit(nogil=True, cache=True)
def _apply(rows: np.ndarray, kept: int, good: int, meta: np.ndarray, t_receive: int, polled: bool, via: int,
           rejects: np.ndarray, max_age_ns: int, period_ns: int, cells: np.ndarray, applied: np.ndarray,
           grid: np.ndarray, st: np.ndarray, state_shape: np.ndarray, out: np.ndarray, out_fd: int,
           out_address: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray, ring_ctl: np.ndarray,
           window_ns: int, signal_fd: int, signal_address: np.ndarray, ts: np.ndarray) -> None:
    """The kept command of one socket: refused if stale, superseded if not newer than the one applied, else
    applied, its state sent and put on the ring; ``via`` counts where it came from (``ST_VIA_*``)."""
    t_pub = meta[native.META_T_PUB]
    if max_age_ns > 0 and native.now_ns(ts) - t_pub > max_age_ns:
        rejects[_STALE] += 1
        st[ST_SUPERSEDED] += good - 1
        return
    if t_pub <= st[ST_LAST_T_PUB]:  # older than the command applied (a copy, or its datagram came late)
        st[ST_SUPERSEDED] += good
        return
    st[ST_SUPERSEDED] += good - 1
    st[via] += 1
    if polled:
        st[ST_POLLED] += 1
    if period_ns > 0:
        st[ST_DUE_NS] = t_receive + period_ns
    n_act = applied.shape[1]
    commands = rows[kept, native.HEADER:native.HEADER + 4 * n_act].view(np.float32)
    flip = 1 - st[ST_FLIP]
    n_clipped = apply_to_grid(commands, cells, applied[flip], grid)
    st[ST_FLIP] = flip
    frame = meta[native.META_FRAME]
    st[ST_FRAME] = frame
    st[ST_LAST_T_PUB] = t_pub
    st[ST_LAST_COMMAND_NS] = t_receive
    st[ST_APPLIED] += 1
    if n_clipped:
        st[ST_CLIPPED_COMMANDS] += 1
        st[ST_CLIPPED_ACTUATORS] += n_clipped
    _publish_state(frame, t_pub, t_receive, grid, state_shape, out, out_fd, out_address, ring_slots, ring_lengths,
                   ring_ctl, window_ns, signal_fd, signal_address, ts)


@njit(nogil=True, cache=True)
def serve(fd: int, fwd_fd: int, rows: np.ndarray, fwd_rows: np.ndarray, want_shape: np.ndarray,
          rejects: np.ndarray, ids: np.ndarray, id_ring: np.ndarray, meta: np.ndarray, fwd_meta: np.ndarray,
          max_age_ns: int, period_ns: int, lead_ns: int, cells: np.ndarray, applied: np.ndarray, grid: np.ndarray,
          scratch: np.ndarray, st: np.ndarray, state_shape: np.ndarray, out: np.ndarray, out_fd: int,
          out_address: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray, ring_ctl: np.ndarray,
          window_ns: int, signal_fd: int, signal_address: np.ndarray, mailbox: np.ndarray,
          mailbox_commands: np.ndarray, stop: np.ndarray, ts: np.ndarray) -> int:
    """The command loop, until ``stop[0]`` is set (:data:`STOPPED`) or neither socket brings anything for
    :data:`SILENCE_NS` (:data:`SILENT`). ``fd``: the link's socket; ``fwd_fd``: the Zenoh forwarder's."""
    while stop[0] == 0:
        polled = False
        due = st[ST_DUE_NS]
        if lead_ns > 0 and due > 0:  # busy-wait around the due time, rehearsing the apply meanwhile
            st[ST_DUE_NS] = 0
            native.wait_readable(fd, due - lead_ns, ts)
            give_up = due + lead_ns
            while not native.readable(fd) and native.now_ns(ts) < give_up and mailbox[MB_FLAG] == 0:
                apply_to_grid(applied[st[ST_FLIP]], cells, scratch, scratch)
            polled = native.readable(fd)
        if not polled and not native.wait_either(fd, fwd_fd, SILENCE_NS) and mailbox[MB_FLAG] == 0:
            return SILENT
        received, n_ids, good, kept, t_receive, _woken = native.take(fd, rows, False, native.F4, want_shape, True,
                                                                     ts, rejects, ids, meta)
        native.note_ids(ids, n_ids, id_ring, st, ST_IDS)
        fwd, n_ids, fwd_good, fwd_kept, fwd_t, _w = native.take(fwd_fd, fwd_rows, False, native.F4, want_shape, True,
                                                                ts, rejects, ids, fwd_meta)
        native.note_ids(ids, n_ids, id_ring, st, ST_IDS)
        st[ST_RECEIVED] += received + fwd
        if mailbox[MB_FLAG] == 1:
            apply_local(mailbox, mailbox_commands, cells, applied, grid, st, state_shape, out, out_fd, out_address,
                        ring_slots, ring_lengths, ring_ctl, window_ns, signal_fd, signal_address, ts)
        if kept >= 0:
            _apply(rows, kept, good, meta, t_receive, polled, ST_VIA_LINK, rejects, max_age_ns, period_ns, cells,
                   applied, grid, st, state_shape, out, out_fd, out_address, ring_slots, ring_lengths, ring_ctl,
                   window_ns, signal_fd, signal_address, ts)
        if fwd_kept >= 0:
            _apply(fwd_rows, fwd_kept, fwd_good, fwd_meta, fwd_t, False, ST_VIA_BUS, rejects, max_age_ns, period_ns,
                   cells, applied, grid, st, state_shape, out, out_fd, out_address, ring_slots, ring_lengths,
                   ring_ctl, window_ns, signal_fd, signal_address, ts)
    return STOPPED


class DmNativePath:
    """The DM's command path (:func:`serve`) on a thread of its own, with its Zenoh side.

    Parameters
    ----------
    session : zenoh.Session
    command_key, command_link : str, bytes
        The commands' key and the link address this process binds.
    state_publisher : rtc.transport.bus.Publisher
        The DM state's publisher (its link goes to the WFS camera; its Zenoh copies go from the ring).
    n_act, cells, state_shape :
        The actuators, their cells in the published map, the map's shape.
    max_age_ns : int
        Commands published longer ago are refused as stale (0: no limit).
    period_ns, lead_ns : int
        Busy-wait from ``lead_ns`` before each command is due (``lead_ns`` 0: block).
    window_ns : int
        The Zenoh copies' batch window (0: one message per state).
    realtime : int
        ``SCHED_FIFO`` priority of the command thread.
    cpus : set of int, optional
        The CPU the command thread moves to (``NodeContext.loop_cpus``: the loop's threads sharing one); None:
        where the process runs.
    """

    def __init__(self, session: zenoh.Session, command_key: str, command_link: bytes, state_publisher, n_act: int,
                 cells: np.ndarray, state_shape: tuple[int, int], max_age_ns: int, period_ns: int, lead_ns: int,
                 window_ns: int, realtime: int, start_thread=None, cpus: set[int] | None = None) -> None:
        from rtc.transport import sched  # noqa: PLC0415 - the node's scheduling helpers
        self._sched = sched
        self.key = command_key
        self._link = local_link.LinkReceiver(command_link, timeout_s=0.02)
        self.rows = np.zeros((2, 1 << 16), np.uint8)
        self.fwd_rows = np.zeros((2, 1 << 16), np.uint8)
        _code, self.want_shape = native.want(("<f4", (n_act,)))
        self.rejects = np.zeros(len(REJECT_REASONS), np.int64)
        self.ids = np.zeros((IDS, 2), np.int64)
        self.id_ring = np.full((IDS, 2), -1, np.int64)
        self.meta = np.zeros(native.META_LEN, np.int64)
        self.fwd_meta = np.zeros(native.META_LEN, np.int64)
        self.cells = np.asarray(cells, np.int64)
        self.applied = np.zeros((2, n_act), np.float32)
        self.grid = np.zeros(int(np.prod(state_shape)), np.float32)
        self.scratch = np.zeros(max(n_act, self.grid.size), np.float32)
        self.st = np.zeros(ST_LEN, np.int64)
        self.state_shape = np.zeros(1 + wire.MAX_NDIM, np.int64)
        self.state_shape[0] = 2
        self.state_shape[1:3] = state_shape
        link = state_publisher.link
        self._state_link_fd = link.fileno() if link is not None else -1
        self._state_address = native.sockaddr(link.address if link is not None else b"\0ghost-none")
        self.out = np.zeros(native.HEADER + 4 * self.grid.size, np.uint8)
        zpub = state_publisher.zenoh
        # the states' ring in shared memory: the RTC reads their applied stamps from it (rtc.node.dm_states),
        # the recorder the states (rtc.recording.rings)
        self._served = shared_ring.ServedRing(lambda p, a: zpub.put(p, attachment=a), "dm/state", self.out.size,
                                              window_ns, period_ns, link.address if link is not None else None)
        self.ring = self._served.ring
        self.window_ns = window_ns
        self.mailbox = np.zeros(4, np.int64)
        self.mailbox_commands = np.zeros(n_act, np.float32)
        self._mailbox_lock = threading.Lock()
        self.stop = np.zeros(1, np.int64)
        self.ts = np.zeros(2, np.int64)
        self._ts_local = np.zeros(2, np.int64)
        self.max_age_ns, self.period_ns, self.lead_ns = max_age_ns, period_ns, lead_ns
        self.realtime, self.cpus = realtime, cpus
        self.policy = "other"
        self._running = threading.Event()
        self.bus = Forwarder(session, command_key, command_link, self.id_ring)  # what only Zenoh brings
        self.stop[0] = 1
        self._serve()  # compiled (or loaded from the cache) here, before a caller waits on the thread
        self.stop[0] = 0
        self._thread = threading.Thread(target=self._run, name=f"link {command_key}", daemon=True)
        self._thread.start()

    # --- the command thread
    def _run(self) -> None:
        if self.realtime:
            self._sched.set_realtime(self.realtime)
        self._sched.pin_thread(self.cpus)
        self.policy = self._sched.policy()
        self._running.set()
        while self.stop[0] == 0:
            self._serve()

    def _serve(self) -> int:
        return serve(self._link.fileno(), self.bus.inbox.fileno(), self.rows, self.fwd_rows, self.want_shape,
                     self.rejects, self.ids, self.id_ring, self.meta, self.fwd_meta, self.max_age_ns, self.period_ns, self.lead_ns, self.cells, self.applied, self.grid,
                     self.scratch, self.st, self.state_shape, self.out, self._state_link_fd, self._state_address,
                     self.ring.slots, self.ring.lengths, self.ring.ctl, self.window_ns, self.ring.signal_fd,
                     self.ring.signal_address, self.mailbox, self.mailbox_commands, self.stop, self.ts)

    # --- states no command caused
    def apply_local(self, commands: np.ndarray, frame: int, timeout_s: float = 2.0) -> None:
        """Apply ``commands`` with the DM-local ``frame`` on the command thread (before it runs: here)."""
        with self._mailbox_lock:
            self.mailbox_commands[:] = commands
            self.mailbox[MB_FRAME] = frame
            self.mailbox[MB_FLAG] = 1
            if not self._running.is_set():
                apply_local(self.mailbox, self.mailbox_commands, self.cells, self.applied, self.grid, self.st,
                            self.state_shape, self.out, self._state_link_fd, self._state_address, self.ring.slots,
                            self.ring.lengths, self.ring.ctl, self.window_ns, self.ring.signal_fd,
                            self.ring.signal_address, self._ts_local)
                return
            self._link.wake()
            deadline = time.monotonic() + timeout_s
            while self.mailbox[MB_FLAG] and time.monotonic() < deadline:
                time.sleep(0.0002)
            if self.mailbox[MB_FLAG]:
                raise TimeoutError("the DM's command thread did not apply the state")

    # --- what the node's state query reads
    @property
    def via_bus(self) -> int:
        """Commands applied that only Zenoh brought (forwarded to the command thread)."""
        return int(self.st[ST_VIA_BUS])

    @property
    def commands(self) -> np.ndarray:
        return self.applied[int(self.st[ST_FLIP])].copy()

    def rejected(self) -> dict[str, int]:
        return native.merged_rejects(REJECT_REASONS, self.rejects, self.bus.rejects)

    def close(self) -> None:
        self.stop[0] = 1
        self._link.wake()
        self._thread.join(2.0)
        self.bus.close()
        self._served.close()
        self._link.close()
