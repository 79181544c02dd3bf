"""RunStrategy: the one wrapper every run's strategy executes inside.

The ServerApp hands Flower's ``start()`` a :class:`RunStrategy` that holds the configured
strategy (ours, Flower's or a user's), as Flower's ``DifferentialPrivacy*`` wrappers hold
theirs. Around each call it applies, always in this order:

1. the round offset of a resumed run: the inner strategy sees the run's own round numbers;
2. the evaluation schedule: the clients evaluate their held-out splits only every
   ``evaluate_every`` rounds and in the last one (the server's own evaluation of the global
   model runs every round);
3. seeded sampling: Python's ``random`` is reseeded from ``(seed, phase, round)`` before each
   ``configure_*``, because Flower's samplers draw from it and take no generator
   (:mod:`umeda_flwr.sampling`);
4. reply validation (:mod:`strategies.validation`): the inner strategy aggregates only the
   replies that pass, sorted by partition id so that float sums do not depend on arrival
   order;
5. metering: how long the inner aggregation took, its metrics and every client's entry go
   into the round's :class:`~umeda_flwr.metering.RoundLog`;
6. under DP (a :class:`~umeda_flwr.privacy.ledger.RunTally`): every client sent a train
   message has released, so the tally counts it, whether or not its reply comes back, and the
   round reports the worst and the median epsilon over every client that has released in the
   run; each train message names the run for the nodes' ledgers and says how many replies
   each earlier round aggregated; and the clients are not asked to evaluate (their scores
   are measured on their private held-out splits, which the nodes refuse under DP: the
   server's own held-out set scores the global model every round).

The inner strategy is untouched, so a user's strategy runs exactly as it would alone; its
server state (``state_dict``) is its own and checkpoints save it (umeda_flwr/checkpoint.py).
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterable, Mapping
from logging import INFO, WARNING

from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy

from strategies.validation import MISSING, Drop, ReplyRules, ReplyValidator
from umeda_flwr.messages import LEDGER_RUN, SUM_REPLIED
from umeda_flwr.metering import RoundLog
from umeda_flwr.privacy.ledger import RunTally
from umeda_flwr.sampling import sampling_seed


class RunStrategy(Strategy):
    """``strategy`` inside the run's round offset, schedule, sampling, validation and meter.

    Parameters
    ----------
    strategy : Strategy
        The strategy that configures rounds and aggregates replies.
    num_rounds : int
        The run's number of rounds (its last one always evaluates).
    rules : ReplyRules, optional
        What a valid reply is; :class:`ReplyRules` defaults if None.
    seed : int
        Seed of the client sampling.
    evaluate_every : int
        The clients evaluate in rounds ``evaluate_every, 2 evaluate_every, ...`` and the last.
    offset : int
        Rounds already done before this ``start()`` (a resumed run): Flower's round ``i`` is
        the run's round ``i + offset``.
    round_log : RoundLog, optional
        Where the round's observations go; a fresh one if None.
    partitions : mapping of int to int, optional
        Node ID -> partition ID, to name dropped replies by partition (``ReplyValidator``)
        and the clients of the privacy tally.
    tally : RunTally, optional
        The run's privacy tally (DP on); None without DP.
    ledger_run : str
        The name the nodes' ledgers file this run's releases under (the run folder's).

    """

    def __init__(
        self,
        strategy: Strategy,
        *,
        num_rounds: int,
        rules: ReplyRules | None = None,
        seed: int = 0,
        evaluate_every: int = 1,
        offset: int = 0,
        round_log: RoundLog | None = None,
        partitions: Mapping[int, int] | None = None,
        tally: RunTally | None = None,
        ledger_run: str = "",
    ) -> None:
        super().__init__()
        if not isinstance(strategy, Strategy):
            raise TypeError(f"RunStrategy wraps a flwr Strategy, got {type(strategy).__name__}")
        if num_rounds < 1:
            raise ValueError(f"num_rounds must be >= 1, got {num_rounds}")
        if evaluate_every < 1:
            raise ValueError(f"evaluate_every must be >= 1, got {evaluate_every}")
        if not 0 <= offset < num_rounds:
            raise ValueError(f"offset must be in [0, num_rounds={num_rounds}), got {offset}")
        self.strategy = strategy
        self.num_rounds = num_rounds
        self.seed = seed
        self.evaluate_every = evaluate_every
        self.offset = offset
        self.round_log = RoundLog() if round_log is None else round_log
        self.partitions = dict(partitions or {})
        self.tally = tally
        self.ledger_run = ledger_run
        self.validator = ReplyValidator(
            ReplyRules() if rules is None else rules,
            arrayrecord_key=getattr(strategy, "arrayrecord_key", "arrays"),
            weighted_by_key=getattr(strategy, "weighted_by_key", "num-examples"),
            on_drop=self._record_drop,
            partitions=partitions,
        )

    def evaluates(self, run_round: int) -> bool:
        """Whether the clients evaluate in round ``run_round`` (the run's own numbering)."""
        return run_round % self.evaluate_every == 0 or run_round == self.num_rounds

    def summary(self) -> None:
        """Log the run's controls, then the inner strategy's summary."""
        log(INFO, "\t├──> Run controls:")
        log(INFO, "\t│\t├── Strategy: %s", type(self.strategy).__name__)
        log(INFO, "\t│\t├── Rounds: %d (from round %d)", self.num_rounds, self.offset + 1)
        log(
            INFO,
            "\t│\t├── Client evaluation: every %d round(s) and the last",
            self.evaluate_every,
        )
        log(INFO, "\t│\t├── Sampling seed: %d", self.seed)
        log(INFO, "\t│\t└── Reply validation: %s", self.validator.rules.describe())
        self.strategy.summary()
        announce = getattr(self.strategy, "announce_groups", None)
        if callable(announce) and self.partitions:
            pids = sorted(set(self.partitions.values()))
            announce(pids, pids[-1] + 1)  # a robust rule names the groups too small for it

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Reseed the sampler, let the inner strategy configure, remember what was sent."""
        run_round = server_round + self.offset
        random.seed(sampling_seed(self.seed, "train", run_round))
        messages = list(self.strategy.configure_train(run_round, arrays, config, grid))
        if self.tally is not None:
            replied = self.tally.replies()
            counts = [replied.get(r, 0) for r in range(1, run_round)]
            for message in messages:
                message.content["config"][LEDGER_RUN] = self.ledger_run
                if counts:  # a ConfigRecord holds no empty list
                    message.content["config"][SUM_REPLIED] = counts
            self.tally.sent(run_round, [self._client(m.metadata.dst_node_id) for m in messages])
            self._report(run_round)
        return self.validator.expect("train", messages)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Aggregate the valid replies with the inner strategy, timed and recorded."""
        run_round = server_round + self.offset
        replies = list(replies)
        valid = self.validator.filter(run_round, "train", replies)
        if self.tally is not None:
            self.tally.replied(run_round, len(valid))
            self._report(run_round)
        needed = self.validator.rules.min_valid_replies
        if len(valid) < needed:
            asked = len(replies) + sum(d.kind == MISSING for d in self.validator.drops)
            log(
                WARNING,
                "Reply validation: round %d: %d of %d train replies are valid, fewer than the "
                "%d needed; keeping the previous global model",
                run_round,
                len(valid),
                asked,
                needed,
            )
            return None, None
        start = time.perf_counter()
        arrays, metrics = self.strategy.aggregate_train(run_round, valid)
        self.round_log.aggregate_s += time.perf_counter() - start
        self.round_log.record_train(valid, metrics)
        return arrays, metrics

    def configure_evaluate(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's evaluate messages in an evaluating round, else none."""
        run_round = server_round + self.offset
        if not self.evaluates(run_round) or self.tally is not None:
            return []
        random.seed(sampling_seed(self.seed, "evaluate", run_round))
        messages = self.strategy.configure_evaluate(run_round, arrays, config, grid)
        return self.validator.expect("evaluate", messages)

    def aggregate_evaluate(
        self, server_round: int, replies: Iterable[Message]
    ) -> MetricRecord | None:
        """Average the valid evaluate replies with the inner strategy, recorded."""
        run_round = server_round + self.offset
        if not self.evaluates(run_round) or self.tally is not None:
            return None  # under DP the clients were not asked (configure_evaluate)
        valid = self.validator.filter(run_round, "evaluate", replies)
        if not valid:
            log(INFO, "Reply validation: round %d: no valid evaluate replies", run_round)
            return None
        metrics = self.strategy.aggregate_evaluate(run_round, valid)
        self.round_log.record_evaluate(valid, metrics)
        return metrics

    def _client(self, node_id: int) -> str:
        """A client's name in the privacy tally: its partition, else its node."""
        pid = self.partitions.get(node_id)
        return f"partition {pid}" if pid is not None else f"node {node_id}"

    def _report(self, run_round: int) -> None:
        assert self.tally is not None
        self.round_log.privacy = {**self.tally.report(), **self.tally.round_entry(run_round)}

    def _record_drop(self, drop: Drop) -> None:
        self.round_log.failures.append(str(drop))


__all__ = ["RunStrategy"]
