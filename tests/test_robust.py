"""Byzantine-robust aggregation (aggregation.robust): Flower's rules, per group of keys."""

import json
import logging

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp.strategy import Bulyan, FedAvg, FedMedian, FedTrimmedAvg, Krum, MultiKrum
from flwr.serverapp.strategy.fedtrimmedavg import trim_mean

from clients import client_app
from strategies import build_strategy
from strategies.robust import Robust, RobustReplies
from strategies.run import RunStrategy
from tests.support import reply_metadata
from tests.test_checkpoint import run_config, run_server
from tests.test_private_sum import task_identity  # noqa: F401 - autouse: a ServerApp process
from umeda_flwr.aggregation import aggregate_kernels, array_values, robust_average
from umeda_flwr.config import AttackConfig, ConfigError, UmedaConfig
from umeda_flwr.data.partition import client_profile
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
    assert "needs at least 7 clients at aggregation.hostile=1; groups of [4]" in caplog.text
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


def _flipped_group(n, hostile, seed=0, dim=40):
    """``n`` updates of one group: honest ones along ``u``, ``hostile`` sent as ``-4`` x theirs."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=dim)
    honest = [u + 0.2 * rng.normal(size=dim) for _ in range(n)]
    sent = [-4.0 * h if i < hostile else h for i, h in enumerate(honest)]
    return np.stack(sent), np.mean(honest[hostile:], axis=0)


def test_trimmed_mean_cuts_at_least_hostile_per_side_in_a_small_group():
    # The Wi-Fi keys of 12 clients are held by 6 (A-wifi and C); 2 of them flip their update.
    # trim 0.2 of 6 is one value per end, which left one flipped update in every coordinate.
    stack, honest = _flipped_group(6, 2)
    robust = Robust("trimmed-mean", hostile=2, trim=0.2)
    assert robust.cut(6) == 2 and robust.cut(20) == 4  # max(int(trim * n), f)
    out = robust(stack, np.ones(6))
    assert np.linalg.norm(out - honest) < 0.2 * np.linalg.norm(honest)
    assert not robust.fallbacks  # 6 >= 2f + 1: the rule itself
    # The same inside robust_average, where the group is the keys the six clients hold.
    glob = {"wifi": np.zeros(40, np.float32), "shared": np.zeros(3, np.float32)}
    states = [{"wifi": row.astype(np.float32), "shared": np.ones(3, np.float32)} for row in stack]
    trained = [{"wifi", "shared"}] * 6
    merged = robust_average(glob, states, trained, [1.0] * 6, robust)
    np.testing.assert_allclose(merged["wifi"], out.astype(np.float32), rtol=1e-6)
    # Where the share already covers f, it is Flower's FedTrimmedAvg exactly.
    wide, _ = _flipped_group(20, 2, seed=1)
    np.testing.assert_array_equal(
        Robust("trimmed-mean", hostile=2, trim=0.2)(wide, np.ones(20)), trim_mean(wide, 0.2)
    )


@pytest.mark.parametrize("rule", ["trimmed-mean", "median", "krum", "multi-krum", "bulyan"])
def test_every_rule_outvotes_f_flipped_clients_in_a_group_that_allows_it(rule):
    f = 2
    n = {"bulyan": 4 * f + 3, "krum": 2 * f + 3, "multi-krum": 2 * f + 3}.get(rule, 2 * f + 1)
    stack, honest = _flipped_group(n, f, seed=3)
    out = Robust(rule, hostile=f, trim=0.1)(stack, np.ones(n))
    assert np.linalg.norm(out - honest) < 0.35 * np.linalg.norm(honest)


def test_a_group_too_small_for_its_rule_gets_the_median_and_is_named_before_round_1(caplog):
    robust = Robust("krum", hostile=3)
    groups = {
        tuple(range(12)): ["layers.0.kernel", "action_head.0.weight"],
        (1, 2, 4, 5, 7, 8, 10, 11): ["tokenizers.mmwave.mlp.0.weight"],
        (0, 2, 5, 6, 8, 11): ["tokenizers.wifi-csi.proj.weight", "wifi_locator.mlp.0.bias"],
    }
    with caplog.at_level(logging.INFO, logger="flwr"):
        lines = robust.announce(groups)
    assert len(lines) == 2  # the 12-client group is large enough for Krum at f = 3
    mmwave = next(r for r in caplog.records if "mmwave" in r.getMessage())
    assert mmwave.levelno == logging.INFO
    assert "8 clients (partitions 1, 2, 4, 5, 7, 8, 10, 11)" in mmwave.getMessage()
    assert "fewer than the 9 krum needs" in mmwave.getMessage()
    assert "median over those of them the rule trusts on the 2 keys all 12" in mmwave.getMessage()
    wifi = next(r for r in caplog.records if "wifi" in r.getMessage())
    assert wifi.levelno == logging.WARNING
    assert "NO RULE CAN OUTVOTE 3 HOSTILE CLIENTS among 6" in wifi.getMessage()
    assert "tokenizers.wifi-csi.*, wifi_locator.mlp.*" in wifi.getMessage()
    # Without a group every client trains, the small groups have nothing to take trust from.
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flwr"):
        wifi_alone, shared_alone = Robust("median", hostile=3).announce(
            {tuple(range(6)): ["layers.0.w"], (0, 2, 5): ["wifi.w"]}
        )
    assert "no group of keys that every client trains" in wifi_alone
    assert "holds only while fewer than 2 of them are hostile" in wifi_alone
    assert "median of all of them" in shared_alone
    # ... and the aggregates are the fallback's: the median over 8, Krum over 12.
    eight, _ = _flipped_group(8, 3)
    np.testing.assert_array_equal(robust(eight, np.ones(8)), np.median(eight, axis=0))
    assert robust.fallbacks == {8}
    twelve, _ = _flipped_group(12, 3)
    picked = robust(twelve, np.ones(12))
    assert any(np.array_equal(picked, row) for row in twelve[3:])  # one honest client's


@pytest.mark.parametrize("rule", ["trimmed-mean", "median", "krum", "multi-krum", "bulyan"])
def test_a_group_no_rule_can_hold_takes_the_clients_trusted_on_the_shared_keys(rule):
    # 12 clients train the shared keys, 6 of them (A-wifi 0, 6 and C 2, 5, 8, 11) the Wi-Fi
    # keys; 6, 10 and 11 flip theirs at 4 x. f = 3 cannot be outvoted among 6 on the Wi-Fi
    # keys alone, but the flipped clients stand out on the shared keys.
    rng = np.random.default_rng(4)
    hostile, wifi = {6, 10, 11}, [0, 2, 5, 6, 8, 11]
    u, v = rng.normal(size=30), rng.normal(size=20)
    states, trained = [], []
    for i in range(12):
        shared = u + 0.2 * rng.normal(size=30)
        mine = v + 0.2 * rng.normal(size=20)
        sign = -4.0 if i in hostile else 1.0
        states.append({"shared": sign * shared, "wifi": sign * mine})
        trained.append({"shared", "wifi"} if i in wifi else {"shared"})
    glob = {"shared": np.zeros(30), "wifi": np.zeros(20)}
    f = 2 if rule == "bulyan" else 3  # Bulyan's 4f + 3 <= 12 needs f <= 2
    robust = Robust(rule, hostile=f)
    out = robust_average(glob, states, trained, [1.0] * 12, robust)
    honest_wifi = np.mean([states[i]["wifi"] for i in wifi if i not in hostile], axis=0)
    assert np.linalg.norm(out["wifi"] - honest_wifi) < 0.2 * np.linalg.norm(honest_wifi)
    assert np.linalg.norm(out["shared"] - u) < 0.3 * np.linalg.norm(u)
    # The median of the six on their own is pulled toward the flipped pair.
    alone = np.median(np.stack([states[i]["wifi"] for i in wifi]), axis=0)
    assert np.linalg.norm(alone - honest_wifi) > np.linalg.norm(out["wifi"] - honest_wifi)


def _default_config(**overrides):
    return UmedaConfig.from_run_config(run_config(**overrides))


@pytest.mark.parametrize("strategy", ["umeda", "fedavg"])
def test_the_run_names_the_small_groups_of_the_default_federation_before_round_1(strategy, caplog):
    cfg = _default_config(
        strategy=strategy, **{"aggregation.robust": "trimmed-mean", "aggregation.hostile": 3}
    )
    run = RunStrategy(build_strategy(cfg), num_rounds=1, partitions={100 + p: p for p in range(12)})
    with caplog.at_level(logging.INFO, logger="flwr"):
        run.summary()  # what Flower's start() calls before round 1
    named = [r for r in caplog.records if "aggregation.hostile=3" in r.getMessage()]
    # Only the Wi-Fi keys (A-wifi 0, 6 and C 2, 5, 8, 11) are held by fewer than 2f + 1 = 7.
    assert len(named) == 1 and named[0].levelno == logging.WARNING
    assert "6 clients (partitions 0, 2, 5, 6, 8, 11)" in named[0].getMessage()
    assert "wifi_locator" in named[0].getMessage()


def test_attack_partitions_place_the_hostile_clients_one_per_profile():
    data = _default_config().data
    profiles = {p: client_profile(p, 12, data).profile for p in range(12)}
    top = AttackConfig(kind="sign-flip", clients=3)
    assert [profiles[p] for p in range(12) if top.hostile(p, 12)] == ["A-lidar", "B", "C"]
    spread = AttackConfig(kind="sign-flip", partitions="6,10,11")
    assert [profiles[p] for p in range(12) if spread.hostile(p, 12)] == ["A-wifi", "B", "C"]
    assert not AttackConfig(partitions="6,10,11").hostile(6, 12)  # kind 'none'
    for bad in ({"partitions": "6;10"}, {"partitions": "6", "clients": 1, "kind": "sign-flip"}):
        with pytest.raises(ConfigError, match="attack.partitions"):
            AttackConfig(**bad)
    with pytest.raises(ConfigError, match="attack.partitions"):
        AttackConfig(kind="duplicate", partitions="6,10")


def test_the_locator_momentum_steps_on_the_robust_aggregate_of_its_few_holders():
    # 12 clients; the Wi-Fi key (the locator's stand-in, with server momentum 0.5) is held by
    # 6 of them, 2 of which (6, 11) flip every update at 4 x, as 10 does on the rest.
    from strategies.umeda import UmedaStrategy
    from tests.test_umeda_strategy import KERNELS, _global, _reply
    from umeda_flwr.aggregation import ServerMomentum

    key, wifi, hostile = "tokenizers.wifi-csi.w", {0, 2, 5, 6, 8, 11}, {6, 10, 11}
    rng = np.random.default_rng(5)

    def run(robust, senders):
        strategy = UmedaStrategy(
            kernel_keys=KERNELS,
            kernel_aggregation="fedavg",
            robust=robust,
            momentum=ServerMomentum([key], 0.5),
        )
        g = _global()
        for server_round in (1, 2, 3):
            strategy._global = g
            replies = []
            for i in senders:
                skip = "tokenizers.lidar.w" if i in wifi else key
                sign = -4.0 if i in hostile else 1.0
                delta = {k: 1.0 + 0.3 * rng.normal(size=v.shape) for k, v in g.items()}
                sent = {k: (v + sign * delta[k]).astype(np.float32) for k, v in g.items()}
                replies.append(_reply(sent, set(g) - {skip}, 10, 100 + i))
            out, _ = strategy.aggregate_train(server_round, replies)
            g = {k: array_values(v) for k, v in out.items()}
        return g[key] - _global()[key]

    honest = run(None, [i for i in range(12) if i not in hostile])  # 1 + 1.5 + 1.75 = 4.25
    np.testing.assert_allclose(honest, 4.25, atol=0.6)
    # The rule runs before the momentum: its velocity only sees what the rule let through.
    for rule in ("trimmed-mean", "median", "multi-krum"):
        moved = run(Robust(rule, hostile=3), range(12))
        np.testing.assert_allclose(moved, honest, atol=1.0)
    assert np.all(run(None, range(12)) < 0)  # the mean with momentum runs the other way


def test_bulyan_names_even_the_shared_group_and_gives_it_the_plain_median(caplog):
    groups = {tuple(range(12)): ["layers.0.w"], (0, 2, 5, 6, 8, 11): ["wifi_locator.w"]}
    with caplog.at_level(logging.INFO, logger="flwr"):
        wifi, shared = Robust("bulyan", hostile=3).announce(groups)
    assert "trained by 12 clients" in shared and "fewer than the 15 bulyan needs" in shared
    assert "median of all of them" in shared
    assert "trusts on the 1 keys all 12 clients train" in wifi
