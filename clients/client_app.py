"""ClientApp: load this node's partition, train the SGLT model locally, reply.

The reply carries the full model state in one ArrayRecord (so every stock Flower
strategy can aggregate it), the keys this client actually trained in a ConfigRecord
beside it (DESIGN.md 3.8), and metrics weighted by ``num-examples``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.partition import ClientData, load_client_data
from umeda_flwr.data.synthetic import ACTIONS
from umeda_flwr.nn.model import UmedaModel, build_model, feature_seed, trained_keys
from umeda_flwr.training import TensorData, evaluate, to_tensors, train_local

app = ClientApp()


@app.train()
def train(msg: Message, context: Context) -> Message:
    """Train the received global model on the local split for ``local-steps`` steps."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    local, train_set, _ = _local_data(cfg, *_partition(context))
    model = _received_model(msg, cfg)
    server_round = int(msg.content["config"].get("server-round", 0))
    seed = np.random.SeedSequence([cfg.seed, local.profile.partition_id, server_round])
    result = train_local(
        model,
        train_set,
        steps=cfg.local_steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        generator=torch.Generator().manual_seed(int(seed.generate_state(1)[0])),
    )
    state = model.state_dict()
    content = RecordDict(
        {
            "arrays": ArrayRecord(state),
            "metrics": MetricRecord(
                {"train-loss": result.loss, "num-examples": result.num_examples}
            ),
            "trained": ConfigRecord(
                {
                    "keys": trained_keys(state.keys(), local.profile.sensors.modalities),
                    "partition-id": local.profile.partition_id,
                    "profile": local.profile.profile,
                }
            ),
        }
    )
    return Message(content=content, reply_to=msg)


@app.evaluate()
def evaluate_local(msg: Message, context: Context) -> Message:
    """Evaluate the received global model on the local held-out split."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    local, _, test_set = _local_data(cfg, *_partition(context))
    model = _received_model(msg, cfg)
    scores = evaluate(model, test_set)
    metrics = MetricRecord({**scores, "num-examples": len(test_set)})
    info = ConfigRecord(
        {"partition-id": local.profile.partition_id, "profile": local.profile.profile}
    )
    return Message(content=RecordDict({"metrics": metrics, "client": info}), reply_to=msg)


def _partition(context: Context) -> tuple[int, int]:
    try:
        return int(context.node_config["partition-id"]), int(context.node_config["num-partitions"])
    except KeyError as err:
        raise ValueError(
            f"node config lacks {err}; start the SuperNode with "
            '--node-config "partition-id=<i> num-partitions=<n>"'
        ) from None


@lru_cache(maxsize=4)
def _local_data(
    cfg: UmedaConfig, partition_id: int, num_partitions: int
) -> tuple[ClientData, TensorData, TensorData]:
    # A client's data is a pure function of (seed, partition, config), so a node keeps it
    # across rounds instead of simulating it anew every round.
    local = load_client_data(partition_id, num_partitions, cfg.data, seed=cfg.seed)
    return local, to_tensors(local.train), to_tensors(local.test)


def _received_model(msg: Message, cfg: UmedaConfig) -> UmedaModel:
    model = build_model(cfg.model, num_actions=len(ACTIONS), seed=cfg.seed)
    model.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    server_round = int(msg.content["config"].get("server-round", 0))
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, server_round))
    return model
