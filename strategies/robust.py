"""Byzantine-robust aggregation (``aggregation.robust``), with the math of Flower's strategies.

Flower's ``FedTrimmedAvg``, ``FedMedian``, ``Krum``, ``MultiKrum`` and ``Bulyan`` aggregate
whole replies. UMEDA averages each key over the clients that trained it and runs Diff-GNO
on the kernels' spectral states, so :class:`Robust` applies the same functions
(``trim_mean``, ``np.median``, ``select_multikrum``, ``aggregate_n_closest_weights``) to
a stack of client vectors instead: a group of keys (``umeda_flwr.aggregation.robust_average``)
or the kernel states (``aggregate_kernels``). :class:`RobustReplies` does it for the stock
strategies (FedAvg, FedProx, FedAdam): it hands them one reply holding the robust
aggregate, so their own update rule (a plain copy, a proximal client term, Adam's server
step) applies to it.

What each rule tolerates, with ``f = aggregation.hostile`` hostile clients out of the ``n``
that hold a group of keys (every rule holds ``f`` in *every* group, not only in the whole):

- ``trimmed-mean``: drops ``max(int(aggregation.trim * n), f)`` values at each end of every
  coordinate (Flower's ``FedTrimmedAvg`` when its share already covers ``f``); needs
  ``n >= 2f + 1``.
- ``median``: the coordinate-wise median (``FedMedian``); outvotes ``f`` when ``n >= 2f + 1``.
- ``krum``: the one client whose update is closest to its ``n - f - 2`` nearest (``Krum``);
  needs ``n >= 2f + 3``.
- ``multi-krum``: the weighted mean of the ``n - f`` best Krum scores (``MultiKrum``); the
  same ``n``.
- ``bulyan``: Multi-Krum picks ``n - 2f``, then each coordinate averages the ``n - 4f`` values
  closest to their median (``Bulyan``); needs ``n >= 4f + 3``.

A group with fewer clients than its rule needs gets the most robust rule it allows, the
coordinate-wise median; a group of ``n <= 2f`` is one where no rule can outvote ``f``
hostile clients (the median still holds if fewer than half of its clients are hostile).
:meth:`Robust.announce` names such groups once before round 1 (from the clients' sensor
profiles: keys only a few clients hold, such as one sensor's tokenizer, have no larger
group to fall back on), and :meth:`Robust.report` every round in which one aggregated. Every
rule costs more than the mean: the median and trimmed mean sort each coordinate
(``n log n``), Krum's distances are ``n^2 D``. None is a function of the mean update, so
none can follow noise on the sum (``privacy.mechanism`` ``central`` or ``distributed``; the
config refuses it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from logging import INFO, WARNING

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy
from flwr.serverapp.strategy.bulyan import aggregate_n_closest_weights
from flwr.serverapp.strategy.multikrum import select_multikrum
from flwr.serverapp.strategy.strategy_utils import aggregate_metricrecords

from strategies.wrapper import StrategyWrapper
from umeda_flwr.aggregation import (
    array_values,
    key_groups,
    key_summary,
    robust_average,
    trimmed_mean,
)
from umeda_flwr.config import ROBUST_RULES
from umeda_flwr.messages import TRAINED_RECORD

#: ``(partition id, number of partitions) -> the keys that client trains`` (its sensors').
GroupPlanner = Callable[[int, int], set[str]]


@dataclass
class Robust:
    """One robust rule, callable on ``(n, D)`` client vectors (see the module docstring)."""

    rule: str
    hostile: int = 1
    trim: float = 0.2
    #: Group sizes that fell back to the median since the last :meth:`report`.
    fallbacks: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.rule not in ROBUST_RULES or self.rule == "none":
            raise ValueError(f"rule must be one of {ROBUST_RULES[1:]}, got {self.rule!r}")
        if self.hostile < 0:
            raise ValueError(f"hostile must be >= 0, got {self.hostile}")
        if not 0.0 <= self.trim < 0.5:
            raise ValueError(f"trim must be in [0, 0.5), got {self.trim}")

    def __str__(self) -> str:
        extra = f", trim {self.trim:g}" if self.rule == "trimmed-mean" else ""
        return f"{self.rule} (hostile clients tolerated: {self.hostile}{extra})"

    def needs(self) -> int:
        """The fewest clients in a group for the rule itself to hold ``hostile`` of them."""
        f = self.hostile
        return {
            "trimmed-mean": 2 * f + 1,
            "median": 2 * f + 1,
            "krum": 2 * f + 3,
            "multi-krum": 2 * f + 3,
            "bulyan": 4 * f + 3,
        }[self.rule]

    def cut(self, n: int) -> int:
        """Values ``trimmed-mean`` drops at each end of a coordinate over ``n`` clients."""
        return max(int(self.trim * n), self.hostile)

    def rule_for(self, n: int) -> str:
        """The rule a group of ``n`` clients gets: this one, or the median if too few."""
        return self.rule if n >= self.needs() else "median"

    def holds(self, n: int) -> bool:
        """Whether a group of ``n`` can outvote ``hostile`` clients at all (``n >= 2f + 1``)."""
        return n >= 2 * self.hostile + 1

    def __call__(
        self, stack: np.ndarray, weights: np.ndarray, trusted: np.ndarray | None = None
    ) -> np.ndarray:
        """The robust aggregate ``(D,)`` of the rows of ``stack``.

        A group too small for the rule at ``f`` (:meth:`rule_for`) takes the coordinate-wise
        median, over the rows ``trusted`` marks (the clients :meth:`trust` kept on the keys
        every client holds) when it marks any.
        """
        n, f = len(stack), self.hostile
        rule = self.rule_for(n)
        small = rule != self.rule or not self.holds(n)
        if small:
            self.fallbacks.add(n)
            if trusted is not None and trusted.any():
                return np.median(stack[trusted], axis=0)
        if rule == "median":
            return np.median(stack, axis=0)
        if rule == "trimmed-mean":
            return trimmed_mean(stack, self.cut(n))
        if rule == "bulyan":
            chosen = stack[self._multikrum(stack, n - 2 * f)]
            (out,) = aggregate_n_closest_weights(
                [np.median(chosen, axis=0)], [[row] for row in chosen], len(chosen) - 2 * f
            )
            return np.asarray(out)
        idx = self._multikrum(stack, 1 if rule == "krum" else n - f)
        w = weights[idx] / weights[idx].sum()
        return w @ stack[idx]

    def keep(self, stack: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The rows the rule trusts: Krum's choice, else the ``n - 2f`` closest to its aggregate."""
        n, f = len(stack), self.hostile
        rule = self.rule_for(n)
        if rule in ("krum", "multi-krum", "bulyan"):
            count = {"krum": 1, "multi-krum": n - f, "bulyan": n - 2 * f}[rule]
            return np.sort(self._multikrum(stack, count))
        centre = self(stack, weights)
        closest = np.argsort(np.linalg.norm(stack - centre, axis=1), kind="stable")
        return np.sort(closest[: max(n - 2 * f, 1)])

    def trust(self, stack: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The aggregate of a group every client holds, and the ``n - f`` clients it trusts.

        Trusted are Multi-Krum's ``n - f`` best scores (``krum``, ``multi-krum``, ``bulyan``
        where the group allows them), else the ``n - f`` closest to the aggregate; None when
        the group cannot outvote ``f`` itself (``n <= 2f``) or ``f = 0``.
        """
        n, f = len(stack), self.hostile
        out = self(stack, weights)
        if f == 0 or not self.holds(n):
            return out, None
        if self.rule_for(n) in ("krum", "multi-krum", "bulyan"):
            kept = self._multikrum(stack, n - f)
        else:
            kept = np.argsort(np.linalg.norm(stack - out, axis=1), kind="stable")[: n - f]
        mask = np.zeros(n, dtype=bool)
        mask[kept] = True
        return out, mask

    def announce(self, groups: Mapping[tuple[int, ...], Sequence[str]]) -> list[str]:
        """Log, once before round 1, every group of keys too small for the rule at ``f``.

        ``groups`` maps the partition IDs that train a group of keys to those keys (every
        partition of the federation, as :func:`umeda_flwr.aggregation.key_groups` groups
        them). A group below :meth:`needs` is named with its clients and the rule it gets: at
        INFO where the rule still outvotes ``f`` there, at WARNING where the group is too
        small for any rule to (``n <= 2f``). Returns the lines logged.
        """
        everyone = tuple(sorted({p for holders in groups for p in holders}))
        shared = everyone in groups and self.hostile > 0 and self.holds(len(everyone))
        lines = []
        for holders, keys in sorted(groups.items(), key=lambda g: (len(g[0]), g[0])):
            n = len(holders)
            if not holders or (n >= self.needs() and self.holds(n)):
                continue
            head = (
                f"aggregation.robust={self.rule!r} with aggregation.hostile={self.hostile}: keys "
                f"{key_summary(keys)} ({len(keys)} keys) are trained by {n} clients (partitions "
                f"{', '.join(str(p) for p in holders)})"
            )
            if holders == everyone:
                gets = "they get the coordinate-wise median of all of them"
            elif shared:
                gets = (
                    "they get the coordinate-wise median over those of them the rule trusts on "
                    f"the {len(groups[everyone])} keys all {len(everyone)} clients train (it "
                    f"drops the {self.hostile} it trusts least there)"
                )
            else:
                gets = (
                    "they get the coordinate-wise median of all of them (no group of keys that "
                    "every client trains, large enough for the rule, to take trust from)"
                )
            if self.holds(n):
                line = f"{head}, fewer than the {self.needs()} {self.rule} needs; {gets}"
                log(INFO, "%s", line)
            else:
                line = (
                    f"{head}: NO RULE CAN OUTVOTE {self.hostile} HOSTILE CLIENTS among {n} on "
                    f"these keys alone (that needs n >= {2 * self.hostile + 1}); {gets}. "
                    + (
                        "That holds against clients hostile on the shared keys too, not against "
                        "one that is honest there and hostile only on these"
                        if shared
                        else f"That holds only while fewer than {(n + 1) // 2} of them are hostile"
                    )
                )
                log(WARNING, "%s", line)
            lines.append(line)
        return lines

    def report(self, server_round: int) -> None:
        """Log (once) the group sizes that were too small for the rule this round."""
        if self.fallbacks:
            log(
                WARNING,
                "Round %d: aggregation.robust=%r needs at least %d clients at "
                "aggregation.hostile=%d; groups of %s took the coordinate-wise median instead",
                server_round,
                self.rule,
                self.needs(),
                self.hostile,
                sorted(self.fallbacks),
            )
            self.fallbacks.clear()

    def _multikrum(self, stack: np.ndarray, count: int) -> np.ndarray:
        """Indices of the ``count`` best Krum scores, by Flower's ``select_multikrum``."""
        contents = [RecordDict({"arrays": ArrayRecord({"v": Array(row)})}) for row in stack]
        chosen = select_multikrum(contents, self.hostile, count)
        return np.array([next(i for i, c in enumerate(contents) if c is x) for x in chosen])


def announce_groups(
    robust: Robust, planner: GroupPlanner, partition_ids: Sequence[int], num_partitions: int
) -> list[str]:
    """:meth:`Robust.announce` on the groups of keys the partitions will train."""
    pids = sorted(set(partition_ids))
    trained = [planner(pid, num_partitions) for pid in pids]
    keys = list(dict.fromkeys(k for t in trained for k in sorted(t)))
    groups = key_groups(keys, trained)
    return robust.announce({tuple(pids[i] for i in g): ks for g, ks in groups.items()})


class RobustReplies(StrategyWrapper):
    """A stock strategy fed one reply holding the robust aggregate of the valid replies.

    Each key is aggregated over the replies that trained it (their ``trained`` record; all
    keys if a reply has none); the metrics are the replies' weighted mean, as Flower's.
    """

    def __init__(
        self, strategy: Strategy, *, robust: Robust, planner: GroupPlanner | None = None
    ) -> None:
        super().__init__(strategy)
        self.robust = robust
        self.planner = planner
        self._global: dict[str, np.ndarray] | None = None

    def announce_groups(self, partition_ids: Sequence[int], num_partitions: int) -> list[str]:
        """Name the groups of keys too small for the robust rule (before round 1)."""
        if self.planner is None:
            return []
        return announce_groups(self.robust, self.planner, partition_ids, num_partitions)

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's messages; the global model is kept for untrained keys."""
        self._global = {k: array_values(v) for k, v in arrays.items()}
        return self.strategy.configure_train(server_round, arrays, config, grid)

    def summary(self) -> None:
        """Log the rule, then the inner strategy's summary."""
        log(INFO, "\t├──> Robust aggregation: %s", self.robust)
        self.strategy.summary()

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The inner strategy's aggregate of one reply: the robust aggregate of all."""
        replies = [r for r in replies if r.has_content()]
        if not replies:
            return self.strategy.aggregate_train(server_round, replies)
        key = self.arrayrecord_key
        states = [{k: array_values(v) for k, v in r.content[key].items()} for r in replies]
        trained = [_trained(r, s) for r, s in zip(replies, states, strict=True)]
        weights = [_weight(r, self.weighted_by_key) for r in replies]
        reference = states[0] if self._global is None else self._global
        merged = robust_average(reference, states, trained, weights, self.robust)
        self.robust.report(server_round)
        metrics = aggregate_metricrecords([r.content for r in replies], self.weighted_by_key)
        metrics[self.weighted_by_key] = float(sum(weights))
        content = RecordDict(
            {
                key: ArrayRecord({k: Array(np.ascontiguousarray(v)) for k, v in merged.items()}),
                "metrics": metrics,
            }
        )
        return self.strategy.aggregate_train(
            server_round, [Message(metadata=replies[0].metadata, content=content)]
        )


def _trained(reply: Message, state: dict[str, np.ndarray]) -> set[str]:
    if TRAINED_RECORD in reply.content.config_records:
        return {str(k) for k in reply.content.config_records[TRAINED_RECORD]["keys"]}
    return set(state)


def _weight(reply: Message, key: str) -> float:
    return float(next(iter(reply.content.metric_records.values()))[key])


__all__ = ["GroupPlanner", "Robust", "RobustReplies", "announce_groups"]
