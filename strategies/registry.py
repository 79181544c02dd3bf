"""Choose the server strategy with ``strategy = "<name>"`` or ``"package.module:Name"``.

A registry name maps to a factory that receives the parsed :class:`UmedaConfig`.
An import path may name a :class:`flwr.serverapp.strategy.Strategy` subclass, built
with no arguments, or any callable taking the config and returning a Strategy, so a
user swaps in their own strategy without editing this code.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from logging import WARNING

from flwr.common import log
from flwr.serverapp.strategy import FedAvg, FedMedian, FedProx, Strategy

from strategies.baselines import (
    CentralizedStrategy,
    FedAdamSameDtypes,
    FedAvgMSameDtypes,
    FedYogiSameDtypes,
    LocalStrategy,
    ScaffoldStrategy,
)
from strategies.private_sum import PrivateSum
from strategies.robust import GroupPlanner, Robust, RobustReplies
from strategies.umeda import UmedaStrategy
from strategies.upload import CompactUpload
from umeda_flwr.aggregation import ServerMomentum
from umeda_flwr.config import SUM_MECHANISMS, ConfigError, UmedaConfig
from umeda_flwr.data.federation import client_modalities, num_actions
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator
from umeda_flwr.nn.model import (
    build_model,
    kernel_keys,
    locator_keys,
    trainable_keys,
    trained_keys,
)
from umeda_flwr.privacy.accounting import run_calibration
from umeda_flwr.upload import run_layout

StrategyFactory = Callable[[UmedaConfig], Strategy]
STRATEGIES: dict[str, StrategyFactory] = {}


def register(name: str) -> Callable[[StrategyFactory], StrategyFactory]:
    """Decorator adding a strategy factory to the registry under ``name``."""

    def add(factory: StrategyFactory) -> StrategyFactory:
        if name in STRATEGIES:
            raise ValueError(f"strategy {name!r} is already registered")
        STRATEGIES[name] = factory
        return factory

    return add


@register("fedavg")
def _fedavg(cfg: UmedaConfig) -> Strategy:
    return FedAvg(**sampling_kwargs(cfg))


@register("umeda")
def _umeda(cfg: UmedaConfig) -> Strategy:
    state_keys = list(build_model(cfg.model, num_actions=num_actions(cfg)).state_dict())
    keys = kernel_keys(state_keys)
    diff = cfg.diffusion
    aggregator = DiffGNOAggregator.from_config(diff, len(keys) * diff.rank**2, seed=cfg.seed)
    kernel = cfg.aggregation.kernel
    if kernel == "diffgno" and cfg.privacy.mechanism in SUM_MECHANISMS:
        # Diff-GNO fits a score model on each client's own state; noise on the sum leaves the
        # server only the noised mean, which a linear rule can use as post-processing.
        log(
            WARNING,
            "privacy.mechanism=%r noises the sum of the updates, so the kernel blocks are "
            "aggregated with 'top-r-mean' (Diff-GNO's spectral projection of the mean) "
            "instead of 'diffgno', which needs every client's own state",
            cfg.privacy.mechanism,
        )
        kernel = "top-r-mean"
    return UmedaStrategy(
        kernel_keys=keys,
        kernel_aggregation=kernel,
        rank=diff.rank,
        eta_s=cfg.aggregation.eta_s,
        residual=cfg.aggregation.residual,
        aggregator=aggregator,
        robust=robust_rule(cfg),
        momentum=locator_momentum(cfg, state_keys),
        planner=None if cfg.aggregation.robust == "none" else group_planner(cfg),
        **sampling_kwargs(cfg),
    )


def locator_momentum(cfg: UmedaConfig, state_keys: Iterable[str]) -> ServerMomentum | None:
    """``aggregation.locator-momentum`` on the Wi-Fi locator's keys; None when it is 0."""
    beta = cfg.aggregation.locator_momentum
    return ServerMomentum(locator_keys(state_keys), beta) if beta > 0 else None


@register("fedprox")
def _fedprox(cfg: UmedaConfig) -> Strategy:
    return FedProx(proximal_mu=cfg.baseline.proximal_mu, **sampling_kwargs(cfg))


@register("fedadam")
def _fedadam(cfg: UmedaConfig) -> Strategy:
    return FedAdamSameDtypes(
        eta=cfg.baseline.server_lr, tau=cfg.baseline.server_tau, **sampling_kwargs(cfg)
    )


@register("fedyogi")
def _fedyogi(cfg: UmedaConfig) -> Strategy:
    return FedYogiSameDtypes(
        eta=cfg.baseline.server_lr, tau=cfg.baseline.server_tau, **sampling_kwargs(cfg)
    )


@register("fedavgm")
def _fedavgm(cfg: UmedaConfig) -> Strategy:
    return FedAvgMSameDtypes(
        server_learning_rate=1.0,
        server_momentum=cfg.baseline.server_momentum,
        **sampling_kwargs(cfg),
    )


@register("fedmedian")
def _fedmedian(cfg: UmedaConfig) -> Strategy:
    return FedMedian(**sampling_kwargs(cfg))


@register("scaffold")
def _scaffold(cfg: UmedaConfig) -> Strategy:
    model = build_model(cfg.model, num_actions=num_actions(cfg))
    keys = [k for k, p in model.named_parameters() if p.requires_grad]
    return ScaffoldStrategy(control_keys=keys, **sampling_kwargs(cfg))


@register("local")
def _local(cfg: UmedaConfig) -> Strategy:
    return LocalStrategy(**sampling_kwargs(cfg))


@register("centralized")
def _centralized(cfg: UmedaConfig) -> Strategy:
    return CentralizedStrategy(local_steps=cfg.local_steps, **sampling_kwargs(cfg))


@register("dp-fedavg")
def _dp_fedavg(cfg: UmedaConfig) -> Strategy:
    # The noise is the clients' (privacy.* keys); the name promises it, so require it.
    _require(
        cfg.privacy.mechanism == "isotropic",
        "privacy.mechanism",
        "strategy 'dp-fedavg' needs privacy.mechanism='isotropic'",
    )
    return FedAvg(**sampling_kwargs(cfg))


@register("umeda-no-sglt")
def _umeda_no_sglt(cfg: UmedaConfig) -> Strategy:
    _require(
        cfg.model.gate == "none" or cfg.model.attention == "lat",
        "model.gate",
        "strategy 'umeda-no-sglt' (the LAT ablation) needs model.gate='none'",
    )
    return _umeda(cfg)


@register("umeda-no-diffgno")
def _umeda_no_diffgno(cfg: UmedaConfig) -> Strategy:
    _require(
        cfg.aggregation.kernel == "fedavg",
        "aggregation.kernel",
        "strategy 'umeda-no-diffgno' needs aggregation.kernel='fedavg'",
    )
    return _umeda(cfg)


@register("umeda-no-spdp")
def _umeda_no_spdp(cfg: UmedaConfig) -> Strategy:
    _require(
        cfg.privacy.mechanism == "none",
        "privacy.mechanism",
        "strategy 'umeda-no-spdp' needs privacy.mechanism='none'",
    )
    return _umeda(cfg)


def robust_rule(cfg: UmedaConfig) -> Robust | None:
    """The run's robust rule (``aggregation.robust``), or None for the mean."""
    a = cfg.aggregation
    return None if a.robust == "none" else Robust(a.robust, hostile=a.hostile, trim=a.trim)


def group_planner(cfg: UmedaConfig) -> GroupPlanner:
    """The keys each partition will train, from its sensors (``Robust.announce``'s groups)."""
    model = build_model(cfg.model, num_actions=num_actions(cfg))
    state_keys = list(model.state_dict())
    trainable = set(trainable_keys(model, cfg.privacy.trainable))

    def planner(partition_id: int, num_partitions: int) -> set[str]:
        modalities = client_modalities(cfg, partition_id, num_partitions)
        return {k for k in trained_keys(state_keys, modalities) if k in trainable}

    return planner


def _require(ok: bool, key: str, message: str) -> None:
    # An ablation's name states its setting; a run config that contradicts it is a mistake.
    if not ok:
        raise ConfigError(key, message)


def sampling_kwargs(cfg: UmedaConfig) -> dict[str, float | int]:
    """Flower's node-sampling arguments from the run config, shared by every strategy."""
    return {
        "fraction_train": cfg.fraction_train,
        "fraction_evaluate": cfg.fraction_evaluate,
        "min_train_nodes": 1,
        "min_evaluate_nodes": 1 if cfg.fraction_evaluate > 0 else 0,
        "min_available_nodes": cfg.min_available_nodes,
    }


# The registry's strategies whose clients send their own model or more than one model
# record, which a compact upload (strategies/upload.py) does not describe.
OWN_UPLOAD_STRATEGIES = ("scaffold", "local", "centralized")

# The registry's strategies whose aggregate depends on the replies only through their mean
# update, which is what noise on the sum needs (strategies/private_sum.py).
MEAN_STRATEGIES = (
    "fedavg",
    "fedprox",
    "fedadam",
    "fedyogi",
    "fedavgm",
    "umeda",
    "umeda-no-sglt",
    "umeda-no-diffgno",
)


def build_strategy(cfg: UmedaConfig) -> Strategy:
    """The strategy that ``cfg.strategy`` names; ConfigError if it names none.

    With ``aggregation.robust`` a stock strategy comes wrapped in
    :class:`~strategies.robust.RobustReplies` (UMEDA's takes the rule itself). When replies
    hold less than the whole state (``privacy.trainable``, ``privacy.upload``) it comes
    wrapped in :class:`~strategies.upload.CompactUpload`, and with
    ``privacy.mechanism`` ``central`` or ``distributed`` in
    :class:`~strategies.private_sum.PrivateSum` around that.
    """
    spec = cfg.strategy.strip()
    _require(
        cfg.privacy.mechanism == "none" or spec not in OWN_UPLOAD_STRATEGIES,
        "privacy.mechanism",
        f"strategy {spec!r} uploads what DP does not cover (SCAFFOLD's control variates, a "
        "client's own model, the union of every partition's data), and every node refuses "
        "its routes under DP; use privacy.mechanism='none' or a strategy that averages one model",
    )
    strategy = _build(cfg)
    robust = robust_rule(cfg)
    if robust is not None and not isinstance(strategy, UmedaStrategy):
        _require(
            spec not in OWN_UPLOAD_STRATEGIES,
            "aggregation.robust",
            f"strategy {spec!r} does not average one model; aggregation.robust applies to "
            "the strategies that do",
        )
        strategy = RobustReplies(strategy, robust=robust, planner=group_planner(cfg))
    layout = run_layout(cfg, build_model(cfg.model, num_actions=num_actions(cfg)))
    if layout is not None:
        _require(
            spec not in OWN_UPLOAD_STRATEGIES,
            "privacy.trainable" if cfg.privacy.upload == "full" else "privacy.upload",
            f"strategy {spec!r} uploads more than the trained model (its own model or "
            "control variates); use privacy.trainable='all' and privacy.upload='full'",
        )
        strategy = CompactUpload(
            strategy, keys=layout.keys, spectral=tuple(layout.bases), rank=cfg.diffusion.rank
        )
    p = cfg.privacy
    if p.mechanism not in SUM_MECHANISMS:
        return strategy
    if ":" in spec:
        log(
            WARNING,
            "privacy.mechanism=%r with strategy %r: the guarantee holds only if its aggregate "
            "depends on the replies only through their mean update",
            p.mechanism,
            spec,
        )
    else:
        _require(
            spec in MEAN_STRATEGIES,
            "privacy.mechanism",
            f"mechanism {p.mechanism!r} noises the mean update, and strategy {spec!r} "
            f"aggregates more than that; use one of {list(MEAN_STRATEGIES)}",
        )
    return PrivateSum(
        strategy,
        mechanism=p.mechanism,
        clip=p.clip,
        sigma=run_calibration(cfg).sigma_sig,
        test_seed=p.seed,
    )


def _build(cfg: UmedaConfig) -> Strategy:
    spec = cfg.strategy.strip()
    if ":" not in spec:
        if spec not in STRATEGIES:
            raise ConfigError(
                "strategy",
                f"unknown strategy {spec!r}; use one of {sorted(STRATEGIES)} "
                "or an import path 'package.module:Name'",
            )
        strategy = STRATEGIES[spec](cfg)
    else:
        obj = _import(spec)
        if isinstance(obj, type) and issubclass(obj, Strategy):
            strategy = obj()
        elif callable(obj) and not isinstance(obj, type):
            strategy = obj(cfg)
        else:
            raise ConfigError(
                "strategy", f"{spec!r} is neither a Strategy subclass nor a factory function"
            )
    if not isinstance(strategy, Strategy):
        raise ConfigError(
            "strategy", f"{spec!r} returned {type(strategy).__name__}, not a Flower Strategy"
        )
    return strategy


def _import(spec: str) -> object:
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError("strategy", f"cannot import module {module_name!r}: {err}") from err
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ConfigError("strategy", f"module {module_name!r} has no {attr!r}") from None
