"""Loss-threshold membership inference, and `umeda attack membership RUN_FOLDER`."""

import itertools
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.test_cli_evaluate import TINY, _make_run
from umeda_flwr.cli import app
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, num_actions
from umeda_flwr.membership import (
    ClientFrames,
    advantage,
    auc,
    frame_losses,
    membership_report,
    roc_curve,
)
from umeda_flwr.nn.model import ModelOutput, build_model
from umeda_flwr.training import make_optimizer, sample_losses, task_loss, to_tensors, train_pooled

runner = CliRunner()


def test_auc_and_advantage_of_a_small_case_by_hand():
    members, others = np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0])
    # Pairs (member < other): 1<2, 1<4, 2<4, 3<4 and one tie (2, 2): (4 + 0.5) / 6.
    assert auc(members, others) == pytest.approx(4.5 / 6)
    # Threshold 3: every member, half of the others -> 1 - 0.5.
    assert advantage(members, others) == pytest.approx(0.5)
    # Identical sets: no information; disjoint sets: all of it.
    assert auc(others, others) == pytest.approx(0.5) and advantage(others, others) == 0.0
    assert auc(members, members + 10) == 1.0 and advantage(members, members + 10) == 1.0
    assert auc(members + 10, members) == 0.0
    with pytest.raises(ValueError, match="at least one"):
        auc(members, np.array([]))


def test_auc_is_the_pairwise_probability_and_the_roc_area():
    rng = np.random.default_rng(3)
    members = np.round(rng.normal(0.0, 1.0, 40), 1)  # rounded: ties happen
    others = np.round(rng.normal(0.7, 1.0, 30), 1)
    pairs = [
        1.0 if m < o else 0.5 if m == o else 0.0 for m, o in itertools.product(members, others)
    ]
    assert auc(members, others) == pytest.approx(np.mean(pairs))
    fpr, tpr = roc_curve(members, others)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.trapezoid(tpr, fpr) == pytest.approx(np.mean(pairs))
    assert advantage(members, others) == pytest.approx(np.max(tpr - fpr))


def test_frame_losses_average_to_the_training_loss():
    gen = torch.Generator().manual_seed(0)
    out = ModelOutput(
        pose=torch.randn(5, 17, 3, generator=gen),
        location=torch.randn(5, 2, generator=gen),
        action_logits=torch.randn(5, 6, generator=gen),
        wifi_location=torch.randn(5, 2, generator=gen),
        wifi_rows=torch.tensor([True, False, True, False, False]),
    )
    labels = (
        torch.randn(5, 17, 3, generator=gen),
        torch.randn(5, 2, generator=gen),
        torch.tensor([0, 3, 5, 1, 1]),
    )
    each = sample_losses(out, *labels)
    assert each.shape == (5,)
    torch.testing.assert_close(each.mean(), task_loss(out, *labels))
    # Row by row equals the batch of one.
    one = ModelOutput(
        out.pose[:1],
        out.location[:1],
        out.action_logits[:1],
        out.wifi_location[:1],
        out.wifi_rows[:1],
    )
    torch.testing.assert_close(each[0], task_loss(one, *(x[:1] for x in labels)))


def test_a_model_that_memorized_its_frames_is_caught_and_an_untrained_one_is_not():
    cfg = UmedaConfig.from_run_config({**TINY, "data.samples-per-client": 120})
    local = load_client(cfg, 0, 3)
    members = to_tensors(local.train.subset(np.arange(len(local.test))))
    others = to_tensors(local.test)
    assert len(others) >= 20
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=1)
    before = auc(frame_losses(model, members), frame_losses(model, others))
    train_pooled(
        model,
        [members],
        steps=400,
        batch_size=len(members),
        optimizer=make_optimizer(model, lr=1e-2, weight_decay=0.0),
        generator=torch.Generator().manual_seed(0),
    )
    after = auc(frame_losses(model, members), frame_losses(model, others))
    assert before < 0.75 and after > 0.9, (before, after)


def test_report_pools_clients_and_profiles():
    a = ClientFrames(0, "B", np.array([1.0, 2.0]), np.array([3.0, 4.0]))
    b = ClientFrames(1, "B", np.array([5.0]), np.array([5.0]))
    c = ClientFrames(2, "C", np.array([9.0]), np.array([1.0]))
    report = membership_report([a, b, c])
    assert [x["auc"] for x in report["clients"]] == [1.0, 0.5, 0.0]
    assert report["mean_client_auc"] == pytest.approx(0.5)
    assert report["profiles"]["B"]["auc"] == pytest.approx(auc([1, 2, 5], [3, 4, 5]))
    assert report["pooled"]["auc"] == pytest.approx(auc([1, 2, 5, 9], [3, 4, 5, 1]))
    assert report["max_client_advantage"] == 1.0


def test_cli_attacks_a_run_folder_and_writes_its_report(tmp_path):
    folder = tmp_path / "run"
    _make_run(folder)
    result = runner.invoke(app, ["attack", "membership", str(folder), "--samples", "4"])
    assert result.exit_code == 0, result.output
    assert "loss-threshold attack: pooled AUC" in result.output and "privacy none" in result.output
    report = json.loads((folder / "membership.json").read_text())
    assert [c["partition-id"] for c in report["clients"]] == [0, 1, 2]
    assert all(c["members"] == 4 and 1 <= c["nonmembers"] <= 4 for c in report["clients"])
    assert (folder / "membership.png").stat().st_size > 0
    again = runner.invoke(app, ["attack", "membership", str(folder), "--samples", "4", "--json"])
    assert json.loads(again.stdout.splitlines()[-1])["pooled"] == report["pooled"]
    two = runner.invoke(
        app, ["attack", "membership", str(folder), "--samples", "4", "--clients", "2"]
    )
    assert [
        c["partition-id"] for c in json.loads((folder / "membership.json").read_text())["clients"]
    ] == [0, 1]
    assert two.exit_code == 0
    missing = runner.invoke(
        app, ["attack", "membership", str(tmp_path / "nothing")], env={"COLUMNS": "1000"}
    )
    assert missing.exit_code != 0 and "is not a folder" in missing.output
