"""Composite objects: every part inside the bounding box, plausible KITTI sizes and classes."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.classes import SEMANTICKITTI_MOVABLE, kitti_type_is_movable
from dynmap.sim import objects as ob
from dynmap.sim.materials import material_id
from dynmap.sim.shapes import GROUP, TRIANGLE
from dynmap.sim.world import primitive_boxes

MODELS = {
    "car": ob.car_model, "van": ob.van_model, "truck": ob.truck_model,
    "pedestrian": ob.pedestrian_model, "cyclist": ob.cyclist_model,
}
#: Loose KITTI size ranges (h, w, l) [m] per type.
KITTI_SIZES = {"Car": ((1.3, 1.9), (1.5, 2.0), (3.2, 5.0)), "Van": ((1.8, 2.6), (1.8, 2.1),
                                                                    (4.5, 5.7)),
               "Truck": ((2.7, 3.8), (2.2, 2.6), (6.0, 10.5)),
               "Pedestrian": ((1.0, 2.0), (0.5, 0.8), (0.6, 1.0)),  # children too
               "Cyclist": ((1.5, 1.95), (0.5, 0.8), (1.5, 2.0))}


@pytest.mark.parametrize("name", list(MODELS))
def test_parts_stay_inside_the_box_for_every_phase(name):
    for seed in range(12):
        model = MODELS[name](np.random.default_rng(seed))
        ln, w, h = model.size
        for phase in np.linspace(0, 2 * np.pi, 9):
            parts = model.parts(float(phase)).ungrouped()  # groups are boxes, not surfaces
            boxes = primitive_boxes(parts)  # conservative boxes around every part
            corners = []
            for q in boxes:
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        u, v = sx * q[3], sy * q[4]
                        corners.append((q[0] + q[6] * u - q[7] * v, q[1] + q[7] * u + q[6] * v,
                                        q[2] - q[5], q[2] + q[5]))
            c = np.array(corners)
            tol = 1e-9
            assert np.abs(c[:, 0]).max() <= ln / 2 + tol, (name, seed)
            assert np.abs(c[:, 1]).max() <= w / 2 + tol, (name, seed)
            assert c[:, 2].min() >= -tol and c[:, 3].max() <= h + tol, (name, seed)
            if not model.animated:
                break


@pytest.mark.parametrize("name", list(MODELS))
def test_classes_types_and_sizes(name):
    for seed in range(8):
        model = MODELS[name](np.random.default_rng(seed))
        parts = model.parts(0.3)
        assert set(parts.sem.tolist()) == {model.sem}
        assert model.sem in SEMANTICKITTI_MOVABLE and kitti_type_is_movable(model.kitti_type)
        (h0, h1), (w0, w1), (l0, l1) = KITTI_SIZES[model.kitti_type]
        ln, w, h = model.size
        assert h0 <= h <= h1 and w0 <= w <= w1 and l0 <= ln <= l1, (name, model.size)
        assert (parts.rho >= 0).all() and (parts.rho <= 1).all()
    car = ob.car_model(np.random.default_rng(0), "sedan")
    parts = car.parts()
    mats = parts.material[parts.kind == TRIANGLE]
    # a curved body of triangles: paint, glass that lets beams through, four tyres and rims
    for name in ("car_paint", "car_glass", "tyre", "rim"):
        assert (mats == material_id(name)).sum() >= 30, name
    glass = parts.material == material_id("car_glass")
    assert (parts.porosity[glass] > 0).all() and (parts.porosity[~glass] == 0).all()
    wheels = [g for g in np.nonzero(parts.kind == GROUP)[0]
              if (parts.material[g + 1:g + 1 + int(parts.params[g, 8])] == material_id(
                  "tyre")).any()]
    assert len(wheels) == 4


def test_walking_moves_the_legs_but_not_the_box():
    ped = ob.pedestrian_model(np.random.default_rng(1))
    a, b = ped.parts(0.4), ped.parts(0.4 + np.pi / 2)
    assert not np.allclose(a.params, b.params)
    np.testing.assert_allclose(ped.parts(0.4 + 2 * np.pi).params, a.params, atol=1e-12)
    standing = ped.parts(0.0)  # phase 0: a standing pose, not a stride
    assert standing.params.shape == a.params.shape and not np.allclose(standing.params,
                                                                       a.params)
    bike = ob.cyclist_model(np.random.default_rng(1))
    assert not np.allclose(bike.parts(0.0).params, bike.parts(1.0).params)  # pedalling
    car = ob.car_model(np.random.default_rng(1))
    assert car.parts(0.0) is car.parts(1.0)  # rigid parts are cached


def test_trees_keep_their_crowns_above_people():
    b = ob.PrimitiveBuilder()
    rng = np.random.default_rng(0)
    for k in range(40):
        ob.add_tree(b, rng, float(k * 10), 0.0)
    prims = b.build()
    crowns = prims.sem == ob.VEGETATION
    zmin = prims.z_bounds()[crowns, 0]
    assert zmin.min() >= ob.CROWN_CLEARANCE - 1e-9
