"""The evaluation tally and its typed summary, against plain per-point loops."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from dynmap.evaluation.calibration import reliability_counts
from dynmap.evaluation.objects import GROUPS, MOVABLE_TYPES, SEMANTICKITTI_STATIC_NAMES
from dynmap.evaluation.results import Breakdown, EvaluationTally

T = len(MOVABLE_TYPES)


def _scan(rng, n):
    labels = rng.integers(0, 3, n).astype(np.uint8)
    p = rng.random(n).astype(np.float32)
    p[rng.random(n) < 0.05] = np.nan  # points without a pixel
    ranges = rng.uniform(0, 60, n)
    k = int(rng.integers(0, 5))
    object_type = rng.integers(0, T, k)
    owner = np.where(labels == 1, rng.integers(-1, k, n), -1) if k else np.full(n, -1)
    point_type = np.where(labels == 1, rng.integers(-1, T, n), -1)
    point_type[owner >= 0] = object_type[owner[owner >= 0]]
    static = np.where(labels == 0, rng.integers(-1, len(SEMANTICKITTI_STATIC_NAMES), n), -1)
    xy = rng.uniform(-50, 50, (n, 2))
    return dict(labels=labels, p=p, ranges=ranges, point_type=point_type,
                object_of_point=owner, object_type=object_type, static_class=static, xy=xy)


def _scans(seed, count=4):
    rng = np.random.default_rng(seed)
    return [_scan(rng, int(rng.integers(0, 400))) for _ in range(count)]


def _tally(scans, first=0, **kw):
    t = EvaluationTally(**kw)
    for i, s in enumerate(scans, first):
        t.add_scan(f"{i:06d}", **s)
    return t


@pytest.mark.parametrize("seed", range(3))
def test_summary_matches_point_loops(seed):
    scans = _scans(seed)
    tally = _tally(scans, threshold=0.4)
    b = tally.summary()
    cm = np.zeros((2, 2), int)
    bands = np.zeros((4, 2, 2), int)
    found = np.zeros(T, int)
    points = np.zeros(T, int)
    static = np.zeros((len(SEMANTICKITTI_STATIC_NAMES), 2), int)
    objects = []
    for i, s in enumerate(scans):
        for j in range(len(s["labels"])):
            lab = int(s["labels"][j])
            if lab == 2:
                continue
            dyn = bool(s["p"][j] > 0.4)  # NaN compares False: predicted static
            cm[lab, int(dyn)] += 1
            r = s["ranges"][j]
            bands[0 if r < 10 else 1 if r < 20 else 2 if r < 40 else 3, lab, int(dyn)] += 1
            if s["point_type"][j] >= 0:
                points[s["point_type"][j]] += 1
                found[s["point_type"][j]] += dyn
            if s["static_class"][j] >= 0:
                static[s["static_class"][j]] += [1, dyn]
        for k, t in enumerate(s["object_type"]):
            mine = (s["object_of_point"] == k) & (s["labels"] == 1)
            if mine.any():
                hit = int((s["p"][mine] > 0.4).sum())
                objects.append((f"{i:06d}", MOVABLE_TYPES[t].name, int(mine.sum()), hit,
                                float(np.median(s["ranges"][mine]))))
    (tn, fp), (fn, tp) = cm
    assert (b.pooled.tn, b.pooled.fp, b.pooled.fn, b.pooled.tp) == (tn, fp, fn, tp)
    assert b.pooled.iou_dynamic == pytest.approx(tp / (tp + fp + fn))
    assert b.false_positive_rate == pytest.approx(fp / (tn + fp))
    for row, ref in zip(b.per_band, bands, strict=True):
        assert [[row.tn, row.fp], [row.fn, row.tp]] == ref.tolist()
        assert row.points == ref.sum()
    sectors = np.zeros((4, 2, 2), int)
    for s in scans:
        for (x, y), lab, q in zip(s["xy"], s["labels"], s["p"], strict=True):
            if lab == 2:
                continue
            az = np.degrees(np.arctan2(y, x))
            k = 0 if -45 <= az < 45 else 1 if 45 <= az < 135 else 3 if -135 <= az < -45 else 2
            sectors[k, lab, int(bool(q > 0.4))] += 1
    assert [r.sector for r in b.per_sector] == ["front", "left", "back", "right"]
    for row, ref in zip(b.per_sector, sectors, strict=True):
        assert [[row.tn, row.fp], [row.fn, row.tp]] == ref.tolist()
        assert row.points == ref.sum()
    assert [r.name for r in b.per_type] == [t.name for i, t in enumerate(MOVABLE_TYPES)
                                            if points[i]]
    for row in b.per_type:
        i = [t.name for t in MOVABLE_TYPES].index(row.name)
        assert (row.points, row.found) == (points[i], found[i])
        assert row.recall == pytest.approx(found[i] / points[i])
        assert row.miss_rate == pytest.approx(1 - found[i] / points[i])
    assert [r.name for r in b.per_class] == list(GROUPS)
    for row in b.per_class:
        sel = [i for i, t in enumerate(MOVABLE_TYPES) if t.group == row.name]
        assert (row.points, row.found) == (points[sel].sum(), found[sel].sum())
        mine = [o for o in objects if MOVABLE_TYPES[[t.name for t in MOVABLE_TYPES]
                                                    .index(o[1])].group == row.name]
        assert row.objects == len(mine)
        assert row.objects_detected == sum(o[3] / o[2] >= 0.5 for o in mine)
        if not row.points:
            assert row.recall is None and row.miss_rate is None
    assert [(o.frame_id, o.type, o.points, o.found) for o in b.objects] == [
        o[:4] for o in objects]
    assert [o.range_m for o in b.objects] == pytest.approx([o[4] for o in objects])
    assert [(r.name, r.points, r.false_positives) for r in b.static_classes] == [
        (n, int(s[0]), int(s[1])) for n, s in zip(SEMANTICKITTI_STATIC_NAMES, static,
                                                    strict=True) if s[0]]
    lab = np.concatenate([s["labels"] for s in scans])
    p = np.concatenate([s["p"] for s in scans])
    has = ~np.isnan(p)
    ref = reliability_counts(lab[has], p[has])
    assert b.calibration.points == ref.points == int(((lab != 2) & has).sum())
    assert b.calibration.count == ref.count.tolist()
    assert b.calibration.ece == pytest.approx(ref.ece())
    assert b.points_without_prediction == int(((lab != 2) & ~has).sum())
    # IoU by threshold: points without a pixel count as static at every threshold
    sweep = b.thresholds
    assert len(sweep.thresholds) == 99 and sweep.at(0.4) == (b.pooled.iou_static,
                                                            b.pooled.iou_dynamic)
    for t in (0.05, 0.5, 0.93):
        pred = np.where(has, p, 0) > np.float32(t)
        keep = lab != 2
        tp = int((pred & (lab == 1))[keep].sum())
        fp = int((pred & (lab == 0))[keep].sum())
        fn = int((~pred & (lab == 1))[keep].sum())
        assert sweep.at(t)[1] == pytest.approx(tp / (tp + fp + fn))
    k = sweep.thresholds.index(sweep.best_threshold)
    assert sweep.best_iou_dynamic == max(v for v in sweep.iou_dynamic if v is not None)
    assert sweep.iou_dynamic.index(sweep.best_iou_dynamic) == k
    assert sweep.best_iou_static == sweep.iou_static[k]
    # the bootstrap interval resamples the scans' own confusion matrices
    from dynmap.evaluation.bootstrap import bootstrap_iou

    ci = bootstrap_iou(np.array([[[s.tn, s.fp], [s.fn, s.tp]] for s in tally.per_scan()]))
    assert b.interval.scans == len(scans)
    assert b.interval.iou_dynamic == pytest.approx(list(ci["iou_dynamic"]))


def test_merge_equals_one_tally_and_json_round_trip():
    scans = _scans(11, 5)
    one = _tally(scans)
    first, second = _tally(scans[:2]), _tally(scans[2:], first=2)
    first.merge(second)
    a, b = first.summary(), one.summary()
    # integer counts agree exactly; the float sums of p only up to the order of additions
    assert a.model_dump(exclude={"calibration"}) == b.model_dump(exclude={"calibration"})
    assert a.calibration.count == b.calibration.count
    assert a.calibration.ece == pytest.approx(b.calibration.ece, abs=1e-12)
    assert [s.model_dump() for s in first.per_scan()] == [s.model_dump()
                                                         for s in one.per_scan()]
    assert Breakdown.model_validate_json(b.model_dump_json()) == b
    with pytest.raises(pydantic.ValidationError):
        Breakdown.model_validate({**b.model_dump(), "unknown": 1})
    with pytest.raises(ValueError, match="merged"):
        first.merge(EvaluationTally(threshold=0.3))
    with pytest.raises(ValueError, match="merged"):
        first.merge(EvaluationTally(threshold_steps=20))
    # results written before the sweep existed still load
    old = b.model_dump()
    del old["thresholds"]
    assert Breakdown.model_validate(old).thresholds is None


def test_empty_and_unknown_parts():
    t = EvaluationTally()
    b = t.summary()
    assert b.pooled.iou_static is None and b.calibration.ece is None
    assert b.thresholds.best_threshold is None and set(b.thresholds.iou_dynamic) == {None}
    assert b.interval is None  # no scans to resample
    assert b.static_classes is None and b.objects == [] and b.per_type == []
    assert [r.points for r in b.per_class] == [0] * len(GROUPS)
    # a scan with every p NaN: everything predicted static, nothing calibrated
    t.add_scan("a", np.array([0, 1, 1], np.uint8), np.full(3, np.nan, np.float32),
               np.array([5.0, 15.0, 50.0]))
    b = t.summary()
    assert (b.pooled.tn, b.pooled.fn, b.pooled.tp) == (1, 2, 0)
    assert b.calibration.points == 0 and b.points_without_prediction == 3
    assert b.pooled.iou_dynamic == 0.0 and b.pooled.iou_static == pytest.approx(1 / 3)
    assert [r.points for r in b.per_band] == [1, 1, 0, 1]
    assert b.per_band[2].iou_static is None and b.per_band[-1].range_max_m is None
