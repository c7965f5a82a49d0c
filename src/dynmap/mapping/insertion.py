"""The numba kernels that insert a scan's beams into the counting grid
(:mod:`dynmap.mapping.grid`): eqs. 2-4 per beam, the `dynmap` preset's surface margin and hit
precedence, and the split of one scan's beams over two threads.

One idea, kept in one module: a beam walk (:func:`insert_beams`) that touches each cell of the
beam once, with block-local coordinates, unrolled by hand (the common single-axis steps get
their own branches), and that writes only the cells whose index on one axis lies in a window
``[lo, hi]``. That window is what lets two threads insert one scan without locks and with the
single-threaded result, bit for bit:

* a ray from the origin never comes back across the slab ``c = c0`` of cells that holds the
  origin (``c0`` its cell index on the split axis, x or y): the cells with ``c > c0`` are
  reached only by beams whose direction on that axis is positive, after a prefix inside the
  slab;
* so the *lower* thread owns the cells ``c ≤ c0``: it walks every beam that does not go
  positive whole, and the positive ones up to where they leave the slab; the *upper* thread
  owns ``c > c0``: it walks the positive beams from where they leave the slab. Both go in
  beam order.

So every cell sees exactly the updates, in exactly the order (beam order), of the
sequential walk: the float32 sums are the same. Blocks a thread has to allocate go to its
own slot range and private hash table (the shared table is only read), and are moved into
the shared table afterwards (:func:`merge_private_blocks`); a block that both threads
allocated holds cells of only one side in each copy, so adding the copies adds zeros.

Hit precedence: a scan's hit cells (and with inflation the cube around them) are marked
first (:func:`stamp_hits`) in a 1-bit-per-cell mask per block, valid for the scan whose id
the block carries (``mask_scan``), so no per-cell stamp is kept and nothing needs clearing.
The walks then do not look at the marks (a per-cell test cost a fifth of the walk): the β
of the marked cells is saved before them and put back after them (:func:`keep_stamped`),
and the end cells' β += p, listed by the walks in beam order, follow
(:func:`apply_listed_ends`; their α, Σp and end count, which no walk touches, are updated
at once). That is the same map bit for bit: a marked cell gets only its end updates, in
beam order, as before, and every other cell only the walks' β += 1, whose order does not
matter. With two threads each lists the ends of the cells it owns, so the lists, applied
one after the other, keep every cell's order.
Each beam's end (world frame, after the range rules), kind, weight and free share are
computed once per scan (:func:`beam_ends`), in a loop the CPU can overlap, and read by the
marking and the walks.
The grid's arrays travel as one tuple ``G = (alpha, beta, sum_p, end_count, blocks, nblk,
table_keys, table_vals, masks, mask_scan)``; a thread's private allocation as
``P = (keys, vals, count, bits, first slot)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dynmap.mapping.kernels import _EMPTY, _find, _find_or_insert, _pack, _slot
from dynmap.mapping.traversal import _dda_setup

__all__ = ["ALL", "DROPPED", "HIT", "LOWER", "NO_HIT", "UPPER", "apply_listed_ends", "beam_ends",
           "insert_beams", "keep_stamped", "merge_private_blocks", "split_balance",
           "stamp_hits"]

#: ``side`` of :func:`insert_beams`: every cell (one thread), or the lower / upper part of a
#: two-thread insertion (module docstring)
ALL, LOWER, UPPER = 0, -1, 1
_ALL, _LOWER, _UPPER = ALL, LOWER, UPPER
_FAR = np.int64(1) << 40


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _free_fraction(i, points, normals, ox, oy, oz, transform, margin):
    """:func:`dynmap.mapping.cells.surface_free_fraction` of point ``i`` (float32): the
    fraction of the beam, from the sensor, that may clear cells. Written with selects, not
    branches, so that a loop over the points vectorises (4 times faster)."""
    if transform:  # the point relative to the sensor, in the frame of its normal
        e0 = np.float64(points[i, 0])
        e1 = np.float64(points[i, 1])
        e2 = np.float64(points[i, 2])
    else:
        e0 = np.float64(points[i, 0]) - ox
        e1 = np.float64(points[i, 1]) - oy
        e2 = np.float64(points[i, 2]) - oz
    dist = abs(e2)  # unknown normals: a horizontal surface
    if normals.shape[0] > 0:
        n0 = np.float64(normals[i, 0])
        n1 = np.float64(normals[i, 1])
        n2 = np.float64(normals[i, 2])
        length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        known = length > 1e-9 and length < np.inf  # not zero, NaN or infinite
        along = abs(e0 * n0 + e1 * n1 + e2 * n2) / (length if known else 1.0)
        dist = along if known else dist
    free = min(max(1.0 - margin / (dist if dist != 0.0 else 1.0), 0.0), 1.0)
    return np.float32(free if dist != 0.0 else 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _free_fractions(points, normals, ox, oy, oz, transform, margin, free):
    """:func:`_free_fraction` of every point into ``free``: a loop of its own, which
    vectorises."""
    for i in range(points.shape[0]):
        free[i] = _free_fraction(i, points, normals, ox, oy, oz, transform, margin)


#: ``kind`` of a beam after the range rules (:func:`beam_ends`): dropped (nearer than
#: min_range, or beyond max_range when far points are dropped), a maximum-range beam (no hit),
#: or a hit
DROPPED, NO_HIT, HIT = 0, 1, 2


@njit(cache=True, nogil=True, error_model="numpy")
def beam_ends(rot, trans, transform, points, p, dirs, normals, margin, max_range, min_range,
              far_as_max_range, no_return_range, ends, kind, weight, free):
    """Every beam's end after the range rules, once per scan, for the marking and the walks
    to read (in a loop of its own the CPU overlaps the beams; inside the marking loop the
    same arithmetic cost 30 ns a point).

    The rules: a point nearer than ``min_range`` to the origin is dropped; one farther than
    ``max_range`` is cut to a maximum-range beam of that length (``far_as_max_range``) or
    dropped; a no-return direction becomes a maximum-range beam of ``no_return_range``.

    Args:
        rot, trans: (3, 3), (3,) float64 sensor-to-world rotation and origin.
        transform: whether ``points`` and ``dirs`` are in the sensor frame (else the world's).
        points: (N, 3) end points; p: (N,) float32 their dynamic probabilities.
        dirs: (K, 3) float64 unit no-return directions.
        normals: (N, 3) float32 surface normals of the points (frame of ``points``; empty:
            unknown); margin: the surface margin [m] (0: none).
        ends: (N + K, 3) float64 out: end points, world frame [m] (maximum-range beams cut).
        kind: (N + K,) uint8 out: :data:`DROPPED`, :data:`NO_HIT` or :data:`HIT`.
        weight: (N + K,) float32 out: p of a hit, else 0.
        free: (N,) float32 out: with ``margin`` > 0, the share of each point's beam that
            may clear cells (:func:`_free_fraction`; read for hits only); else untouched.
    """
    ox = trans[0]
    oy = trans[1]
    oz = trans[2]
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    npts = points.shape[0]
    near2 = min_range * min_range
    far2 = max_range * max_range
    for i in range(npts):
        qx = np.float64(points[i, 0])
        qy = np.float64(points[i, 1])
        qz = np.float64(points[i, 2])
        if transform:
            ex = r00 * qx + r01 * qy + r02 * qz + ox
            ey = r10 * qx + r11 * qy + r12 * qz + oy
            ez = r20 * qx + r21 * qy + r22 * qz + oz
        else:
            ex = qx
            ey = qy
            ez = qz
        dx = ex - ox
        dy = ey - oy
        dz = ez - oz
        d2 = dx * dx + dy * dy + dz * dz
        ends[i, 0] = ex
        ends[i, 1] = ey
        ends[i, 2] = ez
        weight[i] = np.float32(0.0)
        if d2 < near2:
            kind[i] = DROPPED
        elif d2 > far2:
            if far_as_max_range:
                s = max_range / math.sqrt(d2)
                ends[i, 0] = ox + dx * s
                ends[i, 1] = oy + dy * s
                ends[i, 2] = oz + dz * s
                kind[i] = NO_HIT
            else:
                kind[i] = DROPPED
        else:
            kind[i] = HIT
            weight[i] = p[i]
    if margin > 0.0:
        _free_fractions(points, normals, ox, oy, oz, transform, margin, free)
    for j in range(dirs.shape[0]):
        qx = dirs[j, 0]
        qy = dirs[j, 1]
        qz = dirs[j, 2]
        if transform:
            ux = r00 * qx + r01 * qy + r02 * qz
            uy = r10 * qx + r11 * qy + r12 * qz
            uz = r20 * qx + r21 * qy + r22 * qz
        else:
            ux = qx
            uy = qy
            uz = qz
        i = npts + j
        ends[i, 0] = ox + ux * no_return_range
        ends[i, 1] = oy + uy * no_return_range
        ends[i, 2] = oz + uz * no_return_range
        kind[i] = NO_HIT
        weight[i] = np.float32(0.0)


@njit(cache=True, nogil=True)
def _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits, pkeys, pvals, pcount,
                  pbits, slot0):
    """Slot of block (bx, by, bz) in a two-thread insertion: the shared table's, else this
    thread's own, allocated in its slot range and private table where missing."""
    b = _find(bx, by, bz, table_keys, table_vals, bits)
    if b >= 0:
        return b
    key = _pack(bx, by, bz)
    mask = (np.int64(1) << pbits) - 1
    h = _slot(key, pbits)
    while True:
        k = pkeys[h]
        if k == key:
            return np.int64(pvals[h])
        if k == _EMPTY:
            b = slot0 + pcount[0]
            pcount[0] += 1
            pkeys[h] = key
            pvals[h] = b
            blocks[b, 0] = bx
            blocks[b, 1] = by
            blocks[b, 2] = bz
            return b
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def insert_beams(G, bits, shift, capacity, track_p, E, P, budget, v, trans, margin, ends, kind,
                 weight, free, axis, side, start):
    """Apply eqs. 2-4 for beams ``start …`` (points first, then no-return directions), whose
    ends, kinds, weights and free shares :func:`beam_ends` computed.

    ``side``: :data:`ALL` (every cell of every beam), or :data:`LOWER` / :data:`UPPER`: the
    cells one thread of a two-thread insertion owns (module docstring; blocks allocated
    through ``P``). Each hit's end-cell update (α, β, Σp, end count) follows its walk;
    with hit precedence (``E = (cells, p, count)`` with room for every hit) its β += p is
    only listed, ``cells[count[0]] = cell``, ``p[count[0]] = p``, to be applied by
    :func:`apply_listed_ends` once :func:`keep_stamped` has undone the walks in the marked
    cells (``E`` with empty arrays: applied at once). With ``margin`` > 0 a hit beam clears
    only the fraction ``free`` (:func:`_free_fraction`) of its length.

    Returns the index of the first beam not applied: ``len(kind)`` when all
    were, otherwise the beam that might need more blocks than ``capacity`` (or, in a two-thread
    insertion, ``budget`` private blocks) allows.
    """
    ox = trans[0]
    oy = trans[1]
    oz = trans[2]
    total = kind.shape[0]
    o_axis = ox if axis == 0 else oy
    c0 = np.int64(np.floor(o_axis / v))
    alpha, beta, sum_p, end_count, blocks, nblk, table_keys, table_vals = G[:8]
    pkeys, pvals, pcount, pbits, slot0 = P
    end_cells, end_p, nends = E
    listed = end_cells.shape[0] > 0
    private = pbits > 0
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    # Consecutive beams of a scan start in the same block: remember it.
    cbx = _FAR
    cby = cbx
    cbz = cbx
    cblock = np.int64(0)
    for i in range(start, total):
        k = kind[i]
        if k == DROPPED:
            continue
        hit = k == HIT
        w = weight[i]
        ex = ends[i, 0]
        ey = ends[i, 1]
        ez = ends[i, 2]
        # windowed: the beam's prefix inside the origin's slab on the split axis is special;
        # slab: only that prefix is this thread's.
        windowed = False
        slab = False
        if side != _ALL:
            positive = ((ex if axis == 0 else ey) - o_axis) > 0.0
            if side == _UPPER and not positive:
                continue
            windowed = positive
            slab = side == _LOWER
        room = budget - pcount[0] if private else capacity - nblk[0]
        tstop = np.inf
        if hit and margin > 0.0:
            fx = abs(ex - ox)
            fy = abs(ey - oy)
            fz = abs(ez - oz)
            # Crossing times are scaled by the product of the non-zero |d| (_dda_setup).
            tstop = free[i] * ((fx if fx > 0.0 else 1.0) * (fy if fy > 0.0 else 1.0)
                               * (fz if fz > 0.0 else 1.0))
        (ix, iy, iz, sx, sy, sz, rx, ry, rz, tx, ty, tz, dtx, dty, dtz,
         jx, jy, jz) = _dda_setup(ox, oy, oz, ex, ey, ez, v)
        # A segment visits at most 1 + (block steps per axis) blocks.
        if 1 + abs((jx >> shift) - (ix >> shift)) + abs((jy >> shift) - (iy >> shift)) \
                + abs((jz >> shift) - (iz >> shift)) > room:
            return i
        bx = ix >> shift
        by = iy >> shift
        bz = iz >> shift
        lx = ix & lmask
        ly = iy & lmask
        lz = iz & lmask
        remaining = rx + ry + rz
        if remaining == 0 and not hit:
            continue  # a maximum-range beam shorter than one cell touches nothing
        tcur = 0.0
        jumped = False
        have = False  # base belongs to block (bx, by, bz)
        base = np.int64(0)
        if windowed:
            # A positive beam's prefix inside the origin's slab: the lower thread writes it,
            # the upper one skips it (a beam never returns to the slab once it left).
            ca = ix if axis == 0 else iy
            sa = sx if axis == 0 else sy
            if slab and ca != c0:
                continue  # starts below the slab (origin on a cell face, going negative)
            while remaining > 0 and ca == c0:
                if tcur >= tstop:
                    jumped = True
                    break
                if slab:
                    if not have:
                        if bx == cbx and by == cby and bz == cbz:
                            b = cblock
                        else:
                            b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits,
                                              pkeys, pvals, pcount, pbits, slot0) \
                                if private else _find_or_insert(bx, by, bz, blocks, nblk,
                                                                table_keys, table_vals, bits)
                            cbx = bx
                            cby = by
                            cbz = bz
                            cblock = b
                        base = b << s3
                        have = True
                    beta[base + (lz << s2) + (ly << shift) + lx] += 1.0
                t = min(tx, min(ty, tz))
                tcur = t
                if tx == t:
                    lx += sx
                    rx -= 1
                    remaining -= 1
                    tx = tx + dtx if rx > 0 else np.inf
                    if axis == 0:
                        ca += sa
                    if lx & ~lmask:
                        lx &= lmask
                        bx += sx
                        have = False
                if ty == t:
                    ly += sy
                    ry -= 1
                    remaining -= 1
                    ty = ty + dty if ry > 0 else np.inf
                    if axis == 1:
                        ca += sa
                    if ly & ~lmask:
                        ly &= lmask
                        by += sy
                        have = False
                if tz == t:
                    lz += sz
                    rz -= 1
                    remaining -= 1
                    tz = tz + dtz if rz > 0 else np.inf
                    if lz & ~lmask:
                        lz &= lmask
                        bz += sz
                        have = False
            end_in_slab = ((jx if axis == 0 else jy) == c0) if jumped else ca == c0
            if slab:
                if not hit or not end_in_slab:
                    continue
            elif (remaining == 0 or jumped) and end_in_slab:
                continue  # the rest of the beam, its end included, is the lower thread's
            elif not jumped:
                have = False  # the walk enters this thread's half: look its block up
        if not jumped and not have and (remaining > 0 or hit):
            if bx == cbx and by == cby and bz == cbz:
                b = cblock
            else:
                b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits, pkeys,
                                  pvals, pcount, pbits, slot0) if private else \
                    _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals, bits)
                # consecutive beams start (or leave the origin's slab) in the same block
                cbx = bx
                cby = by
                cbz = bz
                cblock = b
            base = b << s3
            have = True
        # The cell's index follows the walk (one add per step); a block change recomputes it.
        idx = base + (lz << s2) + (ly << shift) + lx
        while remaining > 0 and not jumped:
            if tcur >= tstop:
                # The rest of the beam runs close to the surface it hit: no more β.
                jumped = True
                break
            beta[idx] += 1.0
            # Nested comparisons pick the single earliest crossing (the common case) with two
            # branches; exact ties fall through to the general step of all tied axes. A
            # block is looked up as soon as the walk enters it, unless nothing will be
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
                        have = False
                        if remaining > 0 or hit:
                            b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits,
                                              pkeys, pvals, pcount, pbits, slot0) \
                                if private else _find_or_insert(bx, by, bz, blocks, nblk,
                                                                table_keys, table_vals, bits)
                            base = b << s3
                            have = True
                            idx = base + (lz << s2) + (ly << shift) + lx
                    else:
                        idx += sx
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
                        have = False
                        if remaining > 0 or hit:
                            b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits,
                                              pkeys, pvals, pcount, pbits, slot0) \
                                if private else _find_or_insert(bx, by, bz, blocks, nblk,
                                                                table_keys, table_vals, bits)
                            base = b << s3
                            have = True
                            idx = base + (lz << s2) + (ly << shift) + lx
                    else:
                        idx += (sy << shift)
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
            if moved:
                have = False
                if remaining > 0 or hit:
                    b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits, pkeys,
                                      pvals, pcount, pbits, slot0) if private else \
                        _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals, bits)
                    base = b << s3
                    have = True
            idx = base + (lz << s2) + (ly << shift) + lx
        if not hit:
            continue
        if jumped:  # the end cell (its block may be another)
            if (jx >> shift) != bx or (jy >> shift) != by or (jz >> shift) != bz:
                have = False
            bx = jx >> shift
            by = jy >> shift
            bz = jz >> shift
            lx = jx & lmask
            ly = jy & lmask
            lz = jz & lmask
        if not have:
            b = _private_slot(bx, by, bz, blocks, table_keys, table_vals, bits, pkeys, pvals,
                              pcount, pbits, slot0) if private else \
                _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals, bits)
            base = b << s3
        idx = base + (lz << s2) + (ly << shift) + lx
        alpha[idx] += np.float32(1.0) - w
        if listed:
            end_cells[nends[0]] = idx
            end_p[nends[0]] = w
            nends[0] += 1
        else:
            beta[idx] += w
        if track_p:
            sum_p[idx] += w
            end_count[idx] += 1.0
    return total


@njit(cache=True, nogil=True)
def stamp_hits(G, bits, shift, capacity, scan_id, inflate, v, ends, kind, npts, start,
               stamped, nstamped):
    """Mark the end cells of this scan's hits (beams ``start … npts - 1`` of
    :func:`beam_ends`' ``ends`` and ``kind``), and with ``inflate`` > 0 every cell within
    ``inflate`` cells of them (a cube), in their blocks' masks for scan ``scan_id``; the
    slot of each block first marked in this scan is appended to ``stamped`` (``nstamped[0]``
    listed so far).

    Returns the first hit not processed (the capacity or ``stamped`` is too small),
    ``npts`` when done.
    """
    blocks, nblk, table_keys, table_vals, masks, mask_scan = G[4], G[5], G[6], G[7], G[8], \
        G[9]
    lmask = (np.int64(1) << shift) - 1
    s2 = 2 * shift
    s3 = 3 * shift
    wshift = s3 - 6 if s3 > 6 else 0
    words = np.int64(1) << wshift
    reach = (2 * inflate + 1) ** 3  # blocks a hit can touch, at most one per cell
    # The blocks a hit's cube covers, looked up once per hit in the order the rows reach
    # them (z, then y, then x: the allocation order of a row-by-row walk), and kept while
    # the next hits cover the same blocks (consecutive returns mostly do).
    span = (2 * inflate) // (np.int64(1) << shift) + 2  # blocks per axis, at most
    slots = np.empty(span * span * span, dtype=np.int64)
    pbx = _FAR  # the blocks of the last cube: first block and count per axis
    pby = pbx
    pbz = pbx
    pnx = np.int64(0)
    pny = pnx
    pnz = pnx
    lx0 = _FAR  # the last stamped end cell
    ly0 = lx0
    lz0 = lx0
    for i in range(start, npts):
        if kind[i] != HIT:
            continue
        kx0 = np.int64(np.floor(ends[i, 0] / v))
        ky0 = np.int64(np.floor(ends[i, 1] / v))
        kz0 = np.int64(np.floor(ends[i, 2] / v))
        if kx0 == lx0 and ky0 == ly0 and kz0 == lz0:
            continue  # consecutive returns often share a cell: marked already
        if nblk[0] + reach > capacity or nstamped[0] + reach > stamped.shape[0]:
            return i
        lx0 = kx0
        ly0 = ky0
        lz0 = kz0
        x_lo = kx0 - inflate
        x_hi = kx0 + inflate
        bx0 = x_lo >> shift
        by0 = (ky0 - inflate) >> shift
        bz0 = (kz0 - inflate) >> shift
        nbx = (x_hi >> shift) - bx0 + 1
        nby = ((ky0 + inflate) >> shift) - by0 + 1
        nbz = ((kz0 + inflate) >> shift) - bz0 + 1
        if bx0 != pbx or by0 != pby or bz0 != pbz or nbx != pnx or nby != pny \
                or nbz != pnz:
            k = 0
            for bz in range(bz0, bz0 + nbz):
                for by in range(by0, by0 + nby):
                    for bx in range(bx0, bx0 + nbx):
                        b = _find_or_insert(bx, by, bz, blocks, nblk, table_keys, table_vals,
                                            bits)
                        mbase = b << wshift
                        if mask_scan[b] != scan_id:  # the mask of an earlier scan: clear it
                            mask_scan[b] = scan_id
                            for j in range(words):
                                masks[mbase + j] = np.uint64(0)
                            stamped[nstamped[0]] = b
                            nstamped[0] += 1
                        slots[k] = mbase
                        k += 1
            pbx = bx0
            pby = by0
            pbz = bz0
            pnx = nbx
            pny = nby
            pnz = nbz
        # The cube row by row: a row's cells inside one block are contiguous bits of one
        # mask word (cells are stored x fastest), so each is set with one OR.
        for kz in range(kz0 - inflate, kz0 + inflate + 1):
            zrow = ((kz >> shift) - bz0) * nby
            zoff = (kz & lmask) << s2
            for ky in range(ky0 - inflate, ky0 + inflate + 1):
                yrow = (zrow + (ky >> shift) - by0) * nbx - bx0
                row = zoff + ((ky & lmask) << shift)
                kx = x_lo
                while kx <= x_hi:
                    bx = kx >> shift
                    last = min(x_hi, ((bx + 1) << shift) - 1)  # within this block
                    li = row + (kx & lmask)
                    run = np.uint64((np.int64(1) << (last - kx + 1)) - 1)
                    masks[slots[yrow + bx] + (li >> 6)] |= run << np.uint64(li & 63)
                    kx = last + 1
    return npts


#: de Bruijn sequence and table: the index of a word's lowest set bit in three operations
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN_INDEX = np.array([0, 1, 48, 2, 57, 49, 28, 3, 61, 58, 50, 42, 38, 29, 17, 4, 62, 55,
                            59, 36, 53, 51, 43, 22, 45, 39, 33, 30, 24, 18, 12, 5, 63, 47, 56,
                            27, 60, 41, 37, 16, 54, 35, 52, 21, 44, 32, 23, 11, 46, 26, 40, 15,
                            34, 20, 31, 10, 25, 14, 19, 9, 13, 8, 7, 6], dtype=np.int64)


@njit(cache=True, nogil=True, inline="always")
def _popcount(w):
    w = w - ((w >> np.uint64(1)) & np.uint64(0x5555555555555555))
    w = (w & np.uint64(0x3333333333333333)) + ((w >> np.uint64(2))
                                               & np.uint64(0x3333333333333333))
    w = (w + (w >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return np.int64((w * np.uint64(0x0101010101010101)) >> np.uint64(56))


@njit(cache=True, nogil=True)
def keep_stamped(G, shift, stamped, nstamped, saved, restore):
    """Save (``restore`` False) the β of every cell marked in blocks ``stamped[:nstamped]``
    into ``saved``, or put it back from there (``restore`` True), cell by cell in block,
    word and bit order.

    Returns the number of marked cells, or ``-count`` when ``saved`` is too short to save
    them (nothing is written then).
    """
    beta, masks = G[1], G[8]
    s3 = 3 * shift
    wshift = s3 - 6 if s3 > 6 else 0
    words = np.int64(1) << wshift
    if not restore:
        count = np.int64(0)
        for j in range(nstamped):
            mbase = np.int64(stamped[j]) << wshift
            for k in range(words):
                count += _popcount(masks[mbase + k])
        if count > saved.shape[0]:
            return -count
    n = np.int64(0)
    for j in range(nstamped):
        b = np.int64(stamped[j])
        mbase = b << wshift
        base = b << s3
        for k in range(words):
            w = masks[mbase + k]
            cell = base + (k << 6)
            while w != np.uint64(0):
                low = w & (~w + np.uint64(1))
                i = cell + _DEBRUIJN_INDEX[np.int64((low * _DEBRUIJN) >> np.uint64(58))]
                if restore:
                    beta[i] = saved[n]
                else:
                    saved[n] = beta[i]
                n += 1
                w ^= low
    return n


@njit(cache=True, nogil=True)
def apply_listed_ends(beta, end_cells, end_p, n):
    """β += p of the end cells :func:`insert_beams` listed, in the order listed."""
    for i in range(n):
        beta[end_cells[i]] += end_p[i]


@njit(cache=True, nogil=True)
def split_balance(v, origin, ends, kind):
    """(4,) float64 cells crossed by the beams going −x, +x, −y, +y (world frame; the ends
    and kinds of :func:`beam_ends`, dropped beams left out): how evenly a split on x or on y
    shares a scan's work between threads."""
    out = np.zeros(4, dtype=np.float64)
    for i in range(kind.shape[0]):
        if kind[i] == DROPPED:
            continue
        dx = ends[i, 0] - origin[0]
        dy = ends[i, 1] - origin[1]
        dz = ends[i, 2] - origin[2]
        work = (abs(dx) + abs(dy) + abs(dz)) / v
        if dx < 0.0:
            out[0] += work
        elif dx > 0.0:
            out[1] += work
        if dy < 0.0:
            out[2] += work
        elif dy > 0.0:
            out[3] += work
    return out


@njit(cache=True, nogil=True)
def _insert_key(key, b, table_keys, table_vals, bits):
    mask = (np.int64(1) << bits) - 1
    h = _slot(key, bits)
    while table_keys[h] != _EMPTY:
        h = (h + 1) & mask
    table_keys[h] = key
    table_vals[h] = b


@njit(cache=True, nogil=True)
def merge_private_blocks(G, bits, shift, track_p, slot1, count0, count1):
    """Make the blocks a two-thread insertion allocated shared: the lower thread's (at
    slots ``nblk …``) enter the table where they are; the upper thread's (at ``slot1 …``)
    move down behind them, or, where the lower thread allocated the same block, are added
    into it (each copy holds only its own side's cells, so this adds zeros). Vacated slots
    are zeroed."""
    alpha, beta, sum_p, end_count, blocks, nblk, table_keys, table_vals, masks, mask_scan = G
    ncell = np.int64(1) << (3 * shift)
    n0 = nblk[0]
    for b in range(n0, n0 + count0):
        _insert_key(_pack(np.int64(blocks[b, 0]), np.int64(blocks[b, 1]),
                          np.int64(blocks[b, 2])), b, table_keys, table_vals, bits)
    nblk[0] = n0 + count0
    for s in range(slot1, slot1 + count1):
        bx = np.int64(blocks[s, 0])
        by = np.int64(blocks[s, 1])
        bz = np.int64(blocks[s, 2])
        g = _find(bx, by, bz, table_keys, table_vals, bits)
        if g < 0:
            g = nblk[0]
            nblk[0] = g + 1
            _insert_key(_pack(bx, by, bz), g, table_keys, table_vals, bits)
            blocks[g, 0] = bx
            blocks[g, 1] = by
            blocks[g, 2] = bz
        if g == s:
            continue
        dst = g * ncell
        src = s * ncell
        for c in range(ncell):
            alpha[dst + c] += alpha[src + c]
            beta[dst + c] += beta[src + c]
            alpha[src + c] = 0.0
            beta[src + c] = 0.0
        if track_p:
            for c in range(ncell):
                sum_p[dst + c] += sum_p[src + c]
                end_count[dst + c] += end_count[src + c]
                sum_p[src + c] = 0.0
                end_count[src + c] = 0.0
        blocks[s, 0] = 0
        blocks[s, 1] = 0
        blocks[s, 2] = 0
