"""Baseline strategies of the paper's main table, on Flower's own strategies where they exist.

- ``fedavg`` / ``fedprox`` / ``fedmedian``: Flower's :class:`FedAvg`, :class:`FedProx`
  and :class:`FedMedian` unchanged; ``fedadam`` / ``fedyogi`` / ``fedavgm``: Flower's
  server optimizers in the global model's dtypes, with their server state (moments,
  momentum) in checkpoints (:class:`FedAdamSameDtypes`, :class:`FedYogiSameDtypes`,
  :class:`FedAvgMSameDtypes`). The run's wrapper strategy sorts their replies, so the same
  seed gives the same numbers.
- ``scaffold``: :class:`ScaffoldStrategy`, control variates (Karimireddy et al. 2020,
  option I): the server's ``c`` travels with the train message, each client keeps its
  ``c_i`` in ``context.state`` and replies with ``delta c_i`` beside its model.
- ``local``: :class:`LocalStrategy`, no aggregation; every client trains its own model
  over the rounds and reports it on its held-out split and on the global set.
- ``centralized``: :class:`CentralizedStrategy`, the oracle: one node trains the model on
  the union of every client's training split (only possible in simulation), with as many
  gradient steps per round as the federation takes in total.

The baselines whose clients do something else address the ClientApp function for it by
action (:func:`routed`: ``train.scaffold``, ``train.local`` and ``evaluate.local``,
``train.centralized``; names in :mod:`umeda_flwr.messages`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from logging import INFO
from typing import Any

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAdam, FedAvg, FedAvgM, FedYogi

from umeda_flwr.messages import (
    CENTRALIZED,
    GLOBAL_PREFIX,
    LOCAL,
    SCAFFOLD,
    SCAFFOLD_C,
    SCAFFOLD_DELTA_C,
    UNION_STEPS,
)


def routed(messages: Iterable[Message], action: str) -> list[Message]:
    """``messages`` retyped to ``<type>.<action>``: the ClientApp function for ``action``."""
    return [
        Message(
            content=m.content,
            message_type=f"{m.metadata.message_type}.{action}",
            dst_node_id=m.metadata.dst_node_id,
        )
        for m in messages
    ]


class SameDtypes:
    """Mixin for Flower's server optimizers: the aggregate in the global model's dtypes.

    Flower's FedAdam multiplies by a numpy float64 scalar, which under numpy 2 promotes a
    float32 model to float64; clients then reply float32 arrays that no longer match the
    global model, and reply validation drops them all. Every server optimizer gets the
    cast, so none can drift into another dtype.
    """

    # The model the round started from: an ArrayRecord in FedAvgM, numpy arrays in FedOpt.
    current_arrays: Mapping[str, Any] | None

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The strategy's step, cast back to the dtypes of the model it started from."""
        arrays, metrics = super().aggregate_train(server_round, replies)  # type: ignore[misc]
        reference = self.current_arrays
        if arrays is None or reference is None:
            return arrays, metrics
        cast = {
            k: Array(np.ascontiguousarray(v.numpy().astype(reference[k].dtype, copy=False)))
            for k, v in arrays.items()
        }
        return ArrayRecord(cast), metrics


class _Moments:
    """FedOpt's server state: the first and second moments (None before round 1)."""

    m_t: dict[str, np.ndarray] | None
    v_t: dict[str, np.ndarray] | None

    def state_dict(self) -> dict[str, Any]:
        """The moments, as tensors."""
        return {
            "fedopt": {
                name: None if value is None else {k: torch.from_numpy(v) for k, v in value.items()}
                for name, value in (("m_t", self.m_t), ("v_t", self.v_t))
            }
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        for name, value in state["fedopt"].items():
            setattr(self, name, None if value is None else {k: v.numpy() for k, v in value.items()})


class FedAdamSameDtypes(SameDtypes, _Moments, FedAdam):
    """Flower's FedAdam in the global model's dtypes; its moments are its server state."""


class FedYogiSameDtypes(SameDtypes, _Moments, FedYogi):
    """Flower's FedYogi in the global model's dtypes; its moments are its server state."""


class FedAvgMSameDtypes(SameDtypes, FedAvgM):
    """Flower's FedAvgM in the global model's dtypes; its momentum is its server state.

    Flower's FedAvgM takes the model of its first round as its start and then its own
    result; here every round starts from the model the clients were sent, so that a
    wrapper which changes the aggregate (noise on the sum, a compact upload) or a resumed
    run cannot leave its pseudo-gradient measured from a stale model.
    """

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Flower's FedAvgM round, from the model this round sends."""
        self.current_arrays = arrays
        return super().configure_train(server_round, arrays, config, grid)

    def state_dict(self) -> dict[str, Any]:
        """The server momentum, one tensor per array in the model's order (None at first)."""
        momentum = self.momentum_vector
        return {
            "fedavgm": {
                "momentum": None if momentum is None else [torch.from_numpy(m) for m in momentum]
            }
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        momentum = state["fedavgm"]["momentum"]
        self.momentum_vector = None if momentum is None else [m.numpy() for m in momentum]


def _weight(content: RecordDict, key: str) -> float:
    return float(content.metric_records[next(iter(content.metric_records))][key])


class ScaffoldStrategy(FedAvg):
    """SCAFFOLD: FedAvg on the models plus server/client control variates.

    Round t sends ``x`` and ``c``; client i trains with gradients corrected by
    ``c - c_i``, sets ``c_i+ = grad f_i(x)`` (option I, its mean gradient at the received
    model) and replies ``y_i`` and ``delta c_i = c_i+ - c_i``. The server sets
    ``x <- x + eta_g * (weighted mean of y_i - x)`` and ``c <- c + sum(delta c_i) / N``
    with N the number of connected nodes.

    Parameters
    ----------
    control_keys
        The model's trainable parameters (the keys that get a control variate).
    server_lr
        Global step size ``eta_g`` (1.0 = FedAvg's model update).
    **fedavg_kwargs
        Sampling arguments of :class:`flwr.serverapp.strategy.FedAvg`.

    """

    def __init__(
        self, *, control_keys: Sequence[str], server_lr: float = 1.0, **fedavg_kwargs: Any
    ) -> None:
        super().__init__(**fedavg_kwargs)
        if not control_keys:
            raise ValueError("control_keys is empty: nothing to correct")
        if server_lr <= 0:
            raise ValueError(f"server_lr must be > 0, got {server_lr}")
        self.control_keys = list(control_keys)
        self.server_lr = server_lr
        self.c: dict[str, np.ndarray] | None = None
        self._global: dict[str, np.ndarray] | None = None
        self._num_nodes = 0

    def summary(self) -> None:
        """Log the strategy's settings, Flower style."""
        log(INFO, "\t├──> SCAFFOLD settings:")
        log(INFO, "\t│\t├── Control variates on %d parameters", len(self.control_keys))
        log(INFO, "\t│\t└── Server step eta_g: %s", self.server_lr)
        super().summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Sample like FedAvg and add the server's control variate ``c`` to each message."""
        self._global = {k: v.numpy() for k, v in arrays.items()}
        missing = [k for k in self.control_keys if k not in self._global]
        if missing:
            raise ValueError(f"global model lacks parameters {missing[:3]}")
        if self.c is None:
            self.c = {k: np.zeros_like(self._global[k]) for k in self.control_keys}
        self._num_nodes = len(list(grid.get_node_ids()))
        messages = list(super().configure_train(server_round, arrays, config, grid))
        control = ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in self.c.items()})
        for message in messages:
            message.content[SCAFFOLD_C] = control
        return routed(messages, SCAFFOLD)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Weighted mean of the models (server step eta_g) and the update of ``c``."""
        # The replies carry two ArrayRecords, which FedAvg's own check refuses.
        valid, _ = self._check_and_log_replies(replies, True, validate=False)
        if self._global is None or self.c is None:
            raise RuntimeError("aggregate_train called before configure_train")
        valid = [m for m in valid if self._well_formed(m)]
        if not valid:
            return None, None
        contents = [m.content for m in valid]
        weights = np.array([_weight(c, self.weighted_by_key) for c in contents])
        weights = weights / weights.sum()
        new = {}
        for key, value in self._global.items():
            mean = sum(
                w * c[self.arrayrecord_key][key].numpy()
                for w, c in zip(weights, contents, strict=True)
            )
            new[key] = (value + self.server_lr * (mean - value)).astype(value.dtype)
        for key in self.control_keys:
            total = sum(
                c[SCAFFOLD_DELTA_C][key].numpy()
                for c in contents
                if key in c[SCAFFOLD_DELTA_C].keys()
            )
            step = total / max(self._num_nodes, len(contents))
            self.c[key] = (self.c[key] + step).astype(self.c[key].dtype)
        arrays = ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in new.items()})
        return arrays, self.train_metrics_aggr_fn(contents, self.weighted_by_key)

    def _well_formed(self, message: Message) -> bool:
        content = message.content
        reason = None
        if self.arrayrecord_key not in content.array_records:
            reason = f"no ArrayRecord {self.arrayrecord_key!r}"
        elif SCAFFOLD_DELTA_C not in content.array_records:
            reason = f"no ArrayRecord {SCAFFOLD_DELTA_C!r}"
        elif set(content[self.arrayrecord_key].keys()) != set(self._global or {}):
            reason = "model keys differ from the global model's"
        elif not set(content[SCAFFOLD_DELTA_C].keys()) <= set(self.control_keys):
            reason = "delta c names unknown parameters"
        elif len(content.metric_records) != 1 or self.weighted_by_key not in next(
            iter(content.metric_records.values())
        ):
            reason = f"no single MetricRecord with {self.weighted_by_key!r}"
        if reason:
            log(
                INFO,
                "SCAFFOLD drops the reply of node %s: %s",
                message.metadata.src_node_id,
                reason,
            )
        return reason is None


class LocalStrategy(FedAvg):
    """No aggregation: each client trains and keeps its own model across rounds.

    Train and evaluate messages go to the clients' ``local`` action: a client trains
    (and evaluates) the model in its ``context.state`` (the received initial model in
    round 1) and also scores it on the global held-out set (``global-*`` metrics). The
    global model is never updated, so the server's own global-set numbers stay those of
    the untrained model: read ``fed_*`` (each client's model on its held-out split,
    weighted by examples) and ``fed_global-*`` (the plain mean over clients of each
    client's model on the global set).
    """

    def summary(self) -> None:
        """Log the strategy's settings, Flower style."""
        log(INFO, "\t├──> Local training: no aggregation; clients keep their own models")
        super().summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Sample like FedAvg; the clients train their own model."""
        return routed(super().configure_train(server_round, arrays, config, grid), LOCAL)

    def configure_evaluate(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Sample like FedAvg; the clients evaluate their own model."""
        return routed(super().configure_evaluate(server_round, arrays, config, grid), LOCAL)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Only the metrics: the global model stays as it is."""
        valid, _ = self._check_and_log_replies(replies, is_train=True)
        if not valid:
            return None, None
        contents = [m.content for m in valid]
        return None, self.train_metrics_aggr_fn(contents, self.weighted_by_key)

    def aggregate_evaluate(
        self, server_round: int, replies: Iterable[Message]
    ) -> MetricRecord | None:
        """Example-weighted local metrics; ``global-*`` as the plain mean over clients."""
        valid, _ = self._check_and_log_replies(replies, is_train=False)
        if not valid:
            return None
        contents = [m.content for m in valid]
        metrics = self.evaluate_metrics_aggr_fn(contents, self.weighted_by_key)
        records = [next(iter(c.metric_records.values())) for c in contents]
        for key in list(metrics.keys()):
            if key.startswith(GLOBAL_PREFIX):
                metrics[key] = float(np.mean([float(r[key]) for r in records]))
        return metrics


class CentralizedStrategy(FedAvg):
    """The oracle: one model trained on the union of all clients' data, no aggregation.

    Each round one node is asked, through the clients' ``centralized`` action, to train the
    global model for ``union-steps = local-steps x sampled clients`` steps (the
    federation's total number of gradient steps) on batches drawn from the union of every
    partition's training split; in simulation every node can build every partition's data.
    Its reply becomes the next model. No privacy; every node still evaluates the model on
    its held-out split.

    The trainer is the sampled node that comes first in the grid's order, which the
    ServerApp makes partition order (:class:`umeda_flwr.sampling.PartitionOrderedGrid`).
    The trainer's batches are drawn from a stream of its partition ID, so the lowest *node
    ID*, which the SuperLink draws anew each run, made two runs of one config train on
    different batches (measured: 252.9 and 258.0 mm MPJPE, seed 0 of the benchmark).
    """

    def __init__(self, *, local_steps: int, **fedavg_kwargs: Any) -> None:
        super().__init__(**fedavg_kwargs)
        if local_steps < 1:
            raise ValueError(f"local_steps must be >= 1, got {local_steps}")
        self.local_steps = local_steps

    def summary(self) -> None:
        """Log the strategy's settings, Flower style."""
        log(INFO, "\t├──> Centralized oracle: one node trains on the union of all clients' data")
        log(INFO, "\t│\t└── Steps per round: %d x sampled clients", self.local_steps)
        super().summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Ask one node to train on the union of every partition's training split."""
        sampled = max(int(len(list(grid.get_node_ids())) * self.fraction_train), 1)
        steps = self.local_steps * max(sampled, self.min_train_nodes)
        config[UNION_STEPS] = steps
        messages = list(super().configure_train(server_round, arrays, config, grid))
        if not messages:
            return []
        log(INFO, "configure_train: centralized, %d steps on the union of the data", steps)
        place = {node: i for i, node in enumerate(grid.get_node_ids())}
        first = min(messages, key=lambda m: place.get(m.metadata.dst_node_id, len(place)))
        return routed([first], CENTRALIZED)


__all__ = [
    "CentralizedStrategy",
    "FedAdamSameDtypes",
    "FedAvgMSameDtypes",
    "FedYogiSameDtypes",
    "LocalStrategy",
    "SameDtypes",
    "ScaffoldStrategy",
    "routed",
]
