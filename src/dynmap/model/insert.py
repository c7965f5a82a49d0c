"""Real backgrounds, inserted objects: a training augmentation that puts movable objects into
real (or simulated) scans along the scan's own beams (real scans have few labels).

Pure: arrays in, arrays out, every random draw from the generator passed in. Per scan, with
probability ``probability``, 1–4 objects (:class:`InsertConfig`) are placed on free ground and
made visible as the scan's sensor would have seen them:

**The beams.** A scan's beams are its points (direction = the point's direction from the
sensor, range = its range) and its empty range-image pixels (direction from the beam's
elevation — the median elevation of that beam's points — and the column's azimuth; no
return), so an object can appear where the scan saw sky or nothing. Isolated empty pixels
between two returns of a beam are gaps of the firing pattern (KITTI fires ~2000 times per
revolution into 2048 columns), not beams, and empty pixels below ``min_empty_elevation_deg``
hit the ego vehicle; neither is cast. A cropped scan (camera field of view only) has beams
only in the columns it covers. Every point keeps its beam row (``ring``), so the ordered
projection still applies.

**Placement.** A candidate place is drawn where the scan shows ground (a random cell of the
scan's ground grid, :class:`~dynmap.model.insert_geometry.GroundGrid`, with a known height,
in a range band of ``range_bands_m`` and in an azimuth sector holding labelled points, so
that box-labelled scans get objects in the camera's view; yaw along or across the driving
direction for most vehicles) and accepted when the scan itself says it is free ground: the
ground under at least half of the footprint is known, flat within ``max_ground_spread_m``
and within ``max_ground_offset_m`` of the mount height; at most ``max_occupied`` returns lie
inside the object's volume grown by ``clearance_m`` (walls, bushes, parked cars, earlier
inserted objects) and as few under the footprint below the ground estimate (the object
would float); at least ``min_seen_beams`` beams show the place (labelled ground returns
inside the footprint, or beams through the volume that return from behind it: not in the
shadow of something closer); at most ``max_blocked_share`` of the beams through the volume
end in front of it; and the footprint overlaps neither the ego vehicle nor an object
inserted before. Up to ``max_tries`` places are tried per object; an object that finds none
is skipped (``InsertResult.skipped``), so a scan without free ground comes back unchanged.
The object's base goes to the ground height there.

**Sources.**

* *synthetic* (share ``synthetic_share``): a simulator object (:mod:`dynmap.sim.objects`:
  car, van, truck, pedestrian, cyclist with a random gait phase) stands on the estimated
  ground; the beams through its box are ray-cast against its primitives
  (:func:`dynmap.sim.raycast.cast_rays`). A beam that hits it before its measured range
  becomes an object point: range noise ``range_noise_m``, dropouts (random, the material's
  own — glass — and returns too weak to detect) and an intensity from the simulator's
  material model with its incidence and range fall-off; the background point it hides is
  removed (also where the return drops out). Beams that pass keep their point.
* *bank* (the rest): a real object cut from another training scan
  (:mod:`dynmap.model.object_bank`). Two ways to move it, both keeping its point density
  honest; ``bank_resample_share`` picks between them per object:

  - **rotate**: turned about the sensor's vertical axis onto a new azimuth (and mirrored
    left–right with ``mirror_probability``), which keeps every point's range, elevation and
    beam exactly: the object is as the sensor sampled it. Its base is matched to the new
    ground by a shift of at most ``max_ground_step_m``. Occlusion: the target's beams are
    cast against the object's surface (its points stitched into triangles as the sensor
    sampled them) and lose the points behind it; object points behind a closer target
    return in the same pixel are dropped, and target returns behind an object point in the
    same pixel are removed.
  - **resample**: moved to a new range (at least ``resample_min_range_ratio`` times its own)
    and azimuth, its base on the new ground; the target's own beams are cast against its
    surface and every hit before the measured range becomes a point (intensity of the
    nearest surface point, with the simulator's range fall-off; range noise and dropouts as
    above). A real object seen from nearer gives fewer points farther away, exactly as the
    target's beams sample it. With a ratio below 1 it can also come nearer: then the beams
    sample its surface more finely than the source scan did, so between the source's scan
    lines the surface is the flat facets of the stitched triangles (interpolated, not
    measured) and a part the source saw with no point (a thin arm between two lines) stays
    missing.

* *own copies* (off by default): one of the scan's own real objects, rotated or re-cast
  to a new place in the same scan while the original stays (the instance rotate-paste of
  PolarMix, Xiao et al. 2022), either as a share of the usual insertions
  (``own_object_share``) or on top of them, a number of copies of every own object of the
  chosen classes (``own_copies_per_object``). With a few real training scans
  a network can learn where each scan's objects stood: frame 000028's pedestrian, moved
  within its own scan, is found only near where it was labelled.

* *hard negatives* (off by default, ``hard_negatives_per_scan``): static things of a car's or
  a person's size that are no movable object — wall faces (garage fronts, gates, facade
  segments), low walls, bins, cabinets, benches, planters, bollards
  (:func:`dynmap.sim.clutter.clutter_model`) — ray-cast into the scan as synthetic objects
  are, at ``hard_negative_range_m``, after the movable objects (so a wall may hide one), and
  labelled **static**: where a network has learnt "a flat vertical face at 10 m is a car's
  side", they show it the same face that is not.

Labels: inserted movable-object points are dynamic (1), hard-negative points static (0);
``object_class`` says which class (codes of :data:`dynmap.model.object_bank.INSERT_CLASSES`)
and ``insert_source`` how each point came to be (:data:`INSERT_SOURCES`). With
``label_grow_m`` > 0 the scan's own points inside an inserted movable object's box grown by
that much (as KITTI box labels are) become dynamic too.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass, replace

import numpy as np
from pydantic import Field, field_validator, model_validator

from dynmap.config import Strict
from dynmap.model.insert_geometry import (
    GroundGrid,
    beam_elevation_table,
    cast_triangles,
    footprint_samples,
    point_beams,
    ray_box,
    rectangles_overlap,
)
from dynmap.model.object_bank import (
    CLASS_CODE,
    INSERT_CLASSES,
    STATIC_BOX,
    BankObject,
    ObjectBank,
    ObjectBox,
)
from dynmap.sensors import SensorModel
from dynmap.sim import materials as mt
from dynmap.sim.clutter import STATIC_KINDS, clutter_model
from dynmap.sim.materials import draw_weighted
from dynmap.sim.objects import (
    ObjectModel,
    car_model,
    cyclist_model,
    pedestrian_model,
    truck_model,
    van_model,
)
from dynmap.sim.raycast import cast_rays
from dynmap.sim.shapes import PrimitiveSet

#: ``insert_source`` codes: how a point of an augmented scan came to be.
INSERT_SOURCES: tuple[str, ...] = ("scan", "synthetic", "bank-rotate", "bank-resample",
                                   "hard-negative")
SRC_SCAN, SRC_SYNTHETIC, SRC_ROTATE, SRC_RESAMPLE, SRC_HARD_NEGATIVE = range(5)
#: Footprint of the recording car around the sensor (x from, x to, y from, y to) [m]:
#: nothing is placed on it.
EGO_FOOTPRINT = (-3.0, 2.0, -1.2, 1.2)

_FACTORIES = {"car": car_model, "van": van_model, "truck": truck_model,
              "pedestrian": pedestrian_model, "cyclist": cyclist_model}


def _refuse_unknown(keyed: dict, known, what: str = "classes") -> None:
    """ValueError naming the keys of ``keyed`` that are not in ``known``."""
    bad = [k for k in keyed if k not in known]
    if bad:
        raise ValueError(f"unknown {what} {bad}; known: {', '.join(known)}")


def _check_mix(mix: dict[str, float], known, what: str) -> dict[str, float]:
    """``mix`` (name -> relative frequency) if its names are known and its weights are >= 0
    with a positive sum; else ValueError."""
    _refuse_unknown(mix, known, what)
    if any(w < 0 for w in mix.values()) or sum(mix.values()) <= 0:
        raise ValueError(f"weights of {what} must be >= 0 with a positive sum")
    return mix


class InsertConfig(Strict):
    """Object insertion into real scans (module docstring); off unless ``enabled``."""

    enabled: bool = Field(False, description="Insert objects into the training scans.")
    probability: float = Field(0.5, ge=0, le=1, description="Chance that a scan gets objects.")
    objects_per_scan: tuple[int, int] = Field(
        (1, 4), description="Fewest and most objects per augmented scan (uniform).")
    synthetic_share: float = Field(
        0.5, ge=0, le=1, description="Share of objects made by the simulator; the rest come "
        "from the bank of real objects (all synthetic where there is no bank).")
    class_mix: dict[str, float] = Field(
        default_factory=lambda: {"car": 0.35, "van": 0.1, "truck": 0.05, "pedestrian": 0.3,
                                 "cyclist": 0.2},
        description="Relative frequency of car, van, truck, pedestrian, cyclist (bank draws "
        "fall back to the simulator for a class the bank lacks).")
    range_bands_m: list[tuple[float, float]] = Field(
        default_factory=lambda: [(5.0, 30.0), (30.0, 60.0)],
        description="Ranges an object's centre is drawn from (uniform in a band) [m].")
    range_band_weights: list[float] = Field(
        default_factory=lambda: [0.6, 0.4], description="Relative weight of each range band.")
    own_object_share: float = Field(
        0.0, ge=0, le=1, description="Share of the objects that are one of the scan's own "
        "real objects (class drawn by ``class_mix`` among those it holds), copied to a new "
        "place in the same scan (the original stays), as PolarMix's rotate-paste does: with "
        "few training scans the network otherwise learns *where* each scan's objects stood "
        "and takes the same object anywhere else in that scene for static. 0: a scan never "
        "receives its own objects; scans without real objects draw as usual.")
    own_copies_per_object: dict[str, int] = Field(
        default_factory=dict, description="Class -> copies: in a scan that draws insertion, "
        "every one of its own real objects of such a class is also copied this many times to "
        "new places in the same scan (the original stays), on top of the "
        "``objects_per_scan`` insertions (which ``own_object_share`` takes a share of). "
        "E.g. {pedestrian: 2, cyclist: 2}: the few real people are seen at more than the "
        "one place they stood without taking insertions away from other scans' objects. "
        "Empty: nothing more is drawn.")
    hard_negatives_per_scan: tuple[int, int] = Field(
        (0, 0), description="Fewest and most static hard negatives (uniform) ray-cast into a "
        "scan that draws insertion, after its movable objects, labelled static: wall faces "
        "(garage fronts, gates), low walls, street furniture (``hard_negative_mix``). "
        "(0, 0): none, and nothing more is drawn.")
    hard_negative_mix: dict[str, float] = Field(
        default_factory=lambda: {"wall_face": 0.5, "low_wall": 0.1, "cabinet": 0.1,
                                 "wheelie_bin": 0.1, "bench": 0.05, "planter": 0.05,
                                 "bollard": 0.05, "bike_stand": 0.05},
        description="Relative frequency of each hard-negative kind "
        "(:data:`dynmap.sim.clutter.STATIC_KINDS`).")
    hard_negative_range_m: tuple[float, float] = Field(
        (5.0, 20.0), description="Horizontal distances a hard negative's centre is drawn "
        "from (uniform) [m]: where cars stand close enough to show their side.")
    bank_resample_share: float = Field(
        0.5, ge=0, le=1, description="Share of bank objects moved to a new range and re-cast "
        "(the rest are rotated about the sensor's axis, keeping their range).")
    resample_min_range_ratio: float = Field(
        1.0, gt=0, description="A re-cast bank object goes at least this times its own range "
        "(>= 1: only thinned out by the sensor model; < 1: may come nearer, its surface "
        "then interpolated between the source's scan lines).")
    mirror_probability: float = Field(0.5, ge=0, le=1, description="Chance to mirror a bank "
                                      "object left-right (keeps ranges, elevations, beams).")
    aligned_yaw_share: float = Field(
        0.7, ge=0, le=1, description="Share of simulated objects heading along or across "
        "the x axis (±5°, as on roads and parking rows); the rest get any yaw.")
    max_tries: int = Field(20, ge=1, description="Places tried per object before it is "
                           "skipped.")
    min_points: int = Field(5, ge=1, description="Fewest visible points of an inserted "
                            "object (else the place is rejected).")
    labelled_ground_only: bool = Field(
        True, description="Place objects only on ground the scan's labels know (not ignore): "
        "box-labelled scans have labels only in the camera's view.")
    clearance_m: float = Field(0.3, ge=0, description="Free margin around (and above) the "
                               "object's box that must hold no return [m].")
    ground_tolerance_m: float = Field(0.2, gt=0, description="Returns within this of the "
                                      "ground height count as ground [m].")
    max_ground_spread_m: float = Field(
        0.3, gt=0, description="Largest height difference of the ground under a footprint "
        "(kerbs pass, steps and slopes do not) [m].")
    max_ground_offset_m: float = Field(
        1.5, gt=0, description="The ground must lie within this of the mount height below "
        "the sensor (not on a wall or a roof) [m].")
    max_ground_step_m: float = Field(
        0.2, ge=0, description="Rotated bank objects: most their base may move up or down "
        "to meet the new ground (keeps elevations nearly exact) [m].")
    max_occupied: int = Field(2, ge=0, description="Returns tolerated inside the grown "
                              "object volume (stray points, dust).")
    max_blocked_share: float = Field(
        0.7, ge=0, le=1, description="Largest share of the beams through the object's volume "
        "that may end in front of it.")
    min_seen_beams: int = Field(
        3, ge=0, description="Fewest beams that show the place free: returns from the ground "
        "inside the footprint plus beams through the object's volume that return from behind "
        "it (not in the shadow of something closer).")
    occlusion_tolerance_m: float = Field(
        0.1, ge=0, description="Rotated bank objects: range margin of the pixel-level "
        "occlusion test [m].")
    min_empty_elevation_deg: float = Field(
        -16.0, description="Empty pixels below this elevation hit the ego vehicle and are "
        "not cast [deg].")
    range_noise_m: float = Field(0.02, ge=0, description="Range noise (std) of new returns "
                                 "[m] (the simulated HDL-64E's).")
    dropout: float = Field(0.004, ge=0, lt=1, description="Chance that a new return drops "
                           "out at random.")
    label_grow_m: float = Field(
        0.0, ge=0, description="Also label the scan's own points inside an inserted box grown "
        "by this horizontally dynamic (KITTI box labels grow 0.4 m) [m].")
    bank_min_points: int = Field(10, ge=1, description="Bank: fewest points of a real object.")
    bank_ground_cut_m: float = Field(0.12, ge=0, description="Bank: points this close to the "
                                     "ground under a box are ground, not object [m].")
    bank_box_margin_m: float = Field(0.1, ge=0, description="Bank: horizontal margin around "
                                     "a label box (mirrors, noise) [m].")

    @field_validator("class_mix")
    @classmethod
    def _classes(cls, v: dict[str, float]) -> dict[str, float]:
        return _check_mix(v, _FACTORIES, "classes")

    @field_validator("own_copies_per_object")
    @classmethod
    def _copies(cls, v: dict[str, int]) -> dict[str, int]:
        _refuse_unknown(v, _FACTORIES)
        if any(n < 0 for n in v.values()):
            raise ValueError(f"copies per object must be >= 0, got {v}")
        return v

    @field_validator("hard_negative_mix")
    @classmethod
    def _kinds(cls, v: dict[str, float]) -> dict[str, float]:
        return _check_mix(v, STATIC_KINDS, "hard-negative kinds")

    @model_validator(mode="after")
    def _check(self) -> InsertConfig:
        lo, hi = self.objects_per_scan
        if not 1 <= lo <= hi:
            raise ValueError(f"objects_per_scan must satisfy 1 <= lo <= hi, got {lo}, {hi}")
        lo, hi = self.hard_negatives_per_scan
        if not 0 <= lo <= hi:
            raise ValueError(f"hard_negatives_per_scan must satisfy 0 <= lo <= hi, got {lo}, "
                             f"{hi}")
        a, b = self.hard_negative_range_m
        if not 2.0 <= a < b:
            raise ValueError(f"hard_negative_range_m must satisfy 2 <= from < to, got ({a}, "
                             f"{b})")
        if not self.range_bands_m or len(self.range_bands_m) != len(self.range_band_weights):
            raise ValueError("range_bands_m and range_band_weights need the same, non-zero "
                             "length")
        for a, b in self.range_bands_m:
            if not 2.0 <= a < b:
                raise ValueError(f"a range band must satisfy 2 <= from < to, got ({a}, {b})")
        if any(w < 0 for w in self.range_band_weights) or sum(self.range_band_weights) <= 0:
            raise ValueError("range band weights must be >= 0 with a positive sum")
        return self

    def bank_options(self) -> dict:
        """Keyword arguments of :func:`dynmap.model.object_bank.build_object_bank`."""
        return {"min_points": self.bank_min_points, "ground_cut": self.bank_ground_cut_m,
                "box_margin": self.bank_box_margin_m}


@dataclass(frozen=True)
class PlacedObject:
    """What one insertion did.

    Attributes:
        box: the object's box in the augmented scan (base on the ground there).
        source: ``synthetic``, ``bank-rotate``, ``bank-resample`` or ``hard-negative``
            (box class :data:`~dynmap.model.object_bank.STATIC_BOX`).
        points: visible points it added (an object inserted later may hide some).
        removed: scan points it hid (or that stood inside it).
        bank_source: key of the scan a bank object came from (None for synthetic).
    """

    box: ObjectBox
    source: str
    points: int
    removed: int
    bank_source: Hashable = None


@dataclass(frozen=True, eq=False)
class InsertResult:
    """An augmented scan. Scan points kept come first, in their order; new points follow.

    Attributes:
        points: (M, 3) float32 sensor frame [m].
        intensity: (M,) float32, or None where the input had none.
        ring: (M,) int16 beam row, or None where the input had none.
        labels: (M,) uint8 0 static / 1 dynamic / 2 ignore.
        object_class: (M,) uint8 class code of the inserted object a point belongs to
            (:data:`~dynmap.model.object_bank.INSERT_CLASSES`; 0 none).
        insert_source: (M,) uint8 :data:`INSERT_SOURCES` code (0: the scan's own point).
        scan_index: (M,) int64 index of the scan's own points in the input, −1 for new ones
            (to carry other per-point data through the augmentation).
        objects: the insertions made.
        skipped: objects that found no free place.
    """

    points: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    labels: np.ndarray
    object_class: np.ndarray
    insert_source: np.ndarray
    scan_index: np.ndarray
    objects: tuple[PlacedObject, ...] = ()
    skipped: int = 0

    @property
    def inserted(self) -> np.ndarray:
        """(M,) bool: the point belongs to an inserted object."""
        return self.insert_source > 0


# ----------------------------------------------------------------------------- beams


def column_of(azimuth: np.ndarray | float, cols: int) -> np.ndarray:
    """Range-image column of an azimuth [rad] (:mod:`dynmap.sensors` convention)."""
    c = np.floor((0.5 - np.asarray(azimuth, dtype=np.float64) / (2 * np.pi)) * cols)
    return np.mod(c, cols).astype(np.int64)


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(eq=False)
class ScanBeams:
    """A scan as beams (its points and its empty pixels), the state insertions change.

    Beam i < N is scan point i; beams N … N + E − 1 are the empty pixels cast; later beams
    are returns added off the scan's beams (rotated bank objects). ``order`` lists the first
    N + E beams by column (``col_start`` indexes it). A beam without return has range inf;
    a removed point becomes one.

    Attributes:
        dirs: (B, 3) float64 unit directions, sensor frame.
        ranges: (B,) float64 [m], inf: no return.
        xyz: (B, 3) float32 the return's point [m] (the scan's own coordinates for its points).
        intensity: (B,) float32.
        labels: (B,) uint8 (2 for empty pixels).
        rows, cols: (B,) int64 beam row (−1: outside the elevation table) and column.
        object_class, source: (B,) uint8 per-beam codes as in :class:`InsertResult`.
        table: (rows,) float64 elevation [deg] of every beam.
        bounds: (rows + 1,) float64 elevation boundaries [rad], decreasing, for new points.
        ordered: the scan came with beam indices.
        label_cols: (K,) int64 columns that hold labelled (not ignore) returns.
        n_points, n_base: N and N + E.
        ground: the scan's ground (:class:`~dynmap.model.insert_geometry.GroundGrid`).
    """

    sensor: SensorModel
    dirs: np.ndarray
    ranges: np.ndarray
    xyz: np.ndarray
    intensity: np.ndarray
    labels: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    object_class: np.ndarray
    source: np.ndarray
    table: np.ndarray
    bounds: np.ndarray
    ordered: bool
    label_cols: np.ndarray
    order: np.ndarray
    col_start: np.ndarray
    n_points: int
    n_base: int
    ground: GroundGrid

    @classmethod
    def build(cls, points: np.ndarray, intensity: np.ndarray | None, ring: np.ndarray | None,
              labels: np.ndarray, sensor: SensorModel, min_empty_elevation_deg: float = -16.0
              ) -> ScanBeams:
        """The beams of a scan (module docstring)."""
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        n = len(pts)
        rows_n, cols_n = sensor.shape
        rng, dirs, col, row, elev = point_beams(pts, ring, sensor.row_boundaries_rad(), cols_n)
        ok = row >= 0
        table = beam_elevation_table(elev, row, np.asarray(sensor.elevations_deg))
        if ring is not None:  # new points go to the beam of nearest elevation
            el = np.radians(table)
            step = (el[0] - el[-1]) / max(rows_n - 1, 1)
            bounds = np.concatenate([[el[0] + step], 0.5 * (el[:-1] + el[1:]),
                                     [el[-1] - step]])
        else:
            bounds = sensor.row_boundaries_rad()
        # empty pixels that are beams: in a swept column, not a lone gap between two returns,
        # above the ego vehicle
        occ = np.zeros((rows_n, cols_n), bool)
        occ[row[ok], col[ok]] = True
        empty = ~occ & occ.any(0)[None, :]
        gap = empty & np.roll(occ, 1, axis=1) & np.roll(occ, -1, axis=1)
        empty &= ~gap & (table >= min_empty_elevation_deg)[:, None]
        er, ec = np.nonzero(empty)
        az = sensor.azimuth_of_column(ec)
        el = np.radians(table[er])
        edirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        m = len(er)
        labels = np.asarray(labels, dtype=np.uint8)
        inten = (np.zeros(n, np.float32) if intensity is None
                 else np.asarray(intensity, dtype=np.float32))
        all_cols = np.concatenate([col, ec])
        order = np.argsort(all_cols.astype(np.int16), kind="stable")  # radix sort
        col_start = np.concatenate([[0], np.cumsum(np.bincount(all_cols, minlength=cols_n))])
        return cls(
            sensor=sensor, dirs=np.concatenate([dirs, edirs]),
            ranges=np.concatenate([rng, np.full(m, np.inf)]),
            xyz=np.concatenate([pts, np.zeros((m, 3), np.float32)]),
            intensity=np.concatenate([inten, np.zeros(m, np.float32)]),
            labels=np.concatenate([labels, np.full(m, 2, np.uint8)]),
            rows=np.concatenate([row, er]), cols=all_cols,
            object_class=np.zeros(n + m, np.uint8), source=np.zeros(n + m, np.uint8),
            table=table, bounds=bounds, ordered=ring is not None,
            label_cols=np.unique(col[(labels != 2) & ok]), order=order, col_start=col_start,
            n_points=n, n_base=n + m,
            ground=GroundGrid.build(pts, sensor.mount_height, max_range=sensor.max_range))

    def row_of(self, points: np.ndarray) -> np.ndarray:
        """(K,) int64 beam row of new points by elevation (−1 outside the table)."""
        return point_beams(points, None, self.bounds, self.sensor.cols)[3]

    def window(self, box: ObjectBox, grow: float, z0: float, z1: float) -> np.ndarray:
        """(K,) int64 beams that may pass through ``box`` grown by ``grow`` horizontally,
        between heights ``z0`` and ``z1`` [m] (a superset: azimuth and elevation bounds)."""
        cols_n = self.sensor.cols
        corners = box.corners(grow)
        rel = _wrap(np.arctan2(corners[:, 1], corners[:, 0]) - box.azimuth)
        first = int(column_of(box.azimuth + rel.max(), cols_n)) - 1
        span = (int(column_of(box.azimuth + rel.min(), cols_n)) + 1 - first) % cols_n
        if span + 1 >= cols_n or rel.max() - rel.min() >= np.pi:
            idx = np.arange(len(self.ranges))
        else:
            first %= cols_n
            last = first + span
            cs = self.col_start
            if last < cols_n:
                idx = self.order[cs[first]:cs[last + 1]]
            else:  # the window wraps past the last column
                idx = np.concatenate([self.order[cs[first]:], self.order[:cs[last - cols_n + 1]]])
            extra = np.arange(self.n_base, len(self.ranges))
            if len(extra):
                idx = np.concatenate([idx, extra[(self.cols[extra] - first) % cols_n <= span]])
        dist = box.distance
        half = math.hypot(box.size[0] / 2 + grow, box.size[1] / 2 + grow)
        d_min, d_max = max(dist - half, 0.3), dist + half
        el_lo = math.atan2(z0, d_min if z0 < 0 else d_max)
        el_hi = math.atan2(z1, d_min if z1 > 0 else d_max)
        sz = self.dirs[idx, 2]
        return idx[(sz >= math.sin(el_lo) - 1e-9) & (sz <= math.sin(el_hi) + 1e-9)]

    def append(self, xyz: np.ndarray, intensity: np.ndarray, rows: np.ndarray,
               object_class: int, source: int) -> None:
        """Add returns that are not on an existing beam (rotated bank objects)."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        r = np.linalg.norm(p, axis=1)
        k = len(p)
        self.dirs = np.concatenate([self.dirs, p / r[:, None]])
        self.ranges = np.concatenate([self.ranges, r])
        self.xyz = np.concatenate([self.xyz, p.astype(np.float32)])
        self.intensity = np.concatenate([self.intensity, np.asarray(intensity, np.float32)])
        self.labels = np.concatenate([self.labels, np.ones(k, np.uint8)])
        self.rows = np.concatenate([self.rows, np.asarray(rows, dtype=np.int64)])
        self.cols = np.concatenate([self.cols, column_of(np.arctan2(p[:, 1], p[:, 0]),
                                                         self.sensor.cols)])
        self.object_class = np.concatenate([self.object_class,
                                            np.full(k, object_class, np.uint8)])
        self.source = np.concatenate([self.source, np.full(k, source, np.uint8)])

    def set_returns(self, idx: np.ndarray, ranges: np.ndarray, intensity: np.ndarray,
                    object_class: int, source: int, label: int = 1) -> None:
        """Beams ``idx`` now return from an inserted object at ``ranges`` (inf: the object
        took the beam but gave no return), labelled ``label``."""
        r = np.asarray(ranges, dtype=np.float64)
        self.ranges[idx] = r
        fin = np.isfinite(r)
        self.xyz[idx[fin]] = (self.dirs[idx[fin]] * r[fin, None]).astype(np.float32)
        self.intensity[idx] = intensity
        self.labels[idx] = label
        self.object_class[idx] = object_class
        self.source[idx] = source

    def remove(self, idx: np.ndarray) -> None:
        """Beams ``idx`` lose their return (hidden by, or inside, an inserted object)."""
        self.ranges[idx] = np.inf

    def result(self, ring_out: bool, intensity_out: bool, objects: list[PlacedObject],
               skipped: int) -> InsertResult:
        """The augmented scan: the scan's kept points in their order, then the new ones."""
        fin = np.isfinite(self.ranges)
        own = np.nonzero(fin[:self.n_points] & (self.source[:self.n_points] == SRC_SCAN))[0]
        new = np.nonzero(fin & (self.source != SRC_SCAN))[0]
        take = np.concatenate([own, new])
        return InsertResult(
            points=self.xyz[take], intensity=self.intensity[take] if intensity_out else None,
            ring=self.rows[take].astype(np.int16) if ring_out else None,
            labels=self.labels[take], object_class=self.object_class[take],
            insert_source=self.source[take],
            scan_index=np.concatenate([own, np.full(len(new), -1)]).astype(np.int64),
            objects=tuple(objects), skipped=skipped)


# ----------------------------------------------------------------------------- sensor model


def _falloff(ranges: np.ndarray) -> np.ndarray:
    """The simulator's range fall-off of reported intensity (:mod:`dynmap.sim.materials`)."""
    return 1.0 / (1.0 + (np.asarray(ranges) / mt.R_FALL) ** 4)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50.0, 50.0)))


def material_returns(rho: np.ndarray, material: np.ndarray, cos_incidence: np.ndarray,
                     ranges: np.ndarray, rng: np.random.Generator, dropout: float = 0.004
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Which hits on simulated surfaces return, and their intensity (the simulator's
    material model, :mod:`dynmap.sim.materials`).

    Args:
        rho: (K,) reflectivity; material: (K,) material index; cos_incidence: (K,) |cos| of
            the angle between beam and surface normal; ranges: (K,) [m].
        dropout: chance of a random dropout.

    Returns:
        kept: (K,) bool (random, material and weak-return dropouts removed); intensity:
        (K,) float32 in [0, 1], multiples of 0.01.
    """
    tab = mt.material_table()
    cos = np.clip(cos_incidence, 0.0, 1.0)
    r = np.maximum(ranges, 1.0)
    power = rho * (mt.BACKSCATTER + (1.0 - mt.BACKSCATTER) * cos) / r ** 2
    log_power = np.log(np.maximum(power, 1e-300))
    p_seen = _sigmoid((log_power - math.log(mt.P_MIN)) / mt.LOG_SOFTNESS)
    p_drop = 1.0 - (1.0 - dropout) * (1.0 - tab["p_drop"][material]) * p_seen
    kept = rng.random(len(rho)) >= p_drop
    k, e = tab["ambient"][material], tab["exponent"][material]
    value = (rho * (k + (1.0 - k) * cos ** e) * _falloff(ranges)
             * (1.0 + tab["rel_noise"][material] * rng.standard_normal(len(rho))))
    p_weak = _sigmoid((math.log(mt.ZERO_POWER * mt.P_MIN) - log_power) / mt.LOG_SOFTNESS)
    p_zero = 1.0 - (1.0 - tab["p_zero"][material]) * (1.0 - p_weak)
    value = np.where(rng.random(len(rho)) < p_zero, 0.0, np.clip(value, 0.0, 1.0))
    return kept, (np.round(value / 0.01) * 0.01).astype(np.float32)


# ----------------------------------------------------------------------------- placement


class ScanInserter:
    """Inserts objects into one scan, one after the other (module docstring).

    Each ``synthetic`` / ``bank_*`` call places one object: at a given place (one try), or
    at up to ``max_tries`` random ones; it returns what it did, or None where no place was
    free. Later objects see the earlier ones (they occlude, and occupy their place).
    :meth:`result` gives the augmented scan.

    Args:
        points, intensity, ring, labels, sensor: the scan (as :func:`insert_objects`).
        config: the insertion settings.
        rng: every random draw.
    """

    def __init__(self, points: np.ndarray, intensity: np.ndarray | None,
                 ring: np.ndarray | None, labels: np.ndarray, sensor: SensorModel,
                 config: InsertConfig, rng: np.random.Generator) -> None:
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        labels = np.asarray(labels, dtype=np.uint8)
        if labels.shape != (len(pts),):
            raise ValueError(f"labels must be ({len(pts)},), got {labels.shape}")
        for name, arr in (("ring", ring), ("intensity", intensity)):
            if arr is not None and np.shape(arr) != (len(pts),):
                raise ValueError(f"{name} must be ({len(pts)},), got {np.shape(arr)}")
        if not np.isfinite(pts).all():
            raise ValueError("points must be finite")
        self.beams = ScanBeams.build(pts, intensity, ring, labels, sensor,
                                     config.min_empty_elevation_deg)
        self.config, self.rng = config, rng
        self.placed: list[PlacedObject] = []
        self._has_ring, self._has_intensity = ring is not None, intensity is not None
        self._candidates: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def sensor(self) -> SensorModel:
        return self.beams.sensor

    def result(self, skipped: int = 0) -> InsertResult:
        """The augmented scan (``skipped``: objects the caller could not place)."""
        return self.beams.result(self._has_ring, self._has_intensity, self.placed, skipped)

    # -- draws

    def _cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Sector and bin of every ground-grid cell with a known ground height in a sector
        the labels cover (where objects may go), computed once per scan."""
        if self._candidates is None:
            g = self.beams.ground
            n_sectors = g.height.shape[0]
            ok_sector = np.ones(n_sectors, bool)
            if self.config.labelled_ground_only:
                labelled = np.zeros(self.sensor.cols, bool)
                labelled[self.beams.label_cols] = True
                mid = -np.pi + (np.arange(n_sectors) + 0.5) * 2 * np.pi / n_sectors
                ok_sector = labelled[column_of(mid, self.sensor.cols)]
            s, b = np.nonzero(np.isfinite(g.height) & ok_sector[:, None])
            self._candidates = (s, b)
        return self._candidates

    def draw_place(self, distance: float | None = None, min_distance: float = 0.0,
                   band: tuple[float, float] | None = None) -> tuple[float, float] | None:
        """(horizontal distance [m], azimuth [rad]) of a candidate place: a random ground cell
        with a known height in a range band (``range_bands_m``, or ``band``), beyond
        ``min_distance`` (or at ``distance``), and a random spot in it; None where there is
        none."""
        c = self.config
        s, b = self._cells()
        bin_m = self.beams.ground.bin_m
        if distance is None:
            bands, weights = ((c.range_bands_m, c.range_band_weights) if band is None
                              else ([band], [1.0]))
            bands = [(max(lo, min_distance), hi) for lo, hi in bands]
            w = np.array([wt if lo < hi else 0.0
                          for (lo, hi), wt in zip(bands, weights, strict=True)])
            if w.sum() <= 0:
                return None
            lo, hi = bands[int(self.rng.choice(len(w), p=w / w.sum()))]
        else:
            lo = hi = distance
        pick = np.nonzero(((b + 1) * bin_m > lo) & (b * bin_m <= hi))[0]
        if not len(pick):
            return None
        k = pick[int(self.rng.integers(len(pick)))]
        r = distance if distance is not None else float(self.rng.uniform(
            max(lo, b[k] * bin_m), min(hi, (b[k] + 1) * bin_m)))
        width = 2 * np.pi / self.beams.ground.height.shape[0]
        return r, float(-np.pi + (s[k] + self.rng.random()) * width)

    # -- the scan's ground and free space

    def ground_at(self, box: ObjectBox) -> float | None:
        """Ground height under ``box``'s footprint [m]: the median of the scan's ground
        heights there; None where less than half of the footprint has one, or it is not flat
        (10–90 % spread above ``max_ground_spread_m`` plus 0.5 % of the range, for the sparse
        rings far away)."""
        c = self.config
        h = self.beams.ground.height_at(footprint_samples(box.center, box.size[0], box.size[1],
                                                          box.yaw))
        known = h[np.isfinite(h)]
        limit = c.max_ground_spread_m + 0.005 * box.distance
        if 2 * len(known) < len(h) or np.subtract(*np.percentile(known, [90, 10])) > limit:
            return None
        g = float(np.median(known))
        if abs(g + self.sensor.mount_height) > c.max_ground_offset_m:
            return None
        return g

    def free(self, box: ObjectBox) -> bool:
        """Whether the scan shows free ground for ``box`` (based on the ground already)."""
        c = self.config
        ego = np.array([[EGO_FOOTPRINT[0], EGO_FOOTPRINT[2]], [EGO_FOOTPRINT[1], EGO_FOOTPRINT[2]],
                        [EGO_FOOTPRINT[1], EGO_FOOTPRINT[3]], [EGO_FOOTPRINT[0], EGO_FOOTPRINT[3]]])
        foot = box.corners(c.clearance_m)
        if rectangles_overlap(foot, ego):
            return False
        if any(rectangles_overlap(foot, p.box.corners(c.clearance_m)) for p in self.placed):
            return False
        b = self.beams
        z0 = box.base_z + c.ground_tolerance_m
        z1 = box.base_z + box.size[2] + c.clearance_m
        idx = b.window(box, c.clearance_m, box.base_z - 1.0, z1)
        t_in, t_out = ray_box(np.zeros(3), b.dirs[idx], box.center, z0, z1,
                              box.size[0] / 2 + c.clearance_m, box.size[1] / 2 + c.clearance_m,
                              box.yaw)
        through = (t_in <= t_out) & (t_out > 0)
        t_in = np.maximum(t_in, 0.0)
        r = b.ranges[idx]
        occupied = through & (r >= t_in) & (r <= t_out)
        blocked = through & (r < t_in)
        if not through.any() or occupied.sum() > c.max_occupied:
            return False
        if blocked.sum() > c.max_blocked_share * through.sum():
            return False
        fin = np.isfinite(r)
        # returns under the footprint below the ground estimate: the object would float
        below = fin & box.contains(b.xyz[idx], 0.0, -1.0, -c.ground_tolerance_m - box.size[2])
        if below.sum() > c.max_occupied:
            return False
        known = b.labels[idx] == 0 if c.labelled_ground_only else b.labels[idx] != 1
        ground = fin & known & box.contains(b.xyz[idx], 0.0, -c.ground_tolerance_m,
                                            c.ground_tolerance_m - box.size[2])
        behind = through & fin & (r > t_out)
        return int(ground.sum() + behind.sum()) >= c.min_seen_beams

    def place(self, box: ObjectBox, ground_ref: float | None = None) -> ObjectBox | None:
        """``box`` on the scan's ground if that is free, else None; with ``ground_ref`` the
        ground may differ from it by at most ``max_ground_step_m``."""
        if box.distance < 1.0:
            return None
        g = self.ground_at(box)
        if g is None:
            return None
        if ground_ref is not None and abs(g - ground_ref) > self.config.max_ground_step_m:
            return None
        placed = replace(box, base_z=g)
        return placed if self.free(placed) else None

    def clear_inside(self, box: ObjectBox) -> np.ndarray:
        """Remove the scan's returns inside the object's box (above the ground)."""
        b = self.beams
        idx = b.window(box, 0.0, box.base_z, box.base_z + box.size[2])
        idx = idx[np.isfinite(b.ranges[idx]) & (b.source[idx] == SRC_SCAN)]
        inside = idx[box.contains(b.xyz[idx], 0.0, self.config.ground_tolerance_m, 0.0)]
        b.remove(inside)
        return inside

    def finish(self, box: ObjectBox, source: str, points: int, removed: int,
               bank_source: Hashable = None) -> PlacedObject:
        removed += len(self.clear_inside(box))
        self.placed.append(PlacedObject(box, source, points, removed, bank_source))
        return self.placed[-1]

    # -- new returns along the scan's beams

    def noisy(self, t: np.ndarray) -> np.ndarray:
        return t + self.config.range_noise_m * self.rng.standard_normal(len(t))

    def commit_returns(self, idx: np.ndarray, ranges: np.ndarray, intensity: np.ndarray,
                       kept: np.ndarray, cls: str, source: int) -> tuple[int, int]:
        """Beams ``idx`` now end on the object (static for :data:`STATIC_BOX`, dynamic
        otherwise); returns (new points, scan points hidden)."""
        b = self.beams
        kept = kept & (ranges >= self.sensor.min_range) & (ranges <= self.sensor.max_range)
        hidden = int((np.isfinite(b.ranges[idx]) & (b.source[idx] == SRC_SCAN)).sum())
        static = cls == STATIC_BOX
        b.set_returns(idx, np.where(kept, ranges, np.inf), intensity,
                      0 if static else CLASS_CODE[cls], source, label=0 if static else 1)
        return int(kept.sum()), hidden

    # -- the ways in

    def synthetic(self, cls: str, place: tuple[float, float] | None = None,
                  yaw: float | None = None, model: ObjectModel | None = None
                  ) -> PlacedObject | None:
        """A simulator object of class ``cls`` (or ``model``) at ``place`` = (horizontal
        distance [m], azimuth [rad]) heading ``yaw`` [rad], or at random ones."""
        if model is None:
            model = _FACTORIES[cls](self.rng)
        phase = float(self.rng.uniform(0, 2 * np.pi)) if model.animated else 0.0
        return self._cast(cls, model.parts(phase), model.size, place, yaw, None)

    def hard_negative(self, kind: str, place: tuple[float, float] | None = None,
                      yaw: float | None = None) -> PlacedObject | None:
        """A static hard negative of ``kind`` (:data:`~dynmap.sim.clutter.STATIC_KINDS`) at
        ``place`` = (horizontal distance [m], azimuth [rad]) heading ``yaw`` [rad], or at
        random ones in ``hard_negative_range_m``; its points are labelled static."""
        parts, size = clutter_model(kind, self.rng)
        return self._cast(STATIC_BOX, parts, size, place, yaw,
                          self.config.hard_negative_range_m)

    def _cast(self, cls: str, parts: PrimitiveSet, size: tuple[float, float, float],
              place: tuple[float, float] | None, yaw: float | None,
              band: tuple[float, float] | None) -> PlacedObject | None:
        """Simulator ``parts`` (object frame, base on z = 0, inside a box of ``size``
        centred on the origin) placed and ray-cast along the scan's beams (``synthetic``,
        ``hard_negative``)."""
        c = self.config
        static = cls == STATIC_BOX
        length, width, height = size
        for _ in range(1 if place is not None else c.max_tries):
            where = place if place is not None else self.draw_place(band=band)
            if where is None:
                continue
            r, az = where
            heading = yaw
            if heading is None and self.rng.random() < c.aligned_yaw_share:
                heading = 0.5 * np.pi * int(self.rng.integers(4)) + np.radians(
                    self.rng.normal(0.0, 5.0))
            elif heading is None:
                heading = float(self.rng.uniform(-np.pi, np.pi))
            box = self.place(ObjectBox(cls, (r * math.cos(az), r * math.sin(az)), 0.0,
                                       (length, width, height), float(heading)))
            if box is None:
                continue
            b = self.beams
            idx = b.window(box, 0.05, box.base_z - 0.05, box.base_z + height + 0.05)
            prims = parts.transformed(box.center[0], box.center[1], box.yaw)
            hits = cast_rays(np.array([0.0, 0.0, -box.base_z]), b.dirs[idx], prims,
                             t_max=self.sensor.max_range, ground_z=None,
                             seed=int(self.rng.integers(1 << 62)))
            hit = (hits.hit >= 0) & (hits.t < b.ranges[idx])
            idx, t, k = idx[hit], hits.t[hit], hits.hit[hit]
            cos = np.abs(np.einsum("ij,ij->i", hits.normal[hit], b.dirs[idx]))
            r_meas = self.noisy(t)
            kept, inten = material_returns(prims.rho[k].astype(np.float64), prims.material[k],
                                           cos, r_meas, self.rng, c.dropout)
            if int(kept.sum()) < c.min_points:
                continue
            n, hidden = self.commit_returns(idx, r_meas, inten, kept, cls,
                                            SRC_HARD_NEGATIVE if static else SRC_SYNTHETIC)
            return self.finish(box, "hard-negative" if static else "synthetic", n, hidden)
        return None

    def _bank_pose(self, obj: BankObject, azimuth: float, distance: float | None,
                   mirror: bool) -> tuple[ObjectBox, np.ndarray]:
        """The bank object's box and (M, 3) points turned onto ``azimuth`` (and moved to the
        horizontal ``distance``), base still at its own ground."""
        p = obj.points.astype(np.float64)
        cx, cy = obj.box.center
        yaw = obj.box.yaw
        if mirror:
            p = p * np.array([1.0, -1.0, 1.0])
            cy, yaw = -cy, -yaw
        d = azimuth - math.atan2(cy, cx)
        c, s = math.cos(d), math.sin(d)
        q = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], 1)
        center = (c * cx - s * cy, s * cx + c * cy)
        if distance is not None:
            scale = distance / max(math.hypot(*center), 1e-9)
            shift = (center[0] * (scale - 1.0), center[1] * (scale - 1.0))
            q[:, 0] += shift[0]
            q[:, 1] += shift[1]
            center = (center[0] + shift[0], center[1] + shift[1])
        return replace(obj.box, center=center, yaw=float(_wrap(yaw + d))), q

    def bank_rotate(self, obj: BankObject, azimuth: float | None = None,
                    mirror: bool | None = None) -> PlacedObject | None:
        """A bank object turned about the sensor's axis onto ``azimuth`` [rad] (or random
        ones), mirrored left-right first with ``mirror``; range, elevations and beams kept."""
        c = self.config
        b = self.beams
        if mirror is None:
            mirror = bool(self.rng.random() < c.mirror_probability)
        same_unit = (b.ordered and obj.has_ring and len(obj.table) == len(b.table)
                     and float(np.max(np.abs(obj.table - b.table))) < 0.25)
        for _ in range(1 if azimuth is not None else c.max_tries):
            if azimuth is None:
                where = self.draw_place(obj.box.distance)
                if where is None:
                    return None
            box, q = self._bank_pose(obj, where[1] if azimuth is None else azimuth, None,
                                     mirror)
            box = self.place(box, ground_ref=obj.ground_z)
            if box is None:
                continue
            q[:, 2] += box.base_z - obj.ground_z
            rows = obj.rows.astype(np.int64) if same_unit else b.row_of(q)
            qr = np.linalg.norm(q, axis=1)
            qkey = np.where(rows >= 0, rows * b.sensor.cols + column_of(
                np.arctan2(q[:, 1], q[:, 0]), b.sensor.cols), -1)
            idx = b.window(box, c.clearance_m, box.base_z - 0.05,
                           box.base_z + box.size[2] + 0.05)
            idx = idx[np.isfinite(b.ranges[idx])]
            tol = c.occlusion_tolerance_m
            hide = np.zeros(len(idx), bool)
            if len(obj.triangles):
                t_hit, _, _, _ = cast_triangles(np.zeros(3), b.dirs[idx], q, obj.triangles)
                hide = b.ranges[idx] > t_hit + tol
            tkey = np.where(b.rows[idx] >= 0, b.rows[idx] * b.sensor.cols + b.cols[idx], -1)
            front = _pixel_min(tkey[~hide], b.ranges[idx][~hide], qkey)
            visible = (qkey >= 0) & ~(front < qr - tol)  # rows < 0: outside the image
            hide |= b.ranges[idx] > _pixel_min(qkey[visible], qr[visible], tkey) + tol
            if int(visible.sum()) < c.min_points:
                continue
            gone = idx[hide]
            hidden = int((b.source[gone] == SRC_SCAN).sum())
            b.remove(gone)
            b.append(q[visible], obj.intensity[visible], rows[visible], CLASS_CODE[obj.cls],
                     SRC_ROTATE)
            return self.finish(box, "bank-rotate", int(visible.sum()), hidden, obj.source)
        return None

    def bank_resample(self, obj: BankObject, place: tuple[float, float] | None = None,
                      mirror: bool | None = None) -> PlacedObject | None:
        """A bank object moved to ``place`` = (horizontal distance [m], azimuth [rad]) (or
        random ones at least ``resample_min_range_ratio`` times its own distance) and
        re-cast along the scan's beams."""
        c = self.config
        b = self.beams
        if not len(obj.triangles):
            return None
        if mirror is None:
            mirror = bool(self.rng.random() < c.mirror_probability)
        own = obj.box.distance
        src_range = np.linalg.norm(obj.points.astype(np.float64), axis=1)
        for _ in range(1 if place is not None else c.max_tries):
            where = place if place is not None else self.draw_place(
                min_distance=c.resample_min_range_ratio * own)
            if where is None:
                return None
            r, az = where
            box, q = self._bank_pose(obj, az, r, mirror)
            box = self.place(box)
            if box is None:
                continue
            q[:, 2] += box.base_z - obj.ground_z
            idx = b.window(box, 0.05, box.base_z - 0.05, box.base_z + box.size[2] + 0.05)
            t, tri, u, v = cast_triangles(np.zeros(3), b.dirs[idx], q, obj.triangles)
            hit = (tri >= 0) & (t < b.ranges[idx])
            idx, t, tri, u, v = idx[hit], t[hit], tri[hit], u[hit], v[hit]
            # the nearest corner's intensity, with the range fall-off from there to here
            corner = obj.triangles[tri, np.argmax(np.stack([1.0 - u - v, u, v], 1), axis=1)]
            r_meas = self.noisy(t)
            inten = obj.intensity[corner] * _falloff(r_meas) / _falloff(src_range[corner])
            inten = (np.round(np.clip(inten, 0.0, 1.0) / 0.01) * 0.01).astype(np.float32)
            kept = self.rng.random(len(t)) >= c.dropout
            if int(kept.sum()) < c.min_points:
                continue
            n, hidden = self.commit_returns(idx, r_meas, inten, kept, obj.cls, SRC_RESAMPLE)
            return self.finish(box, "bank-resample", n, hidden, obj.source)
        return None

    def relabel(self) -> None:
        """The scan's own points in grown inserted boxes become dynamic (``label_grow_m``)."""
        g = self.config.label_grow_m
        b = self.beams
        for p in self.placed:
            if p.box.cls == STATIC_BOX:
                continue
            idx = b.window(p.box, g, p.box.base_z, p.box.base_z + p.box.size[2])
            idx = idx[np.isfinite(b.ranges[idx]) & (b.source[idx] == SRC_SCAN)]
            inside = idx[p.box.contains(b.xyz[idx], g)]
            b.labels[inside] = 1
            b.object_class[inside] = CLASS_CODE[p.box.cls]


def _pixel_min(keys: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(Q,) smallest of ``values`` whose key equals each ``query`` key (inf where none;
    negative keys never match)."""
    out = np.full(len(query), np.inf)
    keep = keys >= 0
    keys, values = keys[keep], values[keep]
    if not len(keys) or not len(query):
        return out
    order = np.lexsort((values, keys))
    ks, vs = keys[order], values[order]
    pos = np.searchsorted(ks, query)
    pos_ok = pos < len(ks)
    match = pos_ok & (ks[np.minimum(pos, len(ks) - 1)] == query) & (query >= 0)
    out[match] = vs[pos[match]]
    return out


def insert_objects(points: np.ndarray, intensity: np.ndarray | None, ring: np.ndarray | None,
                   labels: np.ndarray, sensor: SensorModel, config: InsertConfig,
                   rng: np.random.Generator, bank: ObjectBank | None = None,
                   exclude_source: Hashable = None) -> InsertResult:
    """Insert objects into one scan (module docstring).

    Args:
        points: (N, 3) float32 sensor frame [m], finite.
        intensity: (N,) float32 or None.
        ring: (N,) beam indices (the ordered path) or None (rows from the elevation).
        labels: (N,) uint8 0/1/2.
        sensor: rows, columns, mount height and range limits of the scan's sensor.
        config: what to insert and how (``enabled`` is the caller's switch, not read here).
        rng: every random draw.
        bank: real objects (:func:`dynmap.model.object_bank.build_object_bank`) or None.
        exclude_source: the scan's own key in the bank: its objects are not drawn as other
            scans' objects, only as its own copies (``own_object_share``,
            ``own_copies_per_object``).

    Returns:
        The augmented scan; the input unchanged (same values, new arrays) where the scan
        drew no insertion or no object found a place.
    """
    draw = rng.random() < config.probability
    lo, hi = config.objects_per_scan
    n_objects = int(rng.integers(lo, hi + 1)) if draw else 0
    ins = ScanInserter(points, intensity, ring, labels, sensor, config, rng)
    skipped = 0
    used: list[BankObject] = []
    for _ in range(n_objects):
        cls = draw_weighted(rng, config.class_mix)
        obj = None
        if (bank is not None and config.own_object_share > 0
                and rng.random() < config.own_object_share):
            obj = bank.draw_own(rng, exclude_source, config.class_mix, used)
        if obj is None and bank is not None and len(bank) and (
                rng.random() >= config.synthetic_share):
            obj = bank.draw(rng, cls, exclude_source, used)
        if obj is None:
            done = ins.synthetic(cls)
        else:
            done = _place_bank_object(ins, obj, config, rng)
            used.append(obj)
        skipped += done is None
    if draw and bank is not None and any(config.own_copies_per_object.values()):
        for obj in bank.own_objects(exclude_source, config.own_copies_per_object):
            for _ in range(config.own_copies_per_object[obj.cls]):
                skipped += _place_bank_object(ins, obj, config, rng) is None
    lo, hi = config.hard_negatives_per_scan
    if draw and hi > 0:
        for _ in range(int(rng.integers(lo, hi + 1))):
            skipped += ins.hard_negative(draw_weighted(rng, config.hard_negative_mix)) is None
    if config.label_grow_m > 0:
        ins.relabel()
    return ins.result(skipped)


def _place_bank_object(ins: ScanInserter, obj: BankObject, config: InsertConfig,
                       rng: np.random.Generator) -> PlacedObject | None:
    """Put a real object into ``ins``'s scan, re-cast (share ``bank_resample_share``, where
    it has a surface) or rotated, trying the other way where the first finds no place."""
    if len(obj.triangles) and rng.random() < config.bank_resample_share:
        return ins.bank_resample(obj) or ins.bank_rotate(obj)
    return ins.bank_rotate(obj) or ins.bank_resample(obj)


@dataclass(frozen=True, eq=False)
class Insertion:
    """Object insertion as :func:`dynmap.model.samples.scan_samples` applies it: the
    configuration and the bank of real objects (None: synthetic objects only)."""

    config: InsertConfig
    bank: ObjectBank | None = None

    def apply(self, points: np.ndarray, intensity: np.ndarray | None,
              ring: np.ndarray | None, labels: np.ndarray, sensor: SensorModel,
              rng: np.random.Generator, exclude_source: Hashable = None) -> InsertResult:
        """:func:`insert_objects` with this configuration and bank."""
        return insert_objects(points, intensity, ring, labels, sensor, self.config, rng,
                              self.bank, exclude_source)


__all__ = ["EGO_FOOTPRINT", "INSERT_CLASSES", "INSERT_SOURCES", "SRC_HARD_NEGATIVE",
           "InsertConfig", "InsertResult", "Insertion", "PlacedObject", "ScanBeams",
           "ScanInserter", "column_of", "insert_objects", "material_returns"]
