"""The Dynamic Map Benchmark's scoring rule (KTH, ITSC 2023), on points.

A cleaned map is a point cloud (``<method>_output.pcd``). The benchmark's evaluator
(KTH-RPL/DynamicMap_Benchmark, ``scripts/cpp/export_eval_pcd.cpp`` then
``scripts/py/eval/evaluate_all.py``) matches every ground-truth point of ``gt_cloud.pcd`` to
its nearest output point: the point counts as *removed* when that distance is larger than a
threshold (0.05 m in the published tables), else as *kept*. Then, in percent,

* SA = kept static points / static points,
* DA = removed dynamic points / dynamic points,
* AA = √(SA · DA), HA = 2 · SA · DA / (SA + DA).

This is not the cell rule of :mod:`dynmap.evaluation.map_metrics` (a point is kept when its
map cell is static): a 0.25 m cell keeps every point inside it, while 0.05 m keeps only the
points that have an output point almost on top of them. Which labels count as dynamic (the
*movable* or the *moving* objective, :mod:`dynmap.classes`) is the caller's choice; the
benchmark's own ``gt_cloud.pcd`` is the moving objective.

Nearest neighbours come from scipy's ``cKDTree`` (a maintained KD-tree, as the evaluator
uses FLANN's); a distance of exactly the threshold counts as kept, as in the evaluator
(``distance > threshold`` marks removed). An empty output cloud removes every point (the
evaluator's search would fail there).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dynmap.evaluation.map_metrics import point_figures

__all__ = ["DMB_THRESHOLD", "PointRuleScores", "kept_by_nearest", "point_rule_scores"]

#: the benchmark's threshold [m] (its published tables)
DMB_THRESHOLD = 0.05


@dataclass(frozen=True)
class PointRuleScores:
    """The benchmark's figures of one output cloud (percent, NaN where undefined).

    Attributes:
        SA, DA, AA, HA: the figures of the module docstring.
        n_static_points, n_dynamic_points: ground-truth points scored (ignore labels left out).
        threshold_m: the distance threshold [m].
        output_points: points in the output cloud.
    """

    SA: float
    DA: float
    AA: float
    HA: float
    n_static_points: int
    n_dynamic_points: int
    threshold_m: float
    output_points: int

    def as_dict(self) -> dict:
        return asdict(self)


def _cloud(points, name: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return a


def kept_by_nearest(gt_points, output_points, threshold: float = DMB_THRESHOLD, *,
                    tree=None, workers: int = 1, in_output=None) -> np.ndarray:
    """(M,) bool: ground-truth point i is kept when an output point lies within
    ``threshold`` [m] of it (the benchmark's rule).

    Args:
        gt_points: (M, 3) ground-truth points, world frame [m].
        output_points: (K, 3) the cleaned map's points, same frame [m].
        tree: a ``scipy.spatial.cKDTree`` of ``output_points`` already built (several
            ground truths scored against one output).
        workers: query threads (scipy's ``workers``; -1: all cores).
        in_output: optional (M,) bool, the ground-truth points that are themselves output
            points (a run's scan points its map keeps): at distance 0 they are kept without
            a search, so only the others are looked up.
    """
    from scipy.spatial import cKDTree

    gt = _cloud(gt_points, "gt_points")
    thr = float(threshold)
    if not (np.isfinite(thr) and thr >= 0):
        raise ValueError(f"threshold must be a non-negative distance, got {threshold!r}")
    if tree is None:
        out = _cloud(output_points, "output_points")
        if len(out) == 0:
            return np.zeros(len(gt), dtype=bool)
        tree = cKDTree(out)
    elif tree.n == 0:
        return np.zeros(len(gt), dtype=bool)
    if len(gt) == 0:
        return np.zeros(0, dtype=bool)
    kept = np.zeros(len(gt), dtype=bool)
    ask = np.ones(len(gt), dtype=bool)
    if in_output is not None:
        known = np.asarray(in_output, dtype=bool)
        if known.shape != (len(gt),):
            raise ValueError(f"in_output must have shape ({len(gt)},), got {known.shape}")
        kept[known] = True
        ask = ~known
    # the bound only prunes the search; the comparison below decides, ties kept
    dist, _ = tree.query(gt[ask], k=1, distance_upper_bound=thr * (1 + 1e-9) + 1e-12,
                         workers=workers)
    kept[ask] = dist <= thr
    return kept


def point_rule_scores(gt_points, gt_labels, output_points,
                      threshold: float = DMB_THRESHOLD, *, tree=None,
                      workers: int = 1, in_output=None) -> PointRuleScores:
    """The benchmark's SA/DA/AA/HA of one output cloud.

    Args:
        gt_points: (M, 3) ground-truth points, world frame [m] (``gt_cloud.pcd``, or the
            labelled scan points of a run).
        gt_labels: (M,) 0 static, 1 dynamic, 2 ignore (left out).
        output_points: (K, 3) the cleaned map's points [m].
        threshold: [m], the benchmark's 0.05 by default.
        tree, workers, in_output: see :func:`kept_by_nearest` (``in_output`` per
            ground-truth point, ignored ones included).
    """
    gt = _cloud(gt_points, "gt_points")
    lab = np.asarray(gt_labels)
    if lab.shape != (len(gt),):
        raise ValueError(f"gt_labels must have shape ({len(gt)},), got {lab.shape}")
    if not np.isin(lab, (0, 1, 2)).all():
        raise ValueError("gt_labels must be 0 (static), 1 (dynamic) or 2 (ignore)")
    scored = lab != 2
    kept = kept_by_nearest(gt[scored], output_points, threshold, tree=tree, workers=workers,
                           in_output=None if in_output is None
                           else np.asarray(in_output, dtype=bool)[scored])
    lab = lab[scored]
    n_s, n_d = int((lab == 0).sum()), int((lab == 1).sum())
    n_out = int(tree.n) if tree is not None else len(np.asarray(output_points))
    return PointRuleScores(*point_figures(int((kept & (lab == 0)).sum()), n_s,
                                          int((~kept & (lab == 1)).sum()), n_d),
                           n_s, n_d, float(threshold), n_out)
