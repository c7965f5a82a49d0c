"""Exact voxel traversal of line segments (Amanatides & Woo 1987).

Cells are the half-open boxes ``[i v, (i + 1) v) x [j v, (j + 1) v) x [k v, (k + 1) v)`` of a
regular grid with edge ``v`` [m] whose corner lies at the world origin; the cell of a point
``x`` is ``floor(x / v)`` per axis (computed in float64).

For a segment from ``origin`` to ``end``:

* the **end cell** is the cell containing ``end``;
* the **traversed cells** are every other cell that holds a piece of the segment of positive
  length, in the order the segment visits them, each exactly once.

Consequences of that definition, all covered by the tests: where the segment passes exactly
through a cell edge or corner, the cells it only touches in that edge or point are *not*
traversed (the traversal steps the tied axes together); an origin lying exactly on a cell face
with the segment leaving towards negative coordinates starts in the cell below that face; a
zero-length segment traverses nothing; a segment lying in a cell face belongs to the cells
above the face (the ``floor`` convention).

Implementation: the classic incremental DDA, but with every axis's next crossing time scaled
by the product of the non-zero direction components, so no division is needed and crossings
that tie in exact arithmetic also tie in floating point for inputs on a dyadic grid. Each axis
counts down the cells it still has to cross and stops once it reaches the end cell's index, so
the walk always ends in exactly the end cell, whatever the rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "Traversal",
    "cell_centers",
    "cell_of",
    "traverse",
    "traverse_many",
]


@njit(cache=True, inline="always")
def _axis_setup(o: float, e: float, v: float):
    """Start index, end index, step sign and distance to the first crossed face of one axis."""
    d = e - o
    if d < 0.0:
        # Leaving towards negative coordinates from exactly on a face: start in the cell below.
        i0 = np.int64(np.ceil(o / v)) - 1
    else:
        i0 = np.int64(np.floor(o / v))
    j = np.int64(np.floor(e / v))
    if j > i0:
        s = 1
        n = (i0 + 1) * v - o
    elif j < i0:
        s = -1
        n = o - i0 * v
    else:
        s = 0
        n = 0.0
    if n < 0.0:
        n = 0.0
    return i0, j, s, n, abs(d)


@njit(cache=True, inline="always")
def _dda_setup(ox, oy, oz, ex, ey, ez, v):
    """Everything the stepping loop needs: start cell, signs, cells left per axis and the
    scaled crossing times ``T`` and their increments ``dT`` (``inf`` for axes that never step)."""
    ix, jx, sx, nx, ax = _axis_setup(ox, ex, v)
    iy, jy, sy, ny, ay = _axis_setup(oy, ey, v)
    iz, jz, sz, nz, az = _axis_setup(oz, ez, v)
    # Scaling every crossing time t_a = n_a / |d_a| by the product of the non-zero |d|
    # removes the division and keeps exact ties exact.
    fx = ax if ax > 0.0 else 1.0
    fy = ay if ay > 0.0 else 1.0
    fz = az if az > 0.0 else 1.0
    px = fy * fz
    py = fx * fz
    pz = fx * fy
    rx = abs(jx - ix)
    ry = abs(jy - iy)
    rz = abs(jz - iz)
    inf = np.inf
    tx = nx * px if rx > 0 else inf
    ty = ny * py if ry > 0 else inf
    tz = nz * pz if rz > 0 else inf
    return (ix, iy, iz, sx, sy, sz, rx, ry, rz, tx, ty, tz, v * px, v * py, v * pz,
            jx, jy, jz)


@njit(cache=True)
def _traverse_into(ox, oy, oz, ex, ey, ez, v, out, start):
    """Write the traversed cells of one segment into ``out[start:]``; return how many."""
    (ix, iy, iz, sx, sy, sz, rx, ry, rz, tx, ty, tz, dtx, dty, dtz,
     _jx, _jy, _jz) = _dda_setup(ox, oy, oz, ex, ey, ez, v)
    inf = np.inf
    k = start
    remaining = rx + ry + rz
    while remaining > 0:
        out[k, 0] = ix
        out[k, 1] = iy
        out[k, 2] = iz
        k += 1
        t = tx
        if ty < t:
            t = ty
        if tz < t:
            t = tz
        if tx == t:
            ix += sx
            rx -= 1
            remaining -= 1
            tx = tx + dtx if rx > 0 else inf
        if ty == t:
            iy += sy
            ry -= 1
            remaining -= 1
            ty = ty + dty if ry > 0 else inf
        if tz == t:
            iz += sz
            rz -= 1
            remaining -= 1
            tz = tz + dtz if rz > 0 else inf
    return k - start


@njit(cache=True)
def _traverse_batch(origins, ends, v):
    n = ends.shape[0]
    bound = 0
    for i in range(n):
        bound += (abs(np.int64(np.floor(ends[i, 0] / v)) - np.int64(np.floor(origins[i, 0] / v)))
                  + abs(np.int64(np.floor(ends[i, 1] / v))
                        - np.int64(np.floor(origins[i, 1] / v)))
                  + abs(np.int64(np.floor(ends[i, 2] / v))
                        - np.int64(np.floor(origins[i, 2] / v))) + 3)
    cells = np.empty((bound, 3), dtype=np.int64)
    offsets = np.empty(n + 1, dtype=np.int64)
    end_cells = np.empty((n, 3), dtype=np.int64)
    offsets[0] = 0
    k = 0
    for i in range(n):
        k += _traverse_into(origins[i, 0], origins[i, 1], origins[i, 2],
                            ends[i, 0], ends[i, 1], ends[i, 2], v, cells, k)
        offsets[i + 1] = k
        for a in range(3):
            end_cells[i, a] = np.int64(np.floor(ends[i, a] / v))
    return cells[:k].copy(), offsets, end_cells


@dataclass(frozen=True)
class Traversal:
    """Traversed cells of many segments in compressed form.

    Attributes:
        cells: (K, 3) int64 traversed cell indices of all segments, concatenated in order.
        offsets: (N + 1,) int64; segment ``i`` owns ``cells[offsets[i]:offsets[i + 1]]``.
        end_cells: (N, 3) int64 cell of each segment's end point.
    """

    cells: np.ndarray
    offsets: np.ndarray
    end_cells: np.ndarray

    def of(self, i: int) -> np.ndarray:
        """(K_i, 3) int64 traversed cells of segment ``i``."""
        return self.cells[self.offsets[i]:self.offsets[i + 1]]


def _as_points(name: str, arr, n: int | None = None) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if n is not None and len(a) != n:
        raise ValueError(f"{name} has {len(a)} rows, expected {n}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains {int((~np.isfinite(a)).any(axis=1).sum())} rows "
                         "with NaN or infinite coordinates")
    return np.ascontiguousarray(a)


def _check_voxel(voxel_size: float) -> float:
    v = float(voxel_size)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"voxel_size must be a positive number [m], got {voxel_size!r}")
    return v


def traverse(origin, end, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Cells one segment crosses.

    Args:
        origin: (3,) start point, world frame [m].
        end: (3,) end point, world frame [m].
        voxel_size: cell edge [m].

    Returns:
        cells: (K, 3) int64 traversed cells in visiting order, without the end cell.
        end_cell: (3,) int64 cell containing ``end``.
    """
    o = _as_points("origin", np.reshape(np.asarray(origin, dtype=np.float64), (-1, 3)), 1)
    e = _as_points("end", np.reshape(np.asarray(end, dtype=np.float64), (-1, 3)), 1)
    t = traverse_many(o, e, voxel_size)
    return t.cells, t.end_cells[0]


def traverse_many(origins, ends, voxel_size: float) -> Traversal:
    """Cells crossed by N segments.

    Args:
        origins: (3,) one start for all segments, or (N, 3) one per segment; world frame [m].
        ends: (N, 3) end points, world frame [m].
        voxel_size: cell edge [m].

    Raises:
        ValueError: wrong shapes, NaN/inf coordinates, non-positive voxel size.
    """
    v = _check_voxel(voxel_size)
    e = _as_points("ends", ends)
    o = np.asarray(origins, dtype=np.float64)
    if o.shape == (3,):
        o = np.broadcast_to(o, e.shape)
    o = _as_points("origins", o, len(e))
    cells, offsets, end_cells = _traverse_batch(o, e, v)
    return Traversal(cells, offsets, end_cells)


def cell_of(points, voxel_size: float) -> np.ndarray:
    """(N, 3) int64 cell index ``floor(x / v)`` of (N, 3) points [m] (float64 arithmetic)."""
    v = _check_voxel(voxel_size)
    p = _as_points("points", points)
    return np.floor(p / v).astype(np.int64)


def cell_centers(keys, voxel_size: float) -> np.ndarray:
    """(N, 3) float64 centres [m] of (N, 3) integer cell indices."""
    v = _check_voxel(voxel_size)
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3:
        raise ValueError(f"keys must have shape (N, 3), got {k.shape}")
    return (k.astype(np.float64) + 0.5) * v
