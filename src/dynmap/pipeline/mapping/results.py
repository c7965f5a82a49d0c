"""A mapping run's results: one typed record (:class:`RunResults`, the schema of
``metrics.json``), the one place maps are scored (:func:`score_outcomes`), and the one step
that writes a run's files (:func:`write_results`): ``maps/``, ``static_map.ply``/``.pcd``,
the Dynamic Map Benchmark export, the pictures, ``comparison.md``/``.csv`` and
``metrics.json``, each once.

Every map is scored under each objective the labels allow (``movable``: the paper's, parked
cars are dynamic; ``moving``: the Dynamic Map Benchmark's, only what moved) and by two
rules: the **cell rule** (a point is kept when its cell is static; with the paper's cell
figures) and the benchmark's **point rule** (kept when an output point lies within
``point_threshold``, 0.05 m; :mod:`~dynmap.pipeline.mapping.benchmark`). ``metrics.json``
holds all of them under ``methods.<key>.objectives.<objective>.cell_rule`` /
``.point_rule``; the flat figures of a method (and of the run's main method at the top)
are the movable objective by the cell rule, as before.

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

from dynmap.classes import OBJECTIVES
from dynmap.evaluation.benchmark import PointRuleScores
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


class CellRuleMetrics(_Record):
    """One objective by the cell rule: the paper's cell figures and SA/DA/AA/HA of the points
    whose cells the map keeps (percent; None where a denominator is empty)."""

    rule: str = "cell"
    dynamic_cells_removed: float | None = None
    static_cells_kept: float | None = None
    n_dynamic_cells: int
    n_static_cells: int
    n_mixed_cells: int
    SA: float | None = None
    DA: float | None = None
    AA: float | None = None
    HA: float | None = None
    n_static_points: int
    n_dynamic_points: int


class PointRuleMetrics(_Record):
    """One objective by the Dynamic Map Benchmark's point rule (percent)."""

    rule: str = "point"
    threshold_m: float
    ground_truth: str = Field(description="gt_cloud.pcd (the benchmark sequence's, every "
                              "point of it) or scans (the run's labelled scan points).")
    SA: float | None = None
    DA: float | None = None
    AA: float | None = None
    HA: float | None = None
    n_static_points: int
    n_dynamic_points: int
    output_points: int


class ObjectiveMetrics(_Record):
    """A map under one objective, by each rule that could be applied."""

    _omit = frozenset({"cell_rule", "point_rule"})

    cell_rule: CellRuleMetrics | None = None
    point_rule: PointRuleMetrics | None = None


class MethodMetrics(_Record):
    """One method's figures (percent; NaN where a denominator is empty), time and memory.
    The flat figures are the movable objective by the cell rule; ``objectives`` has every
    objective by both rules."""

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
    objectives: dict[str, ObjectiveMetrics] = Field(default_factory=dict)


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


class DmbOutputs(_Record):
    """The ``--export dmb`` files: one ``<name>_output.pcd`` per method in ``folder``."""

    folder: str
    files: dict[str, ExportInfo]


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

    _omit = frozenset({*FIGURES, "stream_scans_per_second", "sharded_maps", "ray",
                       "dmb_outputs", "model"})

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
    dmb_outputs: DmbOutputs | None = None
    model: str | None = Field(None, description="The network that gave p (after the "
                              "automatic choice for inputs without intensity).")
    notices: list[str] = Field(default_factory=list, description="What the run chose for "
                               "the user or could not do (read before the figures).")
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
                     formats={c: "{:.1f}" for c in cols[1:]},
                     caption="Movable objective (parked cars are dynamic), cell rule.")

    def objective_tables(self) -> list:
        """Per rule (the benchmark's point rule, then the cell rule) and per objective
        (movable, moving) a table of every method's SA/DA/AA/HA: the figures of
        ``objectives`` where any method has them, in that order."""
        from dynmap.pipeline.report import Table

        tables = []
        for rule, name in (("point_rule", "the benchmark's point rule"),
                           ("cell_rule", "the cell rule")):
            for objective in OBJECTIVES:
                rows, extra = [], ""
                for key, m in self.methods.items():
                    scores = getattr(m.objectives.get(objective, ObjectiveMetrics()), rule)
                    if scores is None:
                        continue
                    rows.append([method_label(key),
                                 *[_fmt(getattr(scores, f)) for f in ("SA", "DA", "AA", "HA")]])
                    if rule == "point_rule":
                        extra = (f" {scores.threshold_m:g} m, ground truth: "
                                 f"{scores.ground_truth}.")
                    else:
                        extra = (f" {scores.n_static_points} static, {scores.n_dynamic_points}"
                                 " dynamic points.")
                if rows:
                    cols = ["method", "SA %", "DA %", "AA %", "HA %"]
                    tables.append(Table(cols, rows, formats={c: "{:.1f}" for c in cols[1:]},
                                        caption=f"{OBJECTIVE_TITLES[objective]}, {name}."
                                        + extra))
        return tables


#: how the report names the objectives
OBJECTIVE_TITLES = {"movable": "Movable objective (the paper: parked cars leave the map)",
                    "moving": "Moving objective (the benchmark: only what moved leaves)"}


def _fmt(x: float | None, digits: int = 1) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(x, digits)


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MB]."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- scoring


def score_outcomes(state: RunState, outcomes: dict[str, MethodOutcome],
                   mixed: str) -> dict[str, dict[str, MapScores]]:
    """Every method's figures by the cell rule against the run's ground truth, per objective
    that has labels (method key → objective → scores; empty without labels): the one place
    maps are scored by their cells, whatever built them."""
    scores: dict[str, dict[str, MapScores]] = {k: {} for k in outcomes}
    for objective, counts in state.gt.items():
        if not state.labelled(objective):
            continue
        for k, o in outcomes.items():  # looked up in the table: no sorted copies
            scores[k][objective] = counts.evaluate(o.static.keys, mixed)
    return scores


def _method_metrics(outcome: MethodOutcome, scores: dict[str, MapScores],
                    points: dict[str, tuple[PointRuleScores, str]], scans: int
                    ) -> MethodMetrics:
    objectives = {}
    for obj in OBJECTIVES:
        cell = scores.get(obj)
        point = points.get(obj)
        if cell is None and point is None:
            continue
        objectives[obj] = ObjectiveMetrics(
            cell_rule=None if cell is None else CellRuleMetrics(**cell.as_dict()),
            point_rule=None if point is None else PointRuleMetrics(
                ground_truth=point[1], **point[0].as_dict()))
    movable = scores.get("movable")
    return MethodMetrics(**(movable.as_dict() if movable is not None else {}),
                         seconds_per_scan=outcome.seconds / max(scans, 1),
                         map_MB=outcome.memory_bytes / 1e6, note=outcome.note,
                         objectives=objectives, **outcome.extra)


# ----------------------------------------------------------------------------- maps


class MapStore:
    """Where a run's finished maps are, and how they become files."""

    def save_maps(self, out: Path) -> dict[str, str] | None:
        """Write (or index) ``maps/``; returns ``sharded_maps`` (None: whole maps)."""
        raise NotImplementedError

    def export_static_map(self, path: Path, name: str, cells: GridCells | None = None) -> int:
        """Write grid ``name``'s static map as ``.ply``/``.pcd``; the number of points.
        ``cells``: its static cells, where at hand."""
        raise NotImplementedError

    def mean_probability(self, name: str) -> GridCells | None:
        """Every cell of grid ``name`` where beams ended, with its tracked p, in storage
        order, int32 keys (None: not available)."""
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

    def export_static_map(self, path: Path, name: str, cells: GridCells | None = None) -> int:
        from dynmap.io.mapfiles import export_static_map

        return export_static_map(path, self.grids[name], cells=cells)

    def mean_probability(self, name: str) -> GridCells | None:
        grid = self.grids[name]
        if not grid.config.track_probability:
            return None
        # a picture needs no order; int32 keys: a long run has millions of end cells
        return grid.to_cells(sort=False, ends_only=True, key_dtype=np.int32)

    def grid(self, name: str) -> CountingGrid | None:
        return self.grids.get(name)


# ----------------------------------------------------------------------------- writing


def write_results(out: Path, cfg: MapRunConfig, methods: MethodSet, state: RunState,
                  outcomes: dict[str, MethodOutcome], store: MapStore, scans: int,
                  frames_again: Callable[[], Iterable[Frame]], *,
                  stream_scans_per_second: float | None = None,
                  ray: dict[str, Any] | None = None, model: str | None = None,
                  notices: list[str] | None = None) -> RunResults:
    """Score every outcome and write every file of a finished run (module docstring).

    Args:
        scans: the number of scans the run selected.
        frames_again: the selected frames once more (the point rule and the Dynamic Map
            Benchmark export).
        stream_scans_per_second, ray, model, notices: recorded as they are.
    """
    notices = list(notices or [])
    scores = score_outcomes(state, outcomes, cfg.mixed_cells)
    main = methods.main()
    main_grid = methods.methods[main].map_grid if main is not None else None
    sharded = store.save_maps(out)
    exports: dict[str, ExportInfo] = {}
    if main_grid is not None:
        static = outcomes[main].static if outcomes[main].grid_static else None
        for suffix in (".ply", ".pcd"):
            path = out / f"static_map{suffix}"
            exports[suffix[1:]] = ExportInfo(
                path=path.name, points=store.export_static_map(path, main_grid, static))
    points, dmb = _point_outputs(out, cfg, methods, state, outcomes, store, frames_again,
                                 scans, notices)
    pictures = map_pictures(out, cfg, state, outcomes, main, main_grid, store)
    per_scan = state.timer.per_scan_total([s for s in PIPELINE_STAGES
                                           if s in state.timer.samples])
    main_scores = scores.get(main, {}).get("movable") if main is not None else None
    results = RunResults(
        scans=scans, labelled_scans=state.labelled_scans, dropped_points=state.dropped_points,
        main_method=main,
        network_iou=state.iou.as_dict() if state.iou.confusion.sum() else None,
        methods={k: _method_metrics(o, scores[k], points.get(k, {}), state.scans)
                 for k, o in outcomes.items()},
        skipped=methods.skipped, timing_ms=state.timer.summary(),
        pipeline_ms_per_scan=PipelineRate(
            median=float(np.median(per_scan) * 1e3) if len(per_scan) else None,
            p95=float(np.percentile(per_scan, 95) * 1e3) if len(per_scan) else None),
        peak_rss_MB=peak_rss_mb(), exports=exports, dmb_outputs=dmb, model=model,
        notices=notices, pictures=pictures,
        figures=[FigureInfo(**f) for _, f in sorted(state.figures, key=lambda kf: kf[0])],
        **({f: getattr(main_scores, f) for f in FIGURES} if main_scores is not None else {}),
        stream_scans_per_second=stream_scans_per_second, sharded_maps=sharded, ray=ray)
    results.write(out)
    return results


def dmb_output_folder(cfg: MapRunConfig, out: Path) -> Path:
    """Where ``--export dmb`` writes: ``cfg.dmb_folder`` if given, else beside the data's
    ``gt_cloud.pcd`` (a benchmark sequence, where the benchmark's evaluator looks), else the
    run's output folder."""
    if cfg.dmb_folder is not None:
        return Path(cfg.dmb_folder)
    data = Path(cfg.data)
    return data if (data / "gt_cloud.pcd").is_file() else out


def _point_outputs(out: Path, cfg: MapRunConfig, methods: MethodSet, state: RunState,
                   outcomes: dict[str, MethodOutcome], store: MapStore,
                   frames_again: Callable[[], Iterable[Frame]], scans: int,
                   notices: list[str]) -> tuple[dict, DmbOutputs | None]:
    """The benchmark's side of a run (:mod:`~dynmap.pipeline.mapping.benchmark`): the point
    rule's figures (method key → objective → (scores, ground truth's source)) and the
    ``--export dmb`` files, from one pass over the selected scans."""
    from dynmap.pipeline.mapping.benchmark import (
        collect_point_outputs,
        read_benchmark_truth,
        score_point_rule,
        write_dmb_outputs,
    )

    export = "dmb" in cfg.exports
    score = cfg.point_threshold is not None and state.labelled_scans > 0
    if not (export or score) or not outcomes:
        return {}, None
    whole = [m.map_grid for m in methods.grid_methods if m.key in outcomes]
    if any(g is not None and store.grid(g) is None for g in whole):
        why = "the point rule and the dmb export need whole maps in one process (shards > 1)"
        log.warning(why)
        notices.append(why)
        return {}, None
    here = {k: o for k, o in outcomes.items() if k in methods.methods}
    if len(here) < len(outcomes):  # on Ray the peers ran in their own task and are gone
        why = (f"no point rule or dmb export for {', '.join(sorted(set(outcomes) - set(here)))}"
               ": their maps lived in another process")
        log.warning(why)
        notices.append(why)
    dmb = None
    if export:
        outputs = collect_point_outputs(methods, state.grids, here, frames_again())
        folder = dmb_output_folder(cfg, out)
        files = write_dmb_outputs(folder, outputs)
        dmb = DmbOutputs(folder=str(folder), files={
            k: ExportInfo(path=path.name, points=n) for k, (path, n) in files.items()})
        del outputs
    if not score:
        return {}, dmb
    gt_cloud = read_benchmark_truth(cfg.data)
    if gt_cloud is not None and scans < len(list(_scan_files(cfg.data))):
        note = (f"the benchmark scores every point of gt_cloud.pcd, but this run used {scans} "
                "of the sequence's scans: points of the others count as removed unless a kept "
                "point lies near them (moving objective, point rule)")
        log.warning(note)
        notices.append(note)
    return score_point_rule(methods, state.grids, here, frames_again, cfg.point_threshold,
                            gt_cloud), dmb


def _scan_files(data: str) -> list[Path]:
    return sorted((Path(data) / "pcd").glob("*.pcd"))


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
    for objective in OBJECTIVES:
        if not state.labelled(objective):
            continue
        gt = state.gt[objective].ground_truth(cfg.mixed_cells, key_dtype=np.int32)
        rel = f"pictures/fig5_dynamic_removal_{objective}.png"
        plot_dynamic_removal(gt, {method_label(k): o.static.keys for k, o in outcomes.items()},
                             out / rel, objective=objective)
        pics[f"dynamic_removal_{objective}"] = rel
    return pics
