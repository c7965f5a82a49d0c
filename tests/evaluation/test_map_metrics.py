"""Map figures against hand-counted and loop-computed references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.evaluation.map_metrics import (
    CellLabelCounts,
    cell_scores,
    evaluate_map,
    ground_truth_cells,
    point_scores,
)

V = 0.5


def _pts(cells_and_counts):
    """Points at cell centres: list of (cell, label, count)."""
    pts, lab = [], []
    for cell, label, count in cells_and_counts:
        for _ in range(count):
            pts.append((np.array(cell) + 0.5) * V)
            lab.append(label)
    return np.array(pts), np.array(lab, dtype=np.uint8)


SCENE = [((0, 0, 0), 0, 3),                        # static
         ((1, 0, 0), 1, 2),                        # dynamic
         ((2, 0, 0), 0, 1), ((2, 0, 0), 1, 3),     # mixed, dynamic majority
         ((3, 0, 0), 0, 2), ((3, 0, 0), 1, 2),     # mixed, tie
         ((4, 0, 0), 2, 5),                        # ignore only
         ((5, 0, 0), 0, 2), ((5, 0, 0), 2, 9)]     # static (ignored points do not count)


@pytest.mark.parametrize("rule,dyn,sta", [
    ("exclude", [[1, 0, 0]], [[0, 0, 0], [5, 0, 0]]),
    ("majority", [[1, 0, 0], [2, 0, 0]], [[0, 0, 0], [5, 0, 0]]),
    ("any_dynamic", [[1, 0, 0], [2, 0, 0], [3, 0, 0]], [[0, 0, 0], [5, 0, 0]]),
])
def test_ground_truth_rules(rule, dyn, sta):
    pts, lab = _pts(SCENE)
    gt = ground_truth_cells(pts, lab, V, mixed=rule)
    assert gt.dynamic.tolist() == dyn and gt.static.tolist() == sta
    assert len(gt.mixed) == 5 - len(dyn) - len(sta)


def test_hand_counted_scores():
    pts, lab = _pts(SCENE)
    static_map = np.array([[0, 0, 0], [2, 0, 0], [9, 9, 9]])
    s = evaluate_map(static_map, pts, lab, V, mixed="majority")
    # Dynamic cells (1,0,0), (2,0,0): (2,0,0) is kept -> 50 % removed.
    assert s.dynamic_cells_removed == pytest.approx(50.0)
    # Static cells (0,0,0), (5,0,0): one kept.
    assert s.static_cells_kept == pytest.approx(50.0)
    # Points: static 3+1+2+2 = 8, kept 3 (cell 0) + 1 (cell 2) = 4 -> SA 50 %.
    # Dynamic 2+3+2 = 7, removed 2 (cell 1) + 2 (cell 3) = 4 -> DA 4/7.
    assert (s.n_static_points, s.n_dynamic_points) == (8, 7)
    assert s.SA == pytest.approx(50.0) and s.DA == pytest.approx(400 / 7)
    assert s.AA == pytest.approx(math.sqrt(50.0 * 400 / 7))
    assert s.HA == pytest.approx(2 * 50.0 * (400 / 7) / (50.0 + 400 / 7))
    assert set(s.as_dict()) >= {"SA", "DA", "AA", "HA", "dynamic_cells_removed"}


def test_random_scores_match_loops():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-3, 3, (2000, 3))
    lab = rng.choice([0, 1, 2], 2000, p=[0.6, 0.3, 0.1]).astype(np.uint8)
    static_map = np.unique(np.floor(rng.uniform(-3, 3, (400, 3)) / V).astype(np.int64), axis=0)
    in_map = {tuple(c) for c in static_map.tolist()}
    gt = ground_truth_cells(pts, lab, V)
    removed, kept = cell_scores(static_map, gt)
    per_cell: dict[tuple, set] = {}
    for x, lb in zip(pts, lab, strict=True):
        if lb != 2:
            per_cell.setdefault(tuple(np.floor(x / V).astype(int)), set()).add(int(lb))
    dyn = [c for c, s in per_cell.items() if s == {1}]
    sta = [c for c, s in per_cell.items() if s == {0}]
    assert removed == pytest.approx(100 * np.mean([c not in in_map for c in dyn]))
    assert kept == pytest.approx(100 * np.mean([c in in_map for c in sta]))
    sa, da, aa, ha, n_s, n_d = point_scores(static_map, pts, lab, V)
    kept_pt = np.array([tuple(np.floor(x / V).astype(int)) in in_map for x in pts])
    assert sa == pytest.approx(100 * kept_pt[lab == 0].mean())
    assert da == pytest.approx(100 * (~kept_pt[lab == 1]).mean())
    assert (n_s, n_d) == ((lab == 0).sum(), (lab == 1).sum())


def test_extremes_and_empty():
    pts, lab = _pts(SCENE)
    nothing = evaluate_map(np.zeros((0, 3), np.int64), pts, lab, V)
    assert nothing.dynamic_cells_removed == 100.0 and nothing.static_cells_kept == 0.0
    assert nothing.DA == 100.0 and nothing.SA == 0.0 and nothing.HA == 0.0
    only_static = _pts([((0, 0, 0), 0, 2)])
    s = evaluate_map(np.array([[0, 0, 0]]), *only_static, V)
    assert math.isnan(s.dynamic_cells_removed) and math.isnan(s.DA) and math.isnan(s.AA)
    assert s.static_cells_kept == 100.0 and s.SA == 100.0


def test_shared_ground_truth_and_bad_input():
    pts, lab = _pts(SCENE)
    gt = ground_truth_cells(pts, lab, V)
    a = evaluate_map(np.array([[0, 0, 0]]), pts, lab, V, gt=gt)
    b = evaluate_map(np.array([[0, 0, 0]]), pts, lab, V)
    assert a == b
    with pytest.raises(ValueError, match="voxel_size"):
        evaluate_map(np.array([[0, 0, 0]]), pts, lab, 0.25, gt=gt)
    with pytest.raises(ValueError, match="labels must be"):
        ground_truth_cells(pts, np.full(len(pts), 3), V)
    with pytest.raises(ValueError, match="shape"):
        ground_truth_cells(pts, lab[:-1], V)
    with pytest.raises(ValueError, match="mixed"):
        ground_truth_cells(pts, lab, V, mixed="coin")
    with pytest.raises(ValueError, match="integer"):
        cell_scores(np.array([[0.5, 0.0, 0.0]]), gt)
    with pytest.raises(ValueError, match="NaN"):
        point_scores(np.zeros((0, 3), int), np.array([[np.nan, 0, 0]]), [0], V)


def test_streaming_counts_match_evaluate_map():
    from dynmap.evaluation.map_metrics import CellLabelCounts

    rng = np.random.default_rng(4)
    chunks = [(rng.uniform(-3, 3, (400, 3)), rng.integers(0, 3, 400)) for _ in range(5)]
    pts = np.concatenate([c[0] for c in chunks])
    lab = np.concatenate([c[1] for c in chunks])
    counts = CellLabelCounts(0.5, capacity=16)  # forces several growth steps
    for p, lab_chunk in chunks:
        counts.add(p, lab_chunk)
    static_keys = np.unique(np.floor(pts[::3] / 0.5).astype(np.int64), axis=0)
    for rule in ("exclude", "majority", "any_dynamic"):
        ref = evaluate_map(static_keys, pts, lab, 0.5, mixed=rule)
        got = counts.evaluate(static_keys, mixed=rule)
        assert got.as_dict() == pytest.approx(ref.as_dict(), nan_ok=True)


@pytest.mark.parametrize("rule", ["exclude", "majority", "any_dynamic"])
def test_table_lookup_scores_equal_the_sorted_path(rule):
    """evaluate() looks the map's cells up in the table; the same figures as matching
    against the classified, sorted cells, on duplicated, int32, far-away and no cells."""
    rng = np.random.default_rng(11)
    pts = rng.uniform(-4, 4, (3000, 3))
    lab = rng.choice([0, 0, 0, 1, 2], 3000)
    counts = CellLabelCounts(0.5, capacity=16)
    counts.add(pts, lab)
    n = len(counts)
    counts.add_counts(np.array([[40, 40, 40]]), [0], [0])  # a cell without points: none
    assert len(counts) == n
    gt = ground_truth_cells(pts, lab, 0.5, mixed=rule)
    mine = counts.ground_truth(rule)
    assert np.array_equal(mine.dynamic, gt.dynamic) and np.array_equal(mine.static, gt.static)
    assert mine.mixed.tolist() == gt.mixed.tolist()
    cells = np.floor(pts[rng.random(3000) < 0.4] / 0.5).astype(np.int64)
    far = np.array([[2 ** 22, 0, 0], [-(2 ** 22), 5, 5], [100, 100, 100]])
    for static_keys in (cells, cells.astype(np.int32), np.concatenate([cells, cells, far]),
                        np.zeros((0, 3), np.int64), far):
        near = static_keys[np.abs(static_keys).max(axis=1) < 2 ** 20]  # the sorted path
        ref = counts.evaluate(near, mixed=rule, gt=counts.ground_truth(rule))  # packs them
        got = counts.evaluate(static_keys, mixed=rule)
        assert got.as_dict() == pytest.approx(ref.as_dict(), rel=0, abs=0, nan_ok=True)
    with pytest.raises(ValueError, match="mixed must be one of"):
        counts.evaluate(cells, mixed="most")
    with pytest.raises(ValueError, match="integer"):
        counts.evaluate(cells.astype(float))


def test_label_counts_sum_like_one_accumulator():
    rng = np.random.default_rng(1)
    whole = CellLabelCounts(0.5)
    parts = []
    for _ in range(4):
        pts = rng.normal(0, 3, (500, 3))
        lab = rng.integers(0, 3, 500)
        whole.add(pts, lab)
        one = CellLabelCounts(0.5)
        one.add(pts, lab)
        parts.append(one)
    got = CellLabelCounts.merge(parts).counts()
    for a, b in zip(whole.counts(), got, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(CellLabelCounts.merge([CellLabelCounts(0.5)]).counts()[0]) == 0


def _plain_counts(pts, lab, v):
    """The old way: cells of all labelled points by np.unique over (N, 3) keys."""
    keep = lab != 2
    keys = np.floor(pts[keep] / v).astype(np.int64)
    cells, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    return (cells, np.bincount(inv, lab[keep] == 0, len(cells)).astype(np.int64),
            np.bincount(inv, lab[keep] == 1, len(cells)).astype(np.int64))


def test_hashed_counts_equal_the_plain_unique_counts():
    rng = np.random.default_rng(7)
    counts = CellLabelCounts(0.25, capacity=16)
    pts_all, lab_all = [], []
    for scale in (0.3, 3.0, 40.0, 3000.0):  # from one cell to cells far apart
        pts = rng.normal(0, scale, (2000, 3))
        pts[:50] = np.floor(pts[:50] / 0.25) * 0.25  # points on cell faces
        pts[50:60] = -pts[50:60]
        lab = rng.integers(0, 3, 2000).astype(np.int64)
        counts.add(pts, lab)
        pts_all.append(pts)
        lab_all.append(lab)
    ref = _plain_counts(np.concatenate(pts_all), np.concatenate(lab_all), 0.25)
    for a, b in zip(counts.counts(), ref, strict=True):
        np.testing.assert_array_equal(a, b)


def _changes_by_reading_the_table(counts, epoch):
    """The plain reference of ``changes_since``: every slot stamped after ``epoch``."""
    from dynmap.evaluation import cell_counts as cc

    sel = np.flatnonzero((counts._epochs > epoch) & (counts._keys != cc.EMPTY))
    return (cc.unpack_cells(counts._keys[sel]), counts._counts[sel, 0].astype(np.int64),
            counts._counts[sel, 1].astype(np.int64))


@pytest.mark.parametrize("cap", [None, 5])
def test_changes_since_the_last_epoch_equals_reading_the_table(cap, monkeypatch):
    """The list of the epoch's changed slots gives what the whole table says, through table
    growth within an epoch, counts added by scans and by ``add_counts``/``set_counts``, and
    (``cap``) a list too short for the epoch's changes."""
    from dynmap.evaluation import cell_counts as cc

    if cap is not None:
        monkeypatch.setattr(cc, "CHANGED_CAP", cap)
    rng = np.random.default_rng(11)
    live = CellLabelCounts(0.5, capacity=16)
    for k in range(6):
        epoch = live.next_epoch()
        for _ in range(1 + k % 3):  # several scans in an epoch, the table growing
            pts = rng.normal(0, 2 + 3 * k, (int(rng.integers(1, 900)), 3))
            live.add(pts, rng.integers(0, 3, len(pts)))
        if k == 2:  # the same cells again, and counts added from elsewhere
            live.add(pts, np.zeros(len(pts), np.int64))
            live.add_counts(np.array([[100, 0, 0], [0, 0, 0]]), [1, 2], [0, 3])
        if k == 4:
            live.set_counts(np.array([[-7, 3, 1]]), [5], [0])
        got = live.changes_since(epoch)
        want = _changes_by_reading_the_table(live, epoch)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
        assert len(got[0]) > 0
        # an older epoch (two checkpoints back) reads the table
        for a, b in zip(live.changes_since(epoch - 1),
                        _changes_by_reading_the_table(live, epoch - 1), strict=True):
            np.testing.assert_array_equal(a, b)
    assert len(live.changes_since(live.epoch)[0]) == 0


def test_changes_since_replay_and_bad_input():
    rng = np.random.default_rng(3)
    live = CellLabelCounts(0.5, capacity=16)
    replay = CellLabelCounts(0.5)
    for _ in range(4):
        epoch = live.next_epoch()
        live.add(rng.normal(0, 4, (300, 3)), rng.integers(0, 3, 300))
        cells, n_s, n_d = live.changes_since(epoch)
        assert 0 < len(cells) <= len(live)
        replay.set_counts(cells, n_s, n_d)
        for a, b in zip(live.counts(), replay.counts(), strict=True):
            np.testing.assert_array_equal(a, b)
    assert len(live.changes_since(live.epoch)[0]) == 0
    with pytest.raises(ValueError, match="labels must be"):
        live.add(np.zeros((2, 3)), np.array([0, 7]))
    with pytest.raises(ValueError, match="NaN"):
        live.add(np.full((1, 3), np.nan), np.array([0]))
    with pytest.raises(ValueError, match="outside the range"):
        live.add(np.array([[0.0, 0.0, 1e7]]), np.array([1]))


def test_objectives_sharing_one_table_count_as_tables_of_their_own():
    """Two objectives in one table (one lookup a point) against a table each: the same
    cells, counts, figures and changes, through growth, cells labelled in one objective
    only, a scan without the second objective's labels, a replay of the changes, a merge."""
    rng = np.random.default_rng(21)
    shared = CellLabelCounts.shared(0.5, ["a", "b"], capacity=16)
    alone = {name: CellLabelCounts(0.5, capacity=16) for name in ("a", "b")}
    replay = {name: CellLabelCounts(0.5) for name in ("a", "b")}
    epochs = {"a": 0, "b": 0}
    for k in range(6):
        pts = rng.uniform(-6, 6, (800, 3)) + k
        labels = {"a": rng.choice([0, 1, 2], 800), "b": rng.choice([0, 1, 2, 2, 2], 800)}
        if k == 3:
            del labels["b"]  # a scan with one objective's labels only
        CellLabelCounts.add_together({shared[n]: lab for n, lab in labels.items()}, pts)
        for n, lab in labels.items():
            alone[n].add(pts, lab)
        for n in ("a", "b"):
            got, want = shared[n].counts(), alone[n].counts()
            for x, y in zip(got, want, strict=True):
                np.testing.assert_array_equal(x, y)
            assert len(shared[n]) == len(alone[n])
            cells, n_sta, n_dyn = shared[n].changes_since(epochs[n])
            assert ((n_sta > 0) | (n_dyn > 0)).all()  # never the other objective's cells
            replay[n].set_counts(cells, n_sta, n_dyn)
            for x, y in zip(replay[n].counts(), want, strict=True):
                np.testing.assert_array_equal(x, y)
        epochs = CellLabelCounts.next_epochs(shared)
        assert epochs["a"] == epochs["b"] == k + 1  # one epoch a checkpoint for the table
    static_keys = np.unique(np.floor(rng.uniform(-6, 12, (3000, 3)) / 0.5).astype(int), axis=0)
    for n in ("a", "b"):
        for rule in ("exclude", "majority", "any_dynamic"):
            assert shared[n].evaluate(static_keys, rule).as_dict() == pytest.approx(
                alone[n].evaluate(static_keys, rule).as_dict(), nan_ok=True)
            g, w = shared[n].ground_truth(rule), alone[n].ground_truth(rule)
            for x, y in ((g.dynamic, w.dynamic), (g.static, w.static), (g.mixed, w.mixed)):
                np.testing.assert_array_equal(x, y)
        merged = CellLabelCounts.merge([shared[n], alone[n]])
        for x, y in zip(merged.counts()[1:], alone[n].counts()[1:], strict=True):
            np.testing.assert_array_equal(x, 2 * y)
    assert shared["a"].memory_bytes < alone["a"].memory_bytes + alone["b"].memory_bytes
