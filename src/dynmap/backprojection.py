"""From pixels back to points: every point takes the mean p of its nearest pixels in range.

A range image keeps one point per pixel (the closest), so a point that shares a pixel with a
nearer one — the ground just behind a car's edge, a wall seen past a pedestrian's shoulder,
the far side of a thin pole — would take that nearer point's p. The network's pixels are also
a little blurred across object borders. RangeNet++ (Milioto et al., IROS 2019, §III-D) cleans
this up at back-projection: each point looks at the ``window`` × ``window`` pixels around its
own, keeps those whose range is within ``cutoff_m`` of the point's own range, weighs their
range difference by how far the pixel lies from the centre (``|Δr| · (1 − g)``, g a Gaussian
of width ``sigma`` pixels, so the centre pixel counts as nearest when it agrees in range) and
takes the ``k`` nearest. RangeNet++ votes over their labels; here, with probabilities, the
point gets their mean p. A point without such a neighbour keeps its own pixel's p.

Where a point's pixel cannot mislead it, it keeps its pixel's p (``everywhere=False``, the
default): the point gives its pixel its range (it is not hidden behind a nearer one) and no
neighbour of the pixel (of its 8) lies more than ``cutoff_m`` nearer or farther (the pixel is
not at a depth jump). That leaves a quarter to a third of a real scan's points to search
and, on the cross-validated real training frames, the same IoU as searching for all
(README); it keeps the step's cost within what ``dynmap run`` can spend at 10 Hz.

Differences from RangeNet++: the cutoff applies to the plain range difference (RangeNet++
applies it to the weighted one, so its centre pixel always counts, however far behind the
point lies); empty pixels and pixels without p (NaN, e.g. outside a camera window) never count;
the 360° seam wraps.

Pure: arrays in, arrays out. Ranges are the image's: ‖point − image.origin‖ [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from dynmap.projection import RangeImage

__all__ = ["KnnBackProjection", "depth_jump_pixels", "depth_jump_pixels_reference",
           "knn_back_project", "knn_back_project_reference", "point_ranges"]


@dataclass(frozen=True)
class KnnBackProjection:
    """Settings of the kNN back-projection (module docstring); ``k``, ``window``, ``sigma``
    and ``cutoff_m`` default to RangeNet++'s values.

    Attributes:
        k: neighbours a point averages over.
        window: side of the pixel window searched around the point's pixel (odd).
        sigma: width of the Gaussian that down-weighs far pixels of the window [pixels].
        cutoff_m: neighbours differ from the point's own range by at most this [m]; also
            the depth jump that makes a pixel an edge.
        everywhere: search for every point; False: only for points hidden behind their
            pixel's point or on a pixel at a depth jump (module docstring).
    """

    k: int = 5
    window: int = 5
    sigma: float = 1.0
    cutoff_m: float = 1.0
    everywhere: bool = False

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"k must be at least 1, got {self.k}")
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"window must be a positive odd number, got {self.window}")
        if not self.sigma > 0.0:
            raise ValueError(f"sigma must be positive, got {self.sigma}")
        if not self.cutoff_m >= 0.0:
            raise ValueError(f"cutoff must be ≥ 0 m, got {self.cutoff_m}")

    def weights(self) -> np.ndarray:
        """(window, window) float32 ``1 − g``: 0 at the centre, towards 1 at the corners."""
        h = self.window // 2
        d = np.arange(-h, h + 1, dtype=np.float64)
        g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2.0 * self.sigma ** 2))
        return (1.0 - g).astype(np.float32)


def point_ranges(points: np.ndarray, image: RangeImage) -> np.ndarray:
    """(N,) float32 range of every point from the image's projection origin [m] (computed
    in float64)."""
    pts = np.asarray(points, dtype=np.float64)
    return np.linalg.norm(pts - np.asarray(image.origin, dtype=np.float64),
                          axis=1).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _depth_jump_kernel(ranges, cutoff):
    rows, cols = ranges.shape
    out = np.zeros((rows, cols), np.bool_)
    for r in range(rows):
        for c in range(cols):
            own = ranges[r, c]
            if not own > 0:
                continue
            for dr in range(-1, 2):
                rr = r + dr
                if rr < 0 or rr >= rows:
                    continue
                for dc in range(-1, 2):
                    cc = c + dc
                    cc = cc + cols if cc < 0 else (cc - cols if cc >= cols else cc)
                    nr = ranges[rr, cc]
                    if nr > 0 and abs(nr - own) > cutoff:
                        out[r, c] = True
    return out


def depth_jump_pixels(ranges: np.ndarray, cutoff_m: float) -> np.ndarray:
    """(H, W) bool: the pixel has a return and one of its 8 neighbours with a return differs
    from it in range by more than ``cutoff_m`` [m] (columns wrap at the 360° seam).

    Args:
        ranges: (H, W) the range image's ``range`` [m] (0: no return).
    """
    ranges = np.ascontiguousarray(ranges, dtype=np.float32)
    if ranges.ndim != 2:
        raise ValueError(f"ranges must be (H, W), got {ranges.shape}")
    return _depth_jump_kernel(ranges, np.float32(cutoff_m))


def depth_jump_pixels_reference(ranges: np.ndarray, cutoff_m: float) -> np.ndarray:
    """:func:`depth_jump_pixels` with shifted copies of the image (numpy), for tests."""
    r = np.asarray(ranges, dtype=np.float32)
    cutoff = np.float32(cutoff_m)
    out = np.zeros(r.shape, bool)
    padded = np.pad(r, ((1, 1), (0, 0)))  # rows do not wrap: pad with "no return"
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            shifted = np.roll(padded, (-dr, -dc), axis=(0, 1))[1:-1]
            out |= (shifted > 0) & (np.abs(shifted - r) > cutoff)
    return out & (r > 0)


@numba.njit(cache=True, nogil=True)
def _knn_kernel(values, ranges, point_pixel, pixel_point, search, points, origin, weights,
                k, cutoff, fill):
    """float32 arithmetic (the reference repeats it): the image's ranges are float32; a
    point's own range is computed in float64 and rounded to float32."""
    rows, cols = values.shape
    size = weights.shape[0]
    half = size // 2
    value_flat = values.reshape(-1)
    range_flat = ranges.reshape(-1)
    weight_flat = weights.reshape(-1)
    n = point_pixel.shape[0]
    out = np.empty(n, np.float32)
    best_d = np.empty(k, np.float32)
    best_v = np.empty(k, np.float32)
    col = np.empty(size, np.int64)
    for i in range(n):
        pix = point_pixel[i]
        if pix < 0:
            out[i] = fill
            continue
        if pixel_point[pix] == i and not search[pix]:
            out[i] = value_flat[pix]  # its pixel's own point, away from depth jumps
            continue
        r0 = pix // cols
        c0 = pix - r0 * cols
        for j in range(size):  # the window's columns, the 360° seam wrapping
            c = c0 + j - half
            col[j] = c + cols if c < 0 else (c - cols if c >= cols else c)
        dx = points[i, 0] - origin[0]
        dy = points[i, 1] - origin[1]
        dz = points[i, 2] - origin[2]
        rho = np.float32(math.sqrt(dx * dx + dy * dy + dz * dz))
        found = 0
        worst = np.float32(np.inf)
        for a in range(max(0, half - r0), min(size, rows - r0 + half)):
            row_start = (r0 + a - half) * cols
            for b in range(size):
                q = row_start + col[b]
                nr = range_flat[q]
                diff = abs(nr - rho)
                if diff > cutoff or not nr > 0:  # too far in range, or an empty pixel
                    continue
                d = diff * weight_flat[a * size + b]
                if found == k and not d < worst:  # a tie keeps the earlier pixel
                    continue
                v = value_flat[q]
                if v != v:  # NaN: the pixel has no p
                    continue
                if found < k:
                    j = found
                    found += 1
                else:
                    j = k - 1
                while j > 0 and best_d[j - 1] > d:
                    best_d[j] = best_d[j - 1]
                    best_v[j] = best_v[j - 1]
                    j -= 1
                best_d[j] = d
                best_v[j] = v
                if found == k:
                    worst = best_d[k - 1]
        if found == 0:
            out[i] = value_flat[pix]
        else:
            total = 0.0
            for j in range(found):
                total += best_v[j]
            out[i] = total / found
    return out


def _checked(values: np.ndarray, image: RangeImage, points: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """values as float32, the image's point_pixel, points as float32 or float64 (checked
    against the image)."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    if values.shape != image.shape:
        raise ValueError(f"values {values.shape} do not match the image {image.shape}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    point_pixel = np.ascontiguousarray(image.point_pixel, dtype=np.int64)
    if len(point_pixel) != len(points):
        raise ValueError(f"{len(points)} points, but the image was made from "
                         f"{len(point_pixel)}")
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    if not np.isfinite(points).all():  # the projection refuses them too
        raise ValueError(f"points contain {int((~np.isfinite(points)).any(1).sum())} "
                         "non-finite rows")
    return values, point_pixel, np.ascontiguousarray(points)


def knn_back_project(values: np.ndarray, image: RangeImage, points: np.ndarray,
                     settings: KnnBackProjection = KnnBackProjection(),
                     fill: float = 0.0) -> np.ndarray:
    """(N,) float32 value of every point: the mean of its ``k`` nearest pixels in range.

    Args:
        values: (H, W) per-pixel values of ``image`` (p(dynamic); NaN: the pixel has none and
            is nobody's neighbour).
        image: the range image ``points`` were projected into (its ``range``,
            ``point_pixel`` and ``origin``).
        points: (N, 3) the points of ``image``, in its frame [m].
        fill: value of points outside the image.
    """
    values, point_pixel, points = _checked(values, image, points)
    ranges = np.ascontiguousarray(image.range, dtype=np.float32)
    origin = np.asarray(image.origin, dtype=np.float64)
    pixel_point = np.ascontiguousarray(image.pixel_point, dtype=np.int64).reshape(-1)
    if settings.everywhere:
        search = np.ones(values.size, np.bool_)
    else:
        search = depth_jump_pixels(ranges, settings.cutoff_m).reshape(-1)
    return _knn_kernel(values, ranges, point_pixel, pixel_point, search, points, origin,
                       settings.weights(), settings.k, np.float32(settings.cutoff_m),
                       np.float32(fill))


def knn_back_project_reference(values: np.ndarray, image: RangeImage, points: np.ndarray,
                               settings: KnnBackProjection = KnnBackProjection(),
                               fill: float = 0.0) -> np.ndarray:
    """Plain-Python :func:`knn_back_project` (candidates listed, sorted, averaged) for
    tests."""
    values, point_pixel, points = _checked(values, image, points)
    rho = point_ranges(points, image)
    rows, cols = values.shape
    half = settings.window // 2
    weights = settings.weights()
    out = np.empty(len(point_pixel), np.float32)
    cutoff = np.float32(settings.cutoff_m)
    jumps = depth_jump_pixels_reference(image.range, settings.cutoff_m)
    pixel_point = np.asarray(image.pixel_point).reshape(-1)
    for i, pix in enumerate(point_pixel):
        if pix < 0:
            out[i] = fill
            continue
        r0, c0 = divmod(int(pix), cols)
        if not settings.everywhere and pixel_point[pix] == i and not jumps[r0, c0]:
            out[i] = values[r0, c0]
            continue
        candidates = []
        for dr in range(-half, half + 1):
            for dc in range(-half, half + 1):
                r, c = r0 + dr, (c0 + dc) % cols
                if not 0 <= r < rows:
                    continue
                nr, v = image.range[r, c], values[r, c]  # float32 scalars: float32 arithmetic
                diff = abs(np.float32(nr) - rho[i])
                if nr > 0 and np.isfinite(v) and diff <= cutoff:
                    candidates.append((diff * weights[dr + half, dc + half], len(candidates),
                                       float(v)))
        nearest = sorted(candidates)[:settings.k]
        out[i] = np.mean([v for _, _, v in nearest]) if nearest else values[r0, c0]
    return out
