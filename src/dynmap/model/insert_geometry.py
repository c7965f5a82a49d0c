"""Geometry for inserting objects into real scans: rays against boxes and triangle meshes.

Pure: arrays in, arrays out. Three pieces, used by :mod:`dynmap.model.insert`:

* :func:`ray_box` — entry and exit distance of rays from one origin through an upright,
  yawed box (slab test, vectorised numpy); the placement check uses it to ask which beams of
  a scan pass through the volume an object would fill.
* :func:`strip_triangles` — a surface from an object's points as the LiDAR saw them: the
  points of neighbouring beams (rows) are stitched into a triangle strip along azimuth, the
  way a range image's neighbouring pixels form a surface; triangles that would bridge a depth
  jump or a long gap are left out (holes stay holes).
* :func:`cast_triangles` — first hit of every ray with a triangle mesh (numba). All rays
  start at one origin (the sensor), so the triangles are binned by their angular extent as
  seen from there (azimuth × tangent of elevation, a conservative box per triangle) and a ray
  tests only the triangles of its cell (Möller–Trumbore). :func:`cast_triangles_reference`
  is the plain numpy twin (every ray against every triangle).

Frames: everything in the sensor frame [m], z up, unless a function says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

_PARALLEL_EPS = 1e-12  # |det| below which a ray counts as parallel to a triangle


# ----------------------------------------------------------------------------- boxes


def ray_box(origin: np.ndarray, dirs: np.ndarray, center_xy: tuple[float, float], z0: float,
            z1: float, half_length: float, half_width: float, yaw: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Distances along rays where they enter and leave an upright yawed box.

    Args:
        origin: (3,) ray origin [m].
        dirs: (R, 3) unit directions.
        center_xy: box centre in the horizontal plane [m].
        z0, z1: bottom and top of the box [m], z0 < z1.
        half_length, half_width: half extents along the box's own x (``yaw``) and y [m].
        yaw: heading of the box's x axis [rad], counter-clockwise from +x.

    Returns:
        t_in, t_out: (R,) float64 [m]; the ray's points at t in [t_in, t_out] (t >= 0 only
        where the caller cares) lie in the box; t_in > t_out where the ray misses it.
    """
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    o = np.asarray(origin, dtype=np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    px, py = o[0] - center_xy[0], o[1] - center_xy[1]
    lo = np.array([c * px + s * py, -s * px + c * py, o[2]])
    ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    lower = np.array([-half_length, -half_width, z0])
    upper = np.array([half_length, half_width, z1])
    t_in = np.full(len(d), -np.inf)
    t_out = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            da = ld[:, a]
            flat = np.abs(da) < _PARALLEL_EPS
            t1 = (lower[a] - lo[a]) / np.where(flat, 1.0, da)
            t2 = (upper[a] - lo[a]) / np.where(flat, 1.0, da)
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            inside = (lo[a] >= lower[a]) & (lo[a] <= upper[a])
            # a ray parallel to the slab is inside it everywhere or nowhere
            near = np.where(flat, -np.inf if inside else np.inf, near)
            far = np.where(flat, np.inf if inside else -np.inf, far)
            t_in = np.maximum(t_in, near)
            t_out = np.minimum(t_out, far)
    return t_in, t_out


def box_contains(points: np.ndarray, center_xy: tuple[float, float], z0: float, z1: float,
                 half_length: float, half_width: float, yaw: float) -> np.ndarray:
    """(N,) bool: which (N, 3) points [m] lie in the upright yawed box (bounds included)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p[:, 0] - center_xy[0], p[:, 1] - center_xy[1]
    u = c * dx + s * dy
    v = -s * dx + c * dy
    return ((np.abs(u) <= half_length) & (np.abs(v) <= half_width) & (p[:, 2] >= z0)
            & (p[:, 2] <= z1))


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex polygons overlap, each (4, 2) corners in order (separating axes)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


# ----------------------------------------------------------------------------- meshes


def strip_triangles(rows: np.ndarray, azimuth: np.ndarray, ranges: np.ndarray,
                    max_row_gap: int = 2, max_azimuth_gap: float = math.radians(0.6),
                    max_range_jump: float = 0.3, max_relative_jump: float = 0.05
                    ) -> np.ndarray:
    """Triangles over an object's points in the sensor's own sampling (rows × azimuth).

    The points of each row are sorted by azimuth; consecutive rows present in the object (at
    most ``max_row_gap`` apart) are zipped into a strip: walking both rows by azimuth, every
    step adds the triangle of the two current points and the next point of the row whose next
    point comes first. A triangle is kept only if no two of its corners lie more than
    ``max_azimuth_gap`` [rad] apart in azimuth or differ in range by more than
    ``max(max_range_jump, max_relative_jump · range)`` [m]: a depth jump or a gap (glass, an
    occluder) stays a hole, as in the scan.

    Args:
        rows: (N,) int beam row of every point.
        azimuth: (N,) float azimuth [rad], continuous over the object (no 2π wrap inside it).
        ranges: (N,) float range from the sensor [m].

    Returns:
        (T, 3) int32 point indices; the triangles' corners are ordered as walked.
    """
    rows = np.asarray(rows, dtype=np.int64)
    az = np.asarray(azimuth, dtype=np.float64)
    rng = np.asarray(ranges, dtype=np.float64)
    if not (len(rows) == len(az) == len(rng)):
        raise ValueError(f"rows, azimuth and ranges differ in length: {len(rows)}, {len(az)}, "
                         f"{len(rng)}")
    present = np.unique(rows)
    per_row = {int(r): np.nonzero(rows == r)[0] for r in present}
    per_row = {r: idx[np.argsort(az[idx], kind="stable")] for r, idx in per_row.items()}
    out: list[tuple[int, int, int]] = []
    for r0, r1 in zip(present[:-1], present[1:], strict=True):
        if r1 - r0 > max_row_gap:
            continue
        a, b = per_row[int(r0)], per_row[int(r1)]
        i = j = 0
        while i < len(a) - 1 or j < len(b) - 1:
            if j == len(b) - 1 or (i < len(a) - 1 and az[a[i + 1]] <= az[b[j + 1]]):
                tri = (a[i], a[i + 1], b[j])
                i += 1
            else:
                tri = (a[i], b[j], b[j + 1])
                j += 1
            t = np.array(tri)
            span = az[t].max() - az[t].min()
            jump = rng[t].max() - rng[t].min()
            if span <= max_azimuth_gap and jump <= max(max_range_jump,
                                                       max_relative_jump * rng[t].min()):
                out.append(tuple(int(k) for k in tri))
    return np.array(out, dtype=np.int32).reshape(-1, 3)


@nb.njit(cache=True, inline="always")
def _wrap(a):
    """Angle to (-pi, pi]."""
    while a > math.pi:
        a -= 2.0 * math.pi
    while a <= -math.pi:
        a += 2.0 * math.pi
    return a


@nb.njit(cache=True, inline="always")
def _moller_trumbore(ox, oy, oz, dx, dy, dz, v0, v1, v2, t_min):
    """Distance, u, v of a ray hitting triangle (v0, v1, v2); inf where it misses."""
    e1x, e1y, e1z = v1[0] - v0[0], v1[1] - v0[1], v1[2] - v0[2]
    e2x, e2y, e2z = v2[0] - v0[0], v2[1] - v0[1], v2[2] - v0[2]
    px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if abs(det) < _PARALLEL_EPS:
        return np.inf, 0.0, 0.0
    inv = 1.0 / det
    sx, sy, sz = ox - v0[0], oy - v0[1], oz - v0[2]
    u = (sx * px + sy * py + sz * pz) * inv
    if u < 0.0 or u > 1.0:
        return np.inf, 0.0, 0.0
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return np.inf, 0.0, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    if t <= t_min:
        return np.inf, 0.0, 0.0
    return t, u, v


@nb.njit(cache=True, nogil=True)
def _cast_triangles_kernel(origin, dirs, verts, tris, t_min, cells_az, cells_tan):
    n_rays = dirs.shape[0]
    n_tri = tris.shape[0]
    out_t = np.full(n_rays, np.inf)
    out_tri = np.full(n_rays, -1, np.int64)
    out_u = np.zeros(n_rays)
    out_v = np.zeros(n_rays)
    if n_tri == 0 or n_rays == 0:
        return out_t, out_tri, out_u, out_v
    ox, oy, oz = origin[0], origin[1], origin[2]
    # angular coordinates of the vertices relative to a reference azimuth (the mean vertex)
    mx = 0.0
    my = 0.0
    for k in range(verts.shape[0]):
        mx += verts[k, 0] - ox
        my += verts[k, 1] - oy
    az_ref = math.atan2(my, mx)
    nv = verts.shape[0]
    vaz = np.empty(nv)
    vrho = np.empty(nv)
    vz = np.empty(nv)
    for k in range(nv):
        qx, qy = verts[k, 0] - ox, verts[k, 1] - oy
        vaz[k] = _wrap(math.atan2(qy, qx) - az_ref)
        vrho[k] = math.sqrt(qx * qx + qy * qy)
        vz[k] = verts[k, 2] - oz
    # a conservative (azimuth, tan elevation) box per triangle: azimuth is bounded by the
    # corners' (a convex cone in the plane); the horizontal distance of any point of the
    # triangle is at least the nearest corner's times cos(azimuth span), at most the farthest
    lo_az = np.empty(n_tri)
    hi_az = np.empty(n_tri)
    lo_t = np.empty(n_tri)
    hi_t = np.empty(n_tri)
    usable = np.ones(n_tri, np.bool_)
    for f in range(n_tri):
        a0, a1, a2 = vaz[tris[f, 0]], vaz[tris[f, 1]], vaz[tris[f, 2]]
        amin = min(a0, min(a1, a2))
        amax = max(a0, max(a1, a2))
        span = amax - amin
        rmin = min(vrho[tris[f, 0]], min(vrho[tris[f, 1]], vrho[tris[f, 2]]))
        rmax = max(vrho[tris[f, 0]], max(vrho[tris[f, 1]], vrho[tris[f, 2]]))
        zmin = min(vz[tris[f, 0]], min(vz[tris[f, 1]], vz[tris[f, 2]]))
        zmax = max(vz[tris[f, 0]], max(vz[tris[f, 1]], vz[tris[f, 2]]))
        rlow = rmin * math.cos(span)
        if span >= 0.5 * math.pi or rlow <= 1e-9:
            usable[f] = False  # wraps around the sensor: tested by every ray below
            lo_az[f] = hi_az[f] = lo_t[f] = hi_t[f] = 0.0
            continue
        # padded by far more than the rounding of atan2 and of the divisions
        lo_az[f] = amin - 1e-9
        hi_az[f] = amax + 1e-9
        tl = zmin / rlow if zmin < 0.0 else zmin / rmax
        th = zmax / rlow if zmax > 0.0 else zmax / rmax
        lo_t[f] = tl - 1e-9 * (1.0 + abs(tl))
        hi_t[f] = th + 1e-9 * (1.0 + abs(th))
    az0 = np.inf
    az1 = -np.inf
    t0 = np.inf
    t1 = -np.inf
    for f in range(n_tri):
        if usable[f]:
            az0 = min(az0, lo_az[f])
            az1 = max(az1, hi_az[f])
            t0 = min(t0, lo_t[f])
            t1 = max(t1, hi_t[f])
    has_grid = az1 >= az0
    if not has_grid:
        az0 = az1 = t0 = t1 = 0.0
    w_az = max((az1 - az0) / cells_az, 1e-9)
    w_t = max((t1 - t0) / cells_tan, 1e-9)
    counts = np.zeros(cells_az * cells_tan + 1, np.int64)
    for f in range(n_tri):
        if not usable[f]:
            continue
        i0 = min(cells_az - 1, int((lo_az[f] - az0) / w_az))
        i1 = min(cells_az - 1, int((hi_az[f] - az0) / w_az))
        j0 = min(cells_tan - 1, int((lo_t[f] - t0) / w_t))
        j1 = min(cells_tan - 1, int((hi_t[f] - t0) / w_t))
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                counts[j * cells_az + i + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for f in range(n_tri):
        if not usable[f]:
            continue
        i0 = min(cells_az - 1, int((lo_az[f] - az0) / w_az))
        i1 = min(cells_az - 1, int((hi_az[f] - az0) / w_az))
        j0 = min(cells_tan - 1, int((lo_t[f] - t0) / w_t))
        j1 = min(cells_tan - 1, int((hi_t[f] - t0) / w_t))
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                c = j * cells_az + i
                items[fill[c]] = f
                fill[c] += 1
    wide = np.nonzero(~usable)[0]
    for r in range(n_rays):
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        best, bu, bv, bf = np.inf, 0.0, 0.0, -1
        rho = math.sqrt(dx * dx + dy * dy)
        if has_grid and rho > 0.0:
            a = _wrap(math.atan2(dy, dx) - az_ref)
            tn = dz / rho
            if az0 <= a <= az1 and t0 <= tn <= t1:
                i = min(cells_az - 1, int((a - az0) / w_az))
                j = min(cells_tan - 1, int((tn - t0) / w_t))
                c = j * cells_az + i
                for k in range(start[c], start[c + 1]):
                    f = items[k]
                    t, u, v = _moller_trumbore(ox, oy, oz, dx, dy, dz, verts[tris[f, 0]],
                                               verts[tris[f, 1]], verts[tris[f, 2]], t_min)
                    if t < best:
                        best, bu, bv, bf = t, u, v, f
        for f in wide:
            t, u, v = _moller_trumbore(ox, oy, oz, dx, dy, dz, verts[tris[f, 0]],
                                       verts[tris[f, 1]], verts[tris[f, 2]], t_min)
            if t < best:
                best, bu, bv, bf = t, u, v, f
        out_t[r] = best
        out_tri[r] = bf
        out_u[r] = bu
        out_v[r] = bv
    return out_t, out_tri, out_u, out_v


def _check_mesh(origin, dirs, vertices, triangles):
    o = np.ascontiguousarray(origin, dtype=np.float64).reshape(3)
    d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(triangles, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"triangles index vertices in [{f.min()}, {f.max()}] but there are "
                         f"{len(v)}")
    if not (np.isfinite(o).all() and np.isfinite(d).all() and np.isfinite(v).all()):
        raise ValueError("origin, directions and vertices must be finite")
    return o, d, v, f


def cast_triangles(origin: np.ndarray, dirs: np.ndarray, vertices: np.ndarray,
                   triangles: np.ndarray, t_min: float = 1e-6, cells: tuple[int, int] = (64, 32)
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hit of every ray from ``origin`` with a triangle mesh (both faces count).

    Args:
        origin: (3,) ray origin [m].
        dirs: (R, 3) directions (any length; t is in units of it, metres for unit vectors).
        vertices: (V, 3) [m]; triangles: (T, 3) int vertex indices.
        t_min: hits at t <= t_min are ignored.
        cells: (azimuth, tan-elevation) cells of the angular acceleration grid.

    Returns:
        t: (R,) float64 distance to the first hit, inf where none; tri: (R,) int64 triangle
        index, -1 where none; u, v: (R,) float64 barycentric weights of vertices 1 and 2 at
        the hit (vertex 0 has 1 − u − v).
    """
    o, d, v, f = _check_mesh(origin, dirs, vertices, triangles)
    return _cast_triangles_kernel(o, d, v, f, float(t_min), int(cells[0]), int(cells[1]))


def cast_triangles_reference(origin: np.ndarray, dirs: np.ndarray, vertices: np.ndarray,
                             triangles: np.ndarray, t_min: float = 1e-6
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Plain numpy twin of :func:`cast_triangles`: every ray against every triangle."""
    o, d, v, f = _check_mesh(origin, dirs, vertices, triangles)
    n = len(d)
    best = np.full(n, np.inf)
    best_tri = np.full(n, -1, np.int64)
    bu = np.zeros(n)
    bv = np.zeros(n)
    for k, (i0, i1, i2) in enumerate(f):
        e1, e2 = v[i1] - v[i0], v[i2] - v[i0]
        p = np.cross(d, e2)
        det = p @ e1
        ok = np.abs(det) >= _PARALLEL_EPS
        inv = 1.0 / np.where(ok, det, 1.0)
        s = o - v[i0]
        u = (p @ s) * inv
        q = np.cross(s, e1)
        w = (d @ q) * inv
        t = (q @ e2) * inv
        hit = ok & (u >= 0) & (u <= 1) & (w >= 0) & (u + w <= 1) & (t > t_min) & (t < best)
        best[hit], best_tri[hit], bu[hit], bv[hit] = t[hit], k, u[hit], w[hit]
    return best, best_tri, bu, bv


# ----------------------------------------------------------------------------- ground


def footprint_samples(center: tuple[float, float], length: float, width: float, yaw: float,
                      spacing: float = 0.5) -> np.ndarray:
    """(K, 2) float64 points covering a yawed rectangle, corners and edges included, at most
    ``spacing`` [m] apart."""
    nl = int(math.ceil(length / spacing)) + 1
    nw = int(math.ceil(width / spacing)) + 1
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, nl),
                       np.linspace(-width / 2, width / 2, nw))
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = u.ravel(), v.ravel()
    return np.stack([center[0] + c * u - s * v, center[1] + s * u + c * v], 1)


# ----------------------------------------------------------------------------- beams


@nb.njit(cache=True, nogil=True)
def _point_beams_kernel(points, ring, bounds, cols):
    n = points.shape[0]
    rows = bounds.shape[0] - 1
    ranges = np.empty(n)
    dirs = np.zeros((n, 3))
    col = np.zeros(n, np.int64)
    row = np.full(n, -1, np.int64)
    elev = np.zeros(n)
    use_ring = ring.shape[0] == n
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        rxy = math.sqrt(x * x + y * y)
        r = math.sqrt(x * x + y * y + z * z)
        if not r > 0.0:
            ranges[i] = np.inf  # a point at the origin has no direction
            continue
        ranges[i] = r
        dirs[i, 0], dirs[i, 1], dirs[i, 2] = x / r, y / r, z / r
        c = int(math.floor((0.5 - math.atan2(y, x) / (2.0 * math.pi)) * cols)) % cols
        col[i] = c
        e = math.atan2(z, rxy)
        elev[i] = e
        if use_ring:
            rr = ring[i]
            row[i] = rr if 0 <= rr < rows else -1
        elif bounds[0] >= e > bounds[rows]:
            lo, hi = 0, rows  # invariant: bounds[lo] >= e > bounds[hi]
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if e > bounds[mid]:
                    hi = mid
                else:
                    lo = mid
            row[i] = lo
    return ranges, dirs, col, row, elev


def point_beams(points: np.ndarray, ring: np.ndarray | None, bounds: np.ndarray, cols: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every point as a beam: range, direction, column, row and elevation.

    Args:
        points: (N, 3) float32 sensor frame [m].
        ring: (N,) beam indices, or None: rows from the elevation against ``bounds``.
        bounds: (rows + 1,) elevation boundaries of the rows [rad], decreasing (a row owns
            (bounds[r + 1], bounds[r]]).
        cols: range-image columns (the :mod:`dynmap.sensors` azimuth convention).

    Returns:
        ranges (N,) float64 [m] (inf for a point at the origin), dirs (N, 3) float64 unit
        vectors (0 at the origin), cols (N,) int64, rows (N,) int64 (−1: beyond the table or
        a ring outside [0, rows)), elevation (N,) float64 [rad].
    """
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    r = np.zeros(0, np.int64) if ring is None else np.ascontiguousarray(ring, dtype=np.int64)
    return _point_beams_kernel(pts, r, np.ascontiguousarray(bounds, dtype=np.float64),
                               int(cols))


def point_beams_reference(points: np.ndarray, ring: np.ndarray | None, bounds: np.ndarray,
                          cols: int) -> tuple:
    """Plain numpy twin of :func:`point_beams`."""
    p = np.asarray(points, dtype=np.float32).astype(np.float64).reshape(-1, 3)
    r = np.linalg.norm(p, axis=1)
    has = r > 0
    dirs = np.zeros_like(p)
    dirs[has] = p[has] / r[has, None]
    col = np.mod(np.floor((0.5 - np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi)) * cols),
                 cols).astype(np.int64)
    elev = np.arctan2(p[:, 2], np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2))
    rows = len(bounds) - 1
    if ring is not None:
        row = np.asarray(ring, dtype=np.int64)
    else:
        row = np.searchsorted(-np.asarray(bounds), -elev, side="right") - 1
    row = np.where((row >= 0) & (row < rows) & has, row, -1)
    return (np.where(has, r, np.inf), dirs, np.where(has, col, 0), row,
            np.where(has, elev, 0.0))


@nb.njit(cache=True, nogil=True)
def _row_medians_kernel(values, rows, n_rows):
    counts = np.zeros(n_rows + 1, np.int64)
    for i in range(rows.shape[0]):
        if 0 <= rows[i] < n_rows:
            counts[rows[i] + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    buf = np.empty(start[-1])
    for i in range(rows.shape[0]):
        r = rows[i]
        if 0 <= r < n_rows:
            buf[fill[r]] = values[i]
            fill[r] += 1
    out = np.full(n_rows, np.nan)
    for r in range(n_rows):
        if start[r + 1] > start[r]:
            out[r] = np.median(buf[start[r]:start[r + 1]])
    return out


def row_medians(values: np.ndarray, rows: np.ndarray, n_rows: int) -> np.ndarray:
    """(n_rows,) float64 median of ``values`` per row (NaN for a row without values; rows
    outside [0, n_rows) are left out)."""
    return _row_medians_kernel(np.ascontiguousarray(values, dtype=np.float64),
                               np.ascontiguousarray(rows, dtype=np.int64), int(n_rows))


# ----------------------------------------------------------------------------- ground grid


@nb.njit(cache=True, nogil=True)
def _ground_grid_kernel(points, n_sectors, n_bins, bin_m, ground0, tan_slope, min_step,
                        max_step, cells):
    # the cell's lowest return; its second lowest where it has three or more (one stray
    # point below the ground, as multipath returns are, does not decide). ``cells`` (N,)
    # gets each point's flat cell index (−1 beyond the grid), or is empty: not wanted
    low1 = np.full((n_sectors, n_bins), np.inf)
    low2 = np.full((n_sectors, n_bins), np.inf)
    count = np.zeros((n_sectors, n_bins), np.int64)
    keep_cells = cells.shape[0] > 0
    for i in range(points.shape[0]):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        b = int(math.sqrt(x * x + y * y) / bin_m)
        if b >= n_bins:
            if keep_cells:
                cells[i] = -1
            continue
        s = int((math.atan2(y, x) + math.pi) / (2.0 * math.pi) * n_sectors) % n_sectors
        if keep_cells:
            cells[i] = s * n_bins + b
        count[s, b] += 1
        if z < low1[s, b]:
            low2[s, b] = low1[s, b]
            low1[s, b] = z
        elif z < low2[s, b]:
            low2[s, b] = z
    zlow = np.where(count >= 3, low2, low1)
    ground = np.full((n_sectors, n_bins), np.nan)
    for s in range(n_sectors):
        prev_r, prev_z = 0.0, ground0
        for b in range(n_bins):
            z = zlow[s, b]
            if z == np.inf:
                continue
            r = (b + 0.5) * bin_m
            if abs(z - prev_z) <= max(min_step, min(max_step, tan_slope * (r - prev_r))):
                ground[s, b] = z
                prev_r, prev_z = r, z
    return zlow, ground


def ground_grid_reference(points, n_sectors, n_bins, bin_m, ground0, tan_slope, min_step,
                          max_step):
    """Plain numpy twin of the ground cells of :meth:`GroundGrid.build`: (S, B) low height
    per cell (inf: empty) and (S, B) ground cells (NaN: not ground)."""
    p = np.asarray(points, dtype=np.float32).astype(np.float64)
    zlow = np.full((n_sectors, n_bins), np.inf)
    b = np.floor(np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) / bin_m).astype(np.int64)
    s = np.floor((np.arctan2(p[:, 1], p[:, 0]) + np.pi) / (2 * np.pi) * n_sectors
                 ).astype(np.int64) % n_sectors
    for si in range(n_sectors):
        for bi in range(n_bins):
            z = np.sort(p[(s == si) & (b == bi), 2])
            if len(z):
                zlow[si, bi] = z[1] if len(z) >= 3 else z[0]
    ground = np.full((n_sectors, n_bins), np.nan)
    for si in range(n_sectors):
        prev_r, prev_z = 0.0, ground0
        for bi in range(n_bins):
            z = zlow[si, bi]
            r = (bi + 0.5) * bin_m
            if np.isfinite(z) and abs(z - prev_z) <= max(min_step, min(max_step,
                                                                     tan_slope * (r - prev_r))):
                ground[si, bi] = z
                prev_r, prev_z = r, z
    return zlow, ground


@nb.njit(cache=True, nogil=True)
def _ground_fill_kernel(observed, max_gap, extend):
    n_sectors, n_bins = observed.shape
    height = np.full((n_sectors, n_bins), np.nan)
    for s in range(n_sectors):
        last = -1
        for b in range(n_bins):
            if not np.isnan(observed[s, b]):
                height[s, b] = observed[s, b]
                if last >= 0 and b - last <= max_gap:
                    for k in range(last + 1, b):  # linear between two ground cells
                        f = (k - last) / (b - last)
                        height[s, k] = (1.0 - f) * observed[s, last] + f * observed[s, b]
                last = b
        if last >= 0:
            for k in range(last + 1, n_bins):
                if k - last > extend:
                    break
                height[s, k] = observed[s, last]
    return height


def ground_fill_reference(observed: np.ndarray, max_gap: float, extend: float) -> np.ndarray:
    """Plain numpy twin of the gap filling in :meth:`GroundGrid.build` (bins as units)."""
    n_bins = observed.shape[1]
    height = np.full_like(observed, np.nan)
    idx = np.arange(n_bins)
    for s, row in enumerate(observed):
        have = np.nonzero(np.isfinite(row))[0]
        if not len(have):
            continue
        h = np.interp(idx, have, row[have])
        prev = have[np.maximum(np.searchsorted(have, idx, side="right") - 1, 0)]
        nxt = have[np.minimum(np.searchsorted(have, idx, side="left"), len(have) - 1)]
        inside = (idx >= have[0]) & (idx <= have[-1]) & (nxt - prev <= max_gap)
        tail = (idx > have[-1]) & (idx - have[-1] <= extend)
        height[s] = np.where(inside | tail | np.isfinite(row), np.where(tail, row[have[-1]], h),
                             np.nan)
    return height


@dataclass(frozen=True, eq=False)
class GroundGrid:
    """The ground of a scan on a polar grid (azimuth sectors × range bins around the sensor).

    Per cell the lowest return (the second lowest where there are three or more); walking
    outwards along each sector from the ground under the sensor (``-mount_height``), a cell
    is *ground* when its lowest return lies within ``max(min_step, min(max_step,
    tan(max_slope) · distance))`` of the last ground cell's (a ray ground filter): walls'
    feet pass; hedges, car bodies, walls seen above a shadow and stray points below the
    ground do not.
    Between ground cells of a sector the height is interpolated over gaps of at most
    ``max_gap_m`` and carried ``extend_m`` beyond the last one; elsewhere it is unknown.

    Attributes:
        zmin: (S, B) float64 low height of the returns per cell [m] (inf: none).
        observed: (S, B) float64 height of the ground cells [m] (NaN: not ground or empty).
        height: (S, B) float64 ground height, interpolated [m] (NaN: unknown).
        bin_m: range-bin length [m].
    """

    zmin: np.ndarray
    observed: np.ndarray
    height: np.ndarray
    bin_m: float

    @classmethod
    def build(cls, points: np.ndarray, mount_height: float, n_sectors: int = 360,
              max_range: float = 100.0, bin_m: float = 1.0, max_slope_deg: float = 6.0,
              min_step: float = 0.15, max_step: float = 0.5, max_gap_m: float = 20.0,
              extend_m: float = 5.0, cells_out: np.ndarray | None = None) -> GroundGrid:
        """The ground grid of (N, 3) float32 points [m] (class docstring).

        ``cells_out``: an (N,) int64 array to receive every point's flat cell index
        (``sector * n_bins + bin``; −1 beyond the grid), the cells :meth:`cells` gives."""
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        n_bins = int(math.ceil(max_range / bin_m))
        if cells_out is None:
            cells_out = np.empty(0, dtype=np.int64)
        elif (cells_out.shape != (len(pts),) or cells_out.dtype != np.int64
              or not cells_out.flags.c_contiguous):
            raise ValueError(f"cells_out must be a contiguous ({len(pts)},) int64 array")
        zmin, obs = _ground_grid_kernel(pts, int(n_sectors), n_bins, float(bin_m),
                                        -float(mount_height),
                                        math.tan(math.radians(max_slope_deg)), float(min_step),
                                        float(max_step), cells_out)
        height = _ground_fill_kernel(obs, max_gap_m / bin_m, extend_m / bin_m)
        return cls(zmin, obs, height, float(bin_m))

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sector, bin and inside-the-grid flag of (K, 2) horizontal positions [m]."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n_sectors, n_bins = self.height.shape
        s = np.floor((np.arctan2(p[:, 1], p[:, 0]) + np.pi) / (2 * np.pi) * n_sectors
                     ).astype(np.int64) % n_sectors
        b = np.floor(np.hypot(p[:, 0], p[:, 1]) / self.bin_m).astype(np.int64)
        return s, np.minimum(b, n_bins - 1), b < n_bins

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(K,) float64 ground height at (K, 2) positions [m], NaN where unknown."""
        s, b, inside = self.cells(xy)
        return np.where(inside, self.height[s, b], np.nan)


def beam_elevation_table(elevation: np.ndarray, rows: np.ndarray,
                         nominal_deg: np.ndarray) -> np.ndarray:
    """(R,) float64 elevation [deg] of every beam of a scan: the median elevation of its
    points; a beam without points gets the nominal elevation shifted by its neighbours'
    offset from the nominal table (KITTI's unit sits about 0.8° above it), so the beams of an
    empty sky still point where the sensor fires. Where the medians are not strictly
    decreasing (too few points), the nominal table shifted by their median offset.

    Args:
        elevation: (N,) point elevations [rad]; rows: (N,) their beam rows (others < 0).
        nominal_deg: (R,) the sensor's table [deg], decreasing.
    """
    nominal = np.asarray(nominal_deg, dtype=np.float64)
    med = np.degrees(row_medians(elevation, rows, len(nominal)))
    known = np.isfinite(med)
    if not known.any():
        return nominal.copy()
    idx = np.arange(len(nominal))
    table = nominal + np.interp(idx, idx[known], (med - nominal)[known])
    if len(table) > 1 and not (np.diff(table) < 0).all():
        table = nominal + float(np.median((med - nominal)[known]))
    return table
