"""The sample container shared by every data source (simulator, MM-Fi).

A :class:`SensingData` holds ``N`` multi-modal observations with their labels, as
numpy arrays. Point clouds of different sizes are padded to a common length and
carry a boolean mask; a modality that is missing for a sample (a type-C client's
dropped stream) is all zeros there and marked absent in ``present``.

Coordinates are the scene frame in metres: ``x, y`` on the ground plane, ``z`` up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: Every modality the system knows, in a fixed order.
MODALITIES: tuple[str, ...] = ("wifi-csi", "lidar", "mmwave", "depth")
#: Modalities whose samples are variable-length point sets ``(P, C)``.
POINT_MODALITIES: tuple[str, ...] = ("lidar", "mmwave")
#: Channels per point for the point modalities.
POINT_CHANNELS: dict[str, int] = {"lidar": 3, "mmwave": 5}
NUM_JOINTS = 17


@dataclass
class SensingData:
    """``N`` observations: sensor inputs, masks, presence flags and labels.

    Attributes
    ----------
    inputs
        Modality name to float32 array with a leading ``N`` axis:
        ``wifi-csi`` ``(N, 3, 114, 10)``; ``lidar`` ``(N, P, 3)``;
        ``mmwave`` ``(N, Q, 5)`` (x, y, z, doppler, intensity); ``depth`` ``(N, H, W)``.
    masks
        For point modalities only: bool ``(N, P)``, True where a point is real.
    present
        Modality name to bool ``(N,)``; False where the stream is missing for that
        sample (its input is zeros and its mask all False).
    pose
        float32 ``(N, 17, 3)`` joint positions in metres, Human3.6M joint order.
    action
        int64 ``(N,)`` action id.
    location
        float32 ``(N, 2)`` root-joint position on the ground plane, metres.
    scene
        int64 ``(N,)`` scene index (0 for E01 ...).
    subject
        int64 ``(N,)`` subject id.
    wifi_frame
        float32 ``(N, 4)`` or None: the ground-plane frame of the area a sample's Wi-Fi
        link monitors, ``(origin x, origin y, axis x, axis y)`` in metres in the scene
        frame: the origin is the centre of that area, the axis the unit vector from the
        receive array to the transmitter. A box knows where it is installed and what area
        it watches, as a LiDAR knows its extrinsics; without it (None, or zeros for a row)
        the model locates a Wi-Fi-only sample in scene coordinates.

    """

    inputs: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    present: dict[str, np.ndarray]
    pose: np.ndarray
    action: np.ndarray
    location: np.ndarray
    scene: np.ndarray
    subject: np.ndarray
    meta: dict[str, object] = field(default_factory=dict)
    wifi_frame: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.action)
        if self.wifi_frame is not None and self.wifi_frame.shape != (n, 4):
            raise ValueError(f"wifi_frame must be ({n}, 4), got {self.wifi_frame.shape}")
        for name, arr in {**self.inputs, **self.masks, **self.present}.items():
            if arr.shape[0] != n:
                raise ValueError(f"{name!r} has {arr.shape[0]} samples, labels have {n}")
        for name in self.inputs:
            if name not in MODALITIES:
                raise ValueError(f"unknown modality {name!r}; known: {MODALITIES}")
            if name in POINT_MODALITIES and name not in self.masks:
                raise ValueError(f"point modality {name!r} has no mask")
            if name not in self.present:
                raise ValueError(f"modality {name!r} has no presence flags")
        for name, mask in self.masks.items():
            if name not in POINT_MODALITIES or name not in self.inputs:
                raise ValueError(f"mask {name!r} belongs to no point modality of this data")
            if mask.shape != self.inputs[name].shape[:2]:
                raise ValueError(
                    f"mask {name!r} is {mask.shape}, its points are {self.inputs[name].shape}"
                )
        if self.pose.shape[1:] != (NUM_JOINTS, 3):
            raise ValueError(f"pose must be (N, {NUM_JOINTS}, 3), got {self.pose.shape}")

    def __len__(self) -> int:
        return len(self.action)

    @property
    def modalities(self) -> tuple[str, ...]:
        """The modalities this data carries, in :data:`MODALITIES` order."""
        return tuple(m for m in MODALITIES if m in self.inputs)

    def subset(self, index: np.ndarray | Sequence[int]) -> SensingData:
        """Rows ``index`` of every array (a copy)."""
        idx = np.asarray(index)
        return SensingData(
            inputs={k: v[idx] for k, v in self.inputs.items()},
            masks={k: v[idx] for k, v in self.masks.items()},
            present={k: v[idx] for k, v in self.present.items()},
            pose=self.pose[idx],
            action=self.action[idx],
            location=self.location[idx],
            scene=self.scene[idx],
            subject=self.subject[idx],
            meta=dict(self.meta),
            wifi_frame=None if self.wifi_frame is None else self.wifi_frame[idx],
        )

    @staticmethod
    def concat(parts: Sequence[SensingData]) -> SensingData:
        """Stack ``parts`` along ``N``; point clouds are padded to the longest.

        A modality that only some parts carry is added, all zeros and absent,
        to the others, so that e.g. a Wi-Fi-only and a LiDAR client can share one set.
        """
        if not parts:
            raise ValueError("concat needs at least one part")
        names = [m for m in MODALITIES if any(m in p.inputs for p in parts)]
        inputs: dict[str, np.ndarray] = {}
        masks: dict[str, np.ndarray] = {}
        present: dict[str, np.ndarray] = {}
        for name in names:
            template = next(p.inputs[name] for p in parts if name in p.inputs)
            if name in POINT_MODALITIES:
                width = max(p.inputs[name].shape[1] for p in parts if name in p.inputs)
                arrays, mask_parts = [], []
                for p in parts:
                    arr = np.zeros((len(p), width, template.shape[2]), np.float32)
                    mask = np.zeros((len(p), width), bool)
                    if name in p.inputs:
                        arr[:, : p.inputs[name].shape[1]] = p.inputs[name]
                        mask[:, : p.masks[name].shape[1]] = p.masks[name]
                    arrays.append(arr)
                    mask_parts.append(mask)
                inputs[name] = np.concatenate(arrays)
                masks[name] = np.concatenate(mask_parts)
            else:
                inputs[name] = np.concatenate(
                    [
                        p.inputs[name]
                        if name in p.inputs
                        else np.zeros((len(p), *template.shape[1:]), np.float32)
                        for p in parts
                    ]
                )
            present[name] = np.concatenate(
                [p.present[name] if name in p.present else np.zeros(len(p), bool) for p in parts]
            )
        return SensingData(
            inputs=inputs,
            masks=masks,
            present=present,
            pose=np.concatenate([p.pose for p in parts]),
            action=np.concatenate([p.action for p in parts]),
            location=np.concatenate([p.location for p in parts]),
            scene=np.concatenate([p.scene for p in parts]),
            subject=np.concatenate([p.subject for p in parts]),
            meta=dict(parts[0].meta),
            wifi_frame=_concat_frames(parts),
        )


def _concat_frames(parts: Sequence[SensingData]) -> np.ndarray | None:
    """The parts' ``wifi_frame`` rows stacked, zeros (no frame) for a part without one."""
    if all(p.wifi_frame is None for p in parts):
        return None
    return np.concatenate(
        [np.zeros((len(p), 4), np.float32) if p.wifi_frame is None else p.wifi_frame for p in parts]
    ).astype(np.float32)
