"""``umeda bench sglt``: forward+backward of one attention layer, LAT vs SGLT vs softmax.

One :class:`~umeda_flwr.nn.attention.MultiHeadAttention` layer per kind with the same
weights: LAT (linear attention, gate ``"none"``), SGLT (soft spectral gate) and exact softmax
attention. A unit of work is the forward pass on ``(B, L, d_model)`` inputs plus the
backward pass of a fixed random output gradient into the weights and the input. The batch
is ``max(1, tokens // L)``, so every row does about the same linear-attention work and
softmax's quadratic growth shows directly.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

import torch

from umeda_flwr.bench.timing import (
    environment,
    interleaved,
    memory_note,
    peak_memory_mb,
    resolve_device,
)
from umeda_flwr.config import ModelConfig
from umeda_flwr.nn.attention import MultiHeadAttention

#: (d_model, heads, random features per head) of the paper's encoder.
PAPER_SIZE = (256, 8, 256)
LENGTHS = (256, 512, 1024, 2048)
KINDS = ("lat", "sglt", "softmax")


def default_size() -> tuple[int, int, int]:
    """(d_model, heads, features) of the default :class:`~umeda_flwr.config.ModelConfig`."""
    cfg = ModelConfig()
    return cfg.d_model, cfg.heads, cfg.features


def _layers(
    d_model: int, heads: int, features: int, device: torch.device, seed: int
) -> dict[str, MultiHeadAttention]:
    cfg = ModelConfig()
    layers: dict[str, MultiHeadAttention] = {}
    for kind in KINDS:
        torch.manual_seed(seed)  # same projections for every kind
        layers[kind] = MultiHeadAttention(
            d_model,
            heads,
            kind=kind,
            num_features=features,
            gate=cfg.gate,
            tau=cfg.tau,
            beta=cfg.beta,
        ).to(device)
    return layers


def _step(layer: MultiHeadAttention, x: torch.Tensor, grad: torch.Tensor) -> Callable[[], None]:
    def run() -> None:
        layer.zero_grad(set_to_none=True)
        x.grad = None
        layer(x).backward(grad)

    return run


def run(
    *,
    sizes: Sequence[tuple[int, int, int]] | None = None,
    lengths: Sequence[int] = LENGTHS,
    tokens: int = 4096,
    repeats: int = 9,
    warmup: int = 2,
    device: str = "cpu",
    softmax: bool = True,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the benchmark; one row per (size, L).

    Parameters
    ----------
    sizes
        ``(d_model, heads, features)`` triples; the paper size and the default model size if
        omitted.
    lengths
        Sequence lengths ``L``.
    tokens
        Tokens per batch: ``B = max(1, tokens // L)``.
    repeats, warmup
        Timed (interleaved) and untimed calls of each kind per row.
    device
        ``"cpu"`` or ``"cuda"``.
    softmax
        Also time softmax attention (it is the quadratic reference, the slowest at large L).
    seed
        Seed of the weights and inputs.
    progress
        One line per row on stderr.

    Returns
    -------
    dict
        ``{"rows": [...], "config": {...}}``; times in ms, peak memory in MiB.

    """
    dev = resolve_device(device)
    sizes = list(sizes) if sizes is not None else [PAPER_SIZE, default_size()]
    kinds = KINDS if softmax else KINDS[:2]
    rows = []
    for d_model, heads, features in sizes:
        layers = _layers(d_model, heads, features, dev, seed)
        for length in lengths:
            batch = max(1, tokens // length)
            gen = torch.Generator().manual_seed(seed)
            x = torch.randn(batch, length, d_model, generator=gen).to(dev).requires_grad_()
            grad = torch.randn(batch, length, d_model, generator=gen).to(dev)
            steps = {k: _step(layers[k], x, grad) for k in kinds}
            t = interleaved(steps, repeats=repeats, warmup=warmup, device=dev, reference="lat")
            row: dict[str, Any] = {
                "d_model": d_model,
                "heads": heads,
                "features": features,
                "L": length,
                "batch": batch,
            }
            for k in kinds:
                row[f"{k}_ms"] = 1e3 * t[k]["median_s"]
            for k in kinds:
                row[f"{k}_ms_range"] = [1e3 * t[k]["min_s"], 1e3 * t[k]["max_s"]]
            row["sglt_over_lat"] = t["sglt"]["ratio"]
            row["sglt_over_lat_cpu"] = t["sglt"]["cpu_ratio"]
            row["sglt_over_lat_range"] = [t["sglt"]["ratio_min"], t["sglt"]["ratio_max"]]
            if softmax:
                row["softmax_over_sglt"] = t["softmax"]["median_s"] / t["sglt"]["median_s"]
                row["softmax_over_sglt_cpu"] = (
                    t["softmax"]["cpu_median_s"] / t["sglt"]["cpu_median_s"]
                )
            for k in kinds:
                row[f"{k}_peak_mb"] = peak_memory_mb(steps[k], dev)
            rows.append(row)
            if progress:
                print(
                    f"sglt: d={d_model} L={length} B={batch}: lat {row['lat_ms']:.1f} ms, "
                    f"sglt {row['sglt_ms']:.1f} ms ({row['sglt_over_lat']:.3f}x)"
                    + (f", softmax {row['softmax_ms']:.1f} ms" if softmax else ""),
                    file=sys.stderr,
                    flush=True,
                )
    return {
        "rows": rows,
        "config": {
            "tokens": tokens,
            "repeats": repeats,
            "warmup": warmup,
            "gate": ModelConfig().gate,
            "tau": ModelConfig().tau,
            "beta": ModelConfig().beta,
            "work": "forward + backward of one layer (weights and input gradients)",
            "memory": memory_note(dev),
            "targets": {"sglt_over_lat_max": 1.10, "softmax_over_sglt_min_at_L_ge_1024": 2.0},
            **environment(dev),
        },
    }
