"""The kernels behind :class:`~dynmap.evaluation.map_metrics.CellLabelCounts`: labelled points
counted per cell in an open-addressing hash table of packed int64 cell keys (numba), so a
scan costs O(its points), never O(map).

Cell keys are packed with an offset, ``((kx + 2^20) << 42) | ((ky + 2^20) << 21) |
(kz + 2^20)``, so they are non-negative and sort like the cells (x, then y, then z); every
index must lie in [-2^20, 2^20) (262 km at 0.25 m). Each slot holds the key (int64), the
static and dynamic point counts (int32: 2^31 points in one cell is beyond any sequence) and
the epoch of its last change (int32; what a checkpoint writes): 20 bytes, at a load of at
most 0.7 (linear probing stays short there), so 29-57 bytes per labelled cell. A table may
hold several *channels* (objectives) of counts, 8 bytes each, found with one lookup a point;
a cell without a count in a channel is not one of that channel's cells. The slots
changed in the current epoch are also listed (int32, at most :data:`CHANGED_CAP`), so a
checkpoint finds them without reading the whole table.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["EMPTY", "LIMIT", "MIXED_RULE_CODES", "max_load", "pack_cells", "unpack_cells"]

BITS = 21
LIMIT = 1 << (BITS - 1)
MASK = (1 << BITS) - 1
EMPTY = -1
#: log2 of the entries of the per-call cell cache of :func:`count_points_kernel`
CACHE_BITS = 14
_BITS, _LIMIT, _MASK, _EMPTY = BITS, LIMIT, MASK, EMPTY  # numba reads module globals
_CACHE_BITS = CACHE_BITS
#: most changed slots listed per epoch (16 MB); beyond it the table is read whole
CHANGED_CAP = 1 << 22


def pack_cells(cells: np.ndarray) -> np.ndarray:
    """(K, 3) int64 cells in [-2^20, 2^20) → (K,) int64 keys that sort like the cells."""
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 3) + LIMIT
    if c.size and (c.min() < 0 or c.max() > MASK):
        raise ValueError(f"cell indices must lie in [-{LIMIT}, {LIMIT}) to be counted")
    return (c[:, 0] << (2 * BITS)) | (c[:, 1] << BITS) | c[:, 2]


def unpack_cells(keys: np.ndarray, dtype=np.int64) -> np.ndarray:
    """(K,) keys of :func:`pack_cells` → (K, 3) cells of ``dtype`` (int64, or int32: every
    cell fits), one column at a time."""
    k = np.asarray(keys, dtype=np.int64)
    out = np.empty((len(k), 3), dtype)
    for axis, shift in enumerate((2 * BITS, BITS, 0)):
        out[:, axis] = ((k >> shift) & MASK) - LIMIT
    return out


@njit(cache=True, nogil=True)
def max_load(size):
    """Entries a table of ``size`` slots may hold."""
    return (size * 7) // 10


@njit(cache=True, nogil=True)
def _slot(key, bits):
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64(h >> np.uint64(64 - bits))


@njit(cache=True, nogil=True, inline="always")
def _key_of(kx, ky, kz):
    """Packed key of cell (kx, ky, kz), or -1 (:data:`EMPTY`) outside the packable range."""
    kx += _LIMIT
    ky += _LIMIT
    kz += _LIMIT
    if kx < 0 or ky < 0 or kz < 0 or kx > _MASK or ky > _MASK or kz > _MASK:
        return np.int64(_EMPTY)
    return (kx << (2 * _BITS)) | (ky << _BITS) | kz


@njit(cache=True, nogil=True)
def _find_slot(key, keys, bits):
    """Slot of ``key``, or -1 when it is not in the table."""
    mask = (np.int64(1) << bits) - 1
    h = _slot(key, bits)
    while True:
        k = keys[h]
        if k == key:
            return h
        if k == _EMPTY:
            return np.int64(-1)
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def _find_or_insert(key, keys, used, bits):
    """Slot of ``key``, claiming an empty one (the caller keeps the load below 0.7)."""
    mask = (np.int64(1) << bits) - 1
    h = _slot(key, bits)
    while True:
        k = keys[h]
        if k == key:
            return h
        if k == _EMPTY:
            keys[h] = key
            used[0] += 1
            return h
        h = (h + 1) & mask


@njit(cache=True, nogil=True, inline="always")
def _stamp(h, epochs, epoch, changed, n_changed):
    """Mark slot ``h`` changed in ``epoch``; its first change in the epoch is listed in
    ``changed`` (counted on past its end: ``n_changed[0] > len(changed)`` means overflow)."""
    if epochs[h] != epoch:
        epochs[h] = epoch
        n = n_changed[0]
        if n < changed.shape[0]:
            changed[n] = h
        n_changed[0] = n + 1


@njit(cache=True, nogil=True)
def count_points_kernel(points, labels, voxel_size, keys, counts, epochs, epoch, changed,
                        n_changed, used, used_ch, bits, start):
    """Count points ``start …`` in their cells ``floor(x / voxel_size)``, once per channel:
    ``labels`` (C, N), per channel 0 static, 1 dynamic, 2 skipped; ``counts`` (slots, 2 C),
    channel c's static and dynamic counts in columns 2c and 2c + 1; ``used_ch`` (C,) the
    cells with a count in each channel. A point skipped in every channel makes no cell. The
    slots first changed in ``epoch`` are appended to ``changed`` (:func:`_stamp`).

    Returns the first point not counted: ``len(points)`` when done, a smaller index when the
    table needs to grow first, ``-1 - i`` when point ``i`` lies outside the packable range.
    """
    limit = max_load(keys.shape[0])
    n_ch = labels.shape[0]
    last_key = np.int64(_EMPTY)  # consecutive points of a scan often share a cell
    h = np.int64(0)
    # a small direct-mapped cache of this call's cells (key → slot): the points of one
    # cell come back a beam row later, and the cache stays in the CPU's cache where a large
    # table does not (a scan into a 20 M-cell table: 6.0 ms without it, 4.8 with it)
    cache_keys = np.full(1 << _CACHE_BITS, _EMPTY, np.int64)
    cache_slots = np.zeros(1 << _CACHE_BITS, np.int64)
    for i in range(start, points.shape[0]):
        counted = False
        for c in range(n_ch):
            if labels[c, i] <= 1:
                counted = True
        if not counted:
            continue
        if used[0] >= limit:
            return i
        key = _key_of(np.int64(np.floor(points[i, 0] / voxel_size)),
                      np.int64(np.floor(points[i, 1] / voxel_size)),
                      np.int64(np.floor(points[i, 2] / voxel_size)))
        if key == _EMPTY:
            return -1 - i
        if key != last_key:
            k = _slot(key, _CACHE_BITS)
            if cache_keys[k] == key:
                h = cache_slots[k]
            else:
                h = _find_or_insert(key, keys, used, bits)
                cache_keys[k] = key
                cache_slots[k] = h
            last_key = key
        for c in range(n_ch):
            lab = labels[c, i]
            if lab <= 1:
                if counts[h, 2 * c] == 0 and counts[h, 2 * c + 1] == 0:
                    used_ch[c] += 1
                counts[h, 2 * c + lab] += 1
        _stamp(h, epochs, epoch, changed, n_changed)
    return points.shape[0]


@njit(cache=True, nogil=True)
def add_counts_kernel(cell_keys, n_static, n_dynamic, overwrite, channel, keys, counts, epochs,
                      epoch, changed, n_changed, used, used_ch, bits, start):
    """Add (or, with ``overwrite``, set) channel ``channel``'s counts of packed cells
    ``start …`` (``used_ch`` kept and changed slots listed as in
    :func:`count_points_kernel`); returns the first one not done (the table needs to grow
    first) or ``len(cell_keys)``."""
    limit = max_load(keys.shape[0])
    a = 2 * channel
    for i in range(start, cell_keys.shape[0]):
        if used[0] >= limit:
            return i
        h = _find_or_insert(cell_keys[i], keys, used, bits)
        was = counts[h, a] != 0 or counts[h, a + 1] != 0
        if overwrite:
            counts[h, a] = n_static[i]
            counts[h, a + 1] = n_dynamic[i]
        else:
            counts[h, a] += n_static[i]
            counts[h, a + 1] += n_dynamic[i]
        now = counts[h, a] != 0 or counts[h, a + 1] != 0
        if now and not was:
            used_ch[channel] += 1
        elif was and not now:
            used_ch[channel] -= 1
        _stamp(h, epochs, epoch, changed, n_changed)
    return cell_keys.shape[0]


@njit(cache=True, nogil=True)
def rehash_kernel(keys, counts, epochs, new_keys, new_counts, new_epochs, bits):
    """Move every entry of one table into a larger empty one."""
    mask = (np.int64(1) << bits) - 1
    for s in range(keys.shape[0]):
        key = keys[s]
        if key == _EMPTY:
            continue
        h = _slot(key, bits)
        while new_keys[h] != _EMPTY:
            h = (h + 1) & mask
        new_keys[h] = key
        for c in range(counts.shape[1]):
            new_counts[h, c] = counts[s, c]
        new_epochs[h] = epochs[s]


# ----------------------------------------------------------------------------- scoring
#: the kernels' numbers for the rules for cells holding both kinds of points
MIXED_RULE_CODES = {"exclude": 0, "majority": 1, "any_dynamic": 2}


@njit(cache=True, nogil=True)
def _cell_class(n_sta, n_dyn, rule):
    """1 dynamic, 0 static, -1 neither (mixed, or a cell without points) by ``rule``."""
    if rule == 0:
        if n_dyn > 0 and n_sta > 0:
            return -1
        if n_dyn > 0:
            return 1
        return 0 if n_sta > 0 else -1
    if rule == 1:
        if n_dyn > n_sta:
            return 1
        return 0 if n_sta > n_dyn else -1
    if n_dyn > 0:
        return 1
    return 0 if n_sta > 0 else -1


@njit(cache=True, nogil=True)
def cell_classes_kernel(n_static, n_dynamic, rule):
    """(K,) int8 :func:`_cell_class` of K cells' point counts."""
    out = np.empty(n_static.shape[0], np.int8)
    for i in range(n_static.shape[0]):
        out[i] = _cell_class(n_static[i], n_dynamic[i], rule)
    return out


@njit(cache=True, nogil=True)
def class_totals_kernel(keys, counts, rule):
    """(dynamic cells, static cells, mixed cells, static points, dynamic points) of the
    table by ``rule``."""
    out = np.zeros(5, np.int64)
    for h in range(keys.shape[0]):
        if keys[h] == _EMPTY or (counts[h, 0] == 0 and counts[h, 1] == 0):
            continue  # empty, or a cell of another channel only
        c = _cell_class(counts[h, 0], counts[h, 1], rule)
        if c == 1:
            out[0] += 1
        elif c == 0:
            out[1] += 1
        else:
            out[2] += 1
        out[3] += counts[h, 0]
        out[4] += counts[h, 1]
    return out


@njit(cache=True, nogil=True)
def kept_totals_kernel(cells, keys, counts, bits, rule):
    """What a map keeps of the table: (its dynamic cells, its static cells, the static
    points and the dynamic points in them) for the map's static ``cells`` (M, 3) (any
    order; a cell listed twice counts once; cells outside the table's range hold nothing)."""
    out = np.zeros(4, np.int64)
    seen = np.zeros(keys.shape[0], np.bool_)
    for i in range(cells.shape[0]):
        key = _key_of(np.int64(cells[i, 0]), np.int64(cells[i, 1]), np.int64(cells[i, 2]))
        h = _find_slot(key, keys, bits) if key != _EMPTY else np.int64(-1)
        if h < 0 or seen[h]:
            continue
        seen[h] = True
        c = _cell_class(counts[h, 0], counts[h, 1], rule)
        if c == 1:
            out[0] += 1
        elif c == 0:
            out[1] += 1
        out[2] += counts[h, 0]
        out[3] += counts[h, 1]
    return out


@njit(cache=True, nogil=True)
def class_keys_kernel(keys, counts, rule, n_dyn_cells, n_sta_cells, n_mix_cells):
    """The table's packed keys by class (dynamic, static, mixed), unsorted; the sizes from
    :func:`class_totals_kernel`."""
    dyn = np.empty(n_dyn_cells, np.int64)
    sta = np.empty(n_sta_cells, np.int64)
    mix = np.empty(n_mix_cells, np.int64)
    a = 0
    b = 0
    m = 0
    for h in range(keys.shape[0]):
        if keys[h] == _EMPTY or (counts[h, 0] == 0 and counts[h, 1] == 0):
            continue  # as class_totals_kernel
        c = _cell_class(counts[h, 0], counts[h, 1], rule)
        if c == 1:
            dyn[a] = keys[h]
            a += 1
        elif c == 0:
            sta[b] = keys[h]
            b += 1
        else:
            mix[m] = keys[h]
            m += 1
    return dyn, sta, mix
