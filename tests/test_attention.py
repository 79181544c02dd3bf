"""Tests for ``umeda_flwr.nn.attention``: spectral gate, FAVOR+ features, SGLT/LAT/softmax."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from umeda_flwr.nn.attention import (
    ATTENTION_KINDS,
    GATE_MODES,
    FavorFeatures,
    MultiHeadAttention,
    attention_kernel,
    linear_attention,
    softmax_attention,
    spectral_gate,
)

F64 = torch.float64
# (m, d_h): more features than width, fewer, square.
SHAPES = [(12, 6), (4, 6), (6, 6)]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _spread_kernels(shape: tuple[int, ...], seed: int, dtype: torch.dtype = F64) -> torch.Tensor:
    """Random kernels whose spectra span two decades, so the soft gate's transition is active."""
    *lead, m, d = shape
    columns = torch.logspace(0, -2, d, dtype=F64)
    return (torch.randn(*lead, m, d, generator=_gen(seed), dtype=F64) * columns).to(dtype)


def _svd_gate(
    kv: torch.Tensor, mode: str, tau: float = 0.05, beta: float = 0.01, rank: int | None = None
) -> torch.Tensor:
    """Reference ``U diag(g(S) S) Vh`` from an explicit reduced SVD."""
    u, s, vh = torch.linalg.svd(kv, full_matrices=False)
    ratio = s / s[..., :1]
    if mode == "soft":
        gate = torch.sigmoid((ratio - tau) / beta)
    elif mode == "hard":
        gate = (ratio > tau).to(s.dtype)
    else:
        gate = (torch.arange(s.shape[-1]) < rank).to(s.dtype).expand_as(s)
    return (u * (gate * s).unsqueeze(-2)) @ vh


def _degenerate_kernels() -> dict[str, torch.Tensor]:
    """Kernels with repeated singular values, where autograd through eigh/SVD breaks."""
    orthonormal, _ = torch.linalg.qr(torch.randn(2, 8, 4, generator=_gen(5), dtype=F64))
    duplicated = torch.randn(2, 8, 4, generator=_gen(6), dtype=F64)
    duplicated[..., 1] = duplicated[..., 0]
    return {
        "orthonormal": orthonormal,
        "zero": torch.zeros(2, 8, 4, dtype=F64),
        "duplicated": duplicated,
        "wide-orthonormal-rows": orthonormal.mT.contiguous(),
    }


# --------------------------------------------------------------------------------------------
# spectral_gate: values
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("mode", ["soft", "hard", "rank"])
def test_gate_matches_svd_reference(mode: str, shape: tuple[int, int]) -> None:
    kv = _spread_kernels((2, 3, *shape), seed=1)
    expected = _svd_gate(kv, mode, rank=2)
    torch.testing.assert_close(spectral_gate(kv, mode=mode, rank=2), expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("mode", ["soft", "hard", "rank"])
def test_gate_float32_and_any_leading_dims(mode: str) -> None:
    kv = _spread_kernels((2, 1, 3, 10, 5), seed=2)
    expected = _svd_gate(kv, mode, rank=3)
    got = spectral_gate(kv.float(), mode=mode, rank=3)
    assert got.dtype == torch.float32 and got.shape == kv.shape
    torch.testing.assert_close(got.double(), expected, atol=2e-6, rtol=0)
    # A single unbatched matrix works too.
    torch.testing.assert_close(spectral_gate(kv[0, 0, 0], mode=mode, rank=3), expected[0, 0, 0])


def test_soft_gate_attenuates_small_singular_values() -> None:
    u, _ = torch.linalg.qr(torch.randn(8, 4, generator=_gen(3), dtype=F64))
    w, _ = torch.linalg.qr(torch.randn(4, 4, generator=_gen(4), dtype=F64))
    s = torch.tensor([2.0, 1.0, 0.1, 0.02], dtype=F64)  # ratios 1, 0.5, 0.05, 0.01
    gated = spectral_gate((u * s) @ w.mT, mode="soft")
    kept = torch.linalg.svdvals(gated) / s
    torch.testing.assert_close(kept[:2], torch.ones(2, dtype=F64))
    torch.testing.assert_close(kept[2], torch.tensor(0.5, dtype=F64))  # at tau: sigmoid(0)
    assert kept[3] < 0.02


def test_none_is_identity() -> None:
    kv = torch.randn(2, 3, 5, 4, generator=_gen(7))
    assert spectral_gate(kv, mode="none") is kv


@settings(max_examples=25, deadline=None)
@given(
    scale=st.floats(1e-3, 1e3),
    mode=st.sampled_from(["soft", "hard", "rank", "none"]),
    m=st.integers(1, 9),
    d=st.integers(1, 6),
    seed=st.integers(0, 2**16),
)
def test_gate_is_scale_equivariant(scale: float, mode: str, m: int, d: int, seed: int) -> None:
    kv = _spread_kernels((3, m, d), seed=seed)
    torch.testing.assert_close(
        spectral_gate(scale * kv, mode=mode, rank=2),
        scale * spectral_gate(kv, mode=mode, rank=2),
        atol=1e-10 * scale,
        rtol=1e-9,
    )


def test_hard_gate_is_rank_k_truncation() -> None:
    u, _ = torch.linalg.qr(torch.randn(3, 10, 6, generator=_gen(8), dtype=F64))
    w, _ = torch.linalg.qr(torch.randn(3, 6, 6, generator=_gen(9), dtype=F64))
    s = torch.tensor([3.0, 2.0, 1.0, 0.2, 0.1, 0.05], dtype=F64)
    kv = (u * s) @ w.mT
    hard = spectral_gate(kv, mode="hard", tau=0.1)  # keeps s/s_1 in {1, 2/3, 1/3}
    torch.testing.assert_close(hard, spectral_gate(kv, mode="rank", rank=3))
    torch.testing.assert_close(hard, (u[..., :3] * s[:3]) @ w[..., :3].mT)


def test_bad_mode_and_rank_raise() -> None:
    kv = torch.randn(4, 3, generator=_gen(10))
    with pytest.raises(ValueError, match=r"'bogus'.*soft"):
        spectral_gate(kv, mode="bogus")
    for rank in (None, 0, -1):
        with pytest.raises(ValueError, match="rank"):
            spectral_gate(kv, mode="rank", rank=rank)
    with pytest.raises(ValueError, match="beta"):
        spectral_gate(kv, mode="soft", beta=0.0)
    # More than min(m, d_h) keeps everything.
    torch.testing.assert_close(spectral_gate(kv, mode="rank", rank=10), kv)


# --------------------------------------------------------------------------------------------
# spectral_gate: gradients
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize(("tau", "beta"), [(0.05, 0.01), (0.3, 0.2)])
def test_soft_gate_gradcheck(shape: tuple[int, int], tau: float, beta: float) -> None:
    kv = _spread_kernels((2, *shape), seed=11).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: spectral_gate(x, mode="soft", tau=tau, beta=beta), kv)


@pytest.mark.parametrize("shape", SHAPES)
def test_soft_gate_gradient_matches_svd_autograd(shape: tuple[int, int]) -> None:
    kv = _spread_kernels((2, 3, *shape), seed=12).requires_grad_()
    upstream = torch.randn(kv.shape, generator=_gen(13), dtype=F64)
    (ours,) = torch.autograd.grad(spectral_gate(kv, mode="soft"), kv, upstream)
    (ref,) = torch.autograd.grad(_svd_gate(kv, "soft"), kv, upstream)
    torch.testing.assert_close(ours, ref, atol=1e-10, rtol=1e-8)


def test_soft_gate_gradcheck_at_a_zero_singular_value() -> None:
    # Duplicated columns: the true map is still C^1 there (g(s/s_1) s is smooth at s = 0).
    kv = _degenerate_kernels()["duplicated"].requires_grad_()
    assert torch.autograd.gradcheck(lambda x: spectral_gate(x, mode="soft", beta=0.2), kv)


@pytest.mark.parametrize("case", list(_degenerate_kernels()))
@pytest.mark.parametrize("mode", GATE_MODES)
def test_gradients_finite_on_repeated_singular_values(mode: str, case: str) -> None:
    kv = _degenerate_kernels()[case].requires_grad_()
    upstream = torch.randn(kv.shape, generator=_gen(14), dtype=F64)
    out = spectral_gate(kv, mode=mode, rank=2, tau=0.5, beta=0.3)
    (grad,) = torch.autograd.grad(out, kv, upstream)
    assert torch.isfinite(out).all() and torch.isfinite(grad).all()
    if case == "zero":
        assert out.abs().max() == 0
    # Euler's identity for the degree-1 homogeneous map: <dL/dkv, kv> = <upstream, gate(kv)>.
    torch.testing.assert_close((grad * kv).sum(), (upstream * out).sum().detach())


def test_soft_gradient_on_orthonormal_columns_is_the_identity_map() -> None:
    # All s_i / s_1 = 1 where the default gate is flat at 1: the gate is locally the identity.
    kv = _degenerate_kernels()["orthonormal"].requires_grad_()
    upstream = torch.randn(kv.shape, generator=_gen(15), dtype=F64)
    (grad,) = torch.autograd.grad(spectral_gate(kv, mode="soft"), kv, upstream)
    torch.testing.assert_close(grad, upstream)


# --------------------------------------------------------------------------------------------
# FAVOR+ features
# --------------------------------------------------------------------------------------------


def test_features_positive_and_stabilized() -> None:
    fm = FavorFeatures(8, 16, num_heads=2)
    x = 2.0 * torch.randn(3, 2, 5, 8, generator=_gen(20))
    for is_query in (True, False):
        phi = fm(x, is_query=is_query)
        assert phi.shape == (3, 2, 5, 16)
        assert (phi > 0).all()
    mask = torch.tensor([[True, True, False, True, False]] * 3)
    for is_query in (True, False):
        phi = fm(x, is_query=is_query, mask=mask)
        assert (phi[:, :, ~mask[0]] == 0).all() and (phi[:, :, mask[0]] > 0).all()
    # Large inputs would overflow/underflow exp without the stabilizers.
    big = 30.0 * torch.randn(3, 2, 5, 8, generator=_gen(21))
    phi_q = fm(big, is_query=True)
    torch.testing.assert_close(phi_q.amax(-1), torch.full((3, 2, 5), 16**-0.5))
    phi_k = fm(big, is_query=False)
    torch.testing.assert_close(phi_k.amax(dim=(-2, -1)), torch.full((3, 2), 16**-0.5))


def test_features_not_in_state_dict() -> None:
    fm = FavorFeatures(8, 16, num_heads=2)
    assert "projection" in dict(fm.named_buffers())
    assert fm.state_dict() == {}
    mha = MultiHeadAttention(16, 2, num_features=8)
    assert set(mha.state_dict()) == {
        "query.weight",
        "key.weight",
        "value.weight",
        "out.weight",
        "out.bias",
    }
    assert mha.double().feature_map.projection.dtype == F64


def test_redraw_reproducible_and_default_deterministic() -> None:
    a, b = FavorFeatures(4, 12, num_heads=3), FavorFeatures(4, 12, num_heads=3)
    torch.testing.assert_close(a.projection, b.projection, rtol=0, atol=0)
    fresh = a.projection.clone()
    a.redraw(_gen(0))
    torch.testing.assert_close(a.projection, fresh, rtol=0, atol=0)  # default seed is 0
    a.redraw(_gen(42))
    b.redraw(_gen(42))
    torch.testing.assert_close(a.projection, b.projection, rtol=0, atol=0)
    b.redraw(_gen(43))
    assert not torch.allclose(a.projection, b.projection)
    assert not torch.allclose(a.projection[0], a.projection[1])  # heads draw independently


def test_projection_rows_orthogonal_within_blocks() -> None:
    fm = FavorFeatures(6, 15, num_heads=2).double()  # blocks of 6, 6 and a partial 3
    fm.redraw(_gen(60))  # a draw made after .double() keeps float64 precision
    for start, stop in ((0, 6), (6, 12), (12, 15)):
        rows = fm.projection[:, start:stop]
        gram = rows @ rows.mT
        off_diagonal = gram - torch.diag_embed(gram.diagonal(dim1=-2, dim2=-1))
        assert off_diagonal.abs().max() < 1e-10
    assert not torch.allclose(fm.projection[0, 0].norm(), fm.projection[0, 1].norm())


def _favor_error(num_features: int, seed: int) -> tuple[float, float]:
    """Relative error of gate-"none" linear attention vs exact softmax, and of uniform weights."""
    g = _gen(seed)
    q, k = (0.5 * torch.randn(2, 4, 32, 16, generator=g, dtype=F64) for _ in range(2))
    v = torch.randn(2, 4, 32, 16, generator=g, dtype=F64)
    exact = softmax_attention(q, k, v)
    fm = FavorFeatures(16, num_features, num_heads=4).double()
    fm.redraw(_gen(seed + 1))
    approx = linear_attention(q, k, v, feature_map=fm, gate="none")
    uniform = v.mean(-2, keepdim=True).expand_as(exact)
    norm = exact.norm()
    return ((approx - exact).norm() / norm).item(), ((uniform - exact).norm() / norm).item()


def test_favor_approximates_softmax_attention() -> None:
    errors = {m: [_favor_error(m, seed)[0] for seed in (30, 31)] for m in (16, 128, 1024)}
    _, uniform_error = _favor_error(16, 30)
    mean = {m: sum(e) / len(e) for m, e in errors.items()}
    assert mean[1024] < 0.12
    assert mean[1024] < 0.5 * uniform_error  # better than ignoring the attention weights
    assert mean[1024] < mean[128] < mean[16]
    assert mean[1024] < 0.4 * mean[16]  # ~ 1/sqrt(m) would give 1/8


# --------------------------------------------------------------------------------------------
# Kernel, padding, discretization
# --------------------------------------------------------------------------------------------


def _mha(
    kind: str,
    gate: str = "soft",
    *,
    width: int = 16,
    heads: int = 2,
    features: int = 8,
    dtype: torch.dtype = F64,
) -> MultiHeadAttention:
    """A small layer whose weights come from an explicit generator (not nn.Linear's global RNG)."""
    mha = MultiHeadAttention(width, heads, kind=kind, num_features=features, gate=gate, rank=3)
    g = _gen(1234)
    with torch.no_grad():
        for param in mha.parameters():
            param.copy_(torch.randn(param.shape, generator=g) / param.shape[-1] ** 0.5)
    return mha.to(dtype)


@pytest.mark.parametrize("kind", ATTENTION_KINDS)
def test_padding_invariance(kind: str) -> None:
    mha = _mha(kind)
    lengths = (5, 8)
    padded_len = 11
    # Garbage padding at two scales: huge values, and ones whose features would dominate the
    # key stabilizer if it looked at padded tokens.
    x = torch.randn(2, padded_len, 16, generator=_gen(40), dtype=F64)
    x = x * torch.tensor([100.0, 3.0]).repeat(padded_len)[:padded_len, None]
    real = torch.randn(2, padded_len, 16, generator=_gen(41), dtype=F64)
    mask = torch.arange(padded_len) < torch.tensor(lengths)[:, None]
    x = torch.where(mask[..., None], real, x)
    out = mha(x, key_mask=mask)
    kernel = mha.kernel(x, key_mask=mask) if kind != "softmax" else None
    for b, n in enumerate(lengths):
        alone = x[b : b + 1, :n]
        torch.testing.assert_close(out[b : b + 1, :n], mha(alone), atol=1e-12, rtol=1e-10)
        if kernel is not None:
            torch.testing.assert_close(kernel[b : b + 1], mha.kernel(alone), atol=1e-12, rtol=1e-10)


def test_attention_kernel_ignores_padded_entries() -> None:
    g = _gen(42)
    phi_k = torch.rand(2, 3, 6, 5, generator=g, dtype=F64)
    v = torch.randn(2, 3, 6, 4, generator=g, dtype=F64)
    mask = torch.tensor([[True] * 4 + [False] * 2, [True] * 6])
    kv, z = attention_kernel(phi_k, v, mask)
    torch.testing.assert_close(kv[0], phi_k[0, :, :4].mT @ v[0, :, :4] / 4)
    torch.testing.assert_close(z[0], phi_k[0, :, :4].mean(-2))
    phi_k[0, :, 4:], v[0, :, 4:] = torch.inf, torch.nan
    kv_bad, z_bad = attention_kernel(phi_k, v, mask)
    torch.testing.assert_close(kv_bad, kv)
    torch.testing.assert_close(z_bad, z)


@pytest.mark.parametrize("kind", ["lat", "sglt"])
def test_kernel_shape_independent_of_length(kind: str) -> None:
    mha = _mha(kind)
    for length in (1, 7, 50):
        x = torch.randn(3, length, 16, generator=_gen(length), dtype=F64)
        assert mha.kernel(x).shape == (3, 2, 8, 8)


@pytest.mark.parametrize("kind", ATTENTION_KINDS)
def test_duplicating_every_token_changes_nothing(kind: str) -> None:
    mha = _mha(kind)
    x = torch.randn(2, 9, 16, generator=_gen(43), dtype=F64)
    doubled = x.repeat_interleave(2, dim=1)
    if kind != "softmax":
        torch.testing.assert_close(mha.kernel(doubled), mha.kernel(x))  # mean, not sum
    torch.testing.assert_close(mha(doubled)[:, ::2], mha(x))


def test_kernel_is_linear_in_value_weight() -> None:
    mha = _mha("sglt")
    x = torch.randn(2, 6, 16, generator=_gen(44), dtype=F64)
    w1 = torch.randn(16, 16, generator=_gen(45), dtype=F64)
    w2 = torch.randn(16, 16, generator=_gen(46), dtype=F64)

    def kernel_with(weight: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            mha.value.weight.copy_(weight)
        return mha.kernel(x)

    torch.testing.assert_close(
        kernel_with(2.0 * w1 - 3.0 * w2), 2.0 * kernel_with(w1) - 3.0 * kernel_with(w2)
    )


# --------------------------------------------------------------------------------------------
# MultiHeadAttention
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "gate"),
    [("lat", "soft"), ("softmax", "soft")] + [("sglt", gate) for gate in GATE_MODES],
)
def test_mha_forward_backward(kind: str, gate: str) -> None:
    mha = _mha(kind, gate, width=32, heads=4, features=16, dtype=torch.float32)
    x = torch.randn(2, 10, 32, generator=_gen(50), requires_grad=True)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 6:] = False
    out = mha(x, key_mask=mask)
    assert out.shape == (2, 10, 32) and torch.isfinite(out).all()
    out[mask].square().sum().backward()
    assert torch.isfinite(x.grad).all()
    for name, param in mha.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
    assert mha.value.weight.grad.abs().sum() > 0
    assert (mha.feature_map is None) == (kind == "softmax")
    assert mha.gate == (gate if kind == "sglt" else "none")


def test_mha_lat_differs_from_sglt_only_by_the_gate() -> None:
    lat, sglt = _mha("lat"), _mha("sglt", gate="rank")
    x = torch.randn(2, 12, 16, generator=_gen(51), dtype=F64)
    torch.testing.assert_close(lat.kernel(x), sglt.kernel(x))
    assert not torch.allclose(lat(x), sglt(x))


def test_mha_redraw_features() -> None:
    mha = _mha("sglt")
    x = torch.randn(1, 5, 16, generator=_gen(52), dtype=F64)
    before = mha(x)
    mha.redraw_features(_gen(7))
    assert not torch.allclose(mha(x), before)
    mha.redraw_features(_gen(0))
    torch.testing.assert_close(mha(x), before)
    _mha("softmax").redraw_features(_gen(7))  # no-op, no error


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"d_model": 30, "num_heads": 4}, "d_model=30"),
        ({"kind": "performer"}, "'performer'"),
        ({"gate": "sharp"}, "'sharp'"),
        ({"rank": 9}, "rank=9"),
        ({"rank": 0}, "rank=0"),
        ({"gate": "rank"}, "rank=None"),
        ({"beta": 0.0}, "beta=0.0"),
        ({"tau": 1.5}, "tau=1.5"),
        ({"num_features": 0}, "num_features"),
    ],
)
def test_mha_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    args = {"d_model": 16, "num_heads": 2} | kwargs
    with pytest.raises(ValueError, match=match):
        MultiHeadAttention(args.pop("d_model"), args.pop("num_heads"), **args)
