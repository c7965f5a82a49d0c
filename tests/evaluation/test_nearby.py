"""The query-cell kernel against the plain reference: a query is answered when some streamed
point lies within the threshold (Euclidean, ties answered), whatever the order and the
batches in which the points arrive."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.evaluation.nearby import QueryCells


def reference(queries, points, threshold):
    q = queries.astype(np.float32).astype(np.float64)
    p = points.astype(np.float32).astype(np.float64)
    if not len(p):
        return np.zeros(len(q), bool)
    d = np.sqrt(((q[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    return (d <= threshold).any(axis=1)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("threshold", [0.05, 0.013, 0.3, 0.0])
def test_random_batches_match_the_reference(seed, threshold):
    rng = np.random.default_rng(seed)
    # on a lattice with jitter, so that many pairs lie near the threshold and cell borders
    queries = rng.integers(-4, 5, (200, 3)) * 0.05 + rng.normal(0, 0.02, (200, 3))
    points = rng.integers(-4, 5, (300, 3)) * 0.05 + rng.normal(0, 0.02, (300, 3))
    if threshold == 0.0:
        points[:40] = queries[:40]  # exact copies answer at distance 0
    cells = QueryCells(queries, threshold)
    marked = 0
    for batch in np.array_split(points, 5):
        marked += cells.mark(batch)
    want = reference(queries, points, threshold)
    np.testing.assert_array_equal(cells.found, want)
    assert marked == int(want.sum())
    assert cells.mark(points) == 0  # already answered stay answered, counted once


def test_edges():
    # a point at exactly the threshold along an axis answers (float32-exact values)
    q = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]], np.float32)
    cells = QueryCells(q, 0.5)
    cells.mark(np.array([[0.5, 0.0, 0.0]], np.float32))
    np.testing.assert_array_equal(cells.found, [True, False])
    # just beyond it does not
    cells = QueryCells(q, 0.5)
    cells.mark(np.array([[np.nextafter(np.float32(0.5), np.float32(1))] + [0.0, 0.0]]))
    np.testing.assert_array_equal(cells.found, [False, False])
    # no queries, no points, points kilometres away
    assert QueryCells(np.zeros((0, 3)), 0.05).mark(q) == 0
    cells = QueryCells(q, 0.05)
    assert cells.mark(np.zeros((0, 3))) == 0
    assert cells.mark(np.array([[5e4, -5e4, 1e3]])) == 0
    far = np.array([[-3000.0, 5.0, 1.0], [4000.0, -7.0, 0.0]])
    cells = QueryCells(far, 0.05)
    cells.mark(far[1:] + [0.03, 0.0, 0.0])
    np.testing.assert_array_equal(cells.found, [False, True])
    with pytest.raises(ValueError, match="bucketed"):
        QueryCells(np.array([[1e6, 0.0, 0.0]]), 0.05)
