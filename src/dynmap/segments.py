"""Segment-consistent probabilities: one p per object-like segment of a range image.

The network judges each pixel from a small neighbourhood, so it often finds part of a car
(the roof, not the lower body) or takes a patch of a wall for movable. Points of one object
are one object, though: after the network, the scan is cut into segments — the ground
removed, the rest split where neighbouring pixels' depths jump — and every pixel of a
segment gets the segment's mean p. A half-found van becomes a found van; a few movable-looking
pixels on a long wall are outvoted by the wall.

Segmentation is Bogoslavskyi & Stachniss' range-image method ("Fast range image-based
segmentation of sparse 3D laser scans for online operation", IROS 2016): two neighbouring
pixels (left/right, up/down; the 360° seam wraps) belong to one segment when the angle β
between the farther point and the line joining the two points, seen from the nearer, exceeds
``angle_deg``:

    tan β = d₂ sin α / (d₁ − d₂ cos α),   d₁ ≥ d₂ their ranges, α the angle between the beams.

A flat surface seen at any range gives a large β; a depth jump (a car in front of a wall)
gives a small one. Ground pixels — within ``ground_m`` of the scan's own ground estimate
(:class:`~dynmap.model.insert_geometry.GroundGrid`, the ray ground filter the object
insertion uses) — are left out, so objects standing on the road are not joined through it;
they keep their own p, as do pixels without a return. Optionally a segment larger than any
road vehicle (``max_length_m``, ``max_height_m``) is not taken for one object either — a wall,
a row of garage doors, a car joined to a hedge — and its pixels keep their own p too.

Pure: arrays in, arrays out. Coordinates are the range image's (sensor frame, relative to its
projection origin) [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from dynmap.projection import RangeImage, _gather_rows_kernel

__all__ = ["SegmentSmoothing", "ground_pixels", "ground_pixels_reference", "join_test",
           "pixel_segments", "pixel_segments_reference", "segment_extents",
           "segment_extents_reference", "segment_mean", "smooth_probabilities"]


@dataclass(frozen=True)
class SegmentSmoothing:
    """Settings of the segment averaging (module docstring).

    Attributes:
        angle_deg: neighbouring pixels join when their β exceeds this [deg]; smaller joins
            more (Bogoslavskyi & Stachniss use 10°; 5° was chosen on the cross-validated real
            training frames and the synthetic world's held-out street, README).
        ground_m: pixels at most this far above the scan's ground estimate are ground and
            keep their own p [m].
        max_length_m: a segment whose points' axis-aligned bounding box is longer than this
            across in the horizontal plane (its xy diagonal) is not averaged: its pixels keep
            their own p [m]; None: no limit. (A box L × W seen at any heading has an xy
            diagonal of at most L + W.)
        max_height_m: likewise for the segment's vertical extent [m]; None: no limit.
    """

    angle_deg: float = 5.0
    ground_m: float = 0.1
    max_length_m: float | None = None
    max_height_m: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.angle_deg < 90.0:
            raise ValueError(f"segment angle must be in (0, 90) degrees, got {self.angle_deg}")
        if not self.ground_m >= 0.0:
            raise ValueError(f"segment ground margin must be 0 m or more, got {self.ground_m}")
        for name in ("max_length_m", "max_height_m"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"segment {name} must be above 0 m or None, got {value}")


@numba.njit(cache=True, inline="always")
def _joined(ax, ay, az, bx, by, bz, tan_angle):
    da = math.sqrt(ax * ax + ay * ay + az * az)
    db = math.sqrt(bx * bx + by * by + bz * bz)
    if da <= 0.0 or db <= 0.0:
        return False
    cos_a = (ax * bx + ay * by + az * bz) / (da * db)
    cos_a = min(1.0, max(-1.0, cos_a))
    sin_a = math.sqrt(1.0 - cos_a * cos_a)
    d1, d2 = max(da, db), min(da, db)
    return d2 * sin_a > tan_angle * (d1 - d2 * cos_a)


@numba.njit(cache=True, nogil=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving keeps the trees flat
        i = parent[i]
    return i


@numba.njit(cache=True, nogil=True)
def _segments_kernel(xyz, node, tan_angle, wrap):
    h, w = node.shape
    labels = np.full((h, w), -1, dtype=np.int64)
    for r in range(h):
        for c in range(w):
            if node[r, c] and not (math.isfinite(xyz[r, c, 0]) and math.isfinite(xyz[r, c, 1])
                                   and math.isfinite(xyz[r, c, 2])):
                return labels, False
    parent = np.arange(h * w)
    for r in range(h):
        for c in range(w):
            if not node[r, c]:
                continue
            a = r * w + c
            for dr, dc in ((0, 1), (1, 0)):
                rr, cc = r + dr, c + dc
                if cc == w:
                    if not wrap:
                        continue
                    cc = 0
                if rr == h or not node[rr, cc]:
                    continue
                if _joined(np.float64(xyz[r, c, 0]), np.float64(xyz[r, c, 1]),
                           np.float64(xyz[r, c, 2]), np.float64(xyz[rr, cc, 0]),
                           np.float64(xyz[rr, cc, 1]), np.float64(xyz[rr, cc, 2]), tan_angle):
                    ra, rb = _find(parent, a), _find(parent, rr * w + cc)
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
    index = np.full(h * w, -1, dtype=np.int64)
    n = 0
    for r in range(h):
        for c in range(w):
            if node[r, c]:
                root = _find(parent, r * w + c)
                if index[root] < 0:
                    index[root] = n
                    n += 1
                labels[r, c] = index[root]
    return labels, True


def join_test(a: np.ndarray, b: np.ndarray, angle_deg: float) -> bool:
    """Whether two points (3,) [m, relative to the sensor] in neighbouring pixels are one
    segment: β > ``angle_deg`` (module docstring)."""
    return bool(_joined(*map(float, a), *map(float, b), math.tan(math.radians(angle_deg))))


NON_FINITE = "non-finite coordinates in pixels to segment"


def _check_image(xyz: np.ndarray, node: np.ndarray, dtype=np.bool_,
                 what: str = "an (H, W) mask") -> tuple[np.ndarray, np.ndarray]:
    """``xyz`` as contiguous float32/float64 (H, W, 3) and ``node`` as contiguous ``dtype``
    (H, W) (``what`` names it in the error)."""
    xyz = np.asarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    xyz = np.ascontiguousarray(xyz)  # float32 as it comes: the kernel computes in float64
    node = np.ascontiguousarray(node, dtype=dtype)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[:2] != node.shape:
        raise ValueError(f"need (H, W, 3) points and {what}, got {xyz.shape} and "
                         f"{node.shape}")
    return xyz, node


def pixel_segments(xyz: np.ndarray, node: np.ndarray, angle_deg: float,
                   wrap: bool = True) -> np.ndarray:
    """Segments of a range image.

    Args:
        xyz: (H, W, 3) float coordinates of each pixel's point [m, relative to the sensor].
        node: (H, W) bool, pixels to segment (others get −1 and join nothing).
        angle_deg: the join angle (module docstring).
        wrap: the last column neighbours the first (a 360° image).

    Returns:
        (H, W) int64 segment index, 0, 1, … numbered in row-major order of each segment's
        first pixel; −1 outside ``node``.
    """
    xyz, node = _check_image(xyz, node)
    labels, finite = _segments_kernel(xyz, node, math.tan(math.radians(angle_deg)), bool(wrap))
    if not finite:
        raise ValueError(NON_FINITE)
    return labels


def pixel_segments_reference(xyz: np.ndarray, node: np.ndarray, angle_deg: float,
                             wrap: bool = True) -> np.ndarray:
    """:func:`pixel_segments` by breadth-first search, with β from ``atan2`` (for tests)."""
    xyz, node = _check_image(xyz, node)
    if not np.isfinite(xyz[node]).all():
        raise ValueError(NON_FINITE)
    xyz = xyz.astype(np.float64)
    h, w = node.shape
    labels = np.full((h, w), -1, dtype=np.int64)

    def beta_deg(p, q):
        dp, dq = np.linalg.norm(p), np.linalg.norm(q)
        alpha = math.acos(min(1.0, max(-1.0, float(p @ q) / (dp * dq))))
        d1, d2 = max(dp, dq), min(dp, dq)
        return math.degrees(math.atan2(d2 * math.sin(alpha), d1 - d2 * math.cos(alpha)))

    def neighbours(r, c):
        for rr, cc in ((r, c + 1), (r, c - 1), (r + 1, c), (r - 1, c)):
            if not 0 <= rr < h:
                continue
            if not 0 <= cc < w:
                if not wrap:
                    continue
                cc %= w
            if (rr, cc) != (r, c):
                yield rr, cc

    n = 0
    for r in range(h):
        for c in range(w):
            if not node[r, c] or labels[r, c] >= 0:
                continue
            labels[r, c] = n
            queue = [(r, c)]
            while queue:
                pr, pc = queue.pop()
                for qr, qc in neighbours(pr, pc):
                    if (node[qr, qc] and labels[qr, qc] < 0
                            and beta_deg(xyz[pr, pc], xyz[qr, qc]) > angle_deg):
                        labels[qr, qc] = n
                        queue.append((qr, qc))
            n += 1
    return labels


def ground_pixels(image: RangeImage, mount_height: float, ground_m: float) -> np.ndarray:
    """(H, W) bool: pixels with a point at most ``ground_m`` above the scan's ground
    estimate (:class:`~dynmap.model.insert_geometry.GroundGrid` of the image's points, the
    sensor ``mount_height`` [m] above the ground); False where the ground is unknown."""
    from dynmap.model.insert_geometry import GroundGrid

    valid = image.valid
    # the projection's row gather: boolean indexing of the (H, W, 3) image is ten times slower
    pts = _gather_rows_kernel(np.ascontiguousarray(image.xyz, dtype=np.float32).reshape(-1, 3),
                              np.flatnonzero(valid))
    ground = np.zeros(valid.shape, dtype=bool)
    if len(pts) == 0:
        return ground
    cells = np.empty(len(pts), dtype=np.int64)  # each point's grid cell, from the build
    grid = GroundGrid.build(pts, mount_height, cells_out=cells)
    height = np.where(cells >= 0, grid.height.reshape(-1)[np.maximum(cells, 0)], np.nan)
    with np.errstate(invalid="ignore"):
        ground[valid] = np.isfinite(height) & (pts[:, 2] - height <= ground_m)
    return ground


def ground_pixels_reference(image: RangeImage, mount_height: float,
                            ground_m: float) -> np.ndarray:
    """:func:`ground_pixels` with numpy and :meth:`GroundGrid.height_at` (for tests)."""
    from dynmap.model.insert_geometry import GroundGrid

    valid = image.valid
    pts = image.xyz[valid]
    ground = np.zeros(valid.shape, dtype=bool)
    if len(pts) == 0:
        return ground
    height = GroundGrid.build(pts, mount_height).height_at(pts[:, :2])
    with np.errstate(invalid="ignore"):
        ground[valid] = np.isfinite(height) & (pts[:, 2] - height <= ground_m)
    return ground


@numba.njit(cache=True, nogil=True)
def _extents_kernel(xyz, labels, n):
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    h, w = labels.shape
    for r in range(h):
        for c in range(w):
            s = labels[r, c]
            if s < 0:
                continue
            for k in range(3):
                v = np.float64(xyz[r, c, k])
                lo[s, k] = min(lo[s, k], v)
                hi[s, k] = max(hi[s, k], v)
    out = np.empty((n, 2))
    for s in range(n):
        dx, dy = hi[s, 0] - lo[s, 0], hi[s, 1] - lo[s, 1]
        out[s, 0] = math.sqrt(dx * dx + dy * dy)
        out[s, 1] = hi[s, 2] - lo[s, 2]
    return out


def _check_labels(xyz: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    xyz, labels = _check_image(xyz, labels, np.int64, "(H, W) segments")
    n = int(labels.max()) + 1 if labels.size else 0
    if n > 0 and not np.isfinite(xyz[labels >= 0]).all():
        raise ValueError(NON_FINITE)
    return xyz, labels, n


def segment_extents(xyz: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(S, 2) float64 size of each segment 0 … S − 1 (S = ``labels.max() + 1``): the
    horizontal diagonal and the height of its points' axis-aligned bounding box [m].

    Args:
        xyz: (H, W, 3) float coordinates of each pixel's point [m, sensor frame].
        labels: (H, W) int segment index (:func:`pixel_segments`), −1 for none.
    """
    xyz, labels, n = _check_labels(xyz, labels)
    return _extents_kernel(xyz, labels, n)


def segment_extents_reference(xyz: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """:func:`segment_extents` with a numpy min/max per segment (for tests)."""
    xyz, labels, n = _check_labels(xyz, labels)
    out = np.zeros((n, 2))
    for s in range(n):
        pts = xyz[labels == s].astype(np.float64)
        span = pts.max(0) - pts.min(0)
        out[s] = np.hypot(span[0], span[1]), span[2]
    return out


def segment_mean(p: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(H, W) float32: every pixel of a segment (``labels`` ≥ 0) with a finite ``p`` gets the
    mean of the finite p of that segment's pixels; other pixels keep their own (NaN stays
    NaN)."""
    p = np.asarray(p, dtype=np.float32)
    labels = np.asarray(labels)
    if p.shape != labels.shape:
        raise ValueError(f"p {p.shape} and segments {labels.shape} differ in shape")
    out = p.copy()
    use = (labels >= 0) & np.isfinite(p)
    if not use.any():
        return out
    n = int(labels.max()) + 1
    total = np.bincount(labels[use], weights=p[use].astype(np.float64), minlength=n)
    count = np.bincount(labels[use], minlength=n)
    # only pixels with a p of their own take the mean: a pixel without one stays NaN
    out[use] = (total / np.maximum(count, 1))[labels[use]].astype(np.float32)
    return out


def smooth_probabilities(p_image: np.ndarray, image: RangeImage, mount_height: float,
                         settings: SegmentSmoothing = SegmentSmoothing()) -> np.ndarray:
    """(H, W) float32 p(dynamic) of a full range image, averaged over its segments.

    Args:
        p_image: (H, W) the network's p for ``image`` (NaN where unknown, e.g. outside the
            camera window: such pixels are segmented but do not vote and stay NaN).
        image: the scan's range image (its ``xyz`` and ``valid``).
        mount_height: the sensor's height above the ground [m].
    """
    if p_image.shape != image.shape:
        raise ValueError(f"p {p_image.shape} does not match the image {image.shape}")
    node = image.valid & ~ground_pixels(image, mount_height, settings.ground_m)
    labels = pixel_segments(image.xyz, node, settings.angle_deg, wrap=True)
    limits = np.array([np.inf if v is None else v
                       for v in (settings.max_length_m, settings.max_height_m)])
    if np.isfinite(limits).any() and node.any():
        too_big = (segment_extents(image.xyz, labels) > limits).any(axis=1)
        # larger than any road vehicle: not one movable object, so no common p
        labels = np.where((labels >= 0) & too_big[np.maximum(labels, 0)], -1, labels)
    return segment_mean(p_image, labels)
