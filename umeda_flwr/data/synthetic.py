"""Samples of the embedded simulator: people of :mod:`umeda_flwr.data.motion`, seen by sensors.

:func:`simulate` assembles samples: it animates each subject at the Wi-Fi packet times
(100 Hz), the frame time and two times for a central-difference velocity, and hands the
skeletons to the sensor models of :mod:`umeda_flwr.data.sensors`. :class:`SensorSpec` says
what a client senses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from umeda_flwr.data.motion import animate, make_subject
from umeda_flwr.data.sensors import (
    SCENES,
    Scene,
    render_depth,
    render_lidar,
    render_mmwave,
    render_wifi_csi,
)
from umeda_flwr.data.types import MODALITIES, POINT_CHANNELS, SensingData

#: The simulator's version, recorded in results.json: a change that makes different samples
#: from the same seed takes a new one. 1: LiDAR clutter aimed around the true joints' mean
#: azimuth; 2: around the body returns the sensor got (what a detector on the box sees).
SIMULATOR_VERSION = 2

#: Wi-Fi packets per frame and their rate (MM-Fi: 10 packets at 100 Hz per 10 Hz frame).
PACKETS = 10
# People perform actions facing the sensors (MM-Fi protocol), not in a random direction.
HEADING_SPREAD_RAD = np.deg2rad(30.0)
PACKET_RATE_HZ = 100.0
_VELOCITY_DT = 0.005  # central-difference step for joint velocities (s)


@dataclass(frozen=True)
class SensorSpec:
    """What a client senses.

    Attributes
    ----------
    modalities
        Streams it records, names from :data:`~umeda_flwr.data.types.MODALITIES`.
    lidar_points, mmwave_points
        Point budgets (resolutions) of its LiDAR and radar.
    depth_shape
        Depth image ``(H, W)``.
    missing_prob
        Probability that a stream is missing for a sample (type-C clients); a sample
        always keeps at least one stream.

    """

    modalities: tuple[str, ...]
    lidar_points: int = 512
    mmwave_points: int = 64
    depth_shape: tuple[int, int] = (48, 64)
    missing_prob: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.modalities, str):
            raise ValueError(f"modalities must be a sequence of names, got {self.modalities!r}")
        object.__setattr__(self, "modalities", tuple(self.modalities))
        if not self.modalities:
            raise ValueError("a sensor spec needs at least one modality")
        for name in self.modalities:
            if name not in MODALITIES:
                raise ValueError(f"unknown modality {name!r}; known: {MODALITIES}")
        if len(set(self.modalities)) != len(self.modalities):
            raise ValueError(f"duplicate modality in {self.modalities}")
        for key in ("lidar_points", "mmwave_points"):
            value = getattr(self, key)
            if int(value) != value or value < 1:
                raise ValueError(f"{key} must be a positive integer, got {value!r}")
        if len(self.depth_shape) != 2 or min(self.depth_shape) < 1:
            raise ValueError(f"depth_shape must be (H, W) > 0, got {self.depth_shape!r}")
        if not 0.0 <= self.missing_prob < 1.0:
            raise ValueError(f"missing_prob must be in [0, 1), got {self.missing_prob!r}")


def _frame_times() -> np.ndarray:
    """Packet times centred on the frame, then the frame time and two velocity probes."""
    packets = (np.arange(PACKETS) - 0.5 * (PACKETS - 1)) / PACKET_RATE_HZ
    return np.concatenate([packets, [0.0, -_VELOCITY_DT, _VELOCITY_DT]])


def _draw_presence(
    n: int, names: Sequence[str], prob: float, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Which streams each sample has: each drops with ``prob``, never all of them."""
    if prob == 0.0:
        return {m: np.ones(n, dtype=bool) for m in names}
    present = rng.random((n, len(names))) >= prob
    keep = rng.integers(0, len(names), n)
    empty = ~present.any(axis=1)
    present[empty, keep[empty]] = True  # the box still recorded one stream
    return {m: present[:, i] for i, m in enumerate(names)}


def _render(
    name: str,
    joints: np.ndarray,
    velocity: np.ndarray,
    room: Scene,
    sensors: SensorSpec,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One modality's input (and point mask) from skeletons at :func:`_frame_times`."""
    pose = joints[:, PACKETS]
    if name == "wifi-csi":
        return render_wifi_csi(joints[:, :PACKETS], room, rng), None
    if name == "lidar":
        return render_lidar(pose, room, sensors.lidar_points, rng)
    if name == "mmwave":
        return render_mmwave(pose, velocity, room, sensors.mmwave_points, rng)
    return render_depth(pose, room, sensors.depth_shape), None


def wifi_frame(room: Scene, n: int) -> np.ndarray:
    """``n`` rows of the Wi-Fi link's monitoring frame in ``room`` (see ``SensingData``).

    The link watches the room's walkable area: the origin is its centre, the axis points
    from the receive array to the transmitter.
    """
    tx = np.asarray(room.wifi_tx[:2])
    rx = np.asarray(room.wifi_rx)[:, :2].mean(axis=0)
    axis = (tx - rx) / np.linalg.norm(tx - rx)
    origin = 0.5 * (np.asarray(room.walk_min) + np.asarray(room.walk_max))
    return np.tile(np.array([*origin, *axis], np.float32), (n, 1))


def _face_the_rig(positions: np.ndarray, room: Scene, rng: np.random.Generator) -> np.ndarray:
    """Headings toward the LiDAR/radar rig with a von Mises spread of about HEADING_SPREAD_RAD."""
    rig = np.asarray(room.lidar_pos[:2])
    toward = np.arctan2(rig[1] - positions[:, 1], rig[0] - positions[:, 0])
    return toward + rng.vonmises(0.0, 1.0 / HEADING_SPREAD_RAD**2, len(positions))


def simulate(
    actions: np.ndarray,
    subjects: np.ndarray,
    *,
    scene: str,
    sensors: SensorSpec,
    rng: np.random.Generator,
    subject_seed: int = 0,
    render: bool = True,
) -> SensingData:
    """Simulate one multi-modal observation per (action, subject) pair.

    Each sample is subject ``make_subject(subjects[i], seed=subject_seed)`` performing
    ``actions[i]`` at a uniform position in the scene's walkable area, facing the sensor
    rig give or take :data:`HEADING_SPREAD_RAD` (as MM-Fi's subjects face the sensor
    platform), at a uniform action phase.

    Parameters
    ----------
    actions, subjects
        ``(N,)`` action indices into :data:`~umeda_flwr.data.motion.ACTIONS` and subject ids.
    scene
        Scene name, ``"E01"`` .. ``"E04"``.
    sensors
        The streams to render and their resolutions.
    rng
        Source of every draw: the output is a pure function of the inputs and its state.
        Each modality renders from its own child stream, so e.g. the LiDAR of a sample
        does not depend on which other sensors a client has.
    subject_seed
        Population seed of :func:`make_subject`.
    render
        False skips the sensors (most of the cost) and returns the same labels and
        presence flags with no inputs: every draw of ``rng`` is the same either way, so
        a caller's later draws do not change.

    Returns
    -------
    SensingData
        Inputs of ``sensors.modalities``, masks, presence flags and labels: pose at the
        frame time (metres), action, location (root x, y), scene index, subject id.

    """
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    subjects = np.asarray(subjects, dtype=np.int64).reshape(-1)
    if actions.shape != subjects.shape:
        raise ValueError(f"{len(actions)} actions but {len(subjects)} subjects")
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; known: {tuple(SCENES)}")
    room = SCENES[scene]
    n = len(actions)
    ids, index = np.unique(subjects, return_inverse=True)
    table = [make_subject(int(i), seed=subject_seed) for i in ids]
    positions = rng.uniform(room.walk_min, room.walk_max, (n, 2))
    headings = _face_the_rig(positions, room, rng)
    phases = rng.uniform(0.0, 2 * np.pi, n)
    streams = dict(zip(MODALITIES, rng.integers(0, 2**63 - 1, len(MODALITIES)), strict=True))

    joints = animate(
        table, actions, phases, positions, headings, _frame_times(), subject_index=index.reshape(-1)
    )
    pose = joints[:, PACKETS]
    velocity = (joints[:, PACKETS + 2] - joints[:, PACKETS + 1]) / (2 * _VELOCITY_DT)

    names = [m for m in MODALITIES if m in sensors.modalities]
    inputs, masks = {}, {}
    for name in names if render else ():
        stream = np.random.default_rng(streams[name])
        inputs[name], mask = _render(name, joints, velocity, room, sensors, stream)
        if mask is not None:
            masks[name] = mask
    present = _draw_presence(n, names, sensors.missing_prob, rng)
    for name in names if render else ():
        inputs[name][~present[name]] = 0.0
        if name in POINT_CHANNELS:
            masks[name][~present[name]] = False
    frame = wifi_frame(room, n) if "wifi-csi" in names else None
    return SensingData(
        inputs=inputs,
        masks=masks,
        present=present,
        wifi_frame=frame,
        pose=pose.astype(np.float32),
        action=actions,
        location=pose[:, 0, :2].astype(np.float32),
        scene=np.full(n, room.index, dtype=np.int64),
        subject=subjects,
        # Only what stays true after SensingData.concat, which keeps the first part's meta.
        meta={"source": "synthetic"},
    )
