"""The node's privacy guard, tried as a hostile server or submitter would (clients/guard.py).

Each test builds the message a hostile party would send and asserts on what comes back to
the server: a refusal, or a reply whose update is covered by the noise. None asserts on log
lines.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict

from clients import client_app
from clients.guard import ledger_path
from strategies import build_strategy
from tests.support import message_metadata
from tests.test_client_app import SMALL
from tests.test_config import pyproject_run_config
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.messages import (
    BUDGET_EXHAUSTED,
    POLICY_REFUSED,
    PRIVATE_ROUTE,
    SCAFFOLD_C,
    SUM_CLIENTS,
    SUM_REPLIED,
    TRAINED_RECORD,
)
from umeda_flwr.nn.model import build_model, kernel_keys
from umeda_flwr.privacy.accounting import run_calibration
from umeda_flwr.privacy.ledger import NodeLedger
from umeda_flwr.privacy.policy import NODE_CONFIG_ENV, NodePolicy

PRIVATE = {"privacy.mechanism": "isotropic", "privacy.epsilon": 2.0}


def _run_config(**overrides):
    return {**pyproject_run_config(), **SMALL, **overrides}


def _message(run_config, server_round=1, message_type="train", config=None, extra=None):
    model = build_model(UmedaConfig.from_run_config(run_config).model, num_actions=len(ACTIONS))
    state = model.state_dict()
    content = RecordDict(
        {
            "arrays": ArrayRecord(state),
            "config": ConfigRecord({"server-round": server_round, **(config or {})}),
            **(extra or {}),
        }
    )
    metadata = message_metadata(server_round, message_type)
    return Message(content=content, metadata=metadata), state


def _context(run_config, partition_id=2, **node):
    return Context(
        run_id=1,
        node_id=5,
        node_config={"partition-id": partition_id, "num-partitions": 6, **node},
        state=RecordDict(),
        run_config=run_config,
    )


def _update(reply, sent):
    state = reply.content["arrays"].to_torch_state_dict()
    trained = [str(k) for k in reply.content[TRAINED_RECORD]["keys"]]
    return {k: state[k] - sent[k] for k in trained}


def _non_kernel_std(update):
    kernels = set(kernel_keys(update))
    return float(torch.cat([v.ravel() for k, v in update.items() if k not in kernels]).std())


@pytest.mark.parametrize(
    "route",
    [
        "train.centralized",
        "train.scaffold",
        "train.local",
        "evaluate",
        "evaluate.local",
        "evaluate.default",  # the same function as "evaluate", spelled out
    ],
)
def test_a_route_dp_does_not_cover_is_refused_under_dp(route):
    # A strategy plugin that asked for isotropic noise at epsilon 2 but retyped its messages:
    # today's train.centralized replies with the clear update.
    run_config = _run_config(**PRIVATE)
    extra = {}
    if route == "train.scaffold":
        model = build_model(UmedaConfig.from_run_config(run_config).model, num_actions=len(ACTIONS))
        zeros = {k: torch.zeros_like(v) for k, v in model.state_dict().items()}
        extra = {SCAFFOLD_C: ArrayRecord(zeros)}
    msg, _ = _message(run_config, message_type=route, config={"union-steps": 2}, extra=extra)
    reply = client_app.app(msg, _context(run_config))
    assert reply.has_error() and not reply.has_content()
    assert reply.error.code == PRIVATE_ROUTE
    assert route.removesuffix(".default") in reply.error.reason


def test_the_plain_train_route_spelled_out_is_privatized():
    run_config = _run_config(**PRIVATE)
    msg, sent = _message(run_config, message_type="train.default")
    reply = client_app.app(msg, _context(run_config))
    assert _non_kernel_std(_update(reply, sent)) == pytest.approx(1.99, rel=0.1)


def test_without_dp_every_route_still_answers():
    run_config = _run_config()
    msg, _ = _message(run_config, message_type="evaluate")
    assert client_app.app(msg, _context(run_config)).has_content()


def test_scaffold_and_the_oracles_under_dp_are_config_errors_before_round_one():
    for strategy in ("scaffold", "centralized", "local"):
        cfg = UmedaConfig.from_run_config(_run_config(strategy=strategy, **PRIVATE))
        with pytest.raises(ConfigError, match="privacy.mechanism"):
            build_strategy(cfg)


def test_a_private_reply_carries_only_the_covered_update_and_constant_metrics():
    run_config = _run_config(**PRIVATE)
    msg, sent = _message(run_config, extra={"junk": ConfigRecord({"x": 1})})
    reply = client_app.app(msg, _context(run_config))
    assert set(reply.content.keys()) == {"arrays", "metrics", TRAINED_RECORD}
    metrics = dict(reply.content["metrics"])
    assert set(metrics) == {"num-examples", "epsilon"}
    assert metrics["num-examples"] == 1
    # The update is noise-dominated: per-round epsilon 2 at C = 1 gives sigma 1.99.
    assert _non_kernel_std(_update(reply, sent)) == pytest.approx(1.99, rel=0.1)


def test_a_huge_noise_share_count_from_the_server_does_not_thin_the_noise():
    # distributed: each client adds sigma / sqrt(K); a server that says K = 10^6 would get
    # 1/1000 of the noise. The node takes K at most the run's planned clients (6 of 6).
    run_config = _run_config(**{**PRIVATE, "privacy.mechanism": "distributed"})
    msg, sent = _message(run_config, config={SUM_CLIENTS: 10**6})
    reply = client_app.app(msg, _context(run_config))
    sigma = run_calibration(UmedaConfig.from_run_config(run_config)).sigma_sig
    assert _non_kernel_std(_update(reply, sent)) == pytest.approx(sigma / math.sqrt(6), rel=0.1)
    # A node whose policy trusts no other share adds the whole sigma itself.
    policy = {"policy.max-noise-shares": 1, "policy.mechanisms": "distributed"}
    run_config = {**run_config, "privacy.calibration": "total"}
    msg, sent = _message(run_config, config={SUM_CLIENTS: 10**6})
    reply = client_app.app(msg, _context(run_config, **policy))
    sigma = run_calibration(UmedaConfig.from_run_config(run_config)).sigma_sig
    assert _non_kernel_std(_update(reply, sent)) == pytest.approx(sigma, rel=0.1)


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"privacy.epsilon": 100.0}, "privacy.epsilon"),
        ({"privacy.test-seed": 3}, "privacy.test-seed"),
        ({"privacy.scope": "kernel", "privacy.mechanism": "spdp"}, "privacy.scope"),
        ({"privacy.mechanism": "none"}, "privacy.mechanism"),
        ({"privacy.mechanism": "central"}, "privacy.mechanism"),
        ({"privacy.calibration": "per-round"}, "privacy.calibration"),
        ({"privacy.delta": 1e-3}, "privacy.delta"),
        ({"attack.kind": "sign-flip"}, "attack.kind"),
    ],
)
def test_a_node_with_a_policy_refuses_a_run_that_asks_for_less(overrides, key):
    run_config = _run_config(**{**PRIVATE, "privacy.calibration": "total", **overrides})
    msg, _ = _message(run_config)
    reply = client_app.app(msg, _context(run_config, **{"policy.max-epsilon": 8.0}))
    assert reply.has_error() and not reply.has_content()
    assert reply.error.code == POLICY_REFUSED
    assert key in reply.error.reason


def test_a_node_with_a_policy_refuses_the_centralized_oracle_even_without_dp():
    run_config = _run_config()
    msg, _ = _message(run_config, message_type="train.centralized", config={"union-steps": 2})
    node = {"policy.mechanisms": "spdp,none"}
    reply = client_app.app(msg, _context(run_config, **node))
    assert reply.has_error() and reply.error.code == POLICY_REFUSED
    assert "train.centralized" in reply.error.reason


def test_a_run_within_the_policy_is_served():
    run_config = _run_config(**{**PRIVATE, "privacy.calibration": "total"})
    msg, _ = _message(run_config)
    reply = client_app.app(msg, _context(run_config, **{"policy.max-epsilon": 8.0}))
    assert reply.has_content()


def test_the_simulation_reads_the_policy_from_the_node_config_file(tmp_path, monkeypatch):
    path = tmp_path / "nodes.toml"
    path.write_text("[partition.2]\npolicy.max-epsilon = 1.0\n")
    monkeypatch.setenv(NODE_CONFIG_ENV, str(path))
    run_config = _run_config(**{**PRIVATE, "privacy.calibration": "total"})
    msg, _ = _message(run_config)
    refused = client_app.app(msg, _context(run_config, partition_id=2))
    assert refused.has_error() and "privacy.epsilon" in refused.error.reason
    assert client_app.app(msg, _context(run_config, partition_id=1)).has_content()


def test_an_unknown_policy_key_is_refused_with_its_name():
    run_config = _run_config(**PRIVATE)
    msg, _ = _message(run_config)
    reply = client_app.app(msg, _context(run_config, **{"policy.max-epsilom": 1.0}))
    assert reply.error.code == POLICY_REFUSED and "policy.max-epsilom" in reply.error.reason


def test_the_ledger_file_survives_a_restart_and_counts_a_dropped_reply(tmp_path):
    # Budget for the whole run with 2 planned releases (fraction 1, 2 rounds).
    run_config = _run_config(**{**PRIVATE, "privacy.calibration": "total"})
    node = {"ledger-dir": str(tmp_path)}
    first = client_app.app(_message(run_config, 1)[0], _context(run_config, **node))
    assert first.has_content()  # ... and the server never receives it (dropped)
    # The SuperNode restarts: a fresh context.state.
    second = client_app.app(_message(run_config, 2)[0], _context(run_config, **node))
    assert second.content["metrics"]["epsilon"] == pytest.approx(2.0, abs=1e-6)
    third = client_app.app(_message(run_config, 3)[0], _context(run_config, **node))
    assert third.has_error() and third.error.code == BUDGET_EXHAUSTED
    ledger = NodeLedger.open(ledger_path(tmp_path, 2))
    assert ledger.count() == 2


def test_a_node_budget_holds_across_runs(tmp_path):
    run_config = _run_config(**{**PRIVATE, "privacy.calibration": "total"})
    node = {"ledger-dir": str(tmp_path), "policy.total-epsilon": 1.8}
    for run in ("run-a", "run-b"):  # a new run (or a server that renames it) starts afresh
        msg, _ = _message(run_config, 1, config={"privacy-ledger-run": run})
        reply = client_app.app(msg, _context(run_config, **node))
        if run == "run-a":
            assert reply.has_content()
    assert reply.has_error() and reply.error.code == BUDGET_EXHAUSTED
    assert "policy.total-epsilon" in reply.error.reason


def test_the_ledger_records_the_weaker_noise_when_fewer_replied(tmp_path):
    run_config = _run_config(**{**PRIVATE, "privacy.mechanism": "distributed"})
    node = {"ledger-dir": str(tmp_path)}
    msg, _ = _message(run_config, 1, config={SUM_CLIENTS: 6})
    client_app.app(msg, _context(run_config, **node))
    # Round 2 tells the node that 3 of the 6 replied in round 1.
    msg, _ = _message(run_config, 2, config={SUM_CLIENTS: 6, SUM_REPLIED: [3]})
    client_app.app(msg, _context(run_config, **node))
    releases = NodeLedger.open(ledger_path(tmp_path, 2)).releases
    z = run_calibration(UmedaConfig.from_run_config(run_config)).noise_multiplier
    assert releases[0].noise_multiplier == pytest.approx(z * math.sqrt(3 / 6))
    assert releases[1].noise_multiplier == pytest.approx(z)


def test_a_corrupt_ledger_file_is_refused_not_overwritten(tmp_path):
    path = ledger_path(tmp_path, 2)
    path.write_text("{not json")
    run_config = _run_config(**PRIVATE)
    context = _context(run_config, **{"ledger-dir": str(tmp_path)})
    reply = client_app.app(_message(run_config)[0], context)
    assert reply.has_error() and "not a privacy ledger" in reply.error.reason
    assert path.read_text() == "{not json"


def test_policy_defaults_trust_no_other_noise_share_and_require_dp():
    policy = NodePolicy()
    assert policy.noise_shares(10**6) == 1
    assert "none" not in policy.mechanisms and "central" not in policy.mechanisms
    assert NodePolicy.from_node_config({"partition-id": 0}) is None
    assert np.isinf(NodePolicy.from_node_config({"policy.max-epsilon": 4}).max_clip)
