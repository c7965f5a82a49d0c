"""A mapping run's results: one typed record (:class:`RunResults`, the schema of
``metrics.json``), the one place maps are scored (:func:`score_outcomes`), and the one step
that writes a run's files (:func:`write_results`): ``maps/``, ``static_map.ply``/``.pcd``,
the Dynamic Map Benchmark export, the pictures, ``comparison.md``/``.csv`` and
``metrics.json``, each once.

The engines hand :func:`write_results` the finished :class:`~dynmap.pipeline.mapping.state.
RunState` and every method's :class:`~dynmap.pipeline.mapping.methods.MethodOutcome`; where
the maps are (whole grids in this process, or shard files written by Ray tasks) is a
:class:`MapStore`.
"""

from __future__ import annotations

import json
import logging
import math
import resource
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_serializer

from dynmap.evaluation.map_metrics import MapScores
from dynmap.io.atomic import atomic_write_text
from dynmap.io.frame import Frame
from dynmap.mapping.cells import GridCells
from dynmap.mapping.grid import CountingGrid
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.methods import MethodOutcome, MethodSet, method_label
from dynmap.pipeline.mapping.state import RunState

__all__ = ["GridStore", "MapStore", "MethodMetrics", "RunResults", "score_outcomes",
           "write_results"]

log = logging.getLogger(__name__)

#: the cell and point figures of a map, as in :class:`~dynmap.evaluation.map_metrics.MapScores`
FIGURES = ("dynamic_cells_removed", "static_cells_kept", "SA", "DA", "AA", "HA")
#: the stages of the online pipeline whose per-scan sum is the pipeline's time
PIPELINE_STAGES = ("read", "projection", "inference", "back-projection", "normals",
                   "insert dynmap")


class _Record(BaseModel):
    """A results record: unknown keys are errors; fields listed in ``_omit`` are left out
    of the JSON while None (so ``metrics.json`` holds only what the run measured)."""

    model_config = ConfigDict(extra="forbid")
    _omit: frozenset[str] = frozenset()

    @model_serializer(mode="wrap")
    def _without_unset(self, handler):
        data = handler(self)
        return {k: v for k, v in data.items() if not (v is None and k in self._omit)}


class MethodMetrics(_Record):
    """One method's figures (percent; NaN where a denominator is empty), time and memory."""

    _omit = frozenset({*MapScores.__dataclass_fields__, "iterations", "converged"})

    dynamic_cells_removed: float | None = None
    static_cells_kept: float | None = None
    n_dynamic_cells: int | None = None
    n_static_cells: int | None = None
    n_mixed_cells: int | None = None
    SA: float | None = None
    DA: float | None = None
    AA: float | None = None
    HA: float | None = None
    n_static_points: int | None = None
    n_dynamic_points: int | None = None
    seconds_per_scan: float = Field(description="The method's own work per scan [s].")
    map_MB: float = Field(description="Map memory [MB] (NaN: not reported).")
    note: str = ""
    iterations: int | None = None
    converged: bool | None = None


class StageStats(_Record):
    count: int
    median_ms: float
    p95_ms: float
    mean_ms: float
    total_s: float


class PipelineRate(_Record):
    median: float | None = None
    p95: float | None = None


class ExportInfo(_Record):
    _omit = frozenset({"path", "points", "skipped"})

    path: str | None = None
    points: int | None = None
    skipped: str | None = None


class FigureInfo(_Record):
    path: str
    frame: str


class NetworkIoU(_Record):
    iou_static: float
    iou_dynamic: float
    iou_mean: float
    tn: int
    fp: int
    fn: int
    tp: int


class RunResults(_Record):
    """Everything a mapping run reports; written as ``metrics.json``.

    The main method's figures are repeated at the top level (absent without labels);
    ``stream_scans_per_second`` only where one process streamed the scans, ``sharded_maps``
    and ``ray`` only for runs on Ray.
    """

    _omit = frozenset({*FIGURES, "stream_scans_per_second", "sharded_maps", "ray"})

    scans: int
    labelled_scans: int
    dropped_points: int
    main_method: str | None
    network_iou: NetworkIoU | None
    methods: dict[str, MethodMetrics]
    skipped: dict[str, str]
    timing_ms: dict[str, StageStats]
    pipeline_ms_per_scan: PipelineRate
    peak_rss_MB: float
    exports: dict[str, ExportInfo]
    pictures: dict[str, str]
    figures: list[FigureInfo]
    dynamic_cells_removed: float | None = None
    static_cells_kept: float | None = None
    SA: float | None = None
    DA: float | None = None
    AA: float | None = None
    HA: float | None = None
    stream_scans_per_second: float | None = None
    sharded_maps: dict[str, str] | None = None
    ray: dict[str, Any] | None = None

    def metrics(self) -> dict[str, Any]:
        """The plain dict of ``metrics.json`` (what the run functions return)."""
        return self.model_dump()

    def write(self, out: Path) -> None:
        """``metrics.json``, ``comparison.md`` and ``comparison.csv`` in ``out``."""
        table = self.comparison_table()
        atomic_write_text(out / "comparison.md", table.markdown())
        atomic_write_text(out / "comparison.csv", "\n".join(
            [",".join(table.columns)] + [",".join("" if c is None else str(c) for c in r)
                                         for r in table.rows]) + "\n")
        atomic_write_text(out / "metrics.json", json.dumps(self.metrics(), indent=2))

    @classmethod
    def read(cls, out_or_file: str | Path) -> RunResults:
        """The results of a finished run (its folder or its ``metrics.json``)."""
        path = Path(out_or_file)
        if path.is_dir():
            path = path / "metrics.json"
        return cls.model_validate(json.loads(path.read_text()))

    def comparison_rows(self) -> list[dict[str, Any]]:
        """One row per method: figures in percent, ms per scan, map memory (1 decimal)."""
        rows = []
        for key, m in self.methods.items():
            rows.append({"method": method_label(key), "key": key,
                         **{f: _fmt(getattr(m, f)) for f in FIGURES},
                         "ms_per_scan": _fmt(1e3 * m.seconds_per_scan),
                         "map_MB": _fmt(m.map_MB), "note": m.note})
        return rows

    def comparison_table(self):
        from dynmap.pipeline.report import Table

        cols = ["method", "dynamic cells removed %", "static cells kept %", "SA %", "DA %",
                "AA %", "HA %", "ms / scan", "map MB"]
        keys = ["method", *FIGURES, "ms_per_scan", "map_MB"]
        return Table(cols, [[r[k] for k in keys] for r in self.comparison_rows()],
                     formats={c: "{:.1f}" for c in cols[1:]})


def _fmt(x: float | None, digits: int = 1) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(x, digits)


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MB]."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- scoring


def score_outcomes(state: RunState, outcomes: dict[str, MethodOutcome],
                   mixed: str) -> dict[str, MapScores | None]:
    """Every method's figures against the run's ground truth (None without labels): the one
    place maps are scored, whatever built them."""
    if not state.labelled_scans:
        return {k: None for k in outcomes}
    gt = state.gt.ground_truth(mixed)
    return {k: state.gt.evaluate(o.static.keys, gt=gt) for k, o in outcomes.items()}


def _method_metrics(outcome: MethodOutcome, scores: MapScores | None, scans: int
                    ) -> MethodMetrics:
    return MethodMetrics(**(scores.as_dict() if scores is not None else {}),
                         seconds_per_scan=outcome.seconds / max(scans, 1),
                         map_MB=outcome.memory_bytes / 1e6, note=outcome.note,
                         **outcome.extra)


# ----------------------------------------------------------------------------- maps


class MapStore:
    """Where a run's finished maps are, and how they become files."""

    def save_maps(self, out: Path) -> dict[str, str] | None:
        """Write (or index) ``maps/``; returns ``sharded_maps`` (None: whole maps)."""
        raise NotImplementedError

    def export_static_map(self, path: Path, name: str) -> int:
        """Write grid ``name``'s static map as ``.ply``/``.pcd``; the number of points."""
        raise NotImplementedError

    def mean_probability(self, name: str) -> GridCells | None:
        """Every observed cell of grid ``name`` with its tracked p (None: not available)."""
        return None

    def grid(self, name: str) -> CountingGrid | None:
        """The whole grid ``name`` in this process (None: it is not)."""
        return None


class GridStore(MapStore):
    """Whole grids in this process (``maps/<name>.npz``)."""

    def __init__(self, grids: dict[str, CountingGrid]) -> None:
        self.grids = grids

    def save_maps(self, out: Path) -> None:
        from dynmap.io.mapfiles import save_map

        (out / "maps").mkdir(parents=True, exist_ok=True)
        for name, grid in self.grids.items():
            save_map(out / "maps" / f"{name}.npz", grid)
        return None

    def export_static_map(self, path: Path, name: str) -> int:
        from dynmap.io.mapfiles import export_static_map

        return export_static_map(path, self.grids[name])

    def mean_probability(self, name: str) -> GridCells | None:
        grid = self.grids[name]
        if not grid.config.track_probability:
            return None
        return grid.to_cells(ends_only=True)

    def grid(self, name: str) -> CountingGrid | None:
        return self.grids.get(name)


# ----------------------------------------------------------------------------- writing


def write_results(out: Path, cfg: MapRunConfig, methods: MethodSet, state: RunState,
                  outcomes: dict[str, MethodOutcome], store: MapStore, scans: int,
                  frames_again: Callable[[], Iterable[Frame]], *,
                  stream_scans_per_second: float | None = None,
                  ray: dict[str, Any] | None = None) -> RunResults:
    """Score every outcome and write every file of a finished run (module docstring).

    Args:
        scans: the number of scans the run selected.
        frames_again: the selected frames once more (the Dynamic Map Benchmark export).
        stream_scans_per_second, ray: recorded as they are.
    """
    scores = score_outcomes(state, outcomes, cfg.mixed_cells)
    main = methods.main()
    main_grid = methods.methods[main].map_grid if main is not None else None
    sharded = store.save_maps(out)
    exports: dict[str, ExportInfo] = {}
    if main_grid is not None:
        for suffix in (".ply", ".pcd"):
            path = out / f"static_map{suffix}"
            exports[suffix[1:]] = ExportInfo(path=path.name,
                                             points=store.export_static_map(path, main_grid))
    if "dmb" in cfg.exports and main is not None:
        exports["dmb"] = export_dmb(out, methods, state, outcomes, main, store, frames_again)
    pictures = map_pictures(out, cfg, state, outcomes, main, main_grid, store)
    per_scan = state.timer.per_scan_total([s for s in PIPELINE_STAGES
                                           if s in state.timer.samples])
    main_scores = scores.get(main) if main is not None else None
    results = RunResults(
        scans=scans, labelled_scans=state.labelled_scans, dropped_points=state.dropped_points,
        main_method=main,
        network_iou=state.iou.as_dict() if state.iou.confusion.sum() else None,
        methods={k: _method_metrics(o, scores[k], state.scans) for k, o in outcomes.items()},
        skipped=methods.skipped, timing_ms=state.timer.summary(),
        pipeline_ms_per_scan=PipelineRate(
            median=float(np.median(per_scan) * 1e3) if len(per_scan) else None,
            p95=float(np.percentile(per_scan, 95) * 1e3) if len(per_scan) else None),
        peak_rss_MB=peak_rss_mb(), exports=exports, pictures=pictures,
        figures=[FigureInfo(**f) for _, f in sorted(state.figures, key=lambda kf: kf[0])],
        **({f: getattr(main_scores, f) for f in FIGURES} if main_scores is not None else {}),
        stream_scans_per_second=stream_scans_per_second, sharded_maps=sharded, ray=ray)
    results.write(out)
    return results


def export_dmb(out: Path, methods: MethodSet, state: RunState,
               outcomes: dict[str, MethodOutcome], main: str, store: MapStore,
               frames_again: Callable[[], Iterable[Frame]]) -> ExportInfo:
    """The scan points the main method's static map keeps, world frame, as the Dynamic Map
    Benchmark's ``dynmap_output.pcd`` (its evaluator matches them to ``gt_cloud.pcd``)."""
    from dynmap.io.export import write_dmb_output

    method = methods.methods[main]
    if method.map_grid is not None and store.grid(method.map_grid) is None:
        log.warning("the dmb export needs the whole map in one process: not written with "
                    "shards > 1")
        return ExportInfo(skipped="not available with shards > 1")
    kept = [method.kept_points(state.grids, outcomes[main], frame) for frame in frames_again()]
    points = np.concatenate(kept) if kept else np.zeros((0, 3))
    path = write_dmb_output(out, points, "dynmap")
    return ExportInfo(path=path.name, points=int(len(points)))


def map_pictures(out: Path, cfg: MapRunConfig, state: RunState,
                 outcomes: dict[str, MethodOutcome], main: str | None, main_grid: str | None,
                 store: MapStore) -> dict[str, str]:
    """The static map from above, the mean-probability map (paper Fig. 4, where tracked)
    and the dynamic cells each map removed (Fig. 5, with labels)."""
    from dynmap.viz.maps import (
        plot_dynamic_removal,
        plot_mean_probability_top_view,
        plot_static_map_top_view,
    )

    pics: dict[str, str] = {}
    (out / "pictures").mkdir(parents=True, exist_ok=True)
    v = cfg.mapping.voxel_size
    if main is not None:
        rel = "pictures/static_map_top.png"
        plot_static_map_top_view(outcomes[main].static, v, out / rel,
                                 title=f"static map ({method_label(main)})")
        pics["static_map"] = rel
        cells = store.mean_probability(main_grid)
        if cells is not None:
            rel = "pictures/fig4_mean_probability.png"
            plot_mean_probability_top_view(cells.keys, cells.mean_probability, v,
                                           cells.end_count, out / rel)
            pics["mean_probability"] = rel
    if state.labelled_scans:
        gt = state.gt.ground_truth(cfg.mixed_cells)
        rel = "pictures/fig5_dynamic_removal.png"
        plot_dynamic_removal(gt, {method_label(k): o.static.keys for k, o in outcomes.items()},
                             out / rel)
        pics["dynamic_removal"] = rel
    return pics
