"""mmWave: an FMCW radar point cloud after static-clutter removal and CFAR detection."""

from __future__ import annotations

import numpy as np

from umeda_flwr.data.sensors.body import CAP_A, CAP_B, body_capsules, check_joints, dot, norm
from umeda_flwr.data.sensors.scene import Scene, Vec3
from umeda_flwr.data.sensors.surfaces import (
    check_budget,
    from_sensor_angles,
    gather,
    in_fov,
    occluded,
    pack,
    sample_visible_surface,
    sensor_angles,
    solid_angle,
)

_RADAR_CANDIDATES = 3  # candidate scatterers per point of budget
_RADAR_P_DETECT = 0.5
_RADAR_STATIC_RESIDUAL = 0.1  # MTI leaves a few static returns
_RADAR_SPEED_SCALE = 0.2  # m/s at which detection is 63 % of its maximum
_RADAR_REF_RANGE = 3.0
_RADAR_NOISE = (0.03, 0.025, 0.05)  # range (m), azimuth (rad), elevation (rad)
_DOPPLER_STD = 0.03
_DOPPLER_STEP = 0.04  # velocity resolution of the frame
_DOPPLER_MAX = 5.0  # unambiguous velocity; faster scatterers alias
_GHOST_PROB = 0.08
_GHOST_LOSS_DB = 8.0


def _mirror(points: np.ndarray, plane: np.ndarray, size: Vec3) -> np.ndarray:
    """Mirror images of ``points`` across room planes 0..4: floor, x=0, x=X, y=0, y=Y."""
    axis = np.array([2, 0, 0, 1, 1])[plane][..., None]
    value = np.array([0.0, 0.0, size[0], 0.0, size[1]])[plane]
    out = points.copy()
    coord = np.take_along_axis(points, axis, axis=-1)[..., 0]
    np.put_along_axis(out, axis, (2 * value - coord)[..., None], axis=-1)
    return out


def _measure_doppler(radial: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Radial velocity as an FMCW frame reports it: noisy, aliased, quantized."""
    v = radial + rng.normal(0.0, _DOPPLER_STD, radial.shape)
    v = np.mod(v + _DOPPLER_MAX, 2 * _DOPPLER_MAX) - _DOPPLER_MAX
    return np.round(v / _DOPPLER_STEP) * _DOPPLER_STEP


def render_mmwave(
    joints: np.ndarray,
    velocities: np.ndarray,
    scene: Scene,
    num_points: int,
    rng: np.random.Generator,
    *,
    clutter: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render an mmWave radar point cloud ``(x, y, z, doppler, intensity)``.

    Parameters
    ----------
    joints, velocities
        ``(N, 17, 3)`` skeletons (m) and joint velocities (m/s).
    scene
        Gives the radar pose, field of view and the planes that make ghosts.
    num_points
        Most points the radar reports per frame.
    rng
        Source of every draw.
    clutter
        Add multipath ghosts.

    Returns
    -------
    points, mask
        float32 ``(N, num_points, 5)``: position (m, scene frame), Doppler (radial
        velocity toward the radar, m/s), intensity (SNR, dB); bool mask. Rows with mask
        False are zero. A still person returns few points, sometimes none.

    """
    joints = check_joints(joints, 3)
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.shape != joints.shape:
        raise ValueError(f"velocities {velocities.shape} must match joints {joints.shape}")
    check_budget(num_points)
    sensor = np.asarray(scene.radar_pos, dtype=np.float32)
    a, b, r = (x.astype(np.float32) for x in body_capsules(joints))
    surface = sample_visible_surface(
        a, b, r, sensor, solid_angle(a, b, r, sensor), _RADAR_CANDIDATES * num_points, rng
    )
    # A point's velocity interpolates its part's end joints (a rigid segment, to first order).
    va = gather(velocities[:, CAP_A], surface.part)
    vb = gather(velocities[:, CAP_B], surface.part)
    velocity = va + surface.along[..., None] * (vb - va)
    los = sensor - surface.points
    dist = norm(los)
    radial = dot(velocity, los) / dist
    # MTI removes what does not move; CFAR loses weak (far) returns.
    moving = 1.0 - np.exp(-((radial / _RADAR_SPEED_SCALE) ** 2))
    p_detect = _RADAR_P_DETECT * (_RADAR_STATIC_RESIDUAL + (1 - _RADAR_STATIC_RESIDUAL) * moving)
    p_detect = p_detect * np.minimum(1.0, (_RADAR_REF_RANGE / dist) ** 2)
    detected = (rng.random(dist.shape) < p_detect) & surface.valid
    detected &= ~occluded(surface.points, surface.part, a, b, r, sensor)
    detected &= in_fov(surface.points, sensor, scene.radar_yaw, scene.radar_fov)

    # Cylinder RCS grows with radius; two-way spreading costs 40 dB per decade.
    part_radius = gather(r, surface.part)
    intensity = 20.0 + 10 * np.log10(part_radius / 0.05) - 40 * np.log10(dist / _RADAR_REF_RANGE)
    intensity = intensity + rng.normal(0.0, 1.5, dist.shape)
    # A small array resolves range well, azimuth less and elevation least.
    azimuth, elevation, _ = sensor_angles(surface.points, sensor, scene.radar_yaw)
    noise = rng.normal(0.0, 1.0, (3, *dist.shape)) * np.reshape(_RADAR_NOISE, (3, 1, 1))
    points = from_sensor_angles(
        azimuth + noise[1], elevation + noise[2], dist + noise[0], sensor, scene.radar_yaw
    )
    doppler = _measure_doppler(radial, rng)
    features = np.concatenate([points, doppler[..., None], intensity[..., None]], axis=-1)
    mask = detected
    if clutter:
        ghost = features.copy()
        ghost[..., :3] = _mirror(points, rng.integers(0, 5, dist.shape), scene.size)
        ghost[..., 4] -= _GHOST_LOSS_DB
        ghost_mask = detected & (rng.random(dist.shape) < _GHOST_PROB)
        ghost_mask &= in_fov(ghost[..., :3], sensor, scene.radar_yaw, scene.radar_fov)
        features = np.concatenate([features, ghost], axis=1)
        mask = np.concatenate([mask, ghost_mask], axis=1)
    features[..., 4] = np.maximum(features[..., 4], 0.0)
    return pack(features, mask, num_points, rng)
