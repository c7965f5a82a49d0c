"""Confusion counts broken down by a per-point group: a distance band, a class, an object.

One kernel, :func:`grouped_confusion`, gives a (2, 2) confusion matrix (rows = true class 0
static / 1 dynamic, columns = predicted class; the layout of :mod:`dynmap.evaluation.iou`)
for every group of points at once. The IoU of a group follows from its matrix with
:func:`dynmap.evaluation.iou.iou_static` etc.; the recall of a group of dynamic points is
``TP / (TP + FN)`` (:func:`recall`).

Distance bands (:func:`range_band_index`) are half-open ``[lo, hi)`` intervals of the range
from the sensor (‖x‖ of the point in the sensor frame [m]); the default edges are the
bands 0–10, 10–20, 20–40 and > 40 m.

Azimuth sectors (:func:`azimuth_sector_index`) are the four quarters of the horizontal circle
around the sensor (x forward, y left): front [−45°, 45°) — the KITTI camera's side, the only
one box labels cover —, left [45°, 135°), back, right [−135°, −45°). A model trained on box
labels can do well in front and badly elsewhere; the pooled IoU of a 360° scan hides that.
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.classes import IGNORE
from dynmap.evaluation.iou import check_labels, predicted_dynamic

#: Edges of the default distance bands [m]: 0–10, 10–20, 20–40, > 40.
RANGE_BAND_EDGES = (0.0, 10.0, 20.0, 40.0, math.inf)

#: The azimuth sectors (name, from, to) [deg, counter-clockwise from the sensor's x axis]:
#: each covers [from, to), the back wrapping through ±180°.
SECTORS = (("front", -45.0, 45.0), ("left", 45.0, 135.0), ("back", 135.0, -135.0),
           ("right", -135.0, -45.0))
_SECTOR_EDGES = (-math.inf, -135.0, -45.0, 45.0, 135.0, math.inf)
_SECTOR_OF_PART = np.array([2, 3, 0, 1, 2], dtype=np.int64)


def grouped_confusion(labels: np.ndarray, prediction: np.ndarray, group: np.ndarray,
                      n_groups: int, threshold: float = 0.5) -> np.ndarray:
    """(G, 2, 2) int64 confusion matrices [group, true, predicted], one per group.

    Args:
        labels: (N,) integer 0 static / 1 dynamic / 2 ignore; 2 is left out.
        prediction: (N,) float p(dynamic) (dynamic where ``p > threshold``) or 0/1 classes.
        group: (N,) integer group of each point in ``[0, n_groups)``; −1 = in no group (left
            out).
        n_groups: G >= 0.

    Raises:
        ValueError: shapes differ, labels or groups out of range, NaN probabilities.
    """
    if n_groups < 0:
        raise ValueError(f"n_groups must be >= 0, got {n_groups}")
    grp = np.asarray(group)
    if not (np.shape(labels) == np.shape(prediction) == grp.shape) or grp.ndim != 1:
        raise ValueError(f"labels {np.shape(labels)}, prediction {np.shape(prediction)} and "
                         f"group {grp.shape} must be the same (N,) shape")
    if not np.issubdtype(grp.dtype, np.integer):
        raise ValueError(f"group must be integer, got {grp.dtype}")
    if grp.size and (grp.min() < -1 or grp.max() >= n_groups):
        raise ValueError(f"groups must lie in [-1, {n_groups}), found [{grp.min()}, "
                         f"{grp.max()}]")
    lab = check_labels(labels)
    cls = predicted_dynamic(prediction, threshold)
    keep = (lab != IGNORE) & (grp >= 0)
    idx = grp[keep].astype(np.int64) * 4 + lab[keep].astype(np.int64) * 2 + cls[keep]
    return np.bincount(idx, minlength=4 * n_groups).reshape(n_groups, 2, 2).astype(np.int64)


def range_band_index(ranges: np.ndarray, edges: tuple[float, ...] = RANGE_BAND_EDGES,
                     ) -> np.ndarray:
    """(N,) int64 band of each range: b where ``edges[b] <= r < edges[b + 1]``, else −1.

    Args:
        ranges: (N,) distance from the sensor [m]; NaN gets −1.
        edges: B + 1 strictly increasing band edges [m] (the last may be ``inf``).
    """
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or len(e) < 2 or not (np.diff(e) > 0).all():
        raise ValueError(f"band edges must be >= 2 strictly increasing values, got {edges}")
    r = np.asarray(ranges, dtype=np.float64)
    band = np.searchsorted(e, r, side="right") - 1
    outside = ~((r >= e[0]) & (r < e[-1]))  # also NaN
    return np.where(outside, -1, band).astype(np.int64)


def azimuth_sector_index(xy: np.ndarray) -> np.ndarray:
    """(N,) int64 sector of each point (:data:`SECTORS`: 0 front, 1 left, 2 back, 3 right);
    −1 for a non-finite point or one on the sensor's vertical axis.

    Args:
        xy: (N, 2) float x (forward) and y (left) of each point, sensor frame [m].
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"need (N, 2) x, y, got {xy.shape}")
    bad = ~np.isfinite(xy).all(1) | ((xy[:, 0] == 0) & (xy[:, 1] == 0))
    az = np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))
    # the half-open bins of the sectors' edges, the back split at ±180° into two bins
    part = range_band_index(np.where(bad, np.nan, az), _SECTOR_EDGES)
    return np.where(part < 0, -1, _SECTOR_OF_PART[np.maximum(part, 0)])


def band_names(edges: tuple[float, ...] = RANGE_BAND_EDGES) -> list[str]:
    """Readable band names: ``"0–10 m"``, …, ``"> 40 m"`` for an infinite last edge."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        out.append(f"> {lo:g} m" if math.isinf(hi) else f"{lo:g}–{hi:g} m")
    return out


def recall(tp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """float64 ``tp / (tp + fn)`` elementwise; NaN where a group has no positives."""
    tp = np.asarray(tp, dtype=np.float64)
    total = tp + np.asarray(fn, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, tp / np.where(total > 0, total, 1.0), np.nan)
