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

One module per job: :mod:`.scene` (the rooms), :mod:`.body` (capsules and vector helpers),
:mod:`.wifi`, :mod:`.lidar`, :mod:`.mmwave`, :mod:`.depth`, and :mod:`.surfaces` (the
visible-surface sampling LiDAR and mmWave share).
"""

from __future__ import annotations

from umeda_flwr.data.sensors.body import CAPSULES, body_capsules, estimate_height
from umeda_flwr.data.sensors.depth import render_depth
from umeda_flwr.data.sensors.lidar import render_lidar
from umeda_flwr.data.sensors.mmwave import render_mmwave
from umeda_flwr.data.sensors.scene import (
    CARRIER_HZ,
    CSI_SCALE,
    NUM_RX,
    NUM_SUBCARRIERS,
    SCENE_NAMES,
    SCENES,
    SPEED_OF_LIGHT,
    SUBCARRIER_INDEX,
    SUBCARRIER_SPACING_HZ,
    WAVELENGTH,
    Box,
    Scene,
    Vec3,
)
from umeda_flwr.data.sensors.wifi import channel_response, render_wifi_csi

__all__ = [
    "Box",
    "CAPSULES",
    "CARRIER_HZ",
    "CSI_SCALE",
    "NUM_RX",
    "NUM_SUBCARRIERS",
    "SCENES",
    "SCENE_NAMES",
    "SPEED_OF_LIGHT",
    "SUBCARRIER_INDEX",
    "SUBCARRIER_SPACING_HZ",
    "Scene",
    "Vec3",
    "WAVELENGTH",
    "body_capsules",
    "channel_response",
    "estimate_height",
    "render_depth",
    "render_lidar",
    "render_mmwave",
    "render_wifi_csi",
]
