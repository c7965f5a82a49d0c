"""Which movable type, class group and object each labelled dynamic point belongs to.

**Types** are the label sources' own names: the KITTI object ``type`` of the box that holds
the point, or the SemanticKITTI class of the point (moving-* ids kept apart from their parked
counterparts). Every movable type belongs to one **group**:

=============  ==============================  ==============================================
group          KITTI object types              SemanticKITTI classes
=============  ==============================  ==============================================
vehicle        Car, Van, Truck                 car, truck (and moving-)
pedestrian     Pedestrian, Person_sitting      person (and moving-)
cyclist        Cyclist                         bicyclist, motorcyclist (and moving-)
other          Tram                            bus, on-rails, other-vehicle (and moving-),
                                               bicycle, motorcycle (two-wheelers without a
                                               rider: KITTI's Cyclist is the rider)
=============  ==============================  ==============================================

**Objects**: a KITTI box (a point in several grown boxes belongs to the one whose bottom
centre is nearest in the horizontal plane), or a SemanticKITTI instance (distinct
(instance id, type) pairs with instance id > 0; movable points with instance id 0 belong to
no object).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dynmap.classes import (
    SEMANTICKITTI_CLASSES,
    SEMANTICKITTI_IGNORE,
    SEMANTICKITTI_MOVABLE,
    kitti_type_is_movable,
)
from dynmap.io.kitti import KittiCalib, ObjectLabel
from dynmap.model.labels import in_box, velo_to_rect

#: Class groups reported per class, in report order.
GROUPS = ("vehicle", "pedestrian", "cyclist", "other")


@dataclass(frozen=True)
class MovableType:
    """A movable type of one label source (``kitti`` boxes or ``semantickitti`` classes)."""

    source: str
    name: str
    group: str


def _sk(names: str, group: str) -> list[MovableType]:
    return [MovableType("semantickitti", n, group) for base in names.split()
            for n in (base, f"moving-{base}") if n in SEMANTICKITTI_CLASSES.values()]


#: Every movable type, in report order; indices into this tuple are "type indices".
MOVABLE_TYPES: tuple[MovableType, ...] = tuple(
    [MovableType("kitti", n, "vehicle") for n in ("Car", "Van", "Truck")]
    + [MovableType("kitti", n, "pedestrian") for n in ("Pedestrian", "Person_sitting")]
    + [MovableType("kitti", "Cyclist", "cyclist"), MovableType("kitti", "Tram", "other")]
    + _sk("car truck", "vehicle") + _sk("person", "pedestrian")
    + _sk("bicyclist motorcyclist", "cyclist")
    + _sk("bus on-rails other-vehicle bicycle motorcycle", "other"))
#: (T,) int64 group index (into :data:`GROUPS`) of every type.
TYPE_GROUP = np.array([GROUPS.index(t.group) for t in MOVABLE_TYPES], dtype=np.int64)
_KITTI_INDEX = {t.name: i for i, t in enumerate(MOVABLE_TYPES) if t.source == "kitti"}
_SK_ID = {name: cid for cid, name in SEMANTICKITTI_CLASSES.items()}

_SK_TYPE_LUT = np.full(1 << 16, -1, dtype=np.int64)
for _i, _t in enumerate(MOVABLE_TYPES):
    if _t.source == "semantickitti":
        _SK_TYPE_LUT[_SK_ID[_t.name]] = _i

#: SemanticKITTI ids of the static classes (neither movable nor ignored), ascending; the
#: false positives of a binary network can be attributed to these.
SEMANTICKITTI_STATIC_IDS: tuple[int, ...] = tuple(sorted(
    set(SEMANTICKITTI_CLASSES) - SEMANTICKITTI_MOVABLE - SEMANTICKITTI_IGNORE))
SEMANTICKITTI_STATIC_NAMES: tuple[str, ...] = tuple(SEMANTICKITTI_CLASSES[c]
                                                    for c in SEMANTICKITTI_STATIC_IDS)
_SK_STATIC_LUT = np.full(1 << 16, -1, dtype=np.int64)
_SK_STATIC_LUT[list(SEMANTICKITTI_STATIC_IDS)] = np.arange(len(SEMANTICKITTI_STATIC_IDS))


def kitti_type_index(object_type: str) -> int:
    """Type index of a KITTI object type; −1 for types that are not movable (Misc, DontCare).

    Raises:
        ValueError: a type KITTI does not define.
    """
    return _KITTI_INDEX[object_type] if kitti_type_is_movable(object_type) else -1


def _class_ids(classes: np.ndarray) -> np.ndarray:
    cls = np.asarray(classes)
    if not np.issubdtype(cls.dtype, np.integer) or (cls.size and (cls.min() < 0
                                                                   or cls.max() >= 1 << 16)):
        raise ValueError("SemanticKITTI classes must be integer ids in [0, 65536)")
    return cls.astype(np.int64)


def semantickitti_type_index(classes: np.ndarray) -> np.ndarray:
    """(N,) class ids → (N,) int64 type index; −1 for classes that are not movable."""
    return _SK_TYPE_LUT[_class_ids(classes)]


def semantickitti_static_index(classes: np.ndarray) -> np.ndarray:
    """(N,) class ids → (N,) int64 index into :data:`SEMANTICKITTI_STATIC_IDS`; −1 else."""
    return _SK_STATIC_LUT[_class_ids(classes)]


def kitti_box_objects(points: np.ndarray, objects: Sequence[ObjectLabel], calib: KittiCalib,
                      grow: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Which movable box each point lies in (the boxes as the training labels grow them).

    Args:
        points: (N, 3) float32 Velodyne frame [m], finite.
        objects: the frame's ``label_2`` objects.
        calib: the frame's calibration.
        grow: horizontal growth of length and width [m] (:func:`dynmap.model.labels.in_box`).

    Returns:
        object_of_point: (N,) int64 index into ``objects`` (−1: in no movable box); a point in
            several boxes goes to the box whose bottom centre is nearest horizontally.
        object_type: (len(objects),) int64 type index of each object (−1: not movable).
    """
    types = np.array([kitti_type_index(o.type) for o in objects], dtype=np.int64)
    owner = np.full(len(points), -1, dtype=np.int64)
    if not (types >= 0).any():
        return owner, types
    rect = velo_to_rect(points, calib)
    best = np.full(len(points), np.inf)
    for k, obj in enumerate(objects):
        if types[k] < 0:
            continue
        inside = in_box(rect, obj, grow)
        centre = np.asarray(obj.location, dtype=np.float64)
        dist = np.hypot(rect[:, 0] - centre[0], rect[:, 2] - centre[2])  # rect x-z: horizontal
        take = inside & (dist < best)
        owner[take] = k
        best[take] = dist[take]
    return owner, types


def semantickitti_objects(classes: np.ndarray, instances: np.ndarray,
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Objects of a SemanticKITTI scan: distinct (instance id > 0, movable type) pairs.

    Args:
        classes: (N,) class ids. instances: (N,) instance ids.

    Returns:
        object_of_point: (N,) int64 object index (−1: not movable, or instance id 0).
        object_type: (K,) int64 type index of each object.
    """
    types = semantickitti_type_index(classes)
    inst = np.asarray(instances).astype(np.int64)
    if inst.shape != types.shape:
        raise ValueError(f"classes {types.shape} and instances {inst.shape} differ in shape")
    owned = (types >= 0) & (inst > 0)
    keys = inst * len(MOVABLE_TYPES) + types
    uniq, inverse = np.unique(keys[owned], return_inverse=True)
    owner = np.full(len(types), -1, dtype=np.int64)
    owner[owned] = inverse
    return owner, (uniq % len(MOVABLE_TYPES)).astype(np.int64)

