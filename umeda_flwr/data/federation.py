"""Which data a run federates: the embedded simulator, an MM-Fi tree or RELI11D pickles.

The Flower layer asks this module, never a dataset module directly, so the ClientApp and
the ServerApp run unchanged on ``dataset = "synthetic"``, ``"mmfi"`` and ``"reli11d"``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.data.partition import (
    ClientData,
    client_profile,
    load_client_data,
    load_global_test,
)
from umeda_flwr.data.types import SensingData
from umeda_flwr.evaluation import Labels


def num_actions(cfg: UmedaConfig) -> int:
    """Number of action classes the model's action head predicts."""
    if cfg.dataset == "mmfi":
        from umeda_flwr.data import mmfi

        return mmfi.num_actions(cfg.mmfi)
    if cfg.dataset == "reli11d":
        # No action labels (every frame is reli11d.UNLABELLED): the smallest head there is.
        return 2
    return len(ACTIONS)


def load_client(
    cfg: UmedaConfig, partition_id: int, num_partitions: int, *, labels_only: bool = False
) -> ClientData:
    """Client ``partition_id`` of ``num_partitions``: its train and held-out splits.

    ``labels_only`` skips the simulator's sensors where it can (the labels and the split
    are the same); MM-Fi data is read whole.
    """
    if cfg.dataset == "mmfi":
        from umeda_flwr.data import mmfi

        return mmfi.load_client_data(partition_id, num_partitions, cfg)
    if cfg.dataset == "reli11d":
        from umeda_flwr.data import reli11d

        return reli11d.load_client_data(partition_id, num_partitions, cfg)
    return load_client_data(
        partition_id, num_partitions, cfg.data, seed=cfg.seed, render=not labels_only
    )


def client_modalities(cfg: UmedaConfig, partition_id: int, num_partitions: int) -> tuple[str, ...]:
    """The sensor streams client ``partition_id`` of ``num_partitions`` has (no data is read).

    What decides which keys it trains (``umeda_flwr.nn.model.trained_keys``), so the server
    can tell before round 1 which clients will hold which keys.
    """
    if cfg.dataset == "mmfi":
        from umeda_flwr.data.mmfi.federation import client_spec

        base = client_profile(partition_id, num_partitions, cfg.data)
        return tuple(client_spec(base.profile, cfg.mmfi.modality_list)[1].modalities)
    if cfg.dataset == "reli11d":
        return ("lidar",)  # every RELI11D client reads its LiDAR (Reli11dClientProfile.sensors)
    return tuple(client_profile(partition_id, num_partitions, cfg.data).sensors.modalities)


def training_labels(
    cfg: UmedaConfig, num_partitions: int, partitions: Iterable[int] | None = None
) -> Labels:
    """The training labels of every client (or of ``partitions``), for the references.

    Labels only, one client at a time; on the simulator its sensors are not rendered.
    """
    pids = range(num_partitions) if partitions is None else partitions
    return Labels.join(
        [Labels.of(load_client(cfg, pid, num_partitions, labels_only=True).train) for pid in pids]
    )


def scene_priors(cfg: UmedaConfig) -> dict[int, tuple[float, float]]:
    """Each scene's installation prior for the location: scene index -> ground-plane point.

    On the simulator, the centre of the room's walkable area, the origin of the Wi-Fi frame
    the model is given (``synthetic.wifi_frame``); the real datasets give none.
    """
    if cfg.dataset != "synthetic":
        return {}
    from umeda_flwr.data.sensors.scene import SCENES

    return {
        room.index: tuple(float(v) for v in 0.5 * (np.add(room.walk_min, room.walk_max)))
        for room in SCENES.values()
    }


def load_global(cfg: UmedaConfig) -> list[tuple[str, SensingData]]:
    """The server's global held-out set, as (group name, data) pairs of equal sensors."""
    if cfg.dataset == "mmfi":
        from umeda_flwr.data import mmfi

        return mmfi.load_global_test(cfg)
    if cfg.dataset == "reli11d":
        from umeda_flwr.data import reli11d

        return reli11d.load_global_test(cfg)
    return load_global_test(cfg.data, seed=cfg.seed)
