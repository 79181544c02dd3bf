"""UmedaStrategy: Diff-GNO for the SGLT kernel blocks, modality-aware FedAvg for the rest.

A thin Flower layer over :mod:`umeda_flwr.aggregation`: it subclasses Flower's FedAvg and
overrides ``configure_train`` (to remember the global model the replies are deltas
against) and ``aggregate_train``; sampling, evaluation and the ``start()`` loop are
Flower's own.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from logging import INFO
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg

from strategies.robust import GroupPlanner, announce_groups
from umeda_flwr.aggregation import (
    SPECTRAL_AGGREGATIONS,
    RobustRule,
    ServerMomentum,
    aggregate_kernels,
    array_values,
    modality_aware_average,
    robust_average,
)
from umeda_flwr.config import KERNEL_AGGREGATIONS, RESIDUALS
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator
from umeda_flwr.messages import TRAINED_RECORD


class UmedaStrategy(FedAvg):
    """UMEDA's server: Diff-GNO on ``kernel_keys``, modality-aware FedAvg elsewhere.

    Parameters
    ----------
    kernel_keys
        State keys of the kernel blocks ``theta_M`` (one ``d x d`` per SGLT layer).
    kernel_aggregation
        ``"diffgno"`` (the paper), ``"top-r-mean"`` (Diff-GNO's spectral projection with
        the weighted mean of the coefficients in place of the diffusion sample) or
        ``"fedavg"`` (the "w/o Diff-GNO" ablation: kernels are averaged like every other
        key).
    rank
        Rank ``r`` of the spectral projection; each client's state has
        ``len(kernel_keys) * r**2`` coordinates.
    eta_s
        Server step size on the kernel consensus.
    residual
        ``"drop"`` keeps only the in-subspace consensus (the paper), ``"fedavg"`` adds the
        weighted mean of the out-of-subspace part of the updates.
    aggregator
        The Diff-GNO aggregator (kept across rounds); built with defaults if None.
    robust
        A Byzantine-robust rule (``strategies.robust.Robust``) in place of the weighted mean:
        on every group of keys over the clients that trained them, and on the kernels'
        spectral states (Diff-GNO then fits only the states the rule keeps).
    momentum
        Server momentum on a few keys after the aggregate (the Wi-Fi locator's by default
        through ``aggregation.locator-momentum``); None for none.
    planner
        ``(partition id, number of partitions) -> the keys that client trains``, from its
        sensors: lets :meth:`announce_groups` name before round 1 the groups of keys too
        few clients hold for the robust rule. None: nothing is announced.
    **fedavg_kwargs
        Sampling and record-key arguments of :class:`flwr.serverapp.strategy.FedAvg`.

    """

    def __init__(
        self,
        *,
        kernel_keys: Sequence[str],
        kernel_aggregation: str = "diffgno",
        rank: int = 8,
        eta_s: float = 1.0,
        residual: str = "drop",
        aggregator: DiffGNOAggregator | None = None,
        robust: RobustRule | None = None,
        momentum: ServerMomentum | None = None,
        planner: GroupPlanner | None = None,
        **fedavg_kwargs: Any,
    ) -> None:
        super().__init__(**fedavg_kwargs)
        if kernel_aggregation not in KERNEL_AGGREGATIONS:
            raise ValueError(
                f"kernel_aggregation must be one of {KERNEL_AGGREGATIONS}, "
                f"got {kernel_aggregation!r}"
            )
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
        if rank < 1:
            raise ValueError(f"rank must be >= 1, got {rank}")
        if eta_s <= 0:
            raise ValueError(f"eta_s must be > 0, got {eta_s}")
        if not kernel_keys:
            raise ValueError("kernel_keys is empty: the model has no SGLT kernel block")
        self.kernel_keys = list(kernel_keys)
        self.kernel_aggregation = kernel_aggregation
        self.rank = rank
        self.eta_s = eta_s
        self.residual = residual
        self.aggregator = aggregator or DiffGNOAggregator(len(self.kernel_keys) * rank * rank)
        self.robust = robust
        self.momentum = momentum
        self.planner = planner
        self._global: dict[str, np.ndarray] | None = None

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs: Diff-GNO's score model and optimizer, the momentum."""
        state: dict[str, Any] = {"diffgno": self.aggregator.state_dict()}
        if self.momentum is not None:
            state["momentum"] = self.momentum.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.aggregator.load_state_dict(state["diffgno"])
        if self.momentum is not None:
            # A checkpoint from before the key cannot get here: check_resumable refuses it
            # at a non-zero momentum (config.PREDATING_VALUES).
            self.momentum.load_state_dict(state["momentum"])

    def summary(self) -> None:
        """Log the strategy's settings, Flower style."""
        log(INFO, "\t├──> UMEDA kernel aggregation:")
        log(INFO, "\t│\t├── Kernel blocks: %s", ", ".join(self.kernel_keys))
        log(
            INFO,
            "\t│\t├── Method: %s | rank %d | eta_s %.3g",
            self.kernel_aggregation,
            self.rank,
            self.eta_s,
        )
        if self.kernel_aggregation == "diffgno":
            log(INFO, "\t│\t├── Diff-GNO: %r", self.aggregator)
        log(INFO, "\t│\t└── Residual: %s", self.residual)
        if self.robust is None:
            log(INFO, "\t├──> Other keys: modality-aware FedAvg (weighted by examples)")
        else:
            log(INFO, "\t├──> Other keys, per group of clients that trained them: %s", self.robust)
        if self.momentum is not None:
            log(
                INFO,
                "\t├──> Server momentum %.3g on %d keys (%s, ...)",
                self.momentum.beta,
                len(self.momentum.keys),
                self.momentum.keys[0],
            )
        super().summary()

    def announce_groups(self, partition_ids: Sequence[int], num_partitions: int) -> list[str]:
        """Name the groups of keys too small for the robust rule (before round 1)."""
        if self.robust is None or self.planner is None:
            return []
        return announce_groups(self.robust, self.planner, partition_ids, num_partitions)

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Remember the global model, then sample and configure like FedAvg."""
        self._global = {k: array_values(v) for k, v in arrays.items()}
        missing = [k for k in self.kernel_keys if k not in self._global]
        if missing:
            raise ValueError(f"global model lacks kernel blocks {missing}")
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Modality-aware FedAvg for all keys, then Diff-GNO for the kernel blocks."""
        valid, _ = self._check_and_log_replies(replies, is_train=True)
        if not valid:
            return None, None
        if self._global is None:
            raise RuntimeError("aggregate_train called before configure_train")
        contents = [m.content for m in valid]
        states = [
            {k: array_values(v) for k, v in c[self.arrayrecord_key].items()} for c in contents
        ]
        trained = [self._trained_keys(c, states[i]) for i, c in enumerate(contents)]
        weights = [
            float(c.metric_records[next(iter(c.metric_records))][self.weighted_by_key])
            for c in contents
        ]
        other = [k for k in self._global if k not in set(self.kernel_keys)]
        spectral = self.kernel_aggregation in SPECTRAL_AGGREGATIONS
        keys = other if spectral else list(self._global)
        if self.robust is None:
            new = modality_aware_average(self._global, states, trained, weights, keys=keys)
        else:
            new = robust_average(self._global, states, trained, weights, self.robust, keys=keys)
        if spectral:
            kernels = aggregate_kernels(
                {k: self._global[k] for k in self.kernel_keys},
                [{k: s[k] for k in self.kernel_keys} for s in states],
                weights,
                aggregator=self.aggregator if self.kernel_aggregation == "diffgno" else None,
                rank=self.rank,
                eta_s=self.eta_s,
                residual=self.residual,
                robust=self.robust,
            )
            new.update(kernels)
        if self.momentum is not None:
            new = self.momentum.step(self._global, new, set().union(*trained))
        if self.robust is not None and hasattr(self.robust, "report"):
            self.robust.report(server_round)
        arrays = ArrayRecord({k: Array(np.ascontiguousarray(new[k])) for k in self._global})
        metrics = self.train_metrics_aggr_fn(contents, self.weighted_by_key)
        return arrays, metrics

    @staticmethod
    def _trained_keys(content: Any, state: dict[str, np.ndarray]) -> set[str]:
        # A stock client that does not say what it trained is taken to have trained all.
        if TRAINED_RECORD in content.config_records:
            return set(content.config_records[TRAINED_RECORD].get("keys", list(state)))
        return set(state)
