"""Pictures of an evaluation (matplotlib, Agg): the paper's Fig. 1 for a real frame, the
reliability diagram of the predicted probabilities, and the IoU against the decision threshold.

Colours: p(dynamic) uses one sequential map everywhere (``plasma``: 0 dark blue → 1 yellow);
the ground truth uses the same map's two ends (static = p 0, dynamic = p 1), so prediction and
truth compare at a glance; pixels without a return ("no data") are light grey and ignored
labels teal, both outside the map's colours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

P_CMAP = "plasma"
NO_DATA = "#d4d4d4"
IGNORED = "#2a9d8f"
FONT = 11


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _p_cmap():
    import matplotlib

    return matplotlib.colormaps[P_CMAP].with_extremes(bad=NO_DATA)


def truth_rgb(truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) labels 0/1/2 and validity → (H, W, 3) float RGB in the module's colours."""
    from matplotlib.colors import to_rgb

    cmap = _p_cmap()
    lut = np.array([cmap(0.0)[:3], cmap(1.0)[:3], to_rgb(IGNORED)])
    out = lut[np.clip(np.asarray(truth, dtype=np.int64), 0, 2)]
    out[~np.asarray(valid, dtype=bool)] = to_rgb(NO_DATA)
    return out


def _legend(ax, entries: list[tuple[str, str]]) -> None:
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(facecolor=c, edgecolor="0.3", label=t) for t, c in entries],
              loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=FONT - 1, frameon=False,
              borderaxespad=0.0)


def _range_axes(ax, title: str) -> None:
    ax.set_title(title, fontsize=FONT + 1, loc="left")
    ax.set_ylabel("beam", fontsize=FONT)
    ax.tick_params(labelsize=FONT - 2)


def save_frame_figure(path: str | Path, title: str, range_m: np.ndarray, valid: np.ndarray,
                      p: np.ndarray, truth: np.ndarray, camera: np.ndarray | None = None,
                      uv: np.ndarray | None = None, point_p: np.ndarray | None = None,
                      point_truth: np.ndarray | None = None) -> None:
    """The paper's Fig. 1 for one frame, with the ground truth beside the prediction.

    Rows: the camera image with the points' predicted p and with their ground truth (where
    ``camera`` is given), then the range image (blue near → red far), the predicted p per
    pixel and the ground-truth labels per pixel.

    Args:
        range_m: (H, W) float32 range per pixel [m] of the evaluated window.
        valid: (H, W) bool, the pixel holds a point.
        p: (H, W) float p(dynamic) per pixel.
        truth: (H, W) uint8 per-pixel labels 0 / 1 / 2.
        camera: (h, w, 3) or (h, w, 4) float RGB(A) camera image, or None.
        uv: (M, 2) float pixel coordinates of the points seen by the camera.
        point_p: (M,) p(dynamic) of those points (NaN: no prediction).
        point_truth: (M,) labels 0 / 1 / 2 of those points.
    """
    plt = _plt()
    import matplotlib.colors as mcolors

    has_cam = camera is not None and uv is not None
    width = 16.0
    cam_h = width / 2 * camera.shape[0] / camera.shape[1] + 0.5 if has_cam else 0.0
    rows = [cam_h] if has_cam else []
    rows += [1.7, 1.7, 1.7]
    fig = plt.figure(figsize=(width, sum(rows) + 0.6), layout="constrained")
    fig.suptitle(title, fontsize=FONT + 3, x=0.01, ha="left")
    grid = fig.add_gridspec(len(rows), 2, height_ratios=rows)
    cmap = _p_cmap()
    norm = mcolors.Normalize(0.0, 1.0)
    if has_cam:
        order = np.argsort(np.nan_to_num(point_p, nan=-1.0), kind="stable")  # p = 1 on top
        for col, (values, name) in enumerate(((point_p, "predicted p(dynamic)"),
                                              (point_truth, "ground truth"))):
            ax = fig.add_subplot(grid[0, col])
            ax.imshow(camera, interpolation="bilinear")
            v = np.asarray(values, dtype=np.float64)[order]
            colours = np.where(np.isnan(v)[:, None], mcolors.to_rgba_array(NO_DATA),
                               cmap(norm(np.nan_to_num(v))))
            if name == "ground truth":
                colours[v == 2] = mcolors.to_rgba(IGNORED)
            ax.scatter(uv[order, 0], uv[order, 1], c=colours, s=1.5, marker="o",
                       linewidths=0)
            ax.set_xlim(0, camera.shape[1])
            ax.set_ylim(camera.shape[0], 0)
            ax.set_axis_off()
            ax.set_title(f"camera image, points coloured by {name}", fontsize=FONT + 1,
                         loc="left")
        fig.colorbar(plt.cm.ScalarMappable(norm, cmap), ax=fig.axes[-2:], pad=0.01,
                     fraction=0.02, aspect=15).set_label("p(dynamic); truth: 0 static, "
                                                          "1 dynamic", fontsize=FONT - 1)
    r0 = 1 if has_cam else 0
    ax = fig.add_subplot(grid[r0, :])
    rng_cmap = plt.colormaps["jet"].with_extremes(bad=NO_DATA)
    vmax = float(np.percentile(range_m[valid], 99)) if valid.any() else 1.0
    im = ax.imshow(np.ma.masked_where(~valid, range_m), cmap=rng_cmap, vmin=0.0, vmax=vmax,
                   aspect="auto", interpolation="nearest")
    _range_axes(ax, "range image (blue near → red far; grey: no data, no point in the pixel)")
    fig.colorbar(im, ax=ax, pad=0.01, fraction=0.03).set_label("range [m]", fontsize=FONT)
    ax = fig.add_subplot(grid[r0 + 1, :])
    im = ax.imshow(np.ma.masked_where(~valid, p), cmap=cmap, norm=norm, aspect="auto",
                   interpolation="nearest")
    _range_axes(ax, "predicted p(dynamic) per pixel (grey: no data)")
    fig.colorbar(im, ax=ax, pad=0.01, fraction=0.03).set_label("p(dynamic)", fontsize=FONT)
    ax = fig.add_subplot(grid[r0 + 2, :])
    ax.imshow(truth_rgb(truth, valid), aspect="auto", interpolation="nearest")
    _range_axes(ax, "ground truth per pixel")
    ax.set_xlabel("column (azimuth)", fontsize=FONT)
    _legend(ax, [("static", mcolors.to_hex(cmap(0.0))), ("dynamic", mcolors.to_hex(cmap(1.0))),
                 ("ignored", IGNORED), ("no data", NO_DATA)])
    fig.savefig(path, dpi=100)
    plt.close(fig)


def save_reliability_diagram(path: str | Path, edges: np.ndarray, count: np.ndarray,
                             mean_p: np.ndarray, observed: np.ndarray, ece: float | None,
                             title: str = "") -> None:
    """Reliability diagram: observed share of dynamic points against predicted p per bin,
    with the points per bin below (log scale).

    Args:
        edges: (B + 1,) bin edges over p. count: (B,) points per bin.
        mean_p, observed: (B,) per-bin mean p and observed share of dynamic points (NaN or
            None for an empty bin).
        ece: the expected calibration error, for the title.
    """
    plt = _plt()
    edges = np.asarray(edges, dtype=np.float64)
    mean_p = np.array([np.nan if v is None else v for v in mean_p], dtype=np.float64)
    observed = np.array([np.nan if v is None else v for v in observed], dtype=np.float64)
    count = np.asarray(count)
    widths = np.diff(edges)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 7.0), sharex=True,
                                      height_ratios=[3, 1.2], layout="constrained")
    top.plot([0, 1], [0, 1], "--", color="0.5", lw=1.2, label="perfectly calibrated")
    filled = count > 0
    top.bar(edges[:-1][filled], observed[filled], width=widths[filled], align="edge",
            color="#6a8fd0", edgecolor="white", alpha=0.85, label="observed share dynamic")
    top.plot(mean_p[filled], observed[filled], "o-", color="#d1495b", ms=5, lw=1.2,
             label="at the bin's mean p")
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.set_ylabel("observed share of dynamic points", fontsize=FONT)
    top.legend(loc="upper left", fontsize=FONT - 1)
    ece_txt = "–" if ece is None or np.isnan(ece) else f"{ece:.3f}"
    top.set_title(f"{title}\nECE {ece_txt} ({len(count)} bins, {int(count.sum()):,} labelled "
                  "points, count-weighted)".strip(), fontsize=FONT + 1, loc="left")
    top.tick_params(labelsize=FONT - 1)
    bottom.bar(edges[:-1], np.where(filled, count, 0), width=widths, align="edge",
               color="0.45", edgecolor="white")
    if filled.any():
        bottom.set_yscale("log")
    bottom.set_xlabel("predicted p(dynamic)", fontsize=FONT)
    bottom.set_ylabel("points", fontsize=FONT)
    bottom.tick_params(labelsize=FONT - 1)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_threshold_curve(path: str | Path, thresholds: np.ndarray,
                         curves: dict[str, list], used: float,
                         best: tuple[float, float] | None, title: str = "") -> None:
    """The pooled IoU against the decision threshold on p(dynamic).

    Args:
        thresholds: (T,) thresholds in (0, 1). curves: name → (T,) IoU (None or NaN where
            undefined), e.g. ``iou_static``, ``iou_dynamic``, ``iou_mean``.
        used: the threshold of the reported IoU (a vertical line). best: (threshold, IoU)
            of the highest dynamic IoU (a marker; None: none).
    """
    plt = _plt()
    t = np.asarray(thresholds, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(9.5, 4.6), layout="constrained")
    colours = {"iou_static": "#6a8fd0", "iou_dynamic": "#d1495b", "iou_mean": "0.35"}
    for name, values in curves.items():
        v = np.array([np.nan if x is None else x for x in values], dtype=np.float64)
        ax.plot(t, v, lw=1.6, color=colours.get(name), label=name.replace("iou_", "IoU "))
    ax.axvline(used, color="0.5", ls="--", lw=1.0, label=f"threshold used ({used:g})")
    if best is not None:
        ax.plot([best[0]], [best[1]], "o", color="#d1495b", ms=6,
                label=f"best dynamic here ({best[0]:.2f}, optimistic)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("threshold on p(dynamic): dynamic where p > threshold", fontsize=FONT)
    ax.set_ylabel("pooled IoU", fontsize=FONT)
    ax.tick_params(labelsize=FONT - 1)
    # outside the axes: the curves use the whole of [0, 1]
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=FONT - 1, frameon=False)
    ax.set_title(title, fontsize=FONT + 1, loc="left")
    fig.savefig(path, dpi=110)
    plt.close(fig)
