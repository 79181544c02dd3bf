"""A SuperLink and N SuperNodes on loopback as background processes (Flower deployment runtime).

This is the deployment path of edge boxes, run on one machine: the same
``flower-superlink`` and ``flower-supernode`` binaries, optionally with TLS and SuperNode
authentication, with SuperNode ``i`` serving partition ``i`` of ``N``. Everything the
deployment owns lives in its work directory: ``deployment.json`` (pids, start times,
command lines, ports), ``logs/``, ``certs/``, ``keys/`` and a private ``FLWR_HOME`` per
process. A SuperLink connection is written into the user's Flower configuration
(``$FLWR_HOME/config.toml``, default ``~/.flwr``), so ``flwr run . <connection>`` runs the
app on it. :func:`stop_local` stops exactly the recorded processes.

Runtime dependency installation is switched off on every process
(``FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION=1``): the ServerApp and ClientApps run in
this Python environment instead of a fresh ``uv`` environment per run.

Each SuperNode's node config names its privacy ledger's directory (``ledger-dir``, under the
node's folder), so the ledger outlives the SuperNode process: :func:`restart_supernode`
starts a stopped node again under its old key and ID, and its ledger goes on.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from umeda_flwr.deploy import certs, flower_config
from umeda_flwr.deploy.processes import ProcessRecord, free_port, start, stop
from umeda_flwr.privacy.policy import LEDGER_DIR_KEY

STATE_FILE = "deployment.json"
DEFAULT_CONNECTION = "umeda-local"
HOST = "127.0.0.1"
_NODE_ID = re.compile(r"SuperNode ID: (\d+)")


class DeploymentError(RuntimeError):
    """A deployment could not be started; the message names the log to read."""


@dataclass
class Deployment:
    """What ``umeda deploy local`` started, as recorded in ``<workdir>/deployment.json``."""

    workdir: Path
    connection: str
    address: str
    tls: bool
    auth: bool
    flwr_home: Path
    cwd: Path
    num_supernodes: int
    root_certificates: str | None = None
    database: str | None = None
    processes: list[ProcessRecord] = field(default_factory=list)
    node_ids: dict[str, int] = field(default_factory=dict)

    @property
    def state_file(self) -> Path:
        """``<workdir>/deployment.json``."""
        return self.workdir / STATE_FILE

    def save(self) -> None:
        """Write the record (atomically, so a crash never leaves half a file)."""
        data = {
            "workdir": str(self.workdir),
            "connection": self.connection,
            "address": self.address,
            "tls": self.tls,
            "auth": self.auth,
            "flwr_home": str(self.flwr_home),
            "cwd": str(self.cwd),
            "num_supernodes": self.num_supernodes,
            "root_certificates": self.root_certificates,
            "database": self.database,
            "processes": [p.to_json() for p in self.processes],
            "node_ids": self.node_ids,
        }
        tmp = self.state_file.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(self.state_file)

    @classmethod
    def load(cls, workdir: Path) -> Deployment:
        """Read ``<workdir>/deployment.json``."""
        path = Path(workdir) / STATE_FILE
        if not path.is_file():
            raise DeploymentError(f"no deployment recorded in {workdir} ({path} is missing)")
        data = json.loads(path.read_text())
        return cls(
            workdir=Path(data["workdir"]),
            connection=data["connection"],
            address=data["address"],
            tls=data["tls"],
            auth=data["auth"],
            flwr_home=Path(data["flwr_home"]),
            cwd=Path(data["cwd"]),
            num_supernodes=int(data["num_supernodes"]),
            root_certificates=data.get("root_certificates"),
            database=data.get("database"),
            processes=[ProcessRecord.from_json(p) for p in data["processes"]],
            node_ids={k: int(v) for k, v in data.get("node_ids", {}).items()},
        )

    def process(self, name: str) -> ProcessRecord:
        """The recorded process called ``name`` (``superlink``, ``supernode-0``, ...)."""
        for record in self.processes:
            if record.name == name:
                return record
        raise KeyError(name)

    def running(self) -> list[ProcessRecord]:
        """The recorded processes that are still the ones started."""
        return [p for p in self.processes if p.is_running()]

    def client_env(self) -> dict[str, str]:
        """Environment for ``flwr`` commands against this deployment's connection."""
        return {**os.environ, "FLWR_HOME": str(self.flwr_home)}

    def add_supernode(
        self,
        name: str,
        *,
        node_config: str,
        private_key: Path | None = None,
        root_certificates: str | None = None,
    ) -> tuple[ProcessRecord, subprocess.Popen]:
        """Start one more SuperNode against this SuperLink and record it.

        ``private_key`` is an OpenSSH EC key for SuperNode authentication (None: the node
        makes its own key, which a SuperLink with authentication refuses).
        ``root_certificates`` defaults to the deployment's CA when TLS is on.
        """
        home = self.workdir / name
        home.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, _script("flower-supernode"), "--superlink", self.address]
        ca = root_certificates or self.root_certificates
        cmd += ["--root-certificates", ca] if self.tls else ["--insecure"]
        if private_key is not None:
            cmd += ["--auth-supernode-private-key", str(Path(private_key).resolve())]
        cmd += ["--host", HOST, "--port", str(free_port()), "--node-config", node_config]
        record, proc = start(
            name, cmd, log=self.workdir / "logs" / f"{name}.log", env=_env(home), cwd=home
        )
        self.processes.append(record)
        self.save()
        return record, proc


def start_local(
    workdir: Path,
    *,
    supernodes: int,
    tls: bool = False,
    auth: bool = False,
    connection: str = DEFAULT_CONNECTION,
    flwr_home: Path | None = None,
    cwd: Path | None = None,
    database: Path | None = None,
    timeout: float = 120.0,
) -> Deployment:
    """Start a SuperLink and ``supernodes`` SuperNodes on loopback; return when all are online.

    Parameters
    ----------
    workdir : Path
        Folder for the record, logs, certificates, keys and the processes' homes.
    supernodes : int
        Number of SuperNodes; SuperNode ``i`` gets ``partition-id=i num-partitions=N``.
    tls : bool
        Serve the SuperLink over TLS with a fresh CA (``workdir/certs``).
    auth : bool
        SuperNode authentication: a key pair per SuperNode (``workdir/keys``), each public
        key registered with the SuperLink before the nodes start. Needs ``tls``.
    connection : str
        Name of the SuperLink connection written into the Flower configuration.
    flwr_home : Path | None
        Flower home holding that configuration (default: ``$FLWR_HOME`` or ``~/.flwr``).
    cwd : Path | None
        Working directory of the SuperLink, so of the ServerApp: relative ``output-dir``
        paths are resolved there (default: the current directory).
    database : Path | None
        SQLite file of the SuperLink's state (runs, registered SuperNode keys, node IDs),
        so that a restarted SuperLink (:func:`restart_superlink`) still knows them. None:
        Flower's in-memory state, lost when the SuperLink stops.
    timeout : float
        Seconds to wait for the SuperLink and for every SuperNode to be online.

    Returns
    -------
    Deployment
        The running deployment (also saved in ``workdir/deployment.json``).

    Raises
    ------
    DeploymentError
        If a process exits or is not ready in time; everything started is stopped again
        and the message names the log to read.

    """
    if supernodes < 1:
        raise ValueError(f"supernodes must be >= 1, got {supernodes}")
    if auth and not tls:
        raise ValueError("SuperNode authentication needs TLS: pass tls=True (--tls) with auth")
    if not re.fullmatch(r"[A-Za-z0-9_-]+", connection):
        raise ValueError(f"connection must be letters, digits, '-' or '_', got {connection!r}")
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    _refuse_running(workdir)
    port = free_port()
    deployment = Deployment(
        workdir=workdir,
        connection=connection,
        address=f"{HOST}:{port}",
        tls=tls,
        auth=auth,
        flwr_home=Path(flwr_home or flower_config.flwr_home()).resolve(),
        cwd=Path(cwd or Path.cwd()).resolve(),
        num_supernodes=supernodes,
        database=str(Path(database).resolve()) if database is not None else None,
    )
    if deployment.database is not None:
        Path(deployment.database).parent.mkdir(parents=True, exist_ok=True)
    deployment.save()
    try:
        _start_all(deployment, port, timeout)
    except BaseException:
        stop(deployment.processes)
        raise
    return deployment


def stop_local(workdir: Path, *, remove_connection: bool = False) -> list[str]:
    """Stop exactly the processes recorded in ``workdir``; return what happened, line by line.

    The SuperLink connection stays in the Flower configuration unless
    ``remove_connection`` (it then points at nothing until the next ``start_local``).
    """
    deployment = Deployment.load(Path(workdir))
    report = stop(reversed(deployment.processes))
    if remove_connection:
        removed = flower_config.remove_connection(deployment.flwr_home, deployment.connection)
        where = flower_config.config_path(deployment.flwr_home)
        report.append(
            f"removed SuperLink connection {deployment.connection!r} from {where}"
            if removed
            else f"SuperLink connection {deployment.connection!r} was not in {where}"
        )
    else:
        report.append(
            f"left SuperLink connection {deployment.connection!r} in "
            f"{flower_config.config_path(deployment.flwr_home)} (remove it with "
            "--remove-connection)"
        )
    return report


def _start_all(deployment: Deployment, port: int, timeout: float) -> None:
    workdir = deployment.workdir
    keys: list[certs.NodeKey] = []
    cmd = [sys.executable, _script("flower-superlink")]
    if deployment.tls:
        paths = certs.make_certificates(workdir / "certs")
        deployment.root_certificates = str(paths.ca_cert)
        cmd += [
            "--ssl-ca-certfile",
            str(paths.ca_cert),
            "--ssl-certfile",
            str(paths.server_cert),
            "--ssl-keyfile",
            str(paths.server_key),
        ]
    else:
        cmd += ["--insecure"]
    if deployment.auth:
        keys = certs.make_node_keys(workdir / "keys", deployment.num_supernodes)
        cmd += ["--enable-supernode-auth"]
    if deployment.database is not None:
        cmd += ["--database", deployment.database]
    cmd += [
        "--isolation",
        "subprocess",
        "--disable-runtime-dependency-installation",
        "--host",
        HOST,
        "--port",
        str(port),
    ]
    _start_superlink(deployment, cmd, port, timeout)

    flower_config.write_connection(
        deployment.flwr_home,
        deployment.connection,
        address=deployment.address,
        root_certificates=deployment.root_certificates,
    )
    if deployment.auth:
        ids = certs.register_supernodes(
            [k.public_key for k in keys], deployment.connection, env=deployment.client_env()
        )
        for i, node_id in enumerate(ids):
            deployment.node_ids[f"supernode-{i}"] = node_id
        deployment.save()

    started = []
    n = deployment.num_supernodes
    for i in range(n):
        started.append(
            deployment.add_supernode(
                f"supernode-{i}",
                node_config=(
                    f"partition-id={i} num-partitions={n} "
                    f"{LEDGER_DIR_KEY}='{node_ledger_dir(deployment.workdir / f'supernode-{i}')}'"
                ),
                private_key=keys[i].private_key if keys else None,
            )
        )
    for record, proc in started:
        node_id = wait_for_supernode(record, proc, timeout)
        deployment.node_ids[record.name] = node_id
    deployment.save()
    _confirm_online(deployment, timeout)


def node_ledger_dir(home: Path) -> Path:
    """The privacy ledger's directory of the SuperNode whose folder is ``home``."""
    return Path(home).resolve() / "privacy"


def restart_supernode(deployment: Deployment, name: str, *, timeout: float = 120.0) -> int:
    """Start SuperNode ``name`` again, as recorded, after it stopped or crashed.

    The same command line: the same node key (SuperNode authentication gives it its old
    node ID), node config and ledger directory, so its privacy ledger goes on where it
    stopped. A node that crashed is refused by the SuperLink until its heartbeats lapse
    (about 60 s in flwr 1.42), so the start is retried until ``timeout``; one stopped
    cleanly (SIGTERM) comes back at once. Returns the node ID once the SuperLink lists it
    online.

    Raises
    ------
    DeploymentError
        If the SuperNode still runs, or does not come back online in time.

    """
    old = deployment.process(name)
    if old.is_running():
        raise DeploymentError(f"{name} (pid {old.pid}) is still running; stop it first")
    home = deployment.workdir / name
    log = Path(old.log)
    deadline = time.monotonic() + timeout
    while True:
        offset = len(log.read_text(errors="replace")) if log.exists() else 0
        deployment.processes.remove(old)
        record, proc = start(name, old.cmdline, log=log, env=_env(home), cwd=home)
        deployment.processes.append(record)
        deployment.save()
        try:
            node_id = wait_for_supernode(
                record, proc, max(deadline - time.monotonic(), 1.0), offset
            )
            break
        except DeploymentError:
            # After a crash the SuperLink holds the node online until its heartbeats lapse
            # (2 x 30 s in flwr 1.42) and refuses to activate it again before: retry.
            if proc.poll() is None or time.monotonic() > deadline - 2.0:
                raise
            old = record
            time.sleep(2.0)
    deployment.node_ids[name] = node_id
    deployment.save()
    _confirm_online(deployment, timeout, names=[name])
    return node_id


def restart_superlink(deployment: Deployment, *, timeout: float = 120.0) -> ProcessRecord:
    """Start the deployment's SuperLink again, as recorded, after it stopped or crashed.

    The same command line, so the same address, certificates and ``--database``: with a
    database the restarted SuperLink still holds the registered SuperNode keys, their node
    IDs and the earlier runs, and the SuperNodes (which retry their connection forever)
    come back under their old IDs. Returns when every recorded SuperNode that still runs
    is online again. An unfinished run does not go on by itself: submit it again with
    ``resume=<its run folder>`` (see docs/deployment.md).

    Raises
    ------
    DeploymentError
        If the SuperLink still runs, was started without a database (a restart would
        forget every registered key and the SuperNodes would be refused), or does not
        come back in time.

    """
    old = deployment.process("superlink")
    if old.is_running():
        raise DeploymentError(
            f"the SuperLink (pid {old.pid}) is still running; stop it before restarting it"
        )
    if deployment.database is None:
        raise DeploymentError(
            "this deployment's SuperLink keeps its state in memory, so a restart would "
            "forget its runs, node IDs and registered SuperNode keys; start the deployment "
            "with a database (`umeda deploy local --database FILE`) to restart it"
        )
    port = int(deployment.address.rsplit(":", 1)[1])
    if _port_open(port):
        raise DeploymentError(f"port {port} of the SuperLink is taken by another process")
    deployment.processes.remove(old)
    record = _start_superlink(deployment, list(old.cmdline), port, timeout)
    # The SuperNodes reconnect on their own; wait for those still alive, by their old IDs.
    alive = [
        name
        for name in deployment.node_ids
        if any(p.name == name and p.is_running() for p in deployment.processes)
    ]
    _confirm_online(deployment, timeout, names=alive)
    return record


def _start_superlink(
    deployment: Deployment, cmd: list[str], port: int, timeout: float
) -> ProcessRecord:
    home = deployment.workdir / "superlink"
    home.mkdir(parents=True, exist_ok=True)
    log = deployment.workdir / "logs" / "superlink.log"
    # A restart appends to the same log: only what this process writes says it is ready.
    offset = log.stat().st_size if log.exists() else 0
    record, proc = start(
        "superlink",
        cmd,
        log=log,
        env=_env(home),
        cwd=deployment.cwd,
    )
    deployment.processes.insert(0, record)
    deployment.save()
    _wait_for_superlink(record, proc, port, timeout, offset)
    return record


def wait_for_supernode(
    record: ProcessRecord, proc: subprocess.Popen, timeout: float, offset: int = 0
) -> int:
    """Wait until a SuperNode is connected (its log names its node id); return the id.

    ``offset``: where this process's part of the log starts (a restart appends to it).
    """
    deadline = time.monotonic() + timeout
    log = Path(record.log)
    while True:
        text = log.read_text(errors="replace")[offset:] if log.exists() else ""
        match = _NODE_ID.search(text)
        if match:
            return int(match.group(1))
        if proc.poll() is not None:
            raise DeploymentError(
                f"{record.name} exited with code {proc.returncode} before connecting to the "
                f"SuperLink; see {log}:\n{_tail(log)}"
            )
        if time.monotonic() > deadline:
            raise DeploymentError(
                f"{record.name} did not connect to the SuperLink within {timeout:.0f} s; "
                f"see {log}:\n{_tail(log)}"
            )
        time.sleep(0.2)


def _wait_for_superlink(
    record: ProcessRecord, proc: subprocess.Popen, port: int, timeout: float, offset: int = 0
) -> None:
    deadline = time.monotonic() + timeout
    log = Path(record.log)
    while True:
        text = log.read_bytes()[offset:].decode(errors="replace") if log.exists() else ""
        if "Uvicorn running on" in text and _port_open(port):
            return
        if proc.poll() is not None:
            raise DeploymentError(
                f"the SuperLink exited with code {proc.returncode}; see {log}:\n{_tail(log)}"
            )
        if time.monotonic() > deadline:
            raise DeploymentError(
                f"the SuperLink did not start within {timeout:.0f} s; see {log}:\n{_tail(log)}"
            )
        time.sleep(0.2)


def _confirm_online(deployment: Deployment, timeout: float, names: list[str] | None = None) -> None:
    """Ask the SuperLink itself (``flwr supernode list``) that the nodes are online.

    ``names``: the recorded SuperNodes to wait for (default: all ``num_supernodes``).
    """
    if names is None:
        names = [f"supernode-{i}" for i in range(deployment.num_supernodes)]
    wanted = {deployment.node_ids[name] for name in names}
    deadline = time.monotonic() + timeout
    online: set[int] = set()
    while True:
        proc = subprocess.run(
            [_script("flwr"), "supernode", "list", deployment.connection, "--format", "json"],
            env=deployment.client_env(),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        try:
            nodes = json.loads(proc.stdout).get("nodes", [])
        except ValueError:
            nodes = []
        online = {int(n["node-id"]) for n in nodes if n.get("status") == "online"}
        if wanted <= online:
            return
        if time.monotonic() > deadline:
            raise DeploymentError(
                f"the SuperLink lists {len(wanted & online)} of {len(wanted)} SuperNodes as "
                f"online after {timeout:.0f} s; see the logs in {deployment.workdir / 'logs'}"
                f"\n{(proc.stdout + proc.stderr).strip()}"
            )
        time.sleep(1.0)


def _refuse_running(workdir: Path) -> None:
    if not (workdir / STATE_FILE).exists():
        return
    try:
        previous = Deployment.load(workdir)
    except (ValueError, KeyError):
        return
    running = previous.running()
    if running:
        names = ", ".join(f"{p.name} (pid {p.pid})" for p in running)
        raise DeploymentError(
            f"{workdir} already has a running deployment ({names}); stop it first with "
            f"`umeda deploy stop --workdir {workdir}`"
        )


def _env(home: Path) -> dict[str, str]:
    bin_dir = str(Path(sys.executable).parent)
    return {
        **os.environ,
        "FLWR_HOME": str(home),
        "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
        # The SuperLink and SuperNodes start `flower-superexec` by name.
        "PATH": os.pathsep.join([bin_dir, os.environ.get("PATH", "")]),
    }


def _script(name: str) -> str:
    path = Path(sys.executable).with_name(name)
    if not path.exists():
        raise DeploymentError(f"{name} not found beside {sys.executable}; is flwr installed?")
    return str(path)


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.5):
            return True
    except OSError:
        return False


def _tail(log: Path, lines: int = 15) -> str:
    if not log.exists():
        return "(no log written)"
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
