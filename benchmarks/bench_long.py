"""Time per scan and peak memory of `dynmap run` against the length of the sequence.

Usage (from the repository root)::

    dynmap simulate --scene street --scans 2000 --seed 12 --no-kitti-object --out SIM
    .venv/bin/python benchmarks/bench_long.py --data SIM [--lengths 200,800,2000,4500] \
        [--insertion]

Lengths beyond the sequence drive the street again (``extended``): scan ``i`` is scan
``i mod n`` of the sequence (linked, not copied), its pose moved along the drive by
1.1 × the drive's length per lap, so every lap maps new ground, as a longer drive would.

Each length N runs ``dynmap run --max-scans N`` (default options: the light network, the
``dynmap`` preset, labels scored, probabilities written, a checkpoint every 50 scans) in its
own process. The simulated street is straight and 8 m/s, so every scan sees new ground, as
a real drive does, and the map grows with the distance driven (0.8 m per scan).

Reported per length: the stream rate and its ms per scan; the *marginal* ms per scan of the
scans beyond the previous length ((T_N - T_prev) / (N - prev), from the stream times), which
stays flat if nothing per scan grows with the map; the median insertion time, a checkpoint's
copy (in the insertion thread) and write (in its own thread); the whole command's wall time
(start, model, scans, scoring, files); peak RSS of the process and the map's memory; and a
linear fit of peak RSS against N, extrapolated to 4,500 scans (KITTI 00 has 4,541); and
the per-scan median of each ``dynmap run`` stage that can grow with the map (insertion,
ground-truth scoring, checkpoint copy).

``--insertion`` then asks how much of the growth any hash-map insertion has: over the longest
length, in this process, every scan is read and predicted as ``run`` does (light network, p,
normals, no-return beams) and inserted both into the ``dynmap`` preset's grid (1 thread) and
into DUFOMap (1 thread), alternating which goes first; each timed around its insert call
only. Reported: the median ms per scan of both over each span between two lengths, and
each span's median over the first span's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run(data: Path, n: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "dynmap", "run", "--data", str(data), "--max-scans", str(n),
           "--out", str(out), "--no-progress"]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    return {**json.loads((out / "metrics.json").read_text()), "wall_s": wall}


def extended(seq: Path, n: int, out: Path) -> Path:
    """A SemanticKITTI-style sequence of ``n`` scans that drives ``seq`` again (module
    docstring): links to its scan, label and ray files, poses moved lap by lap."""
    poses = np.loadtxt(seq / "poses.txt").reshape(-1, 12)
    m = len(poses)
    lap = 1.1 * (poses[-1, [3, 7, 11]] - poses[0, [3, 7, 11]])  # along the drive
    out.mkdir(parents=True)
    (out / "calib.txt").symlink_to((seq / "calib.txt").resolve())
    folders = [(d, ext) for d, ext in (("velodyne", "bin"), ("labels", "label"),
                                       ("rays", "npz")) if (seq / d).is_dir()]
    for d, _ in folders:
        (out / d).mkdir()
    moved = np.empty((n, 12))
    for i in range(n):
        for d, ext in folders:
            src = seq / d / f"{i % m:06d}.{ext}"
            if src.exists():
                (out / d / f"{i:06d}.{ext}").symlink_to(src.resolve())
        moved[i] = poses[i % m]
        moved[i, [3, 7, 11]] += (i // m) * lap
    np.savetxt(out / "poses.txt", moved, fmt="%.9e")
    np.savetxt(out / "times.txt", np.arange(n) * 0.1, fmt="%.6e")
    return out


def insertion_growth(data: Path, n: int, edges: list[int]) -> list[dict]:
    """Median insert ms per scan of the dynmap preset and DUFOMap (1 thread each) over the
    spans ``[0, edges[0])``, ``[edges[0], edges[1])``, … of the first ``n`` scans."""
    from bench_run import insertion_scans  # beside this script
    from dynmap.mapping.grid import CountingGrid
    from dynmap.mapping.peers import DufoMapPeer

    cfg, scans = insertion_scans(data, n)
    m = cfg.mapping
    grid = CountingGrid(m.model_copy(update={"track_probability": True}), threads=1)
    dufomap = DufoMapPeer(m.voxel_size, num_threads=1)
    times = np.zeros((n, 2))
    for i, (frame, world, r) in enumerate(scans):
        for method in ("dynmap", "dufomap") if i % 2 == 0 else ("dufomap", "dynmap"):
            if method == "dynmap":
                t0 = time.perf_counter()
                grid.insert_scan(frame.points, frame.pose, r.p, r.no_return, r.normals)
                times[i, 0] = time.perf_counter() - t0
            else:
                times[i, 1] = dufomap.insert(world, frame.pose)
    rows, lo = [], 0
    for hi in edges:
        med = np.median(times[lo:min(hi, n)], axis=0) * 1e3
        rows.append({"span": (lo, min(hi, n)), "dynmap": med[0], "dufomap": med[1]})
        lo = hi
    return rows


def print_runs(rows: list[dict]) -> None:
    print("| scans | stream Hz | ms/scan | marginal ms/scan | insert median ms | "
          "ground truth median ms | inference median ms | checkpoint copy / write median ms |"
          " whole command s | peak RSS MB | map MB |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    prev = None
    for r in rows:
        marginal = "" if prev is None else \
            f"{1e3 * (r['stream_s'] - prev['stream_s']) / (r['n'] - prev['n']):.0f}"
        print(f"| {r['n']} | {r['n'] / r['stream_s']:.1f} | {1e3 * r['stream_s'] / r['n']:.0f} |"
              f" {marginal} | {r['insert']:.1f} | {r['truth']:.1f} | {r['inference']:.1f} |"
              f" {r['checkpoint']:.0f} / {r['write']:.0f} | {r['wall']:.0f} |"
              f" {r['rss']:.0f} | {r['map']:.0f} |")
        prev = r
    if len(rows) >= 2:
        n = np.array([r["n"] for r in rows], float)
        rss = np.array([r["rss"] for r in rows], float)
        slope, icpt = np.polyfit(n, rss, 1)
        print(f"\npeak RSS ≈ {icpt:.0f} MB + {slope:.3f} MB/scan × N: {icpt + slope * 4500:.0f} "
              "MB at 4,500 scans (linear fit over the lengths above)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True,
                    help="a simulated street (dynmap simulate output or its sequence folder)")
    ap.add_argument("--lengths", default="200,800,2000")
    ap.add_argument("--insertion", action="store_true",
                    help="also time dynmap's and DUFOMap's insertion over the longest length")
    ap.add_argument("--only-insertion", action="store_true",
                    help="only that (no dynmap run)")
    args = ap.parse_args()
    data = args.data / "sequences" / "00" if (args.data / "sequences").is_dir() else args.data
    lengths = sorted(int(x) for x in args.lengths.split(","))
    load0 = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="dynmap-bench-long-") as tmp:
        if lengths[-1] > len(list((data / "velodyne").glob("*.bin"))):
            data = extended(data, lengths[-1], Path(tmp) / "extended")
        run(data, min(lengths[0], 20), Path(tmp) / "warm")  # numba cache, file cache
        for n in [] if args.only_insertion else lengths:
            m = run(data, n, Path(tmp) / str(n))
            stream_s = m["scans"] / m["stream_scans_per_second"]
            t = m["timing_ms"]
            rows.append({"n": m["scans"], "stream_s": stream_s, "rss": m["peak_rss_MB"],
                         "map": m["methods"]["dynmap"]["map_MB"],
                         "insert": t["insert dynmap"]["median_ms"],
                         "inference": t["inference"]["median_ms"],
                         "truth": t.get("ground truth", {}).get("median_ms", float("nan")),
                         "checkpoint": t.get("checkpoint", {}).get("median_ms", float("nan")),
                         "write": t.get("checkpoint write", {}).get("median_ms", float("nan")),
                         "wall": m["wall_s"]})
        growth = insertion_growth(data, lengths[-1], lengths) \
            if args.insertion or args.only_insertion else []
    print(f"load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after (2 cores)\n")
    if rows:
        print_runs(rows)
    if growth:
        print("\ninsertion alone, 1 thread each, median ms per scan over each span (× the "
              "first span):\n")
        print("| scans | dynmap | DUFOMap | DUFOMap / dynmap |")
        print("| --- | ---: | ---: | ---: |")
        first = growth[0]
        for g in growth:
            lo, hi = g["span"]
            print(f"| {lo}–{hi} | {g['dynmap']:.1f} ({g['dynmap'] / first['dynmap']:.2f}×) |"
                  f" {g['dufomap']:.1f} ({g['dufomap'] / first['dufomap']:.2f}×) |"
                  f" {g['dufomap'] / g['dynmap']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
