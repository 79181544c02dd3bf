"""People and actions: a 17-joint skeleton driven by smooth, periodic joint angles.

Physical model
--------------
A person is a kinematic tree in Human3.6M joint order (:data:`JOINT_NAMES`,
:data:`PARENTS`). Rest-pose bone offsets are fractions of body height from
anthropometric tables (Drillis & Contini 1966, as tabulated by Winter, *Biomechanics and
Motor Control of Human Movement*, ch. 4: hip joint 0.530 H, knee 0.285 H, ankle
0.039 H, shoulder 0.818 H, upper arm 0.186 H, forearm 0.146 H), scaled per subject by
small leg/torso/arm/width factors. Forward kinematics: every bone carries a local
rotation built from the action's joint angles (trunk flexion, twist and side bend;
hip flexion and abduction; knee; shoulder flexion and abduction; elbow; neck), and a
bone's frame is its parent's frame times its own rotation, so bone lengths never
change. An action is a smooth periodic function of a phase ``phi = phi_0 + 2 pi f t``
(f: the action's cycle rate times the subject's tempo). The body is placed at a
position and heading, and lowered until the lower ankle is at ankle height above the
floor ``z = 0`` (the supporting foot stays on the ground); a jumping jack adds a hop.

:mod:`umeda_flwr.data.synthetic` turns these skeletons into sensor samples.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from umeda_flwr.data.types import NUM_JOINTS

JOINT_NAMES: tuple[str, ...] = (
    "Pelvis",
    "RHip",
    "RKnee",
    "RFoot",
    "LHip",
    "LKnee",
    "LFoot",
    "Spine",
    "Thorax",
    "Neck/Nose",
    "Head",
    "LShoulder",
    "LElbow",
    "LWrist",
    "RShoulder",
    "RElbow",
    "RWrist",
)
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)

# Rest offset of each joint from its parent / body height, in the body frame (x forward,
# y left, z up), standing with the arms hanging; and the proportion group that scales it.
_REST = (
    ((0.0, 0.0, 0.0), "torso"),  # Pelvis (root; its height comes from ground contact)
    ((0.0, -0.055, -0.010), "width"),  # RHip: hip joint 0.530 H
    ((0.0, 0.0, -0.245), "leg"),  # RKnee: 0.285 H
    ((0.0, 0.0, -0.246), "leg"),  # RFoot (ankle): 0.039 H
    ((0.0, 0.055, -0.010), "width"),  # LHip
    ((0.0, 0.0, -0.245), "leg"),  # LKnee
    ((0.0, 0.0, -0.246), "leg"),  # LFoot
    ((0.0, 0.0, 0.115), "torso"),  # Spine
    ((0.0, 0.0, 0.165), "torso"),  # Thorax: shoulders at 0.81 H
    ((0.025, 0.0, 0.060), "torso"),  # Neck/Nose, a little forward
    ((-0.015, 0.0, 0.060), "torso"),  # Head: 0.94 H, the crown at 1.0 H
    ((0.0, 0.115, -0.010), "width"),  # LShoulder: shoulder width 0.23 H
    ((0.0, 0.0, -0.186), "arm"),  # LElbow
    ((0.0, 0.0, -0.146), "arm"),  # LWrist
    ((0.0, -0.115, -0.010), "width"),  # RShoulder
    ((0.0, 0.0, -0.186), "arm"),  # RElbow
    ((0.0, 0.0, -0.146), "arm"),  # RWrist
)
_REST_OFFSETS = np.array([offset for offset, _ in _REST])
_BONE_GROUP = tuple(group for _, group in _REST)
_GROUPS = ("leg", "torso", "arm", "width")
ANKLE_HEIGHT_RATIO = 0.039


@dataclass(frozen=True)
class Subject:
    """A person's body proportions and movement style.

    Attributes
    ----------
    id
        Subject id.
    height
        Standing height (m).
    leg_scale, torso_scale, arm_scale, width_scale
        Individual deviation of each proportion group from the anthropometric mean.
    tempo
        Multiplies every action's cycle rate.
    amplitude
        Multiplies every action's joint-angle excursion.

    """

    id: int
    height: float
    leg_scale: float = 1.0
    torso_scale: float = 1.0
    arm_scale: float = 1.0
    width_scale: float = 1.0
    tempo: float = 1.0
    amplitude: float = 1.0

    def __post_init__(self) -> None:
        if not 0.5 < self.height < 2.5:
            raise ValueError(f"subject {self.id}: height {self.height} m is not a person's")
        if min(self.leg_scale, self.torso_scale, self.arm_scale, self.width_scale) <= 0:
            raise ValueError(f"subject {self.id}: proportion scales must be positive")

    def bone_offsets(self) -> np.ndarray:
        """Rest offsets of each joint from its parent, metres, ``(17, 3)``."""
        scale = {g: getattr(self, f"{g}_scale") for g in _GROUPS}
        per_bone = np.array([scale[g] for g in _BONE_GROUP])
        return self.height * per_bone[:, None] * _REST_OFFSETS

    @property
    def bone_lengths(self) -> np.ndarray:
        """Length of the bone ending at each joint (0 for the root), metres, ``(17,)``."""
        return np.linalg.norm(self.bone_offsets(), axis=1)

    @property
    def ankle_height(self) -> float:
        """Height of the ankle joint above the floor when standing (m)."""
        return ANKLE_HEIGHT_RATIO * self.height * self.leg_scale


def make_subject(subject_id: int, *, seed: int = 0) -> Subject:
    """Draw subject ``subject_id`` of population ``seed``, deterministically.

    Heights follow an adult distribution (mean 1.72 m, sd 0.09 m) truncated to
    [1.50, 1.95] m; proportions vary by a few percent; tempo and amplitude by 10-15 %.
    """
    if subject_id < 0 or seed < 0:
        raise ValueError(f"subject_id and seed must be >= 0, got {subject_id}, {seed}")
    gen = np.random.default_rng([int(seed), int(subject_id), 0x5B])
    height = float(np.clip(gen.normal(1.72, 0.09), 1.50, 1.95))
    leg, torso, arm, width = np.clip(gen.normal(1.0, 0.025, 4), 0.94, 1.06)
    return Subject(
        id=int(subject_id),
        height=height,
        leg_scale=float(leg),
        torso_scale=float(torso),
        arm_scale=float(arm),
        width_scale=float(width),
        tempo=float(gen.uniform(0.85, 1.15)),
        amplitude=float(gen.uniform(0.88, 1.1)),
    )


# --------------------------------------------------------------------------- actions

Angles = dict[str, np.ndarray]


def _lift(phi: np.ndarray) -> np.ndarray:
    """0 -> 1 -> 0 over a cycle, smooth: a raise-and-lower profile."""
    return 0.5 - 0.5 * np.cos(phi)


def _stand(phi: np.ndarray) -> Angles:
    return {"trunk_flex": 0.02 * np.sin(phi)}  # postural sway only


def _raise_left(phi: np.ndarray) -> Angles:
    return {"l_sh_abd": 2.6 * _lift(phi), "l_elbow": -0.1 * _lift(phi)}


def _raise_right(phi: np.ndarray) -> Angles:
    return {"r_sh_abd": 2.6 * _lift(phi), "r_elbow": -0.1 * _lift(phi)}


def _wave(phi: np.ndarray) -> Angles:
    return {"r_sh_abd": 2.3 + 0.2 * np.cos(phi), "r_elbow": 0.7 + 0.6 * np.sin(phi)}


def _squat(phi: np.ndarray) -> Angles:
    s = _lift(phi)
    return {
        "l_hip_flex": 1.5 * s,
        "r_hip_flex": 1.5 * s,
        "l_knee": 2.1 * s,
        "r_knee": 2.1 * s,
        "trunk_flex": 0.5 * s,
        "l_sh_flex": 1.4 * s,
        "r_sh_flex": 1.4 * s,
    }


def _bow(phi: np.ndarray) -> Angles:
    s = _lift(phi)
    # The arms counter-rotate the trunk's flexion: they hang under gravity.
    return {
        "trunk_flex": 1.2 * s,
        "neck_flex": 0.25 * s,
        "l_sh_flex": 1.0 * s,
        "r_sh_flex": 1.0 * s,
    }


def _twist(phi: np.ndarray) -> Angles:
    held = np.ones_like(phi)
    return {
        "trunk_yaw": 0.8 * np.sin(phi),
        "l_sh_abd": 0.5 * held,
        "r_sh_abd": 0.5 * held,
        "l_sh_flex": 0.6 * held,
        "r_sh_flex": 0.6 * held,
        "l_elbow": 1.5 * held,
        "r_elbow": 1.5 * held,
    }


def _kick(phi: np.ndarray) -> Angles:
    s = _lift(phi)
    # The knee chambers half-way and extends at the top of the kick.
    return {
        "r_hip_flex": 1.5 * s,
        "r_knee": 1.2 * np.sin(np.pi * s),
        "trunk_flex": -0.15 * s,
        "l_sh_flex": 0.6 * s,
        "r_sh_flex": -0.3 * s,
    }


def _lunge(phi: np.ndarray) -> Angles:
    s = _lift(phi)
    return {
        "l_hip_flex": 1.1 * s,
        "l_knee": 1.3 * s,
        "r_hip_flex": -0.35 * s,
        "r_knee": 1.3 * s,
        "trunk_flex": 0.1 * s,
    }


def _march(phi: np.ndarray) -> Angles:
    u = np.sin(phi)
    up_r, up_l = np.maximum(u, 0.0), np.maximum(-u, 0.0)
    bent = np.ones_like(phi)
    return {
        "r_hip_flex": 1.2 * up_r,
        "r_knee": 1.7 * up_r,
        "l_hip_flex": 1.2 * up_l,
        "l_knee": 1.7 * up_l,
        "l_sh_flex": 0.7 * u,
        "r_sh_flex": -0.7 * u,
        "l_elbow": 1.2 * bent,
        "r_elbow": 1.2 * bent,
    }


def _jumping_jack(phi: np.ndarray) -> Angles:
    s = _lift(phi)
    # Airborne mid-transition: a hop of 3.5 % of body height.
    return {
        "l_sh_abd": 2.75 * s,
        "r_sh_abd": 2.75 * s,
        "l_hip_abd": 0.35 * s,
        "r_hip_abd": 0.35 * s,
        "hop": 0.035 * np.sin(phi) ** 2,
    }


def _side_bend(phi: np.ndarray) -> Angles:
    u = np.sin(phi)
    # Positive roll bends to the right; the opposite arm reaches overhead.
    return {
        "trunk_roll": 0.45 * u,
        "l_sh_abd": 2.5 * np.maximum(u, 0.0),
        "r_sh_abd": 2.5 * np.maximum(-u, 0.0),
    }


@dataclass(frozen=True)
class _Action:
    name: str
    rate_hz: float  # cycles per second at tempo 1
    angles: Callable[[np.ndarray], Angles]


_ACTION_TABLE: tuple[_Action, ...] = (
    _Action("stand", 0.25, _stand),
    _Action("raise-left-hand", 0.4, _raise_left),
    _Action("raise-right-hand", 0.4, _raise_right),
    _Action("wave", 1.2, _wave),
    _Action("squat", 0.35, _squat),
    _Action("bow", 0.35, _bow),
    _Action("twist", 0.5, _twist),
    _Action("kick", 0.6, _kick),
    _Action("lunge", 0.35, _lunge),
    _Action("march", 0.9, _march),
    _Action("jumping-jack", 0.8, _jumping_jack),
    _Action("side-bend", 0.35, _side_bend),
)
ACTIONS: tuple[str, ...] = tuple(a.name for a in _ACTION_TABLE)

_DOFS = (
    "trunk_flex",
    "trunk_yaw",
    "trunk_roll",
    "neck_flex",
    "l_hip_flex",
    "l_hip_abd",
    "l_knee",
    "r_hip_flex",
    "r_hip_abd",
    "r_knee",
    "l_sh_flex",
    "l_sh_abd",
    "l_elbow",
    "r_sh_flex",
    "r_sh_abd",
    "r_elbow",
    "hop",
)
# Relaxed standing: arms slightly out (clear of the thighs), elbows and knees unlocked.
_REST_ANGLES = {
    "l_sh_abd": 0.12,
    "r_sh_abd": 0.12,
    "l_elbow": 0.15,
    "r_elbow": 0.15,
    "l_knee": 0.03,
    "r_knee": 0.03,
}


def _joint_angles(actions: np.ndarray, phi: np.ndarray, amplitude: np.ndarray) -> Angles:
    """Every degree of freedom ``(N, T)`` for ``actions`` ``(N,)`` at phases ``phi`` ``(N, T)``.

    Angles in radians (``hop`` in units of body height); ``amplitude`` ``(N,)`` scales
    the action's excursion from the relaxed standing pose.
    """
    dofs = {k: np.zeros_like(phi) for k in _DOFS}
    for index, action in enumerate(_ACTION_TABLE):
        rows = np.flatnonzero(actions == index)
        if rows.size:
            for k, v in action.angles(phi[rows]).items():
                dofs[k][rows] = v * amplitude[rows, None]
    for k, v in _REST_ANGLES.items():
        dofs[k] += v
    return dofs


# --------------------------------------------------------------------------- kinematics


def _rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` about coordinate ``axis`` by ``angle``."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*np.shape(angle), 3, 3))
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def _bone_rotations(d: Angles) -> dict[int, np.ndarray]:
    """Local rotation of the bone ending at each driven joint.

    Sign conventions: ``R_y(-a)`` swings a hanging limb forward, ``R_y(+a)`` a trunk;
    ``R_x(+a)`` swings a left limb out to the side (``-a`` a right one).
    """
    x, y, z = 0, 1, 2
    # Half the trunk rotation on each spine bone, so the back bends as a curve.
    spine = (
        _rotation(z, 0.5 * d["trunk_yaw"])
        @ _rotation(y, 0.5 * d["trunk_flex"])
        @ _rotation(x, 0.5 * d["trunk_roll"])
    )
    return {
        7: spine,
        8: spine,
        9: _rotation(y, d["neck_flex"]),
        2: _rotation(y, -d["r_hip_flex"]) @ _rotation(x, -d["r_hip_abd"]),
        3: _rotation(y, d["r_knee"]),
        5: _rotation(y, -d["l_hip_flex"]) @ _rotation(x, d["l_hip_abd"]),
        6: _rotation(y, d["l_knee"]),
        12: _rotation(y, -d["l_sh_flex"]) @ _rotation(x, d["l_sh_abd"]),
        13: _rotation(y, -d["l_elbow"]),
        15: _rotation(y, -d["r_sh_flex"]) @ _rotation(x, -d["r_sh_abd"]),
        16: _rotation(y, -d["r_elbow"]),
    }


def _forward_kinematics(
    headings: np.ndarray, local: dict[int, np.ndarray], offsets: np.ndarray
) -> np.ndarray:
    """Joints ``(N, T, 17, 3)`` relative to the root: each bone in its parent's frame.

    ``headings`` ``(N,)``, ``local`` bone rotations ``(N, T, 3, 3)``, ``offsets``
    ``(N, 17, 3)`` rest offsets.
    """
    shape = next(iter(local.values())).shape[:2]
    frames = [np.broadcast_to(_rotation(2, headings)[:, None], (*shape, 3, 3))]
    joints = [np.zeros((*shape, 3))]
    for j in range(1, NUM_JOINTS):
        parent = PARENTS[j]
        frame = frames[parent] @ local[j] if j in local else frames[parent]
        frames.append(frame)
        joints.append(joints[parent] + (frame @ offsets[:, None, j, :, None])[..., 0])
    return np.stack(joints, axis=2)


def _subject_table(
    subjects: Subject | Sequence[Subject], n: int, subject_index: np.ndarray | None
) -> tuple[list[Subject], np.ndarray]:
    table = [subjects] if isinstance(subjects, Subject) else list(subjects)
    if subject_index is None:
        if len(table) == 1:
            return table, np.zeros(n, dtype=np.int64)
        if len(table) != n:
            raise ValueError(f"{len(table)} subjects for {n} samples; pass subject_index")
        return table, np.arange(n)
    subject_index = np.asarray(subject_index, dtype=np.int64)
    if subject_index.shape != (n,) or np.any((subject_index < 0) | (subject_index >= len(table))):
        raise ValueError(f"subject_index must be ({n},) ints in [0, {len(table)})")
    return table, subject_index


def animate(
    subjects: Subject | Sequence[Subject],
    actions: np.ndarray,
    phases: np.ndarray,
    positions: np.ndarray,
    headings: np.ndarray,
    times: np.ndarray,
    *,
    subject_index: np.ndarray | None = None,
) -> np.ndarray:
    """Joint positions of ``N`` people performing actions, at ``T`` time offsets.

    Parameters
    ----------
    subjects
        One subject for all samples, one per sample, or a table indexed by
        ``subject_index``.
    actions
        ``(N,)`` indices into :data:`ACTIONS`.
    phases
        ``(N,)`` action phase (rad) at time 0.
    positions
        ``(N, 2)`` root (pelvis) position on the floor, metres.
    headings
        ``(N,)`` facing direction (rad, from +x toward +y).
    times
        ``(T,)`` time offsets (s); the phase advances by ``2 pi rate tempo t``.
    subject_index
        ``(N,)`` row of ``subjects`` for each sample.

    Returns
    -------
    numpy.ndarray
        float64 ``(N, T, 17, 3)``, Human3.6M joint order, scene frame, floor at z = 0.

    """
    actions = np.asarray(actions, dtype=np.int64)
    times = np.asarray(times, dtype=np.float64)
    n = len(actions)
    if n == 0:
        return np.zeros((0, len(times), NUM_JOINTS, 3))
    if not 0 <= actions.min() <= actions.max() < len(ACTIONS):
        raise ValueError(
            f"actions must be in [0, {len(ACTIONS)}), got {actions.min()}..{actions.max()}"
        )
    table, index = _subject_table(subjects, n, subject_index)
    offsets = np.stack([s.bone_offsets() for s in table])[index]  # (N, 17, 3)
    tempo = np.array([s.tempo for s in table])[index]
    amplitude = np.array([s.amplitude for s in table])[index]
    height = np.array([s.height for s in table])[index]
    ankle = np.array([s.ankle_height for s in table])[index]
    rates = np.array([a.rate_hz for a in _ACTION_TABLE])[actions] * tempo
    phi = np.asarray(phases, dtype=np.float64)[:, None] + 2 * np.pi * rates[:, None] * times
    dofs = _joint_angles(actions, phi, amplitude)

    out = _forward_kinematics(np.asarray(headings, np.float64), _bone_rotations(dofs), offsets)
    # The lower ankle carries the weight; a hop lifts the whole body.
    lowest = np.minimum(out[..., 3, 2], out[..., 6, 2])
    lift = ankle[:, None] - lowest + dofs["hop"] * height[:, None]
    out[..., 2] += lift[..., None]
    out[..., :2] += np.asarray(positions, dtype=np.float64)[:, None, None, :]
    return out
