"""Scenes (rooms E01..E04 and their sensor rigs) and the physics of four sensors.

The body is a set of capsules between skeleton joints (:data:`CAPSULES`); every sensor
sees the same capsules, so the modalities agree on one person.

Wi-Fi CSI
    Narrowband multipath per OFDM subcarrier, ``H(f) = sum_p a_p exp(-j 2 pi f tau_p)``
    (Tse & Viswanath, *Fundamentals of Wireless Communication*, ch. 2), over the
    114 reported subcarriers of a 40 MHz channel at 5.3 GHz and 3 receive antennas.
    Paths: the line of sight with the Friis amplitude ``lambda / (4 pi d)``; static
    reflectors with ``g lambda / (4 pi (d_tx + d_rx))`` (for a wall's specular point
    this is the image method with reflection coefficient ``g``); one bistatic
    scattering path per body part with the radar-equation amplitude
    ``sqrt(sigma) lambda / ((4 pi)^{3/2} d_tx d_rx)``. A body part inside the first
    Fresnel zone of a static path shadows it: the line of sight, and each reflected path
    on either of its legs (Tx to reflector, reflector to the receive array), so where the
    person stands decides which of the room's paths fade (the cue of device-free
    localization by link shadowing, e.g. Wilson & Patwari's radio tomography). Receiver
    effects: per-packet AGC gain error, sampling-time offset and carrier phase (which
    change the complex CSI, not ``|H|``), and thermal noise.
LiDAR
    Time-of-flight beams on a uniform angular grid: a part that subtends the solid angle
    ``Omega`` gets about ``Omega / omega_beam`` returns (so returns fall as 1 / range^2
    until a near person fills the point budget), spread uniformly over its silhouette
    and lifted onto the sensor-facing side of its capsule; the torso and head
    occlude what lies behind them; Gaussian range noise along the beam; mixed-pixel
    outliers; beams that miss the body return from the floor, walls and furniture.
mmWave
    FMCW radar point cloud after static-clutter removal (MTI) and CFAR detection: a
    scatterer is detected with a probability that grows with its radial speed, so moving
    parts dominate; Doppler is the radial velocity toward the radar, quantized and
    aliased as an FMCW frame does; range/azimuth/elevation noise is that of a small
    antenna array (coarse in elevation); first-order multipath makes mirror-image ghosts.
Depth
    Pinhole time-of-flight camera: exact ray-capsule intersection per pixel, the nearest
    hit wins (z-buffer); the value is the z-depth in metres, 0 where no body part is hit
    (the room is not rendered).

Coordinates are the scene frame in metres: ``x, y`` on the floor, ``z`` up, the room
spanning ``[0, size]``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]
Box = tuple[float, float, float, float, float, float]

SPEED_OF_LIGHT = 299_792_458.0
CARRIER_HZ = 5.3e9
SUBCARRIER_SPACING_HZ = 312.5e3
#: HT40 subcarrier indices a CSI tool reports: -58..-2 and 2..58.
SUBCARRIER_INDEX = np.concatenate([np.arange(-58, -1), np.arange(2, 59)])
NUM_SUBCARRIERS = len(SUBCARRIER_INDEX)
NUM_RX = 3
WAVELENGTH = SPEED_OF_LIGHT / CARRIER_HZ
#: Receiver units per unit of |H|: puts amplitudes at 5 m line of sight near 20, as in
#: MM-Fi's ``CSIamp``.
CSI_SCALE = 2.5e4

# Thermal noise per subcarrier (|H| units): -36 dB below a 5 m line of sight, a typical
# indoor Wi-Fi SNR.
_NOISE_STD = 1.5e-5
# AGC settles to a slightly different gain each packet; chains differ a little more.
_AGC_JITTER_DB = 0.3
_CHAIN_JITTER_DB = 0.1
# Packet detection misses the symbol start by up to this much (a linear phase over f).
_MAX_TIMING_OFFSET_S = 25e-9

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
_CAP_A = np.array([c[1] for c in CAPSULES])
_CAP_B = np.array([c[2] for c in CAPSULES])
_CAP_RADIUS = np.array([c[3] for c in CAPSULES])
# Only the bulky parts hide other parts; limbs hiding limbs is a second-order effect.
_OCCLUDERS = tuple(
    i for i, c in enumerate(CAPSULES) if c[0] in ("lower-torso", "upper-torso", "hips", "head")
)
# Bone lengths that define body height, as fractions of it (see synthetic.py): pelvis to
# thorax, thigh, shank. They are rigid, so the estimate is the same in every pose.
_HEIGHT_BONES = ((0, 7), (7, 8), (1, 2), (2, 3), (4, 5), (5, 6))
_HEIGHT_RATIO_SUM = 0.115 + 0.165 + 2 * (0.245 + 0.246)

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
# Half-width (rad) of the azimuth window around the person kept by the region of interest.
_ROI_HALF_WIDTH = 0.35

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


@dataclass(frozen=True)
class Scene:
    """A room with its static reflectors, furniture and sensor rig.

    Attributes
    ----------
    name, index
        ``"E01"`` and ``0``, ...
    size
        Room extent ``(x, y, z)`` in metres; the room is ``[0, size]``.
    walk_min, walk_max
        Corners ``(x, y)`` of the area where a person may stand.
    furniture
        Axis-aligned boxes ``(x0, y0, z0, x1, y1, z1)``.
    reflectors
        Static Wi-Fi reflectors ``(x, y, z, gain)``: the specular points of the walls,
        floor and ceiling for the Tx-Rx pair, furniture edges and diffuse wall patches.
        ``gain`` is the reflection coefficient (negative: a phase flip).
    wifi_tx, wifi_rx
        Transmit antenna and the 3 receive antennas (a half-wavelength array).
    lidar_pos, lidar_yaw, lidar_fov
        LiDAR position, facing azimuth (rad) and half field of view (azimuth, elevation).
    radar_pos, radar_yaw, radar_fov
        The same for the mmWave radar.
    depth_pos, depth_yaw, depth_pitch, depth_hfov
        Depth camera position, facing, downward tilt (negative pitch) and horizontal
        field of view (rad).

    """

    name: str
    index: int
    size: Vec3
    walk_min: tuple[float, float]
    walk_max: tuple[float, float]
    furniture: tuple[Box, ...]
    reflectors: tuple[tuple[float, float, float, float], ...]
    wifi_tx: Vec3
    wifi_rx: tuple[Vec3, ...]
    lidar_pos: Vec3
    lidar_yaw: float
    radar_pos: Vec3
    radar_yaw: float
    depth_pos: Vec3
    depth_yaw: float
    depth_pitch: float = -0.15
    depth_hfov: float = float(np.radians(87.0))
    lidar_fov: tuple[float, float] = (float(np.radians(60.0)), float(np.radians(32.0)))
    radar_fov: tuple[float, float] = (float(np.radians(60.0)), float(np.radians(35.0)))

    def __post_init__(self) -> None:
        if len(self.wifi_rx) != NUM_RX:
            raise ValueError(f"scene {self.name}: needs {NUM_RX} Rx antennas")
        lo, hi = np.asarray(self.walk_min), np.asarray(self.walk_max)
        if not (np.all(lo < hi) and np.all(lo > 0) and np.all(hi < self.size[:2])):
            raise ValueError(f"scene {self.name}: walkable area {lo}..{hi} is not in the room")

    @property
    def reflector_array(self) -> np.ndarray:
        """Reflectors as a float64 ``(R, 4)`` array ``(x, y, z, gain)``."""
        return np.asarray(self.reflectors, dtype=np.float64).reshape(-1, 4)

    @property
    def furniture_array(self) -> np.ndarray:
        """Furniture boxes as a float64 ``(F, 6)`` array."""
        return np.asarray(self.furniture, dtype=np.float64).reshape(-1, 6)


def _specular_points(tx: np.ndarray, rx: np.ndarray, size: Vec3) -> list[np.ndarray]:
    """Where the first-order reflection Tx -> plane -> Rx hits each of the six room planes."""
    points = []
    for axis in range(3):
        for plane in (0.0, size[axis]):
            image = tx.copy()
            image[axis] = 2 * plane - tx[axis]  # image method: mirror the source
            frac = (plane - image[axis]) / (rx[axis] - image[axis])
            points.append(image + frac * (rx - image))
    return points


def _build_scene(
    name: str,
    index: int,
    *,
    size: Vec3,
    walk: tuple[tuple[float, float], tuple[float, float]],
    furniture: tuple[Box, ...],
    rig: tuple[float, float],
    rig_yaw: float,
    tx: Vec3,
) -> Scene:
    """Build a scene whose sensors share one rig at ``rig`` facing ``rig_yaw``."""
    # The static clutter is fixed per room: a seeded generator, not the caller's stream.
    gen = np.random.default_rng(9_000 + index)
    left = np.array([-np.sin(rig_yaw), np.cos(rig_yaw), 0.0])
    base = np.array([rig[0], rig[1], 0.0])

    def mount(lateral: float, height: float) -> Vec3:
        p = base + lateral * left + np.array([0.0, 0.0, height])
        return (float(p[0]), float(p[1]), float(p[2]))

    rx_centre = np.asarray(mount(0.35, 0.9))
    rx = tuple(tuple(float(v) for v in rx_centre + k * 0.5 * WAVELENGTH * left) for k in (-1, 0, 1))
    # Plaster/concrete at 5 GHz reflects about half the field, with a phase flip.
    gammas = (-0.5, -0.5, -0.5, -0.5, -0.4, -0.3)  # x = 0, x = X, y = 0, y = Y, floor, ceiling
    specular = _specular_points(np.asarray(tx, dtype=np.float64), rx_centre, size)
    reflectors = [(*map(float, p), g) for p, g in zip(specular, gammas, strict=True)]
    for x0, y0, _, x1, y1, z1 in furniture:  # top centre and two upper corners scatter
        for p in ((0.5 * (x0 + x1), 0.5 * (y0 + y1), z1), (x0, y0, z1), (x1, y1, z1)):
            reflectors.append((*p, float(gen.choice([-1.0, 1.0]) * gen.uniform(0.1, 0.3))))
    for _ in range(8):  # diffuse patches (frames, sockets, pipes) on the walls
        p = gen.uniform(0.0, 1.0, 3) * np.asarray(size)
        axis = int(gen.integers(0, 2))
        p[axis] = size[axis] * int(gen.integers(0, 2))
        gain = float(gen.choice([-1.0, 1.0]) * gen.uniform(0.03, 0.1))
        reflectors.append((*map(float, p), gain))
    return Scene(
        name=name,
        index=index,
        size=size,
        walk_min=walk[0],
        walk_max=walk[1],
        furniture=furniture,
        reflectors=tuple(reflectors),
        wifi_tx=tx,
        wifi_rx=rx,
        lidar_pos=mount(0.0, 1.05),
        lidar_yaw=rig_yaw,
        radar_pos=mount(0.15, 0.95),
        radar_yaw=rig_yaw,
        depth_pos=mount(-0.15, 1.15),
        depth_yaw=rig_yaw,
    )


# Four rooms of different size and clutter, each with the rig on a different wall: a lab,
# a living room, a small office (rig in a corner) and a hall.
SCENES: dict[str, Scene] = {
    "E01": _build_scene(
        "E01",
        0,
        size=(6.0, 5.0, 3.0),
        walk=((1.8, 1.7), (4.2, 3.3)),
        furniture=((4.5, 0.3, 0.0, 5.6, 1.3, 0.75), (0.1, 4.3, 0.0, 0.9, 4.9, 1.9)),
        rig=(0.35, 2.5),
        rig_yaw=0.0,
        tx=(5.6, 4.3, 1.4),
    ),
    "E02": _build_scene(
        "E02",
        1,
        size=(8.0, 6.0, 3.2),
        walk=((2.0, 1.2), (5.2, 3.4)),
        furniture=(
            (3.0, 5.0, 0.0, 5.2, 5.9, 0.8),  # sofa
            (7.6, 2.5, 0.0, 7.95, 4.5, 2.0),  # shelf
            (0.2, 4.8, 0.0, 1.6, 5.8, 0.75),  # desk
        ),
        rig=(0.4, 2.0),
        rig_yaw=0.15,
        tx=(7.6, 0.5, 1.1),
    ),
    "E03": _build_scene(
        "E03",
        2,
        size=(4.5, 4.0, 2.6),
        walk=((1.5, 1.4), (3.5, 3.0)),
        furniture=((3.0, 3.2, 0.0, 4.4, 3.9, 0.75), (0.05, 2.4, 0.0, 0.4, 3.9, 2.0)),
        rig=(0.35, 0.35),
        rig_yaw=float(np.pi / 4),
        tx=(4.2, 3.7, 2.1),
    ),
    "E04": _build_scene(
        "E04",
        3,
        size=(10.0, 7.0, 3.5),
        walk=((4.0, 2.0), (6.0, 5.0)),
        furniture=(
            (2.0, 3.0, 0.0, 2.5, 3.5, 3.5),  # pillar
            (7.5, 5.5, 0.0, 9.5, 6.2, 0.45),  # bench
            (9.4, 1.0, 0.0, 9.95, 2.5, 1.9),  # metal cabinet
        ),
        rig=(5.0, 0.35),
        rig_yaw=float(np.pi / 2),
        tx=(1.0, 6.6, 1.0),
    ),
}
SCENE_NAMES: tuple[str, ...] = tuple(SCENES)


# --------------------------------------------------------------------------- body


def estimate_height(joints: np.ndarray) -> np.ndarray:
    """Body height (m) from rigid bone lengths of ``joints`` ``(..., 17, 3)``; shape ``(...)``."""
    total = sum(
        np.linalg.norm(joints[..., j, :] - joints[..., i, :], axis=-1) for i, j in _HEIGHT_BONES
    )
    return total / _HEIGHT_RATIO_SUM


def body_capsules(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsule end points ``a, b`` ``(..., C, 3)`` and radii ``(..., C)`` of :data:`CAPSULES`."""
    radius = estimate_height(joints)[..., None] * _CAP_RADIUS
    return joints[..., _CAP_A, :], joints[..., _CAP_B, :], radius


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(_norm(v), 1e-12)[..., None]


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", u, v)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # np.cross is general (2-D, axis arguments) and several times slower.
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def _check_joints(joints: np.ndarray, ndim: int) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != ndim or joints.shape[-2:] != (17, 3):
        lead = "N, " if ndim == 3 else "N, packets, "
        raise ValueError(f"joints must be ({lead}17, 3), got {joints.shape}")
    return joints


# --------------------------------------------------------------------------- Wi-Fi CSI

# Subcarriers as the grid k = -58..58 with m = k + 58 = 9 q + s, so that a sum over paths
# of e^{-j 2 pi df k tau} becomes a (9 x P) @ (P x 13) product per packet and antenna.
_GRID_FINE = np.arange(9) - 58
_GRID_COARSE = 9 * np.arange(13)
_GRID_KEEP = SUBCARRIER_INDEX + 58


def _phasor(phase: np.ndarray) -> np.ndarray:
    """``exp(1j * phase)`` as complex64; float32 is good to 1e-5 rad for |phase| < 100."""
    phase = phase.astype(np.float32)
    out = np.empty(phase.shape, np.complex64)
    out.real = np.cos(phase)
    out.imag = np.sin(phase)
    return out


def _multipath_sum(amp: np.ndarray, delay: np.ndarray) -> np.ndarray:
    """``sum_p amp_p exp(-j 2 pi f_k delay_p)`` over the last axis, for every subcarrier.

    ``amp`` and ``delay`` are ``(..., P)``; returns complex64 ``(..., 114)``.
    """
    # The carrier term in float64: 2 pi f_c tau is hundreds of radians.
    carrier = -2 * np.pi * np.mod(CARRIER_HZ * delay, 1.0)
    step = -2 * np.pi * SUBCARRIER_SPACING_HZ * delay
    weight = (amp * np.exp(1j * carrier)).astype(np.complex64)
    fine = weight[..., None] * _phasor(step[..., None] * _GRID_FINE)  # (..., P, 9)
    coarse = _phasor(step[..., None] * _GRID_COARSE)  # (..., P, 13)
    grid = np.swapaxes(fine, -1, -2) @ coarse  # (..., 9, 13): [s, q]
    grid = np.swapaxes(grid, -1, -2).reshape(*grid.shape[:-2], 117)
    return grid[..., _GRID_KEEP]


@functools.cache
def _static_channel(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Line-of-sight channel ``(3, 114)`` and each static reflector's ``(F, 3, 114)``."""
    tx = np.asarray(scene.wifi_tx)
    rx = np.asarray(scene.wifi_rx)
    d_los = _norm(rx - tx)
    los = _multipath_sum(
        (WAVELENGTH / (4 * np.pi * d_los))[:, None], (d_los / SPEED_OF_LIGHT)[:, None]
    )
    refl = scene.reflector_array
    path = _norm(refl[:, :3] - tx)[None, :] + _norm(rx[:, None, :] - refl[None, :, :3])
    amp = refl[:, 3] * WAVELENGTH / (4 * np.pi * path)
    # One channel per reflector: (R, F, 1) paths -> (F, R, 114).
    static = np.moveaxis(_multipath_sum(amp[..., None], (path / SPEED_OF_LIGHT)[..., None]), 1, 0)
    los.setflags(write=False)
    static.setflags(write=False)
    return los, static


def _capsule_rcs(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Radar cross-section (m^2) of a capsule: its broadside silhouette area."""
    return 2 * r * _norm(b - a) + np.pi * r**2


def _los_shadowing(
    centre: np.ndarray, radius: np.ndarray, tx: np.ndarray, rx: np.ndarray
) -> np.ndarray:
    """Line-of-sight amplitude factor per Rx: parts in its first Fresnel zone absorb.

    ``centre`` ``(..., C, 3)``, ``radius`` ``(..., C)``; returns ``(..., R)`` in (0, 1].
    """
    seg = rx - tx  # (R, 3)
    length = _norm(seg)[:, None]  # (R, 1)
    rel = centre - tx
    along = np.swapaxes(rel @ (seg / length).T, -1, -2)  # (..., R, C)
    perp = np.sqrt(np.maximum(_dot(rel, rel)[..., None, :] - along**2, 0.0))
    inside = (along > 0) & (along < length)
    fresnel = np.sqrt(
        WAVELENGTH * np.clip(along, 0, None) * np.clip(length - along, 0, None) / length
    )
    # Bulky parts absorb more: a torso in the zone costs about 6 dB.
    absorb = np.minimum(0.5, 3.5 * radius)[..., None, :]
    loss = absorb * np.exp(-((perp / (radius[..., None, :] + fresnel)) ** 2)) * inside
    return np.maximum(np.prod(1.0 - loss, axis=-1), 0.15)


def channel_response(
    joints_seq: np.ndarray,
    scene: Scene,
    *,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    static: bool = True,
) -> np.ndarray:
    """Compute the multipath Wi-Fi channel of a person moving across packets.

    Parameters
    ----------
    joints_seq
        ``(N, P, 17, 3)`` skeleton at each of ``P`` packet times (P = 10 for MM-Fi).
    scene
        The room: Tx/Rx antennas and static reflectors.
    rng
        Source of the receiver noise; required when ``noise`` is True.
    noise
        Add AGC gain jitter, timing offset, carrier phase and thermal noise.
    static
        Include the line of sight and the static reflectors; False keeps only the body
        paths (useful to inspect the person's own delay profile).

    Returns
    -------
    numpy.ndarray
        complex64 ``(N, 3, 114, P)``: antennas x subcarriers x packets.

    """
    joints_seq = _check_joints(joints_seq, 4)
    if noise and rng is None:
        raise ValueError("channel_response(noise=True) needs an rng")
    tx = np.asarray(scene.wifi_tx)
    rx = np.asarray(scene.wifi_rx)
    a, b, r = body_capsules(joints_seq)  # (N, P, C, 3), (N, P, C)
    centre = 0.5 * (a + b)
    d_tx = _norm(centre - tx)  # (N, P, C)
    d_rx = _norm(centre[..., None, :, :] - rx[:, None, :])  # (N, P, R, C)
    # Skin reflects with a phase flip; the radar equation gives the bistatic amplitude.
    amp = (
        -np.sqrt(_capsule_rcs(a, b, r))[..., None, :]
        * WAVELENGTH
        / ((4 * np.pi) ** 1.5 * d_tx[..., None, :] * d_rx)
    )
    h = _multipath_sum(amp, (d_tx[..., None, :] + d_rx) / SPEED_OF_LIGHT)  # (N, P, R, K)
    if static:
        los, reflected = _static_channel(scene)
        shadow = _los_shadowing(centre, r, tx, rx).astype(np.float32)
        h = h + shadow[..., None] * los
        refl = scene.reflector_array[:, :3]
        rx_centre = rx.mean(axis=0, keepdims=True)
        legs = _los_shadowing(centre, r, tx, refl) * np.stack(
            [_los_shadowing(centre, r, point, rx_centre)[..., 0] for point in refl], axis=-1
        )  # (N, P, F)
        h = h + np.einsum("npf,frk->nprk", legs.astype(np.complex64), reflected)
    if noise:
        h = _receiver_impairments(h, rng)
    return np.ascontiguousarray(np.moveaxis(h, 1, -1), dtype=np.complex64)


def _receiver_impairments(h: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Thermal noise, then per-packet AGC gain, timing offset and carrier phase."""
    n, p, chains, k = h.shape
    white = rng.standard_normal((*h.shape, 2), dtype=np.float32) * np.float32(
        _NOISE_STD / np.sqrt(2)
    )
    h = h + white.view(np.complex64)[..., 0]
    gain_db = rng.normal(0.0, _AGC_JITTER_DB, (n, p, 1, 1)) + rng.normal(
        0.0, _CHAIN_JITTER_DB, (n, p, chains, 1)
    )
    offset = rng.uniform(-_MAX_TIMING_OFFSET_S, _MAX_TIMING_OFFSET_S, (n, p, 1, 1))
    carrier = rng.uniform(0.0, 2 * np.pi, (n, p, 1, 1))
    phase = carrier + 2 * np.pi * SUBCARRIER_SPACING_HZ * SUBCARRIER_INDEX * offset
    return h * (10.0 ** (gain_db / 20.0)).astype(np.float32) * _phasor(-phase)


def render_wifi_csi(joints_seq: np.ndarray, scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """CSI amplitude as a receiver reports it: float32 ``(N, 3, 114, P)``.

    ``CSI_SCALE * |H|`` of :func:`channel_response` with receiver noise; not normalized
    (MM-Fi's toolbox min-max normalizes per frame when loading).
    """
    h = channel_response(joints_seq, scene, rng=rng, noise=True)
    return (np.abs(h) * CSI_SCALE).astype(np.float32)


# --------------------------------------------------------------------------- surfaces


def _gather(x: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``x[n, index[n, m]]`` for ``x`` ``(N, C, ...)`` and ``index`` ``(N, M)``."""
    # np.take on the flattened rows is several times faster than take_along_axis.
    rows = index + x.shape[1] * np.arange(len(x))[:, None]
    return np.take(x.reshape(-1, *x.shape[2:]), rows, axis=0)


def _solid_angle(a: np.ndarray, b: np.ndarray, r: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """Solid angle (sr) each capsule subtends at ``sensor``: silhouette area / range^2."""
    view = sensor - 0.5 * (a + b)
    dist = _norm(view)
    length = _norm(b - a)
    cos = _dot(_unit(b - a), view) / dist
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
    v_perp = view - _dot(view, ax)[..., None] * ax
    d_perp = np.maximum(_norm(v_perp), 1e-9)
    toward = v_perp / d_perp[..., None]
    side = _cross(ax, toward)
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
    toward = _unit(sensor - end)
    helper = np.where(np.abs(toward[..., 2:3]) > 0.9, _X_AXIS, _Z_AXIS)
    e1 = _unit(_cross(toward, helper))
    e2 = _cross(toward, e1)
    rho, theta = np.sqrt(u1), 2 * np.pi * u2
    normal = (rho * np.cos(theta))[..., None] * e1 + (rho * np.sin(theta))[..., None] * e2
    normal = normal + np.sqrt(1.0 - rho**2)[..., None] * toward
    normal = normal - 2 * np.minimum(_dot(normal, outward), 0.0)[..., None] * outward
    points = end + radius[..., None] * normal
    return points, _dot(normal, sensor - points) > 0


def _sample_visible_surface(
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
    pa, pb, pr = _gather(a, part), _gather(b, part), _gather(r, part)
    length = _norm(pb - pa)
    ax = _unit(pb - pa)
    cos_view = _dot(ax, _unit(sensor - 0.5 * (pa + pb)))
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
    a, e, b = _dot(d1, d1), _dot(d2, d2), _dot(d1, d2)
    c, f, rr = _dot(d1, r), _dot(d2, r), _dot(r, r)
    denom = np.maximum(a * e - b * b, 1e-12)
    s = np.clip((b * f - c * e) / denom, 0.0, 1.0)
    t_raw = (b * s + f) / np.maximum(e, 1e-12)
    t = np.clip(t_raw, 0.0, 1.0)
    s = np.where(t_raw != t, np.clip((b * t - c) / np.maximum(a, 1e-12), 0.0, 1.0), s)
    # |r + s d1 - t d2|^2
    return np.maximum(rr + s * (s * a + 2 * c) + t * (t * e - 2 * f) - 2 * s * t * b, 0.0)


def _occluded(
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
    for q in _OCCLUDERS:
        dist2 = _segment_distance2(sensor, beam, a[:, None, q], (b - a)[:, None, q])
        hidden |= (dist2 < (0.95 * r[:, None, q]) ** 2) & (part != q)
    return hidden


def _sensor_angles(
    points: np.ndarray, sensor: np.ndarray, yaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth (relative to ``yaw``), elevation and range of ``points`` from ``sensor``."""
    rel = points - sensor
    azimuth = np.mod(np.arctan2(rel[..., 1], rel[..., 0]) - yaw + np.pi, 2 * np.pi) - np.pi
    elevation = np.arctan2(rel[..., 2], np.hypot(rel[..., 0], rel[..., 1]))
    return azimuth, elevation, _norm(rel)


def _from_sensor_angles(
    azimuth: np.ndarray, elevation: np.ndarray, dist: np.ndarray, sensor: np.ndarray, yaw: float
) -> np.ndarray:
    world = azimuth + yaw
    direction = np.stack(
        [np.cos(elevation) * np.cos(world), np.cos(elevation) * np.sin(world), np.sin(elevation)],
        axis=-1,
    )
    return sensor + dist[..., None] * direction


def _in_fov(
    points: np.ndarray, sensor: np.ndarray, yaw: float, fov: tuple[float, float]
) -> np.ndarray:
    azimuth, elevation, _ = _sensor_angles(points, sensor, yaw)
    return (np.abs(azimuth) <= fov[0]) & (np.abs(elevation) <= fov[1])


def _ray_scene_distance(origin: np.ndarray, direction: np.ndarray, scene: Scene) -> np.ndarray:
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


def _roi_directions(
    centre_azimuth: np.ndarray, count: int, elevation_half: float, rng: np.random.Generator
) -> np.ndarray:
    """Draw unit beam directions ``(N, count, 3)`` in the window around the person."""
    n = len(centre_azimuth)
    az = centre_azimuth[:, None] + rng.uniform(-_ROI_HALF_WIDTH, _ROI_HALF_WIDTH, (n, count))
    el = rng.uniform(-elevation_half, elevation_half, (n, count))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _pack(
    features: np.ndarray, mask: np.ndarray, capacity: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Keep up to ``capacity`` real rows per sample in random order, zero-padded.

    The random order keeps point order from telling body, background and ghosts apart.
    """
    keys = np.where(mask, rng.random(mask.shape), 2.0)
    order = np.argsort(keys, axis=1)[:, :capacity]
    out, kept = _gather(features, order), _gather(mask, order)
    return np.where(kept[..., None], out, 0.0).astype(np.float32), kept


def _check_budget(num_points: int) -> None:
    if int(num_points) != num_points or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")


# --------------------------------------------------------------------------- LiDAR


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
    joints = _check_joints(joints, 3)
    _check_budget(num_points)
    n = len(joints)
    # Geometry in float32: centimetre noise dwarfs its micrometre rounding, and it is 2x faster.
    sensor = np.asarray(scene.lidar_pos, dtype=np.float32)
    a, b, r = (x.astype(np.float32) for x in body_capsules(joints))
    omega = _solid_angle(a, b, r, sensor)
    beam = _LIDAR_BODY_SOLID_ANGLE / (_LIDAR_BODY_SHARE * num_points)
    zeros = np.zeros(n, dtype=np.int64)
    n_bg = rng.binomial(num_points, _LIDAR_BACKGROUND_SHARE, n) if clutter else zeros
    n_out = rng.binomial(num_points, _LIDAR_OUTLIER_SHARE, n) if clutter else zeros
    # Beams onto the parts' silhouettes, overlaps counted twice; a beam onto a hidden
    # point is dropped (the point in front of it has its own beam), leaving the union.
    n_beams = rng.poisson(omega.sum(1) / beam)
    slots = int(np.ceil(_LIDAR_OVERSAMPLE * num_points))
    surface = _sample_visible_surface(a, b, r, sensor, omega, slots, rng)
    mask = (np.arange(slots) < n_beams[:, None]) & surface.valid
    mask &= ~_occluded(surface.points, surface.part, a, b, r, sensor)
    mask &= _in_fov(surface.points, sensor, scene.lidar_yaw, scene.lidar_fov)
    mask &= np.cumsum(mask, axis=1) <= (num_points - n_bg - n_out)[:, None]
    points, masks = [surface.points], [mask]
    if clutter:
        centre = joints.mean(1) - sensor
        centre_az = np.arctan2(centre[:, 1], centre[:, 0])
        for counts, mixed in ((n_bg, False), (n_out, True)):
            width = int(counts.max(initial=0))
            direction = _roi_directions(centre_az, width, scene.lidar_fov[1], rng)
            dist = _ray_scene_distance(sensor, direction, scene)
            if mixed:  # an edge-straddling beam averages foreground and background
                dist = rng.uniform(0.3, 1.0, dist.shape) * dist
            pts = sensor + dist[..., None] * direction
            keep = np.arange(width) < counts[:, None]
            points.append(pts)
            masks.append(keep & _in_fov(pts, sensor, scene.lidar_yaw, scene.lidar_fov))
    points = np.concatenate(points, axis=1)
    rel = points - sensor
    dist = np.maximum(_norm(rel), 1e-6)
    points = sensor + rel * (1.0 + rng.normal(0.0, _LIDAR_RANGE_STD, dist.shape) / dist)[..., None]
    return _pack(points, np.concatenate(masks, axis=1), num_points, rng)


# --------------------------------------------------------------------------- mmWave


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
    joints = _check_joints(joints, 3)
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.shape != joints.shape:
        raise ValueError(f"velocities {velocities.shape} must match joints {joints.shape}")
    _check_budget(num_points)
    sensor = np.asarray(scene.radar_pos, dtype=np.float32)
    a, b, r = (x.astype(np.float32) for x in body_capsules(joints))
    surface = _sample_visible_surface(
        a, b, r, sensor, _solid_angle(a, b, r, sensor), _RADAR_CANDIDATES * num_points, rng
    )
    # A point's velocity interpolates its part's end joints (a rigid segment, to first order).
    va = _gather(velocities[:, _CAP_A], surface.part)
    vb = _gather(velocities[:, _CAP_B], surface.part)
    velocity = va + surface.along[..., None] * (vb - va)
    los = sensor - surface.points
    dist = _norm(los)
    radial = _dot(velocity, los) / dist
    # MTI removes what does not move; CFAR loses weak (far) returns.
    moving = 1.0 - np.exp(-((radial / _RADAR_SPEED_SCALE) ** 2))
    p_detect = _RADAR_P_DETECT * (_RADAR_STATIC_RESIDUAL + (1 - _RADAR_STATIC_RESIDUAL) * moving)
    p_detect = p_detect * np.minimum(1.0, (_RADAR_REF_RANGE / dist) ** 2)
    detected = (rng.random(dist.shape) < p_detect) & surface.valid
    detected &= ~_occluded(surface.points, surface.part, a, b, r, sensor)
    detected &= _in_fov(surface.points, sensor, scene.radar_yaw, scene.radar_fov)

    # Cylinder RCS grows with radius; two-way spreading costs 40 dB per decade.
    part_radius = _gather(r, surface.part)
    intensity = 20.0 + 10 * np.log10(part_radius / 0.05) - 40 * np.log10(dist / _RADAR_REF_RANGE)
    intensity = intensity + rng.normal(0.0, 1.5, dist.shape)
    # A small array resolves range well, azimuth less and elevation least.
    azimuth, elevation, _ = _sensor_angles(surface.points, sensor, scene.radar_yaw)
    noise = rng.normal(0.0, 1.0, (3, *dist.shape)) * np.reshape(_RADAR_NOISE, (3, 1, 1))
    points = _from_sensor_angles(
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
        ghost_mask &= _in_fov(ghost[..., :3], sensor, scene.radar_yaw, scene.radar_fov)
        features = np.concatenate([features, ghost], axis=1)
        mask = np.concatenate([mask, ghost_mask], axis=1)
    features[..., 4] = np.maximum(features[..., 4], 0.0)
    return _pack(features, mask, num_points, rng)


# --------------------------------------------------------------------------- depth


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
    return _unit(rays).reshape(-1, 3), forward


def _ray_capsule_distance(
    rays: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray
) -> np.ndarray:
    """Range along unit ``rays`` from the origin to capsules ``a, b``, ``r``; one per row.

    Exact ray-capsule intersection (cylinder, then the end sphere the ray meets), after
    I. Quilez's closed form; ``inf`` where a ray misses. ``rays, a, b`` are ``(K, 3)``,
    ``r`` is ``(K,)``.
    """
    ba, oa, ob = b - a, -a, -b
    baba, baoa, bard = _dot(ba, ba), _dot(ba, oa), _dot(ba, rays)
    rdoa, rdob = _dot(rays, oa), _dot(rays, ob)
    oaoa, obob, r2 = _dot(oa, oa), _dot(ob, ob), r**2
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
    joints = _check_joints(joints, 3)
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
        reach = 0.5 * _norm(b[:, c] - a[:, c]) + r[:, c]
        along = centre @ rays.T
        miss2 = _dot(centre, centre)[:, None] - along**2
        rows, cols = np.nonzero((miss2 < (reach**2)[:, None]) & (along > 0))
        t = _ray_capsule_distance(rays[cols], a[rows, c], b[rows, c], r[rows, c])
        nearest[rows, cols] = np.minimum(nearest[rows, cols], t)
    depth = nearest * (rays @ forward.astype(np.float32))
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32).reshape(-1, h, w)
