"""The simulation engine's message poll: ours returns what Flower's returns, faster."""

import json
import threading
from dataclasses import dataclass

import numpy as np
from flwr.server.superlink.linkstate.in_memory_linkstate import InMemoryLinkState
from typer.testing import CliRunner

from umeda_flwr import polling
from umeda_flwr.bench.polling import make_state
from umeda_flwr.cli import app


@dataclass
class _Metadata:
    dst_node_id: int
    run_id: int
    delivered_at: str = ""
    expired: bool = False


@dataclass
class _Message:
    metadata: _Metadata


class _State:
    """What both methods touch: the lock, the store, and the check that drops expired ones."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.message_ins_store: dict[str, _Message] = {}

    def _check_stored_messages(self, message_ids: set[str]) -> None:
        for msg_id in message_ids:
            message = self.message_ins_store.get(msg_id)
            if message is not None and message.metadata.expired:
                del self.message_ins_store[msg_id]

    def live(self) -> dict[str, bool]:
        """Unexpired messages and whether each was delivered."""
        return {
            msg_id: m.metadata.delivered_at != ""
            for msg_id, m in self.message_ins_store.items()
            if not m.metadata.expired
        }


def test_the_installed_flower_has_the_method_this_replaces():
    # Fails when Flower changes get_message_ins: read the new one, then update the hash.
    assert polling.source_sha256() == polling.EXPECTED_SOURCE_SHA256


def test_install_replaces_the_method_once(monkeypatch):
    monkeypatch.setattr(InMemoryLinkState, "get_message_ins", polling.ORIGINAL)
    assert polling.install() and polling.install()
    assert InMemoryLinkState.get_message_ins is polling.get_message_ins


def test_a_changed_flower_keeps_its_own_method(monkeypatch):
    monkeypatch.setattr(InMemoryLinkState, "get_message_ins", polling.ORIGINAL)
    monkeypatch.setattr(polling, "EXPECTED_SOURCE_SHA256", "0" * 64)
    assert not polling.install()
    assert InMemoryLinkState.get_message_ins is polling.ORIGINAL


def test_same_messages_as_flowers_over_a_random_history():
    rng = np.random.default_rng(15)
    ours, flowers = _State(), _State()
    next_id = 0
    polls = found = 0
    for _ in range(3000):
        op = rng.choice(["add", "add", "expire", "delete", "poll", "poll", "poll"])
        if op == "add":
            dst, run = int(rng.integers(8)), int(rng.integers(1, 3))
            # Ids in no sorted order: the store's insertion order is the one that counts.
            msg_id = f"{int(rng.integers(1 << 30)):08x}-{next_id}"
            next_id += 1
            for state in (ours, flowers):
                state.message_ins_store[msg_id] = _Message(_Metadata(dst, run))
        elif op in ("expire", "delete") and flowers.message_ins_store:
            msg_id = str(rng.choice(list(flowers.message_ins_store)))
            for state in (ours, flowers):
                if op == "delete":
                    state.message_ins_store.pop(msg_id, None)
                elif msg_id in state.message_ins_store:
                    state.message_ins_store[msg_id].metadata.expired = True
        elif op == "poll":
            node = int(rng.integers(9))  # node 8 never has a message
            limit = [None, 1, 2][int(rng.integers(3))]
            run_id = [None, 1][int(rng.integers(2))]
            got = polling.get_message_ins(ours, node_id=node, limit=limit, run_id=run_id)
            want = polling.ORIGINAL(flowers, node_id=node, limit=limit, run_id=run_id)
            assert _ids(ours, got) == _ids(flowers, want)
            assert all(m.metadata.delivered_at for m in got)
            polls += 1
            found += len(got)
        # Flower drops other nodes' expired messages sooner; the live ones always agree.
        assert ours.live() == flowers.live()
    assert polls > 1000 and found > 100  # the history exercised deliveries


def _ids(state: _State, messages: list[_Message]) -> list[str]:
    by_object = {id(m): msg_id for msg_id, m in state.message_ins_store.items()}
    return [by_object.get(id(m), "expired-since") for m in messages]


def test_same_messages_on_a_real_simulation_state():
    ours, node_ids = make_state(40, 25)
    flowers, flower_ids = make_state(40, 25)
    for node_id, flower_id in zip(node_ids, flower_ids, strict=True):
        got = polling.get_message_ins(ours, node_id=node_id, limit=1)
        want = polling.ORIGINAL(flowers, node_id=flower_id, limit=1)
        assert [m.metadata.dst_node_id for m in got] == [node_id] * len(want)
        assert len(want) == (node_ids.index(node_id) < 25)
    # Delivered once: a second sweep finds nothing in either.
    assert not any(polling.get_message_ins(ours, node_id=n, limit=1) for n in node_ids)
    assert not any(polling.ORIGINAL(flowers, node_id=n, limit=1) for n in flower_ids)


def test_bench_polling_reports_both_and_their_ratio():
    result = CliRunner().invoke(
        app, ["bench", "polling", "--nodes", "30", "--messages", "10", "--repeats", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["config"] == {"nodes": 30, "messages": 10, "repeats": 1}
    assert report["flower_sweep_ms"] > 0 and report["umeda_sweep_ms"] > 0
    assert report["ratio"] == report["flower_sweep_ms"] / report["umeda_sweep_ms"]
