"""Partial maps as flat arrays: parts add up like grids, split by block as
``CountingGrid.partition`` does, and merge as a plain Python sum would."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.mapping.grid import CountingGrid, map_config
from dynmap.mapping.parts import GridPart
from map_asserts import assert_same_map


def random_grid(rng, scans=3, track=False, **cfg):
    config = map_config("dynmap", voxel_size=0.5, track_probability=track, **cfg)
    grid = CountingGrid(config)
    for _ in range(scans):
        pts = rng.normal(0, 6, (300, 3))
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 2, 3)
        grid.insert_scan(pts, pose, rng.uniform(0, 1, 300).astype(np.float32))
    return grid


def test_grid_parts_add_up_like_grids():
    rng = np.random.default_rng(0)
    grids = [random_grid(rng, track=True) for _ in range(3)]
    merged = GridPart.merge([GridPart.of(g) for g in grids]).grid().to_cells()
    want = grids[0].copy().add_(grids[1]).add_(grids[2]).to_cells()
    assert_same_map(want, merged, exact=False)
    # split by shard: disjoint, blocks as CountingGrid.partition puts them, summing back
    part = GridPart.of(grids[0])
    pieces = part.split(4)
    assert sum(len(p) for p in pieces) == len(part)
    for piece, ref in zip(pieces, grids[0].partition(4), strict=True):
        assert_same_map(ref.to_cells(), piece.grid().to_cells(), exact=True)
    assert_same_map(grids[0].to_cells(), GridPart.merge(pieces).grid().to_cells(),
                    exact=True)
    with pytest.raises(ValueError, match="different settings"):
        GridPart.merge([part, GridPart.of(CountingGrid(map_config("paper")))])


@pytest.mark.parametrize("spread", [5, 3_000_000])  # packed codes; > 63 bits: lexsort
def test_merge_matches_a_plain_python_sum(spread):
    rng = np.random.default_rng(spread)
    config = map_config("paper", track_probability=True)
    parts, want = [], {}
    for n in (0, 40, 7, 25):
        keys = rng.integers(-spread, spread, (n, 3)).astype(np.int32)
        keys[n // 2:] = keys[: n - n // 2]  # duplicates inside a part too
        vals = rng.uniform(0, 2, (4, n)).astype(np.float32)
        parts.append(GridPart(config, keys, *vals))
        for i in range(n):
            acc = want.setdefault(tuple(int(x) for x in keys[i]), [0.0] * 4)
            for j in range(4):
                acc[j] += float(vals[j, i])
    got = GridPart.merge(parts)
    cells = sorted(want)
    np.testing.assert_array_equal(got.keys, np.array(cells, dtype=np.int32))
    for j, name in enumerate(("alpha", "beta", "sum_p", "end_count")):
        np.testing.assert_allclose(getattr(got, name), [want[c][j] for c in cells], rtol=1e-6)
    empty = GridPart(config, np.zeros((0, 3), np.int32), *np.zeros((4, 0), np.float32))
    assert len(GridPart.merge([empty, empty])) == 0


def test_needed_bytes_do_not_depend_on_how_the_map_was_built():
    """"map MB" is the memory the map needs: the same for a map grown from a small capacity,
    one allocated large, one saved and loaded (a resumed run), the sum of its parts and of
    its shards (Ray), unlike the capacity the arrays happen to hold."""
    from dynmap.io.mapfiles import load_map, save_map

    rng = np.random.default_rng(7)
    scans = [(rng.normal(0, 6, (300, 3)), rng.normal(0, 2, 3)) for _ in range(4)]

    def build(capacity, chunk=slice(None)):
        grid = CountingGrid(map_config("dynmap", voxel_size=0.5, track_probability=True),
                            capacity_blocks=capacity)
        for pts, t in scans[chunk]:
            pose = np.eye(4)
            pose[:3, 3] = t
            grid.insert_scan(pts, pose, np.full(len(pts), 0.3, np.float32))
        return grid

    small, large = build(16), build(1 << 14)
    assert small.memory_bytes != large.memory_bytes  # what the allocator holds differs
    assert small.needed_bytes == large.needed_bytes > 0
    ncell = small.block_size ** 3
    blocks = len(np.unique(small.to_cells().keys // small.block_size, axis=0))  # observed
    # α, β, Σp, end count (float32) per cell; per block its coordinates (3 int32), two hash
    # slots (int64 key + int32 index) and its hit mask (1 bit per cell, int32 scan id)
    assert small.needed_bytes == blocks * (ncell * (4 + 4 + 4 + 4) + 3 * 4 + 2 * 12
                                           + ncell // 8 + 4)
    merged = GridPart.merge([GridPart.of(build(16, slice(0, 2))),
                             GridPart.of(build(64, slice(2, 4)))]).grid()
    assert merged.needed_bytes == small.needed_bytes
    assert sum(s.needed_bytes for s in small.partition(3)) == small.needed_bytes
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        save_map(Path(tmp) / "m.npz", small)
        assert load_map(Path(tmp) / "m.npz").needed_bytes == small.needed_bytes
