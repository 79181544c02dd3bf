"""Per-modality tokenizers: each sensor stream becomes a set of ``d_model`` tokens.

The tokenizers are the "discretization" layer of the paper (Sec. Method, Overview):
Wi-Fi CSI, point clouds and depth images live in different spaces, and each is mapped
to a token sequence with a boolean mask so one SGLT encoder can read any mix of them.
A Wi-Fi-only client never runs (and so never trains) the LiDAR tokenizer.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from umeda_flwr.data.types import POINT_CHANNELS

# Scales that bring point features to O(1) before the first linear layer, in the cloud's
# own frame (x, y relative to its centre; z above the floor): a body is about 0.5 m wide
# and 1.7 m tall, radar Doppler is a few m/s, radar intensity about 20 dB.
_POINT_SCALE = {
    "lidar": (0.5, 0.5, 1.0),
    "mmwave": (0.5, 0.5, 1.0, 2.0, 20.0),
}
# Points farther than this from the cloud's centre on the ground plane are not the person
# (background, outliers, ghosts): an outstretched arm or a kick reaches about 1 m.
ROI_RADIUS_M = 1.2


def cloud_centre(points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Median ground-plane position ``(B, 2)`` of each cloud's real points, and which have one.

    The median ignores the background and outlier points that a mean would follow; a
    cloud with no real point gets centre 0 and ``False``.
    """
    xy = points[..., :2].masked_fill(~mask.unsqueeze(-1), float("nan"))
    centre = xy.nanmedian(dim=1).values
    valid = mask.any(dim=1)
    return torch.where(valid.unsqueeze(-1), centre, torch.zeros_like(centre)), valid


class CsiTokenizer(nn.Module):
    """Wi-Fi CSI amplitude ``(B, antennas, subcarriers, packets)`` to subcarrier-band tokens.

    Each token is a band of ``band`` adjacent subcarriers over all antennas and packets,
    so a token sees the frequency-selective fading that the body's multipath causes.
    Amplitudes are standardized per sample: gain (AGC) differs from packet to packet and
    box to box, the shape of the spectrum is what carries the person.
    """

    def __init__(
        self,
        d_model: int,
        *,
        antennas: int = 3,
        subcarriers: int = 114,
        packets: int = 10,
        band: int = 6,
    ) -> None:
        super().__init__()
        if subcarriers % band:
            raise ValueError(f"subcarriers={subcarriers} is not a multiple of band={band}")
        self.band = band
        self.num_tokens = subcarriers // band
        self.proj = nn.Linear(antennas * band * packets, d_model)
        self.position = nn.Parameter(torch.zeros(self.num_tokens, d_model))
        nn.init.normal_(self.position, std=0.02)

    def forward(self, csi: Tensor) -> tuple[Tensor, Tensor]:
        """Return tokens ``(B, T, d)`` and an all-true mask ``(B, T)``."""
        b, a, s, p = csi.shape
        mean = csi.mean(dim=(1, 2, 3), keepdim=True)
        std = csi.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
        x = (csi - mean) / std
        # (B, A, S, P) -> (B, T, A * band * P): one token per subcarrier band.
        x = x.reshape(b, a, self.num_tokens, self.band, p).permute(0, 2, 1, 3, 4)
        tokens = self.proj(x.reshape(b, self.num_tokens, -1)) + self.position
        return tokens, torch.ones(b, self.num_tokens, dtype=torch.bool, device=csi.device)


class CsiLocator(nn.Module):
    """Wi-Fi CSI amplitude ``(B, antennas, subcarriers, packets)`` to a ground-plane position.

    A small MLP on the log amplitude over its per-sample mean, averaged over the frame's
    packets. A body attenuates every static path whose Fresnel zone it stands in, so its
    position is a *product* of path gains: additive in the log domain, where one layer
    can read it. Over one frame (0.1 s) a person moves a few cm, so the packet mean keeps
    the position and drops the noise. The output is in units of the model's location unit,
    in the Wi-Fi link's frame (``UmedaModel`` places it).

    Measured (docs/model.md): on Wi-Fi-only data of the four rooms, centralized,
    the encoder's pooled features reach 0.79x the per-scene mean predictor's RMSE in 1200
    steps, this locator 0.66x.
    """

    def __init__(self, *, antennas: int = 3, subcarriers: int = 114, hidden: int = 64) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(antennas * subcarriers, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, 2),
        )

    def forward(self, csi: Tensor) -> Tensor:
        """Return the position ``(B, 2)`` in location units of the Wi-Fi frame."""
        gain = csi.mean(dim=(1, 2, 3), keepdim=True).clamp_min(1e-9)
        # Relative amplitudes below 1e-3 (a min-max normalized MM-Fi frame's zeros) clip
        # to it: log(0) would dominate the input.
        x = torch.log((csi / gain).clamp_min(1e-3)).mean(dim=-1)
        return self.mlp(x.reshape(len(x), -1))


class PointTokenizer(nn.Module):
    """A padded point cloud ``(B, P, C)`` with mask ``(B, P)`` to one token per point group.

    The cloud is first moved into the person's frame: ground-plane coordinates relative
    to ``centre`` (the model's estimate of where the person stands, :func:`cloud_centre`),
    points beyond :data:`ROI_RADIUS_M` of it dropped. Points are then sorted by height and
    consecutive groups of ``group`` points form one token, so a token is a horizontal slice
    of the body (feet, knees, hips, ... head) rather than a random subset of it. A shared
    point-wise MLP (PointNet's first stage) embeds every point and each group is
    max-pooled (a group is an unordered set). The weights do not depend on the number of
    points: a 64-point and a 512-point LiDAR share them, and the token count follows the
    client's resolution (8 vs 64 tokens at ``group=8``). ``group=1`` is one token per point.
    ``max_tokens`` caps the token count of a cloud (0: no cap): a cloud of ``P`` points is
    then cut into groups of ``max(group, ceil(P / max_tokens))`` points, fatter slices of a
    dense cloud, so the encoder's cost stops growing with the resolution.
    """

    def __init__(self, d_model: int, *, modality: str, group: int = 8, max_tokens: int = 0) -> None:
        super().__init__()
        if group < 1:
            raise ValueError(f"point group size must be >= 1, got {group}")
        if max_tokens < 0:
            raise ValueError(f"max_tokens must be >= 0 (0 = no cap), got {max_tokens}")
        channels = POINT_CHANNELS[modality]
        self.group = group
        self.max_tokens = max_tokens
        self.register_buffer(
            "scale", torch.tensor(_POINT_SCALE[modality], dtype=torch.float32), persistent=False
        )
        self.mlp = nn.Sequential(
            nn.Linear(channels, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )
        self.pool_proj = nn.Linear(d_model, d_model)

    def group_size(self, num_points: int) -> int:
        """Points per token for a cloud of ``num_points`` (padded) points."""
        if self.max_tokens and num_points > self.group * self.max_tokens:
            return -(-num_points // self.max_tokens)
        return self.group

    def forward(
        self, points: Tensor, mask: Tensor, centre: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Return tokens ``(B, T, d)`` (zero for empty groups) and their mask ``(B, T)``.

        Group ``j`` is the ``j``-th height slice of ``g`` points, ``g`` :meth:`group_size`
        of ``P``; ``T <= ceil(P / g)`` ends at the last group that some sample of the batch
        fills (at least one token, masked if no sample has a point).

        ``centre`` ``(B, 2)`` is the person's ground-plane position; by default the median
        of this cloud's own points.
        """
        if centre is None:
            centre, _ = cloud_centre(points, mask)
        b, p, _ = points.shape
        local = torch.cat([points[..., :2] - centre.unsqueeze(1), points[..., 2:]], dim=-1)
        mask = mask & (local[..., :2].square().sum(-1) <= ROI_RADIUS_M**2)
        # Height order, padding and dropped points last.
        height = local[..., 2].masked_fill(~mask, float("inf"))
        order = height.argsort(dim=1)
        local = local.gather(1, order.unsqueeze(-1).expand_as(local))
        mask = mask.gather(1, order)
        g = self.group_size(p)
        groups = -(-p // g)
        # Only real points run the MLP (76 % of a dense cloud's slots, 52 % of a 256-point
        # one's, a quarter of the radar's), each max-pooled into its group's slot. The
        # gradient of the max goes to the point that attains it, as with max() over a
        # group (float features tie with probability 0).
        real = mask.reshape(-1)
        features = self.mlp(local.reshape(b * p, -1)[real] / self.scale)
        slot = torch.arange(p, device=points.device) // g
        slot = (slot + groups * torch.arange(b, device=points.device).unsqueeze(1)).reshape(-1)
        slot = slot[real]
        pooled = features.new_full((b * groups, features.shape[-1]), float("-inf"))
        pooled = pooled.scatter_reduce(
            0, slot.unsqueeze(-1).expand_as(features), features, reduce="amax"
        )
        group_mask = torch.zeros(b * groups, dtype=torch.bool, device=points.device)
        group_mask[slot] = True
        group_mask = group_mask.reshape(b, groups)
        # Trailing groups that no sample of the batch fills (padding and dropped points sort
        # last) are left out: the encoder would only mask them.
        filled = group_mask.any(0).nonzero()
        used = int(filled.max()) + 1 if len(filled) else 1
        pooled = pooled.reshape(b, groups, -1)[:, :used]
        group_mask = group_mask[:, :used]
        tokens = self.pool_proj(torch.where(group_mask.unsqueeze(-1), pooled, 0.0))
        return tokens * group_mask.unsqueeze(-1), group_mask


class DepthTokenizer(nn.Module):
    """A depth image ``(B, H, W)`` in metres to non-overlapping patch tokens (ViT-style)."""

    def __init__(self, d_model: int, *, patch: int = 8) -> None:
        super().__init__()
        self.patch = patch
        # Patch pixels plus the patch centre, so the encoder knows where a patch sits.
        self.proj = nn.Linear(patch * patch + 2, d_model)

    def forward(self, depth: Tensor) -> tuple[Tensor, Tensor]:
        """Return tokens ``(B, (H/p) (W/p), d)`` and an all-true mask."""
        b, h, w = depth.shape
        p = self.patch
        if h % p or w % p:
            raise ValueError(f"depth image {h}x{w} is not a multiple of the patch size {p}")
        gh, gw = h // p, w // p
        patches = depth.reshape(b, gh, p, gw, p).permute(0, 1, 3, 2, 4).reshape(b, gh * gw, -1)
        ys = (torch.arange(gh, device=depth.device, dtype=depth.dtype) + 0.5) / gh
        xs = (torch.arange(gw, device=depth.device, dtype=depth.dtype) + 0.5) / gw
        centres = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(1, -1, 2)
        x = torch.cat([patches / 4.0, centres.expand(b, -1, -1)], dim=-1)
        return self.proj(x), torch.ones(b, gh * gw, dtype=torch.bool, device=depth.device)


def build_tokenizer(
    modality: str, d_model: int, *, point_group: int = 8, point_tokens: int = 0
) -> nn.Module:
    """The tokenizer for ``modality``."""
    if modality == "wifi-csi":
        return CsiTokenizer(d_model)
    if modality in POINT_CHANNELS:
        return PointTokenizer(
            d_model, modality=modality, group=point_group, max_tokens=point_tokens
        )
    if modality == "depth":
        return DepthTokenizer(d_model)
    raise ValueError(f"no tokenizer for modality {modality!r}")
