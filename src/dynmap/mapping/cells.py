"""Flat per-cell arrays of a map (:class:`GridCells`), values at query points
(:class:`PointLookup`), cell-key packing and block sharding, and the input checks of the
grid's public methods. Plain numpy: no numba here."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.geometry import rotation_error
from dynmap.mapping.kernels import BITS as _BITS
from dynmap.mapping.kernels import LIMIT as _LIMIT
from dynmap.mapping.kernels import MASK as _MASK
from dynmap.mapping.kernels import _block_runs_kernel

__all__ = ["GridCells", "PointLookup", "block_runs", "block_shard", "in_sorted", "key_codes",
           "key_order", "mean_probability_per_cell", "pack_keys", "surface_free_fraction"]


@dataclass(frozen=True)
class GridCells:
    """Flat per-cell arrays of (part of) a map.

    Attributes:
        keys: (M, 3) int64 cell indices (cell of point x is floor(x / voxel_size)).
        alpha: (M,) float32 weighted number of beams that ended in the cell.
        beta: (M,) float32 number of beams that passed through it (plus the p of ends).
        sum_p: (M,) float32 sum of p over end points, or None (track_probability off).
        end_count: (M,) float32 number of end points, or None.
    """

    keys: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    sum_p: np.ndarray | None = None
    end_count: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def reflectance(self) -> np.ndarray:
        """(M,) float32 m = alpha / (alpha + beta); NaN where nothing was observed."""
        total = self.alpha + self.beta
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, self.alpha / total, np.float32(np.nan)).astype(np.float32)

    @property
    def mean_probability(self) -> np.ndarray:
        """(M,) float32 mean predicted p of the end points per cell; NaN where none ended."""
        if self.sum_p is None or self.end_count is None:
            raise ValueError("per-cell probabilities were not tracked "
                             "(MapConfig.track_probability is off)")
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.end_count > 0, self.sum_p / self.end_count,
                            np.float32(np.nan)).astype(np.float32)

    def centers(self, voxel_size: float) -> np.ndarray:
        """(M, 3) float64 cell centres, world frame [m]."""
        return (self.keys.astype(np.float64) + 0.5) * voxel_size

    def take(self, index) -> GridCells:
        """The cells ``index`` selects (an index array, a mask or a slice), every field."""
        return GridCells(self.keys[index], self.alpha[index], self.beta[index],
                         None if self.sum_p is None else self.sum_p[index],
                         None if self.end_count is None else self.end_count[index])

    def sorted(self) -> GridCells:
        """The same cells in lexicographic key order (x, then y, then z)."""
        return self.take(key_order(self.keys))


@dataclass(frozen=True)
class PointLookup:
    """Map values at query points.

    Attributes:
        alpha, beta: (N,) float32; 0 where the cell was never observed.
        reflectance: (N,) float32 m = alpha / (alpha + beta); NaN where never observed.
        observed: (N,) bool, alpha + beta > 0.
        keys: (N, 3) int64 cells of the query points.
    """

    alpha: np.ndarray
    beta: np.ndarray
    reflectance: np.ndarray
    observed: np.ndarray
    keys: np.ndarray


# ----------------------------------------------------------------------------- helpers


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """(M, 3) integer cell (or block) indices -> (M,) int64 unique codes (for set operations).

    Each index must lie in [-2^20, 2^20).
    """
    k = np.asarray(keys).astype(np.int64, copy=False)
    if k.ndim != 2 or k.shape[1] != 3:
        raise ValueError(f"keys must have shape (M, 3), got {k.shape}")
    if k.size and (k.min() < -_LIMIT or k.max() >= _LIMIT):
        raise ValueError(f"cell indices must lie in [-{_LIMIT}, {_LIMIT}) to be packed")
    m = np.int64(_MASK)
    return ((k[:, 0] & m) << (2 * _BITS)) | ((k[:, 1] & m) << _BITS) | (k[:, 2] & m)


def in_sorted(codes: np.ndarray, sorted_codes: np.ndarray) -> np.ndarray:
    """(K,) bool: which of ``codes`` are in the sorted ``sorted_codes`` (a binary search
    each: no sorted copy of both, as ``np.isin`` makes)."""
    if not len(sorted_codes):
        return np.zeros(len(codes), bool)
    at = np.minimum(np.searchsorted(sorted_codes, codes), len(sorted_codes) - 1)
    return sorted_codes[at] == codes


def block_runs(keys: np.ndarray, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """The runs of consecutive cells that share a block, in (K, 3) integer cells (the
    order :meth:`CountingGrid.changed_cells` lists them: block by block).

    Args:
        shift: log2 of the block edge in cells (block = cell >> shift).

    Returns:
        starts: (R + 1,) int64, run r is cells ``starts[r]:starts[r + 1]``;
        blocks: (R,) int64 :func:`pack_keys` codes of the runs' blocks.
    """
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3 or not np.issubdtype(k.dtype, np.integer):
        raise ValueError(f"keys must be an (K, 3) integer array, got {k.dtype} {k.shape}")
    return _block_runs_kernel(np.ascontiguousarray(k), int(shift))


def block_shard(block_keys: np.ndarray, n_shards: int) -> np.ndarray:
    """(B,) int64 shard index in [0, n_shards) of (B, 3) block coordinates.

    Deterministic (splitmix64 of the packed coordinates), independent of insertion order and
    platform, and spreads neighbouring blocks over shards.
    """
    if n_shards < 1:
        raise ValueError(f"n_shards must be at least 1, got {n_shards}")
    x = pack_keys(block_keys).astype(np.uint64)
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x % np.uint64(n_shards)).astype(np.int64)


def mean_probability_per_cell(points_world, p, voxel_size: float
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean predicted dynamic probability of the end points in each cell (paper Fig. 4).

    Args:
        points_world: (N, 3) end points, world frame [m] (e.g. all scans concatenated).
        p: (N,) dynamic probability per point in [0, 1].
        voxel_size: cell edge [m].

    Returns:
        keys: (M, 3) int64 cells holding at least one point, sorted.
        mean_p: (M,) float32 mean p.
        count: (M,) int64 number of points.
    """
    pts = _check_points("points_world", points_world)
    pp = _check_probability(p, len(pts))
    keys = np.floor(pts / float(voxel_size)).astype(np.int64)
    uniq, inverse, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse.ravel(), weights=pp.astype(np.float64), minlength=len(uniq))
    return uniq, (sums / np.maximum(count, 1)).astype(np.float32), count.astype(np.int64)


def surface_free_fraction(points, normals, margin: float) -> np.ndarray:
    """(N,) float32 fraction of each beam, from the sensor, that may clear cells (eq. 2).

    A beam from the sensor (the origin of ``points``' frame) to the point e on a surface of
    normal n is at distance (1 - t) |n · e| from the surface's tangent plane at parameter
    t ∈ [0, 1]; cells it enters closer than ``margin`` to that plane may hold the surface
    itself, so only t < 1 - margin / |n · e| clears. Where the normal is unknown (zero
    length or NaN) the surface is taken to be horizontal (n = z), the common grazing case
    of outdoor scans (far ground), which is the cautious choice there.

    Args:
        points: (N, 3) end points relative to the sensor origin [m].
        normals: (N, 3) normals in the same frame, or None (all unknown).
        margin: protected distance from the surface [m].
    """
    e = np.asarray(points, dtype=np.float64)
    dist = np.abs(e[:, 2])
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != e.shape:
            raise ValueError(f"normals must be {e.shape}, got {n.shape}")
        length = np.linalg.norm(n, axis=1)
        ok = np.isfinite(length) & (length > 1e-9)
        dist[ok] = np.abs(np.einsum("ij,ij->i", e[ok], n[ok])) / length[ok]
    with np.errstate(divide="ignore"):
        free = 1.0 - margin / dist
    return np.clip(free, 0.0, 1.0).astype(np.float32)


def _check_points(name: str, points, keep_float32: bool = False) -> np.ndarray:
    """(N, 3) finite points as contiguous float64 (``keep_float32``: float32 stays float32,
    which the insertion kernels convert exactly, without a float64 copy of the scan)."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    dtype = np.float32 if keep_float32 and a.dtype == np.float32 else np.float64
    a = np.ascontiguousarray(a, dtype=dtype)
    if not np.isfinite(a).all():  # whole-array check first: the per-row one is 30x slower
        bad = int((~np.isfinite(a).all(axis=1)).sum())
        raise ValueError(f"{name} has {bad} rows with NaN or infinite coordinates; "
                         "drop them first")
    return a


def _check_probability(p, n: int) -> np.ndarray:
    a = np.asarray(p)
    if a.ndim != 1 or len(a) != n:
        raise ValueError(f"p must have shape ({n},) (one probability per point), got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if n and not (np.isfinite(a).all() and a.min() >= 0.0 and a.max() <= 1.0):
        bad = ~(np.isfinite(a) & (a >= 0.0) & (a <= 1.0))
        raise ValueError(f"p must lie in [0, 1]; {int(bad.sum())} values do not "
                         f"(e.g. {a[bad][:3].tolist()})")
    return a


def _check_pose(pose) -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be a (4, 4) sensor-to-world transform, got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("pose contains NaN or infinite values")
    err, det = rotation_error(T)
    if err > 1e-3 or det < 0:
        raise ValueError(f"pose rotation is not a rotation (|R R^T - I| = {err:.2g})")
    return T


def key_codes(keys: np.ndarray) -> np.ndarray | None:
    """(M,) int64 codes of (M, 3) integer cells whose order is the cells' (x, y, z) order,
    or None when the cells' extent needs more than 63 bits (a map thousands of km wide)."""
    cols = [np.ascontiguousarray(keys[:, i], dtype=np.int64) for i in range(3)]
    lo = [int(c.min()) if len(c) else 0 for c in cols]
    bits = [max(1, (int(c.max()) - m).bit_length()) if len(c) else 1
            for c, m in zip(cols, lo, strict=True)]
    if sum(bits) > 63:
        return None
    return ((cols[0] - lo[0]) << (bits[1] + bits[2])) | ((cols[1] - lo[1]) << bits[2]) \
        | (cols[2] - lo[2])


def key_order(keys: np.ndarray) -> np.ndarray:
    """Stable order of (M, 3) integer cells by (x, y, z). Timsort finds already sorted runs,
    so ordering concatenated sorted parts is cheap; one int64 code per cell is all it needs
    besides the order itself."""
    codes = key_codes(keys)
    if codes is None:
        return np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    return np.argsort(codes, kind="stable")
