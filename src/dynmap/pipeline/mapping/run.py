"""The steps of a mapping run, and the single-process engine that runs them.

One way through for a scan, whichever engine runs it (:class:`ScanStep`):

    reader → Frame → Predictor (or given p) → MappedScan → MapMethod / grids → RunState

:func:`run_maps` streams the selected scans through those steps in one process (inserting
scan k into the maps in a second thread while the network works on scan k+1, in order, so
the maps are those of a sequential run), checkpoints the :class:`RunState` every
``checkpoint_every`` scans (``resume`` goes on from the last one; the peers, whose state
cannot be saved, are fed the finished scans again), and hands the finished state to
:func:`~dynmap.pipeline.mapping.results.write_results`. The Ray engine
(:mod:`dynmap.pipeline.distributed`) runs the same steps on chunks of scans.
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.config import save_config
from dynmap.errors import DataError
from dynmap.io.frame import Frame
from dynmap.model.predictor import Predictor, ScanResult
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.inputs import (
    RunInputs,
    frame_truth,
    open_inputs,
    probability_file,
    selected_positions,
)
from dynmap.pipeline.mapping.methods import MappedScan, MethodSet, build_methods
from dynmap.pipeline.mapping.results import GridStore, write_results
from dynmap.pipeline.mapping.state import RunState, insert_threads
from dynmap.pipeline.outdir import MAP_RUN_OUTPUTS, check_output_folder
from dynmap.pipeline.predict import MissingInputs
from dynmap.pipeline.progress import progress_bar
from dynmap.projection import project_scan
from dynmap.timing import timed

__all__ = ["ScanStep", "figure_positions", "run_maps"]

log = logging.getLogger(__name__)


def figure_positions(cfg: MapRunConfig, n: int) -> frozenset[int]:
    """Indices (among ``n`` selected scans) of the scans that get a Fig. 1 picture:
    ``cfg.figure_scans`` of them, evenly spread, the last scan among them."""
    every = max(1, n // max(cfg.figure_scans, 1)) if cfg.figure_scans else 0
    if not every:
        return frozenset()
    return frozenset([k for k in range(n) if k % every == every // 2 or k == n - 1]
                     [:cfg.figure_scans])


class ScanStep:
    """The per-scan steps of a run, shared by every engine.

    Args:
        cfg: the run's settings.
        methods: its methods (all of them, or the part an engine runs here).
        inputs: its opened inputs.
        out: the results folder (per-scan files: probabilities, exports, Fig. 1 pictures).
        labels: read each frame's ground truth (off where nothing is scored).
    """

    def __init__(self, cfg: MapRunConfig, methods: MethodSet, inputs: RunInputs,
                 out: Path, labels: bool = True) -> None:
        self.cfg, self.methods, self.inputs, self.out = cfg, methods, inputs, Path(out)
        self.labels = labels
        self.grids = methods.grids()
        self.predictor = inputs.predictor if methods.needs_p else None
        self.missing = MissingInputs(self.predictor) if self.predictor is not None else None

    # -- the steps

    def read(self, state: RunState, position: int) -> Frame:
        with state.timer("read"):
            return self.inputs.reader[position]

    def prepare(self, state: RunState, frame: Frame) -> MappedScan:
        """Probabilities (network, files, or none), range image, normals and no-return
        beams of one frame, so that insertion only inserts."""
        p_file = None
        if self.cfg.probabilities and self.methods.needs_p:
            p_file = probability_file(Path(self.cfg.probabilities), frame)
        t = time.perf_counter()
        if self.predictor is not None and p_file is None:
            self.missing.check(frame)
            ring = self.inputs.beams.rings(frame)
            t_ring = time.perf_counter() - t
            result = self.predictor.predict(frame.points, frame.intensity, ring,
                                            timer=state.timer)
            state.timer.add_to_last("projection", t_ring)  # beams are part of the projection
            self.methods.charge(state.method_seconds, time.perf_counter() - t, needs_p=True)
        else:
            result = self.project(frame, state)
            self.methods.charge(state.method_seconds, time.perf_counter() - t)
            if p_file is not None:
                result.p = p_file
        t = time.perf_counter()
        with state.timer("normals"):
            result.add_geometry(self.cfg.no_return_beams)
        self.methods.charge(state.method_seconds, time.perf_counter() - t)
        truth = frame_truth(frame) if self.labels else {}
        # the ground truth's world points, here in the network's thread, off the insertion's
        world = frame.world_points() if truth and frame.pose is not None else None
        return MappedScan(frame, result, truth, world)

    def project(self, frame: Frame, state: RunState | None = None) -> ScanResult:
        """The frame's range image without the network (p = 0)."""
        with timed(None if state is None else state.timer, "projection"):
            ring = self.inputs.beams.rings(frame)
            image = project_scan(frame.points, frame.intensity, self.inputs.sensor, ring=ring)
        return ScanResult(np.zeros(frame.num_points, np.float32), image)

    def insert(self, state: RunState, scan: MappedScan) -> None:
        """Insert one scan into every grid and every sequential method, and count it."""
        frame = scan.frame
        if frame.pose is None:
            raise DataError(frame.source, "scan has no pose; mapping needs poses (give a "
                                          "poses file, or use --poses kiss-icp)")
        result = scan.result
        for name, (_, owner) in self.grids.items():
            p = owner.probabilities(scan)
            t = time.perf_counter()
            with state.timer(f"insert {name}"):
                state.grids[name].insert_scan(frame.points, frame.pose, p, result.no_return,
                                              result.normals)
            dt = time.perf_counter() - t
            for key in self.methods.sharing(name):
                state.method_seconds[key] += dt
        for method in self.methods.sequential:
            t = time.perf_counter()
            method.insert(scan)
            state.method_seconds[method.key] += time.perf_counter() - t
        state.add(scan, score_p=self.methods.needs_p)

    def replay(self, frame: Frame) -> None:
        """Feed a finished frame to the sequential methods only (resuming: their state is
        not in the checkpoint)."""
        if not self.methods.sequential:
            return
        result = self.project(frame)
        result.add_geometry(self.cfg.no_return_beams)
        scan = MappedScan(frame, result)
        for method in self.methods.sequential:
            method.insert(scan)

    def write_scan_outputs(self, scan: MappedScan) -> None:
        """The scan's own files: float16 probabilities (``save_probabilities``) and the
        ``--export`` labels / PCD files (network probabilities only)."""
        frame, result = scan.frame, scan.result
        if result.p_image is None:
            return
        if self.cfg.save_probabilities:
            from dynmap.pipeline.predict import save_npy, to_file_order

            save_npy(self.out / "probabilities" / f"{frame.frame_id}.npy",
                     to_file_order(result.p, frame).astype(np.float16))
        if "labels" in self.cfg.exports:
            from dynmap.io.export import write_probability_labels

            write_probability_labels(self.out / "labels" / f"{frame.frame_id}.label",
                                     result.p, kept_mask=frame.kept_mask,
                                     instances=frame.instances)
        if "pcd" in self.cfg.exports:
            from dynmap.io.export import write_probability_pcd

            write_probability_pcd(self.out / "pcd" / f"{frame.frame_id}.pcd", frame.points,
                                  result.p, frame.intensity, pose=frame.pose)

    def figure(self, state: RunState, k: int, scan: MappedScan, later=None) -> None:
        """The Fig. 1 picture of scan ``k`` (range image above, p below); ``later(k, fn,
        *args, **kwargs)``: draw it then instead of now (:class:`_Pictures`)."""
        from dynmap.viz.range_image import save_range_and_probability_png

        frame, result = scan.frame, scan.result
        if result.p_image is None:
            return
        rel = f"pictures/fig1_{frame.frame_id}.png"
        (self.out / "pictures").mkdir(parents=True, exist_ok=True)
        (later or _now)(k, save_range_and_probability_png, self.out / rel, result.image.range,
                        result.p_image, result.image.valid, title=f"scan {frame.frame_id}:")
        state.figures.append((k, {"path": rel, "frame": frame.frame_id}))

    def map_scan(self, state: RunState, k: int, position: int, figures: frozenset[int],
                 insert=None, later=None) -> MappedScan:
        """Every step for scan ``k`` (reader index ``position``); ``insert`` replaces
        :meth:`insert` (an overlapping inserter), ``later`` draws the picture elsewhere
        (:meth:`figure`)."""
        scan = self.prepare(state, self.read(state, position))
        (insert or self.insert)(state, scan)
        self.write_scan_outputs(scan)
        if k in figures:
            self.figure(state, k, scan, later)
        return scan


def _now(k: int, fn, *args, **kwargs) -> None:
    fn(*args, **kwargs)


class _Pictures:
    """Fig. 1 pictures drawn off the scan loop: matplotlib holds the GIL for most of the few
    hundred ms a picture takes, which would stall both threads of the loop. The pictures of
    the scans a checkpoint covers are drawn just before it (in the insertion thread, so a
    checkpoint never lists a picture that is not there), the others after the last scan."""

    def __init__(self) -> None:
        self.pending: list[tuple[int, Any, tuple, dict]] = []
        self.lock = threading.Lock()

    def later(self, k: int, fn, *args, **kwargs) -> None:
        with self.lock:
            self.pending.append((k, fn, args, kwargs))

    def draw(self, before: int | None = None) -> None:
        """Draw the pictures of scans before ``before`` (None: all)."""
        now, keep = [], []
        with self.lock:
            for task in self.pending:
                (now if before is None or task[0] < before else keep).append(task)
            self.pending = keep
        for _, fn, args, kwargs in now:
            fn(*args, **kwargs)


def _lower_priority() -> None:
    """Give the calling thread a lower CPU priority (Linux: a thread is a task with its own
    nice value), so that background work takes the cores the scan loop leaves idle."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):  # not Linux, or not allowed: same priority
        pass


class _Inserter:
    """Runs :meth:`ScanStep.insert` for each scan, in order, in one worker thread (the numba
    kernels release the GIL, as does ONNX Runtime), so inserting scan k overlaps the
    network's work on scan k+1; or inline when ``overlap`` is off. At most two scans wait.
    Checkpoints run there too, between the scans they follow and the next."""

    def __init__(self, step: ScanStep, overlap: bool) -> None:
        self.step = step
        self.pending: list[Future] = []
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dynmap-insert") \
            if overlap else None

    def __enter__(self) -> _Inserter:
        return self

    def insert(self, state: RunState, scan: MappedScan) -> None:
        self.run(self.step.insert, state, scan)

    def run(self, fn, *args) -> None:
        """``fn(*args)`` in the worker after everything queued before (inline without)."""
        if self.pool is None:
            fn(*args)
            return
        self.pending.append(self.pool.submit(fn, *args))
        while len(self.pending) > 2:
            self.pending.pop(0).result()  # re-raises an error of the worker

    def drain(self) -> None:
        while self.pending:
            self.pending.pop(0).result()

    def __exit__(self, *exc) -> None:
        try:
            if exc[0] is None:
                self.drain()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True, cancel_futures=True)


class _CheckpointWriter:
    """Checkpoint files written in a thread of their own: the insertion thread only copies
    out what changed (:meth:`RunState.snapshot`, tens of ms) and goes on while the files are
    written (disk time, hundreds of ms). At most one write waits; an error of a write is
    raised by the next checkpoint or at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dynmap-ckpt",
                                       initializer=_lower_priority)
        self.pending: Future | None = None  # the last checkpoint write

    def checkpoint(self, state: RunState, next_position: int, cfg: MapRunConfig,
                   pictures: _Pictures | None = None) -> None:
        """In the insertion thread, after the scan before ``next_position`` (the pictures of
        the scans it covers drawn first)."""
        if pictures is not None:
            pictures.draw(before=next_position)
        self.wait()  # re-raises an error of the previous write
        with state.timer("checkpoint"):
            snap = state.snapshot(next_position, cfg)
        self.pending = self.pool.submit(self._write, state, snap)

    def _write(self, state: RunState, snap) -> None:
        with state.timer("checkpoint write"):
            snap.write(self.folder)

    def wait(self) -> None:
        """The last write done (its error raised)."""
        if self.pending is not None:
            pending, self.pending = self.pending, None
            pending.result()

    def __enter__(self) -> _CheckpointWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        """Waits for the last write (so a run stopped by an error or Ctrl-C keeps its last
        checkpoint whole); its own error is raised unless another one is on its way."""
        try:
            self.wait()
        except Exception:
            if exc_type is None:
                raise
            log.warning("the last checkpoint could not be written", exc_info=True)
        finally:
            self.pool.shutdown(wait=True)


def run_maps(cfg: MapRunConfig, out: str | Path, resume: bool = False, progress: bool = True,
             reader: Any = None, predictor: Predictor | None = None,
             overwrite: bool = False) -> dict[str, Any]:
    """Build the maps of ``cfg.methods`` over ``cfg.data`` in this process and write the
    results to ``out``.

    Writes ``config.yaml``, ``metrics.json``, ``comparison.md``/``.csv``, ``maps/<grid>.npz``,
    ``static_map.ply``/``.pcd`` (the first method's), per-scan probabilities if asked, and
    pictures (``pictures/``). Returns the metrics (:meth:`RunResults.metrics`).

    Args:
        resume: continue from ``out/checkpoint`` (same settings required).
        reader, predictor: already opened ones to use.
        overwrite: replace the results of an earlier run in ``out`` (without it, and
            without ``resume``, a folder with results is refused).

    Raises:
        DataError: ``out`` cannot take the results (:func:`check_output_folder`), nothing to
            resume, bad data. FileExistsError: ``out`` holds an unfinished run.
    """
    out = Path(out)
    ckpt = out / "checkpoint"
    if resume and not RunState.exists(ckpt):
        raise DataError(out, "nothing to resume: no checkpoint here (the run finished, or "
                             "stopped before its first checkpoint); start it again without "
                             "--resume")
    if not resume and not overwrite and RunState.exists(ckpt):
        raise FileExistsError(f"{out} holds an unfinished run; use --resume (or --overwrite "
                              "to start again), or another --out")
    check_output_folder(out, MAP_RUN_OUTPUTS, overwrite=overwrite, resume=resume)
    threads = cfg.threads
    if threads is None and cfg.overlap:
        from dynmap.resources import available_cores

        # the insertion threads keep their cores, the network takes the others
        threads = max(1, available_cores() - insert_threads(cfg))
    inputs = open_inputs(cfg, out, threads=threads, reader=reader, predictor=predictor)
    methods = build_methods(cfg)
    for name, why in methods.skipped.items():
        log.warning("skipping %s: %s", name, why)
    step = ScanStep(cfg, methods, inputs, out)
    positions = selected_positions(cfg, len(inputs.reader))
    if not positions:
        raise DataError(inputs.reader.root, "no scans selected")
    start = 0
    state = RunState.new(cfg, methods)
    if resume:
        state, start = RunState.load(ckpt, cfg, methods)
        for pos in positions[:start]:
            step.replay(inputs.reader[pos])
        log.info("resuming at scan %d of %d", start, len(positions))
    save_config(out / "config.yaml", cfg)
    figures = figure_positions(cfg, len(positions))
    wall = time.perf_counter()
    pictures = _Pictures()
    with _CheckpointWriter(ckpt) as writer, _Inserter(step, cfg.overlap) as inserter, \
            progress_bar(progress, "[bold]mapping", "{task.fields[rate]}") as bar:
        task = bar.add_task("map", total=len(positions), completed=start, rate="")
        for k in range(start, len(positions)):
            step.map_scan(state, k, positions[k], figures, inserter.insert, pictures.later)
            if (k + 1) % cfg.checkpoint_every == 0 and k + 1 < len(positions):
                # in the insertion thread, after scan k: the network goes on meanwhile
                inserter.run(writer.checkpoint, state, k + 1, cfg, pictures)
            rate = (k + 1 - start) / max(time.perf_counter() - wall, 1e-9)
            bar.update(task, advance=1, rate=f"{rate:.1f} scans/s")
        inserter.drain()
        writer.wait()
    stream = (len(positions) - start) / max(time.perf_counter() - wall, 1e-9)
    pictures.draw()

    def frames_again():
        return (inputs.reader[pos] for pos in positions)

    outcomes = methods.outcomes(state.grids, state.method_seconds, frames_again)
    results = write_results(out, cfg, methods, state, outcomes, GridStore(state.grids),
                            len(positions), frames_again, stream_scans_per_second=stream,
                            model=inputs.model, notices=inputs.notices)
    shutil.rmtree(ckpt, ignore_errors=True)
    return results.metrics()
