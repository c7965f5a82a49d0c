"""Pictures of object insertion on a real KITTI object frame: range image and labels before
and after, and for every inserted object a top view and a side view of the points around it
(kept scan points grey, inserted points red, removed scan points blue), so one can check that
objects stand on the ground, hide what lies behind them and cast shadows.

The bank of real objects is built from the *other* frames of ``--data`` (their boxes), so the
frame shown never receives its own objects. Example::

    python scripts/insert_preview.py --data ../shared/data/kitti_object_train/training \\
        --frame 000012 --seed 3 --source both --out insert-preview

Writes ``OUT/insert_<frame>_<source>_seed<k>.png`` and prints what was inserted and how long
the insertion took.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="KITTI object training/ folder")
    ap.add_argument("--frame", required=True, help="frame id to insert into")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--source", choices=["synthetic", "bank", "both"], default="both")
    ap.add_argument("--objects", type=int, default=4, help="objects to insert")
    ap.add_argument("--out", default="insert-preview")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dynmap.io.readers import open_dataset
    from dynmap.model.insert import INSERT_SOURCES, InsertConfig, insert_objects
    from dynmap.model.object_bank import build_object_bank, labelled_scan_from_frame
    from dynmap.model.samples import point_labels
    from dynmap.model.window import CropPad
    from dynmap.projection import project_scan, scan_rings
    from dynmap.sensors import HDL64E

    sensor = HDL64E
    reader = open_dataset(args.data, "kitti-object", sensor=sensor)
    target = reader.frame_ids.index(args.frame)
    scans = []
    for i in range(len(reader)):
        f = reader[i]
        ring = scan_rings(f.points, sensor, None, ordered=True)
        lab = point_labels(f)
        scans.append((f, ring, lab))
    bank = build_object_bank([labelled_scan_from_frame(f, lab, ring, key=i)
                              for i, (f, ring, lab) in enumerate(scans) if i != target], sensor)
    share = {"synthetic": 1.0, "bank": 0.0, "both": 0.5}[args.source]
    cfg = InsertConfig(enabled=True, probability=1.0, synthetic_share=share,
                       objects_per_scan=(args.objects, args.objects))
    frame, ring, labels = scans[target]
    t0 = time.perf_counter()
    res = insert_objects(frame.points, frame.intensity, ring, labels, sensor, cfg,
                         np.random.default_rng(args.seed), bank, exclude_source=target)
    ms = (time.perf_counter() - t0) * 1e3
    print(f"frame {args.frame}: {len(frame.points)} -> {len(res.points)} points, {ms:.1f} ms, "
          f"{res.skipped} skipped")
    for p in res.objects:
        print(f"  {p.source:14s} {p.box.cls:10s} at {p.box.distance:5.1f} m, azimuth "
              f"{np.degrees(p.box.azimuth):6.1f} deg, ground {p.box.base_z:+.2f} m: "
              f"{p.points} points, {p.removed} scan points hidden")

    before = project_scan(frame.points, frame.intensity, sensor, ring=ring)
    after = project_scan(res.points, res.intensity, sensor, ring=res.ring)
    crop = CropPad.forward(sensor, 640)

    def lab_img(ri, lab, inserted=None):
        pp = ri.pixel_point
        img = np.full(pp.shape, 3, np.uint8)  # 3: empty
        img[pp >= 0] = lab[pp[pp >= 0]]
        if inserted is not None:
            img[pp >= 0] = np.where(inserted[pp[pp >= 0]], 4, img[pp >= 0])
        return img

    n_obj = len(res.objects)
    pairs = max(1, (n_obj + 1) // 2)
    fig = plt.figure(figsize=(16, 10 + 4.0 * pairs), layout="constrained")
    gs = fig.add_gridspec(4 + 2 * pairs, 4, height_ratios=[1.25] * 4 + [1.0] * (2 * pairs))
    cmap_lab = matplotlib.colors.ListedColormap(["#4c72b0", "#dd3333", "#cccccc", "black",
                                                 "#ff9900"])
    panels = [("range before [m]", crop.apply(before.range), "viridis", (0, 40)),
              ("range after [m]", crop.apply(after.range), "viridis", (0, 40)),
              ("labels before (blue static, red dynamic, grey ignore)",
               crop.apply(lab_img(before, labels), 3), cmap_lab, (0, 4)),
              ("labels after (inserted: orange, dynamic)",
               crop.apply(lab_img(after, res.labels, res.inserted), 3), cmap_lab, (0, 4))]
    for k, (title, img, cmap, (lo, hi)) in enumerate(panels):
        ax = fig.add_subplot(gs[k, :])
        shown = np.ma.masked_where(img == 0, img) if k < 2 else img  # empty range pixels
        ax.imshow(shown[:64, :crop.width], cmap=cmap, vmin=lo, vmax=hi, aspect="auto",
                  interpolation="nearest")
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_yticks([0, 32, 63])
        ax.set_xlabel(f"column of the {crop.width}-column forward window")
    inserted = res.inserted
    kept = res.points[~inserted]
    # scan points that the insertion removed: in the input but not kept
    kept_set = {tuple(p) for p in kept[:, :3].round(4)}
    removed = np.array([p for p in frame.points.round(4) if tuple(p) not in kept_set]
                       ).reshape(-1, 3)
    for j, p in enumerate(res.objects):
        row = 4 + 2 * (j // 2)
        col = 2 * (j % 2)
        cx, cy = p.box.center
        ax = fig.add_subplot(gs[row:row + 2, col])
        win = 8.0 + p.box.size[0]
        def near(a, cx=cx, cy=cy, win=win):
            return (np.abs(a[:, 0] - cx) < win) & (np.abs(a[:, 1] - cy) < win)
        for pts, colour, size in ((kept, "0.6", 0.6), (removed, "tab:blue", 1.5),
                                  (res.points[inserted], "tab:red", 1.5)):
            sel = pts[near(pts)]
            ax.scatter(sel[:, 0], sel[:, 1], s=size, c=colour, linewidths=0)
        corners = p.box.corners()
        ax.plot(*np.vstack([corners, corners[:1]]).T, "k-", lw=0.6)
        ax.plot([0, cx * 1.6], [0, cy * 1.6], ":", c="k", lw=0.5)
        ax.set_xlim(cx - win, cx + win)
        ax.set_ylim(cy - win, cy + win)
        ax.set_aspect("equal")
        ax.set_title(f"top: {p.box.cls}, {p.source}, {p.box.distance:.1f} m", fontsize=9,
                     loc="left")
        # side view along the line of sight: horizontal distance vs height
        ax2 = fig.add_subplot(gs[row:row + 2, col + 1])
        az = p.box.azimuth
        for pts, colour, size in ((kept, "0.6", 0.6), (removed, "tab:blue", 1.5),
                                  (res.points[inserted], "tab:red", 1.5)):
            a = np.arctan2(pts[:, 1], pts[:, 0]) - az
            a = (a + np.pi) % (2 * np.pi) - np.pi
            dist = np.hypot(pts[:, 0], pts[:, 1])
            half = max(p.box.size[:2]) / max(p.box.distance, 1.0)
            sel = (np.abs(a) < half) & (np.abs(dist - p.box.distance) < win)
            ax2.scatter(dist[sel], pts[sel, 2], s=size, c=colour, linewidths=0)
        ax2.axhline(p.box.base_z, c="k", lw=0.5, ls=":")
        ax2.set_xlim(p.box.distance - win, p.box.distance + win)
        ax2.set_ylim(p.box.base_z - 0.5, p.box.base_z + 4.0)
        ax2.set_title("side: distance [m] vs z [m] (ground dotted)", fontsize=9, loc="left")
    fig.suptitle(f"KITTI frame {args.frame}: {n_obj} objects inserted ({args.source}, seed "
                 f"{args.seed}); sources {', '.join(INSERT_SOURCES[1:])}", fontsize=11)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"insert_{args.frame}_{args.source}_seed{args.seed}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(path)


if __name__ == "__main__":
    main()
