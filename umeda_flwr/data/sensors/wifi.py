"""Wi-Fi CSI: narrowband multipath per OFDM subcarrier over 3 receive antennas."""

from __future__ import annotations

import functools

import numpy as np

from umeda_flwr.data.sensors.body import body_capsules, check_joints, dot, norm
from umeda_flwr.data.sensors.scene import (
    CARRIER_HZ,
    CSI_SCALE,
    SPEED_OF_LIGHT,
    SUBCARRIER_INDEX,
    SUBCARRIER_SPACING_HZ,
    WAVELENGTH,
    Scene,
)

# Thermal noise per subcarrier (|H| units): -36 dB below a 5 m line of sight, a typical
# indoor Wi-Fi SNR.
_NOISE_STD = 1.5e-5
# AGC settles to a slightly different gain each packet; chains differ a little more.
_AGC_JITTER_DB = 0.3
_CHAIN_JITTER_DB = 0.1
# Packet detection misses the symbol start by up to this much (a linear phase over f).
_MAX_TIMING_OFFSET_S = 25e-9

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
    d_los = norm(rx - tx)
    los = _multipath_sum(
        (WAVELENGTH / (4 * np.pi * d_los))[:, None], (d_los / SPEED_OF_LIGHT)[:, None]
    )
    refl = scene.reflector_array
    path = norm(refl[:, :3] - tx)[None, :] + norm(rx[:, None, :] - refl[None, :, :3])
    amp = refl[:, 3] * WAVELENGTH / (4 * np.pi * path)
    # One channel per reflector: (R, F, 1) paths -> (F, R, 114).
    static = np.moveaxis(_multipath_sum(amp[..., None], (path / SPEED_OF_LIGHT)[..., None]), 1, 0)
    los.setflags(write=False)
    static.setflags(write=False)
    return los, static


def _capsule_rcs(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Radar cross-section (m^2) of a capsule: its broadside silhouette area."""
    return 2 * r * norm(b - a) + np.pi * r**2


def _los_shadowing(
    centre: np.ndarray, radius: np.ndarray, tx: np.ndarray, rx: np.ndarray
) -> np.ndarray:
    """Line-of-sight amplitude factor per Rx: parts in its first Fresnel zone absorb.

    ``centre`` ``(..., C, 3)``, ``radius`` ``(..., C)``; returns ``(..., R)`` in (0, 1].
    """
    seg = rx - tx  # (R, 3)
    length = norm(seg)[:, None]  # (R, 1)
    rel = centre - tx
    along = np.swapaxes(rel @ (seg / length).T, -1, -2)  # (..., R, C)
    perp = np.sqrt(np.maximum(dot(rel, rel)[..., None, :] - along**2, 0.0))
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
    joints_seq = check_joints(joints_seq, 4)
    if noise and rng is None:
        raise ValueError("channel_response(noise=True) needs an rng")
    tx = np.asarray(scene.wifi_tx)
    rx = np.asarray(scene.wifi_rx)
    a, b, r = body_capsules(joints_seq)  # (N, P, C, 3), (N, P, C)
    centre = 0.5 * (a + b)
    d_tx = norm(centre - tx)  # (N, P, C)
    d_rx = norm(centre[..., None, :, :] - rx[:, None, :])  # (N, P, R, C)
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
