"""UmedaStrategy with mock reply messages (no simulation), Flower-test style."""

import numpy as np
import pytest
import torch
from flwr.app import (
    Array,
    ArrayRecord,
    ConfigRecord,
    Message,
    MessageType,
    MetricRecord,
    RecordDict,
)

from strategies.umeda import UmedaStrategy
from tests.support import reply_metadata
from umeda_flwr.aggregation import ServerMomentum, aggregate_kernels, modality_aware_average
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator, project, singular_bases
from umeda_flwr.privacy import spdp

D = 6
KERNELS = ["layers.0.attn.value.weight", "layers.1.attn.value.weight"]


def _global(seed=0):
    rng = np.random.default_rng(seed)
    return {
        KERNELS[0]: rng.normal(size=(D, D)).astype(np.float32),
        KERNELS[1]: rng.normal(size=(D, D)).astype(np.float32),
        "tokenizers.lidar.w": rng.normal(size=(3,)).astype(np.float32),
        "tokenizers.wifi-csi.w": rng.normal(size=(4,)).astype(np.float32),
        "head.b": rng.normal(size=(2,)).astype(np.float32),
    }


def _reply(state, trained, num_examples, node_id):
    content = RecordDict(
        {
            "arrays": ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in state.items()}),
            "metrics": MetricRecord({"train-loss": 1.0, "num-examples": num_examples}),
            "trained": ConfigRecord({"keys": sorted(trained)}),
        }
    )
    return Message(content=content, metadata=reply_metadata(node_id, MessageType.TRAIN))


def _strategy(**kw):
    rank = kw.pop("rank", 2)
    agg = DiffGNOAggregator(len(KERNELS) * rank * rank, width=64, finetune_steps=5, seed=0)
    s = UmedaStrategy(kernel_keys=KERNELS, rank=rank, aggregator=agg, **kw)
    s._global = _global()
    return s


def test_modality_aware_average_is_exact_and_untrained_keys_stay():
    # Prepare
    g = _global()
    a = {k: v + 1.0 for k, v in g.items()}
    b = {k: v + 4.0 for k, v in g.items()}
    trained = [
        set(g) - {"tokenizers.wifi-csi.w"},
        set(g) - {"tokenizers.lidar.w", "tokenizers.wifi-csi.w"},
    ]
    # Execute
    out = modality_aware_average(g, [a, b], trained, [1.0, 3.0])
    # Assert: weighted by examples over the clients that trained the key ...
    np.testing.assert_allclose(out["head.b"], g["head.b"] + (1 * 1 + 3 * 4) / 4, rtol=1e-6)
    # ... only client a trained the LiDAR tokenizer, nobody the Wi-Fi one.
    np.testing.assert_allclose(out["tokenizers.lidar.w"], a["tokenizers.lidar.w"], rtol=1e-6)
    np.testing.assert_array_equal(out["tokenizers.wifi-csi.w"], g["tokenizers.wifi-csi.w"])


def test_aggregate_train_with_fedavg_kernels_matches_modality_aware_mean():
    # Prepare
    s = _strategy(kernel_aggregation="fedavg")
    g = _global()
    a = {k: v + 1.0 for k, v in g.items()}
    b = {k: v + 2.0 for k, v in g.items()}
    replies = [
        _reply(a, set(g) - {"tokenizers.wifi-csi.w"}, 10, 1),
        _reply(b, set(g) - {"tokenizers.wifi-csi.w"}, 30, 2),
    ]
    # Execute
    arrays, metrics = s.aggregate_train(1, replies)
    # Assert
    out = {k: v.numpy() for k, v in arrays.items()}
    np.testing.assert_allclose(out[KERNELS[0]], g[KERNELS[0]] + 1.75, rtol=1e-5)
    np.testing.assert_array_equal(out["tokenizers.wifi-csi.w"], g["tokenizers.wifi-csi.w"])
    assert metrics["train-loss"] == pytest.approx(1.0)


def test_diffgno_consensus_lands_near_the_centre_of_the_clients():
    # Prepare: 12 clients whose kernel updates are centre + small noise, inside the subspace.
    rng = np.random.default_rng(1)
    g = _global()
    rank = 2
    centre = {}
    for k in KERNELS:
        U, W = (t.numpy() for t in singular_bases(torch.as_tensor(g[k]), rank))
        centre[k] = U @ rng.normal(size=(rank, rank)) @ W.T
    clients = []
    for _ in range(12):
        state = {k: v.copy() for k, v in g.items()}
        for k in KERNELS:
            U, W = (t.numpy() for t in singular_bases(torch.as_tensor(g[k]), rank))
            state[k] = g[k] + centre[k] + 0.05 * U @ rng.normal(size=(rank, rank)) @ W.T
        clients.append(state)
    agg = DiffGNOAggregator(len(KERNELS) * rank * rank, width=64, finetune_steps=20, seed=0)
    # Execute
    out = aggregate_kernels(
        {k: g[k] for k in KERNELS},
        [{k: c[k] for k in KERNELS} for c in clients],
        [1.0] * 12,
        aggregator=agg,
        rank=rank,
        residual="drop",
    )
    # Assert: near the centre, much closer than the clients' spread around it.
    for k in KERNELS:
        err = np.linalg.norm(out[k] - g[k] - centre[k])
        spread = np.mean([np.linalg.norm(c[k] - g[k] - centre[k]) for c in clients])
        assert err < spread, (k, err, spread)


def test_layers_never_mix():
    # Prepare: only layer 1's kernel moves; layer 0's consensus must stay put.
    g = _global()
    rank = 2
    clients = []
    rng = np.random.default_rng(2)
    U, W = (t.numpy() for t in singular_bases(torch.as_tensor(g[KERNELS[1]]), rank))
    for _ in range(6):
        c = {k: g[k].copy() for k in KERNELS}
        c[KERNELS[1]] = (
            g[KERNELS[1]] + U @ (np.eye(rank) + 0.01 * rng.normal(size=(rank, rank))) @ W.T
        )
        clients.append(c)
    agg = DiffGNOAggregator(
        len(KERNELS) * rank * rank, width=64, finetune_steps=5, seed=0, consensus="denoise-mean"
    )
    # Execute
    out = aggregate_kernels(
        {k: g[k] for k in KERNELS}, clients, [1.0] * 6, aggregator=agg, rank=rank
    )
    # Assert
    np.testing.assert_allclose(out[KERNELS[0]], g[KERNELS[0]], atol=1e-4)
    moved = project(
        torch.as_tensor(out[KERNELS[1]] - g[KERNELS[1]]),
        *singular_bases(torch.as_tensor(g[KERNELS[1]]), rank),
    )
    np.testing.assert_allclose(moved.numpy(), np.eye(rank).ravel(), atol=0.1)


def test_residual_fedavg_adds_the_out_of_subspace_mean():
    g = _global()
    rank = 2
    U, W = singular_bases(torch.as_tensor(g[KERNELS[0]]), rank)
    # An update orthogonal to the subspace on both sides: invisible to Diff-GNO.
    P = np.eye(D) - U.numpy() @ U.numpy().T
    Q = np.eye(D) - W.numpy() @ W.numpy().T
    ortho = P @ np.random.default_rng(3).normal(size=(D, D)) @ Q
    clients = [{k: g[k] + (ortho if k == KERNELS[0] else 0) for k in KERNELS} for _ in range(3)]
    for residual, expected in (("drop", 0.0), ("fedavg", 1.0)):
        agg = DiffGNOAggregator(len(KERNELS) * rank * rank, width=32, finetune_steps=1, seed=0)
        out = aggregate_kernels(
            {k: g[k] for k in KERNELS},
            clients,
            [1.0] * 3,
            aggregator=agg,
            rank=rank,
            residual=residual,
        )
        np.testing.assert_allclose(out[KERNELS[0]] - g[KERNELS[0]], expected * ortho, atol=1e-4)


def test_spdp_kappa_is_invisible_once_the_server_drops_the_residual():
    # SP-DP noise P Z_sig + (I - P) Z_null with P from the broadcast kernel's top-r left
    # singular vectors: the server's rank-r projection U_r^T (.) W_r removes (I - P) Z_null
    # exactly, so kappa (the scale of Z_null) cannot change the drop-rule aggregate; with
    # the residual kept it enters the mean. Why results/privacy-scale's kappa-1 and kappa-4
    # runs with residual 'drop' end level to float rounding.
    g = _global()
    rank = 2
    rng = np.random.default_rng(4)
    updates = [{k: 0.1 * rng.normal(size=(D, D)) for k in KERNELS} for _ in range(3)]
    bases = {
        k: spdp.signal_basis(torch.as_tensor(g[k], dtype=torch.float64), rank) for k in KERNELS
    }

    def aggregate(kappa, residual):
        gen = torch.Generator().manual_seed(11)
        clients = []
        for update in updates:
            noised = {}
            for k in KERNELS:
                noise = spdp.subspace_noise(
                    (D, D), bases[k], sigma_sig=0.5, kappa=kappa, generator=gen
                )
                noised[k] = (g[k] + update[k] + noise.numpy()).astype(np.float32)
            clients.append(noised)
        mean = {"aggregator": None, "rank": rank, "residual": residual}
        return aggregate_kernels({k: g[k] for k in KERNELS}, clients, [1.0] * 3, **mean)

    dropped_1, dropped_4 = aggregate(1.0, "drop"), aggregate(4.0, "drop")
    kept_1, kept_4 = aggregate(1.0, "fedavg"), aggregate(4.0, "fedavg")
    for k in KERNELS:
        np.testing.assert_allclose(dropped_1[k], dropped_4[k], atol=1e-5)
        # The kept residual carries the null-space noise: kappa 4 moves it by 3 x its
        # kappa-1 part (std 0.5 / sqrt(3) an entry on the mean), far above float error.
        assert np.abs(kept_4[k] - kept_1[k]).max() > 0.1


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="kernel_aggregation"):
        UmedaStrategy(kernel_keys=KERNELS, kernel_aggregation="median")
    with pytest.raises(ValueError, match="residual"):
        UmedaStrategy(kernel_keys=KERNELS, residual="keep")
    with pytest.raises(ValueError, match="kernel_keys"):
        UmedaStrategy(kernel_keys=[])


def test_error_replies_are_skipped_and_the_round_goes_on():
    # Prepare: one client refused (privacy budget spent); two replied.
    from flwr.app import Error

    s = _strategy(kernel_aggregation="fedavg")
    g = _global()
    ok = [_reply({k: v + 1.0 for k, v in g.items()}, set(g), 10, n) for n in (1, 2)]
    refused = Message(
        error=Error(code=9001, reason="privacy budget spent"), metadata=ok[0].metadata
    )
    # Execute
    arrays, _ = s.aggregate_train(1, [ok[0], refused, ok[1]])
    # Assert
    np.testing.assert_allclose(arrays["head.b"].numpy(), g["head.b"] + 1.0, rtol=1e-6)


def _random_clients(g, n, seed):
    rng = np.random.default_rng(seed)
    return [
        {k: (g[k] + rng.normal(size=g[k].shape)).astype(np.float32) for k in KERNELS}
        for _ in range(n)
    ]


def test_top_r_mean_is_the_weighted_mean_projected_by_an_explicit_svd():
    # Prepare: the reference projects the example-weighted mean update onto the global
    # kernel's top-r singular subspaces, with numpy's SVD (not the module's bases).
    g = _global()
    rank, weights = 2, [1.0, 2.0, 5.0]
    clients = _random_clients(g, 3, seed=4)
    w = np.asarray(weights) / sum(weights)
    # Execute
    out = aggregate_kernels(
        {k: g[k] for k in KERNELS}, clients, weights, aggregator=None, rank=rank, eta_s=0.5
    )
    # Assert
    for k in KERNELS:
        U, _, Vt = np.linalg.svd(g[k].astype(np.float64))
        P, Q = U[:, :rank] @ U[:, :rank].T, Vt[:rank].T @ Vt[:rank]
        mean = sum(wi * (c[k] - g[k]) for wi, c in zip(w, clients, strict=True))
        np.testing.assert_allclose(out[k], g[k] + 0.5 * P @ mean @ Q, atol=1e-5)


def test_top_r_mean_plus_the_residual_is_fedavg_on_the_kernels():
    g = _global()
    clients = _random_clients(g, 4, seed=5)
    weights = [3.0, 1.0, 1.0, 2.0]
    out = aggregate_kernels(
        {k: g[k] for k in KERNELS}, clients, weights, aggregator=None, rank=3, residual="fedavg"
    )
    fedavg = modality_aware_average(
        {k: g[k] for k in KERNELS}, clients, [set(KERNELS)] * 4, weights
    )
    for k in KERNELS:
        np.testing.assert_allclose(out[k], fedavg[k], atol=1e-5)


def test_strategy_top_r_mean_never_touches_the_diffusion_model():
    # Prepare
    s = _strategy(kernel_aggregation="top-r-mean")
    before = [p.detach().clone() for p in s.aggregator.model.parameters()]
    g = _global()
    replies = [
        _reply({**g, **c}, set(g), 10, n + 1) for n, c in enumerate(_random_clients(g, 3, 6))
    ]
    # Execute
    arrays, _ = s.aggregate_train(1, replies)
    # Assert: the kernels moved (inside the subspace), the score model did not train.
    assert not np.allclose(arrays[KERNELS[0]].numpy(), g[KERNELS[0]])
    after = list(s.aggregator.model.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_server_momentum_is_fedavgm_on_its_keys_only():
    # Prepare: the Wi-Fi tokenizer stands in for the locator; two rounds of known means.
    beta = 0.5
    key = "tokenizers.wifi-csi.w"
    s = _strategy(kernel_aggregation="fedavg", momentum=ServerMomentum([key], beta))
    g0 = _global()
    everything = set(g0)
    # Execute: round 1, every client moves every key by +2.
    out1, _ = s.aggregate_train(1, [_reply({k: v + 2.0 for k, v in g0.items()}, everything, 5, 1)])
    g1 = {k: v.numpy() for k, v in out1.items()}
    s._global = g1
    # Round 2, the mean moves every key by -1.
    out2, _ = s.aggregate_train(2, [_reply({k: v - 1.0 for k, v in g1.items()}, everything, 5, 1)])
    g2 = {k: v.numpy() for k, v in out2.items()}
    # Assert: by hand, v1 = 2, x1 = x0 + 2; v2 = 0.5 * 2 - 1 = 0, x2 = x1.
    np.testing.assert_allclose(g1[key], g0[key] + 2.0, rtol=1e-6)
    np.testing.assert_allclose(g2[key], g1[key], rtol=1e-6)
    # Every other key is the plain mean.
    np.testing.assert_allclose(g2["head.b"], g1["head.b"] - 1.0, rtol=1e-6)
    np.testing.assert_allclose(g2[KERNELS[1]], g1[KERNELS[1]] - 1.0, rtol=1e-6)


def test_server_momentum_skips_rounds_that_did_not_train_its_keys():
    key = "tokenizers.wifi-csi.w"
    momentum = ServerMomentum([key], 0.9)
    x = {key: np.zeros(4, np.float32), "head.b": np.zeros(2, np.float32)}
    # Round 1 trains the key: velocity 1.
    first = momentum.step(x, {key: np.ones(4, np.float32), "head.b": np.ones(2)}, {key, "head.b"})
    np.testing.assert_allclose(first[key], 1.0)
    # Round 2: nobody trained it, so it stays where the mean left it (= the sent value) ...
    second = momentum.step(first, {key: first[key], "head.b": np.ones(2)}, {"head.b"})
    np.testing.assert_array_equal(second[key], first[key])
    # ... and the velocity is kept: round 3's step adds 0.9 * 1 to its own mean move of 0.
    third = momentum.step(second, {key: second[key], "head.b": np.ones(2)}, {key})
    np.testing.assert_allclose(third[key], 1.9, rtol=1e-6)
    assert third[key].dtype == np.float32


def test_server_momentum_resumes_exactly_from_its_state():
    key = "tokenizers.wifi-csi.w"
    rng = np.random.default_rng(3)
    means = [rng.normal(size=4).astype(np.float32) for _ in range(4)]

    def run(momentum, x, rounds):
        for mean in rounds:
            x = momentum.step({key: x}, {key: mean}, {key})[key]
        return x

    straight = run(ServerMomentum([key], 0.6), np.zeros(4, np.float32), means)
    first = ServerMomentum([key], 0.6)
    halfway = run(first, np.zeros(4, np.float32), means[:2])
    resumed = ServerMomentum([key], 0.6)
    resumed.load_state_dict(first.state_dict())
    np.testing.assert_array_equal(run(resumed, halfway, means[2:]), straight)
    # The strategy saves it beside Diff-GNO's state and restores it.
    s = _strategy(momentum=first)
    t = _strategy(momentum=ServerMomentum([key], 0.6))
    t.load_state_dict(s.state_dict())
    np.testing.assert_array_equal(t.momentum.velocity[key], first.velocity[key])


def test_server_momentum_rejects_bad_settings():
    with pytest.raises(ValueError, match="in \\[0, 1\\)"):
        ServerMomentum(["a"], 1.0)
    with pytest.raises(ValueError, match="at least one key"):
        ServerMomentum([], 0.5)
    with pytest.raises(KeyError, match="missing from the model"):
        ServerMomentum(["nope"], 0.5).step({"a": np.zeros(1)}, {"a": np.zeros(1)}, {"nope"})
