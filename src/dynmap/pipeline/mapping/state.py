"""The state of a mapping run: everything a checkpoint holds and everything chunks of a run
sum to (:class:`RunState`).

It is a sum over scans: the counters, the ground truth per cell under each objective
(movable, moving; :class:`~dynmap.evaluation.map_metrics.CellLabelCounts`), the network's IoU
confusion matrix, every method's seconds and the grids of the grid methods (α and β are sums over
beams). So one process checkpoints it (:meth:`RunState.save` / :meth:`RunState.load`) and
the Ray engine sums the states of chunks (:meth:`RunState.merge`, the grids as
:class:`~dynmap.mapping.parts.GridPart` s). The peers' state lives in C++ objects and is not
part of it (they are fed the finished scans again on resume).

Checkpoint folder: ``part-NNNN.npz`` files, each the cells that changed since the one
before (of every grid, :meth:`CountingGrid.changed_cells`, and of the ground truth under
each objective, :meth:`CellLabelCounts.changes_since`), uncompressed, so a checkpoint
costs what the last ``checkpoint_every`` scans changed, not the whole map; and
``state.json`` (counters, figures, the run's config and the parts that make the checkpoint,
in order; the per-scan timings go into the parts, each the samples since the last), written
last, so that it names a complete checkpoint. Every file is
written atomically. Loading replays the parts in order (each sets its cells' values: the
latest wins), so the resumed maps are the saved ones bit for bit. Once the parts hold more
than twice the cells of the whole state, the writer thread compacts them on disk into one
part (:func:`compact_parts`: per grid block and per ground-truth cell, the values of the
latest part that holds it, which are the state's) and drops the others, so the folder stays
within about three times the state. Compaction reads the parts one *segment* (the arrays of
one original part) at a time, so it never holds a copy of the whole state in memory (a
4,500-scan map is gigabytes); a compacted part keeps one segment per part it was made of
(``segNNNN/<array>``), disjoint, and its timer samples concatenated.
"""

from __future__ import annotations

import json
import re
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynmap.classes import OBJECTIVES
from dynmap.errors import DataError
from dynmap.evaluation.cell_counts import pack_cells
from dynmap.evaluation.iou import IoUAccumulator
from dynmap.evaluation.map_metrics import CellLabelCounts
from dynmap.io.atomic import atomic_save_npz, atomic_write_stream, atomic_write_text
from dynmap.mapping.cells import GridCells, block_runs, in_sorted
from dynmap.mapping.grid import CountingGrid
from dynmap.mapping.parts import GridPart
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.methods import MappedScan, MethodSet
from dynmap.timing import StageTimer

__all__ = ["Checkpoint", "RunState", "compact_parts"]

#: settings a resumed run may change
_MAY_CHANGE_ON_RESUME = {"threads", "device", "insert_threads"}


def insert_threads(cfg: MapRunConfig) -> int:
    """Threads one scan's map insertion uses: the configured number, else 2 where both can
    have a core of their own: 2 or more cores when insertion runs alone, 4 or more when it
    overlaps the network (which keeps the other cores). On two cores a second insertion
    thread only competes with the network's (measured: 8.5 against 10.6 scans/s on the
    simulated street; the maps are the same either way)."""
    if cfg.insert_threads is not None:
        return cfg.insert_threads
    from dynmap.resources import available_cores

    return 2 if available_cores() >= (4 if cfg.overlap else 2) else 1


@dataclass(frozen=True)
class Checkpoint:
    """One checkpoint of a :class:`RunState` (:meth:`RunState.snapshot`), ready to write.

    Attributes:
        part: the new part's file name; arrays: what it holds (copies, not the state's).
        state: what ``state.json`` holds (it names the parts that make the checkpoint).
        compact: the name of the part that the parts ``state`` names are then compacted
            into (:func:`compact_parts`), or None.
        block_shifts: grid name → log2 of its block edge in cells (for ``compact``).
    """

    part: str
    arrays: dict[str, np.ndarray]
    state: dict
    compact: str | None = None
    block_shifts: dict[str, int] = field(default_factory=dict)

    def write(self, folder: Path) -> None:
        """Write into ``folder``: the part, then ``state.json`` (atomic, last: it names a
        complete checkpoint). With ``compact``, the parts are then compacted into one, a
        second ``state.json`` names it alone (a run killed meanwhile resumes from the
        first), and the others go."""
        folder.mkdir(parents=True, exist_ok=True)
        atomic_save_npz(folder / self.part, compress=False, **self.arrays)
        atomic_write_text(folder / "state.json", json.dumps(self.state))
        if self.compact is None:
            return
        sources = list(self.state["parts"])
        cells = compact_parts(folder, sources, self.compact, self.block_shifts)
        atomic_write_text(folder / "state.json", json.dumps(
            {**self.state, "parts": [self.compact], "part_cells": cells}))
        for name in sources:
            if name != self.compact:
                (folder / name).unlink(missing_ok=True)


#: a compacted part's member names: ``segNNNN/<array>``
_SEGMENT = re.compile(r"seg(\d+)/(.+)")


def _segments(files: Sequence[str]) -> list[dict[str, str]]:
    """The members of one part file by segment, in order: array name → member name (a
    plain part is one segment; timer samples belong to none)."""
    out: dict[int, dict[str, str]] = {}
    for member in files:
        m = _SEGMENT.fullmatch(member)
        seg, name = (int(m[1]), m[2]) if m else (-1, member)
        if not name.startswith("timer/"):
            out.setdefault(seg, {})[name] = member
    return [out[k] for k in sorted(out)]


def _merged(sorted_keys: np.ndarray, more: np.ndarray) -> np.ndarray:
    """The sorted union of sorted, unique ``sorted_keys`` and any ``more`` (disjoint)."""
    # two sorted runs: a stable sort (timsort) merges them in linear time
    return np.sort(np.concatenate([sorted_keys, np.unique(more)]), kind="stable")


def compact_parts(folder: Path, parts: Sequence[str], name: str,
                  block_shifts: dict[str, int]) -> int:
    """Write checkpoint ``parts`` (oldest first) of ``folder`` as the one part ``name``
    (atomic) and return the cells it holds.

    Every grid's block is taken whole from the latest part that holds it (a part holds every
    observed cell of each block it names, block by block, :meth:`CountingGrid.changed_cells`),
    every ground-truth cell from the latest part that holds it: the same values a replay of
    all the parts sets. Parts are read newest first, one segment and one array at a time (so
    memory is an array of a segment, its surviving rows, a byte a cell, and the sorted keys
    taken so far: 8 bytes a block and a ground-truth cell); each segment's surviving cells
    become a segment of the new part (none where nothing survives); the timer samples are
    concatenated in order.

    Args:
        block_shifts: grid name → log2 of its block edge in cells.
    """
    taken: dict[str, np.ndarray] = {}  # grid or objective → sorted packed keys written
    timers: dict[str, list[np.ndarray]] = {}  # newest part first
    cells = 0

    def put(zf: zipfile.ZipFile, member: str, array: np.ndarray) -> None:
        with zf.open(f"{member}.npy", "w", force_zip64=True) as entry:
            np.lib.format.write_array(entry, np.ascontiguousarray(array),
                                      allow_pickle=False)

    def surviving(what: str, keys: np.ndarray) -> np.ndarray:
        fresh = ~in_sorted(keys, taken.get(what, np.zeros(0, np.int64)))
        taken[what] = _merged(taken.get(what, np.zeros(0, np.int64)), keys[fresh])
        return fresh

    def write(f) -> None:
        nonlocal cells
        out_seg = 0
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for part in reversed(parts):
                with np.load(folder / part) as data:
                    for member in data.files:
                        if member.startswith("timer/"):
                            timers.setdefault(member, []).append(data[member])
                    for seg in reversed(_segments(data.files)):
                        # which cells survive: per grid by block runs (8 bytes a block,
                        # a bit a cell), per objective by cell
                        keep: dict[str, np.ndarray] = {}
                        for grid, shift in block_shifts.items():
                            starts, blocks = block_runs(data[seg[f"{grid}/keys"]], shift)
                            keep[grid] = np.repeat(surviving(grid, blocks), np.diff(starts))
                        for array in seg:
                            if array.startswith("gt/") and array.endswith("/cells"):
                                objective = array.rsplit("/", 1)[0]  # gt/<objective>
                                keep[objective] = surviving(objective,
                                                            pack_cells(data[seg[array]]))
                        n = sum(int(k.sum()) for k in keep.values())
                        if not n:
                            continue
                        cells += n
                        for array, member in seg.items():  # one column at a time
                            owner = array.rsplit("/", 1)[0]  # its grid or gt/<objective>
                            put(zf, f"seg{out_seg:04d}/{array}", data[member][keep[owner]])
                        out_seg += 1
            for member, pieces in timers.items():
                put(zf, member, np.concatenate(pieces[::-1]))

    atomic_write_stream(folder / name, write)
    return cells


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
        timer: per-stage seconds, one sample per scan (``ground truth``: per labelled scan).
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
    #: the checkpoint's parts so far, their cells, and each objective's ground-truth epoch at
    #: the last one
    parts: list[str] = field(default_factory=list)
    part_cells: int = 0
    gt_epoch: dict[str, int] = field(default_factory=dict)
    #: per timer stage, how many of its samples the parts hold
    timer_saved: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.gt is None:  # one table for both objectives: one lookup a point
            self.gt = CellLabelCounts.shared(self.voxel_size, OBJECTIVES)

    @classmethod
    def new(cls, cfg: MapRunConfig, methods: MethodSet, first: int = 0) -> RunState:
        """An empty state with an empty grid per grid of ``methods``."""
        return cls(cfg.mapping.voxel_size, first=first,
                   method_seconds={m.key: 0.0 for m in methods},
                   grids=methods.new_grids(insert_threads(cfg)))

    # -- per scan

    def add(self, scan: MappedScan, score_p: bool) -> None:
        """Count one mapped scan; with labels, add its ground truth under each objective it
        has and (``score_p``: the run has probabilities) the IoU of its p."""
        self.scans += 1
        self.dropped_points += scan.frame.dropped_points
        if not scan.truth:
            return
        self.labelled_scans += 1
        with self.timer("ground truth"):  # one sample per labelled scan
            world = scan.world_points()
            CellLabelCounts.add_together({self.gt[objective]: labels for objective, labels
                                          in scan.truth.items()}, world)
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
        self.snapshot(next_position, cfg).write(folder)

    def snapshot(self, next_position: int, cfg: MapRunConfig) -> Checkpoint:
        """What the next checkpoint writes, copied out of this state (so the files can be
        written while mapping goes on), and this state's change tracking restarted."""
        whole = not self.parts  # the first part holds everything
        if whole:
            for grid in self.grids.values():
                grid._all_changed = True
            self.gt_epoch = {}
        arrays: dict[str, np.ndarray] = {}
        cells_written = 0
        for name, grid in self.grids.items():
            cells = grid.changed_cells(key_dtype=np.int32)  # the file's keys are int32
            cells_written += len(cells)
            arrays[f"{name}/keys"] = cells.keys
            arrays[f"{name}/alpha"] = cells.alpha
            arrays[f"{name}/beta"] = cells.beta
            if cells.sum_p is not None:
                arrays[f"{name}/sum_p"] = cells.sum_p
                arrays[f"{name}/end_count"] = cells.end_count
        for objective, gt in self.gt.items():
            gt_cells, n_sta, n_dyn = gt.changes_since(self.gt_epoch.get(objective, 0))
            cells_written += len(gt_cells)
            arrays.update({f"gt/{objective}/cells": gt_cells.astype(np.int32),
                           f"gt/{objective}/n_static": n_sta,
                           f"gt/{objective}/n_dynamic": n_dyn})
        if whole:
            self.timer_saved = {}
        # the network may be ahead of this state (run_maps saves in the insertion thread):
        # keep the samples of its scans only; each part holds the samples since the last
        for stage, values in list(self.timer.samples.items()):
            if stage.startswith("checkpoint"):
                continue
            lo, hi = self.timer_saved.get(stage, 0), min(len(values), next_position)
            arrays[f"timer/{stage}"] = np.asarray(values[lo:hi], dtype=np.float64)
            self.timer_saved[stage] = max(lo, hi)
        part = f"part-{next_position:07d}.npz"
        self.parts = [*self.parts, part]
        self.part_cells += cells_written
        total = sum(len(g) for g in self.gt.values()) + \
            sum(g.num_cells for g in self.grids.values())
        compact = None
        if len(self.parts) > 1 and self.part_cells > 2 * total:
            # the writer compacts the parts into one holding the state (its cells: total)
            compact = f"part-{next_position:07d}-all.npz"
        state = {"next_position": next_position, "scans": self.scans,
                 "labelled_scans": self.labelled_scans, "dropped_points": self.dropped_points,
                 "confusion": self.iou.confusion.tolist(),
                 "method_seconds": dict(self.method_seconds),
                 # pictures of this state's scans only (the network may be ahead of it)
                 "figures": [f for f in list(self.figures) if f[0] < next_position],
                 "parts": list(self.parts), "part_cells": self.part_cells,
                 "config": cfg.model_dump(mode="json")}
        if compact is not None:
            self.parts, self.part_cells = [compact], total
        for grid in self.grids.values():
            grid.mark_changes()
        self.gt_epoch = CellLabelCounts.next_epochs(self.gt)
        return Checkpoint(part, arrays, state, compact,
                          {name: grid._shift for name, grid in self.grids.items()})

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
            DataError: a part of it is missing or unreadable.
        """
        if not cls.exists(folder):
            raise FileNotFoundError(f"{folder}: nothing to resume")
        state = json.loads((folder / "state.json").read_text())
        saved = MapRunConfig(**state["config"])
        if saved.model_dump(exclude=_MAY_CHANGE_ON_RESUME) != \
                cfg.model_dump(exclude=_MAY_CHANGE_ON_RESUME):
            raise ValueError(f"{folder}: the checkpoint was made with other settings; "
                             "resume with the same options (or start a new --out)")
        out = cls.new(cfg, methods)
        for part in state["parts"]:
            path = folder / part
            try:
                data = np.load(path)
            except (OSError, ValueError) as exc:
                raise DataError(path, f"checkpoint part unreadable ({exc}); start a new "
                                      "--out") from None
            with data:
                for seg in _segments(data.files):  # one array of one segment at a time
                    missing = [a for a in [*(f"{g}/keys" for g in out.grids),
                                           *(f"gt/{o}/cells" for o in out.gt)] if a not in seg]
                    if missing:
                        raise DataError(path, f"checkpoint part lacks {', '.join(missing)}; "
                                              "start a new --out")

                    def get(array: str, seg=seg, data=data):
                        return data[seg[array]] if array in seg else None

                    for name, grid in out.grids.items():
                        grid.set_cells(GridCells(
                            get(f"{name}/keys"), get(f"{name}/alpha"), get(f"{name}/beta"),
                            get(f"{name}/sum_p"), get(f"{name}/end_count")))
                    for objective, gt in out.gt.items():
                        gt.set_counts(get(f"gt/{objective}/cells"),
                                      get(f"gt/{objective}/n_static"),
                                      get(f"gt/{objective}/n_dynamic"))
                for key in data.files:
                    if key.startswith("timer/"):
                        out.timer.samples[key[len("timer/"):]].extend(data[key].tolist())
        for grid in out.grids.values():
            grid.mark_changes()
        out.gt_epoch = CellLabelCounts.next_epochs(out.gt)
        out.parts = list(state["parts"])
        out.part_cells = int(state["part_cells"])
        out.scans = state["scans"]
        out.labelled_scans = state["labelled_scans"]
        out.dropped_points = state["dropped_points"]
        out.iou.confusion[...] = np.asarray(state["confusion"])
        out.method_seconds.update(state["method_seconds"])
        # what the parts hold; a checkpoint of an earlier version keeps its samples in
        # state.json instead, so the next part must write them all again
        out.timer_saved = {k: len(v) for k, v in out.timer.samples.items()}
        for k, v in state.get("timer", {}).items():
            out.timer.samples[k] = list(v)
        out.figures = [(int(k), dict(f)) for k, f in state.get("figures", [])]
        return out, int(state["next_position"])

    # -- chunks

    def labelled(self, objective: str) -> bool:
        """Whether any scan had ground truth under ``objective``."""
        return len(self.gt[objective]) > 0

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
