"""Time one Diff-GNO kernel aggregation as UmedaStrategy runs it.

That is SVD, projection, score fine-tuning, sampling and reconstruction, for a given
number of clients, rank and layers:

    python benchmarks/diffgno_round.py --clients 40 --rank 16 --layers 2 --d 256

Prints the median and range over repeated rounds after a warm-up round; the score model is
kept across the rounds, as in a run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from umeda_flwr.aggregation import aggregate_kernels
from umeda_flwr.config import DiffusionConfig
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator


def main() -> None:
    """Parse the arguments, time the rounds, print one line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=40)
    parser.add_argument("--rank", type=int, default=16)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--d", type=int, default=256, help="kernel size (d_model)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--residual", default="fedavg")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    keys = [f"layers.{i}.attn.value.weight" for i in range(args.layers)]
    theta = {k: rng.normal(size=(args.d, args.d)).astype(np.float32) / args.d**0.5 for k in keys}
    defaults = DiffusionConfig()
    aggregator = DiffGNOAggregator(
        args.layers * args.rank**2,
        width=defaults.width,
        finetune_steps=defaults.finetune_steps,
        consensus=defaults.consensus,
        num_samples=defaults.num_samples,
        steps=defaults.steps,
    )
    times = []
    for _ in range(args.repeats + 1):
        clients = [
            {k: v + 0.01 * rng.normal(size=v.shape).astype(np.float32) for k, v in theta.items()}
            for _ in range(args.clients)
        ]
        start = time.perf_counter()
        aggregate_kernels(
            theta,
            clients,
            [1.0] * args.clients,
            aggregator=aggregator,
            rank=args.rank,
            residual=args.residual,
        )
        times.append(time.perf_counter() - start)
    times = times[1:]  # the first round pays for lazy initialisation
    print(
        f"diffgno aggregation: clients={args.clients} layers={args.layers} d={args.d} "
        f"rank={args.rank} residual={args.residual}: median {statistics.median(times):.3f} s "
        f"(min {min(times):.3f}, max {max(times):.3f}, {args.repeats} rounds)"
    )


if __name__ == "__main__":
    main()
