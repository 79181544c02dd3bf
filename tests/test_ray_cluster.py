"""The Flower simulation attached to a running Ray cluster instead of its own (marked e2e).

``ray start --head`` starts a one-node cluster with its own temp dir, ports and 2 CPUs.
``flwr run`` is given ``RAY_ADDRESS``; flwr 1.42's Ray backend calls ``ray.init()``
without an address, which then joins that cluster (``ray.init`` reads ``RAY_ADDRESS``)
instead of starting a private Ray. The test shows that the ClientApp actors ran on the
cluster, then stops exactly that Ray: the processes that mention its temp dir and all
their descendants, never ``ray stop`` (which would stop every Ray on the machine).
"""

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from tests.support import (
    BIN,
    FLWR,
    SMALL_RUN,
    app_dir,
    flwr_environment,
    free_port,
    pids_mentioning,
    stop_processes_mentioning,
)
from umeda_flwr.deploy.processes import snapshot, terminate

pytestmark = pytest.mark.e2e


def _cluster_pids(temp_dir: Path, client_port: int) -> list[int]:
    """The cluster's processes: those naming its temp dir, and its Ray Client proxy.

    The proxy (``ray.util.client.server --mode=proxy``) names neither the temp dir nor a
    loopback address, only its own port.
    """
    return pids_mentioning(str(temp_dir)) + pids_mentioning(f" --port={client_port} ")


def _stop_ray(temp_dir: Path, client_port: int) -> None:
    """SIGTERM, then SIGKILL, the cluster's processes and their descendants (workers)."""
    terminate(snapshot(_cluster_pids(temp_dir, client_port)), timeout=5.0)


@pytest.fixture
def ray_head():
    # Short path: Ray puts unix sockets under it (at most 107 bytes).
    temp_dir = Path(tempfile.mkdtemp(prefix="umeda-ray-", dir="/tmp"))
    port, client_port = free_port(), free_port()
    cmd = [
        str(BIN / "ray"),
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        "--num-cpus=2",
        "--num-gpus=0",
        f"--temp-dir={temp_dir}",
        "--include-dashboard=false",
        "--disable-usage-stats",
        # Every port with a fixed default gets a free one, so other Rays are not disturbed.
        f"--ray-client-server-port={client_port}",
        f"--dashboard-agent-listen-port={free_port()}",
        f"--dashboard-agent-grpc-port={free_port()}",
        f"--runtime-env-agent-port={free_port()}",
        f"--metrics-export-port={free_port()}",
    ]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        yield f"127.0.0.1:{port}", temp_dir
    finally:
        _stop_ray(temp_dir, client_port)
        leftover = _cluster_pids(temp_dir, client_port)
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert not leftover, f"Ray processes survived: {leftover}"


def test_flwr_run_attaches_to_a_running_ray_cluster(ray_head, tmp_path):
    address, temp_dir = ray_head
    home = tmp_path / "flwr-home"
    env = {**flwr_environment(home), "RAY_ADDRESS": address}
    cmd = [
        str(FLWR),
        "run",
        str(app_dir()),
        "--stream",
        "--run-config",
        f"{SMALL_RUN} output-dir='{tmp_path}' run-name='ray' fraction-evaluate=0.0",
        "--federation-config",
        "num-supernodes=2 client-resources-num-cpus=1",
    ]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=420)
    finally:
        # The local SuperLink `flwr run` started, and the Ray driver under it.
        stop_processes_mentioning(str(home))
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    results_file = tmp_path / "ray" / "results.json"
    assert results_file.is_file(), log
    results = json.loads(results_file.read_text())
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2], log
    for entry in results["rounds"][1:]:
        assert {c["partition-id"] for c in entry["clients"]} == {0, 1}
    # The ClientApp actors ran as workers of this cluster: their logs are in its session.
    worker_logs = list((temp_dir / "session_latest" / "logs").glob("worker-*"))
    actor_logs = [p for p in worker_logs if "ClientAppActor" in p.read_text(errors="replace")]
    assert actor_logs, f"no ClientAppActor worker in {temp_dir}; log:\n{log}"
