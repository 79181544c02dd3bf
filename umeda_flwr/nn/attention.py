"""Attention for the SGLT encoder: FAVOR+ features, the spectral gate, linear and exact attention.

Implements Sec. SGLT of the paper:

* the linear-attention kernel ``M = phi(K)^T V / L`` per head, with the normalizer
  ``z = phi(K)^T 1 / L`` (means over real tokens, DESIGN 3.2);
* Eq. (svd), (soft_gate) and (filteredM), the spectral gate ``M_hat = U (g(S) * S) W^T``,
  with the gate on the relative spectrum ``g(s_i) = sigmoid((s_i / s_1 - tau) / beta)``
  (DESIGN 3.3), its hard-threshold and top-``r`` variants, and ``"none"`` (LAT);
* Eq. (sglt_out_norm), the normalized output ``phi(Q) M_hat / (phi(Q) z + eps)``;
* FAVOR+ positive orthogonal random features (Choromanski et al., Performer) for ``phi``,
  drawn from an explicit generator and kept out of the ``state_dict`` (DESIGN 3.4).

The gate is computed as ``M_hat = M W diag(g) W^T`` with ``(W, s^2)`` from the eigendecomposition
of the small ``d_h x d_h`` Gram matrix ``M^T M``; see :func:`spectral_gate`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from umeda_flwr.config import ATTENTION_KINDS, GATE_MODES

#: Seed of the projection a fresh :class:`FavorFeatures` holds until :meth:`~FavorFeatures.redraw`.
DEFAULT_FEATURE_SEED = 0

# The Gram matrix is only d_h x d_h per head, so its eigendecomposition runs in float64 whatever
# the input dtype: measured on CPU (32 heads x 32x32) float64 eigh costs the same as float32
# (~2 ms), and it keeps the small eigenvalues of M^T M (the squared spectrum) accurate.
_GATE_DTYPE = torch.float64
# Floor of s_1^2: a zero kernel gives ratios 0/floor = 0 (output 0, gradients finite), and the
# floor is far below the squared spectrum of any nonzero float32 kernel (>= ~1e-90).
_TOP_FLOOR = 1e-200
# Eigenvalues closer than this (relative to s_1^2) count as repeated in the divided differences.
# In float64 the cancellation error of the quotient is ~1e-16 / 1e-9 and the error of the
# derivative replacing it is ~f''' * 1e-18: both negligible.
_REPEATED_RTOL = 1e-9
# The derivative of sqrt(lambda) is unbounded at 0; it only ever multiplies s_i * s_j <= ratio,
# so flooring the ratio at 1e-6 keeps it finite and changes the gradient by <= ~1e-6.
_RATIO_FLOOR = 1e-6
# Inside :func:`twice_differentiable`: the soft gate runs on plain autograd.
_TWICE_DIFFERENTIABLE: ContextVar[bool] = ContextVar("twice_differentiable", default=False)


# --------------------------------------------------------------------------------------------
# Spectral gate, Eq. (svd)-(filteredM)
# --------------------------------------------------------------------------------------------


class _SoftSpectralGate(torch.autograd.Function):
    """Soft gate ``kv -> kv F(kv^T kv)``, ``F(A) = W diag(f(lambda)) W^T``, with exact gradients.

    ``f(lambda) = g(sqrt(lambda / lambda_max))`` is the soft gate on the relative spectrum.

    The backward pass of the spectral matrix function ``F`` is the Daleckii-Krein formula
    ``dF = W [(W^T dA W) o Delta] W^T`` with divided differences
    ``Delta_ij = (f_i - f_j) / (lambda_i - lambda_j)`` (``(f'_i + f'_j) / 2``, the limit, for
    repeated eigenvalues), plus the term from ``f``'s dependence on ``lambda_max = s_1^2``:
    ``d lambda_max = w_1^T dA w_1``. For a repeated top eigenvalue ``w_1 w_1^T`` is replaced
    by the mean projector onto its eigenspace, which does not depend on the basis ``eigh``
    picks. Plain autograd through ``eigh`` divides by ``lambda_i - lambda_j`` and returns
    inf/NaN there. ``A = kv^T kv`` and the products with ``kv`` are fused in here, so autograd
    records one node and the Gram matrix's backward is one matmul (``dL/dkv = 2 kv dL/dA``).
    """

    @staticmethod
    def forward(ctx, kv: Tensor, tau: float, beta: float) -> Tensor:
        wide = kv.to(_GATE_DTYPE)
        gram = wide.mT @ wide
        lam, vecs = torch.linalg.eigh(gram)
        top = lam[..., -1:].clamp_min(_TOP_FLOOR)
        ratio = (lam.clamp_min(0.0) / top).sqrt()
        gate = torch.sigmoid((ratio - tau) / beta)
        filt = ((vecs * gate.unsqueeze(-2)) @ vecs.mT).to(kv.dtype)
        ctx.save_for_backward(kv, filt, lam, vecs, top, gate, ratio)
        ctx.beta = beta
        return kv @ filt

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        kv, filt, lam, vecs, top, gate, ratio = ctx.saved_tensors
        grad_filt = (kv.mT @ grad).to(_GATE_DTYPE)
        slope = gate * (1.0 - gate) / ctx.beta  # dg/dr
        # f_i = g(r_i), r_i = sqrt(lambda_i / lambda_max): partials in lambda_i, lambda_max.
        d_lam = slope / (2.0 * top * ratio.clamp_min(_RATIO_FLOOR))
        d_top = -slope * ratio / (2.0 * top)

        rotated = vecs.mT @ grad_filt @ vecs
        rotated = 0.5 * (rotated + rotated.mT)  # F is a function of symmetric A only

        gap = lam.unsqueeze(-1) - lam.unsqueeze(-2)
        repeated = gap.abs() <= _REPEATED_RTOL * top.unsqueeze(-1)
        quotient = (gate.unsqueeze(-1) - gate.unsqueeze(-2)) / torch.where(repeated, 1.0, gap)
        limit = 0.5 * (d_lam.unsqueeze(-1) + d_lam.unsqueeze(-2))
        inner = rotated * torch.where(repeated, limit, quotient)

        coeff = (rotated.diagonal(dim1=-2, dim2=-1) * d_top).sum(-1, keepdim=True)
        in_top = (lam[..., -1:] - lam <= _REPEATED_RTOL * top).to(lam.dtype)
        inner = inner + torch.diag_embed(coeff * in_top / in_top.sum(-1, keepdim=True))
        # dL/dA is symmetric, so A = kv^T kv contributes 2 kv dL/dA.
        grad_gram2 = (vecs @ (2.0 * inner) @ vecs.mT).to(kv.dtype)
        grad_kv = grad @ filt
        # Accumulate the second product into the first inside the GEMM (no extra pass).
        grad_kv.view(-1, *kv.shape[-2:]).baddbmm_(
            kv.reshape(-1, *kv.shape[-2:]), grad_gram2.reshape(-1, *grad_gram2.shape[-2:])
        )
        return grad_kv, None, None


@contextmanager
def twice_differentiable() -> Iterator[None]:
    """Within it, the soft gate is differentiable twice: plain autograd through ``eigh``.

    :class:`_SoftSpectralGate`'s backward is exact and finite at repeated eigenvalues but
    is not itself differentiable; what differentiates a gradient (a gradient-inversion
    attack, umeda_flwr/inversion.py) needs this path instead. Its gradients equal the custom
    backward's for distinct eigenvalues and are NaN-prone where two coincide; the forward
    is the same up to the ratio floored at ``_RATIO_FLOOR`` (under 1e-6 of the output).
    """
    token = _TWICE_DIFFERENTIABLE.set(True)
    try:
        yield
    finally:
        _TWICE_DIFFERENTIABLE.reset(token)


def _soft_gate_autograd(kv: Tensor, tau: float, beta: float) -> Tensor:
    wide = kv.to(_GATE_DTYPE)
    lam, vecs = torch.linalg.eigh(wide.mT @ wide)
    top = lam[..., -1:].clamp_min(_TOP_FLOOR)
    ratio = (lam / top).clamp_min(_RATIO_FLOOR**2).sqrt()
    gate = torch.sigmoid((ratio - tau) / beta)
    return kv @ ((vecs * gate.unsqueeze(-2)) @ vecs.mT).to(kv.dtype)


def _projector(gram: Tensor, mode: str, tau: float, rank: int | None) -> Tensor:
    """Orthogonal projector onto the kept right singular directions (no gradient)."""
    lam, vecs = torch.linalg.eigh(gram)
    if mode == "hard":
        top = lam[..., -1:].clamp_min(_TOP_FLOOR)
        keep = (lam.clamp_min(0.0) / top).sqrt() > tau
    else:  # "rank": eigh sorts ascending, so the top `rank` are the last ones
        keep = torch.arange(lam.shape[-1], device=lam.device) >= lam.shape[-1] - rank
        keep = keep.expand_as(lam)
    return (vecs * keep.unsqueeze(-2).to(vecs.dtype)) @ vecs.mT


def spectral_gate(
    kv: Tensor,
    *,
    mode: str,
    tau: float = 0.05,
    beta: float = 0.01,
    rank: int | None = None,
) -> Tensor:
    """Spectrally gate per-head kernels, Eq. (filteredM): ``U (g(S) * S) W^T``.

    Parameters
    ----------
    kv
        Kernels ``(..., m, d_h)`` (``m`` random features by head width), any leading dims.
    mode
        ``"soft"``: ``g(s_i) = sigmoid((s_i / s_1 - tau) / beta)``, Eq. (soft_gate) on the
        relative spectrum, so ``gate(c * kv) = c * gate(kv)`` for ``c > 0``.
        ``"hard"``: keep ``s_i`` with ``s_i / s_1 > tau`` (truncated SVD).
        ``"rank"``: keep the top ``rank`` singular values.
        ``"none"``: return ``kv`` itself (LAT).
    tau, beta
        Threshold and temperature of the gate on ``s_i / s_1``; ``beta > 0`` (soft only).
    rank
        Number of singular values kept by ``"rank"`` (``>= 1``; above ``min(m, d_h)`` keeps all).

    Returns
    -------
    Tensor
        The gated kernels, same shape and dtype as ``kv``.

    Raises
    ------
    ValueError
        For an unknown ``mode``, a missing or non-positive ``rank`` in ``"rank"`` mode, a
        non-positive ``beta`` in ``"soft"`` mode, or ``kv`` with fewer than two dims.

    Notes
    -----
    With ``kv = U S W^T``, ``U g(S) S W^T = kv W diag(g) W^T``, and ``(W, S^2)`` is the
    eigendecomposition of the ``d_h x d_h`` Gram matrix ``kv^T kv``, ``s_i = sqrt(max(l_i, 0))``:
    one small symmetric eigenproblem per head (in float64), batched over all leading dims,
    instead of an ``m x d_h`` SVD. Null directions of ``kv`` (``m < d_h``) get gate ``g(0)`` but
    are annihilated by ``kv``, so the result equals the reduced-SVD formula.

    Gradients are finite also for repeated singular values and ``kv = 0``. ``"soft"`` is
    differentiated exactly through a custom Daleckii-Krein backward (see
    :class:`_SoftSpectralGate`). ``"hard"`` and ``"rank"`` have piecewise-constant gates; they use
    the projector ``P = W diag(1[kept]) W^T`` with the eigenbasis detached (straight-through in
    the basis), so the gradient is ``grad @ P``: the exact gradient of the projector's rotation
    has ``1 / (s_i^2 - s_j^2)`` across the cut, which explodes when a kept and a dropped
    singular value come close.

    """
    if mode not in GATE_MODES:
        raise ValueError(f"unknown gate mode {mode!r}; expected one of {GATE_MODES}")
    if mode == "none":
        return kv
    if kv.ndim < 2:
        raise ValueError(f"kv must have shape (..., m, d_h); got shape {tuple(kv.shape)}")
    if mode == "rank" and (rank is None or rank < 1):
        raise ValueError(f"gate mode 'rank' needs rank >= 1; got rank={rank!r}")
    if mode == "soft" and not beta > 0:
        raise ValueError(f"soft gate needs beta > 0; got beta={beta!r}")

    if mode == "soft":
        if _TWICE_DIFFERENTIABLE.get():
            return _soft_gate_autograd(kv, float(tau), float(beta))
        return _SoftSpectralGate.apply(kv, float(tau), float(beta))
    with torch.no_grad():
        wide = kv.detach().to(_GATE_DTYPE)
        filt = _projector(wide.mT @ wide, mode, float(tau), rank)
    return kv @ filt.to(kv.dtype)


# --------------------------------------------------------------------------------------------
# FAVOR+ features
# --------------------------------------------------------------------------------------------


def _orthogonal_gaussian_rows(
    num_heads: int, num_features: int, head_dim: int, generator: torch.Generator
) -> Tensor:
    """Draw Performer's projection ``(num_heads, m, d_h)`` in float64 on CPU.

    Rows are orthogonal within each block of ``d_h`` (Haar-random orthogonal blocks from a
    sign-corrected QR) and have chi(``d_h``)-distributed norms, so each row is marginally
    ``N(0, I)`` and the kernel estimate stays unbiased.
    """
    blocks = -(-num_features // head_dim)
    gauss = torch.randn(
        num_heads, blocks, head_dim, head_dim, generator=generator, dtype=torch.float64
    )
    q, r = torch.linalg.qr(gauss)
    # QR alone is not Haar-distributed; fixing the signs of diag(R) makes it so.
    q = q * torch.sign(r.diagonal(dim1=-2, dim2=-1)).unsqueeze(-2)
    rows = q.mT.reshape(num_heads, blocks * head_dim, head_dim)[:, :num_features]
    norms = torch.randn(
        num_heads, num_features, head_dim, generator=generator, dtype=torch.float64
    ).norm(dim=-1)
    return rows * norms.unsqueeze(-1)


class FavorFeatures(nn.Module):
    """FAVOR+ positive orthogonal random features for the softmax kernel ``exp(q.k / sqrt(d_h))``.

    ``phi(x) = exp(w^T x' - |x'|^2 / 2 - c) / sqrt(m)`` with ``x' = x / d_h^(1/4)``, so that
    ``E[phi(q)^T phi(k)] = exp(q.k / sqrt(d_h)) exp(-c_q - c_k)``. The stabilizer ``c`` is the
    largest exponent of each query token (a per-row constant that cancels in Eq.
    (sglt_out_norm)), and for keys one largest exponent per (batch, head) over real tokens (a
    common factor of ``M`` and ``z``, which the scale-equivariant gate and the normalization
    cancel); stabilizers carry no gradient. Padded tokens get features exactly 0.

    Parameters
    ----------
    head_dim
        Head width ``d_h``.
    num_features
        Number of random features ``m`` per head.
    num_heads
        Independent projections, one per head; ``1`` broadcasts over any number of heads.

    Notes
    -----
    The projection is a non-persistent buffer: it is not in ``state_dict``, because FedAvg
    would average independent random matrices. Every party draws it from the seed the server
    sends (:meth:`redraw`); a fresh module holds the draw of seed :data:`DEFAULT_FEATURE_SEED`.

    """

    projection: Tensor

    def __init__(self, head_dim: int, num_features: int, *, num_heads: int = 1) -> None:
        super().__init__()
        for name, value in (
            ("head_dim", head_dim),
            ("num_features", num_features),
            ("num_heads", num_heads),
        ):
            if value < 1:
                raise ValueError(f"{name} must be >= 1; got {value!r}")
        self.head_dim = head_dim
        self.num_features = num_features
        self.num_heads = num_heads
        self.register_buffer(
            "projection", torch.empty(num_heads, num_features, head_dim), persistent=False
        )
        self.redraw(torch.Generator().manual_seed(DEFAULT_FEATURE_SEED))

    def redraw(self, generator: torch.Generator) -> None:
        """Draw a new projection from ``generator`` (a CPU generator, so draws match anywhere).

        Parameters
        ----------
        generator
            CPU ``torch.Generator``; the draw is made on CPU in float64 and then cast to the
            buffer's device and dtype.

        """
        if generator.device.type != "cpu":
            raise ValueError(
                f"redraw needs a CPU generator so every device draws the same features; "
                f"got a {generator.device.type!r} generator"
            )
        omega = _orthogonal_gaussian_rows(
            self.num_heads, self.num_features, self.head_dim, generator
        )
        with torch.no_grad():
            self.projection.copy_(omega)

    def forward(self, x: Tensor, *, is_query: bool, mask: Tensor | None = None) -> Tensor:
        """Features of queries or keys.

        Parameters
        ----------
        x
            ``(B, H, L, d_h)``.
        is_query
            Stabilize per token (queries) or per (batch, head) over real tokens (keys).
        mask
            Optional bool ``(B, L)``, True where a token is real; padded tokens get 0.

        Returns
        -------
        Tensor
            Positive features ``(B, H, L, m)``.

        """
        if x.ndim != 4 or x.shape[-1] != self.head_dim:
            raise ValueError(f"x must be (B, H, L, {self.head_dim}); got {tuple(x.shape)}")
        if self.num_heads != 1 and x.shape[1] != self.num_heads:
            raise ValueError(f"x has {x.shape[1]} heads; the features have {self.num_heads}")
        x = x * self.head_dim**-0.25
        proj = x @ self.projection.mT
        # 1/sqrt(m) goes into the exponent's shift: one pass over the (B, H, L, m) tensor less.
        log_scale = 0.5 * math.log(self.num_features)
        with torch.no_grad():
            token_max = proj.amax(-1, keepdim=True)
        if is_query:
            # max_j (w_j.x - |x|^2/2) - |x|^2/2 cancels: shift by the max projection alone.
            shift = token_max + log_scale
        else:
            half_sq = 0.5 * x.square().sum(-1, keepdim=True)
            with torch.no_grad():
                exponent_max = token_max - half_sq
                if mask is not None:
                    exponent_max = exponent_max.masked_fill(~mask[:, None, :, None], -math.inf)
                stab = exponent_max.amax(dim=-2, keepdim=True)
                stab = torch.where(torch.isfinite(stab), stab, 0.0)  # no real token at all
            shift = half_sq + (stab + log_scale)
        if mask is not None:
            # exp(-inf) = 0 with a zero gradient; masking after exp could give 0 * inf = NaN.
            shift = shift.masked_fill(~mask[:, None, :, None], math.inf)
        return torch.exp(proj - shift)


# --------------------------------------------------------------------------------------------
# Attention
# --------------------------------------------------------------------------------------------


def _real_tokens(key_mask: Tensor) -> Tensor:
    """``(B, L)`` -> ``(B, 1, L, 1)``, broadcastable over heads and feature/width dims."""
    return key_mask[:, None, :, None]


def attention_kernel(
    phi_k: Tensor, v: Tensor, key_mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Linear-attention kernel ``M = phi(K)^T V / L`` and normalizer ``z = phi(K)^T 1 / L``.

    Parameters
    ----------
    phi_k
        Key features ``(B, H, L, m)``.
    v
        Values ``(B, H, L, d_h)``.
    key_mask
        Optional bool ``(B, L)``, True where a token is real. Padded tokens are excluded from
        the sums and from ``L`` (DESIGN 3.2), whatever their feature or value entries.

    Returns
    -------
    tuple of Tensor
        ``kv`` ``(B, H, m, d_h)`` and ``z`` ``(B, H, m)``; means over real tokens, so neither
        grows with ``L``.

    """
    if key_mask is None:
        count = float(phi_k.shape[-2])
    else:
        real = _real_tokens(key_mask)
        phi_k = phi_k.masked_fill(~real, 0.0)
        v = v.masked_fill(~real, 0.0)
        count = key_mask.sum(-1).clamp_min(1).to(phi_k.dtype)[:, None, None, None]
    # One matmul gives both sums: phi(K)^T [V, 1].
    ones = torch.ones(*v.shape[:-1], 1, dtype=v.dtype, device=v.device)
    kvz = phi_k.mT @ torch.cat([v, ones], dim=-1) / count
    return kvz[..., :-1], kvz[..., -1]


def linear_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    *,
    feature_map: FavorFeatures,
    key_mask: Tensor | None = None,
    gate: str = "soft",
    tau: float = 0.05,
    beta: float = 0.01,
    rank: int | None = None,
    eps: float = 1e-6,
) -> Tensor:
    """Spectrally gated linear attention, Eq. (sglt_out_norm): ``phi(Q) M_hat / (phi(Q) z + eps)``.

    Parameters
    ----------
    q, k, v
        ``(B, H, L, d_h)``.
    feature_map
        The FAVOR+ features ``phi``.
    key_mask
        Optional bool ``(B, L)``, True where a token is real.
    gate, tau, beta, rank
        Passed to :func:`spectral_gate`; ``gate="none"`` is LAT.
    eps
        Added to the normalizer.

    Returns
    -------
    Tensor
        ``(B, H, L, d_h)``; rows at padded positions are 0.

    """
    phi_q = feature_map(q, is_query=True, mask=key_mask)
    phi_k = feature_map(k, is_query=False, mask=key_mask)
    kv, z = attention_kernel(phi_k, v, key_mask)
    kv = spectral_gate(kv, mode=gate, tau=tau, beta=beta, rank=rank)
    # Numerator and normalizer in one pass over phi(Q).
    out = phi_q @ torch.cat([kv, z.unsqueeze(-1)], dim=-1)
    return out[..., :-1] / (out[..., -1:] + eps)


def softmax_attention(q: Tensor, k: Tensor, v: Tensor, *, key_mask: Tensor | None = None) -> Tensor:
    """Exact softmax attention ``softmax(Q K^T / sqrt(d_h)) V``, the quadratic reference.

    Parameters
    ----------
    q, k, v
        ``(B, H, L, d_h)``.
    key_mask
        Optional bool ``(B, L)``, True where a token is real; padded keys get weight 0. Every
        sequence needs at least one real key.

    Returns
    -------
    Tensor
        ``(B, H, L, d_h)``.

    """
    attn_mask = None if key_mask is None else key_mask[:, None, None, :]
    return nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)


class MultiHeadAttention(nn.Module):
    """Multi-head attention layer: SGLT, LAT or exact softmax.

    Parameters
    ----------
    d_model
        Model width ``d``; divisible by ``num_heads``.
    num_heads
        Number of heads ``H``; head width ``d_h = d / H``.
    kind
        ``"sglt"`` (linear attention with ``gate``), ``"lat"`` (linear attention, gate
        ``"none"``) or ``"softmax"`` (exact).
    num_features
        FAVOR+ random features ``m`` per head (linear kinds).
    gate, tau, beta, rank
        Spectral gate of ``"sglt"`` (see :func:`spectral_gate`); ignored by the other kinds.
        ``rank`` must lie in ``[1, d_h]`` when given.

    Notes
    -----
    Submodules ``query``, ``key``, ``value`` (bias-free ``d x d``) and ``out`` (with bias).
    ``value.weight`` is the federated kernel block ``theta_M`` (DESIGN 3.1): ``M`` is exactly
    linear in it. ``feature_map`` is the :class:`FavorFeatures` (``None`` for softmax).

    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        *,
        kind: str = "sglt",
        num_features: int = 64,
        gate: str = "soft",
        tau: float = 0.05,
        beta: float = 0.01,
        rank: int | None = None,
    ) -> None:
        super().__init__()
        if num_heads < 1 or d_model < 1 or d_model % num_heads:
            raise ValueError(
                f"d_model={d_model!r} must be a positive multiple of num_heads={num_heads!r}"
            )
        if kind not in ATTENTION_KINDS:
            raise ValueError(f"unknown attention kind {kind!r}; expected one of {ATTENTION_KINDS}")
        if gate not in GATE_MODES:
            raise ValueError(f"unknown gate mode {gate!r}; expected one of {GATE_MODES}")
        if num_features < 1:
            raise ValueError(f"num_features must be >= 1; got {num_features!r}")
        head_dim = d_model // num_heads
        if rank is not None and not 1 <= rank <= head_dim:
            raise ValueError(f"rank must lie in [1, head dim {head_dim}]; got rank={rank!r}")
        if kind == "sglt" and gate == "rank" and rank is None:
            raise ValueError("gate 'rank' needs rank in [1, head dim]; got rank=None")
        if not beta > 0:
            raise ValueError(f"beta must be > 0; got beta={beta!r}")
        if not 0 <= tau < 1:
            raise ValueError(f"tau must lie in [0, 1); got tau={tau!r}")

        self.d_model = d_model
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.kind = kind
        self.num_features = num_features
        self.gate = gate if kind == "sglt" else "none"
        self.tau = tau
        self.beta = beta
        self.rank = rank

        self.query = nn.Linear(d_model, d_model, bias=False)
        self.key = nn.Linear(d_model, d_model, bias=False)
        self.value = nn.Linear(d_model, d_model, bias=False)
        self.out = nn.Linear(d_model, d_model)
        self.feature_map: FavorFeatures | None = (
            None
            if kind == "softmax"
            else FavorFeatures(head_dim, num_features, num_heads=num_heads)
        )

    def _heads(self, projected: Tensor) -> Tensor:
        """``(B, L, d) -> (B, H, L, d_h)``."""
        batch, length, _ = projected.shape
        return projected.view(batch, length, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """Attend over the sequence.

        Parameters
        ----------
        x
            ``(B, L, d_model)``.
        key_mask
            Optional bool ``(B, L)``, True where a token is real; padded tokens do not
            influence the outputs at real positions.

        Returns
        -------
        Tensor
            ``(B, L, d_model)``.

        """
        q = self._heads(self.query(x))
        k = self._heads(self.key(x))
        v = self._heads(self.value(x))
        if self.feature_map is None:
            heads = softmax_attention(q, k, v, key_mask=key_mask)
        else:
            heads = linear_attention(
                q,
                k,
                v,
                feature_map=self.feature_map,
                key_mask=key_mask,
                gate=self.gate,
                tau=self.tau,
                beta=self.beta,
                rank=self.rank,
            )
        return self.out(heads.transpose(1, 2).reshape(x.shape))

    def redraw_features(self, generator: torch.Generator) -> None:
        """Redraw the FAVOR+ projection from ``generator``; no-op for softmax attention."""
        if self.feature_map is not None:
            self.feature_map.redraw(generator)

    def kernel(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """Compute the per-head kernel ``M = phi(K)^T V / L`` before gating.

        Parameters
        ----------
        x
            ``(B, L, d_model)``.
        key_mask
            Optional bool ``(B, L)``, True where a token is real.

        Returns
        -------
        Tensor
            ``(B, H, m, d_h)``.

        """
        if self.feature_map is None:
            raise ValueError("softmax attention has no linear-attention kernel")
        phi_k = self.feature_map(self._heads(self.key(x)), is_query=False, mask=key_mask)
        kv, _ = attention_kernel(phi_k, self._heads(self.value(x)), key_mask)
        return kv
