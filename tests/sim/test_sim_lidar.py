"""The LiDAR model: KITTI point order, beam bookkeeping, labels that agree with the boxes."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.classes import SEMANTICKITTI_MOVABLE, SEMANTICKITTI_MOVING_OF
from dynmap.sensors import HDL32E, HDL64E, OS1_128, VLP16, SensorModel
from dynmap.sim.calibration import KITTI_HDL64E_ELEVATIONS
from dynmap.sim.camera import boxes_to_sensor
from dynmap.sim.lidar import (
    PIXEL_BLOCKED,
    PIXEL_DROPOUT,
    PIXEL_NO_HIT,
    PIXEL_RETURN,
    LidarConfig,
    ego_blocked,
    intensity_model,
    kitti_column_order,
    simulate_scan,
)
from dynmap.sim.materials import material_id
from dynmap.sim.realism import columns_from_azimuth, rings_from_order
from dynmap.sim.scenes import build_scene

HDL64E_1024 = SensorModel("hdl64e-1024", HDL64E.elevations_deg, cols=1024)
MOVABLE = np.array(sorted(SEMANTICKITTI_MOVABLE))


@pytest.fixture(scope="module")
def lot():
    return build_scene("parking-lot", seed=0, duration=8.0)


@pytest.fixture(scope="module")
def street():
    return build_scene("street", seed=0, duration=8.0)


@pytest.fixture(scope="module")
def full_scan(lot):
    return simulate_scan(lot, 4.0, index=40, seed=0)  # full-size HDL-64E


def _check_kitti_order(scan, rows):
    ring = scan.ring.astype(np.int64)
    assert np.all(np.diff(ring) >= 0), "rings must come one after the other, top first"
    az = np.mod(np.arctan2(scan.points[:, 1], scan.points[:, 0]), 2 * np.pi)
    for r in np.unique(ring):
        a = az[ring == r]
        assert np.all(np.diff(a) > 0), f"ring {r}: azimuth must sweep 0 -> 360 deg"
    np.testing.assert_array_equal(rings_from_order(scan.points, rows), ring)


def test_full_scan_is_kitti_like(full_scan):
    s = full_scan
    assert 100_000 < s.num_points < 131_072
    assert s.points.dtype == np.float32 and s.intensity.dtype == np.float32
    assert s.ring.dtype == np.int16 and s.labels.dtype == np.uint16
    _check_kitti_order(s, 64)
    assert (s.pixel_state == PIXEL_RETURN).sum() == s.num_points
    # each point lies along its beam
    dirs = s.ray_directions()[s.ring, s.column]
    unit = s.points / np.linalg.norm(s.points, axis=1, keepdims=True)
    assert np.abs(unit - dirs).max() < 1e-5
    r = np.linalg.norm(s.points, axis=1)
    np.testing.assert_allclose(r, s.pixel_range[s.ring, s.column], rtol=1e-5)
    # the projection conventions find every point's beam: column from azimuth, row from
    # elevation (the row boundaries of a SensorModel with the simulated lasers' elevations,
    # KITTI's measured ones for the HDL-64E)
    np.testing.assert_array_equal(columns_from_azimuth(s.points, HDL64E.cols), s.column)
    el = np.arctan2(s.points[:, 2], np.hypot(s.points[:, 0], s.points[:, 1]))
    np.testing.assert_allclose(np.degrees(s.elevations), KITTI_HDL64E_ELEVATIONS)
    bounds = SensorModel("sim", tuple(np.degrees(s.elevations))).row_boundaries_rad()
    row = np.searchsorted(-bounds, -el) - 1
    np.testing.assert_array_equal(row, s.ring)
    assert r.min() >= HDL64E.min_range and r.max() <= HDL64E.max_range
    # intensities like KITTI's: 0..1 in steps of 0.01, some exact zeros
    assert s.intensity.min() >= 0 and s.intensity.max() <= 1
    assert np.allclose(s.intensity * 100, np.round(s.intensity * 100), atol=1e-3)
    assert 0.02 < (s.intensity == 0).mean() < 0.3


def test_beam_states_are_consistent(full_scan):
    s = full_scan
    st = s.pixel_state
    assert set(np.unique(st).tolist()) <= {0, 1, 2, 3, 4}
    assert (st == PIXEL_NO_HIT).any() and (st == PIXEL_DROPOUT).any()
    assert np.isnan(s.pixel_range[st != PIXEL_RETURN]).all()
    assert np.isfinite(s.pixel_range[st == PIXEL_RETURN]).all()
    no_hit = st == PIXEL_NO_HIT
    assert (s.true_range[no_hit] > HDL64E.max_range - 0.5).all()  # inf, or just beyond
    assert np.isfinite(s.true_range[st == PIXEL_DROPOUT]).all()
    blocked = ego_blocked(s.elevations, s.column_azimuth, LidarConfig().ego_mask)
    np.testing.assert_array_equal(blocked, st == PIXEL_BLOCKED)
    np.testing.assert_array_equal(s.max_range_mask(), no_hit | (st == PIXEL_DROPOUT))
    # no-hit beams point where nothing is within range: mostly up, towards the sky
    dirs = s.ray_directions()
    assert dirs[no_hit][:, 2].mean() > dirs[st == PIXEL_RETURN][:, 2].mean()


def _labels_agree_with_boxes(world, scan):
    boxes = boxes_to_sensor(world.boxes_at(scan.time), scan.pose)
    moving = world.moving_at(scan.time)
    pts = scan.points.astype(np.float64)
    movable = np.isin(scan.labels, MOVABLE)
    claimed = np.zeros(len(pts), dtype=bool)
    n_objects_seen = 0
    for k, a in enumerate(world.actors):
        cx, cy, cz, hx, hy, hz, c, s = boxes[k]
        d = pts[:, :2] - [cx, cy]
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        z = pts[:, 2] - (cz - hz)
        m = 0.08
        inner = (np.abs(u) < hx - m) & (np.abs(v) < hy - m) & (z > 0.12) & (z < 2 * hz - m)
        outer = (np.abs(u) < hx + 0.15) & (np.abs(v) < hy + 0.15) & (z > -0.15) & (
            z < 2 * hz + 0.15)
        assert movable[inner].all(), f"{a.name}: static points inside its box"
        assert (scan.instances[inner] == a.instance).all(), a.name
        own = scan.instances == a.instance
        assert outer[own].all(), f"{a.name}: its points lie outside its box"
        want = SEMANTICKITTI_MOVING_OF[a.model.sem] if moving[k] else a.model.sem
        assert (scan.labels[own] == want).all(), a.name
        claimed |= own
        n_objects_seen += bool(own.any())
    assert not (movable & ~claimed).any(), "movable points that belong to no object"
    assert n_objects_seen >= 5
    return n_objects_seen


def test_labels_agree_with_geometry_full_size(lot, full_scan):
    _labels_agree_with_boxes(lot, full_scan)


@pytest.mark.parametrize("t", [0.0, 5.0])
def test_labels_agree_with_geometry_street(street, t):
    scan = simulate_scan(street, t, index=int(t * 10), seed=1, sensor=HDL64E_1024)
    _labels_agree_with_boxes(street, scan)
    assert (scan.labels >= 252).any() and np.isin(scan.labels, [10]).any()
    far = np.linalg.norm(scan.points, axis=1) > 30.0
    assert (np.isin(scan.labels, MOVABLE) & far).sum() > 20  # objects beyond 30 m are seen


def test_same_seed_same_scan_other_seed_other_noise(lot):
    a = simulate_scan(lot, 1.0, index=10, seed=5, sensor=HDL64E_1024)
    b = simulate_scan(lot, 1.0, index=10, seed=5, sensor=HDL64E_1024)
    c = simulate_scan(lot, 1.0, index=10, seed=6, sensor=HDL64E_1024)
    for f in ("points", "intensity", "ring", "labels", "instances", "pixel_state"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("sensor", [VLP16, HDL32E, OS1_128])
def test_other_sensors(lot, sensor):
    small = SensorModel(sensor.name, sensor.elevations_deg, cols=512,
                        max_range=sensor.max_range)
    s = simulate_scan(lot, 2.0, index=20, seed=0, sensor=small)
    assert s.pixel_state.shape == (sensor.rows, 512)
    assert s.ring.max() < sensor.rows and s.num_points > 0.3 * sensor.rows * 512
    _check_kitti_order(s, sensor.rows)
    assert np.isin(s.labels, MOVABLE).any()


def test_range_noise_matches_the_configuration():
    demo = build_scene("demo", seed=0)
    cfg = LidarConfig(range_noise=0.05)
    s = simulate_scan(demo, 0.0, seed=2, sensor=HDL64E_1024, config=cfg)
    ok = (s.pixel_state == PIXEL_RETURN) & (s.pixel_labels == 40)  # asphalt: no roughness
    err = s.pixel_range[ok] - s.true_range[ok]
    assert abs(err.std() - 0.05) < 0.005 and abs(err.mean()) < 0.005


def test_intensity_model_trends():
    rng = np.random.default_rng(0)
    n = 20000
    mat = np.full(n, material_id("plaster"))
    near = intensity_model(np.full(n, 0.5), mat, np.full(n, 0.9), np.full(n, 10.0), rng)
    far = intensity_model(np.full(n, 0.5), mat, np.full(n, 0.9), np.full(n, 60.0), rng)
    dark = intensity_model(np.full(n, 0.1), mat, np.full(n, 0.9), np.full(n, 10.0), rng)
    assert near.mean() > dark.mean() and near.mean() > far.mean()
    assert (far == 0).mean() > (near == 0).mean()
    grazing = intensity_model(np.full(n, 0.3), np.full(n, material_id("asphalt")),
                              np.full(n, 0.05), np.full(n, 8.0), rng)
    assert 0.2 < grazing.mean() < 0.3  # the ground reads nearly the same at grazing incidence


def test_kitti_column_order():
    az8 = SensorModel("x", (0.0,), cols=8).azimuth_of_column(np.arange(8))
    # columns 3..0 look from just left of ahead round to the back, 7..4 from the back to ahead
    assert kitti_column_order(az8).tolist() == [3, 2, 1, 0, 7, 6, 5, 4]


def test_two_builds_of_a_street_give_the_same_scan():
    """Seeded end to end: two worlds built from the same seed (lazily built car meshes,
    leaf clusters, furniture, road wear, cached placements) give the same scan, bytes and
    labels; another seed gives another world."""
    a = simulate_scan(build_scene("street", seed=4, duration=3.0), 2.0, index=20, seed=4,
                      sensor=HDL64E_1024)
    world = build_scene("street", seed=4, duration=3.0)
    world.primitives_at(0.0)  # fill the caches first: the result must not depend on it
    b = simulate_scan(world, 2.0, index=20, seed=4, sensor=HDL64E_1024)
    for f in ("points", "intensity", "labels", "instances", "pixel_state", "pose"):
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), f
    c = simulate_scan(build_scene("street", seed=5, duration=3.0), 2.0, index=20, seed=4,
                      sensor=HDL64E_1024)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
