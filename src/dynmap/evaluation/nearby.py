"""The kernels behind :class:`~dynmap.evaluation.benchmark.PointRuleAccumulator`: which query
points have another point within a distance, with the queries bucketed in cells and the
other points streamed past them (numba), so nothing but the queries is held.

Queries are sorted by cell (cells of ``cell_size`` ≥ the distance, packed as in
:mod:`~dynmap.evaluation.cell_counts`), a hash table maps a cell's key to its run of
queries; a streamed point looks in its own cell and the 26 around it, and each cell counts
the queries in it still unanswered, so answered cells cost one lookup.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dynmap.evaluation.cell_counts import (
    _BITS,
    _EMPTY,
    _LIMIT,
    _MASK,
    _find_or_insert,
    _find_slot,
    pack_cells,
)

__all__ = ["QueryCells"]


@njit(cache=True, nogil=True)
def _fill_table(cell_keys, keys, values, bits):
    used = np.zeros(1, np.int64)
    for i in range(cell_keys.shape[0]):
        h = _find_or_insert(cell_keys[i], keys, used, bits)
        values[h] = i


@njit(cache=True, nogil=True)
def _find(key, keys, values, bits):
    """The value stored for ``key``, or -1."""
    h = _find_slot(key, keys, bits)
    return values[h] if h >= 0 else np.int64(-1)


#: coarse cells of 2^COARSE query cells per axis: a streamed point far from every query
#: costs one lookup there instead of 27
COARSE = 3


@njit(cache=True, nogil=True)
def _mark_kernel(points, cell_size, threshold, keys, values, bits, starts, queries, found,
                 remaining, coarse_keys, coarse_values, coarse_bits):
    """Mark every query within ``threshold`` of one of ``points`` (Euclidean, float64, a
    distance of exactly the threshold counts); returns how many it newly marked."""
    marked = 0
    for i in range(points.shape[0]):
        px = np.float64(points[i, 0])
        py = np.float64(points[i, 1])
        pz = np.float64(points[i, 2])
        kx = np.int64(np.floor(px / cell_size)) + _LIMIT
        ky = np.int64(np.floor(py / cell_size)) + _LIMIT
        kz = np.int64(np.floor(pz / cell_size)) + _LIMIT
        if kx < 1 or ky < 1 or kz < 1 or kx >= _MASK or ky >= _MASK or kz >= _MASK:
            continue  # beyond every query's neighbourhood (queries were range-checked)
        ckey = ((kx >> COARSE) << (2 * _BITS)) | ((ky >> COARSE) << _BITS) | (kz >> COARSE)
        if _find(ckey, coarse_keys, coarse_values, coarse_bits) < 0:
            continue  # no query's neighbourhood reaches this coarse cell
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    key = ((kx + dx) << (2 * _BITS)) | ((ky + dy) << _BITS) | (kz + dz)
                    c = _find(key, keys, values, bits)
                    if c < 0 or remaining[c] == 0:
                        continue
                    for q in range(starts[c], starts[c + 1]):
                        if found[q]:
                            continue
                        ex = np.float64(queries[q, 0]) - px
                        ey = np.float64(queries[q, 1]) - py
                        ez = np.float64(queries[q, 2]) - pz
                        if np.sqrt(ex * ex + ey * ey + ez * ez) <= threshold:
                            found[q] = True
                            remaining[c] -= 1
                            marked += 1
    return marked


def _table(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """A hash table of unique packed ``keys`` → their index, at a load of at most 0.7."""
    bits = max(4, int(np.ceil(np.log2(max(len(keys), 1) / 0.7 + 1))))
    table = np.full(1 << bits, _EMPTY, np.int64)
    values = np.zeros(1 << bits, np.int64)
    _fill_table(keys, table, values, bits)
    return table, values, bits


class QueryCells:
    """Query points bucketed by cell, answered by points streamed past them.

    Args:
        queries: (Q, 3) float32 query points [m] (their order is kept in :attr:`found`).
        threshold: the distance [m] within which a streamed point answers a query.
    """

    def __init__(self, queries: np.ndarray, threshold: float) -> None:
        q = np.ascontiguousarray(queries, dtype=np.float32).reshape(-1, 3)
        self.threshold = float(threshold)
        # ≥ the distance with room, so an answer lies in one of the 27 cells around a query
        self.cell_size = max(1.5 * self.threshold, 1e-6)
        cells = np.floor(q.astype(np.float64) / self.cell_size).astype(np.int64)
        if len(cells) and (np.abs(cells).max() >= _LIMIT - 2):
            raise ValueError(f"query points beyond ±{(_LIMIT - 2) * self.cell_size:.0f} m "
                             "cannot be bucketed at this threshold")
        cell_keys = pack_cells(cells)
        order = np.argsort(cell_keys, kind="stable")
        self._order = order
        self.queries = q[order]
        sorted_keys = cell_keys[order]
        starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) \
            if len(sorted_keys) else np.zeros(0, np.int64)
        unique = sorted_keys[starts]
        self.starts = np.r_[starts, len(sorted_keys)].astype(np.int64)
        self.remaining = np.diff(self.starts).astype(np.int64)
        self.keys, self.values, self.bits = _table(unique)
        # the coarse cells that the 27-cell neighbourhood of some query cell reaches (two
        # per axis at most: the neighbourhood spans 3 cells, a coarse cell 2^COARSE)
        cells = np.stack([(unique >> (2 * _BITS)) & _MASK, (unique >> _BITS) & _MASK,
                          unique & _MASK], axis=1)
        coarse = [((cells[:, 0] + dx) >> COARSE) << (2 * _BITS)
                  | ((cells[:, 1] + dy) >> COARSE) << _BITS | ((cells[:, 2] + dz) >> COARSE)
                  for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)]
        coarse = np.unique(np.concatenate(coarse)) if len(unique) else unique
        self.coarse_keys, self.coarse_values, self.coarse_bits = _table(coarse)
        self._found = np.zeros(len(q), dtype=bool)

    def mark(self, points: np.ndarray) -> int:
        """Answer the queries within the threshold of ``points`` ((K, 3) [m], rounded to
        float32); returns how many were newly answered."""
        if not len(self._found):
            return 0
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        return int(_mark_kernel(pts, self.cell_size, self.threshold, self.keys, self.values,
                                self.bits, self.starts, self.queries, self._found,
                                self.remaining, self.coarse_keys, self.coarse_values,
                                self.coarse_bits))

    @property
    def found(self) -> np.ndarray:
        """(Q,) bool, in the order the queries were given: answered so far."""
        out = np.empty_like(self._found)
        out[self._order] = self._found
        return out
