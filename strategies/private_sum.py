"""PrivateSum: one Gaussian mechanism on the sum of the clipped updates (central / distributed DP).

With local noise (``privacy.mechanism`` ``spdp`` or ``isotropic``) every client noises its own
upload, so the mean of ``K`` uploads carries ``K`` noise draws divided by ``K``. With noise on
the sum it carries one: the noise on the mean falls by ``sqrt(K)``, which is what lets a
federation of a few hundred clients learn at a useful epsilon (docs/privacy.md).

The wrapper sits between the run's reply validation and the configured strategy, as Flower's
``DifferentialPrivacyClientSideFixedClipping`` does, and hands the inner strategy replies whose
updates already carry the noise:

- ``central`` (the server is trusted): the clients clip (``clients/guard.py``); the server
  clips again at exactly ``C`` (an honest client is only touched by float rounding; a client
  that skipped it is scaled to ``C``), draws one
  ``N(0, sigma^2 I)`` per key, and adds ``xi / n_k`` to each of the ``n_k`` replies that trained
  key ``k``. So the *sum* of the updates carries exactly one draw, whatever the inner strategy's
  denominator (Flower's FedAvg divides by all ``K`` replies, UMEDA's modality-aware mean by
  ``n_k``). Flower's own wrappers add ``sigma / K`` to the averaged model instead, which is the
  same only for a uniform mean over every reply and every key.
- ``distributed``: each client adds ``sigma / sqrt(K)`` itself (``K`` is sent in the round's
  config), so the sum of ``K`` honest uploads carries ``sigma``; the server adds nothing. This
  protects against the server only behind secure aggregation, which this app does not have:
  Flower's SecAgg+ (``SecAggPlusWorkflow``) runs only in the legacy ``LegacyContext`` workflow,
  not with the Message-API strategies used here, so the server sees each upload with
  ``1/sqrt(K)`` of the noise (docs/privacy.md says what that guarantees).

Either way the inner strategy weighs the replies uniformly: an example-weighted mean gives a
client with many examples more than ``C / K`` of influence, so its sensitivity would depend on
private data sizes. The strategy's output must depend on the replies only through their mean
update (FedAvg, FedProx, FedAdam, UMEDA with a linear kernel rule); then it is post-processing
of the one Gaussian mechanism, and each client's privacy loss per round is that of noise
multiplier ``sigma / C`` (no amplification by sampling is claimed: the sampling is seeded, not
secret). The clients' metrics carry no private value: the node's guard sends ``num-examples = 1``
and drops the training loss (clients/guard.py).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from logging import INFO, WARNING

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy

from strategies.wrapper import StrategyWrapper
from umeda_flwr.aggregation import array_values
from umeda_flwr.config import SUM_MECHANISMS
from umeda_flwr.messages import SUM_CLIENTS, TRAINED_RECORD
from umeda_flwr.privacy.spdp import CLIP_ROUNDING, dp_generator
from umeda_flwr.seeds import derive_seed
from umeda_flwr.upload import layout_of_round

# The server's noise stream under a test seed: (seed, CENTRAL_STREAM, round), where a client's
# is (seed, partition id, round) and no partition id reaches 2^32.
CENTRAL_STREAM = 2**32


class PrivateSum(StrategyWrapper):
    """``strategy`` aggregating uniformly weighted replies whose sum carries one noise draw.

    Parameters
    ----------
    strategy : Strategy
        The inner strategy; its aggregate must be a function of the mean update.
    mechanism : str
        ``"central"`` or ``"distributed"``.
    clip : float
        The clip ``C`` on each client's joint update.
    sigma : float
        Noise std on the sum, ``z C``.
    test_seed : int or None
        Reproducible central noise for tests; None draws the generator's seed from the OS.

    """

    def __init__(
        self,
        strategy: Strategy,
        *,
        mechanism: str,
        clip: float,
        sigma: float,
        test_seed: int | None = None,
    ) -> None:
        super().__init__(strategy)
        if mechanism not in SUM_MECHANISMS:
            raise ValueError(f"mechanism must be one of {SUM_MECHANISMS}, got {mechanism!r}")
        if not (math.isfinite(clip) and clip > 0):
            raise ValueError(f"clip must be a finite number > 0, got {clip!r}")
        if not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma must be a finite number >= 0, got {sigma!r}")
        self.mechanism = mechanism
        self.clip = clip
        self.sigma = sigma
        self.test_seed = test_seed
        self._global: dict[str, np.ndarray] | None = None
        self._sampled = 0

    def summary(self) -> None:
        """Log the mechanism, then the inner strategy's summary."""
        log(INFO, "\t├──> Noise on the sum (privacy.mechanism=%s):", self.mechanism)
        where = "the server, once" if self.mechanism == "central" else "each client, 1/sqrt(K)"
        log(
            INFO,
            "\t│\t├── Clip %.4g; noise std %.4g on the sum, added by %s",
            self.clip,
            self.sigma,
            where,
        )
        log(INFO, "\t│\t└── Replies weighted uniformly")
        self.strategy.summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's messages, each told how many clients share the noise."""
        self._global = {k: array_values(v) for k, v in arrays.items()}
        messages = list(self.strategy.configure_train(server_round, arrays, config, grid))
        layout = layout_of_round(messages)
        if layout is not None:  # a compact upload: noise what is sent, from its origin
            self._global = layout.reference(self._global)
        self._sampled = len(messages)
        for message in messages:
            message.content["config"][SUM_CLIENTS] = self._sampled
        return messages

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Clip (central), noise the sum (central), weigh uniformly, then aggregate."""
        if self._global is None:
            raise RuntimeError("aggregate_train called before configure_train")
        replies = [r for r in replies if r.has_content()]
        if not replies:
            return self.strategy.aggregate_train(server_round, replies)
        if self.mechanism == "distributed" and len(replies) < self._sampled:
            log(
                WARNING,
                "Round %d: %d of %d sampled clients replied, so the sum carries noise "
                "multiplier %.3g instead of %.3g (distributed noise is shared by all K)",
                server_round,
                len(replies),
                self._sampled,
                self.sigma / self.clip * math.sqrt(len(replies) / self._sampled),
                self.sigma / self.clip,
            )
        deltas = [self._delta(r) for r in replies]
        if self.mechanism == "central":
            self._clip(server_round, deltas)
            self._add_noise(server_round, deltas)
        return self.strategy.aggregate_train(
            server_round, [self._rebuilt(r, d) for r, d in zip(replies, deltas, strict=True)]
        )

    def _delta(self, reply: Message) -> dict[str, np.ndarray]:
        """The reply's update on the keys it trained, in float64."""
        assert self._global is not None
        record = reply.content[self.arrayrecord_key]
        keys = list(record.keys())
        if TRAINED_RECORD in reply.content.config_records:
            trained = reply.content.config_records[TRAINED_RECORD]["keys"]
            keys = [str(k) for k in trained if str(k) in record]
        return {
            k: np.asarray(array_values(record[k]), dtype=np.float64) - self._global[k]
            for k in keys
            if np.issubdtype(self._global[k].dtype, np.floating)
        }

    def _clip(self, server_round: int, deltas: list[dict[str, np.ndarray]]) -> None:
        """Scale every update above ``C`` to exactly ``C``, the bound the noise is calibrated to.

        An honest client's clipped update comes back within float32 rounding of ``C``
        (``CLIP_ROUNDING``); only updates above that are reported.
        """
        clipped = 0
        for delta in deltas:
            norm = math.sqrt(sum(float(np.vdot(d, d)) for d in delta.values()))
            if norm > self.clip:
                clipped += norm > self.clip * (1 + CLIP_ROUNDING)
                for key in delta:
                    delta[key] *= self.clip / norm
        if clipped:
            log(
                WARNING,
                "Round %d: the server clipped %d update(s) above the clip %.4g (an honest "
                "client clips its own)",
                server_round,
                clipped,
                self.clip,
            )

    def _add_noise(self, server_round: int, deltas: list[dict[str, np.ndarray]]) -> None:
        """Add ``xi_k / n_k`` to each of the ``n_k`` updates of key ``k``: the sum gets ``xi_k``."""
        seed = None
        if self.test_seed is not None:
            seed = derive_seed(self.test_seed, CENTRAL_STREAM, server_round, bits=31)
        generator = dp_generator(seed)
        keys = sorted({k for delta in deltas for k in delta})
        for key in keys:
            holders = [delta for delta in deltas if key in delta]
            shape = self._global[key].shape
            draw = torch.randn(shape, generator=generator, dtype=torch.float64).numpy()
            noise = draw * (self.sigma / len(holders))
            for delta in holders:
                delta[key] += noise
        log(
            INFO,
            "Round %d: central noise of std %.4g added to the sum of %d clipped updates",
            server_round,
            self.sigma,
            len(deltas),
        )

    def _rebuilt(self, reply: Message, delta: dict[str, np.ndarray]) -> Message:
        """A copy of ``reply`` with global + ``delta`` as its model and weight 1."""
        assert self._global is not None
        record = reply.content[self.arrayrecord_key]
        arrays = {}
        for key in record.keys():
            if key in delta:
                value = (self._global[key] + delta[key]).astype(self._global[key].dtype)
                arrays[key] = Array(np.ascontiguousarray(value))
            else:
                arrays[key] = record[key]
        content = RecordDict()
        for name, item in reply.content.items():
            if name == self.arrayrecord_key:
                content[name] = ArrayRecord(arrays)
            elif isinstance(item, MetricRecord) and self.weighted_by_key in item:
                metrics = MetricRecord(dict(item))
                metrics[self.weighted_by_key] = 1.0
                content[name] = metrics
            else:
                content[name] = item
        return Message(metadata=reply.metadata, content=content)


__all__ = ["PrivateSum"]
