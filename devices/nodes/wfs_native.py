"""The WFS camera's exposure path in compiled code: the linear camera's frames from the clock to the link.

In real time on one host, with the linear camera (``runtime.wfs.camera``) and its float32 interaction
matrix, the exposure thread runs :func:`expose_frames`, one compiled loop that holds no GIL: it waits
for each exposure's deadline on the wall clock (skipping and counting the ones it is late for, as
``rtc.transport.shell.Pacer`` does), takes the newest DM state the link brought (checked as
:func:`rtc.transport.wire.decode` does), makes the frame from the current reference
(``devices.linear_camera``: the first-order response to the DM's change, then photon and read noise),
writes it straight into its datagram, sends it to the RTC's link and puts it on the frame's
:class:`rtc.transport.native.Ring` for the Zenoh copies, then draws the next frame's standard normals
from the camera's own generator (numba's ``Generator.standard_normal``, which gives NumPy's numbers:
the frames are the Python camera's, bit for bit) before it sleeps until the next deadline. The loop
runs on a thread of its own and comes back to Python only when stopped (:meth:`WfsNativePath.run`).
A Python thread of their own drew the normals before: on
a full machine it fell behind, the exposure thread drew the blocks itself, outside its loop, and it
skipped exposures meanwhile (docs/performance.md). The reference worker (a Python thread) writes
each new reference into the slot the loop does not read, then flips ``ref_ctl``. DM states only
Zenoh brings are forwarded to the same socket (:class:`rtc.transport.inputs.Forwarder`).
"""
from __future__ import annotations

import threading

import numpy as np
from numba import njit

from calibration.matrices import mvm_f32
from devices.linear_camera import LinearisedCamera, LinearReference, expose_gaussian
from rtc.transport import local_link, native, sched, shared_ring, wire
from rtc.transport.inputs import Forwarder

# st: the loop's state and counters
(ST_LAST, ST_SKIPPED, ST_PUBLISHED, ST_FLIP, ST_DM_FRAME, ST_DM_T_PUB, ST_VIA_LINK, ST_SUPERSEDED, ST_RECEIVED,
 ST_VIA_BUS, ST_Z_READY, ST_IDS) = range(12)
ST_LEN = 12
IDS = 64
EXPOSURE_JOIN_S = 2.0  # the exposure thread ends within a frame of the stop (a far deadline: within 50 ms)


@njit(nogil=True, cache=True)
def _take_state(fd: int, rows: np.ndarray, dm_shape: np.ndarray, rejects: np.ndarray, ids: np.ndarray,
                id_ring: np.ndarray, meta: np.ndarray, cells: np.ndarray, commands: np.ndarray, st: np.ndarray,
                via: int, ts: np.ndarray) -> None:
    """Every DM state queued on socket ``fd``, checked; the newest, if newer than the one held, becomes the
    DM's commands (``via`` counts where it came from)."""
    received, n_ids, good, kept, _t, _woken = native.take(fd, rows, False, native.F4, dm_shape, True, ts, rejects,
                                                          ids, meta)
    native.note_ids(ids, n_ids, id_ring, st, ST_IDS)
    st[ST_RECEIVED] += received
    if kept < 0:
        return
    if meta[native.META_T_PUB] <= st[ST_DM_T_PUB]:
        st[ST_SUPERSEDED] += good
        return
    st[ST_SUPERSEDED] += good - 1
    st[via] += 1
    grid = rows[kept, native.HEADER:native.HEADER + 4 * dm_shape[1] * dm_shape[2]].view(np.float32)
    flip = 1 - st[ST_FLIP]
    for a in range(commands.shape[1]):
        commands[flip, a] = grid[cells[a]]
    st[ST_FLIP] = flip
    st[ST_DM_FRAME] = meta[native.META_FRAME]
    st[ST_DM_T_PUB] = meta[native.META_T_PUB]


@njit(nogil=True, cache=True)
def expose_frames(stop: np.ndarray, period_ns: int, epoch_ns: int, st: np.ndarray,
                  fd: int, fwd_fd: int, rows: np.ndarray, fwd_rows: np.ndarray, dm_shape: np.ndarray,
                  rejects: np.ndarray, ids: np.ndarray, id_ring: np.ndarray, meta: np.ndarray, fwd_meta: np.ndarray,
                  cells: np.ndarray, commands: np.ndarray,
                  ref_ctl: np.ndarray, e0: np.ndarray, c0: np.ndarray, scale: np.ndarray,
                  im: np.ndarray, index: np.ndarray, dc: np.ndarray, de: np.ndarray, z: np.ndarray,
                  rng: np.random.Generator, photon_noise: bool, read_noise_e: float, gain_e_per_adu: float,
                  bias_adu: float, full_scale_adu: float, out: np.ndarray, frame_shape: np.ndarray, out_fd: int,
                  out_address: np.ndarray, ring_slots: np.ndarray, ring_lengths: np.ndarray, ring_ctl: np.ndarray,
                  window_ns: int, signal_fd: int, signal_address: np.ndarray, ts: np.ndarray,
                  sleep_ts: np.ndarray) -> int:
    """Expose until ``stop[0]`` is set; how many it exposed. ``z`` holds the next frame's standard normals
    (n_pix) once ``st[ST_Z_READY]``, drawn from ``rng``."""
    n_pix = e0.shape[1]
    n_act = commands.shape[1]
    pixels = out[native.HEADER:native.HEADER + 2 * n_pix].view(np.uint16)
    exposed = 0
    while stop[0] == 0:
        if st[ST_Z_READY] == 0:  # the first frame's normals
            z[:] = rng.standard_normal(n_pix, dtype=np.float32)
            st[ST_Z_READY] = 1
        now = native.now_ns(ts)
        passed = (now - epoch_ns) // period_ns
        last = st[ST_LAST]
        k = max(last + 1, passed) if last >= 0 else max(passed + 1, 0)
        if last >= 0:
            st[ST_SKIPPED] += k - last - 1
        st[ST_LAST] = k
        due = epoch_ns + k * period_ns
        while due - now > 50_000_000 and stop[0] == 0:  # a far deadline (the bench's epoch): stop is heard
            native.sleep_until(now + 50_000_000, sleep_ts)
            now = native.now_ns(ts)
        if due > now:
            native.sleep_until(due, sleep_ts)
        if stop[0] != 0:
            break
        t_exposure = native.now_ns(ts)
        # the newest DM state the link brought, then what only Zenoh brought (forwarded)
        _take_state(fd, rows, dm_shape, rejects, ids, id_ring, meta, cells, commands, st, ST_VIA_LINK, ts)
        _take_state(fwd_fd, fwd_rows, dm_shape, rejects, ids, id_ring, fwd_meta, cells, commands, st, ST_VIA_BUS, ts)
        # the frame: the reference, the response to the DM's change since it, the noise, the ADC
        r = ref_ctl[0]
        c = commands[st[ST_FLIP]]
        for a in range(n_act):
            dc[a] = c[a] - c0[r, a]
        mvm_f32(im, dc, de)
        expose_gaussian(e0[r], index, de, scale[r], z, photon_noise, read_noise_e, gain_e_per_adu, bias_adu,
                        full_scale_adu, pixels)
        st[ST_Z_READY] = 0
        t_readout = native.now_ns(ts)
        sent, t_pub, n = native.send_in_place(out_fd, out_address, out, 2 * n_pix, native.U2, frame_shape, k,
                                              t_exposure, t_readout, max(st[ST_DM_FRAME], 0), ts)
        # the Zenoh copy: in the window's batch, or at once where the link did not deliver the frame
        native.ring_put(ring_slots, ring_lengths, ring_ctl, out, n, window_ns if sent else 0, t_pub, signal_fd,
                        signal_address)
        st[ST_PUBLISHED] += 1
        exposed += 1
        # the next frame's normals, while the CPU waits for its deadline anyway (a new array: numba's
        # generator has no out=; 5 kB)
        z[:] = rng.standard_normal(n_pix, dtype=np.float32)
        st[ST_Z_READY] = 1
    return exposed


class WfsNativePath:
    """The WFS camera's exposure loop (:func:`expose_frames`) and what it needs from Python.

    Parameters
    ----------
    session : zenoh.Session
    state_key, state_link : str, bytes
        The DM state's key and the link address this process binds.
    frame_publisher : rtc.transport.bus.Publisher
        The WFS frame's publisher (its link goes to the RTC; its Zenoh copies go from the ring).
    linear : LinearisedCamera
        The linear camera (float32 interaction matrix, Gaussian noise).
    cells, dm_shape :
        The actuators' cells in the DM state's map, and the map's shape.
    commands : ndarray
        The DM's commands before the first state arrives.
    rate_hz, epoch_ns :
        Exposures at ``epoch_ns + k / rate_hz``.
    window_ns : int
        The Zenoh copies' batch window (0: one message per frame).
    realtime : int
        ``SCHED_FIFO`` priority of the exposure thread (0: not real-time).
    cpus : set of int, optional
        The CPU the exposure thread moves to (``NodeContext.loop_cpus``: the loop's threads sharing one); None:
        where the process runs.
    """

    def __init__(self, session, state_key: str, state_link: bytes, frame_publisher, linear: LinearisedCamera,
                 cells: np.ndarray, dm_shape: tuple[int, int], commands: np.ndarray, rate_hz: float, epoch_ns: int,
                 window_ns: int, realtime: int = 0, cpus: set[int] | None = None) -> None:
        self.linear = linear
        self.realtime, self.cpus = realtime, cpus
        d = linear.detector
        self._noise = (bool(d.photon_noise), float(d.read_noise_e), float(d.gain_e_per_adu), float(d.bias_adu),
                       float(d.full_scale_adu))
        self._link = local_link.LinkReceiver(state_link, timeout_s=0.02)
        self.rows = np.zeros((2, 1 << 16), np.uint8)
        self.fwd_rows = np.zeros((2, 1 << 16), np.uint8)
        _code, self.dm_shape = native.want(("<f4", dm_shape))
        self.rejects = np.zeros(len(native.REASONS), np.int64)
        self.ids = np.zeros((IDS, 2), np.int64)
        self.id_ring = np.full((IDS, 2), -1, np.int64)
        self.meta = np.zeros(native.META_LEN, np.int64)
        self.fwd_meta = np.zeros(native.META_LEN, np.int64)
        self.cells = np.asarray(cells, np.int64)
        n_act = linear.n_act
        self.commands = np.zeros((2, n_act), np.float32)
        self.commands[:] = commands
        shape = tuple(linear.wfs.frame_shape)
        n_pix = int(np.prod(shape))
        self.ref_ctl = np.zeros(2, np.int64)
        self.e0 = np.zeros((2, n_pix), np.float64)
        self.c0 = np.zeros((2, n_act), np.float32)
        self.scale = np.zeros(2, np.float32)
        self.dc = np.empty(n_act, np.float32)
        self.de = np.empty(linear._index.size, np.float32)
        self.z = np.empty(n_pix, np.float32)
        self.rng = np.random.default_rng(0)  # the camera's, from run() on (this one: for the warm-up's compile)
        self.st = np.zeros(ST_LEN, np.int64)
        self.st[ST_LAST] = -1
        self.st[ST_DM_FRAME] = -1
        self.frame_shape = np.zeros(1 + wire.MAX_NDIM, np.int64)
        self.frame_shape[0] = len(shape)
        self.frame_shape[1:1 + len(shape)] = shape
        self.out = np.zeros(native.HEADER + 2 * n_pix, np.uint8)
        link = frame_publisher.link
        self._out_fd = link.fileno() if link is not None else -1
        self._out_address = native.sockaddr(link.address if link is not None else b"\0ghost-none")
        zpub = frame_publisher.zenoh
        self.period_ns, self.epoch_ns = int(round(1e9 / rate_hz)), epoch_ns
        # the frames' ring in shared memory, which the recorder reads (rtc.recording.rings)
        self._served = shared_ring.ServedRing(lambda p, a: zpub.put(p, attachment=a), "wfs/frame", self.out.size,
                                              window_ns, self.period_ns, link.address if link is not None else None)
        self.ring = self._served.ring
        self.window_ns = window_ns
        self.stop = np.zeros(1, np.int64)
        self.ts, self.sleep_ts = np.zeros(2, np.int64), np.zeros(2, np.int64)
        self._ref_lock = threading.Lock()
        self.bus = Forwarder(session, state_key, state_link, self.id_ring)  # what only Zenoh brings

    # --- the reference worker's side
    def current_commands(self) -> np.ndarray:
        """The DM commands of the newest state the loop took (a copy)."""
        return self.commands[int(self.st[ST_FLIP])].copy()

    def set_reference(self, ref: LinearReference) -> None:
        """Write a reference into the slot the loop does not read, then hand it over."""
        with self._ref_lock:
            slot = 1 - int(self.ref_ctl[0])
            self.e0[slot] = ref.expected_e.reshape(-1)
            self.c0[slot] = ref.commands
            self.scale[slot] = ref.scale_e
            self.ref_ctl[0] = slot
            self.ref_ctl[1] += 1

    # --- the exposure thread
    def run(self, rng: np.random.Generator, stop) -> None:
        """Expose until ``stop`` (a threading.Event) is set, with the camera's generator ``rng``.

        The compiled loop runs on a thread of its own (``SCHED_FIFO`` at ``realtime`` where permitted) and
        never comes back to Python while it exposes; the calling thread, the node's main one, where the
        signal handlers run, waits for ``stop``. Up to 2026-12-25 the loop ran on the main thread and came
        back every ``devices.linear_camera.NORMAL_BLOCK`` frames for those handlers: there it needed the
        GIL, which the reference worker (an ordinary thread) held while preempted on a full machine, and at
        5 kHz the camera fell silent for 80-110 ms, long enough for the DM's watchdog (docs/performance.md).
        """
        self.rng = rng
        self.st[ST_Z_READY] = 0
        failed: list[BaseException] = []

        def expose() -> None:
            sched.set_realtime(self.realtime)
            sched.pin_thread(self.cpus)
            try:
                self._expose()
            except BaseException as exc:  # noqa: BLE001 - raised again on the node's main thread
                failed.append(exc)
            finally:
                stop.set()

        thread = threading.Thread(target=expose, name="wfs-exposure", daemon=True)
        thread.start()
        try:
            while not stop.wait(0.5):
                pass
        finally:
            self.stop[0] = 1
            thread.join(EXPOSURE_JOIN_S)
        if failed:
            raise failed[0]

    def _expose(self) -> int:
        return expose_frames(self.stop, self.period_ns, self.epoch_ns, self.st, self._link.fileno(),
                             self.bus.inbox.fileno(), self.rows, self.fwd_rows, self.dm_shape, self.rejects,
                             self.ids, self.id_ring, self.meta, self.fwd_meta, self.cells,
                             self.commands, self.ref_ctl, self.e0, self.c0, self.scale, self.linear._im,
                             self.linear._index, self.dc, self.de, self.z, self.rng, *self._noise, self.out,
                             self.frame_shape,
                             self._out_fd, self._out_address, self.ring.slots, self.ring.lengths, self.ring.ctl,
                             self.window_ns, self.ring.signal_fd, self.ring.signal_address, self.ts, self.sleep_ts)

    def warm_up(self) -> None:
        """Compile (or load from the cache) the loop before the first exposure is due."""
        self.stop[0] = 1
        self._expose()
        self.stop[0] = 0

    def rejected(self) -> dict[str, int]:
        return native.merged_rejects(native.REASONS, self.rejects, self.bus.rejects)

    def close(self) -> None:
        self.stop[0] = 1
        self.bus.close()
        self._served.close()
        self._link.close()

    @property
    def via_bus(self) -> int:
        """DM states taken that only Zenoh brought (forwarded to the exposure thread)."""
        return int(self.st[ST_VIA_BUS])
