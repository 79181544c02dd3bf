"""Noise calibration and privacy accounting for SP-DP: paper Eq. dp_calib, DESIGN.md 3.7.

The paper calibrates ``sigma_sig = C sqrt(2 ln(1.25/delta)) / epsilon`` (Eq. dp_calib), the
classic Gaussian-mechanism bound, which is valid only for ``epsilon < 1``. Two calibrations
replace it, both for the Gaussian mechanism with L2 sensitivity ``C`` that SP-DP is at least as
private as (see :mod:`umeda_flwr.privacy.spdp`):

- ``"per-round"``: each release is (epsilon, delta)-DP, by the exact analytic Gaussian
  mechanism (Balle & Wang 2018), for any epsilon > 0.
- ``"total"``: epsilon is a client's budget for the whole run; the noise multiplier is the
  smallest whose composition over the planned releases stays within it.

Releases compose exactly. Without sampling, Gaussian releases with multipliers ``z_i`` are
together one Gaussian mechanism with ``1 / z^2 = sum 1 / z_i^2`` (Gaussian differential
privacy, Dong, Roth & Su 2022), and dp-accounting's exact Gaussian conversion
(``get_epsilon_gaussian``) turns that into epsilon: one release calibrated to epsilon 2
reports 2.00, where RDP's conversion reports 2.17. RDP (:func:`rdp_epsilon`, Flower's
``flwr.serverapp.RdpAccountant``) is the cross-check, and the tests hold the closed form to
dp-accounting's PLD accountant, a 40-digit integral and Opacus' PRV accountant. (A PLD
accountant gives the same to five digits but costs seconds to minutes and gigabytes at large
epsilon; it becomes necessary once amplification by sampling is claimed, which local noise
never may.) ``get_sigma_gaussian`` calibrates one release; a node's ledger
(``umeda_flwr/privacy/ledger.py``) composes its releases with :func:`composed_epsilon`.

The client adds its noise itself, so the server sees each of its releases: a client's loss
composes over the rounds it took part in, with no amplification by sampling. Adjacency is
client-level add-or-remove (the client's data vs. none); between two datasets of the same
client (replace-one) the sensitivity is ``2 C``, i.e. the noise multiplier halves.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from dataclasses import dataclass

from flwr.serverapp import (
    GaussianPrivacyEvent,
    NeighboringRelation,
    PrivacyConfig,
    RdpAccountant,
    SamplingMethod,
)
from scipy.special import log_ndtr

from umeda_flwr.config import CALIBRATIONS, UmedaConfig


def gaussian_delta(*, sigma: float, epsilon: float, sensitivity: float = 1.0) -> float:
    """Exact delta of the Gaussian mechanism at ``epsilon`` (Balle & Wang 2018, Thm. 8).

    ``delta = Phi(D/(2 sigma) - epsilon sigma/D) - e^epsilon Phi(-D/(2 sigma) - epsilon sigma/D)``
    with ``D`` the L2 sensitivity, evaluated in log space so that it stays accurate for tiny
    delta and large epsilon.

    Parameters
    ----------
    sigma : float
        Noise std, ``> 0``.
    epsilon : float
        ``>= 0``.
    sensitivity : float
        L2 sensitivity ``D > 0``.

    Returns
    -------
    float
        The smallest delta for which the mechanism is (epsilon, delta)-DP.

    """
    _check_positive("sigma", sigma)
    _check_positive("sensitivity", sensitivity)
    if not (math.isfinite(epsilon) and epsilon >= 0):
        raise ValueError(f"epsilon must be a finite number >= 0, got {epsilon!r}")
    log_delta = _log_gaussian_delta(sigma / sensitivity, epsilon)
    return math.exp(log_delta) if log_delta > -math.inf else 0.0


def analytic_gaussian_sigma(*, epsilon: float, delta: float, sensitivity: float = 1.0) -> float:
    """Smallest sigma for which the Gaussian mechanism is (epsilon, delta)-DP, any epsilon > 0.

    dp-accounting's ``get_sigma_gaussian`` finds the root of :func:`gaussian_delta`; the result
    is then nudged up until it provably meets ``delta``, so it never overshoots.

    Parameters
    ----------
    epsilon : float
        ``> 0``.
    delta : float
        In ``(0, 1)``.
    sensitivity : float
        L2 sensitivity ``> 0`` (the clipping bound ``C``).

    Returns
    -------
    float
        ``sigma`` with ``gaussian_delta(sigma=sigma, ...) <= delta``, minimal to about 1e-12.

    """
    _check_positive("epsilon", epsilon)
    _check_delta(delta)
    _check_positive("sensitivity", sensitivity)
    root = float(_gaussian_mechanism().get_sigma_gaussian(epsilon, delta, tol=1e-15))
    root *= sensitivity
    sigma, bump = root, 2.0**-52
    while gaussian_delta(sigma=sigma, epsilon=epsilon, sensitivity=sensitivity) > delta:
        sigma, bump = root * (1.0 + bump), 2.0 * bump
        if bump > 1e-6:
            raise ArithmeticError(f"no sigma found for epsilon={epsilon}, delta={delta}")
    return sigma


def classic_gaussian_sigma(*, epsilon: float, delta: float, sensitivity: float = 1.0) -> float:
    """The paper's Eq. dp_calib, ``sensitivity * sqrt(2 ln(1.25/delta)) / epsilon``.

    This classic bound (Dwork & Roth 2014, Thm. A.1) is proved only for ``epsilon < 1``; for
    larger epsilon it is not a valid (epsilon, delta) guarantee. It is kept for comparison
    and logging only, and raises nothing for ``epsilon >= 1``.

    Parameters
    ----------
    epsilon : float
        ``> 0``.
    delta : float
        In ``(0, 1)``.
    sensitivity : float
        L2 sensitivity ``> 0``.

    Returns
    -------
    float
        The classic sigma.

    """
    _check_positive("epsilon", epsilon)
    _check_delta(delta)
    _check_positive("sensitivity", sensitivity)
    return sensitivity * math.sqrt(2.0 * math.log(1.25 / delta)) / epsilon


def rdp_epsilon(*, noise_multiplier: float, releases: int, delta: float) -> float:
    """Epsilon after ``releases`` Gaussian releases by RDP (Flower's ``RdpAccountant``).

    The cross-check of :func:`exact_epsilon`, with the same arguments: looser (RDP's
    conversion to (epsilon, delta) is not tight), never below it.
    """
    _check_positive("noise_multiplier", noise_multiplier)
    _check_count("releases", releases, minimum=0)
    _check_delta(delta)
    if releases == 0:
        return 0.0
    accountant = RdpAccountant(_flower_config(delta))
    accountant.compose(_flower_event(noise_multiplier), count=releases)
    return accountant.get_epsilon(delta)


def exact_epsilon(*, noise_multiplier: float, releases: int, delta: float) -> float:
    """Epsilon after ``releases`` Gaussian releases: exact, by their Gaussian composition.

    ``k`` releases with multiplier ``z`` are one Gaussian mechanism with ``z / sqrt(k)``; its
    epsilon at ``delta`` comes from dp-accounting's exact conversion, rounded up so that it
    is never below the true value. No subsampling, as in :func:`rdp_epsilon`.

    Parameters
    ----------
    noise_multiplier : float
        ``sigma / sensitivity``, ``> 0``.
    releases : int
        Number of releases, ``>= 0``.
    delta : float
        In ``(0, 1)``.

    Returns
    -------
    float
        The composed epsilon (0 for no release).

    """
    _check_positive("noise_multiplier", noise_multiplier)
    _check_count("releases", releases, minimum=0)
    _check_delta(delta)
    return composed_epsilon([(noise_multiplier, releases)], delta)


def total_budget_noise_multiplier(*, epsilon: float, delta: float, releases: int) -> float:
    """Smallest noise multiplier whose composed epsilon over ``releases`` is ``epsilon``.

    ``k`` releases with multiplier ``z`` compose to one with ``z / sqrt(k)``, so this is
    ``sqrt(k)`` times the one-release sigma of :func:`analytic_gaussian_sigma`, nudged up
    until the composition provably meets the budget (never overshot).

    Parameters
    ----------
    epsilon : float
        The run budget, ``> 0``.
    delta : float
        In ``(0, 1)``.
    releases : int
        Planned releases, ``>= 1``.

    Returns
    -------
    float
        The noise multiplier.

    """
    _check_positive("epsilon", epsilon)
    _check_delta(delta)
    _check_count("releases", releases, minimum=1)
    root = math.sqrt(releases) * analytic_gaussian_sigma(epsilon=epsilon, delta=delta)
    multiplier, bump = root, 2.0**-52
    while gaussian_delta(sigma=multiplier / math.sqrt(releases), epsilon=epsilon) > delta:
        multiplier, bump = root * (1.0 + bump), 2.0 * bump
    return multiplier


def planned_releases(*, num_rounds: int, fraction_train: float) -> int:
    """Expected number of rounds a client takes part in, ``ceil(fraction_train * num_rounds)``.

    Under random sampling a client may be picked more often than this; with a ``"total"``
    calibration the node's ledger (``clients/guard.py``) then refuses the extra rounds.

    Parameters
    ----------
    num_rounds : int
        Server rounds, ``>= 1``.
    fraction_train : float
        Fraction of clients sampled per round, in ``(0, 1]``.

    Returns
    -------
    int
        Planned releases, ``>= 1``.

    """
    _check_count("num_rounds", num_rounds, minimum=1)
    if not (math.isfinite(fraction_train) and 0 < fraction_train <= 1):
        raise ValueError(f"fraction_train must be in (0, 1], got {fraction_train!r}")
    # The tolerance keeps 0.55 * 100 = 55.00000000000001 from becoming 56.
    return max(1, math.ceil(fraction_train * num_rounds - 1e-9))


@dataclass(frozen=True)
class Calibration:
    """A client's noise calibration, from :func:`calibrate`.

    Attributes
    ----------
    calibration : str
        ``"per-round"`` or ``"total"``.
    epsilon, delta : float
        Per release (``"per-round"``) or for the whole run (``"total"``).
    clip : float
        Clipping bound ``C``, the L2 sensitivity.
    releases : int
        Planned releases of one client.
    sigma_sig : float
        Noise std in the signal subspace (and on non-kernel keys).
    noise_multiplier : float
        ``sigma_sig / clip``.
    paper_sigma : float
        Eq. dp_calib at ``epsilon`` read as a per-release budget, for the log; a valid bound
        only for ``epsilon < 1``.

    """

    calibration: str
    epsilon: float
    delta: float
    clip: float
    releases: int
    sigma_sig: float
    noise_multiplier: float
    paper_sigma: float

    def epsilon_total(self) -> float:
        """Epsilon of one client after all planned releases, exactly, at ``delta``."""
        return exact_epsilon(
            noise_multiplier=self.noise_multiplier, releases=self.releases, delta=self.delta
        )

    def epsilon_total_rdp(self) -> float:
        """The same by RDP, the cross-check (looser: never below :meth:`epsilon_total`)."""
        return rdp_epsilon(
            noise_multiplier=self.noise_multiplier, releases=self.releases, delta=self.delta
        )

    def summary(self, observer: str = "the server") -> str:
        """One line saying what epsilon means, against whom (``observer``), and its noise."""
        noise = (
            f"sigma_sig={self.sigma_sig:.4g} for clip C={self.clip:g} "
            f"(noise multiplier {self.noise_multiplier:.4g})"
        )
        if self.calibration == "per-round":
            return (
                f"per-round: each release is ({self.epsilon:g}, {self.delta:g})-DP (analytic "
                f"Gaussian), {noise}; the run's {self.releases} releases compose to "
                f"epsilon={self.epsilon_total():.4g} exactly ({self.epsilon_total_rdp():.4g} by "
                f"RDP; client-level, against {observer})"
            )
        return (
            f"total: epsilon={self.epsilon:g} at delta={self.delta:g} is each client's budget "
            f"for the whole run of {self.releases} releases (composed exactly, client-level, "
            f"against {observer}, no amplification by sampling), {noise}"
        )


def calibrate(
    *, epsilon: float, delta: float, clip: float, calibration: str, releases: int
) -> Calibration:
    """Calibrate ``sigma_sig`` for a privacy target.

    Parameters
    ----------
    epsilon : float
        ``> 0``; per release for ``"per-round"``, the run budget for ``"total"``.
    delta : float
        In ``(0, 1)``.
    clip : float
        Clipping bound ``C > 0``.
    calibration : str
        ``"per-round"`` (analytic Gaussian per release) or ``"total"`` (composed over the run).
    releases : int
        Planned releases of one client, ``>= 1`` (see :func:`planned_releases`).

    Returns
    -------
    Calibration
        The calibrated noise.

    """
    _check_positive("epsilon", epsilon)
    _check_delta(delta)
    _check_positive("clip", clip)
    _check_count("releases", releases, minimum=1)
    if calibration == "per-round":
        sigma_sig = analytic_gaussian_sigma(epsilon=epsilon, delta=delta, sensitivity=clip)
        noise_multiplier = sigma_sig / clip
    elif calibration == "total":
        noise_multiplier = total_budget_noise_multiplier(
            epsilon=epsilon, delta=delta, releases=releases
        )
        sigma_sig = noise_multiplier * clip
    else:
        raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
    return Calibration(
        calibration=calibration,
        epsilon=float(epsilon),
        delta=float(delta),
        clip=float(clip),
        releases=int(releases),
        sigma_sig=sigma_sig,
        noise_multiplier=noise_multiplier,
        paper_sigma=classic_gaussian_sigma(epsilon=epsilon, delta=delta, sensitivity=clip),
    )


def run_calibration(cfg: UmedaConfig) -> Calibration:
    """A run's calibration, for ``privacy.releases`` uploads or ``ceil(fraction x rounds)``."""
    p = cfg.privacy
    return calibrate(
        epsilon=p.epsilon,
        delta=p.delta,
        clip=p.clip,
        calibration=p.calibration,
        releases=p.releases
        or planned_releases(num_rounds=cfg.num_server_rounds, fraction_train=cfg.fraction_train),
    )


def composed_multiplier(events: Iterable[tuple[float, int]]) -> float:
    """The one Gaussian mechanism's multiplier, ``(sum count / z_i^2)^(-1/2)``; inf for none."""
    precision = sum(count / multiplier**2 for multiplier, count in events)
    return precision**-0.5 if precision > 0 else math.inf


def composed_epsilon(events: Iterable[tuple[float, int]], delta: float) -> float:
    """Epsilon at ``delta`` of Gaussian releases given as (noise multiplier, count) pairs.

    They compose to one Gaussian mechanism with ``1 / z^2 = sum count / z_i^2``; the epsilon
    from dp-accounting's root find is rounded up until the exact delta formula holds.
    """
    multiplier = composed_multiplier(events)
    if multiplier == math.inf:
        return 0.0
    root = float(_gaussian_mechanism().get_epsilon_gaussian(multiplier, delta, tol=1e-13))
    epsilon, step = root, 1e-13
    while _log_gaussian_delta(multiplier, epsilon) > math.log(delta):
        epsilon, step = root + step, 2.0 * step
    return epsilon


def _gaussian_mechanism():
    """dp-accounting's Gaussian mechanism, imported on first use.

    It imports scipy.signal (0.6 s of a ClientApp's 2.7 s import, measured with -X
    importtime), which every ClientApp process would otherwise pay at start, DP or not.
    """
    from dp_accounting import gaussian_mechanism  # noqa: PLC0415 - deferred on purpose

    return gaussian_mechanism


def _log_gaussian_delta(multiplier: float, epsilon: float) -> float:
    """``log delta`` of the Gaussian mechanism with noise multiplier ``sigma / D``."""
    log_first = float(log_ndtr(0.5 / multiplier - epsilon * multiplier))
    log_second = float(log_ndtr(-0.5 / multiplier - epsilon * multiplier))
    log_ratio = epsilon + log_second - log_first  # log(e^eps Phi(b) / Phi(a)), < 0 in exact math
    if log_ratio >= 0:
        return -math.inf
    return log_first + math.log(-math.expm1(log_ratio))


def _flower_config(delta: float) -> PrivacyConfig:
    return PrivacyConfig(
        target_delta=delta,
        population_size=1,
        neighboring_relation=NeighboringRelation.ADD_OR_REMOVE_ONE,
        sampling_method=SamplingMethod.NO_AMPLIFICATION,
    )


def _flower_event(noise_multiplier: float) -> GaussianPrivacyEvent:
    return GaussianPrivacyEvent(noise_multiplier=noise_multiplier, sample_size=1, population_size=1)


def _check_positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number > 0, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _check_delta(delta: float) -> None:
    if isinstance(delta, bool) or not isinstance(delta, numbers.Real):
        raise ValueError(f"delta must be a number in (0, 1), got {delta!r}")
    if not (math.isfinite(delta) and 0 < delta < 1):
        raise ValueError(f"delta must be in (0, 1), got {delta!r}")


def _check_count(name: str, value: int, *, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
