"""The Dynamic Map Benchmark's point rule against a plain brute-force reference (every
ground-truth point against every output point), on random and edge inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dynmap.evaluation.benchmark import (
    DMB_THRESHOLD,
    PointRuleAccumulator,
    kept_by_nearest,
    point_rule_scores,
)


def brute_kept(gt, out, threshold):
    """Kept when the nearest output point is at most ``threshold`` away, point by point."""
    kept = []
    for g in gt:
        best = math.inf
        for o in out:
            best = min(best, math.sqrt(sum((float(a) - float(b)) ** 2 for a, b in zip(g, o,
                                                                                     strict=True))))
        kept.append(best <= threshold)
    return np.array(kept, dtype=bool)


def brute_scores(gt, labels, out, threshold):
    kept = brute_kept(gt, out, threshold)
    s = [k for k, lab in zip(kept, labels, strict=True) if lab == 0]
    d = [k for k, lab in zip(kept, labels, strict=True) if lab == 1]
    sa = 100.0 * sum(s) / len(s)
    da = 100.0 * sum(not k for k in d) / len(d)
    return sa, da, math.sqrt(sa * da), 2 * sa * da / (sa + da)


@pytest.mark.parametrize("seed", range(5))
def test_random_clouds_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(-1, 1, (300, 3))
    labels = rng.integers(0, 3, 300)
    # outputs: a jittered subset of the ground truth (some within, some beyond 5 cm) and noise
    pick = rng.random(300) < 0.6
    out = np.vstack([gt[pick] + rng.normal(0, 0.04, (pick.sum(), 3)),
                     rng.uniform(-1, 1, (50, 3))])
    for thr in (DMB_THRESHOLD, 0.02, 0.25):
        np.testing.assert_array_equal(kept_by_nearest(gt, out, thr), brute_kept(gt, out, thr))
        got = point_rule_scores(gt, labels, out, thr)
        want = brute_scores(gt[labels != 2], labels[labels != 2], out, thr)
        np.testing.assert_allclose([got.SA, got.DA, got.AA, got.HA], want, rtol=1e-12)
        assert got.n_static_points == int((labels == 0).sum())
        assert got.n_dynamic_points == int((labels == 1).sum())
        assert got.output_points == len(out) and got.threshold_m == thr


def test_edges():
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    labels = np.array([0, 1, 0])
    # a distance of exactly the threshold is kept (the evaluator removes only beyond it)
    out = np.array([[0.0, 0, 0.5], [2.0, 0, 0]])
    np.testing.assert_array_equal(kept_by_nearest(gt, out, 0.5), [True, False, True])
    np.testing.assert_array_equal(kept_by_nearest(gt, out, 0.5), brute_kept(gt, out, 0.5))
    # an empty output removes everything: SA 0, DA 100
    s = point_rule_scores(gt, labels, np.zeros((0, 3)))
    assert (s.SA, s.DA, s.AA, s.HA, s.output_points) == (0.0, 100.0, 0.0, 0.0, 0)
    # keeping every ground-truth point: SA 100, DA 0
    s = point_rule_scores(gt, labels, gt)
    assert (s.SA, s.DA) == (100.0, 0.0)
    # no dynamic point: DA undefined
    s = point_rule_scores(gt, np.zeros(3, int), gt)
    assert s.SA == 100.0 and math.isnan(s.DA) and math.isnan(s.AA)
    # an empty ground truth, a tree given once for several ground truths
    assert kept_by_nearest(np.zeros((0, 3)), out).shape == (0,)
    tree = cKDTree(out)
    np.testing.assert_array_equal(kept_by_nearest(gt, None, 0.5, tree=tree),
                                  [True, False, True])
    with pytest.raises(ValueError, match="NaN"):
        kept_by_nearest(np.array([[np.nan, 0, 0]]), out)
    with pytest.raises(ValueError, match="0 .static., 1 .dynamic. or 2"):
        point_rule_scores(gt, np.array([0, 1, 5]), out)
    with pytest.raises(ValueError, match="non-negative"):
        kept_by_nearest(gt, out, -1.0)


@pytest.mark.parametrize("seed", range(3))
def test_points_known_to_be_output_points_are_not_searched_and_score_the_same(seed):
    """A run's ground truth is its own scan points and a method's output is the subset it
    keeps: those are kept at distance 0, the rest is searched, the result is the brute
    force's."""
    rng = np.random.default_rng(10 + seed)
    gt = rng.uniform(-1, 1, (300, 3))
    labels = rng.integers(0, 3, 300)
    in_output = rng.random(300) < 0.7
    out = gt[in_output]
    tree = cKDTree(out)
    for thr in (DMB_THRESHOLD, 0.1, 0.0):
        want = brute_kept(gt, out, thr)
        assert want[in_output].all()
        np.testing.assert_array_equal(
            kept_by_nearest(gt, out, thr, tree=tree, in_output=in_output), want)
        got = point_rule_scores(gt, labels, out, thr, tree=tree, in_output=in_output)
        plain = point_rule_scores(gt, labels, out, thr)
        assert got == plain
    # every point an output point (nothing to search), and none
    everything = np.ones(300, bool)
    assert kept_by_nearest(gt, gt, in_output=everything).all()
    np.testing.assert_array_equal(kept_by_nearest(gt, out, in_output=np.zeros(300, bool)),
                                  kept_by_nearest(gt, out))
    with pytest.raises(ValueError, match="in_output"):
        kept_by_nearest(gt, out, in_output=np.ones(5, bool))


def _stream(scans, threshold, external=None):
    """The accumulator fed scan by scan, as a run feeds it (two passes)."""
    acc = PointRuleAccumulator(threshold, ("movable", "moving"))
    if external is not None:
        acc.add_external_ground_truth("moving", *external)
    for pts, labels, kept in scans:
        acc.add_ground_truth(pts, labels, kept)
    for pts, _, kept in scans:
        acc.add_output(pts[kept])
    return acc.scores()


@pytest.mark.parametrize("seed", range(4))
def test_streaming_accumulator_equals_brute_force_on_the_stacked_scans(seed):
    """Several scans, the ground truth their labelled points, the output their kept points
    (kept points of one scan rescue removed points of another): the same figures as the
    brute force over everything stacked, for both objectives and several thresholds."""
    rng = np.random.default_rng(40 + seed)
    scans = []
    for _ in range(4):
        n = int(rng.integers(0, 90))
        # clustered on a coarse lattice so that many points lie within the thresholds
        pts = (rng.integers(-3, 4, (n, 3)) * 0.1 + rng.normal(0, 0.03, (n, 3))
               ).astype(np.float32)
        labels = {"movable": rng.integers(0, 3, n)}
        if rng.random() < 0.7:  # some scans without the second objective
            labels["moving"] = rng.integers(0, 3, n)
        scans.append((pts, labels, rng.random(n) < 0.6))
    world = np.concatenate([s[0] for s in scans]).astype(np.float64)
    kept = np.concatenate([s[2] for s in scans])
    for thr in (DMB_THRESHOLD, 0.02, 0.12, 0.0):
        got = _stream(scans, thr)
        for obj in ("movable", "moving"):
            lab = np.concatenate([s[1].get(obj, np.full(len(s[0]), 2)) for s in scans])
            if not (lab != 2).any():
                assert obj not in got
                continue
            want = brute_kept(world, world[kept], thr)
            s, d = want[lab == 0], want[lab == 1]
            assert got[obj].n_static_points == len(s)
            assert got[obj].n_dynamic_points == len(d)
            assert got[obj].output_points == int(kept.sum())
            plain = point_rule_scores(world, lab, world[kept], thr)
            assert got[obj] == plain


def test_streaming_accumulator_external_truth_and_edges():
    """``gt_cloud.pcd`` as the moving truth (every point searched); no output at all; no
    ground truth; far-apart points (the cell keys' range); misuse is refused."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-2, 2, (120, 3)).astype(np.float32)
    kept = rng.random(120) < 0.5
    cloud = (pts[::2] + rng.normal(0, 0.03, (60, 3))).astype(np.float32)
    cloud_labels = rng.integers(0, 3, 60)
    got = _stream([(pts, {"movable": rng.integers(0, 3, 120)}, kept)], 0.05,
                  external=(cloud, cloud_labels))
    assert got["moving"] == point_rule_scores(cloud.astype(np.float64), cloud_labels,
                                              pts[kept].astype(np.float64), 0.05)
    # nothing kept: every scored point removed
    got = _stream([(pts, {"movable": np.zeros(120, int)}, np.zeros(120, bool))], 0.05)
    assert got["movable"].SA == 0.0 and got["movable"].output_points == 0
    # nothing scored
    assert _stream([(pts, {"movable": np.full(120, 2)}, kept)], 0.05) == {}
    # kilometres apart, one rescue across a cell border
    far = np.array([[-3000.0, 5.0, 1.0], [4000.0, -7.0, 0.0], [4000.04, -7.0, 0.0]],
                   np.float32)
    got = _stream([(far, {"movable": np.array([0, 0, 1])}, np.array([True, False, True]))],
                  0.05)
    assert got["movable"] == point_rule_scores(far.astype(np.float64), [0, 0, 1],
                                               far[[0, 2]].astype(np.float64), 0.05)
    acc = PointRuleAccumulator(0.05)
    acc.add_output(far)
    with pytest.raises(RuntimeError, match="after add_output"):
        acc.add_ground_truth(far, {"movable": np.zeros(3)}, np.ones(3, bool))
    with pytest.raises(ValueError, match="in_output"):
        PointRuleAccumulator(0.05).add_ground_truth(far, {"movable": np.zeros(3)},
                                                    np.ones(2, bool))
    with pytest.raises(ValueError, match="threshold"):
        PointRuleAccumulator(-1.0)
