"""The simulated federation: client identities, Dirichlet skew, purity, the global set."""

import warnings

import numpy as np
import pytest

from umeda_flwr import config
from umeda_flwr.config import DataConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.data.partition import (
    GLOBAL_TEST_SUBJECT_BASE,
    PROFILES,
    action_partition,
    client_profile,
    dirichlet_rows,
    load_client_data,
    load_global_test,
)
from umeda_flwr.data.sensors import SCENE_NAMES

CFG = DataConfig(samples_per_client=40, global_test_samples=32)


def test_types_cycle_and_clients_spread_over_scenes():
    profiles = [client_profile(i, 12, CFG) for i in range(12)]
    assert [p.client_type for p in profiles[:6]] == ["A", "B", "C", "A", "B", "C"]
    assert {p.scene for p in profiles} == set(SCENE_NAMES)
    assert {p.profile for p in profiles if p.client_type == "A"} == {"A-wifi", "A-lidar"}
    subjects = [s for p in profiles for s in p.subjects]
    assert len(subjects) == len(set(subjects))


def test_bad_partition_ids_fail():
    with pytest.raises(ValueError, match="partition-id"):
        client_profile(5, 5, CFG)
    with pytest.raises(ValueError, match="num-partitions"):
        client_profile(0, 0, CFG)


def test_dirichlet_alpha_controls_label_skew():
    def skew(alpha):
        cfg = DataConfig(samples_per_client=200, dirichlet_alpha=alpha)
        parts = action_partition(8, cfg, seed=0)
        hist = np.stack([np.bincount(p, minlength=len(ACTIONS)) / len(p) for p in parts])
        return np.abs(hist - 1.0 / len(ACTIONS)).sum(axis=1).mean()

    assert skew(0.1) > 2 * skew(100.0)


def _flwr_dirichlet_rows(labels, parts, *, alpha, min_size, seed):
    """The reference: flwr_datasets' own DirichletPartitioner on a Dataset of the labels."""
    from datasets import Dataset
    from flwr_datasets.partitioner import DirichletPartitioner

    partitioner = DirichletPartitioner(
        num_partitions=parts,
        partition_by="action",
        alpha=alpha,
        min_partition_size=min_size,
        self_balancing=True,
        seed=seed,
    )
    partitioner.dataset = Dataset.from_dict({"action": labels, "row": np.arange(len(labels))})
    return [np.asarray(partitioner.load_partition(k)["row"]) for k in range(parts)]


@pytest.mark.parametrize(
    ("rows", "parts", "alpha", "min_size", "seed", "classes"),
    [
        (7680, 12, 1.0, 160, 0, 27),  # the default federation's pool
        (1200, 8, 0.1, 2, 5, 27),  # strong skew
        (600, 6, 100.0, 25, 3, 5),
        (300, 4, 0.5, 50, 1, 3),  # a minimum that takes three draws
        (600, 6, 1.0, 80, 3, 6),  # three draws too
        (97, 5, 2.0, 1, 11, 10),
    ],
)
def test_dirichlet_rows_is_the_flwr_datasets_split(rows, parts, alpha, min_size, seed, classes):
    labels = np.random.default_rng(seed).integers(0, classes, size=rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # both warn on a repeated draw, in their own words
        ours = dirichlet_rows(labels, parts, alpha=alpha, min_size=min_size, seed=seed)
        reference = _flwr_dirichlet_rows(labels, parts, alpha=alpha, min_size=min_size, seed=seed)
    assert len(ours) == parts
    for mine, theirs in zip(ours, reference, strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_dirichlet_rows_says_when_no_split_meets_the_minimum():
    labels = np.zeros(40, dtype=np.int64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="at least 10 rows after 11 draws"):
            dirichlet_rows(labels, 4, alpha=0.01, min_size=10, seed=0)
    with pytest.raises(ValueError, match="into 41 partitions"):
        dirichlet_rows(labels, 41, alpha=1.0, min_size=1, seed=0)


def test_partitions_cover_the_pool_without_overlap():
    parts = action_partition(6, CFG, seed=1)
    assert sum(len(p) for p in parts) == 6 * CFG.samples_per_client
    assert all(len(p) >= 2 for p in parts)


def test_client_data_is_a_pure_function_of_its_inputs():
    a = load_client_data(4, 6, CFG, seed=3)
    b = load_client_data(4, 6, CFG, seed=3)
    c = load_client_data(4, 6, CFG, seed=4)
    for name in a.train.inputs:
        np.testing.assert_array_equal(a.train.inputs[name], b.train.inputs[name])
    np.testing.assert_array_equal(a.test.pose, b.test.pose)
    assert not np.array_equal(a.train.pose[:5], c.train.pose[:5])


def test_unrendered_client_data_has_the_same_labels_and_split():
    # Type C (pid 2): its presence draws come after the sensors, so a changed draw shows.
    for pid in (0, 2):
        full = load_client_data(pid, 6, CFG, seed=3)
        bare = load_client_data(pid, 6, CFG, seed=3, render=False)
        assert bare.train.inputs == {} and full.train.inputs
        for split in ("train", "test"):
            a, b = getattr(full, split), getattr(bare, split)
            for key in ("pose", "location", "action", "scene", "subject"):
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
            for name, flags in a.present.items():
                np.testing.assert_array_equal(flags, b.present[name])


def test_client_data_matches_its_profile():
    for pid in range(6):
        local = load_client_data(pid, 6, CFG, seed=0)
        spec = local.profile.sensors
        assert set(local.train.modalities) == set(spec.modalities)
        assert set(np.unique(local.train.subject)) <= set(local.profile.subjects)
        assert len(local.test) >= 1 and len(local.train) > len(local.test)
        if "lidar" in spec.modalities:
            assert local.train.inputs["lidar"].shape[1] == spec.lidar_points
        if spec.missing_prob > 0:
            present = np.stack([local.train.present[m] for m in spec.modalities])
            assert (~present).any() and present.any(axis=0).all()


def test_global_test_set_has_unseen_subjects_and_every_profile():
    groups = load_global_test(CFG, seed=0)
    names = [name for name, _ in groups]
    assert len(names) == len(set(names))
    assert sum(len(d) for _, d in groups) == CFG.global_test_samples
    assert all((d.subject >= GLOBAL_TEST_SUBJECT_BASE).all() for _, d in groups)
    assert {n.split("/")[1] for n in names} == set(PROFILES)


def test_sensing_data_rejects_inconsistent_masks():
    from umeda_flwr.data.types import SensingData

    n = 2
    labels = dict(
        pose=np.zeros((n, 17, 3), np.float32),
        action=np.zeros(n, np.int64),
        location=np.zeros((n, 2), np.float32),
        scene=np.zeros(n, np.int64),
        subject=np.zeros(n, np.int64),
    )
    points = np.zeros((n, 8, 3), np.float32)
    present = {"lidar": np.ones(n, bool)}
    with pytest.raises(ValueError, match="mask 'lidar'"):
        SensingData(
            inputs={"lidar": points},
            masks={"lidar": np.ones((n, 7), bool)},
            present=present,
            **labels,
        )
    with pytest.raises(ValueError, match="no point modality"):
        SensingData(
            inputs={"lidar": points},
            masks={"lidar": np.ones((n, 8), bool), "wifi-csi": np.ones((n, 8), bool)},
            present=present,
            **labels,
        )
    with pytest.raises(ValueError, match="has no mask"):
        SensingData(inputs={"lidar": points}, masks={}, present=present, **labels)


def test_data_scenes_places_the_clients_and_the_global_set_in_those_rooms_only():
    cfg = DataConfig(scenes="E02,E04", samples_per_client=16, global_test_samples=16)
    scenes = [client_profile(pid, 12, cfg).scene for pid in range(12)]
    assert scenes == ["E02"] * 3 + ["E04"] * 3 + ["E02"] * 3 + ["E04"] * 3
    groups = load_global_test(cfg, seed=0)
    assert [name for name, _ in groups] == [f"{s}/{p}" for s in ("E02", "E04") for p in PROFILES]
    assert {int(s) for _, d in groups for s in d.scene} == {1, 3}
    # The default is every room, in order, as before the key existed.
    assert DataConfig().scene_list == SCENE_NAMES == config.SIM_SCENES
