"""A segmentation evaluation's counts, added scan by scan, and its typed summary.

:class:`EvaluationTally` adds up, over scans, everything ``dynmap evaluate`` reports: the
pooled confusion matrix, one per scan, per distance band, per movable type, per SemanticKITTI
static class, per object, and the reliability bins. Tallies merge exactly (pooling several
datasets sums their counts; nothing is averaged). :meth:`EvaluationTally.summary` turns the
counts into :class:`Breakdown`, pydantic models with the definitions of :data:`DEFINITIONS`.

Points without a prediction (p = NaN: no pixel in the evaluated view) count as predicted
static in every count, as in the pooled IoU, and are left out of the calibration.

Undefined figures (a denominator of zero) are None, written as JSON ``null``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from dynmap.classes import DYNAMIC, IGNORE
from dynmap.config import Strict
from dynmap.evaluation.bootstrap import DEFAULT_CONFIDENCE, DEFAULT_RESAMPLES, bootstrap_iou
from dynmap.evaluation.breakdown import (
    RANGE_BAND_EDGES,
    SECTORS,
    azimuth_sector_index,
    band_names,
    grouped_confusion,
    range_band_index,
    recall,
)
from dynmap.evaluation.calibration import DEFAULT_BINS, ReliabilityCounts, reliability_counts
from dynmap.evaluation.iou import confusion_matrix, iou_dynamic, iou_mean, iou_static
from dynmap.evaluation.objects import GROUPS, MOVABLE_TYPES, SEMANTICKITTI_STATIC_NAMES
from dynmap.evaluation.thresholds import DEFAULT_STEPS, iou_by_threshold, threshold_counts

#: A KITTI-style object counts as detected when at least this share of its labelled points
#: is predicted dynamic.
DETECTED_FRACTION = 0.5

#: What every figure means (also written into metrics.json).
DEFINITIONS: dict[str, str] = {
    "pooled": "IoU on points over all scans: IoU_c = TP_c / (TP_c + FP_c + FN_c) for c = "
              "static, dynamic; mean = their mean; a point is predicted dynamic when "
              "p > threshold; label 2 (ignore) left out; points without a pixel in the view "
              "count as predicted static",
    "per_scan": "the pooled IoU counted on one scan",
    "per_class": "a binary network predicts no class, so false positives cannot be given a "
                 "class and no per-class IoU exists; per class (group of movable types) and "
                 "per type: recall = TP_c / (TP_c + FN_c) over the labelled points whose true "
                 "type is c (miss rate = 1 - recall), and the object detection rate = share "
                 "of the class's objects with at least "
                 f"{DETECTED_FRACTION:.0%} of their labelled points predicted dynamic "
                 "(objects with at least one labelled point). The false positives are "
                 "reported pooled (false_positive_rate = FP / (TN + FP)) and, for "
                 "SemanticKITTI, per static class",
    "per_type": "as per_class, per KITTI object type (the type of the grown box that holds "
                "the point) or SemanticKITTI class (moving-* apart)",
    "per_band": "the pooled IoU restricted to points whose range from the sensor (|x| in "
                "the sensor frame) lies in [lo, hi) m",
    "per_sector": "the pooled IoU restricted to points whose azimuth (counter-clockwise from "
                  "the sensor's x axis, x forward, y left) lies in the sector: front [-45, "
                  "45) degrees (the KITTI camera's side), left [45, 135), back, right [-135, "
                  "-45); box labels cover the front only",
    "calibration": "over labelled points that have a prediction: equal-width bins over "
                   f"p(dynamic) ({DEFAULT_BINS} by default: see bins); ECE = sum over bins "
                   "of (n_b / N) * |mean p_b - observed share of dynamic points_b|, weighted "
                   "by the points per bin; Brier = mean of (p - y)^2",
    "static_classes": "SemanticKITTI only: per static class, the share of its labelled "
                      "points predicted dynamic (where the false positives are)",
    "thresholds": "the pooled IoU had points been called dynamic where p > t, for t = 0.01, "
                  "0.02, ..., 0.99 (points without a pixel count as p = 0); best_threshold: "
                  "the t of the highest dynamic IoU on these frames themselves, so "
                  "optimistic for them: choose a threshold on other frames",
    "interval": "percentile bootstrap over scans: the measured scans drawn with replacement "
                f"({DEFAULT_RESAMPLES} times), their confusion matrices added up, the "
                f"{DEFAULT_CONFIDENCE:.0%} interval of the resulting pooled IoUs; how much "
                "the figure depends on which scans were measured (rough, and narrow, with "
                "few scans; one scan gives a point)",
    "objects": "one row per object with labelled points: KITTI box (grown as the labels "
               "are; a point in two boxes goes to the nearer centre) or SemanticKITTI "
               "instance; range_m = median range of its labelled points",
}


def _num(x: float) -> float | None:
    return None if x is None or math.isnan(x) else float(x)


class IoUCounts(Strict):
    """IoU and the confusion counts it comes from."""

    iou_static: float | None = Field(description="TN / (TN + FP + FN); None if undefined.")
    iou_dynamic: float | None = Field(description="TP / (TP + FP + FN); None if undefined.")
    iou_mean: float | None = Field(description="Mean of the defined IoUs.")
    tn: int = Field(description="Static points predicted static.")
    fp: int = Field(description="Static points predicted dynamic.")
    fn: int = Field(description="Dynamic points predicted static.")
    tp: int = Field(description="Dynamic points predicted dynamic.")

    @staticmethod
    def fields_of(cm: np.ndarray) -> dict:
        """The fields of a (2, 2) confusion matrix [[TN, FP], [FN, TP]]."""
        tn, fp, fn, tp = (int(v) for v in np.asarray(cm).ravel())
        return {"iou_static": _num(iou_static(cm)), "iou_dynamic": _num(iou_dynamic(cm)),
                "iou_mean": _num(iou_mean(cm)), "tn": tn, "fp": fp, "fn": fn, "tp": tp}


class ScanIoU(IoUCounts):
    """One scan's IoU."""

    frame_id: str = Field(description="The scan's name in the dataset.")


class BandIoU(IoUCounts):
    """IoU of the points in one distance band."""

    band: str = Field(description="e.g. '10–20 m'.")
    range_min_m: float = Field(description="Lower edge (inclusive) [m].")
    range_max_m: float | None = Field(description="Upper edge (exclusive) [m]; None = open.")
    points: int = Field(description="Labelled points in the band.")


class SectorIoU(IoUCounts):
    """IoU of the points in one azimuth sector."""

    sector: str = Field(description="front, left, back or right.")
    azimuth_from_deg: float = Field(description="Sector start (inclusive) [deg].")
    azimuth_to_deg: float = Field(description="Sector end (exclusive) [deg]; back wraps "
                                  "through 180.")
    points: int = Field(description="Labelled points in the sector.")


class ClassRecall(Strict):
    """How much of one class (or type) the network finds."""

    name: str = Field(description="Group (vehicle, …) or type (Car, moving-car, …).")
    group: str = Field(description="The group; equal to name for a group row.")
    source: str = Field(description="kitti, semantickitti, or all (a group row).")
    points: int = Field(description="Labelled points of the class.")
    found: int = Field(description="Of them predicted dynamic (TP_c).")
    recall: float | None = Field(description="found / points; None without points.")
    miss_rate: float | None = Field(description="1 - recall.")
    objects: int = Field(description="Objects with labelled points.")
    objects_detected: int = Field(description="Objects with >= 50 % of points found.")
    detection_rate: float | None = Field(description="objects_detected / objects.")


class StaticClassFP(Strict):
    """False positives on one SemanticKITTI static class."""

    name: str
    points: int = Field(description="Labelled points of the class.")
    false_positives: int = Field(description="Of them predicted dynamic.")
    false_positive_rate: float | None = Field(description="false_positives / points.")


class ObjectFound(Strict):
    """One object and how much of it was found."""

    frame_id: str
    type: str = Field(description="KITTI type or SemanticKITTI class.")
    group: str
    points: int = Field(description="Labelled points of the object.")
    found: int = Field(description="Of them predicted dynamic.")
    fraction_found: float
    detected: bool = Field(description="fraction_found >= 0.5.")
    range_m: float = Field(description="Median range of its points from the sensor [m].")


class Calibration(Strict):
    """Reliability bins, ECE and Brier score (definition: DEFINITIONS['calibration'])."""

    bins: int
    points: int = Field(description="Labelled points with a prediction.")
    ece: float | None = Field(description="Expected calibration error, count-weighted.")
    brier: float | None = Field(description="Mean squared error of p.")
    bin_edges: list[float] = Field(description="(bins + 1) edges over p(dynamic).")
    count: list[int] = Field(description="Points per bin.")
    mean_p: list[float | None] = Field(description="Mean p per bin (None: empty).")
    observed_dynamic: list[float | None] = Field(description="Share dynamic per bin.")

    @classmethod
    def from_counts(cls, rc: ReliabilityCounts) -> Calibration:
        return cls(bins=rc.bins, points=rc.points, ece=_num(rc.ece()), brier=_num(rc.brier()),
                   bin_edges=rc.edges.tolist(), count=rc.count.tolist(),
                   mean_p=[_num(v) for v in rc.mean_p()],
                   observed_dynamic=[_num(v) for v in rc.observed()])


class IoUInterval(Strict):
    """Bootstrap interval of the pooled IoUs (definition: DEFINITIONS['interval'])."""

    confidence: float = Field(description="e.g. 0.95.")
    resamples: int
    scans: int = Field(description="Scans resampled.")
    iou_static: list[float | None] = Field(description="[low, high].")
    iou_dynamic: list[float | None] = Field(description="[low, high].")
    iou_mean: list[float | None] = Field(description="[low, high].")

    @classmethod
    def from_scans(cls, confusions: np.ndarray) -> IoUInterval:
        ci = bootstrap_iou(confusions)
        return cls(confidence=DEFAULT_CONFIDENCE, resamples=DEFAULT_RESAMPLES,
                   scans=len(confusions),
                   **{k: [_num(lo), _num(hi)] for k, (lo, hi) in ci.items()})


class ThresholdSweep(Strict):
    """The pooled IoU at every decision threshold (definition: DEFINITIONS['thresholds'])."""

    thresholds: list[float] = Field(description="t = 1/steps, 2/steps, ...; dynamic where "
                                    "p > t.")
    iou_static: list[float | None]
    iou_dynamic: list[float | None]
    iou_mean: list[float | None]
    best_threshold: float | None = Field(description="t of the highest dynamic IoU (the "
                                         "lowest such t on a tie); None: never defined.")
    best_iou_dynamic: float | None
    best_iou_static: float | None = Field(description="The static IoU at best_threshold.")

    @classmethod
    def from_counts(cls, counts: np.ndarray) -> ThresholdSweep:
        curve = iou_by_threshold(counts)
        dyn = curve["iou_dynamic"]
        best = None if np.isnan(dyn).all() else int(np.nanargmax(dyn))
        return cls(thresholds=curve["thresholds"].tolist(),
                   iou_static=[_num(v) for v in curve["iou_static"]],
                   iou_dynamic=[_num(v) for v in dyn],
                   iou_mean=[_num(v) for v in curve["iou_mean"]],
                   best_threshold=None if best is None else float(curve["thresholds"][best]),
                   best_iou_dynamic=None if best is None else _num(dyn[best]),
                   best_iou_static=None if best is None
                   else _num(curve["iou_static"][best]))

    def index(self, threshold: float) -> int:
        """Index of the sweep's threshold nearest ``threshold``."""
        return int(np.argmin(np.abs(np.asarray(self.thresholds) - threshold)))

    def at(self, threshold: float) -> tuple[float | None, float | None]:
        """(static, dynamic) IoU at the sweep's threshold nearest ``threshold``."""
        k = self.index(threshold)
        return self.iou_static[k], self.iou_dynamic[k]


class Breakdown(Strict):
    """Everything counted over a set of scans (see DEFINITIONS)."""

    pooled: IoUCounts
    points_evaluated: int = Field(description="Labelled points (label 0 or 1).")
    points_without_prediction: int = Field(description="Labelled points with no pixel.")
    false_positive_rate: float | None = Field(description="FP / (TN + FP).")
    per_class: list[ClassRecall] = Field(description="One row per group, always all.")
    per_type: list[ClassRecall] = Field(description="Types with labelled points.")
    per_band: list[BandIoU]
    per_sector: list[SectorIoU] | None = Field(None, description="IoU per azimuth sector "
                                               "(None: no point coordinates were given, or "
                                               "results written before it existed).")
    calibration: Calibration
    thresholds: ThresholdSweep | None = Field(None, description="IoU by decision threshold "
                                              "(None in results written before it existed).")
    interval: IoUInterval | None = Field(None, description="Bootstrap interval of the pooled "
                                         "IoUs over scans (None: no scans, or results "
                                         "written before it existed).")
    static_classes: list[StaticClassFP] | None = Field(
        description="SemanticKITTI static classes with labelled points; None for boxes.")
    objects: list[ObjectFound]


@dataclass
class _Object:
    frame_id: str
    type_index: int
    points: int
    found: int
    range_m: float


class EvaluationTally:
    """Counts of one evaluation, added scan by scan (module docstring)."""

    def __init__(self, threshold: float = 0.5, bins: int = DEFAULT_BINS,
                 band_edges: tuple[float, ...] = RANGE_BAND_EDGES,
                 threshold_steps: int = DEFAULT_STEPS) -> None:
        self.threshold = threshold
        self.band_edges = tuple(float(e) for e in band_edges)
        self.confusion = np.zeros((2, 2), np.int64)
        self.bands = np.zeros((len(band_edges) - 1, 2, 2), np.int64)
        self.sectors = np.zeros((len(SECTORS), 2, 2), np.int64)
        self.has_sectors = False
        self.types = np.zeros((len(MOVABLE_TYPES), 2, 2), np.int64)
        self.static_classes = np.zeros((len(SEMANTICKITTI_STATIC_NAMES), 2, 2), np.int64)
        self.has_static_classes = False
        self.reliability = ReliabilityCounts.empty(bins)
        self.by_threshold = np.zeros((threshold_steps, 2), np.int64)
        self.scans: list[tuple[str, np.ndarray]] = []
        self.objects: list[_Object] = []
        self.without_prediction = 0

    def add_scan(self, frame_id: str, labels: np.ndarray, p: np.ndarray, ranges: np.ndarray,
                 point_type: np.ndarray | None = None,
                 object_of_point: np.ndarray | None = None,
                 object_type: np.ndarray | None = None,
                 static_class: np.ndarray | None = None,
                 xy: np.ndarray | None = None) -> np.ndarray:
        """Add one scan; returns its (2, 2) confusion matrix.

        Args:
            labels: (N,) uint8 0 static / 1 dynamic / 2 ignore.
            p: (N,) float p(dynamic); NaN = no prediction (module docstring).
            ranges: (N,) range of each point from the sensor [m].
            point_type: (N,) type index (:data:`~dynmap.evaluation.objects.MOVABLE_TYPES`)
                of each point, −1 none; None = no types known.
            object_of_point: (N,) object index, −1 none; with ``object_type`` (K,) the type
                index of each object.
            static_class: (N,) SemanticKITTI static class index, −1 none; None = unknown.
            xy: (N, 2) x, y of each point, sensor frame [m], for the azimuth sectors; None =
                no sectors.
        """
        labels = np.asarray(labels)
        p = np.asarray(p, dtype=np.float32)
        lost = np.isnan(p)
        pred = np.where(lost, np.float32(0.0), p)
        cm = confusion_matrix(labels, pred, self.threshold)
        self.confusion += cm
        self.scans.append((frame_id, cm))
        self.without_prediction += int((lost & (labels != IGNORE)).sum())
        self.bands += grouped_confusion(labels, pred, range_band_index(ranges, self.band_edges),
                                        len(self.bands), self.threshold)
        if xy is not None:
            self.has_sectors = True
            self.sectors += grouped_confusion(labels, pred, azimuth_sector_index(xy),
                                              len(self.sectors), self.threshold)
        self.reliability = self.reliability + reliability_counts(labels[~lost], p[~lost],
                                                                 self.reliability.bins)
        self.by_threshold += threshold_counts(labels, pred, len(self.by_threshold))
        if point_type is not None:
            self.types += grouped_confusion(labels, pred, np.asarray(point_type),
                                            len(self.types), self.threshold)
        if static_class is not None:
            self.has_static_classes = True
            self.static_classes += grouped_confusion(labels, pred, np.asarray(static_class),
                                                     len(self.static_classes), self.threshold)
        if object_of_point is not None and object_type is not None:
            self._add_objects(frame_id, labels, pred, np.asarray(ranges),
                              np.asarray(object_of_point), np.asarray(object_type))
        return cm

    def _add_objects(self, frame_id: str, labels: np.ndarray, pred: np.ndarray,
                     ranges: np.ndarray, owner: np.ndarray, types: np.ndarray) -> None:
        per = grouped_confusion(labels, pred, owner, len(types), self.threshold)
        for k in np.flatnonzero(per[:, 1].sum(1) > 0):
            mine = (owner == k) & (labels == DYNAMIC)
            self.objects.append(_Object(frame_id, int(types[k]), int(per[k, 1].sum()),
                                        int(per[k, 1, 1]), float(np.median(ranges[mine]))))

    def merge(self, other: EvaluationTally) -> None:
        """Add another tally's counts (another dataset, or a parallel worker)."""
        if (other.band_edges != self.band_edges or other.threshold != self.threshold
                or other.by_threshold.shape != self.by_threshold.shape):
            raise ValueError("tallies with different bands or thresholds cannot be merged")
        self.confusion += other.confusion
        self.bands += other.bands
        self.sectors += other.sectors
        self.has_sectors |= other.has_sectors
        self.types += other.types
        self.static_classes += other.static_classes
        self.has_static_classes |= other.has_static_classes
        self.reliability = self.reliability + other.reliability
        self.by_threshold += other.by_threshold
        self.scans += other.scans
        self.objects += other.objects
        self.without_prediction += other.without_prediction

    # ------------------------------------------------------------------------- summary

    def per_scan(self) -> list[ScanIoU]:
        return [ScanIoU(frame_id=f, **IoUCounts.fields_of(cm)) for f, cm in self.scans]

    def _objects(self) -> list[ObjectFound]:
        out = []
        for o in self.objects:
            t = MOVABLE_TYPES[o.type_index]
            frac = o.found / o.points
            out.append(ObjectFound(frame_id=o.frame_id, type=t.name, group=t.group,
                                   points=o.points, found=o.found, fraction_found=frac,
                                   detected=frac >= DETECTED_FRACTION, range_m=o.range_m))
        return out

    def _recall_rows(self, objects: list[ObjectFound]) -> tuple[list[ClassRecall],
                                                                list[ClassRecall]]:
        points = self.types[:, 1].sum(1)
        found = self.types[:, 1, 1]

        def row(name, group, source, pts, hit, objs):
            r = _num(float(recall(hit, pts - hit)))
            det = sum(o.detected for o in objs)
            return ClassRecall(name=name, group=group, source=source, points=int(pts),
                               found=int(hit), recall=r, miss_rate=None if r is None else 1 - r,
                               objects=len(objs), objects_detected=det,
                               detection_rate=det / len(objs) if objs else None)

        types = [row(t.name, t.group, t.source, points[i], found[i],
                     [o for o in objects if o.type == t.name])
                 for i, t in enumerate(MOVABLE_TYPES) if points[i] > 0]
        groups = []
        for g in GROUPS:
            sel = [i for i, t in enumerate(MOVABLE_TYPES) if t.group == g]
            groups.append(row(g, g, "all", points[sel].sum(), found[sel].sum(),
                              [o for o in objects if o.group == g]))
        return groups, types

    def summary(self) -> Breakdown:
        """The typed summary of everything added so far."""
        objects = self._objects()
        per_class, per_type = self._recall_rows(objects)
        edges = self.band_edges
        bands = [BandIoU(band=name, range_min_m=edges[b],
                         range_max_m=None if math.isinf(edges[b + 1]) else edges[b + 1],
                         points=int(self.bands[b].sum()), **IoUCounts.fields_of(self.bands[b]))
                 for b, name in enumerate(band_names(edges))]
        sectors = None
        if self.has_sectors:
            sectors = [SectorIoU(sector=name, azimuth_from_deg=lo, azimuth_to_deg=hi,
                                 points=int(cm.sum()), **IoUCounts.fields_of(cm))
                       for (name, lo, hi), cm in zip(SECTORS, self.sectors, strict=True)]
        static = None
        if self.has_static_classes:
            static = [StaticClassFP(name=name, points=int(cm[0].sum()),
                                    false_positives=int(cm[0, 1]),
                                    false_positive_rate=_num(float(recall(cm[0, 1], cm[0, 0]))))
                      for name, cm in zip(SEMANTICKITTI_STATIC_NAMES, self.static_classes,
                                          strict=True) if cm[0].sum() > 0]
        tn, fp = self.confusion[0]
        return Breakdown(
            pooled=IoUCounts(**IoUCounts.fields_of(self.confusion)),
            points_evaluated=int(self.confusion.sum()),
            points_without_prediction=self.without_prediction,
            false_positive_rate=_num(float(recall(fp, tn))), per_class=per_class,
            per_type=per_type, per_band=bands, per_sector=sectors,
            calibration=Calibration.from_counts(self.reliability),
            thresholds=ThresholdSweep.from_counts(self.by_threshold),
            interval=IoUInterval.from_scans(np.array([cm for _, cm in self.scans]))
            if self.scans else None, static_classes=static,
            objects=objects)
