"""Simulated vs real KITTI HDL-64E scans, side by side, in a table and in pictures.

Reads the real scans from ``../shared/data`` relative to the repository root (the KITTI
object training frames ``kitti_object_train``, the KITTI object frames ``kitti_object`` and
SemanticKITTI ``sequences/00``, where present), simulates scans of the ``parking-lot`` and
``street`` scenes, and prints a markdown table of: points per scan, fill ratio of the
64 x 2048 range image, range histogram, intensity mean, spread and share of zeros, per-ring
counts, the ground's intensity (and its share of zeros) by range band, the ground's
intensity ratio across the seam of the two laser blocks, the laser-to-laser spread of the
mean intensity and its correlation with the training scans' pattern, and points per laser
next to the seam; then the intensity of the movable objects (cars, pedestrians, cyclists:
points inside the training frames' boxes against the simulated objects' points). The last
columns are the factor between each simulated figure and the real reference, the mean over
the sources of their means (1.00 = equal; the realism test asks for <= 1.5 on points, fill
ratio, range histogram, intensity mean and spread).

Pictures (``--out``, default ``results/sim_vs_real``): ``ring_intensity.png`` (mean
intensity, share of zeros and points per laser, real vs simulated, and the laser-to-laser
pattern), ``ground_intensity_by_range.png`` (the ground's mean intensity and share of
zeros by range).

``--fit`` prints the per-laser response table of :mod:`dynmap.sim.calibration` and the
ego vehicle's self-occlusion (``KITTI_EGO_MASK`` of :mod:`dynmap.sim.lidar`), fitted on the
training frames only.

    python benchmarks/sim_vs_real.py [--scans 8] [--seed 0] [--out DIR] [--fit]
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from pathlib import Path

import numpy as np

from dynmap.io.kitti import read_bin
from dynmap.sensors import HDL64E
from dynmap.sim.lidar import simulate_scan
from dynmap.sim.realism import (
    COMPARED,
    OBJECT_TYPES,
    agreement,
    derived_statistics,
    fit_block_gain,
    fit_ego_mask,
    fit_laser_response,
    frames_object_intensities,
    ground_profile,
    intensity_summary,
    labelled_object_intensities,
    laser_deviation,
    mean_statistics,
    reference_statistics,
    ring_profile,
    scan_statistics,
)
from dynmap.sim.scenes import build_scene

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DYNMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
#: Real sources; the first is the training set (the only one the sensor model is fitted on).
SOURCES = {"KITTI object train": "kitti_object_train/training/velodyne",
           "KITTI object": "kitti_object/training/velodyne",
           "SemanticKITTI 00": "semantickitti/sequences/00/velodyne"}
FIT_SOURCE = "KITTI object train"
#: Box-labelled training frames whose objects' intensities the simulated objects are held to.
OBJECT_SOURCES = ("kitti_object_train/training", "kitti_object_fovcrop/training")
SCENES = ("parking-lot", "street")


def real_statistics(root: Path = SHARED) -> dict[str, list[dict]]:
    """Per source: the statistics of every real scan found under ``root``."""
    out = {}
    for name, sub in SOURCES.items():
        files = sorted((root / sub).glob("*.bin")) if (root / sub).is_dir() else []
        if files:
            out[name] = [scan_statistics(*read_bin(f)[:2]) for f in files]
    return out


def real_object_intensities(root: Path = SHARED) -> dict[str, np.ndarray]:
    """Intensities inside the training frames' KITTI boxes, per :data:`OBJECT_TYPES` name."""
    from dynmap.io.readers import open_dataset

    readers = [open_dataset(root / sub, "kitti-object") for sub in OBJECT_SOURCES
               if (root / sub / "label_2").is_dir()]
    return frames_object_intensities(r[k] for r in readers for k in range(len(r)))


def sim_statistics(scene: str, scans: int, seed: int = 0, duration: float = 20.0
                   ) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Statistics of ``scans`` scans spread over a ``duration`` s recording of ``scene``,
    and the intensities of their movable objects per :data:`OBJECT_TYPES` name."""
    world = build_scene(scene, seed, duration=duration)
    times = np.linspace(0.0, duration - 0.1, scans)
    stats, objects = [], {name: [] for name in OBJECT_TYPES}
    for t in times:
        s = simulate_scan(world, float(t), index=int(round(t * 10)), seed=seed)
        stats.append(scan_statistics(s.points, s.intensity))
        for name, v in labelled_object_intensities(s.labels, s.intensity).items():
            objects[name].append(v)
    return stats, {k: np.concatenate(v) for k, v in objects.items()}


def object_table(columns: dict[str, dict[str, np.ndarray]]) -> str:
    """Markdown table: the movable objects' intensity (median, 10th / 90th percentile, share
    of zeros, points) per source and type."""
    lines = ["| source | type | points | median | p10 | p90 | = 0 |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for source, per_type in columns.items():
        for name, values in per_type.items():
            s = intensity_summary(values)
            if s["count"]:
                lines.append(f"| {source} | {name} | {s['count']:,} | {s['median']:.2f} | "
                             f"{s['p10']:.2f} | {s['p90']:.2f} | {s['zero']:.2f} |")
    return "\n".join(lines)


ROWS = [("points", "points per scan", "{:,.0f}"), ("fill_ratio", "fill ratio 64x2048", "{:.3f}"),
        ("range_0_5", "range 0-5 m", "{:.3f}"), ("range_5_10", "range 5-10 m", "{:.3f}"),
        ("range_10_20", "range 10-20 m", "{:.3f}"), ("range_20_40", "range 20-40 m", "{:.3f}"),
        ("range_40_200", "range > 40 m", "{:.3f}"),
        ("range_median", "median range [m]", "{:.1f}"),
        ("intensity_mean", "intensity mean", "{:.3f}"),
        ("intensity_std", "intensity std", "{:.3f}"),
        ("intensity_zero", "intensity = 0", "{:.3f}"),
        ("ring_top", "points/ring, top 8", "{:,.0f}"),
        ("ring_mid", "points/ring, 8 middle", "{:,.0f}"),
        ("ring_bottom", "points/ring, bottom 8", "{:,.0f}"),
        ("ring_seam_above", "points/ring, 4 above the seam", "{:,.0f}"),
        ("ring_seam_below", "points/ring, 4 below the seam", "{:,.0f}"),
        ("ground_4_11", "ground intensity 4-11 m (lower block)", "{:.3f}"),
        ("ground_12_20", "ground intensity 12-20 m (upper block)", "{:.3f}"),
        ("seam_ratio", "ground intensity, 6 lasers above / below the seam", "{:.2f}"),
        ("ground_20_30", "ground intensity 20-30 m", "{:.3f}"),
        ("ground_30_40", "ground intensity 30-40 m", "{:.3f}"),
        ("ground_zero_4_20", "ground intensity = 0, 4-20 m", "{:.3f}"),
        ("ground_zero_20_30", "ground intensity = 0, 20-30 m", "{:.3f}"),
        ("ground_zero_30_40", "ground intensity = 0, 30-40 m", "{:.3f}"),
        ("ground_zero_40_60", "ground intensity = 0, 40-60 m", "{:.3f}"),
        ("laser_spread_upper", "laser-to-laser spread of mean intensity, upper block",
         "{:.3f}"),
        ("laser_spread_lower", "laser-to-laser spread of mean intensity, lower block",
         "{:.3f}"),
        ("laser_corr", "laser-to-laser pattern, correlation with the training scans'",
         "{:.2f}")]


def _with_derived(s: dict) -> dict:
    r = s["ring_counts"]
    return {**s, **derived_statistics(s), "ring_top": float(np.mean(r[:8])),
            "ring_mid": float(np.mean(r[28:36])), "ring_bottom": float(np.mean(r[-8:]))}


def markdown_table(columns: dict[str, dict], reference: str) -> str:
    """A markdown table with one column per entry and factors to the ``reference`` column."""
    names = list(columns)
    sims = [n for n in names if n.startswith("sim")]
    head = "| statistic | " + " | ".join(names) + " | " + " | ".join(
        f"factor {n[4:]}" for n in sims) + " |"
    sep = "|" + "---|" * (1 + len(names) + len(sims))
    lines = [head, sep]
    for key, label, fmt in ROWS:
        vals = [fmt.format(float(columns[n][key])) for n in names]
        fac = [f"{agreement(columns[n], columns[reference], [key])[key]:.2f}" for n in sims]
        mark = "" if key in COMPARED else " (info)"
        lines.append(f"| {label}{mark} | " + " | ".join(vals) + " | " + " | ".join(fac) + " |")
    return "\n".join(lines)


def _styles(names: list[str]) -> dict[str, dict]:
    real_colours = ["#000000", "#555555", "#999999"]
    sim_colours = ["#d7301f", "#2166ac", "#1a9850"]
    out, kr, ks = {}, 0, 0
    for n in names:
        if n.startswith("sim"):
            out[n] = {"color": sim_colours[ks % 3], "ls": "-", "lw": 1.6}
            ks += 1
        else:
            out[n] = {"color": real_colours[kr % 3], "ls": "--" if kr else "-", "lw": 1.6}
            kr += 1
    return out


def plot_rings(columns: dict[str, dict], path: Path) -> Path:
    """Per laser: mean intensity, share of zeros, points per scan, and the laser-to-laser
    pattern (each laser's mean minus its neighbours' median), real vs simulated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = _styles(list(columns))
    fig, axes = plt.subplots(4, 1, figsize=(13, 13), sharex=True)
    ring = np.arange(64)
    for name, st in columns.items():
        prof = ring_profile(st)
        axes[0].plot(ring, prof["mean"], marker=".", label=name, **style[name])
        axes[1].plot(ring, laser_deviation(st), marker=".", label=name, **style[name])
        axes[2].plot(ring, prof["zero"], marker=".", label=name, **style[name])
        axes[3].plot(ring, prof["count"], marker=".", label=name, **style[name])
    titles = ["mean intensity per laser (all points)",
              "laser-to-laser pattern: mean minus median of the 3 neighbours either side "
              "(same block)", "share of intensity 0 per laser", "points per laser and scan"]
    for ax, title in zip(axes, titles, strict=True):
        ax.axvline(31.5, color="k", lw=0.8, ls=":")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[1].axhline(0.0, color="k", lw=0.6)
    axes[0].text(31.7, axes[0].get_ylim()[1], " block seam", va="top", fontsize=8)
    axes[0].legend(fontsize=8, ncol=2)
    axes[3].set_xlabel("laser (ring, 0 = top beam; 0-31 upper block, 32-63 lower block)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_ground(columns: dict[str, dict], path: Path) -> Path:
    """Ground intensity and share of zeros by horizontal range, real vs simulated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = _styles(list(columns))
    fig, axes = plt.subplots(3, 1, figsize=(11, 10), sharex=True)
    for name, st in columns.items():
        g = ground_profile(st)
        ok = g["count"] >= 5  # bins with a handful of points per scan say little
        axes[0].plot(g["range"][ok], g["mean"][ok], marker=".", label=name, **style[name])
        axes[1].plot(g["range"][ok], g["zero"][ok], marker=".", label=name, **style[name])
        axes[2].semilogy(g["range"], np.maximum(g["count"], 0.1), marker=".", label=name,
                         **style[name])
    axes[0].set_title("ground: mean intensity by range (zeros included)", fontsize=10)
    axes[1].set_title("ground: share of intensity 0 by range", fontsize=10)
    axes[2].set_title("ground points per scan by range (2 m bins)", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.axvline(11.8, color="k", lw=0.8, ls=":")
    axes[0].text(12.0, axes[0].get_ylim()[1], " upper block hits the ground beyond here",
                 va="top", fontsize=8)
    axes[0].legend(fontsize=8)
    axes[2].set_xlabel("horizontal range [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _fmt(values: np.ndarray) -> str:
    return "\n".join(textwrap.wrap(", ".join(f"{v:.3f}" for v in values), 88,
                                   initial_indent="    ", subsequent_indent="    "))


def print_fit(stats: dict) -> None:
    """The per-laser response fitted on ``stats`` (pooled training scans), as Python."""
    gain, offset = fit_laser_response(stats["ring_intensity_hist"])
    block = fit_block_gain(stats, gain, offset)
    print(f"KITTI_HDL64E_BLOCK_GAIN = {block:.3f}")
    print(f"KITTI_HDL64E_GAIN = (\n{_fmt(gain)})")
    print(f"KITTI_HDL64E_OFFSET = (\n{_fmt(offset)})")
    blocks = fit_ego_mask(stats["filled"], HDL64E.elevations_deg)
    lines = [f"EgoBlock({a:.2f}, {b:.2f}, {e0:.2f}, {e1:.2f})," for a, b, e0, e1 in blocks]
    print("KITTI_EGO_MASK: tuple[EgoBlock, ...] = (\n" + "\n".join(
        textwrap.wrap(" ".join(lines), 88, initial_indent="    ", subsequent_indent="    "))
          + "\n)")


def main() -> int:
    ap = argparse.ArgumentParser(description="simulated vs real KITTI scans")
    ap.add_argument("--scans", type=int, default=8, help="simulated scans per scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "sim_vs_real",
                    help="folder for the pictures")
    ap.add_argument("--fit", action="store_true",
                    help="print the per-laser response fitted on the training frames")
    args = ap.parse_args()
    real = real_statistics()
    if not real:
        print(f"no real scans under {SHARED}; nothing to compare")
        return 0
    if args.fit:
        if FIT_SOURCE not in real:
            print(f"no training frames ({SOURCES[FIT_SOURCE]}) under {SHARED}")
            return 1
        print_fit(mean_statistics(real[FIT_SOURCE]))
        print()
    columns: dict[str, dict] = {}
    for name, stats in real.items():
        tag = ", fit" if name == FIT_SOURCE else ""
        columns[f"{name} ({len(stats)}{tag})"] = _with_derived(mean_statistics(stats))
    ref = "real (mean of sources)"
    columns[ref] = _with_derived(reference_statistics(real))
    worst = 0.0
    objects = {"KITTI object train + fovcrop (boxes)": real_object_intensities()}
    for scene in SCENES:
        per_scan, objects[f"sim {scene} ({args.scans})"] = sim_statistics(
            scene, args.scans, args.seed)
        stats = mean_statistics(per_scan)
        columns[f"sim {scene} ({args.scans})"] = _with_derived(stats)
        worst = max(worst, max(agreement(stats, columns[ref]).values()))
    fit_col = next((n for n in columns if n.startswith(FIT_SOURCE)), ref)
    pattern = laser_deviation(columns[fit_col])
    for st in columns.values():
        st["laser_corr"] = float(np.corrcoef(laser_deviation(st), pattern)[0, 1])
    print(markdown_table(columns, ref))
    print(f"\nlargest factor on the compared statistics: {worst:.2f} (limit 1.5)")
    print("\nMovable objects' intensity (real: points inside the training frames' boxes):\n")
    print(object_table(objects))
    args.out.mkdir(parents=True, exist_ok=True)
    pictured = {k: v for k, v in columns.items() if k != ref}
    for p in (plot_rings(pictured, args.out / "ring_intensity.png"),
              plot_ground(pictured, args.out / "ground_intensity_by_range.png")):
        print(f"wrote {p}")
    return 0 if worst <= 1.5 else 1


if __name__ == "__main__":
    sys.exit(main())
