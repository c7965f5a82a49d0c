"""The point rule's shortcut: a removed point whose surrounding cells the finished map all
removes cannot have a kept point within the threshold, so it is not held for a search. Checked
against every kept point of a dense random cloud, and end to end against the plain search."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.evaluation.benchmark import PointRuleAccumulator, point_rule_scores
from dynmap.mapping.grid import CountingGrid, MapConfig
from dynmap.pipeline.mapping import make_run_config
from dynmap.pipeline.mapping.methods import AllStaticMethod


def _map(seed):
    """A grid whose observed cells are static or not at random (α / β per cell)."""
    rng = np.random.default_rng(seed)
    keys = rng.integers(-6, 6, (700, 3))
    keys = np.unique(keys, axis=0)
    alpha = rng.choice([0.0, 1.0, 3.0], len(keys)).astype(np.float32)
    beta = rng.choice([0.0, 1.0, 3.0], len(keys)).astype(np.float32)
    alpha[(alpha + beta) == 0] = 1.0
    return CountingGrid.from_cells(keys, alpha, beta, MapConfig(voxel_size=0.25))


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("radius", [0.05, 0.12, 0.2])
def test_no_kept_point_lies_near_a_point_it_rules_out(seed, radius):
    method = AllStaticMethod(make_run_config(data=".", methods=["all-static"]))
    grids = {"all-static": _map(seed)}
    rng = np.random.default_rng(100 + seed)
    cloud = rng.uniform(-1.6, 1.6, (20000, 3))
    kept = method.kept_mask(grids, None, None, cloud)
    queries = rng.uniform(-1.5, 1.5, (400, 3))
    near = method.may_keep_near(grids, None, None, queries, radius)
    if 2 * radius >= 0.25:
        assert near is None  # the cube may span three cells per axis: no shortcut
        return
    d = np.sqrt(((queries[:, None, :] - cloud[kept][None, :, :]) ** 2).sum(-1)).min(axis=1)
    assert not (~near & (d <= radius)).any()  # never rules out a point with a kept one near
    assert (~near).sum() > 20 and near.sum() > 20  # and does rule out some


def test_ruled_out_points_score_as_the_plain_search_does():
    method = AllStaticMethod(make_run_config(data=".", methods=["all-static"]))
    grids = {"all-static": _map(7)}
    rng = np.random.default_rng(8)
    pts = rng.uniform(-1.5, 1.5, (3000, 3)).astype(np.float32)
    labels = rng.integers(0, 3, 3000)
    world = pts.astype(np.float64)
    kept = method.kept_mask(grids, None, None, world)
    for thr in (0.05, 0.11):
        acc = PointRuleAccumulator(thr, ("movable",))
        near = method.may_keep_near(grids, None, None, world, thr * (1 + 1e-6) + 1e-9)
        acc.add_ground_truth(pts, {"movable": labels}, kept, searchable=kept | near)
        acc.add_output(pts[kept])
        assert acc.scores()["movable"] == point_rule_scores(world, labels, world[kept], thr)
        assert len(acc._labels[0]) < int((~kept & (labels != 2)).sum())  # fewer held
