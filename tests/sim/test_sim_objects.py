"""Composite objects: every part inside the bounding box, plausible KITTI sizes and classes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.classes import SEMANTICKITTI_MOVABLE, kitti_type_is_movable
from dynmap.sensors import HDL64E
from dynmap.sim import objects as ob
from dynmap.sim.camera import points_in_box
from dynmap.sim.lidar import (
    PIXEL_DROPOUT,
    PIXEL_NO_HIT,
    beam_directions,
    measure_hits,
    tilt_matrix,
)
from dynmap.sim.materials import material_id
from dynmap.sim.raycast import cast_rays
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


def _rays_towards(rng, target, n=3000, spread=2.5):
    origin = np.array([0.0, 0.0, 0.0])
    pts = target + rng.uniform(-spread, spread, (n, 3))
    d = pts - origin
    return origin, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("category", ob.OBJECT_CLASSES)
def test_object_shape_is_placed_as_the_world_places_it(category):
    """A shape placed by a yaw-only pose hits what the world's placement (primitives turned
    and shifted) hits; with pitch and roll, what the rays turned into the object's frame
    hit; every hit lies in the object's box and carries its labels."""
    rng = np.random.default_rng(4)
    yaw = 0.7
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = [9.0, -3.0, -1.73]
    model, shape = ob.object_shape(category, pose, np.random.default_rng(7), phase=0.9,
                                   instance=12)
    assert set(shape.prims.sem.tolist()) == {model.sem} and set(
        shape.prims.inst.tolist()) == {12}
    assert model.sem in SEMANTICKITTI_MOVABLE
    o, d = _rays_towards(rng, pose[:3, 3] + [0, 0, model.size[2] / 2],
                         spread=0.6 * max(model.size))
    a = shape.cast(o, d)
    world = model.shape(0.9).transformed(9.0, -3.0, yaw, -1.73)
    b = cast_rays(o, d, world, ground_z=None)
    np.testing.assert_array_equal(a.hit, b.hit)
    fin = np.isfinite(a.t)
    assert fin.sum() > 100
    np.testing.assert_allclose(a.t[fin], b.t[fin], atol=1e-9)
    np.testing.assert_allclose(a.normal[fin], b.normal[fin], atol=1e-9)
    pts = o + a.t[fin, None] * d[fin]
    box = ob.object_box(model, pose)
    assert points_in_box(pts, box, grow=1e-6).all()
    # pitch and roll: the same as casting the rays turned into the object's frame
    tilted = pose @ tilt_matrix(0.2, -0.1)
    _, shape2 = ob.object_shape(category, tilted, np.random.default_rng(7), phase=0.9)
    c = shape2.cast(o, d)
    R, t = tilted[:3, :3], tilted[:3, 3]
    local = cast_rays(-t @ R, d @ R, model.shape(0.9), ground_z=None)
    np.testing.assert_array_equal(c.hit, local.hit)
    fin = np.isfinite(c.t)
    np.testing.assert_allclose(c.t[fin], local.t[fin], atol=1e-9)
    np.testing.assert_allclose(c.normal[fin], local.normal[fin] @ R.T, atol=1e-9)
    assert (np.einsum("ij,ij->i", c.normal[fin], d[fin]) <= 1e-9).all()  # facing the ray
    with pytest.raises(ValueError, match="rigid"):
        ob.object_shape(category, 2 * np.eye(4), rng)


def test_measured_hits_are_what_the_sensor_reports():
    pose = np.eye(4)
    pose[:3, 3] = [12.0, 1.0, -1.73]
    model, shape = ob.object_shape("car", pose, np.random.default_rng(0))
    el = HDL64E.elevations_rad
    az = HDL64E.azimuth_of_column(np.arange(900, 1150))
    d = beam_directions(el, az).reshape(-1, 3)
    ring = np.repeat(np.arange(64), len(az))
    hits = shape.cast(np.zeros(3), d)
    got, sem, inst = measure_hits(hits, d, shape.prims, ring, np.random.default_rng(3))
    again, _, _ = measure_hits(hits, d, shape.prims, ring, np.random.default_rng(3))
    np.testing.assert_array_equal(got.intensity, again.intensity)
    np.testing.assert_array_equal(got.state, again.state)
    miss = hits.hit < 0
    assert miss.any() and (got.state[miss] == PIXEL_NO_HIT).all() and (sem[miss] == 0).all()
    ok = got.ok
    assert ok.sum() > 300 and (sem[ok] == model.sem).all() and (inst[ok] == 1).all()
    # range noise of 2 cm (6 sigma), except the glass's own dropouts and pass-throughs
    assert np.abs(got.range[ok] - hits.t[ok]).max() < 0.12
    assert np.isnan(got.range[~ok]).all() and (got.intensity[~ok] == 0).all()
    assert (got.state[~miss & ~ok] == PIXEL_DROPOUT).any()  # dark tyres, glass
    with pytest.raises(ValueError, match="dirs"):
        measure_hits(hits, d[:5], shape.prims, ring, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown object class"):
        ob.make_object("tram", np.random.default_rng(0))


def test_readme_object_insertion_example_runs(capsys):
    """The README's example of casting a simulated object into a scan runs as written."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    match = re.search(r"<!-- sim-objects-example -->\s*```python\n(.*?)```", text, re.S)
    assert match, "README has no <!-- sim-objects-example --> python block"
    exec(compile(match.group(1), "README.md", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "Pedestrian" in out and int(out.split(":")[1].split()[0]) > 50
