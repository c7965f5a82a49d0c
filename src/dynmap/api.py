"""The Python API for people who embed dynmap in their own loop.

>>> from dynmap import Predictor, StaticMapper
>>> mapper = StaticMapper(Predictor("light"))
>>> for points, intensity, pose in my_scans:             # doctest: +SKIP
...     mapper.add_scan(points, intensity, pose)         # (N,3) sensor frame, (N,), (4,4)
>>> mapper.static_points()                               # doctest: +SKIP

:class:`Predictor` turns one scan into per-point dynamic probabilities (projection → network
→ back-projection; it lives in :mod:`dynmap.model.predictor`, the one inference path the
pipeline uses too); :class:`StaticMapper` inserts scans into a counting grid map with those
probabilities and answers queries at any time. Both are thin layers over the algorithm
modules (:mod:`dynmap.projection`, :mod:`dynmap.model`, :mod:`dynmap.mapping`). Nothing
inside dynmap imports this module: the API stands on top, beside the CLI.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynmap.mapping.grid import CountingGrid, MapConfig, map_config
from dynmap.model.predictor import Predictor, ScanResult
from dynmap.projection import project_scan, scan_rings
from dynmap.sensors import HDL64E, SensorModel, get_sensor
from dynmap.timing import StageTimer, timed

__all__ = ["Predictor", "ScanResult", "StaticMapper"]


class StaticMapper:
    """A counting grid map of the static world, fed scan by scan.

    Args:
        predictor: a :class:`Predictor`, a model name/path for one, or None (then every
            point is static unless ``p`` is passed to :meth:`add_scan`).
        config: map settings; default the ``dynmap`` preset (:func:`map_config`).
        sensor: sensor model for range images when there is no predictor.
        no_return_beams: insert beams without a return (empty range-image pixels above the
            horizon) as maximum-range beams.
    """

    def __init__(self, predictor: Predictor | str | Path | None = None,
                 config: MapConfig | None = None, sensor: str | SensorModel | None = None,
                 no_return_beams: bool = True) -> None:
        if predictor is not None and not isinstance(predictor, Predictor):
            predictor = Predictor(predictor)
        self.predictor = predictor
        self.config = config or map_config("dynmap")
        self.grid = CountingGrid(self.config)
        if isinstance(sensor, str):
            sensor = get_sensor(sensor)
        self.sensor = sensor or (predictor.sensor if predictor else HDL64E)
        self.no_return_beams = no_return_beams
        self.scans = 0

    def add_scan(self, points: np.ndarray, intensity: np.ndarray | None = None,
                 pose: np.ndarray | None = None, *, ring: np.ndarray | None = None,
                 ordered: bool | str = False, p: np.ndarray | None = None,
                 timer: StageTimer | None = None) -> ScanResult:
        """Insert one scan.

        Args:
            points: (N, 3) float32, sensor frame [m].
            intensity: (N,) reflectance, or None.
            pose: (4, 4) sensor-to-world transform; None = identity.
            ring, ordered: as for :meth:`Predictor.predict`.
            p: (N,) probabilities to use instead of the predictor's.
            timer: optional stage timer (adds ``map insertion``).

        Returns:
            the scan's :class:`ScanResult` (its ``p`` is what went into the map).
        """
        points = np.asarray(points, dtype=np.float32)
        pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
        if p is None and self.predictor is not None:
            result = self.predictor.predict(points, intensity, ring, ordered, timer)
        else:
            with timed(timer, "projection"):
                image = project_scan(points, intensity, self.sensor,
                                     ring=scan_rings(points, self.sensor, ring, ordered))
            probs = np.zeros(len(points), np.float32) if p is None else \
                np.asarray(p, dtype=np.float32)
            result = ScanResult(probs, image)
        self.insert(points, pose, result, timer)
        return result

    def insert(self, points: np.ndarray, pose: np.ndarray, result: ScanResult,
               timer: StageTimer | None = None, p: np.ndarray | None = None) -> None:
        """Insert a scan whose range image (and probabilities) exist already; ``p``
        overrides ``result.p`` (several maps can share one projection)."""
        with timed(timer, "map insertion"):
            scan = ScanResult(result.p, result.image)
            scan.add_geometry(self.no_return_beams)
            self.grid.insert_scan(points, pose, result.p if p is None else p, scan.no_return,
                                  scan.normals)
        self.scans += 1

    # -- queries -------------------------------------------------------------------------

    def static_cells(self) -> np.ndarray:
        """(M, 3) int64 cell indices of the static map (m ≥ threshold)."""
        return self.grid.static_cells().keys

    def static_points(self) -> np.ndarray:
        """(M, 3) float64 centres of the static map's cells, world frame [m]."""
        return self.grid.static_cells().centers(self.config.voxel_size)

    def reflectance(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) m = α / (α + β) of the cells holding the points; NaN where unobserved."""
        return self.grid.lookup(points_world).reflectance

    def is_static(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's cell is in the static map."""
        look = self.grid.lookup(points_world)
        cfg = self.config
        with np.errstate(invalid="ignore"):
            return (look.observed & (look.reflectance >= cfg.static_threshold)
                    & (look.alpha + look.beta >= cfg.min_observations))

    def save(self, path: str | Path) -> None:
        """Save the map (α, β and the config) as ``.npz``; reload with
        :func:`dynmap.io.mapfiles.load_map`."""
        from dynmap.io.mapfiles import save_map

        save_map(path, self.grid)

    def export(self, path: str | Path) -> int:
        """Write the static map as a ``.ply`` or ``.pcd`` point cloud (cell centres, fields
        m, alpha, beta); returns the number of points."""
        from dynmap.io.mapfiles import export_static_map

        return export_static_map(path, self.grid)
