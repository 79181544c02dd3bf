"""``umeda bench spdp``: SP-DP privatization against the plain isotropic Gaussian mechanism.

Per kernel size ``d`` (a ``d x d`` value projection) and rank ``r`` a unit of work is one
client's privatization of one kernel update through
:func:`~umeda_flwr.privacy.spdp.privatize_update`, the path the client app runs, with
mechanism ``"spdp"`` (clip + subspace noise ``Z_null + U U^T (Z_sig - Z_null)``) and
``"isotropic"`` (clip + ``N(0, sigma^2 I)``), interleaved. The public basis ``U`` (an SVD of
the global kernel, once per round per client) is timed separately as ``basis_ms``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import torch

from umeda_flwr.bench.timing import (
    environment,
    interleaved,
    memory_note,
    peak_memory_mb,
    resolve_device,
)
from umeda_flwr.privacy.spdp import privatize_update, signal_basis

DIMS = (64, 256)
RANK = 16
KEY = "layers.0.attn.value.weight"


def run(
    *,
    dims: Sequence[int] = DIMS,
    rank: int = RANK,
    repeats: int = 31,
    warmup: int = 3,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the benchmark; one row per ``d``.

    Parameters
    ----------
    dims
        Kernel sizes ``d`` (blocks ``d x d``).
    rank
        Signal-subspace rank ``r`` (``<= min(dims)``).
    repeats, warmup
        Timed (interleaved) and untimed calls of each variant.
    device
        ``"cpu"`` or ``"cuda"`` (update, basis and generator all live there).
    seed
        Seed of the kernel, the update and the noise.
    progress
        One line per row on stderr.

    Returns
    -------
    dict
        ``{"rows": [{"d", "rank", "spdp_ms", "isotropic_ms", "spdp_over_isotropic", ...}],
        "config": {...}}``.

    """
    dev = resolve_device(device)
    rows = []
    for d in dims:
        gen = torch.Generator().manual_seed(seed)
        theta = (torch.randn(d, d, generator=gen) / d**0.5).to(dev)
        update = (0.01 * torch.randn(d, d, generator=gen)).to(dev)
        basis = signal_basis(theta, rank)
        noise_gen = torch.Generator(device=dev).manual_seed(seed)
        kw = {"clip": 1.0, "sigma_sig": 0.5, "kappa": 2.0, "generator": noise_gen}

        def mechanism(name: str, update=update, basis=basis, kw=kw):
            return lambda: privatize_update(
                {KEY: update}, kernel_bases={KEY: basis}, mechanism=name, scope="all", **kw
            )

        variants = {
            "isotropic": mechanism("isotropic"),
            "spdp": mechanism("spdp"),
            "basis": lambda theta=theta: signal_basis(theta, rank),
        }
        t = interleaved(variants, repeats=repeats, warmup=warmup, device=dev, reference="isotropic")
        row = {
            "d": d,
            "rank": rank,
            "isotropic_ms": 1e3 * t["isotropic"]["median_s"],
            "spdp_ms": 1e3 * t["spdp"]["median_s"],
            "basis_ms": 1e3 * t["basis"]["median_s"],
            "spdp_over_isotropic": t["spdp"]["ratio"],
            "spdp_over_isotropic_range": [t["spdp"]["ratio_min"], t["spdp"]["ratio_max"]],
            "isotropic_peak_mb": peak_memory_mb(variants["isotropic"], dev),
            "spdp_peak_mb": peak_memory_mb(variants["spdp"], dev),
        }
        rows.append(row)
        if progress:
            print(
                f"spdp: d={d} r={rank}: isotropic {row['isotropic_ms']:.3f} ms, spdp "
                f"{row['spdp_ms']:.3f} ms ({row['spdp_over_isotropic']:.2f}x), basis "
                f"{row['basis_ms']:.3f} ms",
                file=sys.stderr,
                flush=True,
            )
    return {
        "rows": rows,
        "config": {
            "repeats": repeats,
            "warmup": warmup,
            "clip": 1.0,
            "sigma_sig": 0.5,
            "kappa": 2.0,
            "scope": "all",
            "memory": memory_note(dev),
            **environment(dev),
        },
    }
