"""Per-laser intensity response, the ego vehicle's self-occlusion, their fits from whole
scans, and the sensor's tilt."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.sensors import HDL64E, SensorModel
from dynmap.sim.calibration import (
    KITTI_EGO_MASK,
    KITTI_HDL64E,
    EgoBlock,
    LaserCalibration,
    calibration_for,
)
from dynmap.sim.lidar import (
    LidarConfig,
    ego_blocked,
    intensity_model,
    simulate_scan,
    tilt_matrix,
)
from dynmap.sim.materials import material_id
from dynmap.sim.realism import (
    fit_block_gain,
    fit_ego_mask,
    fit_laser_response,
    ground_mask,
    laser_deviation,
    scan_statistics,
)
from dynmap.sim.scenes import build_scene


def test_apply_is_gain_times_value_plus_offset():
    rng = np.random.default_rng(0)
    cal = LaserCalibration(tuple(rng.uniform(0.5, 1.5, 8)), tuple(rng.uniform(-0.1, 0.1, 8)))
    x, ring = rng.uniform(0, 1, 500), rng.integers(0, 8, 500)
    want = [cal.gain[r] * v + cal.offset[r] for v, r in zip(x, ring, strict=True)]
    np.testing.assert_allclose(cal.apply(x, ring), want, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="ring"):
        cal.apply(x[:1], np.array([8]))
    with pytest.raises(ValueError, match="positive"):
        LaserCalibration((1.0, 0.0), (0.0, 0.0))


def test_from_fit_splits_the_block_gain_evenly():
    cal = LaserCalibration.from_fit(np.ones(64), np.zeros(64), block_gain=1.21)
    g = np.asarray(cal.gain)
    assert g[:32] == pytest.approx(np.full(32, 1.1), abs=1e-4)
    assert g[32:] == pytest.approx(np.full(32, 1 / 1.1), abs=1e-4)
    assert calibration_for(HDL64E) is KITTI_HDL64E
    assert calibration_for(SensorModel("x", HDL64E.elevations_deg, cols=512)) is None
    # KITTI's table: the upper block brighter, the dark lasers below the seam dark
    assert np.mean(KITTI_HDL64E.gain[:32]) > np.mean(KITTI_HDL64E.gain[32:])
    assert min(KITTI_HDL64E.offset[34:38]) < -0.15


def _histograms(values: np.ndarray, ring: np.ndarray, rows: int) -> np.ndarray:
    level = np.clip(np.round(values * 100), 0, 100).astype(np.int64)
    return np.bincount(ring * 101 + level, minlength=rows * 101).reshape(rows, 101)


def test_fit_recovers_known_gains_and_offsets():
    """Lasers that all see the same scene; two of them (with no odd laser among their
    neighbours) have their own response, the fit (no ridge) finds it. Tolerances: the 0.01
    histogram steps move a quantile by at most 0.005 over a lever arm of about 0.2 between
    the quantiles used, i.e. 0.025 in gain; 60,000 samples per laser add about 0.002."""
    rng = np.random.default_rng(1)
    rows, n = 16, 60_000
    gain, offset = np.ones(rows), np.zeros(rows)
    gain[3], offset[3] = 1.15, -0.06
    gain[11], offset[11] = 0.9, -0.12  # a dark laser: its lower quantiles clip at 0
    ring = np.repeat(np.arange(rows), n)
    x = np.clip(rng.normal(0.3, 0.1, rows * n), 0, 1)
    reported = np.clip(gain[ring] * x + offset[ring], 0, 1)
    fit_g, fit_o = fit_laser_response(_histograms(reported, ring, rows), block=16, half=3,
                                      shrink=0.0)
    for r in (3, 11, 7, 15):  # the two odd ones, and two whose neighbourhood is clean
        assert fit_g[r] == pytest.approx(gain[r], abs=0.03), r
        assert fit_o[r] == pytest.approx(offset[r], abs=0.01), r
    # with the ridge the gains shrink towards 1, the offsets still tell the dark laser
    g2, o2 = fit_laser_response(_histograms(reported, ring, rows), block=16, half=3)
    assert abs(g2[3] - 1) < abs(fit_g[3] - 1) and o2[11] < -0.08


def test_block_gain_from_the_ground_at_the_seam():
    rows = 12
    prof_counts = np.full(rows, 1000.0)
    mean = np.where(np.arange(rows) < 6, 0.36, 0.30)
    stats = {"ring_counts": prof_counts, "ring_intensity_sum": mean * 1000,
             "ring_zero_count": np.zeros(rows), "ground_ring_counts": prof_counts,
             "ground_ring_intensity_sum": mean * 1000}
    assert fit_block_gain(stats, np.ones(rows), np.zeros(rows), block=6,
                          width=3) == pytest.approx(1.2)
    # a dark laser's own response is taken out first
    gain, offset = np.ones(rows), np.zeros(rows)
    offset[7] = -0.15
    stats["ground_ring_intensity_sum"][7] = (0.30 - 0.15) * 1000
    assert fit_block_gain(stats, gain, offset, block=6, width=3) == pytest.approx(1.2)


def test_intensity_model_applies_each_lasers_response():
    rng = np.random.default_rng(2)
    n = 40_000
    mat = np.full(n, material_id("asphalt"))
    cal = LaserCalibration((1.0, 1.0), (0.0, -0.15))
    ring = np.repeat([0, 1], n // 2)
    v = intensity_model(np.full(n, 0.3), mat, np.full(n, 0.3), np.full(n, 8.0), rng,
                        ring=ring, response=cal)
    bright, dark = v[ring == 0], v[ring == 1]
    assert bright.mean() - dark.mean() == pytest.approx(0.15, abs=0.02)
    assert (dark == 0).mean() > 2 * (bright == 0).mean()  # clipped at 0: more zeros
    assert np.allclose(v * 100, np.round(v * 100), atol=1e-3) and v.min() >= 0


def test_ground_mask_finds_a_tilted_plane():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-30, 30, (20_000, 2))
    z = -1.7 + 0.01 * xy[:, 0] - 0.02 * xy[:, 1] + rng.normal(0, 0.02, len(xy))
    ground = np.column_stack([xy, z])
    walls = np.column_stack([rng.uniform(-30, 30, (3000, 2)), rng.uniform(-1.3, 3, 3000)])
    m = ground_mask(np.vstack([ground, walls]))
    assert m[:len(ground)].mean() > 0.99 and m[len(ground):].mean() < 0.05


@pytest.fixture(scope="module")
def street():
    return build_scene("street", seed=0, duration=2.0)


def test_simulated_lasers_show_the_calibrated_pattern(street):
    scans = [simulate_scan(street, t, index=int(t * 10), seed=0) for t in (0.0, 1.0)]
    st = [scan_statistics(s.points, s.intensity) for s in scans]
    pooled = {k: np.mean([s[k] for s in st], axis=0) for k in st[0]}
    dev = laser_deviation(pooled)
    # the laser-to-laser pattern follows the table's offsets (the scene is smooth in rings)
    assert np.corrcoef(dev[32:], np.asarray(KITTI_HDL64E.offset)[32:])[0, 1] > 0.8
    flat = [simulate_scan(street, 0.0, seed=0, config=LidarConfig(laser_response=None))]
    flat_dev = laser_deviation(scan_statistics(flat[0].points, flat[0].intensity))
    assert np.nanstd(flat_dev[32:]) < 0.3 * np.nanstd(dev[32:])
    with pytest.raises(ValueError, match="laser_response"):
        LidarConfig(laser_response="kitti")


def test_sensor_tilt_tips_the_ground_and_stays_in_the_pose(street):
    cfg = LidarConfig(tilt_deg=(1.0, -0.8), tilt_spread_deg=(0.0, 0.0), sway_deg=0.0)
    s = simulate_scan(street, 0.0, seed=0, config=cfg)
    p = s.points.astype(np.float64)
    g = np.isin(s.labels, [40, 44, 60]) & (np.hypot(p[:, 0], p[:, 1]) < 25)  # road surface
    a, b, _ = np.linalg.lstsq(np.column_stack([p[g, 0], p[g, 1], np.ones(g.sum())]), p[g, 2],
                              rcond=None)[0]
    # pitch 1 deg: the ground rises ahead; roll -0.8 deg (left side down): it rises left
    assert np.degrees(np.arctan(a)) == pytest.approx(1.0, abs=0.1)
    assert np.degrees(np.arctan(b)) == pytest.approx(0.8, abs=0.15)
    # in the scene frame (through the pose) the ground is level at z = 0
    w = s.world_points()
    assert np.abs(w[g, 2]).max() < 0.1 and np.median(np.abs(w[g, 2])) < 0.01
    R = tilt_matrix(0.3, -0.2)[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and (R @ [1, 0, 0])[2] < 0 and (R @ [0, 1, 0])[2] < 0
    # each recording its own tilt, the same for the same seed
    assert cfg.tilt_at(0.5, 1) == cfg.tilt_at(0.5, 1)
    d = LidarConfig()
    assert d.tilt_at(0.0, 1) != d.tilt_at(0.0, 2)


def test_ego_mask_fit_blocks_what_no_scan_saw():
    """A coverage map with a known hole: the fitted blocks, applied through the sensor
    model's beam directions, block exactly the hole's pixels (lone empty columns, gaps
    between firings, stay open)."""
    rows, cols = 8, 64
    el = np.linspace(-10.0, -24.0, rows)
    cover = np.ones((rows, cols))
    cover[5:, 10:20] = 0.0  # a mast seen by the lower three lasers
    cover[3:5, 40:46] = 0.0  # something seen by two lasers only
    cover[6, 30] = 0.0  # a lone empty column
    blocks = fit_ego_mask(cover, el, first_ring=2)
    model = SensorModel("x", tuple(el), cols=cols)
    mask = ego_blocked(model.elevations_rad, model.azimuth_of_column(np.arange(cols)),
                       tuple(EgoBlock(*b) for b in blocks))
    want = cover == 0.0
    want[6, 30] = False
    np.testing.assert_array_equal(mask, want)
    assert len(blocks) == 2  # each hole one block from laser to laser
    assert all(isinstance(b, EgoBlock) for b in KITTI_EGO_MASK) and len(KITTI_EGO_MASK) > 20
