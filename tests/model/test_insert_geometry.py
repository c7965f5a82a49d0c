"""Kernels of object insertion against plain references: rays through boxes, triangle strips,
ray-mesh casting, beams of a scan, per-row medians, the ground grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.model.insert_geometry import (
    GroundGrid,
    _ground_fill_kernel,
    _ground_grid_kernel,
    box_contains,
    cast_triangles,
    cast_triangles_reference,
    footprint_samples,
    ground_fill_reference,
    ground_grid_reference,
    point_beams,
    point_beams_reference,
    ray_box,
    rectangles_overlap,
    row_medians,
    strip_triangles,
)
from dynmap.sensors import HDL64E, VLP16


def _unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- boxes


@pytest.mark.parametrize("seed", range(5))
def test_ray_box_entry_and_exit_bound_the_inside(seed):
    """Points just inside [t_in, t_out] are in the box, points just outside are not, and a
    ray reported as missing has no point of a fine sampling inside the box."""
    rng = np.random.default_rng(seed)
    center = tuple(rng.uniform(-10, 10, 2))
    z0 = rng.uniform(-2, 0)
    z1 = z0 + rng.uniform(0.5, 3)
    hl, hw, yaw = rng.uniform(0.3, 3), rng.uniform(0.3, 2), rng.uniform(-np.pi, np.pi)
    origin = np.array([0.0, 0.0, rng.uniform(-1, 1)])
    target = np.array([*center, (z0 + z1) / 2])
    dirs = _unit(target - origin + rng.normal(0, 3, (400, 3)))
    t_in, t_out = ray_box(origin, dirs, center, z0, z1, hl, hw, yaw)
    hit = (t_in <= t_out) & (t_out > 0)
    eps = 1e-6
    for i in np.nonzero(hit & (t_in > eps))[0]:
        inside = origin + dirs[i] * np.array([[t_in[i] + eps], [t_out[i] - eps]])
        outside = origin + dirs[i] * np.array([[t_in[i] - eps], [t_out[i] + eps]])
        if t_out[i] - t_in[i] > 4 * eps:
            assert box_contains(inside, center, z0, z1, hl, hw, yaw).all()
        assert not box_contains(outside, center, z0, z1, hl, hw, yaw).any()
    ts = np.linspace(0, 40, 4001)
    for i in np.nonzero(~hit)[0][:60]:
        samples = origin + dirs[i] * ts[:, None]
        assert not box_contains(samples, center, z0, z1, hl, hw, yaw).any()
    assert hit.any() and (~hit).any()


def test_ray_box_axis_parallel_rays():
    origin = np.zeros(3)
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0]])
    t_in, t_out = ray_box(origin, dirs, (5.0, 0.0), -1.0, 1.0, 1.0, 0.5, 0.0)
    assert t_in[0] == pytest.approx(4.0) and t_out[0] == pytest.approx(6.0)
    assert (t_in[1:3] > t_out[1:3]).all()  # parallel to a slab the origin is outside of
    assert t_out[3] < 0  # the box lies behind this ray


def test_box_contains_rotated():
    pts = np.array([[1.9, 0, 0], [2.1, 0, 0], [0, 0.9, 0], [0, 0, 1.1], [0, 0, -0.1]])
    inside = box_contains(pts, (0.0, 0.0), 0.0, 1.0, 2.0, 1.0, 0.0)
    assert inside.tolist() == [True, False, True, False, False]
    rot = box_contains(pts[:, [1, 0, 2]] * [-1, 1, 1], (0.0, 0.0), 0.0, 1.0, 2.0, 1.0,
                       np.pi / 2)
    assert rot.tolist() == inside.tolist()


def _clip_area(a, b):
    """Area of the intersection of two convex counter-clockwise polygons (Sutherland–Hodgman)."""
    poly = [tuple(p) for p in a]
    for k in range(len(b)):
        p1, p2 = b[k], b[(k + 1) % len(b)]
        def side(q, p1=p1, p2=p2):
            return (p2[0] - p1[0]) * (q[1] - p1[1]) - (p2[1] - p1[1]) * (q[0] - p1[0])
        out = []
        for i in range(len(poly)):
            cur, prev = poly[i], poly[i - 1]
            if side(cur) >= 0:
                if side(prev) < 0:
                    out.append(_cross(prev, cur, p1, p2))
                out.append(cur)
            elif side(prev) >= 0:
                out.append(_cross(prev, cur, p1, p2))
        poly = out
        if not poly:
            return 0.0
    x, y = np.array(poly).T
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


def _cross(p, q, a, b):
    p, q, a, b = map(np.asarray, (p, q, a, b))
    d1, d2 = q - p, b - a
    t = ((a[0] - p[0]) * d2[1] - (a[1] - p[1]) * d2[0]) / (d1[0] * d2[1] - d1[1] * d2[0])
    return tuple(p + t * d1)


def _rect(rng):
    c, s = np.cos(a := rng.uniform(-np.pi, np.pi)), np.sin(a)
    hl, hw = rng.uniform(0.2, 3, 2)
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + rng.uniform(-4, 4, 2)


def test_rectangles_overlap_matches_clipped_area():
    rng = np.random.default_rng(0)
    both = set()
    for _ in range(400):
        a, b = _rect(rng), _rect(rng)
        area = _clip_area(a, b)
        if 1e-9 < area or area == 0.0:  # leave out numerically touching pairs
            assert rectangles_overlap(a, b) == (area > 0)
            both.add(area > 0)
    assert both == {True, False}


# ----------------------------------------------------------------------------- strips


def test_strip_triangles_regular_grid():
    rows = np.repeat(np.arange(4), 6)
    az = np.tile(np.radians(np.arange(6) * 0.2), 4)
    tris = strip_triangles(rows, az, np.full(24, 10.0))
    assert tris.shape == (2 * 3 * 5, 3)  # two per grid square
    assert len({tuple(sorted(t)) for t in tris.tolist()}) == len(tris)
    for t in tris:
        r = rows[t]
        assert r.max() - r.min() == 1 and np.ptp(az[t]) <= math.radians(0.2) + 1e-12


def test_strip_triangles_leave_jumps_and_gaps_open():
    rows = np.repeat(np.arange(2), 6)
    az = np.tile(np.radians(np.arange(6) * 0.2), 2)
    rng_ = np.full(12, 10.0)
    rng_[[3, 9]] = 14.0  # a depth jump in column 3 (both rows)
    tris = strip_triangles(rows, az, rng_)
    assert not any({3, 9} & set(t) for t in tris.tolist())
    az_gap = az.copy()
    az_gap[[4, 5, 10, 11]] += math.radians(2.0)  # a gap wider than max_azimuth_gap
    tris = strip_triangles(rows, az_gap, np.full(12, 10.0))
    left, right = {0, 1, 2, 3, 6, 7, 8, 9}, {4, 5, 10, 11}
    assert all(set(t) <= left or set(t) <= right for t in tris.tolist())
    far_rows = np.repeat([0, 5], 6)  # rows too far apart: no strip
    assert len(strip_triangles(far_rows, az, np.full(12, 10.0))) == 0


def test_strip_triangles_edge_inputs():
    assert strip_triangles(np.zeros(0), np.zeros(0), np.zeros(0)).shape == (0, 3)
    assert strip_triangles(np.zeros(5), np.arange(5) * 1e-3, np.ones(5)).shape == (0, 3)
    with pytest.raises(ValueError, match="differ in length"):
        strip_triangles(np.zeros(3), np.zeros(2), np.zeros(3))


# ----------------------------------------------------------------------------- meshes


def _random_mesh(rng, n_tri, center, spread):
    """Small triangles around random points, like an object's surface patches."""
    base = np.repeat(center + rng.normal(0, spread, (n_tri, 3)), 3, axis=0)
    verts = base + rng.normal(0, 0.4, (n_tri * 3, 3))
    return verts, np.arange(n_tri * 3).reshape(-1, 3)


@pytest.mark.parametrize("seed", range(4))
def test_cast_triangles_matches_reference(seed):
    rng = np.random.default_rng(seed)
    center = np.array([rng.uniform(5, 30) * np.cos(a := rng.uniform(-np.pi, np.pi)),
                       rng.uniform(5, 30) * np.sin(a), rng.uniform(-1.5, 0.5)])
    verts, tris = _random_mesh(rng, 300, center, 1.0)
    origin = np.zeros(3)
    dirs = _unit(center + rng.normal(0, 1.5, (3000, 3)))
    got = cast_triangles(origin, dirs, verts, tris)
    ref = cast_triangles_reference(origin, dirs, verts, tris)
    hit = np.isfinite(ref[0])
    assert hit.sum() > 100 and (~hit).sum() > 100
    np.testing.assert_array_equal(np.isfinite(got[0]), hit)
    np.testing.assert_allclose(got[0][hit], ref[0][hit], rtol=1e-12)
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_allclose(got[2][hit], ref[2][hit], atol=1e-12)
    np.testing.assert_allclose(got[3][hit], ref[3][hit], atol=1e-12)


def test_cast_triangles_edge_cases():
    origin = np.zeros(3)
    # two triangles sharing the edge x = 10, y = 0 … 1 of a square facing the sensor
    verts = np.array([[10, -1, -1], [10, 1, -1], [10, 1, 1], [10, -1, 1],
                      [-5, -5, -2], [5, -5, -2], [0, 5, -2]], dtype=float)
    tris = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])  # and a wide ground triangle
    dirs = _unit(np.array([[1.0, 0.0, 0.0],      # through the shared diagonal
                           [1.0, 0.05, 0.08],    # the upper-left triangle
                           [1.0, 0.0, 0.5],      # above the square
                           [-1.0, 0.0, 0.0],     # away from it
                           [0.0, 1.0, 0.0],      # parallel to the ground triangle
                           [0.3, 0.2, -1.0]]))   # down onto the wide ground triangle
    for fn in (cast_triangles, cast_triangles_reference):
        t, tri, _, _ = fn(origin, dirs, verts, tris)
        assert t[0] == pytest.approx(10.0) and tri[0] in (0, 1)
        assert t[1] == pytest.approx(10.0 / dirs[1, 0], rel=1e-12) and tri[1] == 1
        assert np.isinf(t[2:5]).all() and (tri[2:5] == -1).all()
        assert tri[5] == 2 and t[5] == pytest.approx(2.0 / abs(dirs[5, 2]))
    empty = cast_triangles(origin, dirs, verts, np.zeros((0, 3), int))
    assert np.isinf(empty[0]).all() and (empty[1] == -1).all()
    assert cast_triangles(origin, np.zeros((0, 3)), verts, tris)[0].shape == (0,)
    with pytest.raises(ValueError, match="index vertices"):
        cast_triangles(origin, dirs, verts, np.array([[0, 1, 9]]))


# ----------------------------------------------------------------------------- beams


@pytest.mark.parametrize("ordered", [False, True])
def test_point_beams_matches_reference(ordered):
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 15, (5000, 3)).astype(np.float32)
    pts[:, 2] *= 0.1
    pts[0] = 0.0  # at the origin: no direction
    # row boundaries that points lie exactly on: the top, an inner and the bottom one
    near = HDL64E.row_boundaries_rad()[[0, 30, 64]]
    pts[1:4] = np.stack([12 * np.cos(near), np.zeros(3), 12 * np.sin(near)], 1)
    p64 = pts.astype(np.float64)
    el = np.arctan2(p64[:, 2], np.sqrt(p64[:, 0] ** 2 + p64[:, 1] ** 2))
    bounds = HDL64E.row_boundaries_rad().copy()
    bounds[0], bounds[30], bounds[64] = el[1], el[2], el[3]
    assert (np.diff(bounds) < 0).all()
    ring = rng.integers(-1, 66, len(pts)) if ordered else None
    got = point_beams(pts, ring, bounds, 2048)
    ref = point_beams_reference(pts, ring, bounds, 2048)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-13, atol=1e-15)
    assert got[3][0] == -1 and np.isinf(got[0][0])
    if not ordered:  # a row owns its upper boundary, not its lower one
        k = int(np.nonzero(bounds == el[2])[0][0])
        assert got[3][1] == 0 and got[3][2] == k and got[3][3] == -1
    assert (got[3] >= -1).all() and (got[3] < 64).all()


def test_row_medians_matches_numpy():
    rng = np.random.default_rng(2)
    vals = rng.normal(size=3000)
    rows = rng.integers(-2, 20, 3000)
    rows[rows == 7] = 3  # row 7 empty
    got = row_medians(vals, rows, 16)
    for r in range(16):
        sel = vals[rows == r]
        if len(sel):
            assert got[r] == np.median(sel)
        else:
            assert np.isnan(got[r])
    assert np.isnan(row_medians(np.zeros(0), np.zeros(0, int), 4)).all()


# ----------------------------------------------------------------------------- ground


def test_ground_grid_kernel_matches_reference():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-30, 30, (6000, 2))
    z = -1.73 + 0.02 * rng.normal(size=6000) + 0.01 * xy[:, 0]
    z[::37] += rng.uniform(0.3, 2.0, len(z[::37]))  # things on the ground
    z[::211] -= 1.0  # stray points below it
    pts = np.column_stack([xy, z]).astype(np.float32)
    args = (36, 20, 2.0, -1.73, math.tan(math.radians(6.0)), 0.15, 0.5)
    cells = np.empty(len(pts), np.int64)
    zl, gr = _ground_grid_kernel(pts, *args, cells)
    zl_ref, gr_ref = ground_grid_reference(pts, *args)
    np.testing.assert_array_equal(zl, zl_ref)
    np.testing.assert_array_equal(gr, gr_ref)
    assert np.isfinite(gr).mean() > 0.5
    # every point's cell, as GroundGrid.cells gives it (−1 beyond the grid)
    grid = GroundGrid(zl, gr, gr, 2.0)
    s, b, inside = grid.cells(pts[:, :2])
    np.testing.assert_array_equal(cells, np.where(inside, s * 20 + b, -1))
    zl2, _ = _ground_grid_kernel(pts, *args, np.empty(0, np.int64))  # cells not wanted
    np.testing.assert_array_equal(zl2, zl)


def test_ground_fill_matches_reference():
    rng = np.random.default_rng(4)
    obs = rng.normal(-1.7, 0.1, (50, 40))
    obs[rng.random(obs.shape) < 0.7] = np.nan
    obs[3] = np.nan  # an empty sector
    for gap, ext in ((0, 0), (3, 2), (10.5, 4.5), (100, 100)):
        np.testing.assert_allclose(_ground_fill_kernel(obs, gap, ext),
                                   ground_fill_reference(obs, gap, ext), rtol=1e-12)


def test_ground_grid_separates_ground_from_objects():
    """A flat ground with a car-sized block and a wall: ground cells at the ground's height,
    the block's cells not ground but filled in from around it, nothing behind the wall."""
    g = np.mgrid[-40:40:0.2, -40:40:0.2].reshape(2, -1).T
    ground = np.column_stack([g, np.full(len(g), -1.73)])
    keep = ~((np.abs(ground[:, 0] - 10) < 2.2) & (np.abs(ground[:, 1]) < 0.9))  # under the car
    keep &= ground[:, 1] < 20  # beyond the wall: no returns
    car = np.array([[x, y, z] for x in np.arange(7.8, 12.2, 0.1) for y in (-0.9, 0.9)
                    for z in np.arange(-1.4, -0.2, 0.1)]
                   + [[x, y, -0.25] for x in np.arange(7.8, 12.2, 0.1)
                      for y in np.arange(-0.85, 0.9, 0.1)])  # sides and roof
    wall = np.array([[x, 20.0, z] for x in np.arange(-40, 40, 0.1)
                     for z in np.arange(-1.73, 2, 0.1)])
    pts = np.concatenate([ground[keep], car, wall]).astype(np.float32)
    grid = GroundGrid.build(pts, 1.73)
    h = grid.height_at(np.array([[5.0, 5.0], [10.0, 0.0], [25.0, -3.0], [0.0, 30.0]]))
    assert h[0] == pytest.approx(-1.73, abs=1e-3)
    assert h[1] == pytest.approx(-1.73, abs=1e-3)  # under the car, from around it
    assert h[2] == pytest.approx(-1.73, abs=1e-3)
    assert np.isnan(h[3])  # 10 m behind the wall
    s, b, _ = grid.cells(np.array([[10.5, 0.0]]))
    assert np.isfinite(grid.zmin[s, b]).all()
    assert np.isnan(grid.observed[s, b]).all()  # the car's roof is no ground cell
    assert np.isnan(GroundGrid.build(np.zeros((0, 3), np.float32), 1.73).height).all()


def test_footprint_samples_cover_the_rectangle():
    s = footprint_samples((3.0, -1.0), 4.2, 1.8, 0.3)
    assert box_contains(np.column_stack([s, np.zeros(len(s))]), (3.0, -1.0), -1, 1, 2.1 + 1e-9,
                        0.9 + 1e-9, 0.3).all()
    gaps = np.linalg.norm(s[1:] - s[:-1], axis=1)
    assert gaps.min() > 0 and np.sort(gaps)[len(gaps) // 2] <= 0.5 + 1e-9
    assert len(s) == (int(np.ceil(4.2 / 0.5)) + 1) * (int(np.ceil(1.8 / 0.5)) + 1)


def test_vlp16_rows_from_elevation():
    el = np.radians(np.asarray(VLP16.elevations_deg))
    pts = np.stack([10 * np.cos(el), np.zeros(16), 10 * np.sin(el)], 1).astype(np.float32)
    rows = point_beams(pts, None, VLP16.row_boundaries_rad(), VLP16.cols)[3]
    np.testing.assert_array_equal(rows, np.arange(16))
