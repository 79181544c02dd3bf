"""The multi-modal model: shapes, masks, federated key groups, determinism."""

import numpy as np
import pytest
import torch

from umeda_flwr.config import ModelConfig
from umeda_flwr.data.sensors import SCENES
from umeda_flwr.data.synthetic import wifi_frame
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS
from umeda_flwr.nn.model import (
    HEADS,
    LOCATION_UNIT_M,
    OFFSET_UNIT_M,
    SensorBatch,
    build_model,
    feature_seed,
    frame_to_scene,
    kernel_keys,
    trainable_keys,
    trained_keys,
)
from umeda_flwr.nn.tokenizers import ROI_RADIUS_M, PointTokenizer, cloud_centre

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


def _shift_head(model, head, delta):
    module = getattr(model, head)
    with torch.no_grad():
        (module.mlp if head == "wifi_locator" else module)[-1].bias += delta


@pytest.mark.parametrize(
    ("modalities", "head", "unit"),
    [
        (("wifi-csi",), "wifi_locator", LOCATION_UNIT_M),
        (("depth",), "location_head", LOCATION_UNIT_M),
        (("lidar",), "offset_head", OFFSET_UNIT_M),
    ],
)
def test_pose_is_placed_at_the_predicted_location(modalities, head, unit):
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch(modalities=modalities)
    with torch.no_grad():
        before = model(batch)
        _shift_head(model, head, torch.tensor([1.0, -2.0]) / unit)
        after = model(batch)
    shift = after.pose - before.pose
    assert torch.allclose(after.location - before.location, torch.tensor([1.0, -2.0]), atol=1e-5)
    assert torch.allclose(shift[..., 0], torch.ones(3, 17), atol=1e-5)
    assert torch.allclose(shift[..., 1], -2 * torch.ones(3, 17), atol=1e-5)
    assert torch.allclose(shift[..., 2], torch.zeros(3, 17), atol=1e-5)


def test_a_point_cloud_locates_at_its_median_plus_the_offset():
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch(modalities=("wifi-csi", "lidar"))
    with torch.no_grad():
        offset = OFFSET_UNIT_M * model.offset_head(_features(model, batch))
        out = model(batch)
        # Neither the Wi-Fi locator nor the absolute head matters where a cloud anchors the
        # sample; the locator's estimate is still returned there, for its auxiliary loss.
        _shift_head(model, "wifi_locator", torch.tensor([5.0, 5.0]) / LOCATION_UNIT_M)
        _shift_head(model, "location_head", torch.tensor([5.0, 5.0]))
        same = model(batch)
    median = batch.inputs["lidar"][..., :2].median(dim=1).values
    assert torch.allclose(out.location, median + offset, atol=1e-5)
    assert torch.equal(out.location, same.location)
    assert torch.equal(out.wifi_rows, torch.ones(3, dtype=torch.bool))
    assert torch.allclose(same.wifi_location - out.wifi_location, torch.tensor([5.0, 5.0]))


def test_wifi_locates_where_no_cloud_does_and_learns_everywhere():
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch(modalities=("wifi-csi", "lidar"))
    # Row 0 lost its LiDAR stream: the Wi-Fi locator places it; rows 1, 2 have a cloud.
    batch.present["lidar"] = torch.tensor([False, True, True])
    with torch.no_grad():
        out = model(batch)
        wifi = LOCATION_UNIT_M * model.wifi_locator(batch.inputs["wifi-csi"])
    assert torch.allclose(out.location[0], wifi[0], atol=1e-6)
    assert torch.equal(out.wifi_rows, torch.tensor([False, True, True]))
    # Without an auxiliary row (Wi-Fi only) the output carries none.
    assert model(_batch(modalities=("wifi-csi",))).wifi_rows is None


def test_the_wifi_locator_reads_log_amplitude_without_the_gain():
    from umeda_flwr.nn.tokenizers import CsiLocator

    locator = CsiLocator().eval()
    csi = torch.rand(2, 3, 114, 10, generator=torch.Generator().manual_seed(0)) + 0.1
    with torch.no_grad():
        a, b = locator(csi), locator(7.0 * csi)
        # Zeros (a min-max normalized frame's minimum) stay finite.
        c = locator(torch.cat([torch.zeros(1, 3, 114, 10), csi[:1]]))
    assert torch.allclose(a, b, atol=1e-5)
    assert torch.isfinite(c).all()


def _features(model, batch):
    """The heads' input, re-derived through a forward hook."""
    seen = {}
    handle = model.pose_head.register_forward_hook(lambda m, args, out: seen.update(x=args[0]))
    model(batch)
    handle.remove()
    return seen["x"]


def test_cloud_centre_is_the_median_of_the_real_points():
    points = torch.tensor([[[0.0, 0.0, 1], [1, 2, 1], [2, 4, 1], [90, 90, 1], [50, 50, 1]]])
    mask = torch.tensor([[True, True, True, False, True]])
    centre, valid = cloud_centre(points, mask)
    # Real x: 0, 1, 2, 50 and y: 0, 2, 4, 50; torch's median takes the lower middle.
    assert torch.equal(centre, torch.tensor([[1.0, 2.0]])) and bool(valid[0])
    centre, valid = cloud_centre(points, torch.zeros(1, 5, dtype=torch.bool))
    assert torch.equal(centre, torch.zeros(1, 2)) and not bool(valid[0])


def test_point_tokens_ignore_point_order_and_points_outside_the_roi():
    tokenizer = PointTokenizer(16, modality="lidar", group=4).eval()
    g = torch.Generator().manual_seed(1)
    points = torch.rand(2, 12, 3, generator=g)
    mask = torch.ones(2, 12, dtype=torch.bool)
    centre = torch.zeros(2, 2)
    with torch.no_grad():
        a, ma = tokenizer(points, mask, centre)
        perm = torch.randperm(12, generator=g)
        b, mb = tokenizer(points[:, perm], mask[:, perm], centre)
        far = torch.cat([points, torch.tensor([[[ROI_RADIUS_M + 0.5, 0.0, 0.5]]] * 2)], dim=1)
        c, mc = tokenizer(far, torch.ones(2, 13, dtype=torch.bool), centre)
    assert torch.allclose(a, b, atol=1e-6) and torch.equal(ma, mb)
    # The far point drops out; the 12 others fill the same three groups of four, and the
    # fourth group, empty in every sample, is not a token.
    assert torch.allclose(c, a, atol=1e-6) and torch.equal(mc, ma) and mc.shape == (2, 3)


def test_point_tokens_end_at_the_last_group_some_sample_fills():
    tokenizer = PointTokenizer(16, modality="lidar", group=2).eval()
    points = torch.rand(3, 10, 3, generator=torch.Generator().manual_seed(2))
    mask = torch.zeros(3, 10, dtype=torch.bool)
    mask[0, :3], mask[1, 4:9] = True, True  # 3 and 5 real points; sample 2 has none
    with torch.no_grad():
        tokens, token_mask = tokenizer(points, mask, torch.zeros(3, 2))
        alone = [tokenizer(points[i : i + 1], mask[i : i + 1], torch.zeros(1, 2)) for i in (0, 1)]
        empty, empty_mask = tokenizer(points[2:], mask[2:], torch.zeros(1, 2))
    # Five points fill three groups of two: the batch has three tokens of the five slots.
    assert token_mask.tolist() == [[True, True, False], [True, True, True], [False] * 3]
    for i, (t, m) in enumerate(alone):
        width = m.shape[1]
        assert torch.equal(m[0], token_mask[i, :width])
        assert torch.allclose(t[0], tokens[i, :width], atol=1e-6)
        assert not tokens[i, width:].any()
    assert not tokens[2].any()
    assert empty.shape == (1, 1, 16) and not empty_mask.any() and not empty.any()


def test_point_groups_are_height_slices():
    tokenizer = PointTokenizer(8, modality="lidar", group=2).eval()
    z = torch.tensor([0.9, 0.1, 0.5, 0.2, 1.0, 0.6])
    points = torch.stack([torch.zeros(6), torch.zeros(6), z], dim=-1).unsqueeze(0)
    pooled = {}
    handle = tokenizer.pool_proj.register_forward_hook(
        lambda m, args, out: pooled.update(x=args[0])
    )
    with torch.no_grad():
        tokenizer(points, torch.ones(1, 6, dtype=torch.bool), torch.zeros(1, 2))
    handle.remove()
    features = tokenizer.mlp(points / tokenizer.scale)[0]
    order = z.argsort()
    expected = torch.stack([features[order[i : i + 2]].amax(0) for i in (0, 2, 4)])
    assert torch.allclose(pooled["x"][0], expected, atol=1e-6)


def test_point_tokens_cap_a_dense_cloud_with_fatter_slices():
    tokenizer = PointTokenizer(8, modality="lidar", group=2, max_tokens=4).eval()
    assert [tokenizer.group_size(p) for p in (6, 8, 9, 20, 21)] == [2, 2, 3, 5, 6]
    z = torch.linspace(0.1, 1.7, 20)[torch.randperm(20, generator=torch.Generator().manual_seed(0))]
    points = torch.stack([torch.zeros(20), torch.zeros(20), z], dim=-1).unsqueeze(0)
    pooled = {}
    handle = tokenizer.pool_proj.register_forward_hook(
        lambda m, args, out: pooled.update(x=args[0])
    )
    with torch.no_grad():
        tokens, mask = tokenizer(points, torch.ones(1, 20, dtype=torch.bool), torch.zeros(1, 2))
        dense = pooled.pop("x")[0]
        sparse, sparse_mask = tokenizer(points[:, :6], torch.ones(1, 6, dtype=torch.bool))
        features = tokenizer.mlp(points / tokenizer.scale)[0]
    handle.remove()
    assert tokens.shape == (1, 4, 8) and mask.all()
    assert sparse.shape == (1, 3, 8) and sparse_mask.all()  # under the cap: groups of 2
    # Four height slices of five points each, max-pooled.
    order = z.argsort()
    expected = torch.stack([features[order[i : i + 5]].amax(0) for i in range(0, 20, 5)])
    assert torch.allclose(dense, expected, atol=1e-6)
    with pytest.raises(ValueError, match="max_tokens"):
        PointTokenizer(8, modality="lidar", max_tokens=-1)
    # The run config's model.point-tokens reaches every point tokenizer (default: no cap).
    capped = build_model(
        ModelConfig(d_model=16, heads=2, features=4, point_tokens=4), num_actions=3
    )
    assert [capped.tokenizers[m].group_size(512) for m in ("lidar", "mmwave")] == [128, 128]
    assert build_model(CFG, num_actions=3).tokenizers["lidar"].group_size(512) == 8
    with pytest.raises(ValueError, match="model.point-tokens"):
        ModelConfig(point_tokens=-1)


def test_wifi_frame_maps_to_the_scene():
    frame = torch.tensor([[2.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    local = torch.tensor([[1.0, 0.5], [1.0, 0.5]])
    out = frame_to_scene(local, frame)
    # Origin (2, 2), first axis +x (normalized), second +y; a zero frame is the identity.
    assert torch.allclose(out, torch.tensor([[3.0, 2.5], [1.0, 0.5]]))
    turned = frame_to_scene(local[:1], torch.tensor([[1.0, 2.0, 0.0, 1.0]]))
    assert torch.allclose(turned, torch.tensor([[0.5, 3.0]]))


def test_wifi_location_follows_the_frame():
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch(modalities=("wifi-csi",))
    with torch.no_grad():
        free = model(batch).location
        batch.wifi_frame = torch.tensor([[3.0, 4.0, 1.0, 0.0]] * 3)
        placed = model(batch).location
    assert torch.allclose(placed, free + torch.tensor([3.0, 4.0]), atol=1e-5)


def test_simulated_wifi_frame_is_the_walkable_areas_centre_facing_the_transmitter():
    room = SCENES["E01"]
    frame = wifi_frame(room, 3)
    assert frame.shape == (3, 4) and np.allclose(frame[0], frame[2])
    centre = 0.5 * (np.asarray(room.walk_min) + np.asarray(room.walk_max))
    np.testing.assert_allclose(frame[0, :2], centre, rtol=1e-6)
    rx = np.asarray(room.wifi_rx)[:, :2].mean(0)
    towards = np.asarray(room.wifi_tx[:2]) - rx
    np.testing.assert_allclose(frame[0, 2:], towards / np.linalg.norm(towards), rtol=1e-5)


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
    # Location heads: the offset head and the locator only where a client's samples run them.
    lidar = set(trained_keys(keys, ["lidar", "mmwave"]))
    assert any(k.startswith("offset_head.") for k in lidar)
    assert not any(k.startswith("offset_head.") for k in wifi)
    assert any(k.startswith("wifi_locator.") for k in wifi)
    assert not any(k.startswith("wifi_locator.") for k in lidar)
    # The absolute head everywhere: every located sample fits it (on detached features).
    mixed = set(trained_keys(keys, ["wifi-csi", "lidar", "mmwave"]))
    for sensors in (lidar, wifi, mixed, set(trained_keys(keys, ["depth"]))):
        assert any(k.startswith("location_head.") for k in sensors)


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


def test_trainable_keys_are_the_readouts_and_the_kernels():
    model = build_model(CFG, num_actions=5)
    names = [k for k, _ in model.named_parameters()]
    assert trainable_keys(model, "all") == names
    heads = trainable_keys(model, "heads")
    # Each head's readout: the last Linear of its MLP, weight and bias, and nothing else.
    hidden = 2 * CFG.d_model
    sizes = dict((k, p.numel()) for k, p in model.named_parameters())
    readout = (hidden + 1) * (2 + 2 + NUM_JOINTS * 3 + 5) + (64 + 1) * 2
    assert sum(sizes[k] for k in heads) == readout
    assert all(k.split(".")[0] in HEADS for k in heads)
    assert "pose_head.0.weight" not in heads and "pose_head.2.weight" in heads
    both = trainable_keys(model, "kernels+heads")
    assert set(both) == set(heads) | set(kernel_keys(names))
    with pytest.raises(ValueError, match="trainable"):
        trainable_keys(model, "encoder")


def test_the_absolute_head_learns_on_located_rows_without_touching_the_encoder():
    model = build_model(CFG, num_actions=5)
    batch = _batch(modalities=("lidar", "mmwave"))
    out = model(batch)
    # Every row has a cloud: all are located, and the head's estimate comes back for them.
    assert torch.equal(out.absolute_rows, torch.ones(3, dtype=torch.bool))
    with torch.no_grad():
        expected = LOCATION_UNIT_M * model.location_head(_features(model, batch))
    assert torch.allclose(out.absolute_location, expected, atol=1e-5)
    # Its loss reaches the head only: the features it reads are detached.
    ((out.absolute_location - 1.0) ** 2).sum().backward()
    for name, p in model.named_parameters():
        touched = p.grad is not None and bool(p.grad.abs().sum() > 0)
        assert touched == name.startswith("location_head."), name


def test_a_sample_whose_only_stream_came_back_empty_is_located_by_the_absolute_head():
    model = build_model(CFG, num_actions=5).eval()
    batch = _batch(modalities=("lidar", "mmwave"))
    # Row 0: no LiDAR stream, and its radar frame holds no point.
    batch.present["lidar"] = torch.tensor([False, True, True])
    batch.masks["mmwave"][0] = False
    with torch.no_grad():
        out = model(batch)
        head = LOCATION_UNIT_M * model.location_head(_features(model, batch))
    assert torch.allclose(out.location[0], head[0], atol=1e-5)
    assert torch.equal(out.absolute_rows, torch.tensor([False, True, True]))
