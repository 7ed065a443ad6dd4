"""Certificates of a bench: one CA, a certificate per node and one per operator (``ghost certs init``).

Zenoh's TLS transport with mutual authentication (``enable_mtls``) admits only
peers whose certificate the bench's CA signed; its access control can then
name each peer by its certificate's common name (``cert_common_names``). So
every node gets its own key and certificate, with the node's name as common
name (``rtc``, ``dm``, ...), and an operator's certificate is named
``operator-<name>``. Keys are EC P-256, PKCS#8 PEM, written mode 0600.
The certificates name ``localhost`` and 127.0.0.1 as subject alternative
names, plus any host names or addresses given.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

NODES = ("recorder", "dm", "slm", "wfs", "sci", "policy", "rtc", "clock", "hub")
VALID_DAYS = 825


@dataclass(frozen=True)
class Identity:
    """Where one identity's files are."""

    name: str
    certificate: Path
    key: Path


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ghost bench"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _sans(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in ("localhost", "127.0.0.1", *hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(list(dict.fromkeys(names)))


def init(directory: str | Path, operators: Iterable[str] = ("operator",), hosts: Iterable[str] = (),
         nodes: Iterable[str] = NODES) -> dict[str, Identity]:
    """Make ``DIR/ca.pem`` (and its key) and a signed key pair per node and operator; return them by name.

    Raises
    ------
    FileExistsError
        If ``DIR/ca.pem`` exists (a CA is never replaced by accident).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "ca.pem").exists():
        raise FileExistsError(f"{out / 'ca.pem'} exists: a bench's CA is not replaced (remove the directory first)")
    now = dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("ghost bench CA")).issuer_name(_name("ghost bench CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_key(out / "ca-key.pem", ca_key)
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    sans = _sans(hosts)
    made = {}
    for name in [*nodes, *(f"operator-{o}" for o in operators)]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(sans, critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        made[name] = Identity(name, out / f"{name}.pem", out / f"{name}-key.pem")
        made[name].certificate.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(made[name].key, key)
    return made


def tls_section(ca: Path, identity: Identity) -> dict:
    """The ``transport.link.tls`` section of a Zenoh configuration for ``identity``, mutual TLS on."""
    return {"root_ca_certificate": str(ca), "enable_mtls": True,
            "listen_private_key": str(identity.key), "listen_certificate": str(identity.certificate),
            "connect_private_key": str(identity.key), "connect_certificate": str(identity.certificate),
            "verify_name_on_connect": True}


# which node alone may publish each stream (docs/protocol.md); every other identity is refused a put on it
PUBLISHERS = {"wfs/frame": "wfs", "slm/phase": "slm", "dm/state": "dm", "dm/events": "dm", "sci/frame": "sci",
              "dm/command": "rtc", "rtc/**": "rtc", "clock/tick": "clock"}
CONTROL_CALLERS = ("rtc",)  # besides the operators: the RTC sets the DM's flat after a calibration


def access_control(root: str, identities: Iterable[str]) -> dict:
    """Zenoh ``access_control`` for a bench under ``root``: each stream put only by its node, the control
    queryables queried only by operators (and the RTC); peers are named by their certificates' common names."""
    names = sorted(set(identities))
    rules, policies, subjects = [], [], {n: {"id": f"cn-{n}", "cert_common_names": [n]} for n in names}
    for stream, owner in PUBLISHERS.items():
        rid = f"put-{stream.replace('/', '-').replace('*', 'all')}"
        rules.append({"id": rid, "messages": ["put", "delete"], "flows": ["ingress"], "permission": "deny",
                      "key_exprs": [f"{root}/{stream}"]})
        policies.append({"rules": [rid], "subjects": [f"cn-{n}" for n in names if n != owner]})
    # the learning hook's actions reach the DM: only the policy node may answer them
    rules.append({"id": "answer-policy", "messages": ["declare_queryable", "reply"], "flows": ["ingress"],
                  "permission": "deny", "key_exprs": [f"{root}/policy/**"]})
    policies.append({"rules": ["answer-policy"], "subjects": [f"cn-{n}" for n in names if n != "policy"]})
    rules.append({"id": "control", "messages": ["query"], "flows": ["ingress"], "permission": "deny",
                  "key_exprs": [f"{root}/*/control/**"]})
    policies.append({"rules": ["control"], "subjects": [f"cn-{n}" for n in names
                                                        if not n.startswith("operator-") and n not in CONTROL_CALLERS]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": list(subjects.values()),
            "policies": [p for p in policies if p["subjects"]]}


def write_zenoh_configs(directory: str | Path, identities: dict[str, Identity], hub: str, root: str) -> dict[str, Path]:
    """Zenoh configurations beside the certificates: ``zenoh-hub.json5`` (a router listening on ``hub``, mutual
    TLS, the bench's access control) and ``zenoh-<name>.json5`` for every other identity (a client of it)."""
    import json

    out, ca = Path(directory), Path(directory) / "ca.pem"
    written = {}
    for name, identity in identities.items():
        conf: dict = {"transport": {"link": {"tls": tls_section(ca.resolve(), identity)}},
                      "scouting": {"multicast": {"enabled": False}}}
        if name == "hub":
            conf.update(mode="router", listen={"endpoints": [hub]},
                        access_control=access_control(root, [n for n in identities if n != "hub"]))
        else:
            conf.update(mode="client", connect={"endpoints": [hub]}, listen={"endpoints": []})
        path = out / f"zenoh-{name}.json5"
        path.write_text("// written by ghost certs init\n" + json.dumps(conf, indent=2) + "\n")
        written[name] = path
    return written
