"""Movable types, groups and objects of points, against plain references."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.classes import (
    KITTI_MOVABLE_TYPES,
    SEMANTICKITTI_CLASSES,
    SEMANTICKITTI_IGNORE,
    SEMANTICKITTI_MOVABLE,
)
from dynmap.evaluation.objects import (
    GROUPS,
    MOVABLE_TYPES,
    SEMANTICKITTI_STATIC_IDS,
    TYPE_GROUP,
    kitti_box_objects,
    kitti_type_index,
    semantickitti_objects,
    semantickitti_static_index,
    semantickitti_type_index,
)
from dynmap.io.kitti import KittiCalib, ObjectLabel
from dynmap.model.labels import in_box, velo_to_rect

#: velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd), no rectification
CALIB = KittiCalib(P=np.stack([np.eye(3, 4)] * 4), R0_rect=np.eye(3),
                   Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))


def _box(kind, x, y, length=4.0, width=2.0, ry=0.0):
    """A box whose bottom centre is at Velodyne (x, y, -1.7)."""
    return ObjectLabel(type=kind, truncated=0.0, occluded=0, alpha=0.0, bbox=(0, 0, 1, 1),
                       dimensions=(1.5, width, length), location=(-y, 1.7, x), rotation_y=ry)


def test_taxonomy_covers_both_label_sources_once():
    kitti = [t.name for t in MOVABLE_TYPES if t.source == "kitti"]
    sk = [t.name for t in MOVABLE_TYPES if t.source == "semantickitti"]
    assert sorted(kitti) == sorted(KITTI_MOVABLE_TYPES)
    sk_ids = {cid for cid, name in SEMANTICKITTI_CLASSES.items() if name in sk}
    assert sk_ids == set(SEMANTICKITTI_MOVABLE) and len(sk) == len(set(sk))
    assert all(t.group in GROUPS for t in MOVABLE_TYPES)
    assert [GROUPS[g] for g in TYPE_GROUP] == [t.group for t in MOVABLE_TYPES]
    assert MOVABLE_TYPES[kitti_type_index("Person_sitting")].group == "pedestrian"
    assert MOVABLE_TYPES[kitti_type_index("Tram")].group == "other"
    assert kitti_type_index("DontCare") == -1 and kitti_type_index("Misc") == -1
    with pytest.raises(ValueError, match="unknown KITTI object type"):
        kitti_type_index("Bus")
    assert set(SEMANTICKITTI_STATIC_IDS) == (set(SEMANTICKITTI_CLASSES) - SEMANTICKITTI_MOVABLE
                                             - SEMANTICKITTI_IGNORE)


def test_semantickitti_indices_match_dictionaries():
    ids = np.array(sorted(SEMANTICKITTI_CLASSES) + [5, 300, 65535], dtype=np.uint16)
    types = semantickitti_type_index(ids)
    static = semantickitti_static_index(ids)
    for cid, t, s in zip(ids, types, static, strict=True):
        name = SEMANTICKITTI_CLASSES.get(int(cid))
        if int(cid) in SEMANTICKITTI_MOVABLE:
            assert MOVABLE_TYPES[t].name == name and s == -1
        elif name is not None and int(cid) not in SEMANTICKITTI_IGNORE:
            assert t == -1 and SEMANTICKITTI_STATIC_IDS[s] == cid
        else:
            assert t == -1 and s == -1
    assert MOVABLE_TYPES[semantickitti_type_index(np.array([255]))[0]].group == "cyclist"
    assert MOVABLE_TYPES[semantickitti_type_index(np.array([11]))[0]].group == "other"
    with pytest.raises(ValueError, match="integer ids"):
        semantickitti_type_index(np.array([0.5]))


def _reference_owner(points, objects, grow):
    rect = velo_to_rect(points, CALIB)
    owner = []
    for q in rect:
        best, who = np.inf, -1
        for k, obj in enumerate(objects):
            if kitti_type_index(obj.type) < 0 or not in_box(q[None], obj, grow)[0]:
                continue
            d = np.hypot(q[0] - obj.location[0], q[2] - obj.location[2])
            if d < best:
                best, who = d, k
        owner.append(who)
    return np.array(owner)


def test_kitti_box_objects_match_reference_with_overlaps():
    rng = np.random.default_rng(3)
    objects = [_box("Car", 10.0, 0.0), _box("Van", 10.0, 2.1), _box("DontCare", 10, -3),
               _box("Pedestrian", 6.0, -1.0, 0.8, 0.8, 0.7), _box("Cyclist", 20, 5, ry=1.2)]
    pts = np.column_stack([rng.uniform(4, 23, 4000), rng.uniform(-4, 7, 4000),
                           rng.uniform(-1.8, 0.0, 4000)]).astype(np.float32)
    owner, types = kitti_box_objects(pts, objects, CALIB, grow=0.4)
    assert owner.dtype == np.int64 and types.tolist() == [
        kitti_type_index(o.type) for o in objects]
    assert np.array_equal(owner, _reference_owner(pts, objects, 0.4))
    assert not (owner == 2).any()  # DontCare owns nothing
    # the grown car and van overlap; points in both go to either, by distance
    rect = velo_to_rect(pts, CALIB)
    both = in_box(rect, objects[0], 0.4) & in_box(rect, objects[1], 0.4)
    assert both.sum() > 20 and set(owner[both]) == {0, 1}


def test_kitti_box_objects_without_movable_boxes():
    pts = np.zeros((5, 3), np.float32)
    owner, types = kitti_box_objects(pts, [_box("Misc", 0, 0)], CALIB)
    assert (owner == -1).all() and types.tolist() == [-1]
    owner, types = kitti_box_objects(pts, [], CALIB)
    assert (owner == -1).all() and types.shape == (0,)


def test_semantickitti_objects_match_reference():
    rng = np.random.default_rng(1)
    classes = rng.choice([10, 252, 30, 40, 70, 0, 32], 500).astype(np.uint16)
    instances = rng.integers(0, 4, 500).astype(np.uint16)
    owner, types = semantickitti_objects(classes, instances)
    keys = {}
    for c, i, o in zip(classes, instances, owner, strict=True):
        t = semantickitti_type_index(np.array([c]))[0]
        if t < 0 or i == 0:
            assert o == -1
            continue
        assert types[o] == t
        assert keys.setdefault((int(i), int(t)), o) == o  # one object per (instance, type)
    assert len(keys) == len(types) == len(set(keys.values()))
    with pytest.raises(ValueError, match="shape"):
        semantickitti_objects(classes, instances[:10])
