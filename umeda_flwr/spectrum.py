"""The spectra of a trained model's SGLT kernels: what the spectral gate actually sees.

Every attention head of every layer builds the kernel ``phi(K)^T V`` (``m x d_h``) for each
sample before the gate filters its singular values (``umeda_flwr.nn.attention``).
:func:`kernel_spectra` records those kernels' relative singular values ``s_i / s_1`` over a
data set, and :func:`spectrum_report` summarizes them for a run folder: quantiles per index
and how many singular values a hard gate at threshold ``tau`` would keep. ``umeda spectrum
RUN_DIR`` prints the report; docs/results.md uses it to explain the gate and rank sweeps.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

import umeda_flwr.nn.attention as attention
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_global, num_actions
from umeda_flwr.nn.model import UmedaModel, build_model
from umeda_flwr.training import TensorData, predict, to_tensors

TAUS = (0.05, 0.2, 0.35, 0.5, 0.7, 0.85)
QUANTILES = (0.1, 0.5, 0.9)


@contextmanager
def recorded_kernels() -> Iterator[list[Tensor]]:
    """Collect every kernel ``phi(K)^T V`` handed to the spectral gate, ``(..., m, d_h)`` each.

    The gate is looked up in :mod:`umeda_flwr.nn.attention` at call time, so it is wrapped
    there for the duration of the block and restored afterwards, also on error.
    """
    kernels: list[Tensor] = []
    gate = attention.spectral_gate

    def record(kv: Tensor, **kwargs: Any) -> Tensor:
        kernels.append(kv.detach().reshape(-1, *kv.shape[-2:]).clone())
        return gate(kv, **kwargs)

    attention.spectral_gate = record
    try:
        yield kernels
    finally:
        attention.spectral_gate = gate


def kernel_spectra(model: UmedaModel, data: Iterable[TensorData]) -> Tensor:
    """``s_i / s_1`` (descending, float64) of every kernel the model builds on ``data``.

    One row per (sample, layer, head); kernels that are exactly zero are left out.
    """
    with torch.no_grad(), recorded_kernels() as kernels:
        for group in data:
            predict(model, group)
    if not kernels:
        raise ValueError("the model built no attention kernel on this data")
    s = torch.linalg.svdvals(torch.cat(kernels).to(torch.float64))
    s = s[s[:, 0] > 0]
    return s / s[:, :1]


def summarize(ratios: Tensor, *, taus: Sequence[float] = TAUS) -> dict[str, Any]:
    """Quantiles of ``s_i / s_1`` per index and the singular values a hard gate keeps."""
    q = torch.quantile(ratios, torch.tensor(QUANTILES, dtype=ratios.dtype), dim=0)
    return {
        "kernels": int(ratios.shape[0]),
        "width": int(ratios.shape[1]),
        "quantiles": {
            f"p{round(100 * p)}": row.tolist() for p, row in zip(QUANTILES, q, strict=True)
        },
        # Hard gate (attention._projector): keep s_i with s_i / s_1 > tau; s_1 always stays.
        "hard_gate_kept_mean": {str(t): float((ratios > t).sum(1).double().mean()) for t in taus},
        "rank_one_share": {str(t): float((ratios[:, 1] <= t).double().mean()) for t in taus},
    }


def spectrum_report(run_dir: Path) -> dict[str, Any]:
    """:func:`summarize` for the final model of a run folder, on its global held-out set."""
    run_dir = Path(run_dir)
    for name in ("results.json", "model.pt"):
        if not (run_dir / name).is_file():
            raise FileNotFoundError(f"{run_dir} has no {name}: not a finished UMEDA run folder")
    cfg = UmedaConfig.from_run_config(json.loads((run_dir / "results.json").read_text())["config"])
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    model.load_state_dict(torch.load(run_dir / "model.pt"))
    ratios = kernel_spectra(model, [to_tensors(data) for _, data in load_global(cfg)])
    return {"run": str(run_dir), "gate": cfg.model.gate, **summarize(ratios)}
