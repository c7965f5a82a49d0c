"""The state of a mapping run: everything a checkpoint holds and everything chunks of a run
sum to (:class:`RunState`).

It is a sum over scans: the counters, the ground truth per cell under each objective
(movable, moving; :class:`~dynmap.evaluation.map_metrics.CellLabelCounts`), the network's IoU
confusion matrix, every method's seconds and the grids of the grid methods (α and β are sums over
beams). So one process checkpoints it (:meth:`RunState.save` / :meth:`RunState.load`) and
the Ray engine sums the states of chunks (:meth:`RunState.merge`, the grids as
:class:`~dynmap.mapping.parts.GridPart` s). The peers' state lives in C++ objects and is not
part of it (they are fed the finished scans again on resume).

Checkpoint folder: ``<name>.npz`` per grid, ``ground_truth_<objective>.npz``, and ``state.json``
(counters, timings, figures, the run's config), written last, so that it names a complete
checkpoint; every file is written atomically.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynmap.classes import OBJECTIVES
from dynmap.evaluation.iou import IoUAccumulator
from dynmap.evaluation.map_metrics import CellLabelCounts
from dynmap.io.atomic import atomic_save_npz, atomic_write_text
from dynmap.mapping.grid import CountingGrid
from dynmap.mapping.parts import GridPart
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.methods import MappedScan, MethodSet
from dynmap.timing import StageTimer

__all__ = ["RunState"]

#: settings a resumed run may change
_MAY_CHANGE_ON_RESUME = {"threads", "device"}


@dataclass
class RunState:
    """Sums over the scans a run (or a chunk of it) has mapped.

    Attributes:
        voxel_size: the grids' cell size [m] (the ground truth's too).
        first: index (among the run's selected scans) of the first scan this state covers;
            states are merged in this order (every stage's per-scan samples are concatenated
            in the same order, so a scan's stages stay aligned).
        scans, labelled_scans, dropped_points: counters (a scan is labelled when it has
            ground truth under either objective).
        gt: objective (movable, moving) → labelled points per cell.
        iou: the network's (or the given probabilities') confusion matrix on the points
            labelled for the movable objective (what the network predicts).
        method_seconds: each method's own work [s].
        timer: per-stage seconds, one sample per scan.
        grids: grid name → counting grid (empty in merged Ray states: grids travel apart).
        figures: the Fig. 1 pictures written, as ``(scan index, {"path", "frame"})``.
    """

    voxel_size: float
    first: int = 0
    scans: int = 0
    labelled_scans: int = 0
    dropped_points: int = 0
    gt: dict[str, CellLabelCounts] = None  # type: ignore[assignment]
    iou: IoUAccumulator = field(default_factory=IoUAccumulator)
    method_seconds: dict[str, float] = field(default_factory=dict)
    timer: StageTimer = field(default_factory=StageTimer)
    grids: dict[str, CountingGrid] = field(default_factory=dict)
    figures: list[tuple[int, dict]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.gt is None:
            self.gt = {obj: CellLabelCounts(self.voxel_size) for obj in OBJECTIVES}

    @classmethod
    def new(cls, cfg: MapRunConfig, methods: MethodSet, first: int = 0) -> RunState:
        """An empty state with an empty grid per grid of ``methods``."""
        return cls(cfg.mapping.voxel_size, first=first,
                   method_seconds={m.key: 0.0 for m in methods}, grids=methods.new_grids())

    # -- per scan

    def add(self, scan: MappedScan, score_p: bool) -> None:
        """Count one mapped scan; with labels, add its ground truth under each objective it
        has and (``score_p``: the run has probabilities) the IoU of its p."""
        self.scans += 1
        self.dropped_points += scan.frame.dropped_points
        if not scan.truth:
            return
        self.labelled_scans += 1
        world = scan.frame.world_points()
        for objective, labels in scan.truth.items():
            self.gt[objective].add(world, labels)
        labels = scan.truth.get("movable")
        if score_p and labels is not None:
            keep = labels != 2
            if scan.result.p_image is not None:
                # points outside the image get no prediction: leave them out of the IoU
                keep &= scan.result.image.point_pixel >= 0
            self.iou.add(labels[keep], scan.result.p[keep])

    # -- checkpoints

    def save(self, folder: Path, next_position: int, cfg: MapRunConfig) -> None:
        """Checkpoint into ``folder`` (see the module docstring); ``next_position``: the
        index of the first scan not in this state."""
        from dynmap.io.mapfiles import save_map

        folder.mkdir(parents=True, exist_ok=True)
        for name, grid in self.grids.items():
            save_map(folder / f"{name}.npz", grid)
        for objective, gt in self.gt.items():
            cells, n_sta, n_dyn = gt.counts()
            atomic_save_npz(folder / f"ground_truth_{objective}.npz", cells=cells,
                            n_static=n_sta, n_dynamic=n_dyn)
        state = {"next_position": next_position, "scans": self.scans,
                 "labelled_scans": self.labelled_scans, "dropped_points": self.dropped_points,
                 "confusion": self.iou.confusion.tolist(),
                 "method_seconds": self.method_seconds,
                 "timer": {k: list(v) for k, v in self.timer.samples.items()},
                 "figures": self.figures,
                 "config": cfg.model_dump(mode="json")}
        # the state file is written last: it names a complete checkpoint
        atomic_write_text(folder / "state.json", json.dumps(state))

    @staticmethod
    def exists(folder: Path) -> bool:
        """``folder`` holds a complete checkpoint."""
        return (folder / "state.json").exists()

    @classmethod
    def load(cls, folder: Path, cfg: MapRunConfig, methods: MethodSet
             ) -> tuple[RunState, int]:
        """The checkpointed state and the index of the next scan to map.

        Raises:
            FileNotFoundError: no checkpoint. ValueError: it was made with other settings.
        """
        from dynmap.io.mapfiles import load_map

        if not cls.exists(folder):
            raise FileNotFoundError(f"{folder}: nothing to resume")
        state = json.loads((folder / "state.json").read_text())
        saved = MapRunConfig(**state["config"])
        if saved.model_dump(exclude=_MAY_CHANGE_ON_RESUME) != \
                cfg.model_dump(exclude=_MAY_CHANGE_ON_RESUME):
            raise ValueError(f"{folder}: the checkpoint was made with other settings; "
                             "resume with the same options (or start a new --out)")
        out = cls.new(cfg, methods)
        for name in out.grids:
            out.grids[name] = load_map(folder / f"{name}.npz")
        for objective in out.gt:
            gt = np.load(folder / f"ground_truth_{objective}.npz")
            out.gt[objective] = CellLabelCounts.from_counts(
                cfg.mapping.voxel_size, gt["cells"], gt["n_static"], gt["n_dynamic"])
        out.scans = state["scans"]
        out.labelled_scans = state["labelled_scans"]
        out.dropped_points = state["dropped_points"]
        out.iou.confusion[...] = np.asarray(state["confusion"])
        out.method_seconds.update(state["method_seconds"])
        for k, v in state["timer"].items():
            out.timer.samples[k] = list(v)
        out.figures = [(int(k), dict(f)) for k, f in state.get("figures", [])]
        return out, int(state["next_position"])

    # -- chunks

    def labelled(self, objective: str) -> bool:
        """Whether any scan had ground truth under ``objective``."""
        return bool(len(self.gt[objective].counts()[0]))

    def take_grid_parts(self, shards: int = 1) -> list[dict[str, GridPart]]:
        """Remove the grids from this state and return them as flat parts, split by block
        into ``shards`` (one ``{grid name: part}`` per shard)."""
        out: list[dict[str, GridPart]] = [{} for _ in range(shards)]
        for name, grid in self.grids.items():
            for s, part in enumerate(GridPart.of(grid).split(shards)):
                out[s][name] = part
        self.grids = {}
        return out

    @classmethod
    def merge(cls, states: Sequence[RunState]) -> RunState:
        """The sum of the (grid-less) states of chunks of one run."""
        if not states:
            raise ValueError("nothing to merge")
        if any(s.grids for s in states):
            raise ValueError("merge grids as GridParts (RunState.take_grid_parts)")
        states = sorted(states, key=lambda s: s.first)
        out = cls(states[0].voxel_size, first=states[0].first,
                  gt={obj: CellLabelCounts.merge([s.gt[obj] for s in states])
                      for obj in states[0].gt})
        for s in states:
            out.scans += s.scans
            out.labelled_scans += s.labelled_scans
            out.dropped_points += s.dropped_points
            out.iou.confusion += s.iou.confusion
            for k, v in s.method_seconds.items():
                out.method_seconds[k] = out.method_seconds.get(k, 0.0) + v
            for stage, values in s.timer.samples.items():
                out.timer.samples[stage].extend(values)
            out.figures.extend(s.figures)
        out.figures.sort(key=lambda kf: kf[0])
        return out
