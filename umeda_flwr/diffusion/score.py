"""Score model and denoising score matching for Diff-GNO (paper Eq. (dsm)).

* :class:`ScoreMLP`, the paper's score network ``s_psi(Theta, t)``: a 2-hidden-layer MLP (width
  512) with a sinusoidal embedding of the noise level (Sec. setup, DESIGN 3.9);
* :func:`dsm_loss`, Eq. (dsm) with score_sde's weighting ``lambda(t) = std(t)^2``, i.e.
  ``E || std(t) s_psi(x(0) + std(t) eps, t) + eps ||^2``;
* :func:`fit_score`, Adam steps of that loss on a set of states (a round's client states).

Conditioning (why it is built this way): the network sees ``c_in x`` with
``c_in = 1 / sqrt(sigma_data^2 + std^2)`` so its input stays O(1) from ``std = 0.01`` to ``50``
(EDM's input scaling), and its output ``F`` is turned into a score by the usual ``1 / std``
scaling plus an analytic Gaussian skip,

    ``s(x, t) = (F(c_in x, t) - std x / (sigma_data^2 + std^2)) / std``,

so ``std * s`` (the predicted ``-eps``) is ``F`` plus the exact ``-eps`` predictor of
``N(0, sigma_data^2 I)`` data. The last layer starts at zero, so an untrained model is the exact
score of a standardized Gaussian and fine-tuning only learns the departure from it: with the
few DSM steps a server round can afford (tens) on a few tens of states, this is what keeps the
sampled consensus sensible from round one.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from umeda_flwr.diffusion.sde import VESDE

__all__ = ["ScoreMLP", "adam", "dsm_loss", "fit_score", "sinusoidal_embedding"]

#: A score function ``(x (batch, dim), t (batch,)) -> score (batch, dim)``.
ScoreFn = Callable[[Tensor, Tensor], Tensor]


def sinusoidal_embedding(t: Tensor, dim: int, *, max_period: float = 10_000.0) -> Tensor:
    """Transformer/DDPM sinusoidal embedding of a scalar per row.

    ``[sin(t w_0), ..., sin(t w_{h-1}), cos(t w_0), ..., cos(t w_{h-1})]`` with
    ``w_i = max_period^(-i / h)``, ``h = dim // 2`` (a zero column is appended for odd ``dim``).

    Parameters
    ----------
    t : Tensor
        Values to embed, shape ``(batch,)`` (:class:`ScoreMLP` passes ``log sigma(t)``).
    dim : int
        Embedding width, ``>= 1``.
    max_period : float, optional
        Longest period ``2 pi max_period`` of the embedding.

    Returns
    -------
    Tensor
        Shape ``(batch, dim)``, dtype of ``t`` (float32 for integer ``t``).

    """
    if dim < 1:
        raise ValueError(f"sinusoidal_embedding needs dim >= 1, got dim={dim}.")
    if t.ndim != 1:
        raise ValueError(f"sinusoidal_embedding needs t of shape (batch,), got {tuple(t.shape)}.")
    if not t.is_floating_point():
        t = t.float()
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=t.dtype, device=t.device) / max(half, 1)
    )
    args = t[:, None] * freqs[None, :]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(t)[:, None]], dim=1)
    return emb


class ScoreMLP(nn.Module):
    """Score network ``s_psi(x, t)`` on flat states: 2 hidden layers of ``width``, SiLU.

    Input is ``[c_in x, emb(log sigma(t))]``; the output is scaled by ``1 / std(t)`` with the
    Gaussian skip of the module docstring, so the network predicts ``-eps``
    (``std * s_psi ~ -eps``). The time embedding is of ``log sigma(t)`` (noise-level
    conditioning, as NCSN does); ``log sigma`` is affine in ``t``, so this is an embedding of
    ``t`` with rescaled frequencies.

    Parameters
    ----------
    dim : int
        State dimension.
    width : int, optional
        Width of both hidden layers (paper: 512).
    time_dim : int, optional
        Width of the sinusoidal embedding.
    sde : VESDE, optional
        Supplies ``std(t)``; a default :class:`VESDE` if omitted.
    sigma_data : float, optional
        Scale of the data the skip and ``c_in`` assume; ``1`` for standardized states (what
        :class:`~umeda_flwr.diffusion.diffgno.DiffGNOAggregator` fits). ``0`` disables the skip
        (then ``c_in = 1 / std``).
    generator : torch.Generator, optional
        Source of the initial weights (PyTorch's default ``Linear`` init, drawn from it), so a
        model is a pure function of its seed; the global RNG if omitted.

    """

    def __init__(
        self,
        dim: int,
        *,
        width: int = 512,
        time_dim: int = 64,
        sde: VESDE | None = None,
        sigma_data: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if dim < 1 or width < 1 or time_dim < 1:
            raise ValueError(
                f"ScoreMLP needs dim, width, time_dim >= 1, got dim={dim}, width={width}, "
                f"time_dim={time_dim}."
            )
        if not (math.isfinite(sigma_data) and sigma_data >= 0.0):
            raise ValueError(f"ScoreMLP needs a finite sigma_data >= 0, got {sigma_data}.")
        self.dim = dim
        self.time_dim = time_dim
        self.sde = VESDE() if sde is None else sde
        self.sigma_data = float(sigma_data)
        self.net = nn.Sequential(
            nn.Linear(dim + time_dim, width),
            nn.SiLU(),
            nn.Linear(width, width),
            nn.SiLU(),
            nn.Linear(width, dim),
        )
        self._init_weights(generator)

    @torch.no_grad()
    def _init_weights(self, generator: torch.Generator | None) -> None:
        # U(-1/sqrt(fan_in), 1/sqrt(fan_in)) is what nn.Linear draws by default (its weight's
        # kaiming_uniform(a=sqrt(5)) reduces to it); drawn here from an explicit generator.
        *hidden, last = [m for m in self.net if isinstance(m, nn.Linear)]
        for layer in hidden:
            bound = 1.0 / math.sqrt(layer.in_features)
            layer.weight.uniform_(-bound, bound, generator=generator)
            layer.bias.uniform_(-bound, bound, generator=generator)
        last.weight.zero_()
        last.bias.zero_()

    def forward(self, x: Tensor, t: Tensor) -> Tensor:
        """Score ``s_psi(x, t) ~ grad_x log p_t(x)``.

        Parameters
        ----------
        x : Tensor
            Noisy states, shape ``(batch, dim)``.
        t : Tensor
            Times, shape ``(batch,)``.

        Returns
        -------
        Tensor
            Scores, shape ``(batch, dim)``.

        """
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(
                f"ScoreMLP expects x of shape (batch, {self.dim}), got {tuple(x.shape)}."
            )
        if t.shape != (x.shape[0],):
            raise ValueError(f"ScoreMLP expects t of shape ({x.shape[0]},), got {tuple(t.shape)}.")
        _, std = self.sde.marginal_prob(x, t)
        var = self.sigma_data**2 + std**2
        c_in = torch.rsqrt(var)
        h = torch.cat([x * c_in[:, None], sinusoidal_embedding(torch.log(std), self.time_dim)], 1)
        neg_eps = self.net(h) - x * (std / var)[:, None]
        return neg_eps / std[:, None]


def dsm_loss(
    model: ScoreFn,
    sde: VESDE,
    x0: Tensor,
    *,
    generator: torch.Generator,
    eps: float = 1e-5,
) -> Tensor:
    """Denoising score-matching loss, Eq. (dsm), weighted by ``lambda(t) = std(t)^2``.

    Draws ``t ~ U(eps, 1)`` and ``z ~ N(0, I)`` per row, forms ``x(t) = x0 + std(t) z`` and
    returns the mean over rows and coordinates of ``(std(t) s(x(t), t) + z)^2`` (score_sde's
    continuous VE loss with ``reduce_mean=True``: the per-coordinate mean keeps the loss O(1)
    whatever ``dim``; an untrained :class:`ScoreMLP` on standard-normal data scores ``~1``).

    Parameters
    ----------
    model : callable
        Score function ``(x (batch, dim), t (batch,)) -> (batch, dim)``.
    sde : VESDE
        The forward SDE (its ``marginal_prob`` gives ``std(t)``).
    x0 : Tensor
        Clean states, shape ``(batch, dim)``.
    generator : torch.Generator
        Source of ``t`` and ``z``.
    eps : float, optional
        Smallest time drawn.

    Returns
    -------
    Tensor
        Scalar loss.

    """
    if x0.ndim != 2:
        raise ValueError(f"dsm_loss expects x0 of shape (batch, dim), got {tuple(x0.shape)}.")
    batch = x0.shape[0]
    kw = {"generator": generator, "dtype": x0.dtype, "device": x0.device}
    t = eps + (sde.T - eps) * torch.rand(batch, **kw)
    z = torch.randn(x0.shape, **kw)
    mean, std = sde.marginal_prob(x0, t)
    score = model(mean + std[:, None] * z, t)
    return torch.mean(torch.square(score * std[:, None] + z))


def adam(model: nn.Module, lr: float = 1e-3) -> torch.optim.Optimizer:
    """Adam over ``model``'s parameters, fused where the installed torch supports it.

    The fused CPU kernel (torch >= 2.4) makes a DSM step of the 512-wide score MLP ~35% cheaper
    (measured: 3.0 ms vs 4.8 ms per step, 40 states, one thread); same update rule.

    Parameters
    ----------
    model : nn.Module
        Model whose parameters to optimize.
    lr : float, optional
        Learning rate.

    Returns
    -------
    torch.optim.Optimizer
        The optimizer.

    """
    try:
        return torch.optim.Adam(model.parameters(), lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(model.parameters(), lr=lr)


def fit_score(
    model: nn.Module,
    sde: VESDE,
    states: Tensor,
    *,
    steps: int,
    lr: float = 1e-3,
    batch_size: int | None = None,
    generator: torch.Generator,
    optimizer: torch.optim.Optimizer | None = None,
    eps: float = 1e-5,
) -> list[float]:
    """Fit (or fine-tune) ``model`` to ``states`` with ``steps`` Adam steps of :func:`dsm_loss`.

    The model is updated in place, so calling this again continues from its current weights
    (how Diff-GNO fine-tunes one score model across rounds).

    Parameters
    ----------
    model : nn.Module
        Score model ``(x, t) -> score``, e.g. :class:`ScoreMLP`.
    sde : VESDE
        The forward SDE.
    states : Tensor
        Training states ``x(0)``, shape ``(n, dim)``.
    steps : int
        Number of optimizer steps (``0`` returns ``[]`` and changes nothing).
    lr : float, optional
        Adam learning rate, used only when ``optimizer`` is not given.
    batch_size : int, optional
        ``None``: every state once per step (full batch). Otherwise ``batch_size`` rows drawn
        uniformly with replacement per step (may exceed ``n``: more noise draws per state).
    generator : torch.Generator
        Source of the batches, times and noise.
    optimizer : torch.optim.Optimizer, optional
        Optimizer over ``model``'s parameters to step (its state carries over between calls);
        a fresh :func:`adam` with ``lr`` if omitted.
    eps : float, optional
        Smallest training time.

    Returns
    -------
    list of float
        The loss before each step.

    """
    if steps < 0:
        raise ValueError(f"fit_score needs steps >= 0, got steps={steps}.")
    if states.ndim != 2 or states.shape[0] < 1:
        raise ValueError(
            f"fit_score expects states of shape (n >= 1, dim), got {tuple(states.shape)}."
        )
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"fit_score needs batch_size >= 1 or None, got batch_size={batch_size}.")
    if optimizer is None:
        optimizer = adam(model, lr)
    n = states.shape[0]
    was_training = model.training
    model.train()
    losses: list[float] = []
    for _ in range(steps):
        if batch_size is None:
            batch = states
        else:
            idx = torch.randint(n, (batch_size,), generator=generator, device=states.device)
            batch = states[idx]
        loss = dsm_loss(model, sde, batch, generator=generator, eps=eps)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    model.train(was_training)
    return losses
