"""Ray casting against a :class:`~dynmap.sim.shapes.PrimitiveSet` and the ground plane (numba).

Acceleration: a uniform 2D grid over the xy plane; each cell lists the primitives whose
footprint overlaps it and the highest point among them. A ray walks the cells it crosses in
order (2D Amanatides & Woo traversal), tests the cell's primitives (each at most once per ray,
by stamping) and stops as soon as its nearest hit lies before the next cell, when it rises
above everything, or at the ground plane. Members of a :data:`~dynmap.sim.shapes.GROUP` are
not in the grid: the group's box is, and a ray that meets the box is tested against every
member. Porous primitives (foliage, fences) let a ray pass
with their porosity as probability, decided by a hash of (seed, ray, primitive) so a scan is
reproducible and independent of evaluation order.

Hit codes: a primitive index ``>= 0``, :data:`HIT_GROUND` (-2) for the plane z = ``ground_z``,
:data:`HIT_NONE` (-1) where the ray meets nothing before ``t_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from dynmap.sim.shapes import BOX, CYLINDER, ELLIPSOID, GROUP, TRIANGLE, PrimitiveSet

HIT_NONE, HIT_GROUND = -1, -2
_EPS = 1e-12


@dataclass(frozen=True, eq=False)
class Grid:
    """Uniform xy grid of primitive indices (CSR layout).

    Attributes:
        x0, y0: lower-left corner [m]; cell: cell edge [m]; nx, ny: cells along x, y.
        cell_start: (nx * ny + 1,) int64 offsets into ``items``; cell c = iy * nx + ix.
        items: (K,) int32 primitive indices.
        cell_zmax: (nx * ny,) float64 highest primitive point in the cell [m] (-inf if empty).
        zmax: highest point of all primitives [m].
    """

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    cell_start: np.ndarray
    items: np.ndarray
    cell_zmax: np.ndarray
    zmax: float


@njit(cache=True)
def _grid_kernel(bounds, zmax, x0, y0, cell, nx, ny):
    n = bounds.shape[0]
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    lo = np.empty((n, 2), dtype=np.int64)
    hi = np.empty((n, 2), dtype=np.int64)
    for p in range(n):
        if bounds[p, 0] != bounds[p, 0]:  # NaN: not in the grid (a group member)
            lo[p, 0], lo[p, 1], hi[p, 0], hi[p, 1] = 0, 0, -1, -1
            continue
        ix0 = max(0, min(nx - 1, int(math.floor((bounds[p, 0] - x0) / cell))))
        iy0 = max(0, min(ny - 1, int(math.floor((bounds[p, 1] - y0) / cell))))
        ix1 = max(0, min(nx - 1, int(math.floor((bounds[p, 2] - x0) / cell))))
        iy1 = max(0, min(ny - 1, int(math.floor((bounds[p, 3] - y0) / cell))))
        lo[p, 0], lo[p, 1], hi[p, 0], hi[p, 1] = ix0, iy0, ix1, iy1
        for iy in range(iy0, iy1 + 1):
            for ix in range(ix0, ix1 + 1):
                counts[iy * nx + ix + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], dtype=np.int32)
    cell_zmax = np.full(nx * ny, -np.inf)
    for p in range(n):
        for iy in range(lo[p, 1], hi[p, 1] + 1):
            for ix in range(lo[p, 0], hi[p, 0] + 1):
                c = iy * nx + ix
                items[fill[c]] = p
                fill[c] += 1
                if zmax[p] > cell_zmax[c]:
                    cell_zmax[c] = zmax[p]
    return start, items, cell_zmax


def build_grid(prims: PrimitiveSet, cell: float = 2.0, margin: float = 1.0) -> Grid:
    """Bin the primitives' footprints into a uniform grid of ``cell`` metres."""
    if cell <= 0:
        raise ValueError(f"grid cell must be positive, got {cell}")
    if len(prims) == 0:
        return Grid(0.0, 0.0, cell, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int32),
                    np.full(1, -np.inf), -np.inf)
    b = prims.xy_bounds()
    z = prims.z_bounds()[:, 1]
    # group members are reached through their group: give them an empty footprint
    members = prims.group_members()
    b[members] = np.nan
    z[members] = -np.inf
    if members.all():
        raise ValueError("every primitive is a group member")
    b_top = b[~members]
    x0 = float(np.floor((b_top[:, 0].min() - margin) / cell) * cell)
    y0 = float(np.floor((b_top[:, 1].min() - margin) / cell) * cell)
    nx = int(np.ceil((b_top[:, 2].max() + margin - x0) / cell))
    ny = int(np.ceil((b_top[:, 3].max() + margin - y0) / cell))
    start, items, cell_zmax = _grid_kernel(b, z, x0, y0, float(cell), nx, ny)
    return Grid(x0, y0, float(cell), nx, ny, start, items, cell_zmax, float(z.max()))


# ----------------------------------------------------------------------------- intersections


@njit(cache=True, inline="always")
def _slab_entry(o, d, h, a, t_near, t_far, axis, sign):
    """Clip (t_near, t_far) to slab ``a`` (|o + t d| <= h) and remember which slab the ray
    entered last (its axis and the outward sign of that face)."""
    if abs(d) < _EPS:
        if abs(o) > h:
            return np.inf, -np.inf, axis, sign
        return t_near, t_far, axis, sign
    t1 = (-h - o) / d
    t2 = (h - o) / d
    if t1 > t2:
        t1, t2 = t2, t1
    if t1 > t_near:
        t_near, axis, sign = t1, a, (-1.0 if d > 0 else 1.0)
    return t_near, min(t_far, t2), axis, sign


@njit(cache=True, inline="always")
def _hit_box(ox, oy, oz, dx, dy, dz, P, m, t_min):
    """Entry distance and outward normal of a ray hitting a yawed box, inf if none."""
    c, s = P[m, 6], P[m, 7]
    px, py, pz = ox - P[m, 0], oy - P[m, 1], oz - P[m, 2]
    t_near, t_far, axis, sign = _slab_entry(c * px + s * py, c * dx + s * dy, P[m, 3], 0,
                                            -np.inf, np.inf, -1, 0.0)
    t_near, t_far, axis, sign = _slab_entry(-s * px + c * py, -s * dx + c * dy, P[m, 4], 1,
                                            t_near, t_far, axis, sign)
    t_near, t_far, axis, sign = _slab_entry(pz, dz, P[m, 5], 2, t_near, t_far, axis, sign)
    if t_near > t_far or t_near <= t_min or axis < 0:
        return np.inf, 0.0, 0.0, 0.0
    if axis == 0:
        return t_near, sign * c, sign * s, 0.0
    if axis == 1:
        return t_near, -sign * s, sign * c, 0.0
    return t_near, 0.0, 0.0, sign


@njit(cache=True, inline="always")
def _hit_cylinder(ox, oy, oz, dx, dy, dz, P, m, t_min):
    """Entry distance and normal of a ray hitting a vertical capped cylinder, inf if none."""
    px, py = ox - P[m, 0], oy - P[m, 1]
    z0, z1, r = P[m, 2], P[m, 3], P[m, 4]
    best, bnx, bny, bnz = np.inf, 0.0, 0.0, 0.0
    a = dx * dx + dy * dy
    if a > _EPS:
        b = 2.0 * (px * dx + py * dy)
        cc = px * px + py * py - r * r
        disc = b * b - 4.0 * a * cc
        if disc >= 0.0:
            t = (-b - math.sqrt(disc)) / (2.0 * a)
            if t > t_min:
                z = oz + t * dz
                if z0 <= z <= z1:
                    best, bnx, bny = t, (px + t * dx) / r, (py + t * dy) / r
    if abs(dz) > _EPS:
        zc, nz = (z1, 1.0) if dz < 0 else (z0, -1.0)
        t = (zc - oz) / dz
        if t_min < t < best:
            hx, hy = px + t * dx, py + t * dy
            if hx * hx + hy * hy <= r * r:
                best, bnx, bny, bnz = t, 0.0, 0.0, nz
    return best, bnx, bny, bnz


@njit(cache=True, inline="always")
def _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, m, t_min):
    """Entry distance and normal of a ray hitting a yawed ellipsoid, inf if none."""
    c, s = P[m, 6], P[m, 7]
    a, b, cz = P[m, 3], P[m, 4], P[m, 5]
    px, py, pz = ox - P[m, 0], oy - P[m, 1], oz - P[m, 2]
    ux, uy, uz = (c * px + s * py) / a, (-s * px + c * py) / b, pz / cz
    vx, vy, vz = (c * dx + s * dy) / a, (-s * dx + c * dy) / b, dz / cz
    qa = vx * vx + vy * vy + vz * vz
    qb = 2.0 * (ux * vx + uy * vy + uz * vz)
    qc = ux * ux + uy * uy + uz * uz - 1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0 or qc <= 0.0:  # misses, or the origin is inside
        return np.inf, 0.0, 0.0, 0.0
    t = (-qb - math.sqrt(disc)) / (2.0 * qa)
    if t <= t_min:
        return np.inf, 0.0, 0.0, 0.0
    # gradient of the implicit function in the local frame, rotated back to the world
    gx, gy, gz = (ux + t * vx) / a, (uy + t * vy) / b, (uz + t * vz) / cz
    wx, wy = c * gx - s * gy, s * gx + c * gy
    norm = math.sqrt(wx * wx + wy * wy + gz * gz)
    return t, wx / norm, wy / norm, gz / norm


@njit(cache=True, inline="always")
def _hit_triangle(ox, oy, oz, dx, dy, dz, P, m, t_min):
    """Distance and normal (facing the ray) of a ray hitting a triangle from either side
    (Moller-Trumbore), inf if none."""
    e1x, e1y, e1z, e2x, e2y, e2z = P[m, 3], P[m, 4], P[m, 5], P[m, 6], P[m, 7], P[m, 8]
    px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if abs(det) < 1e-14:  # the ray runs in the triangle's plane
        return np.inf, 0.0, 0.0, 0.0
    inv = 1.0 / det
    tx, ty, tz = ox - P[m, 0], oy - P[m, 1], oz - P[m, 2]
    u = (tx * px + ty * py + tz * pz) * inv
    if u < 0.0 or u > 1.0:
        return np.inf, 0.0, 0.0, 0.0
    qx, qy, qz = ty * e1z - tz * e1y, tz * e1x - tx * e1z, tx * e1y - ty * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return np.inf, 0.0, 0.0, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    if t <= t_min:
        return np.inf, 0.0, 0.0, 0.0
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nx * dx + ny * dy + nz * dz > 0.0:
        norm = -norm
    return t, nx / norm, ny / norm, nz / norm


@njit(cache=True, inline="always")
def _slab(o, d, h, t_near, t_far):
    """Clip the interval (t_near, t_far) to one slab |o + t d| <= h of a box."""
    if abs(d) < _EPS:
        if abs(o) > h:
            return np.inf, -np.inf
        return t_near, t_far
    t1 = (-h - o) / d
    t2 = (h - o) / d
    if t1 > t2:
        t1, t2 = t2, t1
    return max(t_near, t1), min(t_far, t2)


@njit(cache=True, inline="always")
def _box_interval(ox, oy, oz, dx, dy, dz, P, m):
    """(t_enter, t_leave) of a ray's line through a yawed box; t_enter > t_leave if it
    misses (t may be negative: the box lies partly behind the origin)."""
    c, s = P[m, 6], P[m, 7]
    px, py, pz = ox - P[m, 0], oy - P[m, 1], oz - P[m, 2]
    t_near, t_far = _slab(c * px + s * py, c * dx + s * dy, P[m, 3], -np.inf, np.inf)
    t_near, t_far = _slab(-s * px + c * py, -s * dx + c * dy, P[m, 4], t_near, t_far)
    return _slab(pz, dz, P[m, 5], t_near, t_far)


@njit(cache=True, inline="always")
def _hit(kind, ox, oy, oz, dx, dy, dz, P, m, t_min):
    if kind == BOX:
        return _hit_box(ox, oy, oz, dx, dy, dz, P, m, t_min)
    if kind == CYLINDER:
        return _hit_cylinder(ox, oy, oz, dx, dy, dz, P, m, t_min)
    if kind == ELLIPSOID:
        return _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, m, t_min)
    if kind == TRIANGLE:
        return _hit_triangle(ox, oy, oz, dx, dy, dz, P, m, t_min)
    return np.inf, 0.0, 0.0, 0.0  # a GROUP is never hit itself


@njit(cache=True)
def _hash_u01(seed, ray, prim):
    """Uniform [0, 1) from a splitmix64 hash of three integers (reproducible coin flips)."""
    x = (np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
         + np.uint64(ray) * np.uint64(0xBF58476D1CE4E5B9)
         + np.uint64(prim) * np.uint64(0x94D049BB133111EB))
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return float(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)


def hash_u01_reference(seed: int, ray: int, prim: int) -> float:
    """Plain-Python twin of the kernel's hash (for tests and reference casting)."""
    m = (1 << 64) - 1
    x = (seed * 0x9E3779B97F4A7C15 + ray * 0xBF58476D1CE4E5B9 + prim * 0x94D049BB133111EB) & m
    x ^= x >> 30
    x = (x * 0xBF58476D1CE4E5B9) & m
    x ^= x >> 27
    x = (x * 0x94D049BB133111EB) & m
    x ^= x >> 31
    return (x >> 11) / 9007199254740992.0


# ----------------------------------------------------------------------------- traversal


@njit(cache=True, inline="always")
def _test_one(m, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min, best_t, best,
              bnx, bny, bnz):
    """Test ray ``i`` against primitive ``m`` (not a group); keep the nearer hit."""
    t, hx, hy, hz = _hit(kind[m], ox, oy, oz, dx, dy, dz, params, m, t_min)
    if t < best_t and not (porosity[m] > 0.0 and _hash_u01(seed, i, m) < porosity[m]):
        return t, m, hx, hy, hz
    return best_t, best, bnx, bny, bnz


@njit(cache=True, inline="always")
def _meets_box(ox, oy, oz, dx, dy, dz, P, m, t_min, best_t):
    ta, tb = _box_interval(ox, oy, oz, dx, dy, dz, P, m)
    return not (ta > tb or tb <= t_min or ta >= best_t)


@njit(cache=True, inline="always")
def _test(p, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min, best_t, best,
          bnx, bny, bnz):
    """Test ray ``i`` against grid item ``p``: a primitive, or a group (two levels deep)
    whose members are only tested when the ray meets its box before the best hit."""
    if kind[p] != GROUP:
        return _test_one(p, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min,
                         best_t, best, bnx, bny, bnz)
    if not _meets_box(ox, oy, oz, dx, dy, dz, params, p, t_min, best_t):
        return best_t, best, bnx, bny, bnz
    m, last = p + 1, p + 1 + int(params[p, 8])
    while m < last:
        if kind[m] == GROUP:
            n_sub = int(params[m, 8])
            if _meets_box(ox, oy, oz, dx, dy, dz, params, m, t_min, best_t):
                for mm in range(m + 1, m + 1 + n_sub):
                    best_t, best, bnx, bny, bnz = _test_one(
                        mm, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min,
                        best_t, best, bnx, bny, bnz)
            m += 1 + n_sub
        else:
            best_t, best, bnx, bny, bnz = _test_one(
                m, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min, best_t,
                best, bnx, bny, bnz)
            m += 1
    return best_t, best, bnx, bny, bnz


@njit(cache=True)
def _cast_kernel(origins, dirs, t_min, t_max, ground_z, use_ground, kind, params, porosity,
                 seed, x0, y0, cell, nx, ny, cell_start, items, cell_zmax, zmax_all,
                 out_t, out_hit, out_normal):
    n_rays = origins.shape[0]
    stamp = np.full(kind.shape[0], -1, dtype=np.int64)
    gx1 = x0 + nx * cell
    gy1 = y0 + ny * cell
    for i in range(n_rays):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        best_t = t_max
        best = HIT_NONE
        bnx, bny, bnz = 0.0, 0.0, 0.0
        if use_ground and dz < -_EPS:
            tg = (ground_z - oz) / dz
            if t_min < tg < best_t:
                best_t, best, bnz = tg, HIT_GROUND, 1.0
        # clip the ray to the grid's xy extent
        t0, t1 = t_min, best_t
        inside = kind.shape[0] > 0
        if abs(dx) < _EPS:
            if ox < x0 or ox >= gx1:
                inside = False
        else:
            ta, tb = (x0 - ox) / dx, (gx1 - ox) / dx
            if ta > tb:
                ta, tb = tb, ta
            t0, t1 = max(t0, ta), min(t1, tb)
        if abs(dy) < _EPS:
            if oy < y0 or oy >= gy1:
                inside = False
        else:
            ta, tb = (y0 - oy) / dy, (gy1 - oy) / dy
            if ta > tb:
                ta, tb = tb, ta
            t0, t1 = max(t0, ta), min(t1, tb)
        if inside and t0 <= t1 and not (dz > 0 and oz + dz * t0 > zmax_all):
            px, py = ox + dx * t0, oy + dy * t0
            ix = min(nx - 1, max(0, int(math.floor((px - x0) / cell))))
            iy = min(ny - 1, max(0, int(math.floor((py - y0) / cell))))
            if dx > _EPS:
                sx, tnx, tdx = 1, (x0 + (ix + 1) * cell - ox) / dx, cell / dx
            elif dx < -_EPS:
                sx, tnx, tdx = -1, (x0 + ix * cell - ox) / dx, -cell / dx
            else:
                sx, tnx, tdx = 0, np.inf, np.inf
            if dy > _EPS:
                sy, tny, tdy = 1, (y0 + (iy + 1) * cell - oy) / dy, cell / dy
            elif dy < -_EPS:
                sy, tny, tdy = -1, (y0 + iy * cell - oy) / dy, -cell / dy
            else:
                sy, tny, tdy = 0, np.inf, np.inf
            t_enter = t0
            while True:
                t_exit = min(tnx, tny)
                c = iy * nx + ix
                za = oz + dz * t_enter
                zb = oz + dz * min(t_exit, best_t)
                if min(za, zb) <= cell_zmax[c]:
                    for k in range(cell_start[c], cell_start[c + 1]):
                        p = items[k]
                        if stamp[p] == i:
                            continue
                        stamp[p] = i
                        best_t, best, bnx, bny, bnz = _test(
                            p, kind, params, porosity, seed, i, ox, oy, oz, dx, dy, dz, t_min,
                            best_t, best, bnx, bny, bnz)
                if best_t <= t_exit or t_exit >= t1:
                    break
                if tnx < tny:
                    ix += sx
                    t_enter = tnx
                    tnx += tdx
                    if ix < 0 or ix >= nx:
                        break
                else:
                    iy += sy
                    t_enter = tny
                    tny += tdy
                    if iy < 0 or iy >= ny:
                        break
                if dz > 0 and oz + dz * t_enter > zmax_all:
                    break
        out_t[i] = best_t if best != HIT_NONE else np.inf
        out_hit[i] = best
        out_normal[i, 0], out_normal[i, 1], out_normal[i, 2] = bnx, bny, bnz


@dataclass(frozen=True, eq=False)
class RayHits:
    """Result of :func:`cast_rays` for R rays.

    Attributes:
        t: (R,) float64 distance along the (unit) ray to the first hit [m], inf where none.
        hit: (R,) int32 primitive index, :data:`HIT_GROUND` or :data:`HIT_NONE`.
        normal: (R, 3) float64 unit surface normal at the hit (world frame), 0 where none.
    """

    t: np.ndarray
    hit: np.ndarray
    normal: np.ndarray


def _check_rays(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"ray directions must be (R, 3), got {dirs.shape}")
    origins = np.asarray(origins, dtype=np.float64)
    if origins.shape == (3,):
        origins = np.broadcast_to(origins, dirs.shape)
    if origins.shape != dirs.shape:
        raise ValueError(f"origins must be (3,) or {dirs.shape}, got {origins.shape}")
    origins = np.ascontiguousarray(origins)
    if not (np.isfinite(origins).all() and np.isfinite(dirs).all()):
        raise ValueError("ray origins and directions must be finite")
    norms = np.linalg.norm(dirs, axis=1)
    if len(norms) and np.abs(norms - 1.0).max() > 1e-6:
        raise ValueError("ray directions must be unit vectors")
    return origins, dirs


def cast_rays(origins: np.ndarray, dirs: np.ndarray, prims: PrimitiveSet, *,
              grid: Grid | None = None, t_max: float = 200.0, t_min: float = 1e-6,
              ground_z: float | None = 0.0, seed: int = 0) -> RayHits:
    """First hit of every ray with the primitives and (optionally) the ground plane.

    Args:
        origins: (3,) or (R, 3) ray origins, world frame [m].
        dirs: (R, 3) unit ray directions, world frame.
        prims: the scene.
        grid: acceleration grid for ``prims`` (built with :func:`build_grid` when None).
        t_max: rays end there [m]; t_min: hits closer than this are ignored [m].
        ground_z: height of the infinite ground plane [m], or None for no ground.
        seed: seed of the porosity coin flips.
    """
    origins, dirs = _check_rays(origins, dirs)
    if grid is None:
        grid = build_grid(prims)
    n = len(dirs)
    out_t = np.empty(n)
    out_hit = np.empty(n, dtype=np.int32)
    out_normal = np.empty((n, 3))
    _cast_kernel(origins, dirs, float(t_min), float(t_max),
                 0.0 if ground_z is None else float(ground_z), ground_z is not None,
                 prims.kind, prims.params, prims.porosity, np.uint64(seed % (1 << 64)),
                 grid.x0, grid.y0, grid.cell, grid.nx, grid.ny, grid.cell_start, grid.items,
                 grid.cell_zmax, grid.zmax, out_t, out_hit, out_normal)
    return RayHits(out_t, out_hit, out_normal)


# ----------------------------------------------------------------------------- boxes


@njit(cache=True)
def _box_ray_counts(origin, dirs, t_max, boxes, hit_range, grow, entered, seen, blocked):
    for b in range(boxes.shape[0]):
        q = boxes[b]
        cx, cy, cz = q[0] - origin[0], q[1] - origin[1], q[2] - origin[2]
        dist = math.sqrt(cx * cx + cy * cy + cz * cz)
        radius = math.sqrt(q[3] * q[3] + q[4] * q[4] + q[5] * q[5]) + grow
        # cheap cone test first: rays farther off the centre than the bounding sphere miss
        cos_cone = -2.0 if dist <= radius else math.sqrt(1.0 - (radius / dist) ** 2)
        ux, uy, uz = cx / max(dist, 1e-12), cy / max(dist, 1e-12), cz / max(dist, 1e-12)
        c, s = q[6], q[7]
        for i in range(dirs.shape[0]):
            dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
            if dx * ux + dy * uy + dz * uz < cos_cone:
                continue
            t, _, _, _ = _hit_box(origin[0], origin[1], origin[2], dx, dy, dz, boxes, b, 0.0)
            r = hit_range[i]
            if t < t_max:
                entered[b] += 1
                if r < t - grow:
                    blocked[b] += 1
            if np.isfinite(r):
                px = origin[0] + dx * r - q[0]
                py = origin[1] + dy * r - q[1]
                pz = origin[2] + dz * r - q[2]
                if (abs(c * px + s * py) <= q[3] + grow and abs(-s * px + c * py) <= q[4] + grow
                        and abs(pz) <= q[5] + grow):
                    seen[b] += 1


def count_rays_through_boxes(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray,
                             t_max: float = 200.0, hit_range: np.ndarray | None = None,
                             grow: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per box: how many rays would enter it, end inside it, or end before reaching it.

    Args:
        origin: (3,) common origin of the rays [m].
        dirs: (R, 3) unit directions.
        boxes: (B, 8) BOX parameters.
        t_max: rays entering a box farther than this do not count [m].
        hit_range: (R,) distance at which each ray ended (inf: nowhere); None = never.
        grow: the boxes are grown by this on every side for the "ends inside" test [m].

    Returns:
        entered, ended_inside, ended_before: (B,) int64 each. For an object filling its
        box, ``ended_inside / (ended_inside + ended_before)`` is the share of its beams
        that reach it (its visibility); beams through empty corners of the box count in
        neither.
    """
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    _, dirs = _check_rays(origin, dirs)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 8)
    hr = (np.full(len(dirs), np.inf) if hit_range is None
          else np.ascontiguousarray(hit_range, dtype=np.float64))
    if hr.shape != (len(dirs),):
        raise ValueError(f"hit_range must be ({len(dirs)},), got {hr.shape}")
    entered = np.zeros(len(boxes), dtype=np.int64)
    seen = np.zeros(len(boxes), dtype=np.int64)
    blocked = np.zeros(len(boxes), dtype=np.int64)
    if len(boxes):
        _box_ray_counts(origin, dirs, float(t_max), boxes, hr, float(grow), entered, seen,
                        blocked)
    return entered, seen, blocked


# ----------------------------------------------------------------------------- reference


def _ref_hit(kind: int, o: np.ndarray, d: np.ndarray, q: np.ndarray, t_min: float) -> tuple:
    """Slow, direct intersection (plain Python), the reference for the kernels."""
    if kind == BOX:
        c, s = q[6], q[7]
        rel = o - q[:3]
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        lo, ld, h = rot @ rel, rot @ d, q[3:6]
        t_near, t_far, n_local = -math.inf, math.inf, None
        for a in range(3):
            if abs(ld[a]) < _EPS:
                if abs(lo[a]) > h[a]:
                    return math.inf, None
                continue
            ts = sorted(((-h[a] - lo[a]) / ld[a], (h[a] - lo[a]) / ld[a]))
            if ts[0] > t_near:
                t_near = ts[0]
                n_local = np.zeros(3)
                n_local[a] = -np.sign(ld[a])
            t_far = min(t_far, ts[1])
        if n_local is None or t_near > t_far or t_near <= t_min:
            return math.inf, None
        return t_near, rot.T @ n_local
    if kind == CYLINDER:
        cands = []
        a = d[0] ** 2 + d[1] ** 2
        p = o[:2] - q[:2]
        if a > _EPS:
            b = 2 * p @ d[:2]
            cc = p @ p - q[4] ** 2
            disc = b * b - 4 * a * cc
            if disc >= 0:
                t = (-b - math.sqrt(disc)) / (2 * a)
                if t > t_min and q[2] <= o[2] + t * d[2] <= q[3]:
                    hp = p + t * d[:2]
                    cands.append((t, np.array([hp[0], hp[1], 0.0]) / q[4]))
        if abs(d[2]) > _EPS:
            for zc, nz in ((q[2], -1.0), (q[3], 1.0)):
                t = (zc - o[2]) / d[2]
                hp = p + t * d[:2]
                if t > t_min and hp @ hp <= q[4] ** 2 and nz * d[2] < 0:
                    cands.append((t, np.array([0.0, 0.0, nz])))
        return min(cands, key=lambda x: x[0]) if cands else (math.inf, None)
    if kind == ELLIPSOID:
        c, s = q[6], q[7]
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        r = q[3:6]
        u = rot @ (o - q[:3]) / r
        v = rot @ d / r
        qa, qb, qc = v @ v, 2 * u @ v, u @ u - 1
        disc = qb * qb - 4 * qa * qc
        if disc < 0 or qc <= 0:
            return math.inf, None
        t = (-qb - math.sqrt(disc)) / (2 * qa)
        if t <= t_min:
            return math.inf, None
        g = rot.T @ ((u + t * v) / r)
        return t, g / np.linalg.norm(g)
    if kind == TRIANGLE:
        # o + t d = v0 + u e1 + v e2, solved as a 3x3 linear system
        v0, e1, e2 = q[0:3], q[3:6], q[6:9]
        m = np.column_stack([-d, e1, e2])
        if abs(np.linalg.det(m)) < 1e-14:
            return math.inf, None
        t, u, v = np.linalg.solve(m, o - v0)
        if u < 0 or v < 0 or u + v > 1 or t <= t_min:
            return math.inf, None
        n = np.cross(e1, e2)
        n /= np.linalg.norm(n)
        return t, (-n if n @ d > 0 else n)
    if kind == GROUP:
        return math.inf, None  # only its members can be hit
    raise ValueError(f"unknown primitive kind {kind}")


def cast_rays_reference(origins: np.ndarray, dirs: np.ndarray, prims: PrimitiveSet, *,
                        t_max: float = 200.0, t_min: float = 1e-6,
                        ground_z: float | None = 0.0, seed: int = 0) -> RayHits:
    """Brute force twin of :func:`cast_rays`: every ray against every primitive, no grid."""
    origins, dirs = _check_rays(origins, dirs)
    n = len(dirs)
    out_t, out_hit, out_n = np.full(n, np.inf), np.full(n, HIT_NONE, np.int32), np.zeros((n, 3))
    for i in range(n):
        o, d = origins[i], dirs[i]
        best_t, best, best_n = t_max, HIT_NONE, np.zeros(3)
        if ground_z is not None and d[2] < -_EPS:
            tg = (ground_z - o[2]) / d[2]
            if t_min < tg < best_t:
                best_t, best, best_n = tg, HIT_GROUND, np.array([0.0, 0.0, 1.0])
        for p in range(len(prims)):
            t, nrm = _ref_hit(int(prims.kind[p]), o, d, prims.params[p], t_min)
            if t < best_t:
                if prims.porosity[p] > 0 and hash_u01_reference(seed, i, p) < prims.porosity[p]:
                    continue
                best_t, best, best_n = t, p, nrm
        if best != HIT_NONE:
            out_t[i], out_hit[i], out_n[i] = best_t, best, best_n
    return RayHits(out_t, out_hit, out_n)


# ----------------------------------------------------------------------------- posed shapes


@dataclass(frozen=True, eq=False)
class PlacedShape:
    """A shape at any rigid pose: its primitives stay in their own frame, rays are turned
    into it (so pitch and roll work too, which primitives placed by yaw cannot do).

    Attributes:
        prims: the shape's primitives in its own frame (for an object of
            :mod:`dynmap.sim.objects`: origin at the bottom centre of its box, x forward).
        pose: (4, 4) float64 rigid transform from the shape's frame to the frame the rays
            are given in (e.g. object -> sensor).
        grid: acceleration grid over ``prims`` (built once).
    """

    prims: PrimitiveSet
    pose: np.ndarray
    grid: Grid

    @staticmethod
    def at(prims: PrimitiveSet, pose: np.ndarray) -> PlacedShape:
        """Place ``prims`` at ``pose`` ((4, 4) rigid transform; checked)."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3),
                                                   atol=1e-6) \
                or not np.allclose(pose[3], [0, 0, 0, 1]) or np.linalg.det(pose[:3, :3]) < 0:
            raise ValueError("pose must be a (4, 4) rigid transform (rotation and translation)")
        return PlacedShape(prims, pose, build_grid(prims, cell=1.0))

    def cast(self, origins: np.ndarray, dirs: np.ndarray, *, t_max: float = 200.0,
             t_min: float = 1e-6, seed: int = 0) -> RayHits:
        """First hit of every ray with the shape (no ground), rays and normals in the pose's
        target frame; ``hit`` indexes ``prims``, distances are the same in both frames."""
        origins, dirs = _check_rays(origins, dirs)
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        local = cast_rays((origins - t) @ R, dirs @ R, self.prims, grid=self.grid,
                          t_max=t_max, t_min=t_min, ground_z=None, seed=seed)
        return RayHits(local.t, local.hit, local.normal @ R.T)
