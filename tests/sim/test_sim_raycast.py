"""The numba ray caster against the brute-force reference and against ray marching."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.sim.raycast import (
    HIT_GROUND,
    HIT_NONE,
    _ref_hit,
    build_grid,
    cast_rays,
    cast_rays_reference,
    count_rays_through_boxes,
    hash_u01_reference,
)
from dynmap.sim.shapes import (
    BOX,
    CYLINDER,
    ELLIPSOID,
    GROUP,
    TRIANGLE,
    PrimitiveBuilder,
    PrimitiveSet,
)


def random_scene(rng: np.random.Generator, n: int = 40, extent: float = 30.0,
                 porosity: float = 0.0, kinds: int = 4, groups: bool = False) -> PrimitiveSet:
    """Random boxes, cylinders, ellipsoids and triangles; with ``groups`` some runs of
    primitives sit behind a GROUP box."""
    b = PrimitiveBuilder()
    mark = outer = 0
    for _ in range(n):
        if groups and rng.random() < 0.25:
            b.group_from(mark)  # a group of the last few primitives
            mark = len(b)
        if groups and rng.random() < 0.08:
            b.group_from(outer)  # ... and around some groups and primitives, a second level
            mark = outer = len(b)
        kind = rng.integers(kinds)
        x, y = rng.uniform(-extent, extent, 2)
        yaw = float(rng.uniform(-np.pi, np.pi))
        por = porosity if rng.random() < 0.5 else 0.0
        if kind == BOX:
            size = tuple(rng.uniform(0.2, 6.0, 3))
            b.add_box((x, y, size[2] / 2 + rng.uniform(0, 2)), size, yaw, sem=50, material=0,
                      rho=0.5, porosity=por)
        elif kind == CYLINDER:
            z0 = float(rng.uniform(0, 1))
            b.add_cylinder(x, y, z0, z0 + float(rng.uniform(0.5, 8)), float(rng.uniform(0.05, 2)),
                           sem=80, material=0, rho=0.5, porosity=por)
        elif kind == ELLIPSOID:
            radii = tuple(rng.uniform(0.1, 3.0, 3))
            b.add_ellipsoid((x, y, float(rng.uniform(0, 5))), radii, yaw, sem=70, material=0,
                            rho=0.5, porosity=por)
        else:
            a = np.array([x, y, rng.uniform(0, 4)])
            b.add_triangle(a, a + rng.uniform(-3, 3, 3), a + rng.uniform(-3, 3, 3), sem=10,
                           material=0, rho=0.5, porosity=por)
    if groups:
        b.group_from(mark)
    return b.build()


def random_rays(rng: np.random.Generator, n: int, origin_extent: float = 20.0):
    origins = np.column_stack([rng.uniform(-origin_extent, origin_extent, (n, 2)),
                               rng.uniform(0.5, 4.0, n)])
    d = rng.normal(size=(n, 3))
    d[:, 2] *= 0.3
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


def assert_same_hits(a, b, atol=1e-7):
    np.testing.assert_array_equal(a.hit, b.hit)
    finite = np.isfinite(b.t)
    np.testing.assert_array_equal(np.isfinite(a.t), finite)
    np.testing.assert_allclose(a.t[finite], b.t[finite], atol=atol, rtol=0)
    np.testing.assert_allclose(a.normal[finite], b.normal[finite], atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grid_kernel_matches_brute_force_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    prims = random_scene(rng)
    origins, dirs = random_rays(rng, 350)
    for cell in (1.0, 2.5, 7.0):
        fast = cast_rays(origins, dirs, prims, grid=build_grid(prims, cell=cell), t_max=80.0)
        slow = cast_rays_reference(origins, dirs, prims, t_max=80.0)
        assert_same_hits(fast, slow)
    kinds_hit = {int(prims.kind[h]) for h in slow.hit if h >= 0}
    assert kinds_hit == {BOX, CYLINDER, ELLIPSOID, TRIANGLE}  # every kind was exercised
    assert (slow.hit == HIT_GROUND).any() and (slow.hit == HIT_NONE).any()


@pytest.mark.parametrize("seed", [0, 1])
def test_groups_change_nothing_but_the_work(seed):
    """Members of GROUP boxes are hit exactly as if they stood alone: against the brute
    force reference (which ignores groups) and against the same scene without groups."""
    rng = np.random.default_rng(seed)
    prims = random_scene(rng, n=60, groups=True, porosity=0.4)
    assert (prims.kind == GROUP).sum() >= 5 and prims.group_members().sum() > 20
    assert ((prims.kind == GROUP) & prims.group_members()).any()  # two levels
    origins, dirs = random_rays(rng, 600)
    fast = cast_rays(origins, dirs, prims, t_max=80.0, seed=3)
    assert_same_hits(fast, cast_rays_reference(origins, dirs, prims, t_max=80.0, seed=3))
    assert not np.isin(fast.hit[fast.hit >= 0], np.nonzero(prims.kind == GROUP)[0]).any()
    assert prims.group_members()[fast.hit[fast.hit >= 0]].any()
    flat = prims.ungrouped()
    index = np.nonzero(prims.kind != GROUP)[0]  # flat index -> grouped index
    plain = cast_rays(origins, dirs, flat, t_max=80.0, seed=3)
    # the porosity coin depends on the primitive index, so compare without porosity
    solid = PrimitiveSet(prims.kind, prims.params, prims.sem, prims.inst, prims.material,
                         prims.rho, np.zeros_like(prims.porosity), prims.actor)
    a = cast_rays(origins, dirs, solid, t_max=80.0)
    b = cast_rays(origins, dirs, PrimitiveSet(flat.kind, flat.params, flat.sem, flat.inst,
                                              flat.material, flat.rho,
                                              np.zeros_like(flat.porosity), flat.actor),
                  t_max=80.0)
    mapped = np.where(b.hit >= 0, index[np.maximum(b.hit, 0)], b.hit)
    np.testing.assert_array_equal(a.hit, mapped)
    np.testing.assert_allclose(a.t[np.isfinite(a.t)], b.t[np.isfinite(b.t)], atol=1e-9)
    assert len(plain.t) == len(dirs)


def test_a_box_of_twelve_triangles_is_the_box():
    """Independent of the triangle formulas: a closed mesh of a box returns the box's own
    distances and normals (a ray through an edge may find either face: normals compared
    where the hit is away from the edges)."""
    rng = np.random.default_rng(7)
    c, h, yaw = np.array([2.0, -1.0, 1.5]), np.array([1.5, 0.8, 1.2]), 0.6
    box = PrimitiveBuilder()
    box.add_box(tuple(c), tuple(2 * h), yaw, sem=10, material=0, rho=0.5)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    v = corners * h @ rot.T + c
    faces = []
    for axis in range(3):
        for side in (-1, 1):
            quad = [i for i in range(8) if corners[i, axis] == side]  # 4 corners of a face
            a, b_, c_, d = sorted(quad, key=lambda i: tuple(corners[i]))
            faces += [(a, b_, d), (a, d, c_)]
    mesh = PrimitiveBuilder()
    mesh.add_mesh(v, np.array(faces), sem=10, material=0, rho=0.5)
    mesh.group_from(0)
    origins = c + rng.uniform(-8, 8, (2000, 3))
    origins = origins[~_inside(BOX, box.build().params[0], origins)]
    target = c + rng.uniform(-1.2, 1.2, (len(origins), 3)) * h
    d = target - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = cast_rays(origins, d, box.build(), ground_z=None)
    b = cast_rays(origins, d, mesh.build(), ground_z=None)
    np.testing.assert_array_equal(np.isfinite(a.t), np.isfinite(b.t))
    fin = np.isfinite(a.t)
    assert fin.mean() > 0.5
    np.testing.assert_allclose(a.t[fin], b.t[fin], atol=1e-9)
    p = origins[fin] + a.t[fin, None] * d[fin]
    local = np.abs((p - c) @ rot) / h  # 1 on the face hit, < 1 on the other two axes
    away = np.sort(local, axis=1)[:, 1] < 0.999
    np.testing.assert_allclose(a.normal[fin][away], b.normal[fin][away], atol=1e-9)


def test_porous_primitives_pass_rays_reproducibly():
    rng = np.random.default_rng(5)
    prims = random_scene(rng, porosity=0.6)
    origins, dirs = random_rays(rng, 800)
    fast = cast_rays(origins, dirs, prims, t_max=80.0, seed=11)
    assert_same_hits(fast, cast_rays_reference(origins, dirs, prims, t_max=80.0, seed=11))
    again = cast_rays(origins, dirs, prims, t_max=80.0, seed=11)
    np.testing.assert_array_equal(fast.hit, again.hit)
    other = cast_rays(origins, dirs, prims, t_max=80.0, seed=12)
    assert (other.hit != fast.hit).any()


def test_porosity_share_of_rays_passes():
    b = PrimitiveBuilder()
    b.add_box((10.0, 0.0, 0.0), (1.0, 40.0, 40.0), 0.0, sem=70, material=0, rho=0.3,
              porosity=0.3)
    prims = b.build()
    rng = np.random.default_rng(0)
    d = np.column_stack([np.ones(4000), rng.uniform(-0.5, 0.5, (4000, 2))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = cast_rays(np.zeros(3), d, prims, ground_z=None)
    assert abs((hits.hit == HIT_NONE).mean() - 0.3) < 0.03


def test_hash_matches_reference():
    from dynmap.sim.raycast import _hash_u01

    for seed, ray, prim in [(0, 0, 0), (1, 2, 3), (2**40 + 7, 123456, 999), (5, 10**6, 1)]:
        assert _hash_u01(np.uint64(seed), ray, prim) == hash_u01_reference(seed, ray, prim)
    vals = [hash_u01_reference(3, i, 7) for i in range(5000)]
    assert 0.0 <= min(vals) and max(vals) < 1.0 and abs(np.mean(vals) - 0.5) < 0.02


def _inside(kind, q, p):
    """Whether point(s) p ((3,) or (M, 3)) lie inside the primitive (plain inequalities)."""
    p = np.atleast_2d(p)
    if kind == CYLINDER:
        out = (((p[:, 0] - q[0]) ** 2 + (p[:, 1] - q[1]) ** 2 <= q[4] ** 2)
               & (q[2] <= p[:, 2]) & (p[:, 2] <= q[3]))
    else:
        c, s = q[6], q[7]
        d = p - q[:3]
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        if kind == BOX:
            out = (np.abs(u) <= q[3]) & (np.abs(v) <= q[4]) & (np.abs(d[:, 2]) <= q[5])
        else:
            out = (u / q[3]) ** 2 + (v / q[4]) ** 2 + (d[:, 2] / q[5]) ** 2 <= 1.0
    return out if len(out) > 1 else bool(out[0])


def test_intersections_agree_with_ray_marching():
    """Independent of the formulas: march along the ray and find where it enters."""
    rng = np.random.default_rng(3)
    prims = random_scene(rng, n=30, extent=6.0, kinds=3)  # solids only
    step = 0.002
    checked = 0
    for p in range(len(prims)):
        kind, q = int(prims.kind[p]), prims.params[p]
        for _ in range(4):
            target = q[:3] + rng.normal(0, 0.3, 3)
            o = target + rng.normal(0, 1, 3) * 8
            if _inside(kind, q, o):
                continue
            d = (target - o) / np.linalg.norm(target - o)
            t, normal = _ref_hit(kind, o, d, q, 1e-9)
            ts = np.arange(0, np.linalg.norm(target - o) + 12.0, step)
            inside = _inside(kind, q, o + ts[:, None] * d)
            if not inside.any():
                assert not np.isfinite(t)
                continue
            t_march = ts[np.argmax(inside)]
            assert abs(t - t_march) <= step + 1e-9
            assert normal @ d < 1e-9 and abs(np.linalg.norm(normal) - 1) < 1e-9
            checked += 1
    assert checked > 60


def test_edge_cases_axis_aligned_vertical_inside_and_outside_grid():
    b = PrimitiveBuilder()
    b.add_box_between(2, -1, 0, 4, 1, 2, sem=50, material=0, rho=0.5)
    b.add_cylinder(0, 5, 0, 3, 0.5, sem=80, material=0, rho=0.5)
    b.add_ellipsoid((-5, 0, 1), (1, 1, 1), sem=70, material=0, rho=0.5)
    prims = b.build()
    o = np.array([0.0, 0.0, 1.0])
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                    dtype=float)
    hits = cast_rays(o, dirs, prims)
    assert hits.hit.tolist() == [0, 2, 1, HIT_NONE, HIT_NONE, HIT_GROUND]
    np.testing.assert_allclose(hits.t[[0, 1, 2, 5]], [2.0, 4.0, 4.5, 1.0])
    np.testing.assert_allclose(hits.normal[0], [-1, 0, 0])
    # a ray grazing the box's top face plane and one starting inside the box
    graze = cast_rays(np.array([0.0, 0.0, 2.0]), dirs[:1], prims, ground_z=None)
    assert_same_hits(graze, cast_rays_reference(np.array([0.0, 0.0, 2.0]), dirs[:1], prims,
                                                ground_z=None))
    inside = cast_rays(np.array([3.0, 0.0, 1.0]), dirs[:1], prims, ground_z=None)
    assert inside.hit[0] == HIT_NONE  # a surface is only seen from outside
    # origin far outside the grid, looking at it and looking away
    far = np.array([-100.0, 0.0, 1.0])
    hits = cast_rays(far, dirs[:2], prims)
    assert hits.hit.tolist() == [2, HIT_NONE]
    assert math.isclose(hits.t[0], 94.0)
    # straight down onto a cylinder's cap
    cap = cast_rays(np.array([0.0, 5.0, 10.0]), dirs[5:], prims)
    assert cap.hit[0] == 1 and math.isclose(cap.t[0], 7.0)
    np.testing.assert_allclose(cap.normal[0], [0, 0, 1])


def test_empty_scene_and_t_max():
    empty = PrimitiveSet.empty()
    d = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    hits = cast_rays(np.array([0.0, 0.0, 1.5]), d, empty)
    assert hits.hit.tolist() == [HIT_GROUND, HIT_NONE]
    short = cast_rays(np.array([0.0, 0.0, 1.5]), d, empty, t_max=1.0)
    assert short.hit.tolist() == [HIT_NONE, HIT_NONE] and np.isinf(short.t).all()


def test_bad_rays_are_rejected():
    prims = PrimitiveSet.empty()
    with pytest.raises(ValueError, match="unit"):
        cast_rays(np.zeros(3), np.array([[2.0, 0, 0]]), prims)
    with pytest.raises(ValueError, match="finite"):
        cast_rays(np.zeros(3), np.array([[np.nan, 0, 0]]), prims)
    with pytest.raises(ValueError, match=r"\(R, 3\)"):
        cast_rays(np.zeros(3), np.zeros((4, 2)), prims)


def test_grid_lists_every_overlapping_primitive():
    rng = np.random.default_rng(9)
    prims = random_scene(rng, n=25)
    grid = build_grid(prims, cell=3.0)
    bounds = prims.xy_bounds()
    for iy in range(grid.ny):
        for ix in range(grid.nx):
            c = iy * grid.nx + ix
            listed = set(grid.items[grid.cell_start[c]:grid.cell_start[c + 1]].tolist())
            x0, y0 = grid.x0 + ix * grid.cell, grid.y0 + iy * grid.cell
            expect = {p for p in range(len(prims))
                      if bounds[p, 0] < x0 + grid.cell and bounds[p, 2] >= x0
                      and bounds[p, 1] < y0 + grid.cell and bounds[p, 3] >= y0}
            assert expect <= listed


def test_box_ray_counts_match_brute_force():
    rng = np.random.default_rng(4)
    boxes = []
    for _ in range(6):
        c, s = np.cos(a := rng.uniform(-np.pi, np.pi)), np.sin(a)
        boxes.append([*rng.uniform(-15, 15, 2), rng.uniform(0, 2), *rng.uniform(0.3, 3, 3), c, s])
    boxes = np.array(boxes)
    _, dirs = random_rays(rng, 3000)
    hit_range = rng.uniform(1, 30, 3000)
    hit_range[::7] = np.inf
    entered, seen, blocked = count_rays_through_boxes(np.zeros(3), dirs, boxes, t_max=25.0,
                                                      hit_range=hit_range, grow=0.1)
    for b, q in enumerate(boxes):
        t_in = np.array([_ref_hit(BOX, np.zeros(3), d, q, 0.0)[0] for d in dirs])
        e = int((t_in < 25.0).sum())
        bl = int(((t_in < 25.0) & (hit_range < t_in - 0.1)).sum())
        grown = q.copy()
        grown[3:6] += 0.1
        fin = np.isfinite(hit_range)
        s = int(_inside(BOX, grown, dirs[fin] * hit_range[fin, None]).sum())
        assert entered[b] == e and seen[b] == s and blocked[b] == bl
    assert entered.sum() > 0 and seen.sum() > 0 and blocked.sum() > 0
