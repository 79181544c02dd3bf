"""A real `flwr run` of the app on exported RELI11D pickles (marked e2e, about half a minute).

The simulator's people are written as RELI11D's pickles and the unchanged app trains on
them with ``dataset='reli11d'``: LiDAR-only clients holding consecutive clips, no action
label (top-1 is nan), the test files as the server's held-out set; `umeda evaluate`
scores the final model on them.
"""

import json
import math

import pytest
from typer.testing import CliRunner

from tests.support import SMALL_RUN, flwr_environment, flwr_run, stop_processes_mentioning
from umeda_flwr.cli import app
from umeda_flwr.data import reli11d

pytestmark = pytest.mark.e2e


@pytest.fixture
def flwr_env(tmp_path_factory):
    home = tmp_path_factory.mktemp("flwr-home-reli11d")
    yield flwr_environment(home)
    stop_processes_mentioning(str(home))


def test_flwr_run_trains_on_exported_reli11d_pickles(flwr_env, tmp_path):
    root = tmp_path / "reli11d"
    reli11d.export_simulation(root, train_subjects=2, test_subjects=1, clips=4, seed=1)
    flwr_run(
        flwr_env,
        f"{SMALL_RUN} dataset='reli11d' reli11d-root='{root}' reli11d.frame-stride=2 "
        f"output-dir='{tmp_path / 'out'}' run-name='reli11d'",
        supernodes=2,
    )
    run = tmp_path / "out" / "reli11d"
    results = json.loads((run / "results.json").read_text())
    assert [r["round"] for r in results["rounds"]] == [0, 1, 2]
    for entry in results["rounds"][1:]:
        assert entry["train_loss"] is not None and math.isfinite(entry["train_loss"])
        # No action label: top-1 is nan, kept as null in the JSON.
        assert entry["mpjpe_mm"] > 0 and entry["top1"] is None
        assert {c["partition-id"] for c in entry["clients"]} == {0, 1}
    assert list(results["final"]["profiles"]) == [reli11d.PROFILE]
    report = CliRunner().invoke(app, ["evaluate", str(run), "--json"])
    assert report.exit_code == 0, report.output
    scores = json.loads(report.stdout)
    assert scores["dataset"] == "reli11d" and scores["samples"] == 32
    assert scores["overall"]["top1"] is None
    assert scores["overall"]["mpjpe_mm"] == pytest.approx(results["final"]["mpjpe_mm"], rel=1e-5)
