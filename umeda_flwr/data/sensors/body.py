"""The body as capsules between skeleton joints, and the vector helpers every sensor uses."""

from __future__ import annotations

import numpy as np

#: Body parts as capsules: (name, joint a, joint b, radius / body height), Human3.6M
#: joint indices. Radii follow body widths and limb girths of an average adult.
CAPSULES: tuple[tuple[str, int, int, float], ...] = (
    ("lower-torso", 0, 7, 0.075),
    ("upper-torso", 7, 8, 0.085),
    ("hips", 1, 4, 0.055),
    ("shoulders", 11, 14, 0.035),
    ("neck", 8, 9, 0.030),
    ("head", 9, 10, 0.050),
    ("right-thigh", 1, 2, 0.042),
    ("right-shank", 2, 3, 0.029),
    ("left-thigh", 4, 5, 0.042),
    ("left-shank", 5, 6, 0.029),
    ("left-upper-arm", 11, 12, 0.026),
    ("left-forearm", 12, 13, 0.021),
    ("right-upper-arm", 14, 15, 0.026),
    ("right-forearm", 15, 16, 0.021),
)
CAP_A = np.array([c[1] for c in CAPSULES])
CAP_B = np.array([c[2] for c in CAPSULES])
CAP_RADIUS = np.array([c[3] for c in CAPSULES])
# Only the bulky parts hide other parts; limbs hiding limbs is a second-order effect.
OCCLUDERS = tuple(
    i for i, c in enumerate(CAPSULES) if c[0] in ("lower-torso", "upper-torso", "hips", "head")
)
# Bone lengths that define body height, as fractions of it (see motion.py): pelvis to
# thorax, thigh, shank. They are rigid, so the estimate is the same in every pose.
_HEIGHT_BONES = ((0, 7), (7, 8), (1, 2), (2, 3), (4, 5), (5, 6))
_HEIGHT_RATIO_SUM = 0.115 + 0.165 + 2 * (0.245 + 0.246)


def estimate_height(joints: np.ndarray) -> np.ndarray:
    """Body height (m) from rigid bone lengths of ``joints`` ``(..., 17, 3)``; shape ``(...)``."""
    total = sum(
        np.linalg.norm(joints[..., j, :] - joints[..., i, :], axis=-1) for i, j in _HEIGHT_BONES
    )
    return total / _HEIGHT_RATIO_SUM


def body_capsules(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsule end points ``a, b`` ``(..., C, 3)`` and radii ``(..., C)`` of :data:`CAPSULES`."""
    radius = estimate_height(joints)[..., None] * CAP_RADIUS
    return joints[..., CAP_A, :], joints[..., CAP_B, :], radius


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (a zero vector stays zero)."""
    return v / np.maximum(norm(v), 1e-12)[..., None]


def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Dot product over the last axis."""
    return np.einsum("...i,...i->...", u, v)


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross product of 3-vectors over the last axis."""
    # np.cross is general (2-D, axis arguments) and several times slower.
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def check_joints(joints: np.ndarray, ndim: int) -> np.ndarray:
    """``joints`` as float64 ``(N, 17, 3)`` (ndim 3) or ``(N, P, 17, 3)``; else ValueError."""
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != ndim or joints.shape[-2:] != (17, 3):
        lead = "N, " if ndim == 3 else "N, packets, "
        raise ValueError(f"joints must be ({lead}17, 3), got {joints.shape}")
    return joints
