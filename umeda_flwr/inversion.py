"""What an attacker who sees one client's upload reconstructs: a gradient-inversion attack.

The server (or anyone who reads the uploads) holds the global model the client received,
the update it sent back and the training procedure (the run config: local steps, batch
size, AdamW and its learning rates). The attack of Geiping et al. (2020, "Inverting
gradients") optimizes a *dummy* set of frames and labels so that training on them
reproduces the observed update:

- :func:`unrolled_update`: the client's local training as a differentiable function of
  the frames, ``steps`` AdamW steps from the received weights, step ``k`` on dummy batch
  ``k`` (each step's batch its own frames: the attacker does not know which of the
  client's frames a step drew, and a batch's order is free), or plain SGD steps, the
  smooth surrogate the attack unrolls by default (see :func:`invert_update`);
- :func:`reconstruct`: the generic search (cosine distance, Adam, restarts);
- :func:`invert_update`: minimizes ``1 - cos(dummy update, observed update)`` plus a
  total-variation prior on the image-like inputs (CSI amplitude maps, depth images) with
  Adam, from ``restarts`` initializations drawn from public frames, and keeps the best;
- :func:`ssim` (scikit-image's), :func:`chamfer_cm` and :func:`match` score what came
  back against the frames the client really trained on.

Cosine matching ignores the update's scale, so clipping alone hides nothing; what a DP
mechanism's noise does to it is what ``umeda attack invert`` measures
(umeda_flwr/commands/invert.py). Framework-free: torch, numpy, scipy and scikit-image.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.func import functional_call

from umeda_flwr.nn.attention import twice_differentiable
from umeda_flwr.nn.model import SensorBatch, UmedaModel
from umeda_flwr.training import ACTION_LOSS_WEIGHT, task_loss

T = TypeVar("T")
# AdamW's constants in torch.optim.AdamW's defaults, as the clients train with them.
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
# Added under the square root of AdamW's second moment: sqrt has no derivative at 0 (a
# parameter whose gradient is exactly 0), and this moves the update by < 1e-7 of lr.
SQRT_FLOOR = 1e-30
#: The local training an attacker can unroll (:func:`invert_update`).
SURROGATES = ("sgd", "adamw")
# Modalities whose frames are images for the total-variation prior and SSIM.
IMAGE_MODALITIES = ("wifi-csi", "depth")


@dataclass
class DummyFrames:
    """The attacker's free variables: raw inputs per modality and the labels.

    ``raw`` maps a modality to an unconstrained tensor: CSI amplitudes are
    ``softplus(raw)`` (amplitudes are positive), every other input is ``raw`` itself.
    ``action_logits`` parametrize a soft action label.
    """

    raw: dict[str, Tensor]
    pose: Tensor
    location: Tensor
    action_logits: Tensor

    def parameters(self) -> list[Tensor]:
        """Every free tensor, for the attacker's optimizer."""
        return [*self.raw.values(), self.pose, self.location, self.action_logits]

    def inputs(self) -> dict[str, Tensor]:
        """The sensor inputs the raw variables stand for."""
        return {k: F.softplus(v) if k == "wifi-csi" else v for k, v in self.raw.items()}


@dataclass
class Inversion:
    """The best reconstruction: inputs, labels and how well its update matched."""

    inputs: dict[str, Tensor]
    pose: Tensor
    location: Tensor
    action: Tensor
    cosine_distance: float
    restart_distances: list[float] = field(default_factory=list)


def unrolled_update(
    model: UmedaModel,
    start: dict[str, Tensor],
    batches: Sequence[tuple[SensorBatch, Tensor, Tensor, Tensor]],
    *,
    lr: float,
    locator_lr: float,
    weight_decay: float,
    create_graph: bool = True,
    optimizer: str = "adamw",
    action_weight: float = ACTION_LOSS_WEIGHT,
) -> dict[str, Tensor]:
    """``params - start`` after one AdamW step per batch of ``batches``, from ``start``.

    ``optimizer="sgd"`` takes plain gradient steps ``p - lr g`` instead (no moments, no
    weight decay): the attacker's smooth surrogate, see :func:`invert_update`.

    ``start`` names the parameters that train (the rest stay as in ``model``); a batch is
    (inputs, pose, location, action) with the action as class probabilities. The update is
    torch.optim.AdamW's (decoupled weight decay, bias-corrected moments; the Wi-Fi
    locator's parameters at ``locator_lr``), with :data:`SQRT_FLOOR` under the square root.
    """
    if optimizer not in SURROGATES:
        raise ValueError(f"optimizer must be one of {SURROGATES}, got {optimizer!r}")
    locator = {f"wifi_locator.{k}" for k, _ in model.wifi_locator.named_parameters()}
    # Leaves of the unrolled graph: every step's gradient is taken with respect to them.
    params = {k: v.detach().clone().requires_grad_(True) for k, v in start.items()}
    m = {k: torch.zeros_like(v) for k, v in params.items()}
    v = {k: torch.zeros_like(p) for k, p in params.items()}
    beta1, beta2 = ADAM_BETAS
    for step, (batch, pose, location, action) in enumerate(batches, start=1):
        with twice_differentiable():
            out = functional_call(model, params, (batch,), strict=False)
        loss = task_loss(out, pose, location, action, action_weight=action_weight)
        grads = torch.autograd.grad(
            loss, list(params.values()), create_graph=create_graph, allow_unused=True
        )
        new = {}
        for (key, p), g in zip(params.items(), grads, strict=True):
            if g is None:  # torch's AdamW skips a parameter without a gradient
                new[key] = p
                continue
            rate = locator_lr if key in locator else lr
            if optimizer == "sgd":
                new[key] = p - rate * g
                continue
            m[key] = beta1 * m[key] + (1 - beta1) * g
            v[key] = beta2 * v[key] + (1 - beta2) * g * g
            m_hat = m[key] / (1 - beta1**step)
            v_hat = v[key] / (1 - beta2**step)
            decayed = p * (1 - rate * weight_decay)
            new[key] = decayed - rate * m_hat / (torch.sqrt(v_hat + SQRT_FLOOR) + ADAM_EPS)
        params = new
    return {k: params[k] - start[k] for k in start}


def cosine_distance(a: dict[str, Tensor], b: dict[str, Tensor]) -> Tensor:
    """``1 - cos`` of the two updates flattened over their common keys."""
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("the two updates share no parameter")
    x = torch.cat([a[k].reshape(-1) for k in keys])
    y = torch.cat([b[k].reshape(-1) for k in keys])
    return 1 - F.cosine_similarity(x, y, dim=0, eps=1e-12)


def total_variation(image: Tensor) -> Tensor:
    """Mean absolute difference of neighbours over the last two axes."""
    return (image[..., 1:, :] - image[..., :-1, :]).abs().mean() + (
        image[..., :, 1:] - image[..., :, :-1]
    ).abs().mean()


def invert_update(
    model: UmedaModel,
    received: dict[str, Tensor],
    update: dict[str, Tensor],
    template: SensorBatch,
    prior: list[DummyFrames],
    *,
    steps: int,
    batch_size: int,
    lr: float,
    locator_lr: float,
    weight_decay: float,
    iterations: int = 200,
    attack_lr: float = 0.05,
    tv: float = 1e-2,
    surrogate: str = "sgd",
    generator: torch.Generator,
    action_weight: float = ACTION_LOSS_WEIGHT,
) -> Inversion:
    """The dummy frames whose unrolled training best reproduces ``update``.

    ``update`` (observed minus received, on the keys that trained) is matched by
    :func:`unrolled_update` from ``received``; ``template`` gives the masks, presence flags
    and Wi-Fi frames of ``steps * batch_size`` dummy frames (the attacker assumes every
    point real and every stream present). Each entry of ``prior`` is one restart's
    initialization (public frames, ``steps * batch_size`` of them), jittered with
    ``generator``; the restart with the smallest cosine distance wins.

    ``surrogate`` is the training the attacker unrolls: ``"adamw"`` the clients' own, or
    ``"sgd"`` (default) plain gradient steps. AdamW's first step is ``lr sign(g)`` wherever
    ``|g| >> eps``: exact, but a step function of the frames, with no gradient for the
    attack to descend (measured: cosine distance 0.70 after 200 iterations on the default
    model, CSI SSIM below the attack's own start). The SGD direction ``-g`` is smooth and
    correlates with ``sign(g)``; it recovered more (docs/running.md).
    """
    if surrogate not in SURROGATES:
        raise ValueError(f"surrogate must be one of {SURROGATES}, got {surrogate!r}")
    if not prior:
        raise ValueError("invert_update needs at least one initialization (restart)")
    keys = [k for k in update if k in received]
    start = {k: received[k].detach().float() for k in keys}
    target = {k: update[k].detach().float() for k in keys}
    model.train()

    def update_of(dummy: DummyFrames) -> dict[str, Tensor]:
        batches = _dummy_batches(dummy, template, steps, batch_size)
        return unrolled_update(
            model,
            start,
            batches,
            lr=lr,
            locator_lr=locator_lr,
            weight_decay=weight_decay,
            optimizer=surrogate,
            action_weight=action_weight,
        )

    def image_prior(dummy: DummyFrames) -> Tensor:
        images = [_image(k, v) for k, v in dummy.inputs().items() if k in IMAGE_MODALITIES]
        return tv * sum((total_variation(x) for x in images), torch.zeros(()))

    best, distance, distances = reconstruct(
        update_of,
        target,
        prior,
        variables=DummyFrames.parameters,
        penalty=image_prior,
        iterations=iterations,
        lr=attack_lr,
        generator=generator,
    )
    return Inversion(
        inputs={k: v.detach() for k, v in best.inputs().items()},
        pose=best.pose.detach(),
        location=best.location.detach(),
        action=best.action_logits.detach().argmax(-1),
        cosine_distance=distance,
        restart_distances=distances,
    )


def reconstruct(
    update_of: Callable[[T], dict[str, Tensor]],
    target: dict[str, Tensor],
    starts: Sequence[T],
    *,
    variables: Callable[[T], list[Tensor]],
    penalty: Callable[[T], Tensor] | None = None,
    iterations: int,
    lr: float,
    jitter: float = 0.05,
    generator: torch.Generator,
) -> tuple[T, float, list[float]]:
    """The free variables whose ``update_of`` is closest in cosine to ``target``.

    From each of ``starts`` (a structure whose tensors ``variables`` lists, copied, then
    jittered by ``N(0, jitter^2)``), ``iterations`` Adam steps at ``lr`` (cosine-annealed) on
    :func:`cosine_distance` plus ``penalty``; returns the best restart's variables, its
    cosine distance and every restart's.
    """
    best: tuple[float, T] | None = None
    distances = []
    for init in starts:
        dummy = copy.deepcopy(init)
        free = variables(dummy)
        with torch.no_grad():
            for tensor in free:
                tensor.add_(jitter * torch.randn(tensor.shape, generator=generator))
        for tensor in free:
            tensor.requires_grad_(True)
        optimizer = torch.optim.Adam(free, lr=lr)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, iterations)
        last = float("inf")
        for _ in range(iterations):
            optimizer.zero_grad(set_to_none=True)
            loss = cosine_distance(update_of(dummy), target)
            last = float(loss.detach())
            if penalty is not None:
                loss = loss + penalty(dummy)
            loss.backward()
            optimizer.step()
            schedule.step()
        last = float(cosine_distance(update_of(dummy), target).detach())  # where it ended
        distances.append(last)
        if best is None or last < best[0]:
            best = (last, dummy)
    if best is None:
        raise ValueError("reconstruct needs at least one start")
    return best[1], best[0], distances


def _dummy_batches(
    dummy: DummyFrames, template: SensorBatch, steps: int, batch_size: int
) -> list[tuple[SensorBatch, Tensor, Tensor, Tensor]]:
    inputs = dummy.inputs()
    probs = dummy.action_logits.softmax(-1)
    batches = []
    for k in range(steps):
        rows = slice(k * batch_size, (k + 1) * batch_size)
        batch = SensorBatch(
            inputs={name: value[rows] for name, value in inputs.items()},
            masks={name: value[rows] for name, value in template.masks.items()},
            present={name: value[rows] for name, value in template.present.items()},
            wifi_frame=None if template.wifi_frame is None else template.wifi_frame[rows],
        )
        batches.append((batch, dummy.pose[rows], dummy.location[rows], probs[rows]))
    return batches


def _image(modality: str, value: Tensor) -> Tensor:
    """The 2-D map a modality's frame is seen as: CSI (subcarriers, antennas x packets)."""
    if modality == "wifi-csi":  # (B, A, S, P) -> (B, S, A * P)
        b, a, s, p = value.shape
        return value.permute(0, 2, 1, 3).reshape(b, s, a * p)
    return value


def csi_image(csi: np.ndarray) -> np.ndarray:
    """A CSI frame ``(A, S, P)`` as the min-max normalized map ``(S, A * P)`` in [0, 1].

    The model standardizes each frame (gain differs from box to box), so a frame's scale
    and offset cannot be recovered; its shape is what SSIM compares.
    """
    image = _image("wifi-csi", torch.as_tensor(csi)[None])[0].numpy().astype(np.float64)
    low, high = image.min(), image.max()
    return (image - low) / (high - low) if high > low else np.zeros_like(image)


def ssim(truth: np.ndarray, guess: np.ndarray, *, data_range: float) -> float:
    """scikit-image's structural similarity of two 2-D maps (7 x 7 window or smaller)."""
    from skimage.metrics import structural_similarity  # noqa: PLC0415 - optional at import

    truth, guess = np.asarray(truth, np.float64), np.asarray(guess, np.float64)
    side = min(truth.shape)
    window = min(7, side if side % 2 else side - 1)
    return float(structural_similarity(truth, guess, data_range=data_range, win_size=window))


def chamfer_cm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance of two point sets ``(n, 3)``, ``(m, 3)`` in metres, in cm.

    The mean distance from each point of one set to its nearest point of the other,
    averaged over both directions.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("the Chamfer distance needs two non-empty point sets")
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return float(100.0 * 0.5 * (d.min(1).mean() + d.min(0).mean()))


def match(cost: np.ndarray) -> np.ndarray:
    """For each reconstruction (row), the true frame (column) of a minimum-cost assignment.

    A batch's order is free (its loss is a mean), so a reconstruction is scored against
    the frame of its batch the assignment gives it; with fewer columns than rows the rows
    left over get -1.
    """
    from scipy.optimize import linear_sum_assignment  # noqa: PLC0415

    rows, cols = linear_sum_assignment(np.asarray(cost, np.float64))
    assigned = np.full(np.shape(cost)[0], -1, dtype=np.int64)
    assigned[rows] = cols
    return assigned


def point_set(points: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The real points' ``x, y, z`` of a cloud ``(P, C)``."""
    points = np.asarray(points)
    if mask is not None:
        points = points[np.asarray(mask, bool)]
    return points[:, :3]


__all__ = [
    "IMAGE_MODALITIES",
    "SURROGATES",
    "DummyFrames",
    "Inversion",
    "chamfer_cm",
    "cosine_distance",
    "csi_image",
    "invert_update",
    "reconstruct",
    "match",
    "point_set",
    "ssim",
    "total_variation",
    "unrolled_update",
]
