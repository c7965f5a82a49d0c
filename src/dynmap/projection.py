"""Spherical projection of a LiDAR scan into a multi-channel range image (METHOD.md §1).

One idea in one module although it passes 600 lines: the range image, the numba kernels
that make it, and what is read off it per point (beams, normals, no-return directions).

Pure: arrays in, arrays out. A scan of N points becomes an image of ``sensor.rows`` ×
``sensor.cols`` pixels (see :mod:`dynmap.sensors` for the row/column convention). Several
points may fall into one pixel, or none. Per pixel:

* ``range``     minimum ‖p‖ of its points (eq. 5) [m]
* ``intensity`` mean reflectance (eq. 6)
* ``height``    mean z (eq. 7), sensor frame relative to the projection origin [m]
* ``rangediff`` eq. 8 over the 8 neighbours, empty/outside neighbours left out and the sum
  scaled so a full neighbourhood gives exactly eq. 8 (METHOD.md's decision); columns wrap at
  360° [m²]
* ``x``, ``y``, ``z`` coordinates of the point that gives the pixel its range [m]

Empty pixels hold 0 in every channel and ``valid`` is False. Every point keeps the flat index
``row * cols + col`` of its pixel in ``point_pixel`` (−1: the point is not in the image; index
0 is a real pixel), and ``pixel_point`` holds for every pixel the index of the point that gives
it its range (−1: empty), which is what pixel labels are taken from.

Two ways to find a point's row: the *unordered* path from its elevation angle and the sensor's
elevation table, and the *ordered* path from the beam index, either given (a ``ring`` field)
or recovered from the order of a KITTI scan (:func:`rings_from_scan_order`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba as nb
import numpy as np

from dynmap.sensors import HDL64E, SensorModel

CHANNELS: tuple[str, ...] = ("range", "intensity", "height", "rangediff", "x", "y", "z")

#: Points this far (degrees) outside the vertical field of view are dropped; closer ones are
#: clamped to the top or bottom row (real sensors see a little beyond their nominal table).
DEFAULT_FOV_MARGIN_DEG = 5.0


@dataclass(frozen=True, eq=False)
class RangeImage:
    """A projected scan. Images are (H, W) with H = sensor.rows, W = sensor.cols.

    Attributes:
        sensor: the sensor model used.
        range: (H, W) float32 minimum range [m]; 0 where empty.
        intensity: (H, W) float32 mean reflectance; 0 where empty.
        height: (H, W) float32 mean z [m] relative to the origin; 0 where empty.
        rangediff: (H, W) float32 eq. 8 [m²]; 0 where empty or fewer than 2 valid neighbours.
        xyz: (H, W, 3) float32 coordinates of the closest point, relative to the origin [m].
        valid: (H, W) bool, pixel holds at least one point.
        count: (H, W) int32 number of points in the pixel.
        point_pixel: (N,) int64 flat pixel index of every point, −1 if outside the image.
        pixel_point: (H, W) int64 index of the point giving the pixel its range, −1 if empty.
        origin: (3,) float64 projection origin in the scan's frame [m].
    """

    sensor: SensorModel
    range: np.ndarray
    intensity: np.ndarray
    height: np.ndarray
    rangediff: np.ndarray
    xyz: np.ndarray
    valid: np.ndarray
    count: np.ndarray
    point_pixel: np.ndarray
    pixel_point: np.ndarray
    origin: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.range.shape

    @property
    def fill_ratio(self) -> float:
        """Share of pixels holding at least one point."""
        return float(self.valid.mean())

    def channel(self, name: str) -> np.ndarray:
        """One modality by name (see :data:`CHANNELS`), (H, W) float32."""
        if name in ("x", "y", "z"):
            return self.xyz[..., "xyz".index(name)]
        if name not in CHANNELS:
            raise ValueError(f"unknown channel {name!r}; known: {', '.join(CHANNELS)}")
        return getattr(self, name)

    def channels(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """(C, H, W) float32 stack of the named modalities, in the given order."""
        return np.stack([self.channel(n) for n in names]).astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- kernels

# atan(a) ≈ a · P(a²) on [0, 1], max error 2.5e-7 rad (fitted minimax-style). libm's atan2
# costs ~35 ns here, a third of the whole projection; the column is exact anyway because
# points within 1e-3 columns of a column boundary fall back to np.arctan2.
_ATAN_C = (0.99999611, -0.33317368, 0.19807817, -0.13233343, 0.07962366, -0.0336042,
           0.00681178)
_SEAM_EPS = 1e-3  # [columns] distance to a column boundary below which atan2 is exact


@nb.njit(cache=True, inline="always")
def _fast_atan2(y, x):
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    a = min(ax, ay) / mx
    s = a * a
    r = a * (_ATAN_C[0] + s * (_ATAN_C[1] + s * (_ATAN_C[2] + s * (_ATAN_C[3] + s * (
        _ATAN_C[4] + s * (_ATAN_C[5] + s * _ATAN_C[6]))))))
    if ay > ax:
        r = 0.5 * np.pi - r
    if x < 0.0:
        r = np.pi - r
    return -r if y < 0.0 else r


@nb.njit(cache=True, inline="always")
def _column(x, y, cols):
    """floor(0.5 (1 - atan2(y, x)/pi) cols) mod cols, exactly as np.arctan2 in float64."""
    x = np.float64(x)  # float32 atan2 rounds differently at column boundaries
    y = np.float64(y)
    u = (0.5 - _fast_atan2(y, x) * (0.5 / np.pi)) * cols
    col = int(u)  # u lies in [0, cols], so truncation is floor
    frac = u - col
    if frac < _SEAM_EPS or frac > 1.0 - _SEAM_EPS:
        col = int(np.floor((0.5 - np.arctan2(y, x) * (0.5 / np.pi)) * cols))
    if col >= cols:
        col -= cols
    elif col < 0:
        col += cols
    return col


@nb.njit(cache=True, inline="always")
def _row_from_slope(z, rxy, tan_bounds, tan_top, tan_bottom):
    """Row whose elevation interval contains atan2(z, rxy), found by comparing the slope
    z / rxy with the tangents of the (decreasing) row boundaries: no trigonometry needed."""
    rows = tan_bounds.shape[0] - 1
    if rxy <= 0.0:
        return -1  # straight up or down: outside any spinning LiDAR's field of view
    t = z / rxy
    if t >= tan_bounds[0]:
        return 0 if t <= tan_top else -1
    if t < tan_bounds[rows]:
        return rows - 1 if t >= tan_bottom else -1
    lo, hi = 0, rows  # invariant: tan_bounds[lo] > t >= tan_bounds[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if t < tan_bounds[mid]:
            lo = mid
        else:
            hi = mid
    return lo


@nb.njit(cache=True, nogil=True)
def _pixel_kernel(points, ring, origin, tan_bounds, tan_top, tan_bottom, rows, cols):
    """Pass 1: every point's flat pixel index (−1: none) and its range from the origin."""
    n = points.shape[0]
    point_pixel = np.full(n, -1, np.int64)
    ranges = np.zeros(n, np.float32)
    use_ring = ring.shape[0] == n
    ox = np.float32(origin[0])
    oy = np.float32(origin[1])
    oz = np.float32(origin[2])
    for i in range(n):
        x = points[i, 0] - ox
        y = points[i, 1] - oy
        z = points[i, 2] - oz
        rxy2 = x * x + y * y
        r = np.sqrt(rxy2 + z * z)
        ranges[i] = r
        if not r > 0.0:  # a point at the origin has no direction
            continue
        if use_ring:
            row = ring[i]
            if row < 0 or row >= rows:
                continue
        else:
            row = _row_from_slope(z, np.sqrt(rxy2), tan_bounds, tan_top, tan_bottom)
            if row < 0:
                continue
        point_pixel[i] = row * cols + _column(x, y, cols)
    return point_pixel, ranges


@nb.njit(cache=True, nogil=True)
def _accumulate_kernel(points, intensity, point_pixel, ranges, oz, npix):
    """Pass 2 (kept apart from pass 1: fused, the loop ran twice as slow): per-pixel min
    range and its point, sums of intensity and z, point counts. Ties keep the first point."""
    rng = np.zeros(npix, np.float32)
    isum = np.zeros(npix, np.float32)
    zsum = np.zeros(npix, np.float32)
    count = np.zeros(npix, np.int32)
    pixel_point = np.full(npix, -1, np.int64)
    ozf = np.float32(oz)
    for i in range(points.shape[0]):
        p = point_pixel[i]
        if p < 0:
            continue
        r = ranges[i]
        c = count[p]
        if c == 0 or r < rng[p]:
            rng[p] = r
            pixel_point[p] = i
        count[p] = c + 1
        isum[p] += intensity[i]
        zsum[p] += points[i, 2] - ozf
    return rng, isum, zsum, count, pixel_point


@nb.njit(cache=True, nogil=True)
def _rangediff_kernel(rng, rows, cols):
    """Eq. 8 with METHOD.md's rule for missing neighbours, over a (rows, cols) range image
    (0 = empty). Written as eight branch-free passes over contiguous rows so they vectorise:
    valid and empty neighbours mix unpredictably, which made a branching loop twice as slow."""
    img = rng.reshape(rows, cols)
    # Padded copy: columns wrap at 360°, rows above the top and below the bottom are empty.
    pad = np.zeros((rows + 2, cols + 2), np.float32)
    pad[1:-1, 1:-1] = img
    pad[1:-1, 0] = img[:, cols - 1]
    pad[1:-1, cols + 1] = img[:, 0]
    out = np.zeros((rows, cols), np.float32)
    acc = np.empty(cols, np.float32)
    nvalid = np.empty(cols, np.float32)
    for r in range(rows):
        r0 = pad[r + 1, 1:cols + 1]
        acc[:] = 0.0
        nvalid[:] = 0.0
        for dr in range(3):
            for dc in range(3):
                if dr == 1 and dc == 1:
                    continue
                nbr = pad[r + dr, dc:dc + cols]
                for c in range(cols):
                    v = np.float32(nbr[c] > 0.0)  # range > 0 exactly where a pixel has a point
                    d = (r0[c] - nbr[c]) * v
                    acc[c] += d * d
                    nvalid[c] += v
        for c in range(cols):
            if r0[c] > 0.0 and nvalid[c] >= 2.0:
                out[r, c] = acc[c] / (nvalid[c] - np.float32(1.0))
    return out.reshape(rows * cols)


@nb.njit(cache=True, nogil=True)
def _finish_kernel(points, origin, rng, isum, zsum, count, pixel_point, rows, cols):
    npix = rows * cols
    inten = np.zeros(npix, np.float32)
    height = np.zeros(npix, np.float32)
    xyz = np.zeros((npix, 3), np.float32)
    o0 = np.float32(origin[0])
    o1 = np.float32(origin[1])
    o2 = np.float32(origin[2])
    for p in range(npix):
        c = count[p]
        if c > 0:
            inv = np.float32(1.0) / np.float32(c)
            inten[p] = isum[p] * inv
            height[p] = zsum[p] * inv
            j = pixel_point[p]
            xyz[p, 0] = points[j, 0] - o0
            xyz[p, 1] = points[j, 1] - o1
            xyz[p, 2] = points[j, 2] - o2
    return inten, height, xyz, _rangediff_kernel(rng, rows, cols)


@nb.njit(cache=True, nogil=True)
def _gather_kernel(values, point_pixel, fill):
    n = point_pixel.shape[0]
    out = np.empty(n, values.dtype)
    for i in range(n):
        p = point_pixel[i]
        out[i] = values[p] if p >= 0 else fill
    return out


@nb.njit(cache=True, nogil=True)
def _rings_kernel(points, min_points):
    """Beam index from the order of a KITTI scan: each beam sweeps azimuth from about 0 up
    through ±180° back to about 0, so a beam ends where the sweep, having passed backwards
    (crossed the -x axis), crosses the +x axis again. Sign tests only, no trigonometry.
    Runs shorter than ``min_points`` are not split off (noise near the seam)."""
    n = points.shape[0]
    ring = np.zeros(n, np.int32)
    r = 0
    wrapped = False
    start = 0
    for i in range(1, n):
        px, py = points[i - 1, 0], points[i - 1, 1]
        x, y = points[i, 0], points[i, 1]
        if py >= 0.0 and y < 0.0 and x < 0.0 and px < 0.0:
            wrapped = True  # passed azimuth ±180°
        elif wrapped and py < 0.0 <= y and x > 0.0 and px > 0.0 and i - start >= min_points:
            r += 1  # crossed azimuth 0 upwards: the next beam starts
            wrapped = False
            start = i
        ring[i] = r
    return ring


# ----------------------------------------------------------------------------- public API


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    if points.shape[1] > 3:
        points = points[:, :3]
    points = np.ascontiguousarray(points, dtype=np.float32)
    if not np.isfinite(points).all():
        raise ValueError(f"points contain {int((~np.isfinite(points)).any(1).sum())} non-finite "
                         "rows; drop them first (the readers do)")
    return points


@lru_cache(maxsize=32)
def _slope_bounds(sensor: SensorModel, fov_margin_deg: float) -> tuple[np.ndarray, float, float]:
    """Tangents of the row boundaries and of the outer limits including the margin."""
    bounds = sensor.row_boundaries_rad()
    margin = np.radians(fov_margin_deg)
    top = min(bounds[0] + margin, np.radians(89.9))
    bottom = max(bounds[-1] - margin, np.radians(-89.9))
    return np.tan(bounds), float(np.tan(top)), float(np.tan(bottom))


def project_scan(
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    sensor: SensorModel = HDL64E,
    *,
    ring: np.ndarray | None = None,
    origin: np.ndarray | tuple[float, float, float] | None = None,
    fov_margin_deg: float = DEFAULT_FOV_MARGIN_DEG,
) -> RangeImage:
    """Project a scan into a range image with all modalities.

    Args:
        points: (N, 3) float32, sensor frame [m]; must be finite.
        intensity: (N,) float32 reflectance, or None (intensity channel all 0).
        sensor: image geometry (rows = beams, cols = azimuth bins).
        ring: (N,) int beam index per point (0 = top beam) for the ordered path; None uses the
            unordered path (row from the elevation angle). See :func:`rings_from_scan_order`.
        origin: (3,) projection origin in the scan frame [m] (default 0): the image is made
            as seen from there (origin-shift augmentation). With a shifted origin, prefer the
            unordered path, since beam indices belong to the real origin.
        fov_margin_deg: points up to this far outside the elevation table are clamped to the
            outer rows, farther ones are left out (``point_pixel`` −1).
    """
    points = _check_points(points)
    n = len(points)
    if intensity is None:
        intensity = np.zeros(n, np.float32)
    intensity = np.ascontiguousarray(intensity, dtype=np.float32)
    if intensity.shape != (n,):
        raise ValueError(f"intensity must be ({n},), got {intensity.shape}")
    if ring is None:
        ring_arr = np.zeros(0, np.int32)
    else:
        ring_arr = np.ascontiguousarray(ring, dtype=np.int32)
        if ring_arr.shape != (n,):
            raise ValueError(f"ring must be ({n},), got {ring_arr.shape}")
    origin_arr = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    if origin_arr.shape != (3,):
        raise ValueError(f"origin must be (3,), got {origin_arr.shape}")
    rows, cols = sensor.shape
    tan_bounds, tan_top, tan_bottom = _slope_bounds(sensor, fov_margin_deg)
    point_pixel, ranges = _pixel_kernel(points, ring_arr, origin_arr, tan_bounds, tan_top,
                                        tan_bottom, rows, cols)
    rng, isum, zsum, count, pixel_point = _accumulate_kernel(
        points, intensity, point_pixel, ranges, origin_arr[2], rows * cols)
    inten, height, xyz, rdiff = _finish_kernel(
        points, origin_arr, rng, isum, zsum, count, pixel_point, rows, cols)
    shape = (rows, cols)
    return RangeImage(
        sensor=sensor, range=rng.reshape(shape), intensity=inten.reshape(shape),
        height=height.reshape(shape), rangediff=rdiff.reshape(shape),
        xyz=xyz.reshape(rows, cols, 3), valid=(count > 0).reshape(shape),
        count=count.reshape(shape), point_pixel=point_pixel,
        pixel_point=pixel_point.reshape(shape), origin=origin_arr)


def back_project(pixel_values: np.ndarray, point_pixel: np.ndarray,
                 fill: float = np.nan) -> np.ndarray:
    """Give every point the value of its pixel.

    Args:
        pixel_values: (H, W) or (C, H, W) per-pixel array (e.g. dynamic probability).
        point_pixel: (N,) int64 flat pixel indices from :class:`RangeImage` (−1 = none).
        fill: value for points outside the image.

    Returns:
        (N,) or (C, N) array of the pixel values' dtype (float for NaN fill).
    """
    point_pixel = np.ascontiguousarray(point_pixel, dtype=np.int64)
    vals = np.asarray(pixel_values)
    if vals.ndim == 2:
        flat = np.ascontiguousarray(vals.reshape(-1))
        if point_pixel.size and point_pixel.max() >= flat.size:
            raise ValueError(f"point_pixel index {point_pixel.max()} outside an image of "
                             f"{flat.size} pixels")
        if np.isnan(fill) and not np.issubdtype(flat.dtype, np.floating):
            flat = flat.astype(np.float32)
        return _gather_kernel(flat, point_pixel, flat.dtype.type(fill))
    if vals.ndim == 3:
        return np.stack([back_project(v, point_pixel, fill) for v in vals])
    raise ValueError(f"pixel_values must be (H, W) or (C, H, W), got {vals.shape}")


def rings_from_scan_order(points: np.ndarray, sensor: SensorModel = HDL64E,
                          min_points: int = 64) -> np.ndarray:
    """Recover the beam index of every point of a KITTI-ordered scan (the ordered path).

    KITTI ``.bin`` scans are stored beam by beam, top beam first; each beam sweeps azimuth
    once. Beams are split where the sweep crosses azimuth 0 after wrapping through ±180°.
    If the number of runs found differs from the sensor's beams (a beam with no return at
    all, e.g. an upper beam under open sky, or a spurious split), runs are matched to beams by
    their median elevation against the sensor's elevation table, allowing for a constant
    offset (KITTI's table sits about 0.8° above the nominal one in the LiDAR frame).

    Args:
        points: (N, 3) float32, sensor frame [m], in the file's order.
        sensor: gives the number of beams and their nominal elevations.
        min_points: shortest run accepted as a beam.

    Returns:
        (N,) int16 beam index (0 = top beam), in [0, sensor.rows).
    """
    points = _check_points(points)
    rows = sensor.rows
    if len(points) == 0:
        return np.zeros(0, np.int16)
    runs = _rings_kernel(points, min_points)
    nruns = int(runs[-1]) + 1
    if nruns == rows:
        return runs.astype(np.int16)
    elev = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    med = np.array([np.median(elev[runs == k]) for k in range(nruns)])
    table = np.asarray(sensor.elevations_deg)
    if nruns < rows:
        # Missing beams: the runs are a contiguous block of beams in most cases (sky beams
        # missing at the top); pick the block that fits best up to a constant offset.
        best, best_err = 0, np.inf
        for s in range(rows - nruns + 1):
            d = med - table[s:s + nruns]
            err = float(np.sum((d - d.mean()) ** 2))
            if err < best_err:
                best, best_err = s, err
        row_of_run = best + np.arange(nruns)
    else:
        offset = float(np.median(med) - np.median(table))
        row_of_run = np.abs((med - offset)[:, None] - table[None, :]).argmin(1)
        row_of_run = np.maximum.accumulate(row_of_run)  # runs come top to bottom
    return row_of_run[runs].astype(np.int16)


def ring_problem(points: np.ndarray, ring: np.ndarray, sensor: SensorModel = HDL64E,
                 min_points: int = 16) -> str | None:
    """Why recovered beam indices are implausible for ``sensor``, or None when they look right.

    A scan cropped to the camera's view (KITTI ``velodyne_reduced`` style) never sweeps the
    full circle, so :func:`rings_from_scan_order` finds one beam (every point on row 0). The
    checks: at least half of the sensor's beams hold ``min_points`` points, and the beams'
    median elevations fall from the top beam down (at least 90 % of neighbouring pairs).

    Args:
        points: (N, 3) float32 sensor frame [m].
        ring: (N,) beam index per point (0 = top beam).
    """
    points = _check_points(points)
    ring = np.asarray(ring)
    if len(points) == 0:
        return None
    counts = np.bincount(ring.astype(np.int64), minlength=sensor.rows)
    used = np.flatnonzero(counts >= min_points)
    if len(used) < sensor.rows // 2:
        return (f"only {len(used)} of the sensor's {sensor.rows} beams hold points (a scan "
                "cropped to part of the circle has no beam order)")
    elev = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    r64 = ring.astype(np.int64)
    if len(r64) > 1 and (np.diff(r64) < 0).any():  # rows from the scan order come sorted
        order = np.argsort(r64, kind="stable")
        elev, r64 = elev[order], r64[order]
    bounds = np.searchsorted(r64, np.stack([used, used + 1]))
    med = np.array([np.median(elev[a:b]) for a, b in bounds.T])
    falling = np.mean(np.diff(med) < 0)
    if falling < 0.9:
        return (f"beam elevations do not fall from the top beam down ({falling:.0%} of "
                "neighbouring beams in order)")
    return _row_elevation_problem(med, used, sensor)


#: a recovered beam whose median elevation, after the scan's constant offset, lies farther
#: than this from the sensor table's row is on the wrong row (real KITTI units stay within
#: 0.85 deg of the nominal HDL-64E table; a row of another sensor is off by several degrees)
ROW_ELEVATION_TOLERANCE_DEG = 1.5


def _row_elevation_problem(med: np.ndarray, rows: np.ndarray, sensor: SensorModel,
                           max_share: float = 0.25) -> str | None:
    """Per-row check of ``ring_problem``: the beams' median elevations ``med`` [deg] on
    ``rows`` against the sensor's table, up to a constant offset (a unit's own table sits
    apart from the nominal one); None when at most ``max_share`` rows are off."""
    d = med - np.asarray(sensor.elevations_deg)[rows]
    d -= np.median(d)
    off = np.abs(d) > ROW_ELEVATION_TOLERANCE_DEG
    if off.mean() > max_share:
        return (f"{int(off.sum())} of {len(rows)} beams lie more than "
                f"{ROW_ELEVATION_TOLERANCE_DEG} deg from the {sensor.name} elevation table (up "
                f"to {np.abs(d).max():.1f} deg): not this sensor's beam order")
    return None


def scan_rings(points: np.ndarray, sensor: SensorModel, ring: np.ndarray | None = None,
               ordered: bool | str = False, verify: bool = False) -> np.ndarray | None:
    """Beam index per point for the ordered path: ``ring`` if given, else recovered from the
    KITTI point order when ``ordered`` (:func:`rings_from_scan_order`); None = the unordered
    path. With ``verify``, recovered beams that fail :func:`ring_problem` (e.g. a
    camera-cropped scan) give None too. ``ordered`` may also be ``"yes"`` (True), ``"no"``
    (False) or ``"auto"`` (True with ``verify``). The one place a scan's beams are
    recovered."""
    if isinstance(ordered, str):
        if ordered not in ("auto", "yes", "no"):
            raise ValueError(f"ordered must be auto, yes or no, not {ordered!r}")
        ordered, verify = ordered != "no", verify or ordered == "auto"
    if ring is not None:
        return np.asarray(ring)
    if ordered and len(points):
        rings = rings_from_scan_order(points, sensor)
        if verify and ring_problem(points, rings, sensor) is not None:
            return None
        return rings
    return None


def estimate_elevation_table(points: np.ndarray, ring: np.ndarray, rows: int) -> np.ndarray:
    """(rows,) float64 median elevation [deg] of each beam of an ordered scan.

    Rows with no points are filled by linear interpolation. Useful to build a
    :class:`~dynmap.sensors.SensorModel` matched to a particular unit (e.g. KITTI's HDL-64E,
    whose measured table sits about 0.8° above the nominal one in the LiDAR frame).
    """
    points = _check_points(points)
    ring = np.asarray(ring)
    elev = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    table = np.full(rows, np.nan)
    for r in range(rows):
        sel = elev[ring == r]
        if sel.size:
            table[r] = np.median(sel)
    ok = np.isfinite(table)
    if ok.sum() < 2:
        raise ValueError("need points on at least two beams to estimate an elevation table")
    idx = np.arange(rows)
    return np.interp(idx, idx[ok], table[ok])


@nb.njit(cache=True, inline="always")
def _same_surface(rng, r, c, r0, lim):
    v = rng[r, c]
    return v > 0.0 and abs(v - r0) < lim


@nb.njit(cache=True, nogil=True)
def _normals_kernel(xyz, rng, rows, cols, rel_jump, rel_jump_vertical):
    normals = np.zeros((rows, cols, 3), np.float32)
    for r in range(rows):
        for c in range(cols):
            r0 = rng[r, c]
            if r0 <= 0.0:
                continue
            # horizontal tangent: neighbours left/right (columns wrap), same surface only
            lim = rel_jump * r0
            cl = c - 1 if c > 0 else cols - 1
            cr = c + 1 if c < cols - 1 else 0
            okl = _same_surface(rng, r, cl, r0, lim)
            okr = _same_surface(rng, r, cr, r0, lim)
            if not (okl or okr):
                continue
            c1 = cr if okr else c
            c0 = cl if okl else c
            # vertical tangent: the beams above and below (farther apart on grazing ground)
            limv = rel_jump_vertical * r0
            oku = r > 0 and _same_surface(rng, r - 1, c, r0, limv)
            okd = r < rows - 1 and _same_surface(rng, r + 1, c, r0, limv)
            if not (oku or okd):
                continue
            r1 = r + 1 if okd else r
            r0i = r - 1 if oku else r
            ux = xyz[r, c1, 0] - xyz[r, c0, 0]
            uy = xyz[r, c1, 1] - xyz[r, c0, 1]
            uz = xyz[r, c1, 2] - xyz[r, c0, 2]
            vx = xyz[r1, c, 0] - xyz[r0i, c, 0]
            vy = xyz[r1, c, 1] - xyz[r0i, c, 1]
            vz = xyz[r1, c, 2] - xyz[r0i, c, 2]
            nx = uy * vz - uz * vy
            ny = uz * vx - ux * vz
            nz = ux * vy - uy * vx
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if norm > 0.0:
                normals[r, c, 0] = nx / norm
                normals[r, c, 1] = ny / norm
                normals[r, c, 2] = nz / norm
    return normals


@nb.njit(cache=True, nogil=True)
def _gather_rows_kernel(table, point_pixel):
    n = point_pixel.shape[0]
    k = table.shape[1]
    out = np.zeros((n, k), table.dtype)
    for i in range(n):
        p = point_pixel[i]
        if p >= 0:
            for j in range(k):
                out[i, j] = table[p, j]
    return out


def estimate_normals(ri: RangeImage, max_relative_jump: float = 0.2,
                     max_relative_jump_vertical: float = 0.5) -> np.ndarray:
    """Surface normals per pixel from the range image's neighbours.

    The normal of a pixel is the cross product of its horizontal tangent (left/right
    neighbours, columns wrapping) and vertical tangent (the beams above/below), with
    central differences where both neighbours lie on the same surface and one-sided ones
    otherwise; a neighbour counts as the same surface when its range differs by less than
    ``max_relative_jump`` of the pixel's range (``max_relative_jump_vertical`` for the
    beams above and below, whose hits on far ground lie tens of percent apart in range).

    Returns:
        (H, W, 3) float32 unit normals in the projection frame (sign arbitrary); zero where
        the pixel is empty or has no usable neighbours.
    """
    return _normals_kernel(ri.xyz, ri.range, ri.shape[0], ri.shape[1],
                           np.float32(max_relative_jump), np.float32(max_relative_jump_vertical))


def point_normals(ri: RangeImage, normals: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float32 normal of every point: its pixel's (zero for points outside the image)."""
    normals = estimate_normals(ri) if normals is None else normals
    return _gather_rows_kernel(np.ascontiguousarray(normals.reshape(-1, 3)), ri.point_pixel)


def no_return_directions(ri: RangeImage, min_elevation_deg: float = 0.0,
                         min_run: int = 3) -> np.ndarray:
    """Unit directions (sensor frame) of pixels that most likely saw nothing: maximum-range
    beams for the map (METHOD.md §4).

    An empty pixel is not always a beam without return: the azimuth grid has more columns
    than a beam has firings (KITTI: ~2000 of 2048) and some surfaces absorb. So only runs of
    at least ``min_run`` empty pixels along a row count, and only at or above
    ``min_elevation_deg`` (downward beams without return hit dark or absorbing surfaces, or
    the car itself, rather than nothing).

    Returns:
        (K, 3) float64 unit vectors of those pixels' centres, sensor frame.
    """
    empty = ~ri.valid
    rows, cols = empty.shape
    # length of the run of empty pixels each pixel belongs to, along the (wrapping) row
    run_ok = np.zeros_like(empty)
    for shift in range(min_run):
        window = np.ones_like(empty)
        for k in range(min_run):
            window &= np.roll(empty, k - shift, axis=1)
        run_ok |= window
    elev_ok = np.asarray(ri.sensor.elevations_deg) >= min_elevation_deg
    mask = run_ok & elev_ok[:, None]
    return _pixel_directions(ri.sensor)[mask]


@lru_cache(maxsize=8)
def _pixel_directions(sensor: SensorModel) -> np.ndarray:
    dirs = sensor.pixel_directions()
    dirs.flags.writeable = False
    return dirs
