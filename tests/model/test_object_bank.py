"""The bank of real objects: boxes from KITTI labels and instances, what is cut out."""

from __future__ import annotations

import math

import numpy as np
import pytest

import tiny_lidar
from dynmap.io.readers import open_dataset
from dynmap.model.labels import in_box, velo_to_rect
from dynmap.model.object_bank import (
    LabelledScan,
    ObjectBank,
    ObjectBox,
    build_object_bank,
    instance_boxes,
    kitti_boxes,
    labelled_scan_from_frame,
)
from dynmap.model.samples import point_labels
from dynmap.projection import scan_rings
from dynmap.sensors import HDL64E


def test_kitti_boxes_hold_the_points_the_label_boxes_hold():
    rng = np.random.default_rng(0)
    boxes = [tiny_lidar.Box(8.0, 3.0, 0.4, 4.2, 1.8, 1.5),
             tiny_lidar.Box(-6.0, -9.0, -2.0, 0.6, 0.6, 1.8, tiny_lidar.PERSON)]
    labels = [b.kitti_label() for b in boxes]
    got = kitti_boxes(labels, tiny_lidar.CALIB)
    assert [g.cls for g in got] == ["car", "pedestrian"]
    pts = rng.uniform([-12, -14, -2.0], [14, 8, 0.5], (300000, 3))
    rect = velo_to_rect(pts, tiny_lidar.CALIB)
    for lab, box, src in zip(labels, got, boxes, strict=True):
        want = in_box(rect, lab, grow=0.0)
        assert want.sum() > 50
        np.testing.assert_array_equal(box.contains(pts), want)
        assert box.center == pytest.approx((src.cx, src.cy))
        assert box.size == pytest.approx((src.length, src.width, src.height))


def test_kitti_boxes_skip_unbanked_types():
    lab = tiny_lidar.Box(8.0, 3.0, 0.4, 4.2, 1.8, 1.5).kitti_label()
    others = [type(lab)(**{**lab.__dict__, "type": t}) for t in ("DontCare", "Misc", "Tram")]
    assert kitti_boxes(others, tiny_lidar.CALIB) == ()


def test_instance_boxes_recover_a_rotated_box():
    length, width, yaw = 4.0, 1.6, 0.7
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, 41),
                       np.linspace(-width / 2, width / 2, 17))
    side = np.abs(np.abs(u) - length / 2) < 1e-9
    side |= np.abs(np.abs(v) - width / 2) < 1e-9
    u, v = u[side], v[side]
    z = np.linspace(-1.7, -0.3, 8)
    u, z2 = np.repeat(u, len(z)), np.tile(z, len(v))
    v = np.repeat(v, len(z))
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.column_stack([10 + c * u - s * v, 2 + s * u + c * v, z2])
    other = np.column_stack([pts[:, 0] - 30, pts[:, 1], pts[:, 2]])  # another instance
    allp = np.concatenate([pts, other, [[0.0, 0.0, 0.0]]])
    cls = np.concatenate([np.full(len(pts), 10), np.full(len(pts), 30), [40]])
    inst = np.concatenate([np.full(len(pts), 3), np.full(len(pts), 4), [0]])
    boxes = instance_boxes(allp, cls, inst)
    assert [b.cls for b in boxes] == ["car", "pedestrian"]
    b = boxes[0]
    assert b.center == pytest.approx((10.0, 2.0), abs=1e-9)
    assert b.size == pytest.approx((length, width, 1.4), abs=1e-9)
    assert math.isclose(math.cos(2 * (b.yaw - yaw)), 1.0, abs_tol=1e-12)  # yaw up to 180°
    assert b.base_z == pytest.approx(-1.7)


def _source_scan():
    car = tiny_lidar.Box(9.0, 4.0, 0.3, 4.2, 1.8, 1.5)
    pts, inten, cls = tiny_lidar.cast_scan([car], HDL64E, seed=1)
    ring = scan_rings(pts, HDL64E, ordered=True)
    labels = (cls == tiny_lidar.CAR).astype(np.uint8)
    box = ObjectBox("car", (car.cx, car.cy), -tiny_lidar.MOUNT, (4.2, 1.8, 1.5), car.yaw)
    return pts, inten, ring, labels, box


def test_bank_cuts_the_object_above_its_ground():
    pts, inten, ring, labels, box = _source_scan()
    bank = build_object_bank([LabelledScan(pts, inten, ring, labels, (box,), key="src")],
                             HDL64E)
    assert len(bank) == 1 and bank.classes() == {"car": 1}
    obj = bank.objects[0]
    assert obj.ground_z == pytest.approx(-tiny_lidar.MOUNT, abs=0.03)
    want = (labels == 1) & (pts[:, 2] >= obj.ground_z + 0.12)
    assert len(obj.points) == want.sum() > 200
    np.testing.assert_array_equal(np.sort(obj.points, axis=0), np.sort(pts[want], axis=0))
    assert obj.has_ring and set(obj.rows.tolist()) <= set(ring[want].tolist())
    assert len(obj.triangles) > len(obj.points)  # a surface over the car's sides
    assert obj.source == "src" and len(obj.table) == 64
    # fewer points than min_points: left out; no boxes: nothing
    assert len(build_object_bank([LabelledScan(pts, inten, ring, labels, (box,))], HDL64E,
                                 min_points=10**6)) == 0
    assert len(build_object_bank([LabelledScan(pts, inten, ring, labels, ())], HDL64E)) == 0
    with pytest.raises(ValueError, match="labels must be"):
        build_object_bank([LabelledScan(pts, inten, ring, labels[:-1], (box,))], HDL64E)


def test_bank_without_rings_uses_elevation_rows():
    pts, inten, ring, labels, box = _source_scan()
    bank = build_object_bank([LabelledScan(pts, None, None, labels, (box,))], HDL64E)
    obj = bank.objects[0]
    assert not obj.has_ring and (obj.intensity == 0).all()
    assert np.abs(obj.rows.astype(int) - ring[labels == 1][:len(obj.rows)].min()).max() < 64


def test_draw_excludes_the_source_and_used_objects():
    pts, inten, ring, labels, box = _source_scan()
    scans = [LabelledScan(pts, inten, ring, labels, (box,), key=k) for k in ("a", "b")]
    bank = build_object_bank(scans, HDL64E)
    rng = np.random.default_rng(0)
    assert {bank.draw(rng, "car", exclude="a").source for _ in range(20)} == {"b"}
    assert bank.draw(rng, "pedestrian") is None
    first = bank.draw(rng, "car", used=[bank.objects[1]])
    assert first is bank.objects[0]
    assert bank.draw(rng, "car", used=list(bank.objects)) is not None  # all used: reuse
    assert len(ObjectBank(())) == 0


def test_draw_own_takes_the_scans_own_objects_by_class_weight():
    pts, inten, ring, labels, box = _source_scan()
    ped = ObjectBox("pedestrian", box.center, box.base_z, (0.8, 0.8, 1.8), 0.0)
    scans = [LabelledScan(pts, inten, ring, labels, (box,), key="a"),
             LabelledScan(pts, inten, ring, labels, (box, ped), key="b")]
    bank = build_object_bank(scans, HDL64E, min_points=1)
    assert bank.classes() == {"car": 2, "pedestrian": 1}
    rng = np.random.default_rng(0)
    assert {bank.draw_own(rng, "a", {"car": 1.0, "pedestrian": 1.0}).source
            for _ in range(20)} == {"a"}
    drawn = [bank.draw_own(rng, "b", {"car": 1.0, "pedestrian": 3.0}) for _ in range(400)]
    assert {o.source for o in drawn} == {"b"}
    share = np.mean([o.cls == "pedestrian" for o in drawn])
    assert abs(share - 0.75) < 4 * math.sqrt(0.75 * 0.25 / 400)  # binomial, 4 sigma
    assert all(bank.draw_own(rng, "b", {"pedestrian": 1.0}).cls == "pedestrian"
               for _ in range(10))
    assert bank.draw_own(rng, "a", {"pedestrian": 1.0}) is None  # "a" holds no person
    assert bank.draw_own(rng, "c", {"car": 1.0}) is None  # no such scan
    assert bank.draw_own(rng, None, {"car": 1.0}) is None
    b = bank.objects
    assert bank.own_objects("b", {"car": 1, "pedestrian": 2}) == [o for o in b
                                                                  if o.source == "b"]
    assert [o.cls for o in bank.own_objects("b", {"pedestrian": 1, "car": 0})] == ["pedestrian"]
    assert bank.own_objects("c", {"car": 1}) == [] and bank.own_objects(None, {"car": 1}) == []


def test_object_box_checks_its_class():
    with pytest.raises(ValueError, match="unknown object class"):
        ObjectBox("tram", (0.0, 0.0), 0.0, (1.0, 1.0, 1.0), 0.0)
    with pytest.raises(ValueError, match="positive"):
        ObjectBox("car", (0.0, 0.0), 0.0, (1.0, 0.0, 1.0), 0.0)


@pytest.mark.realdata
def test_bank_from_real_training_frames(kitti_train_dir):
    reader = open_dataset(kitti_train_dir, "kitti-object", sensor=HDL64E)
    scans, n_boxes = [], 0
    for i in range(len(reader)):
        f = reader[i]
        ring = scan_rings(f.points, HDL64E, None, ordered=True)
        lab = point_labels(f)
        scans.append(labelled_scan_from_frame(f, lab, ring, key=i))
        n_boxes += len(scans[-1].boxes)
        # the sensor-frame boxes hold the points the camera-frame label boxes hold, up to
        # the few centimetres the calibration's tilt (the boxes stay upright) moves a face
        rect = velo_to_rect(f.points, f.calib)
        movable = [o for o in f.objects if o.type in ("Car", "Van", "Truck", "Pedestrian",
                                                       "Person_sitting", "Cyclist")]
        for o, b in zip(movable, scans[-1].boxes, strict=True):
            want = in_box(rect, o, grow=0.0)
            assert not (want & ~b.contains(f.points, 0.05, -0.05, 0.05)).any()
            assert not (b.contains(f.points, -0.05, 0.05, -0.05) & ~want).any()
    bank = build_object_bank(scans, HDL64E)
    assert n_boxes >= 40 and len(bank) >= 30
    assert set(bank.classes()) >= {"car", "pedestrian", "cyclist"}
    labelled = {(s.key, round(b.center[0], 6)): b for s in scans for b in s.boxes}
    gap = []
    for obj in bank.objects:
        label_box = labelled[(obj.source, round(obj.box.center[0], 6))]
        assert abs(obj.ground_z - label_box.base_z) <= 0.2 + 1e-9
        assert (obj.points[:, 2] >= obj.ground_z + 0.12 - 1e-6).all()
        assert obj.box.contains(obj.points, 0.1 + 1e-6, 0.0, 0.1 + 1e-6).all()
        gap.append(obj.points[:, 2].min() - obj.ground_z)
    assert np.mean(np.array(gap) < 0.6) >= 0.9  # the objects reach down to their ground
    crop = kitti_train_dir.parents[1] / "kitti_object_fovcrop" / "training"
    if crop.exists():
        f = open_dataset(crop, "kitti-object", sensor=HDL64E)[0]
        cropped = build_object_bank([labelled_scan_from_frame(f, point_labels(f), None)],
                                    HDL64E)
        assert cropped.classes().get("pedestrian", 0) >= 3
        assert cropped.classes().get("cyclist", 0) >= 3
        assert not any(o.has_ring for o in cropped.objects)
