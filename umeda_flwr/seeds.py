"""Derived seeds: the one helper behind every per-(run, client, round) random stream.

Each stream is ``np.random.SeedSequence(entropy)`` reduced to a seed of ``bits`` bits (its
first 32- or 64-bit word, shifted right), so independent streams never share a seed and the
same entropy always gives the same one.
"""

from __future__ import annotations

import numpy as np
import torch


def derive_seed(*entropy: int, bits: int = 32) -> int:
    """A non-negative ``bits``-bit seed derived from ``entropy``.

    Parameters
    ----------
    *entropy : int
        Non-negative integers that name the stream, e.g. ``(run seed, client, round)``.
    bits : int
        Width of the seed, 1 to 64: the top ``bits`` of the first 32-bit word (``bits <= 32``)
        or 64-bit word (``bits > 32``) of the sequence's state.

    Returns
    -------
    int
        The seed, in ``[0, 2**bits)``.

    """
    if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 64:
        raise ValueError(f"bits must be an integer in [1, 64], got {bits!r}")
    if not entropy:
        raise ValueError("derive_seed needs at least one entropy value")
    word = 32 if bits <= 32 else 64
    dtype = np.uint32 if word == 32 else np.uint64
    state = np.random.SeedSequence([int(e) for e in entropy]).generate_state(1, dtype)[0]
    return int(state) >> (word - bits)


def derived_generator(*entropy: int, bits: int = 32) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with :func:`derive_seed` of ``entropy``."""
    return torch.Generator().manual_seed(derive_seed(*entropy, bits=bits))


__all__ = ["derive_seed", "derived_generator"]
