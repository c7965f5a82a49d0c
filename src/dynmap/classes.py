"""Which classes count as *dynamic*, under the two objectives a static map can have.

Per-point labels: 0 static, 1 dynamic, 2 ignore.

* **movable** (the paper's): every object that can move is dynamic, parked or moving
  (:data:`SEMANTICKITTI_MOVABLE`); a map for this objective leaves parked cars out.
* **moving** (the Dynamic Map Benchmark's): only what moved during the recording is dynamic
  (SemanticKITTI's moving-* ids 252–259, :data:`SEMANTICKITTI_MOVING`); a map for this
  objective keeps parked cars. :func:`semantickitti_to_moving` is the benchmark's labelling.
"""

from __future__ import annotations

import numpy as np

STATIC, DYNAMIC, IGNORE = 0, 1, 2

#: SemanticKITTI ids of movable classes (parked or moving): car, bicycle, bus, motorcycle,
#: on-rails, truck, other-vehicle, person, bicyclist, motorcyclist, and the moving-* ids.
SEMANTICKITTI_MOVABLE = frozenset({10, 11, 13, 15, 16, 18, 20, 30, 31, 32,
                                   252, 253, 254, 255, 256, 257, 258, 259})
#: SemanticKITTI moving-* ids: the only dynamic classes of the Dynamic Map Benchmark.
SEMANTICKITTI_MOVING = frozenset(range(252, 260))
#: the objectives a map is scored under (module docstring)
OBJECTIVES = ("movable", "moving")
#: SemanticKITTI ids that carry no label: unlabeled, outlier.
SEMANTICKITTI_IGNORE = frozenset({0, 1})
#: Every class id SemanticKITTI defines (semantic-kitti.yaml).
SEMANTICKITTI_CLASSES: dict[int, str] = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
    256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck", 259: "moving-other-vehicle",
}
#: Static (parked) class id -> the moving-* id SemanticKITTI uses for the same object type.
SEMANTICKITTI_MOVING_OF: dict[int, int] = {10: 252, 31: 253, 30: 254, 32: 255, 16: 256,
                                           13: 257, 18: 258, 20: 259}

#: KITTI object types that are movable (METHOD.md §2). DontCare and Misc are not.
KITTI_MOVABLE_TYPES = frozenset({"Car", "Van", "Truck", "Pedestrian", "Person_sitting",
                                 "Cyclist", "Tram"})
KITTI_TYPES = KITTI_MOVABLE_TYPES | {"Misc", "DontCare"}

_LUT = np.full(1 << 16, -1, dtype=np.int8)
for _cid in SEMANTICKITTI_CLASSES:
    _LUT[_cid] = IGNORE if _cid in SEMANTICKITTI_IGNORE else (
        DYNAMIC if _cid in SEMANTICKITTI_MOVABLE else STATIC)


def semantickitti_to_dynamic(classes: np.ndarray, unknown: str = "error") -> np.ndarray:
    """Map (N,) SemanticKITTI class ids to (N,) uint8 labels 0 static / 1 dynamic / 2 ignore.

    Args:
        unknown: what to do with ids SemanticKITTI does not define: ``"error"`` raises
            ValueError naming them, ``"ignore"`` maps them to 2.
    """
    out = _LUT[np.asarray(classes, dtype=np.uint16)]
    bad = out < 0
    if bad.any():
        ids = np.unique(np.asarray(classes)[bad])
        if unknown == "error":
            raise ValueError(f"unknown SemanticKITTI class ids {ids[:10].tolist()} "
                             f"({int(bad.sum())} points)")
        out = out.copy()
        out[bad] = IGNORE
    return out.astype(np.uint8)


def kitti_type_is_movable(object_type: str) -> bool:
    """True for KITTI object types counted as dynamic; ValueError for unknown types."""
    if object_type not in KITTI_TYPES:
        raise ValueError(f"unknown KITTI object type {object_type!r}; known: "
                         + ", ".join(sorted(KITTI_TYPES)))
    return object_type in KITTI_MOVABLE_TYPES


def semantickitti_to_moving(classes: np.ndarray, ranges: np.ndarray, max_range: float = 50.0,
                            ego_range: float = 3.0) -> np.ndarray:
    """(N,) uint8 labels under the *moving* objective, the Dynamic Map Benchmark's way.

    Follows the benchmark's SemanticKITTI extraction (KTH-RPL/DynamicMap_Benchmark,
    ``scripts/py/data/extract_semkitti.py`` with ``filterOutRange`` in
    ``scripts/py/utils/__init__.py``): a point is dynamic (1) when its class is one of the
    moving ids 252–259, or when it is unlabeled/outlier (0, 1) and closer than ``ego_range``
    to the sensor (the ego vehicle's own points, which SemanticKITTI leaves unlabeled);
    every other point is static (0), whatever its class; points at ``max_range`` or farther
    are dropped by the benchmark (SemanticKITTI's far labels are unreliable) and get 2
    (ignore) here.

    Args:
        classes: (N,) SemanticKITTI class ids (lower 16 bits of a ``.label`` entry).
        ranges: (N,) distance of each point from the sensor origin [m] (3-D, sensor frame).
        max_range, ego_range: the benchmark's 50 m and 3 m.
    """
    cls = np.asarray(classes).astype(np.int64) & 0xFFFF
    rng = np.asarray(ranges, dtype=np.float64)
    if cls.shape != rng.shape:
        raise ValueError(f"classes {cls.shape} and ranges {rng.shape} differ")
    moving = np.isin(cls, list(SEMANTICKITTI_MOVING))
    moving |= (rng < ego_range) & np.isin(cls, list(SEMANTICKITTI_IGNORE))
    out = moving.astype(np.uint8)
    out[~(rng < max_range)] = IGNORE
    return out
