"""Reproducible client sampling under partial participation.

Flower's strategies sample ``fraction-train`` of the nodes with the module-level
``random.sample`` over ``grid.get_node_ids()``, and the SuperLink gives nodes random IDs
on every run. Two runs with the same seed therefore train different clients. Two pieces
make the draw a function of the run config alone, for Flower's strategies and a user's:

- :class:`PartitionOrderedGrid` lists node IDs in the order of the nodes' partition IDs,
  which :func:`query_partitions` asks every node for once, before round 1.
- the run's wrapper strategy (:class:`strategies.run.RunStrategy`) reseeds ``random`` from
  :func:`sampling_seed` ``(seed, phase, server_round)`` just before each
  ``configure_train`` / ``configure_evaluate``. The draw of round ``t`` depends on nothing
  before it, so a resumed run samples as the uninterrupted one would.

Flower's sampler takes no generator, so reseeding the module-level one is the only hook;
nothing else in the ServerApp draws from it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from logging import INFO, WARNING

from flwr.app import ConfigRecord, Message, MessageType, RecordDict
from flwr.common import log
from flwr.serverapp import Grid

from umeda_flwr.grid import GridProxy
from umeda_flwr.messages import PARTITION_RECORD, QUERY_GROUP


def partition_query_reply(msg: Message, partition_id: int, num_partitions: int) -> Message:
    """A node's answer to :func:`query_partitions` (used by the ClientApp)."""
    info = ConfigRecord({"partition-id": partition_id, "num-partitions": num_partitions})
    return Message(content=RecordDict({PARTITION_RECORD: info}), reply_to=msg)


def query_partitions(grid: Grid, *, timeout: float = 120.0) -> dict[int, int]:
    """Ask every connected node for its partition ID; ``{node_id: partition_id}``.

    Nodes that answer with an error, answer without a partition, or do not answer within
    ``timeout`` seconds are left out (with one warning naming how many).
    """
    nodes = sorted(grid.get_node_ids())
    content = RecordDict({"config": ConfigRecord()})
    messages = [grid.create_message(content, MessageType.QUERY, n, QUERY_GROUP) for n in nodes]
    out: dict[int, int] = {}
    for reply in grid.send_and_receive(messages, timeout=timeout):
        if reply.has_error() or PARTITION_RECORD not in reply.content.config_records:
            continue
        out[reply.metadata.src_node_id] = int(
            reply.content.config_records[PARTITION_RECORD]["partition-id"]
        )
    silent = len(nodes) - len(out)
    if silent:
        log(
            WARNING,
            "%d of %d nodes reported no partition ID: a dropped reply of theirs is named by "
            "node ID only, and their place in a sampled round is by node ID, which is not "
            "reproducible across runs",
            silent,
            len(nodes),
        )
    else:
        log(INFO, "Partitions: all %d nodes ordered by partition ID", len(nodes))
    return out


class PartitionOrderedGrid(GridProxy):
    """``get_node_ids()`` in partition order; nodes of unknown partition last, by node ID."""

    def __init__(self, grid: Grid, partitions: Mapping[int, int]) -> None:
        super().__init__(grid)
        self.partitions = dict(partitions)

    def get_node_ids(self) -> Iterable[int]:  # noqa: D102
        return sorted(self._grid.get_node_ids(), key=self._place)

    def _place(self, node_id: int) -> tuple[int, int]:
        if node_id in self.partitions:
            return (0, self.partitions[node_id])
        return (1, node_id)


def sampling_seed(seed: int, phase: str, server_round: int) -> str:
    """The seed of ``random`` for one phase (``train``/``evaluate``) of one round."""
    return f"umeda-sampling/{seed}/{phase}/{server_round}"
