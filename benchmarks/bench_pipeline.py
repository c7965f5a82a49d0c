"""Stream real-size scans through the whole online pipeline and print per-stage medians.

read → projection (+ modalities) → network → segment averaging → kNN back-projection →
normals + no-return beams → map insertion (the `dynmap` preset, 0.25 m). Uses the real
SemanticKITTI sequence in ../shared/data where present, else a simulated parking-lot drive.
The `light` model runs with ONNX Runtime on the CPU; `--model adapnet` (or a checkpoint) and
`--device cuda` where a GPU is available.

    python benchmarks/bench_pipeline.py [--scans 16] [--model light] [--backend auto]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from dynmap.io.readers import open_dataset
from dynmap.mapping.grid import CountingGrid, map_config
from dynmap.model.predictor import Predictor, ScanResult
from dynmap.projection import (
    no_return_directions,
    point_normals,
    project_scan,
    rings_from_scan_order,
)
from dynmap.timing import StageTimer

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["read", "projection", "inference", "segments", "back-projection", "normals",
          "map insertion"]


def dataset(scans: int):
    real = ROOT.parent / "shared" / "data" / "semantickitti" / "sequences" / "00"
    if real.exists():
        return open_dataset(real, "semantickitti"), "real SemanticKITTI 00"
    from dynmap.pipeline.simulate import simulate

    out = Path(tempfile.mkdtemp(prefix="dynmap-bench-"))
    simulate("parking-lot", scans, 5, out, kitti_object=False, pictures=False, progress=False)
    return open_dataset(out / "sequences" / "00", "semantickitti"), "simulated parking lot"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=16)
    ap.add_argument("--model", default="light")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="inference threads")
    args = ap.parse_args()
    reader, source = dataset(args.scans)
    predictor = Predictor(args.model, backend=args.backend, device=args.device,
                          threads=args.threads)
    grid = CountingGrid(map_config("dynmap"))
    timer = StageTimer()
    n = min(args.scans, len(reader))
    for k in range(n + args.warmup):
        i = k % n
        t = {}
        t0 = time.perf_counter()
        frame = reader[i]
        t["read"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ring = rings_from_scan_order(frame.points, predictor.sensor)
        image = project_scan(frame.points, frame.intensity, predictor.sensor, ring=ring)
        t["projection"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        p_image = predictor.predict_image(image)
        t["inference"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        p_image = predictor.smooth(p_image, image)
        t["segments"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = ScanResult(predictor.point_values(p_image, image, frame.points), image, p_image)
        t["back-projection"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        normals = point_normals(image)
        dirs = no_return_directions(image)
        t["normals"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        grid.insert_scan(frame.points, frame.pose, result.p, dirs, normals)
        t["map insertion"] = time.perf_counter() - t0
        if k >= args.warmup:  # the first scans compile numba kernels and warm the caches
            for stage, sec in t.items():
                timer.add(stage, sec)
    overlapped = overlapped_rate(reader, predictor, n)
    summary = timer.summary()
    total = timer.per_scan_total(STAGES) * 1e3
    print(f"pipeline on {n} scans of the {source}, model {args.model} "
          f"({predictor.backend}, {args.device}), 64x{predictor.sensor.cols}, map 0.25 m")
    print(f"{'stage':18s} {'median ms':>10s} {'p95 ms':>8s}")
    for stage in STAGES:
        s = summary[stage]
        print(f"{stage:18s} {s['median_ms']:10.1f} {s['p95_ms']:8.1f}")
    med, p95 = float(np.median(total)), float(np.percentile(total, 95))
    print(f"{'whole scan':18s} {med:10.1f} {p95:8.1f}")
    print(f"rate, one stage after the other: {1e3 / med:.1f} Hz at the median "
          f"({1e3 / p95:.1f} Hz at p95)")
    print(f"rate, map insertion of scan k overlapping the network on scan k+1 (what dynmap "
          f"run does): {overlapped:.1f} Hz over the stream")
    print("paper: 20 Hz on a GTX 980, without map insertion; target here: >= 10 Hz")


def overlapped_rate(reader, predictor, n: int) -> float:
    """Scans per second over the stream when insertion runs in a second thread, as in
    ``dynmap run`` (the numba kernels and ONNX Runtime release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    grid = CountingGrid(map_config("dynmap"))
    frames = [reader[i] for i in range(n)]  # read up front: only compute is compared

    def insert(frame, p, image):
        grid.insert_scan(frame.points, frame.pose, p, no_return_directions(image),
                         point_normals(image))

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        t0 = time.perf_counter()
        for frame in frames:
            ring = rings_from_scan_order(frame.points, predictor.sensor)
            image = project_scan(frame.points, frame.intensity, predictor.sensor, ring=ring)
            p_image = predictor.smooth(predictor.predict_image(image), image)
            p = predictor.point_values(p_image, image, frame.points)
            pending.append(pool.submit(insert, frame, p, image))
            while len(pending) > 2:
                pending.pop(0).result()
        for f in pending:
            f.result()
        return n / (time.perf_counter() - t0)


if __name__ == "__main__":
    main()
