"""Byzantine-robust aggregation (``aggregation.robust``), with the math of Flower's strategies.

Flower's ``FedTrimmedAvg``, ``FedMedian``, ``Krum``, ``MultiKrum`` and ``Bulyan`` aggregate
whole replies. UMEDA averages each key over the clients that trained it and runs Diff-GNO
on the kernels' spectral states, so :class:`Robust` applies the same functions
(``trim_mean``, ``np.median``, ``select_multikrum``, ``aggregate_n_closest_weights``) to
a stack of client vectors instead: a group of keys (``umeda_flwr.aggregation.robust_average``)
or the kernel states (``aggregate_kernels``). :class:`RobustReplies` does it for the stock
strategies (FedAvg, FedProx, FedAdam): it hands them one reply holding the robust
aggregate, so their own update rule (a plain copy, a proximal client term, Adam's server
step) applies to it.

What each rule tolerates, with ``f = aggregation.hostile`` hostile clients out of ``n``:

- ``trimmed-mean``: drops the ``aggregation.trim`` share of the values at each end of every
  coordinate (Flower's ``FedTrimmedAvg``, beta); up to that share of hostile clients.
- ``median``: the coordinate-wise median (``FedMedian``); fewer than half.
- ``krum``: the one client whose update is closest to its ``n - f - 2`` nearest (``Krum``);
  needs ``n >= 2f + 3``.
- ``multi-krum``: the weighted mean of the ``n - f`` best Krum scores (``MultiKrum``).
- ``bulyan``: Multi-Krum picks ``n - 2f``, then each coordinate averages the ``n - 4f`` values
  closest to their median (``Bulyan``); needs ``n >= 4f + 3``.

A group with fewer clients than its rule needs falls back to the coordinate-wise median
(logged once per round). Every rule costs more than the mean: the median and trimmed mean
sort each coordinate (``n log n``), Krum's distances are ``n^2 D``. None is a function of
the mean update, so none can follow noise on the sum (``privacy.mechanism`` ``central`` or
``distributed``; the config refuses it).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from logging import INFO, WARNING

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy
from flwr.serverapp.strategy.bulyan import aggregate_n_closest_weights
from flwr.serverapp.strategy.fedtrimmedavg import trim_mean
from flwr.serverapp.strategy.multikrum import select_multikrum
from flwr.serverapp.strategy.strategy_utils import aggregate_metricrecords

from strategies.wrapper import StrategyWrapper
from umeda_flwr.aggregation import array_values, robust_average
from umeda_flwr.config import ROBUST_RULES
from umeda_flwr.messages import TRAINED_RECORD


@dataclass
class Robust:
    """One robust rule, callable on ``(n, D)`` client vectors (see the module docstring)."""

    rule: str
    hostile: int = 1
    trim: float = 0.2
    #: Group sizes that fell back to the median since the last :meth:`report`.
    fallbacks: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.rule not in ROBUST_RULES or self.rule == "none":
            raise ValueError(f"rule must be one of {ROBUST_RULES[1:]}, got {self.rule!r}")
        if self.hostile < 0:
            raise ValueError(f"hostile must be >= 0, got {self.hostile}")
        if not 0.0 <= self.trim < 0.5:
            raise ValueError(f"trim must be in [0, 0.5), got {self.trim}")

    def __str__(self) -> str:
        extra = f", trim {self.trim:g}" if self.rule == "trimmed-mean" else ""
        return f"{self.rule} (hostile clients tolerated: {self.hostile}{extra})"

    def needs(self) -> int:
        """The fewest clients the rule works with."""
        f = self.hostile
        return {"krum": 2 * f + 3, "multi-krum": 2 * f + 3, "bulyan": 4 * f + 3}.get(self.rule, 1)

    def __call__(self, stack: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The robust aggregate ``(D,)`` of the rows of ``stack``."""
        n, f = len(stack), self.hostile
        if n < self.needs():
            self.fallbacks.add(n)
            return np.median(stack, axis=0)
        if self.rule == "median":
            return np.median(stack, axis=0)
        if self.rule == "trimmed-mean":
            return np.asarray(trim_mean(stack, self.trim))
        if self.rule == "bulyan":
            chosen = stack[self._multikrum(stack, n - 2 * f)]
            (out,) = aggregate_n_closest_weights(
                [np.median(chosen, axis=0)], [[row] for row in chosen], len(chosen) - 2 * f
            )
            return np.asarray(out)
        idx = self._multikrum(stack, 1 if self.rule == "krum" else n - f)
        w = weights[idx] / weights[idx].sum()
        return w @ stack[idx]

    def keep(self, stack: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The rows the rule trusts: Krum's choice, else the ``n - 2f`` closest to its aggregate."""
        n, f = len(stack), self.hostile
        if self.rule in ("krum", "multi-krum", "bulyan") and n >= self.needs():
            count = {"krum": 1, "multi-krum": n - f, "bulyan": n - 2 * f}[self.rule]
            return np.sort(self._multikrum(stack, count))
        centre = self(stack, weights)
        closest = np.argsort(np.linalg.norm(stack - centre, axis=1), kind="stable")
        return np.sort(closest[: max(n - 2 * f, 1)])

    def report(self, server_round: int) -> None:
        """Log (once) the group sizes that were too small for the rule this round."""
        if self.fallbacks:
            log(
                WARNING,
                "Round %d: aggregation.robust=%r needs at least %d clients; groups of %s took "
                "the coordinate-wise median instead",
                server_round,
                self.rule,
                self.needs(),
                sorted(self.fallbacks),
            )
            self.fallbacks.clear()

    def _multikrum(self, stack: np.ndarray, count: int) -> np.ndarray:
        """Indices of the ``count`` best Krum scores, by Flower's ``select_multikrum``."""
        contents = [RecordDict({"arrays": ArrayRecord({"v": Array(row)})}) for row in stack]
        chosen = select_multikrum(contents, self.hostile, count)
        return np.array([next(i for i, c in enumerate(contents) if c is x) for x in chosen])


class RobustReplies(StrategyWrapper):
    """A stock strategy fed one reply holding the robust aggregate of the valid replies.

    Each key is aggregated over the replies that trained it (their ``trained`` record; all
    keys if a reply has none); the metrics are the replies' weighted mean, as Flower's.
    """

    def __init__(self, strategy: Strategy, *, robust: Robust) -> None:
        super().__init__(strategy)
        self.robust = robust
        self._global: dict[str, np.ndarray] | None = None

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's messages; the global model is kept for untrained keys."""
        self._global = {k: array_values(v) for k, v in arrays.items()}
        return self.strategy.configure_train(server_round, arrays, config, grid)

    def summary(self) -> None:
        """Log the rule, then the inner strategy's summary."""
        log(INFO, "\t├──> Robust aggregation: %s", self.robust)
        self.strategy.summary()

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The inner strategy's aggregate of one reply: the robust aggregate of all."""
        replies = [r for r in replies if r.has_content()]
        if not replies:
            return self.strategy.aggregate_train(server_round, replies)
        key = self.arrayrecord_key
        states = [{k: array_values(v) for k, v in r.content[key].items()} for r in replies]
        trained = [_trained(r, s) for r, s in zip(replies, states, strict=True)]
        weights = [_weight(r, self.weighted_by_key) for r in replies]
        reference = states[0] if self._global is None else self._global
        merged = robust_average(reference, states, trained, weights, self.robust)
        self.robust.report(server_round)
        metrics = aggregate_metricrecords([r.content for r in replies], self.weighted_by_key)
        metrics[self.weighted_by_key] = float(sum(weights))
        content = RecordDict(
            {
                key: ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in merged.items()}),
                "metrics": metrics,
            }
        )
        return self.strategy.aggregate_train(
            server_round, [Message(metadata=replies[0].metadata, content=content)]
        )


def _trained(reply: Message, state: dict[str, np.ndarray]) -> set[str]:
    if TRAINED_RECORD in reply.content.config_records:
        return {str(k) for k in reply.content.config_records[TRAINED_RECORD]["keys"]}
    return set(state)


def _weight(reply: Message, key: str) -> float:
    return float(next(iter(reply.content.metric_records.values()))[key])


__all__ = ["Robust", "RobustReplies"]
