"""Local training and evaluation loops, framework-free (no Flower).

One loss for the three tasks: squared location error (m^2), squared root-relative joint
error (m^2, up-weighted) and the action cross-entropy. Batches follow shuffles drawn from
an explicit generator, so a client's local run is reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from umeda_flwr import metrics
from umeda_flwr.data.types import SensingData
from umeda_flwr.nn.model import ModelOutput, SensorBatch, UmedaModel

# Root-relative joint errors are a few cm while location errors start at metres; without
# the weight the pose head would learn the person's position and never the posture.
RELATIVE_POSE_WEIGHT = 10.0
ACTION_LOSS_WEIGHT = 1.0


@dataclass
class TensorData:
    """A :class:`SensingData` moved to torch once, so batches are cheap index views."""

    batch: SensorBatch
    pose: Tensor
    location: Tensor
    action: Tensor

    def __len__(self) -> int:
        return len(self.action)

    def take(self, index: Tensor) -> tuple[SensorBatch, Tensor, Tensor, Tensor]:
        """Inputs and targets of rows ``index``."""
        b = self.batch
        sub = SensorBatch(
            inputs={k: v[index] for k, v in b.inputs.items()},
            masks={k: v[index] for k, v in b.masks.items()},
            present={k: v[index] for k, v in b.present.items()},
        )
        return sub, self.pose[index], self.location[index], self.action[index]


def to_tensors(data: SensingData, device: str | torch.device = "cpu") -> TensorData:
    """Torch tensors of every array of ``data`` on ``device``."""

    def t(a: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    return TensorData(
        batch=SensorBatch(
            inputs={k: t(v).float() for k, v in data.inputs.items()},
            masks={k: t(v).bool() for k, v in data.masks.items()},
            present={k: t(v).bool() for k, v in data.present.items()},
        ),
        pose=t(data.pose).float(),
        location=t(data.location).float(),
        action=t(data.action).long(),
    )


def task_loss(out: ModelOutput, pose: Tensor, location: Tensor, action: Tensor) -> Tensor:
    """Joint loss of the three tasks: location, root-relative pose, action (see module doc).

    The absolute pose is the relative pose placed at the location, so the two regression
    terms together bound the absolute joint error.
    """
    location_loss = ((out.location - location) ** 2).sum(-1).mean()
    relative_loss = (_root_relative(out.pose, out.location) - _root_relative(pose, location)) ** 2
    action_loss = F.cross_entropy(out.action_logits, action)
    return (
        location_loss
        + RELATIVE_POSE_WEIGHT * relative_loss.sum(-1).mean()
        + ACTION_LOSS_WEIGHT * action_loss
    )


def _root_relative(pose: Tensor, location: Tensor) -> Tensor:
    offset = torch.cat([location, torch.zeros_like(location[:, :1])], dim=-1)
    return pose - offset.unsqueeze(1)


@dataclass
class TrainResult:
    """What a local run reports: mean loss over its steps and the examples it saw."""

    loss: float
    num_examples: int
    steps: int


def train_local(
    model: UmedaModel,
    data: TensorData,
    *,
    steps: int,
    batch_size: int,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    generator: torch.Generator,
) -> TrainResult:
    """Run ``steps`` AdamW steps on mini-batches of ``data``; the model is updated in place."""
    if len(data) == 0:
        raise ValueError("cannot train on an empty dataset")
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    order = torch.randperm(len(data), generator=generator)
    cursor, losses = 0, []
    size = min(batch_size, len(data))
    for _ in range(steps):
        if cursor + size > len(order):
            order, cursor = torch.randperm(len(data), generator=generator), 0
        index = order[cursor : cursor + size]
        cursor += size
        batch, pose, location, action = data.take(index)
        loss = task_loss(model(batch), pose, location, action)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return TrainResult(loss=float(np.mean(losses)), num_examples=len(data), steps=steps)


@torch.no_grad()
def predict(model: UmedaModel, data: TensorData, *, batch_size: int = 256) -> ModelOutput:
    """Model outputs for every row of ``data``, in order."""
    model.eval()
    outs = [
        model(data.take(torch.arange(i, min(i + batch_size, len(data))))[0])
        for i in range(0, len(data), batch_size)
    ]
    return ModelOutput(
        pose=torch.cat([o.pose for o in outs]),
        location=torch.cat([o.location for o in outs]),
        action_logits=torch.cat([o.action_logits for o in outs]),
    )


def evaluate(model: UmedaModel, data: TensorData, *, batch_size: int = 256) -> dict[str, float]:
    """Loss and task metrics of ``model`` on ``data``."""
    if len(data) == 0:
        raise ValueError("cannot evaluate on an empty dataset")
    out = predict(model, data, batch_size=batch_size)
    loss = float(task_loss(out, data.pose, data.location, data.action))
    return {"loss": loss, **task_metrics(out, data)}


def task_metrics(out: ModelOutput, data: TensorData) -> dict[str, float]:
    """MPJPE, PA-MPJPE, top-1 and localization RMSE of predictions ``out``."""
    pose, true_pose = out.pose.cpu().numpy(), data.pose.cpu().numpy()
    return {
        "mpjpe_mm": metrics.mpjpe_mm(pose, true_pose),
        "pa_mpjpe_mm": metrics.pa_mpjpe_mm(pose, true_pose),
        "top1": metrics.top1_percent(out.action_logits.cpu().numpy(), data.action.cpu().numpy()),
        "loc_rmse_cm": metrics.loc_rmse_cm(out.location.cpu().numpy(), data.location.cpu().numpy()),
    }


def mean_predictor_metrics(train: SensingData, test: SensingData) -> dict[str, float]:
    """Errors of the trivial predictor: the training set's mean pose and mean location."""
    pose = np.broadcast_to(train.pose.mean(axis=0), test.pose.shape)
    location = np.broadcast_to(train.location.mean(axis=0), test.location.shape)
    return {
        "mean_predictor_mpjpe_mm": metrics.mpjpe_mm(pose, test.pose),
        "mean_predictor_loc_rmse_cm": metrics.loc_rmse_cm(location, test.location),
    }
