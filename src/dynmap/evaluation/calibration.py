"""Calibration of p(dynamic): reliability bins, expected calibration error, Brier score.

Over the labelled points (label 0 or 1; 2 is left out) and the predicted p = p(dynamic) of
each, with ``bins`` equal-width bins over [0, 1]: bin b holds ``edges[b] <= p < edges[b+1]``
(``edges = linspace(0, 1, bins + 1)``; p = 1 falls in the last bin). Per bin: the number of
points n_b, the sum of their p and the number that are truly dynamic.

* **Reliability curve**: mean p of a bin against the observed frequency of dynamic points
  in it (NaN for an empty bin).
* **ECE** (expected calibration error, Naeini et al. 2015; Guo et al. 2017 use the same
  estimator on the top-label confidence): ``Σ_b (n_b / N) · |mean p_b − freq_b|`` =
  ``Σ_b |Σ p − Σ y|_b / N``, weighted by the bins' point counts. Here over p(dynamic) itself,
  not over the confidence max(p, 1 − p), so both classes' errors count on one axis.
* **Brier score**: ``Σ (p − y)² / N``.

Every figure is NaN when no point is labelled. The counts add up over scans
(:meth:`ReliabilityCounts.__add__`), so pooled figures are exact, not means of per-scan ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.classes import IGNORE
from dynmap.evaluation.iou import check_labels, check_probabilities

#: Bins of the reliability diagram and the ECE (equal width over p(dynamic)).
DEFAULT_BINS = 15


@dataclass(frozen=True, eq=False)
class ReliabilityCounts:
    """Per-bin sums over labelled points.

    Attributes:
        count: (B,) int64 points per bin.
        sum_p: (B,) float64 sum of p(dynamic) per bin.
        dynamic: (B,) int64 truly dynamic points per bin.
        sum_sq_error: (B,) float64 sum of (p − y)² per bin (for the Brier score).
    """

    count: np.ndarray
    sum_p: np.ndarray
    dynamic: np.ndarray
    sum_sq_error: np.ndarray

    @classmethod
    def empty(cls, bins: int = DEFAULT_BINS) -> ReliabilityCounts:
        """All-zero counts for ``bins`` bins."""
        if bins < 1:
            raise ValueError(f"bins must be >= 1, got {bins}")
        return cls(np.zeros(bins, np.int64), np.zeros(bins), np.zeros(bins, np.int64),
                   np.zeros(bins))

    @property
    def bins(self) -> int:
        return len(self.count)

    @property
    def edges(self) -> np.ndarray:
        """(B + 1,) float64 bin edges, 0 … 1."""
        return np.linspace(0.0, 1.0, self.bins + 1)

    @property
    def points(self) -> int:
        return int(self.count.sum())

    def __add__(self, other: ReliabilityCounts) -> ReliabilityCounts:
        if other.bins != self.bins:
            raise ValueError(f"cannot add {other.bins} bins to {self.bins}")
        return ReliabilityCounts(self.count + other.count, self.sum_p + other.sum_p,
                                 self.dynamic + other.dynamic,
                                 self.sum_sq_error + other.sum_sq_error)

    def mean_p(self) -> np.ndarray:
        """(B,) float64 mean p(dynamic) per bin, NaN where empty."""
        return _per_bin(self.sum_p, self.count)

    def observed(self) -> np.ndarray:
        """(B,) float64 observed frequency of dynamic points per bin, NaN where empty."""
        return _per_bin(self.dynamic, self.count)

    def ece(self) -> float:
        """Expected calibration error (module docstring); NaN without points."""
        n = self.points
        return float(np.abs(self.sum_p - self.dynamic).sum() / n) if n else float("nan")

    def brier(self) -> float:
        """Mean squared error of p against the 0/1 truth; NaN without points."""
        n = self.points
        return float(self.sum_sq_error.sum() / n) if n else float("nan")


def _per_bin(total: np.ndarray, count: np.ndarray) -> np.ndarray:
    c = count.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, np.asarray(total, np.float64) / np.where(c > 0, c, 1.0), np.nan)


def reliability_counts(labels: np.ndarray, p: np.ndarray,
                       bins: int = DEFAULT_BINS) -> ReliabilityCounts:
    """Bin the labelled points of one scan (module docstring).

    Args:
        labels: (N,) integer 0 / 1 / 2 (2 left out).
        p: (N,) float p(dynamic) in [0, 1]; leave points without a prediction out before
            calling (NaN raises).
        bins: number of equal-width bins.

    Raises:
        ValueError: shapes differ, labels outside 0–2, p NaN or outside [0, 1].
    """
    out = ReliabilityCounts.empty(bins)
    if np.shape(labels) != np.shape(p):
        raise ValueError(f"labels {np.shape(labels)} and p {np.shape(p)} differ in shape")
    lab = check_labels(labels)
    prob = check_probabilities(p, " (leave points without a prediction out)").astype(np.float64)
    keep = lab != IGNORE
    truth = lab[keep]
    prob = prob[keep]
    b = np.clip(np.searchsorted(out.edges, prob, side="right") - 1, 0, bins - 1)
    return ReliabilityCounts(
        np.bincount(b, minlength=bins).astype(np.int64),
        np.bincount(b, weights=prob, minlength=bins).astype(np.float64),
        np.bincount(b[truth == 1], minlength=bins).astype(np.int64),
        np.bincount(b, weights=(prob - truth) ** 2, minlength=bins).astype(np.float64))
