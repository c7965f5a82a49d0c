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
contiguous numpy arrays (``alpha``/``beta`` of shape ``(capacity · block_size³,)``) and an
open-addressing hash table (linear probing, Fibonacci hashing of the packed block coordinates,
load ≤ 0.5) maps block coordinates to block slots. The numba insertion kernel walks each beam
with block-local coordinates and looks the hash table up only when the walk enters another
block (and the start block once per scan origin). Arrays grow by doubling between beams, never
during one, so a beam is never applied twice. β is float32: its integer counts are exact up to
2^24 ≈ 16.7 M beams per cell (only cells next to a sensor that stands still for hours reach
that, and they stay free either way).

Memory: 8 bytes per cell of every allocated block (4 KB per 8³ block), 4 more per cell each
for the optional probability sums and for ``hit_precedence``. Long no-return beams fan out over
a large, sparsely observed volume (the sky), which is why ``no_return_range`` exists.

Options beyond the paper (off by default): ``hit_precedence`` (OctoMap's rule that a scan's hit
cells get no β from the same scan's pass-throughs, which keeps ground cells that grazing beams
cross) and ``track_probability`` (per-cell mean p for the Fig. 4 picture).

Single-threaded by design: the sums are then bit-for-bit reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from dynmap.geometry import rotation_error
from dynmap.mapping.traversal import _dda_setup

__all__ = [
    "CountingGrid",
    "GridCells",
    "MapConfig",
    "PointLookup",
    "block_shard",
    "mean_probability_per_cell",
    "pack_keys",
]

#: Bits per packed block coordinate; blocks must satisfy |b| < 2^(_BITS - 1).
_BITS = 21
_MASK = (1 << _BITS) - 1
_LIMIT = 1 << (_BITS - 1)
_EMPTY = -1


class MapConfig(BaseModel):
    """Settings of the counting grid map (METHOD.md §4); the `mapping` section of a run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_size: float = Field(
        0.25, gt=0.0, description="Cell edge [m]; the paper uses 0.25 m.")
    block_size: int = Field(
        8, description="Cells per block edge (a power of two, 2 to 32); blocks of block_size^3 "
                       "cells are the unit of allocation and of sharding.")
    max_range: float = Field(
        120.0, gt=0.0, description="Maximum range [m] (HDL-64E: about 120 m). Beams longer "
                                   "than this are maximum-range beams, cut here; no-return "
                                   "directions are traversed to this range.")
    min_range: float = Field(
        0.0, ge=0.0, description="Points closer than this to the sensor origin [m] are dropped "
                                 "(e.g. hits on the ego vehicle); 0 keeps all.")
    far_points_as_max_range: bool = Field(
        True, description="Points farther than max_range are inserted as maximum-range beams "
                          "(traversed to max_range, no end-cell update); False drops them.")
    insert_no_return_beams: bool = Field(
        True, description="Insert the no-return directions a caller passes (e.g. empty range-"
                          "image pixels) as maximum-range beams; False ignores them.")
    no_return_range: float | None = Field(
        None, gt=0.0, description="Distance [m] no-return beams are traversed; None means "
                                  "max_range. Long no-return beams fan out over a large "
                                  "volume (sky): at 120 m they multiply the map's memory, "
                                  "so 30-50 m is a practical choice.")
    static_threshold: float = Field(
        0.5, ge=0.0, le=1.0, description="A cell is in the static map when its reflectance "
                                         "m = alpha / (alpha + beta) is at least this (eq. 1).")
    min_observations: int = Field(
        1, ge=1, description="A static cell needs at least this many beams touching it "
                             "(alpha + beta, i.e. ends plus traversals).")
    hit_precedence: bool = Field(
        False, description="Not in the paper (eq. 2 counts every pass): within one scan, a "
                           "cell that holds an end point of that scan gets no beta from the "
                           "scan's pass-throughs (OctoMap's rule). Keeps ground cells that "
                           "grazing beams cross; costs 4 bytes per cell and a second pass.")
    hit_inflation: int = Field(
        0, ge=0, le=2, description="With hit_precedence: also protect the cells within this "
        "many cells of a hit (a cube) from the same scan's pass-throughs, as DUFOMap inflates "
        "hits; covers the gaps between beams on thin or curved surfaces. 0 = the hit cell "
        "only.")
    surface_margin: float = Field(
        0.0, ge=0.0, description="Not in the paper (eq. 2 counts every pass): a beam gives "
        "no beta to cells it enters within this distance [m] of the surface it hit, measured "
        "along the surface normal (so a grazing beam over the ground stops clearing well "
        "before its end point). 0 = off (the paper's exact update). Normals come with the "
        "scan (insert_scan(normals=...)); unknown ones are taken as horizontal.")
    track_probability: bool = Field(
        False, description="Also accumulate per cell the sum of p and the number of end "
                           "points (for the mean-probability picture, paper Fig. 4); costs two "
                           "more float32 per cell.")

    @field_validator("block_size")
    @classmethod
    def _power_of_two(cls, b: int) -> int:
        if b < 2 or b > 32 or b & (b - 1):
            raise ValueError(f"block_size must be a power of two from 2 to 32, got {b}")
        return b

    @model_validator(mode="after")
    def _ranges(self) -> MapConfig:
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range "
                             f"({self.max_range})")
        return self


# ----------------------------------------------------------------------------- hash table


#: Named settings. ``paper``: eqs. 2-4 exactly as published. ``dynmap`` (the command line's
#: default): the same counting, but a beam stops clearing 0.4 m (along the surface normal)
#: before the surface it hit, and a scan's hits (and the cells next to them) get no β from
#: the same scan's pass-throughs; no-return beams clear up to 30 m. On the synthetic parking
#: lot with ground-truth p this keeps 96 % of the static cells instead of 32 %, while still
#: removing every dynamic cell (see the README).
MAP_PRESETS: dict[str, dict] = {
    "paper": {},
    "dynmap": {"surface_margin": 0.4, "hit_precedence": True, "hit_inflation": 1,
               "no_return_range": 30.0},
}


def map_config(preset: str = "dynmap", **overrides) -> MapConfig:
    """A :class:`MapConfig` from a named preset (:data:`MAP_PRESETS`) and overrides."""
    if preset not in MAP_PRESETS:
        raise ValueError(f"unknown map preset {preset!r}; known: {', '.join(MAP_PRESETS)}")
    return MapConfig(**{**MAP_PRESETS[preset], **overrides})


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


# ----------------------------------------------------------------------------- results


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

    def sorted(self) -> GridCells:
        """The same cells in lexicographic key order (x, then y, then z)."""
        order = np.lexsort((self.keys[:, 2], self.keys[:, 1], self.keys[:, 0]))
        return GridCells(self.keys[order], self.alpha[order], self.beta[order],
                         None if self.sum_p is None else self.sum_p[order],
                         None if self.end_count is None else self.end_count[order])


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


def _check_points(name: str, points) -> np.ndarray:
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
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


_NO_FREE = np.zeros(0, dtype=np.float32)
_EMPTY_DIRS = np.zeros((0, 3), dtype=np.float64)
_EMPTY_P = np.zeros(0, dtype=np.float32)


# ----------------------------------------------------------------------------- the map


class CountingGrid:
    """Sparse 3D grid of α (ends) and β (pass-throughs) per cell; see the module docstring.

    Args:
        config: map settings; defaults to :class:`MapConfig` ().
        capacity_blocks: initial block capacity (grows by doubling as needed).
    """

    def __init__(self, config: MapConfig | None = None, capacity_blocks: int = 1024) -> None:
        self.config = config if config is not None else MapConfig()
        self._shift = int(self.config.block_size).bit_length() - 1
        self._ncell = 1 << (3 * self._shift)
        self._nblk = np.zeros(1, dtype=np.int64)
        self._scan_id = 0  # stamps of hit_precedence; only ever grows
        cap = max(16, int(capacity_blocks))
        self._alloc(cap)

    # -- storage ---------------------------------------------------------------------------

    def _alloc(self, cap: int) -> None:
        track = self.config.track_probability
        self._cap = cap
        self._alpha = np.zeros(cap * self._ncell, dtype=np.float32)
        self._beta = np.zeros(cap * self._ncell, dtype=np.float32)
        self._sum_p = np.zeros(cap * self._ncell if track else 0, dtype=np.float32)
        self._end_count = np.zeros(cap * self._ncell if track else 0, dtype=np.float32)
        self._stamp = np.zeros(cap * self._ncell if self.config.hit_precedence else 0,
                               dtype=np.int32)
        self._blocks = np.zeros((cap, 3), dtype=np.int32)
        self._bits = max(4, int(math.ceil(math.log2(2 * cap))))
        self._table_keys = np.full(1 << self._bits, _EMPTY, dtype=np.int64)
        self._table_vals = np.zeros(1 << self._bits, dtype=np.int32)

    def _grow(self, min_cap: int) -> None:
        """Enlarge the block capacity to at least ``min_cap`` (doubling), keeping contents."""
        if min_cap <= self._cap:
            return
        cap = self._cap
        while cap < min_cap:
            cap *= 2
        n = int(self._nblk[0])
        used = n * self._ncell

        def grown(a: np.ndarray) -> np.ndarray:
            if a.size == 0:
                return a
            out = np.zeros(cap * self._ncell, dtype=a.dtype)
            out[:used] = a[:used]
            return out

        self._alpha = grown(self._alpha)
        self._beta = grown(self._beta)
        self._sum_p = grown(self._sum_p)
        self._end_count = grown(self._end_count)
        self._stamp = grown(self._stamp)
        blocks = np.zeros((cap, 3), dtype=np.int32)
        blocks[:n] = self._blocks[:n]
        self._blocks = blocks
        self._cap = cap
        self._bits = max(4, int(math.ceil(math.log2(2 * cap))))
        self._table_keys, self._table_vals = _rebuild_table(self._blocks, n, self._bits)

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
        """Observed cells (alpha + beta > 0)."""
        n = self.num_blocks * self._ncell
        return int(np.count_nonzero((self._alpha[:n] + self._beta[:n]) > 0))

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the map's arrays (allocated capacity, not just used blocks)."""
        return int(sum(a.nbytes for a in (self._alpha, self._beta, self._sum_p,
                                          self._end_count, self._stamp, self._blocks,
                                          self._table_keys, self._table_vals)))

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
        limit = (_LIMIT - 2) * self.block_size * self.voxel_size
        reach = float(np.abs(origin).max()) + max(self.config.max_range, self._no_return_range)
        if reach >= limit:
            raise ValueError(f"the sensor origin plus max_range ({reach:.0f} m) exceeds the "
                             f"map's extent ({limit:.0f} m at voxel_size {self.voxel_size} m, "
                             f"block_size {self.block_size})")

    def _run(self, rot, trans, transform, pts, pp, dirs, free=None) -> None:
        cfg = self.config
        if free is None:
            free = _NO_FREE
        if not cfg.insert_no_return_beams:
            dirs = _EMPTY_DIRS
        args = (float(cfg.voxel_size), rot, trans, transform, pts, pp, dirs)
        ranges = (float(cfg.max_range), float(cfg.min_range), cfg.far_points_as_max_range,
                  self._no_return_range)
        self._scan_id += 1
        if cfg.hit_precedence:
            start = 0
            while start < len(pts):
                start = _stamp_kernel(self._stamp, self._scan_id, self._blocks, self._nblk,
                                      self._cap, self._table_keys, self._table_vals,
                                      self._bits, self._shift, int(cfg.hit_inflation), *args,
                                      start, *ranges)
                if start < len(pts):
                    self._grow(2 * self._cap)
        total = len(pts) + len(dirs)
        start = 0
        while True:
            start = _insert_kernel(
                self._alpha, self._beta, self._sum_p, self._end_count, cfg.track_probability,
                self._stamp, self._scan_id, cfg.hit_precedence, free,
                self._blocks, self._nblk, self._cap, self._table_keys, self._table_vals,
                self._bits, self._shift, *args, start, *ranges)
            if start >= total:
                return
            self._grow(2 * self._cap)

    def _prepare(self, points, p, no_return_dirs):
        pts = _check_points("points", points)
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
        free = None
        if self.config.surface_margin > 0:
            free = surface_free_fraction(pts, normals, self.config.surface_margin)
        self._run(rot, trans, True, pts, pp, dirs, free)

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
        free = None
        if self.config.surface_margin > 0:
            free = surface_free_fraction(pts - o, normals, self.config.surface_margin)
        self._run(np.eye(3), np.ascontiguousarray(o), False, pts, pp, dirs, free)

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

    def _local_offsets(self) -> np.ndarray:
        b = self.block_size
        g = np.indices((b, b, b)).reshape(3, -1).T
        return g.astype(np.int64)

    def to_cells(self, sort: bool = True) -> GridCells:
        """Every observed cell (alpha + beta > 0, or any p tracked there) as flat arrays.

        Args:
            sort: order the cells by key (x, y, z); otherwise block allocation order.
        """
        n = self.num_blocks
        used = n * self._ncell
        a = self._alpha[:used]
        b = self._beta[:used]
        seen = (a + b) > 0
        if self.config.track_probability:
            seen |= self._end_count[:used] > 0
        flat = np.flatnonzero(seen)
        return self._cells_at(flat, sort)

    def _cells_at(self, flat: np.ndarray, sort: bool) -> GridCells:
        blk = flat >> (3 * self._shift)
        local = self._local_offsets()[flat & (self._ncell - 1)]
        keys = (self._blocks[blk].astype(np.int64) << self._shift) + local
        track = self.config.track_probability
        cells = GridCells(keys, self._alpha[flat], self._beta[flat],
                          self._sum_p[flat] if track else None,
                          self._end_count[flat] if track else None)
        return cells.sorted() if sort else cells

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
        grid = cls(cfg, capacity_blocks=max(16, m // 64))
        start = 0
        while True:
            start = _accumulate_cells_kernel(
                grid._alpha, grid._beta, grid._sum_p, grid._end_count, cfg.track_probability,
                grid._blocks, grid._nblk, grid._cap, grid._table_keys, grid._table_vals,
                grid._bits, grid._shift, k, a, b, sp, cnt, has_p, start)
            if start >= m:
                return grid
            grid._grow(2 * grid._cap)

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
        used = self.num_blocks * self._ncell
        a = self._alpha[:used]
        tot = a + self._beta[:used]
        # alpha >= thr * total  <=>  m >= thr, without dividing by zero.
        keep = (tot > 0) & (tot >= mo) & (a >= np.float32(thr) * tot)
        return self._cells_at(np.flatnonzero(keep), sort=True)

    def lookup_cells(self, keys) -> PointLookup:
        """α, β and m of (N, 3) integer cells; unobserved cells give 0, 0, NaN, False."""
        k = np.asarray(keys)
        if k.ndim != 2 or k.shape[1] != 3 or not np.issubdtype(k.dtype, np.integer):
            raise ValueError(f"keys must be an (N, 3) integer array, got {k.dtype} {k.shape}")
        k = k.astype(np.int64)
        blk = k >> self._shift
        inside = ((blk >= -_LIMIT) & (blk < _LIMIT)).all(axis=1)  # packable, else unobserved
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

    def lookup(self, points_world) -> PointLookup:
        """α, β and m at (N, 3) world points [m] (their cells); unobserved: 0, 0, NaN, False."""
        pts = _check_points("points_world", points_world)
        keys = np.floor(pts / self.voxel_size).astype(np.int64)
        return self.lookup_cells(keys)
