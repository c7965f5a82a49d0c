"""Pictures of range images (matplotlib, Agg).

Pixels without a return ("no data") are light grey in every picture, a colour no colour map
here uses, so they cannot be mistaken for p = 0 or for a near, dark or low return; p(dynamic)
uses the same map as the evaluation's pictures (:mod:`dynmap.viz.evaluation`: plasma, 0 dark
blue → 1 yellow).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynmap.viz.evaluation import NO_DATA, P_CMAP

#: colour map and label per modality; range is blue→red near to far as in the paper's Fig. 1.
_STYLE = {
    "range": ("jet", "range [m]"),
    "intensity": ("gray", "intensity (reflectance)"),
    "height": ("viridis", "height z [m]"),
    "rangediff": ("magma", "rangeDiff [m²] (log scale)"),
    "x": ("coolwarm", "x [m]"),
    "y": ("coolwarm", "y [m]"),
    "z": ("coolwarm", "z [m]"),
    "probability": (P_CMAP, "p(dynamic)"),
}


def _figure(width_px: int, rows: int, panels: int = 1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Keep 64×2048 images readable: each image row ~3 screen pixels tall.
    w_in = min(20.0, max(6.0, width_px / 110))
    h_in = panels * max(1.2, rows * 3 / 100 * (w_in / (width_px / 100)) + 0.9)
    fig, axes = plt.subplots(panels, 1, figsize=(w_in, h_in), squeeze=False, layout="constrained")
    return plt, fig, axes[:, 0]


def _show(ax, image: np.ndarray, valid: np.ndarray, name: str, fig, title: str | None = None,
          vmin: float | None = None, vmax: float | None = None) -> None:
    import matplotlib.colors as mcolors

    cmap_name, label = _STYLE.get(name, ("viridis", name))
    import matplotlib

    cmap = matplotlib.colormaps[cmap_name].with_extremes(bad=NO_DATA)
    data = np.ma.masked_where(~valid, image)
    norm = None
    if name == "rangediff":
        pos = image[valid & (image > 0)]
        lo = float(np.percentile(pos, 1)) if pos.size else 1e-4
        hi = float(pos.max()) if pos.size else 1.0
        norm = mcolors.LogNorm(vmin=max(lo, 1e-6), vmax=max(hi, lo * 10))
        data = np.ma.masked_where(~valid | (image <= 0), image)
    elif name == "range" and vmax is None and valid.any():
        vmin, vmax = 0.0, float(np.percentile(image[valid], 99))
    im = ax.imshow(data, cmap=cmap, norm=norm, vmin=None if norm else vmin,
                   vmax=None if norm else vmax, aspect="auto", interpolation="nearest")
    ax.set_title(f"{title or label} (grey: no data)", fontsize=9, loc="left")
    ax.set_ylabel("beam")
    ax.set_xlabel("column (azimuth; centre = forward)")
    fig.colorbar(im, ax=ax, label=label, pad=0.01, fraction=0.03)


def save_channel_png(path: str | Path, image: np.ndarray, valid: np.ndarray, name: str,
                     title: str | None = None) -> None:
    """One modality (H, W) as a PNG; empty pixels light grey."""
    from dynmap.viz.style import save_readable

    plt, fig, axes = _figure(image.shape[1], image.shape[0])
    _show(axes[0], image, valid, name, fig, title)
    save_readable(fig, path, dpi=100)


def save_range_and_probability_png(path: str | Path, rng: np.ndarray, prob: np.ndarray,
                                   valid: np.ndarray, title: str = "") -> None:
    """The paper's Fig. 1: range image above, predicted dynamic probability below; pixels
    without a return light grey in both."""
    from dynmap.viz.style import save_readable

    plt, fig, axes = _figure(rng.shape[1], rng.shape[0], panels=2)
    _show(axes[0], rng, valid, "range", fig, f"{title} range (blue near → red far)".strip())
    _show(axes[1], prob, valid, "probability", fig, "predicted p(dynamic)", vmin=0.0, vmax=1.0)
    save_readable(fig, path, dpi=100)
