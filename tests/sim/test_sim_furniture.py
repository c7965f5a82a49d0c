"""Vegetation, street furniture, road surfaces and meshes: shapes, classes (never movable),
porosity, and the mesh builders against plain geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.classes import SEMANTICKITTI_CLASSES, SEMANTICKITTI_MOVABLE
from dynmap.sim import clutter as cl
from dynmap.sim import roads as ro
from dynmap.sim import vegetation as vg
from dynmap.sim.materials import draw_weighted
from dynmap.sim.meshes import loft, ring_strip, tube, wheel
from dynmap.sim.raycast import HIT_GROUND, HIT_NONE, cast_rays, cast_rays_reference
from dynmap.sim.shapes import (
    GROUP,
    GroundPatch,
    PrimitiveBuilder,
    ground_properties,
    ground_properties_reference,
    ground_texture,
    ground_texture_reference,
)


def _static_only(prims) -> None:
    assert not np.isin(prims.sem, list(SEMANTICKITTI_MOVABLE)).any()
    assert set(prims.sem.tolist()) <= set(SEMANTICKITTI_CLASSES)


@pytest.mark.parametrize("kind", list(cl.CLUTTER_KINDS))
def test_street_furniture_is_static_and_stands_on_the_ground(kind):
    for seed in range(4):
        b = PrimitiveBuilder()
        assert cl.add_clutter(b, np.random.default_rng(seed), 3.0, -2.0, 0.4, kind) == kind
        prims = b.build()
        _static_only(prims)
        z = prims.ungrouped().z_bounds()
        assert z[:, 0].min() == pytest.approx(0.0, abs=0.05) and z[:, 1].max() < 11.0
        xy = prims.ungrouped().xy_bounds()
        assert np.abs(xy[:, [0, 2]] - 3.0).max() < 2.0 and np.abs(xy[:, [1, 3]] + 2.0).max() < 2.0
    with pytest.raises(ValueError, match="clutter"):
        cl.add_clutter(PrimitiveBuilder(), np.random.default_rng(0), 0, 0, 0, "statue")


@pytest.mark.parametrize("kind", list(cl.STATIC_KINDS))
def test_clutter_model_is_centred_static_and_inside_its_box(kind):
    for seed in range(40):  # wall faces draw door panels of many widths: no draw may fail
        prims, (length, width, height) = cl.clutter_model(kind, np.random.default_rng(seed))
        _static_only(prims)
        xy, z = prims.xy_bounds(), prims.z_bounds()
        assert np.abs(xy[:, [0, 2]]).max() == pytest.approx(length / 2)
        assert np.abs(xy[:, [1, 3]]).max() == pytest.approx(width / 2)
        assert z[:, 1].max() == pytest.approx(height) and z[:, 0].min() == pytest.approx(0.0,
                                                                                      abs=0.05)
        if kind == "wall_face":
            assert 2.0 <= length <= 7.0 + 0.01 and 1.8 <= height <= 3.2
            assert 0.15 <= width <= 0.44 + 1e-9
    with pytest.raises(ValueError, match="clutter"):
        cl.clutter_model("statue", np.random.default_rng(0))


def test_wall_face_stops_beams_and_may_carry_a_door():
    doors = 0
    for seed in range(20):
        b = PrimitiveBuilder()
        cl.add_wall_face(b, np.random.default_rng(seed), -3.0, 5.0, 3.0, 5.0)
        prims = b.build()
        leaves = prims.ungrouped()
        doors += len(leaves) == 2
        # a beam at 1 m height towards the face ends on its near side
        hits = cast_rays(np.array([0.0, 0.0, 1.0]), np.array([[0.0, 1.0, 0.0]]), prims,
                         ground_z=None)
        k = hits.hit[0]
        assert k >= 0 and prims.kind[k] != GROUP
        assert hits.t[0] == pytest.approx(5.0 - prims.params[k, 4], abs=1e-6)  # half-thickness
    assert 3 <= doors <= 17


def test_walls_and_guard_rails_follow_their_line():
    b = PrimitiveBuilder()
    rng = np.random.default_rng(1)
    cl.add_low_wall(b, rng, 0.0, 0.0, 12.0, 0.0)
    cl.add_guard_rail(b, rng, 0.0, 5.0, 25.0, 5.0, post_every=2.0)
    prims = b.build()
    _static_only(prims)
    rail = (prims.sem == cl.FENCE) & (prims.kind != GROUP)
    posts = rail & (prims.params[:, 5] > 0.35)  # 0.8 m tall posts
    assert posts.sum() == 5 + 5 + 3  # every 2 m in sections of 10, 10 and 5 m
    assert (prims.kind == GROUP).sum() == 1 + 3  # the wall, three rail sections
    # a rail stops a beam at its height, and a beam under it through the posts' gaps goes on
    hits = cast_rays(np.array([10.9, 0.0, 0.65]), np.array([[0.0, 1.0, 0.0]]), prims,
                     ground_z=None)
    assert prims.sem[hits.hit[0]] == cl.FENCE and hits.t[0] == pytest.approx(4.97, abs=0.01)


def test_trees_are_porous_clusters_with_gaps_above_people():
    b = PrimitiveBuilder()
    rng = np.random.default_rng(0)
    for k in range(30):
        vg.add_tree(b, rng, float(k * 12), 0.0)
    prims = b.build()
    _static_only(prims)
    leaves = prims.sem == vg.VEGETATION
    assert leaves.sum() > 30 * 8  # clusters, not one ellipsoid per crown
    assert (prims.porosity[leaves] > 0.2).all()
    assert prims.z_bounds()[leaves, 0].min() >= vg.CROWN_CLEARANCE - 1e-9
    # horizontal beams through the middle of the crowns: some reach the far side
    origins = np.column_stack([np.arange(30) * 12.0, np.full(30, -20.0), np.zeros(30)])
    passed = []
    for k, o in enumerate(origins):
        zc = prims.z_bounds()[leaves & (np.abs(prims.params[:, 0] - 12.0 * k) < 5), :].mean()
        d = np.tile([0.0, 1.0, 0.0], (40, 1))
        oo = np.tile(o + [0.0, 0.0, zc], (40, 1)) + np.column_stack(
            [np.linspace(-1, 1, 40), np.zeros(40), np.zeros(40)])
        passed.append((cast_rays(oo, d, prims, ground_z=None, seed=k).hit == HIT_NONE).mean())
    assert 0.05 < np.mean(passed) < 0.9  # neither a solid ball nor nothing


def test_hedges_and_bushes_are_ragged_and_porous():
    b = PrimitiveBuilder()
    rng = np.random.default_rng(2)
    vg.add_hedge(b, rng, 0.0, 0.0, 20.0, 0.0, height=1.6, thickness=0.9)
    vg.add_bush(b, rng, 30.0, 0.0, radius=1.0)
    vg.add_bush(b, rng, 35.0, 0.0, radius=0.8, z0=0.5)
    prims = b.build()
    _static_only(prims)
    tops = prims.z_bounds()[(prims.kind != GROUP) & (prims.params[:, 0] < 20.5), 1]
    assert tops.max() - np.median(tops) > 0.1  # a ragged top line
    d = np.column_stack([np.zeros(400), np.ones(400), np.zeros(400)])
    o = np.column_stack([np.linspace(0.5, 19.5, 400), np.full(400, -5.0), np.full(400, 0.9)])
    through = (cast_rays(o, d, prims, ground_z=None).hit == HIT_NONE).mean()
    assert 0.0 < through < 0.5
    bush2 = prims.params[(prims.kind != GROUP) & (prims.params[:, 0] > 33), :]
    assert (bush2[:, 2] > 0.5).all()  # the planter's bush sits on its soil


def test_road_surfaces():
    rng = np.random.default_rng(0)
    rhos = [ro.asphalt_rho(rng) for _ in range(500)]
    assert 0.15 <= min(rhos) and max(rhos) <= 0.38 and 0.24 < np.mean(rhos) < 0.28
    zebra = ro.zebra_crossing(rng, (10.0, 0.0), 0.0, 7.0)
    assert len(zebra) == 7 and all(p.sem == ro.LANE_MARKING for p in zebra)
    xy = np.column_stack([np.full(200, 10.0), np.linspace(-3.4, 3.4, 200)])
    sem, _, _ = ground_properties(zebra, xy, GroundPatch(40, 0, 0.2, (0, 0), (1, 1)))
    assert 0.4 < (sem == ro.LANE_MARKING).mean() < 0.6  # stripes and gaps
    wear = ro.surface_wear(np.random.default_rng(5), 0, 100, -5, 5, per_100m2=1.0)
    again = ro.surface_wear(np.random.default_rng(5), 0, 100, -5, 5, per_100m2=1.0)
    assert wear == again and len(wear) > 3
    b = PrimitiveBuilder()
    ro.add_kerb(b, rng, 0, 7.6, 50, 7.6, 0.13)
    ro.add_kerb(b, rng, 3, 0, 3, 20, 0.13)
    k = b.build()
    assert (k.z_bounds()[:, 1] > 0.13).all() and (k.sem == ro.SIDEWALK).all()
    with pytest.raises(ValueError, match="along"):
        ro.add_kerb(b, rng, 0, 0, 5, 5, 0.13)


def test_ground_lookup_with_many_patches_matches_the_reference():
    rng = np.random.default_rng(3)
    patches = ro.surface_wear(rng, -60, 60, -20, 20, per_100m2=4.0)
    patches += ro.zebra_crossing(rng, (5.0, 0.0), 0.3, 9.0)
    assert len(patches) > 150
    default = GroundPatch(72, 4, 0.3, (0, 0), (1, 1))
    xy = np.vstack([rng.uniform(-70, 70, (20_000, 2)),
                    np.array([p.center for p in patches])])  # and every patch's centre
    for f, s in zip(ground_properties(patches, xy, default),
                    ground_properties_reference(patches, xy, default), strict=True):
        np.testing.assert_array_equal(f, s)


def test_ground_texture_matches_its_reference_and_is_smooth():
    rng = np.random.default_rng(4)
    xy = np.vstack([rng.uniform(-300, 300, (400, 2)), [[0, 0], [-0.35, -2.5], [1e5, -1e5]]])
    np.testing.assert_allclose(ground_texture(xy, 9), ground_texture_reference(xy, 9),
                               rtol=0, atol=1e-12)
    big = ground_texture(rng.uniform(-2000, 2000, (50_000, 2)), 1)
    assert abs(big.mean()) < 0.02 and 0.15 < big.std() < 0.35 and np.abs(big).max() <= 1.0
    a = ground_texture(np.array([[3.0, 4.0], [3.01, 4.0]]), 1)
    assert abs(a[0] - a[1]) < 0.02  # smooth at the centimetre scale
    assert not np.allclose(ground_texture(xy, 1), ground_texture(xy, 2))


def test_loft_of_circles_is_a_closed_cylinder():
    """A loft through regular 24-gon sections is a capped prism: along the axis and across it
    the ray distances are those of the cylinder within the polygon's sagitta."""
    n, r, length = 24, 0.8, 4.0
    ang = 2 * np.pi * np.arange(n) / n
    sections = np.stack([np.column_stack([np.full(n, x), r * np.cos(ang), 1.0 + r * np.sin(ang)])
                         for x in np.linspace(-length / 2, length / 2, 5)])
    v, f, where = loft(sections)
    assert len(f) == 2 * n * 4 + 2 * n
    assert set(where[:, 0].tolist()) == {-1, 0, 1, 2, 3, 4}
    b = PrimitiveBuilder()
    b.add_mesh(v, f, sem=10, material=0, rho=0.3)
    prims = b.build()
    rng = np.random.default_rng(0)
    sag = r * (1 - math.cos(math.pi / n))
    o = np.column_stack([rng.uniform(-1.5, 1.5, 300), np.full(300, -5.0), np.full(300, 1.0)])
    d = np.tile([0.0, 1.0, 0.0], (300, 1))
    hits = cast_rays(o, d, prims, ground_z=None)
    assert (hits.hit >= 0).all()
    assert np.abs(hits.t - (5.0 - r)).max() <= sag + 1e-9
    end = cast_rays(np.array([-9.0, 0.1, 1.1]), np.array([[1.0, 0.0, 0.0]]), prims,
                    ground_z=None)
    assert end.t[0] == pytest.approx(9.0 - length / 2, abs=1e-9)  # the end cap closes it
    ref = cast_rays_reference(o[:40], d[:40], prims, ground_z=None)
    np.testing.assert_allclose(hits.t[:40], ref.t, atol=1e-9)


def test_wheel_tube_and_ring_meshes_have_their_sizes():
    v, f, part = wheel((0.5, 0.7, 0.32), 0.32, 0.2, 0.2, sides=10, outward=1.0)
    rr = np.hypot(v[:, 0] - 0.5, v[:, 2] - 0.32)
    assert rr.max() == pytest.approx(0.32) and v[:, 1].min() == pytest.approx(0.6)
    assert v[:, 1].max() == pytest.approx(0.8) and set(part.tolist()) == {0, 1}
    b = PrimitiveBuilder()
    b.add_mesh(v, f, sem=10, material=0, rho=0.1)
    prims = b.build()
    side = cast_rays(np.array([0.5, 5.0, 0.32]), np.array([[0.0, -1.0, 0.0]]), prims,
                     ground_z=None)
    assert side.t[0] == pytest.approx(4.2) and part[side.hit[0]] == 1  # the rim, outside
    v, f = tube((0, 0, 0), (0, 0, 1), 0.1, 0.05, sides=6)
    assert len(f) == 4 * 6 and np.hypot(v[:6, 0], v[:6, 1]).max() == pytest.approx(0.1)
    v, f = ring_strip((0, 0, 0.34), 0.34, 0.05, sides=14)
    rr = np.hypot(v[:, 0], v[:, 2] - 0.34)
    assert rr.max() == pytest.approx(0.34) and rr.min() == pytest.approx(0.29)
    with pytest.raises(ValueError, match="distinct"):
        tube((1, 1, 1), (1, 1, 1), 0.1, 0.1)


def test_ground_is_hit_through_the_gaps():
    """Beams down through a bush's gaps end on the ground, not on nothing."""
    b = PrimitiveBuilder()
    vg.add_bush(b, np.random.default_rng(6), 0.0, 0.0, radius=1.2)
    prims = b.build()
    o = np.column_stack([np.linspace(-1, 1, 200), np.full(200, -4.0), np.full(200, 1.73)])
    d = np.array([0.0, 4.0, -1.3])
    d = np.tile(d / np.linalg.norm(d), (200, 1))
    hits = cast_rays(o, d, prims, seed=3)
    assert (hits.hit == HIT_GROUND).any() and (hits.hit >= 0).any()


def test_draw_weighted_follows_the_weights():
    rng = np.random.default_rng(0)
    weights = {"a": 3.0, "b": 1.0, "never": 0.0}
    draws = [draw_weighted(rng, weights) for _ in range(4000)]
    assert "never" not in draws
    # binomial share of "a": 0.75 with a standard deviation of 0.007 over 4000 draws
    assert draws.count("a") / len(draws) == pytest.approx(0.75, abs=0.04)
    # one draw per call, the same as numpy's own weighted choice of an index
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(20):
        assert draw_weighted(a, weights) == list(weights)[int(b.choice(3, p=[0.75, 0.25, 0.0]))]
