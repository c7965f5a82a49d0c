"""The bootstrap interval of a pooled IoU over scans, against plain loops and exact cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.evaluation.bootstrap import bootstrap_iou, resampled_ious
from dynmap.evaluation.iou import iou_dynamic, iou_mean, iou_static


def _scans(rng, s):
    return rng.integers(0, 50, (s, 2, 2))


@pytest.mark.parametrize("seed", range(3))
def test_resampled_ious_match_a_loop(seed):
    rng = np.random.default_rng(seed)
    cms = _scans(rng, 5)
    cms[0, 1] = 0  # a scan without dynamic points
    draws = rng.integers(0, 3, (20, 5))
    draws[0] = 0  # nothing drawn: every IoU undefined
    got = resampled_ious(cms, draws)
    for r, w in enumerate(draws):
        total = sum(int(k) * cms[i] for i, k in enumerate(w)) if w.any() else np.zeros((2, 2))
        for name, f in (("iou_static", iou_static), ("iou_dynamic", iou_dynamic),
                        ("iou_mean", iou_mean)):
            assert got[name][r] == pytest.approx(f(np.asarray(total)), nan_ok=True)


def test_two_scans_give_the_range_of_their_own_ious():
    """Resamples of two scans are aa, ab, bb (1/4, 1/2, 1/4): the 95 % interval spans the two
    scans' own IoUs (a scan drawn twice has its own IoU)."""
    a = np.array([[900, 30], [20, 50]])
    b = np.array([[800, 10], [60, 130]])
    ci = bootstrap_iou(np.stack([a, b]))
    assert ci["iou_dynamic"] == pytest.approx(tuple(sorted((iou_dynamic(a), iou_dynamic(b)))))
    assert ci["iou_static"] == pytest.approx(tuple(sorted((iou_static(a), iou_static(b)))))


def test_degenerate_and_deterministic():
    rng = np.random.default_rng(7)
    cms = _scans(rng, 9)
    assert bootstrap_iou(cms, seed=3) == bootstrap_iou(cms, seed=3)
    lo, hi = bootstrap_iou(cms)["iou_dynamic"]
    pooled = iou_dynamic(cms.sum(0))
    assert lo <= pooled <= hi and lo < hi
    # one scan, or identical scans: the interval is that figure
    for same in (cms[:1], np.repeat(cms[:1], 4, axis=0)):
        lo, hi = bootstrap_iou(same)["iou_dynamic"]
        assert lo == pytest.approx(iou_dynamic(cms[0])) and hi == pytest.approx(lo)
    # no dynamic point and no false positive anywhere: undefined
    static_only = np.array([[[10, 0], [0, 0]], [[5, 0], [0, 0]]])
    ci = bootstrap_iou(static_only)
    assert all(math.isnan(v) for v in ci["iou_dynamic"]) and ci["iou_static"] == (1.0, 1.0)
    assert ci["iou_mean"] == (1.0, 1.0)


def test_bad_arguments():
    cms = np.ones((3, 2, 2), np.int64)
    with pytest.raises(ValueError, match="no scans"):
        bootstrap_iou(np.zeros((0, 2, 2), np.int64))
    with pytest.raises(ValueError, match="resamples"):
        bootstrap_iou(cms, resamples=0)
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_iou(cms, confidence=1.0)
    with pytest.raises(ValueError, match="confusions"):
        resampled_ious(np.ones((3, 4)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="draws"):
        resampled_ious(cms, np.ones((2, 4)))
