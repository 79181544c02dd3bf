"""Distributed discrete noise for secure aggregation: quantization, Skellam noise, its accounting.

Behind secure aggregation (``umeda_flwr/secure/secagg.py``) the server sees only the sum of
integer vectors modulo ``2^bits``, so each client sends its clipped update as integers and
adds a share of integer noise whose sum over the honest clients is one known mechanism:

- **Quantization.** The clipped update ``x`` (``||x||_2 <= C``) is scaled by ``gamma`` and
  rounded at random to an integer vector ``q`` (each coordinate up with the probability of
  its fractional part, :func:`randomized_round`: unbiased). Rounding moves each coordinate by
  less than 1, so ``||q||_2 < gamma C + sqrt(d)`` always: that bound, not ``gamma C``, is the
  sensitivity the accountant uses (:func:`quantized_sensitivity`), the norm inflation of
  rounding accounted instead of assumed away.
- **Skellam noise** (Agarwal, Kairouz and Liu 2021). ``Sk(v)`` is the difference of two
  independent Poisson variables of mean ``v / 2``: integer, symmetric, variance ``v``, and
  the sum of independent ``Sk(v_i)`` is ``Sk(sum v_i)``. Each client adds ``Sk(v / m)``
  per coordinate (:func:`skellam_noise`) with ``m`` the fewest honest clients whose shares the
  sum is sure to hold (:func:`share_variance`): the threshold of the secure round, less the
  clients the threat model lets collude with the server. When more reply the sum carries
  more noise than planned: :func:`noise_excess` reports it.
- **Accounting.** The Skellam mechanism on a sum of sensitivity ``(D1, D2)`` (L1, L2) is
  ``(alpha, eps(alpha))``-RDP with ``eps(alpha) <= alpha D2^2 / (2 v) + min(((2 alpha - 1)
  D2^2 + 6 D1) / (4 v^2), 3 D1 / (2 v))`` for variance ``v`` per coordinate (the paper's
  Theorem, written for variance ``v``; :func:`skellam_rdp`), which composes over releases
  and converts to (epsilon, delta) with dp-accounting's ``compute_epsilon``. The tests check
  the bound against the exact Renyi divergence of two shifted Skellam distributions.
- **The ring.** :func:`ring_bits` sizes ``2^bits`` so that the sum of ``K`` quantized updates
  and the noise cannot wrap: each coordinate of a quantized update is below
  ``gamma C + 1`` in magnitude, and the noise's tail past ``tail`` standard deviations has
  probability below :data:`WRAP_PROBABILITY`; a configuration that needs more than 62 bits is
  refused.

Framework-free (numpy, scipy, dp-accounting); every draw takes an explicit generator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: RDP orders the accountant optimizes over.
ORDERS: tuple[float, ...] = (
    *(1.0 + x / 10.0 for x in range(1, 10)),
    *range(2, 64),
    80.0,
    100.0,
    128.0,
    256.0,
    512.0,
)
#: Standard deviations of the summed noise the ring leaves room for, and the chance that the
#: noise of one coordinate still exceeds them (Bernstein's bound for a Poisson difference).
TAIL_SIGMAS = 12.0
WRAP_PROBABILITY = 1e-20
MAX_BITS = 62


def randomized_round(x: np.ndarray, generator: np.random.Generator) -> np.ndarray:
    """``x`` rounded to integers at random, unbiased: up with the fractional part's probability."""
    floor = np.floor(x)
    up = generator.random(np.shape(x)) < (x - floor)
    return (floor + up).astype(np.int64)


def quantized_sensitivity(clip: float, scale: float, dim: int) -> tuple[float, float]:
    """L1 and L2 bounds of a quantized update: ``D2 = gamma C + sqrt(d)``, ``D1 = sqrt(d) D2``."""
    if clip <= 0 or scale <= 0 or dim < 1:
        raise ValueError(f"need clip, scale > 0 and dim >= 1, got {clip}, {scale}, {dim}")
    l2 = scale * clip + math.sqrt(dim)
    return math.sqrt(dim) * l2, l2


def skellam_noise(
    shape: int | Sequence[int], variance: float, generator: np.random.Generator
) -> np.ndarray:
    """Integer noise ``Sk(variance)``: a Poisson(v/2) minus an independent Poisson(v/2)."""
    if variance < 0:
        raise ValueError(f"variance must be >= 0, got {variance}")
    lam = variance / 2.0
    return (generator.poisson(lam, shape) - generator.poisson(lam, shape)).astype(np.int64)


def share_variance(total: float, honest: int) -> float:
    """Each client's share of the variance so that any ``honest`` of them sum to ``total``."""
    if honest < 1:
        raise ValueError(f"honest must be >= 1, got {honest}")
    return total / honest


def noise_excess(honest: int, replied: int) -> float:
    """How many times the planned noise std the sum carries when ``replied`` clients add it."""
    return math.sqrt(max(replied, 0) / honest)


def skellam_rdp(alpha: float, variance: float, l1: float, l2: float) -> float:
    """RDP of order ``alpha`` of Skellam noise of ``variance`` on a sum of sensitivity l1, l2."""
    if alpha <= 1 or variance <= 0:
        raise ValueError(f"need alpha > 1 and variance > 0, got {alpha}, {variance}")
    v = variance
    tail = min(((2 * alpha - 1) * l2**2 + 6 * l1) / (4 * v**2), 3 * l1 / (2 * v))
    return alpha * l2**2 / (2 * v) + tail


def skellam_epsilon(
    variance: float, l1: float, l2: float, delta: float, releases: int = 1
) -> float:
    """Epsilon at ``delta`` of ``releases`` Skellam releases (RDP composed, then converted)."""
    from dp_accounting.rdp.rdp_privacy_accountant import compute_epsilon  # noqa: PLC0415

    rdp = [releases * skellam_rdp(a, variance, l1, l2) for a in ORDERS]
    epsilon, _ = compute_epsilon(ORDERS, rdp, delta)
    return float(epsilon)


def skellam_variance(
    epsilon: float, delta: float, l1: float, l2: float, releases: int = 1
) -> float:
    """The smallest total variance (to 0.1 %) whose ``releases`` releases meet epsilon at delta."""
    if epsilon <= 0 or not 0 < delta < 1:
        raise ValueError(f"need epsilon > 0 and delta in (0, 1), got {epsilon}, {delta}")
    lo, hi = 1e-6, max(l2, 1.0) ** 2
    while skellam_epsilon(hi, l1, l2, delta, releases) > epsilon:
        lo, hi = hi, 4.0 * hi
    while hi / lo > 1.001:
        mid = math.sqrt(lo * hi)
        if skellam_epsilon(mid, l1, l2, delta, releases) > epsilon:
            lo = mid
        else:
            hi = mid
    return hi


def ring_bits(*, clients: int, clip: float, scale: float, total_variance: float) -> int:
    """Bits of the ring ``Z_(2^bits)`` in which the noised sum of ``clients`` cannot wrap.

    Each coordinate of a quantized update lies in ``(-(gamma C + 1), gamma C + 1)``; the noise
    of a coordinate exceeds ``TAIL_SIGMAS`` of its std (and at least 64) with probability
    below :data:`WRAP_PROBABILITY`. Values are carried offset by half the ring.

    Raises
    ------
    ValueError
        If that needs more than :data:`MAX_BITS` bits (the run must use a smaller scale,
        clip or noise).

    """
    t = max(TAIL_SIGMAS * math.sqrt(total_variance), 64.0)
    # Bernstein: P(|Sk(v)| > t) <= 2 exp(-t^2 / (2 (v + t / 3))).
    chance = 2.0 * math.exp(-(t**2) / (2.0 * (total_variance + t / 3.0)))
    if chance > WRAP_PROBABILITY:
        raise ValueError(f"the noise tail {chance:.3g} exceeds {WRAP_PROBABILITY:g}")
    span = 2.0 * (clients * (scale * clip + 1.0) + t)
    bits = max(1, math.ceil(math.log2(span)))
    if bits > MAX_BITS:
        raise ValueError(
            f"the noised sum of {clients} clients spans 2^{math.log2(span):.1f}, more than "
            f"the 2^{MAX_BITS} ring: lower the quantization scale, the clip or the noise"
        )
    return bits


__all__ = [
    "ORDERS",
    "noise_excess",
    "quantized_sensitivity",
    "randomized_round",
    "ring_bits",
    "share_variance",
    "skellam_epsilon",
    "skellam_noise",
    "skellam_rdp",
    "skellam_variance",
]
