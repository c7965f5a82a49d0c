"""How well a static map leaves out dynamic objects and keeps the static world (METHOD.md §5).

Every map, ours or a peer's, is given as its set of static cells: an (M, 3) integer array of
cell indices ``floor(x / voxel_size)`` (e.g. ``CountingGrid.static_cells().keys``).

Ground truth comes from labelled scans: per-point labels 0 static, 1 dynamic, 2 ignore, with
the points in the world frame. A cell is

* **dynamic** when it holds labelled dynamic points, **static** when it holds labelled static
  points, according to the rule for cells holding both (``mixed``):

  - ``"exclude"`` (default): such a cell is neither; it is counted as mixed and left out of
    both cell figures. Fair to both sides: the ground under a parked car's wheels, or a kerb
    cell a car body reaches into, is really static *and* really dynamic, so a map should be
    neither rewarded nor penalised for keeping it or removing it;
  - ``"majority"``: the label of most of its labelled points (a tie is mixed);
  - ``"any_dynamic"``: dynamic as soon as one dynamic point falls in it (the strictest
    reading of "remove every dynamic object"); static only if all its points are static.

Cell figures (the paper's): ``dynamic_cells_removed`` = share of ground-truth dynamic cells
that are not static cells of the map (m < 0.5, or never an end cell), the paper's 95.66 % vs
78.25 %; always reported with ``static_cells_kept`` = share of ground-truth static cells the
map keeps, since removing everything would score 100 % on the first alone.

Point figures by the *cell rule*: every labelled point (0 or 1) counts as *kept* when its
cell is a static cell of the map (cell membership, the natural test for a voxel map).
``SA`` = kept static points / static points, ``DA`` = removed dynamic points / dynamic points,
``AA = sqrt(SA · DA)``, ``HA = 2 SA DA / (SA + DA)``, all in percent. Mixed cells do not matter
here: every point counts on its own. This is *not* the Dynamic Map Benchmark's rule (a point
is kept when an output point lies within 0.05 m of it), and a one-voxel distance threshold
is not close to either: at 0.25 m a removed object's points find kept ground or wall points
within reach and DA falls by 12–21 points on our drives. The benchmark's rule is
:mod:`dynmap.evaluation.benchmark`.

A figure whose denominator is empty is NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dynmap.evaluation import cell_counts as _cc
from dynmap.mapping.cells import pack_keys

__all__ = [
    "CellLabelCounts",
    "GroundTruthCells",
    "MapScores",
    "cell_scores",
    "evaluate_map",
    "ground_truth_cells",
    "point_figures",
    "point_scores",
]

_MIXED_RULES = ("exclude", "majority", "any_dynamic")


@dataclass(frozen=True)
class GroundTruthCells:
    """Ground-truth cells from labelled points.

    Attributes:
        dynamic: (K, 3) int64 ground-truth dynamic cells, sorted.
        static: (L, 3) int64 ground-truth static cells, sorted.
        mixed: (J, 3) int64 cells with both kinds of points that the rule assigned to neither.
        voxel_size: cell edge [m].
        rule: the rule for cells holding both kinds of points.
    """

    dynamic: np.ndarray
    static: np.ndarray
    mixed: np.ndarray
    voxel_size: float
    rule: str


@dataclass(frozen=True)
class MapScores:
    """All figures of one map (percentages in [0, 100], NaN where undefined)."""

    dynamic_cells_removed: float
    static_cells_kept: float
    n_dynamic_cells: int
    n_static_cells: int
    n_mixed_cells: int
    SA: float
    DA: float
    AA: float
    HA: float
    n_static_points: int
    n_dynamic_points: int

    def as_dict(self) -> dict:
        return asdict(self)


def _labelled(points_world, labels) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must have shape (N, 3), got {pts.shape}")
    lab = np.asarray(labels)
    if lab.shape != (len(pts),):
        raise ValueError(f"labels must have shape ({len(pts)},), got {lab.shape}")
    if not np.isin(lab, (0, 1, 2)).all():
        raise ValueError("labels must be 0 (static), 1 (dynamic) or 2 (ignore); got "
                         f"{np.unique(lab[~np.isin(lab, (0, 1, 2))])[:5].tolist()}")
    if not np.isfinite(pts).all():
        raise ValueError("points_world contains NaN or infinite coordinates")
    keep = lab != 2
    return pts[keep], lab[keep].astype(np.uint8)


def _keys(keys, name: str) -> np.ndarray:
    return _int_cells(keys, name).astype(np.int64)


def _int_cells(keys, name: str) -> np.ndarray:
    """(M, 3) integer ``keys`` checked, in their own integer type (no copy; empty: int64)."""
    k = np.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3 or not (np.issubdtype(k.dtype, np.integer) or k.size == 0):
        raise ValueError(f"{name} must be an (M, 3) integer array, got {k.dtype} {k.shape}")
    return np.ascontiguousarray(k) if k.size else np.zeros((0, 3), np.int64)


def _rule_code(mixed: str) -> int:
    if mixed not in _MIXED_RULES:
        raise ValueError(f"mixed must be one of {_MIXED_RULES}, got {mixed!r}")
    return _cc.MIXED_RULE_CODES[mixed]


def _check_voxel(voxel_size) -> float:
    v = float(voxel_size)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"voxel_size must be positive, got {voxel_size!r}")
    return v


def ground_truth_cells(points_world, labels, voxel_size: float,
                       mixed: str = "exclude") -> GroundTruthCells:
    """Ground-truth dynamic and static cells from labelled points.

    Args:
        points_world: (N, 3) points of the labelled scans, world frame [m] (concatenated).
        labels: (N,) 0 static, 1 dynamic, 2 ignore (ignored points are left out).
        voxel_size: cell edge [m], the map's.
        mixed: rule for cells holding both kinds: ``"exclude"``, ``"majority"``,
            ``"any_dynamic"`` (see the module docstring).
    """
    if mixed not in _MIXED_RULES:
        raise ValueError(f"mixed must be one of {_MIXED_RULES}, got {mixed!r}")
    v = _check_voxel(voxel_size)
    pts, lab = _labelled(points_world, labels)
    keys = np.floor(pts / v).astype(np.int64)
    if len(keys) == 0:
        empty = np.zeros((0, 3), dtype=np.int64)
        return GroundTruthCells(empty, empty, empty, v, mixed)
    cells, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    n_dyn = np.bincount(inverse, weights=(lab == 1), minlength=len(cells))
    n_sta = np.bincount(inverse, weights=(lab == 0), minlength=len(cells))
    return _classify_cells(cells, n_sta, n_dyn, v, mixed)


def _classify_cells(cells, n_sta, n_dyn, voxel_size: float, mixed: str) -> GroundTruthCells:
    """Ground-truth cells from per-cell counts of static and dynamic points by ``mixed``
    (the rules of ``cell_counts._cell_class``, shared with the table's kernels)."""
    c = _cc.cell_classes_kernel(np.ascontiguousarray(n_sta, np.int64),
                                np.ascontiguousarray(n_dyn, np.int64), _rule_code(mixed))
    return GroundTruthCells(cells[c == 1], cells[c == 0], cells[c == -1], voxel_size, mixed)


def _member(query: np.ndarray, static_keys: np.ndarray) -> np.ndarray:
    if len(query) == 0:
        return np.zeros(0, dtype=bool)
    if len(static_keys) == 0:
        return np.zeros(len(query), dtype=bool)
    return np.isin(pack_keys(query), pack_keys(static_keys))


def _pct(num: int, den: int) -> float:
    return 100.0 * num / den if den else float("nan")


def cell_scores(static_keys, gt: GroundTruthCells) -> tuple[float, float]:
    """(dynamic_cells_removed, static_cells_kept) in percent for a map's static cells."""
    sk = _keys(static_keys, "static_keys")
    removed = int((~_member(gt.dynamic, sk)).sum())
    kept = int(_member(gt.static, sk).sum())
    return _pct(removed, len(gt.dynamic)), _pct(kept, len(gt.static))


def point_scores(static_keys, points_world, labels, voxel_size: float
                 ) -> tuple[float, float, float, float, int, int]:
    """SA, DA, AA, HA by the cell rule (cell membership; module docstring).

    Returns:
        SA, DA, AA, HA in percent, the number of static and of dynamic points.
    """
    sk = _keys(static_keys, "static_keys")
    v = _check_voxel(voxel_size)
    pts, lab = _labelled(points_world, labels)
    kept = _member(np.floor(pts / v).astype(np.int64), sk)
    n_s = int((lab == 0).sum())
    n_d = int((lab == 1).sum())
    return (*point_figures(int((kept & (lab == 0)).sum()), n_s,
                            int((~kept & (lab == 1)).sum()), n_d), n_s, n_d)


def point_figures(kept_static: int, n_static: int, removed_dynamic: int,
                   n_dynamic: int) -> tuple[float, float, float, float]:
    """SA, DA, AA, HA in percent from point counts (NaN where a denominator is empty)."""
    sa = _pct(kept_static, n_static)
    da = _pct(removed_dynamic, n_dynamic)
    if not (np.isfinite(sa) and np.isfinite(da)):
        return sa, da, float("nan"), float("nan")
    return sa, da, float(np.sqrt(sa * da)), (2.0 * sa * da / (sa + da) if sa + da > 0 else 0.0)


def evaluate_map(static_keys, points_world, labels, voxel_size: float,
                 mixed: str = "exclude", gt: GroundTruthCells | None = None) -> MapScores:
    """Cell and point figures of one map against labelled points.

    Args:
        static_keys: (M, 3) integer static cells of the map.
        points_world: (N, 3) labelled points, world frame [m].
        labels: (N,) 0 static, 1 dynamic, 2 ignore.
        voxel_size: cell edge [m].
        mixed: rule for cells with both kinds of points (ignored when ``gt`` is given).
        gt: precomputed :func:`ground_truth_cells` of the same points, to share between maps.
    """
    if gt is None:
        gt = ground_truth_cells(points_world, labels, voxel_size, mixed)
    elif gt.voxel_size != _check_voxel(voxel_size):
        raise ValueError(f"gt was built at voxel_size {gt.voxel_size}, not {voxel_size}")
    removed, kept = cell_scores(static_keys, gt)
    sa, da, aa, ha, n_s, n_d = point_scores(static_keys, points_world, labels, voxel_size)
    return MapScores(removed, kept, len(gt.dynamic), len(gt.static), len(gt.mixed),
                     sa, da, aa, ha, n_s, n_d)


class _CountTable:
    """The hash table behind one or more :class:`CellLabelCounts` (one per channel)."""

    def __init__(self, capacity: int, channels: int) -> None:
        """A table that holds ``capacity`` cells before it grows."""
        size = 16
        while _cc.max_load(size) < capacity:
            size *= 2
        self.channels = channels
        self.epoch = 1
        self.alloc(size)
        self.used_ch = np.zeros(channels, np.int64)  # cells with a count, per channel

    def alloc(self, size: int) -> None:
        self.bits = size.bit_length() - 1
        self.keys = np.full(size, _cc.EMPTY, np.int64)
        self.counts = np.zeros((size, 2 * self.channels), np.int32)
        self.epochs = np.zeros(size, np.int32)
        self.used = np.zeros(1, np.int64)
        # the slots changed in the current epoch (n_changed past the list's end: overflow)
        self.changed = np.empty(min(_cc.max_load(size), _cc.CHANGED_CAP), np.int32)
        self.n_changed = np.zeros(1, np.int64)

    def grow(self) -> None:
        keys, counts, epochs = self.keys, self.counts, self.epochs
        used = int(self.used[0])
        self.alloc(2 * len(keys))
        _cc.rehash_kernel(keys, counts, epochs, self.keys, self.counts, self.epochs, self.bits)
        self.used[0] = used
        # the slots moved: list the current epoch's changes again (growth is rare; empty
        # slots hold epoch 0, never the current one)
        slots = np.flatnonzero(self.epochs == self.epoch)
        n = min(len(slots), len(self.changed))
        self.changed[:n] = slots[:n]
        self.n_changed[0] = len(slots)

    @property
    def memory_bytes(self) -> int:
        return int(self.keys.nbytes + self.counts.nbytes + self.epochs.nbytes
                   + self.changed.nbytes)


class CellLabelCounts:
    """Streaming ground truth: per cell, how many labelled static and dynamic points fell in
    it, accumulated scan by scan so a long sequence never holds all its points at once.

    The cells live in a hash table of packed int64 keys (:mod:`dynmap.evaluation.cell_counts`):
    adding a scan costs O(its points) (a 120k-point scan in about a millisecond), whatever
    the map's size; only :meth:`counts` sorts. Gives the same figures as
    :func:`evaluate_map` on the concatenated points (the point figures only depend on the
    per-cell counts, since a point is kept when its cell is).

    Several objectives can share one table (:meth:`shared`, :meth:`add_together`): one lookup
    a point for all of them, and one key and epoch a cell; each is then a *channel* of it,
    and a cell holds a channel's cells only where that channel has a count.

    Every change is stamped with the current epoch (:meth:`next_epoch`), so a checkpoint
    writes only the cells changed since the last one (:meth:`changes_since`) and a resumed
    run replays them (:meth:`set_counts`).

    Args:
        voxel_size: cell edge [m].
        capacity: initial number of cells the table holds before it grows (doubling).
    """

    def __init__(self, voxel_size: float, capacity: int = 1 << 16, *,
                 _table: _CountTable | None = None, _channel: int = 0) -> None:
        self.voxel_size = _check_voxel(voxel_size)
        self._t = _CountTable(capacity, 1) if _table is None else _table
        self._c = _channel
        self._sorted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @classmethod
    def shared(cls, voxel_size: float, names: Sequence[str], capacity: int = 1 << 16
               ) -> dict[str, CellLabelCounts]:
        """One accumulator per name, all in one table (a channel each)."""
        table = _CountTable(capacity, len(names))
        return {name: cls(voxel_size, _table=table, _channel=c) for c, name in enumerate(names)}

    # the table's arrays as one channel sees them
    @property
    def _keys(self) -> np.ndarray:
        return self._t.keys

    @property
    def _counts(self) -> np.ndarray:
        """(slots, 2) this channel's static and dynamic counts (a view)."""
        return self._t.counts[:, 2 * self._c:2 * self._c + 2]

    @property
    def _epochs(self) -> np.ndarray:
        return self._t.epochs

    @property
    def epoch(self) -> int:
        return self._t.epoch

    def _held(self) -> np.ndarray:
        """Slots holding one of this channel's cells."""
        c = self._counts
        return (self._t.keys != _cc.EMPTY) & ((c[:, 0] != 0) | (c[:, 1] != 0))

    def __len__(self) -> int:
        return int(self._t.used_ch[self._c])

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the table (shared by its channels)."""
        return self._t.memory_bytes

    def add(self, points_world, labels) -> None:
        """Add one scan's (N, 3) world points with (N,) labels 0/1/2 (2 is left out)."""
        rows = [None] * self._t.channels
        rows[self._c] = labels
        self._count(points_world, rows)

    @staticmethod
    def add_together(labels: dict[CellLabelCounts, np.ndarray], points_world) -> None:
        """Add one scan's (N, 3) world points to several accumulators, each with its (N,)
        labels 0/1/2; those of one table (:meth:`shared`) with one lookup a point."""
        tables: dict[int, list[CellLabelCounts]] = {}
        for v in labels:
            tables.setdefault(id(v._t), []).append(v)
        for views in tables.values():
            rows: list = [None] * views[0]._t.channels
            for v in views:
                rows[v._c] = labels[v]
            views[0]._count(points_world, rows)
            for v in views:
                v._sorted = None

    def _count(self, points_world, rows: list) -> None:
        pts = np.asarray(points_world)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {pts.shape}")
        lab = np.full((len(rows), len(pts)), 2, np.uint8)
        for c, row in enumerate(rows):
            if row is None:
                continue  # a channel without labels for this scan: left out
            r = np.asarray(row)
            if r.shape != (len(pts),):
                raise ValueError(f"labels must have shape ({len(pts)},), got {r.shape}")
            if len(r) and (not np.issubdtype(r.dtype, np.integer) or r.min() < 0
                           or r.max() > 2):
                bad = r[~np.isin(r, (0, 1, 2))]
                raise ValueError("labels must be 0 (static), 1 (dynamic) or 2 (ignore); got "
                                 f"{np.unique(bad)[:5].tolist()}")
            lab[c] = r
        if len(pts) == 0:
            return
        if not np.isfinite(pts).all():
            raise ValueError("points_world contains NaN or infinite coordinates")
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        self._sorted = None
        t = self._t
        start = 0
        while True:
            start = _cc.count_points_kernel(pts, lab, self.voxel_size, t.keys, t.counts,
                                            t.epochs, t.epoch, t.changed, t.n_changed,
                                            t.used, t.used_ch, t.bits, start)
            if start < 0:
                raise ValueError(f"point {pts[-1 - start].tolist()} lies outside the range "
                                 f"of cells that can be counted (|index| < {_cc.LIMIT})")
            if start >= len(pts):
                return
            t.grow()

    def _add_packed(self, keys, n_static, n_dynamic, overwrite: bool) -> None:
        self._sorted = None
        n_sta = np.ascontiguousarray(n_static, np.int32)
        n_dyn = np.ascontiguousarray(n_dynamic, np.int32)
        t = self._t
        start = 0
        while True:
            start = _cc.add_counts_kernel(keys, n_sta, n_dyn, overwrite, self._c, t.keys,
                                          t.counts, t.epochs, t.epoch, t.changed,
                                          t.n_changed, t.used, t.used_ch, t.bits, start)
            if start >= len(keys):
                return
            t.grow()

    @classmethod
    def from_counts(cls, voxel_size: float, cells, n_static, n_dynamic) -> CellLabelCounts:
        """Rebuild from :meth:`counts` output (a checkpoint, or a worker's partial)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
        out = cls(voxel_size, capacity=max(16, len(cells)))
        out.add_counts(cells, n_static, n_dynamic)
        return out

    def add_counts(self, cells, n_static, n_dynamic) -> None:
        """Add per-cell counts (:meth:`counts` output of another accumulator)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
        if len(cells):
            self._add_packed(_cc.pack_cells(cells), n_static, n_dynamic, overwrite=False)

    def set_counts(self, cells, n_static, n_dynamic) -> None:
        """Set the counts of the given cells (replaying :meth:`changes_since` output)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
        if len(cells):
            self._add_packed(_cc.pack_cells(cells), n_static, n_dynamic, overwrite=True)

    def next_epoch(self) -> int:
        """Start a new epoch (e.g. right after a checkpoint); returns the finished one.
        Accumulators of one table share their epochs: see :meth:`next_epochs`."""
        t = self._t
        t.epoch += 1
        t.n_changed[0] = 0
        return t.epoch - 1

    @staticmethod
    def next_epochs(counts: dict[str, CellLabelCounts]) -> dict[str, int]:
        """:meth:`next_epoch` once per table of ``counts`` (name → accumulator): the
        finished epoch of each."""
        finished: dict[int, int] = {}  # table → its finished epoch
        out = {}
        for name, c in counts.items():
            if id(c._t) not in finished:
                finished[id(c._t)] = c.next_epoch()
            out[name] = finished[id(c._t)]
        return out

    def changes_since(self, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cells (K, 3) int64, static counts (K,), dynamic counts (K,)) of the cells changed
        after ``epoch`` (their current counts, in table order).

        After the epoch just finished (a checkpoint's case) this costs O(K), from the list of
        the current epoch's changed slots; an earlier ``epoch`` (or more changes than the
        list holds) reads the whole table. Of a shared table, a cell changed in another
        channel only may come again with its unchanged counts."""
        t = self._t
        n = int(t.n_changed[0])
        if epoch >= t.epoch:
            sel = np.zeros(0, np.int64)
        elif epoch == t.epoch - 1 and n <= len(t.changed):
            sel = np.sort(t.changed[:n]).astype(np.int64)
        else:
            sel = np.flatnonzero((t.epochs > epoch) & (t.keys != _cc.EMPTY))
        c = self._counts[sel]
        held = (c[:, 0] != 0) | (c[:, 1] != 0)  # this channel's cells only
        return (_cc.unpack_cells(t.keys[sel[held]]), c[held, 0].astype(np.int64),
                c[held, 1].astype(np.int64))

    @classmethod
    def merge(cls, parts: Sequence[CellLabelCounts]) -> CellLabelCounts:
        """The sum of accumulators of the same voxel size (e.g. of chunks of a sequence):
        the same counts as one accumulator fed every scan."""
        if not parts:
            raise ValueError("nothing to merge")
        out = cls(parts[0].voxel_size, capacity=max(16, max(len(p) for p in parts)))
        for part in parts:
            if part.voxel_size != out.voxel_size:
                raise ValueError(f"cannot merge ground truth at voxel sizes {out.voxel_size} "
                                 f"and {part.voxel_size}")
            sel = np.flatnonzero(part._held())
            if len(sel):
                out._add_packed(part._keys[sel], part._counts[sel, 0], part._counts[sel, 1],
                                overwrite=False)
        return out

    def counts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cells (K, 3) int64 sorted, static point counts (K,), dynamic point counts (K,))."""
        if self._sorted is None:
            sel = np.flatnonzero(self._held())
            sel = sel[np.argsort(self._keys[sel])]
            self._sorted = (_cc.unpack_cells(self._keys[sel]),
                            self._counts[sel, 0].astype(np.int64),
                            self._counts[sel, 1].astype(np.int64))
        return self._sorted

    def ground_truth(self, mixed: str = "exclude", key_dtype=np.int64) -> GroundTruthCells:
        """Ground-truth cells by the same rules as :func:`ground_truth_cells`, classified in
        the table (no sorted copy of it is made: 32 bytes per cell at the peak, 20 with
        ``key_dtype`` int32, as pictures of long runs take them)."""
        rule = _rule_code(mixed)
        n = _cc.class_totals_kernel(self._keys, self._counts, rule)
        classes = list(_cc.class_keys_kernel(self._keys, self._counts, rule, n[0], n[1], n[2]))
        cells = []
        while classes:
            packed = classes.pop(0)  # dropped once unpacked
            packed.sort()  # packed keys sort like the cells
            cells.append(_cc.unpack_cells(packed, key_dtype))
            del packed
        return GroundTruthCells(*cells, self.voxel_size, mixed)

    def evaluate(self, static_keys, mixed: str = "exclude",
                 gt: GroundTruthCells | None = None) -> MapScores:
        """Cell and point figures of a map's static cells (see :func:`evaluate_map`).

        Without ``gt`` the map's cells are looked up in the table (O(map + table), no sorted
        copies); with ``gt`` (cells already classified) they are matched against its lists.
        """
        if gt is None:
            return self._evaluate_in_table(static_keys, _rule_code(mixed))
        removed, kept_cells = cell_scores(static_keys, gt)
        cells, n_sta, n_dyn = self.counts()
        kept = _member(cells, _keys(static_keys, "static_keys"))
        tot_s, tot_d = int(n_sta.sum()), int(n_dyn.sum())
        sa, da, aa, ha = point_figures(int(n_sta[kept].sum()), tot_s, int(n_dyn[~kept].sum()),
                                        tot_d)
        return MapScores(removed, kept_cells, len(gt.dynamic), len(gt.static), len(gt.mixed),
                         sa, da, aa, ha, tot_s, tot_d)

    def _evaluate_in_table(self, static_keys, rule: int) -> MapScores:
        cells = _int_cells(static_keys, "static_keys")
        n_dyn, n_sta, n_mix, tot_s, tot_d = (int(x) for x in _cc.class_totals_kernel(
            self._keys, self._counts, rule))
        kept_dyn, kept_sta, kept_s, kept_d = (int(x) for x in _cc.kept_totals_kernel(
            cells, self._keys, self._counts, self._t.bits, rule))
        sa, da, aa, ha = point_figures(kept_s, tot_s, tot_d - kept_d, tot_d)
        return MapScores(_pct(n_dyn - kept_dyn, n_dyn), _pct(kept_sta, n_sta), n_dyn, n_sta,
                         n_mix, sa, da, aa, ha, tot_s, tot_d)
