"""The four rooms (E01..E04): their size, furniture, reflectors and sensor rigs."""

from __future__ import annotations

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
