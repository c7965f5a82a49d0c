"""Primitive sets, placement in the world and the painted ground."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.sim.shapes import (
    BOX,
    CYLINDER,
    GROUP,
    N_PARAMS,
    TRIANGLE,
    GroundPatch,
    PrimitiveBuilder,
    PrimitiveSet,
    ground_properties,
    ground_properties_reference,
)


def _sample_surface(kind, q, n=200, rng=None):
    """Points on the primitive's surface (for bounds checks)."""
    rng = rng or np.random.default_rng(0)
    if kind == CYLINDER:
        a = rng.uniform(0, 2 * np.pi, n)
        return np.column_stack([q[0] + q[4] * np.cos(a), q[1] + q[4] * np.sin(a),
                                rng.uniform(q[2], q[3], n)])
    c, s = q[6], q[7]
    if kind == BOX:
        local = rng.uniform(-1, 1, (n, 3))
        ax = rng.integers(3, size=n)
        local[np.arange(n), ax] = np.sign(local[np.arange(n), ax])
        local *= q[3:6]
    else:
        v = rng.normal(size=(n, 3))
        local = v / np.linalg.norm(v, axis=1, keepdims=True) * q[3:6]
    x = c * local[:, 0] - s * local[:, 1] + q[0]
    y = s * local[:, 0] + c * local[:, 1] + q[1]
    return np.column_stack([x, y, local[:, 2] + q[2]])


def _builder_with_all_kinds() -> PrimitiveSet:
    b = PrimitiveBuilder()
    b.add_box((1.0, 2.0, 0.5), (2.0, 1.0, 1.0), 0.3, sem=10, material=0, rho=0.2)
    b.add_cylinder(-1.0, 0.5, 0.0, 2.0, 0.3, sem=80, material=0, rho=0.2)
    b.add_ellipsoid((0.5, -1.0, 1.5), (0.4, 0.2, 0.3), -0.7, sem=30, material=0, rho=0.2)
    return b.build()


def _on_surface(kind, q, pts) -> np.ndarray:
    """(M,) how far the implicit surface equation is from holding (0 on the surface)."""
    if kind == CYLINDER:
        return np.abs(np.hypot(pts[:, 0] - q[0], pts[:, 1] - q[1]) - q[4])
    c, s = q[6], q[7]
    d = pts - q[:3]
    u = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    if kind == BOX:
        return np.abs(np.max(np.abs(u) / q[3:6], axis=1) - 1.0)
    return np.abs(np.sum((u / q[3:6]) ** 2, axis=1) - 1.0)


def test_transformed_moves_every_surface_point_rigidly():
    local = _builder_with_all_kinds()
    x, y, yaw = 10.0, -4.0, 2.2
    world = local.transformed(x, y, yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    for p in range(len(local)):
        pts = _sample_surface(int(local.kind[p]), local.params[p])
        assert _on_surface(int(local.kind[p]), local.params[p], pts).max() < 1e-9
        moved = np.column_stack([c * pts[:, 0] - s * pts[:, 1] + x,
                                 s * pts[:, 0] + c * pts[:, 1] + y, pts[:, 2]])
        assert _on_surface(int(world.kind[p]), world.params[p], moved).max() < 1e-9
        b = world.xy_bounds()[p]
        assert (moved[:, 0] >= b[0] - 1e-9).all() and (moved[:, 0] <= b[2] + 1e-9).all()
        assert (moved[:, 1] >= b[1] - 1e-9).all() and (moved[:, 1] <= b[3] + 1e-9).all()


def test_bounds_contain_surface_and_are_tight():
    prims = _builder_with_all_kinds().transformed(3.0, 1.0, 0.9)
    xy, z = prims.xy_bounds(), prims.z_bounds()
    for p in range(len(prims)):
        pts = _sample_surface(int(prims.kind[p]), prims.params[p], n=4000)
        assert (pts[:, 0] >= xy[p, 0] - 1e-9).all() and (pts[:, 0] <= xy[p, 2] + 1e-9).all()
        assert (pts[:, 1] >= xy[p, 1] - 1e-9).all() and (pts[:, 1] <= xy[p, 3] + 1e-9).all()
        assert (pts[:, 2] >= z[p, 0] - 1e-9).all() and (pts[:, 2] <= z[p, 1] + 1e-9).all()
        assert pts[:, 0].max() > xy[p, 2] - 0.05 and pts[:, 0].min() < xy[p, 0] + 0.05


def test_concat_labels_and_validation():
    a = _builder_with_all_kinds().with_labels(inst=7, actor=3)
    both = PrimitiveSet.concat([a, PrimitiveSet.empty(), a])
    assert len(both) == 6 and set(both.inst.tolist()) == {7} and set(both.actor.tolist()) == {3}
    assert len(PrimitiveSet.concat([])) == 0
    b = PrimitiveBuilder()
    with pytest.raises(ValueError, match="reflectivity"):
        b.add_box((0, 0, 0), (1, 1, 1), 0.0, sem=1, material=0, rho=1.5)
    with pytest.raises(ValueError, match="positive"):
        b.add_box((0, 0, 0), (1, 0, 1), 0.0, sem=1, material=0, rho=0.5)
    with pytest.raises(ValueError, match="porosity"):
        b.add_ellipsoid((0, 0, 0), (1, 1, 1), sem=1, material=0, rho=0.5, porosity=1.0)
    with pytest.raises(ValueError, match="cylinder"):
        b.add_cylinder(0, 0, 1.0, 0.5, 0.2, sem=1, material=0, rho=0.5)
    with pytest.raises(ValueError, match="kind"):
        PrimitiveSet(np.array([7], np.int8), np.zeros((1, N_PARAMS)), np.zeros(1, np.uint16),
                     np.zeros(1, np.uint16), np.zeros(1, np.uint8), np.zeros(1, np.float32),
                     np.zeros(1, np.float32), np.zeros(1, np.int32))


def test_ground_lookup_matches_reference_and_later_patches_win():
    rng = np.random.default_rng(1)
    patches = [GroundPatch(int(rng.choice([40, 44, 48, 60])), int(rng.integers(4)),
                           float(rng.uniform(0, 1)), tuple(rng.uniform(-10, 10, 2)),
                           tuple(rng.uniform(0.1, 8, 2)), float(rng.uniform(-3, 3)))
               for _ in range(30)]
    default = GroundPatch(72, 4, 0.3, (0, 0), (1, 1))
    xy = rng.uniform(-14, 14, (5000, 2))
    fast = ground_properties(patches, xy, default)
    slow = ground_properties_reference(patches, xy, default)
    for f, s in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(f, s)
    assert (fast[0] == 72).any() and len(np.unique(fast[0])) >= 4
    two = [GroundPatch(40, 0, 0.2, (0, 0), (4, 4)), GroundPatch(60, 2, 0.6, (0, 0), (1, 1))]
    sem, _, rho = ground_properties(two, np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]]),
                                    default)
    assert sem.tolist() == [60, 40, 72] and rho[0] == np.float32(0.6)


def _triangle_corners(q):
    return np.stack([q[0:3], q[0:3] + q[3:6], q[0:3] + q[6:9]])


def test_triangles_move_rigidly_and_groups_cover_their_members():
    rng = np.random.default_rng(2)
    b = PrimitiveBuilder()
    b.add_box((0.5, 0.0, 0.4), (1.0, 0.6, 0.8), 0.2, sem=10, material=0, rho=0.3)
    for _ in range(6):
        a = rng.uniform(-1, 1, 3) + [0, 0, 1]
        b.add_triangle(a, a + rng.uniform(-0.5, 0.5, 3), a + rng.uniform(-0.5, 0.5, 3), sem=10,
                       material=0, rho=0.3)
    b.add_triangle((0, 0, 0), (1, 1, 1), (2, 2, 2), sem=10, material=0, rho=0.3)  # degenerate
    assert len(b) == 7
    local = b.build().as_group(sem=10)
    assert local.kind[0] == GROUP and local.params[0, 8] == 7 and len(local) == 8
    assert local.group_members().tolist() == [False] + [True] * 7
    x, y, z, yaw = 5.0, -3.0, 0.13, -1.1
    world = local.transformed(x, y, yaw, z)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for p in np.nonzero(local.kind == TRIANGLE)[0]:
        want = _triangle_corners(local.params[p]) @ R.T + [x, y, z]
        np.testing.assert_allclose(_triangle_corners(world.params[p]), want, atol=1e-12)
    # the group's box (a BOX row) contains every member's sampled surface, after the move
    box = world.params[0, :8]
    members = world.ungrouped()
    pts = [_triangle_corners(q) for q in members.params[members.kind == TRIANGLE]]
    pts.append(_sample_surface(BOX, members.params[0], n=500))
    pts = np.vstack(pts)
    d = pts - box[:3]
    u = np.column_stack([box[6] * d[:, 0] + box[7] * d[:, 1],
                         -box[7] * d[:, 0] + box[6] * d[:, 1], d[:, 2]])
    assert (np.abs(u) <= box[3:6] + 1e-9).all()
    # bounds of triangles are those of their corners
    xy, zb = world.xy_bounds(), world.z_bounds()
    for p in np.nonzero(world.kind == TRIANGLE)[0]:
        v = _triangle_corners(world.params[p])
        np.testing.assert_allclose(xy[p], [*v[:, :2].min(0), *v[:, :2].max(0)])
        np.testing.assert_allclose(zb[p], [v[:, 2].min(), v[:, 2].max()])
    with pytest.raises(ValueError, match="group"):
        PrimitiveSet(world.kind[:3], world.params[:3], world.sem[:3], world.inst[:3],
                     world.material[:3], world.rho[:3], world.porosity[:3], world.actor[:3])
