"""Do the clients' encoders see their data alike? Kernel MMD between clients' embeddings.

The paper claims that Diff-GNO aligns heterogeneous clients: their representations grow
closer over the rounds. This module measures that on a trained model, framework-free:

- :func:`embeddings`: the encoder's features of each sample, what every task head reads
  (the summary token and the mean of the tokens after the last SGLT layer, ``2 d`` wide);
- :func:`mmd2`: the squared maximum mean discrepancy between two sets of embeddings under
  an RBF kernel, the biased (V-statistic) estimate, which is exactly 0 for identical sets;
- :func:`median_bandwidth`: the kernel width, the median pairwise distance of the pooled
  embeddings (the usual heuristic), so one width serves every pair of a report;
- :func:`alignment_report`: per client, the MMD to every other client and to the pooled set
  of all clients; :func:`pca_2d` projects the embeddings for a figure.

``umeda analyze alignment RUN_FOLDER`` (umeda_flwr/commands/analyze.py) runs the report on
a run folder's final model and the run's clients' data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from umeda_flwr.nn.model import UmedaModel
from umeda_flwr.training import TensorData, predict


def pairwise_sq_dists(x: Tensor, y: Tensor) -> Tensor:
    """``|x_i - y_j|^2`` for rows of ``x`` ``(n, p)`` and ``y`` ``(m, p)``, in float64, >= 0."""
    x, y = x.to(torch.float64), y.to(torch.float64)
    d = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T
    return d.clamp_min(0.0)


def median_bandwidth(sets: Sequence[Tensor]) -> float:
    """Median distance between distinct rows of the pooled ``sets``; 1.0 if all coincide."""
    pooled = torch.cat([s.to(torch.float64) for s in sets])
    if len(pooled) < 2:
        raise ValueError("the median bandwidth needs at least two embeddings")
    d = pairwise_sq_dists(pooled, pooled)
    upper = d[torch.triu_indices(len(pooled), len(pooled), offset=1).unbind()]
    median = float(upper.sqrt().median())
    return median if median > 0 else 1.0


def mmd2(x: Tensor, y: Tensor, *, bandwidth: float) -> float:
    """Biased squared MMD of ``x`` and ``y`` with kernel ``exp(-|a - b|^2 / (2 h^2))``.

    ``mean k(x, x') + mean k(y, y') - 2 mean k(x, y)`` over all pairs, diagonals included:
    0 for identical sets, at most 2, and it grows with the distance between the sets.
    """
    if len(x) == 0 or len(y) == 0:
        raise ValueError("MMD needs two non-empty sets")
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0, got {bandwidth}")

    def k(a: Tensor, b: Tensor) -> float:
        return float(torch.exp(-pairwise_sq_dists(a, b) / (2.0 * bandwidth**2)).mean())

    return max(k(x, x) + k(y, y) - 2.0 * k(x, y), 0.0)


@torch.no_grad()
def embeddings(model: UmedaModel, data: TensorData) -> Tensor:
    """The encoder's features of every row of ``data`` (what the heads read), ``(n, 2 d)``."""
    captured: list[Tensor] = []
    hook = model.pose_head.register_forward_hook(lambda _m, args, _out: captured.append(args[0]))
    try:
        predict(model, data)
    finally:
        hook.remove()
    return torch.cat(captured).detach().to(torch.float32)


def pca_2d(x: Tensor) -> Tensor:
    """The rows of ``x`` on their first two principal axes, ``(n, 2)``."""
    centred = x.to(torch.float64) - x.to(torch.float64).mean(0)
    _, _, vh = torch.linalg.svd(centred, full_matrices=False)
    return (centred @ vh[:2].T).to(torch.float32)


@dataclass(frozen=True)
class ClientEmbeddings:
    """One client's embeddings, with what it is and the scene of each row."""

    partition_id: int
    profile: str
    features: Tensor
    scenes: np.ndarray


def alignment_report(clients: Sequence[ClientEmbeddings]) -> dict[str, object]:
    """Pairwise MMD between clients and each client's MMD to the pooled set of all of them.

    One bandwidth (the pooled median) for every pair. ``within_profile`` / ``across_profile``
    average the pairwise MMD over pairs of the same sensor profile and of different ones.
    """
    if len(clients) < 2:
        raise ValueError("an alignment report needs at least two clients")
    sets = [c.features for c in clients]
    pooled = torch.cat(sets)
    h = median_bandwidth(sets)
    n = len(clients)
    matrix = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            matrix[i, j] = matrix[j, i] = np.sqrt(mmd2(sets[i], sets[j], bandwidth=h))
    to_pooled = [float(np.sqrt(mmd2(s, pooled, bandwidth=h))) for s in sets]
    same = [matrix[i, j] for i in range(n) for j in range(i + 1, n) if _same(clients, i, j)]
    other = [matrix[i, j] for i in range(n) for j in range(i + 1, n) if not _same(clients, i, j)]
    return {
        "bandwidth": h,
        "clients": [
            {"partition-id": c.partition_id, "profile": c.profile, "samples": len(c.features)}
            for c in clients
        ],
        "mmd": matrix.tolist(),
        "mmd_to_pooled": to_pooled,
        "mean_pairwise": float(matrix[np.triu_indices(n, 1)].mean()),
        "within_profile": float(np.mean(same)) if same else None,
        "across_profile": float(np.mean(other)) if other else None,
    }


def _same(clients: Sequence[ClientEmbeddings], i: int, j: int) -> bool:
    return clients[i].profile == clients[j].profile


__all__ = [
    "ClientEmbeddings",
    "alignment_report",
    "embeddings",
    "median_bandwidth",
    "mmd2",
    "pairwise_sq_dists",
    "pca_2d",
]
