"""Task metrics (DESIGN.md 3.11), framework-free numpy.

- MPJPE: mean per-joint position error in mm, absolute (MM-Fi's convention: no root
  alignment, so a wrongly placed person costs the full distance);
- root-relative MPJPE: MPJPE after both poses are moved so that their root joint (joint 0,
  the pelvis) is at the origin: the body's articulation and orientation, not its place;
- PA-MPJPE: MPJPE after a per-sample similarity Procrustes alignment (scale, rotation,
  translation) of the prediction onto the ground truth;
- top-1 action accuracy in %;
- localization RMSE in cm of the root joint on the ground plane.
"""

from __future__ import annotations

import numpy as np


def mpjpe_mm(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean joint distance in mm between ``(N, J, 3)`` poses given in metres."""
    _check_pose(pred, true)
    return float(np.linalg.norm(pred - true, axis=-1).mean() * 1000.0)


#: The root joint of the 17-joint skeleton (Human3.6M order: the pelvis).
ROOT_JOINT = 0


def root_relative_mpjpe_mm(pred: np.ndarray, true: np.ndarray, root: int = ROOT_JOINT) -> float:
    """MPJPE in mm after each pose is translated so that joint ``root`` is at the origin."""
    _check_pose(pred, true)
    return mpjpe_mm(pred - pred[:, root : root + 1], true - true[:, root : root + 1])


def procrustes_align(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """``pred`` (N, J, 3) mapped by the best similarity transform onto ``true``, per sample.

    Umeyama's closed form: centre both, SVD of the cross-covariance, reflection fixed,
    optimal scale ``trace(S D) / ||pred_c||^2``.
    """
    _check_pose(pred, true)
    mu_p = pred.mean(axis=1, keepdims=True)
    mu_t = true.mean(axis=1, keepdims=True)
    p, t = pred - mu_p, true - mu_t
    cov = np.einsum("nji,njk->nik", p, t)  # (N, 3, 3) = p^T t
    u, s, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(np.einsum("nij,njk->nik", u, vt)))
    d = np.ones_like(s)
    d[:, -1] = sign
    rot = np.einsum("nij,nj,njk->nik", u, d, vt)  # maps row vectors: p @ rot
    var = (p**2).sum(axis=(1, 2))
    scale = (s * d).sum(axis=1) / np.maximum(var, 1e-12)
    return scale[:, None, None] * np.einsum("nji,nik->njk", p, rot) + mu_t


def pa_mpjpe_mm(pred: np.ndarray, true: np.ndarray) -> float:
    """MPJPE in mm after Procrustes alignment of each predicted pose."""
    return mpjpe_mm(procrustes_align(pred, true), true)


def top1_percent(logits: np.ndarray, labels: np.ndarray) -> float:
    """Share of labelled samples whose arg-max class is the label, in %.

    A negative label means the sample has none (RELI11D); with no labelled sample the
    result is nan.
    """
    if logits.ndim != 2 or logits.shape[0] != labels.shape[0]:
        raise ValueError(f"logits {logits.shape} do not match labels {labels.shape}")
    labelled = labels >= 0
    if not labelled.any():
        return float("nan")
    return float((logits.argmax(axis=1)[labelled] == labels[labelled]).mean() * 100.0)


def loc_rmse_cm(pred: np.ndarray, true: np.ndarray) -> float:
    """Root mean squared ground-plane distance in cm between ``(N, 2)`` locations in m."""
    if pred.shape != true.shape or pred.shape[-1] != 2:
        raise ValueError(f"locations must both be (N, 2), got {pred.shape} and {true.shape}")
    return float(np.sqrt(((pred - true) ** 2).sum(axis=-1).mean()) * 100.0)


def _check_pose(pred: np.ndarray, true: np.ndarray) -> None:
    if pred.shape != true.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"poses must both be (N, J, 3), got {pred.shape} and {true.shape}")
