"""CompactUpload: replies that hold only what clients train, kernels as spectral coefficients.

With ``privacy.trainable`` other than ``all`` or ``privacy.upload = "spectral"`` the registry
wraps the strategy in :class:`CompactUpload`. Each round it builds the
:class:`~umeda_flwr.upload.UploadLayout` of the global model and sends it with every train
message; the clients reply in it (fewer bytes up), reply validation and
:class:`~strategies.private_sum.PrivateSum` measure each update in it (so the clip and the
noise apply to what is sent), and just before the inner strategy this wrapper decodes every
reply back into a full state. The inner strategy, stock Flower's or UMEDA's, sees what it
always sees.

Stack, outermost first: ``RunStrategy`` (validation) -> ``PrivateSum`` (noise on the sum, if
any) -> ``CompactUpload`` -> the configured strategy.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from logging import INFO

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy

from strategies.wrapper import StrategyWrapper
from umeda_flwr.aggregation import array_values
from umeda_flwr.messages import UPLOAD_BASES, UPLOAD_RECORD
from umeda_flwr.upload import UploadLayout


class CompactUpload(StrategyWrapper):
    """``strategy``, fed full states decoded from replies in the round's upload layout.

    Parameters
    ----------
    strategy : Strategy
        The inner strategy.
    keys : sequence of str
        The keys a reply holds (the trainable ones); the others are the global values.
    spectral : sequence of str
        Kernel keys (among ``keys``) sent as rank-``rank`` spectral coefficients.
    rank : int
        ``r`` of the spectral coefficients (Diff-GNO's ``diffusion.rank``).

    """

    def __init__(
        self,
        strategy: Strategy,
        *,
        keys: Sequence[str],
        spectral: Sequence[str] = (),
        rank: int = 0,
    ) -> None:
        super().__init__(strategy)
        if not keys:
            raise ValueError("an upload layout needs at least one key")
        if spectral and rank < 1:
            raise ValueError(f"spectral keys need a rank >= 1, got {rank}")
        self.keys = tuple(keys)
        self.spectral = tuple(spectral)
        self.rank = rank
        self._global: ArrayRecord | None = None
        self._layout: UploadLayout | None = None

    def summary(self) -> None:
        """Log the layout, then the inner strategy's summary."""
        log(INFO, "\t├──> Upload: the %d trained keys only", len(self.keys))
        if self.spectral:
            log(
                INFO,
                "\t│\t└── %d kernel block(s) as rank-%d spectral coefficients",
                len(self.spectral),
                self.rank,
            )
        self.strategy.summary()

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """The inner strategy's messages, each carrying the round's upload layout."""
        self._global = arrays
        self._layout = UploadLayout.build(
            {k: array_values(v) for k, v in arrays.items()},
            self.keys,
            spectral=self.spectral,
            rank=self.rank,
        )
        layout, bases = self._layout.to_records()
        messages = list(self.strategy.configure_train(server_round, arrays, config, grid))
        for message in messages:
            message.content[UPLOAD_RECORD] = ConfigRecord(layout)
            if bases:
                message.content[UPLOAD_BASES] = ArrayRecord({k: Array(v) for k, v in bases.items()})
        return messages

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """Decode every reply into a full state, then aggregate with the inner strategy."""
        if self._global is None or self._layout is None:
            raise RuntimeError("aggregate_train called before configure_train")
        return self.strategy.aggregate_train(
            server_round, [self._decoded(r) if r.has_content() else r for r in replies]
        )

    def _decoded(self, reply: Message) -> Message:
        """A copy of ``reply`` whose model record is the full state it stands for."""
        assert self._global is not None and self._layout is not None
        sent = reply.content[self.arrayrecord_key]
        arrays = dict(self._global.items())  # what the client froze: the global arrays
        for key in self._layout.keys:
            arrays[key] = sent[key]
        for key in self._layout.bases:
            kernel = self._layout.kernel(
                key, array_values(self._global[key]), array_values(sent[key])
            )
            arrays[key] = Array(np.ascontiguousarray(kernel))
        content = RecordDict()
        for name, item in reply.content.items():
            content[name] = ArrayRecord(arrays) if name == self.arrayrecord_key else item
        return Message(metadata=reply.metadata, content=content)


__all__ = ["CompactUpload"]
