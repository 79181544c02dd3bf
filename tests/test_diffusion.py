"""Tests for ``umeda_flwr.diffusion``: VE-SDE closed forms, sampler, projection, DSM, Diff-GNO."""

from __future__ import annotations

import copy
import io
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from umeda_flwr.diffusion.diffgno import (
    CONSENSUS,
    DiffGNOAggregator,
    project,
    reconstruct,
    reverse_sde_sample,
    singular_bases,
)
from umeda_flwr.diffusion.score import ScoreMLP, dsm_loss, fit_score, sinusoidal_embedding
from umeda_flwr.diffusion.sde import VESDE

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _gaussian_score(sde: VESDE, mu: torch.Tensor, s: float):
    """Exact score of N(mu, s^2 I) perturbed by the VE kernel: N(mu, (s^2 + std^2) I)."""

    def score(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        _, std = sde.marginal_prob(x, t)
        return -(x - mu) / (s**2 + std**2)[:, None]

    return score


# --------------------------------------------------------------------------------------------
# VESDE
# --------------------------------------------------------------------------------------------


def test_sigma_endpoints_and_schedule() -> None:
    sde = VESDE()
    assert sde.sigma(torch.tensor(0.0, dtype=F64)).item() == pytest.approx(0.01, rel=1e-12)
    assert sde.sigma(torch.tensor(1.0, dtype=F64)).item() == pytest.approx(50.0, rel=1e-12)
    t = torch.linspace(0, 1, 11, dtype=F64)
    torch.testing.assert_close(sde.sigma(t), 0.01 * (50.0 / 0.01) ** t)


def test_diffusion_is_sqrt_of_dsigma2_dt() -> None:
    sde = VESDE(sigma_min=0.02, sigma_max=30.0)
    t = torch.linspace(0.05, 0.95, 19, dtype=F64)
    h = 1e-6
    dvar = (sde.sigma(t + h) ** 2 - sde.sigma(t - h) ** 2) / (2 * h)
    torch.testing.assert_close(sde.diffusion(t), dvar.sqrt(), rtol=1e-6, atol=0)
    closed = sde.sigma(t) * math.sqrt(2 * math.log(30.0 / 0.02))
    torch.testing.assert_close(sde.diffusion(t), closed)


def test_sde_and_marginal_prob() -> None:
    sde = VESDE()
    x = torch.randn(5, 3, generator=_gen(0), dtype=F64)
    t = torch.rand(5, generator=_gen(1), dtype=F64)
    drift, g = sde.sde(x, t)
    assert torch.equal(drift, torch.zeros_like(x))
    torch.testing.assert_close(g, sde.diffusion(t))
    mean, std = sde.marginal_prob(x, t)
    assert torch.equal(mean, x)
    assert std.shape == (5,)
    torch.testing.assert_close(std, sde.sigma(t))


def test_prior_sampling_std() -> None:
    sde = VESDE()
    x = sde.prior_sampling((50_000, 4), _gen(0))
    assert x.shape == (50_000, 4)
    assert x.std().item() == pytest.approx(50.0, rel=0.01)
    assert abs(x.mean().item()) < 0.5
    assert torch.equal(x, sde.prior_sampling((50_000, 4), _gen(0)))


@pytest.mark.parametrize(
    "lo, hi", [(0.0, 1.0), (1.0, 1.0), (2.0, 1.0), (-1.0, 5.0), (0.1, math.inf)]
)
def test_vesde_rejects_bad_levels(lo: float, hi: float) -> None:
    with pytest.raises(ValueError, match="sigma_min"):
        VESDE(lo, hi)


# --------------------------------------------------------------------------------------------
# Reverse sampler with the exact Gaussian score
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [1, 3, 8])
def test_reverse_sampler_reproduces_gaussian(dim: int) -> None:
    sde = VESDE()
    mu = torch.linspace(-2.0, 3.0, dim)
    s = 0.5
    x = reverse_sde_sample(_gaussian_score(sde, mu, s), sde, (20_000, dim), generator=_gen(dim))
    assert x.shape == (20_000, dim)
    torch.testing.assert_close(x.mean(0), mu, atol=0.03, rtol=0)
    torch.testing.assert_close(x.std(0), torch.full((dim,), s), atol=0, rtol=0.03)


@pytest.mark.parametrize("t_start", [0.2, 0.5])
def test_reverse_sampler_from_x_init(t_start: float) -> None:
    sde = VESDE()
    dim, s = 4, 1.5
    mu = torch.tensor([1.0, -1.0, 0.0, 4.0])
    std = float(sde.sigma(t_start))
    x_init = mu + math.sqrt(s**2 + std**2) * torch.randn(20_000, dim, generator=_gen(3))
    kept = x_init.clone()
    x = reverse_sde_sample(
        _gaussian_score(sde, mu, s),
        sde,
        x_init.shape,
        steps=25,
        generator=_gen(4),
        x_init=x_init,
        t_start=t_start,
    )
    torch.testing.assert_close(x.mean(0), mu, atol=0.05, rtol=0)
    torch.testing.assert_close(x.std(0), torch.full((dim,), s), atol=0, rtol=0.03)
    assert torch.equal(x_init, kept)  # not modified in place


def test_reverse_sampler_denoise_last_is_tweedie() -> None:
    sde = VESDE()
    score = _gaussian_score(sde, torch.zeros(2), 1e-3)  # a near point mass at 0
    kw = {"steps": 50, "t_end": 0.05}
    clean = reverse_sde_sample(score, sde, (4000, 2), generator=_gen(0), **kw)
    noisy = reverse_sde_sample(score, sde, (4000, 2), generator=_gen(0), denoise_last=False, **kw)
    # Without denoising the draw still carries ~std(t_end) = 0.015 of noise (EM overshoots a
    # point mass by ~10% at 50 steps); the Tweedie step
    # E[x(0) | x(t_end)] = x * 1e-6 / (1e-6 + std^2) removes nearly all of it.
    assert noisy.std().item() == pytest.approx(float(sde.sigma(0.05)), rel=0.2)
    assert clean.std().item() < 0.01 * noisy.std().item()


def test_reverse_sampler_validates() -> None:
    sde = VESDE()
    score = _gaussian_score(sde, torch.zeros(2), 1.0)
    with pytest.raises(ValueError, match="steps"):
        reverse_sde_sample(score, sde, (3, 2), steps=0, generator=_gen(0))
    with pytest.raises(ValueError, match="t_end"):
        reverse_sde_sample(score, sde, (3, 2), t_start=1e-4, generator=_gen(0))
    with pytest.raises(ValueError, match="x_init"):
        reverse_sde_sample(score, sde, (3, 2), x_init=torch.zeros(3, 3), generator=_gen(0))


# --------------------------------------------------------------------------------------------
# Spectral projection
# --------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(d=st.integers(2, 12), data=st.data())
def test_project_reconstruct_round_trip_and_projector(d: int, data: st.DataObject) -> None:
    r = data.draw(st.integers(1, d))
    seed = data.draw(st.integers(0, 2**31 - 1))
    g = _gen(seed)
    theta_M = torch.randn(d, d, generator=g, dtype=F64)
    u, w = singular_bases(theta_M, r)
    eye = torch.eye(r, dtype=F64)
    torch.testing.assert_close(u.mT @ u, eye)
    torch.testing.assert_close(w.mT @ w, eye)
    # Inside the subspace: project(reconstruct(x)) == x.
    x = torch.randn(5, r * r, generator=g, dtype=F64)
    torch.testing.assert_close(project(reconstruct(x, u, w), u, w), x)
    # reconstruct(project(D)) is the two-sided projector P_U D P_W, and it is idempotent.
    delta = torch.randn(5, d, d, generator=g, dtype=F64)
    back = reconstruct(project(delta, u, w), u, w)
    torch.testing.assert_close(back, (u @ u.mT) @ delta @ (w @ w.mT))
    torch.testing.assert_close(reconstruct(project(back, u, w), u, w), back)
    # Batched == unbatched.
    rows = torch.stack([project(delta[i], u, w) for i in range(5)])
    torch.testing.assert_close(project(delta, u, w), rows)
    mats = torch.stack([reconstruct(x[i], u, w) for i in range(5)])
    torch.testing.assert_close(reconstruct(x, u, w), mats)


def test_project_is_row_major_vec() -> None:
    g = _gen(0)
    theta_M = torch.randn(6, 6, generator=g, dtype=F64)
    u, w = singular_bases(theta_M, 3)
    delta = torch.randn(6, 6, generator=g, dtype=F64)
    coef = project(delta, u, w)
    assert coef.shape == (9,)
    for i in range(3):
        for j in range(3):
            assert coef[3 * i + j].item() == pytest.approx((u[:, i] @ delta @ w[:, j]).item())
    # The global kernel itself projects to its top singular values on the diagonal.
    s = torch.linalg.svdvals(theta_M)[:3]
    torch.testing.assert_close(project(theta_M, u, w), torch.diag(s).flatten())


def test_singular_bases_signs_and_truncation() -> None:
    theta_M = torch.randn(8, 8, generator=_gen(1), dtype=F64)
    u, w = singular_bases(theta_M, 4)
    pivots = u.abs().argmax(0)
    assert (u[pivots, torch.arange(4)] > 0).all()
    u2, w2 = singular_bases(-theta_M, 4)
    torch.testing.assert_close(u2, u)
    torch.testing.assert_close(w2, -w)
    uu, s, vh = torch.linalg.svd(theta_M)
    best = uu[:, :4] @ torch.diag(s[:4]) @ vh[:4]
    torch.testing.assert_close(u @ torch.diag(s[:4]) @ w.mT, best)


@pytest.mark.parametrize("rank", [0, 9, -1])
def test_singular_bases_rejects_rank(rank: int) -> None:
    with pytest.raises(ValueError, match="rank"):
        singular_bases(torch.randn(8, 8), rank)


def test_project_rejects_shape() -> None:
    u, w = singular_bases(torch.randn(8, 8, generator=_gen(0)), 2)
    with pytest.raises(ValueError, match="delta_M"):
        project(torch.randn(7, 8), u, w)
    with pytest.raises(ValueError, match="theta"):
        reconstruct(torch.randn(5), u, w)


# --------------------------------------------------------------------------------------------
# Score model and DSM
# --------------------------------------------------------------------------------------------


def test_sinusoidal_embedding() -> None:
    t = torch.tensor([0.0, 1.0, -2.5])
    emb = sinusoidal_embedding(t, 8)
    assert emb.shape == (3, 8)
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(4) / 4)
    torch.testing.assert_close(emb[:, :4], torch.sin(t[:, None] * freqs))
    torch.testing.assert_close(emb[:, 4:], torch.cos(t[:, None] * freqs))
    odd = sinusoidal_embedding(t, 7)
    assert odd.shape == (3, 7)
    assert torch.equal(odd[:, -1], torch.zeros(3))


def test_untrained_score_mlp_is_standard_gaussian_score() -> None:
    sde = VESDE()
    model = ScoreMLP(6, width=32, sde=sde, generator=_gen(0))
    x = torch.randn(10, 6, generator=_gen(1))
    t = torch.rand(10, generator=_gen(2))
    expected = -x / (1.0 + sde.sigma(t) ** 2)[:, None]
    torch.testing.assert_close(model(x, t), expected)
    same = ScoreMLP(6, width=32, sde=sde, generator=_gen(0))
    for a, b in zip(model.parameters(), same.parameters(), strict=True):
        assert torch.equal(a, b)


def test_dsm_loss_is_zero_for_the_exact_score_of_a_point_mass() -> None:
    # For x0 = 0 exactly the perturbed law is N(0, std^2 I), whose score -x / std^2 makes
    # std * s + z vanish; any other score leaves a positive loss.
    sde = VESDE()
    x0 = torch.zeros(64, 3, dtype=F64)
    exact = _gaussian_score(sde, torch.zeros(3, dtype=F64), 0.0)
    assert dsm_loss(exact, sde, x0, generator=_gen(0)).item() == pytest.approx(0.0, abs=1e-20)
    wrong = _gaussian_score(sde, torch.zeros(3, dtype=F64), 1.0)
    assert dsm_loss(wrong, sde, x0, generator=_gen(0)).item() > 0.1


def test_dsm_fit_two_cluster_mixture_2d() -> None:
    sde = VESDE()
    g = _gen(0)
    centres = torch.tensor([[2.0, 0.5], [-2.0, -0.5]])
    data = centres[torch.randint(2, (512,), generator=g)] + 0.2 * torch.randn(512, 2, generator=g)
    model = ScoreMLP(2, width=128, sde=sde, generator=_gen(1))
    losses = fit_score(model, sde, data, steps=600, lr=2e-3, batch_size=256, generator=g)
    assert len(losses) == 600
    assert sum(losses[-100:]) / 100 < 0.8 * sum(losses[:100]) / 100
    with torch.no_grad():
        x = reverse_sde_sample(model, sde, (2000, 2), generator=_gen(2))
    near = torch.cdist(x, centres).min(1)
    assert (near.values < 0.6).float().mean() > 0.8  # mass sits on the clusters
    share = (near.indices == 0).float().mean().item()
    assert 0.3 < share < 0.7  # and on both of them
    torch.testing.assert_close(x.mean(0), data.mean(0), atol=0.3, rtol=0)


def test_dsm_fit_gaussian_8d_mean() -> None:
    sde = VESDE()
    g = _gen(5)
    mu = torch.linspace(-1.5, 1.5, 8)
    data = mu + 0.3 * torch.randn(256, 8, generator=g)
    model = ScoreMLP(8, width=128, sde=sde, generator=_gen(6))
    losses = fit_score(model, sde, data, steps=400, lr=2e-3, batch_size=256, generator=g)
    assert sum(losses[-50:]) < sum(losses[:50])
    with torch.no_grad():
        x = reverse_sde_sample(model, sde, (2000, 8), generator=_gen(7))
    assert (x.mean(0) - mu).abs().max().item() < 0.2
    assert x.std(0).mean().item() < 0.6  # concentrated, not the untrained N(0, I)


def test_fit_score_continues_from_current_weights() -> None:
    sde = VESDE()
    model = ScoreMLP(4, width=32, sde=sde, generator=_gen(0))
    data = torch.randn(16, 4, generator=_gen(1)) + 3.0
    before = [p.detach().clone() for p in model.parameters()]
    assert fit_score(model, sde, data, steps=0, generator=_gen(2)) == []
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    fit_score(model, sde, data, steps=5, generator=_gen(2))
    after = [p.detach().clone() for p in model.parameters()]
    assert not torch.equal(after[-1], before[-1])
    fit_score(model, sde, data, steps=5, generator=_gen(3))
    assert not torch.equal(model.net[-1].weight, after[-1])


# --------------------------------------------------------------------------------------------
# DiffGNOAggregator
# --------------------------------------------------------------------------------------------

DIM = 128


def _states(n: int, seed: int, dim: int = DIM, spread: float = 0.1):
    g = _gen(seed)
    centre = torch.randn(dim, generator=_gen(1000))
    return centre, centre + spread * torch.randn(n, dim, generator=g)


@pytest.mark.parametrize("consensus", CONSENSUS)
def test_aggregate_consensus_near_centre(consensus: str) -> None:
    agg = DiffGNOAggregator(DIM, consensus=consensus, seed=3)
    for rnd in range(3):
        centre, states = _states(40, seed=rnd)
        out = agg.aggregate(states)
        assert out.shape == (DIM,) and out.dtype == states.dtype
        typical = (states - centre).norm(dim=1).mean().item()
        dist = (out - centre).norm().item()
        if consensus == "sample":
            # One draw from the client distribution is about as far out as a client.
            assert dist < 1.5 * typical
        else:
            assert dist < 0.6 * typical
    assert agg.rounds == 3


@pytest.mark.parametrize("consensus", CONSENSUS)
def test_aggregate_keeps_agreed_coordinates(consensus: str) -> None:
    # Clients agree exactly on the first half (e.g. a layer nobody moved): restricted to the
    # states' affine hull the consensus keeps that value; unrestricted, sampler noise leaks in.
    centre, states = _states(12, seed=4)
    states[:, : DIM // 2] = centre[: DIM // 2]
    kw = {"consensus": consensus, "finetune_steps": 3, "seed": 1}
    out = DiffGNOAggregator(DIM, **kw).aggregate(states)
    torch.testing.assert_close(out[: DIM // 2], centre[: DIM // 2], atol=1e-5, rtol=0)
    free = DiffGNOAggregator(DIM, restrict_to_span=False, **kw).aggregate(states)
    assert (free[: DIM // 2] - centre[: DIM // 2]).abs().max().item() > 1e-3


def test_aggregate_float64_and_offset_scale() -> None:
    # Standardization: a far-away, large-scale cloud is handled like a unit one.
    centre, states = _states(40, seed=0)
    states = (1e3 * states + 5e4).to(F64)
    out = DiffGNOAggregator(DIM, seed=0).aggregate(states)
    assert out.dtype == F64
    typical = (states - (1e3 * centre + 5e4)).norm(dim=1).mean().item()
    assert (out - (1e3 * centre + 5e4)).norm().item() < 0.6 * typical


def test_aggregate_single_client_and_identical_states() -> None:
    agg = DiffGNOAggregator(DIM, seed=0)
    state = torch.randn(1, DIM, generator=_gen(0))
    before = copy.deepcopy(agg.model.state_dict())
    assert torch.equal(agg.aggregate(state), state[0])
    assert torch.equal(agg.aggregate(state.expand(7, DIM).clone()), state[0])
    assert agg.rounds == 2
    for k, v in agg.model.state_dict().items():
        assert torch.equal(v, before[k])


def test_aggregate_reproducible() -> None:
    _, s1 = _states(20, seed=1)
    _, s2 = _states(20, seed=2)
    runs = []
    for seed in (7, 7, 8):
        agg = DiffGNOAggregator(DIM, seed=seed, finetune_steps=5)
        runs.append(torch.stack([agg.aggregate(s1), agg.aggregate(s2)]))
    assert torch.equal(runs[0], runs[1])
    assert not torch.allclose(runs[0], runs[2])


def test_score_model_persists_across_rounds() -> None:
    _, s1 = _states(20, seed=1)
    _, s2 = _states(20, seed=2)
    agg = DiffGNOAggregator(DIM, seed=0, finetune_steps=5)
    model = agg.model
    w0 = model.net[-1].weight.detach().clone()
    agg.aggregate(s1)
    w1 = model.net[-1].weight.detach().clone()
    assert agg.model is model and not torch.equal(w0, w1)
    out2 = agg.aggregate(s2)
    assert not torch.equal(model.net[-1].weight, w1)
    # Same round-2 draws, but starting from fresh weights: a different consensus.
    fresh = DiffGNOAggregator(DIM, seed=0, finetune_steps=5)
    fresh.rounds = 1
    assert not torch.allclose(fresh.aggregate(s2), out2)


def test_state_dict_round_trip_reproduces_next_aggregate() -> None:
    _, s1 = _states(20, seed=1)
    _, s2 = _states(20, seed=2)
    agg = DiffGNOAggregator(DIM, seed=11, finetune_steps=5)
    agg.aggregate(s1)
    buf = io.BytesIO()
    torch.save(agg.state_dict(), buf)
    expected = agg.aggregate(s2)
    buf.seek(0)
    resumed = DiffGNOAggregator(DIM, seed=0, finetune_steps=5)
    resumed.load_state_dict(torch.load(buf, weights_only=True))
    assert resumed.rounds == 1
    assert torch.equal(resumed.aggregate(s2), expected)
    with pytest.raises(ValueError, match="dim"):
        DiffGNOAggregator(DIM + 1).load_state_dict(agg.state_dict())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_aggregate_rejects_non_finite(bad: float) -> None:
    _, states = _states(5, seed=0)
    states[3, 7] = bad
    agg = DiffGNOAggregator(DIM)
    with pytest.raises(ValueError, match=r"non-finite states in rows \[3\]"):
        agg.aggregate(states)
    assert agg.rounds == 0


def test_aggregate_rejects_shapes_and_arguments() -> None:
    agg = DiffGNOAggregator(DIM)
    for bad in (torch.randn(DIM), torch.randn(3, DIM + 1), torch.randn(0, DIM)):
        with pytest.raises(ValueError, match="shape"):
            agg.aggregate(bad)
    with pytest.raises(ValueError, match="float"):
        agg.aggregate(torch.ones(3, DIM, dtype=torch.int64))
    with pytest.raises(ValueError, match="consensus"):
        DiffGNOAggregator(DIM, consensus="median")
    with pytest.raises(ValueError, match="denoise_t"):
        DiffGNOAggregator(DIM, denoise_t=0.0)
    with pytest.raises(ValueError, match="num_samples"):
        DiffGNOAggregator(DIM, num_samples=0)


def test_aggregate_leaves_torch_threads_alone() -> None:
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        _, states = _states(8, seed=0)
        DiffGNOAggregator(DIM, finetune_steps=1).aggregate(states)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(previous)
