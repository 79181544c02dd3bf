"""The multi-modal SGLT model: tokenizers, a stack of SGLT layers, three task heads.

Every modality present on a sample is tokenized, tagged with a learned modality
embedding and concatenated into one token sequence behind a summary token; missing
streams and padded points are masked out of attention. The heads read the summary
token and the masked mean of the encoded tokens and predict location, a root-relative
pose (placed at the predicted location, so absolute MPJPE includes localization) and
the action.

Federated blocks (DESIGN.md 3.1): each SGLT layer's value projection
``layers.<i>.attn.value.weight`` is the kernel block ``theta_M``; every other key
goes through FedAvg. Tokenizer keys are trained only by clients with that sensor.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from umeda_flwr.config import ModelConfig
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS
from umeda_flwr.nn.attention import MultiHeadAttention
from umeda_flwr.nn.tokenizers import build_tokenizer

KERNEL_SUFFIX = ".attn.value.weight"
# The location head predicts in units of this many metres: rooms are metres wide, and an
# O(1) output scale lets AdamW reach the far side of a room in a few hundred steps.
LOCATION_UNIT_M = 4.0


@dataclass
class SensorBatch:
    """Torch view of a :class:`~umeda_flwr.data.types.SensingData` slice (inputs only)."""

    inputs: dict[str, Tensor]
    masks: dict[str, Tensor]
    present: dict[str, Tensor]

    def __len__(self) -> int:
        return len(next(iter(self.present.values())))


@dataclass
class ModelOutput:
    """Predictions: pose ``(B, 17, 3)`` m, location ``(B, 2)`` m, action logits ``(B, C)``."""

    pose: Tensor
    location: Tensor
    action_logits: Tensor


class EncoderLayer(nn.Module):
    """Pre-norm transformer block whose attention is SGLT, LAT or softmax."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.attn = MultiHeadAttention(
            cfg.d_model,
            cfg.heads,
            kind=cfg.attention,
            num_features=cfg.features,
            gate=cfg.gate,
            tau=cfg.tau,
            beta=cfg.beta,
            rank=cfg.rank or None,
        )
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, 2 * cfg.d_model),
            nn.GELU(),
            nn.Linear(2 * cfg.d_model, cfg.d_model),
        )

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """Attend over the unmasked tokens of ``x`` ``(B, L, d)``, then the MLP."""
        x = x + self.attn(self.norm1(x), key_mask=mask)
        return x + self.mlp(self.norm2(x))


class UmedaModel(nn.Module):
    """Tokenizers for every known modality, ``cfg.layers`` SGLT layers and the heads."""

    def __init__(self, cfg: ModelConfig, *, num_actions: int) -> None:
        super().__init__()
        if num_actions < 2:
            raise ValueError(f"num_actions must be >= 2, got {num_actions}")
        d = cfg.d_model
        self.cfg = cfg
        self.tokenizers = nn.ModuleDict(
            {m: build_tokenizer(m, d, point_group=cfg.point_group) for m in MODALITIES}
        )
        self.modality_embedding = nn.ParameterDict(
            {m: nn.Parameter(0.02 * torch.randn(d)) for m in MODALITIES}
        )
        self.summary_token = nn.Parameter(0.02 * torch.randn(d))
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.location_head = _head(2 * d, 2)
        self.pose_head = _head(2 * d, NUM_JOINTS * 3)
        self.action_head = _head(2 * d, num_actions)

    def forward(self, batch: SensorBatch) -> ModelOutput:
        """Predict pose, location and action for every sample of ``batch``."""
        tokens, masks = [], []
        for name in MODALITIES:
            if name not in batch.inputs:
                continue
            tokenizer = self.tokenizers[name]
            if name in batch.masks:
                tok, mask = tokenizer(batch.inputs[name], batch.masks[name])
            else:
                tok, mask = tokenizer(batch.inputs[name])
            tokens.append(tok + self.modality_embedding[name])
            masks.append(mask & batch.present[name].unsqueeze(1))
        if not tokens:
            raise ValueError("batch carries no modality")
        b = tokens[0].shape[0]
        summary = self.summary_token.expand(b, 1, -1)
        x = torch.cat([summary, *tokens], dim=1)
        mask = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), *masks], dim=1)
        for layer in self.layers:
            x = layer(x, mask)
        x = self.norm(x)
        weights = mask.unsqueeze(-1).to(x.dtype)
        pooled = (x * weights).sum(1) / weights.sum(1)
        features = torch.cat([x[:, 0], pooled], dim=-1)
        location = LOCATION_UNIT_M * self.location_head(features)
        relative = self.pose_head(features).reshape(b, NUM_JOINTS, 3)
        offset = torch.cat([location, torch.zeros_like(location[:, :1])], dim=-1)
        return ModelOutput(
            pose=relative + offset.unsqueeze(1),
            location=location,
            action_logits=self.action_head(features),
        )

    def redraw_features(self, seed: int) -> None:
        """Draw every layer's FAVOR+ projection from ``seed`` (the server's, per run or round)."""
        generator = torch.Generator().manual_seed(seed)
        for layer in self.layers:
            layer.attn.redraw_features(generator)


def feature_seed(seed: int, redraw: str, server_round: int) -> int:
    """Seed of the FAVOR+ projection in ``server_round``: the run's, or one per round."""
    if redraw == "fixed":
        return seed
    if redraw == "per-round":
        return int(np.random.SeedSequence([seed, server_round]).generate_state(1)[0])
    raise ValueError(f"feature redraw must be 'fixed' or 'per-round', got {redraw!r}")


def _head(d_in: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_in), nn.GELU(), nn.Linear(d_in, d_out))


def build_model(cfg: ModelConfig, *, num_actions: int, seed: int = 0) -> UmedaModel:
    """A freshly initialized model; the weights are a pure function of ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = UmedaModel(cfg, num_actions=num_actions)
    model.redraw_features(seed)
    return model


def kernel_keys(state_keys: Iterable[str]) -> list[str]:
    """The kernel-block keys ``theta_M`` (each SGLT layer's value projection)."""
    return [k for k in state_keys if k.startswith("layers.") and k.endswith(KERNEL_SUFFIX)]


def trained_keys(state_keys: Iterable[str], modalities: Iterable[str]) -> list[str]:
    """Keys that a client with sensors ``modalities`` trains: all but other sensors' own."""
    others = [m for m in MODALITIES if m not in set(modalities)]
    own_prefixes = tuple(f"tokenizers.{m}." for m in others)
    own_keys = {f"modality_embedding.{m}" for m in others}
    return [k for k in state_keys if not (k.startswith(own_prefixes) or k in own_keys)]
