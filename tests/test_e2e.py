"""Real `flwr run` of the app on a local simulation SuperLink (marked e2e).

The SuperLink is the one `flwr run` starts itself, as for a user, but on free ports and
with its own FLWR_HOME, so a SuperLink the developer already runs is never touched;
every process it spawned is stopped at the end, also when a test fails.
"""

import json
import random
import subprocess

import pytest

from clients.guard import ledger_path
from tests.support import (
    FLWR,
    SMALL_RUN,
    app_dir,
    flwr_environment,
    flwr_run,
    stop_processes_mentioning,
)
from umeda_flwr.privacy.ledger import NodeLedger
from umeda_flwr.privacy.policy import NODE_CONFIG_ENV
from umeda_flwr.sampling import sampling_seed

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def node_file(tmp_path_factory):
    """The simulation's node-config file: every node keeps a ledger file; partition 2 has a
    policy that takes runs without DP but at most epsilon 1 with it."""
    folder = tmp_path_factory.mktemp("nodes")
    path = folder / "nodes.toml"
    path.write_text(
        f"ledger-dir = '{folder / 'ledgers'}'\n\n[partition.2]\n"
        "policy.mechanisms = 'spdp,none'\npolicy.max-epsilon = 1.0\n"
    )
    return path


@pytest.fixture(scope="module")
def flwr_env(tmp_path_factory, node_file):
    home = tmp_path_factory.mktemp("flwr-home")
    user_pkg = tmp_path_factory.mktemp("user-strategies")
    (user_pkg / "my_strategies.py").write_text(
        "from flwr.serverapp.strategy import FedAvg\n\n\n"
        "class PlainFedAvg(FedAvg):\n"
        "    '''A user's strategy: Flower's FedAvg, unchanged.'''\n"
    )
    # The SuperLink `flwr run` starts passes its environment on to the simulation's nodes.
    yield {**flwr_environment(home, pythonpath=[user_pkg]), NODE_CONFIG_ENV: str(node_file)}
    # Stop the SuperLink `flwr run` left running and everything it started.
    stop_processes_mentioning(str(home))


def _flwr_run(env, out, run_name, extra, supernodes=3):
    return flwr_run(
        env,
        f"{SMALL_RUN} output-dir='{out}' run-name='{run_name}' {extra}",
        supernodes=supernodes,
    )


def test_flwr_run_default_umeda_with_spdp_writes_results(flwr_env, node_file, tmp_path):
    log = _flwr_run(flwr_env, tmp_path, "umeda", "privacy.mechanism='spdp' privacy.test-seed=3")
    run_dir = tmp_path / "umeda"
    for name in ("config.toml", "results.json", "metrics.csv", "curves.png", "model.pt"):
        assert (run_dir / name).is_file(), f"{name} missing; log:\n{log}"
    results = json.loads((run_dir / "results.json").read_text())
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2]
    for entry in results["rounds"][1:]:
        for key in (
            "mpjpe_mm",
            "pa_mpjpe_mm",
            "top1",
            "loc_rmse_cm",
            "bytes_up",
            "bytes_down",
            "aggregate_s",
            "epsilon",
            "epsilon_median",
        ):
            assert entry[key] is not None, key
        assert entry["bytes_up"] > 0 and entry["bytes_down"] > 0
        # Partition 2's own policy (the node-config file) refuses epsilon 2, naming the key.
        assert {c["partition-id"] for c in entry["clients"]} == {0, 1}
        assert any("privacy.epsilon" in f for f in entry["failures"]), entry["failures"]
        # Under DP a reply carries no training loss, and the clients are not asked to score
        # their private held-out splits: the server's own held-out set scores the model.
        assert entry["train_loss"] is None and entry.get("fed_mpjpe_mm") is None
    # Per-round calibration: the worst client's cumulative epsilon grows every round; the
    # server counts partition 2 too (it was sent the message), so 3 clients released.
    assert results["rounds"][1]["epsilon"] < results["rounds"][2]["epsilon"]
    assert results["final"]["released_clients"] == 3
    # Each node's ledger file holds its releases of this run (partition 2 made none).
    ledgers = node_file.parent / "ledgers"
    for pid, count in ((0, 2), (1, 2), (2, 0)):
        assert NodeLedger.open(ledger_path(ledgers, pid)).count("umeda") == count
    final = results["final"]
    assert final["mean_predictor_mpjpe_mm"] > 0 and final["num_partitions"] == 3
    assert results["config"]["strategy"] == "umeda"
    assert "Starting RunStrategy strategy" in log and "Strategy: UmedaStrategy" in log
    assert "[round 2/2]" in log and "epsilon" in log


def test_flwr_run_with_a_users_strategy_class(flwr_env, tmp_path):
    log = _flwr_run(flwr_env, tmp_path, "user", "strategy='my_strategies:PlainFedAvg'", 2)
    assert "Strategy: PlainFedAvg" in log  # the run controls wrap the user's strategy
    results = json.loads((tmp_path / "user" / "results.json").read_text())
    assert len(results["rounds"]) == 3 and results["final"]["num_partitions"] == 2


def test_bad_config_stops_before_round_one(flwr_env, tmp_path):
    cmd = [
        str(FLWR),
        "run",
        str(app_dir()),
        "--stream",
        "--run-config",
        f"model.gate='medium' output-dir='{tmp_path}'",
    ]
    proc = subprocess.run(cmd, env=flwr_env, capture_output=True, text=True, timeout=300)
    log = proc.stdout + proc.stderr
    assert "model.gate" in log
    assert "[ROUND 1" not in log
    assert not any(tmp_path.iterdir())


def test_partial_participation_trains_the_partitions_the_seed_says(flwr_env, tmp_path):
    # Prepare: what the seed promises (sampling.py): Flower's random.sample of 2 of the 4
    # partitions in partition order, `random` seeded per phase and round. Node IDs are new
    # random numbers in every run: without the ordering this passes by chance, 1 time in 36.
    seed = 5
    expected = []
    for server_round in (1, 2):
        random.seed(sampling_seed(seed, "train", server_round))
        expected.append(sorted(random.sample(range(4), 2)))
    # Execute
    log = _flwr_run(flwr_env, tmp_path, "sampled", f"seed={seed} fraction-train=0.5", 4)
    # Assert
    results = json.loads((tmp_path / "sampled" / "results.json").read_text())
    trained = [
        sorted(c["partition-id"] for c in r["clients"] if c["phase"] == "train")
        for r in results["rounds"][1:]
    ]
    assert trained == expected, log
    assert "4 nodes ordered by partition ID" in log
