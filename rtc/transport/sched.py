"""CPU scheduling of the node threads (Linux): real-time loop threads, niced background.

A real RTC pins its loop threads and runs them at a real-time priority so
that nothing else on the machine delays a frame; these helpers do the same
for a node where the operating system allows it (root or CAP_SYS_NICE), and
fall back to the normal priority otherwise, saying so once in the log. They
act on the *calling thread* (Linux schedules threads; threads started later
inherit the setting).
"""
from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)
_warned: set[str] = set()


def _warn_once(what: str, exc: OSError, consequence: str = "running at the normal priority") -> None:
    if what not in _warned:
        _warned.add(what)
        log.warning("%s not permitted here (%s): %s", what, exc.strerror or exc, consequence)


def set_nice(nice: int) -> bool:
    """Nice value of the calling thread (and of the threads it starts later); False if refused."""
    if not hasattr(os, "setpriority"):
        return False
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return True
    except OSError as exc:
        _warn_once(f"nice {nice}", exc)
        return False


def set_idle() -> bool:
    """``SCHED_IDLE`` for the calling thread (and the threads it starts later): it runs only on CPU time
    no other thread wants; False if refused or not on Linux. Needs no privilege."""
    if not hasattr(os, "SCHED_IDLE"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return True
    except OSError as exc:
        _warn_once("SCHED_IDLE", exc)
        return False


def set_realtime(priority: int) -> bool:
    """``SCHED_FIFO`` at ``priority`` for the calling thread (0: leave it alone); False if refused."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except OSError as exc:
        _warn_once(f"SCHED_FIFO priority {priority}", exc)
        return False


def set_normal(nice: int = 0) -> bool:
    """Back to ``SCHED_OTHER`` at ``nice`` (a worker started by a real-time thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return set_nice(nice)
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        _warn_once("SCHED_OTHER", exc)
    return set_nice(nice)


@contextmanager
def ordinary(nice: int = 0) -> Iterator[None]:
    """The calling thread as an ordinary one (``SCHED_OTHER`` at ``nice``) inside the block, then back to its
    real-time policy and priority: for a long computation on a real-time worker (a loop change's
    pseudo-inverses), which at ``SCHED_FIFO`` would keep a CPU from every ordinary thread, the device
    nodes' among them, for as long as it lasts. A thread that is not real-time is left as it is."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) not in (os.SCHED_FIFO, os.SCHED_RR):
        yield
        return
    pol, param, old_nice = os.sched_getscheduler(0), os.sched_getparam(0), os.getpriority(os.PRIO_PROCESS, 0)
    set_normal(nice)
    try:
        yield
    finally:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, old_nice)
            os.sched_setscheduler(0, pol, param)
        except OSError as exc:
            _warn_once("restoring SCHED_FIFO", exc, "the worker stays an ordinary thread")


def raise_to(priority: int) -> tuple[int, os.sched_param] | None:
    """The calling thread at ``SCHED_FIFO`` ``priority`` if it runs below that: a priority ceiling for a
    lock a real-time thread waits on, so that no thread of the loop's priority can preempt its holder (an
    ordinary thread holding the RTC's frame lock, preempted on a full machine, kept the frame loop from
    every frame for up to 150 ms: docs/performance.md). Returns what :func:`restore` puts back, or None
    (``priority`` 0, already that high, refused or not on Linux: the thread is left as it is)."""
    if priority <= 0 or not hasattr(os, "sched_getscheduler"):
        return None
    pol, param = os.sched_getscheduler(0), os.sched_getparam(0)
    if pol in (os.SCHED_FIFO, os.SCHED_RR) and param.sched_priority >= priority:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        _warn_once(f"SCHED_FIFO priority {priority} (a lock's ceiling)", exc, "the holder keeps its priority")
        return None
    return pol, param


def restore(saved: tuple[int, os.sched_param] | None) -> None:
    """Undo :func:`raise_to` (its return value; None: nothing to undo). An ordinary thread keeps its nice."""
    if saved is None:
        return
    try:
        os.sched_setscheduler(0, *saved)
    except OSError as exc:
        _warn_once("restoring the policy after a lock's ceiling", exc, "the thread stays real-time")


@contextmanager
def raised(priority: int) -> Iterator[None]:
    """:func:`raise_to` ``priority`` inside the block, then back."""
    saved = raise_to(priority)
    try:
        yield
    finally:
        restore(saved)


def policy() -> str:
    """Scheduling policy and priority of the calling thread, for ``state()`` reports."""
    if not hasattr(os, "sched_getscheduler"):
        return "unknown"
    pol = os.sched_getscheduler(0)
    if pol == getattr(os, "SCHED_FIFO", -1):
        return f"fifo:{os.sched_getparam(0).sched_priority}"
    if pol == getattr(os, "SCHED_IDLE", -1):
        return "idle"
    return f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}"


# names zenoh 1.x gives its runtime threads (ZRuntime app, acc, tx, rx, net), "<name>-<n>"
ZENOH_THREAD_PREFIXES = ("app-", "acc-", "tx-", "rx-", "net-")


# the CPUs this process could use when it started (a node pins itself to some of them, then asks where its
# loop's threads go: chosen_cpu)
_STARTED_ON = frozenset(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else frozenset()


def chosen_cpu(rtc_cpu: int = -1) -> int | None:
    """The CPU set apart for the RTC or the loop's threads: ``rtc_cpu`` (-1: the highest CPU this process
    could use when it started); None where that is impossible (fewer than 2 CPUs) or ``rtc_cpu`` is not
    usable."""
    if not _STARTED_ON:
        return None
    available = _STARTED_ON
    chosen = rtc_cpu if rtc_cpu >= 0 else max(available)
    if len(available) < 2 or chosen not in available:
        if "rtc_cpu" not in _warned:
            _warned.add("rtc_cpu")
            log.warning("no CPU of its own for the RTC or the loop (CPU %d of %s): every node shares every CPU",
                        chosen, sorted(available))
        return None
    return chosen


OFF_LOOP_CPU = ("slm",)  # nodes whose own threads run at the loop threads' priority


def cpu_plan(node: str, isolate_rtc: bool, rtc_cpu: int = -1, share_loop: bool = False) -> set[int] | None:
    """The CPUs node ``node`` runs on; None to leave it alone.

    With ``isolate_rtc`` the RTC gets :func:`chosen_cpu`, every other node the rest. With ``share_loop``
    (and the RTC not isolated) the loop's threads move to the chosen CPU themselves (:func:`loop_cpus`,
    :func:`pin_thread`); the nodes of :data:`OFF_LOOP_CPU`, whose threads run at the loop's priority and so
    would hold that CPU when a loop thread wakes, get the rest; every other thread may use the chosen CPU's
    idle time, since the loop's threads take it from them at once. None where neither is on, for a node
    left alone, or where :func:`chosen_cpu` is.
    """
    if not (isolate_rtc or share_loop):
        return None
    chosen = chosen_cpu(rtc_cpu)
    if chosen is None:
        return None
    if isolate_rtc:
        return {chosen} if node == "rtc" else set(_STARTED_ON) - {chosen}
    return set(_STARTED_ON) - {chosen} if node in OFF_LOOP_CPU else None


def loop_cpus(share_loop: bool, rtc_cpu: int = -1) -> set[int] | None:
    """The CPU the loop's compiled threads run on together (``share_loop``); None: where their process runs."""
    chosen = chosen_cpu(rtc_cpu) if share_loop else None
    return None if chosen is None else {chosen}


def pin_thread(cpus: set[int] | None) -> bool:
    """The calling thread on ``cpus`` only (None: left alone); False if refused."""
    if not cpus or not hasattr(os, "sched_setaffinity"):
        return False
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        _warn_once(f"CPU affinity {sorted(cpus)}", exc, "running where its process runs")
        return False
    return True


def pin_process(cpus: set[int]) -> bool:
    """Every thread of this process, and those it starts later, on ``cpus`` only; False if refused."""
    try:
        tasks = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tasks = [0]
    try:
        for task in tasks:
            try:
                os.sched_setaffinity(task, cpus)
            except ProcessLookupError:  # the thread ended meanwhile
                continue
    except OSError as exc:
        _warn_once(f"CPU affinity {sorted(cpus)}", exc, "running on every CPU")
        return False
    return True


def affinity() -> set[int]:
    """The CPUs the calling thread may run on (empty where the system does not say)."""
    return set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set()


def cpus() -> str:
    """The calling thread's CPUs, e.g. ``"1"`` or ``"0-3"``."""
    if not hasattr(os, "sched_getaffinity"):
        return "all"
    cs = sorted(affinity())
    if len(cs) > 2 and cs == list(range(cs[0], cs[-1] + 1)):
        return f"{cs[0]}-{cs[-1]}"
    return ",".join(map(str, cs))


def threads_named(prefixes: tuple[str, ...]) -> list[tuple[int, str]]:
    """(thread id, name) of this process's threads whose name starts with one of ``prefixes`` (Linux)."""
    found = []
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return found
    for task in tasks:
        try:
            with open(f"/proc/self/task/{task}/comm") as fh:
                name = fh.read().strip()
        except OSError:  # the thread ended meanwhile
            continue
        if name.startswith(prefixes):
            found.append((int(task), name))
    return sorted(found)


def set_threads_realtime(priority: int, prefixes: tuple[str, ...] = ZENOH_THREAD_PREFIXES) -> list[str]:
    """``SCHED_FIFO`` at ``priority`` for this process's threads named ``prefixes*``; the names set.

    For threads a library started (zenoh's workers), which the calling
    thread's setting does not reach. 0 leaves them alone; a refusal is
    logged once and leaves them at their priority.
    """
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return []
    done = []
    for tid, name in threads_named(prefixes):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done.append(name)
        except ProcessLookupError:
            continue
        except OSError as exc:
            _warn_once(f"SCHED_FIFO priority {priority}", exc)
            break
    return done


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold a PM QoS CPU wake-up latency limit (``/dev/cpu_dma_latency``) while open (Linux).

    An idle CPU normally sleeps in the deepest state its wake-up latency
    allows; on a virtual machine that is a halt, which hands the physical core
    back to the host, and the next wake-up then waits for the hypervisor and
    finds the caches cold. A limit of 0 µs keeps idle CPUs polling instead,
    as ``cyclictest`` and real-time tuning profiles do: every wake-up of a loop
    thread is then immediate, at the cost of idle CPUs running hot. The
    limit holds for the whole machine while any process keeps its request
    open; it ends with :meth:`close` or the process. Needs root (the device
    is root-only); refused, it logs once and does nothing. A negative
    ``max_us`` asks for nothing: the system's limit stays.
    """

    def __init__(self, max_us: int, path: str = CPU_DMA_LATENCY) -> None:
        self.max_us = max_us
        self._fd: int | None = None
        if max_us < 0:
            return
        fd = None
        try:
            fd = os.open(path, os.O_WRONLY)
            os.write(fd, max_us.to_bytes(4, sys.byteorder, signed=True))  # the kernel reads a native s32
        except OSError as exc:
            if fd is not None:
                os.close(fd)
            _warn_once(f"a CPU wake-up latency limit of {max_us} us ({path})", exc,
                       "idle CPUs keep the system's sleep states")
            return
        self._fd = fd

    @property
    def active(self) -> bool:
        return self._fd is not None

    def describe(self) -> str:
        return f"{self.max_us} us" if self.active else "system default"

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
