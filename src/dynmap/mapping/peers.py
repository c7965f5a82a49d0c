"""Wrappers of peer mapping systems that turn their output into static-cell sets.

Both peers are optional dependencies (``pip install dynmap[peers]``); each wrapper imports its
package when constructed and raises :class:`PeerUnavailable` (with the pip command) if it is
missing, which callers turn into a skip message.

The output of every wrapper is the same as :meth:`CountingGrid.static_cells().keys`: an
(M, 3) int64 array of cell indices ``floor(x / voxel_size)`` at the same voxel size, so
:mod:`dynmap.evaluation.map_metrics` treats all maps alike.

* **OctoMap** (``pyoctomap``): clamped log-odds occupancy octree with ray casting. Each scan is
  inserted with ``insertPointCloud(points_world, origin, max_range, lazy_eval=False,
  discretize=False)``; with a positive ``max_range`` OctoMap itself cuts longer beams and
  marks them free only (its maximum-range handling), and no-return directions are passed as
  points just beyond ``max_range`` so that OctoMap treats them the same way. Static cells are
  the occupied leaves (``isNodeOccupied``, default threshold 0.5) at the finest depth: OctoMap
  keys are ``floor(x / resolution) + 2^15``, so its cells coincide with ours. They are read
  either from the leaves (pruned leaves are expanded to their cells) or, faster, by querying
  the cell of every end point (``getLabels``); both give the same set, because only cells that
  received a hit can be occupied.
* **DUFOMap** (``dufomap``, Duberg et al., RA-L 2024): every scan is integrated with
  ``run(points_world, pose, cloud_transform=False)``; after the last one
  ``oncePropagateCluster(if_propagate=True, if_cluster=False)`` propagates the void regions,
  as the authors' Dynamic Map Benchmark script does. DUFOMap reports per *point*:
  ``segment(points, pose, cloud_transform=False)`` returns 1 for points it classes dynamic
  (inside space it saw through) and 0 for static ones. The static map is the set of cells
  holding at least one static point of the integrated scans (the cleaned map's points,
  voxelised at our grid). DUFOMap has no maximum-range beams.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from contextlib import contextmanager

import numpy as np

__all__ = ["DufoMapPeer", "OctoMapPeer", "PeerUnavailable"]


@contextmanager
def _stderr_closed():
    """File descriptor 2 points to /dev/null inside (C++ libraries write there directly)."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class PeerUnavailable(RuntimeError):
    """A peer's Python package is not installed."""


def _unique_cells(points: np.ndarray, voxel_size: float) -> np.ndarray:
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return np.unique(np.floor(points / voxel_size).astype(np.int64), axis=0)


def _check_cloud(points, name: str = "points_world") -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return np.ascontiguousarray(a)


class OctoMapPeer:
    """OctoMap (pyoctomap) at ``voxel_size``.

    Args:
        voxel_size: leaf size [m].
        max_range: beams longer than this are cut and only mark free space; None or a
            non-positive value inserts every point as a hit (OctoMap's ``max_range=-1``).
        no_return_range: how far no-return beams mark free space; None means ``max_range``
            (one ``insertPointCloud`` call per scan), otherwise they are inserted by a second
            call with this maximum range.

    Raises:
        PeerUnavailable: pyoctomap is not installed.
    """

    name = "octomap"

    def __init__(self, voxel_size: float = 0.25, max_range: float | None = None,
                 no_return_range: float | None = None) -> None:
        try:
            import pyoctomap
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise PeerUnavailable("OctoMap peer needs pyoctomap: pip install pyoctomap "
                                  "(or dynmap[peers])") from exc
        self.voxel_size = float(voxel_size)
        self.max_range = float(max_range) if max_range and max_range > 0 else -1.0
        self.no_return_range = float(no_return_range) if no_return_range else self.max_range
        self._tree = pyoctomap.OcTree(self.voxel_size)
        self.insert_seconds: list[float] = []

    def insert(self, points_world, origin, no_return_dirs=None) -> float:
        """Insert one scan; returns the seconds ``insertPointCloud`` took.

        Args:
            points_world: (N, 3) end points, world frame [m].
            origin: (3,) sensor origin, world frame [m].
            no_return_dirs: (K, 3) world-frame directions without a return; inserted as
                maximum-range beams (needs a positive ``max_range``).
        """
        pts = _check_cloud(points_world)
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        extra = None
        if no_return_dirs is not None and len(no_return_dirs):
            reach = self.no_return_range
            if reach <= 0:
                raise ValueError("no-return beams need a positive max_range or "
                                 "no_return_range")
            d = _check_cloud(no_return_dirs, "no_return_dirs")
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            # Just beyond the range, so OctoMap cuts them and marks their cells free only.
            far = o + d * (reach * 1.001 + self.voxel_size)
            if reach == self.max_range:
                pts = np.concatenate([pts, far])
            else:
                extra = np.ascontiguousarray(far)
        t0 = time.perf_counter()
        self._tree.insertPointCloud(pts, o, max_range=self.max_range, lazy_eval=False,
                                    discretize=False)
        if extra is not None:
            self._tree.insertPointCloud(extra, o, max_range=self.no_return_range,
                                        lazy_eval=False, discretize=False)
        dt = time.perf_counter() - t0
        self.insert_seconds.append(dt)
        return dt

    @property
    def memory_bytes(self) -> int:
        """OctoMap's own estimate of its memory use (``memoryUsage()``)."""
        return int(self._tree.memoryUsage())

    def static_cells(self, clouds_world: Iterable[np.ndarray] | None = None) -> np.ndarray:
        """(M, 3) int64 cells of the occupied leaves, sorted.

        Args:
            clouds_world: the inserted scans' world points; when given, only their cells are
                queried (fast); otherwise every leaf of the tree is visited.
        """
        v = self.voxel_size
        if clouds_world is not None:
            cand = [_unique_cells(_check_cloud(c), v) for c in clouds_world]
            if not cand:
                return np.zeros((0, 3), dtype=np.int64)
            cells = np.unique(np.concatenate(cand), axis=0)
            labels = self._tree.getLabels(np.ascontiguousarray((cells + 0.5) * v))
            return cells[np.asarray(labels) == 1]
        self._tree.updateInnerOccupancy()
        blocks = []
        for leaf in self._tree.begin_leafs():
            if not self._tree.isNodeOccupied(leaf):
                continue
            n = max(1, int(round(leaf.getSize() / v)))
            c = np.asarray(leaf.getCoordinate(), dtype=np.float64)
            lo = np.floor((c - 0.5 * n * v) / v + 0.5).astype(np.int64)
            g = np.indices((n, n, n)).reshape(3, -1).T
            blocks.append(lo + g)
        if not blocks:
            return np.zeros((0, 3), dtype=np.int64)
        return np.unique(np.concatenate(blocks), axis=0)


class DufoMapPeer:
    """DUFOMap (dufomap) at ``voxel_size``.

    Args:
        voxel_size: resolution [m].
        inflate_hits: d_s, hit inflation distance [m] (DUFOMap's recommended 0.2).
        inflate_unknown: d_p, unknown-space inflation in voxels (1).
        num_threads: threads DUFOMap may use. With more than one, DUFOMap's parallel
            insertion is not bit-reproducible: repeated runs on the same scans can differ
            by a cell or so (1 in 33k cells in our tests); with 1 thread they are identical.

    Raises:
        PeerUnavailable: dufomap is not installed.
    """

    name = "dufomap"

    def __init__(self, voxel_size: float = 0.25, inflate_hits: float = 0.2,
                 inflate_unknown: int = 1, num_threads: int = 2) -> None:
        # DUFOMap logs its configuration with glog (C++ INFO lines on stderr, through any
        # progress bar): keep INFO off when it is first loaded, and stderr shut while it
        # starts in case glog was set up before
        os.environ.setdefault("GLOG_minloglevel", "1")
        try:
            from dufomap import dufomap
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise PeerUnavailable("DUFOMap peer needs dufomap: pip install dufomap "
                                  "(or dynmap[peers])") from exc
        self.voxel_size = float(voxel_size)
        with _stderr_closed():
            self._map = dufomap(self.voxel_size, float(inflate_hits), int(inflate_unknown),
                                num_threads=int(num_threads))
        self._finished = False
        self.insert_seconds: list[float] = []

    def insert(self, points_world, pose) -> float:
        """Integrate one scan; returns the seconds ``run`` took.

        Args:
            points_world: (N, 3) points, world frame [m].
            pose: (4, 4) sensor-to-world transform (its translation is the ray origin).
        """
        if self._finished:
            raise RuntimeError("DUFOMap was already finished; build a new peer")
        pts = np.ascontiguousarray(_check_cloud(points_world), dtype=np.float32)
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pose must be (4, 4), got {T.shape}")
        t0 = time.perf_counter()
        self._map.run(pts, T, cloud_transform=False)
        dt = time.perf_counter() - t0
        self.insert_seconds.append(dt)
        return dt

    def finish(self) -> None:
        """Propagate DUFOMap's void regions (once, after the last scan)."""
        if not self._finished:
            self._map.oncePropagateCluster(if_propagate=True, if_cluster=False)
            self._finished = True

    def dynamic_labels(self, points_world, pose) -> np.ndarray:
        """(N,) uint8 DUFOMap's label per point: 1 dynamic, 0 static."""
        self.finish()
        pts = np.ascontiguousarray(_check_cloud(points_world), dtype=np.float32)
        return np.asarray(self._map.segment(pts, np.asarray(pose, dtype=np.float64),
                                            cloud_transform=False), dtype=np.uint8)

    def static_cells(self, clouds_world: Iterable[np.ndarray], poses: Iterable) -> np.ndarray:
        """(M, 3) int64 sorted cells holding at least one point DUFOMap labels static.

        Args:
            clouds_world: the integrated scans' world points, in order.
            poses: their (4, 4) poses.
        """
        cells = []
        for pts, pose in zip(clouds_world, poses, strict=True):
            pts = _check_cloud(pts)
            lab = self.dynamic_labels(pts, pose)
            cells.append(_unique_cells(pts[lab == 0], self.voxel_size))
        if not cells:
            return np.zeros((0, 3), dtype=np.int64)
        return np.unique(np.concatenate(cells), axis=0)
