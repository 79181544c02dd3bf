"""Compact uploads: only the trained keys, SGLT kernels as rank-r spectral coefficients."""

import json
import logging

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, ConfigRecord, RecordDict
from flwr.serverapp.strategy import FedAvg

from clients import client_app
from strategies import build_strategy
from strategies.private_sum import PrivateSum
from strategies.upload import CompactUpload
from strategies.validation import ReplyRules, ReplyValidator
from tests.support import LocalGrid
from tests.test_checkpoint import run_config, run_server
from tests.test_private_sum import task_identity  # noqa: F401 - autouse: a ServerApp process
from tests.test_umeda_strategy import _reply
from umeda_flwr.aggregation import aggregate_kernels, array_values
from umeda_flwr.config import ConfigError, UmedaConfig
from umeda_flwr.data.federation import num_actions
from umeda_flwr.messages import UPLOAD_BASES, UPLOAD_RECORD
from umeda_flwr.nn.model import build_model
from umeda_flwr.server_app import noised_dims
from umeda_flwr.upload import UploadLayout, layout_of, run_layout

KERNEL = "layers.0.attn.value.weight"
OTHER = "pose_head.2.weight"
FROZEN = "tokenizers.lidar.w"
RANK = 3


def _states(seed=0, clients=1):
    rng = np.random.default_rng(seed)
    shapes = {KERNEL: (8, 8), OTHER: (5, 4), FROZEN: (7,)}
    glob = {k: rng.normal(size=s).astype(np.float32) for k, s in shapes.items()}
    local = [
        {k: (v + 0.1 * rng.normal(size=v.shape)).astype(np.float32) for k, v in glob.items()}
        for _ in range(clients)
    ]
    return glob, local


def _layout(glob):
    return UploadLayout.build(glob, [KERNEL, OTHER], spectral=[KERNEL], rank=RANK)


def _projector(matrix, rank, side):
    """Orthogonal projector onto the top-``rank`` left or right singular space (numpy SVD)."""
    u, _, vh = np.linalg.svd(matrix.astype(np.float64))
    basis = u[:, :rank] if side == "left" else vh[:rank].T
    return basis @ basis.T


def test_round_trip_keeps_the_kernels_top_r_part_and_every_sent_key_exactly():
    glob, (local,) = _states()
    layout = _layout(glob)
    upload = layout.encode(glob, local)
    assert set(upload) == {KERNEL, OTHER}  # the frozen key is not sent
    assert upload[KERNEL].shape == (RANK, RANK) and upload[KERNEL].dtype == np.float32
    np.testing.assert_array_equal(upload[OTHER], local[OTHER])
    full = layout.decode(glob, upload)
    np.testing.assert_array_equal(full[FROZEN], glob[FROZEN])
    np.testing.assert_array_equal(full[OTHER], local[OTHER])
    # The kernel comes back as theta + P_U (M - theta) P_W, with the projectors taken from an
    # independent SVD (sign-free, unlike the bases themselves).
    delta = local[KERNEL].astype(np.float64) - glob[KERNEL]
    left, right = _projector(glob[KERNEL], RANK, "left"), _projector(glob[KERNEL], RANK, "right")
    np.testing.assert_allclose(full[KERNEL], glob[KERNEL] + left @ delta @ right, atol=1e-5)
    # The coefficients' norm is that of the projected update: what the client clips.
    np.testing.assert_allclose(
        np.linalg.norm(upload[KERNEL]), np.linalg.norm(left @ delta @ right), rtol=1e-5
    )


def test_reference_is_zero_for_coefficients_and_decodes_to_the_global_model():
    glob, _ = _states()
    layout = _layout(glob)
    reference = layout.reference(glob)
    np.testing.assert_array_equal(reference[KERNEL], np.zeros((RANK, RANK), np.float32))
    assert set(reference) == {KERNEL, OTHER}
    np.testing.assert_array_equal(reference[OTHER], glob[OTHER])
    decoded = layout.decode(glob, reference)
    assert all(np.array_equal(decoded[k], glob[k]) for k in glob)
    assert not layout.encode(glob, glob)[KERNEL].any()


def test_the_server_aggregates_decoded_kernels_as_it_aggregates_the_full_ones():
    # Diff-GNO's top-r-mean projects each client's kernel update onto the global bases: a
    # spectral upload is exactly what that keeps, so the aggregate is the same.
    glob, local = _states(clients=4)
    layout = _layout(glob)
    decoded = [layout.decode(glob, layout.encode(glob, state)) for state in local]
    weights = [1.0, 2.0, 3.0, 4.0]

    def aggregated(states):
        return aggregate_kernels(
            {KERNEL: glob[KERNEL]},
            [{KERNEL: s[KERNEL]} for s in states],
            weights,
            aggregator=None,
            rank=RANK,
        )[KERNEL]

    np.testing.assert_allclose(aggregated(decoded), aggregated(local), atol=1e-5)


def test_records_round_trip_and_an_incomplete_layout_is_refused():
    glob, _ = _states()
    layout = _layout(glob)
    config, arrays = layout.to_records()
    content = RecordDict(
        {
            UPLOAD_RECORD: ConfigRecord(config),
            UPLOAD_BASES: ArrayRecord({k: Array(v) for k, v in arrays.items()}),
        }
    )
    again = layout_of(content)
    assert again.keys == layout.keys
    for key, (u, w) in layout.bases.items():
        np.testing.assert_array_equal(again.bases[key][0], u)
        np.testing.assert_array_equal(again.bases[key][1], w)
    assert layout_of(RecordDict()) is None
    del content[UPLOAD_BASES]
    with pytest.raises(ValueError, match="incomplete upload layout"):
        layout_of(content)
    with pytest.raises(ValueError, match="not among the layout's keys"):
        UploadLayout((OTHER,), dict(layout.bases))


def _default_model(**overrides):
    cfg = UmedaConfig.from_run_config(run_config(**overrides) | _default_model_keys())
    return cfg, build_model(cfg.model, num_actions=num_actions(cfg))


def _default_model_keys():
    # The default model (pyproject.toml), not the tests' tiny one.
    return {
        "model.d-model": 64,
        "model.heads": 4,
        "model.layers": 2,
        "model.features": 32,
        "diffusion.rank": 8,
        "privacy.rank": 8,
    }


@pytest.mark.parametrize(
    ("trainable", "upload", "coordinates"),
    [
        # 202,309 coordinates in all; each 64 x 64 kernel block (two) sends 8 x 8 instead.
        ("all", "spectral", 202_309 - 2 * (64 * 64 - 8 * 8)),
        ("heads", "full", 8_773),
        ("kernels+heads", "full", 8_773 + 2 * 64 * 64),
        ("kernels+heads", "spectral", 8_773 + 2 * 8 * 8),
    ],
)
def test_the_default_models_upload_sizes(trainable, upload, coordinates):
    cfg, model = _default_model(**{"privacy.trainable": trainable, "privacy.upload": upload})
    layout = run_layout(cfg, model)
    state = {k: v.numpy() for k, v in model.state_dict().items()}
    assert sum(v.size for v in layout.reference(state).values()) == coordinates
    assert noised_dims(cfg, model) == coordinates


def test_the_whole_state_needs_no_layout():
    cfg, model = _default_model()
    assert run_layout(cfg, model) is None
    assert sum(p.numel() for p in model.parameters()) == 202_309


def test_invalid_combinations_are_refused():
    with pytest.raises(ConfigError, match="privacy.upload"):
        UmedaConfig.from_run_config(run_config(**{"privacy.upload": "zip"}))
    for bad in (
        {"privacy.trainable": "heads"},
        {"privacy.mechanism": "spdp"},
        {"privacy.mechanism": "isotropic", "privacy.scope": "kernel"},
    ):
        with pytest.raises(ConfigError, match="privacy.upload"):
            UmedaConfig.from_run_config(run_config(**{"privacy.upload": "spectral", **bad}))
    with pytest.raises(ConfigError, match="aggregation.residual"):
        UmedaConfig.from_run_config(
            run_config(**{"privacy.upload": "spectral", "aggregation.residual": "fedavg"})
        )
    with pytest.raises(ConfigError, match="strategy 'scaffold'"):
        build_strategy(
            UmedaConfig.from_run_config(
                run_config(strategy="scaffold", **{"privacy.upload": "spectral"})
            )
        )


def test_build_strategy_stacks_private_sum_over_the_compact_upload():
    config = run_config(
        **{
            "privacy.upload": "spectral",
            "privacy.trainable": "kernels+heads",
            "privacy.mechanism": "central",
        }
    )
    strategy = build_strategy(UmedaConfig.from_run_config(config))
    assert isinstance(strategy, PrivateSum) and isinstance(strategy.strategy, CompactUpload)
    assert set(strategy.strategy.spectral) == {KERNEL}


def _client_reply(config):
    """The ClientApp's reply to a train message of a CompactUpload around FedAvg."""
    cfg = UmedaConfig.from_run_config(config)
    model = build_model(cfg.model, num_actions=num_actions(cfg))
    state = model.state_dict()
    layout = run_layout(cfg, model)
    wrapper = CompactUpload(
        FedAvg(fraction_train=1.0, min_available_nodes=1, min_train_nodes=1),
        keys=layout.keys,
        spectral=tuple(layout.bases),
        rank=cfg.diffusion.rank,
    )
    grid = LocalGrid(config, 1, client_app.app)
    (message,) = wrapper.configure_train(1, ArrayRecord(state), ConfigRecord({}), grid)
    (reply,) = grid.send_and_receive([message])
    return wrapper, reply, state


@pytest.mark.parametrize("mechanism", ["none", "central", "isotropic"])
def test_a_client_sends_the_layout_and_the_server_decodes_it(mechanism):
    config = run_config(
        **{
            "privacy.upload": "spectral",
            "privacy.trainable": "kernels+heads",
            "privacy.mechanism": mechanism,
            "privacy.test-seed": 3,
            "privacy.clip": 0.05,
        }
    )
    wrapper, reply, state = _client_reply(config)
    sent = {k: array_values(v) for k, v in reply.content["arrays"].items()}
    layout = wrapper._layout
    assert tuple(sent) == layout.keys
    assert sent[KERNEL].shape == (2, 2)  # the tests' tiny model: 16 x 16 kernels, rank 2
    reference = layout.reference({k: v.numpy() for k, v in state.items()})
    norm = np.sqrt(sum(np.sum((sent[k] - reference[k]) ** 2) for k in sent))
    if mechanism == "central":  # clipped, not noised: the clip holds on what is sent
        assert 0 < norm <= 0.05 * 1.001
    decoded = wrapper._decoded(reply).content["arrays"]  # what the inner strategy sees
    full = {k: array_values(v) for k, v in decoded.items()}
    assert set(full) == set(state)
    frozen = [k for k in state if k not in layout.keys]
    assert frozen and all(np.array_equal(full[k], state[k].numpy()) for k in frozen)
    np.testing.assert_allclose(
        full[KERNEL], layout.kernel(KERNEL, state[KERNEL].numpy(), sent[KERNEL]), atol=0
    )


def test_a_spectral_run_trains_and_sends_fewer_bytes(tmp_path, caplog):
    def run(name, **extra):
        config = run_config(
            **{"num-server-rounds": 2, "output-dir": str(tmp_path), "run-name": name, **extra}
        )
        run_server(config, num_nodes=3)
        return json.loads((tmp_path / name / "results.json").read_text())

    central = {"privacy.trainable": "kernels+heads", "privacy.mechanism": "central"}
    with caplog.at_level(logging.INFO):
        full = run("full", **central)
        small = run("spectral", **central, **{"privacy.upload": "spectral"})
    assert "rank-2 spectral coefficients" in caplog.text
    # 3 clients a round, one 16 x 16 kernel block sent as 2 x 2 float32 coefficients.
    saved = 3 * (16 * 16 - 2 * 2) * 4
    for compact_round, full_round in zip(small["rounds"][1:], full["rounds"][1:], strict=True):
        assert full_round["bytes_up"] - compact_round["bytes_up"] == saved
    first, last = small["rounds"][0], small["rounds"][-1]
    assert last["mpjpe_mm"] != first["mpjpe_mm"]  # the decoded updates reached the model
    assert np.isfinite(last["mpjpe_mm"])


def test_validation_and_central_noise_act_on_what_is_sent():
    glob, local = _states(clients=3)
    compact = CompactUpload(
        FedAvg(fraction_train=1.0, min_available_nodes=1, min_train_nodes=1),
        keys=(KERNEL, OTHER),
        spectral=(KERNEL,),
        rank=RANK,
    )
    wrapper = PrivateSum(compact, mechanism="central", clip=10.0, sigma=0.5, test_seed=1)
    grid = LocalGrid({}, 4, lambda m, c: None)
    record = ArrayRecord({k: Array(v) for k, v in glob.items()})
    messages = list(wrapper.configure_train(1, record, ConfigRecord(), grid))
    validator = ReplyValidator(ReplyRules(max_update_norm=10.0))
    validator.expect("train", messages)
    layout = compact._layout
    nodes = [m.metadata.dst_node_id for m in messages]
    replies = [
        _reply(layout.encode(glob, state), {KERNEL, OTHER}, 10, node)
        for state, node in zip(local, nodes, strict=False)
    ]
    whole = _reply(dict(local[0]), {KERNEL, OTHER}, 10, nodes[3])  # not in the layout
    kept = validator.filter(1, "train", [*replies, whole])
    assert [d.kind for d in validator.drops] == ["malformed"]
    assert "unexpected array(s) 'tokenizers.lidar.w'" in validator.drops[0].reason
    arrays, _ = wrapper.aggregate_train(1, kept)
    kernel = array_values(arrays[KERNEL]).astype(np.float64)
    # Without noise the mean would be theta + U mean(c) W^T; the noise on the mean is
    # U (xi / 3) W^T: it lies in the sent subspace, nothing of it outside.
    mean_c = np.mean([layout.encode(glob, s)[KERNEL] for s in local], axis=0)
    noise = kernel - layout.kernel(KERNEL, glob[KERNEL], mean_c)
    left, right = _projector(glob[KERNEL], RANK, "left"), _projector(glob[KERNEL], RANK, "right")
    assert np.linalg.norm(noise) > 0.05
    np.testing.assert_allclose(left @ noise @ right, noise, atol=1e-5)
    # (FedAvg's float mean of three equal values may move the last bit.)
    np.testing.assert_allclose(array_values(arrays[FROZEN]), glob[FROZEN], rtol=1e-6)
