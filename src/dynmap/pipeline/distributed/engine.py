"""The Ray engine of a mapping run: the steps of :mod:`dynmap.pipeline.mapping.run` on
chunks of scans, the chunks' states summed in a streaming tree reduction, and the same
results step as one process (see :mod:`dynmap.pipeline.distributed` for the design).

Nothing here reads inputs, scores maps or draws pictures in its own way: chunk tasks run
:class:`~dynmap.pipeline.mapping.run.ScanStep` on :func:`~dynmap.pipeline.mapping.inputs.
open_inputs`, states are :class:`~dynmap.pipeline.mapping.state.RunState` s, and the driver
hands the merged state to :func:`~dynmap.pipeline.mapping.results.write_results`.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.config import save_config
from dynmap.errors import DataError
from dynmap.mapping.parts import GridPart
from dynmap.pipeline.distributed.session import (
    RayOptions,
    default_chunk_size,
    ray_module,
    ray_session,
    unwrap,
)
from dynmap.pipeline.distributed.shards import (
    ShardStore,
    ShardSummary,
    em_sharded,
    finish_shard,
    joined_static,
)
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.inputs import (
    RunInputs,
    needs_network,
    open_inputs,
    open_reader,
    selected_positions,
)
from dynmap.pipeline.mapping.methods import (
    REGISTRY,
    MethodOutcome,
    MethodSet,
    build_methods,
    em_outcome,
)
from dynmap.pipeline.mapping.results import GridStore, peak_rss_mb, write_results
from dynmap.pipeline.mapping.run import ScanStep, figure_positions
from dynmap.pipeline.mapping.state import RunState
from dynmap.pipeline.outdir import MAP_RUN_OUTPUTS, check_output_folder
from dynmap.pipeline.progress import progress_bar

__all__ = ["map_chunk", "run_maps_ray", "run_pipeline_ray", "run_sequences_ray"]

log = logging.getLogger(__name__)

#: per worker process: opened inputs, reused by the chunks it runs
_WORKER_CACHE: dict[tuple, RunInputs] = {}


def _worker_inputs(cfg: MapRunConfig, device: str, threads: int | None, out: Path
                   ) -> RunInputs:
    """:func:`open_inputs`, cached in the worker process across the chunks it runs."""
    key = (cfg.model_dump_json(exclude={"methods"}), needs_network(cfg), device, threads,
           str(out))
    if key not in _WORKER_CACHE:
        if len(_WORKER_CACHE) > 4:  # a worker serving many sequences: keep the latest few
            _WORKER_CACHE.pop(next(iter(_WORKER_CACHE)))
        _WORKER_CACHE[key] = open_inputs(cfg, out, device=device, threads=threads)
    return _WORKER_CACHE[key]


def _task_info(t0: float, **extra: Any) -> dict[str, Any]:
    return {**extra, "seconds": time.perf_counter() - t0, "pid": os.getpid(),
            "host": socket.gethostname(), "peak_rss_MB": peak_rss_mb()}


# ----------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Chunk:
    """One chunk task's work."""

    job: int
    index: int
    cfg: MapRunConfig  # the run's config without the sequential methods
    positions: tuple[int, ...]  # reader indices
    ks: tuple[int, ...]  # their places among the run's selected scans
    figure_ks: frozenset[int]
    out: str
    shards: int
    device: str
    threads: int | None


def map_chunk(spec: Chunk):
    """Ray task: the run's steps on the chunk's scans; returns (info, grid-less RunState,
    one ``{grid: GridPart}`` per shard)."""
    t0 = time.perf_counter()
    out = Path(spec.out)
    inputs = _worker_inputs(spec.cfg, spec.device, spec.threads, out)
    methods = build_methods(spec.cfg)
    step = ScanStep(spec.cfg, methods, inputs, out)
    state = RunState.new(spec.cfg, methods, first=spec.ks[0])
    for k, pos in zip(spec.ks, spec.positions, strict=True):
        step.map_scan(state, k, pos, spec.figure_ks)
    parts = state.take_grid_parts(spec.shards)
    info = _task_info(t0, job=spec.job, chunk=spec.index, scans=len(spec.positions),
                      part_MB=sum(p.nbytes for d in parts for p in d.values()) / 1e6)
    return (info, state, *parts)


def _merge_maps(*parts: dict[str, GridPart]) -> dict[str, GridPart]:
    """Ray task: sum partial maps, grid by grid."""
    return {name: GridPart.merge([p[name] for p in parts]) for name in parts[0]}


def _merge_states(*states: RunState) -> RunState:
    """Ray task: sum run states."""
    return RunState.merge(states)


def run_sequential(cfg: MapRunConfig, positions: tuple[int, ...], network: bool, out: str
                   ) -> tuple[dict[str, MethodOutcome], dict[str, str], dict[str, Any]]:
    """Ray task: the sequential methods (the peers) over the whole sequence in one process;
    their outcomes (unscored), the ones skipped, and task info.

    ``network``: the run uses a network, so (as in one process) the range images follow the
    model's sensor unless the run or the data names one."""
    t0 = time.perf_counter()
    inputs = open_inputs(cfg, Path(out), network=network, device="cpu", threads=1)
    methods = build_methods(cfg)
    outcomes: dict[str, MethodOutcome] = {}
    if methods.sequential:
        step = ScanStep(cfg, methods, inputs, Path(out), labels=False)
        state = RunState.new(cfg, methods)
        for pos in positions:
            step.insert(state, step.prepare(state, inputs.reader[pos]))
        outcomes = methods.outcomes(state.grids, state.method_seconds,
                                    lambda: (inputs.reader[pos] for pos in positions))
    return outcomes, methods.skipped, _task_info(t0)


# ----------------------------------------------------------------------------- driver


@dataclass
class _Job:
    """One sequence's run, on the driver."""

    index: int
    cfg: MapRunConfig
    out: Path
    positions: list[int]
    grid_cfg: MapRunConfig
    sequential_cfg: MapRunConfig | None
    chunks: list[Chunk]
    chunks_left: int = 0
    sequential_ref: Any = None
    infos: list[dict] = field(default_factory=list)
    final: dict[Any, Any] = field(default_factory=dict)  # key -> final ref
    wall: float = 0.0


def _make_job(index: int, cfg: MapRunConfig, out: Path, opts: RayOptions) -> _Job:
    from dynmap.model.resolve import resolve_model
    from dynmap.sensors import get_sensor

    if needs_network(cfg):
        if cfg.model is None:
            raise ValueError("methods dynmap/paper need --model or --probabilities")
        resolve_model(cfg.model)  # fail here, not in every worker
    if "fused" in cfg.methods and opts.shards > 1:
        raise ValueError("method fused reads two whole maps: run it with --shards 1")
    out.mkdir(parents=True, exist_ok=True)
    if cfg.poses == "kiss-icp":
        # odometry is sequential: estimate the poses once here; the workers read the file
        reader = open_inputs(cfg, out, device="cpu", threads=1).reader
    else:
        reader = open_reader(cfg, get_sensor(cfg.sensor) if cfg.sensor else None)
    positions = selected_positions(cfg, len(reader))
    if not positions:
        raise DataError(reader.root, "no scans selected")
    seq = [k for k in cfg.methods if REGISTRY[k].sequential]  # one task, in scan order
    grid_cfg = cfg.model_copy(update={"methods": [k for k in cfg.methods if k not in seq]})
    seq_cfg = cfg.model_copy(update={"methods": seq}) if seq else None
    n = len(positions)
    size = opts.chunk_size or default_chunk_size(n, opts.workers)
    device = cfg.device
    if opts.gpus_per_worker > 0 and device == "cpu":
        device = "cuda"
    threads = cfg.threads if cfg.threads is not None else max(1, int(opts.cpus_per_worker))
    figures = figure_positions(cfg, n)
    chunks = []
    for c, start in enumerate(range(0, n, size)):
        ks = tuple(range(start, min(n, start + size)))
        chunks.append(Chunk(index, c, grid_cfg, tuple(positions[k] for k in ks), ks, figures,
                            str(out), opts.shards, device, threads))
    return _Job(index, cfg, out, positions, grid_cfg, seq_cfg, chunks, len(chunks))


def _reduce(jobs: list[_Job], opts: RayOptions, progress: bool) -> None:
    """Run every job's chunk tasks and their tree reductions; leaves each job's final
    ``"state"`` and shard refs in ``job.final``."""
    ray = ray_module()
    task_opts = {"num_cpus": opts.cpus_per_worker, "max_retries": opts.max_retries}
    chunk_fn = ray.remote(map_chunk).options(
        num_returns=2 + opts.shards, num_gpus=opts.gpus_per_worker, **task_opts)
    merge_maps = ray.remote(_merge_maps).options(**task_opts)
    merge_states = ray.remote(_merge_states).options(**task_opts)
    queue = [c for job in jobs for c in job.chunks]
    queue.reverse()
    keys = ["state", *range(opts.shards)]
    pending: dict[tuple[int, Any], list] = {(j.index, k): [] for j in jobs for k in keys}
    merging: dict[tuple[int, Any], int] = defaultdict(int)
    in_flight: dict[Any, tuple] = {}
    running = 0
    total = sum(len(j.positions) for j in jobs)
    wall = time.perf_counter()
    by_index = {j.index: j for j in jobs}

    def settle(job: _Job, key) -> None:
        items = pending[(job.index, key)]
        last = job.chunks_left == 0
        while len(items) >= opts.fan_in or (last and len(items) >= 2):
            take, items[:] = items[:opts.fan_in], items[opts.fan_in:]
            fn = merge_states if key == "state" else merge_maps
            ref = fn.remote(*take)
            in_flight[ref] = ("merge", job.index, key)
            merging[(job.index, key)] += 1
        if last and len(items) == 1 and merging[(job.index, key)] == 0:
            job.final[key] = items.pop()

    with progress_bar(progress, "[bold]mapping (ray)", "{task.fields[rate]}") as bar:
        task = bar.add_task("map", total=total, rate="")
        done_scans = 0
        while queue or in_flight:
            while queue and running < opts.workers:
                spec = queue.pop()
                refs = chunk_fn.remote(spec)
                in_flight[refs[0]] = ("chunk", spec.job, refs[1:])
                running += 1
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                kind, j, extra = in_flight.pop(ref)
                job = by_index[j]
                if kind == "chunk":
                    running -= 1
                    try:
                        info = ray.get(ref)
                    except Exception as exc:
                        raise unwrap(exc) from None
                    job.infos.append(info)
                    job.chunks_left -= 1
                    pending[(j, "state")].append(extra[0])
                    for s in range(opts.shards):
                        pending[(j, s)].append(extra[1 + s])
                    done_scans += info["scans"]
                    rate = done_scans / max(time.perf_counter() - wall, 1e-9)
                    bar.update(task, advance=info["scans"], rate=f"{rate:.1f} scans/s")
                    for key in keys:
                        settle(job, key)
                else:
                    merging[(j, extra)] -= 1
                    pending[(j, extra)].append(ref)
                    settle(job, extra)
    for job in jobs:
        job.wall = time.perf_counter() - wall


def _ray_metrics(job: _Job, opts: RayOptions, peer_info) -> dict[str, Any]:
    infos = job.infos
    wall = job.wall
    return {
        "address": opts.address or "local", "workers": opts.workers,
        "chunk_size": len(job.chunks[0].positions) if job.chunks else 0,
        "chunks": len(job.chunks), "shards": opts.shards, "fan_in": opts.fan_in,
        "wall_s": wall, "scans_per_s": len(job.positions) / wall if wall > 0 else None,
        "chunk_seconds_median": float(np.median([i["seconds"] for i in infos])),
        "worker_processes": len({(i["host"], i["pid"]) for i in infos}),
        "worker_peak_rss_MB": max(i["peak_rss_MB"] for i in infos),
        "chunk_part_MB_max": max(i["part_MB"] for i in infos),
        "peer_task": peer_info,
        "chunk_infos": sorted(infos, key=lambda i: i["chunk"]),
    }


def _get(ref):
    try:
        return ray_module().get(ref)
    except Exception as exc:
        raise unwrap(exc) from None


def _finish_job(job: _Job, opts: RayOptions) -> dict[str, Any]:
    """The merged state and the methods' outcomes (merged grids on the driver with one
    shard, shard tasks otherwise), then the one results step."""
    cfg = job.cfg
    state: RunState = _get(job.final["state"])
    methods = build_methods(job.grid_cfg)
    seq_outcomes: dict[str, MethodOutcome] = {}
    peer_info = None
    if job.sequential_ref is not None:
        seq_outcomes, skipped, peer_info = _get(job.sequential_ref)
        methods.skipped.update(skipped)
        for name, why in skipped.items():
            log.warning("skipping %s: %s", name, why)
    reader = []

    def frames_again():
        if not reader:
            reader.append(open_inputs(job.grid_cfg.model_copy(update={"methods": []}),
                                      job.out, network=False).reader)
        return (reader[0][pos] for pos in job.positions)

    if opts.shards == 1:
        parts: dict[str, GridPart] = _get(job.final[0])
        state.grids = {name: part.grid() for name, part in parts.items()}
        del parts
        outcomes = methods.outcomes(state.grids, state.method_seconds, frames_again)
        store = GridStore(state.grids)
    else:
        outcomes, store = _finish_shards(job, state, methods, opts)
    outcomes.update(seq_outcomes)
    results = write_results(job.out, cfg, methods, state, outcomes, store,
                            len(job.positions), frames_again,
                            ray=_ray_metrics(job, opts, peer_info))
    return results.metrics()


def _finish_shards(job: _Job, state: RunState, methods: MethodSet, opts: RayOptions
                   ) -> tuple[dict[str, MethodOutcome], ShardStore]:
    """Write the shard files (and EM's, shard by shard); the methods' outcomes from the
    shards' static cells."""
    ray = ray_module()
    cfg = job.cfg
    task_opts = {"num_cpus": opts.cpus_per_worker, "max_retries": opts.max_retries}
    finish = ray.remote(finish_shard).options(**task_opts)
    shard_refs = [job.final[s] for s in range(opts.shards)]
    done = [finish.remote(r, str(job.out), s) for s, r in enumerate(shard_refs)]
    em = None
    if "em" in methods.methods:
        em = em_sharded(shard_refs, cfg.em_prior, cfg.em_tolerance, cfg.em_max_iterations,
                        out=job.out, max_retries=opts.max_retries,
                        num_cpus=opts.cpus_per_worker)
    summaries: list[dict[str, ShardSummary]] = ray.get(done)
    del shard_refs
    job.final.clear()  # drops the merged shards from the object store
    per_grid: dict[str, list[ShardSummary]] = {name: [s[name] for s in summaries]
                                               for name in summaries[0]}
    if em is not None:
        per_grid["em"] = em["summaries"]
    outcomes: dict[str, MethodOutcome] = {}
    for method in methods.grid_methods:
        parts = per_grid[method.map_grid]
        static = joined_static(parts)
        memory = sum(p.memory_bytes for p in parts)
        seconds = state.method_seconds[method.key]
        if method.key == "em":
            outcomes[method.key] = em_outcome(static, seconds + sum(p.seconds for p in parts),
                                              memory, em["iterations"], em["converged"])
        else:
            outcomes[method.key] = MethodOutcome(method.key, static, seconds, memory)
    return outcomes, ShardStore(job.out, opts.shards, per_grid)


# ----------------------------------------------------------------------------- entry points


def run_sequences_ray(jobs: Sequence[tuple[MapRunConfig, str | Path]],
                      options: RayOptions | None = None, progress: bool = True,
                      overwrite: bool = False, **init_options: Any) -> list[dict[str, Any]]:
    """Build the maps of several runs (e.g. one per sequence) on Ray at once: the chunks of
    every run share the workers, each run has its own reductions and results folder.

    Args:
        jobs: (config, output folder) per run; each folder gets what
            :func:`~dynmap.pipeline.mapping.run_maps` writes there (plus ``metrics["ray"]``;
            with ``options.shards`` > 1 the maps are ``maps/<grid>/shard_KK.npz``).
        options: :class:`RayOptions`.
        overwrite: replace earlier results in the folders (else a folder with results is
            refused, :func:`~dynmap.pipeline.outdir.check_output_folder`).
        init_options: passed to ``ray.init`` when Ray is started here.

    Returns:
        the metrics dict of each run, in order.
    """
    opts = options or RayOptions()
    built = []
    for i, (cfg, out) in enumerate(jobs):
        out = Path(out)
        if RunState.exists(out / "checkpoint") and not overwrite:
            raise FileExistsError(f"{out} holds an unfinished single-process run; finish it "
                                  "with --resume (without --ray), or use another --out")
        check_output_folder(out, MAP_RUN_OUTPUTS, overwrite=overwrite)
        built.append(_make_job(i, cfg, out, opts))
    for job in built:
        save_config(job.out / "config.yaml", job.cfg)
    with ray_session(opts.address, opts.workers, **init_options) as ray:
        for job in built:
            if job.sequential_cfg is not None:
                job.sequential_ref = ray.remote(run_sequential).options(
                    num_cpus=opts.cpus_per_worker, max_retries=opts.max_retries
                ).remote(job.sequential_cfg, tuple(job.positions), needs_network(job.cfg),
                         str(job.out))
        _reduce(built, opts, progress)
        return [_finish_job(job, opts) for job in built]


def run_maps_ray(cfg: MapRunConfig, out: str | Path, address: str | None = None,
                 workers: int = 2, chunk_size: int | None = None, shards: int = 1, *,
                 progress: bool = True, options: RayOptions | None = None,
                 **kwargs: Any) -> dict[str, Any]:
    """:func:`~dynmap.pipeline.mapping.run_maps` on Ray: the same maps (up to float32
    rounding of α for fractional p), the same files in ``out`` and the same metrics dict,
    plus ``metrics["ray"]`` (workers, chunks, wall time, worker memory).

    Args:
        address: Ray cluster address; None starts a local Ray with ``workers`` CPUs (or uses
            the Ray this process initialised).
        workers: chunk tasks in flight at once.
        chunk_size: scans per task (default :func:`default_chunk_size`).
        shards: > 1 splits the maps by block over that many reducers, each writing
            ``maps/<grid>/shard_KK.npz`` (see :func:`load_sharded_map`); the static map's
            PLY/PCD is streamed from the shards.
        options: full :class:`RayOptions` (overrides address/workers/chunk_size/shards).
        kwargs: passed to :func:`run_sequences_ray`.
    """
    opts = options or RayOptions(address=address, workers=workers, chunk_size=chunk_size,
                                 shards=shards)
    return run_sequences_ray([(cfg, out)], opts, progress=progress, **kwargs)[0]


def run_pipeline_ray(cfg: MapRunConfig, out: str | Path, options: RayOptions | None = None,
                     progress: bool = True, title: str | None = None,
                     intro: list[str] | None = None, overwrite: bool = False
                     ) -> dict[str, Any]:
    """:func:`~dynmap.pipeline.run.run_pipeline` on Ray: the maps, then the report."""
    from dynmap.pipeline.run import write_run_report

    out = Path(out)
    opts = options or RayOptions()
    metrics = run_maps_ray(cfg, out, options=opts, progress=progress, overwrite=overwrite)
    write_run_report(out, metrics, cfg, title or f"dynmap run: {cfg.data}", intro or [
        f"`dynmap run` on `{cfg.data}` ({cfg.format}) with the `{cfg.model}` model and the "
        f"`{cfg.describe_preset()}` map preset, on Ray ({opts.workers} workers, "
        f"{metrics['ray']['chunks']} chunks, {opts.shards} shard(s))."])
    return metrics
