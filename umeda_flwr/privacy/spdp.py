"""Subspace-projected differential privacy (SP-DP): paper Sec. SP-DP, Eqs. clip_vec and spdp_vec.

A client clips its update to L2 norm ``C`` (Eq. clip_vec) and adds Gaussian noise whose std
is ``sigma_sig`` inside a public signal subspace and ``kappa * sigma_sig`` outside it
(Eq. spdp_vec, ``sigma_null = kappa * sigma_sig``). With row-major ``vec``,
``(P kron I) vec(Z) = vec(P Z)``, so on a ``d x n`` kernel block the noise is
``P Z_sig + (I - P) Z_null`` with ``P = U U^T`` (``U``: top-r left singular vectors of the
public global kernel). It is computed as ``Z_null + U (U^T (Z_sig - Z_null))``: O(d n r) work,
neither ``P`` (d x d) nor ``P kron I`` (d^2 x d^2) is ever formed (DESIGN.md 3.5).

Privacy
-------
- Sensitivity. Everything under the guarantee is clipped *jointly* to L2 norm ``C``, so the
  upload is in the ball of radius ``C``: against the zero update (the client's data present
  vs. absent, the add-or-remove relation used by :mod:`umeda_flwr.privacy.accounting`) the
  L2 sensitivity is ``C`` in every direction. Between two arbitrary datasets of the same
  client (replace-one) two clipped vectors can be ``2 C`` apart: that view has half the
  noise multiplier.
- Noise. The covariance ``sigma_sig^2 P + (kappa sigma_sig)^2 (I - P)`` dominates
  ``sigma_sig^2 I`` when ``kappa >= 1``: SP-DP noise is isotropic ``N(0, sigma_sig^2 I)``
  plus independent, data-independent noise in the null space, i.e. post-processing of the
  isotropic Gaussian mechanism. SP-DP is therefore at least as private as the isotropic
  Gaussian mechanism with ``sigma_sig`` (noise multiplier ``sigma_sig / C``), and no more:
  in the signal subspace the std is exactly ``sigma_sig`` and a worst-case update points
  there. ``kappa`` costs utility in the null space and earns no accounting credit.
- Public inputs only. The basis must be a function of the public global model (never of the
  client's data), and the set of uploaded keys must not depend on private data (it follows
  the client's sensors). ``PrivatizedUpdate.norm`` and ``clipped`` are private: log them on
  the client, never send them to the server.
- Scope. ``scope="all"`` (default, DESIGN.md 3.6) covers the whole upload: SP-DP noise on
  kernel blocks, isotropic ``sigma_sig`` on every other key, one joint clip. ``scope="kernel"``
  reproduces the paper, which clips and noises only the kernel blocks and uploads the rest in
  the clear; the upload as a whole is then not differentially private (:func:`scope_warning`).
- Randomness. Every draw comes from an explicit ``torch.Generator``; :func:`dp_generator`
  seeds it from the OS CSPRNG. The generator itself (Mersenne Twister) is not a CSPRNG and
  floating-point Gaussian sampling has known side channels (Mironov 2012), as for Opacus
  without ``secure_mode``.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from umeda_flwr.config import LOCAL_MECHANISMS, MECHANISMS, SCOPES

_ORTHONORMAL_TOL = 1e-4
#: Relative slack on a clipped update's norm as the server recomputes it: the reply carries
#: global + update in float32, so ``reply - global`` differs from the clipped update by
#: rounding.
CLIP_ROUNDING = 1e-3


def dp_generator(test_seed: int | None) -> torch.Generator:
    """Return the CPU generator that draws a client's DP noise.

    Parameters
    ----------
    test_seed : int or None
        ``None`` (production): torch's generator seeded with 63 bits from the OS CSPRNG
        (:func:`secrets.randbits`), so no two clients or runs share a noise stream and the
        run seed reveals nothing about the noise. An int makes the noise reproducible and is
        meant for tests only: whoever knows it can subtract the noise.

    Returns
    -------
    torch.Generator
        A fresh CPU generator.

    """
    if test_seed is not None and (isinstance(test_seed, bool) or not isinstance(test_seed, int)):
        raise TypeError(f"test_seed must be an int or None, got {test_seed!r}")
    generator = torch.Generator(device="cpu")
    generator.manual_seed(secrets.randbits(63) if test_seed is None else test_seed)
    return generator


def signal_basis(theta: Tensor, rank: int) -> Tensor:
    """Top-``rank`` left singular vectors of the public global kernel ``theta``.

    ``P = U U^T`` does not depend on the signs (nor, within a repeated singular value, the
    rotation) that the SVD picks for the columns of ``U``, so client and server, each
    computing it from the same broadcast ``theta``, agree on ``P`` without shipping ``U``.
    The span is only well defined when ``s_rank > s_{rank+1}``: on a near-tie a tiny
    perturbation (another BLAS, another device) rotates the subspace by up to
    ``perturbation / gap``. Privacy does not suffer (any data-independent orthonormal basis
    gives the same guarantee), but utility and server-side projections should then use the
    basis each side computed itself.

    Parameters
    ----------
    theta : Tensor
        The global kernel block, ``d x n`` (``d x d`` for a value projection).
    rank : int
        ``r``, with ``1 <= r <= min(d, n)``.

    Returns
    -------
    Tensor
        ``U``, ``d x r`` with orthonormal columns, in theta's floating dtype (float32 for
        half precision), computed in float64.

    """
    if theta.ndim != 2:
        raise ValueError(f"theta must be a 2-D kernel block, got shape {tuple(theta.shape)}")
    if isinstance(rank, bool) or not isinstance(rank, int):
        raise TypeError(f"rank must be an int, got {rank!r}")
    if not 1 <= rank <= min(theta.shape):
        raise ValueError(
            f"rank must be in [1, {min(theta.shape)}] for a kernel of shape "
            f"{tuple(theta.shape)}, got {rank}"
        )
    if not bool(torch.isfinite(theta).all()):
        raise ValueError("theta has non-finite entries; its singular vectors are undefined")
    u, _, _ = torch.linalg.svd(theta.detach().to(torch.float64), full_matrices=False)
    return u[:, :rank].to(_work_dtype(theta.dtype)).contiguous()


def subspace_noise(
    shape: Sequence[int],
    basis: Tensor,
    *,
    sigma_sig: float,
    kappa: float,
    generator: torch.Generator,
) -> Tensor:
    """SP-DP noise ``P Z_sig + (I - P) Z_null`` on a ``d x n`` block (Eq. spdp_vec).

    ``Z_sig ~ N(0, sigma_sig^2)`` and ``Z_null ~ N(0, (kappa sigma_sig)^2)`` entrywise; the
    result is ``Z_null + U (U^T (Z_sig - Z_null))`` with ``P = U U^T``: O(d n r) work and
    memory of a few ``d x n`` blocks.

    Parameters
    ----------
    shape : sequence of int
        ``(d, n)``; ``d`` must equal ``basis.shape[0]``.
    basis : Tensor
        ``U``, ``d x r`` with orthonormal columns (see :func:`signal_basis`).
    sigma_sig : float
        Noise std in the signal subspace, ``>= 0``.
    kappa : float
        ``sigma_null / sigma_sig``, ``>= 1`` (below 1 the guarantee calibrated for
        ``sigma_sig`` would not hold).
    generator : torch.Generator
        Source of every draw (see :func:`dp_generator`).

    Returns
    -------
    Tensor
        Noise of ``shape``, in basis' dtype and on its device.

    """
    rows, cols = _matrix_shape(shape)
    _check_basis(basis, rows)
    _check_noise(sigma_sig, kappa)
    z_sig = _gaussian((rows, cols), sigma_sig, generator, basis.dtype, basis.device)
    z_null = _gaussian((rows, cols), kappa * sigma_sig, generator, basis.dtype, basis.device)
    return z_null + basis @ (basis.mT @ (z_sig - z_null))


def clip_jointly(tensors: Mapping[str, Tensor], clip: float) -> tuple[dict[str, Tensor], float]:
    """Clip the concatenation of ``tensors`` to L2 norm ``clip`` (Eq. clip_vec).

    Parameters
    ----------
    tensors : mapping of str to Tensor
        Floating-point tensors, treated as one vector.
    clip : float
        ``C > 0``.

    Returns
    -------
    clipped : dict of str to Tensor
        New tensors, all scaled by ``min(1, C / norm)``; the inputs are not modified.
    norm : float
        The joint L2 norm before clipping (private: do not upload it).

    """
    _check_clip(clip)
    norm = _joint_norm(tensors.values())
    scale = clip / norm if norm > clip else 1.0
    return {key: t.detach() * scale for key, t in tensors.items()}, norm


@dataclass
class PrivatizedUpdate:
    """What :func:`privatize_update` returns.

    Attributes
    ----------
    delta : dict of str to Tensor
        The update to upload, same keys as the input delta.
    norm : float
        Pre-clip joint L2 norm of the covered keys (of all keys for mechanism ``"none"``).
        Private: log it on the client, never send it.
    clipped : bool
        Whether clipping scaled the update down. Private, like ``norm``.
    covered_keys : tuple of str
        The keys under the DP guarantee (empty for mechanism ``"none"``).

    """

    delta: dict[str, Tensor]
    norm: float
    clipped: bool
    covered_keys: tuple[str, ...]


def privatize_update(
    delta: Mapping[str, Tensor],
    *,
    kernel_bases: Mapping[str, Tensor],
    mechanism: str,
    scope: str,
    clip: float,
    sigma_sig: float,
    kappa: float,
    generator: torch.Generator,
) -> PrivatizedUpdate:
    """Privatize one client's update (DESIGN.md 3.5-3.6).

    Parameters
    ----------
    delta : mapping of str to Tensor
        ``local - global`` for the keys the client trained, and only those; the caller adds
        the result to the global model for these keys and leaves every other key global.
    kernel_bases : mapping of str to Tensor
        Kernel keys (``d x n`` blocks) to their public basis ``U`` (``d x r``). Keys absent
        from ``delta`` are ignored.
    mechanism : str
        ``"spdp"``: SP-DP noise on kernel keys, isotropic ``sigma_sig`` elsewhere;
        ``"isotropic"``: isotropic ``sigma_sig`` everywhere (the DP-FedAvg baseline, same
        clipping); ``"none"``: the update unchanged, nothing covered.
    scope : str
        ``"all"``: clip every key of ``delta`` jointly to ``clip`` and noise every key;
        ``"kernel"``: clip (jointly) and noise only the kernel keys and return the other
        keys unchanged and uncovered (see :func:`scope_warning`).
    clip : float
        ``C > 0``.
    sigma_sig : float
        Noise std in the signal subspace and on non-kernel keys, ``>= 0``.
    kappa : float
        ``sigma_null / sigma_sig >= 1`` on kernel keys (mechanism ``"spdp"``).
    generator : torch.Generator
        Source of every draw; keys are noised in sorted order, so the draws do not depend on
        the mapping's order.

    Returns
    -------
    PrivatizedUpdate
        The upload, the pre-clip norm, whether it was clipped, the covered keys.

    """
    _check_choice("mechanism", mechanism, (*LOCAL_MECHANISMS, "none"))
    _check_choice("scope", scope, SCOPES)
    for key, tensor in delta.items():
        if not tensor.is_floating_point():
            raise TypeError(f"delta[{key!r}] has dtype {tensor.dtype}; only floats can be noised")
    if mechanism == "none":
        unchanged = {key: t.detach().clone() for key, t in delta.items()}
        return PrivatizedUpdate(unchanged, _joint_norm(delta.values(), strict=False), False, ())

    _check_noise(sigma_sig, kappa)
    kernel_keys = tuple(key for key in delta if key in kernel_bases)
    covered = tuple(delta) if scope == "all" else kernel_keys
    clipped, norm = clip_jointly({key: delta[key] for key in covered}, clip)
    noised: dict[str, Tensor] = {}
    for key in sorted(covered):
        update = clipped[key]
        dtype, device = _work_dtype(update.dtype), update.device
        if mechanism == "spdp" and key in kernel_bases:
            basis = kernel_bases[key].to(device=device, dtype=dtype)
            if update.ndim != 2 or basis.ndim != 2 or basis.shape[0] != update.shape[0]:
                raise ValueError(
                    f"kernel key {key!r}: update {tuple(update.shape)} and basis "
                    f"{tuple(basis.shape)} must be (d, n) and (d, r)"
                )
            noise = subspace_noise(
                update.shape, basis, sigma_sig=sigma_sig, kappa=kappa, generator=generator
            )
        else:
            noise = _gaussian(tuple(update.shape), sigma_sig, generator, dtype, device)
        noised[key] = (update + noise).to(update.dtype)
    out = {key: noised[key] if key in noised else t.detach().clone() for key, t in delta.items()}
    return PrivatizedUpdate(out, norm, norm > clip, covered)


def client_noise(mechanism: str, *, sigma_sig: float, clients: int) -> tuple[str, float]:
    """What one client does to its clipped upload: (the local mechanism, its noise std).

    ``spdp`` and ``isotropic`` add the whole ``sigma_sig`` on the client (local noise);
    ``central`` only clips (the trusted server adds ``N(0, sigma_sig^2)`` once to the clipped
    sum); ``distributed`` adds ``sigma_sig / sqrt(K)``, so that the sum of ``K = clients``
    uploads carries ``sigma_sig``. ``none``: nothing.

    Returns
    -------
    tuple of (str, float)
        The ``mechanism`` and ``sigma_sig`` to pass to :func:`privatize_update`.

    """
    _check_choice("mechanism", mechanism, MECHANISMS)
    if isinstance(clients, bool) or not isinstance(clients, int) or clients < 1:
        raise ValueError(f"clients must be an integer >= 1, got {clients!r}")
    if mechanism == "central":
        return "isotropic", 0.0
    if mechanism == "distributed":
        return "isotropic", sigma_sig / math.sqrt(clients)
    return mechanism, sigma_sig


def mean_noise_ratio(
    *, noise_multiplier: float, dims: int, clients: int, on_sum: bool = False
) -> float:
    """Norm of the noise on the mean of ``clients`` uploads, in units of the clip ``C``.

    Local noise (``on_sum=False``): each of ``K`` clients adds ``N(0, (z C)^2)`` to each of
    ``D`` coordinates and the server averages, so the noise on the mean has norm about
    ``z C sqrt(D / K)``. Noise on the sum (``on_sum=True``: mechanisms ``central`` and
    ``distributed``): one ``N(0, (z C)^2)`` per coordinate on the sum, so ``z C sqrt(D) / K``
    on the mean. The mean of the clipped updates has norm at most ``C``, so a ratio above 1
    means the noise swamps any signal each round. With SP-DP this is a lower bound: the
    ``kappa`` noise outside the signal subspace comes on top (and is dropped by Diff-GNO's
    ``residual='drop'``).

    Parameters
    ----------
    noise_multiplier : float
        ``z = sigma_sig / C``, ``>= 0``.
    dims : int
        ``D``, the number of coordinates each client noises, ``>= 1``.
    clients : int
        ``K``, uploads averaged per round, ``>= 1``.

    on_sum : bool
        Whether the noise is one draw on the sum rather than one per upload.

    Returns
    -------
    float
        ``z sqrt(D / K)``, or ``z sqrt(D) / K`` on the sum.

    """
    if not (math.isfinite(noise_multiplier) and noise_multiplier >= 0):
        raise ValueError(f"noise_multiplier must be a finite number >= 0, got {noise_multiplier!r}")
    for name, value in (("dims", dims), ("clients", clients)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if on_sum:
        return noise_multiplier * math.sqrt(dims) / clients
    return noise_multiplier * math.sqrt(dims / clients)


def scope_warning(scope: str) -> str | None:
    """The warning to log loudly for a privacy scope, or ``None`` when there is none.

    Parameters
    ----------
    scope : str
        One of :data:`SCOPES`.

    Returns
    -------
    str or None
        A warning for ``"kernel"``; ``None`` for ``"all"``.

    """
    _check_choice("scope", scope, SCOPES)
    if scope == "all":
        return None
    return (
        "privacy scope 'kernel' (the paper's setting): only the kernel blocks are clipped and "
        "noised; every other trained parameter is uploaded in the clear, so the upload as a "
        "whole is NOT differentially private and any epsilon reported covers the kernel blocks "
        "only. Use scope 'all' for a guarantee on the whole update."
    )


def _gaussian(
    shape: tuple[int, ...],
    std: float,
    generator: torch.Generator,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """``N(0, std^2)`` of ``shape``, drawn on the generator's device, returned on ``device``."""
    z = torch.randn(shape, generator=generator, dtype=dtype, device=generator.device)
    return z.to(device) * std


def _joint_norm(tensors: Iterable[Tensor], *, strict: bool = True) -> float:
    """L2 norm of the concatenation of ``tensors`` in float64; ``strict``: must be finite."""
    squares = sum(
        float(torch.linalg.vector_norm(t.detach(), dtype=torch.float64)) ** 2 for t in tensors
    )
    norm = math.sqrt(squares)
    if strict and not math.isfinite(norm):
        raise ValueError("the update has non-finite entries; refusing to clip or upload it")
    return norm


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype noise is drawn in: the tensor's own, float32 for half precision or ints."""
    if dtype in (torch.float32, torch.float64):
        return dtype
    return torch.float32


def _matrix_shape(shape: Sequence[int]) -> tuple[int, int]:
    if len(shape) != 2:
        raise ValueError(f"SP-DP noise needs a 2-D (d, n) shape, got {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def _check_basis(basis: Tensor, rows: int) -> None:
    if basis.ndim != 2 or basis.shape[0] != rows or not 1 <= basis.shape[1] <= rows:
        raise ValueError(
            f"basis must be ({rows}, r) with 1 <= r <= {rows}, got {tuple(basis.shape)}"
        )
    # A non-orthonormal U would shrink the noise in some direction below sigma_sig.
    gram = basis.mT @ basis
    eye = torch.eye(basis.shape[1], dtype=basis.dtype, device=basis.device)
    error = float((gram - eye).abs().max())
    if not error <= _ORTHONORMAL_TOL:
        raise ValueError(f"basis columns are not orthonormal (max |U^T U - I| = {error:.2e})")


def _check_clip(clip: float) -> None:
    if not (math.isfinite(clip) and clip > 0):
        raise ValueError(f"clip must be a finite number > 0, got {clip!r}")


def _check_noise(sigma_sig: float, kappa: float) -> None:
    if not (math.isfinite(sigma_sig) and sigma_sig >= 0):
        raise ValueError(f"sigma_sig must be a finite number >= 0, got {sigma_sig!r}")
    if not (math.isfinite(kappa) and kappa >= 1):
        raise ValueError(
            f"kappa must be a finite number >= 1 (sigma_null >= sigma_sig), got {kappa!r}"
        )


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
