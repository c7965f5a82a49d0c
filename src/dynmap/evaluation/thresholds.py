"""IoU as a function of the decision threshold on p(dynamic): the operating points of a model.

The pooled IoU calls a point dynamic when ``p > 0.5``. Where labels are wanted (``dynmap
predict``) another threshold may suit better: the dynamic IoU of a calibrated model is in
general highest below 0.5 when dynamic points are rare (the IoU-optimal threshold of a
calibrated classifier is ``J* / (1 + J*)``, J* the best IoU reachable; Lipton et al. 2014
give the same for F1, ``F1* / 2``). This module counts, per labelled class, how many points
fall into each of ``steps`` equal-width bins of p, so the confusion matrix at every threshold
``k / steps`` (k = 1 … steps − 1) follows exactly, and counts of scans and datasets add up.

Bin b holds ``edges[b] < p <= edges[b + 1]`` (p = 0 falls in bin 0), so "predicted dynamic at
threshold edges[k]" is exactly the points of bins k and above: the same rule (``p >
threshold``) and the same floating-point comparison as :func:`dynmap.evaluation.iou.
confusion_matrix`, in the dtype of p.
"""

from __future__ import annotations

import numpy as np

from dynmap.classes import IGNORE
from dynmap.evaluation.iou import check_labels, check_probabilities, iou_arrays

#: Bins of p for the threshold sweep: thresholds 0.01, 0.02, …, 0.99.
DEFAULT_STEPS = 100


def threshold_edges(steps: int = DEFAULT_STEPS, dtype=np.float64) -> np.ndarray:
    """(steps + 1,) bin edges 0, 1/steps, …, 1 in ``dtype`` (k / steps, correctly rounded)."""
    if steps < 2:
        raise ValueError(f"steps must be >= 2, got {steps}")
    return (np.arange(steps + 1, dtype=np.float64) / steps).astype(dtype)


def threshold_counts(labels: np.ndarray, p: np.ndarray,
                     steps: int = DEFAULT_STEPS) -> np.ndarray:
    """(steps, 2) int64 points per bin of p (module docstring), column 0 the labelled-static
    points, column 1 the labelled-dynamic ones; label 2 left out.

    Args:
        labels: (N,) integer 0 / 1 / 2.
        p: (N,) float p(dynamic) in [0, 1] (no NaN: give points without a prediction p = 0,
            as the pooled IoU counts them).

    Raises:
        ValueError: shapes differ, labels outside 0–2, p not floating point, NaN or outside
            [0, 1].
    """
    if np.shape(labels) != np.shape(p):
        raise ValueError(f"labels {np.shape(labels)} and p {np.shape(p)} differ in shape")
    lab = check_labels(labels)
    prob = check_probabilities(p)
    keep = lab != IGNORE
    edges = threshold_edges(steps, prob.dtype)
    # side="left": edges[b] < p <= edges[b + 1] lands in bin b
    b = np.clip(np.searchsorted(edges, prob[keep], side="left") - 1, 0, steps - 1)
    idx = b * 2 + lab[keep].astype(np.int64)
    return np.bincount(idx, minlength=2 * steps).reshape(steps, 2).astype(np.int64)


def confusion_by_threshold(counts: np.ndarray) -> np.ndarray:
    """(steps − 1, 2, 2) int64 confusion matrices [[TN, FP], [FN, TP]] at the thresholds
    ``k / steps``, k = 1 … steps − 1, from the (steps, 2) counts of :func:`threshold_counts`."""
    c = np.asarray(counts, np.int64)
    if c.ndim != 2 or c.shape[1] != 2 or len(c) < 2:
        raise ValueError(f"counts must be (steps >= 2, 2), got {c.shape}")
    above = np.cumsum(c[::-1], axis=0)[::-1]  # above[k]: points in bins k and up
    total = c.sum(0)
    pred_dyn = above[1:]                      # p > k / steps for k = 1 … steps − 1
    cm = np.empty((len(c) - 1, 2, 2), np.int64)
    cm[:, 0, 1] = pred_dyn[:, 0]
    cm[:, 0, 0] = total[0] - pred_dyn[:, 0]
    cm[:, 1, 1] = pred_dyn[:, 1]
    cm[:, 1, 0] = total[1] - pred_dyn[:, 1]
    return cm


def iou_by_threshold(counts: np.ndarray) -> dict[str, np.ndarray]:
    """IoUs at every threshold of :func:`confusion_by_threshold`.

    Returns:
        ``thresholds`` (steps − 1,) float64 and ``iou_static``, ``iou_dynamic``,
        ``iou_mean`` (steps − 1,) float64 (NaN where undefined).
    """
    return {"thresholds": threshold_edges(len(counts))[1:-1],
            **iou_arrays(confusion_by_threshold(counts))}
