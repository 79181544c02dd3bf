"""Per-profile scores and the trivial references (umeda_flwr/evaluation.py), and their
place in the server's GlobalEvaluator."""

import csv
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord

from tests.support import TINY_RUN
from umeda_flwr import metrics
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, load_global, num_actions, scene_priors
from umeda_flwr.evaluation import (
    Estimates,
    HeldOut,
    Labels,
    majority_class,
    merge,
    profile_of,
    reference_scores,
    scene_mean_prediction,
    score,
)
from umeda_flwr.metering import RoundLog
from umeda_flwr.nn.model import ModelOutput, SensorBatch, build_model
from umeda_flwr.results import RunRecorder
from umeda_flwr.server_app import GlobalEvaluator, format_profiles, format_round
from umeda_flwr.training import TensorData, evaluate_groups, task_metrics, to_tensors


def _group(pose, location, action, scene):
    n = len(action)
    return SimpleNamespace(
        pose=np.asarray(pose, np.float32).reshape(n, 17, 3),
        location=np.asarray(location, np.float32),
        action=np.asarray(action, np.int64),
        scene=np.full(n, scene, np.int64),
    )


def _constant_poses(values):
    return np.repeat(np.asarray(values, np.float32)[:, None, None], 17 * 3, axis=1)


# --------------------------------------------------------------------------- the model's scores


@pytest.fixture
def two_profiles():
    """Profile P in two scenes (samples 0, 1 and 3 of the joined set), Q in one (sample 2)."""
    rng = np.random.default_rng(0)
    true_pose = rng.normal(size=(4, 17, 3)).astype(np.float32)
    true_location = rng.normal(size=(4, 2)).astype(np.float32)
    action = np.array([0, 1, 2, 0])
    groups = [
        ("E01/P", _group(true_pose[:2], true_location[:2], action[:2], 0)),
        ("E02/Q", _group(true_pose[2:3], true_location[2:3], action[2:3], 1)),
        ("E02/P", _group(true_pose[3:], true_location[3:], action[3:], 1)),
    ]
    # Each pose shifted as a whole by 0.1, 0.3, 0.2, 0.5 m along x: MPJPE 100, 300, 200,
    # 500 mm, PA-MPJPE 0 (a translation). Locations off by 0.3, 0.4, 1.2, 0 m along y.
    shift = np.array([0.1, 0.3, 0.2, 0.5], np.float32)
    pose = true_pose + shift[:, None, None] * np.array([1, 0, 0], np.float32)
    location = true_location + np.array([0.3, 0.4, 1.2, 0.0], np.float32)[:, None] * [0, 1]
    # Predicted actions 0, 0, 2, 0: right, wrong, right, right.
    logits = np.eye(3, dtype=np.float32)[[0, 0, 2, 0]]
    estimates = Estimates(pose, location.astype(np.float32), logits)
    return groups, estimates


def test_scores_per_profile_join_the_scenes_of_a_profile(two_profiles):
    groups, estimates = two_profiles
    held = HeldOut.from_groups(groups)
    report = score(held, estimates)
    assert list(report["profiles"]) == ["P", "Q"]
    p, q, overall = report["profiles"]["P"], report["profiles"]["Q"], report["overall"]
    assert p["n"] == 3 and q["n"] == 1 and overall["n"] == 4
    assert p["mpjpe_mm"] == pytest.approx((100 + 300 + 500) / 3, rel=1e-5)
    assert q["mpjpe_mm"] == pytest.approx(200, rel=1e-5)
    assert overall["mpjpe_mm"] == pytest.approx(275, rel=1e-5)
    for entry in (p, q, overall):
        assert entry["pa_mpjpe_mm"] == pytest.approx(0, abs=1e-3)
    assert p["loc_rmse_cm"] == pytest.approx(math.sqrt((0.09 + 0.16 + 0) / 3) * 100, rel=1e-5)
    assert q["loc_rmse_cm"] == pytest.approx(120, rel=1e-5)
    assert overall["loc_rmse_cm"] == pytest.approx(65, rel=1e-5)
    assert p["top1"] == pytest.approx(200 / 3) and q["top1"] == 100 and overall["top1"] == 75


def test_overall_is_exactly_the_aggregate_the_server_always_reported(two_profiles):
    groups, estimates = two_profiles
    held = HeldOut.from_groups(groups)
    out = ModelOutput(
        pose=torch.from_numpy(estimates.pose),
        location=torch.from_numpy(estimates.location),
        action_logits=torch.from_numpy(estimates.action_logits),
    )
    labels = TensorData(
        SensorBatch({}, {}, {}),
        torch.from_numpy(held.labels.pose),
        torch.from_numpy(held.labels.location),
        torch.from_numpy(held.labels.action),
    )
    overall = score(held, estimates)["overall"]
    assert {k: overall[k] for k in task_metrics(out, labels)} == task_metrics(out, labels)
    # Torch outputs are taken as they are.
    assert np.array_equal(Estimates.join([out]).pose, estimates.pose)


def test_profile_names_and_a_size_mismatch():
    assert profile_of("E03/A-lidar") == "A-lidar"
    assert profile_of("mmfi/B:lidar+mmwave") == "B:lidar+mmwave"
    assert profile_of("B") == "B"
    held = HeldOut.from_groups(
        [("E01/B", _group(np.zeros((2, 17, 3)), np.zeros((2, 2)), [0, 1], 0))]
    )
    with pytest.raises(ValueError, match="1 predictions for a held-out set of 2"):
        score(held, Estimates(np.zeros((1, 17, 3)), np.zeros((1, 2)), np.zeros((1, 3))))


# --------------------------------------------------------------------------- the references


def test_scene_mean_predictor_uses_the_sample_scene_or_the_global_mean():
    # Train: scene 0 at (0, 0) and (2, 0) with poses 0 and 2; scene 1 at (5, 5) with pose 5.
    train = Labels.of(_group(_constant_poses([0, 2, 5]), [[0, 0], [2, 0], [5, 5]], [0, 0, 0], 0))
    train = Labels(train.pose, train.location, train.action, np.array([0, 0, 1]))
    pose, location = scene_mean_prediction(train, np.array([1, 0, 3, 1]))
    np.testing.assert_allclose(location, [[5, 5], [1, 0], [7 / 3, 5 / 3], [5, 5]], rtol=1e-6)
    np.testing.assert_allclose(pose[:, :, 0].mean(1), [5, 1, 7 / 3, 5], rtol=1e-6)

    # Test: P = a scene-0 sample at (1, 0) with pose 1 and a scene-1 sample at (5, 5) with
    # pose 5 (each exactly its scene's mean); Q = a scene-2 sample at (0, 0), pose 0 (no
    # training data in scene 2: the per-scene mean falls back to the global one).
    held = HeldOut.from_groups(
        [
            ("E01/P", _group(_constant_poses([1]), [[1, 0]], [0], 0)),
            ("E02/P", _group(_constant_poses([5]), [[5, 5]], [0], 1)),
            ("E03/Q", _group(_constant_poses([0]), [[0, 0]], [0], 2)),
        ]
    )
    report = reference_scores(train, held)
    p, q, overall = report["profiles"]["P"], report["profiles"]["Q"], report["overall"]
    root3 = math.sqrt(3)  # a pose off by c in every coordinate: c * sqrt(3) per joint
    assert p["scene_mean_predictor_mpjpe_mm"] == pytest.approx(0, abs=1e-3)
    assert p["scene_mean_predictor_loc_rmse_cm"] == pytest.approx(0, abs=1e-4)
    assert p["mean_predictor_mpjpe_mm"] == pytest.approx((4 / 3 + 8 / 3) / 2 * root3 * 1000)
    assert p["mean_predictor_loc_rmse_cm"] == pytest.approx(math.sqrt((41 / 9 + 164 / 9) / 2) * 100)
    assert q["mean_predictor_mpjpe_mm"] == pytest.approx(7 / 3 * root3 * 1000)
    assert q["scene_mean_predictor_mpjpe_mm"] == q["mean_predictor_mpjpe_mm"]
    assert q["mean_predictor_loc_rmse_cm"] == pytest.approx(math.sqrt(74) / 3 * 100)
    assert q["scene_mean_predictor_loc_rmse_cm"] == q["mean_predictor_loc_rmse_cm"]
    assert overall["scene_mean_predictor_mpjpe_mm"] == pytest.approx(7 / 3 * root3 * 1000 / 3)
    assert overall["mean_predictor_loc_rmse_cm"] == pytest.approx(
        math.sqrt((41 + 164 + 74) / 9 / 3) * 100
    )


def test_an_unseen_scene_gets_its_installation_prior_for_the_location():
    train = Labels.of(_group(_constant_poses([0, 2]), [[0, 0], [2, 0]], [0, 0], 0))
    pose, location = scene_mean_prediction(train, np.array([0, 3]), priors={3: (7.0, 1.5)})
    np.testing.assert_allclose(location, [[1, 0], [7, 1.5]])
    np.testing.assert_allclose(pose[1, :, 0], 1.0)  # the pose has no prior: the global mean
    config = UmedaConfig.from_run_config({})
    priors = scene_priors(config)
    assert priors[0] == pytest.approx((3.0, 2.5))  # E01's walkable area (1.8-4.2, 1.7-3.3)


def test_the_mean_pose_and_majority_references_by_hand():
    # Two training poses, each a root at its place plus a body: joint 1 sits 1 m (pose a) or
    # 3 m (pose b) above the root, every other joint on it. The mean root-relative body has
    # joint 1 at 2 m: placed on each test sample's true root it is off only at joint 1.
    def posed(root, height):
        pose = np.zeros((17, 3), np.float32)
        pose[:] = root
        pose[1, 2] = root[2] + height
        return pose

    train = _group([posed([5, 0, 0], 1.0), posed([0, 5, 0], 3.0)], [[5, 0], [0, 5]], [2, 2], 0)
    train = Labels.of(train)
    test = _group([posed([1, 1, 0], 2.0), posed([9, 9, 0], 2.5)], [[1, 1], [9, 9]], [2, 0], 0)
    report = reference_scores(train, HeldOut.from_groups([("E01/P", test)]))
    overall = report["overall"]
    # Joint 1 is off by 0 and 0.5 m; 17 joints, 2 samples: 0.5 / 34 m.
    assert overall["mean_pose_rr_mpjpe_mm"] == pytest.approx(500 / 34, rel=1e-5)
    assert overall["mean_pose_pa_mpjpe_mm"] <= overall["mean_pose_rr_mpjpe_mm"] + 1e-6
    assert overall["majority_top1"] == pytest.approx(50.0)  # class 2: right once of twice
    assert majority_class(train) == 2


def test_root_relative_mpjpe_ignores_where_the_person_stands():
    rng = np.random.default_rng(3)
    true = rng.normal(size=(5, 17, 3))
    moved = true + rng.normal(size=(5, 1, 3)) * 10
    assert metrics.root_relative_mpjpe_mm(moved, true) == pytest.approx(0.0, abs=1e-9)
    bent = moved.copy()
    bent[:, 4] += [0.0, 0.0, 0.17]  # one joint 17 cm off: 10 mm per joint on average
    assert metrics.root_relative_mpjpe_mm(bent, true) == pytest.approx(10.0)


def test_merge_joins_reports_entry_by_entry():
    a = {"overall": {"x": 1}, "profiles": {"P": {"x": 1}}}
    b = {"overall": {"y": 2}, "profiles": {"P": {"y": 2}, "Q": {"y": 3}}}
    assert merge(a, b) == {
        "overall": {"x": 1, "y": 2},
        "profiles": {"P": {"x": 1, "y": 2}, "Q": {"y": 3}},
    }
    assert merge({"profiles": {}}, {}) == {"overall": {}, "profiles": {}}


# --------------------------------------------------------------------------- the server


def test_global_evaluator_records_every_profile_and_both_references(tmp_path):
    # Prepare
    cfg = UmedaConfig.from_run_config(TINY_RUN)
    recorder = RunRecorder(tmp_path, cfg.to_run_config())
    evaluator = GlobalEvaluator(cfg, recorder, RoundLog())
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=1)
    # Execute
    evaluator(1, ArrayRecord(model.state_dict()))
    references = evaluator.references(3)
    # Assert: the aggregate is what it always was, each profile what its groups give.
    entry = recorder.rounds[0]
    groups = load_global(cfg)
    model.redraw_features(cfg.seed)
    assert {
        k: entry[k] for k in ("mpjpe_mm", "rr_mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm")
    } == (pytest.approx(evaluate_groups(model, [to_tensors(d) for _, d in groups])))
    assert list(entry["profiles"]) == ["A-wifi", "A-lidar", "B", "C"]
    for profile, scores in entry["profiles"].items():
        mine = [to_tensors(d) for name, d in groups if name.endswith("/" + profile)]
        assert scores["n"] == 4
        assert {k: v for k, v in scores.items() if k != "n"} == pytest.approx(
            evaluate_groups(model, mine)
        )
    line = format_profiles(entry, 2)
    assert line.startswith("[round 1/2] per profile") and "\n" not in line
    assert all(f"{p} " in line for p in entry["profiles"])
    assert "\n" not in format_round(entry, 2)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert float(rows[0]["B.mpjpe_mm"]) == pytest.approx(entry["profiles"]["B"]["mpjpe_mm"])
    # References: the old global-mean formula, and scene means from the clients' scenes.
    train = [load_client(cfg, pid, 3).train for pid in range(3)]
    pose = np.concatenate([t.pose for t in train]).mean(0)
    test = np.concatenate([d.pose for _, d in groups])
    expected = np.linalg.norm(test - pose, axis=-1).mean() * 1000
    assert references["overall"]["mean_predictor_mpjpe_mm"] == pytest.approx(expected, rel=1e-5)
    assert set(references["profiles"]) == set(entry["profiles"])
    # Clients 0, 1 sit in E01 and client 2 in E02: there the per-scene mean differs.
    assert sorted({int(s) for t in train for s in t.scene}) == [0, 1]
    assert (
        references["overall"]["scene_mean_predictor_mpjpe_mm"]
        != references["overall"]["mean_predictor_mpjpe_mm"]
    )
