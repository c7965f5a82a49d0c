"""Realism: simulated scans against real KITTI HDL-64E scans (skipped without real data)."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.io.kitti import read_bin
from dynmap.sim.lidar import simulate_scan
from dynmap.sim.realism import (
    COMPARED,
    OBJECT_TYPES,
    agreement,
    derived_statistics,
    frames_object_intensities,
    ground_profile,
    hist_quantile,
    intensity_summary,
    labelled_object_intensities,
    laser_deviation,
    mean_statistics,
    reference_statistics,
    ring_profile,
    rings_from_order,
    scan_statistics,
)
from dynmap.sim.scenes import build_scene

TRAINING = "kitti_object_train/training/velodyne"
#: The real sources, as in benchmarks/sim_vs_real.py (each counts once in the reference).
SOURCES = (TRAINING, "kitti_object/training/velodyne", "semantickitti/sequences/00/velodyne")


def test_statistics_of_a_synthetic_full_scan():
    rows, cols = 4, 16
    el = np.radians([2.0, 0.0, -2.0, -4.0])
    az = np.pi * (1.0 - 2.0 * (np.arange(cols) + 0.5) / cols)  # column centres
    order = np.argsort(np.mod(az, 2 * np.pi))
    r = 12.0
    pts = np.array([[r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)]
                    for e in el for a in az[order]])
    inten = np.tile(np.linspace(0, 1, cols), rows)
    s = scan_statistics(pts, inten, rows=rows, cols=cols)
    assert s["points"] == rows * cols and s["fill_ratio"] == 1.0
    assert s["range_10_20"] == 1.0 and s["ring_counts"].tolist() == [cols] * rows
    np.testing.assert_array_equal(rings_from_order(pts, rows), np.repeat(np.arange(rows), cols))
    assert s["intensity_mean"] == pytest.approx(0.5) and s["intensity_zero"] == 1 / cols
    assert agreement({"a": 2.0}, {"a": 1.0}, ["a"])["a"] == 2.0
    assert agreement({"a": 0.5}, {"a": 1.0}, ["a"])["a"] == 2.0
    half = scan_statistics(pts[::2], inten[::2], rows=rows, cols=cols)
    assert half["fill_ratio"] == 0.5
    prof = ring_profile(s)
    assert prof["count"].tolist() == [cols] * rows
    np.testing.assert_allclose(prof["mean"], [inten[:cols].mean()] * rows)
    assert s["ring_intensity_hist"].sum(axis=1).tolist() == [cols] * rows


def test_ground_profile_and_pooling():
    rng = np.random.default_rng(0)
    r = rng.uniform(3.0, 50.0, 20_000)
    a = rng.uniform(-np.pi, np.pi, len(r))
    pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(len(r), -1.73)])
    order = np.argsort(np.mod(a, 2 * np.pi))  # one ring, in KITTI order
    inten = np.where(r > 30.0, 0.0, 0.3)
    s = scan_statistics(pts[order], inten[order], rows=1)
    g = ground_profile(s)
    assert g["count"].sum() == pytest.approx(np.sum((r >= 4) & (r < 50)), abs=len(r) * 0.03)
    far = (g["range"] > 31) & (g["range"] < 49)
    near = (g["range"] > 4) & (g["range"] < 29)
    assert (g["zero"][far] == 1).all() and (g["zero"][near] == 0).all()
    np.testing.assert_allclose(g["mean"][near], 0.3)
    d = derived_statistics(mean_statistics([s, s]), block=1, width=1)
    assert d["ground_zero_30_40"] == pytest.approx(1.0) and d["ground_4_11"] == pytest.approx(
        0.3)


def test_histogram_quantiles_match_numpy():
    rng = np.random.default_rng(1)
    v = np.round(np.clip(rng.gamma(3.0, 0.08, 50_000), 0, 1), 2)
    h = np.bincount(np.round(v * 100).astype(int), minlength=101)
    for q in (0.1, 0.5, 0.9):
        # within a bin the quantile is interpolated: at most one 0.01 step from numpy's
        assert hist_quantile(h, q) == pytest.approx(np.quantile(v, q), abs=0.01)
    assert np.isnan(hist_quantile(np.zeros(101), 0.5))


@pytest.mark.realdata
def test_simulated_scans_match_real_kitti_within_factor_1_5(shared_data):
    real = {}
    for sub in SOURCES:
        files = sorted((shared_data / sub).glob("*.bin"))
        if files:
            real[sub] = [scan_statistics(*read_bin(f)[:2]) for f in files]
    if not real:
        pytest.skip("no real scans found")
    ref = reference_statistics(real)
    for scene in ("parking-lot", "street"):
        world = build_scene(scene, seed=0, duration=20.0)
        sim = mean_statistics([scan_statistics(s.points, s.intensity) for s in
                               (simulate_scan(world, t, index=int(t * 10), seed=0)
                                for t in (2.0, 8.0, 14.0))])
        factors = agreement(sim, ref, COMPARED)
        bad = {k: round(v, 2) for k, v in factors.items() if v > 1.5}
        assert not bad, f"{scene}: statistics off by more than 1.5x: {bad}"


@pytest.mark.realdata
def test_simulated_lasers_match_the_real_training_scans(shared_data):
    """The sensor model was fitted on the training frames' whole-scan statistics: the
    simulated scans must show the same laser-to-laser pattern, the same step in the ground's
    intensity at the block seam, and zeros on the far ground as the real ones do."""
    files = sorted((shared_data / TRAINING).glob("*.bin"))
    if not files:
        pytest.skip("no real training scans found")
    real = mean_statistics([scan_statistics(*read_bin(f)[:2]) for f in files])
    world = build_scene("street", seed=0, duration=20.0)
    sim = mean_statistics([scan_statistics(s.points, s.intensity) for s in
                           (simulate_scan(world, t, index=int(t * 10), seed=0)
                            for t in (2.0, 12.0))])
    dr, ds = laser_deviation(real), laser_deviation(sim)
    for blk in (slice(0, 32), slice(32, 64)):
        assert np.corrcoef(dr[blk], ds[blk])[0, 1] > 0.8
    a, b = derived_statistics(real), derived_statistics(sim)
    assert b["seam_ratio"] == pytest.approx(a["seam_ratio"], rel=0.1)
    for key in ("ground_zero_30_40", "ground_zero_40_60", "ground_4_11", "ground_12_20"):
        assert agreement(b, a, [key])[key] < 1.5, key


def test_object_intensity_statistics():
    v = np.array([0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    s = intensity_summary(v)
    assert s["count"] == 10 and s["zero"] == 0.2
    assert s["median"] == pytest.approx(np.median(v)) and s["p90"] == pytest.approx(
        np.percentile(v, 90))
    assert np.isnan(intensity_summary(np.zeros(0))["median"])
    labels = np.array([10, 252, 30, 254, 31, 253, 40, 11], np.uint16)
    got = labelled_object_intensities(labels, np.arange(8, dtype=np.float32))
    assert {k: v.tolist() for k, v in got.items()} == {
        "car": [0, 1], "pedestrian": [2, 3], "cyclist": [4, 5]}


def _real_training_object_intensities(shared_data):
    from dynmap.io.readers import open_dataset

    readers = [open_dataset(shared_data / sub, "kitti-object")
               for sub in ("kitti_object_train/training", "kitti_object_fovcrop/training")
               if (shared_data / sub / "label_2").is_dir()]
    return frames_object_intensities(r[k] for r in readers for k in range(len(r)))


@pytest.mark.realdata
def test_simulated_people_and_cars_return_like_the_real_training_objects(shared_data):
    """The network leans on intensity (README, modality study): simulated people darker
    than real ones teach it that real people are static. The simulated pedestrians' and
    cars' intensities must match those inside the training frames' boxes."""
    real = _real_training_object_intensities(shared_data)
    if len(real["pedestrian"]) < 200:
        pytest.skip("no real training frames with pedestrians found")
    sim = {name: [] for name in OBJECT_TYPES}
    for scene, seed in (("street", 2), ("parking-lot", 0)):
        world = build_scene(scene, seed=seed, duration=20.0)
        for t in (2.0, 8.0, 14.0):
            s = simulate_scan(world, t, index=int(t * 10), seed=seed)
            for name, v in labelled_object_intensities(s.labels, s.intensity).items():
                sim[name].append(v)
    r = {k: intensity_summary(v) for k, v in real.items()}
    s = {k: intensity_summary(np.concatenate(v)) for k, v in sim.items()}
    assert s["pedestrian"]["count"] > 300
    for key, tol in (("median", 0.06), ("p90", 0.08), ("zero", 0.05)):
        assert abs(s["pedestrian"][key] - r["pedestrian"][key]) < tol, (key, s, r)
    for key, tol in (("median", 0.05), ("p90", 0.08), ("zero", 0.12)):
        assert abs(s["car"][key] - r["car"][key]) < tol, (key, s, r)
