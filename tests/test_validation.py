"""Reply validation with mock reply messages (no simulation), Flower-test style."""

import logging
import math

import numpy as np
import pytest
import torch
from flwr.app import (
    Array,
    ArrayRecord,
    ConfigRecord,
    Context,
    Error,
    Message,
    MessageType,
    MetricRecord,
    RecordDict,
)
from flwr.serverapp.strategy import FedAvg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients import client_app
from strategies.run import RunStrategy
from strategies.umeda import UmedaStrategy
from strategies.validation import (
    ReplyRules,
    ReplyValidator,
    noise_norm_bound,
    rules_from_config,
)
from tests.support import reply_metadata
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator
from umeda_flwr.messages import DATA_UNUSABLE
from umeda_flwr.nn.model import build_model, kernel_keys
from umeda_flwr.privacy.accounting import run_calibration
from umeda_flwr.privacy.spdp import dp_generator, privatize_update, signal_basis

pytestmark = pytest.mark.usefixtures("task_identity")  # the mock train messages need a run
KERNEL = "layers.0.attn.value.weight"


def _global():
    rng = np.random.default_rng(0)
    return {
        KERNEL: rng.normal(size=(4, 4)).astype(np.float32),
        "head.w": rng.normal(size=(3, 2)).astype(np.float32),
        "head.b": rng.normal(size=(2,)).astype(np.float32),
    }


def _metadata(node_id, message_type=MessageType.TRAIN):
    return reply_metadata(node_id, message_type)


def _reply(node_id, state=None, *, metrics=None, partition=None, shift=0.1):
    state = {k: v + shift for k, v in _global().items()} if state is None else state
    records = {
        "arrays": ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()}),
        "metrics": MetricRecord(metrics or {"train-loss": 1.0, "num-examples": 10}),
    }
    if partition is not None:
        records["trained"] = ConfigRecord({"partition-id": partition})
    return Message(content=RecordDict(records), metadata=_metadata(node_id))


def _error_reply(node_id, reason="ClientAppException: boom"):
    return Message(Error(code=1, reason=reason), metadata=_metadata(node_id))


def _validator(**rules):
    return ReplyValidator(ReplyRules(**rules))


def _sent(nodes):
    """The round's train messages: the global arrays to each of ``nodes``."""
    arrays = ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in _global().items()})
    return [
        Message(RecordDict({"arrays": arrays}), dst_node_id=n, message_type=MessageType.TRAIN)
        for n in nodes
    ]


def _filter(validator, server_round, replies):
    """One round as the run's strategy drives it: the replying nodes were asked, then filter."""
    validator.expect("train", _sent(sorted({m.metadata.src_node_id for m in replies})))
    return validator.filter(server_round, "train", replies)


def _bad(node_id, kind):
    """One invalid reply of each kind the rules know."""
    g = _global()
    if kind == "nan":
        state = dict(g, **{"head.b": np.array([np.nan, 1.0], dtype=np.float32)})
        return _reply(node_id, state)
    if kind == "inf-metric":
        return _reply(node_id, metrics={"train-loss": math.inf, "num-examples": 10})
    if kind == "shape":
        return _reply(node_id, dict(g, **{"head.w": np.zeros((2, 3), dtype=np.float32)}))
    if kind == "dtype":
        return _reply(node_id, dict(g, **{"head.b": g["head.b"].astype(np.float64)}))
    if kind == "missing-key":
        return _reply(node_id, {k: v for k, v in g.items() if k != "head.b"})
    if kind == "unexpected-key":
        return _reply(node_id, dict(g, extra=np.zeros(2, dtype=np.float32)))
    if kind == "no-weight":
        return _reply(node_id, metrics={"train-loss": 1.0})
    if kind == "zero-weight":
        return _reply(node_id, metrics={"train-loss": 1.0, "num-examples": 0})
    if kind == "huge":
        return _reply(node_id, {k: v + 1e6 for k, v in g.items()})
    if kind == "error":
        return _error_reply(node_id)
    raise AssertionError(kind)


BAD_KINDS = {
    "nan": "non-finite value(s) in array 'head.b'",
    "inf-metric": "non-finite metric 'train-loss'",
    "shape": "array 'head.w' has shape (2, 3)",
    "dtype": "dtype float64, expected shape (2,) dtype float32",
    "missing-key": "missing array(s) 'head.b'",
    "unexpected-key": "unexpected array(s) 'extra'",
    "no-weight": "lacks the weight 'num-examples'",
    "zero-weight": "'num-examples' must be a positive number",
    "huge": "update norm",
    "error": "error reply (code 1): ClientAppException: boom",
}


@pytest.mark.parametrize("kind", sorted(BAD_KINDS))
def test_each_rule_drops_its_reply_with_one_log_line_naming_the_node(kind, caplog):
    # Prepare
    validator = _validator(max_update_norm=100.0)
    replies = [_reply(1, partition=0), _bad(7, kind)]
    # Execute
    with caplog.at_level(logging.WARNING, logger="flwr"):
        kept = _filter(validator, 3, replies)
    # Assert
    assert [m.metadata.src_node_id for m in kept] == [1]
    assert len(validator.drops) == 1
    drop = validator.drops[0]
    assert drop.node_id == 7 and BAD_KINDS[kind] in drop.reason
    lines = [r.getMessage() for r in caplog.records if "node 7" in r.getMessage()]
    assert len(lines) == 1 and "round 3 train: dropped reply of node 7" in lines[0]


def test_missing_reply_of_an_asked_node_is_logged_with_its_partition(caplog):
    validator = _validator()
    # Node 9 said it is partition 4 in an earlier round, then stops answering.
    _filter(validator, 1, [_reply(9, partition=4)])
    asked = []
    for node in (1, 9):
        meta = _metadata(0)
        meta.__dict__["_dst_node_id"] = node
        asked.append(Message(content=RecordDict(), metadata=meta))
    validator.expect("train", asked)
    with caplog.at_level(logging.WARNING, logger="flwr"):
        kept = validator.filter(2, "train", [_reply(1)])
    assert len(kept) == 1
    assert [str(d) for d in validator.drops] == [
        "round 2 train: dropped reply of node 9 (partition 4): no reply (timed out or lost)"
    ]


def test_a_node_that_crashes_before_its_first_reply_is_named_by_its_queried_partition():
    # The ServerApp's partition query before round 1 told the validator node 9's partition;
    # without it a first-round crash could only be named by node ID.
    for partitions, who in (({9: 4}, "node 9 (partition 4)"), (None, "node 9")):
        validator = ReplyValidator(ReplyRules(), partitions=partitions)
        _filter(validator, 1, [_error_reply(9), _reply(1)])
        assert [str(d) for d in validator.drops] == [
            f"round 1 train: dropped reply of {who}: error reply (code 1): ClientAppException: boom"
        ]


def test_superlink_error_reply_for_a_dead_node_names_that_node_not_the_superlink():
    # A node that goes offline is answered for by the SuperLink: the error reply's source is
    # node 1, and only `reply_to_message_id` says which message (and node) it is about.
    validator = _validator()
    _filter(validator, 1, [_reply(7, partition=2), _reply(8, partition=3)])
    asked = []
    for node in (7, 8):
        meta = _metadata(0)
        meta.__dict__["_dst_node_id"] = node
        meta.__dict__["_message_id"] = f"to-{node}"
        asked.append(Message(content=RecordDict(), metadata=meta))
    validator.expect("train", asked)
    unavailable = _error_reply(1, reason="Node Unavailable")
    unavailable.metadata.__dict__["_reply_to_message_id"] = "to-8"
    kept = validator.filter(2, "train", [_reply(7, partition=2), unavailable])
    assert len(kept) == 1
    assert [str(d) for d in validator.drops] == [
        "round 2 train: dropped reply of node 8 (partition 3): "
        "error reply (code 1): Node Unavailable"
    ]


def test_norm_clip_action_scales_the_update_onto_the_bound():
    validator = _validator(max_update_norm=2.0, norm_action="clip")
    g = _global()
    big = {k: v + 5.0 for k, v in g.items()}
    kept = _filter(validator, 1, [_reply(3, big)])
    assert len(kept) == 1 and validator.drops[0].action == "clipped"
    arrays = {k: v.numpy() for k, v in kept[0].content["arrays"].items()}
    norm = math.sqrt(sum(float(np.sum((arrays[k] - g[k]) ** 2, dtype=np.float64)) for k in g))
    assert norm == pytest.approx(2.0, rel=1e-5)


def test_relative_bound_catches_a_scaled_update_without_privacy():
    # Prepare: no absolute bound; updates may be at most 1x the global model's norm.
    validator = _validator(max_relative_update=1.0)
    g = _global()
    scaled = {k: v + 1e6 * 0.01 for k, v in g.items()}
    # Execute
    kept = _filter(validator, 1, [_reply(1), _reply(2, scaled)])
    # Assert
    assert [m.metadata.src_node_id for m in kept] == [1]
    assert "x the global model's norm" in validator.drops[0].reason


def test_valid_replies_are_sorted_by_partition_then_node():
    validator = _validator()
    replies = [_reply(5, partition=2), _reply(9), _reply(1, partition=2), _reply(3, partition=0)]
    kept = _filter(validator, 1, replies)
    assert [m.metadata.src_node_id for m in kept] == [3, 1, 5, 9]


def test_metrics_are_cut_to_the_keys_every_valid_reply_has():
    validator = _validator()
    a = _reply(1, metrics={"train-loss": 1.0, "num-examples": 10, "epsilon": 2.0})
    b = _reply(2, metrics={"train-loss": 3.0, "num-examples": 30})
    kept = _filter(validator, 1, [a, b])
    assert all(set(m.content["metrics"]) == {"train-loss", "num-examples"} for m in kept)


def _fedavg(**rules):
    """FedAvg inside the run's wrapper strategy, with ``rules``."""
    return RunStrategy(FedAvg(), num_rounds=10, rules=ReplyRules(**rules))


def _aggregate(strategy, server_round, replies):
    nodes = sorted({m.metadata.src_node_id for m in replies})
    strategy.validator.expect("train", _sent(nodes))
    return strategy.aggregate_train(server_round, replies)


def test_wrapped_fedavg_averages_only_valid_replies_and_their_metrics():
    # Prepare
    strategy = _fedavg(max_update_norm=100.0)
    good = [_reply(1, shift=1.0), _reply(2, shift=3.0)]
    bad_metrics = {"train-loss": 1000.0, "num-examples": 10}
    bad = [_reply(3, {k: v + 1e6 for k, v in _global().items()}, metrics=bad_metrics)]
    # Execute
    arrays, metrics = _aggregate(strategy, 1, good + bad + [_error_reply(4)])
    # Assert: the 1e6 reply's arrays and its loss of 1000 are not in the average.
    np.testing.assert_allclose(arrays["head.b"].numpy(), _global()["head.b"] + 2.0, rtol=1e-6)
    assert metrics["train-loss"] == pytest.approx(1.0)
    assert type(strategy.strategy) is FedAvg  # the user's strategy runs unchanged inside
    patched = {"configure_train", "configure_evaluate", "aggregate_train", "aggregate_evaluate"}
    assert not patched & set(vars(strategy.strategy))  # no method is patched onto it


def test_too_few_valid_replies_keep_the_previous_model_and_say_so(caplog):
    strategy = _fedavg(min_valid_replies=2)
    with caplog.at_level(logging.WARNING, logger="flwr"):
        result = _aggregate(strategy, 4, [_reply(1), _bad(2, "nan")])
    assert result == (None, None)
    assert any("keeping the previous global model" in r.getMessage() for r in caplog.records)


def test_evaluate_replies_with_non_finite_metrics_are_not_averaged():
    strategy = _fedavg()
    good = Message(
        RecordDict({"metrics": MetricRecord({"mpjpe_mm": 10.0, "num-examples": 5})}),
        metadata=_metadata(1, MessageType.EVALUATE),
    )
    bad = Message(
        RecordDict({"metrics": MetricRecord({"mpjpe_mm": math.nan, "num-examples": 5})}),
        metadata=_metadata(2, MessageType.EVALUATE),
    )
    metrics = strategy.aggregate_evaluate(1, [good, bad])
    assert metrics["mpjpe_mm"] == 10.0


def test_umeda_strategy_validates_with_its_rules():
    keys = [KERNEL]
    agg = DiffGNOAggregator(4, width=16, finetune_steps=1, seed=0)
    umeda = UmedaStrategy(kernel_keys=keys, rank=2, aggregator=agg)
    umeda._global = _global()
    s = RunStrategy(umeda, num_rounds=10, rules=ReplyRules())
    arrays, _ = _aggregate(s, 1, [_reply(1, shift=1.0), _bad(2, "nan"), _bad(3, "shape")])
    assert np.isfinite(arrays["head.b"].numpy()).all()
    np.testing.assert_allclose(arrays["head.b"].numpy(), _global()["head.b"] + 1.0, rtol=1e-6)


INVALID = sorted(set(BAD_KINDS) - {"huge"}) + ["huge"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shifts=st.lists(st.floats(-2, 2, allow_nan=False), min_size=1, max_size=4),
    weights=st.lists(st.integers(1, 50), min_size=4, max_size=4),
    invalid=st.lists(st.sampled_from(INVALID), max_size=5),
    order=st.randoms(use_true_random=False),
)
def test_adding_invalid_replies_never_changes_the_aggregate_of_valid_ones(
    shifts, weights, invalid, order
):
    # Prepare: valid replies from partitions 0..n-1, then invalid ones, shuffled together.
    valid = [
        _reply(10 + i, metrics={"train-loss": s, "num-examples": weights[i]}, shift=s, partition=i)
        for i, s in enumerate(shifts)
    ]
    bad = [_bad(100 + j, kind) for j, kind in enumerate(invalid)]
    mixed = valid + bad
    order.shuffle(mixed)
    # Execute
    clean_arrays, clean_metrics = _aggregate(_fedavg(max_update_norm=1e3), 1, valid)
    arrays, metrics = _aggregate(_fedavg(max_update_norm=1e3), 1, mixed)
    # Assert: bit-identical (valid replies are aggregated in the same, sorted order).
    for key in clean_arrays:
        assert np.array_equal(arrays[key].numpy(), clean_arrays[key].numpy()), key
    assert dict(metrics) == dict(clean_metrics)


def test_noise_norm_bound_holds_an_honest_spdp_upload_and_not_a_scaled_one():
    # Prepare: the real SP-DP mechanism on a real model's update.
    cfg = UmedaConfig.from_run_config(
        {
            "privacy.mechanism": "spdp",
            "privacy.epsilon": 0.5,
            "model.d-model": 16,
            "model.heads": 2,
            "model.features": 8,
            "diffusion.rank": 2,
            "privacy.rank": 2,
        }
    )
    state = build_model(cfg.model, num_actions=8, seed=0).state_dict()
    rules = rules_from_config(cfg, state, kernel_keys(state))
    floats = {k: v for k, v in state.items() if v.is_floating_point()}
    gen = torch.Generator().manual_seed(0)
    delta = {k: torch.randn(v.shape, generator=gen) for k, v in floats.items()}
    bases = {k: signal_basis(state[k], 2) for k in kernel_keys(state)}
    p = cfg.privacy
    sigma = run_calibration(cfg).sigma_sig
    norms = []
    for seed in range(20):
        upload = privatize_update(
            delta,
            kernel_bases=bases,
            mechanism="spdp",
            scope="all",
            clip=p.clip,
            sigma_sig=sigma,
            kappa=p.kappa,
            generator=dp_generator(seed),
        ).delta
        norms.append(math.sqrt(sum(float(v.double().square().sum()) for v in upload.values())))
    # Assert: every honest upload is inside, and well inside (the bound is a tail bound) ...
    assert max(norms) < rules.max_update_norm
    assert rules.max_update_norm < 1.5 * max(norms)
    # ... and the bound is the formula's.
    sizes = {k: v.numel() for k, v in floats.items()}
    std = {k: sigma * (p.kappa if k in bases else 1.0) for k in sizes}
    assert rules.max_update_norm == pytest.approx(noise_norm_bound(p.clip, std, sizes))


def test_rules_from_config_without_privacy_use_the_relative_bound():
    rules = rules_from_config(UmedaConfig(), {"w": np.zeros(3, dtype=np.float32)})
    assert rules.max_update_norm is None and rules.max_relative_update == 1.0
    flat = UmedaConfig.from_run_config({"validation.max-update-norm": 5.0})
    assert rules_from_config(flat, {"w": np.zeros(3)}).max_update_norm == 5.0


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("validation.norm-action", "ignore", "validation.norm-action.*'drop', 'clip'"),
        ("validation.min-valid-replies", 0, "validation.min-valid-replies"),
        ("validation.min-valid-replies", 3, "exceeds min-available-nodes=2"),
        ("validation.max-update-norm", -1.0, "validation.max-update-norm"),
        ("privacy.epsilon", -1.0, "privacy.epsilon"),
        ("privacy.epsilon", math.inf, "privacy.epsilon.*finite"),
        ("lr", math.nan, "'lr'.*finite"),
    ],
)
def test_config_mistakes_name_their_key(key, value, match):
    with pytest.raises(ConfigError, match=match):
        UmedaConfig.from_run_config({key: value})


# Client side: unusable data and a spent budget are error replies, not crashed nodes.


def _client_message(cfg):
    model = build_model(cfg.model, num_actions=8)
    content = RecordDict(
        {"arrays": ArrayRecord(model.state_dict()), "config": ConfigRecord({"server-round": 1})}
    )
    meta = _metadata(0)
    meta.__dict__["_dst_node_id"] = 5
    return Message(content=content, metadata=meta)


def test_client_with_unusable_data_replies_with_an_error(monkeypatch):
    # Prepare: this node's data loader fails (a corrupt file, say).
    run_config = {"model.d-model": 16, "model.heads": 2, "model.features": 8}
    cfg = UmedaConfig.from_run_config(run_config)

    def broken(*_):
        raise OSError("frame042.bin: truncated")

    monkeypatch.setattr(client_app, "_local_data", broken)
    context = Context(
        run_id=1,
        node_id=5,
        node_config={"partition-id": 1, "num-partitions": 3},
        state=RecordDict(),
        run_config=run_config,
    )
    # Execute
    reply = client_app.app(_client_message(cfg), context)
    evaluated = client_app.evaluate_local(_client_message(cfg), context)
    # Assert
    for r in (reply, evaluated):
        assert r.has_error() and r.error.code == DATA_UNUSABLE
        assert "partition 1: cannot load its data: OSError: frame042.bin" in r.error.reason


def test_data_problem_names_empty_and_non_finite_splits():
    cfg = UmedaConfig.from_run_config({"data.samples-per-client": 8})
    from umeda_flwr.data.federation import load_client

    data = load_client(cfg, 0, 2).train
    assert client_app.data_problem(data) is None
    assert client_app.data_problem(data.subset(np.array([], dtype=int))) == "it has no samples"
    key = next(iter(data.inputs))
    data.inputs[key][0].flat[0] = np.nan
    assert client_app.data_problem(data) == f"1 non-finite value(s) in input '{key}'"
