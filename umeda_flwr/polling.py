"""Flower 1.42's simulation engine finds a node's messages by scanning every stored message.

The engine's ``add_messages_to_queue`` thread (``flwr.server.superlink.fleet.vce.vce_api``)
asks the in-memory LinkState for each node's next message, for every node, ten times a
second. ``InMemoryLinkState.get_message_ins`` answers each question by walking all stored
messages and validating each one (expiry, federation membership) before it looks at the
destination. With 1000 nodes and the 100 messages of a round in the store that is 100,000
validations per sweep: the thread keeps a core busy and holds the state's lock and the GIL
against the ServerApp and the threads that feed the Ray actors. On the population
benchmark (``conf/privacy-scale.toml``) it cost about a third of every round
(docs/architecture.md has the measurement).

:func:`install` replaces that method with one that returns the same messages: it keeps an
index from destination node to message ids, rebuilt whenever the store changed (any
insertion changes the last key, any deletion without insertion the length), and validates
only the messages addressed to the node asked about, in store order, as Flower does. The
one difference is when an expired message of *another* node is deleted: when that node is
next asked about instead of now; the engine asks about every node in each sweep.

The replacement is installed only over the exact function it was written against
(:data:`EXPECTED_SOURCE_SHA256`); any other Flower keeps its own method, and a log line
says so.
"""

from __future__ import annotations

import hashlib
import inspect
from logging import DEBUG
from typing import Any

from flwr.common import log
from flwr.server.superlink.linkstate.in_memory_linkstate import InMemoryLinkState
from flwr.supercore.date import now

#: sha256 of ``inspect.getsource(InMemoryLinkState.get_message_ins)`` in flwr 1.42.0.
EXPECTED_SOURCE_SHA256 = "6547c8dcbc62e12f5b2aa5c69f4de8c7c7072c10d6c0876512cf37197d941056"

ORIGINAL = InMemoryLinkState.get_message_ins


def _index(state: Any) -> dict[int, list[str]]:
    """Message ids by destination node, in store order; rebuilt when the store changed."""
    store = state.message_ins_store
    stamp = (id(store), len(store), next(reversed(store), None))
    cached = state.__dict__.get("_umeda_dst_index")
    if cached is not None and cached[0] == stamp:
        return cached[1]
    index: dict[int, list[str]] = {}
    for msg_id, message in store.items():
        index.setdefault(message.metadata.dst_node_id, []).append(msg_id)
    state.__dict__["_umeda_dst_index"] = (stamp, index)
    return index


def get_message_ins(
    self: Any, node_id: int, limit: int | None, *, run_id: int | None = None
) -> list[Any]:
    """``InMemoryLinkState.get_message_ins``, looking only at ``node_id``'s messages."""
    if limit is not None and limit < 1:
        raise AssertionError("`limit` must be >= 1")
    found: list[Any] = []
    with self.lock:
        for msg_id in list(_index(self).get(node_id, ())):
            self._check_stored_messages({msg_id})
            message = self.message_ins_store.get(msg_id)
            if (
                message is not None
                and message.metadata.dst_node_id == node_id
                and (run_id is None or message.metadata.run_id == run_id)
                and message.metadata.delivered_at == ""
            ):
                found.append(message)
            if limit and len(found) == limit:
                break
    # Flower marks them delivered outside the lock too, with the same clock.
    delivered_at = now().isoformat()
    for message in found:
        message.metadata.delivered_at = delivered_at
    return found


def source_sha256() -> str:
    """The sha256 of the installed Flower's original ``get_message_ins`` source."""
    return hashlib.sha256(inspect.getsource(ORIGINAL).encode()).hexdigest()


def install() -> bool:
    """Use :func:`get_message_ins` in this process if Flower's is the one it replaces."""
    if InMemoryLinkState.get_message_ins is get_message_ins:
        return True
    if source_sha256() != EXPECTED_SOURCE_SHA256:
        log(DEBUG, "Flower's InMemoryLinkState.get_message_ins changed; polling left as is")
        return False
    InMemoryLinkState.get_message_ins = get_message_ins  # type: ignore[method-assign]
    return True
