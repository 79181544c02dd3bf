"""Local training: single-stream views, the round learning rate, and that a short fit learns."""

import math

import numpy as np
import pytest
import torch

from umeda_flwr import metrics
from umeda_flwr.config import WIFI_LOCATOR_LR_SCALE, ConfigError, ModelConfig, UmedaConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.data.partition import PROFILES
from umeda_flwr.data.synthetic import simulate
from umeda_flwr.data.types import SensingData
from umeda_flwr.evaluation import Labels, mean_pose_prediction, scene_mean_prediction
from umeda_flwr.nn.model import ModelOutput, SensorBatch, build_model
from umeda_flwr.training import (
    label_log_prior,
    make_optimizer,
    predict,
    sample_losses,
    single_stream_view,
    task_loss,
    task_metrics,
    to_tensors,
    train_local,
)


def _presence_batch(rows):
    names = ("lidar", "mmwave", "wifi-csi")
    present = {n: torch.tensor([r[i] for r in rows], dtype=torch.bool) for i, n in enumerate(names)}
    return SensorBatch(inputs={}, masks={}, present=present)


def test_single_stream_view_keeps_one_present_stream_of_multi_stream_samples():
    rows = [(1, 1, 1), (1, 0, 1), (0, 0, 1), (1, 0, 0)] * 50
    batch = _presence_batch(rows)
    out = single_stream_view(batch, 1.0, generator=torch.Generator().manual_seed(0))
    before = torch.stack([batch.present[n] for n in sorted(batch.present)], 1)
    after = torch.stack([out.present[n] for n in sorted(out.present)], 1)
    assert torch.equal(after.sum(1), torch.ones(len(rows), dtype=torch.long))
    assert not (after & ~before).any()  # only streams the sample had
    assert torch.equal(after[2::4], before[2::4]) and torch.equal(after[3::4], before[3::4])
    # Each of a three-stream sample's streams is kept about a third of the time.
    share = after[0::4].float().mean(0)
    assert torch.all((share > 0.2) & (share < 0.47))


def test_single_stream_view_probability():
    batch = _presence_batch([(1, 1, 1)] * 2000)
    out = single_stream_view(batch, 0.3, generator=torch.Generator().manual_seed(1))
    narrowed = torch.stack(list(out.present.values()), 1).sum(1) == 1
    assert abs(narrowed.float().mean().item() - 0.3) < 0.04
    assert single_stream_view(batch, 0.0, generator=torch.Generator()) is batch


@pytest.mark.parametrize(
    ("estimate", "rows"),
    [
        # The Wi-Fi locator where a cloud locates the sample.
        ("wifi_location", "wifi_rows"),
        # The absolute head where a cloud or Wi-Fi does (on detached features).
        ("absolute_location", "absolute_rows"),
    ],
)
def test_auxiliary_location_estimates_are_fitted_on_their_rows_only(estimate, rows):
    zeros = {"pose": torch.zeros(2, 17, 3), "location": torch.zeros(2, 2)}
    logits = torch.zeros(2, 4)
    plain = ModelOutput(**zeros, action_logits=logits)
    extra_output = ModelOutput(
        **zeros,
        action_logits=logits,
        **{estimate: torch.tensor([[1.0, 0.0], [3.0, 4.0]]), rows: torch.tensor([False, True])},
    )
    labels = (torch.zeros(2, 17, 3), torch.zeros(2, 2), torch.zeros(2, dtype=torch.long))
    # Row 1's estimate misses by 5 m: 25 m^2, averaged over the batch of 2; row 0 is ignored.
    extra = task_loss(extra_output, *labels) - task_loss(plain, *labels)
    assert math.isclose(float(extra), 12.5, rel_tol=1e-6)
    per_row = sample_losses(extra_output, *labels) - sample_losses(plain, *labels)
    assert torch.allclose(per_row, torch.tensor([0.0, 25.0]))


def test_the_optimizer_covers_every_parameter_once_and_speeds_up_the_wifi_locator():
    model = build_model(ModelConfig(d_model=32, heads=2, layers=1, features=16), num_actions=4)
    optimizer = make_optimizer(model, lr=0.01, weight_decay=0.1)
    seen = [id(p) for group in optimizer.param_groups for p in group["params"]]
    assert sorted(seen) == sorted(id(p) for p in model.parameters())
    locator = {id(p) for p in model.wifi_locator.parameters()}
    for group in optimizer.param_groups:
        ids = {id(p) for p in group["params"]}
        expected = 0.01 * WIFI_LOCATOR_LR_SCALE if ids <= locator else 0.01
        assert group["lr"] == pytest.approx(expected) and group["weight_decay"] == 0.1
        assert ids <= locator or not ids & locator


def test_round_lr_is_cosine_from_lr_to_the_floor():
    cfg = UmedaConfig.from_run_config(
        {"lr": 0.002, "num-server-rounds": 5, "lr-schedule": "cosine"}
    )
    lrs = [cfg.round_lr(r) for r in range(1, 6)]
    assert lrs[0] == pytest.approx(0.002) and lrs[-1] == pytest.approx(0.0001)
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))
    assert lrs[2] == pytest.approx(0.002 * (0.05 + 0.95 * 0.5))
    flat = UmedaConfig.from_run_config({"lr-schedule": "constant", "num-server-rounds": 5})
    assert {flat.round_lr(r) for r in range(1, 6)} == {flat.lr}
    one = UmedaConfig.from_run_config({"num-server-rounds": 1, "lr-schedule": "cosine"})
    assert math.isclose(one.round_lr(1), one.lr)


def test_late_cosine_keeps_lr_then_decays_over_the_last_quarter():
    cfg = UmedaConfig.from_run_config(
        {"lr": 0.002, "num-server-rounds": 20, "lr-schedule": "late-cosine"}
    )
    lrs = [cfg.round_lr(r) for r in range(1, 21)]
    assert set(lrs[:15]) == {0.002}
    assert all(a > b for a, b in zip(lrs[14:], lrs[15:], strict=False))
    assert lrs[-1] == pytest.approx(0.0001)
    # Round 16 is 1/5 into the decay: the cosine's value there.
    assert lrs[15] == pytest.approx(0.002 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi / 5))))
    short = UmedaConfig.from_run_config({"num-server-rounds": 2, "lr-schedule": "late-cosine"})
    assert [short.round_lr(r) for r in (1, 2)] == [short.lr, pytest.approx(0.05 * short.lr)]


def test_by_default_the_locator_anneals_all_run_and_the_rest_only_at_the_end():
    cfg = UmedaConfig.from_run_config({"lr": 0.002, "num-server-rounds": 5})
    assert [cfg.round_lr(r) for r in range(1, 6)][:4] == [0.002] * 4
    assert cfg.round_lr(5) == pytest.approx(0.0001)
    locator = [cfg.locator_lr(r) for r in range(1, 6)]
    assert locator[0] == pytest.approx(WIFI_LOCATOR_LR_SCALE * 0.002)
    assert locator[-1] == pytest.approx(WIFI_LOCATOR_LR_SCALE * 0.002 * 0.05)
    flat = UmedaConfig.from_run_config({"locator-lr-schedule": "constant"})
    assert flat.locator_lr(7) == pytest.approx(WIFI_LOCATOR_LR_SCALE * flat.lr)


def test_the_default_locator_peaks_at_the_lr_it_was_measured_at():
    # Issue 37 raised lr to 1.5e-3 and kept the locator's peak at 3e-3 (docs/model.md).
    assert UmedaConfig().locator_lr(1) == pytest.approx(0.003)
    old = UmedaConfig.from_run_config({"lr": 0.001, "locator-lr-scale": 3.0})
    assert old.locator_lr(1) == pytest.approx(0.003)
    with pytest.raises(ConfigError, match="locator-lr-scale"):
        UmedaConfig.from_run_config({"locator-lr-scale": 0.0})


@pytest.mark.parametrize(
    ("key", "value"),
    [("lr-schedule", "step"), ("locator-lr-schedule", "step"), ("single-view", 1.5)],
)
def test_bad_schedule_keys_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        UmedaConfig.from_run_config({key: value})


def _profile_data(profile, n, seed, subjects):
    rng = np.random.default_rng(seed)
    parts = []
    for scene in ("E01", "E02"):
        parts.append(
            simulate(
                rng.integers(0, len(ACTIONS), n),
                rng.choice(subjects, n),
                scene=scene,
                sensors=PROFILES[profile],
                rng=rng,
            )
        )
    return SensingData.concat(parts)


@pytest.mark.parametrize("profile", ["A-lidar", "B"])
def test_a_short_centralized_fit_beats_the_per_scene_mean(profile):
    """Guards the model's sensing: if a change breaks it, this fit stops learning.

    200 steps on 2 x 96 samples of two scenes, scored on unseen subjects: the model must
    beat the per-scene mean predictor by far in MPJPE and localization, and on the dense
    LiDAR of profile B its body must beat the mean pose on the true root, root-relative and
    after Procrustes alignment (measured 0.92x and 0.98x here; 0.76x and 0.79x after 400
    steps; 64 LiDAR points need more than 200 steps for that).
    """
    torch.manual_seed(0)
    train = _profile_data(profile, 96, seed=1, subjects=np.arange(6))
    test = _profile_data(profile, 64, seed=2, subjects=np.arange(100, 104))
    cfg = ModelConfig(d_model=32, heads=2, layers=1, features=16)
    model = build_model(cfg, num_actions=len(ACTIONS), seed=0)
    train_local(
        model,
        to_tensors(train),
        steps=200,
        batch_size=32,
        lr=3e-3,
        generator=torch.Generator().manual_seed(0),
    )
    scores = task_metrics(predict(model, to_tensors(test)), to_tensors(test))
    pose, location = scene_mean_prediction(Labels.of(train), test.scene)
    assert scores["mpjpe_mm"] < 0.3 * metrics.mpjpe_mm(pose, test.pose)
    assert scores["loc_rmse_cm"] < 0.25 * metrics.loc_rmse_cm(location, test.location)
    if profile != "B":
        return
    # The mean pose on the true root: what a model that learned only where people are
    # would score (the runs' own reference, umeda_flwr/evaluation.py).
    placed = mean_pose_prediction(Labels.of(train), Labels.of(test))
    assert scores["rr_mpjpe_mm"] < 0.95 * metrics.root_relative_mpjpe_mm(placed, test.pose)
    assert scores["pa_mpjpe_mm"] < metrics.pa_mpjpe_mm(placed, test.pose)


def test_label_log_prior_is_the_add_one_smoothed_share_of_labelled_rows():
    prior = label_log_prior(torch.tensor([0, 0, 1, -1]), 3)
    # Counts 2, 1, 0 (the unlabelled row skipped), plus one each, over 3 + 3.
    assert torch.allclose(prior, torch.log(torch.tensor([3.0, 2.0, 1.0]) / 6.0))


@pytest.mark.parametrize("adjust", [False, True])
def test_logit_adjustment_fits_the_label_balanced_posterior(adjust):
    # Uninformative features: one free logit vector for every row; labels 3:1 skewed.
    action = torch.tensor([0, 0, 0, 1] * 8)
    log_prior = label_log_prior(action, 2) if adjust else None
    logits = torch.zeros(2, requires_grad=True)
    optimizer = torch.optim.Adam([logits], lr=0.05)
    zeros = {"pose": torch.zeros(32, 17, 3), "location": torch.zeros(32, 2)}
    for _ in range(400):
        out = ModelOutput(**zeros, action_logits=logits.expand(32, 2))
        loss = task_loss(out, zeros["pose"], zeros["location"], action, log_prior=log_prior)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    p = torch.softmax(logits.detach(), -1)
    if adjust:  # the prior is in the loss, so the logits carry none of it
        assert abs(float(p[0]) - 0.5) < 0.02
    else:  # the skew itself, pulled a little towards uniform by label smoothing
        assert 0.70 < float(p[0]) < 0.76
