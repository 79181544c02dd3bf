"""MM-Fi reader, writer, splits and federation, on small trees written by the exporter.

Split memberships pinned here follow the official toolbox's rules (``mmfi_lib/mmfi.py``
``decode_config`` and ``config.yaml``): the toolbox itself is not on the package registry,
so its conventions (file names, dtypes, keys, shapes, split membership) are tested instead.
"""

import shutil

import numpy as np
import pytest
from PIL import Image
from scipy.io import loadmat, savemat

from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.data import federation, mmfi
from umeda_flwr.data.mmfi import federation as mmfi_federation
from umeda_flwr.data.synthetic import SensorSpec

# The toolbox's random split, seed 0: validation subjects of the first two permutations
# (numpy's legacy generator seeded 0 and 1, 8 of 40 subjects each).
VAL_SEED0 = {"S01", "S04", "S07", "S10", "S20", "S22", "S24", "S39"}
VAL_SEED1 = {"S01", "S06", "S09", "S10", "S12", "S13", "S16", "S38"}
ALL_SENSORS = SensorSpec(("wifi-csi", "lidar", "mmwave", "depth"), lidar_points=512)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """E01 and E02, two subjects each (S01, S02, S11, S12), A01..A03, 12 frames."""
    root = tmp_path_factory.mktemp("mmfi")
    mmfi.export_simulation(root, scenes=2, subjects_per_scene=2, actions=3, frames=12, seed=0)
    return root


def _cfg(root, **extra):
    return UmedaConfig.from_run_config({"dataset": "mmfi", "mmfi-root": str(root), **extra})


# --------------------------------------------------------------------------- conventions


def test_protocols_and_labels_follow_the_toolbox():
    assert len(mmfi.PROTOCOL_ACTIONS["protocol1"]) == 14
    assert len(mmfi.PROTOCOL_ACTIONS["protocol2"]) == 13
    assert mmfi.PROTOCOL_ACTIONS["protocol3"] == tuple(f"A{i:02d}" for i in range(1, 28))
    p1, p2 = set(mmfi.PROTOCOL_ACTIONS["protocol1"]), set(mmfi.PROTOCOL_ACTIONS["protocol2"])
    assert not p1 & p2 and p1 | p2 == set(mmfi.ALL_ACTIONS)
    assert {"A02", "A13", "A27"} <= p1 and {"A01", "A12", "A26"} <= p2
    assert mmfi.action_label("A02", "protocol1") == 0
    assert mmfi.action_label("A27", "protocol1") == 13
    assert mmfi.action_label("A26", "protocol2") == 12
    assert mmfi.action_label("A01", "protocol3") == 0
    for protocol, n in (("protocol1", 14), ("protocol2", 13), ("protocol3", 27)):
        assert federation.num_actions(_cfg(".", **{"mmfi.protocol": protocol})) == n


def test_subjects_belong_to_scenes_by_number():
    assert [mmfi.scene_of(s) for s in ("S01", "S10", "S11", "S20", "S21", "S31", "S40")] == [
        "E01", "E01", "E02", "E02", "E03", "E04", "E04",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="S41"):
        mmfi.scene_of("S41")


def test_random_split_reseeds_per_action_of_the_protocol():
    train, val = mmfi.split_forms("protocol1", "random", seed=0)
    val_of = {a: {s for s, acts in val.items() if a in acts} for a in ("A02", "A03")}
    # A02 is protocol1's first action (seed 0), A03 its second (seed 1).
    assert val_of["A02"] == VAL_SEED0
    assert val_of["A03"] == VAL_SEED1
    for action in mmfi.PROTOCOL_ACTIONS["protocol1"]:
        in_train = {s for s, acts in train.items() if action in acts}
        in_val = {s for s, acts in val.items() if action in acts}
        assert len(in_train) == 32 and len(in_val) == 8 and not in_train & in_val
        assert in_train | in_val == set(mmfi.ALL_SUBJECTS)
    # Under protocol3 the seeds follow protocol3's order: A01 gets seed 0, A02 seed 1.
    _, val3 = mmfi.split_forms("protocol3", "random", seed=0)
    assert {s for s, a in val3.items() if "A01" in a} == VAL_SEED0
    assert {s for s, a in val3.items() if "A02" in a} == VAL_SEED1
    # The run seed is the toolbox's random_seed: seed 1 starts at the second permutation.
    _, val_seed1 = mmfi.split_forms("protocol1", "random", seed=1)
    assert {s for s, a in val_seed1.items() if "A02" in a} == VAL_SEED1


def test_cross_subject_and_cross_scene_splits():
    train, val = mmfi.split_forms("protocol2", "cross-subject")
    assert sorted(val) == ["S05", "S10", "S15", "S20", "S25", "S30", "S35", "S40"]
    assert len(train) == 32 and "S01" in train and "S05" not in train
    assert train["S01"] == mmfi.PROTOCOL_ACTIONS["protocol2"]
    train, val = mmfi.split_forms("protocol3", "cross-scene")
    assert sorted(val) == [f"S{i}" for i in range(31, 41)]
    assert sorted(train) == [f"S{i:02d}" for i in range(1, 31)]


def test_manual_split_file(tmp_path):
    path = tmp_path / "split.toml"
    path.write_text(
        '[train_dataset]\nsubjects = ["S01", "S02"]\nactions = ["A02", "A03"]\n'
        '[val_dataset]\nsubjects = ["S03"]\nactions = ["A27"]\n'
    )
    train, val = mmfi.split_forms("protocol1", "manual", split_file=path)
    assert train == {"S01": ("A02", "A03"), "S02": ("A02", "A03")}
    assert val == {"S03": ("A27",)}
    with pytest.raises(ValueError, match="action 'A02' is not in protocol2"):
        mmfi.split_forms("protocol2", "manual", split_file=path)
    path.write_text('[train_dataset]\nsubjects = ["S01"]\n')
    with pytest.raises(ValueError, match=r"split.toml.*\[train_dataset\]"):
        mmfi.split_forms("protocol1", "manual", split_file=path)


def test_config_checks_the_mmfi_keys(tmp_path):
    with pytest.raises(ConfigError, match="mmfi-root"):
        UmedaConfig.from_run_config({"dataset": "mmfi", "mmfi-root": str(tmp_path / "nope")})
    with pytest.raises(ConfigError, match="mmfi-root"):
        UmedaConfig.from_run_config({"dataset": "mmfi"})
    with pytest.raises(ConfigError, match="mmfi.frame-stride"):
        _cfg(tmp_path, **{"mmfi.frame-stride": 0})
    with pytest.raises(ConfigError, match="mmfi.modalities"):
        _cfg(tmp_path, **{"mmfi.modalities": "wifi-csi,rgb"})
    assert _cfg(tmp_path).mmfi_root == str(tmp_path)


# --------------------------------------------------------------------------- writer


def test_export_writes_the_toolbox_layout(tmp_path):
    plan = mmfi.export_simulation(
        tmp_path, scenes=1, subjects_per_scene=1, actions=1, modalities=("mmwave",)
    )
    assert plan == [mmfi.SequenceKey("E01", "S01", "A01")]
    # The toolbox lists every root entry as a scene folder: nothing else may sit there.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["E01"]
    folder = tmp_path / "E01" / "S01" / "A01"
    names = sorted(p.name for p in (folder / "mmwave").iterdir())
    assert names == [f"frame{i:03d}.bin" for i in range(1, 298)]
    gt = np.load(folder / "ground_truth.npy")
    assert gt.shape == (297, 17, 3) and gt.dtype == np.float64
    # Subjects are numbered by scene, as in MM-Fi.
    keys = mmfi.export_plan(3, 2, 1)
    assert [(k.scene, k.subject) for k in keys] == [
        ("E01", "S01"), ("E01", "S02"), ("E02", "S11"), ("E02", "S12"),
        ("E03", "S21"), ("E03", "S22"),
    ]  # fmt: skip
    with pytest.raises(ValueError, match="subjects per scene"):
        mmfi.export_plan(1, 11, 1)


def test_files_decode_with_the_toolbox_conventions(tmp_path):
    spec = ALL_SENSORS
    seq = mmfi.SequenceKey("E02", "S11", "A13")
    data = mmfi.simulate_sequence(
        11, "A13", scene="E02", frames=4, sensors=spec, rng=np.random.default_rng(5)
    )
    mmfi.write_sequence(tmp_path, seq, data)
    folder = seq.path(tmp_path)
    lidar = np.frombuffer((folder / "lidar" / "frame002.bin").read_bytes(), np.float64)
    np.testing.assert_array_equal(
        lidar.reshape(-1, 3), data.inputs["lidar"][1][data.masks["lidar"][1]]
    )
    radar = np.frombuffer((folder / "mmwave" / "frame002.bin").read_bytes(), np.float64)
    assert radar.size == 5 * data.masks["mmwave"][1].sum()
    csi = loadmat(str(folder / "wifi-csi" / "frame004.mat"))["CSIamp"]
    assert csi.shape == (3, 114, 10) and csi.dtype == np.float64
    with Image.open(folder / "depth" / "frame001.png") as img:
        assert img.mode == "I;16"
        mm = np.asarray(img)
    np.testing.assert_allclose(mm * 0.001, data.inputs["depth"][0], atol=5e-4)


def test_round_trip_simulator_export_reader_gives_the_same_arrays(tmp_path):
    spec = ALL_SENSORS
    seq = mmfi.SequenceKey("E01", "S03", "A05")
    sim = mmfi.simulate_sequence(
        3, "A05", scene="E01", frames=10, sensors=spec, rng=np.random.default_rng(1)
    )
    mmfi.write_sequence(tmp_path, seq, sim)
    raw = mmfi.MMFiReader(tmp_path, normalize_csi=False)
    usable = raw.usable_frames(seq, spec.modalities)
    # Frames where the radar saw no point are zero-byte files, skipped as the toolbox does.
    empty = np.flatnonzero(sim.masks["mmwave"].sum(1) == 0)
    assert sorted(set(usable) | set(empty)) == list(range(10)) and not set(usable) & set(empty)
    expected = sim.subset(usable)
    got = raw.sequence(seq, spec, protocol="protocol3")
    for m in ("wifi-csi", "lidar", "mmwave"):
        np.testing.assert_array_equal(got.inputs[m], expected.inputs[m])
    for m in ("lidar", "mmwave"):
        np.testing.assert_array_equal(got.masks[m], expected.masks[m])
    np.testing.assert_allclose(got.inputs["depth"], expected.inputs["depth"], atol=5e-4)
    np.testing.assert_array_equal(got.pose, expected.pose)
    np.testing.assert_array_equal(got.location, expected.location)
    np.testing.assert_array_equal(got.action, expected.action)
    assert set(got.subject) == {3} and set(got.scene) == {0}
    # By default the reader min-max normalizes each CSI frame, as the toolbox does.
    norm = mmfi.MMFiReader(tmp_path).sequence(seq, spec)
    csi = expected.inputs["wifi-csi"].astype(np.float64)
    lo = csi.min(axis=(1, 2, 3), keepdims=True)
    hi = csi.max(axis=(1, 2, 3), keepdims=True)
    np.testing.assert_allclose(norm.inputs["wifi-csi"], (csi - lo) / (hi - lo), atol=1e-6)


def test_export_is_a_pure_function_of_its_arguments(tmp_path, monkeypatch):
    # scipy's .mat writer puts time.asctime() into the header: make every call differ, as
    # two exports a second apart do.
    calls = iter(range(10**6))
    monkeypatch.setattr("time.asctime", lambda *_: f"call {next(calls)}")
    a, b = tmp_path / "a", tmp_path / "b"
    mmfi.export_simulation(a, scenes=1, subjects_per_scene=1, actions=2, frames=3, seed=4)
    mmfi.export_simulation(b, scenes=1, subjects_per_scene=2, actions=2, frames=3, seed=4)
    for name in ("ground_truth.npy", "lidar/frame002.bin", "wifi-csi/frame003.mat"):
        one = (a / "E01/S01/A02" / name).read_bytes()
        assert one == (b / "E01/S01/A02" / name).read_bytes(), name
    assert (a / "E01/S01/A01/ground_truth.npy").read_bytes() != (
        a / "E01/S01/A02/ground_truth.npy"
    ).read_bytes()


def test_mirrored_actions_differ_from_their_left_variant():
    spec = SensorSpec(("lidar",))
    left, right = (
        mmfi.simulate_sequence(
            1, a, scene="E01", frames=3, sensors=spec, rng=np.random.default_rng(0)
        )
        for a in ("A13", "A14")
    )
    assert left.action[0] != right.action[0]
    assert np.abs(left.pose - right.pose).max() > 0.05


# --------------------------------------------------------------------------- flaws


@pytest.fixture
def flawed(tmp_path):
    """One subject, two actions, 6 frames of Wi-Fi and LiDAR (LiDAR frames never empty)."""
    mmfi.export_simulation(
        tmp_path,
        scenes=1,
        subjects_per_scene=1,
        actions=2,
        frames=6,
        modalities=("lidar", "wifi-csi"),
        seed=2,
    )
    return tmp_path


def test_zero_byte_frames_are_skipped_and_counted(flawed):
    seq = mmfi.SequenceKey("E01", "S01", "A01")
    (flawed / "E01/S01/A01/lidar/frame003.bin").write_bytes(b"")
    reader = mmfi.MMFiReader(flawed)
    assert list(reader.usable_frames(seq, ("lidar", "wifi-csi"))) == [0, 1, 3, 4, 5]
    assert list(reader.usable_frames(seq, ("wifi-csi",))) == list(range(6))
    assert reader.report.skipped_frames == 1
    data = reader.sequence(seq, SensorSpec(("wifi-csi", "lidar")))
    assert len(data) == 5
    zero = flawed / "E01/S01/A01/lidar/frame003.bin"
    assert reader.report.problems == [f"{zero}: zero-byte file, frame skipped"]


def test_csi_inf_and_nan_are_repaired_the_toolbox_way(flawed):
    path = flawed / "E01/S01/A02/wifi-csi/frame002.mat"
    amp = loadmat(str(path))["CSIamp"]
    amp[0, 5, 3] = np.inf
    amp[2, 100, 3] = np.nan
    amp[1, 7, 8] = -np.inf
    savemat(str(path), {"CSIamp": amp})
    seq = mmfi.SequenceKey("E01", "S01", "A02")
    raw = mmfi.MMFiReader(flawed, normalize_csi=False)
    got = raw.read_frame(seq, "wifi-csi", 1)
    assert raw.report.repaired_values == 3
    assert np.isfinite(got).all()
    finite3 = np.delete(amp[..., 3].reshape(-1), [5, 2 * 114 + 100])
    assert got[0, 5, 3] == pytest.approx(finite3.mean())
    assert got[2, 100, 3] == pytest.approx(finite3.mean())
    assert got[1, 7, 8] == pytest.approx(np.delete(amp[..., 8].reshape(-1), 114 + 7).mean())
    mask = np.isfinite(amp)
    np.testing.assert_array_equal(got[mask], amp[mask])
    normalized = mmfi.MMFiReader(flawed).read_frame(seq, "wifi-csi", 1)
    assert normalized.min() == 0.0 and normalized.max() == 1.0


def test_repair_csi_handles_a_dead_packet_and_a_dead_frame():
    amp = np.arange(3 * 114 * 10, dtype=np.float64).reshape(3, 114, 10)
    amp[..., 4] = np.nan
    fixed, count = mmfi.repair_csi(amp)
    assert count == 3 * 114 and np.isfinite(fixed).all()
    assert fixed[0, 0, 4] == pytest.approx(np.nanmean(amp))
    with pytest.raises(ValueError, match="no finite"):
        mmfi.repair_csi(np.full((3, 114, 10), np.inf))


def test_missing_folder_and_unreadable_files_are_reported_with_their_paths(flawed):
    shutil.rmtree(flawed / "E01/S01/A02/lidar")
    bad_mat = flawed / "E01/S01/A01/wifi-csi/frame004.mat"
    bad_mat.write_bytes(b"not a mat file at all")
    bad_bin = flawed / "E01/S01/A01/lidar/frame005.bin"
    bad_bin.write_bytes(b"1234567")
    reader = mmfi.MMFiReader(flawed)
    a1, a2 = mmfi.SequenceKey("E01", "S01", "A01"), mmfi.SequenceKey("E01", "S01", "A02")
    spec = SensorSpec(("wifi-csi", "lidar"))
    assert len(reader.sequence(a2, spec)) == 0
    assert len(reader.sequence(a1, spec)) == 4
    assert reader.report.unreadable_frames == 2
    problems = "\n".join(reader.report.problems)
    assert f"{flawed / 'E01/S01/A02/lidar'}: missing modality folder" in problems
    assert f"{bad_mat}: unreadable" in problems
    assert f"{bad_bin}: unreadable" in problems and "7 bytes" in problems
    # The Wi-Fi of A02 is still usable on its own.
    assert len(reader.sequence(a2, SensorSpec(("wifi-csi",)))) == 6


def test_inspect_counts_frames_repairs_and_problems(flawed):
    (flawed / "E01/S01/A01/lidar/frame001.bin").write_bytes(b"")
    (flawed / "E01/S01/A01/wifi-csi/frame001.mat").write_bytes(b"")
    path = flawed / "E01/S01/A01/wifi-csi/frame006.mat"
    amp = loadmat(str(path))["CSIamp"]
    amp[0, 0, :2] = np.nan
    savemat(str(path), {"CSIamp": amp})
    shutil.rmtree(flawed / "E01/S01/A02/wifi-csi")
    (flawed / "E01/S01/A02/ground_truth.npy").unlink()
    summary = mmfi.inspect_tree(flawed)
    assert summary["scenes"] == ["E01"] and summary["subjects"] == ["S01"]
    assert summary["actions"] == ["A01", "A02"]
    assert summary["modalities"] == ["lidar", "wifi-csi"]
    assert summary["sequences"] == 2
    assert summary["frames"] == 5  # A01 without its zero-byte frame; A02 has no ground truth
    assert summary["skipped_frames"] == 1
    assert summary["repaired_values"] == 2
    problems = "\n".join(summary["problems"])
    assert "E01/S01/A02/ground_truth.npy: missing ground truth" in problems
    for name in ("lidar/frame001.bin", "wifi-csi/frame001.mat"):  # both zero-byte files named
        assert f"{flawed / 'E01/S01/A01' / name}: zero-byte file, frame skipped" in problems
    with pytest.raises(mmfi.NotMMFiTreeError):
        mmfi.inspect_tree(flawed / "E01")


# --------------------------------------------------------------------------- federation


def test_subject_clients_follow_the_split_and_the_simulator_types(tree):
    cfg = _cfg(tree)
    # protocol1 on A01..A03 keeps A02, A03; seed 0 validates S01 on both, S12 on A03.
    clients = [federation.load_client(cfg, p, 3) for p in range(3)]
    assert [c.profile.subject_names for c in clients] == [("S02",), ("S11",), ("S12",)]
    assert [c.profile.client_type for c in clients] == ["A", "B", "C"]
    assert [c.profile.sensors.modalities for c in clients] == [
        ("wifi-csi",),
        ("lidar", "mmwave"),
        ("wifi-csi", "lidar", "mmwave"),
    ]
    for c in clients:
        assert set(c.train.modalities) == set(c.profile.sensors.modalities)
        assert len(c.train) > 0 and len(c.test) > 0
        assert set(np.unique(c.train.action)) <= {0, 1}  # A02, A03 under protocol1
    assert set(clients[2].train.action) == {0}  # S12 trains on A02 only
    # A type-C client misses streams on some frames, never all of them.
    present = np.stack(list(clients[2].train.present.values()))
    assert present.any(axis=0).all() and not present.all()
    with pytest.raises(ValueError, match="3 subjects.*num-partitions=4"):
        federation.load_client(cfg, 0, 4)
    two = [mmfi.client_items(p, 2, cfg)[0].subject_names for p in range(2)]
    assert two == [("S02", "S12"), ("S11",)]


def test_client_test_split_is_later_in_time(tree):
    cfg = _cfg(tree, **{"mmfi.modalities": "lidar"})
    profile, items = mmfi.client_items(0, 1, cfg)
    train, test = mmfi_federation._temporal_split(items, cfg.data.test_fraction)
    for seq in {s for s, _ in items}:
        last_train = max(i for s, i in train if s == seq)
        assert all(i > last_train for s, i in test if s == seq)
    assert len(test) == pytest.approx(0.25 * len(items), abs=len({s for s, _ in items}))


def test_frame_stride_subsamples_sequences(tree):
    full = mmfi.client_items(0, 1, _cfg(tree))[1]
    strided = mmfi.client_items(0, 1, _cfg(tree, **{"mmfi.frame-stride": 3}))[1]
    assert set(strided) < set(full) and len(strided) <= len(full) // 3 + 3


def test_global_test_holds_only_validation_frames(tree):
    cfg = _cfg(tree, **{"data.global-test-samples": 20})
    groups = federation.load_global(cfg)
    assert [name for name, _ in groups] == ["mmfi/A-wifi", "mmfi/A-lidar", "mmfi/B", "mmfi/C"]
    data = [d for _, d in groups]
    assert sum(len(d) for d in data) == 20
    # Asking for more than there is gives every validation frame: 3 sequences of 12.
    everything = federation.load_global(_cfg(tree, **{"data.global-test-samples": 500}))
    assert 30 < sum(len(d) for _, d in everything) <= 36
    subjects = np.concatenate([d.subject for d in data])
    actions = np.concatenate([d.action for d in data])
    assert set(subjects) <= {1, 12}
    # S12 validates on A03 only (label 1); S01 on A02 and A03.
    assert set(actions[subjects == 12]) <= {1}
    cfg = _cfg(tree, **{"mmfi.split": "cross-scene"})
    with pytest.raises(ValueError, match="no validation frames.*E04"):
        federation.load_global(cfg)


def test_scene_sensor_clients_share_a_scene_by_a_dirichlet_split(tree):
    cfg = _cfg(tree, **{"mmfi.clients": "scene-sensor", "mmfi.protocol": "protocol3"})
    clients = [mmfi.client_items(p, 6, cfg) for p in range(6)]
    scenes = [profile.scene for profile, _ in clients]
    assert scenes == ["E01", "E01", "E01", "E02", "E02", "E02"]
    for scene in ("E01", "E02"):
        shares = [set(items) for profile, items in clients if profile.scene == scene]
        assert all(shares) and not set.intersection(*shares)
        assert all(seq.scene == scene for share in shares for seq, _ in share)
    assert [p.profile for p, _ in clients] == ["A-wifi", "B", "C", "A-lidar", "B", "C"]


def test_profiles_keep_to_the_configured_modalities(tree):
    cfg = _cfg(tree, **{"mmfi.modalities": "wifi-csi"})
    names = [mmfi.client_items(p, 3, cfg)[0].profile for p in range(3)]
    assert names == ["A-wifi", "B:wifi-csi", "C:wifi-csi"]


def test_a_client_reads_only_its_own_frames(tree, monkeypatch):
    mmfi_federation._federation.cache_clear()
    seen = []
    decode = mmfi.MMFiReader._decode

    def spy(self, path, modality):
        seen.append(path)
        return decode(self, path, modality)

    monkeypatch.setattr(mmfi.MMFiReader, "_decode", spy)
    client = federation.load_client(_cfg(tree), 1, 3)
    assert client.profile.subject_names == ("S11",)
    assert seen and all("/S11/" in str(p) for p in seen)
    assert all(p.parent.name in ("lidar", "mmwave") for p in seen)
    reader = mmfi_federation._fed(_cfg(tree)).reader
    assert len(reader._gt_cache) <= reader._cache_size
