"""Scene builders: seeded, collision-free, with the objects the experiments need."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.classes import SEMANTICKITTI_MOVABLE
from dynmap.sim.materials import material_id
from dynmap.sim.scenes import SCENES, build_scene
from dynmap.sim.world import find_overlaps


@pytest.fixture(scope="module")
def worlds():
    return {name: build_scene(name, seed=3, duration=6.0) for name in SCENES}


def test_same_seed_same_world_other_seed_other_world():
    a = build_scene("parking-lot", seed=1, duration=3.0)
    b = build_scene("parking-lot", seed=1, duration=3.0)
    c = build_scene("parking-lot", seed=2, duration=3.0)
    np.testing.assert_array_equal(a.static.params, b.static.params)
    assert [x.name for x in a.actors] == [x.name for x in b.actors]
    np.testing.assert_array_equal(a.boxes_at(1.7), b.boxes_at(1.7))
    np.testing.assert_array_equal(a.primitives_at(2.0).params, b.primitives_at(2.0).params)
    assert a.boxes_at(0.0).shape != c.boxes_at(0.0).shape or not np.allclose(
        a.boxes_at(0.0), c.boxes_at(0.0))


@pytest.mark.parametrize("name", SCENES)
def test_nothing_interpenetrates_at_scan_times(worlds, name):
    w = worlds[name]
    assert find_overlaps(w, np.arange(0.0, 6.0, 0.5)) == []


def test_parking_lot_has_the_experiment_cast(worlds):
    w = worlds["parking-lot"]
    roles = [a.role for a in w.actors]
    cats = {a.model.category for a in w.actors}
    assert roles.count("parked") >= 40
    assert {"car", "van", "truck", "pedestrian", "cyclist"} <= cats
    assert {"parks", "leaves"} & set(roles) and "standing" in roles
    t = np.arange(0, 6.0, 0.1)
    moving_any = np.array([w.moving_at(float(x)) for x in t]).any(axis=0)
    walkers = [a for a, m in zip(w.actors, moving_any, strict=True)
               if m and a.model.category == "pedestrian"]
    assert len(walkers) >= 2
    assert not any(m for a, m in zip(w.actors, moving_any, strict=True) if a.role == "parked")


def test_street_has_traffic_both_ways_and_parked_cars(worlds):
    w = worlds["street"]
    headings = [float(a.box(0.0)[6]) for a in w.actors
                if a.role == "moving" and a.model.category in ("car", "van", "truck")]
    assert min(headings) < -0.9 and max(headings) > 0.9
    assert sum(a.role == "parked" for a in w.actors) >= 30
    assert any(a.model.category == "pedestrian" and a.z > 0 for a in w.actors)  # on sidewalks


def test_unknown_scene():
    with pytest.raises(ValueError, match="parking-lot"):
        build_scene("moon")


def test_street_has_far_objects_furniture_and_marked_roads(worlds):
    w = worlds["street"]
    ex, ey, _ = (float(v) for v in w.ego.pose(0.0))
    d = np.hypot(w.boxes_at(0.0)[:, 0] - ex, w.boxes_at(0.0)[:, 1] - ey)
    assert ((d > 30) & (d < 60)).sum() >= 8  # objects 30-60 m away, not just close
    cross = [a for a in w.actors if "cross street" in a.name]
    assert len(cross) >= 5
    classes = set(w.static.sem.tolist())
    assert {50, 51, 52, 70, 71, 80, 81, 99} <= classes  # walls, furniture, poles, signs
    assert not np.isin(w.static.sem, list(SEMANTICKITTI_MOVABLE)).any()
    stripes = [p for p in w.ground if p.sem == 60 and p.size == (3.0, 0.5)]
    assert len(stripes) >= 5  # a zebra crossing
    assert len({round(p.rho, 3) for p in w.ground if p.sem == 40}) > 5  # repairs, wear


def test_parking_lot_has_furniture_and_worn_asphalt(worlds):
    w = worlds["parking-lot"]
    assert {51, 52, 80, 99} <= set(w.static.sem.tolist())
    assert sum(p.material == material_id("fresh_asphalt") for p in w.ground) >= 3
