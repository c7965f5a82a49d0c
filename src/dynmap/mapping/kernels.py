"""The numba kernels of the counting grid (:mod:`dynmap.mapping.grid`) other than the beam
insertion (:mod:`dynmap.mapping.insertion`): the block hash table, cell accumulation, block
addition and cell lookup over the grid's flat arrays. Every kernel is checked against the
plain references in ``tests/mapping``.

Packed block keys: 21 bits per coordinate (:data:`BITS`), so blocks satisfy
``|b| < 2^20`` (:data:`LIMIT`); an empty hash slot holds :data:`EMPTY`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Bits per packed block coordinate; blocks must satisfy |b| < 2^(BITS - 1).
BITS = 21
MASK = (1 << BITS) - 1
LIMIT = 1 << (BITS - 1)
EMPTY = -1
_BITS, _MASK, _EMPTY = BITS, MASK, EMPTY  # the kernels' own (numba reads module globals)


@njit(cache=True, nogil=True)
def _pack(bx, by, bz):
    return ((bx & _MASK) << (2 * _BITS)) | ((by & _MASK) << _BITS) | (bz & _MASK)


@njit(cache=True, nogil=True)
def _slot(key, bits):
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64(h >> np.uint64(64 - bits))


@njit(cache=True, nogil=True)
def _find(bx, by, bz, table_keys, table_vals, bits):
    """Block slot of block (bx, by, bz), or -1 when it was never allocated."""
    key = _pack(bx, by, bz)
    mask = (np.int64(1) << bits) - 1
    h = _slot(key, bits)
    while True:
        k = table_keys[h]
        if k == key:
            return np.int64(table_vals[h])
        if k == _EMPTY:
            return np.int64(-1)
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals, bits):
    """Block slot of block (bx, by, bz), allocating it (capacity checked by the caller)."""
    key = _pack(bx, by, bz)
    mask = (np.int64(1) << bits) - 1
    h = _slot(key, bits)
    while True:
        k = table_keys[h]
        if k == key:
            return np.int64(table_vals[h])
        if k == _EMPTY:
            b = nblk[0]
            nblk[0] = b + 1
            table_keys[h] = key
            table_vals[h] = b
            blocks[b, 0] = bx
            blocks[b, 1] = by
            blocks[b, 2] = bz
            return b
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def _rebuild_table(blocks, n, bits):
    size = np.int64(1) << bits
    table_keys = np.full(size, _EMPTY, dtype=np.int64)
    table_vals = np.zeros(size, dtype=np.int32)
    mask = size - 1
    for b in range(n):
        key = _pack(np.int64(blocks[b, 0]), np.int64(blocks[b, 1]), np.int64(blocks[b, 2]))
        h = _slot(key, bits)
        while table_keys[h] != _EMPTY:
            h = (h + 1) & mask
        table_keys[h] = key
        table_vals[h] = b
    return table_keys, table_vals


# ----------------------------------------------------------------------------- cells


@njit(cache=True, nogil=True)
def _accumulate_cells_kernel(alpha, beta, sum_p, end_count, track_p, blocks, nblk, capacity,
                             table_keys, table_vals, bits, shift,
                             keys, a, b, sp, cnt, has_p, overwrite, start):
    """Add (``overwrite``: set) per-cell values in the grid; returns the first cell not done
    (capacity)."""
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    for i in range(start, keys.shape[0]):
        if nblk[0] + 1 > capacity:
            return i
        kx = np.int64(keys[i, 0])
        ky = np.int64(keys[i, 1])
        kz = np.int64(keys[i, 2])
        base = _find_or_insert(kx >> shift, ky >> shift, kz >> shift, blocks, nblk,
                               table_keys, table_vals, bits) << s3
        idx = base + ((kz & lmask) << s2) + ((ky & lmask) << shift) + (kx & lmask)
        if overwrite:
            alpha[idx] = a[i]
            beta[idx] = b[i]
            if track_p and has_p:
                sum_p[idx] = sp[i]
                end_count[idx] = cnt[i]
        else:
            alpha[idx] += a[i]
            beta[idx] += b[i]
            if track_p and has_p:
                sum_p[idx] += sp[i]
                end_count[idx] += cnt[i]
    return keys.shape[0]


@njit(cache=True, nogil=True)
def _add_blocks_kernel(alpha, beta, sum_p, end_count, track_p, blocks, nblk,
                       table_keys, table_vals, bits, shift,
                       o_alpha, o_beta, o_sum_p, o_end_count, o_track, o_blocks, o_n):
    """Add every block of another grid (capacity for all of them ensured by the caller)."""
    ncell = np.int64(1) << (3 * shift)
    for ob in range(o_n):
        b = _find_or_insert(np.int64(o_blocks[ob, 0]), np.int64(o_blocks[ob, 1]),
                            np.int64(o_blocks[ob, 2]), blocks, nblk, table_keys, table_vals,
                            bits)
        dst = b * ncell
        src = ob * ncell
        for c in range(ncell):
            alpha[dst + c] += o_alpha[src + c]
            beta[dst + c] += o_beta[src + c]
        if track_p and o_track:
            for c in range(ncell):
                sum_p[dst + c] += o_sum_p[src + c]
                end_count[dst + c] += o_end_count[src + c]


@njit(cache=True, nogil=True)
def _flat_index_kernel(keys, table_keys, table_vals, bits, shift):
    """Flat storage index of each cell key, -1 for cells in unallocated blocks."""
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    out = np.empty(keys.shape[0], dtype=np.int64)
    for i in range(keys.shape[0]):
        kx = np.int64(keys[i, 0])
        ky = np.int64(keys[i, 1])
        kz = np.int64(keys[i, 2])
        b = _find(kx >> shift, ky >> shift, kz >> shift, table_keys, table_vals, bits)
        if b < 0:
            out[i] = -1
        else:
            out[i] = (b << s3) + ((kz & lmask) << s2) + ((ky & lmask) << shift) + (kx & lmask)
    return out


#: which cells :func:`_count_block_cells_kernel` / :func:`_fill_block_cells_kernel` select:
#: observed (α + β > 0, or an end counted); with ends; static: observed with α + β ≥
#: ``min_obs`` and α ≥ ``threshold`` · (α + β), in float32 (``CountingGrid.static_cells``)
OBSERVED, ENDS, STATIC = 0, 1, 2


@njit(cache=True, nogil=True)
def _count_block_cells_kernel(sel, alpha, beta, end_count, track_p, shift, mode=0,
                              threshold=np.float32(0.0), min_obs=np.float32(0.0)):
    """Cells of blocks ``sel`` that ``mode`` selects (:data:`OBSERVED`, :data:`ENDS`,
    :data:`STATIC`), one loop per mode so that each stays a plain counting loop."""
    ncell = np.int64(1) << (3 * shift)
    n = 0
    for j in range(sel.shape[0]):
        base = np.int64(sel[j]) * ncell
        if mode == 1:
            for c in range(ncell):
                n += end_count[base + c] > 0
        elif mode == 2:
            for c in range(ncell):
                tot = alpha[base + c] + beta[base + c]
                n += tot > 0 and tot >= min_obs and alpha[base + c] >= threshold * tot
        elif track_p:
            for c in range(ncell):
                n += alpha[base + c] + beta[base + c] > 0 or end_count[base + c] > 0
        else:
            for c in range(ncell):
                n += alpha[base + c] + beta[base + c] > 0
    return n


@njit(cache=True, nogil=True)
def _fill_block_cells_kernel(sel, blocks, alpha, beta, sum_p, end_count, track_p, shift,
                             keys, a, b, sp, cnt, mode=0, threshold=np.float32(0.0),
                             min_obs=np.float32(0.0)):
    """Write the cells of blocks ``sel`` that ``mode`` selects in storage order
    (block by block, x fastest) into ``keys`` ((M, 3), int32 or int64) and the value arrays
    (M from :func:`_count_block_cells_kernel`)."""
    ncell = np.int64(1) << (3 * shift)
    lmask = (np.int64(1) << shift) - 1
    i = 0
    for j in range(sel.shape[0]):
        blk = np.int64(sel[j])
        base = blk * ncell
        bx = np.int64(blocks[blk, 0]) << shift
        by = np.int64(blocks[blk, 1]) << shift
        bz = np.int64(blocks[blk, 2]) << shift
        for c in range(ncell):
            f = base + c
            if mode == 1:
                take = end_count[f] > 0
            elif mode == 2:
                tot = alpha[f] + beta[f]
                take = tot > 0 and tot >= min_obs and alpha[f] >= threshold * tot
            else:
                take = alpha[f] + beta[f] > 0 or (track_p and end_count[f] > 0)
            if take:  # the predicate written out: a helper function was 5x slower here
                keys[i, 0] = bx + (c & lmask)
                keys[i, 1] = by + ((c >> shift) & lmask)
                keys[i, 2] = bz + (c >> (2 * shift))
                a[i] = alpha[f]
                b[i] = beta[f]
                if track_p:
                    sp[i] = sum_p[f]
                    cnt[i] = end_count[f]
                i += 1


@njit(cache=True, nogil=True)
def _static_at_kernel(points, voxel_size, threshold, alpha, beta, table_keys, table_vals,
                      bits, shift, limit):
    """(N,) bool: the cell of each (N, 3) float64 world point is observed and its
    m = α / (α + β) (float32) is at least ``threshold`` (float32), in one pass."""
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        kx = np.int64(np.floor(points[i, 0] / voxel_size))
        ky = np.int64(np.floor(points[i, 1] / voxel_size))
        kz = np.int64(np.floor(points[i, 2] / voxel_size))
        bx = kx >> shift
        by = ky >> shift
        bz = kz >> shift
        if bx < -limit or bx >= limit or by < -limit or by >= limit or bz < -limit \
                or bz >= limit:
            continue
        b = _find(bx, by, bz, table_keys, table_vals, bits)
        if b < 0:
            continue
        f = (b << s3) + ((kz & lmask) << s2) + ((ky & lmask) << shift) + (kx & lmask)
        a = alpha[f]
        tot = a + beta[f]
        if tot > 0:
            out[i] = np.float32(a / tot) >= threshold
    return out


@njit(cache=True, nogil=True)
def _block_runs_pass(keys, shift, starts, blocks):
    """The number of runs of :func:`_block_runs_kernel`; with room in ``starts`` and
    ``blocks``, each run's first cell and packed block written there."""
    fill = blocks.shape[0] > 0
    r = 0
    last = np.int64(0)
    for i in range(keys.shape[0]):
        b = _pack(np.int64(keys[i, 0]) >> shift, np.int64(keys[i, 1]) >> shift,
                  np.int64(keys[i, 2]) >> shift)
        if i == 0 or b != last:
            if fill:
                starts[r] = i
                blocks[r] = b
            r += 1
            last = b
    return r


@njit(cache=True, nogil=True)
def _block_runs_kernel(keys, shift):
    """Runs of consecutive cells of one block in (K, 3) integer cells: (starts (R + 1,)
    int64, the last = K; packed block keys (R,) int64, :func:`_pack`). Two passes, so
    nothing the size of the cells is allocated."""
    r = _block_runs_pass(keys, shift, np.zeros(0, np.int64), np.zeros(0, np.int64))
    starts = np.empty(r + 1, np.int64)
    blocks = np.empty(r, np.int64)
    _block_runs_pass(keys, shift, starts, blocks)
    starts[r] = keys.shape[0]
    return starts, blocks


@njit(cache=True, nogil=True)
def _count_observed_blocks_kernel(alpha, beta, nblocks, ncell):
    """Blocks among the first ``nblocks`` with a cell of α + β > 0."""
    count = 0
    for blk in range(nblocks):
        base = blk * ncell
        for c in range(ncell):
            if alpha[base + c] + beta[base + c] > 0:
                count += 1
                break
    return count
