"""Byzantine-robust aggregation (aggregation.robust): Flower's rules, per group of keys."""

import json
import logging

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp.strategy import Bulyan, FedAvg, FedMedian, FedTrimmedAvg, Krum, MultiKrum

from clients import client_app
from strategies import build_strategy
from strategies.robust import Robust, RobustReplies
from tests.support import reply_metadata
from tests.test_checkpoint import run_config, run_server
from tests.test_private_sum import task_identity  # noqa: F401 - autouse: a ServerApp process
from umeda_flwr.aggregation import aggregate_kernels, array_values, robust_average
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator

SHAPES = {"a": (3, 4), "b": (5,)}


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    return [{k: rng.normal(size=s).astype(np.float32) for k, s in SHAPES.items()} for _ in range(n)]


def _message(state, node, examples):
    content = RecordDict(
        {
            "arrays": ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()}),
            "metrics": MetricRecord({"num-examples": examples, "train-loss": 1.0}),
        }
    )
    return Message(content=content, metadata=reply_metadata(node, MessageType.TRAIN))


FLOWER = {
    "median": lambda: FedMedian(),
    "trimmed-mean": lambda: FedTrimmedAvg(beta=0.2),
    "krum": lambda: Krum(num_malicious_nodes=1),
    "multi-krum": lambda: MultiKrum(num_malicious_nodes=1, num_nodes_to_select=7),
    "bulyan": lambda: Bulyan(num_malicious_nodes=1),
}


@pytest.mark.parametrize("rule", sorted(FLOWER))
def test_each_rule_aggregates_whole_replies_exactly_as_flowers_strategy(rule):
    states = _states(8)
    states[3] = {k: v * -40.0 for k, v in states[3].items()}  # one hostile reply
    examples = [10, 20, 30, 10, 20, 30, 10, 25]

    def replies():
        return [
            _message(s, 100 + i, e) for i, (s, e) in enumerate(zip(states, examples, strict=True))
        ]

    theirs, _ = FLOWER[rule]().aggregate_train(1, replies())
    ours, metrics = RobustReplies(
        FedAvg(), robust=Robust(rule, hostile=1, trim=0.2)
    ).aggregate_train(1, replies())
    for key in SHAPES:
        np.testing.assert_allclose(
            array_values(ours[key]), array_values(theirs[key]), rtol=1e-6, atol=1e-6
        )
    assert metrics["train-loss"] == pytest.approx(1.0)


def test_keys_are_grouped_by_the_clients_that_trained_them():
    glob = {"lidar": np.zeros(4, np.float32), "wifi": np.zeros(2, np.float32), "idle": np.ones(3)}
    rng = np.random.default_rng(1)
    states = [
        {"lidar": 1 + 0.01 * rng.normal(size=4), "wifi": np.full(2, float(i)), "idle": np.zeros(3)}
        for i in range(6)
    ]
    states[5]["lidar"] = np.full(4, 1e6)  # a hostile LiDAR client
    trained = [{"lidar"}] * 4 + [{"wifi"}, {"lidar", "wifi"}]
    seen = []

    def rule(stack, weights):
        seen.append(stack.shape)
        return np.median(stack, axis=0)

    out = robust_average(glob, states, trained, [1.0] * 6, rule)
    assert sorted(seen) == [(2, 2), (5, 4)]  # LiDAR over its 5 holders, Wi-Fi over 2
    np.testing.assert_allclose(out["lidar"], 1.0, atol=0.05)  # the 1e6 client is outvoted
    np.testing.assert_allclose(out["wifi"], [4.5, 4.5])
    np.testing.assert_array_equal(out["idle"], glob["idle"])  # nobody trained it
    assert out["lidar"].dtype == np.float32


def test_too_few_clients_fall_back_to_the_median_and_say_so(caplog):
    robust = Robust("bulyan", hostile=1)
    stack = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(robust(stack, np.ones(4)), np.median(stack, axis=0))
    with caplog.at_level(logging.WARNING, logger="flwr"):
        robust.report(3)
    assert "needs at least 7 clients; groups of [4]" in caplog.text
    with pytest.raises(ValueError, match="rule must be one of"):
        Robust("mean")


def test_keep_selects_krums_choice_or_the_clients_closest_to_the_robust_centre():
    rng = np.random.default_rng(0)
    stack = rng.normal(size=(7, 5))
    stack[2] += 50.0
    krum = Robust("krum", hostile=1).keep(stack, np.ones(7))
    assert len(krum) == 1 and krum[0] != 2
    kept = Robust("median", hostile=2).keep(stack, np.ones(7))
    assert len(kept) == 3 and 2 not in kept


@pytest.mark.parametrize("kernel", ["top-r-mean", "diffgno"])
def test_the_kernel_consensus_resists_a_sign_flipped_client(kernel):
    # Ten honest kernel updates along one direction, two flipped at ten times the norm.
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(8, 8)).astype(np.float32)
    u, _, vh = np.linalg.svd(theta)
    direction = (u[:, :2] @ vh[:2]).astype(np.float32)
    honest = [theta + 0.1 * direction * (1 + 0.05 * rng.normal()) for _ in range(10)]
    hostile = [theta - 1.0 * direction for _ in range(2)]
    clients = [{"k": m} for m in honest + hostile]

    def update(robust):
        aggregator = None
        if kernel == "diffgno":
            aggregator = DiffGNOAggregator(4, width=32, finetune_steps=5, seed=0, num_samples=4)
        out = aggregate_kernels(
            {"k": theta}, clients, [1.0] * 12, aggregator=aggregator, rank=2, robust=robust
        )
        return float(np.vdot(out["k"] - theta, direction) / np.vdot(direction, direction))

    assert update(None) < 0.0  # the mean follows the flipped clients
    assert update(Robust("median", hostile=2)) > 0.05  # the robust rule follows the honest


def test_config_and_registry_refuse_what_a_robust_rule_cannot_do():
    with pytest.raises(ConfigError, match="aggregation.robust"):
        UmedaConfig.from_run_config(run_config(**{"aggregation.robust": "mean"}))
    with pytest.raises(ConfigError, match="noise on the sum"):
        UmedaConfig.from_run_config(
            run_config(**{"aggregation.robust": "median", "privacy.mechanism": "central"})
        )
    with pytest.raises(ConfigError, match="residual='drop'"):
        UmedaConfig.from_run_config(
            run_config(**{"aggregation.robust": "krum", "aggregation.residual": "fedavg"})
        )
    with pytest.raises(ConfigError, match="does not average one model"):
        build_strategy(
            UmedaConfig.from_run_config(
                run_config(strategy="scaffold", **{"aggregation.robust": "median"})
            )
        )
    fedavg = build_strategy(
        UmedaConfig.from_run_config(run_config(strategy="fedavg", **{"aggregation.robust": "krum"}))
    )
    assert isinstance(fedavg, RobustReplies) and fedavg.robust.rule == "krum"
    umeda = build_strategy(
        UmedaConfig.from_run_config(run_config(**{"aggregation.robust": "bulyan"}))
    )
    assert umeda.robust.rule == "bulyan"


HOSTILE = {9, 10, 11}  # one client of each type A, B, C


def _sign_flipping(msg, context):
    """The real ClientApp; partitions in HOSTILE send their update flipped, 10 x as long."""
    reply = client_app.app(msg, context)
    hostile = int(context.node_config["partition-id"]) in HOSTILE
    if not hostile or msg.metadata.message_type != MessageType.TRAIN or reply.has_error():
        return reply
    sent = {k: array_values(v) for k, v in msg.content["arrays"].items()}
    flipped = {
        k: (sent[k] - 10.0 * (array_values(v) - sent[k])).astype(sent[k].dtype)
        for k, v in reply.content["arrays"].items()
    }
    reply.content["arrays"] = ArrayRecord({k: Array(v) for k, v in flipped.items()})
    return reply


def test_trimmed_mean_keeps_a_short_run_near_the_clean_one_under_sign_flip_attackers(tmp_path):
    def run(name, client_fn=None, **extra):
        config = run_config(
            **{
                "num-server-rounds": 3,
                "output-dir": str(tmp_path),
                "run-name": name,
                "aggregation.kernel": "top-r-mean",
                **extra,
            }
        )
        run_server(config, num_nodes=12, client_fn=client_fn)
        return json.loads((tmp_path / name / "results.json").read_text())["final"]["mpjpe_mm"]

    clean = run("clean")
    attacked = run("attacked", _sign_flipping)
    robust = run(
        "trimmed",
        _sign_flipping,
        **{"aggregation.robust": "trimmed-mean", "aggregation.trim": 0.25},
    )
    # Ten times an honest update is still far inside reply validation's norm bound.
    assert attacked > 1.5 * clean  # the attack works on the mean...
    assert robust <= 1.5 * clean  # ...and not through the trimmed mean
