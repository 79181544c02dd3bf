"""Reproducible client sampling: partition-ordered node IDs and per-round seeding."""

import numpy as np
import pytest
from flwr.app import (
    Array,
    ArrayRecord,
    ConfigRecord,
    Context,
    Message,
    MessageType,
    RecordDict,
)
from flwr.serverapp.strategy import FedAvg

from clients import client_app
from strategies.run import RunStrategy
from tests.support import LocalGrid
from umeda_flwr.messages import PARTITION_RECORD
from umeda_flwr.sampling import PartitionOrderedGrid, query_partitions

pytestmark = pytest.mark.usefixtures("task_identity")
ARRAYS = ArrayRecord({"w": Array(np.zeros(2, dtype=np.float32))})


def _grid(num_nodes, id_seed, *, silent=(), broken=()):
    """Nodes with random IDs (as the SuperLink gives them) running the real ClientApp;
    partitions in ``broken`` answer the query with an error, those in ``silent`` not at all."""
    ids = np.random.default_rng(id_seed).choice(2**62, size=num_nodes, replace=False)

    def client(msg, context):
        partition = int(context.node_config["partition-id"])
        if partition in silent:
            return None
        if partition in broken:
            raise RuntimeError("no query handler")
        return client_app.app(msg, context)

    return LocalGrid({}, num_nodes, client, node_ids=[int(n) for n in ids])


def _sampled(grid, strategy, rounds):
    """Partitions each round's configure_train sends to."""
    ordered = PartitionOrderedGrid(grid, query_partitions(grid))
    out = []
    for server_round in rounds:
        messages = strategy.configure_train(server_round, ARRAYS, ConfigRecord(), ordered)
        out.append(sorted(grid.partition(m.metadata.dst_node_id) for m in messages))
    return out


def _strategy(seed):
    inner = FedAvg(fraction_train=0.25, min_available_nodes=1)
    return RunStrategy(inner, num_rounds=10, seed=seed)


def test_same_seed_trains_the_same_partitions_whatever_the_node_ids():
    # Prepare: the same 12 partitions behind two different sets of random node IDs.
    a, b = _grid(12, id_seed=1), _grid(12, id_seed=2)
    # Execute
    first = _sampled(a, _strategy(seed=7), range(1, 6))
    second = _sampled(b, _strategy(seed=7), range(1, 6))
    other_seed = _sampled(a, _strategy(seed=8), range(1, 6))
    # Assert: 3 of 12 per round, the same ones for the same seed, new ones each round.
    assert all(len(s) == 3 for s in first)
    assert first == second
    assert len({tuple(s) for s in first}) > 1
    assert other_seed != first


def test_node_ids_alone_would_not_reproduce_the_draw():
    # The seeding is not enough by itself: unordered random node IDs change the draw.
    a, b = _grid(12, id_seed=1), _grid(12, id_seed=2)
    draws = []
    for grid in (a, b):
        strategy = _strategy(seed=7)
        messages = strategy.configure_train(1, ARRAYS, ConfigRecord(), grid)
        draws.append(sorted(grid.partition(m.metadata.dst_node_id) for m in messages))
    assert draws[0] != draws[1]


def test_a_round_samples_the_same_without_the_rounds_before_it():
    # A resumed run starts at round t with a fresh strategy: it must draw what round t drew.
    grid = _grid(12, id_seed=3)
    full = _sampled(grid, _strategy(seed=0), range(1, 5))
    resumed = _sampled(grid, _strategy(seed=0), range(3, 5))
    assert resumed == full[2:]


def test_nodes_without_a_partition_come_last_by_node_id():
    # Prepare: partition 4's ClientApp fails the query, partition 9 does not answer.
    grid = _grid(12, id_seed=4, broken={4}, silent={9})
    # Execute
    known = query_partitions(grid, timeout=1)
    order = list(PartitionOrderedGrid(grid, known).get_node_ids())
    # Assert
    assert sorted(known.values()) == [p for p in range(12) if p not in (4, 9)]
    by_partition = {grid.partition(n): n for n in grid.get_node_ids()}
    assert order[:10] == [by_partition[p] for p in range(12) if p not in (4, 9)]
    assert order[10:] == sorted([by_partition[4], by_partition[9]])


def _query(node_config):
    msg = Message(RecordDict({"config": ConfigRecord()}), 5, MessageType.QUERY)
    msg.metadata.__dict__["_message_id"] = "q"
    context = Context(
        run_id=1, node_id=5, node_config=node_config, state=RecordDict(), run_config={}
    )
    return client_app.report_partition(msg, context)


def test_client_reports_its_partition_or_says_what_is_missing():
    reply = _query({"partition-id": 3, "num-partitions": 12})
    assert dict(reply.content.config_records[PARTITION_RECORD]) == {
        "partition-id": 3,
        "num-partitions": 12,
    }
    broken = _query({})
    assert broken.has_error()
    assert "partition-id" in broken.error.reason


def test_clients_evaluate_every_k_rounds_and_in_the_last():
    grid = _grid(3, id_seed=0)
    strategy = RunStrategy(FedAvg(min_available_nodes=1), num_rounds=7, evaluate_every=3)
    sent = [
        len(list(strategy.configure_evaluate(r, ARRAYS, ConfigRecord(), grid))) for r in range(1, 8)
    ]
    assert sent == [0, 0, 3, 0, 0, 3, 3]
    # A round without evaluate messages aggregates nothing and says nothing.
    assert strategy.aggregate_evaluate(1, []) is None


def test_evaluate_every_one_evaluates_every_round_and_zero_is_refused():
    grid = _grid(3, id_seed=0)
    strategy = RunStrategy(FedAvg(min_available_nodes=1), num_rounds=4)
    sent = [
        len(list(strategy.configure_evaluate(r, ARRAYS, ConfigRecord(), grid))) for r in range(1, 5)
    ]
    assert sent == [3, 3, 3, 3]
    with pytest.raises(ValueError, match="evaluate_every"):
        RunStrategy(FedAvg(), num_rounds=4, evaluate_every=0)
