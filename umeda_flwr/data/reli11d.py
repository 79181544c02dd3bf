"""RELI11D: read the released pickles as the official code does; write the simulator in them.

RELI11D (Yan et al., CVPR 2024) records people doing sports with a LiDAR, IMUs, an RGB
camera and an event camera. Its official code (``yanmn/RELI11DandLIER``,
``dataset/reli.py``) reads each split from one pickle: a dict of arrays with one row per
clip of :data:`CLIP_FRAMES` consecutive frames (``N`` clips)::

    point_clouds_2D        (N, 16, 512, 3)  the person's LiDAR points, metres
    joint3d_with_trans_2D  (N, 16, 24, 3)   SMPL's 24 joints, in the LiDAR's frame
    joint3d_wo_trans_2D    (N, 16, 24, 3)   the same joints without the translation
    trans_2D               (N, 16, 3)       SMPL's translation
    pose_2D                (N, 16, 72)      SMPL's axis-angle pose
    shape, bbox, joint2d, img, img_feature_ori, event_feature   (not read here)

It trains on ``MMSD_train3.pkl`` and tests on ``test_<actor>3.pkl``, one file per actor.
Here a folder of such pickles is a dataset: files whose name starts with ``test`` are the
test split (the server's held-out set), every other ``*.pkl`` trains.

What this reader takes and how:

- **Points**: ``point_clouds_2D``, one LiDAR sample of 512 points per frame; a point at
  exactly (0, 0, 0) is padding. The model sees it as the ``lidar`` modality.
- **Pose**: the 17 Human3.6M joints the model predicts, from SMPL's 24 by
  :data:`SMPL_TO_H36M` (documented there; 16 joints are SMPL joints, the head top is
  extrapolated).
- **Location**: the pelvis on the ground plane. ``trans_2D`` is SMPL's translation, which
  differs from the pelvis by the body shape's root offset; the project's location is the
  root joint (the pose's joint 0), so it is read from the joints.
- **Up axis**: the project's frame has ``z`` up. The reader finds the clips' up axis from
  the skeleton (pelvis to neck, over all frames) and turns a file whose up axis is another
  one into ``z`` up, joints and points alike.
- **Action**: the pickles carry no action label, so every frame is
  :data:`UNLABELLED` and the action task is off (no loss, top-1 is nan).
- **Scene and subject**: not in the pickles either. Every frame is scene 0 (so the
  per-scene mean predictor is the global mean) and a file's frames are subject k, the
  file's position in the folder's sorted listing.

Pickles can run code when loaded. :func:`read_clips` unpickles with an allow-list of
numpy's array classes only, so a file that holds anything else is refused, not run.

:func:`export_simulation` writes the simulator's people (moving continuously, as in the
MM-Fi export) as RELI11D pickles, so the reader is tested end to end without the
download.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.partition import ClientData, ClientProfile
from umeda_flwr.data.synthetic import SensorSpec
from umeda_flwr.data.types import NUM_JOINTS, SensingData

CLIP_FRAMES = 16
CLOUD_POINTS = 512
SMPL_JOINTS = 24
POINTS_KEY = "point_clouds_2D"
JOINTS_KEY = "joint3d_with_trans_2D"
REQUIRED_KEYS = (POINTS_KEY, JOINTS_KEY)
#: Every key of the official pickles (``dataset/reli.py``), in its order.
KNOWN_KEYS = (
    "img",
    "bbox",
    POINTS_KEY,
    "pose_2D",
    "shape",
    "trans_2D",
    "joint3d_wo_trans_2D",
    JOINTS_KEY,
    "joint2d",
    "img_feature_ori",
    "event_feature",
)
TEST_PREFIX = "test"
# The global held-out set's random stream (the simulator's is 37, MM-Fi's 47).
_GLOBAL_STREAM = 53
#: The action label of a frame that has none (RELI11D's pickles carry no action).
UNLABELLED = -1

SMPL_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)


def _matrix(rows: Sequence[dict[int, float]], width: int) -> np.ndarray:
    out = np.zeros((len(rows), width))
    for i, row in enumerate(rows):
        for j, w in row.items():
            out[i, j] = w
    return out


#: Human3.6M joint (row, the simulator's :data:`~umeda_flwr.data.motion.JOINT_NAMES`
#: order) as a combination of SMPL joints (columns, :data:`SMPL_NAMES`). The legs and arms
#: are the same joints. Spine is SMPL's spine2 (mid-back); Thorax, at shoulder height, is
#: SMPL's neck joint (the base of the neck); Neck/Nose is SMPL's head joint (at the jaw);
#: SMPL has no joint higher up, so Head is extrapolated one neck-to-head length above the
#: head joint (2 head - neck).
SMPL_TO_H36M = _matrix(
    [
        {0: 1.0},  # Pelvis
        {2: 1.0},  # RHip
        {5: 1.0},  # RKnee
        {8: 1.0},  # RFoot (ankle)
        {1: 1.0},  # LHip
        {4: 1.0},  # LKnee
        {7: 1.0},  # LFoot (ankle)
        {6: 1.0},  # Spine <- spine2
        {12: 1.0},  # Thorax <- neck
        {15: 1.0},  # Neck/Nose <- head
        {15: 2.0, 12: -1.0},  # Head <- head + (head - neck)
        {16: 1.0},  # LShoulder
        {18: 1.0},  # LElbow
        {20: 1.0},  # LWrist
        {17: 1.0},  # RShoulder
        {19: 1.0},  # RElbow
        {21: 1.0},  # RWrist
    ],
    SMPL_JOINTS,
)
#: The export's SMPL joints from the simulator's 17: the joints :data:`SMPL_TO_H36M` reads
#: are copied back, so a written and re-read pose equals the original on every joint but
#: Head (which comes back as 2 Neck/Nose - Thorax); the others are placed between their
#: neighbours (spine1, spine3, the collars) or on the end of their limb (feet, hands).
H36M_TO_SMPL = _matrix(
    [
        {0: 1.0},  # pelvis
        {4: 1.0},  # left_hip
        {1: 1.0},  # right_hip
        {0: 0.5, 7: 0.5},  # spine1
        {5: 1.0},  # left_knee
        {2: 1.0},  # right_knee
        {7: 1.0},  # spine2
        {6: 1.0},  # left_ankle
        {3: 1.0},  # right_ankle
        {7: 0.5, 8: 0.5},  # spine3
        {6: 1.0},  # left_foot (the simulator has no toes)
        {3: 1.0},  # right_foot
        {8: 1.0},  # neck
        {8: 0.5, 11: 0.5},  # left_collar
        {8: 0.5, 14: 0.5},  # right_collar
        {9: 1.0},  # head
        {11: 1.0},  # left_shoulder
        {14: 1.0},  # right_shoulder
        {12: 1.0},  # left_elbow
        {15: 1.0},  # right_elbow
        {13: 1.0},  # left_wrist
        {16: 1.0},  # right_wrist
        {13: 1.0},  # left_hand
        {16: 1.0},  # right_hand
    ],
    NUM_JOINTS,
)


class NotReli11dError(ValueError):
    """A file or folder that is not RELI11D data; the message names it and says why."""


# What a pickle of numpy arrays needs (numpy 1 and 2 name the module differently).
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
}


class _ArraysOnly(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _ALLOWED or (module == "numpy" and name.endswith("DType")):
            return super().find_class(module, name)
        if module.startswith("numpy.dtypes"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"holds a {module}.{name}, not only numpy arrays")


@dataclass
class Clips:
    """One RELI11D pickle's clips: ``points`` (N, T, P, 3), ``joints`` (N, T, 24, 3).

    ``keys`` are every key of the file (for :func:`inspect_folder`); ``up`` is the axis the
    file had up before it was turned z-up (``"+z"`` when it already was).
    """

    path: Path
    points: np.ndarray
    joints: np.ndarray
    keys: tuple[str, ...]
    up: str = "+z"

    @property
    def num_clips(self) -> int:
        """Clips (rows) in the file."""
        return int(self.points.shape[0])

    @property
    def frames_per_clip(self) -> int:
        """Consecutive frames per clip (16 in the release)."""
        return int(self.points.shape[1])


def read_clips(path: str | Path) -> Clips:
    """The clips of one RELI11D pickle, checked and turned z-up.

    :class:`NotReli11dError` names the file and what is wrong: not a pickle of numpy
    arrays, a missing key, arrays whose clip and frame counts disagree.
    """
    path = Path(path)
    try:
        data = _ArraysOnly(io.BytesIO(path.read_bytes())).load()
    except OSError as err:
        raise NotReli11dError(f"cannot read {path}: {err.strerror}") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError) as err:
        raise NotReli11dError(f"{path} is not a RELI11D pickle: {err}") from None
    if not isinstance(data, dict):
        raise NotReli11dError(f"{path} holds a {type(data).__name__}, not a dict of arrays")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise NotReli11dError(
            f"{path} has no {', '.join(missing)} (its keys: {', '.join(map(str, data))})"
        )
    points = np.asarray(data[POINTS_KEY], dtype=np.float32)
    joints = np.asarray(data[JOINTS_KEY], dtype=np.float32)
    if points.ndim != 4 or points.shape[-1] != 3:
        raise NotReli11dError(f"{path}: {POINTS_KEY} is {points.shape}, not (clips, frames, P, 3)")
    if joints.shape[:2] != points.shape[:2] or joints.shape[2:] != (SMPL_JOINTS, 3):
        raise NotReli11dError(
            f"{path}: {JOINTS_KEY} is {joints.shape}, not {(*points.shape[:2], SMPL_JOINTS, 3)} "
            f"to match {POINTS_KEY} {points.shape}"
        )
    for key in ("trans_2D", "joint3d_wo_trans_2D", "pose_2D"):
        if key in data and np.shape(data[key])[:2] != points.shape[:2]:
            raise NotReli11dError(
                f"{path}: {key} has {np.shape(data[key])[:2]} clips x frames, "
                f"{POINTS_KEY} {points.shape[:2]}"
            )
    if not (np.isfinite(points).all() and np.isfinite(joints).all()):
        raise NotReli11dError(f"{path}: non-finite points or joints")
    clips = Clips(path, points, joints, tuple(map(str, data)))
    return _z_up(clips)


def _z_up(clips: Clips) -> Clips:
    """``clips`` turned so that pelvis-to-neck points along +z (a proper rotation)."""
    if clips.num_clips == 0:
        return clips
    spine = np.median((clips.joints[..., 12, :] - clips.joints[..., 0, :]).reshape(-1, 3), 0)
    axis = int(np.argmax(np.abs(spine)))
    sign = 1.0 if spine[axis] > 0 else -1.0
    up = f"{'+' if sign > 0 else '-'}{'xyz'[axis]}"
    if up == "+z":
        return clips
    new_z = np.eye(3)[axis] * sign
    new_x = np.eye(3)[(axis + 1) % 3]
    turn = np.stack([new_x, np.cross(new_z, new_x), new_z])  # rows: the new axes
    pad = ~clips.points.any(axis=-1, keepdims=True)
    points = np.where(pad, 0.0, clips.points @ turn.T).astype(np.float32)
    joints = (clips.joints @ turn.T).astype(np.float32)
    return Clips(clips.path, points, joints, clips.keys, up)


def to_sensing(clips: Clips, rows: np.ndarray | None = None, *, subject: int = 0) -> SensingData:
    """Frames of ``clips`` (all, or the flat frame indices ``rows``) as :class:`SensingData`.

    Frame ``i`` of the flat order is frame ``i % T`` of clip ``i // T``.
    """
    t = clips.frames_per_clip
    points = clips.points.reshape(-1, *clips.points.shape[2:])
    joints = clips.joints.reshape(-1, SMPL_JOINTS, 3)
    if rows is not None:
        points, joints = points[rows], joints[rows]
    n = len(points)
    pose = np.einsum("hs,nsc->nhc", SMPL_TO_H36M, joints).astype(np.float32)
    mask = points.any(axis=-1)
    return SensingData(
        inputs={"lidar": np.ascontiguousarray(points, dtype=np.float32)},
        masks={"lidar": mask},
        present={"lidar": np.ones(n, dtype=bool)},
        pose=pose,
        action=np.full(n, UNLABELLED, dtype=np.int64),
        location=pose[:, 0, :2].copy(),
        scene=np.zeros(n, dtype=np.int64),
        subject=np.full(n, subject, dtype=np.int64),
        meta={"source": "reli11d", "file": str(clips.path), "frames_per_clip": t},
    )


def split_files(root: str | Path) -> tuple[list[Path], list[Path]]:
    """The folder's training pickles and its test pickles (names starting with ``test``)."""
    root = Path(root)
    if not root.is_dir():
        raise NotReli11dError(f"{root} is not a folder")
    files = sorted(p for p in root.glob("*.pkl") if p.is_file())
    if not files:
        raise NotReli11dError(f"{root} holds no *.pkl file: not a folder of RELI11D pickles")
    test = [p for p in files if p.name.lower().startswith(TEST_PREFIX)]
    return [p for p in files if p not in test], test


def inspect_folder(
    root: str | Path, *, progress: Callable[[Iterable[Path]], Iterable[Path]] | None = None
) -> dict[str, object]:
    """What a folder of RELI11D pickles holds: per file its split, clips, frames, keys.

    Every file is read; one that cannot be is listed under ``problems`` (the others are
    still counted). :class:`NotReli11dError` if no file is readable.
    """
    train, test = split_files(root)
    files, problems = [], []
    for path in progress(train + test) if progress else train + test:
        try:
            clips = read_clips(path)
        except NotReli11dError as err:
            problems.append(str(err))
            continue
        pad = ~clips.points.any(axis=-1)
        files.append(
            {
                "file": path.name,
                "split": "test" if path in test else "train",
                "clips": clips.num_clips,
                "frames_per_clip": clips.frames_per_clip,
                "frames": clips.num_clips * clips.frames_per_clip,
                "points_per_frame": int(clips.points.shape[2]),
                "padded_point_share": float(pad.mean()) if pad.size else 0.0,
                "up_axis": clips.up,
                "keys": list(clips.keys),
                "unknown_keys": [k for k in clips.keys if k not in KNOWN_KEYS],
            }
        )
    if not files:
        raise NotReli11dError(f"{root}: no readable RELI11D pickle ({'; '.join(problems)})")

    def frames(split: str) -> int:
        return sum(int(f["frames"]) for f in files if f["split"] == split)

    return {
        "root": str(Path(root)),
        "files": files,
        "train_frames": frames("train"),
        "test_frames": frames("test"),
        "clips": sum(int(f["clips"]) for f in files),
        "problems": problems,
    }


def smpl_joints(pose: np.ndarray) -> np.ndarray:
    """SMPL's 24 joints ``(..., 24, 3)`` from the simulator's 17 (:data:`H36M_TO_SMPL`)."""
    return np.einsum("sh,...hc->...sc", H36M_TO_SMPL, pose)


def write_clips(path: str | Path, data: SensingData, frames_per_clip: int = CLIP_FRAMES) -> Path:
    """``data`` (consecutive frames, a multiple of ``frames_per_clip``) as a RELI11D pickle.

    The keys the reader takes are written as the release has them (float32, points
    padded with zeros to 512), plus ``trans_2D`` (the pelvis) and ``joint3d_wo_trans_2D``
    (the joints minus it).
    """
    n = len(data)
    if n == 0 or n % frames_per_clip:
        raise ValueError(f"{n} frames are not whole clips of {frames_per_clip}")
    shape = (n // frames_per_clip, frames_per_clip)
    joints = smpl_joints(data.pose).astype(np.float32)
    trans = joints[:, 0, :]
    points = np.where(data.masks["lidar"][..., None], data.inputs["lidar"], 0.0)
    record = {
        POINTS_KEY: points.astype(np.float32).reshape(*shape, *points.shape[1:]),
        JOINTS_KEY: joints.reshape(*shape, SMPL_JOINTS, 3),
        "joint3d_wo_trans_2D": (joints - trans[:, None, :]).reshape(*shape, SMPL_JOINTS, 3),
        "trans_2D": trans.reshape(*shape, 3),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        pickle.dump(record, f, protocol=4)
    return path


def export_simulation(
    out: str | Path,
    *,
    train_subjects: int = 4,
    test_subjects: int = 2,
    clips: int = 8,
    scene: str = "E01",
    seed: int = 0,
    progress: Callable[[Iterable[int]], Iterable[int]] | None = None,
) -> list[Path]:
    """Simulated people as RELI11D pickles: ``train.pkl`` and one ``test_sNN.pkl`` each.

    Every subject performs a run of the simulator's actions, ``clips`` clips of 16
    frames each, seen by a 512-point LiDAR in ``scene``; clip ``k`` continues clip
    ``k - 1``'s motion. A pure function of its arguments.
    """
    from umeda_flwr.data.mmfi.export import ACTION_MOTIONS, simulate_sequence
    from umeda_flwr.data.synthetic import SensorSpec

    if min(train_subjects, test_subjects, clips) < 1:
        raise ValueError("train_subjects, test_subjects and clips must be >= 1")
    spec = SensorSpec(modalities=("lidar",), lidar_points=CLOUD_POINTS)
    actions = sorted(ACTION_MOTIONS)
    subjects = range(1, train_subjects + test_subjects + 1)

    def person(subject: int) -> SensingData:
        rng = np.random.default_rng([seed, subject])
        action = actions[int(rng.integers(len(actions)))]
        return simulate_sequence(
            subject,
            action,
            scene=scene,
            frames=clips * CLIP_FRAMES,
            sensors=spec,
            rng=rng,
            subject_seed=seed,
        )

    people = {s: person(s) for s in (progress(subjects) if progress else subjects)}
    train = [people[s] for s in subjects if s <= train_subjects]
    written = [write_clips(Path(out) / "train.pkl", SensingData.concat(train))]
    for s in subjects:
        if s > train_subjects:
            written.append(write_clips(Path(out) / f"test_s{s:02d}.pkl", people[s]))
    return written


# --- the federation: clients hold consecutive clips of the training files ---------------

#: The sensor profile of every RELI11D client and of the held-out set: the 512-point LiDAR.
PROFILE = "lidar-512"


@dataclass(frozen=True)
class Reli11dClientProfile(ClientProfile):
    """A client of a RELI11D federation: a block of consecutive training clips."""

    @property
    def sensors(self) -> SensorSpec:
        """RELI11D's LiDAR (the model reads no other RELI11D stream)."""
        return SensorSpec(modalities=("lidar",), lidar_points=CLOUD_POINTS)


@lru_cache(maxsize=4)
def _read(path: str) -> Clips:
    return read_clips(path)


def _frames(clips: Clips, clip_rows: np.ndarray, stride: int) -> np.ndarray:
    """Flat frame indices of clips ``clip_rows``, every ``stride``-th frame of each."""
    t = clips.frames_per_clip
    return (clip_rows[:, None] * t + np.arange(0, t, stride)[None, :]).reshape(-1)


def client_clips(partition_id: int, num_partitions: int, root: str) -> list[tuple[int, int]]:
    """(file index, clip) of client ``partition_id``: its share of the training clips.

    The training files' clips, in file and clip order, are cut into ``num_partitions``
    consecutive blocks of (nearly) equal size: a client holds a few whole recordings, as a
    LiDAR box would, rather than a random sample of everyone's.
    """
    train, _ = split_files(root)
    if not train:
        raise NotReli11dError(f"{root} has only test files (test*.pkl): nothing to train on")
    all_clips = [(i, c) for i, path in enumerate(train) for c in range(_read(str(path)).num_clips)]
    if len(all_clips) < num_partitions:
        raise NotReli11dError(
            f"{root}: {len(all_clips)} training clips cannot be shared by {num_partitions} clients"
        )
    bounds = np.linspace(0, len(all_clips), num_partitions + 1).round().astype(int)
    return all_clips[bounds[partition_id] : bounds[partition_id + 1]]


def load_client_data(partition_id: int, num_partitions: int, cfg: UmedaConfig) -> ClientData:
    """Client ``partition_id``'s frames: its clips, the last ``data.test-fraction`` held out.

    The held-out clips come after the training ones in time, so neighbouring frames do not
    leak into them; ``reli11d.frame-stride`` keeps every k-th frame of a clip.
    """
    root = str(Path(cfg.reli11d_root).expanduser())
    mine = client_clips(partition_id, num_partitions, root)
    n_test = int(round(cfg.data.test_fraction * len(mine))) if len(mine) > 1 else 0
    n_test = min(max(n_test, 1 if len(mine) > 1 else 0), len(mine) - 1)
    train_files, _ = split_files(root)
    parts = []
    for chunk in (mine[: len(mine) - n_test], mine[len(mine) - n_test :]):
        datas = []
        for i in sorted({f for f, _ in chunk}):
            clips = _read(str(train_files[i]))
            rows = np.array([c for f, c in chunk if f == i], dtype=np.int64)
            frames = _frames(clips, rows, cfg.reli11d.frame_stride)
            datas.append(to_sensing(clips, frames, subject=i))
        parts.append(SensingData.concat(datas) if datas else _empty())
    profile = Reli11dClientProfile(
        partition_id=partition_id,
        client_type="RELI11D",
        profile=PROFILE,
        scene="RELI11D",
        subjects=tuple(sorted({f for f, _ in mine})),
    )
    return ClientData(profile=profile, train=parts[0], test=parts[1])


def load_global_test(cfg: UmedaConfig) -> list[tuple[str, SensingData]]:
    """The server's held-out set: up to ``data.global-test-samples`` frames of the test files.

    Drawn uniformly (seeded by the run's seed) from every ``reli11d.frame-stride``-th frame
    of the test files' clips; the files' subjects follow the training files'.
    """
    root = str(Path(cfg.reli11d_root).expanduser())
    train, test = split_files(root)
    if not test:
        raise NotReli11dError(
            f"{root} has no test file (a pickle named test*.pkl, as the release's "
            "test_<actor>3.pkl): the server has nothing to score on"
        )
    pool = []
    for k, path in enumerate(test):
        clips = _read(str(path))
        frames = _frames(clips, np.arange(clips.num_clips), cfg.reli11d.frame_stride)
        pool += [(k, f) for f in frames]
    rng = np.random.default_rng([cfg.seed, _GLOBAL_STREAM])
    size = min(cfg.data.global_test_samples, len(pool))
    chosen = np.sort(rng.choice(len(pool), size, replace=False))
    datas = []
    for k, path in enumerate(test):
        rows = np.array([pool[c][1] for c in chosen if pool[c][0] == k], dtype=np.int64)
        if len(rows):
            datas.append(to_sensing(_read(str(path)), rows, subject=len(train) + k))
    return [(f"reli11d/{PROFILE}", SensingData.concat(datas))]


def _empty() -> SensingData:
    return SensingData(
        inputs={"lidar": np.zeros((0, CLOUD_POINTS, 3), np.float32)},
        masks={"lidar": np.zeros((0, CLOUD_POINTS), bool)},
        present={"lidar": np.zeros(0, bool)},
        pose=np.zeros((0, NUM_JOINTS, 3), np.float32),
        action=np.zeros(0, np.int64),
        location=np.zeros((0, 2), np.float32),
        scene=np.zeros(0, np.int64),
        subject=np.zeros(0, np.int64),
    )


__all__ = [
    "CLIP_FRAMES",
    "CLOUD_POINTS",
    "H36M_TO_SMPL",
    "KNOWN_KEYS",
    "SMPL_NAMES",
    "SMPL_TO_H36M",
    "UNLABELLED",
    "PROFILE",
    "Clips",
    "NotReli11dError",
    "Reli11dClientProfile",
    "client_clips",
    "export_simulation",
    "inspect_folder",
    "load_client_data",
    "load_global_test",
    "read_clips",
    "smpl_joints",
    "split_files",
    "to_sensing",
    "write_clips",
]
