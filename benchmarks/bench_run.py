"""Time `dynmap run` itself, and map insertion against DUFOMap and OctoMap on the same scans,
in the same process.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_run.py [--street DIR] [--repeats 3] [--splits 1x2,2x1]

Data: the real SemanticKITTI sequence 00 (16 scans, 3 labelled) from ``../shared/data``, and
a simulated street of 200 labelled scans (``dynmap simulate --scene street --scans 200
--seed 11``, made in a temporary folder unless ``--street`` names one).

1. ``dynmap run --data D --out TMP --no-progress``: the command as a user runs it, default
   options (the light network with ONNX Runtime, the ``dynmap`` preset at 0.25 m, labels
   scored, probabilities written, a checkpoint every 50 scans), in this process after one
   warm-up run (numba's cache and the file cache filled). Reported: the stream rate (scans
   per second over the scan loop, checkpoints included: what the progress bar shows) and the
   whole command's wall time per scan (opening the model, writing maps, pictures, report).
   ``--splits INFxINS,…`` adds runs with other thread splits (inference threads x insertion
   threads; the default is 1x1 on two cores, 2 insertion threads from four).
   ``--without-segments`` adds runs with ``--no-segments`` (the network's p as it is, no
   segment averaging), to show what that step costs.
2. Map insertion alone, on the same scans read up front, with the same p, normals and
   no-return beams `run` inserts: the ``dynmap`` preset with 1 and 2 threads, DUFOMap with
   1 and 2 threads, OctoMap (1 thread, it has no other), each timed around its insert call
   only. DUFOMap gets the world points and the pose, OctoMap also the no-return beams.

Everything is interleaved repeat by repeat, so the other load on a shared machine falls on
all alike; ratios are against the peers measured in the same repeats. Medians over scans
(insertion) and repeats.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SEQ = REPO.parent / "shared" / "data" / "semantickitti" / "sequences" / "00"


def street(folder: Path | None, tmp: Path) -> Path:
    if folder is not None:
        return folder / "sequences" / "00" if (folder / "sequences").is_dir() else folder
    from dynmap.pipeline.simulate import simulate

    simulate("street", 200, 11, tmp / "street", kitti_object=False, pictures=False,
             progress=False)
    return tmp / "street" / "sequences" / "00"


def dynmap_run(data: Path, out: Path, split: tuple[int, int] | None,
               segments: bool = True) -> dict:
    """One `dynmap run` in this process; its metrics plus the wall time."""
    from dynmap.cli import app

    args = ["run", "--data", str(data), "--out", str(out), "--no-progress"]
    if split is not None:
        args += ["--threads", str(split[0]), "--insert-threads", str(split[1])]
    if not segments:
        args.append("--no-segments")
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = app(args, standalone_mode=False)
    if code:  # the command reported an error (and printed it)
        raise RuntimeError(f"dynmap {' '.join(args)} exited with {code}")
    wall = time.perf_counter() - t0
    metrics = json.loads((out / "metrics.json").read_text())
    return {"wall": wall, **metrics}


def insertion_scans(data: Path, n: int | None = None):
    """``(cfg, scans)``: `run`'s configuration for ``data`` and an iterator over its first
    ``n`` scans (all by default) as `run` inserts them: ``(frame, world points, result)``
    with the network's p, normals and no-return beams, made one scan at a time."""
    from dynmap.pipeline.mapping.config import make_run_config
    from dynmap.pipeline.mapping.inputs import open_inputs

    cfg = make_run_config(data=str(data))
    with tempfile.TemporaryDirectory() as out:
        inputs = open_inputs(cfg, Path(out), network=True, threads=2)

    def scans():
        for i in range(len(inputs.reader) if n is None else n):
            frame = inputs.reader[i]
            result = inputs.predictor.predict(frame.points, frame.intensity,
                                              inputs.beams.rings(frame))
            result.add_geometry(cfg.no_return_beams)
            yield frame, frame.world_points(), result

    return cfg, scans()


def insertion_inputs(data: Path):
    """Every scan as `run` inserts it (:func:`insertion_scans`), read up front."""
    cfg, scans = insertion_scans(data)
    return cfg, list(scans)


def time_insertion(method: str, cfg, scans) -> list[float]:
    """Seconds of each scan's insert call for one method on a fresh map."""
    from dynmap.mapping.grid import CountingGrid
    from dynmap.mapping.peers import DufoMapPeer, OctoMapPeer

    m = cfg.mapping
    times = []
    if method.startswith("dynmap"):
        grid = CountingGrid(m.model_copy(update={"track_probability": True}),
                            threads=int(method[-1]))
        for frame, _, r in scans:
            t0 = time.perf_counter()
            grid.insert_scan(frame.points, frame.pose, r.p, r.no_return, r.normals)
            times.append(time.perf_counter() - t0)
    elif method.startswith("dufomap"):
        peer = DufoMapPeer(m.voxel_size, num_threads=int(method[-1]))
        times = [peer.insert(world, frame.pose) for frame, world, _ in scans]
    elif method == "octomap":
        peer = OctoMapPeer(m.voxel_size, max_range=m.max_range,
                           no_return_range=m.no_return_range)
        times = [peer.insert(world, frame.pose[:3, 3], r.no_return @ frame.pose[:3, :3].T)
                 for frame, world, r in scans]
    return times


INSERT_METHODS = ["dynmap1", "dynmap2", "dufomap1", "dufomap2", "octomap"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--street", type=Path, default=None,
                    help="a simulated street (dynmap simulate output or its sequence folder)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--splits", default="", help="extra thread splits INFxINS, e.g. 2x1,1x1")
    ap.add_argument("--no-peers", action="store_true", help="skip the insertion comparison")
    ap.add_argument("--only", choices=["real", "street"], default=None)
    ap.add_argument("--without-segments", action="store_true",
                    help="also time `dynmap run --no-segments`")
    args = ap.parse_args()
    # (thread split, segment averaging) of each timed variant; None: the default split
    variants = [(None, True)] + [(tuple(int(x) for x in s.split("x")), True)
                                 for s in args.splits.split(",") if s]
    if args.without_segments:
        variants.append((None, False))
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="dynmap-bench-run-") as tmp_name:
        tmp = Path(tmp_name)
        datasets = {}
        if args.only != "street" and (SEQ / "velodyne").is_dir():
            datasets["SemanticKITTI 00 (real)"] = SEQ
        if args.only != "real":
            datasets["simulated street"] = street(args.street, tmp)
        runs: dict = {(d, v): [] for d in datasets for v in variants}
        inserts: dict = {(d, m): [] for d in datasets for m in INSERT_METHODS}
        inputs = {}
        for i, (name, data) in enumerate(datasets.items()):
            dynmap_run(data, tmp / f"warm-{i}", None)  # numba cache, file cache, imports
            if not args.no_peers:
                inputs[name] = insertion_inputs(data)
                time_insertion("dynmap2", *inputs[name])  # kernels compiled
        for rep in range(args.repeats):
            for i, (name, data) in enumerate(datasets.items()):
                for j, (split, segments) in enumerate(variants):
                    out = tmp / f"run-{i}-{j}-{rep}"
                    runs[name, (split, segments)].append(dynmap_run(data, out, split, segments))
                for method in [] if args.no_peers else INSERT_METHODS:
                    inserts[name, method].extend(time_insertion(method, *inputs[name]))
    load1 = os.getloadavg()[0]
    print(f"load average {load0:.1f} before, {load1:.1f} after (2 cores); medians over "
          f"{args.repeats} repeats\n")
    print("| data | scans | threads (inference x insertion) | `dynmap run` stream Hz | "
          "whole command ms/scan |")
    print("| --- | ---: | --- | ---: | ---: |")
    for (name, (split, segments)), rs in runs.items():
        n = rs[0]["scans"]
        stream = float(np.median([r["stream_scans_per_second"] for r in rs]))
        whole = float(np.median([r["wall"] for r in rs])) / n * 1e3
        label = "default" if split is None else f"{split[0]} x {split[1]}"
        if not segments:
            label += ", --no-segments"
        print(f"| {name} | {n} | {label} | {stream:.1f} | {whole:.0f} |")
    if args.no_peers:
        return 0
    print("\nmap insertion, ms per scan (median), and speed ratios (peer time / ours; > 1: "
          "ours is faster)\n")
    print("| data | dynmap 1 thread | dynmap 2 threads | DUFOMap 1 thread | DUFOMap 2 threads"
          " | OctoMap | vs DUFOMap, 1 thread | vs DUFOMap, 2 threads | vs OctoMap (ours 2) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in datasets:
        med = {m: 1e3 * float(np.median(inserts[name, m])) for m in INSERT_METHODS}
        print(f"| {name} | {med['dynmap1']:.1f} | {med['dynmap2']:.1f} | "
              f"{med['dufomap1']:.1f} | {med['dufomap2']:.1f} | {med['octomap']:.1f} | "
              f"{med['dufomap1'] / med['dynmap1']:.2f}x | {med['dufomap2'] / med['dynmap2']:.2f}x"
              f" | {med['octomap'] / med['dynmap2']:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
