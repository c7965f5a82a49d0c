"""Reliability bins, ECE and Brier score against plain references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.evaluation.calibration import ReliabilityCounts, reliability_counts


def _reference(labels, p, bins):
    """Loop over points and bins; ECE as the textbook weighted mean of |conf - acc|."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    members = [[] for _ in range(bins)]
    for lab, prob in zip(labels, p, strict=True):
        if lab == 2:
            continue
        b = next((k for k in range(bins) if edges[k] <= prob < edges[k + 1]), bins - 1)
        members[b].append((float(prob), int(lab)))
    n = sum(len(m) for m in members)
    ece = sum(len(m) / n * abs(np.mean([q for q, _ in m]) - np.mean([y for _, y in m]))
              for m in members if m) if n else math.nan
    brier = sum((q - y) ** 2 for m in members for q, y in m) / n if n else math.nan
    return members, ece, brier


@pytest.mark.parametrize("seed,bins", [(0, 15), (1, 15), (2, 4), (3, 1)])
def test_matches_reference_on_random_input(seed, bins):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    labels = rng.integers(0, 3, n).astype(np.uint8)
    p = rng.random(n).astype(np.float32)
    p[: n // 10] = rng.choice(np.linspace(0, 1, bins + 1), n // 10)  # exactly on edges
    rc = reliability_counts(labels, p, bins)
    members, ece, brier = _reference(labels, p.astype(np.float64), bins)
    assert rc.count.tolist() == [len(m) for m in members]
    assert rc.dynamic.tolist() == [sum(y for _, y in m) for m in members]
    # float64 sums of float32 values: rounding of at most ~n ulps of 1
    tol = 1e-12 * max(n, 1)
    assert rc.sum_p == pytest.approx([sum(q for q, _ in m) for m in members], abs=tol)
    assert rc.ece() == pytest.approx(ece, abs=tol)
    assert rc.brier() == pytest.approx(brier, abs=tol)
    filled = rc.count > 0
    assert np.isnan(rc.mean_p()[~filled]).all() and np.isnan(rc.observed()[~filled]).all()
    assert (rc.mean_p()[filled] >= rc.edges[:-1][filled]).all()
    assert (rc.mean_p()[filled] <= rc.edges[1:][filled]).all()


def test_counts_add_up_over_scans():
    rng = np.random.default_rng(7)
    lab = rng.integers(0, 3, 300).astype(np.uint8)
    p = rng.random(300)
    whole = reliability_counts(lab, p)
    parts = reliability_counts(lab[:100], p[:100]) + reliability_counts(lab[100:], p[100:])
    assert np.array_equal(whole.count, parts.count)
    assert np.array_equal(whole.dynamic, parts.dynamic)
    assert parts.ece() == pytest.approx(whole.ece(), abs=1e-12)
    with pytest.raises(ValueError, match="bins"):
        whole + ReliabilityCounts.empty(4)


def test_known_values_and_edges():
    # 10 points all at p = 0.3, 3 of them dynamic: perfectly calibrated
    lab = np.array([1] * 3 + [0] * 7, np.uint8)
    rc = reliability_counts(lab, np.full(10, 0.3))
    assert rc.ece() == pytest.approx(0.0, abs=1e-15)
    assert rc.brier() == pytest.approx((3 * 0.49 + 7 * 0.09) / 10)
    # confidently wrong: p = 1 on static points, p = 0 on dynamic ones
    wrong = reliability_counts(np.array([0, 0, 1], np.uint8), np.array([1.0, 1.0, 0.0]))
    assert wrong.ece() == 1.0 and wrong.brier() == 1.0
    assert wrong.count[-1] == 2 and wrong.count[0] == 1  # p = 1 in the last bin
    # all one class, all correct
    right = reliability_counts(np.zeros(5, np.uint8), np.zeros(5))
    assert right.ece() == 0.0 and right.observed()[0] == 0.0
    # nothing labelled: NaN figures, empty bins
    for rc in (reliability_counts(np.full(3, 2, np.uint8), np.full(3, 0.9)),
               reliability_counts(np.zeros(0, np.uint8), np.zeros(0)),
               ReliabilityCounts.empty()):
        assert rc.points == 0 and math.isnan(rc.ece()) and math.isnan(rc.brier())
        assert np.isnan(rc.mean_p()).all()


def test_input_errors():
    with pytest.raises(ValueError, match="NaN"):
        reliability_counts(np.array([0, 1]), np.array([0.2, np.nan]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        reliability_counts(np.array([0, 1]), np.array([0.2, 1.5]))
    with pytest.raises(ValueError, match="floating"):
        reliability_counts(np.array([0, 1]), np.array([0, 1]))
    with pytest.raises(ValueError, match="shape"):
        reliability_counts(np.array([0, 1]), np.array([0.2]))
    with pytest.raises(ValueError, match="bins"):
        reliability_counts(np.array([0]), np.array([0.2]), bins=0)
