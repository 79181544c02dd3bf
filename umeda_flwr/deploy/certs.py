"""TLS certificates and SuperNode authentication keys for a Flower deployment.

Everything a SuperLink with TLS and SuperNode authentication needs, made with the
``cryptography`` package (a Flower dependency):

- ``ca.crt`` / ``ca.key``: a private certificate authority. ``ca.crt`` is public: every
  SuperNode and every ``flwr`` CLI user gets it (``--root-certificates`` /
  ``root-certificates``); ``ca.key`` stays with whoever issues certificates.
- ``server.pem`` / ``server.key``: the SuperLink's certificate (signed by the CA) with
  subject alternative names for ``localhost``, ``127.0.0.1``, ``::1`` and every host name
  or IP address given, i.e. every name under which SuperNodes and the CLI reach it.
- ``supernode-<i>.key`` / ``supernode-<i>.pub``: one ECDSA P-384 key pair per SuperNode in
  OpenSSH format, the format ``flower-supernode --auth-supernode-private-key`` and
  ``flwr supernode register`` read in flwr 1.42. The private key stays on its edge box;
  the public key is registered with the SuperLink (:func:`register_supernodes`), which
  then refuses every SuperNode whose key it does not know.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_CERT = "ca.crt"
CA_KEY = "ca.key"
SERVER_CERT = "server.pem"
SERVER_KEY = "server.key"
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")
VALID_DAYS = 365


@dataclass(frozen=True)
class Certificates:
    """Paths of the SuperLink's TLS files."""

    ca_cert: Path
    ca_key: Path
    server_cert: Path
    server_key: Path


@dataclass(frozen=True)
class NodeKey:
    """Paths of one SuperNode's authentication key pair."""

    private_key: Path
    public_key: Path


def make_certificates(
    directory: Path, hosts: Iterable[str] = (), *, valid_days: int = VALID_DAYS
) -> Certificates:
    """Write a CA and a SuperLink certificate valid for ``localhost`` and ``hosts``.

    Parameters
    ----------
    directory : Path
        Folder for ``ca.crt``, ``ca.key``, ``server.pem``, ``server.key`` (created).
    hosts : Iterable[str]
        Extra DNS names or IP addresses the SuperLink is reached under.
    valid_days : int
        Validity of both certificates.

    Returns
    -------
    Certificates
        The paths written.

    """
    if valid_days < 1:
        raise ValueError(f"valid_days must be >= 1, got {valid_days}")
    names = _unique([*DEFAULT_HOSTS, *hosts])
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    not_before, not_after = (
        now - datetime.timedelta(minutes=5),
        now + datetime.timedelta(days=valid_days),
    )

    ca_key = ec.generate_private_key(ec.SECP384R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "UMEDA deployment CA")])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(cert_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA384())
    )

    server_key = ec.generate_private_key(ec.SECP384R1())
    server_cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0])]))
        .issuer_name(ca_name)
        .public_key(server_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(cert_sign=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False)
        .add_extension(x509.SubjectAlternativeName([_general_name(n) for n in names]), False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        )
        .sign(ca_key, hashes.SHA384())
    )

    paths = Certificates(
        ca_cert=directory / CA_CERT,
        ca_key=directory / CA_KEY,
        server_cert=directory / SERVER_CERT,
        server_key=directory / SERVER_KEY,
    )
    _write(paths.ca_cert, ca_cert.public_bytes(serialization.Encoding.PEM))
    _write(paths.ca_key, _private_pem(ca_key), secret=True)
    _write(paths.server_cert, server_cert.public_bytes(serialization.Encoding.PEM))
    _write(paths.server_key, _private_pem(server_key), secret=True)
    return paths


def make_node_keys(directory: Path, count: int, *, start: int = 0) -> list[NodeKey]:
    """Write ``count`` SuperNode key pairs ``supernode-<i>.key/.pub`` for ``i`` from ``start``.

    The keys are ECDSA P-384 in OpenSSH format: the private key is what
    ``flower-supernode --auth-supernode-private-key`` loads, the public key what
    ``flwr supernode register`` accepts.
    """
    if count < 0 or start < 0:
        raise ValueError(f"count and start must be >= 0, got {count} and {start}")
    directory.mkdir(parents=True, exist_ok=True)
    keys = []
    for i in range(start, start + count):
        key = ec.generate_private_key(ec.SECP384R1())
        pair = NodeKey(
            private_key=directory / f"supernode-{i}.key",
            public_key=directory / f"supernode-{i}.pub",
        )
        _write(
            pair.private_key,
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.OpenSSH,
                serialization.NoEncryption(),
            ),
            secret=True,
        )
        public = key.public_key().public_bytes(
            serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH
        )
        _write(pair.public_key, public + f" umeda-supernode-{i}\n".encode())
        keys.append(pair)
    return keys


def register_supernodes(
    public_keys: Sequence[Path],
    connection: str,
    *,
    env: dict[str, str] | None = None,
    flwr: str | None = None,
    timeout: float = 60.0,
) -> list[int]:
    """Register public keys with a running SuperLink through ``flwr supernode register``.

    A SuperLink started with ``--enable-supernode-auth`` accepts only SuperNodes whose
    public key was registered this way. The registration lives in the SuperLink's state:
    with the default in-memory state it is lost when the SuperLink restarts (start it with
    ``--database FILE`` to keep it).

    Parameters
    ----------
    public_keys : Sequence[Path]
        OpenSSH public keys (``supernode-<i>.pub``).
    connection : str
        Name of the SuperLink connection in the Flower configuration (``FLWR_HOME``).
    env : dict[str, str] | None
        Environment of the ``flwr`` calls (default: this process's).
    flwr : str | None
        The ``flwr`` executable (default: the one beside this Python).
    timeout : float
        Seconds allowed per registration.

    Returns
    -------
    list[int]
        The node ids the SuperLink assigned, in the order of ``public_keys``.

    """
    exe = flwr or str(Path(sys.executable).with_name("flwr"))
    node_ids = []
    for key in public_keys:
        proc = subprocess.run(
            [exe, "supernode", "register", str(key), connection, "--format", "json"],
            env=env if env is not None else dict(os.environ),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        reply = _last_json_line(proc.stdout)
        if proc.returncode != 0 or not reply or not reply.get("success"):
            raise RuntimeError(
                f"registering {key} with SuperLink connection {connection!r} failed "
                f"(exit {proc.returncode}): {(proc.stdout + proc.stderr).strip()}"
            )
        node_ids.append(int(reply["node-id"]))
    return node_ids


def _last_json_line(text: str) -> dict | None:
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except ValueError:
            continue
        if isinstance(value, dict):
            return value
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def _unique(names: Iterable[str]) -> list[str]:
    seen: list[str] = []
    for name in names:
        name = name.strip()
        if not name:
            raise ValueError("a host name must not be empty")
        if name not in seen:
            seen.append(name)
    return seen


def _general_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _key_usage(*, cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=not cert_sign,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def _private_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _write(path: Path, data: bytes, *, secret: bool = False) -> None:
    # Private keys are created owner-only from the start, never world-readable for a moment.
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
