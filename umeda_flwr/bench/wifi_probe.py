"""A fixed probe of how much location the simulator's Wi-Fi CSI carries.

``python -m umeda_flwr.bench.wifi_probe [--per-room N]`` simulates Wi-Fi-only samples in
every scene (N per scene, 16 training subjects; 250 per scene of 16 unseen subjects for the
test), fits a small MLP (2 x 256, GELU, dropout 0.2, AdamW, 3000 steps of 64) from the log
of the mean-normalized CSI amplitude to the location, and prints its RMSE per scene and
overall next to the per-scene mean predictor. The probe is independent of the project's
model, so it tells whether the data or the model limits Wi-Fi localization
(docs/model.md). ``--model`` fits the project's own model (default config,
centralized, batches of 32, lr 1e-3 as a client's optimizer sets it) on the same data
instead, for ``--steps`` steps.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from umeda_flwr.data.motion import ACTIONS
from umeda_flwr.data.sensors import SCENE_NAMES
from umeda_flwr.data.synthetic import SensorSpec, simulate
from umeda_flwr.data.types import SensingData

WIFI = SensorSpec(modalities=("wifi-csi",))


def wifi_samples(per_room: int, *, seed: int, first_subject: int) -> SensingData:
    """``per_room`` Wi-Fi-only samples in every scene, 4 subjects per scene."""
    parts = []
    for r, scene in enumerate(SCENE_NAMES):
        rng = np.random.default_rng([seed, r])
        subjects = first_subject + 10 * r + rng.integers(0, 4, per_room)
        actions = rng.integers(0, len(ACTIONS), per_room)
        parts.append(simulate(actions, subjects, scene=scene, sensors=WIFI, rng=rng))
    return SensingData.concat(parts)


def csi_features(csi: np.ndarray) -> torch.Tensor:
    """Log amplitude over its per-sample mean (the receiver's gain removed), flattened."""
    x = torch.from_numpy(csi).double()
    return torch.log(x / x.mean(dim=(1, 2, 3), keepdim=True)).float().reshape(len(x), -1)


def probe(
    per_room: int, *, steps: int = 3000, seed: int = 0, estimator: str = "mlp"
) -> dict[str, dict[str, float]]:
    """RMSE (cm) of the probe (``"mlp"``) or the model, and of the per-scene mean, per scene."""
    train = wifi_samples(per_room, seed=1, first_subject=0)
    test = wifi_samples(250, seed=2, first_subject=1000)
    if estimator == "model":
        return _scores(train, test, _fit_model(train, test, steps=steps, seed=seed))
    x, x_test = csi_features(train.inputs["wifi-csi"]), csi_features(test.inputs["wifi-csi"])
    y = torch.from_numpy(train.location)
    mean = y.mean(0)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256),
        torch.nn.GELU(),
        torch.nn.Dropout(0.2),
        torch.nn.Linear(256, 256),
        torch.nn.GELU(),
        torch.nn.Linear(256, 2),
    )
    optimizer = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    generator = torch.Generator().manual_seed(seed)
    net.train()
    for _ in range(steps):
        rows = torch.randint(0, len(x), (64,), generator=generator)
        loss = ((net(x[rows]) + mean - y[rows]) ** 2).sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    net.eval()
    with torch.no_grad():
        return _scores(train, test, (net(x_test) + mean).numpy())


def _fit_model(train: SensingData, test: SensingData, *, steps: int, seed: int) -> np.ndarray:
    """Locations on ``test`` of the project's model fitted on ``train`` (all three tasks)."""
    from umeda_flwr.config import UmedaConfig
    from umeda_flwr.nn.model import build_model
    from umeda_flwr.training import make_optimizer, predict, to_tensors, train_pooled

    model = build_model(UmedaConfig.from_run_config({}).model, num_actions=len(ACTIONS), seed=seed)
    optimizer = make_optimizer(model, lr=1e-3, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed)
    train_pooled(
        model,
        [to_tensors(train)],
        steps=steps,
        batch_size=32,
        optimizer=optimizer,
        generator=generator,
    )
    return predict(model, to_tensors(test)).location.numpy()


def _scores(
    train: SensingData, test: SensingData, location: np.ndarray
) -> dict[str, dict[str, float]]:
    error = ((location - test.location) ** 2).sum(-1)
    scene_mean = {s: train.location[train.scene == s].mean(0) for s in np.unique(train.scene)}
    baseline = ((test.location - np.stack([scene_mean[s] for s in test.scene])) ** 2).sum(-1)
    out = {}
    for s, name in enumerate(SCENE_NAMES):
        rows = test.scene == s
        out[name] = {
            "probe_cm": float(np.sqrt(error[rows].mean()) * 100),
            "scene_mean_cm": float(np.sqrt(baseline[rows].mean()) * 100),
        }
    out["overall"] = {
        "probe_cm": float(np.sqrt(error.mean()) * 100),
        "scene_mean_cm": float(np.sqrt(baseline.mean()) * 100),
    }
    return out


def main() -> None:
    """Run the probe and print one row per scene and overall."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--per-room", type=int, default=600)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--model", action="store_true", help="fit the project's model instead")
    parser.add_argument("--steps", type=int, default=None, help="default: 3000 (probe), 1200")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    estimator = "model" if args.model else "mlp"
    steps = args.steps or (1200 if args.model else 3000)
    for name, row in probe(args.per_room, steps=steps, estimator=estimator).items():
        ratio = row["probe_cm"] / row["scene_mean_cm"]
        print(
            f"{name:8s} {estimator} {row['probe_cm']:6.1f} cm   per-scene mean "
            f"{row['scene_mean_cm']:6.1f} cm   ratio {ratio:.2f}"
        )


if __name__ == "__main__":
    main()
