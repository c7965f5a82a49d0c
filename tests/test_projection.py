"""Range-image kernels against a slow, obviously correct reference (plain Python loops)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.projection import (
    CHANNELS,
    back_project,
    estimate_elevation_table,
    project_scan,
    ring_problem,
    rings_from_scan_order,
    scan_rings,
)
from dynmap.sensors import HDL32E, HDL64E, SensorModel

SMALL = SensorModel("small", (10.0, 6.0, 3.0, 1.0, -1.0, -4.0, -8.0, -12.0), cols=32)


def reference_projection(points, intensity, sensor, ring=None, origin=(0.0, 0.0, 0.0),
                         margin_deg=5.0):
    """Plain-Python projection: the definitions of METHOD.md §1 written out."""
    rows, cols = sensor.shape
    bounds = [math.radians(b) for b in np.degrees(sensor.row_boundaries_rad())]
    margin = math.radians(margin_deg)
    pix_points = {}
    point_pixel = []
    for i, (x, y, z) in enumerate(np.asarray(points, dtype=np.float64)):
        x, y, z = x - origin[0], y - origin[1], z - origin[2]
        r = math.sqrt(x * x + y * y + z * z)
        if r == 0:
            point_pixel.append(-1)
            continue
        if ring is not None:
            row = int(ring[i])
        else:
            el = math.atan2(z, math.hypot(x, y))
            row = None
            for k in range(rows):
                if bounds[k] > el >= bounds[k + 1]:
                    row = k
            if el >= bounds[0] and el - bounds[0] <= margin:
                row = 0
            if el < bounds[rows] and bounds[rows] - el <= margin:
                row = rows - 1
            if math.hypot(x, y) == 0:
                row = None
            if row is None:
                point_pixel.append(-1)
                continue
        col = math.floor((0.5 - math.atan2(y, x) / (2 * math.pi)) * cols) % cols
        p = row * cols + col
        point_pixel.append(p)
        pix_points.setdefault(p, []).append((i, r, float(intensity[i]), z, (x, y, z)))
    rng = np.zeros((rows, cols))
    inten = np.zeros((rows, cols))
    height = np.zeros((rows, cols))
    xyz = np.zeros((rows, cols, 3))
    pixel_point = -np.ones((rows, cols), dtype=np.int64)
    for p, lst in pix_points.items():
        row, col = divmod(p, cols)
        best = min(lst, key=lambda t: (t[1], t[0]))  # smallest range, first point on ties
        rng[row, col] = best[1]
        pixel_point[row, col] = best[0]
        xyz[row, col] = best[4]
        inten[row, col] = sum(t[2] for t in lst) / len(lst)
        height[row, col] = sum(t[3] for t in lst) / len(lst)
    valid = pixel_point >= 0
    rdiff = np.zeros((rows, cols))
    for row in range(rows):
        for col in range(cols):
            if not valid[row, col]:
                continue
            terms = []
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    if (dr, dc) == (0, 0) or not 0 <= row + dr < rows:
                        continue
                    rr, cc = row + dr, (col + dc) % cols
                    if valid[rr, cc]:
                        terms.append((rng[row, col] - rng[rr, cc]) ** 2)
            # eq. 8 is (1/7) Σ over 8 neighbours; with n valid: Σ · 7/(n-1) / 7
            rdiff[row, col] = sum(terms) / (len(terms) - 1) if len(terms) >= 2 else 0.0
    return dict(range=rng, intensity=inten, height=height, rangediff=rdiff, xyz=xyz,
                valid=valid, pixel_point=pixel_point, point_pixel=np.array(point_pixel))


def random_scan(rng, n, sensor, duplicates=0.3, origin_spread=0.0):
    el = np.radians(rng.uniform(sensor.elevations_deg[-1] - 1, sensor.elevations_deg[0] + 1, n))
    az = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.5, 60.0, n)
    # some points share directions (several points per pixel), with different ranges
    k = int(duplicates * n)
    if k:
        src = rng.integers(0, n, k)
        dst = rng.integers(0, n, k)
        el[dst], az[dst] = el[src], az[src]
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return pts.astype(np.float32), rng.uniform(0, 1, n).astype(np.float32)


def assert_matches(ri, ref, atol=1e-4):
    np.testing.assert_array_equal(ri.point_pixel, ref["point_pixel"])
    np.testing.assert_array_equal(ri.valid, ref["valid"])
    np.testing.assert_array_equal(ri.pixel_point, ref["pixel_point"])
    for name in ("range", "intensity", "height", "xyz"):
        np.testing.assert_allclose(getattr(ri, name), ref[name], atol=atol, rtol=1e-5)
    np.testing.assert_allclose(ri.rangediff, ref["rangediff"], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("seed", range(4))
def test_unordered_matches_reference(seed):
    rng = np.random.default_rng(seed)
    pts, inten = random_scan(rng, 600, SMALL)
    assert_matches(project_scan(pts, inten, SMALL), reference_projection(pts, inten, SMALL))


@pytest.mark.parametrize("seed", range(3))
def test_ordered_matches_reference(seed):
    rng = np.random.default_rng(100 + seed)
    pts, inten = random_scan(rng, 500, SMALL)
    ring = rng.integers(0, SMALL.rows, len(pts)).astype(np.int16)
    assert_matches(project_scan(pts, inten, SMALL, ring=ring),
                   reference_projection(pts, inten, SMALL, ring=ring))


def test_origin_shift_matches_reference():
    rng = np.random.default_rng(7)
    pts, inten = random_scan(rng, 500, SMALL)
    origin = (0.6, -0.7, 0.0)
    ri = project_scan(pts, inten, SMALL, origin=origin)
    assert_matches(ri, reference_projection(pts, inten, SMALL, origin=origin))
    # shifting the origin is the same as shifting the points the other way
    moved = project_scan(pts - np.float32(origin), inten, SMALL)
    np.testing.assert_array_equal(ri.point_pixel, moved.point_pixel)


def test_full_size_random_scan_matches_reference_on_a_sample():
    rng = np.random.default_rng(3)
    pts, inten = random_scan(rng, 3000, HDL64E, duplicates=0.0)
    assert_matches(project_scan(pts, inten, HDL64E), reference_projection(pts, inten, HDL64E))


def test_empty_scan():
    ri = project_scan(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), SMALL)
    assert ri.point_pixel.shape == (0,)
    assert not ri.valid.any()
    assert ri.fill_ratio == 0.0
    assert (ri.pixel_point == -1).all()
    assert back_project(ri.range, ri.point_pixel).shape == (0,)


def test_all_points_in_one_pixel():
    d = np.array([np.cos(0.02), np.sin(0.02) * 0, np.sin(0.02)])  # forward, 1.15° up
    r = np.array([5.0, 3.0, 3.0, 9.0])
    pts = (r[:, None] * d[None]).astype(np.float32)
    inten = np.array([0.1, 0.2, 0.3, 0.4], np.float32)
    ri = project_scan(pts, inten, SMALL)
    assert ri.valid.sum() == 1
    assert len(set(ri.point_pixel.tolist())) == 1
    p = ri.point_pixel[0]
    row, col = divmod(p, SMALL.cols)
    assert ri.range[row, col] == pytest.approx(3.0, rel=1e-6)
    assert ri.pixel_point[row, col] == 1  # ties keep the first closest point
    assert ri.intensity[row, col] == pytest.approx(0.25)
    assert ri.count[row, col] == 4
    assert ri.rangediff[row, col] == 0.0  # no valid neighbours


def test_azimuth_plus_minus_180_lands_in_column_zero_and_index_zero_is_a_pixel():
    # Top beam (10°), straight backwards: y = +0 and y = -0 both map to column 0 → pixel 0.
    el = math.radians(10.0)
    pts = np.array([[-math.cos(el), 0.0, math.sin(el)], [-math.cos(el), -0.0, math.sin(el)],
                    [-math.cos(el), -1e-7, math.sin(el)]], np.float32) * 4
    ri = project_scan(pts, np.ones(3, np.float32), SMALL)
    ref = reference_projection(pts, np.ones(3, np.float32), SMALL)
    np.testing.assert_array_equal(ri.point_pixel, ref["point_pixel"])
    assert ri.point_pixel[0] == 0 and ri.point_pixel[1] == 0
    assert ri.valid[0, 0]
    values = back_project(ri.range, ri.point_pixel)
    assert values[0] == pytest.approx(4.0, rel=1e-6)  # index 0 is not "empty"


def test_column_boundaries_are_exact():
    # Points a hair either side of every column boundary go to the columns np.arctan2 says.
    cols = SMALL.cols
    k = np.arange(cols + 1)
    phi = np.pi * (1 - 2 * k / cols)
    az = np.concatenate([phi + 1e-6, phi - 1e-6, phi])
    pts = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1).astype(np.float32) * 10
    ri = project_scan(pts, None, SMALL)
    p64 = pts.astype(np.float64)
    expect = np.floor((0.5 - np.arctan2(p64[:, 1], p64[:, 0]) / (2 * np.pi)) * cols) % cols
    np.testing.assert_array_equal(ri.point_pixel % cols, expect.astype(np.int64))


def test_points_at_the_field_of_view_edges():
    bounds = SMALL.row_boundaries_rad()
    margin = math.radians(5.0)
    eps = 1e-5
    el = np.array([bounds[0] + margin - eps, bounds[0] + margin + eps,
                   bounds[-1] - margin + eps, bounds[-1] - margin - eps,
                   bounds[1] + eps, bounds[1] - eps])
    pts = np.stack([np.cos(el), np.zeros_like(el), np.sin(el)], 1).astype(np.float32) * 7
    ri = project_scan(pts, None, SMALL)
    rows = np.where(ri.point_pixel >= 0, ri.point_pixel // SMALL.cols, -1)
    assert rows.tolist() == [0, -1, SMALL.rows - 1, -1, 0, 1]
    ref = reference_projection(pts, np.zeros(len(pts)), SMALL)
    np.testing.assert_array_equal(ri.point_pixel, ref["point_pixel"])


def test_point_at_origin_and_straight_up_are_left_out():
    pts = np.array([[0, 0, 0], [0, 0, 5], [3, 0, 0]], np.float32)
    ri = project_scan(pts, None, SMALL)
    assert ri.point_pixel[0] == -1 and ri.point_pixel[1] == -1 and ri.point_pixel[2] >= 0


def test_rangediff_full_neighbourhood_is_eq8_and_columns_wrap():
    sensor = SensorModel("tiny", (2.0, 0.0, -2.0), cols=8)
    img_r = np.arange(1, 25, dtype=np.float64).reshape(3, 8) + 2.0
    dirs = sensor.pixel_directions()
    pts = (dirs * img_r[..., None]).reshape(-1, 3).astype(np.float32)
    ri = project_scan(pts, None, sensor)
    assert ri.valid.all()
    # middle row, column 0: its left neighbours are in column 7 (wrap)
    r = ri.range.astype(np.float64)
    nbrs = [r[0, 7], r[0, 0], r[0, 1], r[1, 7], r[1, 1], r[2, 7], r[2, 0], r[2, 1]]
    expect = sum((r[1, 0] - v) ** 2 for v in nbrs) / 7.0
    assert ri.rangediff[1, 0] == pytest.approx(expect, rel=1e-5)
    # top row has 5 valid neighbours: Σ/(5-1)
    nb_top = [r[0, 7], r[0, 1], r[1, 7], r[1, 0], r[1, 1]]
    assert ri.rangediff[0, 0] == pytest.approx(
        sum((r[0, 0] - v) ** 2 for v in nb_top) / 4.0, rel=1e-5)


def test_channels_and_back_projection_shapes():
    rng = np.random.default_rng(0)
    pts, inten = random_scan(rng, 800, SMALL)
    ri = project_scan(pts, inten, SMALL)
    ch = ri.channels(CHANNELS)
    assert ch.shape == (len(CHANNELS), *SMALL.shape) and ch.dtype == np.float32
    assert (ch[:, ~ri.valid] == 0).all()
    vals = back_project(ch, ri.point_pixel, fill=-1.0)
    assert vals.shape == (len(CHANNELS), len(pts))
    inside = ri.point_pixel >= 0
    np.testing.assert_array_equal(vals[0, inside], ri.range.ravel()[ri.point_pixel[inside]])
    assert (vals[:, ~inside] == -1).all()
    with pytest.raises(ValueError, match="unknown channel"):
        ri.channel("colour")


def test_bad_input_is_rejected_before_numba():
    with pytest.raises(ValueError, match="non-finite"):
        project_scan(np.array([[np.nan, 0, 0]], np.float32), None, SMALL)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project_scan(np.zeros((4,), np.float32), None, SMALL)
    with pytest.raises(ValueError, match="intensity"):
        project_scan(np.ones((4, 3), np.float32), np.zeros(3, np.float32), SMALL)
    with pytest.raises(ValueError, match="ring"):
        project_scan(np.ones((4, 3), np.float32), None, SMALL, ring=np.zeros(2))


def _kitti_ordered_scan(sensor, per_ring=300, seed=0):
    rng = np.random.default_rng(seed)
    pts = []
    for el_deg in sensor.elevations_deg:
        # each beam sweeps from azimuth ~0 upwards through ±180° back to ~0, like KITTI
        az = np.sort(rng.uniform(0.001, 2 * np.pi - 0.001, per_ring))
        az = np.where(az > np.pi, az - 2 * np.pi, az)
        el = math.radians(el_deg)
        r = rng.uniform(3, 40, per_ring)
        pts.append(np.stack([r * math.cos(el) * np.cos(az), r * math.cos(el) * np.sin(az),
                             r * math.sin(el) * np.ones_like(az)], 1))
    return np.concatenate(pts).astype(np.float32), np.repeat(np.arange(sensor.rows), per_ring)


def test_rings_from_scan_order_recovers_beams():
    pts, truth = _kitti_ordered_scan(HDL64E, per_ring=200)
    ring = rings_from_scan_order(pts, HDL64E)
    np.testing.assert_array_equal(ring, truth)


def test_rings_from_scan_order_with_a_missing_beam():
    pts, truth = _kitti_ordered_scan(HDL64E, per_ring=200)
    keep = truth != 0  # the top beam saw nothing (open sky)
    ring = rings_from_scan_order(pts[keep], HDL64E)
    np.testing.assert_array_equal(ring, truth[keep])
    table = estimate_elevation_table(pts[keep], ring, 64)
    np.testing.assert_allclose(table[1:], HDL64E.elevations_deg[1:], atol=1e-3)


def test_ring_problem_flags_cropped_scans_and_accepts_full_ones():
    pts, truth = _kitti_ordered_scan(HDL64E, per_ring=200)
    assert ring_problem(pts, rings_from_scan_order(pts, HDL64E), HDL64E) is None
    front = np.abs(np.arctan2(pts[:, 1], pts[:, 0])) < np.radians(45)  # a camera crop
    ring = rings_from_scan_order(pts[front], HDL64E)
    assert len(np.unique(ring)) == 1  # the crop never wraps: one "beam"
    assert "cropped" in ring_problem(pts[front], ring, HDL64E)
    assert ring_problem(pts[front], truth[front], HDL64E) is None  # true beams pass
    shuffled = truth.copy()
    np.random.default_rng(0).shuffle(shuffled)
    assert "fall" in ring_problem(pts, shuffled, HDL64E)
    assert ring_problem(pts[:0], truth[:0], HDL64E) is None


def test_ring_problem_checks_each_row_against_the_sensor_table():
    """A 32-beam scan taken for an HDL-64E: its 32 beams pass the count and fall in order,
    but sit on rows whose elevations they do not have."""
    pts, truth = _kitti_ordered_scan(HDL32E, per_ring=200)
    assert ring_problem(pts, truth, HDL32E) is None
    ring = rings_from_scan_order(pts, HDL64E)
    assert len(np.unique(ring)) >= HDL64E.rows // 2
    assert "elevation table" in ring_problem(pts, ring, HDL64E)
    # a constant offset of the whole table (KITTI's unit sits ~0.8 deg up) is no problem
    lifted, truth64 = _kitti_ordered_scan(HDL64E, per_ring=200)
    r = np.linalg.norm(lifted, axis=1)
    el = np.arcsin(lifted[:, 2] / r) + np.radians(0.8)
    xy = np.cos(el) / np.cos(np.arcsin(lifted[:, 2] / r))
    lifted = np.stack([lifted[:, 0] * xy, lifted[:, 1] * xy, r * np.sin(el)], 1)
    assert ring_problem(lifted.astype(np.float32), truth64, HDL64E) is None


def test_scan_rings_verify_falls_back_to_none_and_takes_modes():
    pts, truth = _kitti_ordered_scan(HDL64E, per_ring=200)
    front = np.abs(np.arctan2(pts[:, 1], pts[:, 0])) < np.radians(45)
    assert scan_rings(pts[front], HDL64E, ordered=True) is not None  # trusted: one row
    assert scan_rings(pts[front], HDL64E, ordered=True, verify=True) is None
    assert scan_rings(pts[front], HDL64E, ordered="auto") is None
    np.testing.assert_array_equal(scan_rings(pts, HDL64E, ordered="auto"), truth)
    assert scan_rings(pts, HDL64E, ordered="no") is None
    with pytest.raises(ValueError, match="auto, yes or no"):
        scan_rings(pts, HDL64E, ordered="maybe")


def test_ring_problem_on_real_full_and_cropped_scans(shared_data):
    from dynmap.io.readers import open_dataset

    full = open_dataset(shared_data / "kitti_object" / "training", "kitti-object")[0]
    assert ring_problem(full.points, rings_from_scan_order(full.points), HDL64E) is None
    az = np.degrees(np.arctan2(full.points[:, 1], full.points[:, 0]))
    crop = full.points[np.abs(az) < 40]  # cropped here, in the scan's own order
    assert ring_problem(crop, rings_from_scan_order(crop), HDL64E) is not None
    fov = open_dataset(shared_data / "kitti_object_fovcrop" / "training", "kitti-object")[0]
    assert ring_problem(fov.points, rings_from_scan_order(fov.points), HDL64E) is not None


def _plane_and_wall_scan():
    """A ground plane 1.73 m below the sensor and a wall at x = 12 m, cast on HDL-64E rays."""
    dirs = HDL64E.pixel_directions().reshape(-1, 3)
    pts = []
    kind = []
    for d in dirs:
        t_ground = -1.73 / d[2] if d[2] < -1e-6 else np.inf
        t_wall = 12.0 / d[0] if d[0] > 1e-6 else np.inf
        t = min(t_ground, t_wall)
        if np.isfinite(t) and t < 60:
            pts.append(d * t)
            kind.append(0 if t_ground < t_wall else 1)
    return np.array(pts, np.float32), np.array(kind)


def test_normals_of_a_plane_and_a_wall():
    from dynmap.projection import estimate_normals, point_normals

    pts, kind = _plane_and_wall_scan()
    ri = project_scan(pts, None, HDL64E)
    n = point_normals(ri, estimate_normals(ri))
    known = np.linalg.norm(n, axis=1) > 0
    assert known.mean() > 0.9
    # away from the wall's foot, ground normals point up and wall normals along x
    foot = np.abs(pts[:, 0] - 12.0) < 1.0
    ground = known & (kind == 0) & ~foot
    wall = known & (kind == 1) & (pts[:, 2] > -1.2)
    assert np.median(np.abs(n[ground, 2])) > 0.999
    assert np.median(np.abs(n[wall, 0])) > 0.999
    np.testing.assert_allclose(np.linalg.norm(n[known], axis=1), 1.0, atol=1e-5)
    # empty pixels have no normal
    assert not estimate_normals(ri)[~ri.valid].any()


def test_no_return_directions_skip_sampling_gaps_and_low_beams():
    from dynmap.projection import no_return_directions

    sensor = SensorModel("tiny", (4.0, 1.0, -2.0, -5.0), cols=16)
    dirs = sensor.pixel_directions()
    valid = np.ones(sensor.shape, bool)
    valid[0, 3:7] = False  # a run of 4 empty pixels on the top beam: sky
    valid[1, 9] = False  # a single missing firing: a sampling gap, not a no-return
    valid[2, 0:8] = False  # below the horizon: dark surface or the car, not nothing
    pts = (dirs[valid] * 10).astype(np.float32)
    ri = project_scan(pts, None, sensor)
    np.testing.assert_array_equal(ri.valid, valid)
    got = no_return_directions(ri)
    np.testing.assert_allclose(got, dirs[0, 3:7], atol=1e-12)


def test_ring_problem_does_not_depend_on_the_point_order():
    """Rows from a ring field come in any order; the per-row medians are taken on the rows
    sorted first, so points and rows permuted together give the verdict of the scan order."""
    order = np.random.default_rng(3).permutation
    pts, truth = _kitti_ordered_scan(HDL64E, per_ring=200)
    perm = order(len(pts))
    assert ring_problem(pts[perm], truth[perm], HDL64E) is None
    pts32, truth32 = _kitti_ordered_scan(HDL32E, per_ring=200)
    ring = rings_from_scan_order(pts32, HDL64E)
    perm = order(len(pts32))
    assert ring_problem(pts32[perm], ring[perm], HDL64E) == ring_problem(pts32, ring, HDL64E)
