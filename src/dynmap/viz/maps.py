"""Top-view pictures of maps (matplotlib, Agg), as in the paper's Fig. 4 and Fig. 5.

Every picture looks down the z axis of the world frame: x to the right, y up, in metres. A
pixel covers one cell column (or several, when a large map would give an image wider than
``max_pixels``); what a column shows is said per function. Pictures are cropped to where the
data is (:func:`data_bounds`: the few far, isolated cells a 120 m sensor leaves at the edges
would otherwise shrink the scene to a corner) and saved with text readable in the report
(:func:`dynmap.viz.style.save_readable`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numba import njit

from dynmap.evaluation.map_metrics import GroundTruthCells
from dynmap.mapping.cells import in_sorted
from dynmap.mapping.grid import GridCells, pack_keys

__all__ = [
    "data_bounds",
    "plot_dynamic_removal",
    "plot_mean_probability_top_view",
    "plot_static_map_top_view",
    "top_view_raster",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@njit(cache=True, nogil=True)
def _xy_bounds_kernel(keys, where):
    """(min x, min y, max x, max y, cells) of the (M, 3) ``keys`` where ``where`` (an empty
    mask: all of them)."""
    lo_x = lo_y = np.int64(2**62)
    hi_x = hi_y = -np.int64(2**62)
    n = 0
    for i in range(keys.shape[0]):
        if where.shape[0] and not where[i]:
            continue
        x, y = np.int64(keys[i, 0]), np.int64(keys[i, 1])
        lo_x, lo_y, hi_x, hi_y = min(lo_x, x), min(lo_y, y), max(hi_x, x), max(hi_y, y)
        n += 1
    return lo_x, lo_y, hi_x, hi_y, n


@njit(cache=True, nogil=True)
def _raster_kernel(keys, values, weights, where, lo_x, lo_y, step, width, mode, num, den):
    """Reduce the finite ``values`` of (M, 3) ``keys`` (where ``where``; an empty mask: all)
    into flat pixels: mode 0 the largest into ``num`` (starts at -inf); 1 the weighted sum
    into ``num`` and the weights (> 0; empty ``weights``: 1) into ``den``; 2 the value of
    the highest cell into ``num``, its z into ``den`` (starts at -inf; among equal z the
    later cell). One pass, no per-cell temporaries (a long run's maps hold millions)."""
    for i in range(keys.shape[0]):
        if where.shape[0] and not where[i]:
            continue
        v = np.float64(values[i])
        if not np.isfinite(v):
            continue
        pix = ((np.int64(keys[i, 1]) - lo_y) // step) * width \
            + (np.int64(keys[i, 0]) - lo_x) // step
        if mode == 0:
            if v > num[pix]:
                num[pix] = v
        elif mode == 1:
            w = np.float64(weights[i]) if weights.shape[0] else 1.0
            if w > 0:
                num[pix] += v * w
                den[pix] += w
        else:
            z = np.float64(keys[i, 2])
            if z >= den[pix]:
                den[pix] = z
                num[pix] = v


@njit(cache=True, nogil=True)
def _paint_kernel(keys, where, lo_x, lo_y, step, width, value, code):
    """``code[pixel] = max(code[pixel], value)`` for each of (M, 3) ``keys`` where
    ``where`` (an empty mask: all)."""
    for i in range(keys.shape[0]):
        if where.shape[0] and not where[i]:
            continue
        pix = ((np.int64(keys[i, 1]) - lo_y) // step) * width \
            + (np.int64(keys[i, 0]) - lo_x) // step
        if value > code[pix]:
            code[pix] = value


_ALL = np.zeros(0, np.bool_)  # the kernels' "no mask"


class _Raster:
    """Common pixel grid for a set of (x, y) cell indices (each array optionally masked)."""

    def __init__(self, keys_list: list[np.ndarray], voxel_size: float, max_pixels: int,
                 margin_cells: int = 4, masks: list[np.ndarray | None] | None = None) -> None:
        masks = masks or [None] * len(keys_list)
        # per array, in one pass, no copies: a long run's maps are large
        b = [_xy_bounds_kernel(k, _ALL if m is None else m)
             for k, m in zip(keys_list, masks, strict=True) if len(k)]
        b = [x for x in b if x[4]] or [(0, 0, 0, 0, 1)]
        lo = np.array([min(x[0] for x in b), min(x[1] for x in b)], np.int64) - margin_cells
        hi = np.array([max(x[2] for x in b), max(x[3] for x in b)], np.int64) \
            + margin_cells + 1
        span = int((hi - lo).max())
        self.step = max(1, int(np.ceil(span / max_pixels)))  # cells per pixel
        self.lo = lo
        self.shape = (int(np.ceil((hi[1] - lo[1]) / self.step)),
                      int(np.ceil((hi[0] - lo[0]) / self.step)))
        v = voxel_size
        self.extent = (lo[0] * v, (lo[0] + self.shape[1] * self.step) * v,
                       lo[1] * v, (lo[1] + self.shape[0] * self.step) * v)

    def paint(self, code: np.ndarray, keys: np.ndarray, value: int,
              where: np.ndarray | None = None) -> None:
        """``code`` (flat pixels) raised to ``value`` where any of ``keys`` (where
        ``where``) falls."""
        if len(keys):
            _paint_kernel(keys, _ALL if where is None else where, int(self.lo[0]),
                          int(self.lo[1]), self.step, self.shape[1], value, code)


def _int_keys(keys) -> np.ndarray:
    """Cell keys as an integer array, not copied when they are one already (int32 included)."""
    k = np.asarray(keys)
    return k if np.issubdtype(k.dtype, np.integer) else k.astype(np.int64)


def data_bounds(keys_list: list[np.ndarray], voxel_size: float, quantile: float = 0.002,
                margin: float = 3.0, where: np.ndarray | None = None
                ) -> tuple[float, float, float, float] | None:
    """(x_min, x_max, y_min, y_max) [m] holding all but the outermost ``quantile`` of the
    cells on each side (per axis), widened by ``margin`` [m]; None without cells.
    ``where``: (M,) bool, the cells of the one array in ``keys_list`` to count."""
    if where is not None:
        if len(keys_list) != 1:
            raise ValueError("where masks the cells of one array")
        where = np.asarray(where, dtype=bool)
    ks = [np.asarray(k) for k in keys_list if len(k)]
    if not ks or (where is not None and not where.any()):
        return None
    out = []
    for axis in (0, 1):  # one coordinate at a time: a long run's maps are large
        c = (np.concatenate([k[:, axis] if where is None else k[where, axis] for k in ks])
             .astype(np.float64) + 0.5) * voxel_size
        lo, hi = np.quantile(c, [quantile, 1.0 - quantile])
        out += [float(lo - margin), float(hi + margin)]
    return out[0], out[1], out[2], out[3]


def top_view_raster(keys, values, voxel_size: float, reduce: str = "max",
                    weights=None, max_pixels: int = 2000, where=None):
    """Project per-cell values to a top-view image.

    Args:
        keys: (M, 3) integer cells.
        values: (M,) values per cell (non-finite ones are left out).
        voxel_size: cell edge [m].
        reduce: ``"max"`` (largest value in the column), ``"mean"`` (weighted mean) or
            ``"top"`` (the value of the highest cell in the column: what is seen from above).
        weights: (M,) weights for ``"mean"`` (default 1; cells of weight ≤ 0 left out).
        max_pixels: longest image side; larger maps put several cell columns in one pixel.
        where: (M,) bool, the cells to draw (default all): a mask, not a copy of the cells.

    Returns:
        image: (H, W) float64, NaN where no cell; row 0 is the smallest y (use
            ``origin="lower"``).
        extent: (x_min, x_max, y_min, y_max) [m] for ``imshow``.
    """
    k = _int_keys(keys)
    val = np.asarray(values)
    if k.ndim != 2 or k.shape[1] != 3 or val.shape != (len(k),):
        raise ValueError(f"keys (M, 3) and values (M,) expected, got {k.shape}, {val.shape}")
    modes = {"max": 0, "mean": 1, "top": 2}
    if reduce not in modes:
        raise ValueError(f"reduce must be 'max', 'mean' or 'top', got {reduce!r}")
    mask = _ALL if where is None else np.ascontiguousarray(where, dtype=np.bool_)
    if mask.size and mask.shape != (len(k),):
        raise ValueError(f"where must have shape ({len(k)},), got {mask.shape}")
    w = _ALL.astype(np.float64) if weights is None or reduce != "mean" else \
        np.asarray(weights, dtype=np.float64)
    if w.size and w.shape != (len(k),):
        raise ValueError(f"weights must have shape ({len(k)},), got {w.shape}")
    r = _Raster([k], voxel_size, max_pixels, masks=[None if where is None else mask])
    start = 0.0 if reduce == "mean" else -np.inf
    num = np.full(r.shape[0] * r.shape[1], start)
    den = np.full(num.shape, -np.inf if reduce == "top" else 0.0)
    if len(k):
        _raster_kernel(k, val, w, mask, int(r.lo[0]), int(r.lo[1]), r.step, r.shape[1],
                       modes[reduce], num, den)
    if reduce == "mean":
        with np.errstate(invalid="ignore", divide="ignore"):
            img = np.where(den > 0, num / den, np.nan)
    elif reduce == "top":
        img = np.where(np.isfinite(den), num, np.nan)
    else:
        img = np.where(np.isfinite(num), num, np.nan)
    return img.reshape(r.shape), r.extent


def _finish(fig, path: str | Path | None):
    if path is not None:
        from dynmap.viz.style import save_readable

        save_readable(fig, path, dpi=130)  # written and closed (long runs draw many)
    return fig


def _figsize(extent, panels: int = 1, width: float = 9.0) -> tuple[float, float]:
    dx = max(extent[1] - extent[0], 1e-6)
    dy = max(extent[3] - extent[2], 1e-6)
    h = min(9.0, max(2.5, width * 0.85 * dy / dx)) + 0.8
    return width, h * panels


def _select(keys: np.ndarray, voxel_size: float, z_range, bounds=None) -> np.ndarray:
    keep = np.ones(len(keys), dtype=bool)
    limits = [] if bounds is None else [(0, bounds[0], bounds[1]), (1, bounds[2], bounds[3])]
    if z_range is not None:
        limits.append((2, z_range[0], z_range[1]))
    for axis, lo, hi in limits:  # cell centres one coordinate at a time
        c = (keys[:, axis] + 0.5) * voxel_size
        keep &= (c >= lo) & (c <= hi)
    return keep


def plot_static_map_top_view(cells: GridCells, voxel_size: float,
                             path: str | Path | None = None, title: str = "static map",
                             z_range: tuple[float, float] | None = None,
                             max_pixels: int = 2000,
                             bounds: tuple[float, float, float, float] | None = None):
    """Top view of a static map: per column the largest occupancy ratio m = α/(α+β) of its
    cells (the map's own value, not LiDAR reflectance).

    Args:
        cells: the static cells (``CountingGrid.static_cells()``).
        voxel_size: cell edge [m].
        path: PNG to write, or None.
        z_range: only cells whose centre z [m] lies in this range (e.g. to hide canopies).
        bounds: (x_min, x_max, y_min, y_max) [m] to show; default :func:`data_bounds`.

    Returns:
        the matplotlib figure.
    """
    plt = _plt()
    bounds = bounds or data_bounds([cells.keys], voxel_size)
    keep = _select(cells.keys, voxel_size, z_range, bounds)
    img, extent = top_view_raster(cells.keys, cells.reflectance, voxel_size, "max",
                                  max_pixels=max_pixels, where=keep)
    return _raster_figure(plt, img, extent, "viridis", (0.5, 1.0),
                          f"{title}: {int(keep.sum())} cells of {voxel_size} m, largest m "
                          "per column", "occupancy ratio m = α / (α + β)", path,
                          background="white")


def plot_mean_probability_top_view(keys, mean_p, voxel_size: float, counts=None,
                                   path: str | Path | None = None,
                                   title: str = "mean predicted probability per cell, "
                                                "highest occupied cell per column",
                                   z_range: tuple[float, float] | None = None,
                                   max_pixels: int = 2000,
                                   bounds: tuple[float, float, float, float] | None = None):
    """Top view of the mean predicted dynamic probability (paper Fig. 4), drawn from what
    the map holds: per column the highest occupied cell (one that end points fell in), with
    the mean p of its end points, i.e. the surface seen from above (a car's roof, not the
    average of its roof and the ground beside it). Dynamic (p near 1) is blue, static red,
    as in the paper.

    Args:
        keys: (M, 3) cells; mean_p: (M,) the mean p of their end points (NaN: none);
        counts: (M,) their end points (cells without any are not occupied and left out).
        z_range: only cells whose centre z [m] lies in this range (a slice).
        bounds: (x_min, x_max, y_min, y_max) [m] to show; default :func:`data_bounds`.
    """
    plt = _plt()
    k = _int_keys(keys)
    p = np.asarray(mean_p)
    occupied = np.isfinite(p) if counts is None else np.asarray(counts) > 0
    bounds = bounds or data_bounds([k], voxel_size, where=occupied)
    keep = _select(k, voxel_size, z_range, bounds) & occupied
    img, extent = top_view_raster(k, p, voxel_size, "top", max_pixels=max_pixels, where=keep)
    return _raster_figure(plt, img, extent, "coolwarm_r", (0.0, 1.0), title,
                          "mean p(dynamic) of the cell's end points", path)


def _raster_figure(plt, img, extent, cmap: str, limits: tuple[float, float], title: str,
                   label: str, path, background: str | None = None):
    """A top-view raster in metres with its colour bar, written to ``path`` if given."""
    fig, ax = plt.subplots(figsize=_figsize(extent), layout="constrained")
    im = ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=limits[0],
                   vmax=limits[1], interpolation="nearest")
    if background is not None:
        ax.set_facecolor(background)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label=label, shrink=0.8)
    return _finish(fig, path)


def plot_dynamic_removal(gt: GroundTruthCells, static_maps: Mapping[str, np.ndarray],
                         path: str | Path | None = None,
                         z_range: tuple[float, float] | None = None,
                         bounds: tuple[float, float, float, float] | None = None,
                         max_pixels: int = 1600, objective: str | None = None):
    """The paper's Fig. 5: which ground-truth dynamic cells each map removed.

    Panel 1 shows the ground truth (static cells grey, dynamic cells green). One panel per map
    follows: its static cells in grey, ground-truth dynamic cells it removed in green and those
    it kept (its static map contains them) in red. A pixel shows the most important state of
    its column: kept over removed over static.

    Args:
        gt: ground-truth cells (:func:`dynmap.evaluation.map_metrics.ground_truth_cells`).
        static_maps: map name -> (M, 3) integer static cells at ``gt.voxel_size``.
        path: PNG to write, or None.
        z_range: only cells whose centre z [m] lies in this range.
        bounds: (x_min, x_max, y_min, y_max) [m] to show, e.g. around the labelled scans;
            None: :func:`data_bounds` of the ground truth. Panels are laid out in two
            columns from three maps on.
        objective: the objective the ground truth is for (``movable``, ``moving``), named
            in the first panel's title.
    """
    import matplotlib.colors as mcolors
    from matplotlib.patches import Patch

    plt = _plt()
    v = gt.voxel_size
    maps = {name: np.asarray(k).reshape(-1, 3) for name, k in static_maps.items()}
    bounds = bounds or data_bounds([gt.dynamic, gt.static], v)
    # the maps' cells masked, not copied (a long run's static maps hold millions)
    shown = {name: _select(k, v, z_range, bounds) for name, k in maps.items()}
    dyn = gt.dynamic[_select(gt.dynamic, v, z_range, bounds)]
    sta, sta_shown = gt.static, _select(gt.static, v, z_range, bounds)
    r = _Raster([dyn, sta, *maps.values()], v, max_pixels,
                masks=[None, sta_shown, *shown.values()])
    colours = ["white", "#b0b0b0", "#1a9850", "#d73027"]
    cmap = mcolors.ListedColormap(colours)
    norm = mcolors.BoundaryNorm([-0.5, 0.5, 1.5, 2.5, 3.5], cmap.N)
    panels = 1 + len(maps)
    ncols = 1 if panels <= 2 else 2
    nrows = -(-panels // ncols)
    w, h = _figsize(r.extent, 1, width=7.5)
    fig, axes = plt.subplots(nrows, ncols, figsize=(w * ncols, h * nrows), squeeze=False,
                             layout="constrained")
    for ax in axes.ravel()[panels:]:
        ax.set_axis_off()
    packed_dyn = pack_keys(dyn) if len(dyn) else np.zeros(0, np.int64)

    code = np.zeros(r.shape[0] * r.shape[1], dtype=np.int8)
    r.paint(code, sta, 1, where=sta_shown)
    r.paint(code, dyn, 2)
    panels_data = [("ground truth", code, None)]
    for name, keys in maps.items():
        code = np.zeros_like(code)
        r.paint(code, keys, 1, where=shown[name])
        # a shown dynamic cell in the map is a shown map cell: search all, sorted once
        kept = in_sorted(packed_dyn, np.sort(pack_keys(keys))) if len(keys) and len(dyn) \
            else np.zeros(len(dyn), dtype=bool)
        r.paint(code, dyn, 2, where=~kept)
        r.paint(code, dyn, 3, where=kept)
        share = 100.0 * (~kept).sum() / len(dyn) if len(dyn) else float("nan")
        panels_data.append((name, code, share))
    for ax, (name, code, share) in zip(axes.ravel()[:panels], panels_data, strict=True):
        ax.imshow(code.reshape(r.shape), origin="lower", extent=r.extent, cmap=cmap, norm=norm,
                  interpolation="nearest")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if share is None:
            what = f"{objective} objective, " if objective else ""
            ax.set_title(f"ground truth ({what}mixed cells: '{gt.rule}'):\n{len(dyn)} "
                         f"dynamic cells (green), {int(sta_shown.sum())} static (grey)",
                         fontsize=9,
                         loc="left")
            handles = [Patch(color=colours[1], label="static (ground truth)"),
                       Patch(color=colours[2], label="dynamic (ground truth)")]
        else:
            ax.set_title(f"{name}:\n{share:.2f} % of dynamic cells removed", fontsize=9,
                         loc="left")
            handles = [Patch(color=colours[1], label="static map"),
                       Patch(color=colours[2], label="dynamic, removed"),
                       Patch(color=colours[3], label="dynamic, kept in map")]
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    return _finish(fig, path)
