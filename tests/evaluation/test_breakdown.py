"""Grouped confusion matrices and distance bands against plain loop references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.evaluation.breakdown import (
    RANGE_BAND_EDGES,
    azimuth_sector_index,
    band_names,
    grouped_confusion,
    range_band_index,
    recall,
)
from dynmap.evaluation.iou import confusion_matrix


def _loop_grouped(labels, p, group, n, threshold=0.5):
    ref = np.zeros((n, 2, 2), np.int64)
    for lab, prob, g in zip(labels, p, group, strict=True):
        if lab != 2 and g >= 0:
            ref[g, lab, int(prob > threshold)] += 1
    return ref


@pytest.mark.parametrize("seed", range(4))
def test_grouped_confusion_matches_loop(seed):
    rng = np.random.default_rng(seed)
    n, groups = int(rng.integers(0, 300)), int(rng.integers(1, 7))
    labels = rng.integers(0, 3, n).astype(np.uint8)
    p = rng.random(n).astype(np.float32)
    group = rng.integers(-1, groups, n)
    thr = float(rng.uniform(0.2, 0.8))
    got = grouped_confusion(labels, p, group, groups, thr)
    assert got.dtype == np.int64 and got.shape == (groups, 2, 2)
    assert np.array_equal(got, _loop_grouped(labels, p, group, groups, thr))
    # one group holding every point is the plain confusion matrix
    assert np.array_equal(grouped_confusion(labels, p, np.zeros(n, np.int64), 1, thr)[0],
                          confusion_matrix(labels, p, thr))
    # bool predictions give the same counts as thresholded probabilities
    assert np.array_equal(grouped_confusion(labels, p > thr, group, groups), got)


def test_grouped_confusion_edges():
    empty = grouped_confusion(np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64), 3)
    assert empty.shape == (3, 2, 2) and empty.sum() == 0
    assert grouped_confusion(np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64),
                             0).shape == (0, 2, 2)
    lab = np.array([0, 1, 2, 1], np.uint8)
    assert grouped_confusion(lab, np.ones(4), np.full(4, -1), 2).sum() == 0  # no group
    assert grouped_confusion(np.full(4, 2, np.uint8), np.ones(4), np.zeros(4, int),
                             1).sum() == 0  # all ignored
    # a tie at the threshold is static
    assert grouped_confusion(np.array([1]), np.array([0.5]), np.array([0]), 1).tolist() == [
        [[0, 0], [1, 0]]]


def test_grouped_confusion_errors():
    lab, p = np.zeros(3, np.uint8), np.zeros(3)
    with pytest.raises(ValueError, match=r"\[-1, 2\)"):
        grouped_confusion(lab, p, np.array([0, 2, 1]), 2)
    with pytest.raises(ValueError, match=r"\[-1, 2\)"):
        grouped_confusion(lab, p, np.array([0, -2, 1]), 2)
    with pytest.raises(ValueError, match="shape"):
        grouped_confusion(lab, p, np.zeros(4, int), 2)
    with pytest.raises(ValueError, match="integer"):
        grouped_confusion(lab, p, np.zeros(3), 2)
    with pytest.raises(ValueError, match="NaN"):
        grouped_confusion(lab, np.array([0.1, np.nan, 0.2]), np.zeros(3, int), 1)
    with pytest.raises(ValueError, match="0, 1 or 2"):
        grouped_confusion(np.array([0, 3, 1]), p, np.zeros(3, int), 1)
    with pytest.raises(ValueError, match=">= 0"):
        grouped_confusion(lab, p, np.zeros(3, int), -1)


def _loop_band(r, edges):
    for b in range(len(edges) - 1):
        if edges[b] <= r < edges[b + 1]:
            return b
    return -1


def test_range_bands_match_loop():
    rng = np.random.default_rng(5)
    r = np.concatenate([rng.uniform(-5, 80, 500), np.array(RANGE_BAND_EDGES[:-1]),
                        np.nextafter(np.array(RANGE_BAND_EDGES[1:-1]), 0),
                        [np.nan, np.inf, -np.inf, 0.0]])
    got = range_band_index(r)
    assert got.dtype == np.int64
    assert got.tolist() == [_loop_band(x, RANGE_BAND_EDGES) for x in r]
    assert range_band_index(np.array([10.0, 20.0, 40.0, 39.999])).tolist() == [1, 2, 3, 2]
    finite = (0.0, 1.0, 2.0)  # a closed last band: its upper edge is outside
    assert range_band_index(np.array([0.5, 1.5, 2.0, 3.0]), finite).tolist() == [0, 1, -1, -1]
    assert range_band_index(np.zeros(0)).shape == (0,)
    with pytest.raises(ValueError, match="increasing"):
        range_band_index(np.zeros(2), (0.0, 10.0, 10.0))
    with pytest.raises(ValueError, match="increasing"):
        range_band_index(np.zeros(2), (0.0,))


def test_band_names_and_recall():
    assert band_names() == ["0–10 m", "10–20 m", "20–40 m", "> 40 m"]
    assert band_names((0.0, 2.5, 5.0)) == ["0–2.5 m", "2.5–5 m"]
    r = recall(np.array([3, 0, 0]), np.array([1, 0, 4]))
    assert r[0] == pytest.approx(0.75) and math.isnan(r[1]) and r[2] == 0.0


def test_azimuth_sectors_match_loop():
    rng = np.random.default_rng(6)
    xy = np.concatenate([rng.normal(0, 20, (500, 2)),
                         # on the sector borders: each belongs to the sector it starts
                         [[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 0], [-1, 0], [0, 1], [0, -1]],
                         [[0, 0], [np.nan, 1], [1, np.inf]]])
    got = azimuth_sector_index(xy)
    assert got.dtype == np.int64

    def loop(x, y):
        if not (np.isfinite(x) and np.isfinite(y)) or (x == 0 and y == 0):
            return -1
        az = np.degrees(np.arctan2(y, x))
        return 0 if -45 <= az < 45 else 1 if 45 <= az < 135 else 3 if -135 <= az < -45 else 2

    assert got.tolist() == [loop(x, y) for x, y in xy]
    assert got[500:511].tolist() == [1, 2, 3, 0, 0, 2, 1, 3, -1, -1, -1]
    assert azimuth_sector_index(np.zeros((0, 2))).shape == (0,)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        azimuth_sector_index(np.zeros((3, 3)))
