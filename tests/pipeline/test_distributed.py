"""Map building and batch inference on Ray (a local 2-CPU Ray started here) against the
single-process pipeline, cell by cell; a worker killed mid-run; EM on shards without Ray;
and that nothing but ``--ray`` imports Ray. (The merge arithmetic of partial maps:
tests/mapping/test_parts.py; summed ground truth: tests/evaluation; the streamed shard
export: tests/io/test_mapfiles.py.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import tiny_lidar
from dynmap.io.kitti import lidar_to_camera_poses, write_poses
from dynmap.io.mapfiles import load_map
from dynmap.io.pointcloud import read_pcd, read_ply
from dynmap.mapping.em import em_static_map
from dynmap.mapping.grid import CountingGrid, map_config
from dynmap.mapping.parts import GridPart
from dynmap.pipeline.mapping import make_run_config, run_maps
from map_asserts import assert_same_map

ray = pytest.importorskip("ray")

from dynmap.pipeline import distributed as dist  # noqa: E402  (needs ray)
from dynmap.pipeline.distributed import engine, shards  # noqa: E402

#: maps whose α and β are sums of whole numbers: identical bits in any order
EXACT = ("all-static", "em", "oracle", "paper-static")
#: maps with fractional p: α and the p sums agree up to float32 rounding
ROUNDED = ("dynmap", "paper")
METHODS = ["dynmap", "all-static", "em", "oracle", "paper", "paper-static"]
SCANS = 8

pytestmark = pytest.mark.timeout(600)


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def moving_seq(tmp_path_factory):
    """8 VLP-16 scans of the tiny room, the sensor driving 0.8 m and turning 3° per scan
    (so every chunk's map covers other cells); scan 0 has 3 NaN points."""
    seq = tiny_lidar.write_semantickitti(tmp_path_factory.mktemp("moving") / "00", SCANS,
                                         seed=5, nan_points=3)
    lidar = np.repeat(np.eye(4)[None], SCANS, 0)
    for i in range(SCANS):
        a = 0.05 * i
        lidar[i, :2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        lidar[i, 0, 3] = 0.8 * i
    tr = np.eye(4)
    tr[:3] = tiny_lidar.TR
    write_poses(seq / "poses.txt", lidar_to_camera_poses(lidar, tr))
    return seq


def run_config(seq, model, methods=METHODS, figure_scans=2, **kw):
    # 0.5 m cells keep the maps (and the test) small; one inference thread on both sides
    return make_run_config(data=str(seq), methods=methods, model=str(model), backend="torch",
                           sensor="vlp16", threads=1, figure_scans=figure_scans,
                           mapping=map_config("dynmap", voxel_size=0.5), **kw)


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    """A local Ray with 2 CPUs for this module (start-up takes seconds: once)."""
    tmp = tmp_path_factory.mktemp("ray")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(tmp), log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def single(moving_seq, tiny_model, tmp_path_factory):
    """The single-process run of every grid method: (out folder, metrics)."""
    out = tmp_path_factory.mktemp("single")
    return out, run_maps(run_config(moving_seq, tiny_model), out, progress=False)


def cells(path):
    return load_map(path).to_cells()


def same_scores(ma, mb, names):
    for name in names:
        a, b = ma["methods"][name], mb["methods"][name]
        for key in ("dynamic_cells_removed", "static_cells_kept", "SA", "DA", "n_static_cells",
                    "n_dynamic_cells", "n_static_points", "n_dynamic_points"):
            assert a[key] == pytest.approx(b[key], abs=1e-9, nan_ok=True), (name, key)


# ----------------------------------------------------------------------------- on Ray


def test_ray_map_equals_single_process(local_ray, moving_seq, tiny_model, single, tmp_path):
    ref_out, ref = single
    out = tmp_path / "ray"
    m = dist.run_maps_ray(run_config(moving_seq, tiny_model), out, workers=2, chunk_size=2,
                          progress=False)
    assert m["ray"]["chunks"] == 4 and m["scans"] == ref["scans"] == SCANS
    for name in METHODS:
        assert_same_map(cells(ref_out / "maps" / f"{name}.npz"),
                        cells(out / "maps" / f"{name}.npz"), exact=name in EXACT)
    # ground truth and the network's confusion matrix are integer sums: identical
    assert m["labelled_scans"] == ref["labelled_scans"]
    assert m["network_iou"] == ref["network_iou"]
    assert m["dropped_points"] == ref["dropped_points"] == 3
    same_scores(ref, m, EXACT)
    assert m["methods"]["em"]["iterations"] == ref["methods"]["em"]["iterations"]
    for name in METHODS:  # the memory the map needs, not what the merge allocated
        assert m["methods"][name]["map_MB"] == ref["methods"][name]["map_MB"], name
    # the same files as a single-process run
    for rel in ("static_map.ply", "static_map.pcd", "comparison.md", "config.yaml",
                "pictures/fig5_dynamic_removal_movable.png", "pictures/static_map_top.png"):
        assert (out / rel).exists(), rel
    assert [f["frame"] for f in m["figures"]] == [f["frame"] for f in ref["figures"]]
    assert len(read_ply(out / "static_map.ply")["x"]) == m["exports"]["ply"]["points"]
    assert set(m["timing_ms"]) == set(ref["timing_ms"])
    assert m["timing_ms"]["read"]["count"] == SCANS


def test_sharded_map_and_streamed_export(local_ray, moving_seq, tiny_model, single, tmp_path):
    ref_out, ref = single
    out = tmp_path / "sharded"
    cfg = run_config(moving_seq, tiny_model, methods=["dynmap", "all-static", "em"])
    m = dist.run_maps_ray(cfg, out, workers=2, chunk_size=3, shards=3, progress=False)
    for name in ("all-static", "em", "dynmap"):
        files = dist.shard_files(out, name)
        assert [f.name for f in files] == ["shard_00.npz", "shard_01.npz", "shard_02.npz"]
        parts = [load_map(f) for f in files]
        # every block lives in exactly one shard
        keys = np.concatenate([p.block_keys() for p in parts])
        assert len(np.unique(keys, axis=0)) == len(keys)
        assert_same_map(cells(ref_out / "maps" / f"{name}.npz"),
                        dist.load_sharded_map(out, name).to_cells(), exact=name in EXACT)
    # EM per shard stops at the round the single-process EM stops at
    assert m["methods"]["em"]["iterations"] == ref["methods"]["em"]["iterations"]
    same_scores(ref, m, ("all-static", "em"))
    for name in ("all-static", "em", "dynmap"):  # the shards add up to the whole map
        assert m["methods"][name]["map_MB"] == ref["methods"][name]["map_MB"], name
    assert m["main_method"] == "dynmap"
    ply = read_ply(out / "static_map.ply")
    pcd, _ = read_pcd(out / "static_map.pcd")
    want = read_ply(ref_out / "static_map.ply")
    assert m["exports"]["ply"]["points"] == len(ply["x"]) == len(pcd["x"]) == len(want["x"])

    def rows(d):
        r = np.stack([d[k] for k in ("x", "y", "z", "m", "alpha", "beta", "mean_p")], 1)
        return r[np.lexsort(r[:, :3].T[::-1])]

    np.testing.assert_allclose(rows(ply), rows(want), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(rows(ply), rows(pcd))


def test_killed_worker_is_retried_and_the_map_stays_exact(local_ray, moving_seq, tiny_model,
                                                          single, tmp_path, monkeypatch):
    ref_out, _ = single
    marker = tmp_path / "chunk1_died"
    out = tmp_path / "crash"
    cfg = run_config(moving_seq, tiny_model, methods=["all-static", "oracle"])
    real = engine.map_chunk

    def die_once(spec, marker=str(marker), real=real):
        # a nested function travels to the worker by value; its first attempt at chunk 1
        # kills the worker process (os._exit), as an out-of-memory kill would leave it
        import os
        from pathlib import Path

        if spec.index == 1 and not os.path.exists(marker):
            Path(marker).write_text(str(os.getpid()))
            os._exit(1)
        return real(spec)

    monkeypatch.setattr(engine, "map_chunk", die_once)
    m = dist.run_maps_ray(cfg, out, workers=2, chunk_size=2, progress=False)
    assert marker.exists()  # chunk 1's first attempt killed its worker process (os._exit)
    died = int(marker.read_text())
    pids = {i["pid"] for i in m["ray"]["chunk_infos"] if i["chunk"] == 1}
    assert pids and died not in pids  # chunk 1 was redone by another process
    for name in ("all-static", "oracle"):
        assert_same_map(cells(ref_out / "maps" / f"{name}.npz"),
                        cells(out / "maps" / f"{name}.npz"), exact=True)


def test_peers_run_in_one_task_with_the_same_results(local_ray, moving_seq, tiny_model,
                                                     tmp_path):
    pytest.importorskip("pyoctomap")
    pytest.importorskip("dufomap")
    cfg = run_config(moving_seq, tiny_model, methods=["all-static", "octomap", "dufomap"],
                     figure_scans=0)
    ref = run_maps(cfg, tmp_path / "one", progress=False)
    m = dist.run_maps_ray(cfg, tmp_path / "ray", workers=2, chunk_size=4, progress=False)
    assert list(m["methods"]) == list(ref["methods"]) == ["all-static", "octomap", "dufomap"]
    same_scores(ref, m, ["all-static", "octomap"])
    # DUFOMap's 2-thread insertion differs between runs by a cell or so: nearly equal
    a, b = ref["methods"]["dufomap"], m["methods"]["dufomap"]
    for key in ("dynamic_cells_removed", "static_cells_kept", "SA", "DA"):
        assert a[key] == pytest.approx(b[key], abs=0.5), key
    assert m["ray"]["peer_task"]["seconds"] > 0 and m["skipped"] == ref["skipped"] == {}


def test_predict_ray_writes_what_predict_writes(local_ray, moving_seq, tiny_model, tmp_path):
    from dynmap.pipeline.predict import predict_run

    predict_run(tiny_model, moving_seq, tmp_path / "one", format="semantickitti", png=False,
                backend="torch", sensor="vlp16", threads=1, progress=False)
    summary = dist.predict_ray(tiny_model, moving_seq, tmp_path / "ray", format="semantickitti",
                               backend="torch", sensor="vlp16",
                               options=dist.RayOptions(workers=2, chunk_size=3),
                               progress=False)
    assert summary["ray"]["chunks"] == 3 and summary["scans"] == SCANS
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert summary["points_without_probability"] == one["points_without_probability"] > 0
    files = sorted((tmp_path / "one" / "probabilities").glob("*.npy"))
    assert len(files) == SCANS
    for f in files:
        a, b = np.load(f), np.load(tmp_path / "ray" / "probabilities" / f.name)
        assert b.dtype == np.float16
        np.testing.assert_array_equal(a, b)  # NaN where predict writes NaN


def test_cli_predict_with_ray_writes_what_predict_writes(local_ray, moving_seq, tiny_model,
                                                        tmp_path):
    from dynmap.cli import app

    common = ["predict", "--model", str(tiny_model), "--data", str(moving_seq), "--backend",
              "torch", "--sensor", "vlp16", "--threads", "1", "--no-png", "--no-progress"]
    one = CliRunner().invoke(app, common + ["--out", str(tmp_path / "one")])
    assert one.exit_code == 0, one.output
    result = CliRunner().invoke(app, common + ["--out", str(tmp_path / "ray"), "--ray",
                                               "--workers", "2", "--chunk-size", "4"])
    assert result.exit_code == 0, result.output
    assert "on Ray (2 chunks" in result.output
    files = sorted((tmp_path / "one" / "probabilities").glob("*.npy"))
    assert len(files) == SCANS
    for f in files:
        np.testing.assert_array_equal(np.load(f), np.load(tmp_path / "ray" / "probabilities"
                                                          / f.name))
    bad = CliRunner().invoke(app, common + ["--out", str(tmp_path / "x"), "--ray", "--labels"])
    assert bad.exit_code == 1 and "--labels" in bad.output


def test_cli_map_with_ray(local_ray, moving_seq, single, tmp_path):
    from dynmap.cli import app

    ref_out, _ = single
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["map", "--data", str(moving_seq), "--all-static",
                                      "--out", str(out), "--sensor", "vlp16",
                                      "--voxel-size", "0.5", "--no-progress", "--ray",
                                      "--workers", "2", "--chunk-size", "4"])
    assert result.exit_code == 0, result.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["ray"]["chunks"] == 2
    assert_same_map(cells(ref_out / "maps" / "all-static.npz"),
                    cells(out / "maps" / "all-static.npz"), exact=True)
    bad = CliRunner().invoke(app, ["map", "--data", str(moving_seq), "--all-static", "--out",
                                   str(tmp_path / "x"), "--ray", "--resume"])
    assert bad.exit_code == 1 and "--resume" in bad.output


def test_cli_run_with_ray_writes_probabilities_and_report(local_ray, moving_seq, tiny_model,
                                                         tmp_path):
    from dynmap.cli import app
    from dynmap.io.kitti import read_bin

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--data", str(moving_seq), "--model",
                                      str(tiny_model), "--backend", "torch", "--out", str(out),
                                      "--sensor", "vlp16", "--voxel-size", "0.5",
                                      "--no-progress", "--ray", "--chunk-size", "3"])
    assert result.exit_code == 0, result.output
    assert (out / "report.html").exists() and "on Ray" in (out / "report.md").read_text()
    for scan in sorted((moving_seq / "velodyne").glob("*.bin")):
        p = np.load(out / "probabilities" / f"{scan.stem}.npy")
        _, _, kept = read_bin(scan)
        assert p.dtype == np.float16 and p.shape == kept.shape
        assert np.isnan(p[~kept]).all() and ((p[kept] >= 0) & (p[kept] <= 1)).all()


def test_several_sequences_share_the_workers(local_ray, moving_seq, tiny_model, single,
                                             tmp_path):
    ref_out, _ = single
    whole = run_config(moving_seq, tiny_model, methods=["all-static"], figure_scans=0)
    tail = whole.model_copy(update={"first_scan": 5})
    one = run_maps(tail, tmp_path / "tail_one", progress=False)
    ms = dist.run_sequences_ray([(whole, tmp_path / "a"), (tail, tmp_path / "b")],
                                dist.RayOptions(workers=2, chunk_size=2), progress=False)
    assert [m["scans"] for m in ms] == [SCANS, 3] and ms[1]["ray"]["chunks"] == 2
    assert_same_map(cells(ref_out / "maps" / "all-static.npz"),
                    cells(tmp_path / "a" / "maps" / "all-static.npz"), exact=True)
    assert_same_map(cells(tmp_path / "tail_one" / "maps" / "all-static.npz"),
                    cells(tmp_path / "b" / "maps" / "all-static.npz"), exact=True)
    same_scores(one, ms[1], ["all-static"])


def test_em_sharded_on_ray(local_ray):
    rng = np.random.default_rng(4)
    grid = CountingGrid(map_config("dynmap", voxel_size=0.5))
    for _ in range(5):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 1, 3)
        grid.insert_scan(rng.normal(0, 5, (400, 3)), pose)
    want = em_static_map(grid, 0.2, 1e-3, 50)
    got = dist.em_sharded(grid.partition(4), prior=0.2, tol=1e-3, max_iterations=50)
    assert (got["iterations"], got["converged"]) == (want.iterations, want.converged)
    total = got["grids"][0]
    for g in got["grids"][1:]:
        total = total + g
    assert_same_map(want.grid.to_cells(), total.to_cells(), exact=True)


def test_bad_scan_stops_the_run_with_its_error(local_ray, moving_seq, tiny_model, tmp_path):
    from dynmap.errors import DataError

    probs = tmp_path / "probs"  # probabilities for some scans only
    probs.mkdir()
    cfg = run_config(moving_seq, tiny_model, methods=["dynmap"], probabilities=str(probs))
    with pytest.raises(DataError, match="no probabilities"):
        dist.run_maps_ray(cfg, tmp_path / "bad", workers=2, chunk_size=4, progress=False)


# ----------------------------------------------------------------------------- no Ray needed


def test_em_on_shards_equals_em_on_the_merged_map():
    rng = np.random.default_rng(2)
    grid = CountingGrid(map_config("dynmap", voxel_size=0.5))
    for _ in range(6):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 1, 3)
        grid.insert_scan(rng.normal(0, 5, (400, 3)), pose)
    for tol, max_it in ((1e-4, 100), (1e-2, 100), (1e-9, 7)):
        want = em_static_map(grid, 0.1, tol, max_it)
        parts = [GridPart.of(p) for p in grid.partition(3)]
        hist = [shards.em_history({"all-static": s}, 0.1, max_it) for s in parts]
        rounds, converged = dist.em_rounds(hist, tol, max_it)
        assert (rounds, converged) == (want.iterations, want.converged)
        got = [shards.em_shard({"all-static": s}, 0.1, rounds, None, k)[1]
               for k, s in enumerate(parts)]
        total = got[0]
        for g in got[1:]:
            total = total + g
        assert_same_map(want.grid.to_cells(), total.to_cells(), exact=True)


def test_options_are_checked():
    for bad in ({"workers": 0}, {"chunk_size": 0}, {"shards": 0}, {"fan_in": 1}):
        with pytest.raises(ValueError):
            dist.RayOptions(**bad)
    assert dist.default_chunk_size(8, 2) == 1
    assert dist.default_chunk_size(43552, 8) == 100
    assert dist.default_chunk_size(100, 2) == 13


def test_nothing_but_ray_runs_imports_ray():
    code = """
import importlib, pkgutil, sys
import dynmap, dynmap.cli
from typer.testing import CliRunner
for info in pkgutil.walk_packages(dynmap.__path__, "dynmap."):
    if info.name not in ("dynmap.pipeline.distributed", "dynmap.__main__"):
        importlib.import_module(info.name)
for cmd in ("map", "compare", "run", "predict", "demo"):
    r = CliRunner().invoke(dynmap.cli.app, [cmd, "--help"])
    assert r.exit_code == 0, r.output
bad = sorted(m for m in sys.modules if m == "ray" or m.startswith("ray."))
assert not bad, bad
print("ok")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=Path(__file__).parent)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-3000:]
