"""Intersection over union of the static / dynamic segmentation (METHOD.md §5).

Counted on points (or valid pixels) whose label is not 2 (ignore). The confusion matrix is
(2, 2) int64 with rows = true class (0 static, 1 dynamic) and columns = predicted class;
a probability ``p`` predicts dynamic when ``p > threshold`` (0.5: the same as the argmax of
a two-class softmax, which picks static on a tie).

``IoU_c = TP_c / (TP_c + FP_c + FN_c)``; a class that never occurs and is never predicted has
an undefined IoU (NaN), and the mean is over the defined ones.
"""

from __future__ import annotations

import numpy as np

from dynmap.classes import IGNORE


def check_labels(labels: np.ndarray) -> np.ndarray:
    """Flattened integer labels 0 / 1 / 2; ValueError for a float array or other values."""
    lab = np.asarray(labels)
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integer 0/1/2, got {lab.dtype}")
    lab = lab.ravel()
    if lab.size and (lab.min() < 0 or lab.max() > IGNORE):
        raise ValueError(f"labels must be 0, 1 or 2, found {np.unique(lab)[:10].tolist()}")
    return lab


def check_probabilities(p: np.ndarray, nan_hint: str = "") -> np.ndarray:
    """Flattened floating-point p(dynamic); ValueError for another dtype, NaN or values
    outside [0, 1] (``nan_hint`` is added to the NaN message)."""
    prob = np.asarray(p).ravel()
    if not np.issubdtype(prob.dtype, np.floating):
        raise ValueError(f"p must be floating point probabilities, got {prob.dtype}")
    if np.isnan(prob).any():
        raise ValueError(f"p contains NaN{nan_hint}")
    if prob.size and (prob.min() < 0 or prob.max() > 1):
        raise ValueError(f"p must lie in [0, 1], found [{prob.min()}, {prob.max()}]")
    return prob


def predicted_dynamic(prediction: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Flattened bool "predicted dynamic" from probabilities (``p > threshold``) or classes.

    Args:
        prediction: floating point = p(dynamic) in [0, 1], integer or bool = predicted class
            0 / 1; any shape.

    Raises:
        ValueError: NaN probabilities, classes outside 0-1, another dtype.
    """
    pred = np.asarray(prediction).ravel()
    if np.issubdtype(pred.dtype, np.floating):
        if np.isnan(pred).any():
            raise ValueError("prediction contains NaN")
        return pred > threshold
    if pred.dtype == np.bool_ or np.issubdtype(pred.dtype, np.integer):
        if pred.size and (pred.min() < 0 or pred.max() > 1):
            raise ValueError(f"predicted classes must be 0 or 1, found "
                             f"{np.unique(pred)[:10].tolist()}")
        return pred.astype(bool)
    raise ValueError(f"prediction must be float probabilities or 0/1 classes, got {pred.dtype}")


def confusion_matrix(labels: np.ndarray, prediction: np.ndarray,
                     threshold: float = 0.5) -> np.ndarray:
    """(2, 2) int64 counts [true, predicted] over entries whose label is not 2.

    Args:
        labels: integer array of 0 / 1 / 2, any shape.
        prediction: same shape; floating point = p(dynamic) in [0, 1], integer or bool =
            predicted class 0 / 1.
        threshold: probabilities above it count as dynamic.

    Raises:
        ValueError: shapes differ, labels outside 0-2, classes outside 0-1, NaN probabilities.
    """
    if np.shape(labels) != np.shape(prediction):
        raise ValueError(f"labels {np.shape(labels)} and prediction {np.shape(prediction)} "
                         "differ in shape")
    lab = check_labels(labels)
    cls = predicted_dynamic(prediction, threshold)
    keep = lab != IGNORE
    idx = lab[keep].astype(np.int64) * 2 + cls[keep]
    return np.bincount(idx, minlength=4).reshape(2, 2).astype(np.int64)


def _iou(cm: np.ndarray, c: int) -> float:
    cm = np.asarray(cm)
    if cm.shape != (2, 2):
        raise ValueError(f"confusion matrix must be (2, 2), got {cm.shape}")
    tp = cm[c, c]
    denom = cm[c, :].sum() + cm[:, c].sum() - tp
    return float(tp / denom) if denom > 0 else float("nan")


def iou_static(cm: np.ndarray) -> float:
    """IoU of class 0 from a (2, 2) confusion matrix (NaN when undefined)."""
    return _iou(cm, 0)


def iou_dynamic(cm: np.ndarray) -> float:
    """IoU of class 1 from a (2, 2) confusion matrix (NaN when undefined)."""
    return _iou(cm, 1)


def iou_mean(cm: np.ndarray) -> float:
    """Mean of the defined per-class IoUs (NaN when neither is defined)."""
    vals = [v for v in (iou_static(cm), iou_dynamic(cm)) if not np.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


def iou_arrays(confusions: np.ndarray) -> dict[str, np.ndarray]:
    """The IoUs of a stack of confusion matrices at once.

    Args:
        confusions: (..., 2, 2) counts [[TN, FP], [FN, TP]].

    Returns:
        ``iou_static``, ``iou_dynamic``, ``iou_mean``: (...) float64, NaN where undefined
        (the mean over the defined ones, as :func:`iou_mean`).
    """
    cm = np.asarray(confusions, np.float64)
    if cm.shape[-2:] != (2, 2):
        raise ValueError(f"confusion matrices must be (..., 2, 2), got {cm.shape}")
    tn, fp, fn, tp = cm[..., 0, 0], cm[..., 0, 1], cm[..., 1, 0], cm[..., 1, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        stat = np.where(tn + fp + fn > 0, tn / (tn + fp + fn), np.nan)
        dyn = np.where(tp + fp + fn > 0, tp / (tp + fp + fn), np.nan)
    both = np.stack([stat, dyn])
    defined = (~np.isnan(both)).sum(0)
    mean = np.where(defined > 0, np.nansum(both, 0) / np.maximum(defined, 1), np.nan)
    return {"iou_static": stat, "iou_dynamic": dyn, "iou_mean": mean}


class IoUAccumulator:
    """Sums confusion matrices over scans: ``acc.add(labels, p)`` per scan, then read IoUs."""

    def __init__(self, threshold: float = 0.5) -> None:
        self.threshold = threshold
        self.confusion = np.zeros((2, 2), dtype=np.int64)

    def add(self, labels: np.ndarray, prediction: np.ndarray) -> np.ndarray:
        """Add one scan; returns that scan's confusion matrix."""
        cm = confusion_matrix(labels, prediction, self.threshold)
        self.confusion += cm
        return cm

    def merge(self, other: IoUAccumulator) -> None:
        """Add another accumulator's counts (e.g. from a parallel worker)."""
        self.confusion += other.confusion

    @property
    def static(self) -> float:
        return iou_static(self.confusion)

    @property
    def dynamic(self) -> float:
        return iou_dynamic(self.confusion)

    @property
    def mean(self) -> float:
        return iou_mean(self.confusion)

    def as_dict(self) -> dict[str, float | int]:
        """IoUs and counts as plain numbers (for JSON results)."""
        cm = self.confusion
        return {"iou_static": self.static, "iou_dynamic": self.dynamic, "iou_mean": self.mean,
                "tn": int(cm[0, 0]), "fp": int(cm[0, 1]), "fn": int(cm[1, 0]),
                "tp": int(cm[1, 1])}
