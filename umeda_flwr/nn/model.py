"""The multi-modal SGLT model: tokenizers, a stack of SGLT layers, three task heads.

Every modality present on a sample is tokenized, tagged with a learned modality
embedding and concatenated into one token sequence behind a summary token; missing
streams and padded points are masked out of attention. The heads read the summary
token and the masked mean of the encoded tokens and predict location, a root-relative
pose (placed at the predicted location, so absolute MPJPE includes localization) and
the action.

Where a sample has a point cloud, the person is found the way a simple estimator finds
them: the median of the points is the centre, every point stream is tokenized relative
to it, and the location is that centre plus a learned offset (``offset_head``). A sample
with Wi-Fi but no point cloud takes the position that ``wifi_locator`` reads from its CSI
(:class:`~umeda_flwr.nn.tokenizers.CsiLocator`), in the frame of the area its Wi-Fi link
watches where the data gives one (``SensorBatch.wifi_frame``), else in scene coordinates;
the locator is trained on *every* sample with Wi-Fi (an auxiliary location term on the
ones a cloud anchors), so a mixed client teaches it in rooms no Wi-Fi-only client sits
in. A sample with neither (depth only) regresses its location from the encoder with
``location_head``. Separate heads, not one: averaged over clients, one head serving all
would be pulled between a few-cm correction and a metres-wide regression.

Federated blocks (DESIGN.md 3.1): each SGLT layer's value projection
``layers.<i>.attn.value.weight`` is the kernel block ``theta_M``; every other key
goes through FedAvg. Tokenizer keys are trained only by clients with that sensor.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from umeda_flwr.config import TRAINABLE, ModelConfig
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS, POINT_MODALITIES
from umeda_flwr.nn.attention import MultiHeadAttention
from umeda_flwr.nn.tokenizers import CsiLocator, build_tokenizer, cloud_centre
from umeda_flwr.seeds import derive_seed

KERNEL_SUFFIX = ".attn.value.weight"
# The location head predicts in units of this many metres: rooms are metres wide, and an
# O(1) output scale lets AdamW reach the far side of a room in a few hundred steps.
LOCATION_UNIT_M = 4.0
# The offset head corrects a point cloud's centre by a few cm to a few dm.
OFFSET_UNIT_M = 0.25
# Point streams whose centre anchors the location, best first (LiDAR is the denser and the
# cleaner; radar points carry ghosts).
ANCHOR_ORDER: tuple[str, ...] = ("lidar", "mmwave")
# The location heads: an offset from the cloud's centre where a cloud anchors the sample,
# the Wi-Fi locator where Wi-Fi does, the absolute head on the encoder's features elsewhere.
OFFSET_HEAD = "offset_head"
WIFI_LOCATOR = "wifi_locator"
ABSOLUTE_LOCATION_HEAD = "location_head"


@dataclass
class SensorBatch:
    """Torch view of a :class:`~umeda_flwr.data.types.SensingData` slice (inputs only)."""

    inputs: dict[str, Tensor]
    masks: dict[str, Tensor]
    present: dict[str, Tensor]
    wifi_frame: Tensor | None = None

    def __len__(self) -> int:
        return len(next(iter(self.present.values())))


@dataclass
class ModelOutput:
    """Predictions: pose ``(B, 17, 3)`` m, location ``(B, 2)`` m, action logits ``(B, C)``.

    ``wifi_location`` ``(B, 2)`` is the Wi-Fi locator's estimate on the rows ``wifi_rows``
    where it is *not* the location (a cloud anchors them): the training loss fits it there
    too (``umeda_flwr.training.task_loss``). None when the batch has no such row.

    ``absolute_location`` ``(B, 2)`` is the absolute head's estimate, from features it cannot
    change (detached), on the rows ``absolute_rows`` that a cloud or Wi-Fi locates: the loss
    fits it there as well, so the head is trained in every federation. It is the location
    of a sample whose streams all came back empty (a radar frame with no point), which
    before was an untrained head's output, metres off.
    """

    pose: Tensor
    location: Tensor
    action_logits: Tensor
    wifi_location: Tensor | None = None
    wifi_rows: Tensor | None = None
    absolute_location: Tensor | None = None
    absolute_rows: Tensor | None = None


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
            {
                m: build_tokenizer(m, d, point_group=cfg.point_group, point_tokens=cfg.point_tokens)
                for m in MODALITIES
            }
        )
        self.modality_embedding = nn.ParameterDict(
            {m: nn.Parameter(0.02 * torch.randn(d)) for m in MODALITIES}
        )
        self.summary_token = nn.Parameter(0.02 * torch.randn(d))
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.offset_head = _head(2 * d, 2)
        self.wifi_locator = CsiLocator()
        self.location_head = _head(2 * d, 2)
        self.pose_head = _head(2 * d, NUM_JOINTS * 3)
        self.action_head = _head(2 * d, num_actions)

    def forward(self, batch: SensorBatch) -> ModelOutput:
        """Predict pose, location and action for every sample of ``batch``."""
        centre, anchored = self.anchor(batch)
        tokens, masks = [], []
        for name in MODALITIES:
            if name not in batch.inputs:
                continue
            tokenizer = self.tokenizers[name]
            if name in POINT_MODALITIES:
                tok, mask = tokenizer(batch.inputs[name], batch.masks[name], centre)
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
        wifi, has_wifi = self._wifi_positions(batch)
        location = self._locate(features, centre, anchored, wifi, has_wifi)
        relative = self.pose_head(features).reshape(b, NUM_JOINTS, 3)
        offset = torch.cat([location, torch.zeros_like(location[:, :1])], dim=-1)
        auxiliary = has_wifi & anchored
        fit_wifi = bool(auxiliary.any())
        located = anchored | has_wifi
        fit_absolute = bool(located.any())
        return ModelOutput(
            pose=relative + offset.unsqueeze(1),
            location=location,
            action_logits=self.action_head(features),
            wifi_location=wifi if fit_wifi else None,
            wifi_rows=auxiliary if fit_wifi else None,
            absolute_location=(
                LOCATION_UNIT_M * self.location_head(features.detach()) if fit_absolute else None
            ),
            absolute_rows=located if fit_absolute else None,
        )

    def anchor(self, batch: SensorBatch) -> tuple[Tensor, Tensor]:
        """Each sample's point-cloud centre ``(B, 2)`` (first of :data:`ANCHOR_ORDER` it has).

        The second tensor says which samples have one; the others get centre 0.
        """
        b = len(batch)
        device = next(iter(batch.present.values())).device
        centre = torch.zeros(b, 2, device=device)
        anchored = torch.zeros(b, dtype=torch.bool, device=device)
        for name in ANCHOR_ORDER:
            if name not in batch.inputs:
                continue
            mask = batch.masks[name] & batch.present[name].unsqueeze(1)
            c, valid = cloud_centre(batch.inputs[name], mask)
            take = valid & ~anchored
            centre = torch.where(take.unsqueeze(-1), c, centre)
            anchored = anchored | valid
        return centre, anchored

    def _wifi_positions(self, batch: SensorBatch) -> tuple[Tensor | None, Tensor]:
        """The Wi-Fi locator's positions ``(B, 2)`` in the scene, and which rows have Wi-Fi.

        It predicts in the frame of the area the sample's Wi-Fi link watches where the batch
        gives one (``SensorBatch.wifi_frame``), so the same weights serve every room; else
        in scene coordinates.
        """
        name = "wifi-csi"
        if name not in batch.inputs:
            device = next(iter(batch.present.values())).device
            return None, torch.zeros(len(batch), dtype=torch.bool, device=device)
        local = LOCATION_UNIT_M * self.wifi_locator(batch.inputs[name])
        if batch.wifi_frame is not None:
            local = frame_to_scene(local, batch.wifi_frame)
        return local, batch.present[name]

    def _locate(
        self,
        features: Tensor,
        centre: Tensor,
        anchored: Tensor,
        wifi: Tensor | None,
        has_wifi: Tensor,
    ) -> Tensor:
        """Each sample's location: by its cloud, else by its Wi-Fi, else by the absolute head.

        A cloud gives its centre plus the offset head's correction; Wi-Fi the locator's
        position; the absolute head reads the encoder's features (scene coordinates).

        The offset and absolute heads run only on their own rows, so a client none of whose
        samples needs one leaves it untouched (see :func:`trained_keys`).
        """
        location = features.new_zeros(len(features), 2)
        rows = anchored.nonzero().squeeze(-1)
        if len(rows):
            offset = OFFSET_UNIT_M * self.offset_head(features[rows])
            location = location.index_put((rows,), centre[rows] + offset)
        by_wifi = ~anchored & has_wifi
        if wifi is not None and bool(by_wifi.any()):
            location = torch.where(by_wifi.unsqueeze(-1), wifi, location)
        rows = (~anchored & ~by_wifi).nonzero().squeeze(-1)
        if len(rows):
            location = location.index_put(
                (rows,), LOCATION_UNIT_M * self.location_head(features[rows])
            )
        return location

    def redraw_features(self, seed: int) -> None:
        """Draw every layer's FAVOR+ projection from ``seed`` (the server's, per run or round)."""
        generator = torch.Generator().manual_seed(seed)
        for layer in self.layers:
            layer.attn.redraw_features(generator)


def frame_to_scene(local: Tensor, frame: Tensor) -> Tensor:
    """Ground-plane points ``(B, 2)`` given in a Wi-Fi frame mapped to the scene frame.

    ``frame`` ``(B, 4)`` is (origin x, origin y, axis x, axis y): ``local`` is measured from
    the origin along the (normalized) axis and the axis turned by +90 degrees. An all-zero
    frame is the identity.
    """
    origin, axis = frame[:, :2], frame[:, 2:]
    length = axis.norm(dim=-1, keepdim=True)
    u = torch.where(length > 0, axis / length.clamp_min(1e-9), local.new_tensor([1.0, 0.0]))
    v = torch.stack([-u[:, 1], u[:, 0]], dim=-1)
    return origin + local[:, :1] * u + local[:, 1:] * v


def feature_seed(seed: int, redraw: str, server_round: int) -> int:
    """Seed of the FAVOR+ projection in ``server_round``: the run's, or one per round."""
    if redraw == "fixed":
        return seed
    if redraw == "per-round":
        return derive_seed(seed, server_round)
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


def locator_keys(state_keys: Iterable[str]) -> list[str]:
    """The Wi-Fi locator's keys (UmedaStrategy's ``aggregation.locator-momentum`` block)."""
    return [k for k in state_keys if k.startswith(f"{WIFI_LOCATOR}.")]


# The task heads, each an MLP ending in one Linear readout.
HEADS = (OFFSET_HEAD, WIFI_LOCATOR, ABSOLUTE_LOCATION_HEAD, "pose_head", "action_head")


def readout_keys(model: nn.Module) -> list[str]:
    """Parameter names of each task head's last Linear layer (its readout)."""
    keys = []
    for head in HEADS:
        linears = [
            name
            for name, module in model.get_submodule(head).named_modules()
            if isinstance(module, nn.Linear)
        ]
        prefix = f"{head}.{linears[-1]}."
        keys += [k for k, _ in model.named_parameters() if k.startswith(prefix)]
    return keys


def trainable_keys(model: nn.Module, trainable: str) -> list[str]:
    """The parameters clients train and upload under ``privacy.trainable``.

    ``"all"``: every parameter; ``"heads"``: each task head's readout layer (a linear probe
    on the encoder's features); ``"kernels+heads"``: those and the SGLT kernel blocks.
    """
    names = [k for k, _ in model.named_parameters()]
    if trainable == "all":
        return names
    keep = set(readout_keys(model))
    if trainable == "kernels+heads":
        keep |= set(kernel_keys(names))
    elif trainable != "heads":
        raise ValueError(f"trainable must be one of {TRAINABLE}, got {trainable!r}")
    return [k for k in names if k in keep]


def trained_keys(state_keys: Iterable[str], modalities: Iterable[str]) -> list[str]:
    """Keys that a client with sensors ``modalities`` trains.

    All but other sensors' own (tokenizer, modality embedding, the Wi-Fi locator) and the
    offset head where its samples never run it (a client with no point sensor). Every
    client trains the absolute head: it is the location where no stream locates the sample,
    and elsewhere an auxiliary fit on detached features (:class:`ModelOutput`).
    """
    modalities = set(modalities)
    others = [m for m in MODALITIES if m not in modalities]
    skipped = [f"tokenizers.{m}." for m in others]
    if not modalities & set(POINT_MODALITIES):
        skipped.append(f"{OFFSET_HEAD}.")
    if "wifi-csi" not in modalities:
        skipped.append(f"{WIFI_LOCATOR}.")
    own_keys = {f"modality_embedding.{m}" for m in others}
    prefixes = tuple(skipped)
    return [k for k in state_keys if not (k.startswith(prefixes) or k in own_keys)]
