"""A bank of real objects cut out of labelled training scans, for insertion into other scans.

Pure: arrays in, arrays out. :func:`build_object_bank` takes labelled scans
(:class:`LabelledScan`: points, intensity, ring, per-point labels and the movable objects'
boxes in the sensor frame) and keeps, for every box, the points inside it above the local
ground: coordinates, intensity, beam row, the object's class and box, the ground height under
it, and a surface over the points as the LiDAR sampled them
(:func:`dynmap.model.insert_geometry.strip_triangles`), which lets
:mod:`dynmap.model.insert` re-cast another scan's beams against the object.

Boxes come from KITTI object labels (:func:`kitti_boxes`, camera frame → sensor frame with
the calibration) or from per-point classes and instances (:func:`instance_boxes`, for
SemanticKITTI-style and simulated scans). Build the bank from *training* scans only.

Classes (:data:`INSERT_CLASSES`, codes 0–5): ``none`` (0: not an inserted object), ``car``,
``van``, ``truck``, ``pedestrian``, ``cyclist``.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from dynmap.classes import kitti_type_is_movable
from dynmap.io.frame import Frame
from dynmap.io.kitti import KittiCalib, ObjectLabel
from dynmap.model.insert_geometry import (
    GroundGrid,
    beam_elevation_table,
    box_contains,
    footprint_samples,
    point_beams,
    strip_triangles,
)
from dynmap.sensors import SensorModel

#: Object classes of inserted points; the index is the per-point code.
INSERT_CLASSES: tuple[str, ...] = ("none", "car", "van", "truck", "pedestrian", "cyclist")
CLASS_CODE: dict[str, int] = {c: i for i, c in enumerate(INSERT_CLASSES)}
#: Box class of a static hard negative (a wall, a bin) that insertion adds: not movable, so
#: no per-point class code (its points are ``none``, labelled static).
STATIC_BOX = "static"
#: Every class an :class:`ObjectBox` may have.
BOX_CLASSES: tuple[str, ...] = (*INSERT_CLASSES[1:], STATIC_BOX)
#: KITTI label_2 type -> class (Tram, Misc and DontCare are not banked).
KITTI_TYPE_CLASS: dict[str, str] = {"Car": "car", "Van": "van", "Truck": "truck",
                                    "Pedestrian": "pedestrian", "Person_sitting": "pedestrian",
                                    "Cyclist": "cyclist"}
#: SemanticKITTI class id (parked and moving) -> class. Buses and other vehicles count as
#: trucks, motorcyclists as cyclists; parked bicycles and motorcycles are not banked.
SEMANTIC_CLASS: dict[int, str] = {10: "car", 252: "car", 18: "truck", 258: "truck",
                                  13: "truck", 257: "truck", 20: "truck", 259: "truck",
                                  30: "pedestrian", 254: "pedestrian", 31: "cyclist",
                                  253: "cyclist", 32: "cyclist", 255: "cyclist"}


@dataclass(frozen=True)
class ObjectBox:
    """An upright object box in the sensor frame.

    Attributes:
        cls: one of :data:`INSERT_CLASSES` (not ``none``), or :data:`STATIC_BOX` for an
            inserted static hard negative.
        center: (x, y) of the box centre [m].
        base_z: height of the box's bottom [m].
        size: (length along ``yaw``, width, height) [m].
        yaw: heading of the length axis [rad], counter-clockwise from +x.
    """

    cls: str
    center: tuple[float, float]
    base_z: float
    size: tuple[float, float, float]
    yaw: float

    def __post_init__(self) -> None:
        if self.cls not in BOX_CLASSES:
            raise ValueError(f"unknown object class {self.cls!r}; known: "
                             + ", ".join(BOX_CLASSES))
        if min(self.size) <= 0:
            raise ValueError(f"box size must be positive, got {self.size}")

    @property
    def distance(self) -> float:
        """Horizontal distance of the centre from the sensor [m]."""
        return math.hypot(*self.center)

    @property
    def azimuth(self) -> float:
        """Azimuth of the centre [rad]."""
        return math.atan2(self.center[1], self.center[0])

    def corners(self, grow: float = 0.0) -> np.ndarray:
        """(4, 2) float64 footprint corners [m], counter-clockwise, each side moved out by
        ``grow``."""
        hl, hw = self.size[0] / 2 + grow, self.size[1] / 2 + grow
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)

    def contains(self, points: np.ndarray, grow: float = 0.0, bottom: float = 0.0,
                 top: float = 0.0) -> np.ndarray:
        """(N,) bool: points in the box grown by ``grow`` horizontally on every side, from
        ``base_z + bottom`` to ``base_z + height + top``."""
        return box_contains(points, self.center, self.base_z + bottom,
                            self.base_z + self.size[2] + top, self.size[0] / 2 + grow,
                            self.size[1] / 2 + grow, self.yaw)


def kitti_boxes(objects: Sequence[ObjectLabel], calib: KittiCalib) -> tuple[ObjectBox, ...]:
    """Sensor-frame boxes of the movable KITTI objects (types in :data:`KITTI_TYPE_CLASS`).

    The label's bottom centre and length axis are taken from the rectified camera frame to
    the Velodyne frame; the box stays upright (the calibration's tilt is a fraction of a
    degree).
    """
    to_velo = np.linalg.inv(calib.velo_to_rect())
    out = []
    for o in objects:
        if not kitti_type_is_movable(o.type) or o.type not in KITTI_TYPE_CLASS:
            continue
        h, w, length = o.dimensions
        base = to_velo @ np.array([*o.location, 1.0])
        # length axis in the rectified frame is R_y(ry) (1, 0, 0) = (cos ry, 0, -sin ry)
        axis = to_velo[:3, :3] @ np.array([math.cos(o.rotation_y), 0.0, -math.sin(o.rotation_y)])
        out.append(ObjectBox(KITTI_TYPE_CLASS[o.type], (float(base[0]), float(base[1])),
                             float(base[2]), (float(length), float(w), float(h)),
                             math.atan2(axis[1], axis[0])))
    return tuple(out)


def instance_boxes(points: np.ndarray, classes: np.ndarray, instances: np.ndarray,
                   min_points: int = 5) -> tuple[ObjectBox, ...]:
    """Boxes around the points of every movable instance (SemanticKITTI, the simulator).

    The yaw is the principal axis of the instance's points in the horizontal plane; the box
    spans the points' extent along it, across it and in height.

    Args:
        points: (N, 3) sensor frame [m]; classes: (N,) SemanticKITTI ids; instances: (N,)
            instance ids (0 = none).
    """
    pts = np.asarray(points, dtype=np.float64)
    cls = np.asarray(classes)
    inst = np.asarray(instances)
    out = []
    keys = np.unique(np.stack([cls, inst], 1)[(inst > 0) & np.isin(cls, list(SEMANTIC_CLASS))],
                     axis=0)
    for c, i in keys:
        p = pts[(cls == c) & (inst == i)]
        if len(p) < min_points:
            continue
        xy = p[:, :2] - p[:, :2].mean(0)
        _, vec = np.linalg.eigh(xy.T @ xy)
        yaw = math.atan2(vec[1, 1], vec[0, 1])  # eigenvector of the largest eigenvalue
        ca, sa = math.cos(yaw), math.sin(yaw)
        u = p[:, 0] * ca + p[:, 1] * sa
        v = -p[:, 0] * sa + p[:, 1] * ca
        uc, vc = (u.max() + u.min()) / 2, (v.max() + v.min()) / 2
        size = (max(u.max() - u.min(), 0.05), max(v.max() - v.min(), 0.05),
                max(p[:, 2].max() - p[:, 2].min(), 0.05))
        out.append(ObjectBox(SEMANTIC_CLASS[int(c)], (uc * ca - vc * sa, uc * sa + vc * ca),
                             float(p[:, 2].min()), size, yaw))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class LabelledScan:
    """One labelled training scan for :func:`build_object_bank`.

    Attributes:
        points: (N, 3) float32 sensor frame [m].
        intensity: (N,) float32 reflectance, or None (zeros).
        ring: (N,) int beam index (0 = top beam), or None: rows then come from the elevation
            (cropped or unordered scans).
        labels: (N,) uint8 per-point labels 0 static / 1 dynamic / 2 ignore.
        boxes: the movable objects' boxes, sensor frame.
        key: the scan's identity (the bank can skip objects from the scan being augmented).
    """

    points: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    labels: np.ndarray
    boxes: tuple[ObjectBox, ...]
    key: Hashable = None


def labelled_scan_from_frame(frame: Frame, labels: np.ndarray, ring: np.ndarray | None,
                             key: Hashable = None) -> LabelledScan:
    """A :class:`LabelledScan` from a reader's frame: boxes from its KITTI objects (with the
    calibration) or from its SemanticKITTI classes and instances; none otherwise."""
    boxes: tuple[ObjectBox, ...] = ()
    if frame.objects is not None and frame.calib is not None:
        boxes = kitti_boxes(frame.objects, frame.calib)
    elif frame.labels is not None and frame.instances is not None:
        boxes = instance_boxes(frame.points, frame.labels, frame.instances)
    return LabelledScan(frame.points, frame.intensity, ring, labels, boxes,
                        frame.frame_id if key is None else key)


@dataclass(frozen=True, eq=False)
class BankObject:
    """One real object, as its scan saw it (source sensor frame).

    Attributes:
        box: the object's box, its base moved to ``ground_z``.
        ground_z: ground height under the object in its scan [m].
        points: (M, 3) float32 the object's points above the ground [m].
        intensity: (M,) float32 their reflectance.
        rows: (M,) int16 their beam rows (the ring, or from the elevation where the scan had
            no beam order).
        has_ring: whether ``rows`` are the scan's beam indices.
        table: (rows,) float64 elevation [deg] of each beam of the source scan
            (:func:`~dynmap.model.insert_geometry.beam_elevation_table`).
        triangles: (T, 3) int32 surface over ``points`` (may be empty for sparse objects).
        source: key of the scan it came from.
    """

    box: ObjectBox
    ground_z: float
    points: np.ndarray
    intensity: np.ndarray
    rows: np.ndarray
    has_ring: bool
    table: np.ndarray
    triangles: np.ndarray
    source: Hashable

    @property
    def cls(self) -> str:
        return self.box.cls


@dataclass(frozen=True, eq=False)
class ObjectBank:
    """Real objects to insert, by class."""

    objects: tuple[BankObject, ...]

    def __len__(self) -> int:
        return len(self.objects)

    def classes(self) -> dict[str, int]:
        """Class -> number of objects."""
        out: dict[str, int] = {}
        for o in self.objects:
            out[o.cls] = out.get(o.cls, 0) + 1
        return out

    def draw(self, rng: np.random.Generator, cls: str, exclude: Hashable = None,
             used: Sequence[BankObject] = ()) -> BankObject | None:
        """A uniformly drawn object of class ``cls`` not from scan ``exclude`` and not in
        ``used`` (unless only used ones are left); None if there is none."""
        return _pick_unused(rng, [o for o in self.objects if o.cls == cls
                                  and (exclude is None or o.source != exclude)], used)

    def draw_own(self, rng: np.random.Generator, source: Hashable, weights: dict[str, float],
                 used: Sequence[BankObject] = ()) -> BankObject | None:
        """One of scan ``source``'s own objects: a class among those it holds drawn by
        ``weights`` (class -> relative weight; classes without a weight are never drawn),
        then an object of it uniformly, preferring ones not in ``used``; None if the scan
        holds none of the weighted classes."""
        own = self.own_objects(source, weights)
        if not own:
            return None
        classes = sorted({o.cls for o in own})
        w = np.array([weights[c] for c in classes], dtype=np.float64)
        cls = classes[int(rng.choice(len(classes), p=w / w.sum()))]
        return _pick_unused(rng, [o for o in own if o.cls == cls], used)

    def own_objects(self, source: Hashable, weights: dict[str, float]) -> list[BankObject]:
        """Scan ``source``'s objects of the classes with a positive weight in ``weights``,
        in bank order (none for ``source`` None)."""
        if source is None:
            return []
        return [o for o in self.objects if o.source == source and weights.get(o.cls, 0) > 0]


def _pick_unused(rng: np.random.Generator, pool: list[BankObject],
                 used: Sequence[BankObject]) -> BankObject | None:
    """A uniformly drawn object of ``pool`` not in ``used`` (any of ``pool`` where all are
    used); None for an empty pool."""
    fresh = [o for o in pool if all(o is not u for u in used)]
    pool = fresh or pool
    return pool[int(rng.integers(len(pool)))] if pool else None


def elevation_rows(points: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """(N,) int64 row of every point by its elevation against ``sensor``'s table (−1 beyond
    the outer rows' boundaries), as the unordered projection path bins them."""
    return point_beams(points, None, sensor.row_boundaries_rad(), sensor.cols)[3]


def build_object_bank(scans: Sequence[LabelledScan], sensor: SensorModel, *,
                      min_points: int = 10, ground_cut: float = 0.12, box_margin: float = 0.1,
                      max_ground_mismatch: float = 0.2) -> ObjectBank:
    """Cut the objects out of labelled scans.

    For every box: the ground height under it is the scan's own
    (:class:`~dynmap.model.insert_geometry.GroundGrid`, the median over the footprint, as the
    ground of the scans objects go into is measured), unless that is unknown or differs from
    the box's bottom by more than ``max_ground_mismatch`` [m]: under an object the scan sees
    no ground, and far away the grid can take a car's flank for it (on the 18 KITTI training
    frames: within 0.15 m of the box bottoms for 90 % of the objects nearer than 30 m, within
    0.36 m beyond), and the box's bottom is used. The object's points are those
    inside the box grown by ``box_margin`` [m] horizontally, from ``ground_cut`` [m] above
    that ground to ``box_margin`` above the top, and not labelled static; objects with fewer
    than ``min_points`` are left out.

    Args:
        scans: labelled training scans.
        sensor: rows (beams) and elevation table for scans without beam order.
    """
    out = []
    for scan in scans:
        pts = np.asarray(scan.points, dtype=np.float32)
        if not len(pts) or not scan.boxes:
            continue
        inten = (np.zeros(len(pts), np.float32) if scan.intensity is None
                 else np.asarray(scan.intensity, dtype=np.float32))
        labels = np.asarray(scan.labels)
        if labels.shape != (len(pts),):
            raise ValueError(f"scan {scan.key!r}: labels must be ({len(pts)},), got "
                             f"{labels.shape}")
        has_ring = scan.ring is not None
        rows = (np.asarray(scan.ring, dtype=np.int64) if has_ring
                else elevation_rows(pts, sensor))
        ok = rows >= 0
        elev = np.arctan2(pts[:, 2].astype(np.float64), np.hypot(pts[:, 0], pts[:, 1]))
        table = beam_elevation_table(elev, np.where(ok, rows, -1),
                                     np.asarray(sensor.elevations_deg))
        grid = GroundGrid.build(pts, sensor.mount_height, max_range=sensor.max_range)
        for box in scan.boxes:
            h = grid.height_at(footprint_samples(box.center, box.size[0], box.size[1],
                                                 box.yaw))
            ground = float(np.median(h[np.isfinite(h)])) if np.isfinite(h).any() else np.nan
            if not abs(ground - box.base_z) <= max_ground_mismatch:
                ground = box.base_z  # under the object the scan's ground is a guess
            rebased = ObjectBox(box.cls, box.center, ground,
                                (box.size[0], box.size[1],
                                 max(box.base_z + box.size[2] - ground, 0.3)), box.yaw)
            sel = (rebased.contains(pts, box_margin, ground_cut, box_margin) & (labels != 0)
                   & ok)
            if sel.sum() < min_points:
                continue
            p = pts[sel]
            az = np.arctan2(p[:, 1], p[:, 0]) - box.azimuth
            az = (az + np.pi) % (2 * np.pi) - np.pi
            tris = strip_triangles(rows[sel], az, np.linalg.norm(p, axis=1))
            out.append(BankObject(rebased, ground, p.copy(), inten[sel].copy(),
                                  rows[sel].astype(np.int16), has_ring, table, tris, scan.key))
    return ObjectBank(tuple(out))
