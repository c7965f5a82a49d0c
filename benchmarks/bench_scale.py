"""Scaling map building out with Ray: throughput per worker count, merge cost per map size,
memory per worker, and a time model for all of KITTI.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_scale.py [--scans 16] [--workers 1,2] [--model light]

Scans: the real SemanticKITTI sequence ``../shared/data/semantickitti/sequences/00`` (HDL-64E,
16 scans) when it is there, otherwise a simulated parking-lot drive (HDL-64E). Every run
builds the ``dynmap`` map (the light network on the CPU, ONNX Runtime, the ``dynmap`` preset
at 0.25 m), as ``dynmap run`` does.

1. **Throughput**: ``run_maps`` in one process, then ``run_maps_ray`` on a local Ray with 1
   and 2 workers (one warm-up run first, so worker start-up, imports and model loading are
   not counted: on a cluster they are paid once per worker, not per scan). "build" is the
   chunk and tree-reduction phase (read, predict, insert, merge); "total" adds what the
   driver writes (maps, PLY/PCD, pictures, metrics), which both paths do the same way.
2. **Merge cost**: :meth:`GridPart.merge` of two partial maps of k scans each (k = 1, 4,
   16; for 16, the second map is the same scans 300 m away, so no cell overlaps: the
   worst case), ``CountingGrid.add_`` for comparison, and the cost of packing a grid for
   transport (``GridPart.of``) and of writing it (``save_map``).
3. **Model**: the time for all 22 KITTI odometry sequences (43,552 scans) on N workers,
   from the measured per-scan cost, map growth per scan and merge/write rates.

Medians over ``--repeats``. This machine has 2 cores shared with other people: 2 workers
can at best double the rate and usually gain less (the driver, Ray's own processes and the
single-process run's insertion thread compete for the same cores).
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SEQ = REPO.parent / "shared" / "data" / "semantickitti" / "sequences" / "00"

#: scans of the 22 KITTI odometry sequences 00-21 (velodyne folders)
KITTI_SCANS = [4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201, 921, 1061, 3281,
               631, 1901, 1731, 491, 1801, 4981, 831, 2721]


def data_folder(scans: int, tmp: Path) -> tuple[Path, str]:
    if (SEQ / "velodyne").is_dir() and len(list((SEQ / "velodyne").glob("*.bin"))) >= scans:
        return SEQ, "real SemanticKITTI 00"
    from dynmap.pipeline.simulate import simulate

    simulate("parking-lot", scans, 11, tmp / "sim", kitti_object=False, pictures=False,
             progress=False, overwrite=True)
    return tmp / "sim" / "sequences" / "00", "simulated parking lot (HDL-64E)"


def timed_write_results():
    """Wrap write_results (both engines call it) to time what the driver writes."""
    import dynmap.pipeline.distributed.engine as engine
    import dynmap.pipeline.mapping.run as mapping

    spent = []
    orig = mapping.write_results

    def wrapped(*a, **k):
        t = time.perf_counter()
        try:
            return orig(*a, **k)
        finally:
            spent.append(time.perf_counter() - t)

    mapping.write_results = wrapped
    engine.write_results = wrapped
    return spent


def throughput(data: Path, n: int, model: str, workers: list[int], tmp: Path) -> dict:
    from dynmap.pipeline.distributed import RayOptions, ray_session, run_maps_ray
    from dynmap.pipeline.mapping import make_run_config, run_maps

    spent = timed_write_results()
    cfg = make_run_config(data=str(data), methods=["dynmap"], model=model, figure_scans=0,
                          max_scans=n)
    rows = {}
    # warm-up (numba cache, ONNX Runtime) as for the Ray workers below
    run_maps(cfg.model_copy(update={"max_scans": 2}), tmp / "warm", progress=False)
    t = time.perf_counter()
    m = run_maps(cfg, tmp / "single", progress=False)
    total = time.perf_counter() - t
    rows["1 process"] = {"build": total - spent[-1], "total": total, "rss": m["peak_rss_MB"],
                         "cells": None}
    for w in workers:
        with ray_session(None, w, log_to_driver=False):  # a local Ray with w CPUs
            warm = cfg.model_copy(update={"max_scans": 2 * w})
            run_maps_ray(warm, tmp / f"warm{w}", options=RayOptions(workers=w),
                         progress=False)
            t = time.perf_counter()
            m = run_maps_ray(cfg, tmp / f"ray{w}", options=RayOptions(workers=w),
                             progress=False)
            total = time.perf_counter() - t
        r = m["ray"]
        per_chunk = [i["seconds"] / i["scans"] for i in r["chunk_infos"]]
        rows[f"ray, {w} worker{'s' if w > 1 else ''}"] = {
            "build": r["wall_s"], "total": total, "rss": r["worker_peak_rss_MB"],
            "chunks": r["chunks"], "chunk_size": r["chunk_size"],
            "part_MB": r["chunk_part_MB_max"], "s_per_scan_in_chunk": float(np.median(per_chunk))}
    print(f"\n## Throughput: {n} scans, `dynmap` map, light network (ONNX, CPU)\n")
    print("| run | build s | scans/s (build) | total s | chunks x size | worker peak RSS MB "
          "| largest chunk part MB |")
    print("|---|---|---|---|---|---|---|")
    for name, row in rows.items():
        ch = f"{row['chunks']} x {row['chunk_size']}" if "chunks" in row else "-"
        part = f"{row['part_MB']:.0f}" if "part_MB" in row else "-"
        print(f"| {name} | {row['build']:.1f} | {n / row['build']:.2f} | {row['total']:.1f} | "
              f"{ch} | {row['rss']:.0f} | {part} |")
    return rows


def scan_grids(data: Path, n: int, model: str):
    """Per-scan inputs (points, pose, p, dirs, normals) for the dynmap map, predicted once."""
    from dynmap.io.readers import open_dataset
    from dynmap.model.predictor import Predictor
    from dynmap.projection import no_return_directions, point_normals, rings_from_scan_order

    pred = Predictor(model)
    reader = open_dataset(data)
    scans = []
    for i in range(n):
        f = reader[i]
        ring = f.ring if f.ring is not None else rings_from_scan_order(f.points, pred.sensor)
        res = pred.predict(f.points, f.intensity, ring=ring)
        scans.append((f.points, f.pose, res.p, no_return_directions(res.image),
                      point_normals(res.image)))
    return scans


def build(scans, config, shift=0.0):
    from dynmap.mapping.grid import CountingGrid

    grid = CountingGrid(config)
    for pts, pose, p, dirs, normals in scans:
        T = pose.copy()
        T[0, 3] += shift
        grid.insert_scan(pts, T, p, dirs, normals)
    return grid


def median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def merge_cost(data: Path, n: int, model: str, repeats: int, tmp: Path) -> dict:
    from dynmap.io.mapfiles import save_map
    from dynmap.mapping.grid import map_config
    from dynmap.mapping.parts import GridPart

    config = map_config("dynmap", track_probability=True)  # as the dynmap method's map
    scans = scan_grids(data, n, model)
    sizes = [k for k in (1, 4, 16) if k <= n]
    print(f"\n## Merge cost (the dynmap map: 0.25 m, p sums tracked, {repeats} repeats)\n")
    print("| partial maps | cells in (A + B) | cells out | transport MB | GridPart.merge s "
          "| s per M cells in | merge peak B per cell in | add_ s | GridPart.of s | pickle MB "
          "| save_map s | grid B/cell |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = {}
    for k in sizes:
        a = build(scans[:k], config)
        b = build(scans[k:2 * k], config) if 2 * k <= n else build(scans[:k], config, 300.0)
        pa, pb = GridPart.of(a), GridPart.of(b)
        t_merge = median_time(lambda pa=pa, pb=pb: GridPart.merge([pa, pb]), repeats)
        tracemalloc.start()
        merged = GridPart.merge([pa, pb])
        merge_peak = tracemalloc.get_traced_memory()[1]  # output and scratch, not inputs
        tracemalloc.stop()
        t_add = median_time(lambda a=a, b=b: a.copy().add_(b), repeats)
        t_of = median_time(lambda a=a: GridPart.of(a), repeats)
        mb = len(pickle.dumps(pa, protocol=5)) / 1e6
        t_save = median_time(lambda a=a: save_map(tmp / "m.npz", a), 1)
        grid_bpc = merged.grid().memory_bytes / len(merged)
        cin = len(pa) + len(pb)
        label = f"{k} + {k} scans" + (" (disjoint)" if 2 * k > n else "")
        print(f"| {label} | {cin:,} | {len(merged):,} | {(pa.nbytes + pb.nbytes) / 1e6:.0f} | "
              f"{t_merge:.2f} | {t_merge / cin * 1e6:.2f} | {merge_peak / cin:.0f} | "
              f"{t_add:.2f} | {t_of:.2f} | "
              f"{mb:.0f} | {t_save:.2f} | {grid_bpc:.0f} |")
        out[k] = {"cells_a": len(pa), "cells_in": cin, "cells_out": len(merged),
                  "merge_s_per_Mcell": t_merge / cin * 1e6, "save_s_per_Mcell":
                  t_save / len(pa) * 1e6, "bytes_per_cell": pa.nbytes / len(pa),
                  "grid_bytes_per_cell": grid_bpc, "merge_bytes_per_cell": merge_peak / cin}
    # map growth: cells of the map of the first k scans
    growth = {k: len(GridPart.of(build(scans[:k], config))) for k in sorted({1, n // 2, n})}
    print("\nmap of the first k scans, observed cells: "
          + ", ".join(f"k={k}: {c:,}" for k, c in growth.items()))
    out["growth"] = growth
    return out


def model(rows: dict, merge: dict, n: int) -> None:
    """Print the README model for all of KITTI from the measured numbers."""
    one = rows["ray, 1 worker"]
    c = one["s_per_scan_in_chunk"]  # compute per scan inside a chunk (read..insert)
    g = merge["growth"]
    k_lo, k_hi = min(g), max(g)
    new_per_scan = (g[k_hi] - g[k_lo]) / max(k_hi - k_lo, 1)
    rates = [v for key, v in merge.items() if key != "growth"]
    r_merge = float(np.median([v["merge_s_per_Mcell"] for v in rates]))
    r_save = float(np.median([v["save_s_per_Mcell"] for v in rates]))
    bpc = float(np.median([v["bytes_per_cell"] for v in rates]))
    gbpc = float(np.median([v["grid_bytes_per_cell"] for v in rates]))
    mbpc = float(np.median([v["merge_bytes_per_cell"] for v in rates]))
    total_scans = 43552
    seq_cells = [g[k_lo] + new_per_scan * (s - 1) for s in KITTI_SCANS]
    big = max(seq_cells)
    # merge work: every tree level re-adds about the sequence's cells (fan-in 4, chunks of
    # 100): log4(chunks) levels; the critical path is the last merges, ~4/3 of one
    # full-map merge; the driver then writes the map (save_map) once.
    levels = [max(1.0, np.log(max(s / 100, 1)) / np.log(4)) for s in KITTI_SCANS]
    merge_work = sum(lv * cs for lv, cs in zip(levels, seq_cells, strict=True)) \
        * r_merge / 1e6
    tail_merge = 4 / 3 * big * r_merge / 1e6
    tail_write = big * r_save / 1e6
    print("\n## Model: all 22 KITTI sequences (43,552 scans), `dynmap` map on N workers\n")
    print(f"Measured here: {c:.2f} s per scan inside a chunk (read, project, light network "
          f"on one CPU thread, normals, insertion); map growth {new_per_scan:,.0f} new "
          f"cells per scan (first {k_hi} scans of KITTI 00); merge {r_merge:.2f} s and "
          f"save_map {r_save:.2f} s per million cells; {bpc:.0f} bytes per cell in "
          f"transport. Largest sequence map (19, 4,981 scans) ≈ {big / 1e6:.0f} M cells "
          f"≈ {big * bpc / 1e9:.1f} GB in transport. Its last merge holds its inputs "
          f"({bpc:.0f} B per cell) and {mbpc:.0f} B per input cell of output and scratch: "
          f"about {big * (bpc + mbpc) / 1e9:.0f} GB in one worker with 1 shard, "
          f"{big * (bpc + mbpc) / 8e9:.1f} GB with 8; with 1 shard the driver then holds "
          f"the whole map as a grid ({gbpc:.0f} B per cell, {big * gbpc / 1e9:.0f} GB, as a "
          "single-process run would), with shards each shard's reducer holds its part. "
          f"A chunk of 100 scans: {(g[k_lo] + new_per_scan * 99) / 1e6:.1f} M cells, "
          f"{(g[k_lo] + new_per_scan * 99) * (bpc + gbpc) / 1e6:.0f} MB of maps per worker "
          "beside the model.\n")
    print("| N workers | scans (43,552 × c / N) | merges (all trees / N) | last merge + "
          "write (1 shard) | total | total with 8 shards |")
    print("|---|---|---|---|---|---|")
    for nw in (1, 2, 8, 32, 128):
        scan_t = total_scans * c / nw
        mw = merge_work / nw
        tail = tail_merge + tail_write
        tail8 = tail_merge / 4 + tail_write / 8  # shards merge and write in parallel
        print(f"| {nw} | {scan_t / 3600:.2f} h | {mw / 60:.1f} min | {tail / 60:.1f} min | "
              f"{(scan_t + mw + tail) / 3600:.2f} h | {(scan_t + mw + tail8) / 3600:.2f} h |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=16)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--model", default="light")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmpdir:
        tmp = Path(tmpdir)
        data, what = data_folder(args.scans, tmp)
        print(f"# bench_scale: {what}, {args.scans} scans")
        workers = [int(w) for w in args.workers.split(",")]
        rows = throughput(data, args.scans, args.model, workers, tmp)
        merge = merge_cost(data, args.scans, args.model, args.repeats, tmp)
        if "ray, 1 worker" in rows:
            model(rows, merge, args.scans)


if __name__ == "__main__":
    main()
