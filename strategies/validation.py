"""Reply validation: drop what a broken or hostile client sends before any strategy sees it.

DESIGN.md section 8. The run's wrapper strategy (:class:`strategies.run.RunStrategy`) holds a
:class:`ReplyValidator` for whatever strategy it wraps (ours, Flower's, a user's): it records
which nodes each ``configure_*`` asked and the global arrays they were sent, and hands the
inner strategy's ``aggregate_*`` only the replies that pass :class:`ReplyRules`:

- an error reply, or no reply at all from a node that was asked (timeout, lost node);
- no ``arrays`` ArrayRecord (train), or not exactly one MetricRecord (other ArrayRecords,
  e.g. SCAFFOLD's control variates, are only checked for finite values);
- the weight ``num-examples`` missing, not a positive finite number;
- a non-finite metric or array value;
- a missing or unexpected array key, or an array whose shape or dtype differs from the
  global array sent to the node (or one that cannot be decoded); with a compact upload
  (``umeda_flwr/upload.py``) the keys and shapes of the layout the node was sent, and the
  update is measured from the layout's reference (zero for spectral coefficients);
- an update ``reply - global`` whose L2 norm is beyond the bound of :class:`ReplyRules`;
  dropped, or with ``norm_action = "clip"`` scaled back onto the bound.

Each dropped reply gets one log line naming the node (and its partition id when the node
said or once said it) and the reason; dropped replies' metrics are not averaged. Replies that
pass are sorted by (partition id, node id), so float sums do not depend on arrival order,
and their MetricRecords are cut to the keys all of them share (Flower's FedAvg insists on
equal keys). If fewer than ``min_valid_replies`` remain, the wrapper's ``aggregate_train``
returns ``(None, None)`` and Flower's loop keeps the previous global model; the log says so.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from logging import INFO, WARNING

import numpy as np
from flwr.app import Array, ArrayRecord, Message, MetricRecord
from flwr.common import log

from umeda_flwr.aggregation import array_values
from umeda_flwr.config import NORM_ACTIONS, UmedaConfig
from umeda_flwr.privacy.accounting import run_calibration
from umeda_flwr.privacy.spdp import CLIP_ROUNDING
from umeda_flwr.upload import layout_of_round

# Tail of the Gaussian noise norm: an honest client's ||noise|| exceeds
# sqrt(tr Sigma) + NOISE_TAIL * sigma_max with probability <= exp(-NOISE_TAIL**2 / 2) = e^-50.
NOISE_TAIL = 10.0
# Drop kinds; "error" replies are already logged by Flower's strategies and the metering.
ERROR, MISSING, MALFORMED, NON_FINITE, NORM = "error", "missing", "malformed", "non-finite", "norm"
_SHOWN = 4
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class ReplyRules:
    """What a reply must satisfy to be aggregated.

    Attributes
    ----------
    min_valid_replies : int
        Fewest valid train replies a round aggregates; with fewer the previous model is kept
        (and the federated evaluation of that round is skipped likewise).
    max_update_norm : float or None
        Bound on ``||reply - global||_2`` over ``covered_keys``; None: no absolute bound.
    covered_keys : frozenset of str or None
        Keys ``max_update_norm`` covers; None: every key.
    max_relative_update : float or None
        Bound on the update's norm over the keys *not* covered, as a multiple of the
        global model's norm on those keys (at least 1); None or 0: no relative bound.
    norm_action : str
        ``"drop"`` an update beyond a bound, or ``"clip"`` it onto the bound.
    bound_name : str
        What ``max_update_norm`` is, for the log (e.g. "clip 1 + noise").

    """

    min_valid_replies: int = 1
    max_update_norm: float | None = None
    covered_keys: frozenset[str] | None = None
    max_relative_update: float | None = None
    norm_action: str = "drop"
    bound_name: str = "max_update_norm"

    def __post_init__(self) -> None:
        if self.min_valid_replies < 1:
            raise ValueError(f"min_valid_replies must be >= 1, got {self.min_valid_replies}")
        if self.max_update_norm is not None and not self.max_update_norm > 0:
            raise ValueError(f"max_update_norm must be > 0 or None, got {self.max_update_norm}")
        if self.max_relative_update is not None and self.max_relative_update < 0:
            raise ValueError(f"max_relative_update must be >= 0, got {self.max_relative_update}")
        if self.norm_action not in NORM_ACTIONS:
            raise ValueError(f"norm_action must be one of {NORM_ACTIONS}, got {self.norm_action!r}")

    def describe(self) -> str:
        """The rules in one line, for the run's summary."""
        parts = [f"at least {self.min_valid_replies} valid train replies"]
        if self.max_update_norm is not None:
            keys = "every key" if self.covered_keys is None else f"{len(self.covered_keys)} keys"
            parts.append(f"update norm <= {self.max_update_norm:.4g} on {keys} ({self.bound_name})")
        if self.max_relative_update:
            parts.append(f"other keys <= {self.max_relative_update:g} x the global norm")
        if len(parts) > 1:
            parts.append(f"{self.norm_action} beyond a bound")
        return "; ".join(parts)


def noise_norm_bound(
    clip: float, noise_std: Mapping[str, float], sizes: Mapping[str, int], tail: float = NOISE_TAIL
) -> float:
    """Largest update norm an honest clipped-and-noised client sends, but with prob. e^-50.

    The upload is ``clipped + noise`` with ``||clipped|| <= clip`` and independent Gaussian
    noise of std ``noise_std[k]`` on the ``sizes[k]`` coordinates of key ``k``. The norm of a
    Gaussian vector is ``sigma_max``-Lipschitz in a standard normal one, so it exceeds its
    mean bound ``sqrt(sum_k std_k^2 n_k)`` by ``tail * sigma_max`` with probability at most
    ``exp(-tail^2 / 2)``.
    """
    trace = sum(noise_std[k] ** 2 * sizes[k] for k in sizes)
    sigma_max = max((noise_std[k] for k in sizes), default=0.0)
    return clip + math.sqrt(trace) + tail * sigma_max


@dataclass(frozen=True)
class Drop:
    """One reply that was not aggregated as sent (dropped, or clipped onto a bound)."""

    server_round: int
    phase: str
    node_id: int
    partition_id: int | None
    kind: str
    reason: str
    action: str = "dropped"

    def __str__(self) -> str:
        who = f"node {self.node_id}"
        if self.partition_id is not None:
            who += f" (partition {self.partition_id})"
        where = f"round {self.server_round} {self.phase}"
        return f"{where}: {self.action} reply of {who}: {self.reason}"


@dataclass
class _Sent:
    nodes: set[int] = field(default_factory=set)
    arrays: dict[str, ArrayRecord] = field(default_factory=dict)
    # The grid sets each message's id when it pushes it, i.e. after ``expect``.
    messages: list[Message] = field(default_factory=list)

    def origin(self, reply: Message) -> int:
        """The node a reply answers for: a SuperLink-made error reply comes from node 1."""
        for sent in self.messages:
            if sent.metadata.message_id and (
                sent.metadata.message_id == reply.metadata.reply_to_message_id
            ):
                return sent.metadata.dst_node_id
        return reply.metadata.src_node_id


class ReplyValidator:
    """Checks one strategy's replies against :class:`ReplyRules`; see the module docstring.

    Parameters
    ----------
    rules : ReplyRules
        What a valid reply is.
    arrayrecord_key, weighted_by_key : str
        The strategy's record name of the model and its weight metric.
    on_drop : callable, optional
        Called with every :class:`Drop` (e.g. to record it in the round's results).
    partitions : mapping of int to int, optional
        Node ID -> partition ID as the nodes reported them before round 1
        (``umeda_flwr.sampling.query_partitions``), so that a node whose first reply is an
        error is named by its partition too; replies that carry their partition add to it.

    """

    def __init__(
        self,
        rules: ReplyRules,
        *,
        arrayrecord_key: str = "arrays",
        weighted_by_key: str = "num-examples",
        on_drop: Callable[[Drop], None] | None = None,
        partitions: Mapping[int, int] | None = None,
    ) -> None:
        self.rules = rules
        self.arrayrecord_key = arrayrecord_key
        self.weighted_by_key = weighted_by_key
        self.on_drop = on_drop
        #: Drops of the last ``filter`` call.
        self.drops: list[Drop] = []
        self._sent: dict[str, _Sent] = {}
        self._partitions: dict[int, int] = dict(partitions or {})
        self._reference: dict[str, np.ndarray] | None = None

    def expect(self, phase: str, messages: Iterable[Message]) -> list[Message]:
        """Remember the nodes asked in ``phase`` and the records sent to them."""
        messages = list(messages)
        sent = _Sent()
        sent.messages = messages
        for m in messages:
            sent.nodes.add(m.metadata.dst_node_id)
            if m.has_content():
                sent.arrays.update(m.content.array_records)
        self._sent[phase] = sent
        if phase == "train":
            self._reference = None
            record = sent.arrays.get(self.arrayrecord_key)
            if record is not None:
                self._reference = {k: array_values(v) for k, v in record.items()}
                layout = layout_of_round(messages)
                if layout is not None:  # replies hold the layout's keys, updates from its origin
                    self._reference = layout.reference(self._reference)
        return messages

    def filter(self, server_round: int, phase: str, replies: Iterable[Message]) -> list[Message]:
        """The replies that pass, sorted by (partition id, node id); logs every drop."""
        replies = list(replies)
        self.drops = []
        sent = self._sent.pop(phase, None)
        origin = {id(m): sent.origin(m) if sent else m.metadata.src_node_id for m in replies}
        for m in replies:
            pid = _partition_id(m)
            if pid is not None:
                self._partitions[origin[id(m)]] = pid
        kept: list[Message] = []
        for m in replies:
            outcome = self._check(m, phase)
            if outcome is None:
                kept.append(m)
                continue
            kind, reason, clipped = outcome
            self._drop(server_round, phase, origin[id(m)], kind, reason, clipped)
            if clipped is not None:
                kept.append(clipped)
        if sent is not None:
            answered = set(origin.values())
            for node in sorted(sent.nodes - answered):
                self._drop(server_round, phase, node, MISSING, "no reply (timed out or lost)")
        kept.sort(key=self._order)
        _share_metric_keys(kept, server_round, phase)
        return kept

    def _order(self, m: Message) -> tuple[int, int]:
        node = m.metadata.src_node_id
        pid = _partition_id(m)
        return (pid if pid is not None else self._partitions.get(node, 2**62), node)

    def _drop(
        self,
        server_round: int,
        phase: str,
        node: int,
        kind: str,
        reason: str,
        clipped: Message | None = None,
    ) -> None:
        drop = Drop(
            server_round,
            phase,
            node,
            self._partitions.get(node),
            kind,
            reason,
            "clipped" if clipped is not None else "dropped",
        )
        self.drops.append(drop)
        log(WARNING, "Reply validation: %s", drop)
        if self.on_drop is not None:
            self.on_drop(drop)

    def _check(self, m: Message, phase: str) -> tuple[str, str, Message | None] | None:
        if m.has_error():
            return ERROR, f"error reply (code {m.error.code}): {_short(m.error.reason)}", None
        if not m.has_content():
            return MALFORMED, "reply has neither content nor an error", None
        content = m.content
        problem = self._check_metrics(content.metric_records)
        if problem is None and phase == "train":
            problem = self._check_array_records(content.array_records)
        if problem is not None:
            return (*problem, None)
        if phase == "train" and self._reference is not None:
            return self._check_norm(m)
        return None

    def _check_metrics(self, records: Mapping[str, MetricRecord]) -> tuple[str, str] | None:
        if len(records) != 1:
            return MALFORMED, f"expected exactly one MetricRecord, got {len(records)}"
        metrics = next(iter(records.values()))
        if self.weighted_by_key not in metrics:
            return MALFORMED, f"MetricRecord lacks the weight '{self.weighted_by_key}'"
        weight = metrics[self.weighted_by_key]
        if isinstance(weight, list) or not (math.isfinite(weight) and weight > 0):
            return MALFORMED, f"'{self.weighted_by_key}' must be a positive number, got {weight!r}"
        for key, value in metrics.items():
            values = value if isinstance(value, list) else [value]
            if not all(math.isfinite(v) for v in values):
                return NON_FINITE, f"non-finite metric '{key}' = {value!r}"
        return None

    def _check_array_records(self, records: Mapping[str, ArrayRecord]) -> tuple[str, str] | None:
        if self.arrayrecord_key not in records:
            return MALFORMED, f"no ArrayRecord '{self.arrayrecord_key}'"
        for name, record in records.items():
            reference = self._reference if name == self.arrayrecord_key else None
            problem = _check_arrays(record, reference)
            if problem is not None:
                kind, reason = problem
                prefix = "" if name == self.arrayrecord_key else f"ArrayRecord '{name}': "
                return kind, prefix + reason
        return None

    def _check_norm(self, m: Message) -> tuple[str, str, Message | None] | None:
        rules, ref = self.rules, self._reference
        assert ref is not None
        arrays = {k: array_values(v) for k, v in m.content[self.arrayrecord_key].items()}
        floats = [k for k in ref if np.issubdtype(ref[k].dtype, np.floating)]
        delta = {k: arrays[k].astype(np.float64) - ref[k].astype(np.float64) for k in floats}
        covered: list[str] = []
        bounds: list[tuple[list[str], float, str]] = []
        if rules.max_update_norm is not None:
            covered = [k for k in floats if rules.covered_keys is None or k in rules.covered_keys]
            bounds.append((covered, rules.max_update_norm, rules.bound_name))
        rest = [k for k in floats if k not in set(covered)]
        if rules.max_relative_update and rest:
            scale = max(_norm({k: ref[k] for k in rest}), 1.0)
            bound = rules.max_relative_update * scale
            what = f"{rules.max_relative_update:g} x the global model's norm {scale:.4g}"
            bounds.append((rest, bound, what))
        excess = []
        for keys, bound, what in bounds:
            norm = _norm({k: delta[k] for k in keys})
            if norm > bound:
                excess.append((keys, norm, bound, what))
        if not excess:
            return None
        reason = "; ".join(
            f"update norm {norm:.4g} exceeds {bound:.4g} ({what})"
            for _, norm, bound, what in excess
        )
        if rules.norm_action == "drop":
            return NORM, reason, None
        for keys, norm, bound, _ in excess:
            for k in keys:
                delta[k] *= bound / norm
        clipped = {
            k: (ref[k] + delta[k]).astype(ref[k].dtype) if k in delta else arrays[k] for k in arrays
        }
        m.content[self.arrayrecord_key] = ArrayRecord(
            {k: Array(np.ascontiguousarray(v)) for k, v in clipped.items()}
        )
        return NORM, reason + "; clipped onto the bound", m


def _check_arrays(
    record: ArrayRecord, reference: Mapping[str, np.ndarray] | None
) -> tuple[str, str] | None:
    if reference is not None:
        missing = sorted(set(reference) - set(record))
        if missing:
            return MALFORMED, f"missing array(s) {_few(missing)}"
        unexpected = sorted(set(record) - set(reference))
        if unexpected:
            return MALFORMED, f"unexpected array(s) {_few(unexpected)}"
    for key, array in record.items():
        try:
            value = array_values(array)
        except Exception as err:  # noqa: BLE001 - any decoding failure is the client's fault
            return MALFORMED, f"array '{key}' cannot be decoded: {err}"
        if reference is not None:
            want = reference[key]
            if value.shape != want.shape or value.dtype != want.dtype:
                return MALFORMED, (
                    f"array '{key}' has shape {value.shape} dtype {value.dtype}, expected "
                    f"shape {want.shape} dtype {want.dtype}"
                )
        if value.dtype.kind not in "biufc":
            return MALFORMED, f"array '{key}' has non-numeric dtype {value.dtype}"
        if value.dtype.kind in "fc" and not np.isfinite(value).all():
            bad = int(value.size - np.isfinite(value).sum())
            return NON_FINITE, f"{bad} non-finite value(s) in array '{key}'"
    return None


def _share_metric_keys(replies: list[Message], server_round: int, phase: str) -> None:
    """Cut every reply's MetricRecord to the keys all share (FedAvg needs equal keys)."""
    if len(replies) < 2:
        return
    key_sets = [set(next(iter(m.content.metric_records.values())).keys()) for m in replies]
    common = set.intersection(*key_sets)
    if all(keys == common for keys in key_sets):
        return
    counts = Counter(k for keys in key_sets for k in keys - common)
    log(
        INFO,
        "Reply validation: round %d %s: metrics %s are not in every reply and are not averaged",
        server_round,
        phase,
        sorted(counts),
    )
    for m in replies:
        name = next(iter(m.content.metric_records))
        metrics = m.content.metric_records[name]
        m.content[name] = MetricRecord({k: v for k, v in metrics.items() if k in common})


def _partition_id(m: Message) -> int | None:
    if not m.has_content():
        return None
    for record in m.content.config_records.values():
        value = record.get("partition-id")
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return None


def _norm(arrays: Mapping[str, np.ndarray]) -> float:
    return math.sqrt(sum(float(np.square(v, dtype=np.float64).sum()) for v in arrays.values()))


def _short(reason: str, limit: int = 300) -> str:
    """One line of an error reason: a remote traceback's last line, without colour codes."""
    lines = [line.strip() for line in _ANSI.sub("", str(reason)).splitlines() if line.strip()]
    line = lines[-1] if lines else ""
    if len(lines) > 1:
        line = line.removesuffix("'>")
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _few(keys: list[str]) -> str:
    shown = ", ".join(repr(k) for k in keys[:_SHOWN])
    return shown + (f" (+{len(keys) - _SHOWN} more)" if len(keys) > _SHOWN else "")


def rules_from_config(
    cfg: UmedaConfig,
    global_state: Mapping[str, np.ndarray],
    kernel_keys: Iterable[str] = (),
) -> ReplyRules:
    """The run's :class:`ReplyRules` from its ``validation.`` and ``privacy.`` settings.

    With client DP on, an honest upload is the clipped update plus the noise the client adds
    (all of it with local noise, none with ``central``; with ``distributed`` the bound allows
    all of it too, since a round's share ``1/sqrt(K)`` grows when fewer clients are sampled),
    so its norm over the clipped keys (all, or the kernel blocks with ``privacy.scope =
    "kernel"``) is bounded by :func:`noise_norm_bound`; keys DP does not cover get the
    relative bound ``validation.max-relative-update``.
    ``validation.max-update-norm > 0`` replaces the DP bound by a flat one over every key.
    """
    v, p = cfg.validation, cfg.privacy
    sizes = {
        k: int(np.asarray(a).size)
        for k, a in global_state.items()
        if np.issubdtype(np.asarray(a).dtype, np.floating)
    }
    bound, covered, name = None, None, "validation.max-update-norm"
    if v.max_update_norm > 0:
        bound = v.max_update_norm
    elif p.mechanism != "none":
        kernels = set(kernel_keys)
        keys = set(sizes) if p.scope == "all" else kernels & set(sizes)
        sigma = run_calibration(cfg).sigma_sig
        std = {
            k: sigma * (p.kappa if p.mechanism == "spdp" and k in kernels else 1.0) for k in keys
        }
        bound = noise_norm_bound(p.clip, std, {k: sizes[k] for k in keys})
        name = f"clip {p.clip:g} + {p.mechanism} noise of sigma_sig {sigma:.4g}"
        if p.mechanism == "central":  # the clients clip; the server adds the noise
            bound = p.clip * (1 + CLIP_ROUNDING)
            name = f"clip {p.clip:g}, central noise added by the server"
        covered = frozenset(keys)
    return ReplyRules(
        min_valid_replies=v.min_valid_replies,
        max_update_norm=bound,
        covered_keys=covered,
        max_relative_update=v.max_relative_update or None,
        norm_action=v.norm_action,
        bound_name=name,
    )


__all__ = [
    "NORM_ACTIONS",
    "Drop",
    "ReplyRules",
    "ReplyValidator",
    "noise_norm_bound",
    "rules_from_config",
]
