"""What a round costs, observed from outside any strategy.

:class:`MeteredGrid` wraps Flower's Grid and counts the bytes of every message sent
to and received from nodes; :class:`RoundLog` keeps what the run's wrapper strategy
(:class:`strategies.run.RunStrategy`) observes around the inner strategy's aggregation. Neither
changes what the strategy does, so a user's own strategy is measured exactly like ours.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flwr.app import Message, MetricRecord, RecordDict
from flwr.serverapp import Grid

from umeda_flwr.grid import GridProxy


def process_rss_mb() -> float:
    """Resident memory of the calling process in MB (Linux: now; elsewhere: its peak)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KB on Linux, B on macOS
        return peak / (1e6 if sys.platform == "darwin" else 1e3)


def folder_mb(folder: Path) -> float:
    """Bytes of every file under ``folder``, in MB (0 if it does not exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0.0
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def content_bytes(content: RecordDict) -> int:
    """Payload bytes of a message's records (arrays, metrics, configs)."""
    return sum(record.count_bytes() for record in content.values())


@dataclass
class RoundLog:
    """Observations of the round in flight; :meth:`flush` hands them over and resets."""

    bytes_up: int = 0
    bytes_down: int = 0
    aggregate_s: float = 0.0
    train: dict[str, Any] = field(default_factory=dict)
    federated: dict[str, Any] = field(default_factory=dict)
    clients: list[dict[str, Any]] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    #: The run's privacy tally after this round (strategies/run.py), under DP.
    privacy: dict[str, Any] | None = None

    def flush(self) -> dict[str, Any]:
        """Hand over the round's observations as a flat dict and start a new round."""
        spent = [c["epsilon"] for c in self.clients if c["phase"] == "train" and "epsilon" in c]
        # The server's tally covers every client that released in the run; without one, the
        # worst epsilon the round's repliers report.
        privacy = self.privacy or {"epsilon": max(spent) if spent else None}
        out = {
            **privacy,
            "bytes_up": self.bytes_up,
            "bytes_down": self.bytes_down,
            "aggregate_s": self.aggregate_s,
            "train_loss": self.train.get("train-loss"),
            **{f"fed_{k}": v for k, v in self.federated.items()},
            "clients": self.clients,
            "failures": self.failures,
        }
        vars(self).update(vars(RoundLog()))
        return out

    def record_train(self, replies: Iterable[Message], metrics: MetricRecord | None) -> None:
        """Keep the aggregated train metrics and every replying client's entry."""
        self.train = dict(metrics or {})
        self._record(replies, "train")

    def record_evaluate(self, replies: Iterable[Message], metrics: MetricRecord | None) -> None:
        """Keep the aggregated evaluate metrics (``fed_*``) and every client's entry."""
        self.federated = {k: v for k, v in dict(metrics or {}).items() if k != "loss"}
        self._record(replies, "evaluate")

    def _record(self, replies: Iterable[Message], phase: str) -> None:
        for m in replies:
            if m.has_error():
                self.failures.append(_failure(m))
            elif m.has_content():
                self.clients.append(_client_entry(m, phase))


class MeteredGrid(GridProxy):
    """A Grid that counts bytes down (server to nodes) and up (replies) into a RoundLog."""

    def __init__(self, grid: Grid, log: RoundLog) -> None:
        super().__init__(grid)
        self._log = log

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:  # noqa: D102
        messages = list(messages)
        self._count_down(messages)
        return self._grid.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:  # noqa: D102
        replies = list(self._grid.pull_messages(message_ids))
        self._count_up(replies)
        return replies

    def send_and_receive(  # noqa: D102
        self, messages: Iterable[Message], *, timeout: float | None = None
    ) -> Iterable[Message]:
        messages = list(messages)
        self._count_down(messages)
        replies = list(self._grid.send_and_receive(messages, timeout=timeout))
        self._count_up(replies)
        return replies

    def _count_down(self, messages: list[Message]) -> None:
        self._log.bytes_down += sum(content_bytes(m.content) for m in messages)

    def _count_up(self, replies: list[Message]) -> None:
        self._log.bytes_up += sum(content_bytes(m.content) for m in replies if m.has_content())


def _client_entry(message: Message, phase: str) -> dict[str, Any]:
    entry: dict[str, Any] = {"phase": phase, "node_id": message.metadata.src_node_id}
    for record in message.content.config_records.values():
        entry.update({k: v for k, v in record.items() if k != "keys"})
    for record in message.content.metric_records.values():
        entry.update(dict(record))
    return entry


def _failure(message: Message) -> str:
    return f"node {message.metadata.src_node_id}: {message.error.reason}"
