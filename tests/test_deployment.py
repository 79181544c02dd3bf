"""Flower's deployment runtime on loopback: real SuperLink and SuperNode processes (marked).

One TLS SuperLink with SuperNode authentication and three registered SuperNodes serve the
module, started by ``umeda_flwr.deploy.local`` exactly as ``umeda deploy local --tls --auth``
does, with a private FLWR_HOME and free ports. The SuperLink restart test starts its own,
with its state in a database file (``--database FILE``): flwr's SQLite state makes every
message slower (a 2-round run here takes ~130 s instead of ~90 s), so only the test that
needs it pays for it. Every process is stopped by its recorded pid at the end, also when a
test fails; a sweep for anything that still mentions the deployment's folder follows.

The last test kills a SuperNode, so the tests run in file order.
"""

import json
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import tomli_w
from flwr.common.config import parse_config_args

from clients.guard import ledger_path
from tests.support import FLWR, SMALL_RUN, app_dir, stop_processes_mentioning
from umeda_flwr.config import CHECKPOINT_FILE
from umeda_flwr.deploy import flower_config
from umeda_flwr.deploy.certs import make_node_keys
from umeda_flwr.deploy.local import (
    Deployment,
    node_ledger_dir,
    restart_superlink,
    restart_supernode,
    start_local,
    stop_local,
)
from umeda_flwr.deploy.processes import kill_tree, stop
from umeda_flwr.privacy.ledger import NodeLedger

pytestmark = pytest.mark.deployment

CONNECTION = "umeda-test"


@contextmanager
def _local_deployment(root: Path, database: Path | None = None) -> Iterator[Deployment]:
    """Three registered SuperNodes behind a TLS, authenticating SuperLink; all stopped after."""
    workdir = root / "work"
    try:
        yield start_local(
            workdir,
            supernodes=3,
            tls=True,
            auth=True,
            connection=CONNECTION,
            flwr_home=root / "flwr-home",
            cwd=root,
            database=database,
        )
    finally:
        if (workdir / "deployment.json").exists():
            stop_local(workdir)
        stop_processes_mentioning(str(root))


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    with _local_deployment(tmp_path_factory.mktemp("deploy")) as local:
        yield local


@pytest.fixture
def restartable(tmp_path_factory):
    """A deployment of its own whose SuperLink keeps its state in a database file."""
    root = tmp_path_factory.mktemp("deploy-db")
    with _local_deployment(root, database=root / "state" / "superlink.db") as local:
        yield local


@pytest.fixture(scope="module")
def two_rounds(deployment, tmp_path_factory):
    """The module's uninterrupted run: SMALL_RUN's 2 rounds on the 3 SuperNodes."""
    out = tmp_path_factory.mktemp("two-rounds")
    proc = subprocess.run(
        _run_command(out, "tls-auth"),
        env=deployment.client_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    return out / "tls-auth", _results(out, "tls-auth", log), log


def _run_command(out: Path, run_name: str, extra: str = "") -> list[str]:
    """`flwr run . <connection>`, the run config given as a TOML file (as conf/*.toml are)."""
    overrides = parse_config_args([f"{SMALL_RUN} output-dir='{out}' run-name='{run_name}'"])
    overrides.update(parse_config_args([extra]))  # ``extra`` may override SMALL_RUN's keys
    config_file = out / f"{run_name}.toml"
    config_file.write_text(tomli_w.dumps(overrides))
    return [
        str(FLWR),
        "run",
        str(app_dir()),
        CONNECTION,
        "--stream",
        "--run-config",
        str(config_file),
    ]


@contextmanager
def _background_run(
    cmd: list[str], deployment: Deployment, output: Path
) -> Iterator[subprocess.Popen]:
    """``cmd`` running in the background, its output in ``output``; killed if still running."""
    with output.open("w") as out:
        run = subprocess.Popen(cmd, env=deployment.client_env(), stdout=out, stderr=out)
    try:
        yield run
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()


def _wait_while(condition, run: subprocess.Popen, output: Path, failure: str) -> None:
    """Poll ``condition`` until it is false; fail if the run ends or 300 s pass first."""
    deadline = time.monotonic() + 300
    while condition():
        assert run.poll() is None, output.read_text()
        assert time.monotonic() < deadline, failure
        time.sleep(0.2)


def _log(record) -> str:
    return Path(record.log).read_text(errors="replace")


def _results(out: Path, run_name: str, log: str) -> dict:
    path = out / run_name / "results.json"
    assert path.is_file(), f"no results.json; log:\n{log}"
    return json.loads(path.read_text())


def test_connection_is_written_with_the_ca(deployment):
    config = flower_config.read(deployment.flwr_home)["superlink"][CONNECTION]
    assert config == {
        "address": deployment.address,
        "root-certificates": str(deployment.workdir / "certs" / "ca.crt"),
    }
    # The SuperLink serves HTTPS only and was told to refuse unknown SuperNodes.
    superlink = deployment.process("superlink")
    assert "--enable-supernode-auth" in superlink.cmdline
    assert "--database" not in superlink.cmdline  # flwr's default: state in memory
    assert "Uvicorn running on https://" in _log(superlink)
    assert len(deployment.node_ids) == 3


def test_unregistered_supernode_is_refused(deployment, tmp_path):
    (stray_key,) = make_node_keys(tmp_path, 1, start=9)  # never registered
    strays = [
        deployment.add_supernode(
            "stray-key",
            node_config="partition-id=0 num-partitions=3",
            private_key=stray_key.private_key,
        ),
        # Without a key a SuperNode makes its own and asks to self-register: also refused.
        deployment.add_supernode("stray-nokey", node_config="partition-id=1 num-partitions=3"),
    ]
    try:
        for _, proc in strays:
            proc.wait(timeout=120)
    finally:
        stop([record for record, _ in strays])
    for record, proc in strays:
        log = _log(record)
        # flwr logs its exit code 305 (connection refused); the process itself exits with 1.
        assert proc.returncode != 0, log
        assert "Exit Code: 305" in log and "Failed to initialize the connection" in log
        assert "SuperNode ID:" not in log and "Receiving:" not in log
    superlink_log = _log(deployment.process("superlink"))
    assert "No SuperNode found with the given public key" in superlink_log
    # The registered three are all still online, and nobody else is.
    assert _online(deployment) == set(deployment.node_ids.values())


def test_flwr_run_of_two_rounds_on_tls_and_authenticated_supernodes(deployment, two_rounds):
    run_dir, results, log = two_rounds
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2]
    for entry in results["rounds"][1:]:
        trained = {c["partition-id"] for c in entry["clients"] if c["phase"] == "train"}
        assert trained == {0, 1, 2}
        assert entry["bytes_up"] > 0 and not entry["failures"]
    for name in ("config.toml", "metrics.csv", "model.pt"):
        assert (run_dir / name).is_file(), name
    assert log.count("aggregate_train: Received 3 results and 0 failures") == 2
    for i in range(3):
        assert _log(deployment.process(f"supernode-{i}")).count("Receiving: train message") >= 2
    # The refused SuperNodes of the previous test never got anything.
    for name in ("stray-key", "stray-nokey"):
        assert "Receiving:" not in _log(deployment.process(name))


def _online(deployment: Deployment) -> set[int]:
    listing = subprocess.run(
        [str(FLWR), "supernode", "list", CONNECTION, "--format", "json"],
        env=deployment.client_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    nodes = json.loads(listing.stdout)["nodes"]
    return {int(n["node-id"]) for n in nodes if n["status"] == "online"}


def test_a_crashed_superlink_restarts_and_the_run_resumes_to_the_same_result(
    restartable: Deployment, two_rounds, tmp_path
):
    # Prepare: the module's uninterrupted run (same partitions, same run config), here
    # stopped by a SuperLink crash in round 2.
    deployment = restartable
    superlink = deployment.process("superlink")
    assert superlink.cmdline[superlink.cmdline.index("--database") + 1] == deployment.database
    _, whole, _ = two_rounds
    registered = dict(deployment.node_ids)  # the 3 SuperNodes' IDs from their keys
    output = tmp_path / "flwr-run.log"
    with output.open("w") as out:
        run = subprocess.Popen(
            _run_command(tmp_path, "tls-auth"), env=deployment.client_env(), stdout=out, stderr=out
        )
    run_dir = tmp_path / "tls-auth"
    try:
        deadline = time.monotonic() + 300
        while not (run_dir / CHECKPOINT_FILE).exists():  # written after round 1
            assert run.poll() is None, output.read_text()
            assert time.monotonic() < deadline, "no checkpoint after round 1"
            time.sleep(0.2)
        # The server box dies: the SuperLink with its SuperExec and ServerApp, at once.
        kill_tree(deployment.process("superlink"))
        run.wait(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode != 0, output.read_text()
    assert "Connection to the SuperLink is unavailable" in output.read_text()
    cut = json.loads((run_dir / "results.json").read_text())
    assert [r["round"] for r in cut["rounds"]] == [0, 1]

    # Execute: restart it from its database, then submit the run again with resume=.
    restart_superlink(deployment, timeout=180)
    proc = subprocess.run(
        _run_command(tmp_path, "resumed", f"resume='{run_dir}'"),
        env=deployment.client_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    log = proc.stdout + proc.stderr

    # Assert: the registered keys survived (same node IDs, all online, nobody refused) ...
    assert deployment.node_ids == registered
    assert _online(deployment) == set(registered.values())
    assert "No SuperNode found with the given public key" not in _tail_since_restart(deployment)
    # ... and the resumed run ran round 2 only and ends exactly like the uninterrupted one.
    assert proc.returncode == 0, log
    assert "Resuming" in log and log.count("aggregate_train: Received 3 results") == 1, log
    resumed = json.loads((run_dir / "results.json").read_text())
    keys = ("mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm", "train_loss")
    assert [[r["round"], *(r.get(k) for k in keys)] for r in resumed["rounds"]] == [
        [r["round"], *(r.get(k) for k in keys)] for r in whole["rounds"]
    ]
    assert resumed["final"]["mpjpe_mm"] == whole["final"]["mpjpe_mm"]


def _tail_since_restart(deployment: Deployment) -> str:
    text = _log(deployment.process("superlink"))
    return text[text.rfind("Uvicorn running on") :]


def test_a_restarted_supernode_keeps_its_privacy_ledger(deployment: Deployment, tmp_path):
    # Prepare: a DP run of 4 rounds; supernode-0 keeps its ledger in its node folder.
    ledger_file = ledger_path(node_ledger_dir(deployment.workdir / "supernode-0"), 0)
    before = NodeLedger.open(ledger_file).count()
    node_id = deployment.node_ids["supernode-0"]
    cmd = _run_command(tmp_path, "ledger", "num-server-rounds=4 privacy.mechanism='spdp'")
    output = tmp_path / "flwr-run.log"
    with _background_run(cmd, deployment, output) as run:
        _wait_while(
            lambda: NodeLedger.open(ledger_file).count() == before,  # its round-1 release
            run,
            output,
            "supernode-0 recorded no release",
        )
        # Execute: the edge box reboots (Flower keeps node state in memory only).
        stop([deployment.process("supernode-0")])
        assert restart_supernode(deployment, "supernode-0", timeout=180) == node_id
        run.wait(timeout=500)
    log = output.read_text()
    assert run.returncode == 0, log
    # Assert: the ledger holds the release from before the restart and those after it, all
    # filed under the run folder's name.
    releases = [r for r in NodeLedger.open(ledger_file).releases if r.run == "ledger"]
    rounds = [r.round for r in releases]
    assert rounds[0] == 1 and len(rounds) >= 2 and max(rounds) >= 3, (rounds, log)
    results = _results(tmp_path, "ledger", log)
    assert results["final"]["epsilon"] >= results["rounds"][1]["epsilon"] > 0


def test_a_supernode_killed_mid_round_does_not_stop_the_run(deployment: Deployment, tmp_path):
    victim = deployment.process("supernode-2")
    victim_id = deployment.node_ids["supernode-2"]
    already = _log(victim).count("Receiving: train message")
    cmd = _run_command(tmp_path, "killed", "fraction-evaluate=0.0")
    output = tmp_path / "flwr-run.log"
    with _background_run(cmd, deployment, output) as run:
        _wait_while(
            lambda: _log(victim).count("Receiving: train message") == already,
            run,
            output,
            "supernode-2 never received its train message",
        )
        # The node (and its ClientApp) dies while it trains, before it can reply. The
        # SuperLink notices the missing heartbeats (2 x 30 s in flwr 1.42) and answers the
        # pending message with a "Node Unavailable" error reply.
        kill_tree(victim)
        assert not victim.is_running()
        run.wait(timeout=400)
    log = output.read_text()
    assert run.returncode == 0, log
    # Flower's error reply for a dead node comes from the SuperLink (src node 1), so the
    # reason is in the log as "Node Unavailable"; the reply validation in front of the
    # strategy names the node that did not answer.
    assert "Node Unavailable" in log, log
    assert "Received 2 results" in log, log
    assert any(str(victim_id) in line for line in log.splitlines() if "WARNING" in line), log
    results = _results(tmp_path, "killed", log)
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2]
    first, second = results["rounds"][1], results["rounds"][2]
    assert {c["partition-id"] for c in first["clients"]} == {0, 1}
    assert "Node Unavailable" in json.dumps(first["failures"])
    # The next round samples only the nodes still online.
    assert {c["partition-id"] for c in second["clients"]} == {0, 1}
    assert not second["failures"]
