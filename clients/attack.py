"""Hostile clients for robustness experiments (run-config keys ``attack.*``).

Nobody is hostile by default (``attack.kind = "none"``). Otherwise the ``attack.clients``
partitions with the highest IDs are (with the client types cycling A, B, C, three of them
cover every type), every round, and their replies look like honest ones:

- ``sign-flip``: the update is sent as ``-attack.scale`` times itself (``scale = 1``: the
  honest norm; a few times it stays inside reply validation's bound);
- ``label-flip``: the client trains on action labels shifted by half the classes;
- ``free-rider``: the client sends the global model back unchanged (and claims its examples);
- ``duplicate``: hostile clients pair up, and the second of each pair trains on the first's
  partition with its seed, so the server receives the same update from two nodes.

:func:`attack_mod` is a client mod outside the privacy guard (``clients/guard.py``): a
hostile client manipulates what an honest one would send, in the round's upload layout.
:func:`flip_labels` is applied to the training split by the ClientApp.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, Context, Message
from flwr.clientapp.typing import ClientAppCallable

from umeda_flwr.config import AttackConfig, UmedaConfig
from umeda_flwr.training import TensorData
from umeda_flwr.upload import layout_of


def attack_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """An honest round, unless this partition is hostile (see the module docstring)."""
    if msg.metadata.message_type.split(".")[0] != "train":
        return call_next(msg, context)  # hostile clients manipulate their train replies
    attack = UmedaConfig.from_run_config(context.run_config).attack
    if attack.kind == "none" or "partition-id" not in context.node_config:
        return call_next(msg, context)
    partition_id = int(context.node_config["partition-id"])
    num_partitions = int(context.node_config.get("num-partitions", 0))
    if not attack.hostile(partition_id, num_partitions):
        return call_next(msg, context)
    if attack.kind == "duplicate":
        twin = twin_partition(partition_id, num_partitions, attack)
        node_config = {**context.node_config, "partition-id": twin}
        twin_context = Context(
            run_id=context.run_id,
            node_id=context.node_id,
            node_config=node_config,
            state=context.state,
            run_config=context.run_config,
        )
        return call_next(msg, twin_context)
    reply = call_next(msg, context)
    if reply.has_error() or attack.kind not in ("sign-flip", "free-rider"):
        return reply
    received = {k: v.numpy() for k, v in msg.content["arrays"].items()}
    layout = layout_of(msg.content)
    origin = received if layout is None else layout.reference(received)
    sent = {k: v.numpy() for k, v in reply.content["arrays"].items()}
    scale = attack.scale if attack.kind == "sign-flip" else 0.0
    poisoned = {
        k: (origin[k] - scale * (v - origin[k])).astype(v.dtype) if v.dtype.kind == "f" else v
        for k, v in sent.items()
    }
    reply.content["arrays"] = ArrayRecord(
        {k: Array(np.ascontiguousarray(v)) for k, v in poisoned.items()}
    )
    return reply


def twin_partition(partition_id: int, num_partitions: int, attack: AttackConfig) -> int:
    """The partition a ``duplicate`` client trains on: its pair's first, else its own."""
    first = num_partitions - attack.clients
    offset = partition_id - first
    return partition_id - 1 if offset % 2 == 1 else partition_id


def flip_labels(
    data: TensorData, attack: AttackConfig, partition_id: int, num_partitions: int, classes: int
) -> TensorData:
    """``data`` with action labels shifted by ``classes // 2`` on a ``label-flip`` client.

    Unlabelled rows (negative labels) stay unlabelled.
    """
    if attack.kind != "label-flip" or not attack.hostile(partition_id, num_partitions):
        return data
    flipped = torch.where(data.action >= 0, (data.action + classes // 2) % classes, data.action)
    return dataclasses.replace(data, action=flipped.to(torch.long))


__all__ = ["attack_mod", "flip_labels", "twin_partition"]
