"""The counting grid (eqs. 1-4) against plain-loop references."""

from __future__ import annotations

import numpy as np
import pytest
from mapping_reference import assert_same_map, cells_dict, reference_map

from dynmap.mapping.grid import (
    CountingGrid,
    MapConfig,
    block_shard,
    mean_probability_per_cell,
    pack_keys,
)


def _scene(seed: int, n: int = 250, spread: float = 7.0):
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-1, 1, 3)
    pts = origin + rng.normal(0, spread, (n, 3))
    p = rng.uniform(0, 1, n).astype(np.float32)
    dirs = rng.normal(0, 1, (20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origin, pts, p, dirs


@pytest.mark.parametrize("block_size", [2, 8])
def test_random_scan_matches_reference(block_size):
    cfg = MapConfig(voxel_size=0.25, block_size=block_size, max_range=9.0, min_range=0.5,
                    track_probability=True, no_return_range=None if block_size == 2 else 4.0)
    origin, pts, p, dirs = _scene(block_size)
    grid = CountingGrid(cfg, capacity_blocks=16)  # forces several growth steps
    grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    assert_same_map(cells_dict(grid.to_cells()), reference_map(origin, pts, p, cfg, dirs))


def test_hit_precedence_matches_reference():
    cfg = MapConfig(block_size=4, max_range=9.0, hit_precedence=True, track_probability=True)
    origin, pts, p, dirs = _scene(12, n=300, spread=4.0)
    grid = CountingGrid(cfg, capacity_blocks=16)
    grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    ref = reference_map(origin, pts, p, cfg, dirs)
    assert_same_map(cells_dict(grid.to_cells()), ref)
    # A second scan: the first scan's stamps must not shield anything now.
    origin2 = origin + 0.4
    grid.insert_world(pts[::2], origin2, p[::2])
    ref2 = reference_map(origin2, pts[::2], p[::2], cfg)
    for c, v in ref2.items():
        r = ref.setdefault(c, [0.0, 0.0, 0.0, 0.0])
        ref[c] = [a + b for a, b in zip(r, v, strict=True)]
    assert_same_map(cells_dict(grid.to_cells()), ref)
    # The scene is dense enough that some pass-throughs were really shielded.
    one = CountingGrid(cfg)
    one.insert_world(pts, origin, p)
    plain = CountingGrid(cfg.model_copy(update={"hit_precedence": False}))
    plain.insert_world(pts, origin, p)
    assert plain.to_cells().beta.sum() > one.to_cells().beta.sum()


def test_far_points_dropped_and_no_return_off():
    cfg = MapConfig(max_range=6.0, far_points_as_max_range=False, insert_no_return_beams=False)
    origin, pts, p, dirs = _scene(3)
    grid = CountingGrid(cfg)
    grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    assert_same_map(cells_dict(grid.to_cells()), reference_map(origin, pts, p, cfg, dirs),
                    with_p=False)


def test_hand_built_rays():
    cfg = MapConfig(voxel_size=1.0, block_size=4, max_range=5.0)
    grid = CountingGrid(cfg)
    origin = [0.5, 0.5, 0.5]
    pts = np.array([[3.5, 0.5, 0.5],     # ends in (3,0,0), p = 0.25
                    [3.5, 0.5, 0.5],     # same cell again, p = 1
                    [10.5, 0.5, 0.5]])   # farther than 5 m: maximum-range beam
    grid.insert_world(pts, origin, p=np.array([0.25, 1.0, 0.0]),
                      no_return_dirs=[[0.0, -1.0, 0.0]])
    cells = cells_dict(grid.to_cells())
    expected = {
        (0, 0, 0): [0.0, 4.0],   # every beam starts here (3 points + 1 no-return)
        (1, 0, 0): [0.0, 3.0],
        (2, 0, 0): [0.0, 3.0],
        (3, 0, 0): [0.75, 1.25 + 1.0],  # alpha 1-0.25+1-1, beta 0.25+1 ends + 1 pass (far)
        (4, 0, 0): [0.0, 1.0],   # only the far beam, cut at x = 5.5: its cut cell gets nothing
        (0, -1, 0): [0.0, 1.0], (0, -2, 0): [0.0, 1.0], (0, -3, 0): [0.0, 1.0],
        (0, -4, 0): [0.0, 1.0],  # no-return beam cut at y = -4.5: cell -5 gets nothing
    }
    assert set(cells) == set(expected)
    for c, (a, b) in expected.items():
        assert cells[c][:2] == pytest.approx([a, b]), c
    m = grid.lookup_cells(np.array([[3, 0, 0]])).reflectance[0]
    assert m == pytest.approx(0.75 / 3.0)


def test_sensor_frame_insert_equals_world_insert():
    # A pose with a 90° yaw and dyadic translation transforms points exactly.
    T = np.array([[0.0, -1.0, 0.0, 2.5], [1.0, 0.0, 0.0, -1.25], [0.0, 0.0, 1.0, 1.75],
                  [0.0, 0.0, 0.0, 1.0]])
    rng = np.random.default_rng(4)
    pts = rng.uniform(-8, 8, (300, 3))
    p = rng.uniform(0, 1, 300).astype(np.float32)
    dirs = rng.normal(0, 1, (10, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    cfg = MapConfig(max_range=9.0)
    a = CountingGrid(cfg)
    a.insert_scan(pts, T, p, no_return_dirs=dirs)
    b = CountingGrid(cfg)
    b.insert_world(pts @ T[:3, :3].T + T[:3, 3], T[:3, 3], p,
                   no_return_dirs=dirs @ T[:3, :3].T)
    ca, cb = a.to_cells(), b.to_cells()
    assert np.array_equal(ca.keys, cb.keys)
    assert np.array_equal(ca.alpha, cb.alpha) and np.array_equal(ca.beta, cb.beta)


def test_block_size_and_capacity_do_not_change_the_map():
    origin, pts, p, dirs = _scene(5, n=400)
    maps = []
    for bs, cap in [(2, 16), (4, 16), (8, 4096), (16, 16), (32, 16)]:
        g = CountingGrid(MapConfig(block_size=bs, max_range=12.0), capacity_blocks=cap)
        g.insert_world(pts, origin, p, no_return_dirs=dirs)
        maps.append(g.to_cells())
    for c in maps[1:]:
        assert np.array_equal(c.keys, maps[0].keys)
        assert np.array_equal(c.alpha, maps[0].alpha)
        assert np.array_equal(c.beta, maps[0].beta)


def _build(scans, cfg):
    g = CountingGrid(cfg)
    for origin, pts, p, dirs in scans:
        g.insert_world(pts, origin, p, no_return_dirs=dirs)
    return g


def test_maps_of_parts_add_up_to_the_map_of_the_whole():
    cfg = MapConfig(max_range=10.0, track_probability=True)
    scans = [_scene(s, n=150) for s in range(6)]
    whole = _build(scans, cfg).to_cells()
    part_a, part_b = _build(scans[:2], cfg), _build(scans[2:], cfg)
    summed = (part_a + part_b).to_cells()
    assert np.array_equal(summed.keys, whole.keys)
    assert np.array_equal(summed.beta, whole.beta) or np.allclose(summed.beta, whole.beta)
    assert np.allclose(summed.alpha, whole.alpha, atol=1e-5)
    assert np.allclose(summed.sum_p, whole.sum_p, atol=1e-5)
    assert np.array_equal(summed.end_count, whole.end_count)
    # In place, and the operands of + are untouched.
    before = part_a.to_cells()
    _ = part_a + part_b
    assert np.array_equal(part_a.to_cells().beta, before.beta)
    part_a.add_(part_b)
    assert np.allclose(part_a.to_cells().alpha, whole.alpha, atol=1e-5)


def test_add_rejects_other_geometry():
    with pytest.raises(ValueError, match="voxel_size"):
        CountingGrid(MapConfig(voxel_size=0.25)).add_(CountingGrid(MapConfig(voxel_size=0.5)))
    with pytest.raises(TypeError):
        CountingGrid().add_("map")


def test_flat_arrays_roundtrip_and_duplicates_sum():
    cfg = MapConfig(track_probability=True, max_range=10.0)
    g = _build([_scene(8)], cfg)
    c = g.to_cells()
    back = CountingGrid.from_cells(c.keys.astype(np.int32), c.alpha, c.beta, cfg,
                                   sum_p=c.sum_p, end_count=c.end_count).to_cells()
    for name in ("keys", "alpha", "beta", "sum_p", "end_count"):
        assert np.array_equal(getattr(back, name), getattr(c, name)), name
    dup = CountingGrid.from_cells(np.array([[1, 2, 3], [1, 2, 3], [-9, 0, 0]]),
                                  np.array([1.0, 2.0, 0.0]), np.array([0.5, 0.0, 1.0]))
    d = cells_dict(dup.to_cells())
    assert d[(1, 2, 3)][:2] == [3.0, 0.5] and d[(-9, 0, 0)][:2] == [0.0, 1.0]


def test_from_cells_bad_input():
    with pytest.raises(ValueError, match="integer"):
        CountingGrid.from_cells(np.zeros((2, 3)), np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="alpha"):
        CountingGrid.from_cells(np.zeros((2, 3), int), np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="non-negative"):
        CountingGrid.from_cells(np.zeros((1, 3), int), -np.ones(1), np.ones(1))
    with pytest.raises(ValueError, match="sum_p"):
        CountingGrid.from_cells(np.zeros((1, 3), int), np.ones(1), np.ones(1),
                                MapConfig(track_probability=True))


def test_partition_by_block():
    g = _build([_scene(s, n=200) for s in range(3)], MapConfig(max_range=10.0))
    parts = g.partition(3)
    assert sum(p.num_blocks for p in parts) == g.num_blocks
    keys = [pack_keys(p.block_keys()) for p in parts]
    assert len(np.unique(np.concatenate(keys))) == g.num_blocks  # each block once
    for i, p in enumerate(parts):
        assert (block_shard(p.block_keys(), 3) == i).all()
    total = parts[0] + parts[1] + parts[2]
    a, b = total.to_cells(), g.to_cells()
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.alpha, b.alpha)
    assert np.array_equal(a.beta, b.beta)


def test_block_shard_is_deterministic_and_spread():
    blocks = np.stack(np.meshgrid(np.arange(-5, 5), np.arange(-5, 5), np.arange(0, 3),
                                  indexing="ij"), -1).reshape(-1, 3)
    s = block_shard(blocks, 4)
    assert np.array_equal(s, block_shard(blocks[::-1], 4)[::-1])
    counts = np.bincount(s, minlength=4)
    assert counts.min() > 0.15 * len(blocks)
    with pytest.raises(ValueError):
        block_shard(blocks, 0)


def test_static_cells_and_lookup():
    keys = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    alpha = np.array([1.0, 1.0, 3.0, 0.0])
    beta = np.array([1.0, 1.5, 0.0, 2.0])
    g = CountingGrid.from_cells(keys, alpha, beta, MapConfig(voxel_size=0.5))
    s = g.static_cells()
    assert s.keys.tolist() == [[0, 0, 0], [2, 0, 0]]  # m = 0.5 counts as static
    assert g.static_cells(threshold=0.6).keys.tolist() == [[2, 0, 0]]
    assert g.static_cells(min_observations=3).keys.tolist() == [[2, 0, 0]]
    assert np.allclose(s.reflectance, [0.5, 1.0])
    look = g.lookup(np.array([[0.1, 0.1, 0.1], [1.2, 0.4, 0.0], [7.0, 7.0, 7.0],
                              [-0.1, 0.0, 0.0], [8.0 * 2**20 + 0.1, 0.1, 0.1]]))
    # The last point is beyond the packable range; it must not alias cell (0, 0, 0).
    assert look.observed.tolist() == [True, True, False, False, False]
    assert look.alpha.tolist() == [1.0, 3.0, 0.0, 0.0, 0.0]
    assert look.reflectance[0] == 0.5 and np.isnan(look.reflectance[2:]).all()
    assert look.keys.tolist()[3] == [-1, 0, 0]


def test_probability_tracking_and_mean_per_cell():
    rng = np.random.default_rng(9)
    pts = rng.uniform(-3, 3, (500, 3))
    p = rng.uniform(0, 1, 500)
    keys, mean_p, count = mean_probability_per_cell(pts, p, 0.5)
    ref: dict[tuple, list] = {}
    for x, pp in zip(pts, p, strict=True):
        ref.setdefault(tuple(np.floor(x / 0.5).astype(int)), []).append(pp)
    assert len(keys) == len(ref)
    for k, mp, n in zip(keys.tolist(), mean_p, count, strict=True):
        assert n == len(ref[tuple(k)]) and mp == pytest.approx(np.mean(ref[tuple(k)]), 1e-5)
    g = CountingGrid(MapConfig(voxel_size=0.5, track_probability=True, max_range=100.0))
    g.insert_world(pts, [0.0, 0.0, 0.0], p)
    c = g.to_cells()
    ends = c.end_count > 0
    assert ends.sum() == len(keys)
    assert np.allclose(c.mean_probability[ends], mean_p, atol=1e-5)
    with pytest.raises(ValueError, match="track"):
        _ = CountingGrid().to_cells().mean_probability


def test_to_cells_ends_only():
    rng = np.random.default_rng(10)
    pts = rng.uniform(-4, 4, (400, 3))
    p = rng.uniform(0, 1, 400)
    ref_keys, ref_mean, ref_count = mean_probability_per_cell(pts, p, 0.5)
    g = CountingGrid(MapConfig(voxel_size=0.5, block_size=2, track_probability=True,
                               max_range=100.0))
    g.insert_world(pts, [0.1, 0.2, 0.3], p)
    ends = g.to_cells(ends_only=True)
    assert np.array_equal(ends.keys, ref_keys)  # sorted like np.unique's rows
    assert np.array_equal(ends.end_count, ref_count)
    assert np.allclose(ends.mean_probability, ref_mean, atol=1e-5)
    every = g.to_cells()
    assert len(every) > len(ends)
    assert cells_dict(ends) == {k: v for k, v in cells_dict(every).items()
                                if k in set(map(tuple, ref_keys.tolist()))}
    unsorted = g.to_cells(sort=False, ends_only=True)
    assert sorted(map(tuple, unsorted.keys.tolist())) == list(map(tuple, ref_keys.tolist()))
    with pytest.raises(ValueError, match="track_probability"):
        CountingGrid().to_cells(ends_only=True)


def test_all_static_default_and_num_cells():
    g = CountingGrid(MapConfig(max_range=50.0))
    g.insert_world([[2.0, 0.1, 0.1]], [0.1, 0.1, 0.1])
    c = g.to_cells()
    assert c.alpha.sum() == 1.0 and g.num_cells == len(c) == 9  # cells 0-7 passed, 8 end
    assert g.memory_bytes > 0 and "CountingGrid" in repr(g)


@pytest.mark.parametrize("call,match", [
    (lambda g: g.insert_world(np.array([[np.nan, 0, 0]]), [0, 0, 0]), "NaN"),
    (lambda g: g.insert_world(np.zeros((3, 2)), [0, 0, 0]), r"\(N, 3\)"),
    (lambda g: g.insert_world(np.ones((3, 3)), [0, 0, 0], p=np.ones(2)), "shape"),
    (lambda g: g.insert_world(np.ones((2, 3)), [0, 0, 0], p=[0.5, 1.5]), r"\[0, 1\]"),
    (lambda g: g.insert_world(np.ones((2, 3)), [0, 0, 0], p=[0.5, np.nan]), r"\[0, 1\]"),
    (lambda g: g.insert_world(np.ones((2, 3)), [0, 0, 0], p=[-0.1, 0.5]), r"\[0, 1\]"),
    (lambda g: g.insert_world(np.ones((2, 3)), [0, np.inf, 0]), "origin"),
    (lambda g: g.insert_world(np.ones((2, 3)), [0, 0, 0], no_return_dirs=np.zeros((1, 3))),
     "zero-length"),
    (lambda g: g.insert_scan(np.ones((2, 3)), np.eye(3)), "4, 4"),
    (lambda g: g.insert_scan(np.ones((2, 3)), np.diag([1.0, 1.0, -1.0, 1.0])), "rotation"),
    (lambda g: g.insert_world(np.ones((2, 3)), [1e9, 0, 0]), "extent"),
])
def test_bad_input_raises_before_numba(call, match):
    g = CountingGrid()
    with pytest.raises(ValueError, match=match):
        call(g)
    assert g.num_blocks == 0


def test_config_validation():
    with pytest.raises(ValueError, match="power of two"):
        MapConfig(block_size=6)
    with pytest.raises(ValueError):
        MapConfig(voxel_size=0.25, colour="red")
    with pytest.raises(ValueError):
        MapConfig(voxel_size=-1.0)
    with pytest.raises(ValueError, match="min_range"):
        MapConfig(min_range=10.0, max_range=5.0)
    for name, field in MapConfig.model_fields.items():
        assert field.description, name


@pytest.mark.realdata
def test_real_scan_matches_reference(semantickitti_seq):
    from dynmap.io.kitti import (
        camera_to_lidar_poses,
        read_bin,
        read_odometry_calib,
        read_poses,
    )

    _, tr = read_odometry_calib(semantickitti_seq / "calib.txt")
    poses = camera_to_lidar_poses(read_poses(semantickitti_seq / "poses.txt"), tr)
    pts = read_bin(semantickitti_seq / "velodyne" / "000001.bin")[0][::600]
    cfg = MapConfig(max_range=40.0)
    g = CountingGrid(cfg)
    g.insert_scan(pts, poses[1])
    world = pts.astype(np.float64) @ poses[1][:3, :3].T + poses[1][:3, 3]
    w = CountingGrid(cfg)
    w.insert_world(world, poses[1][:3, 3])
    ref = reference_map(poses[1][:3, 3], world, np.zeros(len(pts)), cfg)
    # The sensor-frame insert transforms in the kernel (other rounding than numpy's matmul),
    # so compare the exact reference with the world-frame insert and the two inserts loosely.
    assert_same_map(cells_dict(w.to_cells()), ref, with_p=False)
    assert abs(g.num_cells - w.num_cells) <= 0.01 * w.num_cells
    assert len(g.static_cells()) > 0.9 * len(w.static_cells())


@pytest.mark.parametrize("track", [True, False])
@pytest.mark.parametrize("block_size", [2, 8])
def test_unsorted_cells_kernel_equals_plain_gather(track, block_size):
    """The one-pass kernel behind ``to_cells(sort=False)`` and ``changed_cells`` gives the
    cells, in the order and with the values, that the plain gather of every observed flat
    index gives; the sorted path holds the same cells."""
    cfg = MapConfig(block_size=block_size, max_range=9.0, track_probability=track)
    grid = CountingGrid(cfg, capacity_blocks=16)
    for seed in range(3):
        origin, pts, p, dirs = _scene(20 + seed, n=200)
        grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    used = grid.num_blocks * grid._ncell
    seen = (grid._alpha[:used] + grid._beta[:used]) > 0
    if track:
        seen |= grid._end_count[:used] > 0
    plain = grid._cells_at(np.flatnonzero(seen), sort=False)
    fast = grid.to_cells(sort=False)
    for name in ("keys", "alpha", "beta", "sum_p", "end_count"):
        a, b = getattr(plain, name), getattr(fast, name)
        if a is None:
            assert b is None
            continue
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert cells_dict(grid.to_cells(sort=True)) == cells_dict(fast)
    assert len(grid._block_cells(np.zeros(0, np.int64))) == 0


def test_cell_chunks_are_every_cell_in_one_order_whatever_the_allocation():
    """The chunks hold exactly the observed cells; a map built with its blocks allocated in
    another order (scans inserted in reverse, other capacities) gives the same chunks."""
    cfg = MapConfig(block_size=4, max_range=9.0, track_probability=True)
    scans = [_scene(30 + s, n=150) for s in range(4)]
    a = CountingGrid(cfg, capacity_blocks=16)
    for origin, pts, p, dirs in scans:
        a.insert_world(pts, origin, p, no_return_dirs=dirs)
    b = CountingGrid.from_cells(*[getattr(a.to_cells(), f) for f in ("keys", "alpha", "beta")],
                                cfg, sum_p=a.to_cells().sum_p,
                                end_count=a.to_cells().end_count)
    # from_cells allocates in key order, a in beam order: the block tables differ
    assert not np.array_equal(a._blocks[:a.num_blocks], b._blocks[:b.num_blocks])
    chunks_a = list(a.cell_chunks(chunk_blocks=7))
    chunks_b = list(b.cell_chunks(chunk_blocks=100_000))
    assert len(chunks_a) > 1 and len(chunks_b) == 1
    for name in ("keys", "alpha", "beta", "sum_p", "end_count"):
        np.testing.assert_array_equal(np.concatenate([getattr(c, name) for c in chunks_a]),
                                      getattr(chunks_b[0], name))
    assert chunks_a[0].keys.dtype == np.int32
    whole = np.concatenate([c.keys for c in chunks_a]).astype(np.int64)
    assert cells_dict(a.to_cells()) == cells_dict(type(a.to_cells())(
        whole, *[np.concatenate([getattr(c, f) for c in chunks_a])
                 for f in ("alpha", "beta", "sum_p", "end_count")]))
    assert a.count_observed() == len(whole) == len(a.to_cells())


@pytest.mark.parametrize("threshold", [None, 0.5, 0.0, 1.0])
def test_static_at_equals_the_lookup(threshold):
    """The one-pass kernel against ``lookup(points).reflectance >= threshold``, on points in
    observed, unobserved and unallocated cells, on cell faces and far away."""
    cfg = MapConfig(block_size=4, max_range=9.0)
    grid = CountingGrid(cfg)
    for seed in range(3):
        origin, pts, p, dirs = _scene(40 + seed, n=300)
        grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    rng = np.random.default_rng(5)
    query = np.vstack([rng.uniform(-12, 12, (5000, 3)),
                       rng.integers(-20, 20, (500, 3)) * cfg.voxel_size,  # on cell faces
                       [[1e9, 0.0, 0.0], [-3e8, 2.0, 1.0]]])  # beyond the packable blocks
    thr = cfg.static_threshold if threshold is None else threshold
    want = grid.lookup(query).reflectance >= thr
    got = grid.static_at(query, threshold)
    np.testing.assert_array_equal(got, want)
    assert not got.all() and (got.any() or thr >= 1.0)


@pytest.mark.parametrize("threshold,min_obs", [(None, None), (0.3, 0), (0.05, 2), (0.0, 0)])
def test_kernel_selections_equal_the_plain_masks(threshold, min_obs):
    """``static_cells`` and ``to_cells(ends_only=True)``, selected by kernels, are the cells
    the plain storage-wide masks select, sorted by key, with the same values."""
    cfg = MapConfig(block_size=4, max_range=9.0, track_probability=True)
    grid = CountingGrid(cfg, capacity_blocks=16)
    for seed in range(3):
        origin, pts, p, dirs = _scene(60 + seed, n=250)
        grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    used = grid.num_blocks * grid._ncell
    a, b = grid._alpha[:used], grid._beta[:used]
    tot = a + b
    thr = cfg.static_threshold if threshold is None else threshold
    mo = cfg.min_observations if min_obs is None else min_obs
    masks = {"static": (tot > 0) & (tot >= mo) & (a >= np.float32(thr) * tot),
             "ends": grid._end_count[:used] > 0}
    got = {"static": grid.static_cells(threshold, min_obs),
           "ends": grid.to_cells(ends_only=True)}
    for name, mask in masks.items():
        want = grid._cells_at(np.flatnonzero(mask), sort=True)
        assert len(want) > 0
        for f in ("keys", "alpha", "beta", "sum_p", "end_count"):
            np.testing.assert_array_equal(getattr(got[name], f), getattr(want, f))
