"""Batch inference on Ray (``dynmap predict --ray``): chunks of scans as tasks, the model
opened once per worker, the same ``probabilities/`` files as ``dynmap predict``."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.io.atomic import atomic_write_text
from dynmap.pipeline.distributed.engine import _task_info
from dynmap.pipeline.distributed.session import (
    RayOptions,
    default_chunk_size,
    ray_session,
    unwrap,
)
from dynmap.pipeline.progress import progress_bar
from dynmap.timing import StageTimer

__all__ = ["predict_ray"]

#: per worker process: opened models and datasets, reused by the chunks it runs
_WORKER_CACHE: dict[tuple, Any] = {}


@dataclass(frozen=True)
class _PredictChunk:
    index: int
    model: str
    data: str
    format: str
    backend: str
    device: str
    sensor: str | None
    ordered: str
    threads: int | None
    intensity_mean: float | None
    view: str
    indices: tuple[int, ...]
    out: str
    missing_intensity: str = "error"
    segments: bool = True


def _predict_chunk(spec: _PredictChunk) -> dict[str, Any]:
    """Ray task: probabilities/NNNNNN.npy for the chunk's scans, as ``dynmap predict``."""
    from dynmap.pipeline.predict import open_inference, predict_to_file

    t0 = time.perf_counter()
    key = ("predict", spec.model, spec.data, spec.format, spec.backend, spec.device,
           spec.sensor, spec.ordered, spec.threads, spec.intensity_mean, spec.missing_intensity,
           spec.segments)
    if key not in _WORKER_CACHE:
        _WORKER_CACHE[key] = open_inference(spec.model, spec.data, spec.format, spec.backend,
                                            spec.device, spec.sensor, spec.ordered,
                                            spec.threads, intensity_mean=spec.intensity_mean,
                                            missing_intensity=spec.missing_intensity,
                                            segments=spec.segments)
    setup = _WORKER_CACHE[key]
    timer = StageTimer()
    points = nan_points = 0
    out = Path(spec.out)
    for i in spec.indices:
        p = predict_to_file(setup, i, spec.view, out, timer)[3]
        nan_points += int(np.isnan(p).sum())
        points += len(p)
    return _task_info(t0, chunk=spec.index, scans=len(spec.indices), points=points,
                      nan_points=nan_points, timer=dict(timer.samples))


def predict_ray(model: str | Path, data: str | Path, out: str | Path, format: str = "auto",
                backend: str = "auto", device: str = "cpu", view: str = "full",
                sensor: str | None = None, ordered: str = "auto",
                max_scans: int | None = None, threads: int | None = None,
                intensity_mean: float | str | None = None,
                options: RayOptions | None = None, progress: bool = True,
                overwrite: bool = False, missing_intensity: str = "error",
                segments: bool = True, **init_options: Any) -> dict[str, Any]:
    """Batch inference on Ray: ``out/probabilities/NNNNNN.npy`` for every scan, the same
    files :func:`~dynmap.pipeline.predict.predict_run` writes (float16, file order, NaN for
    dropped points and points outside the image), and ``summary.json`` (with a ``ray``
    entry). No labels or pictures (use ``dynmap predict`` for those).

    Each chunk task opens the model once per worker process and predicts its scans; with
    ``options.gpus_per_worker`` > 0 each task asks Ray for that share of a GPU and the torch
    backend runs on it (``device`` ``cuda`` unless given), so a cluster's GPU nodes do the
    inference while CPU-only nodes take none of it.

    Args: as :func:`~dynmap.pipeline.predict.predict_run`; ``threads`` defaults to the
        task's CPUs (``options.cpus_per_worker``).
    """
    from dynmap.pipeline.outdir import PREDICT_OUTPUTS, check_output_folder
    from dynmap.pipeline.predict import (
        check_inference_options,
        inference_summary,
        open_inference,
    )

    opts = options or RayOptions()
    check_inference_options(view=view, max_scans=max_scans, threads=threads, ordered=ordered)
    out = check_output_folder(out, PREDICT_OUTPUTS, overwrite=overwrite)
    if opts.gpus_per_worker > 0 and device == "cpu":
        device = "cuda"
    # The driver opens everything once: errors show here, an ONNX export happens once, an
    # "auto" intensity mean is computed once, and the summary comes from the same setup the
    # workers rebuild (on the CPU here when the workers get GPUs).
    setup = open_inference(model, data, format, backend,
                           "cpu" if opts.gpus_per_worker > 0 else device, sensor, ordered,
                           threads, export_to=out / "model.onnx",
                           intensity_mean=intensity_mean, missing_intensity=missing_intensity,
                           segments=segments)
    mean = setup.model.meta.get("intensity_mean_override")
    if setup.model.backend == "onnx":
        worker_model, worker_backend = str(setup.model.onnx_path), "onnx"
    else:
        worker_model, worker_backend = str(setup.model.path), "torch"
    n = len(setup.reader) if max_scans is None else min(len(setup.reader), max_scans)
    size = opts.chunk_size or default_chunk_size(n, opts.workers)
    wthreads = threads if threads is not None else max(1, int(opts.cpus_per_worker))
    specs = [_PredictChunk(c, worker_model, str(data), setup.format, worker_backend, device,
                           sensor, ordered, wthreads, mean, view,
                           tuple(range(s, min(n, s + size))), str(out), missing_intensity,
                           segments)
             for c, s in enumerate(range(0, n, size))]
    infos = []
    t0 = time.perf_counter()
    with ray_session(opts.address, opts.workers, **init_options) as ray:
        fn = ray.remote(_predict_chunk).options(num_cpus=opts.cpus_per_worker,
                                                num_gpus=opts.gpus_per_worker,
                                                max_retries=opts.max_retries)
        queue = list(reversed(specs))
        in_flight: list = []
        with progress_bar(progress, "[bold]predict (ray)", "{task.fields[rate]}") as bar:
            task = bar.add_task("predict", total=n, rate="")
            while queue or in_flight:
                while queue and len(in_flight) < opts.workers:
                    in_flight.append(fn.remote(queue.pop()))
                ready, in_flight = ray.wait(in_flight, num_returns=1)
                try:
                    info = ray.get(ready[0])
                except Exception as exc:
                    raise unwrap(exc) from None
                infos.append(info)
                done = sum(i["scans"] for i in infos)
                rate = done / max(time.perf_counter() - t0, 1e-9)
                bar.update(task, advance=info["scans"], rate=f"{rate:.1f} scans/s")
    wall = time.perf_counter() - t0
    timer = StageTimer()
    for info in sorted(infos, key=lambda i: i["chunk"]):
        for stage, values in info["timer"].items():
            timer.samples[stage].extend(values)
    summary = inference_summary(setup, view, n, sum(i["points"] for i in infos),
                                sum(i["nan_points"] for i in infos), timer, labels=False)
    summary["ray"] = {
        "address": opts.address or "local", "workers": opts.workers, "chunk_size": size,
        "chunks": len(specs), "gpus_per_worker": opts.gpus_per_worker, "wall_s": wall,
        "scans_per_s": n / wall if wall > 0 else None,
        "worker_processes": len({(i["host"], i["pid"]) for i in infos}),
        "worker_peak_rss_MB": max((i["peak_rss_MB"] for i in infos), default=None)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary
