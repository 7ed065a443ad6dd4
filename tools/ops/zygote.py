"""A fork server for node processes: one process loads the nodes' code once, then forks each node.

A node's process spends about 1 s of CPU importing its modules and 0.6 s
loading its first compiled kernel (numba's registries), before it builds
anything; six nodes on two cores make that most of a bench's start-up, and
all of a restarted node's (docs/performance.md). The supervisor starts one
zygote per bench (``python -m tools.ops.zygote MODULE:FUNCTION ...``): it
imports each ``MODULE`` and calls its ``FUNCTION`` (the preload), then reads
one JSON request per line on stdin and forks, for each, a process that runs
``python -m MODULE ARGS`` as the request's ``argv`` says, in a session of
its own, its output appended to the request's log, with the request's
environment. It answers ``{"id", "pid"}`` on stdout, and ``{"exit", "code"}``
(``subprocess``'s convention: minus the signal) when a child ends. It exits
at the end of its stdin. The child shares the zygote's memory until it
writes to it, so what the preload loaded costs it nothing.

The zygote has a single thread when it forks (the BLAS libraries are told to
start none), so a child inherits no lock that a thread it does not have holds.
"""
from __future__ import annotations

import importlib
import json
import os
import runpy
import select
import signal
import sys
import traceback
import warnings


def _child(request: dict, fds: tuple[int, ...], in_session: int) -> None:
    """In the forked process: become the node (never returns). Once in a session of its own it closes
    ``in_session``, the pipe the zygote waits on before it names the child's pid."""
    code = 1
    try:
        os.setsid()
        os.close(in_session)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        log = os.open(request["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        for fd in {log, null, *fds} - {0, 1, 2}:  # the zygote's pipes (its stdin and stdout are replaced)
            os.close(fd)
        os.environ.clear()
        os.environ.update(request["env"])
        argv = request["argv"]  # [python, "-m", module, args...]
        sys.argv = [argv[2], *argv[3:]]
        # the preload imported the module: runpy says so ("found in sys.modules ... unpredictable behaviour"),
        # in every node's log; it runs as __main__ from its source all the same, as ``python -m`` would
        warnings.filterwarnings("ignore", message=r".* found in sys\.modules after import of package",
                                category=RuntimeWarning, module="runpy")
        try:
            runpy.run_module(argv[2], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if not isinstance(exc.code, (int, type(None))):
                print(exc.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - the node's traceback to its log, then its exit code
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def serve(preload: list[str]) -> int:
    for spec in preload:
        module, _, function = spec.partition(":")
        loaded = importlib.import_module(module)
        if function:
            getattr(loaded, function)()
    out = sys.stdout
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a child's end wakes the select below
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor ends the zygote (its stdin), not a Ctrl-C
    stdin = sys.stdin.fileno()
    fds = (stdin, out.fileno(), wake_r, wake_w)
    pending = b""
    print(json.dumps({"ready": os.getpid()}), file=out, flush=True)
    children: set[int] = set()
    while True:
        ready, _, _ = select.select([stdin, wake_r], [], [], 1.0)
        if wake_r in ready:
            os.read(wake_r, 4096)
        while children:  # every child that ended
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            children.discard(pid)
            print(json.dumps({"exit": pid, "code": os.waitstatus_to_exitcode(status)}), file=out, flush=True)
        if stdin in ready:
            chunk = os.read(stdin, 65536)
            if not chunk:  # the supervisor is done; a child it did not stop is on its own
                return 0
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                request = json.loads(line)
                out.flush()
                in_session_r, in_session_w = os.pipe()
                pid = os.fork()
                if pid == 0:
                    os.close(in_session_r)
                    _child(request, fds, in_session_w)
                os.close(in_session_w)
                # the pid goes out only once it names a process group (the supervisor signals the group)
                os.read(in_session_r, 1)  # the end of the pipe: the child is in its session, or already gone
                os.close(in_session_r)
                children.add(pid)
                print(json.dumps({"id": request["id"], "pid": pid}), file=out, flush=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(serve(sys.argv[1:]))
