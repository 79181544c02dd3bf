"""``umeda bench local-step``: a client's local training step, per sensor profile and variant.

The Quickstart's run time is the clients' local training: 12 clients x ``local-steps``
AdamW steps a round on two simulation workers (docs/results.md). A unit of work here is one
client's round-1 training (:func:`~umeda_flwr.training.client_training`, as the ClientApp
runs it) cut to ``steps`` steps, from a fresh model, for one client of each profile of the
default federation (partition ids 0 to 3: A-wifi, B, C, A-lidar). The variants change one
thing each against the run config's (``default``):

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
from umeda_flwr.training import TensorData, client_training, to_tensors

#: Partition ids of one client per profile in the default federation (types A, B, C cycled).
PROFILE_CLIENTS = {"A-wifi": 0, "B": 1, "C": 2, "A-lidar": 3}
VARIANTS = ("default", "features-32", "unfused-adamw")


def _unit(
    cfg: UmedaConfig, data: TensorData, pid: int, variant: str, steps: int
) -> Callable[[], Any]:
    if variant == "features-32":
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, features=32))
    fused = variant != "unfused-adamw"

    def run() -> Any:
        model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
        return client_training(
            cfg, model, data, partition_id=pid, server_round=1, steps=steps, fused=fused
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
        pid = PROFILE_CLIENTS[profile]
        data = to_tensors(load_client(cfg, pid, num_partitions).train)
        if progress:
            print(f"[bench local-step] {profile}: {len(data)} samples", file=sys.stderr)
        units = {v: _unit(cfg, data, pid, v, steps) for v in VARIANTS}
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
