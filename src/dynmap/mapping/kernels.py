"""The numba kernels of the counting grid (:mod:`dynmap.mapping.grid`): the block hash
table, and the per-beam insertion (eqs. 2-4), hit stamping, cell accumulation, block addition
and cell lookup over the grid's flat arrays.

One idea, kept in one module although it passes 400 lines: the insertion kernel walks each
beam with block-local coordinates and is unrolled by hand (the common single-axis steps get
their own branches), which is where the map's speed comes from; the hash-table helpers it
inlines live beside it. Every kernel is checked against the plain references in
``tests/mapping`` (``Fraction`` traversal, literal α/β).

Packed block keys: 21 bits per coordinate (:data:`BITS`), so blocks satisfy
``|b| < 2^20`` (:data:`LIMIT`); an empty hash slot holds :data:`EMPTY`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dynmap.mapping.traversal import _dda_setup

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


# ----------------------------------------------------------------------------- insertion


@njit(cache=True, nogil=True)
def _beam_end(i, points, p, dirs, rot, ox, oy, oz, transform, max_range, min_range,
              far_as_max_range, no_return_range):
    """End of beam ``i`` (points first, then no-return directions) after the range rules.

    Returns (valid, hit, w, ex, ey, ez): ``valid`` False for a dropped beam, ``hit`` False for
    a maximum-range beam (cut at max_range), ``w`` its p.
    """
    npts = points.shape[0]
    if i < npts:
        qx = points[i, 0]
        qy = points[i, 1]
        qz = points[i, 2]
        if transform:
            ex = rot[0, 0] * qx + rot[0, 1] * qy + rot[0, 2] * qz + ox
            ey = rot[1, 0] * qx + rot[1, 1] * qy + rot[1, 2] * qz + oy
            ez = rot[2, 0] * qx + rot[2, 1] * qy + rot[2, 2] * qz + oz
        else:
            ex = qx
            ey = qy
            ez = qz
        dx = ex - ox
        dy = ey - oy
        dz = ez - oz
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < min_range * min_range:
            return False, False, np.float32(0.0), ex, ey, ez
        if d2 > max_range * max_range:
            if not far_as_max_range:
                return False, False, np.float32(0.0), ex, ey, ez
            s = max_range / math.sqrt(d2)
            return True, False, np.float32(0.0), ox + dx * s, oy + dy * s, oz + dz * s
        return True, True, p[i], ex, ey, ez
    j = i - npts
    qx = dirs[j, 0]
    qy = dirs[j, 1]
    qz = dirs[j, 2]
    if transform:
        ux = rot[0, 0] * qx + rot[0, 1] * qy + rot[0, 2] * qz
        uy = rot[1, 0] * qx + rot[1, 1] * qy + rot[1, 2] * qz
        uz = rot[2, 0] * qx + rot[2, 1] * qy + rot[2, 2] * qz
    else:
        ux = qx
        uy = qy
        uz = qz
    return True, False, np.float32(0.0), ox + ux * no_return_range, \
        oy + uy * no_return_range, oz + uz * no_return_range


@njit(cache=True, nogil=True)
def _stamp_kernel(stamp, scan_id, blocks, nblk, capacity, table_keys, table_vals, bits, shift,
                  inflate, v, rot, trans, transform, points, p, dirs, start, max_range,
                  min_range, far_as_max_range, no_return_range):
    """Mark the end cells of this scan's hits, and with ``inflate`` > 0 every cell within
    ``inflate`` cells of them (a cube), with ``scan_id`` (for hit precedence).

    Returns the first beam not processed (capacity), ``len(points)`` when done.
    """
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    reach = (2 * inflate + 1) ** 3  # blocks a hit can touch, at most one per cell
    lx0 = np.int64(1) << 40  # the last stamped end cell
    ly0 = lx0
    lz0 = lx0
    cbx = np.int64(1) << 40
    cby = cbx
    cbz = cbx
    cbase = np.int64(0)
    for i in range(start, points.shape[0]):
        valid, hit, w, ex, ey, ez = _beam_end(i, points, p, dirs, rot, trans[0], trans[1],
                                              trans[2], transform, max_range, min_range,
                                              far_as_max_range, no_return_range)
        if not hit:
            continue
        if nblk[0] + reach > capacity:
            return i
        kx0 = np.int64(np.floor(ex / v))
        ky0 = np.int64(np.floor(ey / v))
        kz0 = np.int64(np.floor(ez / v))
        if kx0 == lx0 and ky0 == ly0 and kz0 == lz0:
            continue  # consecutive returns often share a cell: stamped already
        lx0 = kx0
        ly0 = ky0
        lz0 = kz0
        for kx in range(kx0 - inflate, kx0 + inflate + 1):
            for ky in range(ky0 - inflate, ky0 + inflate + 1):
                for kz in range(kz0 - inflate, kz0 + inflate + 1):
                    bx = kx >> shift
                    by = ky >> shift
                    bz = kz >> shift
                    if bx != cbx or by != cby or bz != cbz:
                        cbase = _find_or_insert(bx, by, bz, blocks, nblk, table_keys,
                                                table_vals, bits) << s3
                        cbx = bx
                        cby = by
                        cbz = bz
                    stamp[cbase + ((kx & lmask) << s2) + ((ky & lmask) << shift)
                          + (kz & lmask)] = scan_id
    return points.shape[0]


@njit(cache=True, nogil=True)
def _insert_kernel(alpha, beta, sum_p, end_count, track_p, stamp, scan_id, precedence,
                   free, blocks, nblk, capacity, table_keys, table_vals, bits, shift, v,
                   rot, trans, transform, points, p, dirs, start,
                   max_range, min_range, far_as_max_range, no_return_range):
    """Apply eqs. 2-4 for beams ``start …`` (points first, then no-return directions).

    With ``precedence``, cells whose ``stamp`` equals ``scan_id`` (end cells of this scan's
    hits) get no β from this scan's pass-throughs. ``free`` (one value per point, or empty
    for all 1) is the fraction of each hit beam, from the origin, whose cells get β: cells
    the beam enters only beyond it (near the surface it hit) get none.

    Returns the index of the first beam not applied: ``len(points) + len(dirs)`` when all
    were, otherwise the beam that might need more blocks than ``capacity`` allows.
    """
    bsize = np.int64(1) << shift
    lmask = bsize - 1
    s2 = 2 * shift
    s3 = 3 * shift
    ox = trans[0]
    oy = trans[1]
    oz = trans[2]
    total = points.shape[0] + dirs.shape[0]
    use_free = free.shape[0] == points.shape[0] and points.shape[0] > 0
    # Consecutive beams of a scan start in the same block: remember it.
    cbx = np.int64(1) << 40
    cby = cbx
    cbz = cbx
    cbase = np.int64(0)
    for i in range(start, total):
        valid, hit, w, ex, ey, ez = _beam_end(i, points, p, dirs, rot, ox, oy, oz, transform,
                                              max_range, min_range, far_as_max_range,
                                              no_return_range)
        if not valid:
            continue
        (ix, iy, iz, sx, sy, sz, rx, ry, rz, tx, ty, tz, dtx, dty, dtz,
         jx, jy, jz) = _dda_setup(ox, oy, oz, ex, ey, ez, v)
        # Crossing times are scaled by the product of the non-zero |d| (see _dda_setup), so
        # the carving limit is too; tcur is the time the walk entered the current cell.
        tstop = np.inf
        if hit and use_free:
            fx = abs(ex - ox)
            fy = abs(ey - oy)
            fz = abs(ez - oz)
            tstop = free[i] * ((fx if fx > 0.0 else 1.0) * (fy if fy > 0.0 else 1.0)
                               * (fz if fz > 0.0 else 1.0))
        tcur = 0.0
        bx = ix >> shift
        by = iy >> shift
        bz = iz >> shift
        # A segment visits at most 1 + (block steps per axis) blocks.
        bound = 1 + abs((jx >> shift) - bx) + abs((jy >> shift) - by) + abs((jz >> shift) - bz)
        if nblk[0] + bound > capacity:
            return i
        lx = ix & lmask
        ly = iy & lmask
        lz = iz & lmask
        remaining = rx + ry + rz
        if bx == cbx and by == cby and bz == cbz:
            base = cbase
        elif remaining > 0 or hit:
            base = _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals,
                                   bits) << s3
            cbx = bx
            cby = by
            cbz = bz
            cbase = base
        else:
            continue  # a maximum-range beam shorter than one cell touches nothing
        while remaining > 0:
            if tcur >= tstop:
                # The rest of the beam runs close to the surface it hit: no more β; jump to
                # the end cell.
                lx = jx & lmask
                ly = jy & lmask
                lz = jz & lmask
                if (jx >> shift) != bx or (jy >> shift) != by or (jz >> shift) != bz:
                    bx = jx >> shift
                    by = jy >> shift
                    bz = jz >> shift
                    base = _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals,
                                           bits) << s3
                break
            idx = base + (lx << s2) + (ly << shift) + lz
            if not precedence or stamp[idx] != scan_id:
                beta[idx] += 1.0
            # Nested comparisons pick the single earliest crossing (the common case) with
            # two branches; exact ties fall through to the general step of all tied axes.
            # A block is looked up as soon as the walk enters it, unless nothing will be
            # written there (the end cell of a maximum-range beam).
            if tx < ty:
                if tx < tz:
                    tcur = tx
                    lx += sx
                    rx -= 1
                    remaining -= 1
                    tx = tx + dtx if rx > 0 else np.inf
                    if lx & ~lmask:
                        lx &= lmask
                        bx += sx
                        if remaining > 0 or hit:
                            base = _find_or_insert(bx, by, bz, blocks, nblk, table_keys,
                                                   table_vals, bits) << s3
                    continue
            elif ty < tx:
                if ty < tz:
                    tcur = ty
                    ly += sy
                    ry -= 1
                    remaining -= 1
                    ty = ty + dty if ry > 0 else np.inf
                    if ly & ~lmask:
                        ly &= lmask
                        by += sy
                        if remaining > 0 or hit:
                            base = _find_or_insert(bx, by, bz, blocks, nblk, table_keys,
                                                   table_vals, bits) << s3
                    continue
            t = min(tx, min(ty, tz))
            tcur = t
            moved = False
            if tx == t:
                lx += sx
                rx -= 1
                remaining -= 1
                tx = tx + dtx if rx > 0 else np.inf
                if lx & ~lmask:
                    lx &= lmask
                    bx += sx
                    moved = True
            if ty == t:
                ly += sy
                ry -= 1
                remaining -= 1
                ty = ty + dty if ry > 0 else np.inf
                if ly & ~lmask:
                    ly &= lmask
                    by += sy
                    moved = True
            if tz == t:
                lz += sz
                rz -= 1
                remaining -= 1
                tz = tz + dtz if rz > 0 else np.inf
                if lz & ~lmask:
                    lz &= lmask
                    bz += sz
                    moved = True
            if moved and (remaining > 0 or hit):
                base = _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals,
                                       bits) << s3
        if hit:
            idx = base + (lx << s2) + (ly << shift) + lz
            alpha[idx] += np.float32(1.0) - w
            beta[idx] += w
            if track_p:
                sum_p[idx] += w
                end_count[idx] += 1.0
    return total


@njit(cache=True, nogil=True)
def _accumulate_cells_kernel(alpha, beta, sum_p, end_count, track_p, blocks, nblk, capacity,
                             table_keys, table_vals, bits, shift,
                             keys, a, b, sp, cnt, has_p, start):
    """Add per-cell values into the grid; returns the first cell not added (capacity)."""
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
        idx = base + ((kx & lmask) << s2) + ((ky & lmask) << shift) + (kz & lmask)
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
            out[i] = (b << s3) + ((kx & lmask) << s2) + ((ky & lmask) << shift) + (kz & lmask)
    return out
