"""The ClientApp called directly with hand-built messages (no simulation)."""

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MessageType, RecordDict

from clients import client_app
from tests.support import message_metadata
from tests.test_config import pyproject_run_config
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.messages import BUDGET_EXHAUSTED
from umeda_flwr.nn.model import build_model, kernel_keys, trainable_keys, trained_keys

SMALL = {
    "num-server-rounds": 2,
    "local-steps": 2,
    "batch-size": 8,
    "data.samples-per-client": 24,
    "model.d-model": 16,
    "model.heads": 2,
    "model.features": 8,
    "model.layers": 1,
    "privacy.rank": 4,
}


def _run_config(**overrides):
    return {**pyproject_run_config(), **SMALL, **overrides}


def _message(cfg, server_round):
    model = build_model(UmedaConfig.from_run_config(cfg).model, num_actions=len(ACTIONS))
    content = RecordDict(
        {
            "arrays": ArrayRecord(model.state_dict()),
            "config": ConfigRecord({"server-round": server_round}),
        }
    )
    metadata = message_metadata(server_round, MessageType.TRAIN)
    return Message(content=content, metadata=metadata), model.state_dict()


def _context(run_config, partition_id=2):
    return Context(
        run_id=1,
        node_id=5,
        node_config={"partition-id": partition_id, "num-partitions": 6},
        state=RecordDict(),
        run_config=run_config,
    )


def test_reply_names_trained_keys_and_leaves_the_others_untouched():
    run_config = _run_config()
    msg, sent = _message(run_config, 1)
    reply = client_app.app(msg, _context(run_config, partition_id=0))  # A-wifi
    state = reply.content["arrays"].to_torch_state_dict()
    trained = set(reply.content["trained"]["keys"])
    assert not any(k.startswith("tokenizers.lidar.") for k in trained)
    assert all(torch.equal(state[k], sent[k]) for k in state if k not in trained)
    assert any(not torch.equal(state[k], sent[k]) for k in trained)
    assert reply.content["metrics"]["num-examples"] > 0


@pytest.mark.parametrize("mechanism", ["spdp", "isotropic"])
def test_dp_update_is_clipped_noised_and_reproducible_with_a_test_seed(mechanism):
    run_config = _run_config(**{"privacy.mechanism": mechanism, "privacy.test-seed": 7})
    msg, sent = _message(run_config, 1)
    a = client_app.app(msg, _context(run_config)).content
    b = client_app.app(msg, _context(run_config)).content
    sa, sb = a["arrays"].to_torch_state_dict(), b["arrays"].to_torch_state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    trained = set(a["trained"]["keys"])
    kernels = set(kernel_keys(trained))
    other = torch.cat([(sa[k] - sent[k]).ravel() for k in trained - kernels])
    kernel = torch.cat([(sa[k] - sent[k]).ravel() for k in kernels])
    # Per-round calibration at epsilon 2, C = 1: sigma 1.99 per coordinate, far above C;
    # SP-DP puts kappa = 4 times that on the kernel's null space (rank 4 of 16 is signal).
    assert other.std() == pytest.approx(1.99, rel=0.1)
    expected = 1.99 if mechanism == "isotropic" else 1.99 * np.sqrt((4 + 12 * 16) / 16)
    assert kernel.std() == pytest.approx(expected, rel=0.15)
    assert all(torch.equal(sa[k], sent[k]) for k in sa if k not in trained)
    assert a["metrics"]["epsilon"] > 0


def test_without_a_test_seed_the_noise_differs():
    run_config = _run_config(**{"privacy.mechanism": "spdp"})
    msg, _ = _message(run_config, 1)
    sa = client_app.app(msg, _context(run_config)).content["arrays"].to_torch_state_dict()
    sb = client_app.app(msg, _context(run_config)).content["arrays"].to_torch_state_dict()
    key = kernel_keys(sa)[0]
    assert not torch.equal(sa[key], sb[key])


def test_a_client_whose_budget_is_spent_refuses_with_an_error_reply():
    # Budget for the whole run with ceil(0.5 * 2) = 1 planned release: the second is refused.
    run_config = _run_config(
        **{
            "privacy.mechanism": "spdp",
            "privacy.calibration": "total",
            "fraction-train": 0.5,
        }
    )
    context = _context(run_config)
    first = client_app.app(_message(run_config, 1)[0], context)
    assert first.has_content()
    # One release of a budget of 2 reports 2.00 (RDP's conversion would say 2.17).
    assert first.content["metrics"]["epsilon"] == pytest.approx(2.0, abs=1e-9)
    second = client_app.app(_message(run_config, 2)[0], context)
    assert second.has_error()
    assert second.error.code == BUDGET_EXHAUSTED
    assert "privacy budget spent" in second.error.reason


def test_missing_node_config_is_explained():
    run_config = _run_config()
    msg, _ = _message(run_config, 1)
    context = Context(
        run_id=1, node_id=5, node_config={}, state=RecordDict(), run_config=run_config
    )
    with pytest.raises(ValueError, match="partition-id"):
        client_app.app(msg, context)


def test_evaluate_reports_every_metric():
    run_config = _run_config()
    msg, _ = _message(run_config, 1)
    reply = client_app.evaluate_local(msg, _context(run_config))
    metrics = reply.content["metrics"]
    for key in ("mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm", "num-examples"):
        assert np.isfinite(metrics[key])


@pytest.mark.parametrize("trainable", ["heads", "kernels+heads"])
def test_a_client_trains_and_uploads_only_what_privacy_trainable_names(trainable):
    run_config = _run_config(**{"privacy.trainable": trainable})
    msg, sent = _message(run_config, 1)
    reply = client_app.app(msg, _context(run_config, partition_id=1)).content
    state = reply["arrays"].to_torch_state_dict()
    trained = set(reply["trained"]["keys"])
    model = build_model(UmedaConfig.from_run_config(run_config).model, num_actions=len(ACTIONS))
    assert trained == set(trainable_keys(model, trainable)) & set(
        trained_keys(state, ["lidar", "mmwave"])  # partition 1 is a type-B client
    )
    assert all(torch.equal(state[k], sent[k]) for k in state if k not in trained)
    assert all(not torch.equal(state[k], sent[k]) for k in trained)
    assert ("layers.0.attn.value.weight" in trained) == (trainable == "kernels+heads")
