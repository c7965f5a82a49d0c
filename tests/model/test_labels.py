"""Tests of the per-point and per-pixel training labels, synthetic and on real KITTI frames."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from scipy.spatial import Delaunay

from dynmap.classes import DYNAMIC, IGNORE, KITTI_MOVABLE_TYPES, SEMANTICKITTI_MOVABLE, STATIC
from dynmap.io.kitti import (
    KittiCalib,
    ObjectLabel,
    read_bin,
    read_object_calib,
    read_object_labels,
    read_semantic_label,
)
from dynmap.model.labels import kitti_point_labels, pixel_labels, semantickitti_point_labels

# velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd), no rectification
_TR = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
_P = np.array([[500.0, 0, 600, 0], [0, 500, 180, 0], [0, 0, 1, 0]])
CALIB = KittiCalib(P=np.stack([_P] * 4), R0_rect=np.eye(3), Tr_velo_to_cam=_TR)
SIZE = (1200, 360)


def _cam_to_velo(p_cam):
    p = np.asarray(p_cam, dtype=np.float64)
    return np.stack([p[:, 2], -p[:, 0], -p[:, 1]], axis=1).astype(np.float32)


def _obj(type_="Car", loc=(0.0, 1.0, 10.0), dims=(1.5, 1.6, 4.0), ry=0.0):
    return ObjectLabel(type=type_, truncated=0.0, occluded=0, alpha=0.0,
                       bbox=(0.0, 0.0, 1.0, 1.0), dimensions=dims, location=loc, rotation_y=ry)


def test_box_growth_is_horizontal_only():
    # box: bottom at cam y = 1.0, top at y = -0.5; length 4 along cam x, width 1.6 along z
    cam = [(2.19, 0.5, 10.0), (2.21, 0.5, 10.0), (-2.19, 0.5, 10.0),  # length 2 + 0.2
           (0.0, 0.5, 10.99), (0.0, 0.5, 11.01), (0.0, 0.5, 9.01),  # width 0.8 + 0.2
           (0.0, -0.49, 10.0), (0.0, -0.51, 10.0), (0.0, 0.99, 10.0), (0.0, 1.01, 10.0)]
    expected = [1, 0, 1, 1, 0, 1, 1, 0, 1, 0]
    labels = kitti_point_labels(_cam_to_velo(cam), [_obj()], CALIB, SIZE)
    assert labels.tolist() == expected
    assert labels.dtype == np.uint8
    ungrown = kitti_point_labels(_cam_to_velo(cam), [_obj()], CALIB, SIZE, grow=0.0)
    assert ungrown.tolist() == [0, 0, 0, 0, 0, 0, 1, 0, 1, 0]


def test_rotation_y_turns_the_length_towards_camera_z():
    ry = math.pi / 2  # length now along cam z
    cam = [(0.0, 0.5, 12.19), (0.0, 0.5, 12.21), (0.99, 0.5, 10.0), (1.01, 0.5, 10.0),
           (2.0, 0.5, 10.0)]
    labels = kitti_point_labels(_cam_to_velo(cam), [_obj(ry=ry)], CALIB, SIZE)
    assert labels.tolist() == [1, 0, 1, 0, 0]


def test_ignore_outside_image_and_behind_camera_overrides_dynamic():
    far_right = (20.0, 0.5, 10.0)  # u = 600 + 500 * 2 = 1600 > 1200
    behind = (0.0, 0.5, -10.0)
    obj_outside = _obj(loc=(20.0, 1.0, 10.0))
    labels = kitti_point_labels(_cam_to_velo([far_right, behind, (0.0, 0.5, 10.0)]),
                                [obj_outside, _obj()], CALIB, SIZE)
    assert labels.tolist() == [IGNORE, IGNORE, DYNAMIC]


def test_columns_region_labels_below_the_image_between_its_edges():
    # camera y down: v = 180 + 500 * y / z; the image ends at v = 360, i.e. y / z = 0.36
    below = (0.0, 4.0, 10.0)  # v = 380: below the image, between its left and right edges
    below_car = (0.5, 0.9, 2.2)  # v = 384.5: in the box's lower part, below the image
    beside = (20.0, 4.0, 10.0)  # right of the image and below it
    behind = (0.0, 4.0, -10.0)
    car = _obj(loc=(0.0, 1.0, 2.0), dims=(1.5, 1.6, 4.0))
    pts = _cam_to_velo([below, below_car, beside, behind])
    assert kitti_point_labels(pts, [car], CALIB, SIZE).tolist() == [IGNORE] * 4
    cols = kitti_point_labels(pts, [car], CALIB, SIZE, region="columns")
    assert cols.tolist() == [STATIC, DYNAMIC, IGNORE, IGNORE]
    with pytest.raises(ValueError, match="region"):
        kitti_point_labels(pts, [car], CALIB, SIZE, region="everything")


def test_uncertain_misc_boxes_and_dontcare_regions_can_be_ignored():
    misc = _obj(type_="Misc", loc=(5.0, 1.0, 10.0))
    car = _obj()
    # DontCare: only its 2D box counts (its 3D fields are -1 / -1000 in KITTI)
    dontcare = ObjectLabel(type="DontCare", truncated=-1, occluded=-1, alpha=-10,
                           bbox=(100.0, 100.0, 200.0, 200.0), dimensions=(-1.0, -1.0, -1.0),
                           location=(-1000.0, -1000.0, -1000.0), rotation_y=-10)
    cam = [(5.0, 0.5, 10.0),  # in the Misc box
           (-8.0, 0.0, 10.0),  # u = 200, v = 180: on the DontCare box's edge
           (-8.4, 0.0, 10.0),  # u = 180: inside it
           (-9.0, -3.0, 10.0),  # u = 150, v = 30: above it
           (0.0, 0.5, 10.0),  # in the car
           (-3.0, 0.5, 10.0)]  # plain static
    pts = _cam_to_velo(cam)
    objects = [misc, dontcare, car]
    assert kitti_point_labels(pts, objects, CALIB, SIZE).tolist() == [0, 0, 0, 0, 1, 0]
    got = kitti_point_labels(pts, objects, CALIB, SIZE, uncertain="ignore")
    assert got.tolist() == [IGNORE, IGNORE, IGNORE, STATIC, DYNAMIC, STATIC]
    with pytest.raises(ValueError, match="uncertain"):
        kitti_point_labels(pts, objects, CALIB, SIZE, uncertain="maybe")


def test_not_movable_types_stay_static_and_unknown_types_fail():
    pts = _cam_to_velo([(0.0, 0.5, 10.0)])
    for t in ("Misc", "DontCare"):
        assert kitti_point_labels(pts, [_obj(type_=t)], CALIB, SIZE).tolist() == [STATIC]
    for t in sorted(KITTI_MOVABLE_TYPES):
        assert kitti_point_labels(pts, [_obj(type_=t)], CALIB, SIZE).tolist() == [DYNAMIC]
    with pytest.raises(ValueError, match="unknown KITTI object type"):
        kitti_point_labels(pts, [_obj(type_="Bus")], CALIB, SIZE)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        kitti_point_labels(np.zeros((3, 4), np.float32), [], CALIB, SIZE)
    assert kitti_point_labels(np.zeros((0, 3), np.float32), [_obj()], CALIB, SIZE).size == 0


def _png_size(path):
    header = path.read_bytes()[:24]
    return struct.unpack(">II", header[16:24])


def _grown_corners_rect(o, grow):
    """The 8 corners of the grown box, KITTI devkit style (rectified camera frame)."""
    h, w, length = o.dimensions
    length, w = length + grow, w + grow
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    rot = np.array([[math.cos(o.rotation_y), 0, math.sin(o.rotation_y)], [0, 1, 0],
                    [-math.sin(o.rotation_y), 0, math.cos(o.rotation_y)]])
    return (rot @ np.stack([x, y, z])).T + np.array(o.location)


@pytest.mark.realdata
@pytest.mark.parametrize("frame", ["000000", "000001", "000002", "000003"])
def test_real_kitti_labels_match_convex_hull_of_box_corners(kitti_object_dir, frame):
    points, _, _ = read_bin(kitti_object_dir / "velodyne" / f"{frame}.bin")
    objects = read_object_labels(kitti_object_dir / "label_2" / f"{frame}.txt")
    calib = read_object_calib(kitti_object_dir / "calib" / f"{frame}.txt")
    size = _png_size(kitti_object_dir / "image_2" / f"{frame}.png")
    labels = kitti_point_labels(points, objects, calib, size)

    # independent: homogeneous matrices built by hand, corners taken back to the velodyne
    # frame, inside = inside the convex hull of the 8 corners
    r0 = np.eye(4)
    r0[:3, :3] = calib.R0_rect
    tr = np.vstack([calib.Tr_velo_to_cam, [0, 0, 0, 1]])
    rect_from_velo = r0 @ tr
    velo_from_rect = np.linalg.inv(rect_from_velo)
    hom = np.hstack([points.astype(np.float64), np.ones((len(points), 1))])
    dynamic = np.zeros(len(points), bool)
    for o in objects:
        if o.type not in KITTI_MOVABLE_TYPES:
            continue
        corners = _grown_corners_rect(o, 0.4)
        corners_velo = (velo_from_rect @ np.hstack([corners, np.ones((8, 1))]).T).T[:, :3]
        inside = Delaunay(corners_velo).find_simplex(points.astype(np.float64)) >= 0
        assert inside.sum() >= 9  # data README: every labelled box holds 9+ points
        dynamic |= inside
    img = (calib.P[2] @ rect_from_velo @ hom.T).T
    u, v, depth = img[:, 0] / img[:, 2], img[:, 1] / img[:, 2], img[:, 2]
    seen = (depth > 0) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])
    expected = np.where(seen, np.where(dynamic, DYNAMIC, STATIC), IGNORE)
    assert np.array_equal(labels, expected)
    assert (labels == DYNAMIC).sum() > 0 and (labels == STATIC).sum() > 1000
    # about a quarter of a 360° scan lies in the camera's view
    assert 0.1 < (labels != IGNORE).mean() < 0.35


def test_pixel_labels_against_loop_reference():
    rng = np.random.default_rng(0)
    point_labels = rng.integers(0, 3, size=50).astype(np.uint8)
    pp = rng.integers(-1, 50, size=(6, 9)).astype(np.int64)
    pp[0, 0], pp[0, 1] = 0, -1  # index 0 is a real point, -1 an empty pixel
    out = pixel_labels(point_labels, pp)
    for r in range(6):
        for c in range(9):
            ref = IGNORE if pp[r, c] == -1 else point_labels[pp[r, c]]
            assert out[r, c] == ref
    assert out[0, 0] == point_labels[0] and out[0, 1] == IGNORE
    assert out.dtype == np.uint8
    assert (pixel_labels(np.zeros(0, np.uint8), np.full((2, 3), -1)) == IGNORE).all()
    with pytest.raises(ValueError, match="indices"):
        pixel_labels(point_labels, np.full((2, 2), 50))
    with pytest.raises(ValueError, match="integer"):
        pixel_labels(point_labels, np.zeros((2, 2), np.float32))


def test_semantickitti_point_labels():
    classes = np.array([0, 1, 10, 40, 252, 70, 30], np.uint16)
    assert semantickitti_point_labels(classes).tolist() == [2, 2, 1, 0, 1, 0, 1]
    with pytest.raises(ValueError):
        semantickitti_point_labels(np.array([7], np.uint16))


@pytest.mark.realdata
def test_semantickitti_real_frame(semantickitti_seq):
    classes, _ = read_semantic_label(semantickitti_seq / "labels" / "000000.label")
    labels = semantickitti_point_labels(classes)
    assert (labels == DYNAMIC).sum() == np.isin(classes, list(SEMANTICKITTI_MOVABLE)).sum() > 0
    assert (labels == IGNORE).sum() == np.isin(classes, [0, 1]).sum()
