"""Gradient inversion (umeda_flwr/inversion.py) and `umeda attack invert RUN_FOLDER`."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from tests.test_cli_evaluate import TINY, _make_run
from umeda_flwr.cli import app
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, num_actions
from umeda_flwr.inversion import (
    chamfer_cm,
    cosine_distance,
    csi_image,
    match,
    reconstruct,
    ssim,
    unrolled_update,
)
from umeda_flwr.nn.attention import spectral_gate, twice_differentiable
from umeda_flwr.nn.model import build_model
from umeda_flwr.training import make_optimizer, task_loss, to_tensors

runner = CliRunner()


def test_a_linear_models_gradient_gives_its_input_back():
    # y = W x + b under a squared loss: grad W = r x^T, grad b = r with the residual r, so
    # one sample's gradient fixes x exactly (and cosine matching ignores r's scale).
    gen = torch.Generator().manual_seed(0)
    weight = torch.randn(3, 5, generator=gen, dtype=torch.float64)
    bias = torch.randn(3, generator=gen, dtype=torch.float64)
    secret_x = torch.randn(5, generator=gen, dtype=torch.float64)
    secret_y = torch.randn(3, generator=gen, dtype=torch.float64)

    def gradient(x, y, create_graph):
        w, b = weight.clone().requires_grad_(True), bias.clone().requires_grad_(True)
        loss = 0.5 * ((w @ x + b - y) ** 2).sum()
        gw, gb = torch.autograd.grad(loss, (w, b), create_graph=create_graph)
        return {"w": gw, "b": gb}

    target = {k: v.detach() for k, v in gradient(secret_x, secret_y, False).items()}
    starts = [[torch.zeros(5, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)]] * 2
    best, distance, distances = reconstruct(
        lambda v: gradient(v[0], v[1], True),
        target,
        starts,
        variables=lambda v: v,
        iterations=1000,
        lr=0.1,
        generator=torch.Generator().manual_seed(1),
    )
    assert len(distances) == 2 and distance == min(distances)
    assert distance < 1e-9
    torch.testing.assert_close(best[0].detach(), secret_x, atol=1e-6, rtol=0)


def test_cosine_distance_ignores_scale_and_sees_direction():
    a = {"x": torch.tensor([1.0, 2.0]), "y": torch.tensor([[3.0]])}
    assert float(cosine_distance(a, {k: 5 * v for k, v in a.items()})) == pytest.approx(0, abs=1e-6)
    assert float(cosine_distance(a, {k: -v for k, v in a.items()})) == pytest.approx(2)
    with pytest.raises(ValueError, match="share no parameter"):
        cosine_distance(a, {"z": torch.ones(1)})


def test_unrolled_update_is_torch_adamw_on_the_same_batches():
    cfg = UmedaConfig.from_run_config(TINY)
    actions = num_actions(cfg)
    for pid in (0, 1):  # a Wi-Fi client and a LiDAR + mmWave one
        data = to_tensors(load_client(cfg, pid, 2).train)
        model = build_model(cfg.model, num_actions=actions, seed=3)
        start = {k: p.detach().clone() for k, p in model.named_parameters()}
        batches = [data.take(torch.arange(3 * i, 3 * i + 3)) for i in range(3)]
        optimizer = make_optimizer(model, lr=1e-3, weight_decay=1e-2, locator_lr=5e-3)
        for batch, pose, location, action in batches:
            optimizer.zero_grad(set_to_none=True)
            task_loss(model(batch), pose, location, action).backward()
            optimizer.step()
        expected = {k: p.detach() - start[k] for k, p in model.named_parameters()}

        fresh = build_model(cfg.model, num_actions=actions, seed=3)
        soft = [(b, p, loc, F.one_hot(a, actions).float()) for b, p, loc, a in batches]
        got = unrolled_update(
            fresh, start, soft, lr=1e-3, locator_lr=5e-3, weight_decay=1e-2, create_graph=False
        )
        assert set(got) == set(expected)
        for key in expected:
            torch.testing.assert_close(got[key].detach(), expected[key], atol=1e-5, rtol=0)


def test_the_twice_differentiable_gate_is_the_same_gate_with_the_same_gradient():
    kv = torch.randn(2, 6, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    kv.requires_grad_(True)
    weights = torch.randn(2, 6, 4, dtype=torch.float64)
    exact = spectral_gate(kv, mode="soft", tau=0.3, beta=0.1)
    (grad_exact,) = torch.autograd.grad((exact * weights).sum(), kv)
    with twice_differentiable():
        plain = spectral_gate(kv, mode="soft", tau=0.3, beta=0.1)
        (grad_plain,) = torch.autograd.grad((plain * weights).sum(), kv, create_graph=True)
        # ... and its gradient has a gradient (what the custom backward cannot give).
        (second,) = torch.autograd.grad(grad_plain.square().sum(), kv)
    torch.testing.assert_close(plain, exact)
    torch.testing.assert_close(grad_plain, grad_exact)
    assert torch.isfinite(second).all() and second.abs().sum() > 0
    with pytest.raises(RuntimeError, match="does not require grad|differentiate twice"):
        exact = spectral_gate(kv, mode="soft", tau=0.3, beta=0.1)
        (g,) = torch.autograd.grad((exact * weights).sum(), kv, create_graph=True)
        torch.autograd.grad(g.square().sum(), kv)


def test_ssim_of_hand_computed_cases():
    gen = np.random.default_rng(0)
    image = gen.random((16, 12))
    assert ssim(image, image, data_range=1.0) == pytest.approx(1.0)
    # A constant image against a constant image of another level: with 7 x 7 windows every
    # window has mean mu_x, mu_y and zero variance, so SSIM = (2 mu_x mu_y + C1) /
    # (mu_x^2 + mu_y^2 + C1), C1 = (0.01 L)^2 (Wang et al., 2004; scikit-image's default).
    c1 = 0.01**2
    expected = (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1)
    assert ssim(np.full((9, 9), 0.2), np.full((9, 9), 0.6), data_range=1.0) == pytest.approx(
        expected, rel=1e-9
    )
    assert ssim(image, 1 - image, data_range=1.0) < 0  # the negative is anti-correlated


def test_csi_image_is_the_min_max_map_of_subcarriers_by_antenna_and_packet():
    csi = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4) * 2 + 5  # (A, S, P)
    image = csi_image(csi)
    assert image.shape == (3, 8) and image.min() == 0 and image.max() == 1
    # Row s holds antenna 0's packets, then antenna 1's.
    np.testing.assert_allclose(
        image[1] * (csi.max() - csi.min()) + csi.min(), [*csi[0, 1], *csi[1, 1]]
    )


def test_chamfer_distance_by_hand():
    a = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 0.1]])
    # a -> b: 0.1 and sqrt(1.01); b -> a: 0.1. Mean of the two directions' means, in cm.
    expected = 100 * 0.5 * ((0.1 + np.sqrt(1.01)) / 2 + 0.1)
    assert chamfer_cm(a, b) == pytest.approx(expected)
    assert chamfer_cm(a, a) == 0
    with pytest.raises(ValueError, match="non-empty"):
        chamfer_cm(a, np.zeros((0, 3)))


def test_match_is_the_minimum_cost_assignment():
    cost = np.array([[5.0, 1.0, 9.0], [1.0, 6.0, 9.0], [9.0, 9.0, 0.0]])
    np.testing.assert_array_equal(match(cost), [1, 0, 2])
    # Fewer true frames than reconstructions (a stream missing from one): the worst is left.
    np.testing.assert_array_equal(match(cost[:, :2]), [1, 0, -1])


def test_the_sgd_surrogate_is_plain_gradient_steps():
    cfg = UmedaConfig.from_run_config(TINY)
    actions = num_actions(cfg)
    data = to_tensors(load_client(cfg, 0, 2).train)
    model = build_model(cfg.model, num_actions=actions, seed=3)
    start = {k: p.detach().clone() for k, p in model.named_parameters()}
    batch, pose, location, action = data.take(torch.arange(4))
    task_loss(model(batch), pose, location, action).backward()
    soft = [(batch, pose, location, F.one_hot(action, actions).float())]
    got = unrolled_update(
        model, start, soft, lr=0.1, locator_lr=0.5, weight_decay=0.3, optimizer="sgd"
    )
    for key, param in model.named_parameters():
        rate = 0.5 if key.startswith("wifi_locator.") else 0.1
        expected = torch.zeros_like(param) if param.grad is None else -rate * param.grad
        torch.testing.assert_close(got[key].detach(), expected, atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="optimizer must be one of"):
        unrolled_update(model, start, soft, lr=0.1, locator_lr=0.5, weight_decay=0, optimizer="x")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("invert") / "run"
    _make_run(folder)
    return folder


def _invert(folder, *args):
    return runner.invoke(app, ["attack", "invert", str(folder), *args], env={"COLUMNS": "1000"})


def test_cli_inverts_one_upload_and_writes_its_report(run_folder):
    args = ["--client", "0", "--batch-size", "1", "--local-steps", "1", "--iterations", "30"]
    result = _invert(run_folder, *args, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["profile"] == "A-wifi" and report["mechanism"] == "none"
    assert report["frames"] == 1 and report["batch_size"] == 1
    assert set(report["scores"]) == {"wifi-csi", "pose", "location", "action"}
    assert 0 <= report["attack"]["cosine_distance"] <= 2
    saved = json.loads((run_folder / "inversion-none-c0-r1.json").read_text())
    assert saved["scores"] == report["scores"]
    assert (run_folder / "inversion-none-c0-r1.png").stat().st_size > 0
    # One call gives one report: same seed streams, same numbers.
    again = json.loads(_invert(run_folder, *args, "--json").stdout.strip().splitlines()[-1])
    assert again["scores"] == report["scores"]

    # A point-cloud client under SP-DP, two steps of two frames.
    result = _invert(
        run_folder,
        *["--client", "1", "--batch-size", "2", "--local-steps", "2", "--iterations", "5"],
        *["--mechanism", "spdp", "--epsilon", "2"],
    )
    assert result.exit_code == 0, result.output
    assert "mechanism spdp at epsilon 2" in result.stdout
    assert "lidar     | Chamfer cm" in result.stdout and "mmwave    | Chamfer cm" in result.stdout
    report = json.loads((run_folder / "inversion-spdp-c1-r1.json").read_text())
    assert report["frames"] == 4 and report["epsilon"] == 2


def test_cli_refuses_what_it_cannot_attack(run_folder, tmp_path):
    result = _invert(run_folder, "--client", "9")
    assert result.exit_code == 1 and "partitions 0..2" in result.output
    result = _invert(run_folder, "--client", "0", "--round", "2")
    assert result.exit_code == 1 and "snapshot-every" in result.output
    result = _invert(run_folder, "--client", "0", "--mechanism", "laplace")
    assert result.exit_code == 1 and "--mechanism must be one of" in result.output
    result = _invert(tmp_path, "--client", "0")
    assert result.exit_code == 2 and "not a finished UMEDA run folder" in result.output


def test_cli_sweeps_clients_and_mechanisms_into_one_summary(run_folder):
    result = _invert(
        run_folder,
        *["--client", "0", "--client", "1", "--mechanism", "none", "--mechanism", "isotropic"],
        *["--batch-size", "1", "--local-steps", "1", "--iterations", "3", "--json"],
    )
    assert result.exit_code == 0, result.output
    sweep = json.loads(result.stdout.strip().splitlines()[-1])
    assert [(r["partition-id"], r["mechanism"]) for r in sweep["reports"]] == [
        (0, "none"),
        (1, "none"),
        (0, "isotropic"),
        (1, "isotropic"),
    ]
    none = sweep["summary"]["none"]
    # Client 0 is Wi-Fi only, client 1 LiDAR + mmWave: each input row holds one client.
    assert none["wifi-csi"]["clients"] == 1 and none["lidar"]["clients"] == 1
    assert none["pose"]["clients"] == 2
    poses = [r["scores"]["pose"]["attack"] for r in sweep["reports"][:2]]
    assert none["pose"]["attack"] == pytest.approx(np.mean(poses))
    assert 0 <= none["pose"]["beats_start"] <= 2
    saved = json.loads((run_folder / "inversion-summary.json").read_text())
    assert saved["summary"] == sweep["summary"]
