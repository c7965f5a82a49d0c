"""Object insertion into scans: occlusion along the beams, what rotation keeps, labels and
counts, seeding, real training frames, scans without free ground, the training hooks."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import tiny_lidar
from dynmap.io.readers import open_dataset
from dynmap.model.insert import (
    SRC_HARD_NEGATIVE,
    SRC_RESAMPLE,
    SRC_ROTATE,
    SRC_SYNTHETIC,
    InsertConfig,
    Insertion,
    ScanInserter,
    column_of,
    insert_objects,
    material_returns,
)
from dynmap.model.insert_geometry import cast_triangles_reference
from dynmap.model.object_bank import (
    CLASS_CODE,
    STATIC_BOX,
    LabelledScan,
    ObjectBox,
    build_object_bank,
    labelled_scan_from_frame,
)
from dynmap.model.samples import SampleConfig, point_labels, scan_samples
from dynmap.projection import scan_rings
from dynmap.sensors import HDL64E
from dynmap.sim.clutter import clutter_model
from dynmap.sim.materials import R_FALL
from dynmap.sim.objects import truck_model, van_model
from dynmap.sim.raycast import cast_rays

CFG = InsertConfig(enabled=True, probability=1.0)


def scene(boxes=(), room=20.0, seed=0):
    """A tiny_lidar scan with the HDL-64E: ground, walls at ±room (none beyond 120 m),
    ``boxes``; labels 1 on cars and people."""
    pts, inten, cls = tiny_lidar.cast_scan(list(boxes), HDL64E, room=room, seed=seed)
    ring = scan_rings(pts, HDL64E, ordered=True)
    labels = np.isin(cls, [tiny_lidar.CAR, tiny_lidar.PERSON]).astype(np.uint8)
    return pts, inten, ring, labels


def kept_mask(res, n):
    kept = np.zeros(n, bool)
    kept[res.scan_index[res.scan_index >= 0]] = True
    return kept


def assert_untouched(res, pts):
    """A scan that drew no insertion comes back as it was, with nothing placed."""
    np.testing.assert_array_equal(res.points, pts)
    assert res.objects == ()


def unit(p):
    p = np.asarray(p, dtype=np.float64)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def bank_obj():
    """A car cut out of its own scan (9 m ahead-left)."""
    car = tiny_lidar.Box(9.0, 4.0, 0.3, 4.2, 1.8, 1.5)
    pts, inten, ring, labels = scene([car], room=25.0, seed=1)
    box = ObjectBox("car", (car.cx, car.cy), -tiny_lidar.MOUNT, (4.2, 1.8, 1.5), car.yaw)
    bank = build_object_bank([LabelledScan(pts, inten, ring, labels, (box,), key="src")],
                             HDL64E)
    return bank


# ----------------------------------------------------------------------------- occlusion


def test_synthetic_object_hides_exactly_the_points_behind_it():
    pts, inten, ring, labels = scene(room=20.0)
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))
    van = van_model(np.random.default_rng(5))
    # solid glass: porous parts pass a seeded random share of the beams, which the oracle
    # below could only reproduce with the insertion's own seed
    model = dataclasses.replace(van, make_parts=lambda phase: dataclasses.replace(
        van.make_parts(phase), porosity=np.zeros_like(van.make_parts(phase).porosity)),
        _cache={})
    placed = ins.synthetic("van", place=(12.0, 0.5), yaw=0.3, model=model)
    assert placed is not None and placed.box.base_z == pytest.approx(-1.73, abs=0.03)
    res = ins.result()
    hidden, new = check_cast(res, pts, placed, model.parts(0.0), SRC_SYNTHETIC)
    on_wall = np.abs(np.abs(pts[:, 0]) - 20.0) < 0.1
    assert (hidden & on_wall).sum() > 200  # the van's shadow on the wall
    assert new.sum() > 500
    assert (res.labels[new] == 1).all() and (res.object_class[new] == CLASS_CODE["van"]).all()
    assert (res.ring[new] >= 0).all() and (res.ring[new] < 64).all()


def check_cast(res, pts, placed, parts, source):
    """Oracle for a ray-cast insertion: every scan point's own beam cast against the
    object's ``parts`` (object frame) where it was placed. The scan points hidden by it or
    inside its box are exactly those gone, and its new points (``source``) lie on its
    surface up to the range noise. Returns (hidden scan points, new points) masks."""
    kept = kept_mask(res, len(pts))
    prims = parts.transformed(*placed.box.center, placed.box.yaw)
    origin = np.array([0.0, 0.0, -placed.box.base_z])
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    hits = cast_rays(origin, unit(pts), prims, t_max=200.0, ground_z=None)
    hidden = (hits.hit >= 0) & (hits.t < r)
    inside = placed.box.contains(pts, 0.0, CFG.ground_tolerance_m, 0.0)
    np.testing.assert_array_equal(~kept, hidden | inside)
    assert (~kept).sum() == placed.removed
    new = res.insert_source == source
    assert new.sum() == placed.points
    nh = cast_rays(origin, unit(res.points[new]), prims, t_max=200.0, ground_z=None)
    assert (nh.hit >= 0).all()
    err = np.linalg.norm(res.points[new].astype(np.float64), axis=1) - nh.t
    assert np.abs(err).max() < 6 * CFG.range_noise_m
    return hidden, new


@pytest.mark.parametrize("how", ["synthetic", "bank-rotate", "bank-resample"])
def test_point_in_front_stays_and_hides_the_object(bank_obj, how):
    pole = tiny_lidar.Box(5.5, 0.1, 0.0, 0.3, 0.3, 4.0, tiny_lidar.WALL)
    pts, inten, ring, labels = scene([pole], room=20.0)
    t_pole = tiny_lidar._ray_box(unit(pts), pole)
    on_pole = np.abs(np.linalg.norm(pts, axis=1) - t_pole) < 0.1
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(1))
    if how == "synthetic":
        placed = ins.synthetic("van", place=(14.0, 0.02), yaw=math.pi / 2 + 0.05,
                               model=van_model(np.random.default_rng(2)))
    elif how == "bank-rotate":
        placed = ins.bank_rotate(bank_obj.objects[0], azimuth=0.02, mirror=False)
    else:
        placed = ins.bank_resample(bank_obj.objects[0], place=(12.0, 0.02), mirror=False)
    assert placed is not None and placed.source == how
    res = ins.result()
    assert kept_mask(res, len(pts))[on_pole].all() and on_pole.sum() > 100
    new = res.points[res.inserted].astype(np.float64)
    t_new = tiny_lidar._ray_box(unit(new), pole)
    assert not (t_new < np.linalg.norm(new, axis=1)).any()  # no object point behind the pole
    az = np.arctan2(new[:, 1], new[:, 0]) - math.atan2(pole.cy, pole.cx)
    assert (az > 0.03).sum() > 20 and (az < -0.03).sum() > 20  # seen on both sides of it


def test_objects_appear_where_the_scan_saw_sky():
    pts, inten, ring, labels = scene(room=1000.0)  # no walls: nothing above the horizon
    assert (pts[:, 2] > 0.0).sum() == 0
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(3))
    placed = ins.synthetic("truck", place=(14.0, -0.4), yaw=0.0,
                           model=truck_model(np.random.default_rng(4)))
    assert placed is not None
    res = ins.result()
    new = res.points[res.insert_source == SRC_SYNTHETIC]
    assert (new[:, 2] > 0.0).sum() > 50  # on beams that had no return (the top beam: +2°)


def _rotated(obj, azimuth, dz):
    p = obj.points.astype(np.float64)
    d = azimuth - math.atan2(obj.box.center[1], obj.box.center[0])
    c, s = math.cos(d), math.sin(d)
    return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2] + dz], 1)


@pytest.mark.parametrize("mirror", [False, True])
def test_rotation_keeps_ranges_elevations_and_rings(bank_obj, mirror):
    obj = bank_obj.objects[0]
    pts, inten, ring, labels = scene(room=20.0, seed=2)
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))
    placed = ins.bank_rotate(obj, azimuth=-0.6, mirror=mirror)
    assert placed is not None and placed.source == "bank-rotate"
    res = ins.result()
    new = res.insert_source == SRC_ROTATE
    dz = placed.box.base_z - obj.ground_z
    assert abs(dz) < 0.05 and new.sum() == placed.points > 0.8 * len(obj.points)
    got = res.points[new].astype(np.float64)
    src = obj.points.astype(np.float64)
    key_got = np.column_stack([np.linalg.norm(got[:, :2], axis=1), got[:, 2] - dz])
    key_src = np.column_stack([np.linalg.norm(src[:, :2], axis=1), src[:, 2]])
    near = np.abs(key_got[:, None, :] - key_src[None, :, :]).max(-1)
    match = near.argmin(1)
    assert near.min(1).max() < 1e-4  # horizontal range and height: elevation and range kept
    np.testing.assert_array_equal(res.ring[new], obj.rows[match])
    az = np.arctan2(got[:, 1], got[:, 0])
    assert abs(np.median(az) - (-0.6)) < 0.15
    assert (res.labels[new] == 1).all() and (res.object_class[new] == CLASS_CODE["car"]).all()


def test_rotated_object_hides_what_its_surface_covers(bank_obj):
    obj = bank_obj.objects[0]
    pts, inten, ring, labels = scene(room=20.0, seed=3)
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))
    placed = ins.bank_rotate(obj, azimuth=0.4, mirror=False)
    assert placed is not None
    res = ins.result()
    kept = kept_mask(res, len(pts))
    q = _rotated(obj, 0.4, placed.box.base_z - obj.ground_z)
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    # the plain reference over the beams within 25° of the object (no others can meet it)
    near = unit(pts) @ unit(q.mean(0, keepdims=True))[0] > math.cos(math.radians(25))
    assert (unit(q) @ unit(q.mean(0, keepdims=True))[0]).min() > math.cos(math.radians(20))
    t_mesh = np.full(len(pts), np.inf)
    t_mesh[near] = cast_triangles_reference(np.zeros(3), unit(pts[near]), q, obj.triangles)[0]
    tol = CFG.occlusion_tolerance_m
    behind_surface = r > t_mesh + tol
    assert behind_surface.sum() > 300
    assert not (behind_surface & kept).any()  # everything behind the surface is gone
    # and whatever else went shares a pixel with a closer object point or stood inside it
    new = res.points[res.insert_source == SRC_ROTATE].astype(np.float64)
    new_key = res.ring[res.insert_source == SRC_ROTATE].astype(np.int64) * 2048 + column_of(
        np.arctan2(new[:, 1], new[:, 0]), 2048)
    new_r = np.linalg.norm(new, axis=1)
    for i in np.nonzero(~kept & ~behind_surface)[0]:
        key = int(ring[i]) * 2048 + int(column_of(math.atan2(pts[i, 1], pts[i, 0]), 2048))
        same = new_key == key
        inside = placed.box.contains(pts[i:i + 1], 0.0, CFG.ground_tolerance_m, 0.0)[0]
        assert inside or (same.any() and new_r[same].min() + tol < r[i])


@pytest.mark.parametrize("distance", [27.0, 6.0])
def test_resampled_object_density_follows_range(bank_obj, distance):
    """Farther (27 m) thins the car out, nearer (6 m, ``resample_min_range_ratio`` < 1)
    fills it in; either way its points lie on the surface the sensor saw."""
    obj = bank_obj.objects[0]
    pts, inten, ring, labels = scene(room=40.0, seed=4)
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))
    placed = ins.bank_resample(obj, place=(distance, -0.2), mirror=False)
    assert placed is not None and placed.source == "bank-resample"
    res = ins.result()
    new = res.insert_source == SRC_RESAMPLE
    ratio = new.sum() / len(obj.points)
    expect = (obj.box.distance / distance) ** 2  # points per area scale with 1 / range²
    assert 0.5 * expect < ratio < 1.5 * expect
    # on the object's surface, moved there, up to the range noise
    d = distance - obj.box.distance
    u = np.array(obj.box.center) / obj.box.distance
    q = _rotated(obj, -0.2, placed.box.base_z - obj.ground_z)
    az0 = -0.2
    q[:, :2] += d * np.array([math.cos(az0), math.sin(az0)])
    got = res.points[new].astype(np.float64)
    t = cast_triangles_reference(np.zeros(3), unit(got), q, obj.triangles)[0]
    assert np.isfinite(t).all() and u.shape == (2,)
    assert np.abs(np.linalg.norm(got, axis=1) - t).max() < 6 * CFG.range_noise_m
    # brighter nearer by the range fall-off, never beyond it (+ the 0.01 rounding): at most
    # the fall-off from the object's farthest source point to its nearest new one
    farthest = np.linalg.norm(obj.points.astype(np.float64), axis=1).max()
    nearest = np.linalg.norm(got, axis=1).min()
    gain = max(1.0, (1 + (farthest / R_FALL) ** 4) / (1 + (nearest / R_FALL) ** 4))
    assert (res.intensity[new] <= min(1.0, obj.intensity.max() * gain) + 0.006).all()
    assert (res.ring[new] >= 0).all()


# ----------------------------------------------------------------------------- the whole scan


def _check_consistent(res, pts, labels):
    n = len(res.points)
    for a in (res.labels, res.object_class, res.insert_source, res.scan_index, res.intensity):
        assert len(a) == n
    ins = res.inserted
    static = res.insert_source == SRC_HARD_NEGATIVE
    assert (res.labels[ins & ~static] == 1).all() and (res.labels[static] == 0).all()
    assert np.isin(res.object_class[ins & ~static], np.arange(1, 6)).all()
    assert (res.object_class[~ins | static] == 0).all()
    own = res.scan_index >= 0
    np.testing.assert_array_equal(own, ~ins)
    assert (np.diff(res.scan_index[own]) > 0).all()  # the scan's points in their order
    np.testing.assert_array_equal(res.points[own], pts[res.scan_index[own]])
    np.testing.assert_array_equal(res.labels[own], labels[res.scan_index[own]])
    added = sum(p.points for p in res.objects)  # later objects may hide earlier ones' points
    removed = sum(p.removed for p in res.objects)
    assert n == len(pts) - removed + ins.sum() and ins.sum() <= added
    assert own.sum() == len(pts) - removed


def test_labels_counts_and_seeding(bank_obj):
    pts, inten, ring, labels = scene(room=25.0, seed=5)
    cfg = CFG.model_copy(update={"objects_per_scan": (3, 3), "range_bands_m": [(5.0, 22.0)],
                                 "range_band_weights": [1.0]})
    runs = [insert_objects(pts, inten, ring, labels, HDL64E, cfg, np.random.default_rng(s),
                           bank_obj) for s in (7, 7, 8)]
    a, b, c = runs
    assert len(a.objects) >= 2
    _check_consistent(a, pts, labels)
    for f in ("points", "labels", "ring", "intensity", "object_class", "insert_source"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert len(a.points) != len(c.points) or not np.array_equal(a.points, c.points)
    off = insert_objects(pts, inten, ring, labels, HDL64E, cfg.model_copy(
        update={"probability": 0.0}), np.random.default_rng(7), bank_obj)
    np.testing.assert_array_equal(off.points, pts)
    assert off.objects == () and off.skipped == 0


def test_own_object_share_copies_the_scans_own_objects(bank_obj):
    # the bank's car comes from scan "src": inserted into "src" itself only as an own copy
    pts, inten, ring, labels = scene(room=25.0, seed=5)
    cfg = CFG.model_copy(update={"objects_per_scan": (3, 3), "synthetic_share": 0.0,
                                 "class_mix": {"car": 1.0}, "range_bands_m": [(5.0, 22.0)],
                                 "range_band_weights": [1.0]})
    never = insert_objects(pts, inten, ring, labels, HDL64E, cfg, np.random.default_rng(3),
                           bank_obj, exclude_source="src")
    assert never.objects and all(p.source == "synthetic" for p in never.objects)
    same = insert_objects(pts, inten, ring, labels, HDL64E, cfg.model_copy(
        update={"own_object_share": 0.0}), np.random.default_rng(3), bank_obj,
        exclude_source="src")  # share 0 draws nothing more: the same scan, bit for bit
    np.testing.assert_array_equal(same.points, never.points)
    own = insert_objects(pts, inten, ring, labels, HDL64E, cfg.model_copy(
        update={"own_object_share": 1.0}), np.random.default_rng(3), bank_obj,
        exclude_source="src")
    _check_consistent(own, pts, labels)
    assert own.objects
    assert all(p.source.startswith("bank") and p.bank_source == "src" for p in own.objects)
    # a scan the bank holds nothing of falls back to the usual draws
    other = insert_objects(pts, inten, ring, labels, HDL64E, cfg.model_copy(
        update={"own_object_share": 1.0}), np.random.default_rng(3), bank_obj,
        exclude_source="elsewhere")
    assert other.objects and all(p.bank_source == "src" for p in other.objects
                                 if p.source != "synthetic")


def test_own_copies_per_object_come_on_top_of_the_usual_insertions(bank_obj):
    pts, inten, ring, labels = scene(room=25.0, seed=5)
    cfg = CFG.model_copy(update={"objects_per_scan": (2, 2), "class_mix": {"car": 1.0},
                                 "range_bands_m": [(5.0, 22.0)], "range_band_weights": [1.0]})

    def run(copies, source="src", **update):
        c = cfg.model_copy(update={"own_copies_per_object": copies, **update})
        return insert_objects(pts, inten, ring, labels, HDL64E, c, np.random.default_rng(4),
                              bank_obj, exclude_source=source)

    base = run({})
    assert len(base.objects) + base.skipped == 2
    assert all(p.source == "synthetic" for p in base.objects)  # own objects never drawn
    # nothing to copy: no further draws, the same scan bit for bit
    for unchanged, same in ((run({"car": 0}), base), (run({"pedestrian": 3}), base),
                            (run({"car": 2}, "elsewhere"), run({}, "elsewhere"))):
        np.testing.assert_array_equal(unchanged.points, same.points)
        assert unchanged.objects == same.objects
    more = run({"car": 2})
    _check_consistent(more, pts, labels)
    assert more.objects[:len(base.objects)] == base.objects  # the usual ones come first
    copies = more.objects[len(base.objects):]
    assert len(copies) + more.skipped - base.skipped == 2 and copies
    assert all(p.source.startswith("bank") and p.bank_source == "src" for p in copies)
    # a scan that draws no insertion gets no copies either
    assert_untouched(run({"car": 2}, probability=0.0), pts)


def test_own_copies_per_object_checks_its_classes_and_counts():
    with pytest.raises(ValueError, match="unknown classes"):
        InsertConfig(own_copies_per_object={"tram": 1})
    with pytest.raises(ValueError, match=">= 0"):
        InsertConfig(own_copies_per_object={"pedestrian": -1})


def test_hard_negative_is_static_and_hides_exactly_the_points_behind_it():
    pts, inten, ring, labels = scene(room=20.0)
    ins = ScanInserter(pts, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))
    # a wall face 10 m ahead, across the line of sight (its face towards the sensor)
    placed = ins.hard_negative("wall_face", place=(10.0, 0.3), yaw=0.3 + math.pi / 2)
    assert placed is not None and placed.source == "hard-negative"
    assert placed.box.cls == STATIC_BOX and placed.box.base_z == pytest.approx(-1.73, abs=0.03)
    res = ins.result()
    # the same wall (same seed: the inserter's first draw builds it)
    parts, size = clutter_model("wall_face", np.random.default_rng(0))
    assert size == pytest.approx(placed.box.size)
    hidden, new = check_cast(res, pts, placed, parts, SRC_HARD_NEGATIVE)
    assert hidden.sum() > 1000 and new.sum() > 1000
    assert (res.labels[new] == 0).all() and (res.object_class[new] == 0).all()
    assert res.points[new, 2].max() - res.points[new, 2].min() > 1.5  # taller than a car


def test_hard_negatives_come_after_the_movable_objects():
    pts, inten, ring, labels = scene(room=25.0, seed=5)
    cfg = CFG.model_copy(update={"objects_per_scan": (2, 2), "range_bands_m": [(5.0, 22.0)],
                                 "range_band_weights": [1.0]})

    def run(**update):
        return insert_objects(pts, inten, ring, labels, HDL64E, cfg.model_copy(update=update),
                              np.random.default_rng(4))

    base = run()
    # (0, 0) draws nothing more, whatever the mix says: the same scan bit for bit
    same = run(hard_negatives_per_scan=(0, 0), hard_negative_mix={"bench": 1.0})
    np.testing.assert_array_equal(same.points, base.points)
    np.testing.assert_array_equal(same.labels, base.labels)
    more = run(hard_negatives_per_scan=(3, 3), hard_negative_range_m=(6.0, 14.0))
    _check_consistent(more, pts, labels)
    assert more.objects[:len(base.objects)] == base.objects
    extra = more.objects[len(base.objects):]
    assert extra and len(extra) + more.skipped - base.skipped == 3
    for p in extra:
        assert p.source == "hard-negative" and p.box.cls == STATIC_BOX
        assert 6.0 - 1e-6 <= p.box.distance <= 14.0 + 1e-6
    assert (more.insert_source == SRC_HARD_NEGATIVE).sum() > 0
    # label_grow_m turns the scan's points around movable objects dynamic, never those
    # around a hard negative
    grow = run(hard_negatives_per_scan=(3, 3), hard_negative_range_m=(6.0, 14.0),
               label_grow_m=0.4)
    own = grow.insert_source == 0
    movable = np.any([q.box.contains(grow.points, 0.4) for q in base.objects], axis=0)
    np.testing.assert_array_equal(grow.labels[own & ~movable],
                                  labels[grow.scan_index[own & ~movable]])
    assert (grow.labels[own & movable] == 1).any()
    assert_untouched(run(hard_negatives_per_scan=(3, 3), probability=0.0), pts)


def test_hard_negative_options_are_checked():
    with pytest.raises(ValueError, match="unknown hard-negative kinds"):
        InsertConfig(hard_negative_mix={"statue": 1.0})
    with pytest.raises(ValueError, match="positive sum"):
        InsertConfig(hard_negative_mix={"bench": 0.0})
    with pytest.raises(ValueError, match="hard_negatives_per_scan"):
        InsertConfig(hard_negatives_per_scan=(2, 1))
    with pytest.raises(ValueError, match="hard_negative_range_m"):
        InsertConfig(hard_negative_range_m=(10.0, 5.0))
    with pytest.raises(ValueError, match="unknown object class"):
        ObjectBox("wall", (1.0, 0.0), 0.0, (1.0, 1.0, 1.0), 0.0)


def test_label_grow_marks_the_scan_points_around_an_object():
    pts, inten, ring, labels = scene(room=20.0, seed=6)
    cfg = CFG.model_copy(update={"label_grow_m": 0.4, "objects_per_scan": (2, 2),
                                 "range_bands_m": [(5.0, 15.0)], "range_band_weights": [1.0]})
    res = insert_objects(pts, inten, ring, labels, HDL64E, cfg, np.random.default_rng(0))
    grown = (res.labels == 1) & ~res.inserted
    assert grown.sum() > 0 and (res.object_class[grown] > 0).all()
    assert all(any(p.box.contains(res.points[i:i + 1], 0.4 + 1e-6)[0] for p in res.objects)
               for i in np.nonzero(grown)[0])


def test_no_free_ground_is_a_skip_not_a_crash():
    rng = np.random.default_rng(0)
    cases = {
        "walls at 4 m": scene(room=4.0),
        "only a ceiling": (rng.uniform([-30, -30, 3], [30, 30, 3.2], (5000, 3)).astype(
            np.float32), None, None, np.zeros(5000, np.uint8)),
        "nothing labelled": (*scene(room=20.0)[:3], np.full(len(scene(room=20.0)[0]), 2,
                                                            np.uint8)),
        "empty": (np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int16),
                  np.zeros(0, np.uint8)),
    }
    cfg = CFG.model_copy(update={"objects_per_scan": (2, 2), "max_tries": 5})
    for name, (pts, inten, ring, labels) in cases.items():
        res = insert_objects(pts, inten, ring, labels, HDL64E, cfg, np.random.default_rng(1))
        assert res.objects == () and res.skipped == 2, name
        np.testing.assert_array_equal(res.points, pts)
        np.testing.assert_array_equal(res.labels, labels)
        assert (res.ring is None) == (ring is None)


def test_bad_input_is_refused():
    pts, inten, ring, labels = scene(room=20.0)
    with pytest.raises(ValueError, match="labels must be"):
        insert_objects(pts, inten, ring, labels[:-1], HDL64E, CFG, np.random.default_rng(0))
    with pytest.raises(ValueError, match="ring must be"):
        insert_objects(pts, inten, ring[:-1], labels, HDL64E, CFG, np.random.default_rng(0))
    bad = pts.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        insert_objects(bad, inten, ring, labels, HDL64E, CFG, np.random.default_rng(0))


def test_config_is_strict_and_checked():
    with pytest.raises(ValueError):
        InsertConfig(probabilty=0.3)  # a typo
    with pytest.raises(ValueError, match="objects_per_scan"):
        InsertConfig(objects_per_scan=(3, 1))
    with pytest.raises(ValueError, match="same, non-zero"):
        InsertConfig(range_bands_m=[(5.0, 30.0)])
    with pytest.raises(ValueError, match="unknown classes"):
        InsertConfig(class_mix={"tram": 1.0})
    assert (30.0, 60.0) in InsertConfig().range_bands_m


def test_material_returns():
    rng = np.random.default_rng(0)
    n = 4000
    rho = np.full(n, 0.3)
    mat = np.zeros(n, np.int64)
    near_kept, near_i = material_returns(rho, mat, np.ones(n), np.full(n, 10.0), rng)
    far_kept, far_i = material_returns(rho, mat, np.full(n, 0.2), np.full(n, 90.0), rng)
    assert near_kept.mean() > 0.95 and far_kept.mean() < near_kept.mean()
    for v in (near_i, far_i):
        assert (v >= 0).all() and (v <= 1).all()
        np.testing.assert_allclose(v * 100, np.round(v * 100), atol=1e-3)
    assert far_i.mean() < near_i.mean()


# ----------------------------------------------------------------------------- samples


def test_scan_samples_with_insertion(bank_obj):
    pts, inten, ring, labels = scene(room=25.0, seed=7)
    cfg = SampleConfig(origin_shifts=1, augment_per_image=1)
    insertion = Insertion(CFG.model_copy(update={"range_bands_m": [(5.0, 22.0)],
                                                 "range_band_weights": [1.0],
                                                 "objects_per_scan": (3, 3)}), bank_obj)

    def dyn(samples):
        return sum(int((s.labels == 1).sum()) for s in samples)

    plain = scan_samples(pts, inten, labels, HDL64E, "full", cfg, np.random.default_rng(0),
                         ring)
    a = scan_samples(pts, inten, labels, HDL64E, "full", cfg, np.random.default_rng(0), ring,
                     insertion, "target")
    b = scan_samples(pts, inten, labels, HDL64E, "full", cfg, np.random.default_rng(0), ring,
                     insertion, "target")
    assert len(a) == len(plain) == cfg.images_per_scan
    assert dyn(a) > dyn(plain) + 200
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.channels, y.channels)
        np.testing.assert_array_equal(x.labels, y.labels)


# ----------------------------------------------------------------------------- real frames


@pytest.mark.realdata
def test_insertion_into_real_training_frames(kitti_train_dir):
    reader = open_dataset(kitti_train_dir, "kitti-object", sensor=HDL64E)
    scans = []
    for i in range(len(reader)):
        f = reader[i]
        ring = scan_rings(f.points, HDL64E, None, ordered=True)
        scans.append((f, ring, point_labels(f)))
    bank = build_object_bank([labelled_scan_from_frame(f, lab, ring, key=i)
                              for i, (f, ring, lab) in enumerate(scans)], HDL64E)
    placed = 0
    for i in range(0, len(scans), 3):
        f, ring, lab = scans[i]
        res = insert_objects(f.points, f.intensity, ring, lab, HDL64E, CFG,
                             np.random.default_rng(i), bank, exclude_source=i)
        _check_consistent(res, f.points, lab)
        placed += len(res.objects)
        for p in res.objects:
            assert p.bank_source != i
            mine = res.inserted & (res.object_class == CLASS_CODE[p.box.cls])
            assert abs(math.degrees(p.box.azimuth)) < 55  # in the camera's (labelled) view
            inside = [q.box.contains(res.points[mine], 0.35, -0.15, 0.35) for q in res.objects
                      if q.box.cls == p.box.cls]
            assert np.logical_or.reduce(inside).all()  # every point in its object's box
            # standing on the scan's ground: its points reach down near the base
            own = p.box.contains(res.points[res.inserted], 0.35, -0.15, 0.35)
            if own.sum() >= 20 and p.box.distance < 30:
                assert res.points[res.inserted][own, 2].min() < p.box.base_z + 0.6
        # nothing inserted where the scan's own movable objects are
        dyn = res.points[(res.labels == 1) & ~res.inserted]
        for p in res.objects:
            assert p.box.contains(dyn, 0.0, 0.25, 0.0).sum() <= CFG.max_occupied
    assert placed >= 10
    crop = kitti_train_dir.parents[1] / "kitti_object_fovcrop" / "training"
    if crop.exists():  # a cropped scan: rows from the elevation, beams only where it looks
        f = open_dataset(crop, "kitti-object", sensor=HDL64E)[0]
        lab = point_labels(f)
        res = insert_objects(f.points, f.intensity, None, lab, HDL64E, CFG,
                             np.random.default_rng(0), bank)
        _check_consistent(res, f.points, lab)
        assert res.ring is None and len(res.objects) >= 1
        az = np.degrees(np.arctan2(res.points[res.inserted, 1], res.points[res.inserted, 0]))
        span = np.degrees(np.arctan2(f.points[:, 1], f.points[:, 0]))
        assert az.min() >= span.min() - 1 and az.max() <= span.max() + 1


@pytest.mark.realdata
def test_hard_negatives_in_real_training_frames(kitti_train_dir):
    reader = open_dataset(kitti_train_dir, "kitti-object", sensor=HDL64E)
    cfg = CFG.model_copy(update={"objects_per_scan": (1, 1), "synthetic_share": 1.0,
                                 "hard_negatives_per_scan": (3, 3)})
    placed = 0
    for i in range(0, len(reader), 4):
        f = reader[i]
        ring = scan_rings(f.points, HDL64E, None, ordered=True)
        lab = point_labels(f)
        res = insert_objects(f.points, f.intensity, ring, lab, HDL64E, cfg,
                             np.random.default_rng(i))
        _check_consistent(res, f.points, lab)
        mine = res.insert_source == SRC_HARD_NEGATIVE
        walls = [p for p in res.objects if p.source == "hard-negative"]
        placed += len(walls)
        for p in walls:
            assert 5.0 - 1e-6 <= p.box.distance <= 20.0 + 1e-6
            assert abs(math.degrees(p.box.azimuth)) < 55  # in the camera's (labelled) view
            own = p.box.contains(res.points, 0.05, -0.1, 0.1) & mine
            if own.sum() >= 20:  # standing on the scan's ground
                assert res.points[own, 2].min() < p.box.base_z + 0.5
        noise = 6 * cfg.range_noise_m  # a face seen head-on: the range noise is across it
        inside = [p.box.contains(res.points[mine], noise, -noise, noise) for p in walls]
        assert not mine.any() or np.logical_or.reduce(inside).all()
        # the scan's own movable objects keep their place and their labels
        dyn = res.points[(res.labels == 1) & ~res.inserted]
        for p in walls:
            assert p.box.contains(dyn, 0.0, 0.25, 0.0).sum() <= cfg.max_occupied
    assert placed >= 6


def test_rotated_object_from_another_unit_takes_the_target_beams(bank_obj):
    """A real object (KITTI's table) put into a scan of a unit whose beams sit 0.8° lower (the
    simulator's nominal table): its points keep range and elevation, and each goes to the
    target's beam of nearest elevation."""
    import dataclasses

    low = dataclasses.replace(HDL64E, elevations_deg=tuple(e - 0.8 for e in
                                                            HDL64E.elevations_deg))
    obj = bank_obj.objects[0]
    pts, inten, _ = tiny_lidar.cast_scan([], low, room=20.0, seed=8)
    labels = np.zeros(len(pts), np.uint8)
    ring = scan_rings(pts, low, ordered=True)
    ins = ScanInserter(pts, inten, ring, labels, low, CFG, np.random.default_rng(0))
    placed = ins.bank_rotate(obj, azimuth=0.5, mirror=False)
    assert placed is not None
    res = ins.result()
    new = res.insert_source == SRC_ROTATE
    p = res.points[new].astype(np.float64)
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    table = np.asarray(low.elevations_deg)
    nearest = np.abs(el[:, None] - table[None, :]).argmin(1)
    assert (np.abs(res.ring[new] - nearest) <= 1).all()
    assert (res.ring[new] == nearest).mean() > 0.9
    assert np.median(obj.rows) - np.median(res.ring[new]) >= 1  # its beams sit higher there
