"""A bench's bus over mutual TLS with access control (issue 19), on loopback.

``ghost certs init`` makes a CA, a certificate per node and operator and
their Zenoh files; here the hub (a router, from ``zenoh-hub.json5``) and
clients (from their own files) meet on ``tls/127.0.0.1``, and the test checks
what the access control promises: a client without a certificate reaches
nothing, a device's certificate cannot publish DM commands or query the loop's
control, the RTC's and an operator's can. Leaving loopback needs ``tls/``
endpoints and mutual TLS (tests/test_netns.py does it across namespaces).
"""
from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509

from rtc.transport import bus, certs
from tools.ops.router import router_config
from waiting import wait_until

ROOT = "tlsbench"


@pytest.fixture(scope="module")
def bench_certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    port = bus.free_loopback_port()
    ids = certs.init(directory, operators=["alice"])
    files = certs.write_zenoh_configs(directory, ids, f"tls/127.0.0.1:{port}", ROOT)
    return directory, ids, files


def test_certs_are_signed_by_the_ca_and_keys_are_private(bench_certs) -> None:
    directory, ids, files = bench_certs
    ca = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
    assert set(ids) == {*certs.NODES, "operator-alice"} and set(files) == set(ids)
    for name, identity in ids.items():
        cert = x509.load_pem_x509_certificate(identity.certificate.read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == name
        assert stat.S_IMODE(os.stat(identity.key).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(directory / "ca-key.pem").st_mode) == 0o600
    with pytest.raises(FileExistsError):
        certs.init(directory)  # a CA is never replaced


def test_leaving_loopback_needs_tls_endpoints_and_mutual_tls(bench_certs, tmp_path: Path) -> None:
    _directory, _ids, files = bench_certs
    rtc = json.loads(files["rtc"].read_text().split("\n", 1)[1])
    rtc["connect"]["endpoints"] = ["tls/192.0.2.1:7447"]  # off loopback (TEST-NET-1: never a target)
    remote_file = tmp_path / "remote.json5"
    remote_file.write_text(json.dumps(rtc))
    bus.BusConfig(config_file=remote_file).to_zenoh()  # tls/ under mutual TLS: accepted
    tcp = dict(rtc, connect={"endpoints": ["tcp/192.0.2.1:7447"]})
    (tmp_path / "tcp.json5").write_text(json.dumps(tcp))
    with pytest.raises(ValueError, match="only tls/"):
        bus.BusConfig(config_file=tmp_path / "tcp.json5").to_zenoh()  # TLS on, but a plain TCP endpoint
    plain = dict(rtc, transport={})
    (tmp_path / "plain.json5").write_text(json.dumps(plain))
    with pytest.raises(ValueError, match="mutual TLS"):
        bus.BusConfig(config_file=tmp_path / "plain.json5").to_zenoh()  # tls/ endpoint, no mutual TLS
    with pytest.raises(ValueError, match="mutual TLS"):
        router_config(0, tmp_path / "plain.json5")


def client(files: dict, name: str | None) -> zenoh.Session:
    if name is None:  # TLS, the CA, but no certificate of its own
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        hub = json.loads(files["rtc"].read_text().split("\n", 1)[1])["connect"]["endpoints"]
        conf.insert_json5("connect/endpoints", json.dumps(hub))
        conf.insert_json5("transport/link/tls", json.dumps(
            {"root_ca_certificate": str(files["rtc"].parent / "ca.pem")}))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)
    return bus.open_session(bus.BusConfig(config_file=files[name]))


def test_the_hub_admits_only_certified_peers_and_enforces_who_publishes_and_controls(bench_certs) -> None:
    _directory, _ids, files = bench_certs
    hub = zenoh.open(router_config(0, files["hub"]))
    sessions: list[zenoh.Session] = []
    try:
        dm = client(files, "dm")
        sessions.append(dm)
        commands: list[bytes] = []
        sub = dm.declare_subscriber(f"{ROOT}/dm/command", lambda s: commands.append(s.payload.to_bytes()))
        rtc = client(files, "rtc")
        sessions.append(rtc)
        queryable = rtc.declare_queryable(f"{ROOT}/rtc/control/status", lambda q: q.reply(q.key_expr, b"ok"))

        def asks(session: zenoh.Session) -> bool:
            return any(r.ok is not None for r in session.get(f"{ROOT}/rtc/control/status", timeout=2.0))

        assert wait_until(lambda: (rtc.put(f"{ROOT}/dm/command", b"rtc") or True) and b"rtc" in commands, 10.0)
        wfs = client(files, "wfs")
        sessions.append(wfs)
        time.sleep(1.0)
        for _ in range(5):
            wfs.put(f"{ROOT}/dm/command", b"wfs")  # refused at the hub
        time.sleep(1.0)
        assert b"wfs" not in commands
        operator = client(files, "operator-alice")
        sessions.append(operator)
        assert wait_until(lambda: asks(operator), 10.0)  # an operator may call the loop's control
        assert not asks(wfs)  # a device may not
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            sessions.append(client(files, None))  # no certificate of its own: the hub's TLS refuses it
        # the learning hook's actions go to the DM: only the policy node may answer them
        def actions() -> set[bytes]:
            return {r.ok.payload.to_bytes() for r in rtc.get(f"{ROOT}/policy/act", target=zenoh.QueryTarget.ALL,
                                                           consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
                    if r.ok is not None}

        forged = wfs.declare_queryable(f"{ROOT}/policy/act", lambda q: q.reply(q.key_expr, b"wfs"))
        policy = client(files, "policy")
        sessions.append(policy)
        real = policy.declare_queryable(f"{ROOT}/policy/act", lambda q: q.reply(q.key_expr, b"policy"))
        assert wait_until(lambda: b"policy" in actions(), 10.0)
        time.sleep(1.0)  # the forged queryable's declaration has had time to reach the hub
        assert actions() == {b"policy"}  # the wfs's forged answers are refused at the hub
        forged.undeclare()
        real.undeclare()
        sub.undeclare()
        queryable.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        hub.close()


def test_a_killed_hub_comes_back_and_its_clients_reconnect(bench_certs) -> None:
    """kill -9 the hub (a router process): its clients lose each other, and find each other again once it
    is restarted (the time is printed)."""
    import signal
    import subprocess
    import sys

    _directory, _ids, files = bench_certs
    repo = Path(__file__).resolve().parents[1]
    argv = [sys.executable, "-m", "tools.cli.app", "router", "--zenoh-config", str(files["hub"])]

    import socket

    port = int(json.loads(files["hub"].read_text().split("\n", 1)[1])["listen"]["endpoints"][0].rsplit(":", 1)[1])

    def listening() -> bool:
        with socket.socket() as sock:
            return sock.connect_ex(("127.0.0.1", port)) == 0

    def hub() -> subprocess.Popen:
        proc = subprocess.Popen(argv, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        assert wait_until(listening, 30.0), "the hub did not come up"
        return proc

    proc = hub()
    sessions: list[zenoh.Session] = []
    try:
        dm, rtc = client(files, "dm"), client(files, "rtc")
        sessions += [dm, rtc]
        got: list[bytes] = []
        sub = dm.declare_subscriber(f"{ROOT}/dm/command", lambda s: got.append(s.payload.to_bytes()))
        assert wait_until(lambda: (rtc.put(f"{ROOT}/dm/command", b"before") or True) and b"before" in got, 10.0)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        time.sleep(1.0)
        got.clear()
        rtc.put(f"{ROOT}/dm/command", b"during")
        time.sleep(0.5)
        assert b"during" not in got  # no hub: nothing goes
        t0 = time.monotonic()
        proc = hub()
        assert wait_until(lambda: (rtc.put(f"{ROOT}/dm/command", b"after") or True) and b"after" in got, 60.0), \
            "the clients did not find each other again through the restarted hub"
        print(f"clients reconnected {time.monotonic() - t0:.2f} s after the hub restarted")
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
