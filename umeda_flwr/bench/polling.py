"""The simulation engine's poll of every node, Flower's ``get_message_ins`` against ours.

A real ``InMemoryLinkState``, set up the way ``flwr.simulation.run_simulation`` sets it up
(nodes registered, a run pre-registered with its primary task), holds one round's messages
for ``--messages`` of ``--nodes`` nodes. One sweep is what the engine's
``add_messages_to_queue`` thread does ten times a second: ``get_message_ins(node, limit=1)``
for every node. The two methods alternate sweep by sweep over fresh copies of the same
state; the ratio of their median times is the result (``umeda bench polling``).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from flwr.app import Message, RecordDict
from flwr.common.constant import RUN_ID_NUM_BYTES, SUPERLINK_NODE_ID, TASK_ID_NUM_BYTES
from flwr.proto.task_pb2 import Task  # pylint: disable=E0611
from flwr.server.superlink.fleet.vce.vce_api import _register_nodes
from flwr.server.superlink.linkstate import LinkStateFactory
from flwr.server.superlink.linkstate.in_memory_linkstate import InMemoryLinkState, RunRecord
from flwr.server.superlink.linkstate.utils import generate_rand_int_from_bytes
from flwr.supercore.constant import FLWR_IN_MEMORY_DB_NAME, NOOP_FEDERATION_ID
from flwr.supercore.object_store import ObjectStoreFactory
from flwr.supercore.run import Run
from flwr.supercore.task_identity import TaskIdentity
from flwr.superlink.federation import NoOpFederationManager

from umeda_flwr import polling


def make_state(nodes: int, messages: int) -> tuple[InMemoryLinkState, list[int]]:
    """A state with ``nodes`` nodes and one undelivered message for each of the first."""
    factory = LinkStateFactory(
        FLWR_IN_MEMORY_DB_NAME, NoOpFederationManager(), ObjectStoreFactory()
    )
    node_ids = list(_register_nodes(nodes, factory))
    state = factory.state()
    run = Run.create_empty(run_id=generate_rand_int_from_bytes(RUN_ID_NUM_BYTES))
    run.primary_task_id = generate_rand_int_from_bytes(TASK_ID_NUM_BYTES)
    run.federation_id = NOOP_FEDERATION_ID
    state.run_ids[run.run_id] = RunRecord(run=run)
    state.task_store[run.primary_task_id] = Task(task_id=run.primary_task_id, run_id=run.run_id)
    # Messages take their run and source from the task identity (as run_simulation sets it).
    TaskIdentity.task_id = run.primary_task_id
    TaskIdentity.run_id = run.run_id
    TaskIdentity.node_id = SUPERLINK_NODE_ID
    for node_id in node_ids[:messages]:
        message = Message(RecordDict(), dst_node_id=node_id, message_type="train")
        message.metadata.__dict__["_message_id"] = f"{node_id:x}"
        if state.store_message_ins(message) is None:
            raise RuntimeError("the state refused the benchmark's message")
    return state, node_ids


def sweep(method, state: InMemoryLinkState, node_ids: list[int]) -> tuple[float, int]:
    """Seconds for one poll of every node, and the messages it returned."""
    start = time.perf_counter()
    found = sum(len(method(state, node_id=node_id, limit=1)) for node_id in node_ids)
    return time.perf_counter() - start, found


def run(*, nodes: int = 1000, messages: int = 100, repeats: int = 5) -> dict[str, Any]:
    """Median seconds a sweep for Flower's method and ours, interleaved, and their ratio."""
    if nodes < 1 or not 0 <= messages <= nodes or repeats < 1:
        raise ValueError(
            f"need nodes >= 1, 0 <= messages <= nodes, repeats >= 1; got {nodes}, {messages},"
            f" {repeats}"
        )
    methods = {"flower": polling.ORIGINAL, "umeda": polling.get_message_ins}
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(repeats):
        for name, method in methods.items():
            state, node_ids = make_state(nodes, messages)
            # The first sweep delivers the messages; later ones find them delivered, as the
            # engine's sweeps do until the replies are in.
            first, found = sweep(method, state, node_ids)
            if found != messages:
                raise RuntimeError(f"{name} delivered {found} of {messages} messages")
            again, found = sweep(method, state, node_ids)
            if found:
                raise RuntimeError(f"{name} delivered {found} messages twice")
            times[name].append((first + again) / 2)
    flower, umeda = (statistics.median(times[name]) for name in methods)
    return {
        "config": {"nodes": nodes, "messages": messages, "repeats": repeats},
        "flower_sweep_ms": 1000 * flower,
        "umeda_sweep_ms": 1000 * umeda,
        "ratio": flower / umeda,
    }
