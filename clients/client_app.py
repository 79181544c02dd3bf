"""ClientApp: load this node's partition, train the SGLT model locally, privatize, reply.

The reply carries the full model state in one ArrayRecord (so every stock Flower
strategy can aggregate it), the keys this client actually trained in a ConfigRecord
beside it (DESIGN.md 3.8), and metrics weighted by ``num-examples``. With
``privacy.mechanism`` set, the update ``local - global`` of the trained keys is clipped and
noised here, on the client (SP-DP or isotropic), before it leaves the node; untrained keys
are sent back exactly as received. The client's privacy ledger lives in
``context.state`` and a round that would exceed its budget is refused with an error reply.
"""

from __future__ import annotations

from functools import lru_cache
from logging import WARNING

import numpy as np
import torch
from flwr.app import (
    ArrayRecord,
    ConfigRecord,
    Context,
    Error,
    Message,
    MetricRecord,
    RecordDict,
)
from flwr.clientapp import ClientApp
from flwr.common import log

from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, num_actions
from umeda_flwr.data.partition import ClientData
from umeda_flwr.nn.model import UmedaModel, build_model, feature_seed, kernel_keys, trained_keys
from umeda_flwr.privacy.accounting import Calibration, ClientAccountant
from umeda_flwr.privacy.spdp import dp_generator, privatize_update, scope_warning, signal_basis
from umeda_flwr.training import TensorData, evaluate, to_tensors, train_local

app = ClientApp()
LEDGER_RECORD = "privacy"
# Error code of a reply refused because the client's privacy budget is spent.
BUDGET_EXHAUSTED = 9001


@app.train()
def train(msg: Message, context: Context) -> Message:
    """Train the received global model on the local split for ``local-steps`` steps."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    local, train_set, _ = _local_data(cfg, *_partition(context))
    server_round = int(msg.content["config"].get("server-round", 0))
    accountant = _ledger(context, cfg) if cfg.privacy.mechanism != "none" else None
    if accountant is not None and accountant.would_exceed():
        reason = (
            f"privacy budget spent: epsilon {accountant.epsilon_spent():.3f} of "
            f"{accountant.budget:g} after {accountant.releases} releases; refusing round "
            f"{server_round}"
        )
        log(WARNING, "Client %d: %s", local.profile.partition_id, reason)
        return Message(Error(code=BUDGET_EXHAUSTED, reason=reason), reply_to=msg)
    received = msg.content["arrays"].to_torch_state_dict()
    model = _model(cfg, received, server_round)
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
    keys = trained_keys(state.keys(), local.profile.sensors.modalities)
    metrics = {"train-loss": result.loss, "num-examples": result.num_examples}
    if accountant is not None:
        stream = (local.profile.partition_id, server_round)
        state = _privatized_state(cfg, accountant.calibration, received, state, keys, stream)
        metrics["epsilon"] = accountant.spend()
        context.state[LEDGER_RECORD] = ConfigRecord({"ledger": accountant.to_json()})
    content = RecordDict(
        {
            "arrays": ArrayRecord(state),
            "metrics": MetricRecord(metrics),
            "trained": ConfigRecord(
                {
                    "keys": keys,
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
    server_round = int(msg.content["config"].get("server-round", 0))
    model = _model(cfg, msg.content["arrays"].to_torch_state_dict(), server_round)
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


def _ledger(context: Context, cfg: UmedaConfig) -> ClientAccountant:
    calibration = _calibration(cfg)
    if LEDGER_RECORD in context.state.config_records:
        text = str(context.state.config_records[LEDGER_RECORD]["ledger"])
        return ClientAccountant.from_json(calibration, text)
    return ClientAccountant(calibration)


@lru_cache(maxsize=4)
def _calibration(cfg: UmedaConfig) -> Calibration:
    warning = scope_warning(cfg.privacy.scope)
    if warning:
        log(WARNING, "%s", warning)
    return cfg.privacy_calibration()


def _privatized_state(
    cfg: UmedaConfig,
    calibration: Calibration,
    received: dict[str, torch.Tensor],
    local: dict[str, torch.Tensor],
    keys: list[str],
    stream: tuple[int, int],
) -> dict[str, torch.Tensor]:
    """Global + privatized (local - global) on the trained keys; untrained keys as received.

    ``stream`` (partition id, round) makes a test seed give every client and round its own
    reproducible noise; without a test seed the noise is seeded by the OS's CSPRNG.
    """
    p = cfg.privacy
    delta = {k: local[k] - received[k] for k in keys}
    bases = {k: signal_basis(received[k], p.rank) for k in kernel_keys(keys)}
    test_seed = None
    if p.seed is not None:
        test_seed = int(np.random.SeedSequence([p.seed, *stream]).generate_state(1)[0] >> 1)
    upload = privatize_update(
        delta,
        kernel_bases=bases,
        mechanism=p.mechanism,
        scope=p.scope,
        clip=p.clip,
        sigma_sig=calibration.sigma_sig,
        kappa=p.kappa,
        generator=dp_generator(test_seed),
    )
    state = dict(received)
    for key, value in upload.delta.items():
        state[key] = received[key] + value
    return state


@lru_cache(maxsize=4)
def _local_data(
    cfg: UmedaConfig, partition_id: int, num_partitions: int
) -> tuple[ClientData, TensorData, TensorData]:
    # A client's data is a pure function of (seed, partition, config), so a node keeps it
    # across rounds instead of simulating it anew every round.
    local = load_client(cfg, partition_id, num_partitions)
    return local, to_tensors(local.train), to_tensors(local.test)


def _model(cfg: UmedaConfig, state: dict[str, torch.Tensor], server_round: int) -> UmedaModel:
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    model.load_state_dict(state)
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, server_round))
    return model
