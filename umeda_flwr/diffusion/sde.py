"""The variance-exploding SDE of Diff-GNO (paper Sec. "Diffusion-based Graph Neural Operator").

Implements, for flat states ``x`` of shape ``(batch, dim)`` and times ``t`` of shape ``(batch,)``:

* Eq. (ve_forward), the forward SDE ``dx = g(t) dW`` (zero drift);
* Eq. (ve_sigma_closed), the schedule ``sigma(t) = sigma_min (sigma_max / sigma_min)^t``;
* Eq. (ve_g_closed), its diffusion coefficient
  ``g(t) = sqrt(d sigma^2 / dt) = sigma(t) sqrt(2 log(sigma_max / sigma_min))``;
* the perturbation kernel ``x(t) = x(0) + sigma(t) eps`` used by Eq. (dsm) and the prior
  ``N(0, sigma_max^2 I)`` that starts Eq. (ve_reverse).

Std convention: :meth:`VESDE.marginal_prob` returns ``std = sigma(t)``, as the paper's Eq. (dsm)
and score_sde's ``VESDE`` do. Integrating Eq. (ve_forward) from ``t = 0`` gives the variance
``sigma(t)^2 - sigma_min^2``; ``sigma(t)`` is exact when ``x(0)`` is the data already smoothed
by ``N(0, sigma_min^2 I)``, which is the state the reverse sampler targets at ``t -> 0``. The
difference, ``sigma_min^2 = 1e-4``, is negligible for the standardized states Diff-GNO fits, and
keeping ``std(0) = sigma_min > 0`` keeps ``1 / std`` bounded near ``t = 0``. The loss
(:func:`~umeda_flwr.diffusion.score.dsm_loss`), the score model's output scaling and the sampler
(:func:`~umeda_flwr.diffusion.diffgno.reverse_sde_sample`) all take ``std`` from here.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["VESDE"]


class VESDE:
    """Variance-exploding SDE ``dx = g(t) dW`` on ``t in [0, 1]`` with a geometric schedule.

    Parameters
    ----------
    sigma_min : float
        Noise level ``sigma(0)``; the paper's ``0.01``.
    sigma_max : float
        Noise level ``sigma(1)`` and the prior's standard deviation; the paper's ``50``.

    Raises
    ------
    ValueError
        Unless ``0 < sigma_min < sigma_max`` (both finite).

    """

    #: End time of the forward process.
    T: float = 1.0

    def __init__(self, sigma_min: float = 0.01, sigma_max: float = 50.0) -> None:
        sigma_min, sigma_max = float(sigma_min), float(sigma_max)
        if not (math.isfinite(sigma_min) and math.isfinite(sigma_max)):
            raise ValueError(
                f"VESDE needs finite noise levels, got sigma_min={sigma_min}, "
                f"sigma_max={sigma_max}."
            )
        if not 0.0 < sigma_min < sigma_max:
            raise ValueError(
                f"VESDE needs 0 < sigma_min < sigma_max, got sigma_min={sigma_min}, "
                f"sigma_max={sigma_max}."
            )
        self.sigma_min = sigma_min
        self.sigma_max = sigma_max
        self._log_ratio = math.log(sigma_max / sigma_min)

    def __repr__(self) -> str:
        return f"VESDE(sigma_min={self.sigma_min}, sigma_max={self.sigma_max})"

    def sigma(self, t: Tensor | float) -> Tensor:
        """Noise level ``sigma(t) = sigma_min (sigma_max / sigma_min)^t``, Eq. (ve_sigma_closed).

        Parameters
        ----------
        t : Tensor or float
            Times in ``[0, 1]``, any shape (usually ``(batch,)``).

        Returns
        -------
        Tensor
            ``sigma(t)``, same shape as ``t``.

        """
        t = _as_float_tensor(t)
        return self.sigma_min * torch.exp(t * self._log_ratio)

    def diffusion(self, t: Tensor | float) -> Tensor:
        """Diffusion coefficient ``g(t) = sigma(t) sqrt(2 log(sigma_max / sigma_min))``.

        This is ``sqrt(d sigma^2(t) / dt)``, Eq. (ve_g_closed).

        Parameters
        ----------
        t : Tensor or float
            Times in ``[0, 1]``, any shape.

        Returns
        -------
        Tensor
            ``g(t)``, same shape as ``t``.

        """
        return self.sigma(t) * math.sqrt(2.0 * self._log_ratio)

    def sde(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Drift and diffusion of the forward SDE, Eq. (ve_forward).

        Parameters
        ----------
        x : Tensor
            States, shape ``(batch, dim)``.
        t : Tensor
            Times, shape ``(batch,)``.

        Returns
        -------
        drift : Tensor
            Zeros shaped like ``x`` (variance exploding: no drift).
        diffusion : Tensor
            ``g(t)``, shape ``(batch,)``.

        """
        return torch.zeros_like(x), self.diffusion(t).to(x)

    def marginal_prob(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation of the perturbation kernel ``p_t(x(t) | x(0))``.

        ``x(t) = x(0) + std eps`` with ``std = sigma(t)``; see the module docstring for why
        ``sigma(t)`` rather than ``sqrt(sigma(t)^2 - sigma_min^2)``.

        Parameters
        ----------
        x : Tensor
            Clean states ``x(0)``, shape ``(batch, dim)``.
        t : Tensor
            Times, shape ``(batch,)``.

        Returns
        -------
        mean : Tensor
            ``x`` itself (no drift).
        std : Tensor
            ``sigma(t)``, shape ``(batch,)``; broadcast it as ``std[:, None]``.

        """
        return x, self.sigma(t).to(x)

    def prior_sampling(
        self,
        shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Draw from the prior ``N(0, sigma_max^2 I)`` that starts the reverse SDE.

        Parameters
        ----------
        shape : tuple of int
            Output shape, e.g. ``(batch, dim)``.
        generator : torch.Generator
            Source of the draw.
        dtype : torch.dtype, optional
            Output dtype (``float32``).
        device : torch.device or str, optional
            Output device (the generator's device by default).

        Returns
        -------
        Tensor
            ``sigma_max * z`` with ``z ~ N(0, I)``.

        """
        device = generator.device if device is None else device
        z = torch.randn(tuple(shape), generator=generator, dtype=dtype, device=device)
        return self.sigma_max * z


def _as_float_tensor(t: Tensor | float) -> Tensor:
    t = torch.as_tensor(t)
    return t if t.is_floating_point() else t.to(torch.get_default_dtype())
