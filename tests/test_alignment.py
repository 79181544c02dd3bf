"""Kernel MMD between clients' embeddings, and `umeda analyze alignment RUN_FOLDER`."""

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.test_checkpoint import run_config, run_server
from tests.test_cli_evaluate import _make_run
from tests.test_private_sum import task_identity  # noqa: F401 - autouse: a ServerApp process
from umeda_flwr.alignment import (
    ClientEmbeddings,
    alignment_report,
    embeddings,
    median_bandwidth,
    mmd2,
    pca_2d,
)
from umeda_flwr.checkpoint import snapshots
from umeda_flwr.cli import app
from umeda_flwr.data.federation import load_client
from umeda_flwr.training import to_tensors

runner = CliRunner()


def _gaussian(n, shift=0.0, seed=0, dim=4):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, dim, generator=g, dtype=torch.float64) + shift


def test_mmd_of_two_points_is_the_closed_form():
    # One point each: k(a,a) + k(b,b) - 2 k(a,b) = 2 - 2 exp(-|a-b|^2 / (2 h^2)).
    a, b = torch.tensor([[0.0, 0.0]]), torch.tensor([[3.0, 4.0]])
    assert mmd2(a, b, bandwidth=5.0) == pytest.approx(2 - 2 * math.exp(-25 / 50))
    # ...and by hand for sets: x = {0, 2}, y = {1} on a line, h = 1.
    x, y = torch.tensor([[0.0], [2.0]]), torch.tensor([[1.0]])
    kxx = (1 + 1 + 2 * math.exp(-2.0)) / 4
    kxy = math.exp(-0.5)
    assert mmd2(x, y, bandwidth=1.0) == pytest.approx(kxx + 1 - 2 * kxy)


def test_mmd_of_identical_sets_is_zero_and_grows_with_a_mean_shift():
    x = _gaussian(200)
    h = median_bandwidth([x])
    assert mmd2(x, x.clone(), bandwidth=h) == pytest.approx(0.0, abs=1e-12)
    # Two samples of one law are close; shifting one away makes them ever more different.
    same_law = mmd2(x, _gaussian(200, seed=1), bandwidth=h)
    shifted = [mmd2(x, _gaussian(200, shift=s, seed=1), bandwidth=h) for s in (0.5, 1.0, 2.0)]
    assert same_law < shifted[0] < shifted[1] < shifted[2] <= 2.0
    assert same_law < 0.05


def test_median_bandwidth_is_the_median_pairwise_distance():
    points = torch.tensor([[0.0], [1.0], [3.0]])  # distances 1, 3, 2
    assert median_bandwidth([points[:2], points[2:]]) == pytest.approx(2.0)
    assert median_bandwidth([torch.zeros(3, 2)]) == 1.0  # all coincide: a usable width
    with pytest.raises(ValueError, match="at least two"):
        median_bandwidth([torch.zeros(1, 2)])


def test_pca_keeps_the_direction_of_largest_spread():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 3, generator=g) * torch.tensor([10.0, 1.0, 0.1])
    p = pca_2d(x)
    assert p.shape == (300, 2)
    assert p[:, 0].var() > 50 * p[:, 1].var() / 1.5 and p[:, 1].var() > 10 * x[:, 2].var()


def test_report_separates_shifted_clients_from_alike_ones():
    alike = [ClientEmbeddings(i, "B", _gaussian(80, seed=i), np.zeros(80)) for i in range(2)]
    apart = ClientEmbeddings(2, "A-wifi", _gaussian(80, shift=3.0, seed=9), np.ones(80))
    report = alignment_report([*alike, apart])
    mmd = np.array(report["mmd"])
    assert np.allclose(mmd, mmd.T) and np.all(np.diag(mmd) == 0)
    assert mmd[0, 1] < mmd[0, 2] and mmd[0, 1] < mmd[1, 2]
    assert report["within_profile"] == pytest.approx(mmd[0, 1])
    assert report["across_profile"] == pytest.approx((mmd[0, 2] + mmd[1, 2]) / 2)
    assert report["mmd_to_pooled"][2] == max(report["mmd_to_pooled"])


def test_embeddings_are_the_features_the_heads_read(tmp_path):
    cfg, model = _make_run(tmp_path / "run")
    data = to_tensors(load_client(cfg, 0, 3).train)
    features = embeddings(model, data)
    assert features.shape == (len(data), 2 * cfg.model.d_model)
    # The pose head applied to them gives the model's relative pose.
    model.eval()
    with torch.no_grad():
        out = model(data.take(torch.arange(len(data)))[0])
        relative = model.pose_head(features).reshape(len(data), -1, 3)
    offset = torch.cat([out.location, torch.zeros_like(out.location[:, :1])], -1)
    torch.testing.assert_close(relative + offset[:, None], out.pose, atol=1e-5, rtol=1e-5)


def test_cli_analyzes_a_run_folders_final_model_and_says_so(tmp_path):
    folder = tmp_path / "run"
    _make_run(folder)
    result = runner.invoke(app, ["analyze", "alignment", str(folder), "--samples", "8"])
    assert result.exit_code == 0, result.output
    assert "analyzes the final model (round 2)" in result.output
    assert "MMD to pooled" in result.output
    report = json.loads((folder / "alignment.json").read_text())
    assert len(report["clients"]) == 3 and all(c["samples"] == 8 for c in report["clients"])
    assert np.array(report["mmd"]).shape == (3, 3)
    assert (folder / "alignment.png").stat().st_size > 0
    as_json = runner.invoke(app, ["analyze", "alignment", str(folder), "--json"])
    assert json.loads(as_json.stdout.splitlines()[-1])["round"] == 2
    missing = runner.invoke(
        app, ["analyze", "alignment", str(tmp_path / "nothing")], env={"COLUMNS": "1000"}
    )
    assert missing.exit_code != 0 and "is not a folder" in missing.output


def test_a_run_keeps_its_rounds_models_and_the_analysis_follows_them(tmp_path):
    folder = tmp_path / "kept"
    config = run_config(
        **{
            "num-server-rounds": 2,
            "output-dir": str(tmp_path),
            "run-name": "kept",
            "snapshot-every": 1,
        }
    )
    run_server(config, num_nodes=3)
    kept = snapshots(folder)
    assert sorted(kept) == [0, 1, 2]
    final = torch.load(folder / "model.pt", weights_only=True)
    last = torch.load(kept[2], weights_only=True)
    assert all(torch.equal(final[k], last[k]) for k in final)
    first = torch.load(kept[0], weights_only=True)
    assert any(not torch.equal(first[k], last[k]) for k in final)  # it trained in between

    result = runner.invoke(
        app,
        ["analyze", "alignment", str(folder), str(folder), "--samples", "6"]
        + ["--figure", str(tmp_path / "both.png")],
    )
    assert result.exit_code == 0, result.output
    report = json.loads((folder / "alignment.json").read_text())
    assert [r["round"] for r in report["rounds"]] == [0, 1, 2]
    assert report["rounds"][-1]["mean_pairwise"] == report["mean_pairwise"]
    assert report["rounds"][0]["mean_pairwise"] != report["mean_pairwise"]
    assert (folder / "alignment-rounds.png").stat().st_size > 0
    assert (tmp_path / "both.png").stat().st_size > 0
    assert "round | mean pairwise" in result.output
