"""Pictures of a simulated world: a top view with the trajectory and the objects, and the
range image of one scan."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Ellipse, Patch, Polygon  # noqa: E402

from dynmap.classes import SEMANTICKITTI_MOVABLE  # noqa: E402
from dynmap.sim.lidar import PIXEL_BLOCKED, PIXEL_RETURN, SimScan  # noqa: E402
from dynmap.sim.materials import material_id  # noqa: E402
from dynmap.sim.objects import (  # noqa: E402
    BUILDING,
    FENCE,
    POLE,
    SIDEWALK,
    TRAFFIC_SIGN,
    TRUNK,
    VEGETATION,
)
from dynmap.sim.shapes import BOX, CYLINDER, ELLIPSOID, TRIANGLE  # noqa: E402
from dynmap.sim.world import World  # noqa: E402
from dynmap.viz.style import save_readable  # noqa: E402

GROUND_COLOURS = {40: "#8c8c8c", 44: "#a9a9a9", 48: "#d8d2c4", 49: "#9a9a9a", 60: "#ffffff",
                  72: "#cfe3b5"}
STATIC_COLOURS = {BUILDING: "#5b5b66", VEGETATION: "#4f9a3a", TRUNK: "#7a4e2d", POLE: "#111111",
                  TRAFFIC_SIGN: "#e0a000", FENCE: "#6e5a3c", SIDEWALK: "#d8d2c4"}
PLASTER = material_id("plaster")
ROLE_COLOURS = {"parked": "#2166ac", "standing": "#2166ac", "moving": "#d7301f",
                "parks": "#f28e2b", "leaves": "#f28e2b", "stops": "#f28e2b"}


def _corners(cx, cy, hx, hy, c, s) -> np.ndarray:
    u = np.array([c, s]) * hx
    v = np.array([-s, c]) * hy
    ctr = np.array([cx, cy])
    return np.stack([ctr + u + v, ctr - u + v, ctr - u - v, ctr + u - v])


def plot_scene_top_view(world: World, sensor_poses: np.ndarray, times: np.ndarray,
                        path: str | Path, margin: float = 45.0) -> Path:
    """Top view [m] of the scene: ground, static structures, parked (blue) and moving (red;
    orange for objects that park, leave or stop during the recording) objects with their
    paths, and the sensor's trajectory (black). Objects are drawn at the first scan."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    xy = sensor_poses[:, :2, 3]
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    fig, ax = plt.subplots(figsize=(13, 13 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0) + 1.2))
    ax.set_facecolor(GROUND_COLOURS[world.ground_default.sem])
    for p in world.ground:
        c = _corners(p.center[0], p.center[1], p.size[0] / 2, p.size[1] / 2, np.cos(p.yaw),
                     np.sin(p.yaw))
        ax.add_patch(Polygon(c, closed=True, color=GROUND_COLOURS.get(p.sem, "#bbbbbb"),
                             lw=0, zorder=0))
    st = world.static
    order = np.argsort(st.z_bounds()[:, 1], kind="stable")
    for k in order:
        q, sem = st.params[k], int(st.sem[k])
        col = STATIC_COLOURS.get(sem, "#777777")
        if st.kind[k] == BOX:
            if sem == BUILDING and st.material[k] != PLASTER:
                continue  # window bands: drawn as part of the building
            ax.add_patch(Polygon(_corners(q[0], q[1], q[3], q[4], q[6], q[7]), closed=True,
                                 color=col, lw=0, zorder=1 + (sem != SIDEWALK),
                                 alpha=0.85 if sem == VEGETATION else 1.0))
        elif st.kind[k] == CYLINDER:
            ax.add_patch(Ellipse((q[0], q[1]), 2 * max(q[4], 0.15), 2 * max(q[4], 0.15),
                                 color=col, zorder=4))
        elif st.kind[k] == TRIANGLE:
            v = np.array([q[0:2], q[0:2] + q[3:5], q[0:2] + q[6:8]])
            ax.add_patch(Polygon(v, closed=True, color=col, lw=0, zorder=3,
                                 alpha=0.85 if sem == VEGETATION else 1.0))
        elif st.kind[k] == ELLIPSOID:
            ax.add_patch(Ellipse((q[0], q[1]), 2 * q[3], 2 * q[4],
                                 angle=np.degrees(np.arctan2(q[7], q[6])), color=col,
                                 alpha=0.55, lw=0, zorder=3))
    t_all = np.asarray(times, dtype=np.float64)
    for a in world.actors:
        col = ROLE_COLOURS.get(a.role, "#d7301f")
        b = a.box(float(t_all[0]))
        ax.add_patch(Polygon(_corners(b[0], b[1], b[3], b[4], b[6], b[7]), closed=True,
                             facecolor=col, edgecolor="k", lw=0.4, zorder=5))
        if a.role not in ("parked", "standing"):
            x, y, _ = a.motion.pose(t_all)
            ax.plot(x, y, color=col, lw=1.2, zorder=5)
            e = a.box(float(t_all[-1]))
            ax.add_patch(Polygon(_corners(e[0], e[1], e[3], e[4], e[6], e[7]), closed=True,
                                 facecolor="none", edgecolor=col, lw=1.0, ls="--", zorder=5))
    ax.plot(xy[:, 0], xy[:, 1], color="k", lw=2.2, zorder=6)
    ax.plot(*xy[0], marker="o", color="k", ms=8, zorder=7)
    if len(xy) > 1:
        d = xy[min(5, len(xy) - 1)] - xy[0]
        if np.linalg.norm(d) > 1e-6:
            d = 3.0 * d / np.linalg.norm(d)
            ax.annotate("", xy=xy[0] + d, xytext=xy[0], zorder=7,
                        arrowprops=dict(arrowstyle="-|>", color="k", lw=2))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    dur = t_all[-1] - t_all[0] if len(t_all) > 1 else 0.0
    ax.set_title(f"{world.name}: {len(world.actors)} movable objects, {len(t_all)} scans "
                 f"({dur:.1f} s); objects at the first scan, dashed at the last")
    handles = [
        Line2D([], [], color="k", lw=2.2, marker="o", label="sensor trajectory (start o)"),
        Patch(color=ROLE_COLOURS["parked"], label="parked / standing (movable, static)"),
        Patch(color=ROLE_COLOURS["moving"], label="moving (with path)"),
        Patch(color=ROLE_COLOURS["parks"], label="parks / leaves / stops during recording"),
        Patch(color=STATIC_COLOURS[BUILDING], label="building"),
        Patch(color=STATIC_COLOURS[VEGETATION], alpha=0.6, label="vegetation"),
        Patch(color=STATIC_COLOURS[POLE], label="pole / trunk"),
        Patch(color=GROUND_COLOURS[40], label="road"),
        Patch(color=GROUND_COLOURS[44], label="parking"),
        Patch(color=GROUND_COLOURS[48], label="sidewalk (raised)"),
        Patch(color=GROUND_COLOURS[72], label="terrain"),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
    save_readable(fig, path, dpi=110, tight=True)
    return path


def plot_range_image(scan: SimScan, path: str | Path) -> Path:
    """Range image (true per-beam distances, returns only) and label image of one scan:
    static, movable (parked), moving, and beams without return."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    H, W = scan.pixel_state.shape
    rng_img = np.where(scan.pixel_state == PIXEL_RETURN, scan.pixel_range, np.nan)
    lab = scan.pixel_labels
    movable = np.isin(lab, list(SEMANTICKITTI_MOVABLE))
    moving = lab >= 252
    cat = np.full((H, W), 0, dtype=np.int64)  # 0 no return
    cat[scan.pixel_state == PIXEL_RETURN] = 1
    cat[(scan.pixel_state == PIXEL_RETURN) & movable] = 2
    cat[(scan.pixel_state == PIXEL_RETURN) & moving] = 3
    cat[scan.pixel_state == PIXEL_BLOCKED] = 4
    colours = np.array([[1, 1, 1], [0.72, 0.72, 0.72], [0.13, 0.4, 0.67], [0.84, 0.19, 0.12],
                        [0.3, 0.3, 0.3]])
    fig, axes = plt.subplots(2, 1, figsize=(16, 5.2), sharex=True)
    im = axes[0].imshow(rng_img, aspect="auto", cmap="viridis", interpolation="nearest",
                        vmin=0, vmax=min(60.0, float(np.nanmax(rng_img, initial=1.0))))
    axes[0].set_facecolor("white")
    fig.colorbar(im, ax=list(axes), label="range [m]", pad=0.01, fraction=0.03)
    axes[0].set_title(f"scan {scan.index}: {scan.num_points} returns of {H} x {W} beams "
                      "(white: no return)")
    axes[1].imshow(colours[cat], aspect="auto", interpolation="nearest")
    axes[1].set_title("labels")
    axes[1].legend(handles=[Patch(color=colours[i], label=n) for i, n in enumerate(
        ["no return", "static", "movable (parked)", "moving", "blocked by own car"])],
        loc="upper right", fontsize=8, framealpha=0.9)
    ticks = np.linspace(0, W, 9)
    for ax in axes:
        ax.set_ylabel("beam (row)")
    axes[1].set_xticks(ticks - 0.5)
    axes[1].set_xticklabels([f"{180 - 360 * t / W:.0f}°" for t in ticks])
    axes[1].set_xlabel("azimuth (column; 0° = forward, +90° = left)")
    save_readable(fig, path, dpi=100, tight=True)
    return path
