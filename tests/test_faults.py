"""Faults, each measured (issue 19): every node killed in turn, a DM that stops answering, a slow subscriber.

One real-time bench (``ghost up``'s supervisor, recording, loop closed at a
low rate and gain: the plumbing, not the loop's performance). In turn, each
node's process group gets SIGKILL; for each fault the test measures

* what the DM did meanwhile: its watchdog events (the safe state of the
  configuration) and that every state it published was finite in 0..1;
* how long the supervisor took to have the node alive again;
* in what state the loop came back (a restarted RTC: open, and it stays open);
* what the recording shows: the WFS frames missing over the fault, and that
  every file (the killed recorder's and the one its restart began) reads.

It prints one line per fault (``pytest -s``), the table of issue 19's note.
"""
from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from rtc.recording.storage import open_recording
from rtc.transport import bus
from tools.ops.up import BenchRun
from benches import RATE_HZ, small_bench
from waiting import wait_until

KILLED = ("rtc", "dm", "slm", "wfs", "sci", "recorder")
RESTART_BOUND_S = 30.0  # CI-safe; the measured values are printed


class Watch:
    """The DM's events and states, time-stamped on arrival."""

    def __init__(self, run: BenchRun) -> None:
        self.events: list[tuple[float, dict]] = []
        self.states: list[tuple[float, int, bool, int]] = []  # (t, frame, finite and in 0..1, applied ns)
        self._lock = threading.Lock()
        self.rtc_events: list[tuple[float, dict]] = []
        self._subs = [
            bus.subscribe_json(run.session, run.topics.dm_events, self._event),
            bus.subscribe_json(run.session, run.topics.rtc_events, self._rtc_event),
            bus.subscribe(run.session, run.topics.dm_state, self._state)]

    def _rtc_event(self, msg, _reason) -> None:
        if msg is not None and isinstance(msg.value, dict) and msg.value.get("event") == "loop_opened":
            with self._lock:
                self.rtc_events.append((time.monotonic(), msg.value))

    def opened_since(self, t0: float) -> list[str]:
        with self._lock:
            return [e.get("reason", "?") for t, e in self.rtc_events if t >= t0]

    def _event(self, msg, _reason) -> None:
        if msg is not None:
            with self._lock:
                self.events.append((time.monotonic(), msg.value))

    def _state(self, sample, _reason) -> None:
        if sample is not None:
            a = sample.array
            with self._lock:
                self.states.append((time.monotonic(), sample.frame,
                                    bool(np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0),
                                    sample.t_aux_ns))

    def since(self, t0: float) -> tuple[list[dict], list[tuple[float, int, bool, int]]]:
        with self._lock:
            return [e for t, e in self.events if t >= t0], [s for s in self.states if s[0] >= t0]

    def close(self) -> None:
        for sub in self._subs:
            sub.close()


def status(run: BenchRun) -> dict:
    return run.control("status", timeout_s=20.0)


def close_loop(run: BenchRun) -> None:
    if status(run)["loop"] != "closed":
        run.control("close", timeout_s=20.0)
    assert wait_until(lambda: status(run)["loop"] == "closed", 20.0)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    opts = small_bench(tmp_path_factory.mktemp("faults"), "faults", None, "closed")
    with BenchRun(opts, log=lambda m: None) as run:
        run.want_closed = True
        close_loop(run)
        time.sleep(1.0)
        yield run


def test_every_node_killed_in_turn_then_a_dm_that_stops_answering(bench: BenchRun) -> None:
    watch = Watch(bench)
    rows = []
    try:
        for name in KILLED:
            node = bench.supervisor.nodes[name]
            t_close = time.monotonic()
            close_loop(bench)
            time.sleep(1.0)
            # closing arms the watchdog from the closing, not from the last open-loop command
            assert not [e for e in watch.since(t_close)[0] if e.get("event") == "watchdog"], f"before {name}"
            if name == "dm":  # a gain too low to diverge within a second: the DM's silence is what must open it
                bench.control("set", {"gain": 0.02}, timeout_s=30.0)
            restarts, pid, frame0 = node.restarts, node.pid, status(bench)["frame"]
            t_kill = time.monotonic()
            os.killpg(pid, signal.SIGKILL)
            assert wait_until(lambda n=node, r=restarts: n.restarts > r and bench.supervisor.is_alive(n.name),
                              RESTART_BOUND_S), f"{name} not back within {RESTART_BOUND_S} s"
            assert node.pid != pid
            # the loop's frames flow again; a restarted RTC is open and stays open
            assert wait_until(lambda f=frame0: status(bench)["frame"] > f + RATE_HZ, 20.0), name
            time.sleep(1.0)
            loop = status(bench)["loop"]
            events, states = watch.since(t_kill)
            watchdogs = [e for e in events if e.get("event") == "watchdog"]
            assert all(s[2] for s in states), f"{name}: a DM state out of 0..1 or not finite"
            if watchdogs:  # the DM went to its safe state: the loop is open, and stays open
                assert loop == "open", f"{name}: the DM's watchdog fired, the loop must be open"
            if name == "dm":  # the DM's liveliness token went with its process: the RTC opened the loop at once
                # (its silence test alone missed a DM restarted within a second)
                assert loop == "open" and "dm_lost" in watch.opened_since(t_kill), watch.opened_since(t_kill)
                bench.control("set", {"gain": bench.cfg.loop.gain}, timeout_s=30.0)
            if name == "rtc":
                assert loop == "open", "a restarted RTC must come back with the loop open"
                assert watchdogs and {e["safe_state"] for e in watchdogs} == {
                    bench.cfg.runtime.dm.safe_state.value}, watchdogs
            rows.append({"fault": f"kill -9 {name}", "opened": watch.opened_since(t_kill),
                         "restart_s": node.restart_s[-1], "watchdogs": len(watchdogs),
                         "safe_state": sorted({e["safe_state"] for e in watchdogs}), "loop_after": loop,
                         "frames": (frame0, status(bench)["frame"]), "t": (t_kill, time.monotonic())})
        # a DM that stops answering for 2 s (SIGSTOP), then goes on: it applies the newest command, not the backlog
        close_loop(bench)
        time.sleep(1.0)
        dm = bench.supervisor.nodes["dm"]
        t_stop = time.monotonic()
        os.killpg(dm.pid, signal.SIGSTOP)
        time.sleep(2.0)
        rtc_frame = status(bench)["frame"]
        t_cont_ns = time.time_ns()
        os.killpg(dm.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        # what the DM applied after it went on (its states' applied stamp; states applied before the pause may
        # still arrive after it, from its send queue): a fresh command, or its safe state, never the backlog
        def applied_after() -> list:
            return [s for s in watch.since(t_cont - 3.0)[1] if s[3] >= t_cont_ns]

        # it answers again; and whatever it applied since is fresh (the RTC, hearing no DM state, opened the loop
        # during the pause: its hold command, sent then, is refused as stale)
        assert wait_until(lambda: "received" in bench.states(["dm"]).get("dm", {}), 10.0)
        time.sleep(1.0)
        # its token stayed: the loop opened on the DM's silence, or on the safety test first (the integrator
        # winding up against a mirror that does not move)
        assert watch.opened_since(t_stop), "the loop stayed closed through the DM's pause"
        assert all(s[2] for s in watch.since(t_stop)[1])
        loop_frames = [s[1] for s in applied_after() if s[1] < 2**48]
        stale = max((rtc_frame - f for f in loop_frames), default=None)  # frames behind the RTC, at worst
        assert stale is None or stale < 0.5 * RATE_HZ, f"the DM applied a command {stale} frames old after its pause"
        events, _states = watch.since(t_stop)
        watchdogs = [e for e in events if e.get("event") == "watchdog"]
        rows.append({"fault": "SIGSTOP dm 2 s", "opened": watch.opened_since(t_stop), "restart_s": None,
                     "applied_after": len(applied_after()),
                     "watchdogs": len(watchdogs), "safe_state": sorted({e["safe_state"] for e in watchdogs}),
                     "loop_after": status(bench)["loop"], "stale_frames": stale, "frames": (rtc_frame, rtc_frame),
                     "t": (t_stop, time.monotonic())})
        # a slow subscriber (50 ms per WFS frame, in this process) does not slow the loop
        f0, t0 = status(bench)["frames"], time.monotonic()
        slow = bus.subscribe(bench.session, bench.topics.wfs_frame, lambda s, r: time.sleep(0.05))
        try:
            time.sleep(3.0)
            handled = (status(bench)["frames"] - f0) / ((time.monotonic() - t0) * RATE_HZ)
        finally:
            slow.close()
        assert handled > 0.8, f"with a slow subscriber the RTC handled {handled:.0%} of its frames"
        rows.append({"fault": "slow subscriber (50 ms/frame)", "opened": watch.opened_since(t0), "restart_s": None,
                     "watchdogs": 0, "safe_state": [],
                     "loop_after": status(bench)["loop"], "handled": handled, "frames": (0, 0), "t": (t0, t0)})
    finally:
        watch.close()
    bench.finish()  # stop every node: the recorder closes its (second) file
    path = Path(bench.opts.record)
    parts = sorted(path.parent.glob(f"{path.stem}*{path.suffix}"))
    assert len(parts) == 2, parts  # the killed recorder's file and its restart's
    frames = []
    for part in parts:
        rec = open_recording(part)
        frames += [m.frame for m in rec.messages([bench.topics.wfs_frame]) if m.frame < 2**48]
    present = set(frames)
    for row in rows:
        lo, hi = row["frames"]
        row["missing_wfs"] = sum(1 for f in range(lo + 1, hi + 1) if f not in present) if hi > lo else 0
        print(f"{row['fault']:32s} restart {row['restart_s'] if row['restart_s'] is None else round(row['restart_s'], 2)}"
              f" s  DM watchdog {row['watchdogs']} {row['safe_state']}  loop after {row['loop_after']}"
              f" (opened: {', '.join(row['opened']) or '-'})  "
              f"WFS frames missing in the recording {row['missing_wfs']} of {hi - lo}"
              + (f"  applied after it: {row['applied_after']} states, the oldest loop command {row['stale_frames']}"
                 " frames behind" if "stale_frames" in row else "")
              + (f"  handled {row['handled']:.1%}" if "handled" in row else ""))
    assert sum(1 for f in range(min(present), max(present) + 1) if f not in present) < len(present)


STUCK_PRELUDE = ("import faulthandler, signal, threading, time\n"
                 "from rtc.transport.shell import STACKS_SIGNAL\n"
                 "faulthandler.register(STACKS_SIGNAL, all_threads=True)  # as a node's\n")


def stopped_stuck_node(sessions, tmp_path: Path, body: str, grace_s: float) -> tuple[dict, str]:
    """A process (``STUCK_PRELUDE`` + ``body``, which prints 'up') under a supervisor, stopped once it is up:
    the supervisor's exit codes and the process's log."""
    import sys

    from tools.ops.supervisor import NodeProcess, Supervisor

    supervisor = Supervisor(sessions[0], f"t{uuid.uuid4().hex[:8]}", tmp_path, grace_s=grace_s)
    node = NodeProcess("stuck", [sys.executable, "-c", STUCK_PRELUDE + body], restart=False)
    supervisor.nodes[node.name] = node
    supervisor._spawn(node)
    log = tmp_path / "stuck.log"
    assert wait_until(lambda: "up" in log.read_text(), 30.0)
    time.sleep(0.3)  # past the 'up': where the body stays
    try:
        codes = supervisor.stop()
    finally:
        if node.proc.poll() is None:
            node.proc.kill()
            node.proc.wait(5.0)
    return codes, log.read_text()


def test_a_node_that_ignores_sigterm_leaves_its_threads_stacks_in_its_log_before_it_is_killed(
        sessions, tmp_path: Path) -> None:
    """The supervisor asks a node that did not stop within its grace for every thread's stack
    (``STACKS_SIGNAL``, which each node registers with faulthandler), then kills it: the log says where it was."""
    codes, text = stopped_stuck_node(sessions, tmp_path, (
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a node stuck where its handler cannot stop it\n"
        "def stuck_somewhere():\n"
        "    time.sleep(60)\n"
        "threading.Thread(target=stuck_somewhere, daemon=True).start()\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"), grace_s=0.5)
    assert codes == {"stuck": -signal.SIGKILL}
    assert "stuck_somewhere" in text and "(most recent call first)" in text, text


def test_a_node_whose_thread_holds_the_gil_gets_its_native_stacks_read_before_it_is_killed(
        sessions, tmp_path: Path) -> None:
    """The flake of 2026-12-25 (a lockstep camera that ignored SIGTERM for 10 s, its main thread waiting in
    Python): a thread that holds the GIL in C code keeps the node's Python SIGTERM handler from ever running.
    faulthandler's stacks cannot say which thread holds it; the supervisor's py-spy dump can."""
    codes, text = stopped_stuck_node(sessions, tmp_path, (
        "stop = threading.Event()\n"
        "signal.signal(signal.SIGTERM, lambda *_: stop.set())  # as a node's: it needs the GIL to run\n"
        "def hog():\n"
        "    sum(range(10**13))  # one C call: the GIL is not given up until it returns\n"
        "print('up', flush=True)\n"
        "threading.Thread(target=hog, name='hog', daemon=True).start()\n"
        "while not stop.wait(0.1):\n"
        "    pass\n"), grace_s=1.0)
    assert codes == {"stuck": -signal.SIGKILL}
    dump = text[text.index("py-spy dump --native"):]
    holder = [line for line in dump.splitlines() if line.startswith("Thread ") and "gil" in line]
    assert len(holder) == 1 and "hog" in holder[0], dump  # the one thread holding the GIL, named
    assert "MainThread" in dump and "gil" not in next(line for line in dump.splitlines() if "MainThread" in line)


def test_a_wave_that_fails_to_start_stops_the_start_before_the_next_wave(sessions, tmp_path: Path) -> None:
    """A node of the first wave dies while starting: ``Supervisor.start`` says which and why, and starts
    nothing of the next wave."""
    import sys

    from tools.ops.supervisor import NodeStartError, Supervisor

    supervisor = Supervisor(sessions[0], "twave", tmp_path, grace_s=20.0)
    with pytest.raises(NodeStartError, match="exited with code 3"):
        supervisor.start([[("failing", [sys.executable, "-c", "import sys; sys.exit(3)"], False)],
                          [("later", [sys.executable, "-c", "import time; time.sleep(60)"], False)]])
    assert supervisor.stop() == {"failing": 3}
    assert not (tmp_path / "later.log").exists()


def test_a_node_that_keeps_a_cpu_busy_while_starting_gets_more_time_an_idle_one_does_not(sessions, tmp_path: Path,
                                                                                          monkeypatch) -> None:
    """At its start timeout a node that has not announced itself fails if it is idle (blocked, hung), and is
    waited for longer while it keeps a CPU busy (numba compiling, on a first start), up to a cap."""
    import sys

    from tools.ops import supervisor as sv

    monkeypatch.setattr(sv, "BUSY_START_MORE_S", 0.5)
    monkeypatch.setattr(sv, "BUSY_START_MAX", 4.0)
    supervisor = sv.Supervisor(sessions[0], "tbusy", tmp_path, start_timeout_s=1.0, grace_s=5.0)
    try:
        t0 = time.monotonic()
        with pytest.raises(sv.NodeStartError, match="did not come up within 1 s"):
            supervisor.start([[("idle", [sys.executable, "-c", "import time; time.sleep(60)"], False)]])
        idle_s = time.monotonic() - t0
        t0 = time.monotonic()
        with pytest.raises(sv.NodeStartError, match="did not come up within 4 s"):
            supervisor.start([[("busy", [sys.executable, "-c", "while True: pass"], False)]])
        busy_s = time.monotonic() - t0
    finally:
        supervisor.stop()
    assert idle_s < 2.5, idle_s
    assert 3.5 < busy_s < 6.0, busy_s


def test_the_fork_server_runs_a_module_in_a_process_of_its_own_and_says_how_it_ended(tmp_path: Path) -> None:
    """``tools.ops.zygote`` through the supervisor's client: a forked ``python -m MODULE`` has its own session
    and log; its exit code, and a kill's signal, come back as ``subprocess`` reports them."""
    import subprocess
    import sys

    from tools.ops.supervisor import Zygote, node_env

    zygote = Zygote(["json.tool"], tmp_path / "zygote.log", node_env())
    try:
        bad = zygote.spawn([sys.executable, "-m", "json.tool", str(tmp_path / "missing.json")], tmp_path / "bad.log",
                           node_env(), 60.0)
        assert bad.wait(30.0) == 2  # argparse's exit code for a file it cannot open
        assert "missing.json" in (tmp_path / "bad.log").read_text()
        # the module was preloaded: runpy's warning that it found it imported stays out of the node's log
        assert "RuntimeWarning" not in (tmp_path / "bad.log").read_text()
        slow = zygote.spawn([sys.executable, "-m", "timeit", "-n", "1", "import time; time.sleep(60)"],
                            tmp_path / "slow.log", node_env(), 60.0)
        assert slow.poll() is None and os.getpgid(slow.pid) == slow.pid != zygote.proc.pid
        with pytest.raises(subprocess.TimeoutExpired):
            slow.wait(0.2)
        os.killpg(slow.pid, signal.SIGKILL)
        assert slow.wait(30.0) == -signal.SIGKILL
    finally:
        zygote.close()
    assert zygote.proc.returncode == 0  # it ended at the end of its stdin


def test_the_fork_server_runs_this_checkout_s_code_whatever_the_working_directory(tmp_path: Path,
                                                                                 monkeypatch) -> None:
    """``python -m`` puts the working directory first on the path: a bench started from inside another
    checkout would run that checkout's nodes. The fork server runs the supervisor's own package."""
    import sys

    from tools.ops.supervisor import Zygote, node_env

    other = tmp_path / "other-checkout"
    (other / "tools" / "ops").mkdir(parents=True)
    (other / "tools" / "__init__.py").write_text("")
    (other / "tools" / "ops" / "__init__.py").write_text("")
    (other / "tools" / "ops" / "zygote.py").write_text("raise SystemExit('the other checkout ran')\n")
    monkeypatch.chdir(other)
    zygote = Zygote(["tools.ops.up"], tmp_path / "zygote.log", node_env())
    try:
        probe = zygote.spawn([sys.executable, "-m", "tools.ops.zygote"], tmp_path / "probe.log",
                             {**node_env(), "GHOST_PROBE": "1"}, 60.0)
        assert probe.wait(30.0) == 0  # this checkout's zygote module again: it starts and ends at its empty stdin
    finally:
        zygote.close()
    assert "other checkout" not in (tmp_path / "zygote.log").read_text() + (tmp_path / "probe.log").read_text()
