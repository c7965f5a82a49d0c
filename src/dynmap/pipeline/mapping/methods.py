"""The map-building methods, one interface, one registry (:data:`REGISTRY`).

| key            | what it is                                                            |
| -------------- | --------------------------------------------------------------------- |
| `dynmap`       | counting grid with the network's (or given) probabilities              |
| `all-static`   | the same grid with p = 0: the paper's comparison map                   |
| `em`           | Hähnel et al.'s EM, started from the all-static map                    |
| `fused`        | EM with the network's p as each beam's prior: the *moving* objective's |
| `oracle`       | ground-truth probabilities (p = 1 on movable points): the upper bound  |
| `paper`        | network probabilities with the paper's exact update (preset `paper`)   |
| `paper-static` | p = 0 with the paper's exact update                                    |
| `octomap`      | OctoMap (pyoctomap), its occupied leaves                               |
| `dufomap`      | DUFOMap (dufomap), the cells of the points it keeps                    |

A method is a class with a registry key; method names are strings only at the edge (the
command line, a config file) and become :class:`MapMethod` objects in :func:`build_methods`.

Two kinds:

* **grid methods** build (or read) a counting grid that lives in the run state
  (:class:`~dynmap.pipeline.mapping.state.RunState`; methods get its ``grids`` and
  ``seconds`` dicts, grid name → grid, method key → seconds): their state is a sum over scans, so it
  is checkpointed and summed over chunks. A grid is named by :attr:`MapMethod.grid_name`;
  methods that name the same grid share it (EM reads the all-static grid);
  :meth:`MapMethod.probabilities` says which p goes in. A later method (e.g. one that fuses
  probabilities) is a subclass with its own key, grid and :meth:`probabilities`.
* **sequential methods** (the peers) keep their state in C++ objects that can be neither
  saved nor summed: they see every scan in order in one process (:meth:`MapMethod.insert`),
  are fed the finished scans again on resume, and run in one task under Ray.

Every method ends as a :class:`MethodOutcome` (its static cells, time, memory), which
:mod:`~dynmap.pipeline.mapping.results` scores and writes, whatever the method.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from dynmap.errors import DataError
from dynmap.io.frame import Frame
from dynmap.mapping.cells import GridCells
from dynmap.mapping.config import MapConfig, map_config
from dynmap.mapping.grid import CountingGrid
from dynmap.model.predictor import ScanResult
from dynmap.pipeline.mapping.config import METHOD_KEYS, MapRunConfig, check_method_keys

__all__ = ["METHODS", "REGISTRY", "MapMethod", "MappedScan", "MethodOutcome", "MethodSet",
           "build_methods", "check_method_keys", "method_label"]


@dataclass
class MappedScan:
    """One scan as every method sees it.

    Attributes:
        frame: the reader's frame (points in the sensor frame, pose sensor → world).
        result: p per point, range image, normals and no-return directions.
        truth: objective (``movable``, ``moving``) → (N,) uint8 ground truth 0 static /
            1 dynamic / 2 ignore, for the objectives the frame has labels for.
        world: (N, 3) float64 the frame's points in the world frame [m] once computed
            (the network's thread does it for labelled scans; :meth:`world_points` else).
    """

    frame: Frame
    result: ScanResult
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    world: np.ndarray | None = None

    @property
    def labels(self) -> np.ndarray | None:
        """(N,) uint8 ground truth of the movable objective (what the network predicts)."""
        return self.truth.get("movable")

    @property
    def oracle_p(self) -> np.ndarray:
        """(N,) float32 p = 1 on the ground-truth dynamic points (the movable objective's;
        the moving objective's where the data has only that, e.g. a benchmark sequence)."""
        labels = self.truth.get("movable", self.truth.get("moving"))
        if labels is None:
            raise DataError(self.frame.source, "method 'oracle' needs labelled scans")
        return (labels == 1).astype(np.float32)

    def world_points(self) -> np.ndarray:
        """(N, 3) float64 :attr:`world`, computed on first use and kept for the methods and
        the ground truth that follow."""
        if self.world is None:
            self.world = self.frame.world_points()
        return self.world

    def world_no_return(self) -> np.ndarray | None:
        """(K, 3) no-return directions rotated to the world frame, or None."""
        dirs = self.result.no_return
        return None if dirs is None else dirs @ self.frame.pose[:3, :3].T


@dataclass
class MethodOutcome:
    """What one method built.

    Attributes:
        key: the method's registry key.
        static: its static cells (int64 keys; α, β where the method has them), sorted.
        seconds: its own work over the run [s] (inference included where it needs it).
        memory_bytes: the memory the map needs (:attr:`CountingGrid.needed_bytes`; a peer's
            own figure), or NaN where the method does not report it.
        note: a remark for the table (EM's iterations, DUFOMap's memory).
        extra: more figures for ``metrics.json`` (EM: ``iterations``, ``converged``).
        grid_static: ``static`` is its map grid's :meth:`CountingGrid.static_cells` (so
            the static map's export need not find them again).
    """

    key: str
    static: GridCells
    seconds: float
    memory_bytes: float
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    grid_static: bool = False


def _keys_only(keys: np.ndarray) -> GridCells:
    keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    empty = np.zeros(len(keys), np.float32)
    return GridCells(keys, empty, empty)


class MapMethod:
    """One way to build a static map (see the module docstring)."""

    key: ClassVar[str]
    label: ClassVar[str]
    #: needs per-point probabilities from the network or probability files
    needs_p: ClassVar[bool] = False
    #: is charged for the range image and its normals (the grid methods)
    uses_image: ClassVar[bool] = True
    #: state in C++ objects: sees every scan in one process, replayed on resume
    sequential: ClassVar[bool] = False
    #: the counting grid it builds or reads (None: none)
    grid_name: ClassVar[str | None] = None
    #: the grid holding its finished map (default: :attr:`grid_name`)
    map_name: ClassVar[str | None] = None
    #: more grids it reads besides :attr:`grid_name` (built by the methods that name them,
    #: or for it where none of the run's methods does)
    reads_grids: ClassVar[tuple[str, ...]] = ()

    @property
    def map_grid(self) -> str | None:
        """Name of the grid in the run state that holds the finished map."""
        return self.map_name or self.grid_name

    def __init__(self, cfg: MapRunConfig) -> None:
        self.cfg = cfg

    def grid_config(self) -> MapConfig:
        """Settings of the grid named :attr:`grid_name`."""
        return self.cfg.mapping

    def probabilities(self, scan: MappedScan) -> np.ndarray | None:
        """(N,) p that goes into the grid (None: 0 for every point)."""
        return None

    def insert(self, scan: MappedScan) -> None:
        """Feed one scan (sequential methods; grid methods are fed through their grid)."""

    def outcome(self, grids: dict[str, CountingGrid], seconds: dict[str, float],
                frames_again: Callable[[], Iterable[Frame]]) -> MethodOutcome:
        """The finished map, from the run's grids and seconds (which it may add to)."""
        grid = grids[self.grid_name]
        return MethodOutcome(self.key, grid.static_cells(), seconds[self.key],
                             grid.needed_bytes, grid_static=self.map_grid == self.grid_name)

    def kept_mask(self, grids: dict[str, CountingGrid], outcome: MethodOutcome,
                  frame: Frame, world: np.ndarray) -> np.ndarray:
        """(N,) bool: which points of ``frame`` (``world``: its (N, 3) world points) the
        finished map keeps, i.e. its cleaned point cloud (what the Dynamic Map Benchmark
        scores). Grid methods keep a point whose cell is static (m at the threshold or
        above)."""
        return grids[self.map_grid].static_at(world)

    def kept_cell_size(self, grids: dict[str, CountingGrid]) -> float | None:
        """Edge [m] of the cells that decide :meth:`kept_mask` (a point is kept exactly when
        its cell is), or None where it is decided point by point."""
        return grids[self.map_grid].voxel_size

    def may_keep_near(self, grids: dict[str, CountingGrid], outcome: MethodOutcome,
                      frame: Frame, world: np.ndarray, radius: float) -> np.ndarray | None:
        """(N,) bool, False where no point the finished map keeps can lie within ``radius``
        of ``world``'s point (None: unknown, every point may have one). Where a cell decides
        (:meth:`kept_cell_size` > twice ``radius``), the cube of half-width ``radius`` around
        a point meets at most two cells per axis, the cells of its eight corners: when none
        of them is kept, nothing near is."""
        cell = self.kept_cell_size(grids)
        if cell is None or not 2 * radius < cell:
            return None
        near = np.zeros(len(world), dtype=bool)
        for corner in itertools.product((-radius, radius), repeat=3):
            near |= np.asarray(self.kept_mask(grids, outcome, frame, world + corner),
                               dtype=bool)
        return near


class DynmapMethod(MapMethod):
    key, label, needs_p, grid_name = "dynmap", "dynmap (predicted p)", True, "dynmap"

    def grid_config(self) -> MapConfig:
        return tracking_config(self.cfg)

    def probabilities(self, scan: MappedScan) -> np.ndarray:
        return scan.result.p


class AllStaticMethod(MapMethod):
    key, label, grid_name = "all-static", "all static (p = 0)", "all-static"


class OracleMethod(MapMethod):
    key, label, grid_name = "oracle", "ground-truth p (upper bound)", "oracle"

    def grid_config(self) -> MapConfig:
        return tracking_config(self.cfg)

    def probabilities(self, scan: MappedScan) -> np.ndarray:
        return scan.oracle_p


def tracking_config(cfg: MapRunConfig) -> MapConfig:
    """The run's map settings, with the mean p tracked where ``cfg.mean_probability_maps``
    asks for it (the maps built from probabilities)."""
    track = cfg.mapping.track_probability or cfg.mean_probability_maps
    return cfg.mapping.model_copy(update={"track_probability": track})


def _paper_config(mapping: MapConfig) -> MapConfig:
    """The paper's exact update at the run's cell size, ranges and thresholds."""
    keep = ("voxel_size", "block_size", "max_range", "min_range", "static_threshold",
            "min_observations")
    return map_config("paper", **{k: v for k, v in mapping.model_dump().items() if k in keep})


class PaperMethod(MapMethod):
    key, label, needs_p, grid_name = "paper", "predicted p, paper's exact update", True, "paper"

    def grid_config(self) -> MapConfig:
        return _paper_config(self.cfg.mapping)

    def probabilities(self, scan: MappedScan) -> np.ndarray:
        return scan.result.p


class PaperStaticMethod(MapMethod):
    key, label, grid_name = "paper-static", "p = 0, paper's exact update", "paper-static"

    def grid_config(self) -> MapConfig:
        return _paper_config(self.cfg.mapping)


class EMMethod(MapMethod):
    """Hähnel et al.'s EM on the all-static grid (shared with ``all-static``); its map is
    added to the run state's grids as ``em`` when it finishes."""

    key, label, grid_name, map_name = "em", "EM (Hähnel et al.)", "all-static", "em"

    def outcome(self, grids, seconds, frames_again) -> MethodOutcome:
        from dynmap.mapping.em import em_static_map

        t = time.perf_counter()
        em = em_static_map(grids["all-static"], prior=self.cfg.em_prior,
                           tol=self.cfg.em_tolerance, max_iterations=self.cfg.em_max_iterations)
        seconds[self.key] += time.perf_counter() - t
        grids["em"] = em.grid
        return em_outcome(em.grid.static_cells(), seconds[self.key], em.grid.needed_bytes,
                          em.iterations, em.converged)


def em_outcome(static: GridCells, seconds: float, memory_bytes: float, iterations: int,
               converged: bool) -> MethodOutcome:
    """EM's outcome (also for EM run shard by shard)."""
    return MethodOutcome(
        "em", static, seconds, memory_bytes,
        note=f"{iterations} iterations, {'converged' if converged else 'not converged'}",
        extra={"iterations": iterations, "converged": converged})


class FusedMethod(MapMethod):
    """The map of the *moving* objective (only what moved leaves the map): Hähnel et al.'s EM
    on the all-static grid with the network's probabilities as each beam's prior
    (:func:`dynmap.mapping.em.fused_static_map`): the network says *what could move*, the
    scans' own pass-throughs say *whether it did*. A parked car that no beam ever passed
    through stays; a car that drove off, whose cells later beams crossed, leaves faster
    than with plain EM. Reads the dynmap grid's per-cell mean p (the dynmap grid is built
    for it where the run has no ``dynmap`` method); its map is added to the run state's
    grids as ``fused``."""

    key, label, needs_p = "fused", "fused (EM, network prior)", True
    grid_name, map_name, reads_grids = "all-static", "fused", ("dynmap",)

    def outcome(self, grids, seconds, frames_again) -> MethodOutcome:
        from dynmap.mapping.em import fused_static_map

        t = time.perf_counter()
        res = fused_static_map(grids["all-static"], grids["dynmap"],
                               static_prior=self.cfg.em_prior,
                               movable_prior=self.cfg.fused_movable_prior,
                               tol=self.cfg.em_tolerance,
                               max_iterations=self.cfg.em_max_iterations)
        seconds[self.key] += time.perf_counter() - t
        grids["fused"] = res.grid
        out = em_outcome(res.grid.static_cells(), seconds[self.key], res.grid.memory_bytes,
                         res.iterations, res.converged)
        out.key = self.key
        return out


class _PeerMethod(MapMethod):
    """A peer mapping system (:mod:`dynmap.mapping.peers`); skipped where not installed."""

    uses_image, sequential = False, True

    def __init__(self, cfg: MapRunConfig) -> None:
        from dynmap.mapping.peers import PeerUnavailable

        super().__init__(cfg)
        self.skipped: str | None = None
        self.peer: Any = None
        try:
            self.peer = self.make_peer()
        except PeerUnavailable as exc:
            self.skipped = str(exc)

    def make_peer(self) -> Any:
        raise NotImplementedError

    def kept_cell_size(self, grids: dict[str, CountingGrid]) -> float | None:
        return None  # a peer's own rule, unless it says otherwise


class OctoMapMethod(_PeerMethod):
    key, label = "octomap", "OctoMap"

    def make_peer(self):
        from dynmap.mapping.peers import OctoMapPeer

        m = self.cfg.mapping
        return OctoMapPeer(m.voxel_size, max_range=m.max_range,
                           no_return_range=m.no_return_range)

    def insert(self, scan: MappedScan) -> None:
        self.peer.insert(scan.world_points(), scan.frame.pose[:3, 3],
                         scan.world_no_return())

    def outcome(self, grids, seconds, frames_again) -> MethodOutcome:
        return MethodOutcome(self.key, _keys_only(self.peer.static_cells()), seconds[self.key],
                             self.peer.memory_bytes)

    def kept_mask(self, grids: dict[str, CountingGrid], outcome: MethodOutcome,
                  frame: Frame, world: np.ndarray) -> np.ndarray:
        """OctoMap's own classification: a point is kept when its leaf is occupied."""
        return _in_cells(world, outcome.static.keys, self.peer.voxel_size)

    def kept_cell_size(self, grids: dict[str, CountingGrid]) -> float | None:
        return self.peer.voxel_size


class DufoMapMethod(_PeerMethod):
    key, label = "dufomap", "DUFOMap"

    def make_peer(self):
        from dynmap.mapping.peers import DufoMapPeer

        return DufoMapPeer(self.cfg.mapping.voxel_size)

    def insert(self, scan: MappedScan) -> None:
        self.peer.insert(scan.world_points(), scan.frame.pose)

    def outcome(self, grids, seconds, frames_again) -> MethodOutcome:
        """DUFOMap labels the points of every scan again once it has seen them all."""
        t = time.perf_counter()
        self.peer.finish()
        keys = []
        self._static_points: dict[int, np.ndarray] = {}
        for frame in frames_again():
            world = frame.world_points()
            static = self.peer.dynamic_labels(world, frame.pose) == 0
            self._static_points[frame.index] = static  # its own labels, for kept_mask
            keys.append(np.unique(np.floor(world[static] / self.peer.voxel_size)
                                  .astype(np.int64), axis=0))
        static = np.unique(np.concatenate(keys), axis=0) if keys else np.zeros((0, 3),
                                                                              np.int64)
        seconds[self.key] += time.perf_counter() - t
        return MethodOutcome(self.key, _keys_only(static), seconds[self.key],
                             float("nan"), note="memory not reported by dufomap")

    def kept_mask(self, grids: dict[str, CountingGrid], outcome: MethodOutcome,
                  frame: Frame, world: np.ndarray) -> np.ndarray:
        """DUFOMap's own point labels (``segment``): its static points are kept."""
        cached = getattr(self, "_static_points", {}).get(frame.index)
        if cached is not None and len(cached) == len(world):
            return cached
        return self.peer.dynamic_labels(world, frame.pose) == 0


def _in_cells(points_world: np.ndarray, cells: np.ndarray, voxel_size: float) -> np.ndarray:
    from dynmap.mapping.cells import pack_keys

    keys = np.floor(np.asarray(points_world) / voxel_size).astype(np.int64)
    return np.isin(pack_keys(keys), pack_keys(cells)) if len(cells) else \
        np.zeros(len(keys), bool)


#: every method, by registry key, in the order the peers are reported
REGISTRY: dict[str, type[MapMethod]] = {cls.key: cls for cls in (
    DynmapMethod, AllStaticMethod, EMMethod, FusedMethod, OracleMethod, PaperMethod,
    PaperStaticMethod, OctoMapMethod, DufoMapMethod)}
METHODS = tuple(REGISTRY)
if METHODS != METHOD_KEYS:  # the configuration accepts exactly the registered keys
    raise ImportError(f"method registry {METHODS} and MapRunConfig's keys {METHOD_KEYS} differ")


def method_label(key: str) -> str:
    """The table label of a method key (the key itself for unknown ones)."""
    cls = REGISTRY.get(key)
    return cls.label if cls is not None else key


class MethodSet:
    """The methods of one run, in the run's order (peers last, in registry order, as the
    results report them), and the grids they need.

    Attributes:
        methods: key → method, the peers that are not installed left out.
        skipped: key → why (a peer that is not installed).
    """

    def __init__(self, cfg: MapRunConfig, keys: Iterable[str] | None = None) -> None:
        keys = check_method_keys(cfg.methods if keys is None else keys)
        order = [k for k in keys if not REGISTRY[k].sequential] + \
            [k for k in REGISTRY if k in keys and REGISTRY[k].sequential]
        self.methods: dict[str, MapMethod] = {}
        self.skipped: dict[str, str] = {}
        for key in order:
            method = REGISTRY[key](cfg)
            if getattr(method, "skipped", None):
                self.skipped[key] = method.skipped
            else:
                self.methods[key] = method

    def __iter__(self):
        return iter(self.methods.values())

    @property
    def keys(self) -> list[str]:
        return list(self.methods)

    @property
    def needs_p(self) -> bool:
        return any(m.needs_p for m in self)

    @property
    def grid_methods(self) -> list[MapMethod]:
        return [m for m in self if not m.sequential]

    @property
    def sequential(self) -> list[MapMethod]:
        return [m for m in self if m.sequential]

    def grids(self) -> dict[str, tuple[MapConfig, MapMethod]]:
        """Grid name → (settings, the first method that names it, which decides its p);
        a grid only read by a method (:attr:`MapMethod.reads_grids`) is owned by the
        registered method that names it."""
        out: dict[str, tuple[MapConfig, MapMethod]] = {}
        for m in self.grid_methods:
            if m.grid_name is not None and m.grid_name not in out:
                out[m.grid_name] = (m.grid_config(), m)
        for m in self.grid_methods:
            for name in m.reads_grids:
                if name not in out:
                    owner = next(cls for cls in REGISTRY.values() if cls.grid_name == name
                                 and cls.map_name is None)(m.cfg)
                    out[name] = (owner.grid_config(), owner)
        return out

    def new_grids(self, threads: int = 1) -> dict[str, CountingGrid]:
        """Empty grids, one per grid name, inserting with ``threads`` threads."""
        return {name: CountingGrid(cfg, threads=threads)
                for name, (cfg, _) in self.grids().items()}

    def sharing(self, grid_name: str) -> list[str]:
        """Keys of the methods charged for inserting into ``grid_name`` (those that build it
        or read it)."""
        return [m.key for m in self.grid_methods
                if m.grid_name == grid_name or grid_name in m.reads_grids]

    def charge(self, seconds: dict[str, float], dt: float, *, needs_p: bool = False) -> None:
        """Add ``dt`` seconds of shared per-scan work to the methods that use it: the
        network's to those that need p (``needs_p``), the range image's to those that use it."""
        for m in self:
            if (m.needs_p if needs_p else m.uses_image):
                seconds[m.key] += dt

    def main(self) -> str | None:
        """The method whose map is exported as ``static_map.ply``/``.pcd``: the first with a
        counting grid of its own."""
        return next((m.key for m in self.grid_methods if m.map_grid is not None), None)

    def outcomes(self, grids: dict[str, CountingGrid], seconds: dict[str, float],
                 frames_again: Callable[[], Iterable[Frame]]) -> dict[str, MethodOutcome]:
        """Every method's finished map, in the run's order (``grids``: the run state's,
        EM adds its map there; ``seconds``: the run state's, finishing work is added)."""
        return {m.key: m.outcome(grids, seconds, frames_again) for m in self}


def build_methods(cfg: MapRunConfig, keys: Iterable[str] | None = None) -> MethodSet:
    """The :class:`MethodSet` of ``cfg.methods`` (or of ``keys``)."""
    return MethodSet(cfg, keys)
