"""A run's side of the Dynamic Map Benchmark: every method's cleaned point cloud (the scan
points its finished map keeps), written as ``<name>_output.pcd`` where the benchmark's
evaluator looks (``--export dmb``), and scored by the benchmark's point rule
(:mod:`dynmap.evaluation.benchmark`) under each objective.

Ground truth of the point rule, per objective: the run's labelled scan points; for the
*moving* objective the sequence's ``gt_cloud.pcd`` where the data is a benchmark sequence
(what the benchmark scores: every point of it, whatever scans the run used).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynmap.classes import IGNORE, OBJECTIVES
from dynmap.evaluation.benchmark import PointRuleAccumulator, PointRuleScores
from dynmap.io.frame import Frame
from dynmap.mapping.grid import CountingGrid
from dynmap.pipeline.mapping.inputs import frame_truth
from dynmap.pipeline.mapping.methods import MethodOutcome, MethodSet

__all__ = ["PointOutputs", "collect_point_outputs", "dmb_file_stem", "read_benchmark_truth",
           "score_point_rule", "write_dmb_outputs"]

log = logging.getLogger(__name__)


def dmb_file_stem(key: str) -> str:
    """The benchmark name of a method's output: ``dynmap`` for dynmap's own map,
    ``dynmap-<key>`` for the others, so that dynmap's runs of the peers never overwrite the
    files of the benchmark's own OctoMap or DUFOMap (``octomap_output.pcd``, …) in the same
    folder, and no two methods share a file."""
    return "dynmap" if key == "dynmap" else f"dynmap-{key}"


@dataclass
class PointOutputs:
    """The selected scans' points, their ground truth and what each method keeps.

    Attributes:
        world: (P, 3) float32 every point of the scans, stacked in scan order, world frame [m].
        truth: objective → (P,) uint8 0 static / 1 dynamic / 2 ignore (also where a scan had
            no labels for it); only objectives with a labelled point.
        kept: method key → (P,) bool, the points its finished map keeps.
    """

    world: np.ndarray
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    kept: dict[str, np.ndarray] = field(default_factory=dict)

    def cloud(self, key: str) -> np.ndarray:
        """(K, 3) float32 the cleaned point cloud of method ``key``."""
        return self.world[self.kept[key]]


def collect_point_outputs(methods: MethodSet, grids: dict[str, CountingGrid],
                          outcomes: dict[str, MethodOutcome],
                          frames: Iterable[Frame]) -> PointOutputs:
    """Every method's kept points of ``frames`` (one pass over the scans)."""
    world, kept = [], {k: [] for k in outcomes}
    truth: dict[str, list[np.ndarray]] = {obj: [] for obj in OBJECTIVES}
    for frame in frames:
        pts = frame.world_points()
        world.append(pts.astype(np.float32))
        labels = frame_truth(frame)
        for obj in OBJECTIVES:
            truth[obj].append(labels.get(obj, np.full(len(pts), IGNORE, np.uint8)))
        for key in outcomes:
            kept[key].append(np.asarray(methods.methods[key].kept_mask(
                grids, outcomes[key], frame, pts), dtype=bool))
    out = PointOutputs(np.concatenate(world) if world else np.zeros((0, 3), np.float32))
    for obj, parts in truth.items():
        labels = np.concatenate(parts) if parts else np.zeros(0, np.uint8)
        if (labels != IGNORE).any():
            out.truth[obj] = labels
    out.kept = {k: np.concatenate(v) if v else np.zeros(0, bool) for k, v in kept.items()}
    return out


def write_dmb_outputs(folder: Path, outputs: PointOutputs) -> dict[str, tuple[Path, int]]:
    """``<stem>_output.pcd`` per method in ``folder`` (:func:`dmb_file_stem`); method key →
    (path, points)."""
    from dynmap.io.export import write_dmb_output

    folder.mkdir(parents=True, exist_ok=True)
    written = {}
    for key in outputs.kept:
        cloud = outputs.cloud(key)
        written[key] = (write_dmb_output(folder, cloud, dmb_file_stem(key)), len(cloud))
    return written


def read_benchmark_truth(data: str | Path) -> tuple[np.ndarray, np.ndarray] | None:
    """``gt_cloud.pcd`` of a benchmark sequence folder (points, labels), or None."""
    from dynmap.io.readers import read_gt_cloud

    path = Path(data) / "gt_cloud.pcd"
    return read_gt_cloud(path) if path.is_file() else None


def score_point_rule(methods: MethodSet, grids: dict[str, CountingGrid],
                     outcomes: dict[str, MethodOutcome],
                     frames_again: Callable[[], Iterable[Frame]], threshold: float,
                     gt_cloud: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> dict[str, dict[str, tuple[PointRuleScores, str]]]:
    """Method key → objective → (the point rule's figures, the ground truth's source:
    ``gt_cloud.pcd`` or ``scans``), from two passes over the scans
    (:class:`~dynmap.evaluation.benchmark.PointRuleAccumulator`): the first gathers the
    labelled points each method does not keep but might keep a point near
    (:meth:`MapMethod.may_keep_near`), the second lets every kept point answer those near
    it; memory is those points and one bit per scan point (what each method keeps), not the
    points themselves. With
    ``gt_cloud`` it is the moving objective's ground truth instead of the scans' labels."""
    acc = {key: PointRuleAccumulator(threshold, OBJECTIVES) for key in outcomes}
    radius = threshold * (1 + 1e-6) + 1e-9  # a margin for rounding: it only skips searches
    kept_bits: dict[tuple[str, int], np.ndarray] = {}
    if gt_cloud is not None:
        for a in acc.values():
            a.add_external_ground_truth("moving", *gt_cloud)
    for frame in frames_again():
        labels = frame_truth(frame)
        if gt_cloud is not None:
            labels.pop("moving", None)
        if not labels:
            continue
        world = frame.world_points()
        pts = world.astype(np.float32)
        scored = np.zeros(len(pts), dtype=bool)
        for lab in labels.values():
            scored |= lab != IGNORE
        for key, a in acc.items():
            method = methods.methods[key]
            kept = np.asarray(method.kept_mask(grids, outcomes[key], frame, world), dtype=bool)
            ask = np.flatnonzero(scored & ~kept)
            near = method.may_keep_near(grids, outcomes[key], frame, world[ask], radius)
            searchable = None
            if near is not None:  # removed points no kept point can be near need no search
                searchable = np.ones(len(pts), dtype=bool)
                searchable[ask] = near
            a.add_ground_truth(pts, labels, kept, searchable)
            kept_bits[key, frame.index] = np.packbits(kept)  # 1 bit a point, for pass 2
    for frame in frames_again():
        world = frame.world_points()
        pts = world.astype(np.float32)
        for key, a in acc.items():
            bits = kept_bits.pop((key, frame.index), None)
            if bits is not None:
                kept = np.unpackbits(bits, count=len(pts)).astype(bool)
            else:
                kept = np.asarray(methods.methods[key].kept_mask(grids, outcomes[key], frame,
                                                                 world), dtype=bool)
            a.add_output(pts[kept])
    source = {obj: "scans" for obj in OBJECTIVES}
    if gt_cloud is not None:
        source["moving"] = "gt_cloud.pcd"
    return {key: {obj: (s, source[obj]) for obj, s in a.scores().items()}
            for key, a in acc.items()}
