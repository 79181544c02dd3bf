"""The embedded simulator: shapes, determinism and the physics each sensor model claims."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from umeda_flwr.data import sensors
from umeda_flwr.data.motion import ACTIONS, JOINT_NAMES, PARENTS, animate, make_subject
from umeda_flwr.data.sensors import (
    SCENE_NAMES,
    SCENES,
    SPEED_OF_LIGHT,
    SUBCARRIER_INDEX,
    SUBCARRIER_SPACING_HZ,
    body_capsules,
    channel_response,
    render_depth,
    render_lidar,
    render_mmwave,
    render_wifi_csi,
)
from umeda_flwr.data.sensors.lidar import detected_window
from umeda_flwr.data.sensors.wifi import _static_channel
from umeda_flwr.data.synthetic import SensorSpec, simulate
from umeda_flwr.data.types import MODALITIES, SensingData

ALL = SensorSpec(modalities=MODALITIES, lidar_points=128, mmwave_points=32, depth_shape=(24, 32))
STAND, MARCH = ACTIONS.index("stand"), ACTIONS.index("march")
FOOT = (JOINT_NAMES.index("RFoot"), JOINT_NAMES.index("LFoot"))


def _sim(n=24, *, seed=0, spec=ALL, scene="E01"):
    rng = np.random.default_rng(seed)
    actions = np.arange(n) % len(ACTIONS)
    return simulate(actions, np.arange(n) % 3, scene=scene, sensors=spec, rng=rng)


def _pose(action, positions, *, heading=0.0, phase=np.pi / 2, subject=0, times=(0.0,)):
    """Skeletons ``(N, T, 17, 3)`` of one subject doing ``action`` at ``positions``."""
    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    n = len(positions)
    return animate(
        make_subject(subject),
        np.full(n, action),
        np.full(n, phase),
        positions,
        np.full(n, heading),
        np.asarray(times),
    )


def _facing(scene, distance, lateral=0.0):
    """A floor position ``distance`` m in front of the scene's sensor rig."""
    yaw = scene.lidar_yaw
    x, y, _ = scene.lidar_pos
    return (
        x + distance * np.cos(yaw) - lateral * np.sin(yaw),
        y + distance * np.sin(yaw) + lateral * np.cos(yaw),
    )


# --------------------------------------------------------------------------- containers


def test_shapes_dtypes_and_labels():
    data = _sim()
    assert isinstance(data, SensingData) and len(data) == 24
    assert data.inputs["wifi-csi"].shape == (24, 3, 114, 10)
    assert data.inputs["lidar"].shape == (24, 128, 3)
    assert data.inputs["mmwave"].shape == (24, 32, 5)
    assert data.inputs["depth"].shape == (24, 24, 32)
    assert all(v.dtype == np.float32 for v in data.inputs.values())
    assert set(data.masks) == {"lidar", "mmwave"}
    assert data.masks["lidar"].shape == (24, 128) and data.masks["mmwave"].shape == (24, 32)
    assert all(m.dtype == bool for m in data.masks.values())
    assert data.pose.shape == (24, 17, 3) and data.pose.dtype == np.float32
    assert data.location.shape == (24, 2) and data.location.dtype == np.float32
    np.testing.assert_array_equal(data.location, data.pose[:, 0, :2])
    assert data.action.dtype == np.int64 and data.scene.dtype == np.int64
    np.testing.assert_array_equal(data.action, np.arange(24) % len(ACTIONS))
    np.testing.assert_array_equal(data.subject, np.arange(24) % 3)
    assert np.all(data.scene == 0)
    assert all(np.all(p) for p in data.present.values())  # missing_prob = 0
    assert all(np.isfinite(v).all() for v in data.inputs.values())


def test_only_requested_modalities_and_empty_request():
    data = _sim(spec=SensorSpec(modalities=("lidar",), lidar_points=64))
    assert data.modalities == ("lidar",) and data.inputs["lidar"].shape[1] == 64
    empty = simulate(
        np.zeros(0, int), np.zeros(0, int), scene="E02", sensors=ALL, rng=np.random.default_rng(0)
    )
    assert len(empty) == 0 and empty.inputs["mmwave"].shape == (0, 32, 5)


def test_point_masks_pad_with_zeros_and_counts_vary():
    data = _sim(48)
    for name in ("lidar", "mmwave"):
        points, mask = data.inputs[name], data.masks[name]
        assert np.all(points[~mask] == 0.0)
        counts = mask.sum(1)
        assert counts.min() < counts.max() <= mask.shape[1]
    assert data.masks["lidar"].sum(1).min() > 10  # a person is always in view


def test_missing_streams_are_zero_absent_and_never_all_missing():
    spec = dataclasses.replace(ALL, missing_prob=0.6)
    data = _sim(300, spec=spec)
    present = np.stack([data.present[m] for m in MODALITIES], axis=1)
    assert present.any(axis=1).all()
    assert 0.3 < present.mean() < 0.6  # 0.4 plus the kept-one correction
    for name in MODALITIES:
        absent = ~data.present[name]
        assert 0 < absent.sum() < 300
        assert np.all(data.inputs[name][absent] == 0.0)
        if name in data.masks:
            assert not data.masks[name][absent].any()
        kept = data.inputs[name][~absent].reshape(int((~absent).sum()), -1)
        # A radar may see nothing of a still person; every other present stream has data.
        has_data = np.any(kept != 0.0, axis=1).mean()
        assert has_data > 0.9 if name == "mmwave" else has_data == 1.0


def test_sensor_spec_validation_names_the_problem():
    with pytest.raises(ValueError, match="'radar'"):
        SensorSpec(modalities=("lidar", "radar"))
    with pytest.raises(ValueError, match="at least one"):
        SensorSpec(modalities=())
    with pytest.raises(ValueError, match="missing_prob"):
        SensorSpec(modalities=("lidar",), missing_prob=1.0)
    with pytest.raises(ValueError, match="lidar_points"):
        SensorSpec(modalities=("lidar",), lidar_points=0)
    with pytest.raises(ValueError, match="unknown scene 'E09'"):
        simulate([0], [0], scene="E09", sensors=ALL, rng=np.random.default_rng(0))


# --------------------------------------------------------------------------- determinism


def _arrays(data):
    yield from data.inputs.values()
    yield from data.masks.values()
    yield from data.present.values()
    yield from (data.pose, data.action, data.location, data.scene, data.subject)


def test_same_seed_is_bit_identical_and_a_new_seed_differs():
    spec = dataclasses.replace(ALL, missing_prob=0.3)
    first, again, other = _sim(seed=5, spec=spec), _sim(seed=5, spec=spec), _sim(seed=6, spec=spec)
    for a, b in zip(_arrays(first), _arrays(again), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for name in MODALITIES:
        assert not np.array_equal(first.inputs[name], other.inputs[name])
    assert not np.array_equal(first.pose, other.pose)


def test_a_stream_does_not_depend_on_the_other_sensors():
    both = _sim(seed=3, spec=SensorSpec(modalities=("wifi-csi", "lidar"), lidar_points=128))
    alone = _sim(seed=3, spec=SensorSpec(modalities=("lidar",), lidar_points=128))
    np.testing.assert_array_equal(both.inputs["lidar"], alone.inputs["lidar"])


def test_make_subject_is_deterministic_and_adult_sized():
    assert make_subject(7, seed=1) == make_subject(7, seed=1)
    assert make_subject(7, seed=1) != make_subject(7, seed=2)
    heights = np.array([make_subject(i).height for i in range(400)])
    assert heights.min() >= 1.5 and heights.max() <= 1.95
    assert 1.66 < heights.mean() < 1.78 and heights.std() > 0.05


# --------------------------------------------------------------------------- skeletons


def test_joint_tables():
    assert len(JOINT_NAMES) == len(PARENTS) == 17
    assert PARENTS[0] == -1 and all(0 <= p < j for j, p in enumerate(PARENTS) if j)
    assert len(ACTIONS) >= 10 and len(set(ACTIONS)) == len(ACTIONS)


def _bone_lengths(joints):
    child = np.arange(1, 17)
    return np.linalg.norm(joints[..., child, :] - joints[..., np.array(PARENTS[1:]), :], axis=-1)


def test_bone_lengths_scale_with_height_and_stay_rigid():
    short = make_subject(0)
    tall = dataclasses.replace(short, height=short.height * 1.2)
    times = np.linspace(0.0, 3.0, 31)
    for action in range(len(ACTIONS)):
        args = (np.array([action]), np.array([0.3]), np.zeros((1, 2)), np.zeros(1), times)
        a, b = _bone_lengths(animate(short, *args)), _bone_lengths(animate(tall, *args))
        np.testing.assert_allclose(b, 1.2 * a, rtol=1e-9)
        np.testing.assert_allclose(a, np.broadcast_to(a[:, :1], a.shape), atol=1e-9)
        np.testing.assert_allclose(a[0, 0], short.bone_lengths[1:], rtol=1e-9)
    # Anthropometry: thigh + shank is about 0.49 of height.
    leg = short.bone_lengths[2] + short.bone_lengths[3]
    assert 0.45 < leg / short.height < 0.53


@settings(max_examples=25, deadline=None)
@given(
    action=st.integers(0, len(ACTIONS) - 1),
    subject=st.integers(0, 10_000),
    phase=st.floats(0, 2 * np.pi),
    heading=st.floats(-np.pi, np.pi),
    x=st.floats(-3, 3),
    y=st.floats(-3, 3),
)
def test_feet_on_floor_and_root_at_position(action, subject, phase, heading, x, y):
    person = make_subject(subject, seed=4)
    joints = animate(
        person,
        np.array([action]),
        np.array([phase]),
        np.array([[x, y]]),
        np.array([heading]),
        np.linspace(0, 2, 9),
    )[0]
    lowest = joints[:, FOOT, 2].min(axis=1)
    hop = 0.05 * person.height if ACTIONS[action] == "jumping-jack" else 1e-9
    assert np.all(lowest >= person.ankle_height - 1e-9)
    assert np.all(lowest <= person.ankle_height + hop)
    assert joints[..., 2].min() > 0.0  # nothing below the floor
    np.testing.assert_allclose(joints[:, 0, :2], np.broadcast_to([x, y], (9, 2)), atol=1e-9)
    np.testing.assert_allclose(sensors.estimate_height(joints), person.height, rtol=0.08)


def test_heading_turns_the_body():
    # The nose sits in front of the head: it points along the heading.
    for heading in (0.0, np.pi / 2, 2.0):
        j = _pose(STAND, [0.0, 0.0], heading=heading)[0, 0]
        forward = j[9, :2] - 0.5 * (j[11, :2] + j[14, :2])
        assert np.dot(forward / np.linalg.norm(forward), [np.cos(heading), np.sin(heading)]) > 0.95


def test_actions_differ_in_pose_or_motion():
    phases = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    features = []
    for action in range(len(ACTIONS)):
        j = animate(
            make_subject(0),
            np.full(24, action),
            phases,
            np.zeros((24, 2)),
            np.zeros(24),
            np.zeros(1),
        )[:, 0]
        features.append(np.concatenate([j.mean(0), j.std(0)]))  # mean pose and motion range
    for a in range(len(ACTIONS)):
        for b in range(a):
            gap = np.abs(features[a] - features[b]).max()
            assert gap > 0.05, f"{ACTIONS[a]} and {ACTIONS[b]} differ by only {gap:.3f} m"


def test_people_stand_in_the_walkable_area():
    for name in SCENE_NAMES:
        data = _sim(200, scene=name, spec=SensorSpec(modalities=("lidar",), lidar_points=32))
        scene = SCENES[name]
        assert np.all(data.location >= np.asarray(scene.walk_min, np.float32))
        assert np.all(data.location <= np.asarray(scene.walk_max, np.float32))
        assert np.all(data.scene == scene.index)


# --------------------------------------------------------------------------- scenes


def test_scenes_differ_and_hold_their_rigs():
    assert SCENE_NAMES == ("E01", "E02", "E03", "E04")
    scenes = [SCENES[n] for n in SCENE_NAMES]
    assert [s.index for s in scenes] == [0, 1, 2, 3]
    for attr in ("size", "reflectors", "furniture", "wifi_tx", "lidar_pos", "walk_min"):
        assert len({getattr(s, attr) for s in scenes}) == 4, attr
    for s in scenes:
        size = np.asarray(s.size)
        for pos in (s.wifi_tx, *s.wifi_rx, s.lidar_pos, s.radar_pos, s.depth_pos):
            assert np.all((np.asarray(pos) > 0) & (np.asarray(pos) < size))
        lo, hi = np.asarray(s.walk_min), np.asarray(s.walk_max)
        for x0, y0, _, x1, y1, _ in s.furniture:  # nobody stands in furniture
            assert x1 <= lo[0] or x0 >= hi[0] or y1 <= lo[1] or y0 >= hi[1]


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_sensor_sees_the_whole_walkable_area(name):
    scene = SCENES[name]
    (x0, y0), (x1, y1) = scene.walk_min, scene.walk_max
    corners = np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])
    j = _pose(STAND, corners)[:, 0]
    _, mask = render_lidar(j, scene, 256, np.random.default_rng(0), clutter=False)
    assert mask.sum(1).min() > 25
    depth = render_depth(j, scene, (48, 64))
    assert (depth > 0).sum(axis=(1, 2)).min() > 10
    # Nobody is cut at the image border.
    assert not depth[:, :, [0, -1]].any() and not depth[:, [0, -1]].any()


# --------------------------------------------------------------------------- Wi-Fi CSI


def _delay_profile_peak(h):
    """Delay (s) of the strongest tap of ``h`` (..., 114): inverse DFT on a fine grid."""
    taus = np.arange(0.0, 120e-9, 0.1e-9)
    kernel = np.exp(2j * np.pi * SUBCARRIER_SPACING_HZ * SUBCARRIER_INDEX[:, None] * taus)
    return taus[np.abs(h @ kernel).argmax(-1)]


def test_body_path_delay_moves_with_the_person():
    scene = SCENES["E01"]
    tx, rx = np.asarray(scene.wifi_tx), np.asarray(scene.wifi_rx)
    # Walk away from the Tx-Rx line along its perpendicular bisector.
    mid, along = 0.5 * (tx[:2] + rx[1, :2]), tx[:2] - rx[1, :2]
    away = np.array([along[1], -along[0]]) / np.linalg.norm(along)
    j = _pose(STAND, mid + np.linspace(0.6, 3.0, 5)[:, None] * away, times=np.arange(10) / 100)
    h = channel_response(j, scene, noise=False, static=False)
    assert h.shape == (5, 3, 114, 10) and h.dtype == np.complex64
    estimate = _delay_profile_peak(h[:, 0, :, 0])
    torso = j[:, 0, [0, 7, 8]].mean(1)
    geometric = np.linalg.norm(torso - tx, axis=-1) + np.linalg.norm(torso - rx[0], axis=-1)
    geometric = geometric / SPEED_OF_LIGHT
    assert np.all(np.diff(estimate) > 0)
    np.testing.assert_allclose(estimate, geometric, atol=1.5e-9)
    assert geometric[-1] - geometric[0] > 6e-9


def test_full_channel_is_static_part_plus_body_paths():
    scene = SCENES["E01"]
    packets = np.arange(10) / 100
    los, reflected = _static_channel(scene)
    unshadowed = los + reflected.sum(axis=0)
    # A person far outside the room is in no static path's Fresnel zone.
    j = _pose(MARCH, [[40.0, 40.0]], phase=0.0, times=packets)
    static = channel_response(j, scene, noise=False) - channel_response(
        j, scene, noise=False, static=False
    )
    np.testing.assert_allclose(
        static[0], np.repeat(unshadowed[..., None], 10, -1), atol=1e-5 * np.abs(unshadowed).max()
    )
    j = _pose(MARCH, [[3.0, 1.8], [4.0, 2.0]], phase=0.0, times=packets)
    body = channel_response(j, scene, noise=False, static=False)
    # Motion across packets changes the body paths; standing still hardly does.
    still = channel_response(
        _pose(STAND, [[3.0, 1.8]], phase=0.0, times=packets), scene, noise=False, static=False
    )

    def drift(h):
        return np.abs(np.diff(h, axis=-1)).mean() / np.abs(h).mean()

    assert drift(body) > 0.03 and drift(body) > 10 * drift(still)


def test_standing_on_a_reflected_path_fades_it():
    scene = SCENES["E01"]
    packets = np.arange(10) / 100
    los, reflected = _static_channel(scene)
    unshadowed = los + reflected.sum(axis=0)
    strongest = scene.reflector_array[np.argmax(np.abs(scene.reflector_array[:, 3]))]
    tx = np.asarray(scene.wifi_tx)
    on_leg = tx[:2] + 0.5 * (strongest[:2] - tx[:2])  # half-way from Tx to the reflector
    change = []
    for where in (on_leg, [3.0, 1.8]):
        j = _pose(STAND, [where], phase=0.0, times=packets)
        static = channel_response(j, scene, noise=False) - channel_response(
            j, scene, noise=False, static=False
        )
        change.append(np.abs(static[0, ..., 0] - unshadowed).mean() / np.abs(unshadowed).mean())
    # Blocking the strongest reflection changes the static channel by tens of percent; a
    # spot on no strong path changes it by a few.
    assert change[0] > 0.3 and change[0] > 4 * change[1]


def test_standing_in_the_line_of_sight_shadows_it():
    scene = SCENES["E01"]
    tx, rx = np.asarray(scene.wifi_tx), np.asarray(scene.wifi_rx)
    on_line = tx[:2] + 0.55 * (rx[1, :2] - tx[:2])
    j = _pose(STAND, [on_line, on_line + [0.0, -1.5]], times=np.arange(10) / 100)
    full = channel_response(j, scene, noise=False)
    body = channel_response(j, scene, noise=False, static=False)
    los_and_walls = np.abs(full - body).mean(axis=(1, 2, 3))
    assert los_and_walls[0] < 0.9 * los_and_walls[1]


def test_csi_change_with_position_far_exceeds_noise():
    scene = SCENES["E01"]
    rng = np.random.default_rng(0)
    positions = rng.uniform(scene.walk_min, scene.walk_max, (8, 2))
    j = _pose(STAND, positions, times=np.arange(10) / 100)
    first, second = render_wifi_csi(j, scene, rng), render_wifi_csi(j, scene, rng)
    assert first.shape == (8, 3, 114, 10) and first.dtype == np.float32
    assert 5.0 < first.mean() < 60.0 and first.min() >= 0.0

    def shape(a):  # per-packet gain removed, as a receiver's AGC is arbitrary
        return a / a.mean(axis=(1, 2), keepdims=True)

    noise = np.abs(shape(first) - shape(second)).mean()
    moved = np.abs(shape(first) - shape(np.roll(second, 1, axis=0))).mean()
    assert moved > 3 * noise
    # AGC: a standing person's packets differ in gain by a fraction of a dB.
    packet_gain_db = 20 * np.log10(first.mean(axis=(1, 2)))
    assert 0.1 < packet_gain_db.std(axis=1).mean() < 1.0
    with pytest.raises(ValueError, match="rng"):
        channel_response(j, scene)


# --------------------------------------------------------------------------- LiDAR


def _capsule_gaps(points, joints):
    """Axis points ``(P, C, 3)`` closest to each point and distances to each surface."""
    a, b, r = body_capsules(joints)
    ab = b - a
    t = np.clip(np.einsum("pci,ci->pc", points[:, None] - a, ab) / (ab * ab).sum(-1), 0, 1)
    axis = a + t[..., None] * ab
    return axis, np.linalg.norm(points[:, None] - axis, axis=-1) - r


def _nearest_part(points, joints):
    return np.abs(_capsule_gaps(points, joints)[1]).argmin(1)


def _nearest_axis_point(points, joints):
    """Closest point on the nearest capsule axis and its distance to the capsule surface."""
    axis, gap = _capsule_gaps(points, joints)
    best, rows = _nearest_part(points, joints), np.arange(len(points))
    return axis[rows, best], gap[rows, best]


def test_lidar_points_lie_on_the_sensor_facing_side_of_the_person():
    scene = SCENES["E02"]
    positions = [_facing(scene, d, lat) for d, lat in ((2.0, 0.3), (3.0, -0.5), (4.0, 0.0))]
    for heading in (0.0, 1.0, 3.0):
        j = _pose(MARCH, positions, heading=heading)[:, 0]
        points, mask = render_lidar(j, scene, 512, np.random.default_rng(1), clutter=False)
        sensor = np.asarray(scene.lidar_pos)
        for i in range(len(j)):
            p = points[i][mask[i]].astype(float)
            centroid = p[:, :2].mean(0)
            assert np.linalg.norm(centroid - j[i, 0, :2]) < 0.5
            axis, gap = _nearest_axis_point(p, j[i])
            assert np.quantile(np.abs(gap), 0.95) < 0.05  # on the capsule surfaces
            outward, view = p - axis, sensor - axis
            cos = np.einsum("pi,pi->p", outward, view) / (
                np.linalg.norm(outward, axis=1) * np.linalg.norm(view, axis=1)
            )
            # Silhouette edges graze (cos ~ 0, range noise tips a few over); none face away.
            assert np.mean(cos > -0.3) > 0.97 and np.median(cos) > 0.5
            # Nearer than the body's core: the far side is not seen.
            rng_pts = np.linalg.norm(p - sensor, axis=1)
            assert np.median(rng_pts) < np.linalg.norm(j[i, [0, 7, 8]].mean(0) - sensor)


def test_lidar_torso_hides_the_far_arm():
    scene = SCENES["E01"]
    # Side-on: the person faces +y, so the left side faces the rig and the right arm is
    # behind the torso.
    j = _pose(STAND, [_facing(scene, 2.5)] * 10, heading=np.pi / 2)[:, 0]
    points, mask = render_lidar(j, scene, 512, np.random.default_rng(7), clutter=False)
    names = [c[0] for c in sensors.CAPSULES]
    far_arm = [names.index("right-upper-arm"), names.index("right-forearm")]
    near_arm = [names.index("left-upper-arm"), names.index("left-forearm")]
    on_far = on_near = 0
    for i in range(len(j)):
        part = _nearest_part(points[i][mask[i]].astype(float), j[i])
        on_far += np.isin(part, far_arm).sum()
        on_near += np.isin(part, near_arm).sum()
    assert on_near > 100 and on_far < 0.02 * on_near


def test_lidar_returns_fall_with_range_squared_and_scale_with_resolution():
    scene = SCENES["E04"]
    distances = np.array([1.8, 3.0, 4.5])
    j = _pose(STAND, [_facing(scene, d) for d in distances] * 8, heading=-np.pi / 2)[:, 0]
    counts = {}
    for budget in (64, 512):
        _, mask = render_lidar(j, scene, budget, np.random.default_rng(2), clutter=False)
        counts[budget] = mask.sum(1).reshape(8, 3).mean(0)
        assert counts[budget][0] > 0.97 * budget  # a near person fills the budget
    near, far = counts[512][1], counts[512][2]
    assert 1.7 < near / far < 2.8  # (4.5 / 3.0)^2 = 2.25
    assert counts[512][2] > 6 * counts[64][2]


def test_lidar_clutter_adds_background_beyond_the_person():
    scene = SCENES["E01"]
    j = _pose(STAND, [_facing(scene, 2.5)])[:, 0]
    points, mask = render_lidar(j, scene, 512, np.random.default_rng(3))
    p = points[0][mask[0]]
    dist = np.linalg.norm(p[:, :2] - j[0, 0, :2], axis=1)
    far = p[dist > 0.8]
    assert 10 < len(far) < 0.3 * len(p)
    size = np.asarray(scene.size)
    assert np.all((far > -0.1) & (far < size + 0.1))  # on the floor, walls, furniture


def test_lidar_clutter_is_aimed_from_the_returns_not_from_the_labels():
    # A person hidden behind the rig (outside the field of view) returns nothing: its
    # clutter spreads over the whole field of view instead of gathering around its bearing.
    scene = SCENES["E01"]
    behind = np.asarray(scene.lidar_pos[:2]) - [0.3, 0.0]
    j = _pose(STAND, [behind, _facing(scene, 2.5)])[:, 0]
    points, mask = render_lidar(j, scene, 512, np.random.default_rng(5))
    sensor = np.asarray(scene.lidar_pos)
    spread = []
    for i in range(2):
        rel = points[i][mask[i]] - sensor
        spread.append(np.ptp(np.arctan2(rel[:, 1], rel[:, 0])))
    assert spread[0] > 1.5 * 0.35 * 2  # most of the 120 degree field of view
    assert spread[1] < 0.35 * 2 + 0.1  # the detected person's window
    # The window is the circular mean of the returns' azimuths.
    pts = sensor + np.array([[[1.0, 0.1, 0.0], [1.0, -0.1, 0.0], [0.0, 5.0, 0.0]]])
    centre, half = detected_window(pts, np.array([[True, True, False]]), sensor, scene)
    assert centre[0] == pytest.approx(0.0, abs=1e-9) and half[0] == pytest.approx(0.35)


# --------------------------------------------------------------------------- mmWave


def _radial_velocity_toward(sensor, joints, speed):
    direction = sensor - joints
    return speed * direction / np.linalg.norm(direction, axis=-1, keepdims=True)


@pytest.mark.parametrize("speed", [1.0, -0.6])
def test_mmwave_doppler_is_the_radial_velocity(speed):
    scene = SCENES["E03"]
    j = _pose(STAND, [_facing(scene, 2.5), _facing(scene, 3.0, 0.4)])[:, 0]
    velocity = _radial_velocity_toward(np.asarray(scene.radar_pos), j, speed)
    points, mask = render_mmwave(j, velocity, scene, 64, np.random.default_rng(4), clutter=False)
    doppler = points[..., 3][mask]
    assert mask.sum() > 40
    np.testing.assert_allclose(np.median(doppler), speed, atol=0.08)
    assert np.all(np.sign(doppler) == np.sign(speed))


def test_mmwave_sees_moving_parts_not_a_still_person():
    scene = SCENES["E01"]
    rng = np.random.default_rng(5)
    positions = rng.uniform(scene.walk_min, scene.walk_max, (40, 2))
    stats = {}
    for action in (STAND, MARCH):
        j = animate(
            make_subject(1),
            np.full(40, action),
            rng.uniform(0, 2 * np.pi, 40),
            positions,
            np.full(40, np.pi),
            np.array([0.0, -0.005, 0.005]),
        )
        velocity = (j[:, 2] - j[:, 1]) / 0.01
        points, mask = render_mmwave(j[:, 0], velocity, scene, 64, rng, clutter=False)
        assert np.all(points[~mask] == 0.0) and points.shape == (40, 64, 5)
        stats[action] = (mask.sum(1).mean(), np.abs(points[..., 3][mask]).mean())
    assert stats[STAND][1] < 0.05 < 0.2 < stats[MARCH][1]
    assert stats[MARCH][0] > 2 * stats[STAND][0]


def test_mmwave_is_noisier_than_lidar_and_has_ghosts():
    scene = SCENES["E01"]
    j = _pose(MARCH, [_facing(scene, 2.5)] * 30, phase=0.0)[:, 0]
    velocity = _radial_velocity_toward(np.asarray(scene.radar_pos), j, 1.0)
    clean, mask = render_mmwave(j, velocity, scene, 64, np.random.default_rng(6), clutter=False)
    lidar, lmask = render_lidar(j, scene, 64, np.random.default_rng(6), clutter=False)
    gap_radar = np.abs(_nearest_axis_point(clean[mask][:, :3].astype(float), j[0])[1])
    gap_lidar = np.abs(_nearest_axis_point(lidar[lmask].astype(float), j[0])[1])
    assert np.median(gap_radar) > 2 * np.median(gap_lidar)
    noisy, nmask = render_mmwave(j, velocity, scene, 64, np.random.default_rng(6))
    size = np.asarray(scene.size)
    # Mirror images behind the walls or under the floor, well beyond position noise.
    outside = np.any((noisy[..., :3] < -0.3) | (noisy[..., :3] > size + 0.3), axis=-1) & nmask
    assert 0 < outside.sum() < 0.2 * nmask.sum()
    assert np.all(noisy[..., 4][nmask] >= 0.0)


# --------------------------------------------------------------------------- depth


def test_depth_is_a_z_buffered_body_silhouette():
    scene = SCENES["E01"]
    near, far = _facing(scene, 2.0), _facing(scene, 3.5)
    j = _pose(STAND, [near, far], heading=np.pi)[:, 0]
    depth = render_depth(j, scene, (48, 64))
    assert depth.shape == (2, 48, 64) and depth.dtype == np.float32
    hits = depth > 0
    assert hits[0].sum() > 2 * hits[1].sum() > 40
    forward = np.array([np.cos(scene.depth_pitch), 0.0, np.sin(scene.depth_pitch)])
    for i in range(2):
        core = (j[i, [0, 7, 8]].mean(0) - np.asarray(scene.depth_pos)) @ forward
        front = depth[i][hits[i]]
        # Visible surfaces are in front of the body's core, within a body depth of it.
        assert core - 0.4 < np.median(front) < core
        assert front.min() > core - 0.8
