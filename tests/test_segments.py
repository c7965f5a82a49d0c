"""Segment averaging (dynmap.segments): the union-find kernel against a breadth-first search
with β from atan2, the join rule against its geometry, the ground and the averaging on a
ray-cast scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.projection import project_scan
from dynmap.segments import (
    SegmentSmoothing,
    ground_pixels,
    ground_pixels_reference,
    join_test,
    pixel_segments,
    pixel_segments_reference,
    segment_extents,
    segment_extents_reference,
    segment_mean,
    smooth_probabilities,
)
from dynmap.sensors import HDL64E
from tiny_lidar import CAR, GROUND, MOUNT, WALL, Box, cast_scan, random_boxes


def _blocky_image(rng, h, w):
    """(h, w, 3) points on beams of a small image: ranges constant over random blocks (so
    there are surfaces and depth jumps), jittered; a random part of the pixels empty."""
    az = np.linspace(-0.4, 0.4, w)
    el = np.linspace(0.1, -0.2, h)
    blocks = rng.uniform(3.0, 30.0, (h // 2 + 1, w // 3 + 1))
    rng_img = np.kron(blocks, np.ones((2, 3)))[:h, :w] * rng.uniform(0.97, 1.03, (h, w))
    d = np.stack([np.cos(el)[:, None] * np.cos(az)[None], np.cos(el)[:, None] * np.sin(az)[None],
                  np.broadcast_to(np.sin(el)[:, None], (h, w))], -1)
    node = rng.random((h, w)) > 0.15
    return d * rng_img[..., None], node


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("wrap", [True, False])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_segments_equal_the_breadth_first_reference(seed, wrap, dtype):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 9)), int(rng.integers(1, 14))
    xyz, node = _blocky_image(rng, h, w)
    xyz = xyz.astype(dtype)  # a range image's are float32: computed in float64 all the same
    for angle in (2.0, 5.0, 10.0, 40.0):
        got = pixel_segments(xyz, node, angle, wrap)
        want = pixel_segments_reference(xyz, node, angle, wrap)
        np.testing.assert_array_equal(got, want)


def test_segment_edge_cases():
    xyz = np.zeros((0, 0, 3))
    assert pixel_segments(xyz, np.zeros((0, 0), bool), 5.0).shape == (0, 0)
    one = np.array([[[5.0, 0.0, 0.0]]])
    np.testing.assert_array_equal(pixel_segments(one, np.ones((1, 1), bool), 5.0), [[0]])
    np.testing.assert_array_equal(pixel_segments(one, np.zeros((1, 1), bool), 5.0), [[-1]])
    # two pixels of one wall seen head on: one segment; the seam joins only with wrap
    row = np.array([[[10.0, -0.2, 0.0], [10.0, 0.0, 0.0], [10.0, 0.2, 0.0]]])
    node = np.array([[True, False, True]])
    np.testing.assert_array_equal(pixel_segments(row, node, 5.0, wrap=True), [[0, -1, 0]])
    np.testing.assert_array_equal(pixel_segments(row, node, 5.0, wrap=False), [[0, -1, 1]])
    with pytest.raises(ValueError, match="non-finite"):
        pixel_segments(np.full((1, 1, 3), np.nan), np.ones((1, 1), bool), 5.0)
    # a non-finite pixel outside the mask is no concern
    nan_out = np.array([[[5.0, 0.0, 0.0], [np.nan, np.nan, np.nan]]])
    np.testing.assert_array_equal(pixel_segments(nan_out, np.array([[True, False]]), 5.0),
                                  [[0, -1]])
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        pixel_segments(np.zeros((2, 2)), np.ones((2, 2), bool), 5.0)
    with pytest.raises(ValueError, match="angle"):
        SegmentSmoothing(angle_deg=0.0)
    with pytest.raises(ValueError, match="ground"):
        SegmentSmoothing(ground_m=-0.1)


def test_join_rule_is_the_angle_beta():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a = rng.normal(size=3) * rng.uniform(1, 40)
        b = a / np.linalg.norm(a) * rng.uniform(1, 40) + rng.normal(size=3) * 0.3
        da, db = np.linalg.norm(a), np.linalg.norm(b)
        alpha = math.acos(np.clip(a @ b / (da * db), -1, 1))
        d1, d2 = max(da, db), min(da, db)
        beta = math.degrees(math.atan2(d2 * math.sin(alpha), d1 - d2 * math.cos(alpha)))
        angle = rng.uniform(1, 30)
        if abs(beta - angle) > 1e-6:
            assert join_test(a, b, angle) == (beta > angle)
    # a wall 10 m ahead, neighbouring beams 0.2° apart: joined; a point 5 m behind: not
    step = math.radians(0.2)
    a = np.array([10.0, 0.0, 0.0])
    b = np.array([10.0, 10.0 * math.tan(step), 0.0])
    assert join_test(a, b, 10.0)
    assert not join_test(a, b * 1.5, 10.0)


def test_segment_mean_against_a_loop():
    rng = np.random.default_rng(0)
    labels = rng.integers(-1, 6, (7, 9))
    p = rng.random((7, 9)).astype(np.float32)
    p[rng.random((7, 9)) < 0.2] = np.nan
    labels[0, 0], p[0, 0] = 6, np.nan  # a segment without any finite p keeps its NaN
    got = segment_mean(p, labels)
    want = p.copy()
    for s in range(labels.max() + 1):
        m = (labels == s) & np.isfinite(p)
        if m.any():
            want[m] = p[m].mean()
    np.testing.assert_allclose(got, want, rtol=1e-6, equal_nan=True)
    assert got.dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        segment_mean(p, labels[:, :3])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_segment_extents_equal_the_numpy_reference(seed, dtype):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 9)), int(rng.integers(1, 14))
    xyz, node = _blocky_image(rng, h, w)
    xyz = xyz.astype(dtype)
    labels = pixel_segments(xyz, node, 5.0)
    got = segment_extents(xyz, labels)
    want = segment_extents_reference(xyz, labels)
    assert got.shape == (labels.max() + 1, 2)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_segment_extent_edge_cases():
    # a single-pixel segment has no size; pixels outside every segment are ignored, NaN too
    xyz = np.array([[[3.0, 4.0, 1.0], [np.nan, np.nan, np.nan], [0.0, 0.0, -1.0]]])
    np.testing.assert_array_equal(segment_extents(xyz, np.array([[0, -1, 0]])), [[5.0, 2.0]])
    np.testing.assert_array_equal(segment_extents(xyz[:, :1], np.array([[0]])), [[0.0, 0.0]])
    assert segment_extents(xyz, np.full((1, 3), -1)).shape == (0, 2)
    assert segment_extents(np.zeros((0, 0, 3)), np.zeros((0, 0), int)).shape == (0, 2)
    with pytest.raises(ValueError, match="non-finite"):
        segment_extents(xyz, np.array([[0, 0, 0]]))
    with pytest.raises(ValueError, match=r"\(H, W\) segments"):
        segment_extents(xyz, np.zeros((2, 3), int))
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="max_length_m"):
            SegmentSmoothing(max_length_m=bad)
        with pytest.raises(ValueError, match="max_height_m"):
            SegmentSmoothing(max_height_m=bad)


def _scene():
    """A room, its ground, one car 8 m ahead (HDL-64E): points, classes, image."""
    car = Box(8.0, 0.0, 0.3, 4.2, 1.8, 1.5, CAR)
    pts, inten, cls = cast_scan([car], HDL64E, room=20.0, seed=1)
    image = project_scan(pts, inten, HDL64E)
    pixel_cls = np.full(image.shape, -1)
    pixel_cls[image.valid] = cls[image.pixel_point[image.valid]]
    return image, pixel_cls


def test_ground_car_and_wall_come_apart():
    image, pixel_cls = _scene()
    ground = ground_pixels(image, MOUNT, 0.1)
    on_ground = pixel_cls == GROUND
    assert ground[on_ground].mean() > 0.95
    above = image.xyz[..., 2] + MOUNT > 0.3
    assert not ground[(pixel_cls == WALL) & above].any()  # only a wall's foot
    assert ground[pixel_cls == CAR].mean() < 0.05
    labels = pixel_segments(image.xyz, image.valid & ~ground, 5.0)
    car = labels[(pixel_cls == CAR) & ~ground]
    main = np.bincount(car).argmax()
    # the car is one segment but for a few pixels of its roof, seen at a grazing angle …
    assert (car == main).mean() > 0.95
    assert not (labels[pixel_cls == WALL] == main).any()  # … that holds no wall


def test_smoothing_gives_the_car_one_p_and_keeps_ground_and_nan():
    image, pixel_cls = _scene()
    rng = np.random.default_rng(0)
    p = np.where(pixel_cls == CAR, rng.choice([0.2, 0.95], image.shape), 0.05)
    p = p.astype(np.float32)
    p[:, :100] = np.nan  # outside a window: no vote, stays NaN
    out = smooth_probabilities(p, image, MOUNT, SegmentSmoothing(5.0, 0.1))
    ground = ground_pixels(image, MOUNT, 0.1)
    labels = pixel_segments(image.xyz, image.valid & ~ground, 5.0)
    car_labels = labels[(pixel_cls == CAR) & ~ground]
    car = labels == np.bincount(car_labels).argmax()
    assert np.ptp(out[car]) < 1e-6 and 0.4 < out[car][0] < 0.8
    np.testing.assert_allclose(out[car][0], np.nanmean(p[car]), rtol=1e-5)
    np.testing.assert_array_equal(out[ground], p[ground])
    assert np.isnan(out[:, :100]).all()
    assert np.nanmax(np.abs(out[pixel_cls == WALL] - 0.05)) < 1e-6
    with pytest.raises(ValueError, match="does not match"):
        smooth_probabilities(p[:, :10], image, MOUNT)


@pytest.mark.parametrize("seed", range(4))
def test_ground_kernel_equals_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    pts, inten, _ = cast_scan(random_boxes(rng), HDL64E, room=rng.uniform(8, 40), seed=seed)
    pts = pts + rng.normal(0, 0.02, pts.shape).astype(np.float32)  # an uneven ground
    image = project_scan(pts, inten, HDL64E)
    for margin in (0.0, 0.1, 0.3):
        got = ground_pixels(image, MOUNT, margin)
        want = ground_pixels_reference(image, MOUNT, margin)
        # numpy's and the C library's atan2 / hypot may differ in the last bit, which moves
        # a pixel lying exactly on a grid cell's border into the next cell
        assert (got != want).sum() <= max(1, image.valid.sum() // 10_000)
    empty = project_scan(np.zeros((0, 3), np.float32), None, HDL64E)
    assert not ground_pixels(empty, MOUNT, 0.1).any()


def test_segments_larger_than_a_vehicle_keep_their_own_p():
    image, pixel_cls = _scene()
    rng = np.random.default_rng(1)
    # the room's walls (20 m across, some metres high) get scattered p, the car two values
    p = np.where(pixel_cls == CAR, rng.choice([0.2, 0.95], image.shape),
                 rng.uniform(0.0, 0.9, image.shape)).astype(np.float32)
    ground = ground_pixels(image, MOUNT, 0.1)
    labels = pixel_segments(image.xyz, image.valid & ~ground, 5.0)
    size = segment_extents(image.xyz, labels)
    car_label = np.bincount(labels[(pixel_cls == CAR) & ~ground]).argmax()
    wall_label = np.bincount(labels[(pixel_cls == WALL) & ~ground]).argmax()
    assert size[car_label, 0] < 4.2 + 1.8 + 0.5 and size[car_label, 1] < 1.6
    assert size[wall_label, 0] > 20.0
    plain = smooth_probabilities(p, image, MOUNT, SegmentSmoothing())
    capped = smooth_probabilities(p, image, MOUNT, SegmentSmoothing(max_length_m=10.0))
    car, wall = labels == car_label, labels == wall_label
    np.testing.assert_array_equal(capped[car], plain[car])  # the car is averaged as before
    assert np.ptp(plain[wall]) < 1e-6
    np.testing.assert_array_equal(capped[wall], p[wall])  # the wall keeps its pixels' p
    # every segment at most the limits is averaged, every larger one is not
    for cap in (SegmentSmoothing(max_length_m=8.0), SegmentSmoothing(max_height_m=1.0),
                SegmentSmoothing(max_length_m=8.0, max_height_m=1.0)):
        out = smooth_probabilities(p, image, MOUNT, cap)
        big = np.zeros(len(size), bool)
        if cap.max_length_m is not None:
            big |= size[:, 0] > cap.max_length_m
        if cap.max_height_m is not None:
            big |= size[:, 1] > cap.max_height_m
        kept = (labels >= 0) & big[np.maximum(labels, 0)]
        np.testing.assert_array_equal(out[kept], p[kept])
        np.testing.assert_array_equal(out[~kept], plain[~kept])
