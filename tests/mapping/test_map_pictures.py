"""Top-view pictures: the raster is right and the PNGs are written."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.evaluation.map_metrics import ground_truth_cells
from dynmap.mapping.grid import CountingGrid, MapConfig
from dynmap.viz.maps import (
    data_bounds,
    plot_dynamic_removal,
    plot_mean_probability_top_view,
    plot_static_map_top_view,
    top_view_raster,
)


def test_top_view_raster_max_and_mean():
    keys = np.array([[0, 0, 0], [0, 0, 5], [2, 1, 0], [2, 1, 1]])
    vals = np.array([0.6, 0.9, 0.2, 0.4])
    img, extent = top_view_raster(keys, vals, 0.5, "max")
    # Pixel of column (x=0, y=0) and (x=2, y=1); margin of 4 cells around the keys.
    assert img[4, 4] == 0.9 and img[5, 6] == 0.4
    assert np.isnan(img).sum() == img.size - 2
    assert extent == (-2.0, 3.5, -2.0, 3.0)
    img, _ = top_view_raster(keys, vals, 0.5, "mean", weights=[1, 1, 3, 1])
    assert img[4, 4] == pytest.approx(0.75) and img[5, 6] == pytest.approx(0.25)
    big, _ = top_view_raster(np.array([[0, 0, 0], [999, 0, 0]]), np.ones(2), 0.5,
                             max_pixels=100)
    assert max(big.shape) <= 101
    # "top": the value of the highest cell of the column, whatever the order of the cells
    for order in ([0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2]):
        img, _ = top_view_raster(keys[order], vals[order], 0.5, "top")
        assert img[4, 4] == 0.9 and img[5, 6] == 0.4
    low_top = np.array([0.9, 0.1, 0.2, 0.4])  # the highest cell of column (0, 0) has 0.1
    img, _ = top_view_raster(keys, low_top, 0.5, "top")
    assert img[4, 4] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="reduce"):
        top_view_raster(keys, vals, 0.5, "median")


def test_mean_probability_picture_shows_the_highest_occupied_cell(tmp_path):
    """A car's roof (p = 1) over the ground beside it (p = 0): the column is the roof's,
    not an average; cells without end points are not occupied and do not count."""
    from dynmap.viz import maps

    seen = {}
    real = maps.top_view_raster

    def spy(keys, values, voxel_size, reduce="max", **kw):
        where = kw.get("where")
        seen["reduce"], seen["n"] = reduce, len(keys) if where is None else int(where.sum())
        return real(keys, values, voxel_size, reduce, **kw)

    keys = np.array([[0, 0, 0], [0, 0, 6], [0, 0, 9], [3, 0, 0]])
    mean_p = np.array([0.0, 1.0, np.nan, 0.0])
    counts = np.array([30, 10, 0, 5])
    import unittest.mock as mock

    with mock.patch.object(maps, "top_view_raster", spy):
        fig = plot_mean_probability_top_view(keys, mean_p, 0.5, counts)
    assert seen == {"reduce": "top", "n": 3}  # the unoccupied cell is left out
    img = fig.axes[0].images[0].get_array()
    assert np.nanmax(img) == 1.0 and np.nanmin(img) == 0.0


def test_pictures_are_cropped_to_the_data():
    rng = np.random.default_rng(1)
    scene = rng.integers(-160, 320, (20000, 3))  # cells of -40..80 m at 0.25 m
    far = np.array([[-400, 0, 0], [400, 380, 0]])  # two isolated far returns (±100 m)
    lo_x, hi_x, lo_y, hi_y = data_bounds([scene, far], 0.25, margin=3.0)
    assert -44 < lo_x < -39 and 79 < hi_x < 84 and -44 < lo_y < -39 and 79 < hi_y < 84
    assert data_bounds([np.zeros((0, 3))], 0.25) is None


def test_text_is_readable_in_the_report(tmp_path):
    """Every text of the written PNGs shows at 9 pt or more in report.html."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    from dynmap.viz.style import MIN_POINTS, displayed_points, save_readable

    for width, tight in ((20.0, False), (6.0, False), (14.0, True)):
        fig, ax = plt.subplots(figsize=(width, 4))
        ax.plot([0, 1], [0, 1])
        ax.set_title("a title", fontsize=6)
        ax.legend(["a line"], fontsize=5)
        ax.set_xlabel("x [m]", fontsize=4)
        texts = [t for t in fig.findobj(matplotlib.text.Text) if t.get_text().strip()]
        save_readable(fig, tmp_path / "f.png", dpi=100, tight=tight)
        png_width = mpimg.imread(tmp_path / "f.png").shape[1]
        smallest = min(displayed_points(t.get_fontsize(), 100, png_width) for t in texts)
        assert smallest >= MIN_POINTS - 1e-6, (width, tight, smallest)


def test_pictures_are_written(tmp_path):
    rng = np.random.default_rng(0)
    cfg = MapConfig(voxel_size=0.5, max_range=20.0, track_probability=True)
    g = CountingGrid(cfg)
    pts = rng.uniform(-8, 8, (400, 3))
    p = (pts[:, 0] > 3).astype(np.float32) * 0.9
    g.insert_world(pts, [0.0, 0.0, 0.0], p)
    plot_static_map_top_view(g.static_cells(), 0.5, tmp_path / "top.png", z_range=(-5, 5))
    c = g.to_cells()
    e = c.end_count > 0
    plot_mean_probability_top_view(c.keys[e], c.mean_probability[e], 0.5, c.end_count[e],
                                   path=tmp_path / "meanp.png")
    labels = (pts[:, 0] > 3).astype(np.uint8)
    gt = ground_truth_cells(pts, labels, 0.5)
    plot_dynamic_removal(gt, {"with p": g.static_cells().keys,
                              "nothing": np.zeros((0, 3), np.int64),
                              "everything": np.vstack([gt.dynamic, gt.static])},
                         tmp_path / "fig5.png", bounds=(-10, 10, -10, 10))
    import matplotlib.image as mpimg

    for name in ("top.png", "meanp.png", "fig5.png"):
        img = mpimg.imread(tmp_path / name)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_fig1_no_data_has_its_own_colour(tmp_path):
    """Pixels without a return are light grey, never the colour of p = 0 (or of range 0)."""
    from matplotlib.colors import to_rgba

    from dynmap.viz import range_image
    from dynmap.viz.evaluation import NO_DATA

    rng = np.full((8, 32), 10.0)
    prob = np.zeros((8, 32))
    valid = np.ones((8, 32), bool)
    valid[2:5, 10:20] = False
    plt, fig, axes = range_image._figure(32, 8, panels=2)
    range_image._show(axes[0], rng, valid, "range", fig)
    range_image._show(axes[1], prob, valid, "probability", fig, vmin=0.0, vmax=1.0)
    for ax in axes:
        im = ax.images[0]
        rgba = im.to_rgba(im.get_array())
        assert np.allclose(rgba[3, 15], to_rgba(NO_DATA))  # no data
        assert not np.allclose(rgba[0, 0], to_rgba(NO_DATA))  # p = 0 / a return
    plt.close(fig)
    range_image.save_range_and_probability_png(tmp_path / "f1.png", rng, prob, valid)
    assert (tmp_path / "f1.png").stat().st_size > 1000


def test_bounds_and_selection_match_their_definitions():
    """data_bounds and the cell selection work a coordinate at a time (no copies of a long
    run's maps); the same values as the plain definitions, for int32 and int64 cells."""
    from dynmap.viz.maps import _Raster, _select

    rng = np.random.default_rng(3)
    parts = [rng.integers(-500, 500, (n, 3)) for n in (700, 1, 300)]
    v = 0.25
    xy = (np.concatenate(parts)[:, :2] + 0.5) * v
    lo, hi = np.quantile(xy, 0.002, axis=0) - 3.0, np.quantile(xy, 0.998, axis=0) + 3.0
    for dtype in (np.int64, np.int32):
        keys = [p.astype(dtype) for p in parts]
        assert data_bounds(keys, v) == (lo[0], hi[0], lo[1], hi[1])
        bounds, z = (-20.0, 30.0, -50.0, 10.0), (-5.0, 40.0)
        c = (keys[0] + 0.5) * v
        ref = ((c[:, 0] >= bounds[0]) & (c[:, 0] <= bounds[1]) & (c[:, 1] >= bounds[2])
               & (c[:, 1] <= bounds[3]) & (c[:, 2] >= z[0]) & (c[:, 2] <= z[1]))
        assert np.array_equal(_select(keys[0], v, z, bounds), ref)
        assert _select(keys[0], v, None).all()
        r = _Raster(keys, v, 2000)
        assert r.lo.tolist() == (np.concatenate(parts)[:, :2].min(axis=0) - 4).tolist()
    assert data_bounds([np.zeros((0, 3), int)], v) is None


def _raster_reference(keys, values, voxel_size, reduce, weights=None, max_pixels=2000):
    """The plain numpy projection top_view_raster's kernel replaces (on the selected cells)."""
    k = np.asarray(keys, dtype=np.int64)
    val = np.asarray(values, dtype=np.float64)
    lo = k[:, :2].min(axis=0) - 4 if len(k) else np.array([-4, -4])
    hi = k[:, :2].max(axis=0) + 5 if len(k) else np.array([5, 5])
    step = max(1, int(np.ceil((hi - lo).max() / max_pixels)))
    shape = (int(np.ceil((hi[1] - lo[1]) / step)), int(np.ceil((hi[0] - lo[0]) / step)))
    idx = ((k[:, 1] - lo[1]) // step) * shape[1] + (k[:, 0] - lo[0]) // step
    img = np.full(shape[0] * shape[1], np.nan)
    ok = np.isfinite(val)
    if reduce == "max":
        tmp = np.full(img.shape, -np.inf)
        np.maximum.at(tmp, idx[ok], val[ok])
        img = np.where(np.isfinite(tmp), tmp, np.nan)
    elif reduce == "top":
        pix, z, v = idx[ok], k[ok, 2], val[ok]
        order = np.lexsort((z, pix))
        pix, v = pix[order], v[order]
        last = np.r_[pix[1:] != pix[:-1], True] if len(pix) else np.zeros(0, bool)
        img[pix[last]] = v[last]
    else:
        w = np.ones(len(k)) if weights is None else np.asarray(weights, dtype=np.float64)
        ok &= w > 0
        num = np.bincount(idx[ok], weights=val[ok] * w[ok], minlength=img.size)
        den = np.bincount(idx[ok], weights=w[ok], minlength=img.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            img = np.where(den > 0, num / den, np.nan)
    return img.reshape(shape)


@pytest.mark.parametrize("seed", range(6))
def test_top_view_raster_kernel_equals_the_numpy_projection(seed):
    """The one-pass kernel against the plain numpy projection on random cells: NaN and
    infinite values, weights of 0 and below, ties in height, int32 keys, a mask, several
    columns per pixel, one cell, none."""
    rng = np.random.default_rng(seed)
    n = [0, 1, 50, 3000, 20000, 5000][seed]
    keys = rng.integers(-300, 300, (n, 3)).astype(np.int32 if seed % 2 else np.int64)
    keys[:, 2] //= 50  # many cells share a height: ties
    values = rng.uniform(-1, 1, n)
    values[rng.random(n) < 0.1] = np.nan
    values[rng.random(n) < 0.05] = np.inf
    weights = rng.uniform(-0.5, 2, n)
    where = rng.random(n) < 0.7
    for reduce in ("max", "mean", "top"):
        for max_pixels in (2000, 37):
            w = weights if reduce == "mean" else None
            got, _ = top_view_raster(keys, values, 0.25, reduce, weights=w,
                                     max_pixels=max_pixels)
            np.testing.assert_array_equal(
                got, _raster_reference(keys, values, 0.25, reduce, w, max_pixels))
            if n:
                got, _ = top_view_raster(keys, values, 0.25, reduce, weights=w,
                                         max_pixels=max_pixels, where=where)
                np.testing.assert_array_equal(got, _raster_reference(
                    keys[where], values[where], 0.25, reduce,
                    None if w is None else w[where], max_pixels))


@pytest.mark.parametrize("key_dtype", [np.int64, np.int32])
def test_dynamic_removal_panels_equal_the_plain_painting(key_dtype):
    """Fig. 5's panels (painted by a kernel through masks, the kept dynamic cells found in
    the sorted map keys) against plain numpy painting of copied selections, in a z slice
    and with ground truth of int32 keys (as long runs draw it); a mask of every cell too."""
    from dynmap.evaluation.map_metrics import CellLabelCounts

    rng = np.random.default_rng(5)
    pts = rng.uniform(-30, 30, (6000, 3))
    labels = (rng.random(6000) < 0.2).astype(np.uint8)
    counts = CellLabelCounts(0.5)
    counts.add(pts, labels)
    gt = counts.ground_truth(key_dtype=key_dtype)
    ref64 = counts.ground_truth()
    for a, b in ((gt.dynamic, ref64.dynamic), (gt.static, ref64.static)):
        assert a.dtype == key_dtype and np.array_equal(a, b)
    in_map = gt.dynamic[rng.random(len(gt.dynamic)) < 0.3]
    static = np.vstack([gt.static[rng.random(len(gt.static)) < 0.8], in_map,
                        rng.integers(-60, 60, (500, 3))]).astype(np.int64)
    for z_range in (None, (-10.0, 5.0)):
        fig = plot_dynamic_removal(gt, {"map": static}, z_range=z_range, max_pixels=300)
        got = [im.get_array() for ax in fig.axes for im in ax.images]
        v = 0.5
        bounds = data_bounds([ref64.dynamic, ref64.static], v)

        def sel(k, v=v, bounds=bounds, z_range=z_range):
            c = (k + 0.5) * v
            ok = (c[:, 0] >= bounds[0]) & (c[:, 0] <= bounds[1]) & (c[:, 1] >= bounds[2]) \
                & (c[:, 1] <= bounds[3])
            if z_range is not None:
                ok &= (c[:, 2] >= z_range[0]) & (c[:, 2] <= z_range[1])
            return k[ok]

        dyn, sta, m = sel(ref64.dynamic), sel(ref64.static), sel(static)
        allk = np.vstack([dyn, sta, m])
        lo = allk[:, :2].min(axis=0) - 4
        hi = allk[:, :2].max(axis=0) + 5
        step = max(1, int(np.ceil((hi - lo).max() / 300)))
        shape = (int(np.ceil((hi[1] - lo[1]) / step)), int(np.ceil((hi[0] - lo[0]) / step)))

        def paint(code, k, value, lo=lo, step=step, shape=shape):
            idx = ((k[:, 1] - lo[1]) // step) * shape[1] + (k[:, 0] - lo[0]) // step
            np.maximum.at(code, idx, value)

        truth = np.zeros(shape[0] * shape[1], np.int64)
        paint(truth, sta, 1)
        paint(truth, dyn, 2)
        panel = np.zeros_like(truth)
        paint(panel, m, 1)
        kept = (dyn[:, None, :] == m[None, :, :]).all(axis=2).any(axis=1)
        assert 0 < kept.sum() < len(dyn)
        paint(panel, dyn[~kept], 2)
        paint(panel, dyn[kept], 3)
        for g, want in zip(got, (truth, panel), strict=True):
            np.testing.assert_array_equal(np.asarray(g), want.reshape(shape))
        assert f"{100.0 * (~kept).sum() / len(dyn):.2f} %" in fig.axes[1].get_title("left")
        import matplotlib.pyplot as plt

        plt.close(fig)
