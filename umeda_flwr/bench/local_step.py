"""``umeda bench local-step``: a client's local training step, per sensor profile and variant.

The Quickstart's run time is the clients' local training: 12 clients x ``local-steps``
AdamW steps a round on two simulation workers (docs/results.md). A unit of work here is
``steps`` calls of :func:`~umeda_flwr.training.train_local` on the training split of one
client of each profile of the default federation (partition ids 0 to 3: A-wifi, B, C,
A-lidar), from a fresh model, exactly as the ClientApp trains. The variants change one
thing each against the run config's model (``default``):

- ``features-32``: 32 FAVOR+ features per head (the default until 2026-12-22, 16 since);
- ``unfused-adamw``: torch's per-parameter AdamW loop instead of the fused kernel.

Every variant runs interleaved with ``default`` on the same batches, so the ratios are
comparable on a busy machine.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Any

import torch

from umeda_flwr.bench.timing import environment, interleaved
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, num_actions
from umeda_flwr.nn.model import build_model
from umeda_flwr.seeds import derived_generator
from umeda_flwr.training import TensorData, to_tensors, train_local

#: Partition ids of one client per profile in the default federation (types A, B, C cycled).
PROFILE_CLIENTS = {"A-wifi": 0, "B": 1, "C": 2, "A-lidar": 3}
VARIANTS = ("default", "features-32", "unfused-adamw")


def _unit(cfg: UmedaConfig, data: TensorData, variant: str, steps: int) -> Callable[[], Any]:
    model_cfg = cfg.model
    if variant == "features-32":
        model_cfg = dataclasses.replace(model_cfg, features=32)
    fused = variant != "unfused-adamw"

    def run() -> Any:
        model = build_model(model_cfg, num_actions=num_actions(cfg), seed=cfg.seed)
        return train_local(
            model,
            data,
            steps=steps,
            batch_size=cfg.batch_size,
            lr=cfg.round_lr(1),
            weight_decay=cfg.weight_decay,
            locator_lr=cfg.locator_lr(1),
            logit_adjustment=cfg.logit_adjustment,
            action_weight=cfg.action_loss_weight,
            generator=derived_generator(cfg.seed, 0),
            fused=fused,
        )

    return run


def run(
    *,
    run_config: dict[str, Any] | None = None,
    profiles: tuple[str, ...] = tuple(PROFILE_CLIENTS),
    steps: int = 10,
    repeats: int = 5,
    warmup: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Time ``steps`` local steps per profile and variant; per-step medians and ratios."""
    unknown = sorted(set(profiles) - set(PROFILE_CLIENTS))
    if unknown:
        raise ValueError(f"unknown profiles {unknown}; expected some of {list(PROFILE_CLIENTS)}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    cfg = UmedaConfig.from_run_config(run_config or {})
    num_partitions = max(PROFILE_CLIENTS.values()) + 1
    rows = []
    for profile in profiles:
        client = load_client(cfg, PROFILE_CLIENTS[profile], num_partitions)
        data = to_tensors(client.train)
        if progress:
            print(f"[bench local-step] {profile}: {len(data)} samples", file=sys.stderr)
        units = {v: _unit(cfg, data, v, steps) for v in VARIANTS}
        timed = interleaved(units, repeats=repeats, warmup=warmup, reference="default")
        for variant in VARIANTS:
            t = timed[variant]
            rows.append(
                {
                    "profile": profile,
                    "variant": variant,
                    "step_ms": 1000 * t["median_s"] / steps,
                    "step_cpu_ms": 1000 * t["cpu_median_s"] / steps,
                    "ratio": t["ratio"],
                    "cpu_ratio": t["cpu_ratio"],
                }
            )
    config = {
        "steps": steps,
        "repeats": repeats,
        "batch_size": cfg.batch_size,
        "features": cfg.model.features,
        **environment(torch.device("cpu")),
    }
    return {"rows": rows, "config": config}
