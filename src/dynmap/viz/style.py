"""Readable pictures: text that is at least 9 pt where a person sees it.

A PNG in ``report.html`` is shown at most :data:`REPORT_IMAGE_PX` CSS pixels wide (the
report's 1200 px body less its padding and the image border; wider images are scaled down),
at 96 CSS pixels per inch. Text of ``s`` pt in a figure saved at ``dpi`` into a PNG ``W``
pixels wide is then shown at ``s · dpi/96 · min(1, REPORT_IMAGE_PX / W)`` pt.
:func:`save_readable` raises every text of a figure (titles, labels, tick labels, legends,
colour bars) to the size that shows at :data:`MIN_POINTS` before saving it.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["MIN_POINTS", "REPORT_IMAGE_PX", "displayed_points", "save_readable"]

#: widest an image is shown in report.html [CSS px] (body 1200 px, padding 2 × 16, border 2)
REPORT_IMAGE_PX = 1166
#: smallest text size a person should see [pt]
MIN_POINTS = 9.0


def displayed_points(font_pt: float, dpi: float, png_width_px: float) -> float:
    """The size [pt] text of ``font_pt`` is shown at in the report (module docstring)."""
    return font_pt * dpi / 96.0 * min(1.0, REPORT_IMAGE_PX / png_width_px)


def _texts(fig):
    from matplotlib.text import Text

    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def _saved_width_px(fig, dpi: float, tight: bool) -> float:
    if not tight:
        return fig.get_figwidth() * dpi
    import matplotlib

    fig.canvas.draw()
    pad = float(matplotlib.rcParams["savefig.pad_inches"])
    return (fig.get_tightbbox(fig.canvas.get_renderer()).width + 2 * pad) * dpi


def save_readable(fig, path: str | Path, dpi: float, tight: bool = False,
                  min_points: float = MIN_POINTS) -> None:
    """Raise every text of ``fig`` to at least ``min_points`` as shown in the report, then
    save it to ``path`` (PNG, ``dpi``; ``tight``: ``bbox_inches="tight"``) and close it."""
    import matplotlib.pyplot as plt

    for _ in range(4):  # larger text widens a tight picture a little: measure again
        need = min_points / displayed_points(1.0, dpi, _saved_width_px(fig, dpi, tight))
        small = [t for t in _texts(fig) if t.get_fontsize() < need - 1e-6]
        if not small:
            break
        for t in small:
            t.set_fontsize(need * 1.02)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **({"bbox_inches": "tight"} if tight else {}))
    plt.close(fig)
