"""A Grid that forwards everything to another Grid: the base of the ServerApp's wrappers.

Flower's strategies talk to the nodes only through the Grid, so behaviour around every
message (metering, node order, how often replies are polled) can be added without touching
any strategy, user ones included. A subclass overrides what it changes and inherits the
forwarding.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

from flwr.app import Message, RecordDict
from flwr.serverapp import Grid


class GridProxy(Grid):
    """Forwards every Grid call to ``grid``."""

    def __init__(self, grid: Grid) -> None:
        self._grid = grid

    def set_run(self, run: Any) -> None:  # noqa: D102
        self._grid.set_run(run)

    @property
    def run(self) -> Any:  # noqa: D102
        return self._grid.run

    def create_message(  # noqa: D102
        self,
        content: RecordDict,
        message_type: str,
        dst_node_id: int,
        group_id: str,
        ttl: float | None = None,
    ) -> Message:
        return self._grid.create_message(content, message_type, dst_node_id, group_id, ttl)

    def get_node_ids(self) -> Iterable[int]:  # noqa: D102
        return self._grid.get_node_ids()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:  # noqa: D102
        return self._grid.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:  # noqa: D102
        return self._grid.pull_messages(message_ids)

    def send_and_receive(  # noqa: D102
        self, messages: Iterable[Message], *, timeout: float | None = None
    ) -> Iterable[Message]:
        return self._grid.send_and_receive(messages, timeout=timeout)


# Seconds between two pulls while replies are outstanding (PromptGrid).
POLL_INTERVAL_S = 0.2


class PromptGrid(GridProxy):
    """``send_and_receive`` that pulls every ``interval`` seconds instead of Flower's 3.

    Flower's HTTP grid (the one a ServerApp gets from a SuperLink, in simulation and in
    deployment) sleeps 3 s between two pulls, so every exchange ends on average 1.5 s and at
    worst 3 s after its last reply came in: the Quickstart has 25 exchanges (the partition
    query, 20 training and 4 evaluation rounds), so about 35 s of its run went to waiting.
    One pull that finds nothing new is one small request to the SuperLink. The replies are
    returned in the order of the messages they answer (the strategies sort them anyway:
    strategies/validation.py); with ``timeout`` the replies in by then are returned, as
    Flower's grid does.
    """

    def __init__(
        self,
        grid: Grid,
        *,
        interval: float = POLL_INTERVAL_S,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not interval > 0:
            raise ValueError(f"poll interval must be > 0 s; got {interval!r}")
        super().__init__(grid)
        self._interval = float(interval)
        self._sleep = sleep
        self._clock = clock

    def send_and_receive(  # noqa: D102
        self, messages: Iterable[Message], *, timeout: float | None = None
    ) -> Iterable[Message]:
        sent = list(self._grid.push_messages(messages))
        del messages  # as Flower's grid: this frame holds no message while it waits
        deadline = None if timeout is None else self._clock() + timeout
        pending, replies = set(sent), {}
        while pending:
            for reply in self._grid.pull_messages(sorted(pending)):
                answered = reply.metadata.reply_to_message_id
                if answered in pending:
                    pending.discard(answered)
                    replies[answered] = reply
            if not pending:
                break
            wait = self._interval
            if deadline is not None:
                wait = min(wait, deadline - self._clock())
                if wait <= 0:
                    break
            self._sleep(wait)
        return [replies[i] for i in sent if i in replies]
