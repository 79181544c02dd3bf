"""Points on the sensor-facing surface of the body's capsules, shared by LiDAR and mmWave."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umeda_flwr.data.sensors.body import OCCLUDERS, cross, dot, norm, unit
from umeda_flwr.data.sensors.scene import Scene

# Half-width (rad) of the azimuth window around the person kept by the region of interest.
ROI_HALF_WIDTH = 0.35


def gather(x: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``x[n, index[n, m]]`` for ``x`` ``(N, C, ...)`` and ``index`` ``(N, M)``."""
    # np.take on the flattened rows is several times faster than take_along_axis.
    rows = index + x.shape[1] * np.arange(len(x))[:, None]
    return np.take(x.reshape(-1, *x.shape[2:]), rows, axis=0)


def solid_angle(a: np.ndarray, b: np.ndarray, r: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """Solid angle (sr) each capsule subtends at ``sensor``: silhouette area / range^2."""
    view = sensor - 0.5 * (a + b)
    dist = norm(view)
    length = norm(b - a)
    cos = dot(unit(b - a), view) / dist
    silhouette = 2 * r * length * np.sqrt(np.maximum(1.0 - cos**2, 0.0)) + np.pi * r**2
    return silhouette / dist**2


_X_AXIS = np.array([1.0, 0.0, 0.0], dtype=np.float32)
_Z_AXIS = np.array([0.0, 0.0, 1.0], dtype=np.float32)


@dataclass
class _Surface:
    """Points sampled on the sensor-facing side of the body capsules."""

    points: np.ndarray  # (N, M, 3)
    part: np.ndarray  # (N, M) capsule index
    along: np.ndarray  # (N, M) position along the capsule axis in [0, 1]
    valid: np.ndarray  # (N, M) False where a cap sample fell on the far side


def _categorical(weights: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` draws per row of ``weights`` ``(N, C)``, indices ``(N, count)``.

    Row ``i``'s CDF is shifted to ``[i, i + 1]`` so one sorted search serves every row.
    """
    n, c = weights.shape
    cdf = np.cumsum(weights, axis=1, dtype=np.float64)
    cdf = cdf / np.where(cdf[:, -1:] > 0, cdf[:, -1:], 1.0) + np.arange(n)[:, None]
    draw = rng.random((n, count)) + np.arange(n)[:, None]
    flat = np.searchsorted(cdf.ravel(), draw.ravel()).reshape(n, count)
    return np.clip(flat - c * np.arange(n)[:, None], 0, c - 1)


def _cylinder_points(
    base: np.ndarray,
    ax: np.ndarray,
    radius: np.ndarray,
    across: np.ndarray,
    sensor: np.ndarray,
) -> np.ndarray:
    """Lift image-plane offsets ``across`` in [-1, 1] onto the visible arc of a cylinder.

    ``base`` are axis points ``(K, 3)``, ``ax`` unit axes. The visible arc is bounded by
    the tangent cone from the sensor, |psi| < arccos(r / d); uniform ``sin psi`` is
    uniform in the image plane, as a beam grid is.
    """
    view = sensor - base
    v_perp = view - dot(view, ax)[..., None] * ax
    d_perp = np.maximum(norm(v_perp), 1e-9)
    toward = v_perp / d_perp[..., None]
    side = cross(ax, toward)
    sin_psi = across * np.sqrt(np.clip(1.0 - (radius / d_perp) ** 2, 0.0, 1.0))
    normal = np.sqrt(1.0 - sin_psi**2)[..., None] * toward + sin_psi[..., None] * side
    return base + radius[..., None] * normal


def _cap_points(
    end: np.ndarray,
    outward: np.ndarray,
    radius: np.ndarray,
    u1: np.ndarray,
    u2: np.ndarray,
    sensor: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the visible half of end spheres ``(K, 3)``, and whether each is visible.

    A uniform disk facing the sensor is lifted onto the sphere; a point that lands
    inside the cylinder is mirrored onto the outer (``outward``) half.
    """
    toward = unit(sensor - end)
    helper = np.where(np.abs(toward[..., 2:3]) > 0.9, _X_AXIS, _Z_AXIS)
    e1 = unit(cross(toward, helper))
    e2 = cross(toward, e1)
    rho, theta = np.sqrt(u1), 2 * np.pi * u2
    normal = (rho * np.cos(theta))[..., None] * e1 + (rho * np.sin(theta))[..., None] * e2
    normal = normal + np.sqrt(1.0 - rho**2)[..., None] * toward
    normal = normal - 2 * np.minimum(dot(normal, outward), 0.0)[..., None] * outward
    points = end + radius[..., None] * normal
    return points, dot(normal, sensor - points) > 0


def sample_visible_surface(
    a: np.ndarray,
    b: np.ndarray,
    r: np.ndarray,
    sensor: np.ndarray,
    weights: np.ndarray,
    count: int,
    rng: np.random.Generator,
) -> _Surface:
    """``count`` points per sample, uniform over the silhouettes seen from ``sensor``.

    A part is chosen with probability proportional to ``weights`` (its solid angle, so a
    beam grid's density is reproduced), then the cylinder or one of its end caps in
    proportion to their silhouette areas ``2 r L_perp`` and ``pi r^2``.
    """
    part = _categorical(weights, count, rng)
    t, across, pick, u1, u2 = rng.random((5, len(weights), count), dtype=np.float32)
    pa, pb, pr = gather(a, part), gather(b, part), gather(r, part)
    length = norm(pb - pa)
    ax = unit(pb - pa)
    cos_view = dot(ax, unit(sensor - 0.5 * (pa + pb)))
    l_perp = length * np.sqrt(np.maximum(1.0 - cos_view**2, 0.0))
    on_cap = pick < np.pi * pr / (2 * l_perp + np.pi * pr)
    # Both candidates everywhere, then pick: cheaper than indexing the two subsets.
    at_b = t >= 0.5  # for a cap sample, t only picks the end
    on_cyl = _cylinder_points(pa + (t * length)[..., None] * ax, ax, pr, 2 * across - 1, sensor)
    end = np.where(at_b[..., None], pb, pa)
    on_end, visible = _cap_points(end, np.where(at_b[..., None], ax, -ax), pr, u1, u2, sensor)
    points = np.where(on_cap[..., None], on_end, on_cyl)
    valid = ~on_cap | visible
    along = np.where(on_cap, at_b.astype(t.dtype), t)
    return _Surface(points, part, along, valid)


def _segment_distance2(
    p0: np.ndarray, d1: np.ndarray, q0: np.ndarray, d2: np.ndarray
) -> np.ndarray:
    """Squared closest distance of segments ``p0 + s d1`` and ``q0 + t d2``, s, t in [0, 1].

    Ericson, *Real-Time Collision Detection*, sec. 5.1.9, vectorized; the distance is
    expanded in dot products so no 3-vector temporaries are needed.
    """
    r = p0 - q0
    a, e, b = dot(d1, d1), dot(d2, d2), dot(d1, d2)
    c, f, rr = dot(d1, r), dot(d2, r), dot(r, r)
    denom = np.maximum(a * e - b * b, 1e-12)
    s = np.clip((b * f - c * e) / denom, 0.0, 1.0)
    t_raw = (b * s + f) / np.maximum(e, 1e-12)
    t = np.clip(t_raw, 0.0, 1.0)
    s = np.where(t_raw != t, np.clip((b * t - c) / np.maximum(a, 1e-12), 0.0, 1.0), s)
    # |r + s d1 - t d2|^2
    return np.maximum(rr + s * (s * a + 2 * c) + t * (t * e - 2 * f) - 2 * s * t * b, 0.0)


def occluded(
    points: np.ndarray,
    part: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    r: np.ndarray,
    sensor: np.ndarray,
) -> np.ndarray:
    """Flag points whose beam from ``sensor`` passes through the torso or head."""
    beam = points - sensor
    hidden = np.zeros(points.shape[:2], dtype=bool)
    for q in OCCLUDERS:
        dist2 = _segment_distance2(sensor, beam, a[:, None, q], (b - a)[:, None, q])
        hidden |= (dist2 < (0.95 * r[:, None, q]) ** 2) & (part != q)
    return hidden


def sensor_angles(
    points: np.ndarray, sensor: np.ndarray, yaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth (relative to ``yaw``), elevation and range of ``points`` from ``sensor``."""
    rel = points - sensor
    azimuth = np.mod(np.arctan2(rel[..., 1], rel[..., 0]) - yaw + np.pi, 2 * np.pi) - np.pi
    elevation = np.arctan2(rel[..., 2], np.hypot(rel[..., 0], rel[..., 1]))
    return azimuth, elevation, norm(rel)


def from_sensor_angles(
    azimuth: np.ndarray, elevation: np.ndarray, dist: np.ndarray, sensor: np.ndarray, yaw: float
) -> np.ndarray:
    """Scene points at ``dist`` along the sensor-frame angles of a sensor turned by ``yaw``."""
    world = azimuth + yaw
    direction = np.stack(
        [np.cos(elevation) * np.cos(world), np.cos(elevation) * np.sin(world), np.sin(elevation)],
        axis=-1,
    )
    return sensor + dist[..., None] * direction


def in_fov(
    points: np.ndarray, sensor: np.ndarray, yaw: float, fov: tuple[float, float]
) -> np.ndarray:
    """Whether each point lies in the sensor's field of view (half-angles ``fov``)."""
    azimuth, elevation, _ = sensor_angles(points, sensor, yaw)
    return (np.abs(azimuth) <= fov[0]) & (np.abs(elevation) <= fov[1])


def ray_scene_distance(origin: np.ndarray, direction: np.ndarray, scene: Scene) -> np.ndarray:
    """Range at which rays from ``origin`` (inside the room) hit a wall, floor or furniture."""
    direction = np.where(np.abs(direction) < 1e-9, 1e-9, direction)
    inv = 1.0 / direction
    size = np.asarray(scene.size)
    dist = np.maximum(-origin * inv, (size - origin) * inv).min(-1)  # leaving the room
    boxes = scene.furniture_array
    if len(boxes):  # slab test, entering each box
        t0 = (boxes[:, :3] - origin) * inv[..., None, :]
        t1 = (boxes[:, 3:] - origin) * inv[..., None, :]
        near = np.minimum(t0, t1).max(-1)
        far = np.maximum(t0, t1).min(-1)
        hit = (near <= far) & (near > 0)
        dist = np.minimum(dist, np.where(hit, near, np.inf).min(-1))
    return dist


def roi_directions(
    centre_azimuth: np.ndarray,
    count: int,
    elevation_half: float,
    rng: np.random.Generator,
    half_width: np.ndarray | float = ROI_HALF_WIDTH,
) -> np.ndarray:
    """Draw unit beam directions ``(N, count, 3)`` in each sample's azimuth window."""
    n = len(centre_azimuth)
    half = np.broadcast_to(np.asarray(half_width, dtype=np.float64), (n,))[:, None]
    az = centre_azimuth[:, None] + half * rng.uniform(-1.0, 1.0, (n, count))
    el = rng.uniform(-elevation_half, elevation_half, (n, count))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def pack(
    features: np.ndarray, mask: np.ndarray, capacity: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Keep up to ``capacity`` real rows per sample in random order, zero-padded.

    The random order keeps point order from telling body, background and ghosts apart.
    """
    keys = np.where(mask, rng.random(mask.shape), 2.0)
    order = np.argsort(keys, axis=1)[:, :capacity]
    out, kept = gather(features, order), gather(mask, order)
    return np.where(kept[..., None], out, 0.0).astype(np.float32), kept


def check_budget(num_points: int) -> None:
    """ValueError unless ``num_points`` is a positive integer."""
    if int(num_points) != num_points or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")
