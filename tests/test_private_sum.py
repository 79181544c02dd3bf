"""Noise on the sum: the PrivateSum wrapper (central) and the clients' share (distributed)."""

import logging
import math

import numpy as np
import pytest
import torch
from flwr.app import Array, ArrayRecord, ConfigRecord, MessageType
from flwr.serverapp.strategy import FedAvg, FedProx
from flwr.supercore.task_identity import TaskIdentity

from clients.guard import privatized_state
from strategies import build_strategy
from strategies.private_sum import PrivateSum
from strategies.umeda import UmedaStrategy
from tests.support import LocalGrid
from tests.test_checkpoint import run_config, run_server
from tests.test_umeda_strategy import _reply
from umeda_flwr.aggregation import array_values
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.messages import SUM_CLIENTS
from umeda_flwr.privacy.accounting import run_calibration
from umeda_flwr.privacy.spdp import mean_noise_ratio

KERNEL = "layers.0.attn.value.weight"
BIG = "encoder.w"  # a key with many coordinates, to measure a std on
SIZE = 40_000


@pytest.fixture(autouse=True)
def task_identity():
    """Flower's Message() reads the run and node from the process, as in a ServerApp."""
    saved = (TaskIdentity._run_id, TaskIdentity._node_id, TaskIdentity._task_id)
    TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = 1, 0, 1
    yield
    TaskIdentity._run_id, TaskIdentity._node_id, TaskIdentity._task_id = saved


def _global():
    rng = np.random.default_rng(0)
    return {
        KERNEL: rng.normal(size=(6, 6)).astype(np.float32),
        BIG: rng.normal(size=(SIZE,)).astype(np.float32),
        "tokenizers.lidar.w": rng.normal(size=(SIZE,)).astype(np.float32),
    }


def _record(state):
    return ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()})


def _configured(inner, clients, **kw):
    """A PrivateSum over ``inner`` that has configured one round for ``clients`` nodes."""
    wrapper = PrivateSum(inner, mechanism=kw.pop("mechanism", "central"), **kw)
    grid = LocalGrid({}, clients, lambda m, c: None)
    messages = wrapper.configure_train(1, _record(_global()), ConfigRecord(), grid)
    return wrapper, list(messages)


def _aggregated(wrapper, replies):
    arrays, _ = wrapper.aggregate_train(1, replies)
    return {k: array_values(v).astype(np.float64) for k, v in arrays.items()}


@pytest.mark.parametrize("inner", ["fedavg", "umeda"])
def test_the_sum_of_the_updates_carries_exactly_one_draw_of_sigma(inner):
    # Four clients send the global model back (zero updates); only two trained the LiDAR
    # tokenizer. FedAvg divides every key by 4, UMEDA's modality-aware mean the LiDAR key by
    # 2: either way (mean update) x (clients that count for the key) is the one draw on the sum.
    g = _global()
    sigma = 3.0
    if inner == "fedavg":
        strategy = FedAvg(fraction_train=1.0)
    else:
        strategy = UmedaStrategy(kernel_keys=[KERNEL], kernel_aggregation="fedavg")
    wrapper, messages = _configured(strategy, 4, clip=1.0, sigma=sigma, test_seed=3)
    assert [m.content["config"][SUM_CLIENTS] for m in messages] == [4] * 4
    lidar = {KERNEL, BIG, "tokenizers.lidar.w"}
    trained = [lidar, lidar, {KERNEL, BIG}, {KERNEL, BIG}]
    replies = [_reply(g, t, 10, 1000 + i) for i, t in enumerate(trained)]
    out = _aggregated(wrapper, replies)
    noise_on_sum = (out[BIG] - g[BIG]) * 4
    assert noise_on_sum.std() == pytest.approx(sigma, rel=0.02)
    assert abs(noise_on_sum.mean()) < 5 * sigma / math.sqrt(SIZE)
    lidar_mean = out["tokenizers.lidar.w"] - g["tokenizers.lidar.w"]
    # FedAvg: 2 of 4 replies carry xi/2 each, mean xi/4; UMEDA: mean over the 2, xi/2.
    counted = 4 if inner == "fedavg" else 2
    again = _aggregated(
        _configured(strategy, 4, clip=1.0, sigma=sigma, test_seed=3)[0],
        [_reply(g, t, 10, 1000 + i) for i, t in enumerate(trained)],
    )
    assert np.array_equal(again[BIG], out[BIG])  # a test seed reproduces the noise
    assert (lidar_mean * counted).std() == pytest.approx(sigma, rel=0.02)


def test_central_noise_without_a_test_seed_differs():
    g = _global()
    outs = []
    for _ in range(2):
        wrapper, _ = _configured(FedAvg(), 2, clip=1.0, sigma=1.0)
        outs.append(_aggregated(wrapper, [_reply(g, set(g), 1, 1000 + i) for i in range(2)]))
    assert not np.array_equal(outs[0][BIG], outs[1][BIG])


def test_the_server_clips_again_and_weighs_every_reply_the_same(caplog):
    # One honest client (update norm 0.5) with 1 example, one that skipped its clip (norm 10)
    # with 1000: the mean is (0.5 u + 1.0 v) / 2, not example-weighted, and without noise.
    g = _global()
    u = np.zeros(SIZE)
    u[0] = 1.0
    v = np.zeros(SIZE)
    v[1] = 1.0
    honest, hostile = dict(g), dict(g)
    honest[BIG] = (g[BIG] + 0.5 * u).astype(np.float32)
    hostile[BIG] = (g[BIG] + 10.0 * v).astype(np.float32)
    wrapper, _ = _configured(FedAvg(), 2, clip=1.0, sigma=0.0)
    replies = [_reply(honest, {BIG}, 1, 1000), _reply(hostile, {BIG}, 1000, 1001)]
    with caplog.at_level(logging.WARNING):
        out = _aggregated(wrapper, replies)
    delta = out[BIG] - g[BIG]
    assert delta[0] == pytest.approx(0.25, abs=1e-6)
    assert delta[1] == pytest.approx(0.5, abs=1e-6)
    assert "clipped 1 update" in caplog.text
    # The replies the run logs keep their own metrics; only the inner strategy's copies change.
    assert replies[1].content["metrics"]["num-examples"] == 1000


def test_distributed_clients_add_sigma_over_sqrt_k_and_the_server_adds_nothing():
    cfg = UmedaConfig.from_run_config(run_config(**{"privacy.mechanism": "distributed"}))
    calibration = run_calibration(cfg)
    received = {BIG: torch.zeros(SIZE)}
    local = {BIG: torch.zeros(SIZE)}
    k = 16
    upload = privatized_state(cfg, calibration, received, local, [BIG], (0, 1), clients=k)
    assert float(upload[BIG].std()) == pytest.approx(calibration.sigma_sig / 4, rel=0.02)
    central = UmedaConfig.from_run_config(run_config(**{"privacy.mechanism": "central"}))
    clipped_only = privatized_state(central, calibration, received, local, [BIG], (0, 1))
    assert torch.equal(clipped_only[BIG], received[BIG])
    # The server passes distributed uploads through (uniformly weighted), adding nothing.
    g = _global()
    wrapper, _ = _configured(FedAvg(), 2, mechanism="distributed", clip=1.0, sigma=5.0)
    out = _aggregated(wrapper, [_reply(g, set(g), 1, 1000), _reply(g, set(g), 9, 1001)])
    assert np.allclose(out[BIG], g[BIG])


def test_distributed_noise_shortfall_is_warned_about(caplog):
    g = _global()
    wrapper, _ = _configured(FedAvg(), 4, mechanism="distributed", clip=1.0, sigma=2.0)
    with caplog.at_level(logging.WARNING):
        wrapper.aggregate_train(1, [_reply(g, set(g), 1, 1000 + i) for i in range(3)])
    assert "3 of 4 sampled clients replied" in caplog.text


def test_noise_on_the_sum_ratio_is_the_measured_noise_on_the_mean():
    # K clients, one N(0, (zC)^2) per coordinate on the sum: ||noise on mean|| = z sqrt(D) / K.
    g = torch.Generator().manual_seed(0)
    z, dims, clients = 2.0, 50_000, 10
    measured = float(torch.linalg.vector_norm(torch.randn(dims, generator=g) * z / clients))
    ratio = mean_noise_ratio(noise_multiplier=z, dims=dims, clients=clients, on_sum=True)
    assert measured == pytest.approx(ratio, rel=0.02)
    local = mean_noise_ratio(noise_multiplier=z, dims=dims, clients=clients)
    assert local == pytest.approx(ratio * math.sqrt(clients))


def test_build_strategy_wraps_falls_back_from_diffgno_and_refuses_what_it_cannot_cover(caplog):
    with caplog.at_level(logging.WARNING):
        strategy = build_strategy(
            UmedaConfig.from_run_config(run_config(**{"privacy.mechanism": "central"}))
        )
    assert isinstance(strategy, PrivateSum)
    assert strategy.strategy.kernel_aggregation == "top-r-mean"
    assert "instead of 'diffgno'" in caplog.text
    assert strategy.weighted_by_key == "num-examples"
    assert callable(strategy.state_dict)  # the inner strategy's server state is checkpointed
    fedprox = build_strategy(
        UmedaConfig.from_run_config(
            run_config(strategy="fedprox", **{"privacy.mechanism": "distributed"})
        )
    )
    assert isinstance(fedprox.strategy, FedProx)
    with pytest.raises(ConfigError, match="privacy.mechanism"):
        build_strategy(
            UmedaConfig.from_run_config(
                run_config(strategy="scaffold", **{"privacy.mechanism": "central"})
            )
        )
    with pytest.raises(ConfigError, match="privacy.scope"):
        UmedaConfig.from_run_config(
            run_config(**{"privacy.mechanism": "central", "privacy.scope": "kernel"})
        )


@pytest.mark.parametrize("mechanism", ["central", "distributed"])
def test_a_run_with_noise_on_the_sum_trains_and_accounts(tmp_path, caplog, mechanism):
    config = run_config(
        **{
            "num-server-rounds": 2,
            "output-dir": str(tmp_path),
            "privacy.mechanism": mechanism,
            "privacy.epsilon": 8.0,
            "privacy.test-seed": 4,
        }
    )
    with caplog.at_level(logging.INFO):
        grid = run_server(config, num_nodes=3)
    sent = [m for m in grid.sent if m.metadata.message_type == MessageType.TRAIN]
    assert {int(m.content["config"][SUM_CLIENTS]) for m in sent} == {3}
    assert "one draw on the sum" in caplog.text
    if mechanism == "central":
        assert "central noise of std" in caplog.text
    else:
        assert "without secure aggregation" in caplog.text
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert (run_dir / "results.json").exists()
