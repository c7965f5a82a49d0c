"""kNN back-projection (dynmap.backprojection): the kernel against a plain-Python search on
random ray-cast scans with hidden points, the depth-jump test against shifted copies, the
edge cases, and what it is for (a point hidden behind a car's edge takes the wall's p)."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.backprojection import (
    KnnBackProjection,
    depth_jump_pixels,
    depth_jump_pixels_reference,
    knn_back_project,
    knn_back_project_reference,
    point_ranges,
)
from dynmap.projection import back_project, project_scan
from dynmap.sensors import HDL64E, VLP16
from tiny_lidar import CAR, WALL, Box, cast_scan, random_boxes


def _scan_with_hidden_points(rng, sensor=VLP16):
    """A ray-cast scan plus points pushed back along their own beams (hidden behind the
    pixel's nearer point) and points beyond the vertical field of view (no pixel)."""
    pts, inten, _ = cast_scan(random_boxes(rng), sensor, room=rng.uniform(8, 30),
                              seed=int(rng.integers(1 << 30)))
    pick = rng.choice(len(pts), len(pts) // 5, replace=False)
    behind = pts[pick] * rng.uniform(1.01, 1.4, (len(pick), 1)).astype(np.float32)
    above = np.array([[5.0, 0.0, 20.0], [-3.0, 1.0, -30.0]], np.float32)
    pts = np.concatenate([pts, behind, above])
    inten = np.concatenate([inten, inten[pick], np.zeros(2, np.float32)])
    return pts, inten


def _values(rng, image, nan_share=0.1):
    """(H, W) float32 p: blocks of one value (as after the segment averaging) plus noise,
    a share of NaN."""
    h, w = image.shape
    v = np.kron(rng.random((h // 4 + 1, w // 8 + 1)), np.ones((4, 8)))[:h, :w]
    v = np.where(rng.random((h, w)) < 0.3, rng.random((h, w)), v).astype(np.float32)
    v[rng.random((h, w)) < nan_share] = np.nan
    return v


SETTINGS = [KnnBackProjection(), KnnBackProjection(everywhere=True),
            KnnBackProjection(k=1, window=3, cutoff_m=0.5),
            KnnBackProjection(k=9, window=7, sigma=2.0, cutoff_m=2.0, everywhere=True),
            KnnBackProjection(k=3, window=1), KnnBackProjection(cutoff_m=0.0)]


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("settings", SETTINGS, ids=lambda s: f"k{s.k}w{s.window}"
                         f"c{s.cutoff_m}{'all' if s.everywhere else ''}")
def test_kernel_equals_the_plain_search(seed, settings):
    rng = np.random.default_rng(seed)
    pts, inten = _scan_with_hidden_points(rng)
    image = project_scan(pts, inten, VLP16)
    values = _values(rng, image)
    got = knn_back_project(values, image, pts, settings, fill=-1.0)
    want = knn_back_project_reference(values, image, pts, settings, fill=-1.0)
    # same float32 arithmetic and candidate order; only the final mean's summation order may
    # differ (float64 sums of ≤ k float32 values, rounded to float32)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7, equal_nan=True)
    assert (got[image.point_pixel < 0] == -1.0).all()
    assert got.dtype == np.float32 and got.shape == (len(pts),)


def test_defaults_search_only_hidden_points_and_depth_jumps():
    rng = np.random.default_rng(7)
    pts, inten = _scan_with_hidden_points(rng)
    image = project_scan(pts, inten, VLP16)
    values = _values(rng, image, nan_share=0.0)
    got = knn_back_project(values, image, pts)
    own = back_project(values, image.point_pixel, fill=0.0)
    pix = np.maximum(image.point_pixel, 0)
    representative = image.pixel_point.reshape(-1)[pix] == np.arange(len(pts))
    calm = representative & ~depth_jump_pixels(image.range, 1.0).reshape(-1)[pix]
    calm &= image.point_pixel >= 0
    np.testing.assert_array_equal(got[calm], own[calm])
    searched = ~calm & (image.point_pixel >= 0)
    assert searched.any() and not np.array_equal(got[searched], own[searched])
    everywhere = knn_back_project(values, image, pts, KnnBackProjection(everywhere=True))
    np.testing.assert_array_equal(everywhere[searched], got[searched])


@pytest.mark.parametrize("seed", range(4))
def test_depth_jumps_equal_the_shifted_copies(seed):
    rng = np.random.default_rng(seed)
    r = rng.uniform(1.0, 40.0, (16, 64)).astype(np.float32)
    r[rng.random(r.shape) < 0.2] = 0.0
    r[:, :8] = 5.0 + rng.uniform(-0.2, 0.2, (16, 8)).astype(np.float32)  # a smooth patch
    r[:, -1] = 30.0  # a jump across the seam
    for cutoff in (0.0, 0.5, 1.0, 5.0):
        np.testing.assert_array_equal(depth_jump_pixels(r, cutoff),
                                      depth_jump_pixels_reference(r, cutoff))
    jumps = depth_jump_pixels(r, 1.0)
    assert jumps[:, 0][r[:, 0] > 0].all()  # column 0 sees the far column W-1
    assert not jumps[r == 0].any()
    assert not depth_jump_pixels(np.full((4, 8), 7.0, np.float32), 0.1).any()


def test_a_point_hidden_behind_a_car_edge_takes_the_walls_p():
    car = Box(8.0, 0.0, 0.3, 4.2, 1.8, 1.5, CAR)
    pts, inten, cls = cast_scan([car], HDL64E, room=20.0, seed=1)
    image = project_scan(pts, inten, HDL64E)
    h, w = image.shape
    pixel_cls = np.full(image.shape, -1)
    pixel_cls[image.valid] = cls[image.pixel_point[image.valid]]
    # a car pixel with a wall pixel to its left or right: the car's edge
    r, c = next((r, c) for r, c in zip(*np.nonzero(pixel_cls == CAR), strict=True)
                if WALL in (pixel_cls[r, (c - 1) % w], pixel_cls[r, (c + 1) % w]))
    wall_c = (c - 1) % w if pixel_cls[r, (c - 1) % w] == WALL else (c + 1) % w
    beam = image.xyz[r, c] / image.range[r, c]
    hidden = (beam * image.range[r, wall_c]).astype(np.float32)[None]  # behind the car
    pts2 = np.concatenate([pts, hidden])
    image2 = project_scan(pts2, np.concatenate([inten, [0.1]]).astype(np.float32), HDL64E)
    assert image2.point_pixel[-1] == r * w + c and image2.pixel_point[r, c] != len(pts)
    p = np.where(pixel_cls == CAR, 1.0, 0.0).astype(np.float32)
    assert back_project(p, image2.point_pixel)[-1] == 1.0  # its pixel says car
    assert knn_back_project(p, image2, pts2)[-1] == pytest.approx(0.0)  # its range: wall


def test_edge_cases():
    empty = project_scan(np.zeros((0, 3), np.float32), None, VLP16)
    assert knn_back_project(np.zeros(empty.shape, np.float32), empty,
                            np.zeros((0, 3), np.float32)).shape == (0,)
    rng = np.random.default_rng(3)
    pts, inten = _scan_with_hidden_points(rng)
    image = project_scan(pts, inten, VLP16)
    nan = np.full(image.shape, np.nan, np.float32)
    got = knn_back_project(nan, image, pts, fill=0.5)  # no pixel votes: its own (NaN)
    assert np.isnan(got[image.point_pixel >= 0]).all()
    assert (got[image.point_pixel < 0] == 0.5).all()
    ones = np.ones(image.shape, np.float32)  # a constant p stays that constant
    np.testing.assert_array_equal(
        knn_back_project(ones, image, pts, KnnBackProjection(everywhere=True))[
            image.point_pixel >= 0], 1.0)
    np.testing.assert_allclose(point_ranges(pts, image), np.linalg.norm(pts, axis=1),
                               rtol=1e-6)
    with pytest.raises(ValueError, match="do not match the image"):
        knn_back_project(np.zeros((3, 3), np.float32), image, pts)
    with pytest.raises(ValueError, match="points"):
        knn_back_project(ones, image, pts[:-1])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        knn_back_project(ones, image, pts[:, :2])
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="1 non-finite rows"):
        knn_back_project(ones, image, bad)
    for bad in (dict(k=0), dict(window=4), dict(window=0), dict(sigma=0.0),
                dict(cutoff_m=-1.0)):
        with pytest.raises(ValueError):
            KnnBackProjection(**bad)
