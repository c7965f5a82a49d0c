"""The IoU by decision threshold against the plain confusion matrix at each threshold."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.evaluation.iou import confusion_matrix, iou_dynamic, iou_mean, iou_static
from dynmap.evaluation.thresholds import (
    confusion_by_threshold,
    iou_by_threshold,
    threshold_counts,
    threshold_edges,
)


def _random(seed, n, dtype, steps):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, n).astype(np.uint8)
    p = rng.random(n).astype(dtype)
    # exactly on the thresholds, and the ends
    on = rng.random(n) < 0.3
    p[on] = threshold_edges(steps, dtype)[rng.integers(0, steps + 1, int(on.sum()))]
    p[:2] = [0.0, 1.0]
    return labels, p


@pytest.mark.parametrize("seed,dtype,steps", [(0, np.float32, 100), (1, np.float64, 100),
                                              (2, np.float32, 7), (3, np.float64, 2)])
def test_every_threshold_matches_confusion_matrix(seed, dtype, steps):
    labels, p = _random(seed, 500, dtype, steps)
    counts = threshold_counts(labels, p, steps)
    assert counts.shape == (steps, 2) and counts.dtype == np.int64
    assert counts.sum() == (labels != 2).sum()
    cms = confusion_by_threshold(counts)
    curve = iou_by_threshold(counts)
    assert len(cms) == steps - 1 == len(curve["thresholds"])
    for k in range(1, steps):
        t = k / steps
        ref = confusion_matrix(labels, p, t)  # the rule dynmap evaluate applies: p > t
        assert cms[k - 1].tolist() == ref.tolist(), t
        assert curve["thresholds"][k - 1] == t
        for name, f in (("iou_static", iou_static), ("iou_dynamic", iou_dynamic),
                        ("iou_mean", iou_mean)):
            assert curve[name][k - 1] == pytest.approx(f(ref), nan_ok=True)


def test_counts_add_over_scans():
    a, pa = _random(4, 300, np.float32, 100)
    b, pb = _random(5, 200, np.float32, 100)
    whole = threshold_counts(np.concatenate([a, b]), np.concatenate([pa, pb]))
    assert (threshold_counts(a, pa) + threshold_counts(b, pb)).tolist() == whole.tolist()


def test_edge_cases():
    # nothing labelled: every IoU undefined
    counts = threshold_counts(np.full(4, 2, np.uint8), np.full(4, 0.7, np.float32))
    assert counts.sum() == 0
    assert np.isnan(iou_by_threshold(counts)["iou_dynamic"]).all()
    # no points at all
    assert threshold_counts(np.zeros(0, np.uint8), np.zeros(0, np.float32)).sum() == 0
    # p = 0 is static at every threshold, p = 1 dynamic at every one
    cms = confusion_by_threshold(threshold_counts(np.array([0, 1], np.uint8),
                                                  np.array([0.0, 1.0], np.float32)))
    assert all(cm.tolist() == [[1, 0], [0, 1]] for cm in cms)
    with pytest.raises(ValueError, match="NaN"):
        threshold_counts(np.array([0], np.uint8), np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        threshold_counts(np.array([0], np.uint8), np.array([1.5], np.float32))
    with pytest.raises(ValueError, match="floating"):
        threshold_counts(np.array([0], np.uint8), np.array([1]))
    with pytest.raises(ValueError, match="shape"):
        threshold_counts(np.array([0, 1], np.uint8), np.array([0.5], np.float32))
    with pytest.raises(ValueError, match="0, 1 or 2"):
        threshold_counts(np.array([3], np.uint8), np.array([0.5], np.float32))
    with pytest.raises(ValueError, match="steps"):
        threshold_edges(1)
    with pytest.raises(ValueError, match="counts"):
        confusion_by_threshold(np.zeros((5, 3), np.int64))
