"""Maps split by block over shards (``--shards N``): the files, the finished shards' summaries
as a :class:`~dynmap.pipeline.mapping.results.MapStore`, and EM shard by shard.

Shard files: ``out/maps/<grid>/shard_KK.npz`` (:func:`~dynmap.io.mapfiles.save_map` each)
and ``index.json``; :func:`load_sharded_map` sums them back where a map fits one process.

EM (:func:`em_sharded`): :func:`~dynmap.mapping.em.em_static_map` iterates each cell on its
own (a beam's E-step depends only on its end cell's reflectance, the M-step is per-cell
arithmetic on the all-static α and β), so each shard can run EM independently. The only
global quantity is the stopping rule: EM stops at the first round whose largest |Δe| *over
all cells* is below ``tol``. Shards therefore first report their per-round largest changes
(one float per round), the driver takes the maximum over shards to find the round T at
which the single-process EM stops (:func:`em_rounds`), and every shard then runs exactly T
rounds. The result is bit-identical to EM on the merged map.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_write_text
from dynmap.mapping.cells import GridCells
from dynmap.mapping.grid import CountingGrid
from dynmap.mapping.parts import GridPart
from dynmap.pipeline.distributed.session import ray_module
from dynmap.pipeline.mapping.results import MapStore

__all__ = ["ShardStore", "ShardSummary", "em_rounds", "em_sharded", "load_sharded_map",
           "shard_files"]

#: tol for EM rounds whose count is fixed by the caller: above 0, below any real change (e
#: lies in [prior, 1], so a change that is not 0 is at least one float64 ulp there, ~1e-17).
_NO_TOL = 1e-300


def shard_name(shard: int) -> str:
    return f"shard_{shard:02d}.npz"


def shard_files(out: str | Path, method: str) -> list[Path]:
    """The shard files ``out/maps/<method>/shard_KK.npz`` of a sharded run, in order."""
    folder = Path(out) / "maps" / method
    index = folder / "index.json"
    if index.exists():
        return [folder / f for f in json.loads(index.read_text())["files"]]
    return sorted(folder.glob("shard_*.npz"))


def load_sharded_map(out_or_folder: str | Path, method: str | None = None) -> CountingGrid:
    """Load and sum the shards of one method (``out/maps/<method>/`` or that folder itself)
    into one :class:`CountingGrid` (for maps that fit one process)."""
    from dynmap.io.mapfiles import load_map

    folder = Path(out_or_folder) if method is None else Path(out_or_folder) / "maps" / method
    files = shard_files(folder.parent.parent, folder.name)
    if not files:
        raise DataError(folder, "no shard_KK.npz files")
    grid = load_map(files[0])
    for f in files[1:]:
        grid.add_(load_map(f))
    return grid


@dataclass
class ShardSummary:
    """What the driver keeps of one finished shard of one grid."""

    static: GridCells  # the shard's static cells (int32 keys)
    memory_bytes: int
    cells: int
    seconds: float = 0.0
    iterations: int = 0  # EM only


def static_summary(grid: CountingGrid, seconds: float = 0.0) -> ShardSummary:
    st = grid.static_cells()
    return ShardSummary(GridCells(st.keys.astype(np.int32), st.alpha, st.beta, st.sum_p,
                                  st.end_count), grid.needed_bytes, grid.num_cells, seconds)


def finish_shard(parts: dict[str, GridPart], out: str, shard: int) -> dict[str, ShardSummary]:
    """Ray task: write every grid's shard ``maps/<grid>/shard_KK.npz``; its static cells."""
    from dynmap.io.mapfiles import save_map

    res = {}
    for name, part in parts.items():
        grid = part.grid()
        folder = Path(out) / "maps" / name
        folder.mkdir(parents=True, exist_ok=True)
        save_map(folder / shard_name(shard), grid)
        res[name] = static_summary(grid)
    return res


def joined_static(parts: Sequence[ShardSummary]) -> GridCells:
    """The static cells of every shard of one grid (int64 keys, α, β)."""
    return GridCells(np.concatenate([p.static.keys for p in parts]).astype(np.int64),
                     np.concatenate([p.static.alpha for p in parts]),
                     np.concatenate([p.static.beta for p in parts]))


class ShardStore(MapStore):
    """Finished maps as shard files written by Ray tasks, with the shards' summaries."""

    def __init__(self, out: Path, shards: int, summaries: dict[str, list[ShardSummary]]):
        self.out, self.shards, self.summaries = Path(out), shards, summaries

    def save_maps(self, out: Path) -> dict[str, str]:
        """The shards are written already: write each grid's ``index.json``."""
        for name, parts in self.summaries.items():
            folder = out / "maps" / name
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(folder / "index.json", json.dumps({
                "format": "dynmap-counting-grid-shards", "shards": self.shards,
                "files": [shard_name(s) for s in range(self.shards)],
                "cells": [p.cells for p in parts],
                "static_cells": [len(p.static.keys) for p in parts]}, indent=1))
        return {m: f"maps/{m}/" for m in self.summaries}

    def export_static_map(self, path: Path, name: str, cells=None) -> int:  # read per shard
        from dynmap.io.mapfiles import export_static_map_shards

        return export_static_map_shards(path, shard_files(self.out, name))


# ----------------------------------------------------------------------------- EM


def em_history(parts: dict[str, GridPart], prior: float, max_iterations: int) -> np.ndarray:
    """Ray task: per-round largest |Δe| of EM on this shard (all rounds)."""
    from dynmap.mapping.em import em_static_map

    return em_static_map(parts["all-static"].grid(), prior=prior, tol=_NO_TOL,
                         max_iterations=max_iterations).max_change


def em_shard(parts: dict[str, GridPart], prior: float, rounds: int, out: str | None,
             shard: int) -> tuple[ShardSummary, CountingGrid | None]:
    """Ray task: exactly ``rounds`` EM rounds on this shard; write ``maps/em/shard_KK.npz``
    (``out`` given) or return the grid (``out`` None)."""
    from dynmap.io.mapfiles import save_map
    from dynmap.mapping.em import em_static_map

    t = time.perf_counter()
    em = em_static_map(parts["all-static"].grid(), prior=prior, tol=_NO_TOL,
                       max_iterations=rounds)
    summary = static_summary(em.grid, time.perf_counter() - t)
    summary.iterations = em.iterations
    if out is None:
        return summary, em.grid
    folder = Path(out) / "maps" / "em"
    folder.mkdir(parents=True, exist_ok=True)
    save_map(folder / shard_name(shard), em.grid)
    return summary, None


def em_rounds(histories: Sequence[np.ndarray], tol: float, max_iterations: int
              ) -> tuple[int, bool]:
    """The round at which EM over the union of shards stops, and whether it converged.

    Args:
        histories: per shard, the largest |Δe| of each round (run with a vanishing ``tol``:
            a shorter history means its changes became exactly 0).
    """
    h = np.zeros(max_iterations)
    for hist in histories:
        n = min(len(hist), max_iterations)
        h[:n] = np.maximum(h[:n], hist[:n])
    below = np.flatnonzero(h < tol)
    if len(below):
        return int(below[0]) + 1, True
    return max_iterations, False


def em_sharded(shards: Sequence[CountingGrid | GridPart | Any], prior: float = 0.1,
               tol: float = 1e-4, max_iterations: int = 100, out: str | Path | None = None,
               max_retries: int = 3, num_cpus: float = 1.0) -> dict[str, Any]:
    """Hähnel et al.'s EM on a map split into shards, one Ray task per shard.

    Exact: bit-identical to :func:`~dynmap.mapping.em.em_static_map` on the merged map (see
    the module docstring: cells are independent, only the stopping round is global, so it
    is agreed first from the shards' per-round changes).

    Args:
        shards: the all-static map's shards (grids, :class:`GridPart` s, or Ray object
            refs of ``{"all-static": GridPart}``). Ray must be initialised.
        out: write ``out/maps/em/shard_KK.npz`` there; None: return the shard grids.

    Returns:
        ``iterations``, ``converged``, ``summaries`` (per shard), ``grids`` (with out None).
    """
    ray = ray_module()
    opts = {"max_retries": max_retries, "num_cpus": num_cpus}
    refs = []
    for s in shards:
        if isinstance(s, CountingGrid):
            s = GridPart.of(s)
        if isinstance(s, GridPart):
            s = ray.put({"all-static": s})
        refs.append(s)
    hist = ray.get([ray.remote(em_history).options(**opts).remote(r, prior, max_iterations)
                    for r in refs])
    rounds, converged = em_rounds(hist, tol, max_iterations)
    done = ray.get([ray.remote(em_shard).options(**opts).remote(
        r, prior, rounds, None if out is None else str(out), k) for k, r in enumerate(refs)])
    return {"iterations": rounds, "converged": converged,
            "summaries": [d[0] for d in done], "grids": [d[1] for d in done]}
