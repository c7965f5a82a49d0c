"""A map as flat arrays of its observed cells (:class:`GridPart`): what travels between
processes and what partial maps are summed as.

The counting map is additive (α and β are sums over beams), so the map of many scans is the
sum of the maps of its parts; :meth:`GridPart.merge` adds parts cell by cell on the flat
arrays and :meth:`GridPart.split` cuts a part by block (:func:`block_shard`, as
:meth:`CountingGrid.partition` does), so a map can be summed and written in shards.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dynmap.mapping.cells import block_shard, key_codes, key_order
from dynmap.mapping.config import MapConfig
from dynmap.mapping.grid import CountingGrid

__all__ = ["GridPart"]


@dataclass
class GridPart:
    """A map (or part of one) as flat arrays of its observed cells: what travels between Ray
    tasks. Independent of the grid's capacity and of its per-scan scratch arrays, so about
    20 bytes per observed cell (28 with tracked probabilities).

    Parts are kept in key order (x, then y, then z): a merge of sorted parts is a merge of
    sorted runs (a stable sort finds them), about ten times cheaper than sorting afresh.

    Attributes:
        config: the map's settings.
        keys: (M, 3) int32 cell indices (cell of x is floor(x / voxel_size)), world frame,
            unique, sorted.
        alpha, beta: (M,) float32.
        sum_p, end_count: (M,) float32 when ``config.track_probability``, else None.
    """

    config: MapConfig
    keys: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    sum_p: np.ndarray | None = None
    end_count: np.ndarray | None = None

    @classmethod
    def of(cls, grid: CountingGrid) -> GridPart:
        """The observed cells of ``grid``, in key order."""
        c = grid.to_cells(sort=False)
        part = cls(grid.config, c.keys.astype(np.int32), c.alpha, c.beta, c.sum_p,
                   c.end_count)
        return part._take(key_order(part.keys))

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.keys, self.alpha, self.beta, self.sum_p,
                                          self.end_count) if a is not None))

    def grid(self) -> CountingGrid:
        """The part as a :class:`CountingGrid`."""
        return CountingGrid.from_cells(self.keys, self.alpha, self.beta, self.config,
                                       self.sum_p, self.end_count)

    def _take(self, sel: np.ndarray) -> GridPart:
        return GridPart(self.config, self.keys[sel], self.alpha[sel], self.beta[sel],
                        None if self.sum_p is None else self.sum_p[sel],
                        None if self.end_count is None else self.end_count[sel])

    def split(self, n_shards: int) -> list[GridPart]:
        """Split by block (:func:`block_shard` of each cell's block, as
        :meth:`CountingGrid.partition` does); the parts (still sorted) add up to this one."""
        if n_shards == 1:
            return [self]
        shift = int(self.config.block_size).bit_length() - 1
        shard = block_shard(self.keys.astype(np.int64) >> shift, n_shards)
        return [self._take(shard == s) for s in range(n_shards)]

    @staticmethod
    def merge(parts: Sequence[GridPart]) -> GridPart:
        """The sum of parts of the same map (α, β and p sums added cell by cell), its cells
        in key order (x, then y, then z).

        Sort and reduce on the flat arrays: no grid is built, so a merge needs about
        60 bytes per input cell on top of its inputs (a :class:`CountingGrid` of the sum
        would take 100-200 bytes per observed cell). Values of one cell are added in float32
        in the order of ``parts``.
        """
        if not parts:
            raise ValueError("nothing to merge")
        cfg = parts[0].config
        for p in parts[1:]:
            if p.config != cfg:
                raise ValueError("cannot merge parts of maps with different settings")
        if len(parts) == 1:
            return parts[0]
        keys = np.concatenate([p.keys for p in parts])
        if len(keys) == 0:
            return parts[0]
        codes = key_codes(keys)
        if codes is not None:
            order = np.argsort(codes, kind="stable")
            sc = codes[order]
            start = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
        else:
            order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
            sk = keys[order]
            start = np.flatnonzero(np.r_[True, (sk[1:] != sk[:-1]).any(axis=1)])
        sel = order[start]

        def summed(name):
            if getattr(parts[0], name) is None:
                return None
            v = np.concatenate([getattr(p, name) for p in parts])[order]
            return np.add.reduceat(v, start) if len(v) else v

        return GridPart(cfg, keys[sel], summed("alpha"), summed("beta"), summed("sum_p"),
                        summed("end_count"))
