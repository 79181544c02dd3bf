"""The simulated federation: who each client is, what it senses, which data it holds.

Heterogeneity follows the paper's setup (Sec. Experimental Setup):

- client types cycle over partition ids: **A** coarse/sparse (Wi-Fi CSI only, or a
  64-point LiDAR, alternating), **B** dense (512-point LiDAR + mmWave), **C** mixed
  (Wi-Fi + 256-point LiDAR + mmWave, each stream missing on 30 % of the samples);
- domain shift: consecutive groups of clients sit in different scenes, cycling over
  ``data.scenes`` (all four rooms E01..E04 by default);
- label skew: actions are split over clients by a Dirichlet(alpha) partition
  (the split of ``flwr_datasets``' :class:`DirichletPartitioner`) of a shared label pool.

A client's data is a pure function of ``(seed, partition_id, num_partitions, config)``.
The global held-out set (server-side evaluation) has subjects no client has, every
scene of ``data.scenes``, every sensor profile and uniformly drawn actions; a run trained
on some rooms is scored on an unseen one by ``umeda evaluate --scenes``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from umeda_flwr.config import DataConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.data.synthetic import SensorSpec, simulate
from umeda_flwr.data.types import SensingData

# Sensor profiles of the three client types; type A alternates between its two.
PROFILES: dict[str, SensorSpec] = {
    "A-wifi": SensorSpec(modalities=("wifi-csi",)),
    "A-lidar": SensorSpec(modalities=("lidar",), lidar_points=64),
    "B": SensorSpec(modalities=("lidar", "mmwave"), lidar_points=512, mmwave_points=64),
    "C": SensorSpec(
        modalities=("wifi-csi", "lidar", "mmwave"),
        lidar_points=256,
        mmwave_points=64,
        missing_prob=0.3,
    ),
}
SUBJECTS_PER_CLIENT = 2
# Subject ids at and above this one never appear on a client.
GLOBAL_TEST_SUBJECT_BASE = 100_000
# Independent random streams derived from the run seed.
_POOL_STREAM, _CLIENT_STREAM, _GLOBAL_STREAM = 11, 23, 37
# Draws a Dirichlet split repeats after the first, as flwr_datasets' partitioner does.
_DIRICHLET_TRIES = 10


@dataclass(frozen=True)
class ClientProfile:
    """What one simulated client is: its type, sensor profile, scene and subjects."""

    partition_id: int
    client_type: str
    profile: str
    scene: str
    subjects: tuple[int, ...]

    @property
    def sensors(self) -> SensorSpec:
        """The client's sensor specification."""
        return PROFILES[self.profile]


@dataclass
class ClientData:
    """A client's local train split and held-out split."""

    profile: ClientProfile
    train: SensingData
    test: SensingData


def client_profile(partition_id: int, num_partitions: int, cfg: DataConfig) -> ClientProfile:
    """The identity of partition ``partition_id`` of ``num_partitions``."""
    _check_partition(partition_id, num_partitions)
    types = cfg.types
    client_type = types[partition_id % len(types)]
    group = partition_id // len(types)
    profile = client_type if client_type != "A" else ("A-wifi", "A-lidar")[group % 2]
    return ClientProfile(
        partition_id=partition_id,
        client_type=client_type,
        profile=profile,
        scene=cfg.scene_list[group % len(cfg.scene_list)],
        subjects=tuple(SUBJECTS_PER_CLIENT * partition_id + i for i in range(SUBJECTS_PER_CLIENT)),
    )


def action_partition(num_partitions: int, cfg: DataConfig, seed: int) -> list[np.ndarray]:
    """Action labels of every client: a Dirichlet(alpha) split of a shared label pool."""
    return list(_action_partition(num_partitions, cfg, seed))


@lru_cache(maxsize=8)
def _action_partition(num_partitions: int, cfg: DataConfig, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng([seed, _POOL_STREAM])
    pool = rng.integers(0, len(ACTIONS), size=num_partitions * cfg.samples_per_client)
    rows = dirichlet_rows(
        pool,
        num_partitions,
        alpha=cfg.dirichlet_alpha,
        min_size=max(2, cfg.samples_per_client // 4),
        seed=seed,
    )
    return tuple(pool[r].astype(np.int64) for r in rows)


def dirichlet_rows(
    labels: np.ndarray, parts: int, *, alpha: float, min_size: int, seed: int
) -> list[np.ndarray]:
    """Rows of ``labels`` in each of ``parts`` partitions, a Dirichlet(``alpha``) label skew.

    The split of flwr_datasets' ``DirichletPartitioner`` (self-balancing, shuffled, at least
    ``min_size`` rows each, its seed), row for row and in its order: each class's rows are
    cut by proportions drawn from Dirichlet(``alpha``), a partition already above the mean
    size getting none of a class, and the draw is repeated (up to 10 times) while some
    partition is below ``min_size``. Computed here on the labels alone, because importing
    ``flwr_datasets`` and ``datasets`` and building a ``Dataset`` cost every process about
    5 s (docs/architecture.md); ``tests/test_partition.py`` checks the two agree.
    The simulator and MM-Fi both use it.
    """
    labels = np.asarray(labels)
    if not 0 < parts <= len(labels):
        raise ValueError(f"cannot split {len(labels)} rows into {parts} partitions")
    if not alpha > 0:
        raise ValueError(f"the Dirichlet alpha must be > 0, got {alpha}")
    rng = np.random.default_rng(seed)
    concentration = np.full(parts, float(alpha))
    mean_size = len(labels) / parts
    classes = [np.flatnonzero(labels == k) for k in np.unique(labels)]
    for attempt in range(_DIRICHLET_TRIES + 1):
        rows: list[list[int]] = [[] for _ in range(parts)]
        for members in classes:
            share = rng.dirichlet(concentration)
            share[[len(r) > mean_size for r in rows]] = 0.0
            # Python's sum and a division per entry, as the partitioner normalizes.
            total = sum(share.tolist())
            cuts = (np.cumsum([p / total for p in share.tolist()]) * len(members)).astype(int)
            for r, piece in zip(rows, np.split(members, cuts[:-1]), strict=True):
                r.extend(piece.tolist())
        if min(len(r) for r in rows) >= min_size:
            break
        if attempt == _DIRICHLET_TRIES:
            raise ValueError(
                f"no Dirichlet({alpha}) split of {len(labels)} rows gives each of {parts} "
                f"partitions at least {min_size} rows after {_DIRICHLET_TRIES + 1} draws; "
                "raise the alpha or lower the minimum size"
            )
        warnings.warn(
            f"a Dirichlet({alpha}) split left a partition below {min_size} rows "
            f"(draw {attempt + 1}); drawing again",
            stacklevel=2,
        )
    for r in rows:
        rng.shuffle(r)
    return [np.asarray(r, dtype=np.int64) for r in rows]


def load_client_data(
    partition_id: int, num_partitions: int, cfg: DataConfig, *, seed: int, render: bool = True
) -> ClientData:
    """Simulate client ``partition_id``'s samples and split off its held-out part.

    ``render=False`` gives the same labels and split without the sensor inputs.
    """
    profile = client_profile(partition_id, num_partitions, cfg)
    actions = action_partition(num_partitions, cfg, seed)[partition_id]
    rng = np.random.default_rng([seed, _CLIENT_STREAM, partition_id])
    subjects = rng.choice(np.asarray(profile.subjects), size=len(actions))
    data = simulate(
        actions,
        subjects,
        scene=profile.scene,
        sensors=profile.sensors,
        rng=rng,
        subject_seed=seed,
        render=render,
    )
    order = rng.permutation(len(data))
    n_test = max(1, int(round(cfg.test_fraction * len(data))))
    return ClientData(
        profile=profile, train=data.subset(order[n_test:]), test=data.subset(order[:n_test])
    )


def load_global_test(cfg: DataConfig, *, seed: int) -> list[tuple[str, SensingData]]:
    """The server's held-out set: one group per (scene, sensor profile), unseen subjects."""
    rng = np.random.default_rng([seed, _GLOBAL_STREAM])
    groups = [(scene, name) for scene in cfg.scene_list for name in PROFILES]
    sizes = np.full(len(groups), cfg.global_test_samples // len(groups))
    sizes[: cfg.global_test_samples % len(groups)] += 1
    out = []
    for g, ((scene, name), size) in enumerate(zip(groups, sizes, strict=True)):
        if size == 0:
            continue
        actions = rng.integers(0, len(ACTIONS), size=size)
        subjects = (
            GLOBAL_TEST_SUBJECT_BASE
            + g * SUBJECTS_PER_CLIENT
            + rng.integers(0, SUBJECTS_PER_CLIENT, size=size)
        )
        data = simulate(
            actions, subjects, scene=scene, sensors=PROFILES[name], rng=rng, subject_seed=seed
        )
        out.append((f"{scene}/{name}", data))
    return out


def _check_partition(partition_id: int, num_partitions: int) -> None:
    if num_partitions < 1:
        raise ValueError(f"num-partitions must be >= 1, got {num_partitions}")
    if not 0 <= partition_id < num_partitions:
        raise ValueError(f"partition-id must be in [0, {num_partitions}), got {partition_id}")
