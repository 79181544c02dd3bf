"""LiDAR: time-of-flight beams on a uniform angular grid, with occlusion and clutter."""

from __future__ import annotations

import numpy as np

from umeda_flwr.data.sensors.body import body_capsules, check_joints, norm
from umeda_flwr.data.sensors.scene import Scene
from umeda_flwr.data.sensors.surfaces import (
    ROI_HALF_WIDTH,
    check_budget,
    in_fov,
    occluded,
    pack,
    ray_scene_distance,
    roi_directions,
    sample_visible_surface,
    solid_angle,
)

# LiDAR: a standing adult 3 m away subtends about this solid angle (sr) ...
_LIDAR_BODY_SOLID_ANGLE = 0.067
# ... and gets this share of the point budget in beams (overlapping parts counted twice,
# so about 70 % of the budget are returns); nearer people fill it, farther ones less.
_LIDAR_BODY_SHARE = 0.75
# Candidate surface points per point of budget: enough that a near person, after the
# hidden ones are dropped, still fills the budget.
_LIDAR_OVERSAMPLE = 1.4
_LIDAR_RANGE_STD = 0.015
_LIDAR_BACKGROUND_SHARE = 0.12
_LIDAR_OUTLIER_SHARE = 0.015


def detected_window(
    points: np.ndarray, mask: np.ndarray, sensor: np.ndarray, scene: Scene
) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's crop window from its body returns: centre azimuth and half-width (rad).

    The centre is the circular mean azimuth of the returns in ``mask`` (world frame); a
    sample with none gets the sensor's boresight and its whole azimuth field of view.
    """
    rel = points - sensor
    az = np.arctan2(rel[..., 1], rel[..., 0])
    weight = mask.astype(np.float64)
    centre = np.arctan2((np.sin(az) * weight).sum(1), (np.cos(az) * weight).sum(1))
    seen = mask.any(1)
    centre = np.where(seen, centre, scene.lidar_yaw)
    half = np.where(seen, ROI_HALF_WIDTH, scene.lidar_fov[0])
    return centre, half


def render_lidar(
    joints: np.ndarray,
    scene: Scene,
    num_points: int,
    rng: np.random.Generator,
    *,
    clutter: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a LiDAR point cloud of each person, cropped to an azimuth window.

    Parameters
    ----------
    joints
        ``(N, 17, 3)`` skeletons.
    scene
        Gives the LiDAR pose, field of view and the room the background beams hit.
    num_points
        Point budget: the resolution of the client's LiDAR (64 coarse, 512 dense). The
        beam spacing is set so that a person 3 m away returns about 70 % of it; returns
        fall as 1 / range^2 and a person nearer than about 2.5 m fills the budget.
    rng
        Source of every draw.
    clutter
        Add background returns (floor, walls, furniture) and mixed-pixel outliers.

    Returns
    -------
    points, mask
        float32 ``(N, num_points, 3)`` in scene coordinates and bool ``(N, num_points)``;
        rows with mask False are zero. The number of real points varies per sample.

    """
    joints = check_joints(joints, 3)
    check_budget(num_points)
    n = len(joints)
    # Geometry in float32: centimetre noise dwarfs its micrometre rounding, and it is 2x faster.
    sensor = np.asarray(scene.lidar_pos, dtype=np.float32)
    a, b, r = (x.astype(np.float32) for x in body_capsules(joints))
    omega = solid_angle(a, b, r, sensor)
    beam = _LIDAR_BODY_SOLID_ANGLE / (_LIDAR_BODY_SHARE * num_points)
    zeros = np.zeros(n, dtype=np.int64)
    n_bg = rng.binomial(num_points, _LIDAR_BACKGROUND_SHARE, n) if clutter else zeros
    n_out = rng.binomial(num_points, _LIDAR_OUTLIER_SHARE, n) if clutter else zeros
    # Beams onto the parts' silhouettes, overlaps counted twice; a beam onto a hidden
    # point is dropped (the point in front of it has its own beam), leaving the union.
    n_beams = rng.poisson(omega.sum(1) / beam)
    slots = int(np.ceil(_LIDAR_OVERSAMPLE * num_points))
    surface = sample_visible_surface(a, b, r, sensor, omega, slots, rng)
    mask = (np.arange(slots) < n_beams[:, None]) & surface.valid
    mask &= ~occluded(surface.points, surface.part, a, b, r, sensor)
    mask &= in_fov(surface.points, sensor, scene.lidar_yaw, scene.lidar_fov)
    mask &= np.cumsum(mask, axis=1) <= (num_points - n_bg - n_out)[:, None]
    points, masks = [surface.points], [mask]
    if clutter:
        # The crop is what a detector on the box could compute, not the labels: the
        # direction of the body returns the sensor got (a person with none: boresight and
        # the whole field of view).
        centre_az, half_width = detected_window(surface.points, mask, sensor, scene)
        for counts, mixed in ((n_bg, False), (n_out, True)):
            width = int(counts.max(initial=0))
            direction = roi_directions(centre_az, width, scene.lidar_fov[1], rng, half_width)
            dist = ray_scene_distance(sensor, direction, scene)
            if mixed:  # an edge-straddling beam averages foreground and background
                dist = rng.uniform(0.3, 1.0, dist.shape) * dist
            pts = sensor + dist[..., None] * direction
            keep = np.arange(width) < counts[:, None]
            points.append(pts)
            masks.append(keep & in_fov(pts, sensor, scene.lidar_yaw, scene.lidar_fov))
    points = np.concatenate(points, axis=1)
    rel = points - sensor
    dist = np.maximum(norm(rel), 1e-6)
    points = sensor + rel * (1.0 + rng.normal(0.0, _LIDAR_RANGE_STD, dist.shape) / dist)[..., None]
    return pack(points, np.concatenate(masks, axis=1), num_points, rng)
