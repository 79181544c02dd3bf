"""Diff-GNO: spectral-latent diffusion aggregation of kernel updates (paper Sec. Diff-GNO).

* :func:`singular_bases`, the global bases ``U_{g,1:r}, W_{g,1:r}`` from the SVD of the global
  kernel ``theta_M`` (Alg. UMEDA, "Global Basis");
* :func:`project`, the spectral projection ``Sigma^(k) = U_r^T Delta M_k W_r`` and the diffusion
  state ``Theta_0^(k) = vec(Sigma^(k))`` (row-major ``vec``, DESIGN 3.5);
* :func:`reverse_sde_sample`, Euler-Maruyama on the reverse VE-SDE, Eq. (ve_reverse), with
  ``N_rev = 50`` steps uniform in ``t`` (Sec. setup);
* :func:`reconstruct`, ``Delta M^* = U_r unvec(Theta^*) W_r^T``;
* :class:`DiffGNOAggregator`, one score model kept across rounds and fine-tuned each round by
  DSM, Eq. (dsm), on that round's states, then a consensus sampled from it (DESIGN 3.9).

No Flower here: the strategy flattens each client's per-layer coefficients into one state row
and calls :meth:`DiffGNOAggregator.aggregate`.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from umeda_flwr.config import CONSENSUS, DiffusionConfig
from umeda_flwr.diffusion.score import ScoreFn, ScoreMLP, adam, fit_score
from umeda_flwr.diffusion.sde import VESDE
from umeda_flwr.seeds import derived_generator

__all__ = [
    "CONSENSUS",
    "DiffGNOAggregator",
    "project",
    "reconstruct",
    "reverse_sde_sample",
    "singular_bases",
]

# Relative RMS spread of the states below which they count as identical (n == 1 included): the
# consensus is then their mean, returned without fitting (there is no distribution to learn,
# and 1 / scale would blow up).
_DEGENERATE_RTOL = 1e-6
# Seed-sequence stream ids: model init and per-round draws never share a stream.
_INIT_STREAM, _ROUND_STREAM = 0, 1


# --------------------------------------------------------------------------------------------
# Spectral projection and reconstruction
# --------------------------------------------------------------------------------------------


def singular_bases(theta_M: Tensor, rank: int) -> tuple[Tensor, Tensor]:
    """Top-``rank`` left and right singular bases of the global kernel ``theta_M``.

    Signs are fixed deterministically (the largest-magnitude entry of each ``U_r`` column is made
    positive, ``W_r``'s column flipped with it, so ``U_r S W_r^T`` is unchanged): the diffusion
    coordinates then do not flip at random between rounds or platforms, which matters because
    one score model is reused across rounds.

    Parameters
    ----------
    theta_M : Tensor
        Global kernel block, shape ``(d1, d2)`` (``d x d`` for a value projection).
    rank : int
        ``r``, with ``1 <= r <= min(d1, d2)``.

    Returns
    -------
    U_r : Tensor
        Shape ``(d1, r)``, orthonormal columns.
    W_r : Tensor
        Shape ``(d2, r)``, orthonormal columns.

    Raises
    ------
    ValueError
        If ``theta_M`` is not a finite matrix or ``rank`` is out of range.

    """
    if theta_M.ndim != 2:
        raise ValueError(f"singular_bases expects a matrix, got shape {tuple(theta_M.shape)}.")
    if not 1 <= rank <= min(theta_M.shape):
        raise ValueError(
            f"singular_bases needs 1 <= rank <= {min(theta_M.shape)} for a "
            f"{tuple(theta_M.shape)} kernel, got rank={rank}."
        )
    if not torch.isfinite(theta_M).all():
        raise ValueError("singular_bases got a non-finite kernel theta_M.")
    u, _, vh = torch.linalg.svd(theta_M, full_matrices=False)
    u_r, w_r = u[:, :rank], vh[:rank].mT
    pivot = u_r.abs().argmax(dim=0)
    signs = torch.sign(u_r[pivot, torch.arange(rank)])
    signs = torch.where(signs == 0, torch.ones_like(signs), signs)
    return u_r * signs, w_r * signs


def project(delta_M: Tensor, U_r: Tensor, W_r: Tensor) -> Tensor:
    """Diffusion state ``vec(U_r^T delta_M W_r)`` (row-major), batched over leading dims.

    Parameters
    ----------
    delta_M : Tensor
        Kernel update(s), shape ``(..., d1, d2)``.
    U_r : Tensor
        Left basis, shape ``(d1, r1)``.
    W_r : Tensor
        Right basis, shape ``(d2, r2)``.

    Returns
    -------
    Tensor
        Shape ``(..., r1 * r2)``; ``(n, r*r)`` for ``(n, d, d)`` updates.

    """
    _check_bases(U_r, W_r)
    d1, r1 = U_r.shape
    d2, r2 = W_r.shape
    if delta_M.ndim < 2 or delta_M.shape[-2:] != (d1, d2):
        raise ValueError(
            f"project expects delta_M of shape (..., {d1}, {d2}), got {tuple(delta_M.shape)}."
        )
    sigma = U_r.mT @ delta_M @ W_r
    return sigma.reshape(*delta_M.shape[:-2], r1 * r2)


def reconstruct(theta: Tensor, U_r: Tensor, W_r: Tensor) -> Tensor:
    """Kernel update ``U_r unvec(theta) W_r^T`` from a diffusion state, batched over leading dims.

    ``project(reconstruct(x)) == x`` and ``reconstruct(project(D)) == U_r U_r^T D W_r W_r^T``.

    Parameters
    ----------
    theta : Tensor
        State(s), shape ``(..., r1 * r2)``.
    U_r : Tensor
        Left basis, shape ``(d1, r1)``.
    W_r : Tensor
        Right basis, shape ``(d2, r2)``.

    Returns
    -------
    Tensor
        Shape ``(..., d1, d2)``.

    """
    _check_bases(U_r, W_r)
    r1, r2 = U_r.shape[1], W_r.shape[1]
    if theta.ndim < 1 or theta.shape[-1] != r1 * r2:
        raise ValueError(
            f"reconstruct expects theta of shape (..., {r1 * r2}), got {tuple(theta.shape)}."
        )
    sigma = theta.reshape(*theta.shape[:-1], r1, r2)
    return U_r @ sigma @ W_r.mT


def _check_bases(U_r: Tensor, W_r: Tensor) -> None:
    if U_r.ndim != 2 or W_r.ndim != 2:
        raise ValueError(
            f"bases must be matrices, got U_r {tuple(U_r.shape)} and W_r {tuple(W_r.shape)}."
        )


# --------------------------------------------------------------------------------------------
# Reverse-time sampler, Eq. (ve_reverse)
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def reverse_sde_sample(
    score_fn: ScoreFn,
    sde: VESDE,
    shape: tuple[int, int] | torch.Size,
    *,
    steps: int = 50,
    generator: torch.Generator,
    x_init: Tensor | None = None,
    t_start: float = 1.0,
    t_end: float = 1e-3,
    denoise_last: bool = True,
) -> Tensor:
    """Euler-Maruyama on the reverse VE-SDE ``dx = -g^2 s(x, t) dt + g dW_bar``, Eq. (ve_reverse).

    ``steps`` steps on the uniform grid ``t_start = t_0 > ... > t_steps = t_end``; with
    ``h = t_i - t_{i+1}``, one step is ``x <- x + g(t_i)^2 s(x, t_i) h + g(t_i) sqrt(h) z``.
    All rows are integrated at once (one score call per step). ``t_end > 0`` because the score
    is not trained, and ``1 / std`` grows, towards ``t = 0``; the final Tweedie step takes the
    sample the remaining way.

    Parameters
    ----------
    score_fn : callable
        ``(x (batch, dim), t (batch,)) -> score (batch, dim)``.
    sde : VESDE
        The forward SDE.
    shape : tuple of int
        ``(batch, dim)`` of the samples.
    steps : int, optional
        Number of Euler-Maruyama steps (paper: 50).
    generator : torch.Generator
        Source of the prior draw and the step noise.
    x_init : Tensor, optional
        Start state, taken to be a draw at noise level ``t_start`` (SDEdit-style); a prior draw
        ``N(0, sigma_max^2 I)`` if omitted (then ``t_start`` should be ``1``).
    t_start : float, optional
        Start time, ``t_end < t_start <= 1``.
    t_end : float, optional
        End time, ``> 0`` (the score is not trained below ``~1e-5``).
    denoise_last : bool, optional
        Finish with one noise-free Tweedie step ``x <- x + std(t_end)^2 s(x, t_end)``, the
        posterior mean ``E[x(0) | x(t_end)]`` (one extra score call), instead of returning a
        draw that still carries ``std(t_end)`` of noise.

    Returns
    -------
    Tensor
        Samples, shape ``shape``: denoised to ``t = 0`` if ``denoise_last``, else at ``t_end``.

    """
    if steps < 1:
        raise ValueError(f"reverse_sde_sample needs steps >= 1, got steps={steps}.")
    if not 0.0 < t_end < t_start <= sde.T:
        raise ValueError(
            f"reverse_sde_sample needs 0 < t_end < t_start <= {sde.T}, got t_start={t_start}, "
            f"t_end={t_end}."
        )
    shape = tuple(shape)
    if len(shape) != 2:
        raise ValueError(f"reverse_sde_sample samples flat states (batch, dim), got {shape}.")
    if x_init is None:
        x = sde.prior_sampling(shape, generator)
    else:
        if tuple(x_init.shape) != shape:
            raise ValueError(
                f"reverse_sde_sample got x_init of shape {tuple(x_init.shape)}, expected {shape}."
            )
        x = x_init.clone()
    kw = {"dtype": x.dtype, "device": x.device}
    times = torch.linspace(t_start, t_end, steps + 1, **kw)
    batch = shape[0]
    for i in range(steps):
        t = times[i].expand(batch)
        h = times[i] - times[i + 1]
        _, g = sde.sde(x, t)
        z = torch.randn(shape, generator=generator, **kw)
        x = x + (g**2 * h)[:, None] * score_fn(x, t) + (g * h.sqrt())[:, None] * z
    if denoise_last:
        t = times[-1].expand(batch)
        _, std = sde.marginal_prob(x, t)
        x = x + (std**2)[:, None] * score_fn(x, t)
    return x


# --------------------------------------------------------------------------------------------
# The aggregator
# --------------------------------------------------------------------------------------------


class DiffGNOAggregator:
    """Diff-GNO consensus of client diffusion states, with one score model kept across rounds.

    Each :meth:`aggregate` call is one server round:

    1. **Standardize.** ``z_k = (x_k - m) / s`` with ``m`` the per-dimension mean and ``s`` one
       robust scalar, the RMS of the centred states over all entries. With fewer clients than
       dimensions (40 vs 512) a per-dimension std is mostly noise, and one scalar keeps the
       geometry of the states; the standardized states have mean 0 and mean-square 1, which is
       the ``sigma_data = 1`` the score model's skip assumes.
    2. **Fine-tune** the one :class:`~umeda_flwr.diffusion.score.ScoreMLP` by ``finetune_steps``
       full-batch Adam steps of DSM on ``z``, continuing from the previous round's weights *and*
       Adam moments (one optimization over the run; after standardization consecutive rounds
       look alike, so the moment estimates stay meaningful).
    3. **Consensus** in standardized space: ``"sample"``, one reverse-SDE sample;
       ``"mean-of-samples"``, the mean of ``num_samples`` samples (drawn as one batch);
       ``"denoise-mean"``, the states' mean (``0`` here) noised to ``std(denoise_t)`` and run
       through the reverse SDE from ``denoise_t``, with ``ceil(steps * denoise_t)`` steps so the
       step size matches the full run's.
    4. **Restrict to the states' affine hull** (``restrict_to_span``): the consensus is
       projected onto ``span{z_k}`` (``z`` is centred, so this is the hull ``m + span`` after
       mapping back). The data say nothing about directions outside it (at most ``n - 1`` of
       ``dim``), so whatever the sampler puts there is model error, not client signal; and
       coordinates on which all clients agree (a layer nobody moved) keep that common value
       exactly instead of picking up sampler noise.
    5. **Map back**: ``m + s * consensus``.

    Degenerate rounds (one client, or states whose RMS spread is below ``1e-6`` of their RMS
    magnitude) return the mean exactly, i.e. the lone client's state, without touching the model;
    the round counter still advances. Every draw of round ``k`` comes from a generator seeded by
    ``(seed, k)``, so a run, and a run resumed from :meth:`state_dict`, is reproducible.

    Parameters
    ----------
    dim : int
        State dimension (layers * r^2).
    width : int, optional
        Hidden width of the score MLP (paper: 512).
    finetune_steps : int, optional
        DSM steps per round.
    lr : float, optional
        Adam learning rate.
    consensus : str, optional
        One of :data:`CONSENSUS`.
    num_samples : int, optional
        Samples averaged by ``"mean-of-samples"``.
    denoise_t : float, optional
        Start time of ``"denoise-mean"``, in ``(0, 1]``.
    steps : int, optional
        Euler-Maruyama steps of a full reverse run (paper: 50).
    sde : VESDE, optional
        The SDE (``VESDE(0.01, 50)`` if omitted).
    seed : int, optional
        Seed of the model init and of every round's draws.

    restrict_to_span : bool, optional
        Project the consensus onto the span of the centred states (step 4); ``False`` returns
        the sampler's output as is.

    Notes
    -----
    Cost (measured, one thread, 2-core CPU, defaults): median ~0.10 s per round at n=40,
    dim=512 and ~0.15-0.19 s at n=100; a DSM step is ~3 ms at n=40 and the 16 x 50-step
    reverse run ~35 ms.

    Utility: samples of a well-fitted model are draws like the clients' states, so on a
    unimodal cloud ``"mean-of-samples"`` is the FedAvg mean plus a Monte Carlo error and
    ``"sample"`` lies up to a client's spread from it. Measured (n=40, dim=512, isotropic cloud
    c + 0.1 N(0, I); distance to c over the mean client distance to c; FedAvg 0.15):
    mean-of-samples 0.18, denoise-mean 0.17, sample 0.32 with ``restrict_to_span``; 0.30, 0.25,
    1.0 without. Diffusion can only pay off where the states are not one Gaussian blob
    (clusters, outliers).

    """

    def __init__(
        self,
        dim: int,
        *,
        width: int = 512,
        finetune_steps: int = 20,
        lr: float = 1e-3,
        consensus: str = "mean-of-samples",
        num_samples: int = 16,
        denoise_t: float = 0.3,
        steps: int = 50,
        sde: VESDE | None = None,
        seed: int = 0,
        restrict_to_span: bool = True,
    ) -> None:
        if dim < 1:
            raise ValueError(f"DiffGNOAggregator needs dim >= 1, got dim={dim}.")
        if consensus not in CONSENSUS:
            raise ValueError(
                f"DiffGNOAggregator got consensus={consensus!r}; expected one of {CONSENSUS}."
            )
        if finetune_steps < 0:
            raise ValueError(f"DiffGNOAggregator needs finetune_steps >= 0, got {finetune_steps}.")
        if num_samples < 1:
            raise ValueError(f"DiffGNOAggregator needs num_samples >= 1, got {num_samples}.")
        if steps < 1:
            raise ValueError(f"DiffGNOAggregator needs steps >= 1, got {steps}.")
        if not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"DiffGNOAggregator needs lr > 0, got lr={lr}.")
        if not 0.0 < denoise_t <= 1.0:
            raise ValueError(f"DiffGNOAggregator needs 0 < denoise_t <= 1, got {denoise_t}.")
        if seed < 0:
            raise ValueError(f"DiffGNOAggregator needs seed >= 0, got seed={seed}.")
        self.dim = dim
        self.width = width
        self.finetune_steps = finetune_steps
        self.lr = lr
        self.consensus = consensus
        self.num_samples = num_samples
        self.denoise_t = denoise_t
        self.steps = steps
        self.sde = VESDE() if sde is None else sde
        self.seed = seed
        self.restrict_to_span = bool(restrict_to_span)
        self.t_end = 1e-3
        #: Number of :meth:`aggregate` calls so far (the round index of the next one).
        self.rounds = 0
        self.model = ScoreMLP(
            dim, width=width, sde=self.sde, generator=self._generator(_INIT_STREAM, 0)
        )
        self.optimizer = adam(self.model, lr)

    @classmethod
    def from_config(cls, cfg: DiffusionConfig, dim: int, *, seed: int) -> DiffGNOAggregator:
        """A fresh aggregator of ``dim``-dimensional states with the run's ``diffusion.*``."""
        return cls(
            dim,
            width=cfg.width,
            finetune_steps=cfg.finetune_steps,
            lr=cfg.lr,
            consensus=cfg.consensus,
            num_samples=cfg.num_samples,
            denoise_t=cfg.denoise_t,
            steps=cfg.steps,
            sde=VESDE(cfg.sigma_min, cfg.sigma_max),
            seed=seed,
        )

    def __repr__(self) -> str:
        return (
            f"DiffGNOAggregator(dim={self.dim}, width={self.width}, consensus={self.consensus!r}, "
            f"finetune_steps={self.finetune_steps}, num_samples={self.num_samples}, "
            f"steps={self.steps}, rounds={self.rounds})"
        )

    def _generator(self, stream: int, index: int) -> torch.Generator:
        return derived_generator(self.seed, stream, index, bits=63)

    def aggregate(self, states: Tensor) -> Tensor:
        """One round: standardize, fine-tune the score model, sample the consensus, map back.

        Parameters
        ----------
        states : Tensor
            Client diffusion states, shape ``(n, dim)``, ``n >= 1``, finite.

        Returns
        -------
        Tensor
            Consensus state, shape ``(dim,)``, dtype of ``states``.

        Raises
        ------
        ValueError
            If ``states`` is not ``(n >= 1, dim)``, not floating point, or not finite.

        """
        if states.ndim != 2 or states.shape[0] < 1 or states.shape[1] != self.dim:
            raise ValueError(
                f"DiffGNOAggregator.aggregate expects states of shape (n >= 1, {self.dim}), "
                f"got {tuple(states.shape)}."
            )
        if not states.is_floating_point():
            raise ValueError(f"DiffGNOAggregator.aggregate needs float states, got {states.dtype}.")
        bad = ~torch.isfinite(states).all(dim=1)
        if bad.any():
            rows = bad.nonzero().flatten().tolist()
            raise ValueError(f"DiffGNOAggregator.aggregate got non-finite states in rows {rows}.")
        generator = self._generator(_ROUND_STREAM, self.rounds)
        self.rounds += 1
        return self._aggregate(states, generator)

    def _aggregate(self, states: Tensor, generator: torch.Generator) -> Tensor:
        x = states.detach().to("cpu", torch.float64)
        mean = x.mean(dim=0)
        centred = x - mean
        scale = float(centred.square().mean().sqrt())
        magnitude = float(x.square().mean().sqrt())
        if scale <= _DEGENERATE_RTOL * magnitude:
            return mean.to(states)

        z = (centred / scale).to(torch.float32)
        fit_score(
            self.model,
            self.sde,
            z,
            steps=self.finetune_steps,
            generator=generator,
            optimizer=self.optimizer,
        )
        consensus = self._consensus(generator).to(torch.float64)
        if self.restrict_to_span:
            consensus = _project_to_row_space(consensus, centred)
        return (mean + scale * consensus).to(states)

    def _consensus(self, generator: torch.Generator) -> Tensor:
        self.model.eval()
        kw: dict[str, Any] = {"generator": generator, "t_end": self.t_end}
        if self.consensus == "denoise-mean":
            # The states' mean is 0 after standardization.
            t0 = self.denoise_t
            noise = torch.randn((1, self.dim), generator=generator)
            x_init = float(self.sde.sigma(t0)) * noise
            steps = max(1, math.ceil(self.steps * t0))
            out = reverse_sde_sample(
                self.model, self.sde, (1, self.dim), steps=steps, x_init=x_init, t_start=t0, **kw
            )
        else:
            n = self.num_samples if self.consensus == "mean-of-samples" else 1
            out = reverse_sde_sample(self.model, self.sde, (n, self.dim), steps=self.steps, **kw)
        self.model.train()
        return out.mean(dim=0)

    def state_dict(self) -> dict[str, Any]:
        """Checkpoint: score model, Adam state, seed and round counter.

        The per-round generators are functions of ``(seed, round)``, so these reproduce the next
        :meth:`aggregate` exactly.

        Returns
        -------
        dict
            ``{"model", "optimizer", "seed", "rounds", "dim", "width"}``.

        """
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "seed": self.seed,
            "rounds": self.rounds,
            "dim": self.dim,
            "width": self.width,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` checkpoint.

        Parameters
        ----------
        state : dict
            As returned by :meth:`state_dict` of an aggregator with the same ``dim`` and
            ``width``.

        Raises
        ------
        ValueError
            If the checkpoint's ``dim`` or ``width`` differ from this aggregator's.

        """
        if state["dim"] != self.dim or state["width"] != self.width:
            raise ValueError(
                f"DiffGNOAggregator checkpoint has dim={state['dim']}, width={state['width']}; "
                f"this aggregator has dim={self.dim}, width={self.width}."
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.seed = int(state["seed"])
        self.rounds = int(state["rounds"])


def _project_to_row_space(v: Tensor, rows: Tensor) -> Tensor:
    """Orthogonal projection of ``v`` onto the span of ``rows`` (numerical rank, SVD)."""
    _, s, vh = torch.linalg.svd(rows, full_matrices=False)
    tol = s[0] * max(rows.shape) * torch.finfo(rows.dtype).eps
    basis = vh[s > tol]
    return basis.mT @ (basis @ v)
