"""A real `flwr run` of the app on an exported MM-Fi tree (marked e2e, about half a minute).

The simulator's data is written in MM-Fi's layout and the unchanged app trains on it with
``dataset='mmfi'``: per-subject clients, protocol1's 14-class action head, the toolbox's
random split for the server's held-out set.
"""

import json

import pytest

from tests.support import SMALL_RUN, flwr_environment, flwr_run, stop_processes_mentioning
from umeda_flwr.data import mmfi

pytestmark = pytest.mark.e2e


@pytest.fixture
def flwr_env(tmp_path_factory):
    home = tmp_path_factory.mktemp("flwr-home-mmfi")
    yield flwr_environment(home)
    stop_processes_mentioning(str(home))


def test_flwr_run_trains_on_an_exported_mmfi_tree(flwr_env, tmp_path):
    root = tmp_path / "mmfi"
    mmfi.export_simulation(root, scenes=2, subjects_per_scene=2, actions=3, frames=30, seed=1)
    log = flwr_run(
        flwr_env,
        f"{SMALL_RUN} dataset='mmfi' mmfi-root='{root}' mmfi.frame-stride=2 "
        f"output-dir='{tmp_path / 'out'}' run-name='mmfi'",
        supernodes=2,
    )
    results = json.loads((tmp_path / "out" / "mmfi" / "results.json").read_text())
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2]
    for entry in results["rounds"][1:]:
        assert entry["train_loss"] is not None and entry["mpjpe_mm"] > 0
        assert {c["partition-id"] for c in entry["clients"]} == {0, 1}
    assert results["config"]["dataset"] == "mmfi"
    assert results["config"]["mmfi-root"] == str(root)
    assert "[round 2/2]" in log
