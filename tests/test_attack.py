"""Hostile clients (attack.*): what each kind sends, and that honest ones are untouched."""

import pytest
import torch

from clients import client_app
from clients.attack import flip_labels, twin_partition
from tests.test_client_app import _context, _message, _run_config
from umeda_flwr.config import AttackConfig, ConfigError, UmedaConfig
from umeda_flwr.training import TensorData


def _reply(partition, **attack):
    config = _run_config(**{f"attack.{k}": v for k, v in attack.items()})
    msg, sent = _message(config, 1)
    reply = client_app.app(msg, _context(config, partition_id=partition))
    return reply.content["arrays"].to_torch_state_dict(), sent


def _update(state, sent):
    return {k: state[k].double() - sent[k].double() for k in state}


def test_honest_partitions_are_untouched_and_the_last_ones_are_hostile():
    honest, _ = _reply(0)
    same, _ = _reply(0, kind="sign-flip", clients=2, scale=3.0)
    assert all(torch.equal(honest[k], same[k]) for k in honest)
    attack = AttackConfig(kind="free-rider", clients=2)
    assert [attack.hostile(p, 6) for p in range(6)] == [False] * 4 + [True] * 2
    assert not AttackConfig().hostile(5, 6)


def test_a_sign_flipper_sends_minus_scale_times_its_honest_update():
    honest, sent = _reply(5)
    flipped, _ = _reply(5, kind="sign-flip", clients=1, scale=3.0)
    h, f = _update(honest, sent), _update(flipped, sent)
    assert any(h[k].abs().max() > 0 for k in h)
    for key in h:
        torch.testing.assert_close(f[key], -3.0 * h[key], atol=1e-5, rtol=1e-4)


def test_a_free_rider_sends_the_global_model_back():
    state, sent = _reply(5, kind="free-rider", clients=1)
    assert all(torch.equal(state[k], sent[k]) for k in state)


def test_a_duplicate_pair_sends_the_same_update_from_two_nodes():
    first, _ = _reply(4, kind="duplicate", clients=2)
    second, _ = _reply(5, kind="duplicate", clients=2)
    own, _ = _reply(5)
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert any(not torch.equal(second[k], own[k]) for k in own)
    assert [twin_partition(p, 7, AttackConfig("duplicate", 4)) for p in (3, 4, 5, 6)] == [
        3,
        3,
        5,
        5,
    ]
    with pytest.raises(ConfigError, match="attack.clients"):
        UmedaConfig.from_run_config(
            _run_config(**{"attack.kind": "duplicate", "attack.clients": 1})
        )


def test_a_label_flipper_trains_on_shifted_actions():
    honest, sent = _reply(5)
    flipped, _ = _reply(5, kind="label-flip", clients=1)
    assert any(not torch.equal(honest[k], flipped[k]) for k in honest)
    data = TensorData(batch=None, pose=None, location=None, action=torch.tensor([0, 1, 26]))
    attack = AttackConfig("label-flip", 1)
    assert flip_labels(data, attack, 5, 6, 27).action.tolist() == [13, 14, 12]
    assert flip_labels(data, attack, 4, 6, 27) is data
