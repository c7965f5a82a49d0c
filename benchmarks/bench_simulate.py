"""Seconds per simulated scan (medians over several scans; the numba kernels are warmed up
first, so compile time is not counted).

Rows: the ray cast alone (HDL-64E, 131k rays), one full scan (scene at that instant, cast,
noise, intensities, labels, KITTI order), KITTI label_2 boxes for it, the whole pipeline per
scan (``simulate``: scan, labels, boxes, files), the scene build, and the other sensor
models. For scale, the brute-force Python reference caster is timed on 20 rays and
extrapolated to a scan.

    python benchmarks/bench_simulate.py [--scans 10] [--scene parking-lot]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from dynmap.pipeline.simulate import simulate
from dynmap.sensors import HDL32E, HDL64E, OS1_128, VLP16
from dynmap.sim.camera import kitti_like_calib, scan_object_labels
from dynmap.sim.lidar import beam_directions, simulate_scan
from dynmap.sim.raycast import build_grid, cast_rays, cast_rays_reference
from dynmap.sim.scenes import build_scene


def _median_time(fn, n: int) -> float:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description="seconds per simulated scan")
    ap.add_argument("--scans", type=int, default=10)
    ap.add_argument("--scene", default="parking-lot")
    args = ap.parse_args()
    n = args.scans
    t0 = time.perf_counter()
    world = build_scene(args.scene, seed=0, duration=max(n, 20) / 10.0)
    build = time.perf_counter() - t0
    simulate_scan(world, 0.0)  # warm up numba
    calib = kitti_like_calib()
    rows: list[tuple[str, float, str]] = [("scene build (once per recording)", build,
                                            "seconds, not per scan")]

    dirs = beam_directions(HDL64E.elevations_rad,
                           HDL64E.azimuth_of_column(np.arange(HDL64E.cols))).reshape(-1, 3)

    def cast_only(i: int) -> None:
        t = i / 10.0
        pose = world.sensor_pose(t, HDL64E.mount_height)
        prims = world.primitives_at(t)
        cast_rays(pose[:3, 3], dirs @ pose[:3, :3].T, prims, grid=build_grid(prims),
                  t_max=HDL64E.max_range)

    rows.append(("ray cast only (scene + grid + 131k rays)", _median_time(cast_only, n),
                 "numba, one core"))
    rows.append(("simulate_scan, HDL-64E 64x2048", _median_time(
        lambda i: simulate_scan(world, i / 10.0, index=i), n), "full scan"))
    scans = [simulate_scan(world, i / 10.0, index=i) for i in range(min(n, 5))]
    rows.append(("label_2 boxes for a scan", _median_time(
        lambda i: scan_object_labels(scans[i % len(scans)], world, calib), n), ""))
    for s in (HDL32E, VLP16, OS1_128):
        rows.append((f"simulate_scan, {s.name} {s.rows}x{s.cols}", _median_time(
            lambda i, s=s: simulate_scan(world, i / 10.0, index=i, sensor=s), max(3, n // 2)),
            ""))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        simulate(args.scene, n, 0, Path(tmp) / "run", progress=False, pictures=False)
        rows.append(("simulate() pipeline, per scan", (time.perf_counter() - t0) / n,
                     "mean incl. scene build, files"))
    pose = world.sensor_pose(0.0, HDL64E.mount_height)
    prims = world.primitives_at(0.0)
    sub = dirs[:: len(dirs) // 20][:20] @ pose[:3, :3].T
    t0 = time.perf_counter()
    cast_rays_reference(pose[:3, 3], sub, prims, t_max=HDL64E.max_range)
    per_ray = (time.perf_counter() - t0) / len(sub)
    rows.append(("reference caster (Python, brute force)", per_ray * len(dirs),
                 f"extrapolated from {len(sub)} rays"))

    print(f"scene {args.scene}, {len(world.actors)} movable objects, {len(prims)} primitives "
          f"at t = 0, medians over {n} scans\n")
    print("| step | seconds per scan | note |")
    print("|---|---|---|")
    for name, sec, note in rows:
        print(f"| {name} | {sec:.3f} | {note} |")


if __name__ == "__main__":
    main()
