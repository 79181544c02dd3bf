"""``umeda bench round``: one full server round, UmedaStrategy against FedAvg, same model.

A unit of work is what the server does between sending and receiving in one training round:
``configure_train`` (sample the nodes of a grid, build the train messages around the global
``ArrayRecord``) plus ``aggregate_train`` over ``clients`` reply :class:`flwr.app.Message`
objects. The strategies are built by :func:`strategies.build_strategy` from one run config,
as the ServerApp builds them. The replies are prepared once, in memory, before timing: each
carries the full model state in an ``ArrayRecord`` (global + a small per-client change, as
the client app uploads it), ``train-loss``/``num-examples`` metrics and the ``trained`` keys
of its sensors (cycling over the synthetic client types), with explicit ``Metadata``. No
network, no training: this is the server's own cost, the quantity the target compares.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable
from typing import Any

import numpy as np
from flwr.app import (
    Array,
    ArrayRecord,
    ConfigRecord,
    Message,
    MessageType,
    Metadata,
    MetricRecord,
    RecordDict,
)
from flwr.supercore.task_identity import TaskIdentity

from strategies import build_strategy
from umeda_flwr.bench.timing import environment, interleaved, resolve_device
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import num_actions
from umeda_flwr.data.types import MODALITIES
from umeda_flwr.nn.model import build_model, trained_keys

#: The paper's encoder (d 256, 8 heads, 256 features per head); the other keys default.
PAPER_MODEL = {"model.d-model": 256, "model.heads": 8, "model.features": 256}
# Sensor sets of the three synthetic client types (A: all, B: Wi-Fi + depth, C: point clouds).
_SENSOR_SETS = (MODALITIES, ("wifi-csi", "depth"), ("lidar", "mmwave"))


class _Grid:
    """The one Grid method ``configure_train`` calls: the connected node ids."""

    def __init__(self, num_nodes: int) -> None:
        self._ids = list(range(1, num_nodes + 1))

    def get_node_ids(self) -> Iterable[int]:
        return self._ids


def _replies(global_state: dict[str, np.ndarray], clients: int, seed: int) -> list[Message]:
    rng = np.random.default_rng(seed)
    out = []
    for node in range(1, clients + 1):
        state = {
            k: np.ascontiguousarray(v + 0.01 * rng.standard_normal(v.shape, dtype=np.float32))
            if v.dtype == np.float32
            else v.copy()
            for k, v in global_state.items()
        }
        keys = trained_keys(state, _SENSOR_SETS[node % len(_SENSOR_SETS)])
        content = RecordDict(
            {
                "arrays": ArrayRecord({k: Array(v) for k, v in state.items()}),
                "metrics": MetricRecord({"train-loss": 1.0, "num-examples": 100 + node}),
                "trained": ConfigRecord({"keys": keys}),
            }
        )
        metadata = Metadata(
            run_id=1,
            message_id=f"reply-{node}",
            src_node_id=node,
            dst_node_id=0,
            reply_to_message_id=f"train-{node}",
            group_id="1",
            created_at=0.0,
            ttl=3600.0,
            message_type=MessageType.TRAIN,
        )
        out.append(Message(content=content, metadata=metadata))
    return out


def run(
    *,
    clients: int = 40,
    rank: int = 16,
    paper_model: bool = True,
    repeats: int = 7,
    warmup: int = 2,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Time a UMEDA and a FedAvg server round, interleaved.

    Parameters
    ----------
    clients
        Nodes in the grid, all sampled (``fraction-train = 1``), all replying.
    rank
        Diff-GNO rank ``r`` (``diffusion.rank``).
    paper_model
        The paper's encoder size (:data:`PAPER_MODEL`); else the default model.
    repeats, warmup
        Timed (interleaved) and untimed rounds of each strategy.
    device
        Accepted for a uniform CLI; the server's aggregation runs on CPU (numpy records).
    seed
        Seed of the model and the replies.
    progress
        A summary line on stderr.

    Returns
    -------
    dict
        ``{"umeda_round_s", "fedavg_round_s", "umeda_over_fedavg", ..., "config": {...}}``.

    """
    resolve_device(device)
    overrides: dict[str, Any] = {"diffusion.rank": rank, "fraction-train": 1.0, "seed": seed}
    if paper_model:
        overrides.update(PAPER_MODEL)
    cfg = UmedaConfig.from_run_config(overrides)
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    global_state = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}
    arrays = ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in global_state.items()})
    replies = _replies(global_state, clients, seed)
    grid = _Grid(clients)
    strategies = {
        name: build_strategy(UmedaConfig.from_run_config({**overrides, "strategy": name}))
        for name in ("umeda", "fedavg")
    }
    rounds = {"umeda": 0, "fedavg": 0}

    def one_round(name: str) -> Any:
        def step() -> None:
            rounds[name] += 1
            strategy = strategies[name]
            messages = list(strategy.configure_train(rounds[name], arrays, ConfigRecord(), grid))
            if len(messages) != clients:
                raise RuntimeError(f"{name} sampled {len(messages)} of {clients} nodes")
            new, _ = strategy.aggregate_train(rounds[name], replies)
            if new is None:
                raise RuntimeError(f"{name} aggregated nothing")

        return step

    flwr_logger = logging.getLogger("flwr")
    level = flwr_logger.level
    flwr_logger.setLevel(logging.WARNING)  # configure/aggregate log a line per call
    # Messages a strategy builds take the task, run and node id of the process, which the
    # ServerApp runtime sets; set them for the benchmark's and put them back after.
    previous = (TaskIdentity._task_id, TaskIdentity._run_id, TaskIdentity._node_id)
    TaskIdentity.task_id, TaskIdentity.run_id, TaskIdentity.node_id = 1, 1, 0
    try:
        t = interleaved(
            {name: one_round(name) for name in strategies},
            repeats=repeats,
            warmup=warmup,
            reference="fedavg",
        )
    finally:
        flwr_logger.setLevel(level)
        TaskIdentity._task_id, TaskIdentity._run_id, TaskIdentity._node_id = previous
    params = sum(int(v.size) for v in global_state.values())
    result = {
        "umeda_round_s": t["umeda"]["median_s"],
        "fedavg_round_s": t["fedavg"]["median_s"],
        "umeda_over_fedavg": t["umeda"]["ratio"],
        "umeda_round_cpu_s": t["umeda"]["cpu_median_s"],
        "fedavg_round_cpu_s": t["fedavg"]["cpu_median_s"],
        "umeda_over_fedavg_cpu": t["umeda"]["cpu_ratio"],
        "umeda_over_fedavg_range": [t["umeda"]["ratio_min"], t["umeda"]["ratio_max"]],
        "umeda_round_s_range": [t["umeda"]["min_s"], t["umeda"]["max_s"]],
        "fedavg_round_s_range": [t["fedavg"]["min_s"], t["fedavg"]["max_s"]],
        "config": {
            "clients": clients,
            "rank": rank,
            "model": {
                "d_model": cfg.model.d_model,
                "heads": cfg.model.heads,
                "layers": cfg.model.layers,
                "features": cfg.model.features,
            },
            "parameters": params,
            "keys": len(global_state),
            "kernel_blocks": len(strategies["umeda"].kernel_keys),
            "consensus": cfg.diffusion.consensus,
            "residual": cfg.aggregation.residual,
            "repeats": repeats,
            "warmup": warmup,
            "work": "configure_train + aggregate_train on in-memory reply Messages",
            "target_umeda_over_fedavg_max": 1.15,
            **environment(resolve_device("cpu")),
        },
    }
    if progress:
        print(
            f"round: {clients} clients, {params} parameters: umeda {result['umeda_round_s']:.3f} "
            f"s, fedavg {result['fedavg_round_s']:.3f} s ({result['umeda_over_fedavg']:.2f}x; "
            f"CPU time {result['umeda_over_fedavg_cpu']:.2f}x)",
            file=sys.stderr,
            flush=True,
        )
    return result
