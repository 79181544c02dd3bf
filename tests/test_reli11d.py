"""RELI11D reader, writer and federation, on small folders written by the exporter.

The format is the official code's (``yanmn/RELI11DandLIER``, ``dataset/reli.py``): one
pickle per split, a dict of arrays with one row per 16-frame clip. That code is not on the
package registry, so its conventions (keys, shapes, dtypes, file names) are tested here.
"""

import json
import os
import pickle

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from umeda_flwr import metrics
from umeda_flwr.cli import app
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.data import federation, reli11d
from umeda_flwr.data.mmfi import simulate_sequence
from umeda_flwr.data.motion import JOINT_NAMES
from umeda_flwr.data.synthetic import SensorSpec
from umeda_flwr.training import task_loss, to_tensors

runner = CliRunner()
LIDAR = SensorSpec(modalities=("lidar",), lidar_points=512)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """train.pkl with 3 people x 4 clips, test_s04.pkl and test_s05.pkl with 4 clips each."""
    root = tmp_path_factory.mktemp("reli11d")
    reli11d.export_simulation(root, train_subjects=3, test_subjects=2, clips=4, seed=0)
    return root


def _cfg(root, **extra):
    return UmedaConfig.from_run_config({"dataset": "reli11d", "reli11d-root": str(root), **extra})


def _person(subject=2, frames=32):
    rng = np.random.default_rng([0, subject])
    return simulate_sequence(
        subject, "A12", scene="E02", frames=frames, sensors=LIDAR, rng=rng, subject_seed=0
    )


# --------------------------------------------------------------------------- the joints


def test_smpl_to_h36m_takes_the_joints_of_the_same_name():
    # The expected map, from the joints' names (independent of the module's tables).
    same = {
        "Pelvis": "pelvis",
        "RHip": "right_hip",
        "RKnee": "right_knee",
        "RFoot": "right_ankle",
        "LHip": "left_hip",
        "LKnee": "left_knee",
        "LFoot": "left_ankle",
        "Spine": "spine2",
        "Thorax": "neck",
        "Neck/Nose": "head",
        "LShoulder": "left_shoulder",
        "LElbow": "left_elbow",
        "LWrist": "left_wrist",
        "RShoulder": "right_shoulder",
        "RElbow": "right_elbow",
        "RWrist": "right_wrist",
    }
    smpl = np.random.default_rng(0).normal(size=(5, 24, 3))
    h36m = np.einsum("hs,nsc->nhc", reli11d.SMPL_TO_H36M, smpl)
    for i, name in enumerate(JOINT_NAMES):
        if name == "Head":
            head, neck = reli11d.SMPL_NAMES.index("head"), reli11d.SMPL_NAMES.index("neck")
            np.testing.assert_allclose(h36m[:, i], 2 * smpl[:, head] - smpl[:, neck])
        else:
            np.testing.assert_allclose(h36m[:, i], smpl[:, reli11d.SMPL_NAMES.index(same[name])])
    # Every row is an affine combination: a translated body maps to the translated joints.
    np.testing.assert_allclose(reli11d.SMPL_TO_H36M.sum(1), 1.0)
    np.testing.assert_allclose(reli11d.H36M_TO_SMPL.sum(1), 1.0)


def test_writing_and_reading_back_the_joints_is_the_identity_but_for_the_head_top():
    round_trip = reli11d.SMPL_TO_H36M @ reli11d.H36M_TO_SMPL
    head, nose, thorax = (JOINT_NAMES.index(n) for n in ("Head", "Neck/Nose", "Thorax"))
    expected = np.eye(17)
    expected[head] = 0.0
    expected[head, nose], expected[head, thorax] = 2.0, -1.0
    np.testing.assert_allclose(round_trip, expected, atol=1e-12)


# --------------------------------------------------------------------------- the files


def test_export_writes_the_official_keys_shapes_and_names(folder):
    assert sorted(p.name for p in folder.iterdir()) == ["test_s04.pkl", "test_s05.pkl", "train.pkl"]
    with (folder / "train.pkl").open("rb") as f:
        data = pickle.load(f)  # the official code's plain pickle.load
    shapes = {k: v.shape for k, v in data.items()}
    assert shapes == {
        "point_clouds_2D": (12, 16, 512, 3),
        "joint3d_with_trans_2D": (12, 16, 24, 3),
        "joint3d_wo_trans_2D": (12, 16, 24, 3),
        "trans_2D": (12, 16, 3),
    }
    assert all(v.dtype == np.float32 for v in data.values())
    np.testing.assert_allclose(
        data["joint3d_wo_trans_2D"] + data["trans_2D"][:, :, None, :],
        data["joint3d_with_trans_2D"],
        atol=1e-6,
    )


def test_round_trip_simulator_export_reader(tmp_path):
    sim = _person(frames=32)
    reli11d.write_clips(tmp_path / "one.pkl", sim)
    clips = reli11d.read_clips(tmp_path / "one.pkl")
    assert (clips.num_clips, clips.frames_per_clip, clips.up) == (2, 16, "+z")
    got = reli11d.to_sensing(clips, subject=7)
    head, nose, thorax = (JOINT_NAMES.index(n) for n in ("Head", "Neck/Nose", "Thorax"))
    others = [j for j in range(17) if j != head]
    np.testing.assert_allclose(got.pose[:, others], sim.pose[:, others], atol=1e-6)
    np.testing.assert_allclose(
        got.pose[:, head], 2 * sim.pose[:, nose] - sim.pose[:, thorax], atol=1e-6
    )
    np.testing.assert_array_equal(got.location, got.pose[:, 0, :2])
    np.testing.assert_allclose(got.location, sim.location, atol=1e-6)
    np.testing.assert_array_equal(got.masks["lidar"], sim.masks["lidar"])
    real = sim.masks["lidar"]
    np.testing.assert_array_equal(got.inputs["lidar"][real], sim.inputs["lidar"][real])
    assert not got.inputs["lidar"][~real].any()
    assert set(got.action) == {reli11d.UNLABELLED} and set(got.subject) == {7}
    assert set(got.scene) == {0}
    # Frame i of the flat order is frame i % 16 of clip i // 16.
    some = reli11d.to_sensing(clips, np.array([17, 3]))
    np.testing.assert_array_equal(some.pose, got.pose[[17, 3]])


def test_export_is_a_pure_function_of_its_arguments(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    reli11d.export_simulation(a, train_subjects=1, test_subjects=1, clips=2, seed=3)
    reli11d.export_simulation(b, train_subjects=1, test_subjects=1, clips=2, seed=3)
    for name in ("train.pkl", "test_s02.pkl"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (a / "train.pkl").read_bytes() != (a / "test_s02.pkl").read_bytes()


@pytest.mark.parametrize("up", ["+y", "-y", "-z", "+x"])
def test_clips_with_another_up_axis_are_turned_z_up(tmp_path, up):
    sim = _person(frames=16)
    path = reli11d.write_clips(tmp_path / "z.pkl", sim)
    with path.open("rb") as f:
        data = pickle.load(f)
    # A proper rotation that takes +z to the axis `up`.
    turn = {
        "+y": [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
        "-y": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
        "-z": [[1, 0, 0], [0, -1, 0], [0, 0, -1]],
        "+x": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
    }[up]
    turn = np.asarray(turn, dtype=np.float32)
    axis = np.eye(3)["xyz".index(up[1])] * (1 if up[0] == "+" else -1)
    assert np.isclose(np.linalg.det(turn), 1.0) and np.allclose(turn @ [0, 0, 1], axis)
    for key in ("point_clouds_2D", "joint3d_with_trans_2D"):
        data[key] = data[key] @ turn.T
    with (tmp_path / "turned.pkl").open("wb") as f:
        pickle.dump(data, f)
    turned = reli11d.read_clips(tmp_path / "turned.pkl")
    assert turned.up == up
    z = reli11d.to_sensing(reli11d.read_clips(path))
    back = reli11d.to_sensing(turned)
    # Up is +z again; the ground plane may be turned about it, distances stay.
    np.testing.assert_allclose(back.pose[..., 2], z.pose[..., 2], atol=1e-5)
    np.testing.assert_allclose(
        np.linalg.norm(back.pose - back.pose[:, :1], axis=-1),
        np.linalg.norm(z.pose - z.pose[:, :1], axis=-1),
        atol=1e-5,
    )
    np.testing.assert_array_equal(back.masks["lidar"], z.masks["lidar"])


class _Payload:
    def __reduce__(self):
        return (os.getcwd, ())


def test_a_pickle_with_anything_but_arrays_is_refused_not_run(tmp_path):
    path = tmp_path / "train.pkl"
    path.write_bytes(pickle.dumps({"point_clouds_2D": _Payload()}))
    with pytest.raises(reli11d.NotReli11dError, match=r"holds a (posix|nt)\.getcwd"):
        reli11d.read_clips(path)


def test_bad_files_are_refused_with_the_path_and_the_reason(tmp_path):
    def write(name, data):
        (tmp_path / name).write_bytes(pickle.dumps(data))
        return tmp_path / name

    points = np.zeros((2, 16, 8, 3), np.float32)
    joints = np.zeros((2, 16, 24, 3), np.float32)
    cases = [
        (write("a.pkl", [1, 2]), "holds a list, not a dict"),
        (write("b.pkl", {"point_clouds_2D": points}), "has no joint3d_with_trans_2D"),
        (write("c.pkl", {"point_clouds_2D": points, "joint3d_with_trans_2D": joints[:1]}), "not"),
        (write("d.pkl", {"point_clouds_2D": points[..., :2],
                         "joint3d_with_trans_2D": joints}), "P, 3"),
        (
            write("e.pkl", {"point_clouds_2D": points, "joint3d_with_trans_2D": joints,
                            "trans_2D": np.zeros((3, 16, 3))}),
            "trans_2D has (3, 16) clips x frames",
        ),
    ]  # fmt: skip
    for path, message in cases:
        with pytest.raises(reli11d.NotReli11dError) as err:
            reli11d.read_clips(path)
        assert str(path) in str(err.value) and message in str(err.value), err.value
    (tmp_path / "f.pkl").write_bytes(b"not a pickle")
    with pytest.raises(reli11d.NotReli11dError, match="is not a RELI11D pickle"):
        reli11d.read_clips(tmp_path / "f.pkl")
    (tmp_path / "empty").mkdir()
    with pytest.raises(reli11d.NotReli11dError, match="holds no"):
        reli11d.split_files(tmp_path / "empty")
    with pytest.raises(reli11d.NotReli11dError, match="is not a folder"):
        reli11d.split_files(tmp_path / "nowhere")


# --------------------------------------------------------------------------- federation


def test_clients_hold_consecutive_blocks_of_every_training_clip_once(folder):
    blocks = [reli11d.client_clips(p, 4, str(folder)) for p in range(4)]
    flat = [c for b in blocks for c in b]
    assert flat == [(0, c) for c in range(12)] and [len(b) for b in blocks] == [3, 3, 3, 3]
    with pytest.raises(reli11d.NotReli11dError, match="13 clients"):
        reli11d.client_clips(0, 13, str(folder))


def test_client_data_holds_its_clips_the_later_ones_held_out(folder):
    cfg = _cfg(folder, **{"data.test-fraction": 0.34})
    local = federation.load_client(cfg, 1, 3)  # clips 4..7 of train.pkl
    assert local.profile.profile == reli11d.PROFILE
    assert local.profile.sensors.modalities == ("lidar",)
    assert (len(local.train), len(local.test)) == (3 * 16, 16)
    clips = reli11d.read_clips(folder / "train.pkl")
    whole = reli11d.to_sensing(clips)
    np.testing.assert_array_equal(local.train.pose, whole.pose[64:112])
    np.testing.assert_array_equal(local.test.pose, whole.pose[112:128])
    strided = federation.load_client(_cfg(folder, **{"reli11d.frame-stride": 4}), 1, 3)
    assert len(strided.train) + len(strided.test) == 4 * 4
    np.testing.assert_array_equal(strided.train.pose[:4], whole.pose[64:80:4])


def test_the_global_set_is_drawn_from_the_test_files_only(folder):
    cfg = _cfg(folder, **{"data.global-test-samples": 20})
    [(name, data)] = federation.load_global(cfg)
    assert name == f"reli11d/{reli11d.PROFILE}" and len(data) == 20
    tests = [
        reli11d.to_sensing(reli11d.read_clips(folder / f)) for f in ("test_s04.pkl", "test_s05.pkl")
    ]
    pool = np.concatenate([t.pose for t in tests])
    assert all((np.abs(pool - p).sum((1, 2)) == 0).any() for p in data.pose)
    assert set(data.subject) <= {1, 2}
    # Capped at what there is; another seed, other frames.
    assert (
        len(federation.load_global(_cfg(folder, **{"data.global-test-samples": 999}))[0][1]) == 128
    )
    other = federation.load_global(_cfg(folder, seed=1, **{"data.global-test-samples": 20}))
    assert not np.array_equal(other[0][1].pose, data.pose)
    assert federation.num_actions(cfg) == 2


def test_config_needs_an_existing_root_and_the_splits_need_files(tmp_path, folder):
    with pytest.raises(ConfigError, match="reli11d-root"):
        _cfg(tmp_path / "missing")
    with pytest.raises(ConfigError, match="reli11d.frame-stride"):
        _cfg(folder, **{"reli11d.frame-stride": 0})
    only_train = tmp_path / "only-train"
    only_train.mkdir()
    (only_train / "train.pkl").write_bytes((folder / "train.pkl").read_bytes())
    with pytest.raises(reli11d.NotReli11dError, match="no test file"):
        federation.load_global(_cfg(only_train))
    only_test = tmp_path / "only-test"
    only_test.mkdir()
    (only_test / "test_a.pkl").write_bytes((folder / "test_s04.pkl").read_bytes())
    with pytest.raises(reli11d.NotReli11dError, match="nothing to train on"):
        federation.load_client(_cfg(only_test), 0, 1)


# --------------------------------------------------------------------------- no action label


def test_unlabelled_frames_teach_the_action_head_nothing_and_top1_is_nan(folder):
    from umeda_flwr.nn.model import build_model

    cfg = _cfg(folder, **{"model.d-model": 16, "model.heads": 2, "model.layers": 1})
    model = build_model(cfg.model, num_actions=federation.num_actions(cfg), seed=0)
    data = to_tensors(federation.load_client(cfg, 0, 3).train)
    out = model(data.batch)
    loss = task_loss(out, data.pose, data.location, data.action)
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is None or not p.grad.any() for p in model.action_head.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.pose_head.parameters())
    logits = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    assert np.isnan(metrics.top1_percent(logits, np.array([-1, -1, -1])))
    # Mixed: only the labelled rows count (row 0 right, row 2 wrong).
    assert metrics.top1_percent(logits, np.array([1, -1, 0])) == 50.0


# --------------------------------------------------------------------------- commands


def test_inspect_recognises_a_folder_of_pickles(folder):
    result = runner.invoke(app, ["data", "inspect", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["format"] == "reli11d" and summary["clips"] == 20
    assert (summary["train_frames"], summary["test_frames"]) == (192, 128)
    files = {f["file"]: f for f in summary["files"]}
    assert files["train.pkl"]["split"] == "train" and files["test_s04.pkl"]["split"] == "test"
    assert files["train.pkl"]["points_per_frame"] == 512 and files["train.pkl"]["up_axis"] == "+z"
    assert summary["problems"] == []
    text = runner.invoke(app, ["data", "inspect", str(folder)])
    assert text.exit_code == 0 and "train.pkl  train: 12 clips x 16 frames" in text.stdout


def test_inspect_lists_a_broken_file_and_export_refuses_a_full_folder(tmp_path, folder):
    for name in ("train.pkl", "test_s04.pkl"):
        (tmp_path / name).write_bytes((folder / name).read_bytes())
    (tmp_path / "test_broken.pkl").write_bytes(b"\x80\x04junk")
    summary = json.loads(runner.invoke(app, ["data", "inspect", str(tmp_path), "--json"]).stdout)
    assert len(summary["files"]) == 2 and len(summary["problems"]) == 1
    assert "test_broken.pkl" in summary["problems"][0]
    refused = runner.invoke(app, ["data", "export-reli11d", str(tmp_path)])
    assert refused.exit_code == 1 and "is not empty" in refused.output
    out = tmp_path / "new"
    made = runner.invoke(app, ["data", "export-reli11d", str(out), "--clips", "2",
                               "--train-subjects", "1", "--test-subjects", "1"])  # fmt: skip
    assert made.exit_code == 0, made.output
    assert sorted(p.name for p in out.iterdir()) == ["test_s02.pkl", "train.pkl"]
    assert reli11d.read_clips(out / "train.pkl").num_clips == 2
