"""Supervisor: node processes started in order, watched, restarted, stopped.

Each node runs as ``python -m tools.cli.bench node NAME ...`` in its own
process group, its output in ``<log_dir>/<name>.log``. ``start`` starts the
nodes in waves, the next wave once every node of the last one announced its
liveliness token (``<root>/alive/<name>``). With a :class:`Zygote` (the
bench's fork server, ``tools.ops.zygote``), a ``python -m`` node is forked at
its wave's turn from a process that loaded the nodes' code once; any other
node is a process of its own, started at its wave's turn. A
node that dies afterwards is restarted at once
(``max_restarts`` times at most); ``stop`` sends SIGTERM to every group in
reverse start order, then SIGKILL to what is left after ``grace_s``.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from rtc.transport import keys
from rtc.transport.shell import STACKS_SIGNAL

log = logging.getLogger(__name__)
POLL_S = 0.02
STACKS_WAIT_S = 0.5  # for a node that ignored SIGTERM to write its threads' stacks, before SIGKILL
KILL_WAIT_S = 5.0  # after SIGKILL, how long to wait for a node to exit before stopping the others
PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the directory that holds tools/, rtc/, devices/, calibration/
# a node still starting at its start timeout that used at least BUSY_START_CPU of a CPU since the last look
# (numba compiling its kernels: a first start after a checkout or an update) is given BUSY_START_MORE_S more,
# up to BUSY_START_MAX times the timeout in all; an idle or blocked one fails at the timeout
BUSY_START_CPU = 0.25
BUSY_START_MORE_S = 10.0
BUSY_START_MAX = 5.0
NATIVE_STACKS_WAIT_S = 15.0  # for py-spy to attach to a node that ignored SIGTERM and read every thread


class NodeStartError(RuntimeError):
    """A node exited or did not announce itself while starting."""


def node_env() -> dict[str, str]:
    """A node process's environment: unbuffered output, one BLAS thread (a fork server must have one thread)."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1"}


class Zygote:
    """The client of a fork server (:mod:`tools.ops.zygote`): it preloads ``preload`` (``MODULE[:FUNCTION]``)
    as soon as it is made, then forks ``python -m MODULE ...`` node processes on :meth:`spawn`."""

    def __init__(self, preload: Sequence[str], log_path: Path, env: dict[str, str]) -> None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        # the nodes run the code this supervisor runs: its package root first on the path, and not the working
        # directory (``-P``), where ``python -m`` would find another checkout's packages first
        env = {**env, "PYTHONPATH": os.pathsep.join([str(PACKAGE_ROOT), *filter(None, [env.get("PYTHONPATH")])])}
        with open(log_path, "ab") as logfile:
            self.proc = subprocess.Popen([sys.executable, "-P", "-m", "tools.ops.zygote", *preload],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logfile, env=env,
                                         start_new_session=True)
        self.log_path = log_path
        self._cond = threading.Condition()
        self._pids: dict[int, int] = {}  # request -> pid
        self._exits: dict[int, int] = {}  # pid -> exit code
        self._next = 0
        self._gone = False
        self._reader = threading.Thread(target=self._read, name="zygote", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self._cond:
                if "pid" in msg:
                    self._pids[msg["id"]] = msg["pid"]
                elif "exit" in msg:
                    self._exits[msg["exit"]] = msg["code"]
                self._cond.notify_all()
        with self._cond:
            self._gone = True
            self._cond.notify_all()

    def spawn(self, argv: list[str], log: Path, env: dict[str, str], timeout_s: float) -> ForkedProcess:
        """Fork ``argv`` (``[python, "-m", MODULE, ...]``), its output appended to ``log``."""
        with self._cond:
            k, self._next = self._next, self._next + 1
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(json.dumps({"id": k, "argv": argv, "log": str(log), "env": env}).encode() + b"\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # reported below
        with self._cond:
            if not self._cond.wait_for(lambda: k in self._pids or self._gone, timeout_s) or k not in self._pids:
                raise NodeStartError(f"the fork server did not start {argv[2]} within {timeout_s:.0f} s: "
                                     f"{' | '.join(last_lines(self.log_path, 3)) or 'no output'}")
            return ForkedProcess(self._pids.pop(k), self)

    def exit_code(self, pid: int, timeout_s: float | None = 0.0) -> int | None:
        """``pid``'s exit code once it ended (waiting up to ``timeout_s``, None: for ever), else None."""
        def ended() -> bool:
            return pid in self._exits or self._gone
        with self._cond:
            if timeout_s is None or timeout_s > 0:
                self._cond.wait_for(ended, timeout_s)
            if pid in self._exits:
                return self._exits[pid]
            if self._gone and not os.path.exists(f"/proc/{pid}"):
                return -signal.SIGKILL  # its exit code went with the fork server
            return None

    def close(self) -> None:
        """End the fork server (after the nodes stopped)."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(KILL_WAIT_S)
        self._reader.join(KILL_WAIT_S)


class ForkedProcess:
    """A node forked by a :class:`Zygote`: the part of ``subprocess.Popen`` the supervisor uses."""

    stdin = None

    def __init__(self, pid: int, zygote: Zygote) -> None:
        self.pid, self._zygote = pid, zygote
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._zygote.exit_code(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            self.returncode = self._zygote.exit_code(self.pid, timeout)
        if self.returncode is None:
            raise subprocess.TimeoutExpired(str(self.pid), timeout or 0.0)
        return self.returncode


@dataclass
class NodeProcess:
    name: str
    argv: list[str]
    restart: bool = True
    proc: subprocess.Popen | None = None
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)
    restart_s: list[float] = field(default_factory=list)  # death detected -> alive again
    finished: bool = False
    announced_before: int = 0

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid


def cpu_seconds(pid: int | None) -> float | None:
    """CPU time (user and system, seconds) process ``pid`` used so far; None if it cannot be read."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)
    except (OSError, ValueError, IndexError):
        return None


def native_stacks(pid: int, timeout_s: float = NATIVE_STACKS_WAIT_S) -> str:
    """Every thread of process ``pid`` with its Python and native frames, and which thread holds the GIL
    (``py-spy dump --native``; py-spy comes with the test extras): what faulthandler's Python stacks cannot
    say about a node stuck in native code or waiting for the GIL. Why not, where py-spy is missing or
    cannot attach."""
    exe = shutil.which("py-spy") or shutil.which("py-spy", path=str(Path(sys.executable).parent))
    if exe is None:
        return "py-spy is not installed (pip install py-spy): no native stacks"
    try:
        out = subprocess.run([exe, "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                             timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"py-spy dump did not finish within {timeout_s:g} s"
    except OSError as exc:
        return f"py-spy dump could not run: {exc}"
    return (out.stdout + out.stderr).strip() or f"py-spy dump said nothing (exit code {out.returncode})"


def last_lines(path: Path, n_lines: int) -> list[str]:
    """The last lines of a node's log (none if it has no log)."""
    lines = path.read_text(errors="replace").strip().splitlines() if path.is_file() else []
    return lines[-n_lines:]


class Supervisor:
    """Start, watch and stop node processes (see module docstring).

    Parameters
    ----------
    session : zenoh.Session
        Session used to watch liveliness tokens.
    root : str
        Key-expression root of the bench.
    log_dir : Path
        Where each node's output goes.
    max_restarts : int
        Restarts per node before it is left dead.
    on_event : callable(dict), optional
        Called with ``{"event": "restarted"|"died"|"finished", "node": ...}``.
    zygote : Zygote, optional
        Forks the nodes whose argv is ``python -m MODULE ...`` (at their wave's turn, and on a restart);
        the supervisor ends it when it stops. Without it every node is a ``subprocess.Popen``.
    """

    def __init__(self, session: zenoh.Session, root: str, log_dir: Path, *, max_restarts: int = 10,
                 start_timeout_s: float = 60.0, grace_s: float = 10.0,
                 on_event: Callable[[dict], None] | None = None, zygote: Zygote | None = None) -> None:
        self.session, self.root, self.log_dir = session, root, Path(log_dir)
        self.zygote = zygote
        self.max_restarts, self.start_timeout_s, self.grace_s = max_restarts, start_timeout_s, grace_s
        self.on_event = on_event
        self.nodes: dict[str, NodeProcess] = {}
        self._alive: dict[str, int] = {}
        self._announced: dict[str, int] = {}  # tokens seen per name (a short-lived node may be gone already)
        self._cond = threading.Condition()
        self._stopping = threading.Event()
        self._monitor: threading.Thread | None = None
        self.log_dir.mkdir(parents=True, exist_ok=True)
        prefix = keys.key("alive", root=root) + "/"

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(prefix):]
            with self._cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._alive[name] = time.monotonic_ns()
                    self._announced[name] = self._announced.get(name, 0) + 1
                else:
                    self._alive.pop(name, None)
                self._cond.notify_all()

        self._watcher = session.liveliness().declare_subscriber(keys.alive("*", root), on_token, history=True)

    def is_alive(self, name: str) -> bool:
        return name in self._alive

    def _spawn(self, node: NodeProcess) -> None:
        node.announced_before = self._announced.get(node.name, 0)
        env = node_env()
        if self._forks(node):
            assert self.zygote is not None
            node.proc = self.zygote.spawn(node.argv, self.log_dir / f"{node.name}.log", env, self.start_timeout_s)
            return
        logfile = open(self.log_dir / f"{node.name}.log", "ab")  # noqa: SIM115 - owned by the child
        node.proc = subprocess.Popen(node.argv, stdout=logfile, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=env, start_new_session=True)
        logfile.close()

    def _forks(self, node: NodeProcess) -> bool:
        """Whether the zygote starts ``node`` (a ``python -m MODULE`` node, with a zygote)."""
        return self.zygote is not None and node.argv[:2] == [sys.executable, "-m"]

    def _wait_alive(self, node: NodeProcess, timeout_s: float) -> None:
        """Wait until ``node`` announced itself, for ``timeout_s``; longer while it keeps a CPU busy
        (:data:`BUSY_START_CPU`: compiling, most likely), up to :data:`BUSY_START_MAX` times that."""
        start = time.monotonic()
        deadline, cap = start + timeout_s, start + BUSY_START_MAX * timeout_s
        looked, cpu_then, told = start, cpu_seconds(node.pid), False
        with self._cond:
            while self._announced.get(node.name, 0) <= node.announced_before:
                if node.proc is not None and node.proc.poll() is not None:
                    raise NodeStartError(f"node {node.name} exited with code {node.proc.returncode} while "
                                         f"starting: {self.log_tail(node.name)}")
                now = time.monotonic()
                if now >= deadline:
                    cpu_now = cpu_seconds(node.pid)
                    busy = None if cpu_now is None or cpu_then is None else (cpu_now - cpu_then) / (now - looked)
                    if busy is not None and busy >= BUSY_START_CPU and now < cap:
                        if not told:
                            log.warning("node %s is still starting after %.0f s and busy (%.0f %% of a CPU: most "
                                        "likely numba compiling its kernels, as on a first start after a checkout "
                                        "or an update); waiting up to %.0f s in all", node.name, now - start,
                                        100 * busy, cap - start)
                            told = True
                        deadline, looked, cpu_then = min(now + BUSY_START_MORE_S, cap), now, cpu_now
                        continue
                    raise NodeStartError(f"node {node.name} did not come up within {now - start:.0f} s "
                                         f"(runtime.supervisor.start_timeout_s, longer while the node kept a CPU "
                                         f"busy, up to {BUSY_START_MAX:g} times that): {self.log_tail(node.name)}")
                self._cond.wait(min(deadline - now, 0.1))

    def log_tail(self, name: str, n_lines: int = 3) -> str:
        path = self.log_dir / f"{name}.log"
        return " | ".join(last_lines(path, n_lines)) or f"(no output; see {path})"

    def start(self, waves: Sequence[Sequence[tuple[str, list[str], bool]]]) -> None:
        """Start ``(name, argv, restart)`` nodes wave by wave: a wave's nodes at once (their start-up, mostly
        building their device, runs in parallel), the next wave once every one of them is alive."""
        for wave in waves:
            started = []
            for name, argv, restart in wave:
                node = NodeProcess(name, list(argv), restart)
                self.nodes[name] = node
                self._spawn(node)
                started.append(node)
            for node in started:
                self._wait_alive(node, self.start_timeout_s)
                log.info("node %s alive (pid %d)", node.name, node.pid)
        if self._monitor is None:
            self._monitor = threading.Thread(target=self._watch, name="supervisor", daemon=True)
            self._monitor.start()

    def _emit(self, event: dict) -> None:
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # noqa: BLE001
                log.exception("supervisor event handler failed")

    def _watch(self) -> None:
        while not self._stopping.wait(POLL_S):
            for node in list(self.nodes.values()):
                if node.finished or node.proc is None or node.proc.poll() is None:
                    continue
                code = node.proc.returncode
                node.exit_codes.append(code)
                if self._stopping.is_set():
                    return
                if not node.restart or node.restarts >= self.max_restarts:
                    node.finished = True
                    self._emit({"event": "finished" if code == 0 else "died", "node": node.name, "code": code})
                    continue
                t_dead = time.monotonic()
                log.warning("node %s exited with code %s; restarting", node.name, code)
                node.restarts += 1
                with self._cond:
                    self._alive.pop(node.name, None)
                self._spawn(node)
                try:
                    self._wait_alive(node, self.start_timeout_s)
                except NodeStartError as exc:
                    log.error("%s", exc)
                    continue
                node.restart_s.append(time.monotonic() - t_dead)
                self._emit({"event": "restarted", "node": node.name, "code": code,
                            "restart_s": node.restart_s[-1], "restarts": node.restarts})

    def wait_finished(self, name: str, stop: threading.Event, timeout_s: float | None = None) -> bool:
        """Block until node ``name`` exits for good (or ``stop`` is set / the timeout passes)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not stop.is_set():
            if self.nodes[name].finished:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            stop.wait(0.05)
        return False

    def stop(self, order: Sequence[str] = ()) -> dict[str, int | None]:
        """Stop every node, those named in ``order`` first, then the rest in reverse start order;
        return each final exit code."""
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join(2.0)
        first = [self.nodes[n] for n in order if n in self.nodes]
        for node in first + [n for n in reversed(list(self.nodes.values())) if n not in first]:
            self._terminate(node)
        for node in self.nodes.values():  # one killed while the CPUs were starved exits once they are not
            if node.proc is not None and node.proc.poll() is None:
                try:
                    node.proc.wait(KILL_WAIT_S)
                except subprocess.TimeoutExpired:
                    log.error("node %s (pid %d) still has not exited after SIGKILL", node.name, node.proc.pid)
        self._watcher.undeclare()
        if self.zygote is not None:
            self.zygote.close()
        return {n.name: (None if n.proc is None else n.proc.returncode) for n in self.nodes.values()}

    def _terminate(self, node: NodeProcess) -> None:
        proc = node.proc
        if proc is None or proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            proc.wait(self.grace_s)
        except subprocess.TimeoutExpired:
            log.warning("node %s ignored SIGTERM for %g s; killing it (its threads' stacks are in its log)",
                        node.name, self.grace_s)
            try:  # where it was: every thread's stack to its log, then the kill
                os.kill(proc.pid, STACKS_SIGNAL)
                proc.wait(STACKS_WAIT_S)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
            if proc.poll() is None:  # and, for a thread in native code or one holding the GIL, py-spy's view
                stacks = native_stacks(proc.pid)
                with open(self.log_dir / f"{node.name}.log", "a") as f:
                    f.write(f"\nsupervisor: py-spy dump --native --pid {proc.pid}:\n{stacks}\n")
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                proc.wait(KILL_WAIT_S)
            except subprocess.TimeoutExpired:  # starved of CPU (e.g. by real-time threads): stop the others first
                log.warning("node %s has not exited %g s after SIGKILL; stopping the others first",
                            node.name, KILL_WAIT_S)
