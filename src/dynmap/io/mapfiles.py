"""Counting-grid map files: ``.npz`` save/load, and the static map as PLY or PCD point clouds.

``.npz`` layout (``format = "dynmap-counting-grid"``, ``version = 1``):

* ``keys``: (M, 3) int32 cell indices (cell of x is floor(x / voxel_size)), world frame;
* ``alpha``, ``beta``: (M,) float32;
* ``sum_p``, ``end_count``: (M,) float32, only when the map tracks probabilities;
* ``config``: the :class:`dynmap.mapping.grid.MapConfig` as a JSON string.

Cells are stored by block (blocks sorted by their x, y, z), x fastest within a block, then y,
then z: one order for one map, however it was built.

Point clouds hold one point per static cell, at the cell centre [m, world frame], with the
fields ``m`` (reflectance α / (α + β)), ``alpha``, ``beta`` and, when tracked, ``mean_p``, all
float32, written by :mod:`dynmap.io.pointcloud` (binary by default, or ASCII). A map split
into shards (``maps/<method>/shard_KK.npz``) is exported one shard at a time
(:func:`export_static_map_shards`). Every write is atomic.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_write_stream
from dynmap.io.pointcloud import write_cloud_stream, write_pcd, write_ply
from dynmap.mapping.grid import CountingGrid, GridCells, MapConfig

__all__ = [
    "export_static_map",
    "export_static_map_shards",
    "load_map",
    "save_map",
    "static_map_fields",
]

MAP_FORMAT = "dynmap-counting-grid"
MAP_VERSION = 1

# ----------------------------------------------------------------------------- .npz


def save_map(path: str | Path, grid: CountingGrid) -> None:
    """Save every observed cell of ``grid`` and its config to ``path`` (``.npz``, atomic).

    The cells go in the grid's canonical order (:meth:`CountingGrid.cell_chunks`: by block,
    then within the block), written chunk by chunk into the compressed archive, so saving
    needs no copy of the whole map."""
    track = grid.config.track_probability
    n = grid.count_observed()
    columns = [("keys", np.int32, (n, 3)), ("alpha", np.float32, (n,)),
               ("beta", np.float32, (n,))]
    if track:
        columns += [("sum_p", np.float32, (n,)), ("end_count", np.float32, (n,))]
    small = {"format": np.array(MAP_FORMAT), "version": np.array(MAP_VERSION),
             "config": np.array(grid.config.model_dump_json())}

    def write(f) -> None:
        # deflate level 1: a third faster than numpy's default 6, the file 2 % larger
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1,
                             allowZip64=True) as zf:
            for name, value in small.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as entry:
                    np.lib.format.write_array(entry, value, allow_pickle=False)
            for name, dtype, shape in columns:
                with zf.open(f"{name}.npy", "w", force_zip64=True) as entry:
                    np.lib.format.write_array_header_1_0(entry, {
                        "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                        "fortran_order": False, "shape": shape})
                    written = 0
                    for cells in grid.cell_chunks():
                        values = np.ascontiguousarray(getattr(cells, name), dtype=dtype)
                        entry.write(values.tobytes())
                        written += len(values)
                    if written != n:  # the grid changed while it was written
                        raise RuntimeError(f"{name}: wrote {written} cells of {n}")

    atomic_write_stream(path, write)


def load_map(path: str | Path) -> CountingGrid:
    """Load a map written by :func:`save_map`.

    Raises:
        DataError: missing file, not a dynmap map, unknown version, bad config or arrays.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "map file does not exist")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise DataError(path, f"not a readable .npz file ({exc})") from None
    with data:
        names = set(data.files)
        if "format" not in names or str(data["format"]) != MAP_FORMAT:
            raise DataError(path, f"not a dynmap map file (expected format {MAP_FORMAT!r})")
        version = int(data["version"]) if "version" in names else -1
        if version != MAP_VERSION:
            raise DataError(path, f"map format version {version}; this dynmap reads "
                                  f"version {MAP_VERSION}")
        missing = {"config", "keys", "alpha", "beta"} - names
        if missing:
            raise DataError(path, f"missing arrays: {', '.join(sorted(missing))}")
        try:
            config = MapConfig(**json.loads(str(data["config"])))
        except (ValidationError, json.JSONDecodeError, TypeError) as exc:
            raise DataError(path, f"invalid map config: {exc}") from None
        extra = {}
        if config.track_probability:
            if not {"sum_p", "end_count"} <= names:
                raise DataError(path, "config tracks probabilities but sum_p/end_count are "
                                      "missing")
            extra = {"sum_p": data["sum_p"], "end_count": data["end_count"]}
        try:
            return CountingGrid.from_cells(data["keys"], data["alpha"], data["beta"], config,
                                           **extra)
        except ValueError as exc:
            raise DataError(path, f"invalid map arrays: {exc}") from None


# ----------------------------------------------------------------------------- static map


def static_map_fields(grid: CountingGrid, threshold: float | None = None,
                      min_observations: int | None = None, cells: GridCells | None = None
                      ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Cell centres and per-cell fields of the static map (``cells``: the static cells,
    when already at hand).

    Returns:
        centres: (M, 3) float64 cell centres, world frame [m].
        fields: ``m``, ``alpha``, ``beta`` (and ``mean_p`` when tracked), (M,) float32 each.
    """
    if cells is None:
        cells = grid.static_cells(threshold, min_observations)
    fields = {"m": cells.reflectance, "alpha": cells.alpha, "beta": cells.beta}
    if cells.sum_p is not None:
        fields["mean_p"] = cells.mean_probability
    return cells.centers(grid.voxel_size), fields


#: static cells per chunk of a streamed export (about 40 MB of columns and records)
EXPORT_CHUNK = 1 << 20


def export_static_map(path: str | Path, grid: CountingGrid, threshold: float | None = None,
                      min_observations: int | None = None, binary: bool = True,
                      cells: GridCells | None = None) -> int:
    """Write the static map's cell centres as ``.ply`` or ``.pcd`` (chosen by the suffix).

    Binary files are written in chunks of :data:`EXPORT_CHUNK` cells
    (:func:`write_cloud_stream`), so a long run's map needs no copy of its static cells as
    points, fields and file at once (that was 520 MB at 4,500 scans).

    Args:
        cells: ``grid.static_cells(threshold, min_observations)`` when already at hand.

    Returns:
        the number of points written.
    """
    path = Path(path)
    if cells is None:
        cells = grid.static_cells(threshold, min_observations)
    if binary:
        def chunks():
            for i in range(0, max(len(cells), 1), EXPORT_CHUNK):  # one chunk at least
                yield static_map_fields(grid, cells=cells.take(slice(i, i + EXPORT_CHUNK)))

        return write_cloud_stream(path, chunks())
    centres, fields = static_map_fields(grid, cells=cells)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        write_ply(path, centres, fields, binary=False)
    elif suffix == ".pcd":
        write_pcd(path, centres, fields, encoding="ascii")
    else:
        raise ValueError(f"{path}: unknown point-cloud suffix {path.suffix!r} "
                         "(use .ply or .pcd)")
    return len(centres)


def export_static_map_shards(path: str | Path, files: Sequence[str | Path],
                             threshold: float | None = None,
                             min_observations: int | None = None) -> int:
    """Write the static map of a sharded map as one binary ``.ply`` or ``.pcd`` (by suffix),
    loading one shard at a time.

    The points are those :func:`export_static_map` writes for the merged map, shard after
    shard (each sorted by cell).

    Returns:
        the number of points written.
    """
    if not files:
        raise ValueError("no shard files to export")

    def chunks():
        for f in files:
            yield static_map_fields(load_map(f), threshold, min_observations)

    return write_cloud_stream(path, chunks())
