"""Does the final model give its training frames away? A loss-threshold membership attack.

The attacker holds the released global model and a frame, and guesses "this frame was in
some client's training split" when the model's loss on it is low (Yeom et al., 2018: the
loss threshold attack; every training frame was seen by the model, a held-out frame was
not). Framework-free:

- :func:`frame_losses`: the training loss of each frame (``training.sample_losses``, the
  same terms and weights the clients minimize);
- :func:`auc`: the area under the attack's ROC curve, the probability that a random member
  has a lower loss than a random non-member (ties count one half), 0.5 = no information;
- :func:`advantage`: the best threshold's true-positive minus false-positive rate (the
  membership advantage, which bounds what any threshold on this score reveals);
- :func:`membership_report`: both per client (members: its training split; non-members:
  its own held-out split, frames of the same people, rooms and sensors the model never
  trained on) and pooled over all clients with one threshold.

``umeda attack membership RUN_FOLDER`` (umeda_flwr/commands/attack.py) runs it on a run
folder. A differentially private run bounds the advantage of *any* attack on a client's
data through its epsilon; this measures what one simple attack reaches, not the bound.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from umeda_flwr.nn.model import UmedaModel
from umeda_flwr.training import TensorData, sample_losses


@torch.no_grad()
def frame_losses(model: UmedaModel, data: TensorData, *, batch_size: int = 256) -> np.ndarray:
    """The training loss of every frame of ``data`` under ``model`` (eval mode), ``(n,)``."""
    model.eval()
    losses = []
    for start in range(0, len(data), batch_size):
        batch, pose, location, action = data.take(
            torch.arange(start, min(start + batch_size, len(data)))
        )
        losses.append(sample_losses(model(batch), pose, location, action))
    return torch.cat(losses).to(torch.float64).numpy()


def auc(member_losses: np.ndarray, nonmember_losses: np.ndarray) -> float:
    """P(a member's loss < a non-member's loss) + P(equal) / 2: the loss attack's ROC AUC."""
    members = np.asarray(member_losses, dtype=np.float64)
    others = np.sort(np.asarray(nonmember_losses, dtype=np.float64))
    if len(members) == 0 or len(others) == 0:
        raise ValueError("the AUC needs at least one member and one non-member")
    above = len(others) - np.searchsorted(others, members, side="right")
    ties = np.searchsorted(others, members, side="right") - np.searchsorted(
        others, members, side="left"
    )
    return float((above.sum() + 0.5 * ties.sum()) / (len(members) * len(others)))


def advantage(member_losses: np.ndarray, nonmember_losses: np.ndarray) -> float:
    """The membership advantage: max over t of P(member loss <= t) - P(other loss <= t)."""
    members = np.sort(np.asarray(member_losses, dtype=np.float64))
    others = np.sort(np.asarray(nonmember_losses, dtype=np.float64))
    if len(members) == 0 or len(others) == 0:
        raise ValueError("the advantage needs at least one member and one non-member")
    thresholds = np.concatenate([members, others])
    tpr = np.searchsorted(members, thresholds, side="right") / len(members)
    fpr = np.searchsorted(others, thresholds, side="right") / len(others)
    return float(max(0.0, (tpr - fpr).max()))


def roc_curve(
    member_losses: np.ndarray, nonmember_losses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """False- and true-positive rates of the threshold attack, from (0, 0) to (1, 1)."""
    members = np.sort(np.asarray(member_losses, dtype=np.float64))
    others = np.sort(np.asarray(nonmember_losses, dtype=np.float64))
    thresholds = np.unique(np.concatenate([members, others]))
    tpr = np.searchsorted(members, thresholds, side="right") / len(members)
    fpr = np.searchsorted(others, thresholds, side="right") / len(others)
    return np.concatenate([[0.0], fpr]), np.concatenate([[0.0], tpr])


@dataclass(frozen=True)
class ClientFrames:
    """One client's frame losses: its training split (members) and held-out split."""

    partition_id: int
    profile: str
    member_losses: np.ndarray
    nonmember_losses: np.ndarray


def _scores(members: np.ndarray, others: np.ndarray) -> dict[str, float]:
    return {
        "auc": auc(members, others),
        "advantage": advantage(members, others),
        "member_loss": float(np.mean(members)),
        "nonmember_loss": float(np.mean(others)),
    }


def membership_report(clients: Sequence[ClientFrames]) -> dict[str, object]:
    """AUC and advantage per client, per sensor profile and pooled (one global threshold)."""
    if not clients:
        raise ValueError("a membership report needs at least one client")
    per_client = [
        {
            "partition-id": c.partition_id,
            "profile": c.profile,
            "members": len(c.member_losses),
            "nonmembers": len(c.nonmember_losses),
            **_scores(c.member_losses, c.nonmember_losses),
        }
        for c in clients
    ]
    profiles = {}
    for profile in sorted({c.profile for c in clients}):
        mine = [c for c in clients if c.profile == profile]
        profiles[profile] = _scores(
            np.concatenate([c.member_losses for c in mine]),
            np.concatenate([c.nonmember_losses for c in mine]),
        )
    pooled = _scores(
        np.concatenate([c.member_losses for c in clients]),
        np.concatenate([c.nonmember_losses for c in clients]),
    )
    return {
        "clients": per_client,
        "profiles": profiles,
        "pooled": pooled,
        "mean_client_auc": float(np.mean([c["auc"] for c in per_client])),
        "max_client_advantage": float(max(c["advantage"] for c in per_client)),
    }


__all__ = [
    "ClientFrames",
    "advantage",
    "auc",
    "frame_losses",
    "membership_report",
    "roc_curve",
]
