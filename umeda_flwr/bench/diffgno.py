"""``umeda bench diffgno``: one Diff-GNO server aggregation of the kernel blocks.

A unit of work is :func:`~umeda_flwr.aggregation.aggregate_kernels` exactly as
:class:`~strategies.umeda.UmedaStrategy` calls it: the global SVD bases, the projection of
every participating client's update, the score-model fine-tuning, the reverse-SDE consensus
and the reconstruction (with the ``"fedavg"`` residual, the costlier setting). The
aggregator uses the run defaults of :class:`~umeda_flwr.config.DiffusionConfig` and is kept
across repeats, as in a run.

Population rows: ``clients`` of ``population`` clients participate. Each round samples them
afresh and builds their kernels from per-client seeds (a client's kernel is a pure function of
its id), so the K clients exist without K states in memory. The server touches only the
participants' replies, which is why the cost should not depend on K.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from umeda_flwr.aggregation import aggregate_kernels
from umeda_flwr.bench.timing import environment, interleaved, resolve_device
from umeda_flwr.config import DiffusionConfig
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator

CLIENTS = (10, 40, 100)
RANKS = (8, 16)
POPULATIONS = (100, 1000, 10000)


class _Federation:
    """Global kernels and a population of clients whose kernels derive from their ids."""

    def __init__(self, d: int, layers: int, population: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.keys = [f"layers.{i}.attn.value.weight" for i in range(layers)]
        self.theta = {k: (rng.normal(size=(d, d)) / d**0.5).astype(np.float32) for k in self.keys}
        self.population = population
        self.seed = seed
        self.round = 0

    def sample(self, clients: int) -> list[dict[str, np.ndarray]]:
        """Kernels of ``clients`` participants drawn without replacement for the next round."""
        rng = np.random.default_rng([self.seed, self.round])
        self.round += 1
        ids = rng.choice(self.population, size=clients, replace=False)
        out = []
        for cid in ids:
            crng = np.random.default_rng([self.seed, 1, int(cid)])
            out.append(
                {
                    k: v + 0.01 * crng.standard_normal(v.shape, dtype=np.float32)
                    for k, v in self.theta.items()
                }
            )
        return out


def time_aggregation(
    *,
    clients: int,
    population: int,
    rank: int,
    d: int,
    layers: int,
    repeats: int,
    warmup: int,
    seed: int = 0,
) -> dict[str, float]:
    """Median, min and max wall seconds and median CPU seconds of one aggregation.

    Sampling and building the participants' kernels is not timed.
    """
    fed = _Federation(d, layers, population, seed)
    aggregator = DiffGNOAggregator.from_config(DiffusionConfig(), layers * rank * rank, seed=seed)
    pending: list[list[dict[str, np.ndarray]]] = []

    def prepare() -> None:
        pending.append(fed.sample(clients))

    def step() -> None:
        client_kernels = pending.pop()
        aggregate_kernels(
            fed.theta,
            client_kernels,
            [1.0] * clients,
            aggregator=aggregator,
            rank=rank,
            residual="fedavg",
        )

    times, cpu = [], []
    for i in range(warmup + repeats):
        prepare()
        t = interleaved({"aggregate": step}, repeats=1, warmup=0)["aggregate"]
        if i >= warmup:
            times.append(t["median_s"])
            cpu.append(t["cpu_median_s"])
    return {
        "median_s": float(np.median(times)),
        "min_s": min(times),
        "max_s": max(times),
        "cpu_median_s": float(np.median(cpu)),
    }


def run(
    *,
    clients: Sequence[int] = CLIENTS,
    ranks: Sequence[int] = RANKS,
    populations: Sequence[int] = POPULATIONS,
    population_clients: int = 40,
    population_rank: int = 16,
    d: int = 256,
    layers: int = 2,
    repeats: int = 7,
    warmup: int = 2,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the benchmark: a clients x ranks grid (population = clients), then K rows.

    Parameters
    ----------
    clients, ranks
        Participating clients and ranks of the grid rows (everyone participates).
    populations, population_clients, population_rank
        Population sizes K of the K rows, with ``population_clients`` participating at rank
        ``population_rank``.
    d, layers
        Kernel size (``d_model``) and number of SGLT layers (kernel blocks).
    repeats, warmup
        Timed and untimed rounds per row (the aggregator's score model persists).
    device
        Accepted for a uniform CLI; the aggregation always runs on CPU, where the server
        keeps the score model (it is small: a few hundred states of ``layers * r^2``).
    seed
        Seed of the kernels, the sampling and the aggregator.
    progress
        One line per row on stderr.

    Returns
    -------
    dict
        ``{"rows": [{"clients", "population", "rank", "aggregate_s", ...}], "config": {...}}``.

    """
    resolve_device(device)  # validate; see the docstring
    grid = [(n, n, r) for r in ranks for n in clients]
    grid += [(population_clients, k, population_rank) for k in populations]
    rows = []
    for n, k, r in grid:
        t = time_aggregation(
            clients=n,
            population=k,
            rank=r,
            d=d,
            layers=layers,
            repeats=repeats,
            warmup=warmup,
            seed=seed,
        )
        row = {
            "clients": n,
            "population": k,
            "rank": r,
            "aggregate_s": t["median_s"],
            "aggregate_s_range": [t["min_s"], t["max_s"]],
            "aggregate_cpu_s": t["cpu_median_s"],
        }
        rows.append(row)
        if progress:
            print(
                f"diffgno: clients={n} population={k} rank={r}: {t['median_s']:.3f} s "
                f"({t['min_s']:.3f}-{t['max_s']:.3f}), CPU {t['cpu_median_s']:.3f} s",
                file=sys.stderr,
                flush=True,
            )
    cfg = DiffusionConfig()
    return {
        "rows": rows,
        "config": {
            "d": d,
            "layers": layers,
            "repeats": repeats,
            "warmup": warmup,
            "residual": "fedavg",
            "width": cfg.width,
            "finetune_steps": cfg.finetune_steps,
            "consensus": cfg.consensus,
            "steps": cfg.steps,
            "num_samples": cfg.num_samples,
            "targets": {"aggregate_s_max_at_40_clients_rank_16": 0.25, "flat_in_population": True},
            **environment(resolve_device("cpu")),
        },
    }
