"""`umeda evaluate RUN_FOLDER`: a run's model on new held-out data, per sensor profile."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.support import TINY_RUN
from umeda_flwr import metrics
from umeda_flwr.cli import app
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data import mmfi
from umeda_flwr.data.federation import load_client, load_global, num_actions
from umeda_flwr.data.sensors.scene import SCENE_NAMES, SCENES
from umeda_flwr.nn.model import build_model, feature_seed
from umeda_flwr.results import RunRecorder
from umeda_flwr.training import evaluate_groups, to_tensors

runner = CliRunner()
PARTITIONS = 3
TINY = {
    **TINY_RUN,
    # The evaluator must redraw the final round's FAVOR+ projection to match the server.
    "model.feature-redraw": "per-round",
    "num-server-rounds": 2,
}
SCORES = ("mpjpe_mm", "rr_mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm")
REFERENCES = (
    "mean_predictor_mpjpe_mm",
    "mean_predictor_loc_rmse_cm",
    "scene_mean_predictor_mpjpe_mm",
    "scene_mean_predictor_loc_rmse_cm",
    "mean_pose_rr_mpjpe_mm",
    "mean_pose_pa_mpjpe_mm",
    "majority_top1",
)


def _make_run(folder, config=TINY, *, model_config=None):
    """A finished run folder as the ServerApp leaves it, with a model that is not the init."""
    cfg = UmedaConfig.from_run_config(config)
    model_cfg = UmedaConfig.from_run_config(model_config or config)
    model = build_model(model_cfg.model, num_actions=num_actions(cfg), seed=7)
    folder.mkdir()
    recorder = RunRecorder(folder, cfg.to_run_config())
    recorder.add_round({"round": 2, "mpjpe_mm": 1000.0})
    recorder.finish({"rounds": 2, "num_partitions": PARTITIONS}, model.state_dict())
    return cfg, model


def _evaluate(folder, *args):
    # A wide terminal, so that typer's error box does not wrap the long paths.
    return runner.invoke(app, ["evaluate", str(folder), *args], env={"COLUMNS": "1000"})


def _majority_top1(actions, majority):
    labelled = actions[actions >= 0]
    return float((labelled == majority).mean() * 100) if len(labelled) else float("nan")


def _expected(cfg, model, **held_out):
    """The same numbers computed independently: predict + task_metrics, numpy references."""
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, 2))
    test_cfg = UmedaConfig.from_run_config({**cfg.to_run_config(), **held_out})
    groups = load_global(test_cfg)
    train = [load_client(cfg, pid, PARTITIONS).train for pid in range(PARTITIONS)]
    train_pose = np.concatenate([t.pose for t in train])
    train_location = np.concatenate([t.location for t in train])
    train_scene = np.concatenate([t.scene for t in train])
    rr_mean = (train_pose - train_pose[:, :1]).mean(0)
    majority = np.bincount(np.concatenate([t.action for t in train])).argmax()

    def scores(chosen):
        pose = np.concatenate([d.pose for d in chosen])
        location = np.concatenate([d.location for d in chosen])
        scene = np.concatenate([d.scene for d in chosen])
        out = evaluate_groups(model, [to_tensors(d) for d in chosen])
        scene_pose, scene_location = [], []
        for s in scene:
            seen = (train_scene == s).any()
            rows = train_scene == s if seen else slice(None)
            scene_pose.append(train_pose[rows].mean(0))
            # A room without training data: the centre of its walkable area (the simulator's
            # installation prior, which the Wi-Fi frame is given).
            room = SCENES[SCENE_NAMES[int(s)]]
            prior = 0.5 * (np.asarray(room.walk_min) + np.asarray(room.walk_max))
            scene_location.append(train_location[rows].mean(0) if seen else prior)
        mean_pose = np.broadcast_to(train_pose.mean(0), pose.shape)
        mean_location = np.broadcast_to(train_location.mean(0), location.shape)
        entry = {
            **out,
            "n": len(pose),
            "mean_predictor_mpjpe_mm": metrics.mpjpe_mm(mean_pose, pose),
            "mean_predictor_loc_rmse_cm": metrics.loc_rmse_cm(mean_location, location),
            "scene_mean_predictor_mpjpe_mm": metrics.mpjpe_mm(np.stack(scene_pose), pose),
            "scene_mean_predictor_loc_rmse_cm": metrics.loc_rmse_cm(
                np.stack(scene_location), location
            ),
            # The mean body: every training pose with its root moved to the origin, averaged,
            # then moved onto each test pose's root.
            "mean_pose_rr_mpjpe_mm": metrics.mpjpe_mm(rr_mean + pose[:, :1], pose),
            "mean_pose_pa_mpjpe_mm": metrics.pa_mpjpe_mm(
                np.broadcast_to(rr_mean, pose.shape).copy(), pose
            ),
            "majority_top1": _majority_top1(np.concatenate([d.action for d in chosen]), majority),
        }
        entry["rr_vs_mean_pose"] = entry["rr_mpjpe_mm"] / entry["mean_pose_rr_mpjpe_mm"]
        entry["pa_vs_mean_pose"] = entry["pa_mpjpe_mm"] / entry["mean_pose_pa_mpjpe_mm"]
        return entry

    profiles = {}
    for name, _ in groups:
        profile = name.split("/", 1)[1]
        profiles.setdefault(profile, [d for n, d in groups if n.split("/", 1)[1] == profile])
    return {
        "overall": scores([d for _, d in groups]),
        "profiles": {p: scores(chosen) for p, chosen in profiles.items()},
    }


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs") / "tiny"
    cfg, model = _make_run(folder)
    return folder, cfg, model


def test_json_holds_every_profile_and_both_references_as_computed_independently(run):
    # Prepare
    folder, cfg, model = run
    # Execute: a new seed, so people the run never saw.
    result = _evaluate(folder, "--seed", "5", "--json")
    # Assert
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)  # exactly one JSON object on stdout
    assert "regenerating the training labels of the run's 3 clients" in result.stderr
    assert {k: report[k] for k in ("dataset", "round", "seed", "run_seed", "samples")} == {
        "dataset": "synthetic",
        "round": 2,
        "seed": 5,
        "run_seed": 0,
        "samples": 16,
    }
    assert report["num_partitions"] == 3 and report["run"] == str(folder)
    assert list(report["profiles"]) == ["A-wifi", "A-lidar", "B", "C"]
    for entry in [report["overall"], *report["profiles"].values()]:
        assert set(entry) == {*SCORES, "n", *REFERENCES, "rr_vs_mean_pose", "pa_vs_mean_pose"}
    expected = _expected(cfg, model, seed=5)
    assert report["overall"] == pytest.approx(expected["overall"], rel=1e-5)
    for profile, entry in report["profiles"].items():
        assert entry == pytest.approx(expected["profiles"][profile], rel=1e-5)
    assert sum(p["n"] for p in report["profiles"].values()) == report["overall"]["n"] == 16
    # E01 and E02 have training data: there the per-scene mean is not the global one.
    overall = report["overall"]
    assert overall["scene_mean_predictor_mpjpe_mm"] != overall["mean_predictor_mpjpe_mm"]


def test_seed_and_samples_change_the_held_out_set(run):
    folder, cfg, model = run
    own = json.loads(_evaluate(folder, "--json").stdout)
    other = json.loads(_evaluate(folder, "--json", "--seed", "5").stdout)
    bigger = json.loads(_evaluate(folder, "--json", "--samples", "20").stdout)
    assert own["seed"] == 0 and own["overall"]["mpjpe_mm"] != other["overall"]["mpjpe_mm"]
    # The run's own seed regenerates the run's own global set.
    assert own["overall"] == pytest.approx(_expected(cfg, model)["overall"], rel=1e-5)
    assert bigger["samples"] == bigger["overall"]["n"] == 20
    assert sorted(p["n"] for p in bigger["profiles"].values()) == [5, 5, 5, 5]


def test_scenes_scores_the_model_in_rooms_it_never_trained_in(tmp_path):
    # Prepare: a run whose 3 clients sit in E01 and E02 only (data.scenes).
    config = {**TINY, "data.scenes": "E01,E02"}
    cfg, model = _make_run(tmp_path / "two-rooms", config)
    # Execute
    result = _evaluate(tmp_path / "two-rooms", "--scenes", "E04", "--json")
    text = _evaluate(tmp_path / "two-rooms", "--scenes", "E04")
    # Assert: E04's people, scored as computed independently, the run's own references.
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["scenes"] == ["E04"] and report["run_scenes"] == ["E01", "E02"]
    expected = _expected(cfg, model, **{"data.scenes": "E04"})
    assert report["overall"] == pytest.approx(expected["overall"], rel=1e-5)
    for profile, entry in report["profiles"].items():
        assert entry == pytest.approx(expected["profiles"][profile], rel=1e-5)
    # No client saw E04, so its per-scene mean is the global mean.
    overall = report["overall"]
    assert overall["scene_mean_predictor_mpjpe_mm"] == overall["mean_predictor_mpjpe_mm"]
    own = json.loads(_evaluate(tmp_path / "two-rooms", "--json").stdout)
    assert own["scenes"] == ["E01", "E02"]
    assert own["overall"]["mpjpe_mm"] != overall["mpjpe_mm"]
    assert "in E04 (unseen by the run: E04)" in text.stdout.splitlines()[0]


def test_scenes_that_name_no_room_are_refused(run):
    folder, _, _ = run
    for bad in ("E09", "E01,E01", ""):
        result = _evaluate(folder, "--scenes", bad)
        assert result.exit_code == 2, (bad, result.output)
        assert "'--scenes'" in result.output and "data.scenes" in result.output


def test_text_output_is_a_table_per_profile_and_overall(run):
    folder, _, _ = run
    result = _evaluate(folder, "--seed", "5")
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith(f"{folder}: model after round 2 on 16 newly generated")
    assert "seed 5; the run's seed was 0" in lines[0]
    header = next(i for i, line in enumerate(lines) if line.startswith("profile"))
    assert "mean predictor" in lines[header - 1] and "per-scene mean" in lines[header - 1]
    assert "MPJPE mm" in lines[header] and "loc RMSE cm" in lines[header]
    rows = [line.split("|")[0].strip() for line in lines[header + 1 :]]
    assert rows == ["A-wifi", "A-lidar", "B", "C", "overall"]
    report = json.loads(_evaluate(folder, "--seed", "5", "--json").stdout)
    overall = lines[-1].split("|")
    assert overall[1].split()[:2] == ["16", f"{report['overall']['mpjpe_mm']:.1f}"]
    assert overall[3].split() == [
        f"{report['overall']['scene_mean_predictor_mpjpe_mm']:.1f}",
        f"{report['overall']['scene_mean_predictor_loc_rmse_cm']:.1f}",
    ]
    assert overall[4].split() == [
        f"{report['overall']['mean_pose_rr_mpjpe_mm']:.1f}",
        f"{report['overall']['mean_pose_pa_mpjpe_mm']:.1f}",
    ]
    assert overall[5].split() == [f"{report['overall']['majority_top1']:.1f}"]


def test_bad_run_folders_are_refused_with_the_path(tmp_path, run):
    good, _, _ = run
    missing = _evaluate(tmp_path / "nope")
    assert missing.exit_code == 2 and "is not a folder" in missing.output
    assert "nope" in missing.output
    for name in ("config.toml", "results.json", "model.pt"):
        folder = tmp_path / f"no-{name}"
        _make_run(folder)
        (folder / name).unlink()
        result = _evaluate(folder)
        assert result.exit_code == 2, result.output
        assert f"has no {name}" in result.output and folder.name in result.output

    unfinished = tmp_path / "unfinished"
    _make_run(unfinished)
    record = json.loads((unfinished / "results.json").read_text())
    del record["final"]["num_partitions"]
    (unfinished / "results.json").write_text(json.dumps(record))
    result = _evaluate(unfinished)
    assert result.exit_code == 2 and "final.num_partitions" in result.output

    record["final"].update({"num_partitions": 3, "fed_global-mpjpe_mm": 900.0})
    (unfinished / "results.json").write_text(json.dumps(record))
    result = _evaluate(unfinished)
    assert result.exit_code == 2 and "local baseline" in result.output

    wider = tmp_path / "wider"
    _make_run(wider, model_config={**TINY, "model.d-model": 32})
    result = _evaluate(wider)
    assert result.exit_code == 2 and "does not fit the model" in result.output
    assert "shape mismatch" in result.output

    garbage = tmp_path / "garbage"
    _make_run(garbage)
    (garbage / "model.pt").write_bytes(b"not a torch file")
    result = _evaluate(garbage)
    assert result.exit_code == 2 and "is not a saved state dict" in result.output

    bad_config = tmp_path / "bad-config"
    _make_run(bad_config)
    (bad_config / "config.toml").write_text('seed = "zero"\n')
    result = _evaluate(bad_config)
    assert result.exit_code == 2 and "'seed': must be an integer" in result.output

    assert _evaluate(good, "--samples", "0").exit_code == 2


def test_mmfi_runs_score_their_validation_split(tmp_path):
    root = tmp_path / "mmfi"
    mmfi.export_simulation(
        root, scenes=2, subjects_per_scene=2, actions=3, frames=6, seed=0,
        modalities=("wifi-csi", "lidar", "mmwave"),
    )  # fmt: skip
    config = {
        **{k: v for k, v in TINY.items() if k != "data.client-types"},
        "dataset": "mmfi",
        "mmfi-root": str(root),
        "data.global-test-samples": 8,
    }
    folder = tmp_path / "mmfi-run"
    cfg, model = _make_run(folder, config)
    result = _evaluate(folder, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["dataset"] == "mmfi" and report["samples"] == 8
    assert list(report["profiles"]) == ["A-wifi", "A-lidar", "B", "C"]
    expected = _expected(cfg, model)
    assert report["overall"] == pytest.approx(expected["overall"], rel=1e-5)
    # With the random split the seed draws the subjects that train: another one is refused.
    refused = _evaluate(folder, "--seed", "1")
    assert refused.exit_code == 2 and "mmfi.split='random'" in refused.output
    # The simulator's rooms mean nothing to an MM-Fi run.
    rooms = _evaluate(folder, "--scenes", "E04")
    assert rooms.exit_code == 2 and "this run read 'mmfi' data" in rooms.output


def test_reli11d_scores_a_simulator_model_on_reli11d_test_files(tmp_path, run):
    from umeda_flwr.data import reli11d

    folder, cfg, model = run
    root = tmp_path / "reli11d"
    reli11d.export_simulation(root, train_subjects=1, test_subjects=1, clips=2, seed=0)
    result = _evaluate(folder, "--reli11d", str(root), "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["dataset"], report["run_dataset"]) == ("reli11d", "synthetic")
    assert report["samples"] == 16 and list(report["profiles"]) == [reli11d.PROFILE]
    # The RELI11D frames scored by the run's model, with the run's own references.
    expected = _expected(cfg, model, dataset="reli11d", **{"reli11d-root": str(root)})
    assert report["overall"].pop("top1") is None  # no action label: nan, null in JSON
    assert np.isnan(expected["overall"].pop("top1"))
    assert report["overall"].pop("majority_top1") is None
    assert np.isnan(expected["overall"].pop("majority_top1"))
    assert report["overall"] == pytest.approx(expected["overall"], rel=1e-5)
    text = _evaluate(folder, "--reli11d", str(root))
    assert "frames of RELI11D test files (the run trained on synthetic data)" in text.stdout
    refused = _evaluate(folder, "--reli11d", str(tmp_path / "nowhere"))
    assert refused.exit_code == 2 and "reli11d-root" in refused.output
    both = _evaluate(folder, "--reli11d", str(root), "--scenes", "E04")
    assert both.exit_code == 2 and "drop --scenes" in both.output
