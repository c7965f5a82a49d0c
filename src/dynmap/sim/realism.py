"""Statistics that compare simulated scans with real KITTI HDL-64E scans.

Both kinds of scan are measured the same way, from the points alone: rings are recovered
from the KITTI point order (a new ring starts where the azimuth wraps from just below 0 to
0 or above), columns from the azimuth with the :class:`~dynmap.sensors.SensorModel`
convention, the ground from a robust plane fit (:func:`ground_mask`). No labels are used,
so the statistics of real scans can be used to fit the simulator's sensor model
(:func:`fit_laser_calibration`).

Per-ring and per-range figures are kept as sums and counts (``ring_intensity_sum``,
``ring_counts``, ...), so that averaging scans with :func:`mean_statistics` pools them;
:func:`ring_profile` and :func:`ground_profile` turn them into means.
"""

from __future__ import annotations

import numpy as np

from dynmap.evaluation.objects import MOVABLE_TYPES, kitti_box_objects, semantickitti_type_index

#: Range histogram bin edges [m].
RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 200.0)
#: Ground range bin edges [m] of the ground-intensity-by-range statistic.
GROUND_BINS = tuple(float(x) for x in np.arange(2.0, 62.0, 2.0))
#: Intensity histogram bins per ring: KITTI's 0.01 steps, 0..1.
INTENSITY_BINS = 101
#: Statistics that should agree within a factor (the realism test).
COMPARED = ("points", "fill_ratio", "intensity_mean", "intensity_std") + tuple(
    f"range_{int(a)}_{int(b)}" for a, b in zip(RANGE_BINS[:-1], RANGE_BINS[1:], strict=True))


def rings_from_order(points: np.ndarray, rows: int = 64) -> np.ndarray:
    """(N,) int64 ring index of points stored in KITTI order (ring 0 first).

    A new ring starts where the azimuth steps from the fourth quadrant (just below 0) to 0 or
    above; indices beyond ``rows - 1`` (spurious wraps) are clipped.
    """
    az = np.arctan2(points[:, 1], points[:, 0])
    new = np.zeros(len(points), dtype=bool)
    new[1:] = (az[:-1] < 0) & (az[1:] >= 0) & (az[:-1] > -np.pi / 2)
    return np.minimum(np.cumsum(new), rows - 1)


def columns_from_azimuth(points: np.ndarray, cols: int = 2048) -> np.ndarray:
    """(N,) int64 range-image column, ``floor(0.5 * (1 - az / pi) * cols)``."""
    az = np.arctan2(points[:, 1], points[:, 0])
    return np.clip(np.floor(0.5 * (1.0 - az / np.pi) * cols).astype(np.int64), 0, cols - 1)


def ground_mask(points: np.ndarray, mount_height: float = 1.73, max_range: float = 40.0,
                tol: float = 0.15) -> np.ndarray:
    """(N,) bool: points within ``tol`` [m] of the ground plane, fitted robustly to the low
    points of (N, 3) sensor-frame points [m] (z = ax + by + c by least squares, three times on
    the points that lie ever closer to the last fit: 0.5, 0.3, then ``tol`` m).

    Points beyond ``max_range`` [m] (horizontal) take part in the test but not in the fit.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    rh = np.hypot(p[:, 0], p[:, 1])
    coef = np.array([0.0, 0.0, -mount_height])
    A = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    near = (rh > 2.5) & (rh < max_range)
    for thr in (0.5, 0.3, tol):
        use = near & (np.abs(p[:, 2] - A @ coef) < thr)
        if use.sum() < 50:  # too little ground to fit: keep the last plane
            break
        coef = np.linalg.lstsq(A[use], p[use, 2], rcond=None)[0]
    return np.abs(p[:, 2] - A @ coef) < tol


def scan_statistics(points: np.ndarray, intensity: np.ndarray, rows: int = 64,
                    cols: int = 2048) -> dict[str, float | np.ndarray]:
    """Summary of one scan.

    Returns a dict with ``points`` (count), ``fill_ratio`` (share of the rows x cols image
    pixels that hold at least one point), ``range_A_B`` (share of points with range in
    [A, B) m, for :data:`RANGE_BINS`), ``range_median`` [m], ``intensity_mean``,
    ``intensity_std``, ``intensity_zero`` (share of exact zeros), ``height_median`` (median
    z [m], sensor frame), and as sums and counts (for pooling over scans):

    * ``filled`` (rows, cols): 1 where a pixel holds a point (its mean over scans is the
      coverage that shows the ego vehicle's self-occlusion, :func:`fit_ego_mask`);
    * per ring, (rows,): ``ring_counts`` points, ``ring_elevation_median`` [deg] (where its
      points lie: the laser's elevation), ``ring_intensity_sum``, ``ring_zero_count``
      (intensity exactly 0), ``ring_intensity_hist`` (rows, 101) counts of intensity in
      0.01 steps; ``ground_ring_counts``, ``ground_ring_intensity_sum`` on the ground only;
    * per ground range bin (:data:`GROUND_BINS`, horizontal range), (B,):
      ``ground_range_counts``, ``ground_range_intensity_sum``, ``ground_range_zero_count``.
    """
    points = np.asarray(points, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) != len(intensity):
        raise ValueError(f"points must be (N, 3) with N intensities, got {points.shape} and "
                         f"{intensity.shape}")
    ring = rings_from_order(points, rows)
    col = columns_from_azimuth(points, cols)
    filled = np.zeros(rows * cols, dtype=bool)
    filled[ring * cols + col] = True
    r = np.linalg.norm(points, axis=1)
    hist = np.histogram(r, bins=RANGE_BINS)[0] / max(len(r), 1)
    zero = intensity == 0
    level = np.clip(np.round(intensity * (INTENSITY_BINS - 1)), 0, INTENSITY_BINS - 1)
    ring_hist = np.bincount(ring * INTENSITY_BINS + level.astype(np.int64),
                            minlength=rows * INTENSITY_BINS).reshape(rows, INTENSITY_BINS)
    ground = ground_mask(points)
    edges = np.asarray(GROUND_BINS)
    gbin = np.digitize(np.hypot(points[:, 0], points[:, 1]), edges) - 1
    gin = ground & (gbin >= 0) & (gbin < len(edges) - 1)
    nb = len(edges) - 1

    def per(index: np.ndarray, n: int, weights=None) -> np.ndarray:
        return np.bincount(index, weights=weights, minlength=n).astype(np.float64)[:n]

    out: dict[str, float | np.ndarray] = {
        "points": float(len(points)),
        "fill_ratio": float(filled.mean()),
        "range_median": float(np.median(r)) if len(r) else 0.0,
        "intensity_mean": float(intensity.mean()) if len(r) else 0.0,
        "intensity_std": float(intensity.std()) if len(r) else 0.0,
        "intensity_zero": float(zero.mean()) if len(r) else 0.0,
        "height_median": float(np.median(points[:, 2])) if len(r) else 0.0,
        "filled": filled.reshape(rows, cols).astype(np.float64),
        "ring_counts": per(ring, rows),
        "ring_elevation_median": _ring_medians(
            np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))), ring,
            rows),
        "ring_intensity_sum": per(ring, rows, intensity),
        "ring_zero_count": per(ring[zero], rows),
        "ring_intensity_hist": ring_hist.astype(np.float64),
        "ground_ring_counts": per(ring[ground], rows),
        "ground_ring_intensity_sum": per(ring[ground], rows, intensity[ground]),
        "ground_range_counts": per(gbin[gin], nb),
        "ground_range_intensity_sum": per(gbin[gin], nb, intensity[gin]),
        "ground_range_zero_count": per(gbin[gin & zero], nb),
    }
    for (a, b), h in zip(zip(RANGE_BINS[:-1], RANGE_BINS[1:], strict=True), hist, strict=True):
        out[f"range_{int(a)}_{int(b)}"] = float(h)
    return out


def _ring_medians(values: np.ndarray, ring: np.ndarray, rows: int) -> np.ndarray:
    """(rows,) median of ``values`` per ring (NaN for an empty ring)."""
    order = np.argsort(ring, kind="stable")
    bounds = np.searchsorted(ring[order], np.arange(rows + 1))
    v = values[order]
    return np.array([np.median(v[a:b]) if b > a else np.nan
                     for a, b in zip(bounds[:-1], bounds[1:], strict=True)])


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.maximum(den, 1e-300), np.nan)


def ring_profile(stats: dict) -> dict[str, np.ndarray]:
    """Per ring (rows,) float64 from (pooled) :func:`scan_statistics`: ``count`` (points per
    scan), ``mean`` intensity, ``zero`` share of intensity 0, ``ground_mean`` intensity of
    the ring's ground points (NaN where a ring has none)."""
    n = np.asarray(stats["ring_counts"], dtype=np.float64)
    return {"count": n, "mean": _ratio(np.asarray(stats["ring_intensity_sum"]), n),
            "zero": _ratio(np.asarray(stats["ring_zero_count"]), n),
            "ground_mean": _ratio(np.asarray(stats["ground_ring_intensity_sum"]),
                                  np.asarray(stats["ground_ring_counts"]))}


def ground_profile(stats: dict) -> dict[str, np.ndarray]:
    """Ground intensity by horizontal range from (pooled) :func:`scan_statistics`: ``range``
    (B,) bin centres [m], ``mean`` intensity, ``zero`` share, ``count`` points per scan."""
    edges = np.asarray(GROUND_BINS)
    n = np.asarray(stats["ground_range_counts"], dtype=np.float64)
    return {"range": 0.5 * (edges[:-1] + edges[1:]), "count": n,
            "mean": _ratio(np.asarray(stats["ground_range_intensity_sum"]), n),
            "zero": _ratio(np.asarray(stats["ground_range_zero_count"]), n)}


def hist_quantile(hist: np.ndarray, q: float) -> np.ndarray:
    """Quantile ``q`` of intensity from (..., 101) histograms in 0.01 steps (linear within a
    bin, so a smooth function of the counts); NaN where a histogram is empty."""
    h = np.asarray(hist, dtype=np.float64)
    c = np.cumsum(h, axis=-1)
    total = c[..., -1:]
    target = q * total
    k = np.argmax(c >= target, axis=-1)[..., None]
    below = np.where(k > 0, np.take_along_axis(c, np.maximum(k - 1, 0), -1), 0.0)
    inbin = np.take_along_axis(h, k, -1)
    frac = np.where(inbin > 0, (target - below) / np.maximum(inbin, 1e-300), 0.5)
    value = (k + frac - 0.5) / (h.shape[-1] - 1)
    return np.where(total > 0, np.clip(value, 0.0, 1.0), np.nan)[..., 0]


def mean_statistics(stats: list[dict]) -> dict[str, float | np.ndarray]:
    """Average of several :func:`scan_statistics` results, key by key."""
    if not stats:
        raise ValueError("no scans to average")
    return {k: np.mean([s[k] for s in stats], axis=0) for k in stats[0]}


def agreement(sim: dict, real: dict, keys=COMPARED) -> dict[str, float]:
    """Ratio max(sim/real, real/sim) per statistic (1 = identical; inf if one side is 0)."""
    out = {}
    for k in keys:
        a, b = float(sim[k]), float(real[k])
        out[k] = 1.0 if a == b else (np.inf if min(a, b) <= 0 else max(a / b, b / a))
    return out


def reference_statistics(per_source: dict[str, list[dict]]) -> dict[str, float | np.ndarray]:
    """The real reference: the mean over sources of each source's mean.

    Each source (KITTI object frames, a SemanticKITTI sequence) counts once, however many
    scans it has: 16 consecutive scans of one street are one place, not 16.
    """
    if not per_source:
        raise ValueError("no real scans")
    return mean_statistics([mean_statistics(v) for v in per_source.values()])


def _block_neighbours(r: int, rows: int, block: int, half: int) -> list[int]:
    lo = (r // block) * block
    hi = min(lo + block, rows)
    return [k for k in range(max(lo, r - half), min(hi, r + half + 1)) if k != r]


def fit_laser_response(ring_hist: np.ndarray, block: int = 32, half: int = 3,
                       quantiles: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95),
                       shrink: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Per-laser intensity response ``reported = gain * x + offset`` from real scans.

    Neighbouring lasers of one block look at almost the same things, so each laser's
    intensity quantiles are compared with those of its ``half`` neighbours on either side
    in the same block (their histograms pooled): ``gain`` and ``offset`` are the least-squares
    line from the neighbours' quantiles to the laser's own, over ``quantiles`` that are not
    censored at 0 (> 0.02), with a ridge penalty ``shrink`` on ``gain - 1`` (a line through a
    few quantiles alone trades gain against offset). Blocks as a whole are left alone (see
    :func:`fit_block_gain`).

    Args:
        ring_hist: (H, 101) pooled intensity histograms per laser (``ring_intensity_hist`` of
            :func:`scan_statistics`).

    Returns:
        gain (H,) float64 and offset (H,) float64 (intensity units).
    """
    h = np.asarray(ring_hist, dtype=np.float64)
    rows = len(h)
    qs = np.asarray(quantiles, dtype=np.float64)
    gain, offset = np.ones(rows), np.zeros(rows)
    for r in range(rows):
        nb = _block_neighbours(r, rows, block, half)
        if not nb or h[r].sum() == 0:
            continue
        own = np.array([hist_quantile(h[r], q) for q in qs])
        ref = np.array([hist_quantile(h[nb].sum(0), q) for q in qs])
        ok = (own > 0.02) & np.isfinite(ref)
        n = int(ok.sum())
        if n < 2:
            continue
        X = np.column_stack([ref[ok], np.ones(n)])
        lhs = X.T @ X + shrink * n * np.diag([1.0, 0.0])
        rhs = X.T @ own[ok] + shrink * n * np.array([1.0, 0.0])
        gain[r], offset[r] = np.linalg.solve(lhs, rhs)
    return gain, offset


def fit_block_gain(stats: dict, gain: np.ndarray, offset: np.ndarray, block: int = 32,
                   width: int = 6) -> float:
    """Intensity ratio of the upper laser block to the lower one, from the ground next to
    the seam: the ``width`` lasers above the seam see the ground at 12-15 m, the ``width``
    below it at 8-11 m, where the real ground's intensity does not depend on range. Each
    laser's mean ground intensity is first mapped back through its own response
    (``(mean - offset) / gain``); the ratio of the two medians is returned."""
    prof = ring_profile(stats)["ground_mean"]
    back = (prof - offset) / gain
    upper = back[block - width:block]
    lower = back[block:block + width]
    if not (np.isfinite(upper).any() and np.isfinite(lower).any()):
        raise ValueError("no ground points next to the block seam")
    return float(np.nanmedian(upper) / np.nanmedian(lower))


def laser_deviation(stats: dict, block: int = 32, half: int = 3) -> np.ndarray:
    """(H,) each laser's mean intensity minus the median of its ``half`` neighbours on either
    side in the same block: the laser-to-laser pattern, without the scene's smooth trend."""
    mean = ring_profile(stats)["mean"]
    rows = len(mean)
    out = np.full(rows, np.nan)
    for r in range(rows):
        nb = _block_neighbours(r, rows, block, half)
        if nb and np.isfinite(mean[nb]).any():
            out[r] = mean[r] - _finite(np.median, mean[nb])
    return out


def _band(prof: dict, key: str, lo: float, hi: float) -> float:
    """Point-weighted mean of a ground profile entry over ranges [lo, hi) m."""
    sel = (prof["range"] >= lo) & (prof["range"] < hi) & (prof["count"] > 0)
    if not sel.any():
        return float("nan")
    return float(np.sum(prof[key][sel] * prof["count"][sel]) / np.sum(prof["count"][sel]))


def derived_statistics(stats: dict, block: int = 32, width: int = 6) -> dict[str, float]:
    """Scalars from (pooled) :func:`scan_statistics` that the pictures of real frames asked
    about: ground intensity (and share of zeros) by range band, the ground's intensity ratio
    across the block seam (``width`` lasers above / below), the spread of the laser-to-laser
    pattern (std of :func:`laser_deviation`), and points per laser next to the seam."""
    g = ground_profile(stats)
    rp = ring_profile(stats)
    gm = rp["ground_mean"]
    dev = laser_deviation(stats, block)
    count = rp["count"]
    return {
        "ground_4_11": _band(g, "mean", 4.0, 11.0),
        "ground_12_20": _band(g, "mean", 12.0, 20.0),
        "ground_20_30": _band(g, "mean", 20.0, 30.0),
        "ground_30_40": _band(g, "mean", 30.0, 40.0),
        "ground_zero_4_20": _band(g, "zero", 4.0, 20.0),
        "ground_zero_20_30": _band(g, "zero", 20.0, 30.0),
        "ground_zero_30_40": _band(g, "zero", 30.0, 40.0),
        "ground_zero_40_60": _band(g, "zero", 40.0, 60.0),
        "seam_ratio": _finite(np.median, gm[max(block - width, 0):block])
        / _finite(np.median, gm[block:block + width]),
        "laser_spread_upper": _finite(np.std, dev[:block]),
        "laser_spread_lower": _finite(np.std, dev[block:]),
        "ring_seam_above": _finite(np.mean, count[max(block - 4, 0):block]),
        "ring_seam_below": _finite(np.mean, count[block:block + 4]),
    }


def _finite(fn, values: np.ndarray) -> float:
    """``fn`` of the finite entries, NaN (without a warning) where there are none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(fn(v)) if len(v) else float("nan")


def fit_ego_mask(coverage: np.ndarray, elevations_deg, first_ring: int = 36,
                 threshold: float = 0.05, min_run: int = 4, slack: int = 2
                 ) -> list[tuple[float, float, float, float]]:
    """The ego vehicle's self-occlusion from the pixel coverage of many real scans.

    A pixel of a laser at or below ``first_ring`` is blocked where fewer than ``threshold``
    of the scans have a point there, in runs of at least ``min_run`` columns (lone empty
    columns are gaps between firings). A run continues into the next laser down where that
    laser has a run with both ends within ``slack`` columns (the block then covers both).

    Args:
        coverage: (H, W) share of scans with a point in each pixel (the mean of
            ``filled`` of :func:`scan_statistics`).
        elevations_deg: (H,) the sensor's beam elevations, top first [deg].

    Returns:
        ``(az_min, az_max, el_max, el_min)`` [deg] per block: beams in that azimuth range
        with elevation in (el_min, el_max) (half-way to the lasers above and below) are
        blocked.
    """
    cov = np.asarray(coverage, dtype=np.float64)
    el = np.asarray(elevations_deg, dtype=np.float64)
    rows, cols = cov.shape
    step = 360.0 / cols
    edge = np.concatenate([[el[0] + 1.0], 0.5 * (el[:-1] + el[1:]), [el[-1] - 1.0]])
    open_runs: list[list[int]] = []  # [c0, c1, top ring, bottom ring]
    done: list[list[int]] = []
    for r in range(first_ring, rows):
        idx = np.nonzero(cov[r] < threshold)[0]
        runs = [(int(run[0]), int(run[-1])) for run in np.split(
            idx, np.nonzero(np.diff(idx) > 1)[0] + 1) if len(run) >= min_run] if len(idx) \
            else []
        still = []
        for c0, c1 in runs:
            match = next((b for b in open_runs if abs(b[0] - c0) <= slack
                          and abs(b[1] - c1) <= slack), None)
            if match is None:
                still.append([c0, c1, r, r])
            else:
                open_runs.remove(match)
                still.append([min(match[0], c0), max(match[1], c1), match[2], r])
        done += open_runs
        open_runs = still
    done += open_runs
    # column c spans azimuths 180 - (c + 1) step .. 180 - c step
    return [(round(180.0 - (c1 + 1) * step, 2), round(180.0 - c0 * step, 2),
             round(float(edge[top]), 2), round(float(edge[bottom + 1]), 2))
            for c0, c1, top, bottom in sorted(done, key=lambda b: (b[2], b[0]))]


# ----------------------------------------------------------------------------- movable objects

#: Movable types whose returns are compared: name → the
#: :data:`~dynmap.evaluation.objects.MOVABLE_TYPES` it pools (KITTI object box types and the
#: SemanticKITTI classes of the same things, parked and moving).
OBJECT_TYPES: dict[str, tuple[str, ...]] = {
    "car": ("Car", "car", "moving-car"),
    "pedestrian": ("Pedestrian", "Person_sitting", "person", "moving-person"),
    "cyclist": ("Cyclist", "bicyclist", "moving-bicyclist"),
}
_OBJECT_TYPE_INDICES = {name: [i for i, t in enumerate(MOVABLE_TYPES) if t.name in names]
                        for name, names in OBJECT_TYPES.items()}


def intensity_summary(values: np.ndarray) -> dict[str, float]:
    """Median, 10th and 90th percentile and share of zeros of (N,) intensities in [0, 1]
    (NaN for an empty array; ``count`` = N)."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"count": 0, "median": np.nan, "p10": np.nan, "p90": np.nan, "zero": np.nan}
    p10, med, p90 = np.percentile(v, [10, 50, 90])
    return {"count": len(v), "median": float(med), "p10": float(p10), "p90": float(p90),
            "zero": float(np.mean(v == 0))}


def _by_object_type(type_of_point: np.ndarray, intensity: np.ndarray) -> dict[str, np.ndarray]:
    """Per :data:`OBJECT_TYPES` name, the intensities of the points of its types."""
    return {name: intensity[np.isin(type_of_point, idx)]
            for name, idx in _OBJECT_TYPE_INDICES.items()}


def labelled_object_intensities(labels: np.ndarray, intensity: np.ndarray
                                ) -> dict[str, np.ndarray]:
    """Per :data:`OBJECT_TYPES` name, the intensities of the points whose (N,) SemanticKITTI
    class is one of that type's classes (simulated or SemanticKITTI scans)."""
    return _by_object_type(semantickitti_type_index(labels), intensity)


def boxed_object_intensities(points: np.ndarray, intensity: np.ndarray, objects, calib,
                             min_points: int = 5) -> dict[str, np.ndarray]:
    """Per :data:`OBJECT_TYPES` name, the intensities of the points inside the KITTI object
    boxes of that type (boxes as labelled, not grown, a point in two boxes counted in the
    nearer one: :func:`~dynmap.evaluation.objects.kitti_box_objects`; boxes with fewer than
    ``min_points`` points left out).

    Args:
        points: (N, 3) float32, sensor frame [m]; intensity: (N,) in [0, 1].
        objects: the frame's :class:`~dynmap.io.kitti.ObjectLabel` list; calib: its
            :class:`~dynmap.io.kitti.KittiCalib`.
    """
    owner, box_type = kitti_box_objects(points, objects, calib, grow=0.0)
    inside = owner >= 0
    big = np.bincount(owner[inside], minlength=len(objects)) >= min_points
    type_of_point = np.full(len(points), -1, dtype=np.int64)
    type_of_point[inside] = np.where(big[owner[inside]], box_type[owner[inside]], -1)
    return _by_object_type(type_of_point, intensity)


def frames_object_intensities(frames) -> dict[str, np.ndarray]:
    """:func:`boxed_object_intensities` pooled over box-labelled frames (any iterable of
    :class:`~dynmap.io.frame.Frame` with ``objects`` and ``calib``), per type name."""
    per_frame = [boxed_object_intensities(f.points, f.intensity, f.objects, f.calib)
                 for f in frames]
    return {name: np.concatenate([d[name] for d in per_frame] or [np.zeros(0, np.float32)])
            for name in OBJECT_TYPES}
