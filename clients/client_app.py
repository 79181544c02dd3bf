"""ClientApp: load this node's partition, train the SGLT model locally, reply.

The reply carries the full model state in one ArrayRecord (so every stock Flower strategy
can aggregate it), or the part of it that the message's upload layout asks for
(``umeda_flwr/upload.py``: only the trained keys, kernels as spectral coefficients), the
keys this client actually trained in a ConfigRecord beside it
(DESIGN.md 3.8), and metrics weighted by ``num-examples``. Every route passes the node's
privacy guard (:func:`clients.guard.privacy_guard`, a mod of the whole app): it enforces the
node's own policy, and with ``privacy.mechanism`` set it clips and noises the update before
the reply leaves the node, keeps the node's ledger, refuses a round past the budget and
refuses the routes DP does not cover.

Baselines that need another client routine address it by action (``train.scaffold``,
``train.local``, ``evaluate.local``, ``train.centralized``; their strategies in
:mod:`strategies.baselines` send those message types). A node whose data cannot be used
(load error, empty split, non-finite values) replies with an error naming its partition and
the problem instead of crashing. Under partial participation the server first asks every
node for its partition ID (a query message), to sample reproducibly
(umeda_flwr/sampling.py).
"""

from __future__ import annotations

from functools import lru_cache
from logging import WARNING

import numpy as np
import torch
from flwr.app import (
    Array,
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

from clients.attack import attack_mod, flip_labels
from clients.guard import privacy_guard
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, load_global, num_actions
from umeda_flwr.data.partition import ClientData
from umeda_flwr.data.types import SensingData
from umeda_flwr.messages import (
    CENTRALIZED,
    CLIENT_RECORD,
    DATA_UNUSABLE,
    GLOBAL_PREFIX,
    LOCAL,
    PROXIMAL_MU,
    SCAFFOLD,
    SCAFFOLD_C,
    SCAFFOLD_DELTA_C,
    SERVER_ROUND,
    TRAINED_RECORD,
    UNION_STEPS,
)
from umeda_flwr.nn.model import (
    UmedaModel,
    build_model,
    feature_seed,
    trainable_keys,
    trained_keys,
)
from umeda_flwr.sampling import partition_query_reply
from umeda_flwr.seeds import derived_generator
from umeda_flwr.threads import use_threads
from umeda_flwr.training import (
    TensorData,
    TrainResult,
    client_training,
    evaluate,
    evaluate_groups,
    local_gradient,
    make_optimizer,
    to_tensors,
    train_pooled,
)
from umeda_flwr.upload import layout_of, numpy_state

# The attack mod is outermost: a hostile client manipulates what the guard let out.
app = ClientApp(mods=[attack_mod, privacy_guard])
# context.state records of the baselines: the `local` client's own model, SCAFFOLD's c_i.
LOCAL_MODEL_RECORD = "local-model"
CONTROL_RECORD = "scaffold-ci"


@app.train()
def train(msg: Message, context: Context) -> Message:
    """Train the received global model on the local split for ``local-steps`` steps."""
    return _train_round(msg, context)


@app.train(SCAFFOLD)
def train_scaffold(msg: Message, context: Context) -> Message:
    """SCAFFOLD: train with the correction ``c - c_i``; reply ``delta c_i`` too."""
    return _train_round(msg, context, scaffold=True)


@app.train(LOCAL)
def train_own_model(msg: Message, context: Context) -> Message:
    """The `local` baseline: train this client's own model, kept in ``context.state``."""
    return _train_round(msg, context, keep_local=True)


@app.train(CENTRALIZED)
def train_centralized(msg: Message, context: Context) -> Message:
    """The centralized oracle: train on the union of every partition's training split."""
    return _train_round(msg, context, union=True)


@app.evaluate()
def evaluate_local(msg: Message, context: Context) -> Message:
    """Evaluate the received global model on the local held-out split."""
    return _evaluate_round(msg, context)


@app.evaluate(LOCAL)
def evaluate_own_model(msg: Message, context: Context) -> Message:
    """The `local` baseline: score this client's own model, on its split and the global set."""
    return _evaluate_round(msg, context, keep_local=True)


@app.query()
def report_partition(msg: Message, context: Context) -> Message:
    """Tell the server this node's partition, so its client sampling is reproducible."""
    try:
        partition_id, num_partitions = _partition(context)
    except ValueError as err:
        return Message(Error(code=DATA_UNUSABLE, reason=str(err)), reply_to=msg)
    return partition_query_reply(msg, partition_id, num_partitions)


def _train_round(
    msg: Message,
    context: Context,
    *,
    scaffold: bool = False,
    keep_local: bool = False,
    union: bool = False,
) -> Message:
    cfg = _config(context)
    try:
        local, train_set, _ = _usable_data(cfg, context, "train")
    except UnusableData as err:
        log(WARNING, "%s", err)
        return Message(Error(code=DATA_UNUSABLE, reason=str(err)), reply_to=msg)
    config = msg.content["config"]
    server_round = int(config.get(SERVER_ROUND, 0))
    pid, num_partitions = local.profile.partition_id, _partition(context)[1]
    train_set = flip_labels(train_set, cfg.attack, pid, num_partitions, num_actions(cfg))
    received = msg.content["arrays"].to_torch_state_dict()
    model = _model(cfg, _own_model(context, keep_local) or received, server_round)
    trainable = set(trainable_keys(model, cfg.privacy.trainable))
    for name, param in model.named_parameters():
        param.requires_grad_(name in trainable)  # the rest goes back exactly as received
    correction, control = None, None
    if scaffold:
        correction, control = _scaffold(msg.content[SCAFFOLD_C], context, model, train_set, cfg)
    modalities = local.profile.sensors.modalities
    if union:
        data, modalities = _union_data(cfg, _partition(context)[1])
        steps = int(config.get(UNION_STEPS, cfg.local_steps))
        generator = derived_generator(cfg.seed, local.profile.partition_id, server_round)
        result = _train_on_union(cfg, model, data, steps, server_round, generator)
    else:
        result = client_training(
            cfg,
            model,
            train_set,
            partition_id=local.profile.partition_id,
            server_round=server_round,
            proximal_mu=float(config.get(PROXIMAL_MU, 0.0)),  # FedProx sends it
            correction=correction,
        )
    state = model.state_dict()
    if keep_local:
        context.state[LOCAL_MODEL_RECORD] = ArrayRecord(state)
    trained = ConfigRecord(
        {
            "keys": [k for k in trained_keys(state.keys(), modalities) if k in trainable],
            "partition-id": local.profile.partition_id,
            "profile": local.profile.profile,
        }
    )
    metrics = MetricRecord({"train-loss": result.loss, "num-examples": result.num_examples})
    content = RecordDict(
        {"arrays": _upload(msg, received, state), "metrics": metrics, TRAINED_RECORD: trained}
    )
    if control is not None:
        content[SCAFFOLD_DELTA_C] = ArrayRecord(control)
    return Message(content=content, reply_to=msg)


def _upload(
    msg: Message, received: dict[str, torch.Tensor], state: dict[str, torch.Tensor]
) -> ArrayRecord:
    """The reply's model: the whole state, or what the message's upload layout asks for."""
    layout = layout_of(msg.content)
    if layout is None:
        return ArrayRecord(state)
    upload = layout.encode(numpy_state(received), numpy_state(state))
    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in upload.items()})


def _evaluate_round(msg: Message, context: Context, *, keep_local: bool = False) -> Message:
    cfg = _config(context)
    try:
        local, _, test_set = _usable_data(cfg, context, "test")
    except UnusableData as err:
        log(WARNING, "%s", err)
        return Message(Error(code=DATA_UNUSABLE, reason=str(err)), reply_to=msg)
    server_round = int(msg.content["config"].get(SERVER_ROUND, 0))
    received = msg.content["arrays"].to_torch_state_dict()
    model = _model(cfg, _own_model(context, keep_local) or received, server_round)
    scores = evaluate(model, test_set)
    if keep_local:
        # No global model exists: the client's own model is also scored on the global set.
        own = evaluate_groups(model, _global_tensors(cfg))
        scores.update({GLOBAL_PREFIX + k: v for k, v in own.items()})
    metrics = MetricRecord({**scores, "num-examples": len(test_set)})
    info = ConfigRecord(
        {"partition-id": local.profile.partition_id, "profile": local.profile.profile}
    )
    return Message(content=RecordDict({"metrics": metrics, CLIENT_RECORD: info}), reply_to=msg)


def _train_on_union(
    cfg: UmedaConfig,
    model: UmedaModel,
    data: list[TensorData],
    steps: int,
    server_round: int,
    generator: torch.Generator,
) -> TrainResult:
    optimizer = make_optimizer(
        model,
        lr=cfg.round_lr(server_round),
        weight_decay=cfg.weight_decay,
        locator_lr=cfg.locator_lr(server_round),
    )
    batch = cfg.batch_size
    return train_pooled(
        model,
        data,
        steps=steps,
        batch_size=batch,
        optimizer=optimizer,
        generator=generator,
        action_weight=cfg.action_loss_weight,
    )


def _config(context: Context) -> UmedaConfig:
    """The run config, with this process's torch threads set from it (once; then a no-op)."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    use_threads(cfg.client_threads)
    return cfg


def _own_model(context: Context, keep_local: bool) -> dict[str, torch.Tensor] | None:
    """The `local` baseline's own model from ``context.state``, if it keeps one yet."""
    if keep_local and LOCAL_MODEL_RECORD in context.state.array_records:
        return context.state[LOCAL_MODEL_RECORD].to_torch_state_dict()
    return None


def _scaffold(
    server_c: ArrayRecord,
    context: Context,
    model: UmedaModel,
    train_set: TensorData,
    cfg: UmedaConfig,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """SCAFFOLD's gradient correction ``c - c_i`` and ``delta c_i``; stores the new ``c_i``.

    Option I: ``c_i+`` is the mean gradient of the local data at the received model
    (taken before training). Keys the data never reaches count as zero.
    """
    c = server_c.to_torch_state_dict()
    old = {}
    if CONTROL_RECORD in context.state.array_records:
        old = context.state[CONTROL_RECORD].to_torch_state_dict()
    correction = {k: v - old[k] if k in old else v for k, v in c.items()}
    new = local_gradient(
        model,
        train_set,
        logit_adjustment=cfg.logit_adjustment,
        action_weight=cfg.action_loss_weight,
    )
    delta = {
        k: new.get(k, torch.zeros_like(c[k])) - old.get(k, torch.zeros_like(c[k]))
        for k in c
        if k in new or k in old
    }
    context.state[CONTROL_RECORD] = ArrayRecord(new)
    return correction, delta


@lru_cache(maxsize=1)
def _union_data(cfg: UmedaConfig, num_partitions: int) -> tuple[list[TensorData], list[str]]:
    """Every partition's training split, and every modality among them (the oracle's data)."""
    clients = [load_client(cfg, pid, num_partitions) for pid in range(num_partitions)]
    modalities = sorted({m for c in clients for m in c.profile.sensors.modalities})
    return [to_tensors(c.train) for c in clients], modalities


@lru_cache(maxsize=2)
def _global_tensors(cfg: UmedaConfig) -> list[TensorData]:
    return [to_tensors(data) for _, data in load_global(cfg)]


def _partition(context: Context) -> tuple[int, int]:
    try:
        return int(context.node_config["partition-id"]), int(context.node_config["num-partitions"])
    except KeyError as err:
        raise ValueError(
            f"node config lacks {err}; start the SuperNode with "
            '--node-config "partition-id=<i> num-partitions=<n>"'
        ) from None


class UnusableData(Exception):
    """A node's data cannot be used; the message names the partition and the problem."""


def _usable_data(
    cfg: UmedaConfig, context: Context, split: str
) -> tuple[ClientData, TensorData, TensorData]:
    """The node's data, or UnusableData (load error, empty or non-finite split).

    A node started without its partition in the node config is misconfigured, not short of
    data: that ValueError propagates (Flower turns it into an error reply).
    """
    partition_id, num_partitions = _partition(context)
    try:
        local, train_set, test_set = _local_data(cfg, partition_id, num_partitions)
    except Exception as err:  # noqa: BLE001 - any load failure becomes this node's error reply
        raise UnusableData(
            f"partition {partition_id}: cannot load its data: {type(err).__name__}: {err}"
        ) from err
    data = local.train if split == "train" else local.test
    problem = data_problem(data)
    if problem is not None:
        raise UnusableData(f"partition {partition_id}: {split} split unusable: {problem}")
    return local, train_set, test_set


def data_problem(data: SensingData) -> str | None:
    """Why ``data`` cannot be trained or scored on (empty, non-finite), or None."""
    if len(data) == 0:
        return "it has no samples"
    arrays = {**{f"input '{k}'": v for k, v in data.inputs.items()}, "pose": data.pose}
    arrays["location"] = data.location
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            bad = int(value.size - np.isfinite(value).sum())
            return f"{bad} non-finite value(s) in {name}"
    return None


# A simulation actor serves many virtual clients in turn: keep all of theirs (a few MB each),
# or every call would simulate its client's data anew.
@lru_cache(maxsize=64)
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
