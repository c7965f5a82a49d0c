"""Map files: .npz roundtrip, PLY and PCD exports read back (and the point-cloud writers' field
types and errors)."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.errors import DataError
from dynmap.io.mapfiles import (
    export_static_map,
    export_static_map_shards,
    load_map,
    save_map,
    static_map_fields,
)
from dynmap.io.pointcloud import read_pcd, read_ply, write_pcd, write_ply
from dynmap.mapping.grid import CountingGrid, MapConfig


def _map(track: bool = False) -> CountingGrid:
    rng = np.random.default_rng(0)
    cfg = MapConfig(voxel_size=0.5, block_size=4, max_range=15.0, track_probability=track)
    g = CountingGrid(cfg)
    for s in range(3):
        origin = np.array([s * 0.7, -0.3, 1.2])
        g.insert_world(origin + rng.normal(0, 5, (300, 3)), origin,
                       p=rng.uniform(0, 1, 300))
    return g


@pytest.mark.parametrize("track", [False, True])
def test_save_load_roundtrip(tmp_path, track):
    g = _map(track)
    save_map(tmp_path / "map.npz", g)
    back = load_map(tmp_path / "map.npz")
    assert back.config == g.config
    a, b = g.to_cells(), back.to_cells()
    for name in ("keys", "alpha", "beta", "sum_p", "end_count"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or np.array_equal(x, y), name


def test_load_errors(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_map(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="readable"):
        load_map(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(DataError, match="not a dynmap map"):
        load_map(tmp_path / "other.npz")
    g = _map()
    save_map(tmp_path / "m.npz", g)
    data = dict(np.load(tmp_path / "m.npz"))
    np.savez(tmp_path / "v2.npz", **{**data, "version": np.array(2)})
    with pytest.raises(DataError, match="version"):
        load_map(tmp_path / "v2.npz")
    np.savez(tmp_path / "cfg.npz", **{**data, "config": np.array('{"voxel_size": -1}')})
    with pytest.raises(DataError, match="config"):
        load_map(tmp_path / "cfg.npz")
    np.savez(tmp_path / "short.npz", **{**data, "alpha": data["alpha"][:-1]})
    with pytest.raises(DataError, match="arrays"):
        load_map(tmp_path / "short.npz")
    del data["beta"]
    np.savez(tmp_path / "nobeta.npz", **data)
    with pytest.raises(DataError, match="missing"):
        load_map(tmp_path / "nobeta.npz")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_export_reads_back(tmp_path, binary):
    g = _map(track=True)
    n = export_static_map(tmp_path / "static.ply", g, binary=binary)
    centres, fields = static_map_fields(g)
    assert n == len(centres) > 0
    back = read_ply(tmp_path / "static.ply")
    assert list(back) == ["x", "y", "z", "m", "alpha", "beta", "mean_p"]
    assert np.allclose(np.stack([back["x"], back["y"], back["z"]], 1), centres)
    for name, arr in fields.items():
        assert np.allclose(back[name], arr, equal_nan=True), name
    assert (back["m"] >= 0.5).all()
    raw = (tmp_path / "static.ply").read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    assert head.startswith(b"ply\nformat " + (b"binary_little_endian" if binary else b"ascii"))
    assert f"element vertex {n}".encode() in head
    if binary:
        assert len(body) == n * 7 * 4  # seven float32 properties per vertex
    else:
        assert body.count(b"\n") == n


def test_pcd_export_reads_back_with_pypcd4(tmp_path):
    g = _map()
    n = export_static_map(tmp_path / "static.pcd", g)
    centres, fields = static_map_fields(g)
    back, _ = read_pcd(tmp_path / "static.pcd")
    assert set(back) == {"x", "y", "z", "m", "alpha", "beta"}
    assert len(back["x"]) == n
    assert np.allclose(np.stack([back["x"], back["y"], back["z"]], 1), centres)
    assert np.allclose(back["m"], fields["m"])
    export_static_map(tmp_path / "ascii.pcd", g, binary=False)
    assert b"DATA ascii" in (tmp_path / "ascii.pcd").read_bytes()[:400]
    assert np.allclose(read_pcd(tmp_path / "ascii.pcd")[0]["beta"], fields["beta"])


def test_ply_field_types_and_errors(tmp_path):
    pts = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    write_ply(tmp_path / "t.ply", pts, {"idx": np.array([7, -8], dtype=np.int64),
                                        "flag": np.array([True, False]),
                                        "d": np.array([0.1, 1e-20])}, xyz_dtype=np.float64)
    back = read_ply(tmp_path / "t.ply")
    assert back["idx"].tolist() == [7, -8] and back["flag"].tolist() == [1, 0]
    assert back["x"].dtype == np.float64 and back["d"].tolist() == [0.1, 1e-20]
    with pytest.raises(ValueError, match="shape"):
        write_ply(tmp_path / "bad.ply", pts, {"m": np.zeros(3)})
    with pytest.raises(ValueError, match="field name"):
        write_ply(tmp_path / "bad.ply", pts, {"x": np.zeros(2)})
    with pytest.raises(ValueError, match="suffix"):
        export_static_map(tmp_path / "map.xyz", _map())
    (tmp_path / "no.ply").write_bytes(b"hello")
    with pytest.raises(DataError, match="not a PLY"):
        read_ply(tmp_path / "no.ply")
    good = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(good[:-5])
    with pytest.raises(DataError, match="truncated"):
        read_ply(tmp_path / "cut.ply")
    with pytest.raises(DataError, match="does not exist"):
        read_pcd(tmp_path / "none.pcd")


def test_streamed_export_equals_the_merged_export(tmp_path):
    rng = np.random.default_rng(3)
    grid = CountingGrid(MapConfig(voxel_size=0.5, track_probability=True))
    for _ in range(4):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 2, 3)
        grid.insert_scan(rng.normal(0, 6, (300, 3)), pose, rng.uniform(0, 1, 300))
    files = []
    for k, part in enumerate(grid.partition(3)):
        files.append(tmp_path / f"shard_{k:02d}.npz")
        save_map(files[-1], part)
    for suffix, read in ((".ply", read_ply), (".pcd", lambda path: read_pcd(path)[0])):
        n = export_static_map_shards(tmp_path / f"streamed{suffix}", files)
        assert n == export_static_map(tmp_path / f"whole{suffix}", grid) > 0
        a, b = read(tmp_path / f"streamed{suffix}"), read(tmp_path / f"whole{suffix}")
        assert list(a) == list(b)
        order_a = np.lexsort((a["z"], a["y"], a["x"]))
        order_b = np.lexsort((b["z"], b["y"], b["x"]))
        for name in a:
            np.testing.assert_array_equal(a[name][order_a], b[name][order_b])
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ValueError, match="suffix"):
        export_static_map_shards(tmp_path / "x.txt", files)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_chunked_export_writes_the_bytes_of_the_whole_cloud(tmp_path, monkeypatch, suffix):
    """The binary export streams the static cells in chunks: the file is the one the
    library writes from all the points at once (chunks of 7 cells, uneven; an empty map;
    the static cells passed in, as a finished run has them)."""
    from dynmap.io import mapfiles

    g = _map(track=True)
    centres, fields = static_map_fields(g)
    assert len(centres) > 7
    whole = tmp_path / f"whole{suffix}"
    (write_ply if suffix == ".ply" else write_pcd)(whole, centres, fields)
    monkeypatch.setattr(mapfiles, "EXPORT_CHUNK", 7)
    assert export_static_map(tmp_path / f"chunked{suffix}", g) == len(centres)
    assert (tmp_path / f"chunked{suffix}").read_bytes() == whole.read_bytes()
    export_static_map(tmp_path / f"given{suffix}", g, cells=g.static_cells())
    assert (tmp_path / f"given{suffix}").read_bytes() == whole.read_bytes()
    empty = CountingGrid(MapConfig(voxel_size=0.5))
    assert export_static_map(tmp_path / f"empty{suffix}", empty) == 0
    read = read_ply if suffix == ".ply" else (lambda p: read_pcd(p)[0])
    assert len(read(tmp_path / f"empty{suffix}")["x"]) == 0
