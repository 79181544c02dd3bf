"""Write the simulator's people in MM-Fi's layout: 297-frame sequences, continuous motion."""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from umeda_flwr.data.mmfi.layout import (
    ALL_ACTIONS,
    CSI_KEY,
    FRAME_RATE_HZ,
    FRAMES_PER_SEQUENCE,
    GROUND_TRUTH,
    NUM_SCENES,
    SUBJECTS_PER_SCENE,
    SequenceKey,
    action_label,
    id_number,
)
from umeda_flwr.data.motion import ACTIONS, animate, make_subject
from umeda_flwr.data.sensors import (
    SCENES,
    render_depth,
    render_lidar,
    render_mmwave,
    render_wifi_csi,
)
from umeda_flwr.data.synthetic import HEADING_SPREAD_RAD, PACKET_RATE_HZ, PACKETS, SensorSpec
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS, POINT_CHANNELS, SensingData

# MM-Fi action -> (simulator motion, mirrored left/right). Mirroring swaps the body's
# sides, so "left" and "right" variants of one motion stay different actions.
ACTION_MOTIONS: dict[str, tuple[str, bool]] = {
    "A01": ("side-bend", False),  # stretching and relaxing
    "A02": ("wave", False),  # chest expansion (horizontal)
    "A03": ("stand", False),  # chest expansion (vertical)
    "A04": ("twist", False),  # twist (left)
    "A05": ("twist", True),  # twist (right)
    "A06": ("march", False),  # mark time
    "A07": ("raise-left-hand", False),  # limb extension (left)
    "A08": ("raise-left-hand", True),  # limb extension (right)
    "A09": ("lunge", False),  # lunge (toward left-front)
    "A10": ("lunge", True),  # lunge (toward right-front)
    "A11": ("jumping-jack", False),  # limb extension (both)
    "A12": ("squat", False),  # squat
    "A13": ("raise-left-hand", False),  # raising hand (left)
    "A14": ("raise-right-hand", False),  # raising hand (right)
    "A15": ("lunge", False),  # lunge (toward left side)
    "A16": ("lunge", True),  # lunge (toward right side)
    "A17": ("wave", False),  # waving hand (left)
    "A18": ("wave", True),  # waving hand (right)
    "A19": ("bow", False),  # picking up things
    "A20": ("twist", False),  # throwing (toward left side)
    "A21": ("twist", True),  # throwing (toward right side)
    "A22": ("kick", False),  # kicking (toward left side)
    "A23": ("kick", True),  # kicking (toward right side)
    "A24": ("side-bend", False),  # body extension (left)
    "A25": ("side-bend", True),  # body extension (right)
    "A26": ("jumping-jack", False),  # jumping up
    "A27": ("bow", False),  # bowing
}
_LEFT_RIGHT = ((1, 4), (2, 5), (3, 6), (11, 14), (12, 15), (13, 16))
_VELOCITY_DT = 0.005
# The 116-byte text at the start of a MAT 5 file (scipy's says when it was written).
_MAT_DESCRIPTION = b"MATLAB 5.0 MAT-file, written by umeda_flwr's MM-Fi export".ljust(116)


def _sequence_times(frames: int) -> np.ndarray:
    """Per frame: the CSI packet times centred on it, the frame time, two velocity probes."""
    packets = (np.arange(PACKETS) - 0.5 * (PACKETS - 1)) / PACKET_RATE_HZ
    local = np.concatenate([packets, [0.0, -_VELOCITY_DT, _VELOCITY_DT]])
    return (np.arange(frames)[:, None] / FRAME_RATE_HZ + local[None, :]).reshape(-1)


def simulate_sequence(
    subject: int,
    action: str,
    *,
    scene: str,
    frames: int = FRAMES_PER_SEQUENCE,
    sensors: SensorSpec,
    rng: np.random.Generator,
    subject_seed: int = 0,
) -> SensingData:
    """A simulated MM-Fi sequence: ``subject`` performing MM-Fi ``action`` for ``frames``.

    The person stands at one place facing the sensor rig (as MM-Fi's subjects do) and the
    action's phase advances continuously at :data:`FRAME_RATE_HZ`; every frame is rendered
    by the simulator's sensor models. Labels use protocol3 (``action`` index in A01..A27).
    """
    motion, mirrored = ACTION_MOTIONS[action]
    room = SCENES[scene]
    person = make_subject(subject, seed=subject_seed)
    position = rng.uniform(room.walk_min, room.walk_max)
    rig = np.asarray(room.lidar_pos[:2])
    toward = float(np.arctan2(rig[1] - position[1], rig[0] - position[0]))
    heading = toward + float(rng.vonmises(0.0, 1.0 / HEADING_SPREAD_RAD**2))
    phase = rng.uniform(0.0, 2 * np.pi)
    times = _sequence_times(frames)
    body = animate(person, [ACTIONS.index(motion)], [phase], np.zeros((1, 2)), [0.0], times)[
        0
    ].reshape(frames, PACKETS + 3, NUM_JOINTS, 3)
    if mirrored:
        body = body[..., _mirror_order(), :] * np.array([1.0, -1.0, 1.0])
    c, s = np.cos(heading), np.sin(heading)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    joints = body @ turn.T + np.array([position[0], position[1], 0.0])
    pose = joints[:, PACKETS]
    velocity = (joints[:, PACKETS + 2] - joints[:, PACKETS + 1]) / (2 * _VELOCITY_DT)
    names = [m for m in MODALITIES if m in sensors.modalities]
    streams = dict(zip(MODALITIES, rng.integers(0, 2**63 - 1, len(MODALITIES)), strict=True))
    inputs, masks = {}, {}
    for name in names:
        stream = np.random.default_rng(streams[name])
        if name == "wifi-csi":
            inputs[name] = render_wifi_csi(joints[:, :PACKETS], room, stream)
        elif name == "lidar":
            inputs[name], masks[name] = render_lidar(pose, room, sensors.lidar_points, stream)
        elif name == "mmwave":
            inputs[name], masks[name] = render_mmwave(
                pose, velocity, room, sensors.mmwave_points, stream
            )
        else:
            inputs[name] = render_depth(pose, room, sensors.depth_shape)
    return SensingData(
        inputs=inputs,
        masks=masks,
        present={m: np.ones(frames, dtype=bool) for m in names},
        pose=pose.astype(np.float32),
        action=np.full(frames, action_label(action, "protocol3"), dtype=np.int64),
        location=pose[:, 0, :2].astype(np.float32),
        scene=np.full(frames, room.index, dtype=np.int64),
        subject=np.full(frames, subject, dtype=np.int64),
        meta={"source": "synthetic"},
    )


def _mirror_order() -> list[int]:
    order = list(range(NUM_JOINTS))
    for left, right in _LEFT_RIGHT:
        order[left], order[right] = right, left
    return order


def write_sequence(root: str | Path, seq: SequenceKey, data: SensingData) -> Path:
    """Write ``data`` (one sequence's frames) in MM-Fi's layout under ``root``.

    Every modality of ``data`` goes to its folder, frame ``i`` to ``frame{i+1:03d}``: point
    clouds as raw float64 (only the masked points), CSI as a MATLAB ``.mat`` with key
    ``CSIamp`` (float64, 3 x 114 x 10), depth as a 16-bit PNG in millimetres; the poses
    as ``ground_truth.npy`` (float64, frames x 17 x 3, metres).
    """
    from PIL import Image
    from scipy.io import savemat

    folder = seq.path(Path(root))
    folder.mkdir(parents=True, exist_ok=True)
    for name in data.modalities:
        (folder / name).mkdir(exist_ok=True)
        for i in range(len(data)):
            path = seq.frame_path(Path(root), name, i)
            arr = data.inputs[name][i]
            if name in POINT_CHANNELS:
                path.write_bytes(arr[data.masks[name][i]].astype(np.float64).tobytes())
            elif name == "wifi-csi":
                buffer = io.BytesIO()
                savemat(buffer, {CSI_KEY: arr.astype(np.float64)})
                raw = bytearray(buffer.getvalue())
                # scipy writes the time into the header text: a fixed one keeps the bytes
                # a pure function of the data.
                raw[: len(_MAT_DESCRIPTION)] = _MAT_DESCRIPTION
                path.write_bytes(bytes(raw))
            else:
                mm = np.clip(np.round(arr.astype(np.float64) * 1000.0), 0, 65535)
                Image.fromarray(mm.astype(np.uint16)).save(path, format="PNG")
    np.save(folder / GROUND_TRUTH, data.pose.astype(np.float64))
    return folder


def export_plan(scenes: int, subjects_per_scene: int, actions: int) -> list[SequenceKey]:
    """The sequences an export writes: subjects numbered by scene as in MM-Fi, A01..A{n}."""
    if not 1 <= scenes <= NUM_SCENES:
        raise ValueError(f"scenes must be in [1, {NUM_SCENES}], got {scenes}")
    if not 1 <= subjects_per_scene <= SUBJECTS_PER_SCENE:
        raise ValueError(
            f"subjects per scene must be in [1, {SUBJECTS_PER_SCENE}], got {subjects_per_scene}"
        )
    if not 1 <= actions <= len(ALL_ACTIONS):
        raise ValueError(f"actions must be in [1, {len(ALL_ACTIONS)}], got {actions}")
    return [
        SequenceKey(f"E{e:02d}", f"S{(e - 1) * SUBJECTS_PER_SCENE + j:02d}", ALL_ACTIONS[a])
        for e in range(1, scenes + 1)
        for j in range(1, subjects_per_scene + 1)
        for a in range(actions)
    ]


#: The sensors of an export: the simulator's dense resolutions.
EXPORT_LIDAR_POINTS = 512
EXPORT_MMWAVE_POINTS = 64


def export_simulation(
    out: str | Path,
    *,
    scenes: int = 2,
    subjects_per_scene: int = 2,
    actions: int = 3,
    frames: int = FRAMES_PER_SEQUENCE,
    modalities: Sequence[str] = ("lidar", "mmwave", "wifi-csi"),
    seed: int = 0,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> list[SequenceKey]:
    """Simulate an MM-Fi-shaped dataset and write it under ``out``; returns its sequences.

    Each sequence comes from its own random stream ``(seed, scene, subject, action)``, so
    an export is a pure function of its arguments and a larger export contains a smaller
    one's sequences unchanged. With ``frames = 297`` the tree loads in MM-Fi's toolbox.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    unknown = [m for m in modalities if m not in MODALITIES]
    if unknown or not modalities:
        raise ValueError(f"modalities must be a non-empty subset of {MODALITIES}, got {unknown}")
    plan = export_plan(scenes, subjects_per_scene, actions)
    spec = SensorSpec(
        modalities=tuple(m for m in MODALITIES if m in modalities),
        lidar_points=EXPORT_LIDAR_POINTS,
        mmwave_points=EXPORT_MMWAVE_POINTS,
    )
    for seq in progress(plan) if progress else plan:
        ids = [id_number(seq.scene, "E"), id_number(seq.subject, "S"), id_number(seq.action, "A")]
        rng = np.random.default_rng([seed, *ids])
        data = simulate_sequence(
            id_number(seq.subject, "S"),
            seq.action,
            scene=seq.scene,
            frames=frames,
            sensors=spec,
            rng=rng,
            subject_seed=seed,
        )
        write_sequence(out, seq, data)
    return plan
