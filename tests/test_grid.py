"""PromptGrid: replies are returned as soon as they are in, in the order of the messages."""

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, Message, RecordDict

from umeda_flwr.grid import PromptGrid

pytestmark = pytest.mark.usefixtures("task_identity")


class ScriptedGrid:
    """A grid whose node ``i`` replies ``arrival[i]`` seconds after the push (None: never).

    Time is the fake ``clock``; every pull is recorded with the time it was made.
    """

    def __init__(self, arrival):
        self.arrival = arrival
        self.now = 0.0
        self.pulls = []
        self.messages = {}

    def clock(self):
        return self.now

    def sleep(self, seconds):
        assert seconds > 0
        self.now += seconds

    def push_messages(self, messages):
        ids = []
        for i, msg in enumerate(messages):
            msg.metadata.__dict__["_message_id"] = f"m{i}"
            self.messages[f"m{i}"] = (msg, self.arrival[i])
            ids.append(f"m{i}")
        return ids

    def pull_messages(self, message_ids):
        self.pulls.append(self.now)
        out = []
        for mid in message_ids:
            msg, at = self.messages[mid]
            if at is not None and at <= self.now:
                out.append(Message(RecordDict({"arrays": msg.content["arrays"]}), reply_to=msg))
        # Arrival order, not sent order: as a SuperLink hands replies out.
        return sorted(out, key=lambda m: self.messages[m.metadata.reply_to_message_id][1])


def _messages(n):
    return [
        Message(
            RecordDict({"arrays": ArrayRecord({"i": Array(np.full(1, i, np.float32))})}),
            message_type="train",
            dst_node_id=100 + i,
        )
        for i in range(n)
    ]


def _sent_index(reply):
    return int(reply.content["arrays"]["i"].numpy()[0])


def test_replies_come_back_within_one_interval_of_the_last_one_in_sent_order():
    inner = ScriptedGrid([2.05, 0.4, 5.31, 0.0])
    grid = PromptGrid(inner, interval=0.2, sleep=inner.sleep, clock=inner.clock)
    replies = list(grid.send_and_receive(_messages(4), timeout=60.0))
    assert [_sent_index(r) for r in replies] == [0, 1, 2, 3]
    # The last reply is in at 5.31 s: found by the pull at 5.4 s, not at Flower's 6 s.
    assert inner.now == pytest.approx(5.4)
    assert np.diff(inner.pulls) == pytest.approx(np.full(len(inner.pulls) - 1, 0.2))


def test_no_wait_when_every_reply_is_in_at_the_first_pull():
    inner = ScriptedGrid([0.0, 0.0])
    grid = PromptGrid(inner, sleep=inner.sleep, clock=inner.clock)
    assert len(list(grid.send_and_receive(_messages(2)))) == 2
    assert inner.pulls == [0.0]


def test_a_node_that_never_answers_costs_the_timeout_and_the_others_are_kept():
    inner = ScriptedGrid([1.0, None, 0.5])
    grid = PromptGrid(inner, interval=0.3, sleep=inner.sleep, clock=inner.clock)
    replies = list(grid.send_and_receive(_messages(3), timeout=2.0))
    assert [_sent_index(r) for r in replies] == [0, 2]
    assert inner.now == pytest.approx(2.0)  # the last sleep is cut to the deadline


def test_the_interval_must_be_positive():
    with pytest.raises(ValueError, match="poll interval"):
        PromptGrid(ScriptedGrid([]), interval=0.0)
