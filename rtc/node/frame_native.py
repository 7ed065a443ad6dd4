"""The RTC's frame path in compiled code: from the WFS frame's datagram to the DM command sent, no Python.

In real time on one host (the local link), with the linear reconstructor
and a law that has a compiled frame (:attr:`rtc.pipeline.Pipeline.compiled`:
the leaky integrator, and the predictive laws without a dither, whose parts
``Pipeline.law_parts`` gives), every WFS frame goes through :func:`serve`,
one compiled loop on the RTC's frame thread that holds no GIL. It waits
for the link's datagrams (busy-waiting around the time the next one is
due where ``runtime.sched.rtc_poll_us`` and a CPU of its own allow,
rehearsing the frame path on the last frame meanwhile), checks each as
the Python queue does (the wire checks, NaN, then the frame's shape and
dtype), takes the newest, refuses a stale one,
runs ``rtc.kernels.react``, sends the commands to the DM's link, puts
their Zenoh copy on a :class:`rtc.transport.native.Ring`, and writes the
frame's latency stamps into a ring of its own. A frame to review (every
``n``-th above ``runtime.rtc.residual_max_hz``) goes as a snapshot (its
correction ``y``, the commands in force, its stamps and state) into
:class:`Reviews`, whose Python thread runs the review: the telemetry, the
safety test (a trip takes the frame lock, opens the loop and sends the
flat), the residual's publication. So the frame thread never runs Python
for a frame it handles (up to 2026-12-24 it did for every reviewed one, and
at 5 kHz that cost it most of its missed frames: docs/performance.md).
What stays Python runs between two calls of :func:`serve`, which comes
back:

* when another thread asks for the frame lock (``FrameLock``): a control
  verb, the status, the telemetry; the loop's state is theirs until they
  let go;
* with every frame, while the Python path has to take them (a calibration
  over the bus, another control law or reconstructor, or a law switched to
  live before :meth:`RtcNativePath.warm_later` has compiled :func:`serve`
  for it: ``handover``);
* after :data:`SILENCE_NS` without a datagram, and when stopped.

Frames only Zenoh brings (another host, a test's injection) come to the
loop's second socket, forwarded by a :class:`rtc.transport.inputs.Forwarder`.
Counters live in the int64 array ``st`` (``ST_*``).
"""
from __future__ import annotations

import logging
import threading

import numpy as np
from numba import njit
from numba.extending import overload

from rtc import kernels
from rtc.laws import predictive
from rtc.transport import local_link, native, sched, shared_ring, wire
from rtc.transport.inputs import Forwarder

log = logging.getLogger(__name__)

(ST_LAST_FRAME, ST_LAST_T_PUB, ST_FLIP, ST_CLOSED, ST_CLIPPED, ST_DARK, ST_FRAMES, ST_COMMANDS, ST_STALE,
 ST_MISSED, ST_SUPERSEDED, ST_RECEIVED, ST_VIA_LINK, ST_VIA_BUS, ST_POLLED, ST_DUE_NS, ST_IDS, ST_STAMPS,
 ST_KEPT, ST_LAST_CODE, ST_LAST_SIZE, ST_T_KEPT, ST_GENERATION) = range(23)
ST_LEN = 23
SILENCE_NS = 20_000_000  # serve() comes back to Python after this long with nothing on either socket
COUNTED = {"frames": ST_FRAMES, "commands": ST_COMMANDS, "stale": ST_STALE, "missed": ST_MISSED}  # FramePath.counts
STAMP_COLS = 7  # frame, then exposure, readout, wfs_publish, receive, compute, command (rtc.latency.STAMPS)
# rejects: native.REASONS (the wire's, then NaN), shape and dtype are among them
REJECT_REASONS = native.REASONS
_SHAPE, _DTYPE = native.REASONS.index(wire.Reason.SHAPE_MISMATCH), native.REASONS.index(wire.Reason.DTYPE_MISMATCH)
# serve()'s return: why it came back
STOPPED, SILENT, WANTED, HANDOVER = range(4)
# a review snapshot's stamps and state (Reviews.meta's columns)
RV_FRAME, RV_T_EXP, RV_T_READ, RV_T_DONE, RV_CLOSED, RV_CLIPPED, RV_GENERATION = range(7)
RV_LEN = 7
REVIEW_SLOTS = 1024  # snapshots the review thread may fall behind by before one is lost (0.2 s at 5 kHz)
REVIEW_PRIORITY_BELOW = 2  # the review thread's SCHED_FIFO priority: the frame thread's less this
IDS = 64  # identities noted per read of a socket
# identities of the last frames the link brought, which the Zenoh forwarder drops the copies of: at 5 kHz,
# with the copies in 2 ms batches and a forwarder thread held up on a full machine, copies came more than
# 64 frames late, and each one forwarded cost the loop a check
ID_RING = 1024


@njit(nogil=True, cache=True)
def emit(commands: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int, t_aux_ns: int, out: np.ndarray,
         dm_fd: int, dm_address: np.ndarray, shape: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray,
         ring_ctl: np.ndarray, window_ns: int, signal_fd: int, signal_address: np.ndarray, ts: np.ndarray) -> int:
    """Send ``commands`` to the DM's link and put their Zenoh copy on the ring; returns the publish stamp."""
    sent, t_pub, n = native.send(dm_fd, dm_address, out, commands.view(np.uint8), native.F4, shape, frame,
                                 t_exposure_ns, t_readout_ns, t_aux_ns, ts)
    # the Zenoh copy: in the window's batch, or at once where the link did not deliver the commands
    native.ring_put(ring_slots, ring_lengths, ring_ctl, out, n, window_ns if sent else 0, t_pub, signal_fd,
                    signal_address)
    return t_pub


def _law_frame(frame: np.ndarray, index: np.ndarray, v: np.ndarray, n_valid: float, n_bias: float, u: np.ndarray,
               leak: float, flat: np.ndarray, out: np.ndarray, closed: bool, lp: tuple, dry: bool) -> int:
    """In compiled code (:func:`_law_frame_typed`): the frame of the law whose parts are ``lp``
    (``Pipeline.law_parts``), or :data:`NOT_A_LAW` for the integrator's ``()``. Dispatched on ``lp``'s type,
    so that :func:`serve` compiled for the integrator holds no other law's code (a third of its compile)."""
    raise NotImplementedError("compiled code only")


NOT_A_LAW = -2


@overload(_law_frame, jit_options={"nogil": True})
def _law_frame_typed(frame, index, v, n_valid, n_bias, u, leak, flat, out, closed, lp,  # type: ignore[no-untyped-def]
                     dry):
    if len(lp) == 0:
        def integrator(frame, index, v, n_valid, n_bias, u, leak, flat, out, closed, lp,  # type: ignore[no-untyped-def]
                       dry):
            return NOT_A_LAW
        return integrator

    def predictive_law(frame, index, v, n_valid, n_bias, u, leak, flat, out, closed, lp,  # type: ignore[no-untyped-def]
                       dry):
        # rtc.laws.predictive.react with PredictiveLaw.law_parts; a rehearsal measures the modes alone
        if dry:
            predictive.measure(frame, index, v, lp[0], lp[1], lp[2], lp[3], n_valid, n_bias, lp[18])
            return 0
        return predictive.react(frame, index, v, lp[0], lp[1], lp[2], lp[3], lp[4], n_valid, n_bias, lp[5], lp[6],
                                lp[7], lp[8], lp[9], lp[10], lp[11], lp[12], lp[13], lp[14], lp[15], lp[16], lp[17],
                                u, leak, flat, out, closed)
    return predictive_law


@njit(nogil=True, cache=True)
def _react(row: np.ndarray, code: int, size: int, index: np.ndarray, v: np.ndarray, matrix: np.ndarray,
           scale: np.ndarray, cm_bias: np.ndarray, cm_ref: np.ndarray, n_valid: float, n_bias: float, y: np.ndarray,
           u: np.ndarray, leak: float, flat: np.ndarray, out: np.ndarray, closed: bool, lp: tuple,
           dry: bool) -> int:
    """The law's frame on the frame in ``row`` (uint16 or float32): another law's (:func:`_law_frame`, with
    its parts ``lp``), else the integrator's, ``rtc.kernels.react`` (``react_int8`` with row scales);
    ``dry``: a rehearsal, open loop, which changes no state of the law."""
    body = row[native.HEADER:native.HEADER + size]
    if code == native.U2:
        frame16 = body.view(np.uint16)
        n = _law_frame(frame16, index, v, n_valid, n_bias, u, leak, flat, out, closed, lp, dry)
        if n != NOT_A_LAW:
            return n
        if scale.size:
            return kernels.react_int8(frame16, index, v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u,
                                      leak, flat, out, closed)
        return kernels.react(frame16, index, v, matrix, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, out,
                             closed)
    frame32 = body.view(np.float32)
    n = _law_frame(frame32, index, v, n_valid, n_bias, u, leak, flat, out, closed, lp, dry)
    if n != NOT_A_LAW:
        return n
    if scale.size:
        return kernels.react_int8(frame32, index, v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak,
                                  flat, out, closed)
    return kernels.react(frame32, index, v, matrix, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, out, closed)


@njit(nogil=True, cache=True)
def _note_review(y: np.ndarray, commands: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int,
                 t_done: int, st: np.ndarray, rv_y: np.ndarray, rv_cmd: np.ndarray, rv_meta: np.ndarray,
                 rv_ctl: np.ndarray, window_ns: int, rv_fd: int, rv_address: np.ndarray) -> None:
    """A reviewed frame's snapshot into the next slot of :class:`Reviews`, then wake its thread (at once
    with ``window_ns`` 0, else once the window's first snapshot is that old: ``native.written``)."""
    seq = rv_ctl[0]
    k = seq % rv_y.shape[0]
    rv_y[k, :] = y
    rv_cmd[k, :] = commands
    rv_meta[k, RV_FRAME] = frame
    rv_meta[k, RV_T_EXP] = t_exposure_ns
    rv_meta[k, RV_T_READ] = t_readout_ns
    rv_meta[k, RV_T_DONE] = t_done
    rv_meta[k, RV_CLOSED] = st[ST_CLOSED]
    rv_meta[k, RV_CLIPPED] = st[ST_CLIPPED]
    rv_meta[k, RV_GENERATION] = st[ST_GENERATION]
    native.written(rv_ctl, window_ns, t_done, rv_fd, rv_address)


@njit(nogil=True, cache=True)
def _seen(meta: np.ndarray, id_ring: np.ndarray) -> bool:
    """Whether the kept datagram (``meta``) is one the link brought (its identity is in ``id_ring``)."""
    frame, t_pub = meta[native.META_FRAME], meta[native.META_T_PUB]
    for j in range(id_ring.shape[0]):
        if id_ring[j, 0] == frame and id_ring[j, 1] == t_pub:
            return True
    return False


@njit(nogil=True, cache=True)
def _frame_ok(row: np.ndarray, frame_shape: np.ndarray, rejects: np.ndarray) -> bool:
    """The frame path's own checks after the wire's (``FramePath.check``): the shape, then the dtype."""
    ndim = np.int64(row[7])
    ok = ndim == frame_shape[0]
    if ok:
        for d in range(ndim):
            if native._u32(row, 8 + 4 * d) != frame_shape[1 + d]:
                ok = False
    if not ok:
        rejects[_SHAPE] += 1
        return False
    code = np.int64(row[6])
    if code != native.U2 and code != native.F4:
        rejects[_DTYPE] += 1
        return False
    return True


@njit(nogil=True, cache=True)
def _handle(row: np.ndarray, good: int, meta: np.ndarray, t_receive: int, via: int, polled: bool,
            period_ns: int, review_every: int, index: np.ndarray, v: np.ndarray, matrix: np.ndarray,
            scale: np.ndarray, cm_bias: np.ndarray, cm_ref: np.ndarray, n_valid: float, n_bias: float,
            y: np.ndarray, u: np.ndarray, leak: float, flat: np.ndarray, lp: tuple, outs: np.ndarray,
            last: np.ndarray, st: np.ndarray, stamps: np.ndarray, cmd_out: np.ndarray, dm_fd: int,
            dm_address: np.ndarray, cmd_shape: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray,
            ring_ctl: np.ndarray,
            window_ns: int, signal_fd: int, signal_address: np.ndarray, ts: np.ndarray, rv_y: np.ndarray,
            rv_cmd: np.ndarray, rv_meta: np.ndarray, rv_ctl: np.ndarray, rv_fd: int, rv_address: np.ndarray) -> None:
    """One kept frame, as ``FramePath.on_frame`` handles it in real time; every ``review_every``-th (by its
    counter) goes to the review (:func:`_note_review`)."""
    frame = meta[native.META_FRAME]
    t_pub = meta[native.META_T_PUB]
    if frame == st[ST_LAST_FRAME] and t_pub == st[ST_LAST_T_PUB]:  # a copy of the frame handled (both ways)
        st[ST_SUPERSEDED] += good
        return
    st[ST_SUPERSEDED] += good - 1
    if via == ST_VIA_BUS and t_pub <= st[ST_LAST_T_PUB]:  # a Zenoh copy older than the frame handled
        st[ST_SUPERSEDED] += 1
        return
    if frame <= st[ST_LAST_FRAME]:
        st[ST_STALE] += 1
        return
    if st[ST_LAST_FRAME] >= 0:
        st[ST_MISSED] += frame - st[ST_LAST_FRAME] - 1
    st[ST_LAST_FRAME] = frame
    st[ST_LAST_T_PUB] = t_pub
    st[via] += 1
    if polled:
        st[ST_POLLED] += 1
    if period_ns > 0:
        st[ST_DUE_NS] = t_receive + period_ns
    code = meta[native.META_CODE]
    size = meta[native.META_SIZE]
    closed = st[ST_CLOSED] == 1
    flip = st[ST_FLIP]
    n = _react(row, code, size, index, v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat,
               outs[flip], closed, lp, False)
    t_done = native.now_ns(ts)
    st[ST_DARK] = n < 0
    if closed and n >= 0:
        st[ST_CLIPPED] = n
        flip = 1 - flip
        st[ST_FLIP] = flip
    t_command = 0
    if closed:  # the commands in force: the new ones, or those held (a dark frame)
        t_command = emit(outs[1 - flip], frame, meta[native.META_T_EXP], meta[native.META_T_READ], t_done,
                         cmd_out, dm_fd, dm_address, cmd_shape, ring_slots, ring_lengths, ring_ctl, window_ns,
                         signal_fd, signal_address, ts)
        st[ST_COMMANDS] += 1
    k = st[ST_STAMPS] % stamps.shape[0]
    stamps[k, 0] = frame
    stamps[k, 1] = meta[native.META_T_EXP]
    stamps[k, 2] = meta[native.META_T_READ]
    stamps[k, 3] = t_pub
    stamps[k, 4] = t_receive
    stamps[k, 5] = t_done
    stamps[k, 6] = t_command
    st[ST_STAMPS] += 1  # x86: the row is visible before the count (stores are not reordered)
    st[ST_FRAMES] += 1
    n_bytes = native.HEADER + size  # kept for the rehearsals while polling
    native.copy_into(last, 0, row, n_bytes)
    st[ST_LAST_CODE] = code
    st[ST_LAST_SIZE] = size
    if frame % review_every == 0:
        _note_review(y, outs[1 - flip], frame, meta[native.META_T_EXP], meta[native.META_T_READ], t_done, st, rv_y,
                     rv_cmd, rv_meta, rv_ctl, window_ns, rv_fd, rv_address)


@njit(nogil=True, cache=True)
def serve(fd: int, fwd_fd: int, rows: np.ndarray, fwd_rows: np.ndarray, any_shape: np.ndarray,
          frame_shape: np.ndarray, rejects: np.ndarray, ids: np.ndarray, id_ring: np.ndarray, meta: np.ndarray,
          fwd_meta: np.ndarray, period_ns: int, lead_ns: int, review_every: int, handover: bool,
          index: np.ndarray, v: np.ndarray, matrix: np.ndarray, scale: np.ndarray, cm_bias: np.ndarray,
          cm_ref: np.ndarray, n_valid: float, n_bias: float, y: np.ndarray, u: np.ndarray, leak: float,
          flat: np.ndarray, lp: tuple, outs: np.ndarray, dry_y: np.ndarray, dry_v: np.ndarray,
          dry_out: np.ndarray,
          last: np.ndarray, st: np.ndarray, stamps: np.ndarray, cmd_out: np.ndarray, dm_fd: int,
          dm_address: np.ndarray, cmd_shape: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray,
          ring_ctl: np.ndarray, window_ns: int, signal_fd: int, signal_address: np.ndarray, wanted: np.ndarray,
          stop: np.ndarray, ts: np.ndarray, rv_y: np.ndarray, rv_cmd: np.ndarray, rv_meta: np.ndarray,
          rv_ctl: np.ndarray, rv_fd: int, rv_address: np.ndarray) -> int:
    """The frame loop, until it has something for Python (the module docstring; the return says what).

    ``fd``: the link's socket; ``fwd_fd``: the Zenoh forwarder's. With ``handover`` every kept frame comes
    back (:data:`HANDOVER`, its row in ``st[ST_KEPT]``: 0, 1 of ``rows``, 2, 3 of ``fwd_rows``; when it was
    received in ``st[ST_T_KEPT]``) unhandled.
    """
    while stop[0] == 0 and wanted[0] == 0:
        polled = False
        due = st[ST_DUE_NS]
        if lead_ns > 0 and due > 0 and not handover:  # busy-wait around the due time, rehearsing meanwhile
            st[ST_DUE_NS] = 0
            native.wait_readable(fd, due - lead_ns, ts)
            give_up = due + lead_ns
            while not native.readable(fd) and native.now_ns(ts) < give_up and wanted[0] == 0:
                if st[ST_LAST_SIZE] > 0:
                    _react(last, st[ST_LAST_CODE], st[ST_LAST_SIZE], index, dry_v, matrix, scale, cm_bias, cm_ref,
                           n_valid, n_bias, dry_y, u, leak, flat, dry_out, False, lp, True)
            polled = native.readable(fd)
        if not polled and not native.wait_either(fd, fwd_fd, SILENCE_NS):
            return SILENT
        received, n_ids, good, kept, t_receive, _woken = native.take(fd, rows, False, 0, any_shape, True, ts,
                                                                     rejects, ids, meta)
        native.note_ids(ids, n_ids, id_ring, st, ST_IDS)
        fwd, fwd_ids, fwd_good, fwd_kept, fwd_t, _w = native.take(fwd_fd, fwd_rows, False, 0, any_shape, True, ts,
                                                                  rejects, ids, fwd_meta)
        st[ST_RECEIVED] += received + fwd
        if fwd_kept >= 0 and _seen(fwd_meta, id_ring):  # a late Zenoh copy of a frame the link brought
            st[ST_SUPERSEDED] += fwd_good
            fwd_kept = -1
        native.note_ids(ids, fwd_ids, id_ring, st, ST_IDS)
        if kept >= 0 and not _frame_ok(rows[kept], frame_shape, rejects):
            kept = -1
        if fwd_kept >= 0 and not _frame_ok(fwd_rows[fwd_kept], frame_shape, rejects):
            fwd_kept = -1
        if handover and (kept >= 0 or fwd_kept >= 0):
            st[ST_KEPT] = kept if kept >= 0 else 2 + fwd_kept
            st[ST_SUPERSEDED] += max(good, 0) + max(fwd_good, 0) - 1
            st[ST_T_KEPT] = t_receive if kept >= 0 else fwd_t
            return HANDOVER
        if kept >= 0:
            _handle(rows[kept], good, meta, t_receive, ST_VIA_LINK, polled, period_ns, review_every, index, v,
                    matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, lp, outs, last, st,
                    stamps, cmd_out, dm_fd, dm_address, cmd_shape, ring_slots, ring_lengths, ring_ctl, window_ns,
                    signal_fd, signal_address, ts, rv_y, rv_cmd, rv_meta, rv_ctl, rv_fd, rv_address)
        if fwd_kept >= 0:
            _handle(fwd_rows[fwd_kept], fwd_good, fwd_meta, fwd_t, ST_VIA_BUS, False, period_ns, review_every, index,
                    v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, lp, outs, last, st,
                    stamps, cmd_out, dm_fd, dm_address, cmd_shape, ring_slots, ring_lengths, ring_ctl, window_ns,
                    signal_fd, signal_address, ts, rv_y, rv_cmd, rv_meta, rv_ctl, rv_fd, rv_address)
    return STOPPED if stop[0] != 0 else WANTED


class Rejects:
    """The frames' reject counts as :class:`rtc.transport.wire.RejectCounter` reports them: the compiled
    loop's and the forwarder's together."""

    def __init__(self, counts: np.ndarray, forwarder: wire.RejectCounter) -> None:
        self._counts, self._forwarder = counts, forwarder

    def as_dict(self) -> dict[str, int]:
        return native.merged_rejects(REJECT_REASONS, self._counts, self._forwarder)

    @property
    def total(self) -> int:
        return int(self._counts.sum()) + self._forwarder.total


class Reviews:
    """The reviewed frames' snapshots, from the compiled loop (:func:`_note_review`) to a Python thread.

    The loop writes each snapshot into the next of ``slots`` slots and wakes the thread with an empty
    datagram on a socket of this object's own: at once where the linked streams' Zenoh copies go one by
    one, else once per batch window (``runtime.bus.batch_us``, as those copies), so that at 5 kHz one pass
    reviews several snapshots (a snapshot that no later one follows waits at most the thread's 0.1 s
    timeout). The thread (:meth:`run`) hands the snapshots not yet
    reviewed, oldest first, to ``review(y, commands, meta)`` all at once (copies, one row per snapshot;
    ``meta``: the ``RV_*`` columns), so that a thread that fell behind catches up in one pass. Snapshots it
    fell more than ``slots`` behind on, or that were overwritten while it copied them, are lost and
    counted in :attr:`lost`.
    """

    def __init__(self, n_act: int, slots: int = REVIEW_SLOTS) -> None:
        self.y = np.zeros((slots, n_act), np.float32)
        self.commands = np.zeros((slots, n_act), np.float32)
        self.meta = np.zeros((slots, RV_LEN), np.int64)
        self.ctl = np.zeros(3, np.int64)  # snapshots written, written at the last wake, first since (RING_*)
        self.done = 0  # snapshots taken
        self.lost = 0
        self._waker = native.Waker("reviews", 0.1)
        self.signal_fd, self.signal_address = self._waker.signal_fd, self._waker.signal_address
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.policy = "other"

    def start(self, review, realtime: int = 0) -> None:
        """Review on a thread of its own, at ``SCHED_FIFO`` priority ``realtime`` (0: the caller's policy)."""
        self._thread = threading.Thread(target=self.run, args=(review, realtime), name="rtc review", daemon=True)
        self._thread.start()

    def run(self, review, realtime: int = 0) -> None:
        if realtime:
            sched.set_realtime(realtime)
        self.policy = sched.policy()
        while not self._stop.is_set():
            try:  # a wake-up whose snapshots an earlier pass took makes an empty pass
                self._waker.sock.recv(1)
            except (TimeoutError, OSError):
                pass
            if self._stop.is_set():
                break
            try:
                self.drain(review)
            except Exception:  # noqa: BLE001 - one failed review must not end the thread
                log.exception("reviewing frames failed")

    def drain(self, review) -> int:
        """Review every snapshot written since the last call; how many."""
        seq = int(self.ctl[0])
        k = len(self.meta)
        start = max(self.done, seq - k)
        self.lost += start - self.done
        self.done = seq
        if start == seq:
            return 0
        rows = np.arange(start, seq) % k
        y, commands, meta = self.y[rows], self.commands[rows], self.meta[rows]  # copies
        overwritten = max(0, int(self.ctl[0]) - k - start)  # written again while being copied: the oldest
        self.lost += min(overwritten, rows.size)
        if overwritten >= rows.size:
            return 0
        review(y[overwritten:], commands[overwritten:], meta[overwritten:])
        return rows.size - overwritten

    def close(self) -> None:
        self._stop.set()
        self._waker.wake()
        if self._thread is not None:
            self._thread.join(2.0)
        self._waker.close()


class RtcNativePath:
    """The RTC's frame path (:func:`serve`) on a thread of its own, with its Zenoh side.

    It answers what the Reporter asks a :class:`rtc.transport.inputs.SampleQueue` (``rejects``,
    ``superseded``, ``via_link``, ``via_bus``, ``polled``, ``policy``). :meth:`start` begins serving
    ``path`` (``rtc.node.frame_path.FramePath``), which it drives: ``path.native_turn`` runs between two
    calls of :func:`serve`.

    Parameters
    ----------
    session : zenoh.Session
    frame_key, frame_link : str, bytes
        The WFS frames' key and the link address this process binds.
    command : rtc.transport.bus.Publisher
        ``dm/command`` (its link goes to the DM; its Zenoh copies go from the ring).
    frame_shape : tuple of int
    n_act : int
    period_ns, lead_ns : int
        Busy-wait from ``lead_ns`` before each frame is due (``lead_ns`` 0: block).
    window_ns : int
        The Zenoh copies' batch window (0: one message per command).
    realtime : int
        ``SCHED_FIFO`` priority of the frame thread.
    stamp_rows : int
        Frames' latency stamps kept until Python takes them.
    cpus : set of int, optional
        The CPU the frame thread moves to (``NodeContext.loop_cpus``: the loop's threads sharing one); None:
        where the process runs.
    """

    def __init__(self, session, frame_key: str, frame_link: bytes, command, frame_shape: tuple[int, ...],
                 n_act: int, period_ns: int, lead_ns: int, window_ns: int, realtime: int,
                 stamp_rows: int = 8192, cpus: set[int] | None = None) -> None:
        self.key = frame_key
        self._link = local_link.LinkReceiver(frame_link, timeout_s=0.02)
        self.rows = np.zeros((2, 1 << 16), np.uint8)
        self.fwd_rows = np.zeros((2, 1 << 16), np.uint8)
        self.any_shape = native.want(None)[1]
        self.frame_shape = native.want(("<u2", tuple(frame_shape)))[1]
        self.counts = np.zeros(len(REJECT_REASONS), np.int64)
        self.ids = np.zeros((IDS, 2), np.int64)
        self.id_ring = np.full((ID_RING, 2), -1, np.int64)
        self.meta = np.zeros(native.META_LEN, np.int64)
        self.fwd_meta = np.zeros(native.META_LEN, np.int64)
        self.last = np.zeros(1 << 16, np.uint8)
        self.st = np.zeros(ST_LEN, np.int64)
        self.st[ST_LAST_FRAME] = -1
        self.stamps = np.zeros((stamp_rows, STAMP_COLS), np.int64)
        self.taken = 0  # stamp rows Python took (FramePath, under its latency lock)
        link = command.link
        self._dm_fd = link.fileno() if link is not None else -1
        self._dm_address = native.sockaddr(link.address if link is not None else b"\0ghost-none")
        self.cmd_shape = np.zeros(1 + wire.MAX_NDIM, np.int64)
        self.cmd_shape[0], self.cmd_shape[1] = 1, n_act
        self.cmd_out = np.zeros(native.HEADER + 4 * n_act, np.uint8)
        zpub = command.zenoh
        # the commands' ring in shared memory, which the recorder reads (rtc.recording.rings)
        self._served = shared_ring.ServedRing(lambda p, a: zpub.put(p, attachment=a), "dm/command",
                                              self.cmd_out.size, window_ns, period_ns,
                                              link.address if link is not None else None)
        self.ring = self._served.ring
        self.window_ns = window_ns
        self.stop = np.zeros(1, np.int64)
        self.ts = np.zeros(2, np.int64)
        self._ts_python = np.zeros(2, np.int64)
        self.period_ns, self.lead_ns, self.realtime, self.cpus = period_ns, lead_ns, realtime, cpus
        self.thread_cpus: str | None = None  # the CPUs the frame thread runs on (set by it)
        self.policy = "other"
        self.reviews = Reviews(n_act)
        self.bus = Forwarder(session, frame_key, frame_link, self.id_ring)  # what only Zenoh brings
        self.rejects = Rejects(self.counts, self.bus.rejects)
        self._thread: threading.Thread | None = None
        self.queued_at_start = 0  # frames dropped unread when the loop started (discard_queued)
        self._warmed: set[tuple] = set()  # laws (_law_key) serve() is compiled for
        self._warming: set[tuple] = set()
        self._warm_lock = threading.Lock()

    # --- what the Reporter reads
    @property
    def superseded(self) -> int:
        return int(self.st[ST_SUPERSEDED])

    @property
    def via_link(self) -> int:
        return int(self.st[ST_VIA_LINK])

    @property
    def via_bus(self) -> int:
        return int(self.st[ST_VIA_BUS])

    @property
    def polled(self) -> int:
        return int(self.st[ST_POLLED])

    @property
    def review_policy(self) -> str:
        """The review thread's scheduling policy and priority."""
        return self.reviews.policy

    @property
    def reviews_lost(self) -> int:
        """Reviewed frames' snapshots the review thread lost (it fell :data:`REVIEW_SLOTS` behind)."""
        return self.reviews.lost

    @property
    def linked(self) -> bool:
        return True

    def wake(self) -> None:
        """Interrupt :func:`serve`'s wait (an empty datagram on the link)."""
        self._link.wake()

    def discard_queued(self) -> int:
        """Drop, unread, the frames both sockets queued before the loop starts; how many.

        They were sent while the RTC was being built (compiling its kernels, on a cold cache, for tens of
        seconds): the last of them is that old, and handling it would put its age into the latency and a
        gap of every frame since into ``missed``.
        """
        n = 0
        while self._link.try_recv() is not None:
            n += 1
        while True:
            try:
                self.bus.inbox.recv(local_link.MAX_DATAGRAM)
            except BlockingIOError:
                break
            n += 1
        self.queued_at_start += n
        return n

    # --- the frame thread
    def start(self, turn, review) -> None:
        """Serve on a thread of its own, from the first frame sent after this call (:meth:`discard_queued`);
        ``turn(self)`` runs :func:`serve` once and what follows it; ``review(y, commands, meta)`` reviews each
        snapshot of :class:`Reviews` on the review thread."""
        self.discard_queued()
        # below the frame thread and Zenoh's threads (bus_priority, one below it by default), above every
        # other thread: on a full machine, at a normal priority, it fell seconds behind
        self.reviews.start(review, max(0, self.realtime - REVIEW_PRIORITY_BELOW) if self.realtime else 0)

        def run() -> None:
            if self.realtime:
                sched.set_realtime(self.realtime)
            sched.pin_thread(self.cpus)
            self.policy, self.thread_cpus = sched.policy(), sched.cpus()
            while self.stop[0] == 0:
                try:
                    turn(self)
                except Exception:  # noqa: BLE001 - a failure on one frame (a law's, a remote policy's) must not
                    # end the loop: counted and logged, as SampleQueue does for the Python path
                    self.bus.rejects.count(wire.Reason.CALLBACK_ERROR)
                    log.exception("handling a frame of %s failed", self.key)

        self._thread = threading.Thread(target=run, name=f"link {self.key}", daemon=True)
        self._thread.start()

    @staticmethod
    def _law_key(law: tuple) -> tuple:
        """What :func:`serve`'s compiled code for ``law`` depends on: its parts' types."""
        return tuple((a.dtype.str, a.ndim) for a in law)

    def ready(self, law: tuple) -> bool:
        """Whether :func:`serve` is compiled (or loaded from numba's cache) for a law with parts ``law``."""
        return self._law_key(law) in self._warmed

    def warm(self, parts: tuple, review_every: int, law: tuple = ()) -> None:
        """Compile (or load from numba's cache) :func:`serve` for these ``parts`` and ``law``, and :func:`emit`,
        before frames come (or before a new law is swapped in): :func:`serve`, stopped, returns at once; its
        state and :func:`emit`'s are copies, so that the loop may serve meanwhile."""
        self._serve(parts, review_every, False, np.zeros(1, np.int64), law, np.ones(1, np.int64), self.st.copy())
        slots, lengths, ctl = np.zeros((1, self.cmd_out.size), np.uint8), np.zeros(1, np.int64), np.zeros(4, np.int64)
        emit(np.zeros(self.cmd_shape[1], np.float32), 0, 0, 0, 0, np.zeros_like(self.cmd_out), -1,
             native.sockaddr(b"\0ghost-warm-up-nobody"), self.cmd_shape, slots, lengths, ctl, 0, -1,
             native.sockaddr(b"\0ghost-warm-up-nobody"), np.zeros(2, np.int64))
        self._warmed.add(self._law_key(law))

    def warm_later(self, parts: tuple, review_every: int, law: tuple) -> threading.Thread | None:
        """:meth:`warm` on a thread of its own at an ordinary priority, unless :meth:`ready` or already under
        way (the thread, or None): a law switched to live whose :func:`serve` numba has not compiled yet would
        otherwise hold the control verb for as long as that takes (about half a minute). Until it is ready
        the frames are handed over to Python (``FramePath.native_turn``), which runs the same law."""
        key = self._law_key(law)
        with self._warm_lock:
            if key in self._warmed or key in self._warming:
                return None
            self._warming.add(key)

        def run() -> None:
            try:
                with sched.ordinary():
                    self.warm(parts, review_every, law)
            except Exception:  # noqa: BLE001 - the frames stay with Python
                log.exception("compiling the frame loop for a new law failed")
            finally:
                with self._warm_lock:
                    self._warming.discard(key)

        thread = threading.Thread(target=run, name="rtc warm-up", daemon=True)
        thread.start()
        return thread

    def serve(self, parts: tuple, review_every: int, handover: bool, wanted: np.ndarray, law: tuple = ()) -> int:
        """:func:`serve` with ``parts`` (``Pipeline.loop_parts``) and ``law`` (``Pipeline.law_parts``: ``()``
        for the integrator)."""
        self.st[ST_FLIP] = parts[13]
        return self._serve(parts, review_every, handover, wanted, law, self.stop, self.st)

    def _serve(self, parts: tuple, review_every: int, handover: bool, wanted: np.ndarray, law: tuple,
               stop: np.ndarray, st: np.ndarray) -> int:
        (index, v, matrix, scale, cm_bias, cm_ref, n_valid, n_bias, y, u, leak, flat, outs, _flip, dry) = parts
        return serve(self._link.fileno(), self.bus.inbox.fileno(), self.rows, self.fwd_rows, self.any_shape,
                     self.frame_shape, self.counts, self.ids, self.id_ring, self.meta, self.fwd_meta,
                     self.period_ns, self.lead_ns, review_every, handover, index, v, matrix, scale, cm_bias, cm_ref,
                     n_valid, n_bias, y, u, leak, flat, law, outs, dry[0], dry[1], dry[2], self.last, st,
                     self.stamps, self.cmd_out, self._dm_fd, self._dm_address, self.cmd_shape, self.ring.slots,
                     self.ring.lengths, self.ring.ctl, self.window_ns, self.ring.signal_fd,
                     self.ring.signal_address, wanted, stop, self.ts, self.reviews.y, self.reviews.commands,
                     self.reviews.meta, self.reviews.ctl, self.reviews.signal_fd, self.reviews.signal_address)

    def handed_over(self) -> tuple[wire.Sample, int]:
        """The frame :func:`serve` handed over, and when it was received."""
        kept = int(self.st[ST_KEPT])
        rows, meta = (self.rows, self.meta) if kept < 2 else (self.fwd_rows, self.fwd_meta)
        sample = native.sample_of(rows[kept % 2], meta, self.key)
        if kept < 2:
            self.st[ST_VIA_LINK] += 1
        else:
            self.st[ST_VIA_BUS] += 1
        return sample, int(self.st[ST_T_KEPT])

    def emit(self, commands: np.ndarray, frame: int, t_exposure_ns: int, t_readout_ns: int, t_aux_ns: int) -> int:
        """Send commands from Python (the caller holds the frame lock: the loop is out of :func:`serve`)."""
        c = np.ascontiguousarray(commands, np.float32)
        return emit(c, native.signed(frame), t_exposure_ns, t_readout_ns, t_aux_ns, self.cmd_out, self._dm_fd,
                    self._dm_address, self.cmd_shape, self.ring.slots, self.ring.lengths, self.ring.ctl,
                    self.window_ns, self.ring.signal_fd, self.ring.signal_address, self._ts_python)

    def new_stamps(self) -> tuple[np.ndarray, np.ndarray]:
        """(frames, stamps (n, 6)) of the frames handled since the last call (the caller holds the latency lock)."""
        end = int(self.st[ST_STAMPS])
        cap = self.stamps.shape[0]
        start = max(self.taken, end - cap)
        self.taken = end
        if start == end:
            return np.zeros(0, np.int64), np.zeros((0, STAMP_COLS - 1), np.int64)
        rows = self.stamps[np.arange(start, end) % cap]
        return rows[:, 0].copy(), rows[:, 1:].copy()

    def close(self) -> None:
        self.stop[0] = 1
        self._link.wake()
        if self._thread is not None:
            self._thread.join(2.0)
        self.reviews.close()
        self.bus.close()
        self._served.close()
        self._link.close()
