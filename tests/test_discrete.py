"""Distributed discrete noise against independent computations (umeda_flwr/privacy/discrete.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special, stats

from umeda_flwr.privacy.accounting import rdp_epsilon
from umeda_flwr.privacy.discrete import (
    noise_excess,
    quantized_sensitivity,
    randomized_round,
    ring_bits,
    share_variance,
    skellam_epsilon,
    skellam_noise,
    skellam_rdp,
    skellam_variance,
)


def _exact_renyi(alpha, variance, shift):
    """D_alpha(Sk(v) + shift || Sk(v)) from scipy's Skellam pmf, summed over the support."""
    half = variance / 2
    reach = int(shift + 60 * math.sqrt(variance) + 60)
    k = np.arange(-reach, reach + 1)
    log_p = stats.skellam.logpmf(k - shift, half, half)
    log_q = stats.skellam.logpmf(k, half, half)
    # Far tails underflow to -inf in both (no mass that could matter at these orders).
    both = np.isfinite(log_p) & np.isfinite(log_q)
    terms = alpha * log_p[both] + (1 - alpha) * log_q[both]
    return float(special.logsumexp(terms) / (alpha - 1))


@pytest.mark.parametrize("variance", [8.0, 100.0, 2000.0])
@pytest.mark.parametrize("shift", [1, 4])
@pytest.mark.parametrize("alpha", [2.0, 8.0, 32.0])
def test_the_rdp_bound_holds_and_is_tight_for_a_large_variance(variance, shift, alpha):
    exact = _exact_renyi(alpha, variance, shift)
    bound = skellam_rdp(alpha, variance, shift, shift)
    assert exact <= bound * (1 + 1e-9)
    if variance >= 100:  # near the Gaussian's alpha D^2 / (2 v)
        assert bound < 1.3 * exact


def test_the_shares_sum_to_the_planned_skellam_distribution():
    rng = np.random.default_rng(0)
    total, honest, clients = 40.0, 5, 8
    share = share_variance(total, honest)
    summed = sum(skellam_noise(200_000, share, rng) for _ in range(clients))
    planned = share * clients  # more replied than the fewest planned for
    assert summed.mean() == pytest.approx(0.0, abs=0.05)
    assert summed.var() == pytest.approx(planned, rel=0.02)
    assert noise_excess(honest, clients) == pytest.approx(math.sqrt(planned / total))
    # Goodness of fit to Sk(planned) on the central values (pooled tails).
    edges = np.arange(-20, 21)
    counts = np.array([np.sum(summed == e) for e in edges])
    pmf = stats.skellam.pmf(edges, planned / 2, planned / 2)
    counts = np.append(counts, len(summed) - counts.sum())
    expected = np.append(pmf, 1 - pmf.sum()) * len(summed)
    assert stats.chisquare(counts, expected).pvalue > 1e-3


def test_a_large_variance_accounts_like_the_gaussian_of_that_variance():
    # Sk(v) with v = (z D)^2 approaches the Gaussian mechanism of multiplier z.
    l2, z = 50.0, 3.0
    eps = skellam_epsilon(variance=(z * l2) ** 2, l1=l2, l2=l2, delta=1e-5, releases=10)
    gauss = rdp_epsilon(noise_multiplier=z, releases=10, delta=1e-5)
    assert gauss <= eps < 1.02 * gauss
    v = skellam_variance(eps, 1e-5, l2, l2, releases=10)
    assert v == pytest.approx((z * l2) ** 2, rel=0.01)


def test_rounding_is_unbiased_and_its_norm_inflation_is_within_the_bound():
    rng = np.random.default_rng(1)
    x = rng.normal(size=1000)
    x *= 30.0 / np.linalg.norm(x)  # gamma C = 30
    rounds = np.stack([randomized_round(x, rng) for _ in range(400)])
    assert np.abs(rounds.mean(0) - x).max() < 0.15
    assert np.all(np.abs(rounds - x) < 1)
    l1, l2 = quantized_sensitivity(clip=1.0, scale=30.0, dim=1000)
    assert np.linalg.norm(rounds, axis=1).max() < l2 and l1 == pytest.approx(l2 * math.sqrt(1000))


def test_the_ring_fits_the_noised_sum_and_a_config_that_could_wrap_is_refused():
    bits = ring_bits(clients=100, clip=1.0, scale=2**10, total_variance=1e6)
    span = 2 * (100 * (2**10 + 1) + 12 * 1e3)
    assert 2 ** (bits - 1) < span <= 2**bits
    with pytest.raises(ValueError, match="ring"):
        ring_bits(clients=1000, clip=1.0, scale=2**55, total_variance=1.0)
