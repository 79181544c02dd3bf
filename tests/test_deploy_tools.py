"""Certificates, node keys, the Flower config and pid bookkeeping of umeda_flwr.deploy (fast)."""

import dataclasses
import ipaddress
import socket
import sys
import time

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key, load_ssh_private_key
from flwr.cli.flower_config import parse_superlink_connection
from flwr.cli.supernode.register import try_load_public_key
from typer.testing import CliRunner

from umeda_flwr.cli import app
from umeda_flwr.deploy import flower_config
from umeda_flwr.deploy.certs import make_certificates, make_node_keys
from umeda_flwr.deploy.local import Deployment, DeploymentError, restart_superlink, start_local
from umeda_flwr.deploy.processes import ProcessRecord, descendants, free_port, start, stop


def test_server_certificate_is_signed_by_the_ca_for_every_host(tmp_path):
    paths = make_certificates(tmp_path, ["link.example.lan", "10.1.2.3"])
    ca = x509.load_pem_x509_certificate(paths.ca_cert.read_bytes())
    server = x509.load_pem_x509_certificate(paths.server_cert.read_bytes())
    server.verify_directly_issued_by(ca)
    sans = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "link.example.lan"}
    assert set(sans.get_values_for_type(x509.IPAddress)) == {
        ipaddress.ip_address(a) for a in ("127.0.0.1", "::1", "10.1.2.3")
    }
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert not server.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    key = load_pem_private_key(paths.server_key.read_bytes(), None)
    assert key.public_key() == server.public_key()
    for secret in (paths.ca_key, paths.server_key):
        assert secret.stat().st_mode & 0o077 == 0, secret


def test_node_keys_are_in_the_formats_flwr_reads(tmp_path):
    keys = make_node_keys(tmp_path, 2)
    assert [k.private_key.name for k in keys] == ["supernode-0.key", "supernode-1.key"]
    for pair in keys:
        # What flower-supernode --auth-supernode-private-key does:
        private = load_ssh_private_key(pair.private_key.read_bytes(), None)
        assert isinstance(private, ec.EllipticCurvePrivateKey)
        assert pair.private_key.stat().st_mode & 0o077 == 0
        # What flwr supernode register does (PEM of the same public key):
        pem = try_load_public_key(pair.public_key)
        assert pem.startswith(b"-----BEGIN PUBLIC KEY-----")
    assert keys[0].public_key.read_bytes() != keys[1].public_key.read_bytes()


def test_connection_round_trips_through_flwrs_own_parser(tmp_path):
    flower_config.write_connection(
        tmp_path, "edge", address="127.0.0.1:8000", root_certificates="/abs/ca.crt"
    )
    flower_config.write_connection(tmp_path, "plain", address="127.0.0.1:9000")
    config = flower_config.read(tmp_path)
    assert config["superlink"]["default"] == "local"  # Flower's default content is kept
    edge = parse_superlink_connection(config["superlink"]["edge"], "edge")
    assert (edge.address, edge.root_certificates, edge.insecure) == (
        "127.0.0.1:8000",
        "/abs/ca.crt",
        False,
    )
    assert parse_superlink_connection(config["superlink"]["plain"], "plain").insecure
    assert flower_config.remove_connection(tmp_path, "edge")
    assert not flower_config.remove_connection(tmp_path, "edge")
    assert "edge" not in flower_config.read(tmp_path)["superlink"]
    with pytest.raises(ValueError, match="absolute"):
        flower_config.write_connection(tmp_path, "x", address="a:1", root_certificates="ca.crt")


def _sleeper(tmp_path, name="sleeper", children=0):
    script = "import subprocess, sys, time\n"
    script += f"[subprocess.Popen(['sleep', '300']) for _ in range({children})]\n"
    script += "time.sleep(300)\n"
    return start(
        name,
        [sys.executable, "-c", script],
        log=tmp_path / f"{name}.log",
        env={"PATH": "/usr/bin:/bin"},
        cwd=tmp_path,
    )


def test_free_ports_are_never_repeated_in_one_process():
    # Before, 500 successive picks held a repeat in 20 of 20 tries on this machine.
    ports = [free_port() for _ in range(1000)]
    assert len(set(ports)) == len(ports)
    for port in ports[-5:]:
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))


def test_stop_ends_the_recorded_process_and_its_children(tmp_path):
    record, proc = _sleeper(tmp_path, children=2)
    try:
        deadline = time.monotonic() + 20
        while len(descendants(record.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        tree = descendants(record.pid)
        assert record.is_running() and len(tree) == 2
        assert stop([record], timeout=5) == [f"sleeper (pid {record.pid}): stopped"]
        assert proc.poll() is not None
        assert not descendants(record.pid)
        for pid, _ in tree:
            try:
                state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            assert state == "Z", f"child {pid} survived"
    finally:
        proc.kill()
        proc.wait()


def test_a_reused_pid_is_never_signalled(tmp_path):
    record, proc = _sleeper(tmp_path)
    try:
        imposter = ProcessRecord(
            name="old",
            pid=record.pid,
            start_time=record.start_time - 1,  # the pid now belongs to another process
            cmdline=record.cmdline,
            log=record.log,
        )
        assert not imposter.is_running()
        assert stop([imposter]) == [f"old (pid {record.pid}): not running"]
        assert proc.poll() is None and record.is_running()
    finally:
        proc.kill()
        proc.wait()


def _stopped_deployment(tmp_path, name: str = "sleeper", **fields) -> Deployment:
    """A saved deployment record whose one process (called ``name``) has exited."""
    record, proc = _sleeper(tmp_path)
    proc.kill()
    proc.wait()
    fields = {"tls": False, "auth": False, **fields}
    dep = Deployment(
        workdir=tmp_path,
        connection="c",
        address="127.0.0.1:1",
        flwr_home=tmp_path / "home",
        cwd=tmp_path,
        num_supernodes=1,
        processes=[dataclasses.replace(record, name=name)],
        **fields,
    )
    dep.save()
    return dep


def test_deployment_record_round_trips(tmp_path):
    dep = _stopped_deployment(
        tmp_path,
        tls=True,
        root_certificates=str(tmp_path / "ca.crt"),
        database=str(tmp_path / "state.db"),
        node_ids={"supernode-0": 7},
    )
    again = Deployment.load(tmp_path)
    assert again == dep and again.process("sleeper") == dep.processes[0]
    assert again.running() == []


def test_restart_refuses_a_superlink_without_database_or_still_running(tmp_path):
    dep = _stopped_deployment(tmp_path, name="superlink")
    with pytest.raises(DeploymentError, match="in memory.*--database"):
        restart_superlink(dep, timeout=1)
    result = CliRunner().invoke(app, ["deploy", "restart", "--workdir", str(tmp_path)])
    assert result.exit_code == 1 and "--database FILE" in result.output
    record, proc = _sleeper(tmp_path)
    try:
        dep.processes = [dataclasses.replace(record, name="superlink")]
        dep.database = str(tmp_path / "state.db")
        with pytest.raises(DeploymentError, match="still running"):
            restart_superlink(dep, timeout=1)
    finally:
        proc.kill()
        proc.wait()
    # Nothing was started or forgotten: the record still names the same process.
    assert Deployment.load(tmp_path).processes[0].name == "superlink"


def test_bad_arguments_are_refused_before_anything_starts(tmp_path):
    with pytest.raises(ValueError, match="TLS"):
        start_local(tmp_path, supernodes=2, auth=True)
    with pytest.raises(ValueError, match="supernodes"):
        start_local(tmp_path, supernodes=0)
    with pytest.raises(ValueError, match="connection"):
        start_local(tmp_path, supernodes=1, connection="a b")
    assert not list(tmp_path.iterdir())
    result = CliRunner().invoke(app, ["deploy", "local", "--workdir", str(tmp_path), "--auth"])
    assert result.exit_code == 2 and "--tls" in result.output
    result = CliRunner().invoke(app, ["deploy", "stop", "--workdir", str(tmp_path)])
    assert result.exit_code == 1 and "no deployment recorded" in result.output


def test_deploy_certs_command_writes_everything(tmp_path):
    result = CliRunner().invoke(
        app, ["deploy", "certs", str(tmp_path), "--host", "superlink", "--supernodes", "2"]
    )
    assert result.exit_code == 0, result.output
    names = {p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()}
    assert names == {
        "ca.crt",
        "ca.key",
        "server.pem",
        "server.key",
        "keys/supernode-0.key",
        "keys/supernode-0.pub",
        "keys/supernode-1.key",
        "keys/supernode-1.pub",
    }
    assert "umeda deploy register" in result.output
