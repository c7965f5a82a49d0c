"""The counting grid map of the static world (paper section III-B, METHOD.md §4).

Every cell holds two float32 counters: α, the (weighted) number of beams that ended in it, and
β, the number of beams that passed through it. For one beam from the sensor origin, with
predicted dynamic probability ``p``, traversing cells ``1 … k-1`` and ending in cell ``k``:

* ``β_j += 1`` for every traversed cell ``j`` (eq. 2), maximum-range beams included;
* if the beam is not a maximum-range measurement, ``α_k += 1 - p`` and ``β_k += p`` (eqs. 3, 4);
* a maximum-range beam updates no end cell.

The reflectance of a cell is ``m = α / (α + β)`` (eq. 1); the static map is the set of cells with
``m ≥ static_threshold`` (0.5) that at least ``min_observations`` beams touched. With ``p = 0``
for every beam this is the paper's "all points static" baseline. Cells and the traversal are
defined in :mod:`dynmap.mapping.traversal`.

Storage: cells are grouped in cubic blocks of ``block_size³`` cells (8³ by default) allocated only
where a beam writes, so memory follows the observed volume, not the bounding box. Blocks live in
contiguous numpy arrays (``alpha``/``beta`` of shape ``(capacity · block_size³,)``, the cells of
a block x fastest, so a near-horizontal beam stays within a cache line for several steps) and
an open-addressing hash table (linear probing, Fibonacci hashing of the packed block
coordinates, load ≤ 0.5) maps block coordinates to block slots. The insertion kernels
(:mod:`dynmap.mapping.insertion`) walk each beam with block-local coordinates and look the
hash table up only when the walk enters another block (and the start block once per scan
origin). Arrays grow by an eighth between beams, never during one, so a beam is never applied
twice; they are resized in place (``realloc``), so growing never holds two copies of the map. β is
float32: its integer counts are exact up to 2^24 ≈ 16.7 M beams per cell (only cells next to a
sensor that stands still for hours reach that, and they stay free either way).

Memory: 8 bytes per cell of every allocated block (4 KB per 8³ block), 8 more per cell for the
optional probability sums, and with ``hit_precedence`` one bit per cell (a 64-byte mask per
block, valid for the scan it was set in) plus buffers the size of one scan (the marked cells'
β, 4 bytes each, and the listed end cells, 12 bytes a point). Long no-return beams fan out
over a large, sparsely observed volume (the sky), which is why ``no_return_range`` exists.

Options beyond the paper (off by default): ``hit_precedence`` (OctoMap's rule that a scan's hit
cells get no β from the same scan's pass-throughs, which keeps ground cells that grazing beams
cross) and ``track_probability`` (per-cell mean p for the Fig. 4 picture).

Threads: with ``threads=2`` one scan's beams are inserted by two threads that own disjoint
cells and each apply their updates in beam order (:mod:`dynmap.mapping.insertion`), so every
cell sees the same float32 additions in the same order as with one thread: the map is the same
bit for bit, whatever the thread count.

Checkpoints: :meth:`CountingGrid.changed_cells` gives the cells of every block within reach of
the scans inserted since :meth:`CountingGrid.mark_changes`, and :meth:`CountingGrid.set_cells`
replays them.
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.mapping.cells import (
    GridCells,
    PointLookup,
    _check_points,
    _check_pose,
    _check_probability,
    block_shard,
    key_order,
    mean_probability_per_cell,
    pack_keys,
    surface_free_fraction,
)
from dynmap.mapping.config import MAP_PRESETS, MapConfig, map_config
from dynmap.mapping.insertion import (
    ALL,
    LOWER,
    UPPER,
    apply_listed_ends,
    beam_ends,
    insert_beams,
    keep_stamped,
    merge_private_blocks,
    split_balance,
    stamp_hits,
)
from dynmap.mapping.kernels import (
    EMPTY,
    ENDS,
    LIMIT,
    OBSERVED,
    STATIC,
    _accumulate_cells_kernel,
    _add_blocks_kernel,
    _count_block_cells_kernel,
    _count_observed_blocks_kernel,
    _fill_block_cells_kernel,
    _flat_index_kernel,
    _rebuild_table,
    _static_at_kernel,
)

__all__ = [
    "MAP_PRESETS",
    "CountingGrid",
    "GridCells",
    "MapConfig",
    "PointLookup",
    "block_shard",
    "map_config",
    "mean_probability_per_cell",
    "pack_keys",
    "surface_free_fraction",
]

_EMPTY_DIRS = np.zeros((0, 3), dtype=np.float64)
_EMPTY_P = np.zeros(0, dtype=np.float32)
_NO_NORMALS = np.zeros((0, 3), dtype=np.float32)
#: the private-allocation argument of a one-thread insertion (none)
_NO_PRIVATE = (np.zeros(1, np.int64), np.zeros(1, np.int32), np.zeros(1, np.int64), 0, 0)
_NO_ENDS = (np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(1, np.int64))
_POOL: list = []


def _cell_values(cfg: MapConfig, keys, alpha, beta, sum_p, end_count) -> tuple:
    """Checked (keys int64, alpha, beta, sum_p, end_count float32, has_p) of flat cells."""
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3 or not np.issubdtype(k.dtype, np.integer):
        raise ValueError(f"keys must be an (M, 3) integer array, got {k.dtype} {k.shape}")
    k = np.ascontiguousarray(k, dtype=np.int64)
    m = len(k)

    def vals(name, x):
        a = np.asarray(x)
        if a.shape != (m,):
            raise ValueError(f"{name} must have shape ({m},), got {a.shape}")
        a = np.ascontiguousarray(a, dtype=np.float32)
        if m and (not np.isfinite(a).all() or a.min() < 0):
            raise ValueError(f"{name} must be finite and non-negative")
        return a

    a = vals("alpha", alpha)
    b = vals("beta", beta)
    has_p = sum_p is not None and end_count is not None
    if cfg.track_probability and not has_p:
        raise ValueError("config.track_probability is on but sum_p/end_count are missing")
    sp = vals("sum_p", sum_p) if has_p else _EMPTY_P
    cnt = vals("end_count", end_count) if has_p else _EMPTY_P
    if m:
        pack_keys(k >> (int(cfg.block_size).bit_length() - 1))  # range check
    return k, a, b, sp, cnt, has_p


def _helper_pool():
    """The thread that runs the second half of two-thread insertions (one per process)."""
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor

        _POOL.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="dynmap-grid"))
    return _POOL[0]


# ----------------------------------------------------------------------------- the map


class CountingGrid:
    """Sparse 3D grid of α (ends) and β (pass-throughs) per cell; see the module docstring.

    Args:
        config: map settings; defaults to :class:`MapConfig` ().
        capacity_blocks: initial block capacity (grows by half as needed).
        threads: threads one scan's insertion may use (1 or 2; see
            :mod:`dynmap.mapping.insertion`); the map is the same bit for bit.
    """

    #: scans with fewer beams are inserted by one thread (starting a second costs more)
    parallel_min_beams = 8192
    #: blocks a thread may allocate in one round of a two-thread insertion
    private_blocks = 8192

    def __init__(self, config: MapConfig | None = None, capacity_blocks: int = 1024,
                 threads: int = 1) -> None:
        self.config = config if config is not None else MapConfig()
        self._shift = int(self.config.block_size).bit_length() - 1
        self._ncell = 1 << (3 * self._shift)
        self._words = max(1, self._ncell // 64)  # 64-bit words of a block's hit mask
        self._nblk = np.zeros(1, dtype=np.int64)
        self._scan_id = 0  # scans inserted; the hit masks are valid for one scan id
        self._origins: list[np.ndarray] = []  # sensor origins since mark_changes()
        self._all_changed = True
        self.threads = int(threads)
        cap = max(16, int(capacity_blocks))
        self._cap = cap
        track = self.config.track_probability
        prec = self.config.hit_precedence
        self._alpha = np.zeros(cap * self._ncell, dtype=np.float32)
        self._beta = np.zeros(cap * self._ncell, dtype=np.float32)
        self._sum_p = np.zeros(cap * self._ncell if track else 0, dtype=np.float32)
        self._end_count = np.zeros(cap * self._ncell if track else 0, dtype=np.float32)
        self._blocks = np.zeros((cap, 3), dtype=np.int32)
        self._masks = np.zeros(cap * self._words if prec else 0, dtype=np.uint64)
        self._mask_scan = np.zeros(cap if prec else 0, dtype=np.int32)
        self._bits = max(4, int(math.ceil(math.log2(2 * cap))))
        self._table_keys = np.full(1 << self._bits, EMPTY, dtype=np.int64)
        self._table_vals = np.zeros(1 << self._bits, dtype=np.int32)
        self._private = None  # per-thread allocation tables of a two-thread insertion
        # hit precedence: the blocks a scan marked, and the β of their marked cells
        self._stamped = np.zeros(1024 if prec else 0, np.int64)
        self._saved = np.zeros(1 << 16 if prec else 0, np.float32)
        self._ends: list[tuple] | None = None  # the end cells the walks list (per thread)
        # each beam's world end, kind, weight and free share (beam_ends), reused scan to scan
        self._beam_ends = np.zeros((0, 3), np.float64)
        self._beam_kind = np.zeros(0, np.uint8)
        self._beam_weight = np.zeros(0, np.float32)
        self._beam_free = np.zeros(0, np.float32)

    # -- storage ---------------------------------------------------------------------------

    def _arrays(self) -> tuple:
        """The arrays the kernels take (:mod:`dynmap.mapping.insertion`, ``G``)."""
        return (self._alpha, self._beta, self._sum_p, self._end_count, self._blocks,
                self._nblk, self._table_keys, self._table_vals, self._masks, self._mask_scan)

    def _grow(self, min_cap: int) -> None:
        """Enlarge the block capacity to at least ``min_cap`` (by an eighth, so at most a
        ninth of the allocation is unused: at 4,500 scans that is 250 MB, not the 500 a
        quarter left), keeping contents.

        The arrays are resized in place where nothing else holds them (``realloc``: large
        blocks move by remapping pages, so growing needs no second copy of the map, and a
        small step costs little); the block table is rebuilt only when its size changes."""
        if min_cap <= self._cap:
            return
        cap = max(int(min_cap), self._cap + self._cap // 8)
        for name, per_block in (("_alpha", self._ncell), ("_beta", self._ncell),
                                ("_sum_p", self._ncell), ("_end_count", self._ncell),
                                ("_masks", self._words), ("_mask_scan", 1), ("_blocks", 1)):
            if getattr(self, name).size:
                self._resize(name, cap * per_block)
        self._cap = cap
        bits = max(4, int(math.ceil(math.log2(2 * cap))))
        if bits != self._bits:  # slots do not move: a table of the same size stays valid
            self._bits = bits
            self._table_keys, self._table_vals = _rebuild_table(self._blocks, self.num_blocks,
                                                                bits)

    def _resize(self, name: str, n: int) -> None:
        """Grow array attribute ``name`` to ``n`` rows, zero-filled: in place when this grid
        holds the only reference (``ndarray.resize``), else by copying."""
        a = getattr(self, name)
        setattr(self, name, None)  # so that ``a`` is the only reference left
        shape = (n, *a.shape[1:])
        try:
            a.resize(shape, refcheck=True)
        except ValueError:  # someone holds a view: copy
            out = np.zeros(shape, dtype=a.dtype)
            out[:len(a)] = a
            a = out
        setattr(self, name, a)

    # -- properties ------------------------------------------------------------------------

    @property
    def voxel_size(self) -> float:
        return float(self.config.voxel_size)

    @property
    def block_size(self) -> int:
        return int(self.config.block_size)

    @property
    def num_blocks(self) -> int:
        """Allocated blocks."""
        return int(self._nblk[0])

    @property
    def num_cells(self) -> int:
        """Observed cells (alpha + beta > 0; :meth:`count_observed` also counts cells with
        only ends)."""
        return self._count(track_ends=False)

    @property
    def needed_bytes(self) -> int:
        """Bytes the map needs (the "map MB" of the tables): per block that holds an observed
        cell, its cells' counters (α, β; Σp and end count when tracked), its hit mask (one
        bit per cell and the scan it belongs to, with hit precedence), its entry in the
        block list and in a hash table at load factor 1/2. Unlike :attr:`memory_bytes` it
        does not depend on the capacity allocated so far, so a map built in one go, resumed
        from a checkpoint or merged from parts needs the same, and shards add up to the
        whole."""
        n = self.num_blocks
        if n == 0:
            return 0
        blocks = int(_count_observed_blocks_kernel(self._alpha, self._beta, n, self._ncell))
        per_cell = 8 + (8 if self.config.track_probability else 0)
        per_block = 3 * 4 + 2 * (8 + 4)  # int32 block coordinates; 2 × (int64 key, int32 slot)
        if self.config.hit_precedence:
            per_block += 8 * self._words + 4  # uint64 mask words, int32 scan id
        return blocks * (self._ncell * per_cell + per_block)

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the map's arrays (allocated capacity, not just used blocks)."""
        return int(sum(a.nbytes for a in self._arrays() if isinstance(a, np.ndarray)))

    def block_keys(self) -> np.ndarray:
        """(B, 3) int64 coordinates of the allocated blocks (block = cell >> log2(block_size))."""
        return self._blocks[:self.num_blocks].astype(np.int64)

    def __repr__(self) -> str:
        return (f"CountingGrid(voxel_size={self.voxel_size}, blocks={self.num_blocks}, "
                f"cells={self.num_cells}, {self.memory_bytes / 2**20:.1f} MB)")

    # -- insertion -------------------------------------------------------------------------

    @property
    def _no_return_range(self) -> float:
        nr = self.config.no_return_range
        return float(self.config.max_range if nr is None else nr)

    def _check_extent(self, origin: np.ndarray) -> None:
        # Every beam is cut at max_range, so no cell lies farther than this from the origin.
        limit = (LIMIT - 2) * self.block_size * self.voxel_size
        reach = float(np.abs(origin).max()) + max(self.config.max_range, self._no_return_range)
        if reach >= limit:
            raise ValueError(f"the sensor origin plus max_range ({reach:.0f} m) exceeds the "
                             f"map's extent ({limit:.0f} m at voxel_size {self.voxel_size} m, "
                             f"block_size {self.block_size})")

    def _run(self, rot, trans, transform, pts, pp, dirs, normals) -> None:
        cfg = self.config
        if not cfg.insert_no_return_beams:
            dirs = _EMPTY_DIRS
        if normals is None or cfg.surface_margin <= 0:
            normals = _NO_NORMALS
        total = len(pts) + len(dirs)
        if len(self._beam_kind) < total:
            size = max(total, 2 * len(self._beam_kind))
            self._beam_ends = np.empty((size, 3), np.float64)
            self._beam_kind = np.empty(size, np.uint8)
            self._beam_weight = np.empty(size, np.float32)
            self._beam_free = np.empty(size, np.float32)
        ends3, kind, weight, free = (self._beam_ends[:total], self._beam_kind[:total],
                                     self._beam_weight[:total], self._beam_free[:total])
        margin = float(cfg.surface_margin)
        beam_ends(rot, trans, transform, pts, pp, dirs, normals, margin, float(cfg.max_range),
                  float(cfg.min_range), cfg.far_points_as_max_range, self._no_return_range,
                  ends3, kind, weight, free)
        # what insert_beams reads of each beam
        beams = (float(cfg.voxel_size), trans, margin, ends3, kind, weight, free)
        self._scan_id += 1
        self._origins.append(np.array(trans, dtype=np.float64))
        two = self.threads > 1 and total >= self.parallel_min_beams
        ends = [_NO_ENDS, _NO_ENDS]
        if cfg.hit_precedence:
            nstamped = self._stamp(ends3, kind, len(pts))
            ends = self._end_lists(len(pts), 2 if two else 1)
        if two:
            balance = split_balance(beams[0], trans, ends3, kind)
            axis = int(abs(balance[2] - balance[3]) < abs(balance[0] - balance[1]))
            self._insert_two_threads(beams, axis, ends)
        else:
            self._insert(beams, ends[0])
        if cfg.hit_precedence:  # the marked cells get no β from the walks, then the ends
            keep_stamped(self._arrays(), self._shift, self._stamped, nstamped, self._saved,
                         True)
            for cells, p, n in ends[:2 if two else 1]:
                apply_listed_ends(self._beta, cells, p, int(n[0]))

    def _end_lists(self, n: int, threads: int) -> list[tuple]:
        """Per thread, room to list ``n`` end cells (:func:`insert_beams`' ``E``)."""
        if self._ends is None or len(self._ends[0][0]) < n or len(self._ends) < threads:
            size = max(n, 1024)
            self._ends = [(np.empty(size, np.int64), np.empty(size, np.float32),
                           np.zeros(1, np.int64)) for _ in range(threads)]
        for _, _, count in self._ends:
            count[0] = 0
        return self._ends

    def _stamp(self, ends, kind, npts: int) -> int:
        """Mark this scan's hits (:func:`stamp_hits`; ``ends``, ``kind`` of
        :func:`beam_ends`, the first ``npts`` beams are the points) and save the β of the
        marked cells; returns the number of blocks marked."""
        reach = (2 * int(self.config.hit_inflation) + 1) ** 3
        nstamped = np.zeros(1, np.int64)
        start = 0
        while start < npts:
            start = stamp_hits(self._arrays(), self._bits, self._shift, self._cap,
                               self._scan_id, int(self.config.hit_inflation),
                               float(self.config.voxel_size), ends, kind, npts, start,
                               self._stamped, nstamped)
            if start < npts:
                if nstamped[0] + reach > len(self._stamped):
                    self._stamped = np.resize(self._stamped, 2 * len(self._stamped) + reach)
                else:
                    self._grow(self._cap + 27 * 64)
        n = int(nstamped[0])
        count = keep_stamped(self._arrays(), self._shift, self._stamped, n, self._saved, False)
        if count < 0:  # more marked cells than ever before: a larger buffer, then save
            self._saved = np.empty(max(-count, 2 * len(self._saved)), np.float32)
            keep_stamped(self._arrays(), self._shift, self._stamped, n, self._saved, False)
        return n

    def _insert(self, beams, ends) -> None:
        """All beams on this thread."""
        total = len(beams[4])
        start = 0
        while True:
            start = insert_beams(self._arrays(), self._bits, self._shift, self._cap,
                                 self.config.track_probability, ends, _NO_PRIVATE, 0, *beams,
                                 0, ALL, start)
            if start >= total:
                return
            self._grow(self._cap + 64)

    def _private_tables(self):
        if self._private is None:
            bits = int(2 * self.private_blocks - 1).bit_length()
            self._private = [(np.full(1 << bits, EMPTY, np.int64), np.zeros(1 << bits, np.int32),
                              np.zeros(1, np.int64), bits) for _ in range(2)]
        return self._private

    def _insert_two_threads(self, beams, axis: int, ends) -> None:
        """The lower part (:mod:`dynmap.mapping.insertion`) on this thread, the upper part on
        the helper thread, each allocating blocks privately, in rounds of at most
        ``private_blocks`` new blocks each, merged after every round."""
        total = len(beams[4])
        pos = [0, 0]
        tables = self._private_tables()
        while pos[0] < total or pos[1] < total:
            budget = min(self.private_blocks, (self._cap - self.num_blocks) // 2)
            if budget < 256:
                self._grow(self._cap + 2 * self.private_blocks)
                continue
            privates = []
            for t, (keys, vals, count, bits) in enumerate(tables):
                keys.fill(EMPTY)
                count[0] = 0
                privates.append((keys, vals, count, bits, self.num_blocks + t * budget))

            args = (self._arrays(), self._bits, self._shift, self._cap,
                    self.config.track_probability)
            helper = _helper_pool().submit(insert_beams, *args, ends[1], privates[1], budget,
                                           *beams, axis, UPPER, pos[1]) \
                if pos[1] < total else None
            end0 = insert_beams(*args, ends[0], privates[0], budget, *beams, axis, LOWER,
                                pos[0]) if pos[0] < total else total
            end1 = helper.result() if helper is not None else total
            merge_private_blocks(self._arrays(), self._bits, self._shift,
                                 self.config.track_probability, privates[1][4],
                                 int(tables[0][2][0]), int(tables[1][2][0]))
            pos = [end0, end1]

    def _prepare(self, points, p, no_return_dirs):
        pts = _check_points("points", points, keep_float32=True)
        pp = _check_probability(p, len(pts)) if p is not None else np.zeros(len(pts),
                                                                            np.float32)
        if no_return_dirs is None:
            dirs = _EMPTY_DIRS
        else:
            dirs = _check_points("no_return_dirs", no_return_dirs)
            norm = np.linalg.norm(dirs, axis=1)
            if len(dirs) and norm.min() < 1e-9:
                raise ValueError("no_return_dirs contains zero-length directions")
            dirs = np.ascontiguousarray(dirs / norm[:, None])
        return pts, pp, dirs

    def _normals(self, normals, n: int):
        if normals is None or self.config.surface_margin <= 0:
            return None
        nrm = np.asarray(normals)
        if nrm.shape != (n, 3):
            raise ValueError(f"normals must be {(n, 3)}, got {nrm.shape}")
        return np.ascontiguousarray(nrm, dtype=np.float32)

    def insert_scan(self, points, pose, p=None, no_return_dirs=None, normals=None) -> None:
        """Insert one scan given in the sensor frame.

        Args:
            points: (N, 3) end points, sensor frame [m] (float32 or float64).
            pose: (4, 4) sensor-to-world transform; the beams start at its translation.
            p: (N,) dynamic probability per point in [0, 1]; None means 0 (all static).
            no_return_dirs: (K, 3) directions without a return, sensor frame (normalised
                here), inserted as maximum-range beams; None for none.
            normals: (N, 3) surface normals at the points, sensor frame (any sign, any
                length; zero or NaN rows = unknown), used with ``surface_margin``; None = all
                unknown (surfaces are then taken as horizontal, see
                :func:`surface_free_fraction`).

        Raises:
            ValueError: wrong shapes, NaN/inf, p outside [0, 1], bad pose.
        """
        T = _check_pose(pose)
        pts, pp, dirs = self._prepare(points, p, no_return_dirs)
        rot = np.ascontiguousarray(T[:3, :3])
        trans = np.ascontiguousarray(T[:3, 3])
        self._check_extent(trans)
        self._run(rot, trans, True, pts, pp, dirs, self._normals(normals, len(pts)))

    def insert_world(self, points_world, origin, p=None, no_return_dirs=None,
                     normals=None) -> None:
        """Insert one scan whose points are already in the world frame.

        Args:
            points_world: (N, 3) end points, world frame [m].
            origin: (3,) sensor origin, world frame [m].
            p: (N,) dynamic probability per point in [0, 1]; None means 0 (all static).
            no_return_dirs: (K, 3) directions without a return, world frame (normalised here).
            normals: (N, 3) surface normals, world frame (see :meth:`insert_scan`).

        Raises:
            ValueError: wrong shapes, NaN/inf, p outside [0, 1].
        """
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"origin must be 3 finite coordinates, got {origin!r}")
        pts, pp, dirs = self._prepare(points_world, p, no_return_dirs)
        self._check_extent(o)
        self._run(np.eye(3), np.ascontiguousarray(o), False, pts, pp, dirs,
                  self._normals(normals, len(pts)))

    # -- combination -----------------------------------------------------------------------

    def _check_compatible(self, other: CountingGrid) -> None:
        if not isinstance(other, CountingGrid):
            raise TypeError(f"can only add a CountingGrid, got {type(other).__name__}")
        if other.voxel_size != self.voxel_size or other.block_size != self.block_size:
            raise ValueError(f"maps differ in voxel_size/block_size: {self.voxel_size}/"
                             f"{self.block_size} vs {other.voxel_size}/{other.block_size}")

    def add_(self, other: CountingGrid) -> CountingGrid:
        """Add ``other``'s α and β (and p sums where both track them) into this map, in place.

        Maps of parts of a sequence add up to the map of the whole (β exactly; α up to float32
        rounding of the sums). Returns ``self``.
        """
        self._check_compatible(other)
        self._all_changed = True
        n_o = other.num_blocks
        self._grow(self.num_blocks + n_o)
        _add_blocks_kernel(self._alpha, self._beta, self._sum_p, self._end_count,
                           self.config.track_probability, self._blocks, self._nblk,
                           self._table_keys, self._table_vals, self._bits, self._shift,
                           other._alpha, other._beta, other._sum_p, other._end_count,
                           other.config.track_probability, other._blocks, n_o)
        return self

    def __add__(self, other: CountingGrid) -> CountingGrid:
        return self.copy().add_(other)

    def copy(self) -> CountingGrid:
        """A deep copy with the same configuration."""
        out = CountingGrid(self.config, capacity_blocks=max(16, self.num_blocks))
        out.add_(self)
        return out

    # -- flat arrays -----------------------------------------------------------------------

    def to_cells(self, sort: bool = True, ends_only: bool = False,
                 key_dtype=np.int64) -> GridCells:
        """Every observed cell (alpha + beta > 0, or any p tracked there) as flat arrays.

        Args:
            sort: order the cells by key (x, y, z); otherwise block allocation order.
            ends_only: only the cells where beams ended (needs ``track_probability``).
            key_dtype: the keys' integer type (int32 halves them; cells fit it).
        """
        if ends_only and not self.config.track_probability:
            raise ValueError("end cells are only known with track_probability")
        return self._block_cells(np.arange(self.num_blocks, dtype=np.int64), key_dtype,
                                 mode=ENDS if ends_only else OBSERVED, sort=sort)

    def _block_cells(self, sel: np.ndarray, key_dtype=np.int64, mode: int = OBSERVED,
                     threshold: float = 0.0, min_observations: float = 0.0,
                     sort: bool = False) -> GridCells:
        """The cells of blocks ``sel`` (indices into the block table) that ``mode`` selects
        (observed, with ends, or static: :data:`~dynmap.mapping.kernels.OBSERVED`, …), in
        storage order (as :meth:`to_cells` gives them unsorted) or sorted by key; kernels
        select them, so nothing the size of the whole storage is allocated; keys of
        ``key_dtype`` (int32 for files, whose keys are int32)."""
        track = self.config.track_probability
        sel = np.ascontiguousarray(sel, dtype=np.int64)
        thr, mo = np.float32(threshold), np.float32(min_observations)
        n = _count_block_cells_kernel(sel, self._alpha, self._beta, self._end_count, track,
                                      self._shift, mode, thr, mo)
        keys = np.empty((n, 3), dtype=key_dtype)
        a, b = np.empty(n, np.float32), np.empty(n, np.float32)
        sp = np.empty(n if track else 0, np.float32)
        cnt = np.empty(n if track else 0, np.float32)
        _fill_block_cells_kernel(sel, self._blocks, self._alpha, self._beta, self._sum_p,
                                 self._end_count, track, self._shift, keys, a, b, sp, cnt,
                                 mode, thr, mo)
        if sort and n:
            order = key_order(keys)
            keys = keys[order]
            a, b = a[order], b[order]
            if track:
                sp, cnt = sp[order], cnt[order]
        return GridCells(keys, a, b, sp if track else None, cnt if track else None)

    def cell_chunks(self, chunk_blocks: int = 1024, key_dtype=np.int32):
        """Every observed cell (as :meth:`to_cells`), in chunks of ``chunk_blocks`` blocks,
        in a canonical order: blocks sorted by their (x, y, z), the cells of a block x
        fastest, then y, then z. Same map, same order, whatever order the blocks were
        allocated in (one process, resumed, merged); only a chunk is held at a time.

        Yields:
            :class:`GridCells` with keys of ``key_dtype``.
        """
        order = key_order(self._blocks[:self.num_blocks].astype(np.int64))
        for start in range(0, len(order), chunk_blocks):
            yield self._block_cells(order[start:start + chunk_blocks], key_dtype)

    def count_observed(self) -> int:
        """Cells :meth:`to_cells` and :meth:`cell_chunks` give (α + β > 0, or an end)."""
        return self._count(track_ends=self.config.track_probability)

    def _count(self, track_ends: bool) -> int:
        return int(_count_block_cells_kernel(
            np.arange(self.num_blocks, dtype=np.int64), self._alpha, self._beta,
            self._end_count, track_ends, self._shift))

    def _cells_at(self, flat: np.ndarray, sort: bool) -> GridCells:
        """The cells at flat storage indices ``flat``: about 60 bytes per cell at the peak
        (sorted: 90), so that a map of tens of millions of cells can be written out."""
        shift = self._shift
        lmask = (1 << shift) - 1
        blk = self._blocks[flat >> (3 * shift)]
        keys = np.empty((len(flat), 3), dtype=np.int64)
        local = flat & (self._ncell - 1)  # cells are stored x fastest, then y, then z
        for axis in range(3):
            keys[:, axis] = blk[:, axis]
            keys[:, axis] <<= shift
            keys[:, axis] += (local >> (axis * shift)) & lmask
        del blk, local
        if sort and len(flat):
            order = key_order(keys)
            keys = keys[order]
            flat = flat[order]
            del order
        track = self.config.track_probability
        return GridCells(keys, self._alpha[flat], self._beta[flat],
                         self._sum_p[flat] if track else None,
                         self._end_count[flat] if track else None)

    @classmethod
    def from_cells(cls, keys, alpha, beta, config: MapConfig | None = None,
                   sum_p=None, end_count=None) -> CountingGrid:
        """Build a map from flat arrays (duplicate keys are summed).

        Args:
            keys: (M, 3) int32/int64 cell indices.
            alpha, beta: (M,) non-negative finite values.
            config: map settings (voxel and block size must be those the keys refer to).
            sum_p, end_count: (M,) per-cell p sums and end counts, needed (and only kept)
                when ``config.track_probability`` is on.
        """
        cfg = config if config is not None else MapConfig()
        values = _cell_values(cfg, keys, alpha, beta, sum_p, end_count)
        shift = int(cfg.block_size).bit_length() - 1
        blocks = len(np.unique(pack_keys(values[0] >> shift))) if len(values[0]) else 0
        grid = cls(cfg, capacity_blocks=max(16, blocks))
        grid._put(*values, overwrite=False)
        return grid

    def set_cells(self, cells: GridCells) -> None:
        """Set α, β (and the p sums) of the given cells (e.g. :meth:`changed_cells` of a
        checkpoint being replayed), allocating their blocks where needed."""
        self._put(*_cell_values(self.config, cells.keys, cells.alpha, cells.beta, cells.sum_p,
                                cells.end_count), overwrite=True)

    def _put(self, k, a, b, sp, cnt, has_p, overwrite: bool) -> None:
        self._all_changed = True
        start = 0
        while True:
            start = _accumulate_cells_kernel(
                self._alpha, self._beta, self._sum_p, self._end_count,
                self.config.track_probability, self._blocks, self._nblk, self._cap,
                self._table_keys, self._table_vals, self._bits, self._shift, k, a, b, sp, cnt,
                has_p, overwrite, start)
            if start >= len(k):
                return
            self._grow(self._cap + 1)

    # -- changes (checkpoints) -------------------------------------------------------------

    def mark_changes(self) -> None:
        """Start a new change set: :meth:`changed_cells` reports what changes after this."""
        self._origins = []
        self._all_changed = False

    def changed_cells(self, key_dtype=np.int64) -> GridCells:
        """The observed cells of every block that may have changed since
        :meth:`mark_changes` (unsorted; all observed cells before the first mark and after
        :meth:`add_`, :meth:`from_cells` or :meth:`set_cells`).

        The blocks within reach of a scan inserted since: those inside the box around its
        sensor origins grown by the longest beam (``max_range``, ``no_return_range``) and the
        hit inflation, so the kernels need not record their writes. ``key_dtype``: the
        keys' type (int32 for checkpoint files).
        """
        if self._all_changed:
            return self._block_cells(np.arange(self.num_blocks), key_dtype)
        if not self._origins:
            return self._block_cells(np.zeros(0, np.int64), key_dtype)
        cfg = self.config
        reach = max(cfg.max_range, self._no_return_range) \
            + (cfg.hit_inflation + 2) * cfg.voxel_size
        origins = np.stack(self._origins)
        edge = self.block_size * self.voxel_size
        blocks = self._blocks[:self.num_blocks].astype(np.float64) * edge
        near = ((blocks + edge >= origins.min(axis=0) - reach)
                & (blocks <= origins.max(axis=0) + reach)).all(axis=1)
        return self._block_cells(np.flatnonzero(near), key_dtype)

    def partition(self, n_parts: int) -> list[CountingGrid]:
        """Split the map into ``n_parts`` maps by block (see :func:`block_shard`).

        Every block goes to exactly one part; the parts add up to this map.
        """
        shard = block_shard(self.block_keys(), n_parts)
        parts = []
        for s in range(n_parts):
            sel = np.flatnonzero(shard == s)
            part = CountingGrid(self.config, capacity_blocks=max(16, len(sel)))
            cells = (sel[:, None] * self._ncell + np.arange(self._ncell)[None, :]).ravel()
            nc = len(cells)
            part._alpha[:nc] = self._alpha[cells]
            part._beta[:nc] = self._beta[cells]
            if self.config.track_probability:
                part._sum_p[:nc] = self._sum_p[cells]
                part._end_count[:nc] = self._end_count[cells]
            part._blocks[:len(sel)] = self._blocks[sel]
            part._nblk[0] = len(sel)
            part._table_keys, part._table_vals = _rebuild_table(part._blocks, len(sel),
                                                                part._bits)
            parts.append(part)
        return parts

    # -- queries ---------------------------------------------------------------------------

    def _flat_index(self, keys: np.ndarray) -> np.ndarray:
        k = np.ascontiguousarray(keys, dtype=np.int64)
        return _flat_index_kernel(k, self._table_keys, self._table_vals, self._bits,
                                  self._shift)

    def static_cells(self, threshold: float | None = None,
                     min_observations: int | None = None) -> GridCells:
        """The static map: cells with m ≥ threshold and alpha + beta ≥ min_observations.

        Args:
            threshold: defaults to ``config.static_threshold``.
            min_observations: defaults to ``config.min_observations``.

        Returns:
            the static cells, sorted by key.
        """
        thr = self.config.static_threshold if threshold is None else float(threshold)
        mo = self.config.min_observations if min_observations is None else min_observations
        # alpha >= thr * total  <=>  m >= thr, without dividing by zero.
        return self._block_cells(np.arange(self.num_blocks, dtype=np.int64), mode=STATIC,
                                 threshold=thr, min_observations=mo, sort=True)

    def lookup_cells(self, keys) -> PointLookup:
        """α, β and m of (N, 3) integer cells; unobserved cells give 0, 0, NaN, False."""
        k = np.asarray(keys)
        if k.ndim != 2 or k.shape[1] != 3 or not np.issubdtype(k.dtype, np.integer):
            raise ValueError(f"keys must be an (N, 3) integer array, got {k.dtype} {k.shape}")
        k = k.astype(np.int64)
        blk = k >> self._shift
        inside = ((blk >= -LIMIT) & (blk < LIMIT)).all(axis=1)  # packable, else unobserved
        idx = np.full(len(k), -1, dtype=np.int64)
        idx[inside] = self._flat_index(k[inside])
        ok = idx >= 0
        a = np.zeros(len(k), np.float32)
        b = np.zeros(len(k), np.float32)
        a[ok] = self._alpha[idx[ok]]
        b[ok] = self._beta[idx[ok]]
        tot = a + b
        observed = tot > 0
        m = np.full(len(k), np.nan, np.float32)
        m[observed] = a[observed] / tot[observed]
        return PointLookup(a, b, m, observed, k)

    def static_at(self, points_world, threshold: float | None = None) -> np.ndarray:
        """(N,) bool: the cell of each (N, 3) world point [m] is observed with m ≥
        ``threshold`` (default ``config.static_threshold``): ``lookup(points).reflectance
        >= threshold`` in one kernel pass."""
        pts = _check_points("points_world", points_world)
        thr = np.float32(self.config.static_threshold if threshold is None else threshold)
        return _static_at_kernel(pts, self.voxel_size, thr, self._alpha, self._beta,
                                 self._table_keys, self._table_vals, self._bits, self._shift,
                                 LIMIT)

    def lookup(self, points_world) -> PointLookup:
        """α, β and m at (N, 3) world points [m] (their cells); unobserved: 0, 0, NaN, False."""
        pts = _check_points("points_world", points_world)
        keys = np.floor(pts / self.voxel_size).astype(np.int64)
        return self.lookup_cells(keys)
