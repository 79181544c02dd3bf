"""A strategy that wraps another, the way Flower's ``DifferentialPrivacy*`` wrappers do.

:class:`~strategies.private_sum.PrivateSum` and :class:`~strategies.upload.CompactUpload`
change what reaches the inner strategy's ``aggregate_train``; everything they do not
override (evaluation, record keys, sampling fractions, ``state_dict()``) is the inner
strategy's.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy


class StrategyWrapper(Strategy):
    """Delegates to ``strategy`` whatever a subclass does not override."""

    def __init__(self, strategy: Strategy) -> None:
        super().__init__()
        self.strategy = strategy

    def __getattr__(self, name: str) -> Any:
        # Record keys, sampling fractions and state_dict() are the inner strategy's.
        if name == "strategy":
            raise AttributeError(name)
        return getattr(self.strategy, name)

    @property
    def arrayrecord_key(self) -> str:
        """The reply record that holds the model (the inner strategy's)."""
        return getattr(self.strategy, "arrayrecord_key", "arrays")

    @property
    def weighted_by_key(self) -> str:
        """The metric the inner strategy weighs replies by."""
        return getattr(self.strategy, "weighted_by_key", "num-examples")

    def summary(self) -> None:
        """The inner strategy's summary."""
        self.strategy.summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's train messages."""
        return self.strategy.configure_train(server_round, arrays, config, grid)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The inner strategy's aggregate."""
        return self.strategy.aggregate_train(server_round, replies)

    def configure_evaluate(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's evaluation, unchanged."""
        return self.strategy.configure_evaluate(server_round, arrays, config, grid)

    def aggregate_evaluate(
        self, server_round: int, replies: Iterable[Message]
    ) -> MetricRecord | None:
        """The inner strategy's evaluation, unchanged."""
        return self.strategy.aggregate_evaluate(server_round, replies)


__all__ = ["StrategyWrapper"]
