"""Each app process sets torch's thread count once, from the run config; math never does.

The ServerApp's work between rounds is small linear algebra (Diff-GNO's score model on a few
hundred coordinates, the gate's 16 x 16 eigenproblems in evaluation) that a second thread
barely speeds up; on a 2-core machine shared with client processes OpenMP oversubscription
made a 2-thread Diff-GNO round ~20x slower (1.96 s vs 0.10 s, n=40, dim=512, load ~4.5), so
``server-threads`` defaults to 1. A client's training keeps torch's default
(``client-threads = 0``): in a simulation that is what ``client-resources-num-cpus`` gives
each actor, on an edge box all its cores.
"""

from __future__ import annotations

import torch


def use_threads(num_threads: int) -> None:
    """Give this process ``num_threads`` torch intra-op threads (``0``: torch's default)."""
    if num_threads < 0:
        raise ValueError(f"num_threads must be >= 0, got {num_threads}")
    if num_threads and torch.get_num_threads() != num_threads:
        torch.set_num_threads(num_threads)


__all__ = ["use_threads"]
