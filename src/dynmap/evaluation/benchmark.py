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

__all__ = ["DMB_THRESHOLD", "PointRuleAccumulator", "PointRuleScores", "kept_by_nearest",
           "point_rule_scores"]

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


def _cloud(points, name: str, dtype=np.float64) -> np.ndarray:
    """(N, 3) finite points of ``dtype`` (float32: the accumulator's, without a float64
    copy)."""
    a = np.ascontiguousarray(points, dtype=dtype)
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


class PointRuleAccumulator:
    """The point rule over a sequence that does not fit in memory at once: the same figures
    as :func:`point_rule_scores` on the stacked points, from two passes over the scans.

    The ground truth of a run is its labelled scan points, and the output cloud the scan
    points its map keeps; a scored point the map keeps is an output point itself (distance
    0, kept), so only the scored points it does *not* keep need a search (the *queries*),
    and only output points within ``threshold`` of one can answer it. So:

    1. :meth:`add_ground_truth` per scan (its points, labels per objective, which it keeps):
       counts the kept ones, holds the queries (once for all objectives);
       :meth:`add_external_ground_truth` for a ground-truth cloud that is not the scans
       (every point a query: ``gt_cloud.pcd``).
    2. :meth:`add_output` per scan (its kept points): each answers the queries within the
       threshold (:class:`~dynmap.evaluation.nearby.QueryCells`), and is then dropped.
    3. :meth:`scores`.

    Memory is the queries alone (16 bytes each with two objectives), not every point of the
    run. Coordinates are rounded to float32 as they arrive, as the stacked path stores them.

    Args:
        threshold: [m], the benchmark's 0.05 by default.
        objectives: names of the objectives scored (e.g. ``("movable", "moving")``).
    """

    def __init__(self, threshold: float = DMB_THRESHOLD,
                 objectives: tuple[str, ...] = ("movable", "moving")) -> None:
        thr = float(threshold)
        if not (np.isfinite(thr) and thr >= 0):
            raise ValueError(f"threshold must be a non-negative distance, got {threshold!r}")
        self.threshold = thr
        self.objectives = tuple(objectives)
        #: per objective: [kept static, static, kept dynamic, dynamic] of the self-kept points
        self._counts = np.zeros((len(self.objectives), 4), np.int64)
        self._points: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []  # (n, objectives) uint8, 2 where not scored
        self._cells = None
        self.output_points = 0

    # -- pass 1

    def add_ground_truth(self, points, labels: dict[str, np.ndarray], in_output,
                         searchable=None) -> None:
        """One scan's ground truth.

        Args:
            points: (N, 3) world frame [m].
            labels: objective → (N,) 0 static / 1 dynamic / 2 ignore; objectives not given
                are not scored for this scan.
            in_output: (N,) bool, the points the map keeps (output points themselves).
            searchable: optional (N,) bool, False where no output point can lie within the
                threshold (the caller knows from the map): such points count as removed
                without being held for a search.
        """
        if self._cells is not None:
            raise RuntimeError("add_ground_truth after add_output")
        pts = _cloud(points, "points", np.float32)
        keep = np.asarray(in_output, dtype=bool)
        if keep.shape != (len(pts),):
            raise ValueError(f"in_output must have shape ({len(pts)},), got {keep.shape}")
        unknown = set(labels) - set(self.objectives)
        if unknown:
            raise ValueError(f"labels for unknown objectives {sorted(unknown)}")
        table = np.full((len(pts), len(self.objectives)), 2, np.uint8)
        for j, obj in enumerate(self.objectives):
            if obj not in labels:
                continue
            lab = np.asarray(labels[obj])
            if lab.shape != (len(pts),):
                raise ValueError(f"labels[{obj!r}] must have shape ({len(pts)},), "
                                 f"got {lab.shape}")
            static, dynamic = lab == 0, lab == 1
            self._counts[j] += (int((keep & static).sum()), int(static.sum()),
                                int((keep & dynamic).sum()), int(dynamic.sum()))
            table[static, j], table[dynamic, j] = 0, 1
        ask = (table < 2).any(axis=1) & ~keep
        if searchable is not None:
            near = np.asarray(searchable, dtype=bool)
            if near.shape != (len(pts),):
                raise ValueError(f"searchable must have shape ({len(pts)},), got {near.shape}")
            ask &= near
        if ask.any():
            self._points.append(pts[ask])
            self._labels.append(table[ask])

    def add_external_ground_truth(self, objective: str, points, labels) -> None:
        """A ground-truth cloud that is not made of the scans (none of it is an output
        point): every scored point is searched."""
        pts = _cloud(points, "points", np.float32)
        self.add_ground_truth(pts, {objective: labels}, np.zeros(len(pts), bool))

    # -- pass 2

    def _queries(self):
        if self._cells is None:
            from dynmap.evaluation.nearby import QueryCells

            pts = np.concatenate(self._points) if self._points else np.zeros((0, 3), np.float32)
            self._points = []
            self._cells = QueryCells(pts, self.threshold)
        return self._cells

    def add_output(self, points) -> None:
        """One scan's kept points, (K, 3) world frame [m]."""
        cells = self._queries()
        pts = _cloud(points, "output points", np.float32)
        self.output_points += len(pts)
        cells.mark(pts)

    # -- the figures

    def scores(self) -> dict[str, PointRuleScores]:
        """Objective → the point rule's figures (objectives with a scored point only)."""
        found = self._queries().found
        labels = np.concatenate(self._labels) if self._labels else \
            np.zeros((0, len(self.objectives)), np.uint8)
        out: dict[str, PointRuleScores] = {}
        for j, obj in enumerate(self.objectives):
            kept_s, n_s, kept_d, n_d = (int(v) for v in self._counts[j])
            if n_s + n_d == 0:
                continue
            kept_s += int((found & (labels[:, j] == 0)).sum())
            kept_d += int((found & (labels[:, j] == 1)).sum())
            out[obj] = PointRuleScores(*point_figures(kept_s, n_s, n_d - kept_d, n_d),
                                       n_s, n_d, self.threshold, self.output_points)
        return out
