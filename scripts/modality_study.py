"""The paper's Tables I and II in shape, on the synthetic world: which modalities, with and
without augmentation.

For each modality set (range, rangeDiff, intensity, height alone; range+intensity,
rangeDiff+intensity, range+intensity+height, rangeDiff+intensity+height) a network is trained
with augmentation (origin shifts + image augmentations: 20 images per scan) and without (one
image per scan), then evaluated on a separately simulated validation drive (IoU on points,
see ``dynmap evaluate``). The final epoch's model is evaluated (no model selection on the
validation data).

Fairness decision: a run without augmentation sees 1 image per scan instead of 20, so it gets
``images_per_scan`` times as many epochs (the same number of gradient steps, the same compute).
Pass ``--noaug-same-epochs`` for the same number of epochs instead.

Output (``--out``)::

    world/train, world/val       simulated drives (reused if present)
    runs/<modalities>-<aug|noaug>/   training run + metrics.json per row
    results.json                 every row's IoUs and settings
    table.md                     Table I (augmented) and Table II (not augmented, with the
                                 mean-IoU increase from augmentation)

It resumes: finished rows (metrics.json present) are skipped, a row killed while training
continues from its last epoch. Sizes are parameters; the defaults (light model, 20 training
scans, 2 epochs) are sized for a 2-core CPU: about 400 images per augmented epoch at ~20
images/s, i.e. an estimated 30-60 minutes for all 16 rows. Example, tiny::

    python scripts/modality_study.py --out study-small --sensor vlp16 --sim-scans 4 --scans 3 \
        --val-scans 1 --epochs 1 --rows range,rangediff+intensity --model-arg widths=[8,8,16,16]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import yaml

#: (label as in the paper, channel names)
ROWS: list[tuple[str, tuple[str, ...]]] = [
    ("range", ("range",)),
    ("rangeDiff", ("rangediff",)),
    ("intensity", ("intensity",)),
    ("height", ("height",)),
    ("range, intensity", ("range", "intensity")),
    ("rangeDiff, intensity", ("rangediff", "intensity")),
    ("range, intensity, height", ("range", "intensity", "height")),
    ("rangeDiff, intensity, height", ("rangediff", "intensity", "height")),
]


def row_key(channels: tuple[str, ...]) -> str:
    return "+".join(channels)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="study folder (resumable)")
    p.add_argument("--scene", default="parking-lot", help="simulated scene for training")
    p.add_argument("--val-scene", default=None, help="scene for validation (default: same "
                   "scene, another seed)")
    p.add_argument("--sensor", default="hdl64e", help="sensor to simulate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-scans", type=int, default=200, help="scans simulated for training "
                   "(10 Hz); --scans of them, evenly spread, are used")
    p.add_argument("--scans", type=int, default=20, help="training scans")
    p.add_argument("--val-scans", type=int, default=10, help="validation scans simulated")
    p.add_argument("--format", default="semantickitti", choices=["semantickitti",
                   "kitti-object"], help="train on per-point classes (360°) or on KITTI boxes "
                   "(camera view, as the paper)")
    p.add_argument("--train-data", type=Path, help="use this dataset instead of simulating")
    p.add_argument("--val-data", type=Path, help="use this validation dataset")
    p.add_argument("--model", default="light")
    p.add_argument("--model-arg", action="append", default=[], help="KEY=VALUE (YAML value)")
    p.add_argument("--epochs", type=int, default=2, help="epochs of the augmented runs")
    p.add_argument("--noaug-same-epochs", action="store_true", help="give runs without "
                   "augmentation the same epochs instead of the same gradient steps")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--rows", default="all", help="comma-separated row keys to run (e.g. "
                   "range,rangediff+intensity) or 'all'")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def simulate_worlds(args: argparse.Namespace) -> tuple[Path, Path]:
    """The training and validation datasets (simulated once, reused)."""
    from dynmap.pipeline.simulate import simulate

    sub = "sequences/00" if args.format == "semantickitti" else "kitti_object/training"
    worlds = []
    for name, scene, scans, seed in (
            ("train", args.scene, args.sim_scans, args.seed),
            ("val", args.val_scene or args.scene, args.val_scans, args.seed + 1000)):
        out = args.out / "world" / name
        if not (out / "scene.json").exists():
            print(f"simulating {name}: {scans} scans of {scene} (seed {seed})", flush=True)
            simulate(scene, scans, seed, out, sensor=args.sensor, save_rays=False,
                     pictures=False, progress=not args.no_progress, overwrite=True,
                     kitti_object=args.format == "kitti-object")
        worlds.append(out / sub)
    return worlds[0], worlds[1]


def run_row(args, channels: tuple[str, ...], augment: bool, train_data: Path,
            val_data: Path, images_per_scan: int) -> dict:
    from dynmap.pipeline.evaluate import evaluate_run
    from dynmap.pipeline.train import TrainRunConfig, train_run

    key = f"{row_key(channels)}-{'aug' if augment else 'noaug'}"
    run = args.out / "runs" / key
    metrics_path = run / "metrics.json"
    if metrics_path.exists():
        print(f"[skip] {key}: done", flush=True)
        return json.loads(metrics_path.read_text())
    epochs = args.epochs if (augment or args.noaug_same_epochs) else \
        args.epochs * images_per_scan
    model_kwargs = {}
    for item in args.model_arg:
        k, _, v = item.partition("=")
        model_kwargs[k] = yaml.safe_load(v)
    cfg = TrainRunConfig(
        data=str(train_data), format=args.format, val_split=0.0, max_scans=args.scans,
        sensor=args.sensor,
        training=dict(model=args.model, model_kwargs=model_kwargs, channels=list(channels),
                      epochs=epochs, batch_size=args.batch_size, lr=args.lr,
                      seed=args.seed, device=args.device, threads=args.threads,
                      workers=args.workers, augment=augment))
    start = time.perf_counter()
    resume = (run / "last.pt").exists()
    print(f"[train] {key}: {epochs} epochs{' (resuming)' if resume else ''}", flush=True)
    train_run(None if resume else cfg, run, resume=resume, progress=not args.no_progress)
    train_s = time.perf_counter() - start
    m = evaluate_run(run / "last.pt", val_data, run / "eval", format=args.format,
                     backend="torch", device=args.device, threads=args.threads,
                     progress=not args.no_progress, overwrite=True)  # a rerun re-evaluates
    row = {"key": key, "channels": list(channels), "augment": augment, "epochs": epochs,
           "iou_static": m["iou_static"], "iou_dynamic": m["iou_dynamic"],
           "iou_mean": m["iou_mean"], "confusion_matrix": m["confusion_matrix"],
           "val_scans": m["scans"], "train_seconds": train_s}
    from dynmap.io.atomic import atomic_write_text

    atomic_write_text(metrics_path, json.dumps(row, indent=1))
    print(f"[done] {key}: IoU static {row['iou_static']:.3f} dynamic {row['iou_dynamic']:.3f} "
          f"mean {row['iou_mean']:.3f} ({train_s:.0f} s)", flush=True)
    return row


def _f(x: float | None) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def make_tables(rows: dict[str, dict], labels: dict[str, str], settings: dict) -> str:
    keys = [k for k in labels if f"{k}-aug" in rows or f"{k}-noaug" in rows]
    lines = ["# Modality study (synthetic world)", "",
             "Settings: " + ", ".join(f"{k} {v}" for k, v in settings.items()), "",
             "IoU on validation points (label 2 left out), final-epoch models.", "",
             "## Table I: trained with augmentation", "",
             "| modalities | static | dynamic | mean |", "| --- | ---: | ---: | ---: |"]
    for k in keys:
        r = rows.get(f"{k}-aug")
        if r:
            lines.append(f"| {labels[k]} | {_f(r['iou_static'])} | {_f(r['iou_dynamic'])} | "
                         f"{_f(r['iou_mean'])} |")
    lines += ["", "## Table II: trained without augmentation", "",
              "| modalities | static | dynamic | mean | mean IoU increase with augmentation |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for k in keys:
        r = rows.get(f"{k}-noaug")
        if r:
            a = rows.get(f"{k}-aug")
            inc = None if a is None else a["iou_mean"] - r["iou_mean"]
            sign = "" if inc is None or inc < 0 else "+"
            lines.append(f"| {labels[k]} | {_f(r['iou_static'])} | {_f(r['iou_dynamic'])} | "
                         f"{_f(r['iou_mean'])} | {sign}{_f(inc)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from dynmap.io.atomic import atomic_write_text
    from dynmap.model.training import TrainConfig

    args.out.mkdir(parents=True, exist_ok=True)
    if args.train_data is not None:
        if args.val_data is None:
            sys.exit("--train-data needs --val-data")
        train_data, val_data = args.train_data, args.val_data
    else:
        train_data, val_data = simulate_worlds(args)
    wanted = None if args.rows == "all" else set(args.rows.lower().split(","))
    labels = {row_key(ch): name for name, ch in ROWS}
    if wanted is not None and not wanted <= set(labels):
        sys.exit(f"unknown rows {sorted(wanted - set(labels))}; known: {sorted(labels)}")
    per_scan = TrainConfig().sample_config(True).images_per_scan
    results: dict[str, dict] = {}
    for _, channels in ROWS:
        if wanted is not None and row_key(channels) not in wanted:
            continue
        for augment in (True, False):
            row = run_row(args, channels, augment, train_data, val_data, per_scan)
            results[row["key"]] = row
    settings = {"model": args.model, "model_args": args.model_arg or "default",
                "format": args.format, "sensor": args.sensor, "training scans": args.scans,
                "validation scans": args.val_scans, "epochs (augmented)": args.epochs,
                "epochs (not augmented)": args.epochs if args.noaug_same_epochs
                else args.epochs * per_scan, "seed": args.seed}
    atomic_write_text(args.out / "results.json",
                      json.dumps({"settings": settings, "rows": list(results.values())},
                                 indent=1))
    table = make_tables(results, labels, settings)
    atomic_write_text(args.out / "table.md", table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
