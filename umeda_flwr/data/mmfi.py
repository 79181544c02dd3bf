"""MM-Fi: read the released dataset layout, write the simulator's data in it, federate it.

Layout (MM-Fi's release and its official toolbox, ``mmfi_lib/mmfi.py``)::

    ROOT/E01/S01/A01/{lidar,mmwave,wifi-csi,depth,rgb,infra1,infra2}/frame001.ext
    ROOT/E01/S01/A01/ground_truth.npy          # (297, 17, 3) joint positions, metres

- ``lidar/frameNNN.bin``: raw float64, reshaped ``(-1, 3)``; ``mmwave/frameNNN.bin``: raw
  float64 ``(-1, 5)`` (x, y, z, doppler, intensity); ``wifi-csi/frameNNN.mat``: key
  ``CSIamp`` ``(3, 114, 10)`` (antennas x subcarriers x packets); ``depth/frameNNN.png``:
  16-bit, millimetres; ``rgb|infra1|infra2/frameNNN.npy``: ``(17, 2)`` keypoints.
- Subjects belong to scenes by number: S01-S10 in E01, S11-S20 in E02, S21-S30 in E03,
  S31-S40 in E04. A sequence (one subject doing one action) has 297 frames.
- Protocols select actions: protocol1 the 14 daily ones, protocol2 the 13 rehabilitation
  ones, protocol3 all 27; an action's label is its position in the protocol's list.
- Splits (train / validation): ``random`` draws, for the k-th action of the protocol, a
  permutation of the 40 subjects from the legacy numpy generator seeded ``seed + k`` and
  trains on the first 80 % (the toolbox's per-action seeding, so the same seed gives the
  same membership); ``cross-subject`` validates on S05, S10, ..., S40; ``cross-scene``
  validates on E04 (S31-S40); ``manual`` reads subjects and actions from a TOML file.
- Flaws, handled as the toolbox does and counted: a frame whose file is zero bytes in any
  requested modality is skipped; in ``CSIamp`` inf becomes NaN and a NaN takes the mean of
  its packet (the ``[:, :, p]`` slice), then the frame is min-max normalized. A missing
  modality folder, a missing or unreadable file is reported with its path and its
  frames are skipped (the toolbox would stop there).

The reader is lazy: listing the tree reads directories only, a client reads only its own
frames, and ground truths are kept in a small LRU cache. :func:`load_client_data` and
:func:`load_global_test` give the Flower layer MM-Fi partitions with the simulator's
client types (:mod:`umeda_flwr.data.partition`). :func:`export_simulation` writes the
simulator's people, moving continuously through 297-frame sequences, in this layout.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from umeda_flwr.config import MMFiConfig, UmedaConfig
from umeda_flwr.data.partition import PROFILES, ClientData, ClientProfile, client_profile
from umeda_flwr.data.sensors import (
    SCENES,
    render_depth,
    render_lidar,
    render_mmwave,
    render_wifi_csi,
)
from umeda_flwr.data.synthetic import (
    ACTIONS,
    HEADING_SPREAD_RAD,
    PACKET_RATE_HZ,
    PACKETS,
    SensorSpec,
    animate,
    make_subject,
)
from umeda_flwr.data.types import MODALITIES, NUM_JOINTS, POINT_CHANNELS, SensingData

# --------------------------------------------------------------------------- conventions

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
# Independent random streams derived from the run seed.
_PRESENCE_STREAM, _SUBSAMPLE_STREAM, _GLOBAL_STREAM = 41, 43, 47


class NotMMFiTreeError(ValueError):
    """The folder is not an MM-Fi tree (no ``E0x/Sxx/Axx`` folders)."""


def scene_of(subject: str) -> str:
    """The scene a subject was recorded in: S01-S10 in E01, S11-S20 in E02, ..."""
    number = _number(subject, "S")
    if not 1 <= number <= SUBJECTS_PER_SCENE * NUM_SCENES:
        raise ValueError(f"subject {subject!r} does not exist in MM-Fi (S01..S40)")
    return f"E{(number - 1) // SUBJECTS_PER_SCENE + 1:02d}"


def num_actions(cfg: MMFiConfig) -> int:
    """Size of the action head: the number of actions of ``cfg.protocol``."""
    return len(PROTOCOL_ACTIONS[cfg.protocol])


def action_label(action: str, protocol: str) -> int:
    """Class id of ``action`` (``"A13"``) under ``protocol``: its index in the protocol."""
    return PROTOCOL_ACTIONS[protocol].index(action)


def _number(name: str, prefix: str) -> int:
    if len(name) != 3 or name[0] != prefix or not name[1:].isdigit():
        raise ValueError(f"{name!r} is not an MM-Fi {prefix}xx name")
    return int(name[1:])


# --------------------------------------------------------------------------- splits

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


# --------------------------------------------------------------------------- reading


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

        Zero-byte frames are skipped and counted (once per sequence and modality set); a
        missing folder or file is reported with its path.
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
            scene.append(_number(seq.scene, "E") - 1)
            subject.append(_number(seq.subject, "S"))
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
    ids = [_number(seq.scene, "E"), _number(seq.subject, "S"), _number(seq.action, "A")]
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


# --------------------------------------------------------------------------- inspection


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


# --------------------------------------------------------------------------- federation


@dataclass(frozen=True)
class MMFiClientProfile(ClientProfile):
    """A client of an MM-Fi federation: the simulator's profile fields plus its sensors."""

    spec: SensorSpec = SensorSpec(modalities=("wifi-csi",))
    subject_names: tuple[str, ...] = ()

    @property
    def sensors(self) -> SensorSpec:
        """The sensors this client reads (its type's profile within ``mmfi.modalities``)."""
        return self.spec


@dataclass(frozen=True)
class _Federation:
    reader: MMFiReader
    train: tuple[SequenceKey, ...]
    val: tuple[SequenceKey, ...]


@lru_cache(maxsize=2)
def _federation(root: str, protocol: str, split: str, split_file: str, seed: int) -> _Federation:
    reader = MMFiReader(root)
    train_form, val_form = split_forms(protocol, split, seed=seed, split_file=split_file)
    allowed = set(PROTOCOL_ACTIONS[protocol])

    def member(seq: SequenceKey, form: SplitForm) -> bool:
        return seq.action in allowed and seq.action in form.get(seq.subject, ())

    seqs = reader.sequences()
    return _Federation(
        reader=reader,
        train=tuple(s for s in seqs if member(s, train_form)),
        val=tuple(s for s in seqs if member(s, val_form)),
    )


def _fed(cfg: UmedaConfig) -> _Federation:
    m = cfg.mmfi
    return _federation(
        str(Path(cfg.mmfi_root).resolve()), m.protocol, m.split, m.split_file, cfg.seed
    )


def client_spec(profile: str, modalities: Sequence[str]) -> tuple[str, SensorSpec]:
    """A client type's sensors within the configured modalities, and its profile name.

    The profile's streams that ``modalities`` lacks are dropped; a profile left with none
    reads all of ``modalities`` at its own resolutions (e.g. type B on a Wi-Fi-only run).
    """
    base = PROFILES[profile]
    mine = tuple(m for m in MODALITIES if m in base.modalities and m in modalities)
    if mine == base.modalities:
        return profile, base
    mine = mine or tuple(m for m in MODALITIES if m in modalities)
    return f"{profile}:{'+'.join(mine)}", replace(base, modalities=mine)


def client_items(
    partition_id: int, num_partitions: int, cfg: UmedaConfig
) -> tuple[MMFiClientProfile, list[tuple[SequenceKey, int]]]:
    """Who client ``partition_id`` is and which training frames it holds (no frame is read).

    ``mmfi.clients = "subject"``: the train split's subjects are dealt round-robin over the
    partitions (one subject each when there are as many partitions as subjects).
    ``"scene-sensor"``: partitions sit in scenes as the simulator's do (consecutive groups of
    ``data.client-types``); the clients of a scene share its frames by a Dirichlet
    (``data.dirichlet-alpha``) split over actions (flwr_datasets' DirichletPartitioner).
    The client type (sensor profile) follows the simulator: types cycle over partition ids.
    """
    base = client_profile(partition_id, num_partitions, cfg.data)
    fed = _fed(cfg)
    name, spec = client_spec(base.profile, cfg.mmfi.modality_list)
    if not fed.train:
        raise ValueError(
            f"mmfi-root {cfg.mmfi_root!r} has no training sequences for mmfi.protocol="
            f"{cfg.mmfi.protocol!r} and mmfi.split={cfg.mmfi.split!r}"
        )
    if cfg.mmfi.clients == "subject":
        subjects = sorted({s.subject for s in fed.train})
        if num_partitions > len(subjects):
            raise ValueError(
                f"mmfi.clients='subject': the train split of {cfg.mmfi_root!r} has "
                f"{len(subjects)} subjects ({', '.join(subjects)}), fewer than "
                f"num-partitions={num_partitions}"
            )
        mine = subjects[partition_id::num_partitions]
        seqs = [s for s in fed.train if s.subject in mine]
        items = fed.reader.items(seqs, spec.modalities, stride=cfg.mmfi.frame_stride)
        scene = scene_of(mine[0])
    else:
        scenes = sorted({s.scene for s in fed.train})
        width = len(cfg.data.types)

        def scene_for(pid: int) -> str:
            return scenes[(pid // width) % len(scenes)]

        scene = scene_for(partition_id)
        peers = [q for q in range(num_partitions) if scene_for(q) == scene]
        # Every client of the scene sees the same frame pool: those usable in all its streams.
        pool_mods = tuple(m for m in MODALITIES if m in cfg.mmfi.modality_list)
        pool = fed.reader.items(
            [s for s in fed.train if s.scene == scene], pool_mods, stride=cfg.mmfi.frame_stride
        )
        share = _dirichlet_share(pool, len(peers), cfg, scene)[peers.index(partition_id)]
        items = [pool[i] for i in share]
        mine = sorted({seq.subject for seq, _ in items})
    profile = MMFiClientProfile(
        partition_id=partition_id,
        client_type=base.client_type,
        profile=name,
        scene=scene,
        subjects=tuple(_number(s, "S") for s in mine),
        spec=spec,
        subject_names=tuple(mine),
    )
    return profile, items


def _dirichlet_share(
    pool: list[tuple[SequenceKey, int]], parts: int, cfg: UmedaConfig, scene: str
) -> list[np.ndarray]:
    if parts == 1:
        return [np.arange(len(pool))]
    from datasets import Dataset
    from flwr_datasets.partitioner import DirichletPartitioner

    labels = np.array([_number(seq.action, "A") for seq, _ in pool], dtype=np.int64)
    partitioner = DirichletPartitioner(
        num_partitions=parts,
        partition_by="action",
        alpha=cfg.data.dirichlet_alpha,
        min_partition_size=max(1, len(pool) // (4 * parts)),
        self_balancing=True,
        seed=cfg.seed + _number(scene, "E"),
    )
    partitioner.dataset = Dataset.from_dict({"action": labels, "row": np.arange(len(pool))})
    try:
        return [np.sort(np.asarray(partitioner.load_partition(k)["row"])) for k in range(parts)]
    except ValueError as err:
        raise ValueError(
            f"mmfi.clients='scene-sensor': scene {scene} has {len(pool)} frames, too few to "
            f"split over its {parts} clients by data.dirichlet-alpha ({err})"
        ) from None


def load_client_data(partition_id: int, num_partitions: int, cfg: UmedaConfig) -> ClientData:
    """Client ``partition_id``'s MM-Fi frames: train split and its local held-out part.

    The held-out part is the last ``data.test-fraction`` of the client's frames of each
    sequence (later in time, so neighbouring frames do not leak into it). A type-C client
    drops each stream on some frames, as in the simulator.
    """
    profile, items = client_items(partition_id, num_partitions, cfg)
    fed = _fed(cfg)
    train_items, test_items = _temporal_split(items, cfg.data.test_fraction)
    rng = np.random.default_rng([cfg.seed, _PRESENCE_STREAM, partition_id])
    parts = []
    for chunk in (train_items, test_items):
        data = fed.reader.load(chunk, profile.spec, protocol=cfg.mmfi.protocol, seed=cfg.seed)
        parts.append(_drop_streams(data, profile.spec.missing_prob, rng))
    if len(parts[0]) == 0:
        raise ValueError(
            f"MM-Fi client {partition_id} ({', '.join(profile.subject_names)}) has no "
            f"readable training frame in {cfg.mmfi_root!r}; see `umeda data inspect`"
        )
    return ClientData(profile=profile, train=parts[0], test=parts[1])


def _temporal_split(
    items: list[tuple[SequenceKey, int]], fraction: float
) -> tuple[list[tuple[SequenceKey, int]], list[tuple[SequenceKey, int]]]:
    by_seq: dict[SequenceKey, list[int]] = {}
    for seq, i in items:
        by_seq.setdefault(seq, []).append(i)
    train, test = [], []
    for seq, frames in by_seq.items():
        n_test = int(round(fraction * len(frames))) if len(frames) > 1 else 0
        cut = len(frames) - n_test
        train += [(seq, i) for i in frames[:cut]]
        test += [(seq, i) for i in frames[cut:]]
    if not test and len(train) > 1:
        test.append(train.pop())
    return train, test


def _drop_streams(data: SensingData, prob: float, rng: np.random.Generator) -> SensingData:
    """Type-C presence: each stream missing with ``prob``, never all of a sample's."""
    names = list(data.inputs)
    if prob == 0.0 or len(data) == 0 or len(names) < 2:
        return data
    present = rng.random((len(data), len(names))) >= prob
    empty = ~present.any(axis=1)
    present[empty, rng.integers(0, len(names), len(data))[empty]] = True
    for j, m in enumerate(names):
        data.present[m] = present[:, j]
        data.inputs[m][~present[:, j]] = 0.0
        if m in data.masks:
            data.masks[m][~present[:, j]] = False
    return data


def load_global_test(cfg: UmedaConfig) -> list[tuple[str, SensingData]]:
    """The server's held-out set: up to ``data.global-test-samples`` validation frames.

    Frames are drawn uniformly (seeded) from the split's validation sequences and dealt
    over the sensor profiles of ``data.client-types``, one group per profile.
    """
    fed = _fed(cfg)
    mods = tuple(m for m in MODALITIES if m in cfg.mmfi.modality_list)
    pool = fed.reader.items(fed.val, mods, stride=cfg.mmfi.frame_stride)
    if not pool:
        raise ValueError(
            f"mmfi-root {cfg.mmfi_root!r} has no validation frames for mmfi.protocol="
            f"{cfg.mmfi.protocol!r} and mmfi.split={cfg.mmfi.split!r} (which validates on "
            f"{_describe_val(cfg)})"
        )
    rng = np.random.default_rng([cfg.seed, _GLOBAL_STREAM])
    size = min(cfg.data.global_test_samples, len(pool))
    chosen = np.sort(rng.choice(len(pool), size, replace=False))
    profiles = []
    for t in dict.fromkeys(cfg.data.types):
        profiles += ["A-wifi", "A-lidar"] if t == "A" else [t]
    groups = []
    for g, profile in enumerate(profiles):
        items = [pool[i] for i in chosen[g :: len(profiles)]]
        if not items:
            continue
        name, spec = client_spec(profile, cfg.mmfi.modality_list)
        data = fed.reader.load(items, spec, protocol=cfg.mmfi.protocol, seed=cfg.seed)
        data = _drop_streams(data, spec.missing_prob, rng)
        if len(data):
            groups.append((f"mmfi/{name}", data))
    if not groups:
        raise ValueError(f"mmfi-root {cfg.mmfi_root!r}: no readable validation frame")
    return groups


def _describe_val(cfg: UmedaConfig) -> str:
    split = cfg.mmfi.split
    if split == "cross-scene":
        return "E04, subjects S31-S40"
    if split == "cross-subject":
        return ", ".join(CROSS_SUBJECT_VAL)
    if split == "manual":
        return f"the [val_dataset] of {cfg.mmfi.split_file}"
    return "8 of the 40 subjects per action, drawn from the seed"


# --------------------------------------------------------------------------- writing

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
                savemat(str(path), {CSI_KEY: arr.astype(np.float64)})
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
        ids = [_number(seq.scene, "E"), _number(seq.subject, "S"), _number(seq.action, "A")]
        rng = np.random.default_rng([seed, *ids])
        data = simulate_sequence(
            _number(seq.subject, "S"),
            seq.action,
            scene=seq.scene,
            frames=frames,
            sensors=spec,
            rng=rng,
            subject_seed=seed,
        )
        write_sequence(out, seq, data)
    return plan


__all__ = [
    "ACTION_MOTIONS",
    "ALL_ACTIONS",
    "ALL_MODALITIES",
    "ALL_SUBJECTS",
    "FRAMES_PER_SEQUENCE",
    "MMFiClientProfile",
    "MMFiReader",
    "NotMMFiTreeError",
    "PROTOCOL_ACTIONS",
    "ReadReport",
    "SequenceKey",
    "action_label",
    "client_items",
    "export_plan",
    "export_simulation",
    "inspect_tree",
    "list_sequences",
    "load_client_data",
    "load_global_test",
    "min_max",
    "num_actions",
    "read_split_file",
    "repair_csi",
    "scene_of",
    "simulate_sequence",
    "split_forms",
    "write_sequence",
]
