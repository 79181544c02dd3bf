"""The multi-modal model: shapes, masks, federated key groups, determinism."""

import numpy as np
import pytest
import torch

from umeda_flwr.config import ModelConfig
from umeda_flwr.data.types import MODALITIES
from umeda_flwr.nn.model import (
    LOCATION_UNIT_M,
    SensorBatch,
    build_model,
    feature_seed,
    kernel_keys,
    trained_keys,
)

CFG = ModelConfig(d_model=32, heads=4, layers=2, features=16)


def _batch(b=3, lidar_points=20, modalities=("wifi-csi", "lidar", "mmwave", "depth"), seed=0):
    g = torch.Generator().manual_seed(seed)
    inputs, masks, present = {}, {}, {}
    if "wifi-csi" in modalities:
        inputs["wifi-csi"] = torch.rand(b, 3, 114, 10, generator=g)
    if "lidar" in modalities:
        inputs["lidar"] = torch.randn(b, lidar_points, 3, generator=g)
        masks["lidar"] = torch.ones(b, lidar_points, dtype=torch.bool)
    if "mmwave" in modalities:
        inputs["mmwave"] = torch.randn(b, 8, 5, generator=g)
        masks["mmwave"] = torch.ones(b, 8, dtype=torch.bool)
    if "depth" in modalities:
        inputs["depth"] = torch.rand(b, 48, 64, generator=g)
    for m in inputs:
        present[m] = torch.ones(b, dtype=torch.bool)
    return SensorBatch(inputs=inputs, masks=masks, present=present)


@pytest.mark.parametrize("attention", ["sglt", "lat", "softmax"])
def test_forward_shapes_and_finite_gradients(attention):
    cfg = ModelConfig(d_model=32, heads=4, layers=2, features=16, attention=attention)
    model = build_model(cfg, num_actions=7)
    out = model(_batch())
    assert out.pose.shape == (3, 17, 3)
    assert out.location.shape == (3, 2)
    assert out.action_logits.shape == (3, 7)
    (out.pose.sum() + out.action_logits.sum()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_pose_is_placed_at_the_predicted_location():
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch()
    with torch.no_grad():
        before = model(batch)
        model.location_head[-1].bias += torch.tensor([1.0, -2.0]) / LOCATION_UNIT_M
        after = model(batch)
    shift = after.pose - before.pose
    assert torch.allclose(after.location - before.location, torch.tensor([1.0, -2.0]), atol=1e-5)
    assert torch.allclose(shift[..., 0], torch.ones(3, 17), atol=1e-5)
    assert torch.allclose(shift[..., 1], -2 * torch.ones(3, 17), atol=1e-5)
    assert torch.allclose(shift[..., 2], torch.zeros(3, 17), atol=1e-5)


def test_masked_points_and_missing_streams_change_nothing():
    model = build_model(CFG, num_actions=5).eval()
    base = _batch(modalities=("wifi-csi", "lidar"))
    padded = _batch(modalities=("wifi-csi", "lidar"))
    garbage = torch.randn(3, 7, 3) * 100
    padded.inputs["lidar"] = torch.cat([base.inputs["lidar"], garbage], dim=1)
    padded.masks["lidar"] = torch.cat(
        [base.masks["lidar"], torch.zeros(3, 7, dtype=torch.bool)], dim=1
    )
    with torch.no_grad():
        a, b = model(base), model(padded)
    assert torch.allclose(a.pose, b.pose, atol=1e-5)

    # A stream flagged missing is ignored whatever its content.
    missing = _batch(modalities=("wifi-csi", "lidar"))
    missing.present["wifi-csi"] = torch.zeros(3, dtype=torch.bool)
    only_lidar = _batch(modalities=("lidar",))
    only_lidar.inputs["lidar"] = missing.inputs["lidar"]
    with torch.no_grad():
        c, d = model(missing), model(only_lidar)
    assert not torch.allclose(a.pose, c.pose)
    # The modality embedding is still added to masked tokens, but they are never attended.
    assert torch.allclose(c.pose, d.pose, atol=1e-5)


def test_key_groups():
    keys = list(build_model(CFG, num_actions=5).state_dict())
    assert kernel_keys(keys) == ["layers.0.attn.value.weight", "layers.1.attn.value.weight"]
    wifi = set(trained_keys(keys, ["wifi-csi"]))
    assert any(k.startswith("tokenizers.wifi-csi.") for k in wifi)
    assert not any(k.startswith("tokenizers.lidar.") for k in wifi)
    assert "modality_embedding.lidar" not in wifi and "modality_embedding.wifi-csi" in wifi
    assert set(kernel_keys(keys)) <= wifi
    assert set(trained_keys(keys, MODALITIES)) == set(keys)


def test_random_features_are_not_parameters_and_follow_the_seed():
    model = build_model(CFG, num_actions=5, seed=3)
    assert not any("projection" in k or "feature" in k for k in model.state_dict())
    batch = _batch()
    with torch.no_grad():
        model.redraw_features(1)
        a = model(batch).pose
        model.redraw_features(2)
        b = model(batch).pose
        model.redraw_features(1)
        c = model(batch).pose
    assert not torch.allclose(a, b) and torch.equal(a, c)


def test_build_model_is_a_pure_function_of_the_seed():
    a = build_model(CFG, num_actions=5, seed=7).state_dict()
    b = build_model(CFG, num_actions=5, seed=7).state_dict()
    c = build_model(CFG, num_actions=5, seed=8).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_feature_seed_modes():
    assert feature_seed(5, "fixed", 1) == feature_seed(5, "fixed", 9) == 5
    rounds = {feature_seed(5, "per-round", r) for r in range(1, 6)}
    assert len(rounds) == 5
    assert feature_seed(5, "per-round", 3) == feature_seed(5, "per-round", 3)
    with pytest.raises(ValueError):
        feature_seed(5, "sometimes", 1)


def test_state_is_plain_float32_numpy_friendly():
    state = build_model(CFG, num_actions=5).state_dict()
    assert all(v.dtype == torch.float32 for v in state.values())
    assert all(np.isfinite(v.numpy()).all() for v in state.values())
