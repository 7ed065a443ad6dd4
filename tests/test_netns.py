"""The bench across hosts: network namespaces made here, mutual TLS, access control (issue 19).

As root (CI runs the suite as root), the test makes four namespaces joined by
veth pairs to the first, with addresses that exist only inside them:

* ``hub``: the router (``ghost router``, ``zenoh-hub.json5`` of ``ghost certs init``);
* ``dev``: the DM, SLM, WFS and science camera;
* ``rtc``: the RTC;
* ``op``: an operator's commands.

Every node runs with its own certificate and Zenoh file.
The test closes the loop from the operator's namespace and sees it run, then
checks the refusals: a client without a certificate cannot connect, the WFS
camera's certificate can neither publish DM commands (the DM receives none)
nor call ``loop close``. Nothing listens in the test's own namespace, and the
namespaces go at the end, failure or not.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from rtc.transport import certs
from benches import RATE_HZ, small_bench
from waiting import wait_until

REPO = Path(__file__).resolve().parents[1]
SIDES = {"dev": 1, "rtc": 2, "op": 3}  # namespace -> subnet 10.<n>.<k>.0/24 with the hub at .1
PORT = 20000 + uuid.uuid4().int % 10000  # the hub's port in its namespace; nothing may listen on it out here
DEVICES = ("dm", "slm", "wfs", "sci")

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="network namespaces need root and iproute2 (CI runs as root)")


def sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, text=True)


class Namespaces:
    """The four namespaces and their veth pairs; :meth:`remove` deletes them whatever happened."""

    def __init__(self) -> None:
        self.tag = uuid.uuid4().hex[:6]
        self.net = 10 + int(self.tag[:2], 16) % 200  # 10.<net>.<side>.0/24: private, inside the namespaces only
        self.names = {side: f"g{self.tag}{side}" for side in ("hub", *SIDES)}

    def address(self, side: str, hub: bool = False) -> str:
        return f"10.{self.net}.{SIDES[side]}.{1 if hub else 2}"

    def create(self) -> None:
        for ns in self.names.values():
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        for side, k in SIDES.items():
            a, b = f"h{self.tag}{k}", f"s{self.tag}{k}"
            sh("ip", "link", "add", a, "netns", self.names["hub"], "type", "veth", "peer", "name", b,
               "netns", self.names[side])
            sh("ip", "-n", self.names["hub"], "addr", "add", f"{self.address(side, hub=True)}/24", "dev", a)
            sh("ip", "-n", self.names[side], "addr", "add", f"{self.address(side)}/24", "dev", b)
            sh("ip", "-n", self.names["hub"], "link", "set", a, "up")
            sh("ip", "-n", self.names[side], "link", "set", b, "up")

    def remove(self) -> None:
        for ns in self.names.values():
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True)
            for pid in subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split():
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def in_ns(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


def edit(path: Path, **endpoints: list[str]) -> Path:
    conf = json.loads(path.read_text().split("\n", 1)[1])
    for section, value in endpoints.items():
        conf[section] = {"endpoints": value}
    path.write_text(json.dumps(conf))
    return path


def signal_group(p: subprocess.Popen, sig: int) -> None:
    """``sig`` to ``p``'s process group, or to ``p`` alone if it leads none (any more)."""
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        try:
            p.send_signal(sig)
        except ProcessLookupError:
            pass


AGENT = """
import json, sys, time
from rtc.transport import bus
session = bus.open_session(bus.BusConfig(config_file=sys.argv[1]))
for line in sys.stdin:
    question = json.loads(line)
    try:
        if question[0] == "alive":
            answer = bus.alive_nodes(session, sys.argv[2])
        else:
            answer = bus.query_json(session, question[1], {}, timeout_s=10.0)
    except Exception as exc:
        answer = {"error": str(exc)}
    print(json.dumps(answer), flush=True)
session.close()
"""


def test_the_loop_closes_across_namespaces_and_the_hub_refuses_what_it_must(tmp_path: Path) -> None:
    from tools.ops.up import prepare

    opts = small_bench(tmp_path, "netns", None, "closed")
    cfg = opts.config.with_changes(runtime={"bus": {"local_link": False},
                                            "sched": {"isolate_rtc": "off"}})
    calibration = prepare(cfg, tmp_path, None)
    bench = tmp_path / "bench.json"
    bench.write_text(cfg.model_dump_json())
    spaces = Namespaces()
    hosts = [spaces.address(s, hub=True) for s in SIDES]
    ids = certs.init(tmp_path / "pki", operators=["alice"], hosts=hosts)
    files = certs.write_zenoh_configs(tmp_path / "pki", ids, f"tls/{hosts[0]}:{PORT}", opts.root)
    edit(files["hub"], listen=[f"tls/{h}:{PORT}" for h in hosts])
    side_of = {**{d: "dev" for d in DEVICES}, "rtc": "rtc", "operator-alice": "op", "wfs": "dev"}
    for name, side in side_of.items():
        edit(files[name], connect=[f"tls/{spaces.address(side, hub=True)}:{PORT}"])
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    procs: list[subprocess.Popen] = []

    def start(side: str, *argv: str) -> None:
        log = open(tmp_path / f"{argv[2] if argv[1] == 'node' else 'router'}.log", "wb")  # noqa: SIM115
        procs.append(subprocess.Popen(in_ns(spaces.names[side], sys.executable, "-m", *argv), cwd=REPO, env=env,
                                      stdout=log, stderr=subprocess.STDOUT, start_new_session=True))

    def ghost(side: str, identity: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        return subprocess.run(in_ns(spaces.names[side], sys.executable, "-m", "tools.cli.app", *args, "--root",
                                    opts.root, "--zenoh-config", str(files[identity])), cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=timeout)

    try:
        spaces.create()
        start("hub", "tools.cli.app", "router", "--zenoh-config", str(files["hub"]), "--config", str(bench),
              "--root", opts.root)

        def hub_listens() -> bool:
            out = subprocess.run(in_ns(spaces.names["hub"], "ss", "-Hltn", f"sport = :{PORT}"), capture_output=True,
                                 text=True).stdout
            return out.count("LISTEN") >= len(SIDES)

        assert wait_until(hub_listens, 60.0), (tmp_path / "router.log").read_text()[-2000:]
        common = ["--config", str(bench), "--root", opts.root, "--calibration", str(calibration)]
        for name in (*DEVICES, "rtc"):
            start(side_of[name], "tools.cli.bench", "node", name, *common, "--zenoh-config", str(files[name]))
        # the operator's session, in its namespace: one process answering the test's questions line by line
        agent = subprocess.Popen(in_ns(spaces.names["op"], sys.executable, "-c", AGENT, str(files["operator-alice"]),
                                       opts.root), cwd=REPO, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(agent)

        def ask(*question: str) -> object:
            agent.stdin.write(json.dumps(question) + "\n")
            agent.stdin.flush()
            return json.loads(agent.stdout.readline())

        assert wait_until(lambda: set(ask("alive")) >= {*DEVICES, "rtc"}, 90.0), (
            ask("alive"), {p.name: p.read_text()[-800:] for p in tmp_path.glob("*.log")})
        op = ("op", "operator-alice")
        closed = ghost(*op, "loop", "close")  # the operator's CLI, across the hub
        assert closed.returncode == 0, closed.stderr
        first = ask("query", f"{opts.root}/rtc/control/status")
        time.sleep(2.0)
        later = ask("query", f"{opts.root}/rtc/control/status")
        assert later["loop"] == "closed" and later["commands"] - first["commands"] > RATE_HZ, (first, later)
        # refused: a device's certificate calls the loop's control (no answer reaches it: exit 3)
        refused = ghost("dev", "wfs", "loop", "open", timeout=60.0)
        assert refused.returncode == 3, (refused.returncode, refused.stderr)
        assert ask("query", f"{opts.root}/rtc/control/status")["loop"] == "closed"
        # refused: a device's certificate publishes DM commands (with the loop open, the DM receives none)
        assert ask("query", f"{opts.root}/rtc/control/open")["loop"] == "open"
        time.sleep(0.5)
        before = ask("query", f"{opts.root}/dm/state")["received"]
        # (BLOCK: every put leaves the forger's session; with the default DROP, a loaded machine drops some of
        # them in the forger's own queue, and the hub cannot count what never reached it)
        script = ("import sys, time, numpy as np, zenoh; from rtc.transport import bus; "
                  "s = bus.open_session(bus.BusConfig(config_file=sys.argv[1])); "
                  "p = bus.Publisher.declare(s, sys.argv[2], congestion=zenoh.CongestionControl.BLOCK); "
                  "assert p.wait_matched(30.0), 'the DM subscriber never became known'; "
                  "[p.put(np.full(492, 0.5, np.float32), 10**9 + k, 0, 0) or time.sleep(0.01) for k in range(50)]; "
                  "time.sleep(1.0); s.close()")
        forged = subprocess.run(in_ns(spaces.names["dev"], sys.executable, "-c", script, str(files["wfs"]),
                                      f"{opts.root}/dm/command"), cwd=REPO, env=env, capture_output=True, text=True,
                                timeout=60)
        assert forged.returncode == 0, forged.stderr
        after = ask("query", f"{opts.root}/dm/state")["received"]
        assert after == before, (before, after)
        # both refusals counted by the hub, per identity, action and key (and logged: below)
        # (the hub reads the refusals from its router's log pipe: on a loaded machine it counts them a little
        # after the client is done)
        def counted() -> dict:
            return {(r["identity"], r["action"], r["key"]): r["refused"]
                    for r in ask("query", f"{opts.root}/hub/refusals")["by_kind"]}

        wait_until(lambda: counted().get(("wfs", "put", f"{opts.root}/dm/command"), 0) >= 50, 30.0, 0.25)
        refusals = counted()
        assert refusals.get(("wfs", "put", f"{opts.root}/dm/command")) == 50, refusals
        assert refusals.get(("wfs", "query", f"{opts.root}/rtc/control/open"), 0) >= 1, refusals
        assert not any(who == "operator-alice" or who == "rtc" for who, _, _ in refusals), refusals
        agent.stdin.close()
        # refused: no certificate at all (the CA, but nothing of its own): the TLS handshake fails
        stranger = ("import sys, json, zenoh; c = zenoh.Config(); c.insert_json5('mode', '\"client\"'); "
                    "c.insert_json5('connect/endpoints', json.dumps([sys.argv[1]])); "
                    "c.insert_json5('transport/link/tls', json.dumps({'root_ca_certificate': sys.argv[2]})); "
                    "zenoh.open(c)")
        unknown = subprocess.run(in_ns(spaces.names["op"], sys.executable, "-c", stranger,
                                       f"tls/{spaces.address('op', hub=True)}:{PORT}", str(tmp_path / "pki" / "ca.pem")),
                                 capture_output=True, text=True, timeout=60)
        assert unknown.returncode != 0 and "Unable to connect" in unknown.stderr, unknown.stderr[-500:]
        # nothing of the bench listens in the test's own namespace
        listening = subprocess.run(["ss", "-Hltn", f"sport = :{PORT}"], capture_output=True, text=True).stdout
        assert listening.strip() == "", listening
    finally:
        for p in procs:  # each leads its own process group (start_new_session)
            if p.poll() is None:
                signal_group(p, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                signal_group(p, signal.SIGKILL)
                p.wait(5)
        spaces.remove()
    remaining = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert spaces.tag not in remaining, remaining
    logged = (tmp_path / "router.log").read_text()
    assert f"access control refused wfs a put on {opts.root}/dm/command" in logged, logged[-2000:]
    assert f"access control refused wfs a query on {opts.root}/rtc/control/open" in logged, logged[-2000:]
