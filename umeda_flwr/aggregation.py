"""Server-side aggregation of UMEDA updates, framework-free (Alg. UMEDA, server part).

- :func:`modality_aware_average` (DESIGN 3.8): each key is averaged over the clients that
  trained it, weighted by their examples; a key nobody trained keeps its global value. A
  Wi-Fi-only client's untouched LiDAR tokenizer therefore does not drag the average back.
- :func:`aggregate_kernels` (DESIGN 3.1, 3.9, 3.10): every SGLT layer's kernel block
  ``theta_M`` (its value projection) is updated by Diff-GNO. Each client's update
  ``Delta M_k`` is projected onto the global top-r singular bases, the per-layer ``r x r``
  coefficients of one client are concatenated into one diffusion state (so layers never mix
  across clients, and one score model sees the joint law of all layers), the consensus is
  mapped back with ``U_r Theta* W_r^T``, optionally plus the weighted mean of the
  out-of-subspace residual, and applied with server step ``eta_s``. Without an aggregator
  the consensus is the example-weighted mean of the states ("top-r-mean": the paper's
  Table a_agg row that keeps Diff-GNO's projection and drops its diffusion).
- :class:`ServerMomentum`: FedAvgM's heavy-ball step on a few keys (the Wi-Fi locator's:
  docs/model.md, row u of "The last gaps of the Quickstart").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import torch

from umeda_flwr.config import RESIDUALS
from umeda_flwr.diffusion.diffgno import DiffGNOAggregator, project, reconstruct, singular_bases

SPECTRAL_AGGREGATIONS = ("diffgno", "top-r-mean")  # the ones that go through aggregate_kernels


class ServerMomentum:
    """FedAvgM's server step (Hsu et al. 2019, server lr 1) on the keys ``keys`` only.

    Per key, with ``x`` the model the clients were sent and ``mean`` the round's aggregate:
    ``v <- beta v + (mean - x)`` and the new value is ``x + v``, in float64, cast back to the
    key's dtype. A key that no reply trained this round keeps its value and its velocity, so
    a round without Wi-Fi clients does not move the locator on momentum alone. The
    velocity is the server state a resumed run needs (:meth:`state_dict`).
    """

    def __init__(self, keys: Sequence[str], beta: float) -> None:
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"server momentum must be in [0, 1), got {beta}")
        if not keys:
            raise ValueError("server momentum needs at least one key")
        self.keys = list(keys)
        self.beta = beta
        self.velocity: dict[str, np.ndarray] = {}

    def step(
        self,
        sent: Mapping[str, np.ndarray],
        mean: Mapping[str, np.ndarray],
        trained: set[str],
    ) -> dict[str, np.ndarray]:
        """``mean`` with the momentum step applied to every key of ``keys`` in ``trained``."""
        missing = [k for k in self.keys if k not in sent or k not in mean]
        if missing:
            raise KeyError(f"server momentum keys missing from the model: {missing[:3]}")
        out = dict(mean)
        for key in self.keys:
            if key not in trained:
                continue
            x = np.asarray(sent[key], dtype=np.float64)
            delta = np.asarray(mean[key], dtype=np.float64) - x
            previous = self.velocity.get(key)
            velocity = delta if previous is None else self.beta * previous + delta
            self.velocity[key] = velocity
            out[key] = (x + velocity).astype(np.asarray(mean[key]).dtype)
        return out

    def state_dict(self) -> dict[str, Any]:
        """The velocity of every key that has one, as tensors (what a checkpoint stores)."""
        return {"velocity": {k: torch.from_numpy(v.copy()) for k, v in self.velocity.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        unknown = sorted(set(state["velocity"]) - set(self.keys))
        if unknown:
            raise KeyError(f"saved server momentum for keys this strategy has not: {unknown[:3]}")
        self.velocity = {k: v.numpy().astype(np.float64) for k, v in state["velocity"].items()}

    def __repr__(self) -> str:
        return f"ServerMomentum(beta={self.beta}, keys={len(self.keys)})"


def modality_aware_average(
    global_state: Mapping[str, np.ndarray],
    client_states: Sequence[Mapping[str, np.ndarray]],
    trained: Sequence[set[str]],
    weights: Sequence[float],
    *,
    keys: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Per-key weighted mean over the clients that trained the key (all ``keys`` by default)."""
    if not len(client_states) == len(trained) == len(weights):
        raise ValueError("client_states, trained and weights must have one entry per client")
    out: dict[str, np.ndarray] = {}
    for key in global_state if keys is None else keys:
        idx = [i for i, t in enumerate(trained) if key in t]
        if not idx:
            out[key] = np.array(global_state[key], copy=True)
            continue
        w = np.asarray([weights[i] for i in idx], dtype=np.float64)
        w = w / w.sum()
        # Accumulate client by client in float64 into one key-sized buffer instead of stacking
        # all clients in float64 first: the buffers stay in cache. The stack (n x the key, in
        # float64) and its tensordot were over half of a 40-client UMEDA round of the
        # paper-size model (measured, `umeda bench round`: 0.25 s of 0.60 s, now ~0.1 s).
        mean = np.multiply(client_states[idx[0]][key], w[0], dtype=np.float64)
        term = np.empty_like(mean)
        for i, wi in zip(idx[1:], w[1:], strict=True):
            np.multiply(client_states[i][key], wi, out=term, dtype=np.float64)
            mean += term
        out[key] = mean.astype(np.asarray(global_state[key]).dtype)
    return out


class RobustRule(Protocol):
    """A Byzantine-robust aggregation rule over clients' flat vectors (strategies/robust.py)."""

    def __call__(
        self, stack: np.ndarray, weights: np.ndarray, trusted: np.ndarray | None = None
    ) -> np.ndarray:
        """The aggregate ``(D,)`` of the rows of ``stack`` ``(n, D)`` (float64).

        ``trusted`` (a bool per row, or None) says which of these clients the rule trusted on
        the keys every client trained (:meth:`trust`); a group too small for the rule may
        aggregate over those only.
        """
        ...

    def keep(self, stack: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Indices of the rows the rule trusts (for an aggregator that needs each client)."""
        ...

    def trust(self, stack: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The aggregate of a group every client holds, and whom the rule trusts there.

        The second is a bool per row, or None where the rule cannot tell.
        """
        ...


def robust_average(
    global_state: Mapping[str, np.ndarray],
    client_states: Sequence[Mapping[str, np.ndarray]],
    trained: Sequence[set[str]],
    weights: Sequence[float],
    rule: RobustRule,
    *,
    keys: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """:func:`modality_aware_average` with ``rule`` in place of the weighted mean.

    Keys are grouped by the set of clients that trained them (a Wi-Fi-only client's keys
    apart from a LiDAR client's), and ``rule`` sees each group's concatenated values over
    its clients, so a rule that selects clients (Krum) selects them on whole updates of the
    keys they share. The group every client holds (the shared encoder and heads) is
    aggregated first, and the clients the rule trusts there (:meth:`RobustRule.trust`) are
    passed to every other group's call: a group too small for the rule can aggregate over
    them, since a client that is hostile on one sensor's keys has to send something on the
    shared ones too. A key nobody trained keeps its global value.
    """
    if not len(client_states) == len(trained) == len(weights):
        raise ValueError("client_states, trained and weights must have one entry per client")
    groups = key_groups(global_state if keys is None else keys, trained)
    everyone = tuple(range(len(client_states)))
    w = np.asarray(weights, dtype=np.float64)

    def stack_of(holders: tuple[int, ...], group: list[str]) -> np.ndarray:
        return np.stack(
            [
                np.concatenate([np.asarray(client_states[i][k], np.float64).ravel() for k in group])
                for i in holders
            ]
        )

    trusted: np.ndarray | None = None
    shared: np.ndarray | None = None
    trust = getattr(rule, "trust", None)  # a bare function of (stack, weights) has none
    if everyone in groups and trust is not None:
        shared, trusted = trust(stack_of(everyone, groups[everyone]), w)
    out: dict[str, np.ndarray] = {}
    for holders, group in groups.items():
        if not holders:
            out.update({k: np.array(global_state[k], copy=True) for k in group})
            continue
        if holders == everyone and shared is not None:
            merged = shared
        else:
            stack = stack_of(holders, group)
            if trusted is None:
                merged = rule(stack, w[list(holders)])
            else:
                merged = rule(stack, w[list(holders)], trusted[list(holders)])
        start = 0
        for key in group:
            ref = np.asarray(global_state[key])
            out[key] = merged[start : start + ref.size].reshape(ref.shape).astype(ref.dtype)
            start += ref.size
    return out


def key_groups(
    keys: Iterable[str], trained: Sequence[set[str]]
) -> dict[tuple[int, ...], list[str]]:
    """``keys`` grouped by who trained them: ``(indices into trained) -> keys``, in key order.

    The groups :func:`robust_average` aggregates; with ``trained`` listed per partition the
    tuples are partition IDs (what ``Robust.announce`` names before round 1).
    """
    groups: dict[tuple[int, ...], list[str]] = {}
    for key in keys:
        groups.setdefault(tuple(i for i, t in enumerate(trained) if key in t), []).append(key)
    return groups


def key_summary(keys: Sequence[str], most: int = 4) -> str:
    """A few keys named by their first two dotted parts (``tokenizers.wifi-csi.*``)."""
    heads: list[str] = []
    for key in keys:
        parts = key.split(".")
        head = ".".join(parts[:2]) + (".*" if len(parts) > 2 else "")
        if head not in heads:
            heads.append(head)
    shown = ", ".join(heads[:most])
    return shown if len(heads) <= most else f"{shown} and {len(heads) - most} more"


def trimmed_mean(stack: np.ndarray, cut: int) -> np.ndarray:
    """The mean of each column of ``stack`` ``(n, D)`` without its ``cut`` lowest and highest.

    Flower's ``trim_mean`` with the count given instead of a share (the same partition and
    mean, so equal to it where ``cut = int(share * n)``); needs ``n > 2 cut``.
    """
    n = len(stack)
    if not 0 <= 2 * cut < n:
        raise ValueError(f"cannot cut {cut} values at each end of {n}")
    part = np.partition(stack, (cut, n - cut - 1), axis=0)
    return np.mean(part[cut : n - cut], axis=0)


def npy_view(data: bytes, dtype: str, shape: Sequence[int]) -> np.ndarray | None:
    """Read-only array over the bytes of a C-order ``.npy`` file, or None if it is not one.

    Flower's ``Array`` keeps each array as ``.npy`` bytes, and ``Array.numpy()`` parses the
    header with ``ast.literal_eval`` and copies the data: for a 40-client round of the
    62-array paper-size model that was ~0.1 s of the server's work (measured, ``umeda bench
    round``; it is most of a FedAvg round). This returns a zero-copy
    view instead when the header is version 1-3, C order, and its data has exactly the
    ``dtype`` and ``shape`` the record declares; otherwise None (the caller falls back to
    ``numpy()``).
    """
    raw = memoryview(data)
    if len(raw) < 10 or raw[:6] != b"\x93NUMPY" or raw[6] not in (1, 2, 3):
        return None
    if raw[6] == 1:
        start, header_len = 10, int.from_bytes(raw[8:10], "little")
    else:
        start, header_len = 12, int.from_bytes(raw[8:12], "little")
    header = bytes(raw[start : start + header_len])
    try:
        kind = np.dtype(dtype)
    except TypeError:
        return None
    shape = tuple(int(n) for n in shape)
    declared = f"'descr': '{kind.str}', 'fortran_order': False, 'shape': {shape}, ".encode()
    if kind.hasobject or not header.startswith(b"{" + declared):
        return None
    count = math.prod(shape)
    offset = start + header_len
    if len(raw) - offset != count * kind.itemsize:
        return None
    return np.frombuffer(raw, dtype=kind, count=count, offset=offset).reshape(shape)


def array_values(array: Any) -> np.ndarray:
    """The values of a Flower ``Array``: a read-only zero-copy view where possible.

    Falls back to ``array.numpy()`` (a header parse and a copy) when :func:`npy_view` cannot
    read the bytes.
    """
    view = npy_view(array.data, array.dtype, array.shape)
    return array.numpy() if view is None else view


def aggregate_kernels(
    global_kernels: Mapping[str, np.ndarray],
    client_kernels: Sequence[Mapping[str, np.ndarray]],
    weights: Sequence[float],
    *,
    aggregator: DiffGNOAggregator | None,
    rank: int,
    eta_s: float = 1.0,
    residual: str = "drop",
    robust: RobustRule | None = None,
) -> dict[str, np.ndarray]:
    """New kernel blocks ``theta_M + eta_s * Delta M*`` from the clients' kernels.

    ``global_kernels`` maps each layer's kernel key to its ``d x d`` global value; every
    client in ``client_kernels`` has all of them (every client trains the encoder).
    ``aggregator=None`` takes the ``weights``-weighted mean of the states as the consensus
    instead of a Diff-GNO sample; with ``residual="fedavg"`` that is exactly FedAvg on the
    kernels, with ``"drop"`` it is FedAvg restricted to the top-r subspaces. A ``robust``
    rule replaces that mean by its robust aggregate of the states, and with an aggregator
    hands Diff-GNO only the states it keeps (``residual`` must then be ``"drop"``).
    """
    if residual not in RESIDUALS:
        raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
    if not client_kernels:
        raise ValueError("no client kernels to aggregate")
    keys = list(global_kernels)
    w = torch.as_tensor(np.asarray(weights, dtype=np.float64))
    w = (w / w.sum()).to(torch.float32)
    bases, deltas, thetas = {}, {}, {}
    for key in keys:
        theta = thetas[key] = torch.tensor(np.asarray(global_kernels[key]), dtype=torch.float32)
        bases[key] = singular_bases(theta, rank)
        local = torch.from_numpy(
            np.stack([np.asarray(c[key], dtype=np.float32) for c in client_kernels])
        )
        deltas[key] = local - theta
    # One state per client: its per-layer coefficients side by side, (n, layers * r^2).
    states = torch.cat([project(deltas[k], *bases[k]) for k in keys], dim=1)
    if robust is not None and residual != "drop":
        raise ValueError("a robust kernel rule needs residual='drop'")
    if robust is not None:
        flat, w64 = states.double().numpy(), np.asarray(weights, dtype=np.float64)
        if aggregator is None:
            consensus = torch.from_numpy(robust(flat, w64)).to(torch.float32)
        else:
            consensus = aggregator.aggregate(states[torch.as_tensor(robust.keep(flat, w64))])
    elif aggregator is None:
        consensus = torch.mv(states.T, w)
    else:
        consensus = aggregator.aggregate(states)
    out = {}
    for i, key in enumerate(keys):
        theta_star = consensus[i * rank * rank : (i + 1) * rank * rank]
        update = reconstruct(theta_star, *bases[key])
        if residual == "fedavg":
            # The projection is linear, so the mean of the out-of-subspace parts is the
            # out-of-subspace part of the mean: one d x d product instead of one per client.
            mean = torch.tensordot(w, deltas[key], dims=1)
            outside = mean - reconstruct(project(mean, *bases[key]), *bases[key])
            update = update + outside
        dtype = np.asarray(global_kernels[key]).dtype
        out[key] = (thetas[key] + eta_s * update).numpy().astype(dtype)
    return out
