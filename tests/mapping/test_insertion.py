"""The insertion kernels: the `dynmap` preset against the plain reference, and the two-thread
insertion against the one-thread one (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
from mapping_reference import assert_same_map, cells_dict, reference_map

from dynmap.mapping.grid import CountingGrid, MapConfig, map_config


def _scene(seed: int, n: int = 300, spread: float = 5.0):
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-1, 1, 3)
    pts = origin + rng.normal(0, spread, (n, 3))
    pts[:, 2] = np.where(rng.random(n) < 0.4, origin[2] - 1.7, pts[:, 2])  # a ground plane
    p = rng.uniform(0, 1, n).astype(np.float32)
    normals = rng.normal(0, 1, (n, 3))
    normals[: n // 3] = [0.0, 0.0, 1.0]
    normals[n // 3: n // 3 + 10] = 0.0  # unknown
    normals[n // 3 + 10: n // 3 + 20] = np.nan
    dirs = rng.normal(0, 1, (30, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origin, pts, p, normals, dirs


@pytest.mark.parametrize("block_size", [2, 8])
@pytest.mark.parametrize("seed", [0, 1])
def test_dynmap_preset_matches_reference(block_size, seed):
    cfg = map_config("dynmap", block_size=block_size, max_range=8.0, no_return_range=3.0,
                     track_probability=True)
    origin, pts, p, normals, dirs = _scene(seed)
    grid = CountingGrid(cfg, capacity_blocks=16)
    grid.insert_world(pts, origin, p, no_return_dirs=dirs, normals=normals)
    ref = reference_map(origin, pts, p, cfg, dirs, normals)
    assert_same_map(cells_dict(grid.to_cells()), ref)
    # the margin and the precedence both changed something here
    plain = reference_map(origin, pts, p, map_config("paper", block_size=block_size,
                                                     max_range=8.0, no_return_range=3.0), dirs)
    assert sum(v[1] for v in plain.values()) > sum(v[1] for v in ref.values())


@pytest.mark.parametrize(("block_size", "inflation"), [(2, 0), (2, 2), (4, 2), (8, 2)])
def test_hit_cubes_of_any_size_match_reference(block_size, inflation):
    """Hit precedence with cubes from one cell to wider than a block (the marking looks up
    every block a cube covers, up to 3 per axis here, and reuses them for the next hits)."""
    cfg = map_config("dynmap", block_size=block_size, max_range=8.0, no_return_range=3.0,
                     track_probability=True, hit_inflation=inflation)
    origin, pts, p, normals, dirs = _scene(7, n=500, spread=3.0)
    grid = CountingGrid(cfg, capacity_blocks=16)
    grid.insert_world(pts, origin, p, no_return_dirs=dirs, normals=normals)
    assert_same_map(cells_dict(grid.to_cells()), reference_map(origin, pts, p, cfg, dirs,
                                                               normals))


def _edge_scan(seed: int, n: int = 3000):
    """Beams in every direction from an origin on cell faces, some exactly along the axes
    (zero direction components), some ending in the origin's own cell."""
    rng = np.random.default_rng(seed)
    origin = np.array([1.0, -0.5, 1.75])  # on cell faces at 0.25 m
    d = rng.normal(0, 1, (n, 3))
    d[:40, 0] = 0.0
    d[40:80, 1] = 0.0
    d[80:100, :2] = 0.0
    r = rng.uniform(0.05, 14.0, n)
    r[100:130] = rng.uniform(0.0, 0.2, 30)
    pts = origin + d / np.linalg.norm(d, axis=1, keepdims=True) * r[:, None]
    return origin, pts, rng.uniform(0, 1, n).astype(np.float32), rng.normal(0, 1, (n, 3))


def _assert_identical(a: CountingGrid, b: CountingGrid) -> None:
    ca, cb = a.to_cells(), b.to_cells()
    for name in ("keys", "alpha", "beta", "sum_p", "end_count"):
        np.testing.assert_array_equal(getattr(ca, name), getattr(cb, name), err_msg=name)


@pytest.mark.parametrize("preset", ["paper", "dynmap"])
@pytest.mark.parametrize("block_size", [2, 4, 8])
def test_two_threads_give_the_one_thread_map_bit_for_bit(preset, block_size):
    cfg = map_config(preset, block_size=block_size, max_range=12.0, track_probability=True)
    grids = []
    for threads in (1, 2):
        # small capacities and rounds: growth and merges between rounds are exercised
        grid = CountingGrid(cfg, capacity_blocks=16, threads=threads)
        grid.parallel_min_beams = 1
        grid.private_blocks = 300
        for seed in range(3):
            origin, pts, p, normals = _edge_scan(seed)
            shift = np.array([0.4 * seed, 0.1 * seed, 0.0])
            dirs = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.3, 0.3, 0.9]])
            grid.insert_world(pts + shift, origin + shift, p, no_return_dirs=dirs,
                              normals=normals)
        grids.append(grid)
    _assert_identical(*grids)
    assert grids[0].num_blocks == grids[1].num_blocks


@pytest.mark.realdata
@pytest.mark.parametrize("preset", ["paper", "dynmap"])
def test_two_threads_on_real_scans(semantickitti_seq, preset):
    from dynmap.io.readers import open_dataset
    from dynmap.projection import no_return_directions, point_normals, project_scan

    reader = open_dataset(semantickitti_seq, "semantickitti")
    cfg = map_config(preset, track_probability=True)
    grids = [CountingGrid(cfg, threads=t) for t in (1, 2)]
    grids[1].private_blocks = 512  # several rounds per scan
    rng = np.random.default_rng(0)
    for i in (0, 5):
        frame = reader[i]
        image = project_scan(frame.points, frame.intensity)
        p = rng.uniform(0, 1, frame.num_points).astype(np.float32)
        for grid in grids:
            grid.insert_scan(frame.points, frame.pose, p, no_return_directions(image),
                             point_normals(image))
    _assert_identical(*grids)


def test_changed_cells_cover_every_change():
    cfg = MapConfig(max_range=6.0, no_return_range=4.0, track_probability=True)
    origin, pts, p, normals, dirs = _scene(3)
    grid = CountingGrid(cfg)
    grid.insert_world(pts, origin, p, no_return_dirs=dirs)
    assert len(grid.changed_cells()) == grid.num_cells  # nothing marked yet: everything
    grid.mark_changes()
    before = cells_dict(grid.to_cells())
    far = origin + np.array([40.0, 0.0, 0.0])
    grid.insert_world(pts[:50] + 40.0 * np.array([1.0, 0, 0]), far, p[:50])
    changed = cells_dict(grid.changed_cells())
    after = cells_dict(grid.to_cells())
    for cell, values in after.items():
        if before.get(cell) != values:
            assert changed[cell] == values
    assert len(changed) < len(after)  # the first scan's cells, out of reach, are left out
    replay = CountingGrid(cfg)
    replay.set_cells(grid.to_cells())
    _assert_identical(grid, replay)


def test_marked_cells_are_saved_and_restored_bit_by_bit():
    """keep_stamped visits exactly the set bits of the marked blocks' masks, in block, word
    and bit order (checked against np.unpackbits), and restores what it saved."""
    from dynmap.mapping.insertion import _popcount, keep_stamped

    rng = np.random.default_rng(5)
    words = rng.integers(0, 2 ** 63, 40, dtype=np.int64).astype(np.uint64)
    words[:3] = [0, 1, np.uint64(2 ** 63)]
    words[3] = np.uint64(2 ** 64 - 1)
    bits = np.unpackbits(words.view(np.uint8), bitorder="little").reshape(-1, 64)
    assert [_popcount(w) for w in words] == bits.sum(axis=1).tolist()
    shift = 3  # 512 cells, 8 words per block
    nblocks = 5
    masks = words[: nblocks * 8].copy()
    beta = rng.uniform(0, 9, nblocks * 512).astype(np.float32)
    G = (None, beta, None, None, None, None, None, None, masks, None)
    stamped = np.array([3, 0, 4], np.int64)  # any order of blocks
    expected = np.concatenate([np.flatnonzero(bits[b * 8:(b + 1) * 8].ravel()) + b * 512
                               for b in stamped])
    assert keep_stamped(G, shift, stamped, 3, np.zeros(2, np.float32), False) == \
        -len(expected)  # too short: nothing written, the count returned
    saved = np.zeros(len(expected) + 7, np.float32)
    before = beta.copy()
    assert keep_stamped(G, shift, stamped, 3, saved, False) == len(expected)
    np.testing.assert_array_equal(saved[:len(expected)], before[expected])
    beta += 1.0
    assert keep_stamped(G, shift, stamped, 3, saved, True) == len(expected)
    untouched = np.setdiff1d(np.arange(len(beta)), expected)
    np.testing.assert_array_equal(beta[expected], before[expected])
    np.testing.assert_array_equal(beta[untouched], before[untouched] + 1.0)


@pytest.mark.parametrize("threads", [1, 2])
def test_small_mark_buffers_grow_without_changing_the_map(threads):
    cfg = map_config("dynmap", max_range=12.0, track_probability=True)
    grids = []
    for small in (False, True):
        grid = CountingGrid(cfg, capacity_blocks=16, threads=threads)
        grid.parallel_min_beams = 1
        if small:  # every scan outgrows them
            grid._stamped = np.zeros(1, np.int64)
            grid._saved = np.zeros(1, np.float32)
        for seed in range(3):
            origin, pts, p, normals = _edge_scan(seed)
            grid.insert_world(pts, origin, p, normals=normals)
        grids.append(grid)
    _assert_identical(*grids)
    assert len(grids[1]._saved) > 1 and len(grids[1]._stamped) > 1


@pytest.mark.parametrize("transform", [True, False])
@pytest.mark.parametrize("far_as_max_range", [True, False])
def test_beam_ends_follow_the_range_rules(transform, far_as_max_range):
    """beam_ends against plain numpy: world ends, dropped / maximum-range / hit beams (also
    exactly at min_range and max_range), weights, and the surface margin's free share."""
    from dynmap.mapping.cells import surface_free_fraction
    from dynmap.mapping.insertion import DROPPED, HIT, NO_HIT, beam_ends

    rng = np.random.default_rng(3 if transform else 4)
    n, k = 400, 25
    pts = rng.normal(0, 1, (n, 3))
    pts *= rng.uniform(0.0, 30.0, (n, 1)) / np.linalg.norm(pts, axis=1, keepdims=True)
    pts[:4] = [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 0.0, -1.5]]
    pts = pts.astype(np.float32)
    p = rng.uniform(0, 1, n).astype(np.float32)
    normals = rng.normal(0, 1, (n, 3)).astype(np.float32)
    normals[5:10] = 0.0
    dirs = rng.normal(0, 1, (k, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                    [0, 0, 1.0]]) if transform else np.eye(3)
    trans = np.array([3.0, -2.0, 1.5])  # exact in float32: the limits below stay exact
    if not transform:  # points and directions given in the world frame
        pts = (pts.astype(np.float64) + trans).astype(np.float32)
    min_range, max_range, no_return_range, margin = 0.5, 20.0, 15.0, 0.3
    ends = np.full((n + k, 3), np.nan)
    kind = np.full(n + k, 9, np.uint8)
    weight = np.full(n + k, -1.0, np.float32)
    free = np.full(n, -1.0, np.float32)
    beam_ends(rot, trans, transform, pts, p, dirs, normals, margin, max_range, min_range,
              far_as_max_range, no_return_range, ends, kind, weight, free)

    q = pts.astype(np.float64)
    world = q @ rot.T + trans if transform else q
    rel = world - trans
    d = np.sqrt((rel * rel).sum(1))
    near, far = d < min_range, d > max_range
    want = np.where(near | (far & ~far_as_max_range), DROPPED, np.where(far, NO_HIT, HIT))
    # a rotated point's range may round either way at a limit: compare away from them
    clear = (np.abs(d - min_range) > 1e-9) & (np.abs(d - max_range) > 1e-9)
    np.testing.assert_array_equal(kind[:n][clear], want[clear])
    want = np.where(clear, want, kind[:n])
    if not transform:  # ranges exactly at the limits are kept (the limits are inclusive)
        assert kind[0] == DROPPED and kind[1] == HIT and kind[2] == HIT
    np.testing.assert_array_equal(kind[n:], NO_HIT)
    hit = want == HIT
    np.testing.assert_allclose(ends[:n][hit], world[hit], rtol=0, atol=1e-12)
    cut = want[:n] == NO_HIT
    np.testing.assert_allclose(ends[:n][cut], trans + rel[cut] * (max_range / d[cut, None]),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(ends[n:], trans + (dirs @ rot.T if transform else dirs)
                               * no_return_range, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(weight[:n][hit], p[hit])
    np.testing.assert_array_equal(weight[:n][~hit & (want != DROPPED)], 0.0)
    np.testing.assert_array_equal(weight[n:], 0.0)
    # the free share, in the sensor frame (where the normals are), zero-length normals too
    local = q if transform else q - trans
    np.testing.assert_allclose(free, surface_free_fraction(local, normals, margin), rtol=0,
                               atol=1e-6)
    normals[:3] = [np.nan, np.inf, 1e-12]  # unknown: a horizontal surface
    pts[3] = 0.0 if transform else trans  # a point at the sensor: nothing to clear
    free[:] = -1.0
    beam_ends(rot, trans, transform, pts, p, dirs, normals, margin, max_range, min_range,
              far_as_max_range, no_return_range, ends, kind, weight, free)
    local = pts.astype(np.float64) - (0 if transform else trans)
    np.testing.assert_allclose(free, surface_free_fraction(local, normals, margin), rtol=0,
                               atol=1e-6)
    assert free[3] == 0.0
