"""SP-DP noise and clipping, calibration and accounting (umeda_flwr.privacy).

Noise is checked by measuring it; calibration against values computed independently (a
high-precision privacy-loss integral with mpmath, Opacus' RDP accountant).
"""

import math

import mpmath
import numpy as np
import pytest
import torch
from dp_accounting import dp_event, pld
from dp_accounting.gaussian_mechanism import get_epsilon_gaussian, get_sigma_gaussian
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.overrides import TorchFunctionMode

from umeda_flwr.config import UmedaConfig
from umeda_flwr.privacy import accounting, spdp
from umeda_flwr.privacy.ledger import NodeLedger, Release

# ---------------------------------------------------------------- helpers


_KERNEL = "layers.0.attn.value.weight"


def _privatize(update, basis, *, clip, sigma_sig, kappa, generator):
    """One kernel block through the client's privatize_update (mechanism spdp)."""
    out = spdp.privatize_update(
        {_KERNEL: update},
        kernel_bases={_KERNEL: basis},
        mechanism="spdp",
        scope="all",
        clip=clip,
        sigma_sig=sigma_sig,
        kappa=kappa,
        generator=generator,
    )
    return out.delta[_KERNEL]


def _orthonormal(d: int, r: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A random orthonormal basis ``U`` (d x r) and its complement ``V`` (d x (d - r))."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=torch.float64))
    return q[:, :r].contiguous(), q[:, r:].contiguous()


def _complement(basis: torch.Tensor) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.cat([basis, torch.eye(basis.shape[0], dtype=basis.dtype)], 1))
    return q[:, basis.shape[1] : basis.shape[0]]


def _randn(*shape: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _norm(tensors) -> float:
    return math.sqrt(sum(float(t.double().pow(2).sum()) for t in tensors))


def _mpmath_delta(sigma: float, epsilon: float, sensitivity: float = 1.0) -> float:
    """Gaussian-mechanism delta as the hockey-stick integral of the two output densities.

    ``delta = int max(0, p(x) - e^eps q(x)) dx`` with ``p = N(D, s^2)``, ``q = N(0, s^2)``
    (one dimension suffices by rotation invariance), integrated numerically at 40 digits:
    independent of the closed form under test.
    """
    with mpmath.workdps(40):
        s, e, d = mpmath.mpf(sigma), mpmath.mpf(epsilon), mpmath.mpf(sensitivity)
        cross = d / 2 + s**2 * e / d  # where p(x) = e^eps q(x)
        integrand = lambda x: mpmath.npdf(x, d, s) - mpmath.exp(e) * mpmath.npdf(x, 0, s)  # noqa: E731
        points = [cross, cross + s, cross + 5 * s, cross + 20 * s, mpmath.inf]
        return float(mpmath.quad(integrand, points))


# Smallest sigma (sensitivity 1) with delta(eps) = delta, from mpmath.findroot on
# _mpmath_delta at 40 digits (computed once, pinned here).
ANALYTIC_SIGMA_REFERENCE = [
    (2.0, 1e-5, 1.99381244564354),
    (0.5, 1e-5, 7.03182667558249),
    (1.0, 1e-6, 4.22467888932684),
    (8.0, 1e-5, 0.600229072198952),
    (0.1, 1e-3, 17.4043962030312),
]


# ---------------------------------------------------------------- generator


def test_dp_generator_seeded_is_reproducible_and_unseeded_differs():
    a = torch.randn(64, generator=spdp.dp_generator(7))
    b = torch.randn(64, generator=spdp.dp_generator(7))
    c = torch.randn(64, generator=spdp.dp_generator(8))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    u = torch.randn(64, generator=spdp.dp_generator(None))
    v = torch.randn(64, generator=spdp.dp_generator(None))
    assert not torch.equal(u, v)
    with pytest.raises(TypeError):
        spdp.dp_generator(1.5)


# ---------------------------------------------------------------- basis


def test_signal_basis_is_orthonormal_top_r_left_singular_space():
    theta = _randn(32, 32, seed=1, dtype=torch.float64)
    basis = spdp.signal_basis(theta, 5)
    assert basis.shape == (32, 5) and basis.dtype == torch.float64
    torch.testing.assert_close(basis.T @ basis, torch.eye(5, dtype=torch.float64))
    u, _, _ = np.linalg.svd(theta.numpy())  # another SVD, possibly other signs
    reference = u[:, :5] @ u[:, :5].T
    np.testing.assert_allclose((basis @ basis.T).numpy(), reference, atol=1e-10)
    # P is sign-invariant: -theta flips the singular vectors' signs, not P.
    flipped = spdp.signal_basis(-theta, 5)
    torch.testing.assert_close(flipped @ flipped.T, basis @ basis.T)


def test_signal_basis_keeps_float32_and_rejects_bad_input():
    theta = _randn(16, 16, seed=2)
    assert spdp.signal_basis(theta, 16).dtype == torch.float32
    for rank in (0, -1, 17):
        with pytest.raises(ValueError, match="rank"):
            spdp.signal_basis(theta, rank)
    with pytest.raises(ValueError, match="2-D"):
        spdp.signal_basis(theta[0], 1)
    bad = theta.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        spdp.signal_basis(bad, 2)


# ---------------------------------------------------------------- measured noise


@pytest.mark.parametrize("basis_kind", ["qr", "svd"])
def test_subspace_noise_has_sigma_in_signal_and_kappa_sigma_in_null_space(basis_kind):
    d, r, n, draws = 64, 8, 64, 100
    sigma, kappa = 0.7, 4.0
    if basis_kind == "qr":
        basis, null = _orthonormal(d, r, seed=3)
    else:
        basis = spdp.signal_basis(_randn(d, d, seed=4, dtype=torch.float64), r)
        null = _complement(basis)
    g = spdp.dp_generator(5)
    noise = torch.stack(
        [
            spdp.subspace_noise((d, n), basis, sigma_sig=sigma, kappa=kappa, generator=g)
            for _ in range(draws)
        ]
    )
    in_signal = basis.T @ noise  # (draws, r, n): coordinates in the signal subspace
    in_null = null.T @ noise  # (draws, d - r, n)
    assert float(in_signal.var()) == pytest.approx(sigma**2, rel=0.03)
    assert float(in_null.var()) == pytest.approx((kappa * sigma) ** 2, rel=0.03)
    assert abs(float(in_signal.mean())) < 5 * sigma / math.sqrt(in_signal.numel())
    assert abs(float(in_null.mean())) < 5 * kappa * sigma / math.sqrt(in_null.numel())
    # The two components are independent: no cross-correlation.
    cross = torch.einsum("bin,bjn->ij", in_signal, in_null) / (draws * n)
    assert float(cross.abs().max()) < 5 * kappa * sigma**2 / math.sqrt(draws * n)


def test_subspace_noise_rejects_unsafe_parameters():
    basis, _ = _orthonormal(8, 2, seed=6)
    g = spdp.dp_generator(0)
    with pytest.raises(ValueError, match="kappa"):
        spdp.subspace_noise((8, 8), basis, sigma_sig=1.0, kappa=0.5, generator=g)
    with pytest.raises(ValueError, match="sigma_sig"):
        spdp.subspace_noise((8, 8), basis, sigma_sig=-1.0, kappa=2.0, generator=g)
    with pytest.raises(ValueError, match="orthonormal"):  # would shrink noise in some direction
        spdp.subspace_noise((8, 8), 0.5 * basis, sigma_sig=1.0, kappa=2.0, generator=g)
    with pytest.raises(ValueError, match="basis"):
        spdp.subspace_noise((9, 8), basis, sigma_sig=1.0, kappa=2.0, generator=g)


class _RecordSizes(TorchFunctionMode):
    """Records the element count of every tensor that torch produces inside the block."""

    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if isinstance(out, torch.Tensor):
            self.largest = max(self.largest, out.numel())
        return out


def test_privatize_never_builds_a_projector_nor_a_kron_matrix():
    d, n, r = 512, 24, 16  # P would be d*d = 262144 entries, P kron I d^2 * d^2
    basis, _ = _orthonormal(d, r, seed=7)
    basis = basis.float()
    update = _randn(d, n, seed=8)
    with _RecordSizes() as probe:
        out = _privatize(
            update, basis, clip=1.0, sigma_sig=0.1, kappa=4.0, generator=spdp.dp_generator(0)
        )
    assert out.shape == (d, n)
    assert probe.largest <= d * n  # nothing bigger than the update itself
    with _RecordSizes() as control:  # the probe does see a projector when one is built
        basis @ basis.T
    assert control.largest == d * d
    # The paper's size runs as a matter of course.
    square = _privatize(
        _randn(256, 256, seed=9),
        spdp.signal_basis(_randn(256, 256, seed=10), 16),
        clip=1.0,
        sigma_sig=0.1,
        kappa=4.0,
        generator=spdp.dp_generator(0),
    )
    assert square.shape == (256, 256) and bool(torch.isfinite(square).all())


# ---------------------------------------------------------------- clipping


def test_privatize_clips_to_clip_when_above_and_keeps_when_below():
    basis, _ = _orthonormal(16, 4, seed=11)
    basis = basis.float()
    big = 5.0 * _randn(16, 16, seed=12)
    kwargs = dict(sigma_sig=0.0, kappa=1.0, generator=spdp.dp_generator(0))
    clipped = _privatize(big, basis, clip=1.0, **kwargs)
    assert _norm([clipped]) == pytest.approx(1.0, rel=1e-6)
    torch.testing.assert_close(clipped, big / _norm([big]))  # same direction
    small = 1e-3 * big
    assert torch.equal(_privatize(small, basis, clip=1.0, **kwargs), small)


def test_clip_jointly_scales_all_tensors_by_one_factor():
    tensors = {
        "a": _randn(10, 10, seed=13),
        "b": 3.0 * _randn(7, seed=14),
        "c": _randn(2, 3, seed=15),
    }
    originals = {k: t.clone() for k, t in tensors.items()}
    norm_before = _norm(tensors.values())
    clipped, norm = spdp.clip_jointly(tensors, 2.0)
    assert norm == pytest.approx(norm_before, rel=1e-12)
    assert _norm(clipped.values()) == pytest.approx(2.0, rel=1e-6)
    for key in tensors:
        torch.testing.assert_close(clipped[key], tensors[key] * (2.0 / norm_before))
        assert torch.equal(tensors[key], originals[key])  # inputs untouched
    unchanged, _ = spdp.clip_jointly(tensors, 10 * norm_before)
    assert all(torch.equal(unchanged[k], tensors[k]) for k in tensors)
    with pytest.raises(ValueError, match="clip"):
        spdp.clip_jointly(tensors, 0.0)


def test_mean_of_privatized_updates_is_the_clipped_update():
    basis, _ = _orthonormal(8, 2, seed=16)
    basis = basis.float()
    update = 4.0 * _randn(8, 8, seed=17)
    g = spdp.dp_generator(18)
    outs = torch.stack(
        [
            _privatize(update, basis, clip=1.0, sigma_sig=0.05, kappa=2.0, generator=g)
            for _ in range(2000)
        ]
    )
    clipped = update / _norm([update])
    # std of the mean per entry <= kappa * sigma / sqrt(2000) ~ 0.0022
    assert float((outs.mean(0) - clipped).abs().max()) < 0.012
    assert float((outs.mean(0) - update).abs().max()) > 0.5  # not the unclipped update


# ---------------------------------------------------------------- privatize_update


def _delta_and_bases():
    kernel_basis, _ = _orthonormal(32, 4, seed=19)
    delta = {
        "layer.wv": 3.0 * _randn(32, 32, seed=20),
        "layer.bias": 2.0 * _randn(20000, seed=21),
        "head.weight": _randn(4, 8, seed=22),
    }
    bases = {
        "layer.wv": kernel_basis.float(),
        "untrained.wv": _orthonormal(32, 4, seed=23)[0].float(),
    }
    return delta, bases


def _call(delta, bases, *, mechanism="spdp", scope="all", clip=1.0, sigma=0.0, kappa=4.0, seed=0):
    return spdp.privatize_update(
        delta,
        kernel_bases=bases,
        mechanism=mechanism,
        scope=scope,
        clip=clip,
        sigma_sig=sigma,
        kappa=kappa,
        generator=spdp.dp_generator(seed),
    )


def test_scope_all_clips_jointly_and_covers_every_trained_key():
    delta, bases = _delta_and_bases()
    result = _call(delta, bases)  # sigma 0: clipping only
    assert list(result.delta) == list(delta)  # untrained keys stay absent
    assert result.covered_keys == tuple(delta)
    assert result.clipped and result.norm == pytest.approx(_norm(delta.values()), rel=1e-9)
    assert _norm(result.delta.values()) == pytest.approx(1.0, rel=1e-6)
    scale = 1.0 / _norm(delta.values())
    for key in delta:
        torch.testing.assert_close(result.delta[key], delta[key] * scale)
    small = {k: t * (0.5 * scale) for k, t in delta.items()}  # joint norm 0.5 < clip
    kept = _call(small, bases)
    assert not kept.clipped and kept.norm == pytest.approx(0.5, rel=1e-6)
    assert all(torch.equal(kept.delta[k], small[k]) for k in small)


def test_scope_all_noise_is_spdp_on_kernels_and_isotropic_elsewhere():
    delta, bases = _delta_and_bases()
    sigma, kappa = 0.3, 4.0
    clipped = _call(delta, bases).delta
    basis = bases["layer.wv"].double()
    null = _complement(basis)
    signal_parts, null_parts, bias_parts = [], [], []
    for seed in range(60):
        noise = {
            k: v - clipped[k] for k, v in _call(delta, bases, sigma=sigma, seed=seed).delta.items()
        }
        signal_parts.append(basis.T @ noise["layer.wv"].double())
        null_parts.append(null.T @ noise["layer.wv"].double())
        bias_parts.append(noise["layer.bias"])
    assert float(torch.stack(signal_parts).var()) == pytest.approx(sigma**2, rel=0.05)
    assert float(torch.stack(null_parts).var()) == pytest.approx((kappa * sigma) ** 2, rel=0.05)
    assert float(torch.stack(bias_parts).var()) == pytest.approx(sigma**2, rel=0.03)


def test_isotropic_mechanism_has_equal_variance_in_every_direction():
    delta, bases = _delta_and_bases()
    sigma = 0.3
    clipped = _call(delta, bases, mechanism="isotropic").delta
    basis = bases["layer.wv"].double()
    null = _complement(basis)
    signal_parts, null_parts = [], []
    for seed in range(60):
        noise = _call(delta, bases, mechanism="isotropic", sigma=sigma, seed=seed).delta["layer.wv"]
        noise = (noise - clipped["layer.wv"]).double()
        signal_parts.append(basis.T @ noise)
        null_parts.append(null.T @ noise)
    assert float(torch.stack(signal_parts).var()) == pytest.approx(sigma**2, rel=0.05)
    assert float(torch.stack(null_parts).var()) == pytest.approx(sigma**2, rel=0.03)


def test_scope_kernel_leaves_other_keys_bit_identical_and_uncovered():
    delta, bases = _delta_and_bases()
    result = _call(delta, bases, scope="kernel", sigma=0.3)
    assert result.covered_keys == ("layer.wv",)
    for key in ("layer.bias", "head.weight"):
        assert torch.equal(result.delta[key], delta[key])
    plain = _call(delta, bases, scope="kernel")  # clipping only: the kernel alone is clipped
    assert _norm([plain.delta["layer.wv"]]) == pytest.approx(1.0, rel=1e-6)
    assert plain.norm == pytest.approx(_norm([delta["layer.wv"]]), rel=1e-9)
    assert "NOT differentially private" in spdp.scope_warning("kernel")
    assert spdp.scope_warning("all") is None
    with pytest.raises(ValueError, match="scope"):
        spdp.scope_warning("some")


def test_mechanism_none_is_the_identity():
    delta, bases = _delta_and_bases()
    result = _call(delta, bases, mechanism="none", sigma=1.0)
    assert result.covered_keys == () and not result.clipped
    assert all(torch.equal(result.delta[k], delta[k]) for k in delta)


def test_privatize_update_is_reproducible_and_independent_of_key_order():
    delta, bases = _delta_and_bases()
    first = _call(delta, bases, sigma=0.3, seed=5).delta
    again = _call(delta, bases, sigma=0.3, seed=5).delta
    reordered = _call(dict(reversed(delta.items())), bases, sigma=0.3, seed=5).delta
    other = _call(delta, bases, sigma=0.3, seed=6).delta
    for key in delta:
        assert torch.equal(first[key], again[key])
        assert torch.equal(first[key], reordered[key])
        assert not torch.equal(first[key], other[key])


def test_privatize_update_rejects_bad_input():
    delta, bases = _delta_and_bases()
    with pytest.raises(ValueError, match="mechanism"):
        _call(delta, bases, mechanism="laplace")
    with pytest.raises(ValueError, match="scope"):
        _call(delta, bases, scope="most")
    with pytest.raises(ValueError, match="kappa"):
        _call(delta, bases, kappa=0.9)
    with pytest.raises(TypeError, match="dtype"):
        _call({**delta, "steps": torch.tensor(3)}, bases)
    with pytest.raises(ValueError, match="kernel key"):
        _call({"layer.wv": _randn(16, 32, seed=1)}, bases)
    broken = {**delta, "head.weight": torch.full((4, 8), float("nan"))}
    with pytest.raises(ValueError, match="non-finite"):
        _call(broken, bases)


# ---------------------------------------------------------------- calibration


@pytest.mark.parametrize(("epsilon", "delta", "reference"), ANALYTIC_SIGMA_REFERENCE)
def test_analytic_sigma_matches_independent_reference_and_is_tight(epsilon, delta, reference):
    sigma = accounting.analytic_gaussian_sigma(epsilon=epsilon, delta=delta)
    assert sigma == pytest.approx(reference, rel=1e-9)
    achieved = accounting.gaussian_delta(sigma=sigma, epsilon=epsilon)
    assert achieved <= delta
    assert achieved == pytest.approx(delta, rel=1e-9)
    assert accounting.gaussian_delta(sigma=0.99 * sigma, epsilon=epsilon) > delta
    scaled = accounting.analytic_gaussian_sigma(epsilon=epsilon, delta=delta, sensitivity=3.0)
    assert scaled == pytest.approx(3.0 * sigma, rel=1e-9)


@pytest.mark.parametrize(
    ("sigma", "epsilon", "sensitivity"), [(2.0, 2.0, 1.0), (0.6, 8.0, 1.0), (3.0, 0.3, 0.5)]
)
def test_gaussian_delta_matches_the_privacy_loss_integral(sigma, epsilon, sensitivity):
    expected = _mpmath_delta(sigma, epsilon, sensitivity)
    got = accounting.gaussian_delta(sigma=sigma, epsilon=epsilon, sensitivity=sensitivity)
    assert got == pytest.approx(expected, rel=1e-8)


@pytest.mark.parametrize("epsilon", [0.05, 0.3, 0.9])
@pytest.mark.parametrize("delta", [1e-3, 1e-5, 1e-9])
def test_analytic_sigma_is_below_the_classic_bound_where_that_is_valid(epsilon, delta):
    analytic = accounting.analytic_gaussian_sigma(epsilon=epsilon, delta=delta, sensitivity=2.0)
    classic = accounting.classic_gaussian_sigma(epsilon=epsilon, delta=delta, sensitivity=2.0)
    assert analytic <= classic
    assert classic == pytest.approx(2.0 * math.sqrt(2 * math.log(1.25 / delta)) / epsilon)


@settings(max_examples=60, deadline=None)
@given(
    epsilon=st.floats(0.01, 30.0),
    log10_delta=st.floats(-12.0, -1.0),
    sensitivity=st.floats(0.1, 10.0),
)
def test_per_round_sigma_never_overshoots_delta(epsilon, log10_delta, sensitivity):
    delta = 10.0**log10_delta
    sigma = accounting.analytic_gaussian_sigma(
        epsilon=epsilon, delta=delta, sensitivity=sensitivity
    )
    assert accounting.gaussian_delta(sigma=sigma, epsilon=epsilon, sensitivity=sensitivity) <= delta
    smaller = sigma * (1 - 1e-7)
    assert (
        accounting.gaussian_delta(sigma=smaller, epsilon=epsilon, sensitivity=sensitivity) > delta
    )


@settings(max_examples=40, deadline=None)
@given(
    epsilon=st.floats(0.1, 20.0),
    log10_delta=st.floats(-10.0, -2.0),
    releases=st.integers(1, 500),
)
def test_total_budget_never_overshoots_and_is_tight(epsilon, log10_delta, releases):
    delta = 10.0**log10_delta
    nm = accounting.total_budget_noise_multiplier(epsilon=epsilon, delta=delta, releases=releases)
    # The guarantee itself: the composed mechanism meets delta at the budget.
    assert accounting.gaussian_delta(sigma=nm / math.sqrt(releases), epsilon=epsilon) <= delta
    spent = accounting.exact_epsilon(noise_multiplier=nm, releases=releases, delta=delta)
    assert spent == pytest.approx(epsilon, rel=1e-9)
    tighter = nm * (1 - 1e-4)
    assert (
        accounting.exact_epsilon(noise_multiplier=tighter, releases=releases, delta=delta) > epsilon
    )
    # k equal releases are one Gaussian mechanism with multiplier nm / sqrt(k), exactly.
    assert _exact_epsilon(nm, releases, delta) == pytest.approx(epsilon, rel=1e-9)
    assert nm == pytest.approx(_exact_total_multiplier(epsilon, delta, releases), rel=1e-9)


def _exact_epsilon(noise_multiplier: float, releases: int, delta: float) -> float:
    """Closed form: Gaussian releases compose to a Gaussian (mu-GDP, Dong, Roth & Su 2022)."""
    return get_epsilon_gaussian(noise_multiplier / math.sqrt(releases), delta, tol=1e-13)


def _pld_epsilon(multipliers: list[tuple[float, int]], delta: float) -> float:
    """dp-accounting's PLD accountant: an independent, numerical composition (an upper bound)."""
    accountant = pld.PLDAccountant(value_discretization_interval=1e-4)
    for multiplier, count in multipliers:
        accountant.compose(dp_event.GaussianDpEvent(multiplier), count)
    return accountant.get_epsilon(delta)


def _exact_total_multiplier(epsilon: float, delta: float, releases: int) -> float:
    return math.sqrt(releases) * get_sigma_gaussian(epsilon, delta, tol=1e-13)


@pytest.mark.parametrize(
    ("noise_multiplier", "releases"),
    [(0.7, 10), (1.0, 20), (1.99381244564354, 1), (2.0, 50), (5.0, 200), (10.0, 1)],
)
def test_composed_epsilon_is_exact_and_below_pld_and_rdp(noise_multiplier, releases):
    ours = accounting.exact_epsilon(
        noise_multiplier=noise_multiplier, releases=releases, delta=1e-5
    )
    # The closed form, checked by the 40-digit hockey-stick integral: delta(ours) = 1e-5.
    composed = noise_multiplier / math.sqrt(releases)
    assert _mpmath_delta(composed, ours) == pytest.approx(1e-5, rel=1e-6)
    assert accounting.gaussian_delta(sigma=composed, epsilon=ours) <= 1e-5  # never below
    # The PLD composes the releases one by one and bounds from above, close to it.
    pld_eps = _pld_epsilon([(noise_multiplier, releases)], 1e-5)
    assert ours * (1 - 1e-9) <= pld_eps <= ours * (1 + 1e-4)
    rdp = accounting.rdp_epsilon(noise_multiplier=noise_multiplier, releases=releases, delta=1e-5)
    assert rdp > ours  # RDP's conversion is the looser bound


def test_one_release_at_epsilon_two_reports_two():
    plan = accounting.calibrate(
        epsilon=2.0, delta=1e-5, clip=1.0, calibration="per-round", releases=1
    )
    assert plan.epsilon_total() == pytest.approx(2.0, abs=1e-6)
    assert plan.epsilon_total_rdp() == pytest.approx(2.1732, abs=1e-3)  # the 2.17
    ledger = NodeLedger()
    ledger.record(Release(run="r", round=1, mechanism="spdp", z=plan.noise_multiplier))
    assert ledger.epsilon(plan.delta) == pytest.approx(2.0, abs=1e-6)


# ---------------------------------------------------------------- RDP vs Opacus


def _opacus_epsilon(noise_multiplier: float, releases: int, delta: float) -> float:
    from opacus.accountants import RDPAccountant

    opacus_accountant = RDPAccountant()
    for _ in range(releases):
        opacus_accountant.step(noise_multiplier=noise_multiplier, sample_rate=1.0)
    return opacus_accountant.get_epsilon(delta=delta)


@pytest.mark.parametrize(
    ("noise_multiplier", "releases"), [(0.7, 10), (1.0, 20), (2.0, 50), (5.0, 200), (10.0, 1)]
)
def test_rdp_epsilon_agrees_with_opacus(noise_multiplier, releases):
    ours = accounting.rdp_epsilon(noise_multiplier=noise_multiplier, releases=releases, delta=1e-5)
    assert ours == pytest.approx(_opacus_epsilon(noise_multiplier, releases, 1e-5), rel=0.03)


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")  # Opacus' log(0) at q = 1
def test_total_budget_noise_multiplier_agrees_with_opacus_prv():
    from opacus.accountants import PRVAccountant

    ours = accounting.total_budget_noise_multiplier(epsilon=2.0, delta=1e-5, releases=20)
    prv = PRVAccountant()  # privacy random variables: an independent numerical composition
    for _ in range(20):
        prv.step(noise_multiplier=ours, sample_rate=1.0)
    assert prv.get_epsilon(delta=1e-5) == pytest.approx(2.0, rel=0.01)


def test_pinned_accounting_values():
    # Flower RdpAccountant (dp-accounting 0.6 default orders); Opacus 1.6 gives the same.
    assert accounting.rdp_epsilon(noise_multiplier=1.0, releases=20, delta=1e-5) == pytest.approx(
        30.12663110, rel=1e-6
    )
    nm = accounting.total_budget_noise_multiplier(epsilon=2.0, delta=1e-5, releases=20)
    assert nm == pytest.approx(8.9166003, rel=1e-6)  # sqrt(20) x the one-release sigma
    per_round = accounting.calibrate(
        epsilon=2.0, delta=1e-5, clip=1.0, calibration="per-round", releases=20
    )
    assert per_round.sigma_sig == pytest.approx(1.99381244564354, rel=1e-9)
    assert per_round.epsilon_total() == pytest.approx(11.524493, rel=1e-6)
    assert per_round.epsilon_total_rdp() == pytest.approx(12.3483, rel=1e-4)
    assert accounting.rdp_epsilon(noise_multiplier=1.0, releases=0, delta=1e-5) == 0.0


# ---------------------------------------------------------------- calibrate


def test_planned_releases():
    assert accounting.planned_releases(num_rounds=20, fraction_train=1.0) == 20
    assert accounting.planned_releases(num_rounds=30, fraction_train=0.1) == 3
    # 0.55 * 100 == 55.00000000000001 in floats
    assert accounting.planned_releases(num_rounds=100, fraction_train=0.55) == 55
    assert accounting.planned_releases(num_rounds=10, fraction_train=0.25) == 3
    assert accounting.planned_releases(num_rounds=3, fraction_train=0.01) == 1
    with pytest.raises(ValueError, match="fraction_train"):
        accounting.planned_releases(num_rounds=3, fraction_train=0.0)
    with pytest.raises(ValueError, match="num_rounds"):
        accounting.planned_releases(num_rounds=0, fraction_train=0.5)


def test_privacy_releases_overrides_the_planned_count():
    base = {"num-server-rounds": 30, "fraction-train": 0.1, "privacy.calibration": "total"}
    planned = accounting.run_calibration(UmedaConfig.from_run_config(base))
    five = accounting.run_calibration(UmedaConfig.from_run_config({**base, "privacy.releases": 5}))
    assert (planned.releases, five.releases) == (3, 5)
    # Equal releases compose to multiplier z / sqrt(k): the per-upload noise grows as sqrt(k).
    assert five.noise_multiplier / planned.noise_multiplier == pytest.approx(
        math.sqrt(5 / 3), rel=1e-6
    )


def test_calibrate_per_round_and_total():
    per_round = accounting.calibrate(
        epsilon=2.0, delta=1e-5, clip=0.5, calibration="per-round", releases=20
    )
    sigma_unit = accounting.analytic_gaussian_sigma(epsilon=2.0, delta=1e-5)
    assert per_round.sigma_sig == pytest.approx(0.5 * sigma_unit, rel=1e-9)
    assert per_round.noise_multiplier == pytest.approx(sigma_unit, rel=1e-9)
    assert per_round.paper_sigma == pytest.approx(
        accounting.classic_gaussian_sigma(epsilon=2.0, delta=1e-5, sensitivity=0.5)
    )
    assert "each release" in per_round.summary()

    total = accounting.calibrate(
        epsilon=2.0, delta=1e-5, clip=0.5, calibration="total", releases=20
    )
    nm = accounting.total_budget_noise_multiplier(epsilon=2.0, delta=1e-5, releases=20)
    assert total.noise_multiplier == nm
    assert total.sigma_sig == pytest.approx(0.5 * nm)
    assert total.epsilon_total() == pytest.approx(2.0, rel=1e-12)  # the budget, exactly
    assert "whole run" in total.summary()
    assert total.sigma_sig > per_round.sigma_sig  # 20 releases need more noise than one


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("epsilon", dict(epsilon=0.0)),
        ("epsilon", dict(epsilon=float("inf"))),
        ("delta", dict(delta=1.0)),
        ("delta", dict(delta=0.0)),
        ("clip", dict(clip=-1.0)),
        ("releases", dict(releases=0)),
        ("calibration", dict(calibration="per-client")),
    ],
)
def test_calibrate_rejects_bad_arguments_by_name(name, kwargs):
    arguments = dict(epsilon=1.0, delta=1e-5, clip=1.0, calibration="per-round", releases=5)
    with pytest.raises(ValueError, match=name):
        accounting.calibrate(**{**arguments, **kwargs})


# ---------------------------------------------------------------- noise on the mean


def test_mean_noise_ratio_is_the_measured_noise_on_the_mean():
    # The case: epsilon 2 per round (z 1.99), 159,297 coordinates, 12 clients.
    ratio = spdp.mean_noise_ratio(noise_multiplier=1.99381244564354, dims=159_297, clients=12)
    assert ratio == pytest.approx(229.7, abs=0.1)
    # Measured: K clients each noise D coordinates; the norm of the mean's noise over C.
    z, dims, clients, clip = 0.8, 20_000, 10, 0.5
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(clients, dims, generator=g, dtype=torch.float64) * z * clip
    measured = float(noise.mean(dim=0).norm()) / clip
    expected = spdp.mean_noise_ratio(noise_multiplier=z, dims=dims, clients=clients)
    assert measured == pytest.approx(expected, rel=0.02)
    with pytest.raises(ValueError, match="clients"):
        spdp.mean_noise_ratio(noise_multiplier=1.0, dims=10, clients=0)
    with pytest.raises(ValueError, match="noise_multiplier"):
        spdp.mean_noise_ratio(noise_multiplier=float("nan"), dims=10, clients=1)


def _privacy_log(caplog, **privacy) -> list[str]:
    import logging

    from umeda_flwr.nn.model import build_model
    from umeda_flwr.server_app import log_privacy, noised_dims

    cfg = UmedaConfig.from_run_config({f"privacy.{k}": v for k, v in privacy.items()})
    model = build_model(cfg.model, num_actions=12, seed=0)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flwr"):
        log_privacy(cfg, noised_dims(cfg, model), 12)
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def test_a_run_whose_noise_swamps_the_mean_is_warned_about(caplog):
    warnings = _privacy_log(caplog, mechanism="spdp", epsilon=2.0)
    assert any("unlikely to learn" in w for w in warnings), warnings
    info = [r.getMessage() for r in caplog.records if "noise on the mean" in r.getMessage()]
    assert len(info) == 1 and "x the clip" in info[0]
    # A huge per-round epsilon gives a small multiplier: no warning then.
    assert not any(
        "unlikely to learn" in w for w in _privacy_log(caplog, mechanism="spdp", epsilon=1e4)
    )


def test_noised_dims_follow_the_scope():
    from umeda_flwr.config import UmedaConfig
    from umeda_flwr.nn.model import build_model, kernel_keys
    from umeda_flwr.server_app import noised_dims

    cfg = UmedaConfig.from_run_config({})
    model = build_model(cfg.model, num_actions=12, seed=0)
    weights = sum(p.numel() for p in model.parameters())
    assert noised_dims(cfg, model) == weights
    kernel = UmedaConfig.from_run_config({"privacy.scope": "kernel"})
    state = model.state_dict()
    assert noised_dims(kernel, model) == sum(state[k].numel() for k in kernel_keys(state))
    assert 0 < noised_dims(kernel, model) < weights
