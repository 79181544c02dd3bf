"""MM-Fi as a federation: clients by subject or scene x sensors, their splits, the global set.

The partitions carry the simulator's client types (:mod:`umeda_flwr.data.partition`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.mmfi.layout import (
    CROSS_SUBJECT_VAL,
    PROTOCOL_ACTIONS,
    MMFiReader,
    SequenceKey,
    SplitForm,
    id_number,
    scene_of,
    split_forms,
)
from umeda_flwr.data.partition import (
    PROFILES,
    ClientData,
    ClientProfile,
    client_profile,
    dirichlet_rows,
)
from umeda_flwr.data.synthetic import SensorSpec
from umeda_flwr.data.types import MODALITIES, SensingData

# Independent random streams derived from the run seed (layout.py's is 43).
_PRESENCE_STREAM, _GLOBAL_STREAM = 41, 47


@dataclass(frozen=True)
class MMFiClientProfile(ClientProfile):
    """A client of an MM-Fi federation: the simulator's profile fields plus its sensors."""

    spec: SensorSpec = SensorSpec(modalities=("wifi-csi",))
    subject_names: tuple[str, ...] = ()

    @property
    def sensors(self) -> SensorSpec:
        """The sensors this client reads (its type's profile within ``mmfi.modalities``)."""
        return self.spec


@dataclass(frozen=True)
class _Federation:
    reader: MMFiReader
    train: tuple[SequenceKey, ...]
    val: tuple[SequenceKey, ...]


@lru_cache(maxsize=2)
def _federation(root: str, protocol: str, split: str, split_file: str, seed: int) -> _Federation:
    reader = MMFiReader(root)
    train_form, val_form = split_forms(protocol, split, seed=seed, split_file=split_file)
    allowed = set(PROTOCOL_ACTIONS[protocol])

    def member(seq: SequenceKey, form: SplitForm) -> bool:
        return seq.action in allowed and seq.action in form.get(seq.subject, ())

    seqs = reader.sequences()
    return _Federation(
        reader=reader,
        train=tuple(s for s in seqs if member(s, train_form)),
        val=tuple(s for s in seqs if member(s, val_form)),
    )


def _fed(cfg: UmedaConfig) -> _Federation:
    m = cfg.mmfi
    return _federation(
        str(Path(cfg.mmfi_root).resolve()), m.protocol, m.split, m.split_file, cfg.seed
    )


def client_spec(profile: str, modalities: Sequence[str]) -> tuple[str, SensorSpec]:
    """A client type's sensors within the configured modalities, and its profile name.

    The profile's streams that ``modalities`` lacks are dropped; a profile left with none
    reads all of ``modalities`` at its own resolutions (e.g. type B on a Wi-Fi-only run).
    """
    base = PROFILES[profile]
    mine = tuple(m for m in MODALITIES if m in base.modalities and m in modalities)
    if mine == base.modalities:
        return profile, base
    mine = mine or tuple(m for m in MODALITIES if m in modalities)
    return f"{profile}:{'+'.join(mine)}", replace(base, modalities=mine)


def client_items(
    partition_id: int, num_partitions: int, cfg: UmedaConfig
) -> tuple[MMFiClientProfile, list[tuple[SequenceKey, int]]]:
    """Who client ``partition_id`` is and which training frames it holds (no frame is read).

    ``mmfi.clients = "subject"``: the train split's subjects are dealt round-robin over the
    partitions (one subject each when there are as many partitions as subjects).
    ``"scene-sensor"``: partitions sit in scenes as the simulator's do (consecutive groups of
    ``data.client-types``); the clients of a scene share its frames by a Dirichlet
    (``data.dirichlet-alpha``) split over actions (flwr_datasets' DirichletPartitioner).
    The client type (sensor profile) follows the simulator: types cycle over partition ids.
    """
    base = client_profile(partition_id, num_partitions, cfg.data)
    fed = _fed(cfg)
    name, spec = client_spec(base.profile, cfg.mmfi.modality_list)
    if not fed.train:
        raise ValueError(
            f"mmfi-root {cfg.mmfi_root!r} has no training sequences for mmfi.protocol="
            f"{cfg.mmfi.protocol!r} and mmfi.split={cfg.mmfi.split!r}"
        )
    if cfg.mmfi.clients == "subject":
        subjects = sorted({s.subject for s in fed.train})
        if num_partitions > len(subjects):
            raise ValueError(
                f"mmfi.clients='subject': the train split of {cfg.mmfi_root!r} has "
                f"{len(subjects)} subjects ({', '.join(subjects)}), fewer than "
                f"num-partitions={num_partitions}"
            )
        mine = subjects[partition_id::num_partitions]
        seqs = [s for s in fed.train if s.subject in mine]
        items = fed.reader.items(seqs, spec.modalities, stride=cfg.mmfi.frame_stride)
        scene = scene_of(mine[0])
    else:
        scenes = sorted({s.scene for s in fed.train})
        width = len(cfg.data.types)

        def scene_for(pid: int) -> str:
            return scenes[(pid // width) % len(scenes)]

        scene = scene_for(partition_id)
        peers = [q for q in range(num_partitions) if scene_for(q) == scene]
        # Every client of the scene sees the same frame pool: those usable in all its streams.
        pool_mods = tuple(m for m in MODALITIES if m in cfg.mmfi.modality_list)
        pool = fed.reader.items(
            [s for s in fed.train if s.scene == scene], pool_mods, stride=cfg.mmfi.frame_stride
        )
        share = _dirichlet_share(pool, len(peers), cfg, scene)[peers.index(partition_id)]
        items = [pool[i] for i in share]
        mine = sorted({seq.subject for seq, _ in items})
    profile = MMFiClientProfile(
        partition_id=partition_id,
        client_type=base.client_type,
        profile=name,
        scene=scene,
        subjects=tuple(id_number(s, "S") for s in mine),
        spec=spec,
        subject_names=tuple(mine),
    )
    return profile, items


def _dirichlet_share(
    pool: list[tuple[SequenceKey, int]], parts: int, cfg: UmedaConfig, scene: str
) -> list[np.ndarray]:
    if parts == 1:
        return [np.arange(len(pool))]
    labels = np.array([id_number(seq.action, "A") for seq, _ in pool], dtype=np.int64)
    try:
        rows = dirichlet_rows(
            labels,
            parts,
            alpha=cfg.data.dirichlet_alpha,
            min_size=max(1, len(pool) // (4 * parts)),
            seed=cfg.seed + id_number(scene, "E"),
        )
    except ValueError as err:
        raise ValueError(
            f"mmfi.clients='scene-sensor': scene {scene} has {len(pool)} frames, too few to "
            f"split over its {parts} clients by data.dirichlet-alpha ({err})"
        ) from None
    return [np.sort(r) for r in rows]


def load_client_data(partition_id: int, num_partitions: int, cfg: UmedaConfig) -> ClientData:
    """Client ``partition_id``'s MM-Fi frames: train split and its local held-out part.

    The held-out part is the last ``data.test-fraction`` of the client's frames of each
    sequence (later in time, so neighbouring frames do not leak into it). A type-C client
    drops each stream on some frames, as in the simulator.
    """
    profile, items = client_items(partition_id, num_partitions, cfg)
    fed = _fed(cfg)
    train_items, test_items = _temporal_split(items, cfg.data.test_fraction)
    rng = np.random.default_rng([cfg.seed, _PRESENCE_STREAM, partition_id])
    parts = []
    for chunk in (train_items, test_items):
        data = fed.reader.load(chunk, profile.spec, protocol=cfg.mmfi.protocol, seed=cfg.seed)
        parts.append(_drop_streams(data, profile.spec.missing_prob, rng))
    if len(parts[0]) == 0:
        raise ValueError(
            f"MM-Fi client {partition_id} ({', '.join(profile.subject_names)}) has no "
            f"readable training frame in {cfg.mmfi_root!r}; see `umeda data inspect`"
        )
    return ClientData(profile=profile, train=parts[0], test=parts[1])


def _temporal_split(
    items: list[tuple[SequenceKey, int]], fraction: float
) -> tuple[list[tuple[SequenceKey, int]], list[tuple[SequenceKey, int]]]:
    by_seq: dict[SequenceKey, list[int]] = {}
    for seq, i in items:
        by_seq.setdefault(seq, []).append(i)
    train, test = [], []
    for seq, frames in by_seq.items():
        n_test = int(round(fraction * len(frames))) if len(frames) > 1 else 0
        cut = len(frames) - n_test
        train += [(seq, i) for i in frames[:cut]]
        test += [(seq, i) for i in frames[cut:]]
    if not test and len(train) > 1:
        test.append(train.pop())
    return train, test


def _drop_streams(data: SensingData, prob: float, rng: np.random.Generator) -> SensingData:
    """Type-C presence: each stream missing with ``prob``, never all of a sample's."""
    names = list(data.inputs)
    if prob == 0.0 or len(data) == 0 or len(names) < 2:
        return data
    present = rng.random((len(data), len(names))) >= prob
    empty = ~present.any(axis=1)
    present[empty, rng.integers(0, len(names), len(data))[empty]] = True
    for j, m in enumerate(names):
        data.present[m] = present[:, j]
        data.inputs[m][~present[:, j]] = 0.0
        if m in data.masks:
            data.masks[m][~present[:, j]] = False
    return data


def load_global_test(cfg: UmedaConfig) -> list[tuple[str, SensingData]]:
    """The server's held-out set: up to ``data.global-test-samples`` validation frames.

    Frames are drawn uniformly (seeded) from the split's validation sequences and dealt
    over the sensor profiles of ``data.client-types``, one group per profile.
    """
    fed = _fed(cfg)
    mods = tuple(m for m in MODALITIES if m in cfg.mmfi.modality_list)
    pool = fed.reader.items(fed.val, mods, stride=cfg.mmfi.frame_stride)
    if not pool:
        raise ValueError(
            f"mmfi-root {cfg.mmfi_root!r} has no validation frames for mmfi.protocol="
            f"{cfg.mmfi.protocol!r} and mmfi.split={cfg.mmfi.split!r} (which validates on "
            f"{_describe_val(cfg)})"
        )
    rng = np.random.default_rng([cfg.seed, _GLOBAL_STREAM])
    size = min(cfg.data.global_test_samples, len(pool))
    chosen = np.sort(rng.choice(len(pool), size, replace=False))
    profiles = []
    for t in dict.fromkeys(cfg.data.types):
        profiles += ["A-wifi", "A-lidar"] if t == "A" else [t]
    groups = []
    for g, profile in enumerate(profiles):
        items = [pool[i] for i in chosen[g :: len(profiles)]]
        if not items:
            continue
        name, spec = client_spec(profile, cfg.mmfi.modality_list)
        data = fed.reader.load(items, spec, protocol=cfg.mmfi.protocol, seed=cfg.seed)
        data = _drop_streams(data, spec.missing_prob, rng)
        if len(data):
            groups.append((f"mmfi/{name}", data))
    if not groups:
        raise ValueError(f"mmfi-root {cfg.mmfi_root!r}: no readable validation frame")
    return groups


def _describe_val(cfg: UmedaConfig) -> str:
    split = cfg.mmfi.split
    if split == "cross-scene":
        return "E04, subjects S31-S40"
    if split == "cross-subject":
        return ", ".join(CROSS_SUBJECT_VAL)
    if split == "manual":
        return f"the [val_dataset] of {cfg.mmfi.split_file}"
    return "8 of the 40 subjects per action, drawn from the seed"
