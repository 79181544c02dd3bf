"""Server-side aggregation of UMEDA updates, framework-free (Alg. UMEDA, server part).

- :func:`modality_aware_average` (DESIGN 3.8): each key is averaged over the clients that
  trained it, weighted by their examples; a key nobody trained keeps its global value. A
  Wi-Fi-only client's untouched LiDAR tokenizer therefore does not drag the average back.
- :func:`aggregate_kernels` (DESIGN 3.1, 3.9, 3.10): every SGLT layer's kernel block
  ``theta_M`` (its value projection) is updated by Diff-GNO. Each client's update
  ``Delta M_k`` is projected onto the global top-r singular bases, the per-layer ``r x r``
  coefficients of one client are concatenated into one diffusion state (so layers never mix
  across clients, and one score model sees the joint law of all layers), the consensus is
  mapped back with ``U_r Theta* W_r^T``, optionally plus the weighted mean of the
  out-of-subspace residual, and applied with server step ``eta_s``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from umeda_flwr.diffusion.diffgno import (
    DiffGNOAggregator,
    project,
    reconstruct,
    singular_bases,
    torch_threads,
)

RESIDUALS = ("drop", "fedavg")
KERNEL_AGGREGATIONS = ("diffgno", "fedavg")


def modality_aware_average(
    global_state: Mapping[str, np.ndarray],
    client_states: Sequence[Mapping[str, np.ndarray]],
    trained: Sequence[set[str]],
    weights: Sequence[float],
    *,
    keys: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Per-key weighted mean over the clients that trained the key (all ``keys`` by default)."""
    if not len(client_states) == len(trained) == len(weights):
        raise ValueError("client_states, trained and weights must have one entry per client")
    out: dict[str, np.ndarray] = {}
    for key in global_state if keys is None else keys:
        idx = [i for i, t in enumerate(trained) if key in t]
        if not idx:
            out[key] = np.array(global_state[key], copy=True)
            continue
        w = np.asarray([weights[i] for i in idx], dtype=np.float64)
        stacked = np.stack([np.asarray(client_states[i][key], dtype=np.float64) for i in idx])
        mean = np.tensordot(w / w.sum(), stacked, axes=1)
        out[key] = mean.astype(np.asarray(global_state[key]).dtype)
    return out


@dataclass
class KernelReport:
    """What the kernel aggregation did this round (for the log and results)."""

    clients: int
    state_dim: int
    consensus_norm: float
    residual_norm: float


def aggregate_kernels(
    global_kernels: Mapping[str, np.ndarray],
    client_kernels: Sequence[Mapping[str, np.ndarray]],
    weights: Sequence[float],
    *,
    aggregator: DiffGNOAggregator,
    rank: int,
    eta_s: float = 1.0,
    residual: str = "drop",
) -> tuple[dict[str, np.ndarray], KernelReport]:
    """New kernel blocks ``theta_M + eta_s * Delta M*`` from the clients' kernels.

    ``global_kernels`` maps each layer's kernel key to its ``d x d`` global value; every
    client in ``client_kernels`` has all of them (every client trains the encoder).
    """
    if residual not in RESIDUALS:
        raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
    if not client_kernels:
        raise ValueError("no client kernels to aggregate")
    # The server shares its cores with whatever else runs (Ray actors in a simulation);
    # small linear algebra is many times faster on one thread than on oversubscribed ones.
    with torch_threads(aggregator.num_threads):
        keys = list(global_kernels)
        w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        w = (w / w.sum()).to(torch.float32)
        bases, deltas, thetas = {}, {}, {}
        for key in keys:
            theta = thetas[key] = torch.as_tensor(
                np.asarray(global_kernels[key]), dtype=torch.float32
            )
            bases[key] = singular_bases(theta, rank)
            local = torch.from_numpy(
                np.stack([np.asarray(c[key], dtype=np.float32) for c in client_kernels])
            )
            deltas[key] = local - theta
        # One state per client: its per-layer coefficients side by side, (n, layers * r^2).
        states = torch.cat([project(deltas[k], *bases[k]) for k in keys], dim=1)
        consensus = aggregator.aggregate(states)
        out, residual_sq = {}, 0.0
        for i, key in enumerate(keys):
            theta_star = consensus[i * rank * rank : (i + 1) * rank * rank]
            update = reconstruct(theta_star, *bases[key])
            if residual == "fedavg":
                # The projection is linear, so the mean of the out-of-subspace parts is the
                # out-of-subspace part of the mean: one d x d product instead of one per client.
                mean = torch.tensordot(w, deltas[key], dims=1)
                outside = mean - reconstruct(project(mean, *bases[key]), *bases[key])
                residual_sq += float(outside.pow(2).sum())
                update = update + outside
            dtype = np.asarray(global_kernels[key]).dtype
            out[key] = (thetas[key] + eta_s * update).numpy().astype(dtype)
        report = KernelReport(
            clients=len(client_kernels),
            state_dim=int(states.shape[1]),
            consensus_norm=float(consensus.norm()),
            residual_norm=residual_sq**0.5,
        )
        return out, report
