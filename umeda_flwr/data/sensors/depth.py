"""Depth: a pinhole time-of-flight camera rendering the body's capsules (z-buffer)."""

from __future__ import annotations

import numpy as np

from umeda_flwr.data.sensors.body import CAPSULES, body_capsules, check_joints, dot, norm, unit
from umeda_flwr.data.sensors.scene import Scene


def _camera_rays(scene: Scene, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Return unit pixel rays ``(H*W, 3)`` (row-major, image y down) and the optical axis."""
    h, w = shape
    yaw, pitch = scene.depth_yaw, scene.depth_pitch
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    up = np.cross(right, forward)
    focal = 0.5 * w / np.tan(0.5 * scene.depth_hfov)
    u = (np.arange(w) + 0.5 - 0.5 * w) / focal
    v = (np.arange(h) + 0.5 - 0.5 * h) / focal
    rays = forward + u[None, :, None] * right - v[:, None, None] * up
    return unit(rays).reshape(-1, 3), forward


def _ray_capsule_distance(
    rays: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray
) -> np.ndarray:
    """Range along unit ``rays`` from the origin to capsules ``a, b``, ``r``; one per row.

    Exact ray-capsule intersection (cylinder, then the end sphere the ray meets), after
    I. Quilez's closed form; ``inf`` where a ray misses. ``rays, a, b`` are ``(K, 3)``,
    ``r`` is ``(K,)``.
    """
    ba, oa, ob = b - a, -a, -b
    baba, baoa, bard = dot(ba, ba), dot(ba, oa), dot(ba, rays)
    rdoa, rdob = dot(rays, oa), dot(rays, ob)
    oaoa, obob, r2 = dot(oa, oa), dot(ob, ob), r**2
    qa = np.maximum(baba - bard**2, 1e-9)
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa**2 - r2 * baba
    disc = qb**2 - qa * qc
    hit = disc >= 0
    t = (-qb - np.sqrt(np.where(hit, disc, 0))) / qa
    y = baoa + t * bard
    on_body = hit & (y > 0) & (y < baba)
    below = y <= 0
    bc = np.where(below, rdoa, rdob)
    hc = bc**2 - (np.where(below, oaoa, obob) - r2)
    t_cap = -bc - np.sqrt(np.maximum(hc, 0))
    t = np.where(on_body, t, np.where(hit & (hc > 0), t_cap, np.inf))
    return np.where(t > 0, t, np.inf)


def render_depth(joints: np.ndarray, scene: Scene, shape: tuple[int, int] = (48, 64)) -> np.ndarray:
    """Depth image of the body: float32 ``(N, H, W)`` z-depth in metres, 0 = no return.

    Each pixel casts one ray from the scene's depth camera; the nearest capsule hit wins
    (a z-buffer). The room itself is not rendered, so the person stands on a zero
    background, as after the usual background subtraction.
    """
    joints = check_joints(joints, 3)
    h, w = shape
    if h < 1 or w < 1:
        raise ValueError(f"depth shape must be positive, got {shape}")
    rays, forward = _camera_rays(scene, (h, w))
    # Camera at the origin; ranges of a few metres are exact in float32 to 1 um.
    a, b, r = (x.astype(np.float32) for x in body_capsules(joints - np.asarray(scene.depth_pos)))
    rays = rays.astype(np.float32)
    nearest = np.full((len(joints), h * w), np.inf, dtype=np.float32)
    for c in range(len(CAPSULES)):
        # Only rays through the capsule's bounding sphere need the exact test.
        centre = 0.5 * (a[:, c] + b[:, c])
        reach = 0.5 * norm(b[:, c] - a[:, c]) + r[:, c]
        along = centre @ rays.T
        miss2 = dot(centre, centre)[:, None] - along**2
        rows, cols = np.nonzero((miss2 < (reach**2)[:, None]) & (along > 0))
        t = _ray_capsule_distance(rays[cols], a[rows, c], b[rows, c], r[rows, c])
        nearest[rows, cols] = np.minimum(nearest[rows, cols], t)
    depth = nearest * (rays @ forward.astype(np.float32))
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32).reshape(-1, h, w)
