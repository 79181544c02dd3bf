"""MM-Fi's released layout: conventions, splits, the lazy reader and the tree inspection.

See :mod:`umeda_flwr.data.mmfi` for the layout and how its flaws are handled.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from umeda_flwr.config import MMFiConfig
from umeda_flwr.data.synthetic import SensorSpec
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS, POINT_CHANNELS, SensingData

#: Every modality folder of the release, in the toolbox's order.
ALL_MODALITIES: tuple[str, ...] = (
    "infra1",
    "infra2",
    "depth",
    "rgb",
    "lidar",
    "mmwave",
    "wifi-csi",
)
FILE_SUFFIX: dict[str, str] = {
    "rgb": ".npy",
    "infra1": ".npy",
    "infra2": ".npy",
    "lidar": ".bin",
    "mmwave": ".bin",
    "depth": ".png",
    "wifi-csi": ".mat",
}
CSI_KEY = "CSIamp"
CSI_SHAPE = (3, 114, 10)
KEYPOINT_SHAPE = (17, 2)
FRAMES_PER_SEQUENCE = 297
FRAME_RATE_HZ = 10.0
GROUND_TRUTH = "ground_truth.npy"
SUBJECTS_PER_SCENE = 10
NUM_SCENES = 4
ALL_SUBJECTS: tuple[str, ...] = tuple(f"S{i:02d}" for i in range(1, 41))
ALL_ACTIONS: tuple[str, ...] = tuple(f"A{i:02d}" for i in range(1, 28))
PROTOCOL_ACTIONS: dict[str, tuple[str, ...]] = {
    # Daily activities.
    "protocol1": (
        "A02",
        "A03",
        "A04",
        "A05",
        "A13",
        "A14",
        "A17",
        "A18",
        "A19",
        "A20",
        "A21",
        "A22",
        "A23",
        "A27",
    ),  # fmt: skip
    # Rehabilitation exercises.
    "protocol2": (
        "A01",
        "A06",
        "A07",
        "A08",
        "A09",
        "A10",
        "A11",
        "A12",
        "A15",
        "A16",
        "A24",
        "A25",
        "A26",
    ),  # fmt: skip
    "protocol3": ALL_ACTIONS,
}
RANDOM_SPLIT_RATIO = 0.8
CROSS_SUBJECT_VAL: tuple[str, ...] = tuple(f"S{i:02d}" for i in range(5, 41, 5))
CROSS_SCENE_VAL_SCENE = "E04"

_SCENE_RE = re.compile(r"^E\d\d$")
_SUBJECT_RE = re.compile(r"^S\d\d$")
_ACTION_RE = re.compile(r"^A\d\d$")
_FRAME_RE = re.compile(r"^frame(\d+)\.\w+$")
# A random stream derived from the run seed (federation.py has the others).
_SUBSAMPLE_STREAM = 43


class NotMMFiTreeError(ValueError):
    """The folder is not an MM-Fi tree (no ``E0x/Sxx/Axx`` folders)."""


def scene_of(subject: str) -> str:
    """The scene a subject was recorded in: S01-S10 in E01, S11-S20 in E02, ..."""
    number = id_number(subject, "S")
    if not 1 <= number <= SUBJECTS_PER_SCENE * NUM_SCENES:
        raise ValueError(f"subject {subject!r} does not exist in MM-Fi (S01..S40)")
    return f"E{(number - 1) // SUBJECTS_PER_SCENE + 1:02d}"


def num_actions(cfg: MMFiConfig) -> int:
    """Size of the action head: the number of actions of ``cfg.protocol``."""
    return len(PROTOCOL_ACTIONS[cfg.protocol])


def action_label(action: str, protocol: str) -> int:
    """Class id of ``action`` (``"A13"``) under ``protocol``: its index in the protocol."""
    return PROTOCOL_ACTIONS[protocol].index(action)


def id_number(name: str, prefix: str) -> int:
    """The number of an MM-Fi name: ``id_number("S07", "S") == 7``; ValueError otherwise."""
    if len(name) != 3 or name[0] != prefix or not name[1:].isdigit():
        raise ValueError(f"{name!r} is not an MM-Fi {prefix}xx name")
    return int(name[1:])


SplitForm = dict[str, tuple[str, ...]]


def split_forms(
    protocol: str, split: str, *, seed: int = 0, split_file: str | Path = ""
) -> tuple[SplitForm, SplitForm]:
    """Train and validation membership ``{subject: actions}`` as the MM-Fi toolbox decides.

    ``random``: for the k-th action of the protocol, ``numpy.random.RandomState(seed + k)``
    permutes the 40 subjects and the first ``floor(0.8 * 40) = 32`` train on that action
    (the toolbox reseeds the legacy global generator the same way; this uses its own
    generator object, with identical draws). ``cross-subject`` and ``cross-scene`` train
    on every action of the protocol for their subjects. ``manual`` reads ``split_file``.
    """
    actions = PROTOCOL_ACTIONS[protocol]
    train: dict[str, list[str]] = {}
    val: dict[str, list[str]] = {}
    if split == "random":
        n_train = int(math.floor(RANDOM_SPLIT_RATIO * len(ALL_SUBJECTS)))
        for k, action in enumerate(actions):
            order = np.random.RandomState(seed + k).permutation(len(ALL_SUBJECTS))
            for i, subject_index in enumerate(order):
                form = train if i < n_train else val
                form.setdefault(ALL_SUBJECTS[subject_index], []).append(action)
        return _sorted_form(train), _sorted_form(val)
    if split == "cross-subject":
        val_subjects = set(CROSS_SUBJECT_VAL)
    elif split == "cross-scene":
        val_subjects = {s for s in ALL_SUBJECTS if scene_of(s) == CROSS_SCENE_VAL_SCENE}
    elif split == "manual":
        return read_split_file(split_file, protocol)
    else:
        raise ValueError(f"unknown MM-Fi split {split!r}")
    return (
        {s: actions for s in ALL_SUBJECTS if s not in val_subjects},
        {s: actions for s in ALL_SUBJECTS if s in val_subjects},
    )


def read_split_file(path: str | Path, protocol: str) -> tuple[SplitForm, SplitForm]:
    """A manual split: TOML tables ``[train_dataset]`` and ``[val_dataset]``.

    Each table has ``subjects = ["S01", ...]`` and ``actions = ["A02", ...]`` (the toolbox's
    ``manual_split`` keys); every action must belong to ``protocol``, since the action
    head only has the protocol's classes.
    """
    path = Path(path)
    try:
        spec = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"mmfi.split-file {str(path)!r}: cannot read it ({err})") from None
    forms = []
    for table in ("train_dataset", "val_dataset"):
        entry = spec.get(table)
        if not isinstance(entry, dict) or not {"subjects", "actions"} <= set(entry):
            raise ValueError(
                f"mmfi.split-file {str(path)!r}: needs a [{table}] table with "
                "'subjects' and 'actions' lists"
            )
        subjects, actions = list(entry["subjects"]), list(entry["actions"])
        for s in subjects:
            if s not in ALL_SUBJECTS:
                raise ValueError(f"mmfi.split-file {str(path)!r}: unknown subject {s!r}")
        for a in actions:
            if a not in PROTOCOL_ACTIONS[protocol]:
                raise ValueError(
                    f"mmfi.split-file {str(path)!r}: action {a!r} is not in {protocol} "
                    f"({', '.join(PROTOCOL_ACTIONS[protocol])})"
                )
        forms.append({s: tuple(sorted(actions)) for s in subjects})
    return forms[0], forms[1]


def _sorted_form(form: dict[str, list[str]]) -> SplitForm:
    return {s: tuple(sorted(a)) for s, a in sorted(form.items())}


@dataclass(frozen=True, order=True)
class SequenceKey:
    """One recorded sequence: a subject doing an action in a scene."""

    scene: str
    subject: str
    action: str

    def path(self, root: Path) -> Path:
        """The sequence's folder under ``root``."""
        return root / self.scene / self.subject / self.action

    def frame_path(self, root: Path, modality: str, index: int) -> Path:
        """File of frame ``index`` (0-based) of ``modality``: ``frame{index+1:03d}.ext``."""
        return self.path(root) / modality / f"frame{index + 1:03d}{FILE_SUFFIX[modality]}"

    def __str__(self) -> str:
        return f"{self.scene}/{self.subject}/{self.action}"


@dataclass
class ReadReport:
    """What a reader found wrong and what it did about it."""

    skipped_frames: int = 0
    unreadable_frames: int = 0
    repaired_values: int = 0
    problems: list[str] = field(default_factory=list)
    _seen: set[str] = field(default_factory=set, repr=False)

    def problem(self, message: str) -> None:
        """Record ``message`` once."""
        if message not in self._seen:
            self._seen.add(message)
            self.problems.append(message)


def list_sequences(root: str | Path) -> list[SequenceKey]:
    """Every ``E0x/Sxx/Axx`` folder under ``root``, sorted (directory listings only).

    Raises :class:`NotMMFiTreeError` when ``root`` is not a folder or holds none.
    """
    root = Path(root)
    if not root.is_dir():
        raise NotMMFiTreeError(f"{root} is not a folder")
    out = []
    for scene in _subdirs(root, _SCENE_RE):
        for subject in _subdirs(scene, _SUBJECT_RE):
            for action in _subdirs(subject, _ACTION_RE):
                out.append(SequenceKey(scene.name, subject.name, action.name))
    if not out:
        raise NotMMFiTreeError(f"{root} holds no E0x/Sxx/Axx folders: not an MM-Fi tree")
    return out


def _subdirs(path: Path, pattern: re.Pattern[str]) -> list[Path]:
    return sorted(p for p in path.iterdir() if pattern.match(p.name) and p.is_dir())


def repair_csi(amp: np.ndarray) -> tuple[np.ndarray, int]:
    """The toolbox's CSI repair: inf to NaN, NaN to its packet's mean; returns the count.

    A packet (``amp[:, :, p]``) with no finite value takes the frame's finite mean instead
    (the toolbox would leave NaN there); a frame with none raises ValueError.
    """
    data = np.array(amp, dtype=np.float64)
    bad = ~np.isfinite(data)
    count = int(bad.sum())
    if count == 0:
        return data, 0
    data[bad] = np.nan
    if bad.all():
        raise ValueError("no finite CSI value in the frame")
    frame_mean = np.nanmean(data)
    for p in range(data.shape[-1]):
        packet = data[..., p]
        holes = np.isnan(packet)
        if holes.any():
            packet[holes] = frame_mean if holes.all() else np.nanmean(packet)
    return data, count


def min_max(data: np.ndarray) -> np.ndarray:
    """``(x - min) / (max - min)`` over the whole frame (zeros for a constant frame)."""
    lo, hi = float(np.min(data)), float(np.max(data))
    if hi == lo:
        return np.zeros_like(data)
    return (data - lo) / (hi - lo)


class MMFiReader:
    """Lazy reader of an MM-Fi tree: sequences, usable frames, frames as SensingData.

    Parameters
    ----------
    root
        The tree's root (holding ``E01`` ...).
    normalize_csi
        Min-max normalize each CSI frame after the repair, as the toolbox does.
    cache_size
        Ground truths kept in memory (a sequence's is 297 x 17 x 3 floats).

    """

    def __init__(
        self, root: str | Path, *, normalize_csi: bool = True, cache_size: int = 32
    ) -> None:
        self.root = Path(root)
        self.normalize_csi = normalize_csi
        self.report = ReadReport()
        self._sequences = list_sequences(self.root)
        self._gt_cache: OrderedDict[SequenceKey, np.ndarray | None] = OrderedDict()
        self._usable: dict[tuple[SequenceKey, tuple[str, ...]], np.ndarray] = {}
        self._cache_size = cache_size

    def sequences(self) -> list[SequenceKey]:
        """Every sequence of the tree, sorted."""
        return list(self._sequences)

    def modalities(self) -> list[str]:
        """Modality folders found in any sequence, in :data:`ALL_MODALITIES` order."""
        found = set()
        for seq in self._sequences:
            found.update(p.name for p in seq.path(self.root).iterdir() if p.is_dir())
        return [m for m in ALL_MODALITIES if m in found]

    def ground_truth(self, seq: SequenceKey) -> np.ndarray | None:
        """``(F, 17, 3)`` float32 poses in metres, or None (reported) if unreadable."""
        if seq in self._gt_cache:
            self._gt_cache.move_to_end(seq)
            return self._gt_cache[seq]
        path = seq.path(self.root) / GROUND_TRUTH
        gt = None
        try:
            arr = np.load(path)
            if arr.ndim != 3 or arr.shape[1:] != (NUM_JOINTS, 3):
                self.report.problem(f"{path}: ground truth is {arr.shape}, expected (F, 17, 3)")
            elif not np.all(np.isfinite(arr)):
                self.report.problem(f"{path}: ground truth has non-finite values")
            else:
                gt = arr.astype(np.float32)
        except FileNotFoundError:
            self.report.problem(f"{path}: missing ground truth")
        except (OSError, ValueError) as err:
            self.report.problem(f"{path}: unreadable ground truth ({err})")
        self._gt_cache[seq] = gt
        if len(self._gt_cache) > self._cache_size:
            self._gt_cache.popitem(last=False)
        return gt

    def num_frames(self, seq: SequenceKey) -> int:
        """Frames of the sequence (its ground truth's length; 0 if that is unreadable)."""
        gt = self.ground_truth(seq)
        return 0 if gt is None else len(gt)

    def usable_frames(self, seq: SequenceKey, modalities: Sequence[str]) -> np.ndarray:
        """0-based indices of the frames whose files exist and are non-empty in every modality.

        Zero-byte frames are skipped, counted (once per sequence and modality set) and
        reported with their path; so is a missing folder or file.
        """
        key = (seq, tuple(modalities))
        if key in self._usable:
            return self._usable[key]
        n = self.num_frames(seq)
        ok = np.ones(n, dtype=bool)
        zero = np.zeros(n, dtype=bool)
        for m in modalities:
            folder = seq.path(self.root) / m
            if not folder.is_dir():
                self.report.problem(f"{folder}: missing modality folder")
                ok[:] = False
                continue
            sizes = _frame_sizes(folder, FILE_SUFFIX[m])
            for i in range(n):
                size = sizes.get(i)
                if size is None:
                    self.report.problem(f"{seq.frame_path(self.root, m, i)}: missing frame file")
                    ok[i] = False
                elif size == 0:
                    zero[i] = True
                    path = seq.frame_path(self.root, m, i)
                    self.report.problem(f"{path}: zero-byte file, frame skipped")
        skipped = zero & ok
        self.report.skipped_frames += int(skipped.sum())
        usable = np.flatnonzero(ok & ~zero)
        self._usable[key] = usable
        return usable

    def read_frame(self, seq: SequenceKey, modality: str, index: int) -> np.ndarray | None:
        """One frame of one modality, decoded as the toolbox does; None (reported) on failure.

        lidar ``(P, 3)`` and mmwave ``(P, 5)`` float64; wifi-csi ``(3, 114, 10)`` float64,
        repaired (and min-max normalized if the reader does); depth ``(H, W)`` float32
        metres; rgb/infra ``(17, 2)`` keypoints.
        """
        path = seq.frame_path(self.root, modality, index)
        try:
            return self._decode(path, modality)
        except Exception as err:  # any decoder failure is a corrupt file, reported
            self.report.problem(f"{path}: unreadable ({type(err).__name__}: {err})")
            return None

    def _decode(self, path: Path, modality: str) -> np.ndarray:
        if modality in POINT_CHANNELS:
            raw = path.read_bytes()
            channels = POINT_CHANNELS[modality]
            if len(raw) % (8 * channels):
                raise ValueError(f"{len(raw)} bytes is not a whole number of float64 x {channels}")
            points = np.frombuffer(raw, dtype=np.float64).reshape(-1, channels)
            if not np.all(np.isfinite(points)):
                raise ValueError("non-finite point coordinates")
            return points
        if modality == "wifi-csi":
            from scipy.io import loadmat

            mat = loadmat(str(path))
            if CSI_KEY not in mat:
                raise KeyError(f"no {CSI_KEY!r} key")
            amp = np.asarray(mat[CSI_KEY])
            if amp.shape != CSI_SHAPE:
                raise ValueError(f"{CSI_KEY} is {amp.shape}, expected {CSI_SHAPE}")
            amp, repaired = repair_csi(amp)
            self.report.repaired_values += repaired
            return min_max(amp) if self.normalize_csi else amp
        if modality == "depth":
            from PIL import Image

            with Image.open(path) as img:
                mm = np.asarray(img)
            if mm.ndim != 2:
                raise ValueError(f"depth image is {mm.shape}, expected (H, W)")
            return (mm.astype(np.float64) * 0.001).astype(np.float32)
        arr = np.load(path)
        if arr.shape != KEYPOINT_SHAPE:
            raise ValueError(f"keypoints are {arr.shape}, expected {KEYPOINT_SHAPE}")
        return arr

    def items(
        self, sequences: Iterable[SequenceKey], modalities: Sequence[str], *, stride: int = 1
    ) -> list[tuple[SequenceKey, int]]:
        """Frame unit: ``(sequence, frame index)`` of the usable frames, every ``stride``-th."""
        return [
            (seq, int(i))
            for seq in sequences
            for i in self.usable_frames(seq, modalities)[::stride]
        ]

    def load(
        self,
        items: Sequence[tuple[SequenceKey, int]],
        spec: SensorSpec,
        *,
        protocol: str = "protocol3",
        seed: int = 0,
    ) -> SensingData:
        """Frames ``items`` with the sensors of ``spec`` as one :class:`SensingData`.

        Point clouds are padded to the spec's budget with a mask; a frame with more points
        keeps a seeded random subset (the same for every client). Depth is resized to the
        spec's shape. Frames with an unreadable file are dropped and counted.
        """
        names = [m for m in MODALITIES if m in spec.modalities]
        inputs: dict[str, list[np.ndarray]] = {m: [] for m in names}
        masks: dict[str, list[np.ndarray]] = {m: [] for m in names if m in POINT_CHANNELS}
        pose, action, scene, subject = [], [], [], []
        for seq, index in items:
            gt = self.ground_truth(seq)
            if gt is None or index >= len(gt):
                continue
            frame = {m: self.read_frame(seq, m, index) for m in names}
            if any(v is None for v in frame.values()):
                self.report.unreadable_frames += 1
                continue
            for m in names:
                if m in POINT_CHANNELS:
                    budget = spec.lidar_points if m == "lidar" else spec.mmwave_points
                    points, mask = _fit_points(frame[m], budget, _frame_rng(seed, seq, index, m))
                    inputs[m].append(points)
                    masks[m].append(mask)
                elif m == "depth":
                    inputs[m].append(_resize(frame[m], spec.depth_shape))
                else:
                    inputs[m].append(frame[m].astype(np.float32))
            pose.append(gt[index])
            action.append(action_label(seq.action, protocol))
            scene.append(id_number(seq.scene, "E") - 1)
            subject.append(id_number(seq.subject, "S"))
        n = len(pose)
        arrays = {m: _stack(inputs[m], n, _empty_shape(m, spec)) for m in names}
        mask_arrays = {
            m: np.stack(masks[m]) if n else np.zeros((0, arrays[m].shape[1]), bool) for m in masks
        }
        pose_arr = np.stack(pose) if n else np.zeros((0, NUM_JOINTS, 3), np.float32)
        return SensingData(
            inputs=arrays,
            masks=mask_arrays,
            present={m: np.ones(n, dtype=bool) for m in names},
            pose=pose_arr,
            action=np.asarray(action, dtype=np.int64),
            location=pose_arr[:, 0, :2].copy(),
            scene=np.asarray(scene, dtype=np.int64),
            subject=np.asarray(subject, dtype=np.int64),
            meta={"source": "mmfi", "protocol": protocol},
        )

    def sequence(
        self, seq: SequenceKey, spec: SensorSpec, *, protocol: str = "protocol3", seed: int = 0
    ) -> SensingData:
        """Sequence unit: every usable frame of ``seq``, in time order."""
        return self.load(self.items([seq], spec.modalities), spec, protocol=protocol, seed=seed)


def _frame_sizes(folder: Path, suffix: str) -> dict[int, int]:
    sizes = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            match = _FRAME_RE.match(entry.name)
            if match and entry.name.endswith(suffix):
                sizes[int(match.group(1)) - 1] = entry.stat().st_size
    return sizes


def _frame_rng(seed: int, seq: SequenceKey, index: int, modality: str) -> np.random.Generator:
    ids = [id_number(seq.scene, "E"), id_number(seq.subject, "S"), id_number(seq.action, "A")]
    return np.random.default_rng(
        [seed, _SUBSAMPLE_STREAM, *ids, index, ALL_MODALITIES.index(modality)]
    )


def _fit_points(
    points: np.ndarray, budget: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    if len(points) > budget:
        points = points[np.sort(rng.choice(len(points), budget, replace=False))]
    out = np.zeros((budget, points.shape[1]), np.float32)
    out[: len(points)] = points
    mask = np.zeros(budget, bool)
    mask[: len(points)] = True
    return out, mask


def _resize(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if image.shape == tuple(shape):
        return image.astype(np.float32)
    rows = (np.arange(shape[0]) + 0.5) * image.shape[0] / shape[0]
    cols = (np.arange(shape[1]) + 0.5) * image.shape[1] / shape[1]
    return image[rows.astype(int)][:, cols.astype(int)].astype(np.float32)


def _empty_shape(modality: str, spec: SensorSpec) -> tuple[int, ...]:
    if modality == "lidar":
        return (spec.lidar_points, 3)
    if modality == "mmwave":
        return (spec.mmwave_points, 5)
    if modality == "depth":
        return tuple(spec.depth_shape)
    return CSI_SHAPE


def _stack(parts: list[np.ndarray], n: int, shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(parts).astype(np.float32) if n else np.zeros((0, *shape), np.float32)


def inspect_tree(
    root: str | Path, *, progress: Callable[[Iterable], Iterable] | None = None
) -> dict[str, object]:
    """Read every frame of every modality of the tree; counts and every problem found.

    ``frames`` counts the usable frames: those whose file is present, non-empty and
    readable in every modality the tree has (the toolbox's rule for frame samples).
    Raises :class:`NotMMFiTreeError` when ``root`` is not an MM-Fi tree.
    """
    reader = MMFiReader(root)
    sequences = reader.sequences()
    modalities = reader.modalities()
    per_modality = dict.fromkeys(modalities, 0)
    usable_total = 0
    for seq in progress(sequences) if progress else sequences:
        if seq.subject not in ALL_SUBJECTS:
            reader.report.problem(f"{seq.path(reader.root)}: {seq.subject} is not an MM-Fi subject")
        elif scene_of(seq.subject) != seq.scene:
            reader.report.problem(
                f"{seq.path(reader.root)}: subject {seq.subject} belongs to {scene_of(seq.subject)}"
            )
        if seq.action not in ALL_ACTIONS:
            reader.report.problem(f"{seq.path(reader.root)}: {seq.action} is not an MM-Fi action")
        usable = set(reader.usable_frames(seq, modalities).tolist())
        for m in modalities:
            for i in (
                reader.usable_frames(seq, (m,)) if (seq.path(reader.root) / m).is_dir() else []
            ):
                if reader.read_frame(seq, m, int(i)) is None:
                    usable.discard(int(i))
                    reader.report.unreadable_frames += 1
                else:
                    per_modality[m] += 1
        usable_total += len(usable)
    # Per-modality passes counted zero-byte frames again; the toolbox's count is per frame.
    reader.report.skipped_frames = _count_skipped(reader, sequences, modalities)
    report = reader.report
    return {
        "root": str(reader.root),
        "scenes": sorted({s.scene for s in sequences}),
        "subjects": sorted({s.subject for s in sequences}),
        "actions": sorted({s.action for s in sequences}),
        "modalities": modalities,
        "sequences": len(sequences),
        "frames": usable_total,
        "frames_per_modality": per_modality,
        "skipped_frames": report.skipped_frames,
        "unreadable_frames": report.unreadable_frames,
        "repaired_values": report.repaired_values,
        "problems": list(report.problems),
    }


def _count_skipped(reader: MMFiReader, sequences: list[SequenceKey], modalities: list[str]) -> int:
    """Frames skipped for a zero-byte file in some modality (each frame once)."""
    total = 0
    for seq in sequences:
        n = reader.num_frames(seq)
        zero = np.zeros(n, dtype=bool)
        for m in modalities:
            folder = seq.path(reader.root) / m
            if folder.is_dir():
                for i, size in _frame_sizes(folder, FILE_SUFFIX[m]).items():
                    if i < n and size == 0:
                        zero[i] = True
        total += int(zero.sum())
    return total
