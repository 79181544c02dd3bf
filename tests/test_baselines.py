"""Baseline strategies with mock replies, and the FedProx / SCAFFOLD client math."""

import random

import numpy as np
import pytest
import torch
from flwr.app import (
    Array,
    ArrayRecord,
    ConfigRecord,
    Context,
    Message,
    MessageType,
    MetricRecord,
    RecordDict,
)
from flwr.serverapp.strategy import FedAdam, FedAvg, FedAvgM, FedMedian, FedProx, FedYogi

from clients.client_app import CONTROL_RECORD, _scaffold
from strategies import build_strategy
from strategies.baselines import CentralizedStrategy, LocalStrategy, ScaffoldStrategy
from strategies.run import RunStrategy
from tests.support import reply_metadata
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.data.partition import load_client_data
from umeda_flwr.messages import SCAFFOLD_C, SCAFFOLD_DELTA_C, UNION_STEPS
from umeda_flwr.nn.model import build_model
from umeda_flwr.training import (
    TensorData,
    local_gradient,
    task_loss,
    to_tensors,
    train_local,
    train_pooled,
)

SMALL = {"model.d-model": 16, "model.heads": 2, "model.features": 8, "model.layers": 1}


def _cfg(**kw):
    return UmedaConfig.from_run_config({**SMALL, **kw})


def _metadata(node_id, message_type=MessageType.TRAIN):
    return reply_metadata(node_id, message_type)


def _reply(state, num_examples, node_id, partition_id, extra=None, metrics=None):
    records = {
        "arrays": ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()}),
        "metrics": MetricRecord(
            {"train-loss": 1.0, "num-examples": num_examples, **(metrics or {})}
        ),
        "trained": ConfigRecord({"keys": sorted(state), "partition-id": partition_id}),
    }
    for name, arrays in (extra or {}).items():
        records[name] = ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in arrays.items()})
    return Message(content=RecordDict(records), metadata=_metadata(node_id))


def _rec(state):
    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()})


class FakeGrid:
    def __init__(self, node_ids):
        self.node_ids = list(node_ids)

    def get_node_ids(self):
        return list(self.node_ids)


# -- reply order -------------------------------------------------------------------------


def test_fedavg_gives_bitwise_equal_results_for_any_arrival_order():
    # Prepare: values whose float32 sum depends on the order of addition.
    rng = np.random.default_rng(0)
    replies = [
        _reply(
            {"w": (rng.normal(size=64) * 10.0 ** rng.integers(-4, 4)).astype(np.float32)},
            int(rng.integers(1, 50)),
            node_id=100 + i,
            partition_id=i,
        )
        for i in range(12)
    ]
    strategy = RunStrategy(FedAvg(), num_rounds=1)  # the wrapper every run's strategy runs in
    results = []
    for seed in range(5):
        shuffled = list(replies)
        random.Random(seed).shuffle(shuffled)
        # Execute
        arrays, _ = strategy.aggregate_train(1, shuffled)
        results.append(arrays["w"].numpy())
    # Assert
    for other in results[1:]:
        assert np.array_equal(results[0], other)
    # Without the wrapper the sum does depend on the order (so the test can fail).
    plain = [FedAvg().aggregate_train(1, list(reversed(replies)))[0]["w"].numpy()]
    plain.append(FedAvg().aggregate_train(1, replies)[0]["w"].numpy())
    assert not np.array_equal(plain[0], plain[1])


# -- registry ----------------------------------------------------------------------------


def test_registry_builds_every_baseline_with_flowers_strategies():
    assert (
        type(build_strategy(_cfg(strategy="fedprox", **{"baseline.proximal-mu": 0.3}))) is FedProx
    )
    prox = build_strategy(_cfg(strategy="fedprox", **{"baseline.proximal-mu": 0.3}))
    assert prox.proximal_mu == 0.3
    adam = build_strategy(
        _cfg(strategy="fedadam", **{"baseline.server-lr": 0.05, "baseline.server-tau": 0.01})
    )
    assert isinstance(adam, FedAdam) and adam.eta == 0.05 and adam.tau == 0.01
    assert isinstance(build_strategy(_cfg(strategy="scaffold")), ScaffoldStrategy)
    assert isinstance(build_strategy(_cfg(strategy="local")), LocalStrategy)
    assert isinstance(build_strategy(_cfg(strategy="centralized")), CentralizedStrategy)
    dp = build_strategy(_cfg(strategy="dp-fedavg", **{"privacy.mechanism": "isotropic"}))
    assert type(dp) is FedAvg
    yogi = build_strategy(
        _cfg(strategy="fedyogi", **{"baseline.server-lr": 0.05, "baseline.server-tau": 0.01})
    )
    assert isinstance(yogi, FedYogi) and yogi.eta == 0.05 and yogi.tau == 0.01
    avgm = build_strategy(_cfg(strategy="fedavgm", **{"baseline.server-momentum": 0.5}))
    assert isinstance(avgm, FedAvgM) and avgm.server_momentum == 0.5
    assert avgm.server_learning_rate == 1.0
    assert type(build_strategy(_cfg(strategy="fedmedian"))) is FedMedian
    with pytest.raises(ConfigError, match="baseline.server-momentum"):
        _cfg(strategy="fedavgm", **{"baseline.server-momentum": 1.0})


@pytest.mark.parametrize(
    ("strategy", "good", "key"),
    [
        ("dp-fedavg", {"privacy.mechanism": "isotropic"}, "privacy.mechanism"),
        ("umeda-no-sglt", {"model.gate": "none"}, "model.gate"),
        ("umeda-no-diffgno", {"aggregation.kernel": "fedavg"}, "aggregation.kernel"),
        ("umeda-no-spdp", {"privacy.mechanism": "none"}, "privacy.mechanism"),
    ],
)
def test_named_variants_require_the_setting_their_name_promises(strategy, good, key):
    build_strategy(_cfg(strategy=strategy, **good))
    bad = {"privacy.mechanism": "spdp", "model.gate": "soft", "aggregation.kernel": "diffgno"}
    if strategy == "dp-fedavg":
        bad = {"privacy.mechanism": "spdp"}
    with pytest.raises(ConfigError, match=key):
        build_strategy(_cfg(strategy=strategy, **bad))


# -- SCAFFOLD server ---------------------------------------------------------------------


def test_scaffold_aggregates_models_and_updates_c_by_hand(task_identity):
    # Prepare
    glob = {"a": np.array([1.0, 2.0], np.float32), "b": np.array([0.5], np.float32)}
    strategy = ScaffoldStrategy(control_keys=["a", "b"], min_available_nodes=1)
    grid = FakeGrid([11, 12, 13, 14])  # N = 4 nodes, 2 of them reply
    messages = strategy.configure_train(1, _rec(glob), ConfigRecord(), grid)
    sent_c = messages[0].content[SCAFFOLD_C]
    y1 = {"a": np.array([2.0, 2.0], np.float32), "b": np.array([1.5], np.float32)}
    y2 = {"a": np.array([0.0, 6.0], np.float32), "b": np.array([0.5], np.float32)}
    dc1 = {"a": np.array([4.0, -4.0], np.float32), "b": np.array([8.0], np.float32)}
    dc2 = {"a": np.array([4.0, 0.0], np.float32)}  # "b" untouched by client 2
    replies = [
        _reply(y2, 3, 12, 1, extra={SCAFFOLD_DELTA_C: dc2}),
        _reply(y1, 1, 11, 0, extra={SCAFFOLD_DELTA_C: dc1}),
    ]
    # Execute
    arrays, metrics = strategy.aggregate_train(1, replies)
    # Assert: x = weighted mean (1:3), c = sum(delta c) / N with N = 4.
    assert all(np.array_equal(v.numpy(), 0 * glob[k]) for k, v in sent_c.items())
    np.testing.assert_allclose(arrays["a"].numpy(), [0.5, 5.0])
    assert arrays["a"].numpy().dtype == np.float32 and strategy.c["a"].dtype == np.float32
    np.testing.assert_allclose(arrays["b"].numpy(), [0.75])
    np.testing.assert_allclose(strategy.c["a"], [2.0, -1.0])
    np.testing.assert_allclose(strategy.c["b"], [2.0])
    assert metrics["train-loss"] == pytest.approx(1.0)
    # The next round sends the new c.
    nxt = strategy.configure_train(2, arrays, ConfigRecord(), grid)[0].content[SCAFFOLD_C]
    np.testing.assert_allclose(nxt["a"].numpy(), [2.0, -1.0])


def test_scaffold_drops_a_reply_without_control_variates(task_identity):
    glob = {"a": np.array([1.0], np.float32)}
    strategy = ScaffoldStrategy(control_keys=["a"], min_available_nodes=1)
    strategy.configure_train(1, _rec(glob), ConfigRecord(), FakeGrid([1, 2]))
    good = _reply(
        {"a": np.array([3.0], np.float32)},
        1,
        1,
        0,
        extra={SCAFFOLD_DELTA_C: {"a": np.array([1.0], np.float32)}},
    )
    bad = _reply({"a": np.array([100.0], np.float32)}, 1, 2, 1)
    arrays, _ = strategy.aggregate_train(1, [bad, good])
    np.testing.assert_allclose(arrays["a"].numpy(), [3.0])
    np.testing.assert_allclose(strategy.c["a"], [0.5])


# -- SCAFFOLD client ---------------------------------------------------------------------


def _context():
    return Context(run_id=1, node_id=1, node_config={}, state=RecordDict(), run_config={})


def _data(n=24, seed=0):
    cfg = _cfg(**{"data.samples-per-client": 16})
    local = load_client_data(1, 3, cfg.data, seed=seed)
    return cfg, to_tensors(local.train)


def test_scaffold_client_correction_and_delta_c_by_hand():
    cfg, data = _data()
    model = build_model(cfg.model, num_actions=12, seed=0)
    # c_i is the gradient of the loss the client trains: its logit adjustment and weights.
    assert cfg.logit_adjustment and cfg.action_loss_weight != 1.0
    grads = local_gradient(model, data, logit_adjustment=True, action_weight=cfg.action_loss_weight)
    assert not torch.allclose(
        grads["action_head.2.bias"], local_gradient(model, data)["action_head.2.bias"]
    )
    c = {k: torch.full_like(p, 0.25) for k, p in model.named_parameters()}
    context = _context()
    # Round 1: no c_i yet, so the correction is c and delta c_i = grad.
    correction, delta = _scaffold(ArrayRecord(c), context, model, data, cfg)
    for k in c:
        torch.testing.assert_close(correction[k], c[k])
    for k in grads:
        torch.testing.assert_close(delta[k], grads[k])
    stored = context.state[CONTROL_RECORD].to_torch_state_dict()
    assert set(stored) == set(grads)
    # Round 2 (same model): correction c - c_i, delta c_i = grad - c_i = 0.
    correction, delta = _scaffold(ArrayRecord(c), context, model, data, cfg)
    for k in grads:
        torch.testing.assert_close(correction[k], c[k] - grads[k])
        torch.testing.assert_close(delta[k], torch.zeros_like(grads[k]), atol=1e-6, rtol=0)


def test_local_gradient_is_the_full_data_gradient():
    cfg, data = _data()
    model = build_model(cfg.model, num_actions=12, seed=0)
    grads = local_gradient(model, data, batch_size=7)  # uneven batches
    model.zero_grad()
    batch, pose, loc, act = data.take(torch.arange(len(data)))
    task_loss(model(batch), pose, loc, act).backward()
    for k, p in model.named_parameters():
        if p.grad is None:
            assert k not in grads
        else:
            torch.testing.assert_close(grads[k], p.grad, rtol=1e-4, atol=1e-6)


# -- FedProx / SCAFFOLD in train_local ---------------------------------------------------


def _one_step(model, data, **kw):
    before = {k: p.detach().clone() for k, p in model.named_parameters()}
    train_local(
        model,
        data,
        steps=1,
        batch_size=len(data),
        lr=0.1,
        weight_decay=0.0,
        generator=torch.Generator().manual_seed(0),
        **kw,
    )
    return before, {k: p.detach().clone() for k, p in model.named_parameters()}


def test_correction_enters_the_gradient_by_hand():
    # Adam's first step is lr * g / (|g| + eps) per coordinate: a huge correction on one
    # parameter makes that step exactly -lr in its sign, whatever the task gradient.
    cfg, data = _data()
    model = build_model(cfg.model, num_actions=12, seed=0)
    key = next(k for k in local_gradient(model, data) if k.endswith("weight"))
    shape = dict(model.named_parameters())[key].shape
    before, after = _one_step(model, data, correction={key: torch.full(shape, 1e6)})
    torch.testing.assert_close(after[key] - before[key], torch.full(shape, -0.1), atol=1e-5, rtol=0)


def test_correction_of_an_unknown_parameter_is_refused():
    cfg, data = _data()
    model = build_model(cfg.model, num_actions=12, seed=0)
    with pytest.raises(ValueError, match="no parameter"):
        train_local(
            model,
            data,
            steps=1,
            batch_size=4,
            generator=torch.Generator(),
            correction={"nope": torch.zeros(1)},
        )


def test_proximal_gradient_by_hand():
    from umeda_flwr.training import _adjust_gradients

    p = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    p.grad = torch.tensor([0.5, 0.5])
    q = torch.nn.Parameter(torch.tensor([3.0]))  # no grad: not reached by the loss
    anchor = {"p": torch.tensor([0.0, 0.0]), "q": torch.tensor([0.0])}
    _adjust_gradients({"p": p, "q": q}, anchor, 0.1, {"p": torch.tensor([1.0, 2.0])})
    torch.testing.assert_close(p.grad, torch.tensor([0.5 + 0.1 * 1 + 1, 0.5 + 0.1 * -2 + 2]))
    assert q.grad is None


def test_proximal_term_keeps_weights_near_the_start():
    cfg, data = _data()
    drift = {}
    for mu in (0.0, 50.0):
        model = build_model(cfg.model, num_actions=12, seed=0)
        before = {k: p.detach().clone() for k, p in model.named_parameters()}
        train_local(
            model,
            data,
            steps=4,
            batch_size=8,
            lr=0.01,
            proximal_mu=mu,
            generator=torch.Generator().manual_seed(0),
        )
        after = dict(model.named_parameters())
        drift[mu] = sum(float(((after[k].detach() - before[k]) ** 2).sum()) for k in before)
    assert drift[50.0] < drift[0.0]


def test_untrained_modality_stays_exact_with_proximal_and_correction():
    cfg = _cfg(**{"data.samples-per-client": 16})
    local = load_client_data(0, 3, cfg.data, seed=0)  # type A: a single sensor
    data = to_tensors(local.train)
    model = build_model(cfg.model, num_actions=12, seed=0)
    named = dict(model.named_parameters())
    absent = [
        k
        for k in named
        if k.startswith("tokenizers.")
        and not any(f"tokenizers.{m}." in k for m in local.profile.sensors.modalities)
    ]
    assert absent
    correction = {k: torch.ones_like(p) for k, p in named.items()}
    before, after = _one_step(model, data, proximal_mu=1.0, correction=correction)
    for k in absent:
        assert torch.equal(before[k], after[k]), k


# -- local and centralized ---------------------------------------------------------------


def test_local_strategy_keeps_the_global_model_and_means_global_metrics(task_identity):
    strategy = LocalStrategy(min_available_nodes=1)
    msgs = strategy.configure_train(
        1, _rec({"w": np.zeros(1, np.float32)}), ConfigRecord(), FakeGrid([1, 2])
    )
    assert all(m.metadata.message_type == "train.local" for m in msgs)
    replies = [_reply({"w": np.ones(1, np.float32)}, n, i, i) for i, n in ((1, 10), (2, 30))]
    arrays, metrics = strategy.aggregate_train(1, replies)
    assert arrays is None and metrics["train-loss"] == pytest.approx(1.0)

    def ev(node, n, local_mpjpe, global_mpjpe):
        content = RecordDict(
            {
                "metrics": MetricRecord(
                    {"mpjpe_mm": local_mpjpe, "global-mpjpe_mm": global_mpjpe, "num-examples": n}
                ),
                "client": ConfigRecord({"partition-id": node}),
            }
        )
        return Message(content=content, metadata=_metadata(node, MessageType.EVALUATE))

    out = strategy.aggregate_evaluate(1, [ev(1, 10, 100.0, 500.0), ev(2, 30, 200.0, 700.0)])
    assert out["mpjpe_mm"] == pytest.approx((10 * 100 + 30 * 200) / 40)  # weighted
    assert out["global-mpjpe_mm"] == pytest.approx(600.0)  # plain mean over clients


def test_centralized_asks_one_node_for_the_federations_steps(task_identity):
    strategy = CentralizedStrategy(local_steps=7, min_available_nodes=1)
    # The grid lists nodes in partition order (the ServerApp's PartitionOrderedGrid); the
    # trainer is the first of them whatever the node IDs, which change from run to run.
    for grid in ([40, 10, 30], [10, 30, 40], [30, 40, 10]):
        msgs = list(
            strategy.configure_train(
                3, _rec({"w": np.zeros(1, np.float32)}), ConfigRecord(), FakeGrid(grid)
            )
        )
        assert len(msgs) == 1 and msgs[0].metadata.dst_node_id == grid[0]
    config = msgs[0].content["config"]
    assert msgs[0].metadata.message_type == "train.centralized" and config[UNION_STEPS] == 21


def test_train_pooled_draws_from_every_dataset():
    cfg = _cfg(**{"data.samples-per-client": 16})
    datasets = [to_tensors(load_client_data(i, 3, cfg.data, seed=0).train) for i in range(3)]
    model = build_model(cfg.model, num_actions=12, seed=0)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    result = train_pooled(
        model,
        datasets,
        steps=12,
        batch_size=4,
        optimizer=opt,
        generator=torch.Generator().manual_seed(0),
    )
    assert result.steps == 12 and result.num_examples == sum(len(d) for d in datasets)
    # Every modality's tokenizer was trained (the union covers every sensor).
    start = dict(build_model(cfg.model, num_actions=12, seed=0).named_parameters())
    moved = {k for k, p in model.named_parameters() if not torch.equal(p, start[k])}
    modalities = {
        m
        for i in range(3)
        for m in load_client_data(i, 3, cfg.data, seed=0).profile.sensors.modalities
    }
    for m in modalities:
        assert any(k.startswith(f"tokenizers.{m}.") for k in moved), m
    assert isinstance(datasets[0], TensorData)


@pytest.mark.parametrize("name", ["fedadam", "fedyogi", "fedavgm"])
def test_server_optimizers_keep_the_global_models_float32(task_identity, name):
    # Flower's FedAdam promotes to float64 under numpy 2; clients reply float32.
    strategy = build_strategy(_cfg(strategy=name))
    glob = {"w": np.array([1.0, 2.0], np.float32)}
    strategy.configure_train(1, _rec(glob), ConfigRecord(), FakeGrid([1, 2]))
    replies = [_reply({"w": np.array([2.0, 0.0], np.float32)}, 1, i, i) for i in (1, 2)]
    arrays, _ = strategy.aggregate_train(1, replies)
    assert arrays["w"].numpy().dtype == np.float32
    assert not np.array_equal(arrays["w"].numpy(), glob["w"])


def test_fedavgm_steps_with_momentum_from_the_model_each_round_sends(task_identity):
    strategy = build_strategy(_cfg(strategy="fedavgm", **{"baseline.server-momentum": 0.5}))

    def round_(server_round, sent, means):
        strategy.configure_train(server_round, _rec(sent), ConfigRecord(), FakeGrid([1, 2]))
        replies = [_reply({"w": np.asarray(m, np.float32)}, 1, i, i) for i, m in enumerate(means)]
        return strategy.aggregate_train(server_round, replies)[0]["w"].numpy()

    x0 = np.array([1.0, 2.0], np.float32)
    x1 = round_(1, {"w": x0}, [[2.0, 0.0], [4.0, 2.0]])  # mean [3, 1]: g1 = x0 - mean
    g1 = x0 - np.array([3.0, 1.0])
    np.testing.assert_allclose(x1, x0 - g1)  # the first step is FedAvg's
    # The server sends something else than its own result (a wrapper changed it): the
    # pseudo-gradient is measured from what was sent.
    sent = x1 + 1.0
    x2 = round_(2, {"w": sent}, [[0.0, 0.0], [2.0, 2.0]])  # mean [1, 1]
    g2 = sent - np.array([1.0, 1.0])
    np.testing.assert_allclose(x2, sent - (0.5 * g1 + g2), rtol=1e-6)


def test_fedmedian_takes_the_coordinate_median_of_the_replies(task_identity):
    strategy = build_strategy(_cfg(strategy="fedmedian"))
    strategy.configure_train(
        1, _rec({"w": np.zeros(2, np.float32)}), ConfigRecord(), FakeGrid([1, 2, 3])
    )
    values = ([0.0, 10.0], [1.0, -5.0], [100.0, 0.0])
    replies = [_reply({"w": np.asarray(v, np.float32)}, 1, i, i) for i, v in enumerate(values)]
    np.testing.assert_array_equal(strategy.aggregate_train(1, replies)[0]["w"].numpy(), [1.0, 0.0])
