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

from umeda_flwr.config import WIFI_LOCATOR_LR_SCALE, UmedaConfig
from umeda_flwr.data.types import SensingData
from umeda_flwr.evaluation import Estimates, Labels, task_scores
from umeda_flwr.nn.model import ModelOutput, SensorBatch, UmedaModel
from umeda_flwr.seeds import derived_generator

# Squared errors in m^2 are tiny next to the action cross-entropy (a few nats): root-relative
# joint errors are a few cm, a point cloud's location offset too. Without the weights the
# cross-entropy dominates the shared encoder and overfits, and posture is never learned.
RELATIVE_POSE_WEIGHT = 100.0
# The action term's weight where no run config gives one (the run's is `action-loss-weight`).
ACTION_LOSS_WEIGHT = 1.0
# The action head fits a client's few subjects (train top-1 far above test): smoothing the
# targets by this much helped every profile a little in the harness (docs/model.md, row t).
ACTION_LABEL_SMOOTHING = 0.1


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
            wifi_frame=None if b.wifi_frame is None else b.wifi_frame[index],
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
            wifi_frame=None if data.wifi_frame is None else t(data.wifi_frame).float(),
        ),
        pose=t(data.pose).float(),
        location=t(data.location).float(),
        action=t(data.action).long(),
    )


def task_loss(
    out: ModelOutput,
    pose: Tensor,
    location: Tensor,
    action: Tensor,
    *,
    log_prior: Tensor | None = None,
    action_weight: float = ACTION_LOSS_WEIGHT,
) -> Tensor:
    """Joint loss of the three tasks: location, root-relative pose, action (see module doc).

    The absolute pose is the relative pose placed at the location, so the two regression
    terms together bound the absolute joint error. ``log_prior`` ``(C,)``, the log of the
    client's own label shares (:func:`label_log_prior`), is added to the action logits in
    the cross-entropy (logit adjustment, the balanced softmax of Ren et al. 2020): the
    logits then fit the label-balanced posterior instead of the client's skewed one.
    ``action_weight`` weighs the cross-entropy (the run's ``action-loss-weight``).
    """
    logits = out.action_logits if log_prior is None else out.action_logits + log_prior
    location_loss = ((out.location - location) ** 2).sum(-1).mean()
    if out.wifi_rows is not None and out.wifi_location is not None:
        # The Wi-Fi locator on the rows a cloud anchors: every sample with Wi-Fi teaches it
        # once (on the others it is the location), in the same per-sample units.
        miss = ((out.wifi_location - location) ** 2).sum(-1)
        location_loss = location_loss + (miss * out.wifi_rows).sum() / len(location)
    if out.absolute_rows is not None and out.absolute_location is not None:
        # The absolute head on the rows another path locates (its features detached).
        miss = ((out.absolute_location - location) ** 2).sum(-1)
        location_loss = location_loss + (miss * out.absolute_rows).sum() / len(location)
    relative_loss = (_root_relative(out.pose, out.location) - _root_relative(pose, location)) ** 2
    if bool((action >= 0).all()):
        action_loss = F.cross_entropy(logits, action, label_smoothing=ACTION_LABEL_SMOOTHING)
    else:  # rows without a label (RELI11D) teach the action head nothing
        action_loss = _action_losses(logits, action).sum() / (action >= 0).sum().clamp(min=1)
    return (
        location_loss
        + RELATIVE_POSE_WEIGHT * relative_loss.sum(-1).mean()
        + action_weight * action_loss
    )


def label_log_prior(action: Tensor, num_classes: int) -> Tensor:
    """Log of the label shares of ``action`` ``(C,)``, add-one smoothed; unlabelled rows skip.

    Smoothing keeps a class the client never saw finite (``log(1 / (n + C))``), so its
    logit is barely pushed down and label smoothing's share of it stays a finite loss.
    """
    counts = torch.bincount(action[action >= 0], minlength=num_classes).to(torch.float32)
    return torch.log((counts + 1.0) / (counts.sum() + num_classes))


def _own_log_prior(model: UmedaModel, data: TensorData) -> Tensor:
    """:func:`label_log_prior` of ``data``'s actions over ``model``'s action classes."""
    return label_log_prior(data.action, model.action_head[-1].out_features)


def sample_losses(out: ModelOutput, pose: Tensor, location: Tensor, action: Tensor) -> Tensor:
    """:func:`task_loss` of each row on its own, ``(B,)``, at task_loss's defaults.

    Their mean is ``task_loss`` with no label prior and action weight
    :data:`ACTION_LOSS_WEIGHT`.

    What a loss-threshold membership attack reads (``umeda_flwr.membership``).
    """
    location_loss = ((out.location - location) ** 2).sum(-1)
    if out.wifi_rows is not None and out.wifi_location is not None:
        location_loss = location_loss + ((out.wifi_location - location) ** 2).sum(-1) * (
            out.wifi_rows
        )
    if out.absolute_rows is not None and out.absolute_location is not None:
        location_loss = location_loss + ((out.absolute_location - location) ** 2).sum(-1) * (
            out.absolute_rows
        )
    relative = (_root_relative(out.pose, out.location) - _root_relative(pose, location)) ** 2
    action_loss = _action_losses(out.action_logits, action)
    return (
        location_loss
        + RELATIVE_POSE_WEIGHT * relative.sum(-1).mean(-1)
        + ACTION_LOSS_WEIGHT * action_loss
    )


def _action_losses(logits: Tensor, action: Tensor) -> Tensor:
    """Each row's smoothed cross-entropy, 0 where the row has no label (action < 0)."""
    labelled = action >= 0
    losses = F.cross_entropy(
        logits, action.clamp(min=0), label_smoothing=ACTION_LABEL_SMOOTHING, reduction="none"
    )
    return torch.where(labelled, losses, torch.zeros_like(losses))


def _root_relative(pose: Tensor, location: Tensor) -> Tensor:
    offset = torch.cat([location, torch.zeros_like(location[:, :1])], dim=-1)
    return pose - offset.unsqueeze(1)


@dataclass
class TrainResult:
    """What a local run reports: mean loss over its steps and the examples it saw."""

    loss: float
    num_examples: int
    steps: int
    # The rows of ``data`` each step trained on (what a gradient-inversion attack scores
    # its reconstruction against, umeda_flwr/inversion.py).
    batches: tuple[Tensor, ...] = ()


def make_optimizer(
    model: UmedaModel,
    *,
    lr: float,
    weight_decay: float,
    locator_lr: float | None = None,
    fused: bool = True,
) -> torch.optim.AdamW:
    """AdamW over ``model``'s parameters; the Wi-Fi locator's at ``locator_lr``.

    ``locator_lr`` defaults to ``WIFI_LOCATOR_LR_SCALE * lr``; a run takes it from
    :meth:`~umeda_flwr.config.UmedaConfig.locator_lr`. ``fused`` picks torch's fused AdamW
    kernel (one call a parameter instead of ~15 ops; the same update up to float rounding):
    the unfused loop is 3 to 11 % slower a local step on one CPU thread (`umeda bench
    local-step`).
    """
    locator = {id(p) for p in model.wifi_locator.parameters()}
    fast = WIFI_LOCATOR_LR_SCALE * lr if locator_lr is None else locator_lr
    groups = [
        {"params": [p for p in model.parameters() if id(p) not in locator], "lr": lr},
        {"params": list(model.wifi_locator.parameters()), "lr": fast},
    ]
    return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay, fused=fused)


def train_local(
    model: UmedaModel,
    data: TensorData,
    *,
    steps: int,
    batch_size: int,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    generator: torch.Generator,
    proximal_mu: float = 0.0,
    correction: dict[str, Tensor] | None = None,
    single_view: float = 0.0,
    locator_lr: float | None = None,
    logit_adjustment: bool = False,
    action_weight: float = ACTION_LOSS_WEIGHT,
    fused: bool = True,
) -> TrainResult:
    """Run ``steps`` AdamW steps on mini-batches of ``data``; the model is updated in place.

    ``fused``: torch's fused AdamW kernel (:func:`make_optimizer`).

    ``locator_lr`` is the Wi-Fi locator's lr (default ``WIFI_LOCATOR_LR_SCALE * lr``).

    ``logit_adjustment`` adds the log of ``data``'s own label shares to the action logits in
    the loss (:func:`task_loss`), against the label skew of a client's few actions.

    ``single_view > 0`` shows each multi-stream sample of a batch, with that probability,
    through one of its streams only (:func:`single_stream_view`), so a client with
    several sensors also teaches the model to sense with each one alone.

    ``proximal_mu > 0`` adds FedProx's term ``mu/2 ||w - w_0||^2`` (``w_0``: the weights at
    the call, i.e. the received global model) and ``correction`` adds SCAFFOLD's
    ``c - c_i`` to the gradient of the parameter it names. Both touch only parameters that
    the task loss reaches this step, so a tokenizer of a modality the client lacks stays
    exactly as received (no weight decay either).
    """
    if len(data) == 0:
        raise ValueError("cannot train on an empty dataset")
    if proximal_mu < 0:
        raise ValueError(f"proximal_mu must be >= 0, got {proximal_mu}")
    if not 0.0 <= single_view <= 1.0:
        raise ValueError(f"single_view must be in [0, 1], got {single_view}")
    model.train()
    optimizer = make_optimizer(
        model, lr=lr, weight_decay=weight_decay, locator_lr=locator_lr, fused=fused
    )
    named = dict(model.named_parameters())
    anchor = {k: p.detach().clone() for k, p in named.items()} if proximal_mu > 0 else {}
    unknown = sorted(set(correction or {}) - set(named))
    if unknown:
        raise ValueError(f"correction names no parameter of the model: {unknown[:3]}")
    log_prior = _own_log_prior(model, data) if logit_adjustment else None
    order = torch.randperm(len(data), generator=generator)
    cursor, losses, batches = 0, [], []
    size = min(batch_size, len(data))
    for _ in range(steps):
        if cursor + size > len(order):
            order, cursor = torch.randperm(len(data), generator=generator), 0
        index = order[cursor : cursor + size]
        cursor += size
        batches.append(index)
        batch, pose, location, action = data.take(index)
        if single_view > 0:
            batch = single_stream_view(batch, single_view, generator=generator)
        loss = task_loss(
            model(batch), pose, location, action, log_prior=log_prior, action_weight=action_weight
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        _adjust_gradients(named, anchor, proximal_mu, correction)
        optimizer.step()
        # The task loss only (without the proximal term), comparable across strategies.
        losses.append(float(loss.detach()))
    return TrainResult(
        loss=float(np.mean(losses)), num_examples=len(data), steps=steps, batches=tuple(batches)
    )


def client_training(
    cfg: UmedaConfig,
    model: UmedaModel,
    data: TensorData,
    *,
    partition_id: int,
    server_round: int,
    steps: int | None = None,
    batch_size: int | None = None,
    proximal_mu: float = 0.0,
    correction: dict[str, Tensor] | None = None,
    fused: bool = True,
) -> TrainResult:
    """Client ``partition_id``'s local training in ``server_round``, as the ClientApp runs it.

    The run's steps, batch size, lr schedules, weight decay and single-stream views, on the
    client's own seed stream; ``steps`` / ``batch_size`` override the run's (what a
    gradient-inversion attack replays, umeda_flwr/commands/invert.py). ``fused=False`` is
    torch's per-parameter AdamW loop (:func:`make_optimizer`; `umeda bench local-step`).
    """
    return train_local(
        model,
        data,
        steps=cfg.local_steps if steps is None else steps,
        batch_size=cfg.batch_size if batch_size is None else batch_size,
        lr=cfg.round_lr(server_round),
        locator_lr=cfg.locator_lr(server_round),
        weight_decay=cfg.weight_decay,
        generator=derived_generator(cfg.seed, partition_id, server_round),
        single_view=cfg.single_view,
        proximal_mu=proximal_mu,
        correction=correction,
        logit_adjustment=cfg.logit_adjustment,
        action_weight=cfg.action_loss_weight,
        fused=fused,
    )


@torch.no_grad()
def _adjust_gradients(
    named: dict[str, torch.nn.Parameter],
    anchor: dict[str, Tensor],
    proximal_mu: float,
    correction: dict[str, Tensor] | None,
) -> None:
    """Add the proximal gradient ``mu (w - w_0)`` and the SCAFFOLD correction in place."""
    for key, param in named.items():
        if param.grad is None:
            continue
        if anchor:
            param.grad.add_(param - anchor[key], alpha=proximal_mu)
        if correction is not None and key in correction:
            param.grad.add_(correction[key].to(param.grad))


def local_gradient(
    model: UmedaModel,
    data: TensorData,
    *,
    batch_size: int = 256,
    logit_adjustment: bool = False,
    action_weight: float = ACTION_LOSS_WEIGHT,
) -> dict[str, Tensor]:
    """Mean gradient of the task loss over all of ``data`` at the current weights.

    SCAFFOLD's option-I control variate ``c_i = grad f_i(x)`` of the loss the client trains
    (:func:`train_local`'s ``logit_adjustment`` and ``action_weight``); parameters the data
    never reaches (a modality the client lacks) are absent from the result. The model's
    weights are not changed.
    """
    if len(data) == 0:
        raise ValueError("cannot take a gradient on an empty dataset")
    log_prior = _own_log_prior(model, data) if logit_adjustment else None
    model.train()
    model.zero_grad(set_to_none=True)
    for start in range(0, len(data), batch_size):
        index = torch.arange(start, min(start + batch_size, len(data)))
        batch, pose, location, action = data.take(index)
        out = model(batch)
        loss = task_loss(
            out, pose, location, action, log_prior=log_prior, action_weight=action_weight
        ) * (len(index) / len(data))
        loss.backward()
    grads = {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    return grads


def train_pooled(
    model: UmedaModel,
    datasets: list[TensorData],
    *,
    steps: int,
    batch_size: int,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    action_weight: float = ACTION_LOSS_WEIGHT,
) -> TrainResult:
    """Centralized training on the union of ``datasets`` (the oracle baseline).

    The union's actions are close to balanced, so it takes no logit adjustment.

    Each step draws one dataset with probability proportional to its size and a batch
    from it (datasets differ in sensors, so a batch never mixes them), which samples the
    union uniformly per example. ``optimizer`` is the caller's, kept across calls.
    """
    sizes = torch.tensor([len(d) for d in datasets], dtype=torch.float64)
    if not datasets or float(sizes.sum()) == 0:
        raise ValueError("cannot train on an empty dataset")
    model.train()
    losses = []
    for _ in range(steps):
        data = datasets[int(torch.multinomial(sizes, 1, generator=generator))]
        size = min(batch_size, len(data))
        index = torch.randperm(len(data), generator=generator)[:size]
        batch, pose, location, action = data.take(index)
        loss = task_loss(model(batch), pose, location, action, action_weight=action_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return TrainResult(loss=float(np.mean(losses)), num_examples=int(sizes.sum()), steps=steps)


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


def evaluate_groups(model: UmedaModel, groups: list[TensorData]) -> dict[str, float]:
    """Task metrics over the union of ``groups`` (sets that differ in sensors)."""
    outs = [predict(model, g) for g in groups]
    joined = ModelOutput(
        pose=torch.cat([o.pose for o in outs]),
        location=torch.cat([o.location for o in outs]),
        action_logits=torch.cat([o.action_logits for o in outs]),
    )
    labels = TensorData(
        batch=SensorBatch(inputs={}, masks={}, present={}),
        pose=torch.cat([g.pose for g in groups]),
        location=torch.cat([g.location for g in groups]),
        action=torch.cat([g.action for g in groups]),
    )
    return task_metrics(joined, labels)


def single_stream_view(
    batch: SensorBatch, prob: float, *, generator: torch.Generator
) -> SensorBatch:
    """``batch`` in which each sample with several streams keeps only one, with ``prob``.

    The kept stream is drawn uniformly among the sample's present ones; samples with one
    stream, and the inputs themselves, are untouched (only ``present`` changes).
    """
    names = sorted(batch.present)
    if len(names) < 2 or prob == 0.0:
        return batch
    present = torch.stack([batch.present[n] for n in names], dim=1)
    only = _one_present_stream(present, generator)
    narrow = (present.sum(1) > 1) & (torch.rand(len(present), generator=generator) < prob)
    return _with_presence(batch, names, torch.where(narrow.unsqueeze(1), only, present))


def _one_present_stream(present: Tensor, generator: torch.Generator) -> Tensor:
    """One present stream per sample ``(N, S)``, drawn uniformly (none for a sample with none)."""
    scores = torch.rand(present.shape, generator=generator) * present
    one = torch.zeros_like(present)
    one[torch.arange(len(present)), scores.argmax(1)] = True
    return one & present


def _with_presence(batch: SensorBatch, names: list[str], keep: Tensor) -> SensorBatch:
    """``batch`` with stream ``names[i]`` present where ``keep[:, i]`` is (inputs shared)."""
    return SensorBatch(
        inputs=batch.inputs,
        masks=batch.masks,
        present={n: keep[:, i] for i, n in enumerate(names)},
        wifi_frame=batch.wifi_frame,
    )


def drop_modalities(data: TensorData, rate: float, *, generator: torch.Generator) -> TensorData:
    """A copy of ``data`` in which each present stream of a sample is dropped with ``rate``.

    Test-time missing modalities: a sample keeps at least one of its streams (one drawn at
    random is restored if all were dropped), so a single-sensor sample is never touched.
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"rate must be in [0, 1], got {rate}")
    names = sorted(data.batch.present)
    if not names or rate == 0.0:
        return data
    present = torch.stack([data.batch.present[n] for n in names], dim=1)
    keep = present & (torch.rand(present.shape, generator=generator) >= rate)
    empty = present.any(1) & ~keep.any(1)
    if bool(empty.any()):
        # Restore one random present stream of each emptied sample.
        keep = keep | (_one_present_stream(present, generator) & empty.unsqueeze(1))
    batch = _with_presence(data.batch, names, keep)
    return TensorData(batch=batch, pose=data.pose, location=data.location, action=data.action)


def task_metrics(out: ModelOutput, data: TensorData) -> dict[str, float]:
    """The task scores of predictions ``out`` (:func:`umeda_flwr.evaluation.task_scores`)."""
    estimates = Estimates(
        out.pose.cpu().numpy(), out.location.cpu().numpy(), out.action_logits.cpu().numpy()
    )
    action = data.action.cpu().numpy()
    labels = Labels(
        data.pose.cpu().numpy(), data.location.cpu().numpy(), action, np.zeros_like(action)
    )
    return task_scores(estimates, labels)
