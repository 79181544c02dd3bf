"""What a client's train reply holds: the upload layout (``privacy.trainable``, ``privacy.upload``).

By default a reply carries the whole model state, so every stock Flower strategy can
aggregate it. Two settings make it smaller, and what is sent is what DP clips and noises:

- ``privacy.trainable`` other than ``all``: the reply holds only the keys clients train; the
  rest would go back exactly as received.
- ``privacy.upload = "spectral"``: each SGLT kernel block ``theta_M`` (``d x d``) is sent as its
  rank-``r`` coefficients ``U_r^T (M_local - theta_M) W_r`` (``r x r``), in the global kernel's
  top-``r`` singular bases: exactly the state Diff-GNO and ``top-r-mean`` aggregate
  (``umeda_flwr.aggregation.aggregate_kernels``), so the server loses nothing they use.

:class:`UploadLayout` is that mapping, framework-free: :meth:`~UploadLayout.encode` (client),
:meth:`~UploadLayout.reference` (the upload of an unchanged model: the origin that a reply's
update, its clip and its noise are measured from) and :meth:`~UploadLayout.decode` (server:
back to a full state, which any strategy aggregates). Under the same key a kernel holds a
weight in a full reply and a coefficient *update* in a spectral one; :meth:`reference` has
zeros there, so ``upload - reference`` is the update either way.

The server chooses the layout and sends it with every train message (:meth:`to_records`,
:meth:`from_records`): the client then compresses with the server's own bases, and both sides
agree whatever their platforms' SVDs would have said.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from umeda_flwr.aggregation import array_values
from umeda_flwr.config import UmedaConfig
from umeda_flwr.diffusion.diffgno import singular_bases
from umeda_flwr.messages import UPLOAD_BASES, UPLOAD_RECORD
from umeda_flwr.nn.model import kernel_keys, trainable_keys

# Key suffixes of the bases in the layout's array record.
LEFT, RIGHT = ":u", ":w"


@dataclass(frozen=True)
class UploadLayout:
    """The keys a train reply holds and the kernel keys sent as spectral coefficients.

    Attributes
    ----------
    keys : tuple of str
        The reply's keys, in the model's order.
    bases : dict
        Kernel key -> ``(U_r, W_r)`` (float64, orthonormal columns) for each key sent as
        ``U_r^T delta W_r``; empty for a full upload.

    """

    keys: tuple[str, ...]
    bases: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = sorted(set(self.bases) - set(self.keys))
        if missing:
            raise ValueError(f"spectral keys {missing} are not among the layout's keys")
        for key, (u, w) in self.bases.items():
            if u.ndim != 2 or w.ndim != 2 or u.shape[1] != w.shape[1]:
                raise ValueError(
                    f"bases of {key!r} must be (d1, r) and (d2, r), got {u.shape}, {w.shape}"
                )

    @classmethod
    def build(
        cls,
        global_state: Mapping[str, Any],
        keys: Sequence[str],
        *,
        spectral: Sequence[str] = (),
        rank: int = 0,
    ) -> UploadLayout:
        """The layout for ``keys``, with ``spectral`` keys in ``global_state``'s top-``rank`` bases.

        The bases are Diff-GNO's, computed as ``aggregate_kernels`` computes them (float32
        ``singular_bases`` of the global kernel): the same subspace and signs the server
        projects the clients' kernels onto, so a decoded kernel projects back onto what was sent.
        """
        unknown = sorted(set(keys) - set(global_state))
        if unknown:
            raise ValueError(f"keys {unknown[:3]} are not in the global state")
        bases = {}
        for key in spectral:
            theta = torch.tensor(np.asarray(global_state[key]), dtype=torch.float32)
            u, w = singular_bases(theta, rank)
            bases[key] = (u.double().numpy(), w.double().numpy())
        return cls(tuple(keys), bases)

    def is_full(self, state_keys: Sequence[str]) -> bool:
        """Whether a reply in this layout is the whole state, unchanged (the default)."""
        return not self.bases and set(self.keys) == set(state_keys)

    def encode(
        self, received: Mapping[str, np.ndarray], local: Mapping[str, np.ndarray]
    ) -> dict[str, np.ndarray]:
        """The upload of a client that received ``received`` and trained it into ``local``."""
        out = {}
        for key in self.keys:
            value = np.asarray(local[key])
            if key in self.bases:
                u, w = self.bases[key]
                delta = value.astype(np.float64) - np.asarray(received[key], dtype=np.float64)
                value = (u.T @ delta @ w).astype(value.dtype)
            out[key] = value
        return out

    def reference(self, received: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The upload of an unchanged model: what an update is measured from."""
        out = {}
        for key in self.keys:
            value = np.asarray(received[key])
            if key in self.bases:
                rank = self.bases[key][0].shape[1]
                value = np.zeros((rank, rank), dtype=value.dtype)
            out[key] = value
        return out

    def decode(
        self, received: Mapping[str, np.ndarray], upload: Mapping[str, np.ndarray]
    ) -> dict[str, np.ndarray]:
        """The full state an upload stands for: ``theta + U_r c W_r^T`` and the rest as sent.

        Keys the layout leaves out are the received values (the client froze them).
        """
        out = {k: np.asarray(v) for k, v in received.items()}
        for key in self.keys:
            value = np.asarray(upload[key])
            out[key] = self.kernel(key, out[key], value) if key in self.bases else value
        return out

    def kernel(self, key: str, theta: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        """The kernel ``theta + U_r c W_r^T`` that spectral key ``key``'s coefficients stand for."""
        u, w = self.bases[key]
        theta = np.asarray(theta)
        update = u @ np.asarray(coefficients, dtype=np.float64) @ w.T
        return (theta.astype(np.float64) + update).astype(theta.dtype)

    def to_records(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The layout as a config mapping and an array mapping, to send with a message."""
        config: dict[str, Any] = {"keys": list(self.keys)}
        if self.bases:  # Flower's records cannot hold an empty list
            config["spectral"] = list(self.bases)
        arrays = {}
        for key, (u, w) in self.bases.items():
            arrays[key + LEFT] = np.ascontiguousarray(u)
            arrays[key + RIGHT] = np.ascontiguousarray(w)
        return config, arrays

    @classmethod
    def from_records(
        cls, config: Mapping[str, Any], arrays: Mapping[str, np.ndarray]
    ) -> UploadLayout:
        """The layout :meth:`to_records` wrote; ValueError if the records do not make one."""
        try:
            keys = [str(k) for k in config["keys"]]
            spectral = [str(k) for k in config.get("spectral", [])]
            bases = {
                k: (np.asarray(arrays[k + LEFT]), np.asarray(arrays[k + RIGHT])) for k in spectral
            }
        except (KeyError, TypeError) as err:
            raise ValueError(f"incomplete upload layout: missing {err}") from None
        return cls(tuple(keys), bases)


def run_layout(cfg: UmedaConfig, model: torch.nn.Module) -> UploadLayout | None:
    """The layout ``privacy.trainable`` and ``privacy.upload`` give ``model``; None: all of it.

    Its bases are the model's current kernels'; the server builds each round's anew.
    """
    state = numpy_state(model.state_dict())
    keys = trainable_keys(model, cfg.privacy.trainable)
    spectral = kernel_keys(keys) if cfg.privacy.upload == "spectral" else []
    layout = UploadLayout.build(state, keys, spectral=spectral, rank=cfg.diffusion.rank)
    return None if layout.is_full(list(state)) else layout


def layout_of(content: Any) -> UploadLayout | None:
    """The layout a train message's content (a Flower ``RecordDict``) asks for; None: all.

    ValueError if its records do not make a layout.
    """
    configs = content.config_records
    if UPLOAD_RECORD not in configs:
        return None
    record = content.array_records.get(UPLOAD_BASES)
    arrays = {} if record is None else {k: array_values(v) for k, v in record.items()}
    return UploadLayout.from_records(configs[UPLOAD_RECORD], arrays)


def layout_of_round(messages: Iterable[Any]) -> UploadLayout | None:
    """The layout a round's train messages ask for (the same for all), or None: all keys."""
    return next((layout_of(m.content) for m in messages if m.has_content()), None)


def numpy_state(state: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A state dict as numpy arrays on the CPU (what a layout encodes and decodes)."""
    return {k: v.detach().cpu().numpy() for k, v in state.items()}


__all__ = ["UploadLayout", "layout_of", "layout_of_round", "numpy_state", "run_layout"]
