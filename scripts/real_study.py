"""Train several recipes and measure each on real scans: a table of IoUs per recipe.

    python scripts/real_study.py --out study --rows rows.yaml [--only NAME,NAME] [--threads 1]

``rows.yaml`` maps a row name to a training configuration (the fields of ``dynmap train``'s
``config.yaml``: :class:`dynmap.pipeline.train.TrainRunConfig`), merged onto its ``base``
entry (nested ``training`` keys merge too)::

    base:
      data: ../shared/data/kitti_object_train/training
      format: kitti-object
      val_split: 0.2
      training: {model: light, epochs: 15}
    real: {}
    real+sim: {mix: [{data: sim/train, format: semantickitti, ratio: 1.0}]}
    evaluate:                      # datasets every row is measured on (name: folder)
      kitti_object: ../shared/data/kitti_object/training

Per row: ``OUT/runs/NAME`` is a ``dynmap train`` run folder (a killed row resumes from its
last epoch), then the row's final model (``last.pt``, no selection on any measured data) is
evaluated on every dataset of ``evaluate`` (``OUT/runs/NAME/eval``). The row's *dev* figures
are its own validation split's (training-side data held out from that row's training, the
last epoch's). ``OUT/results.json`` holds every row and ``OUT/table.md`` the table.
Finished rows are skipped, so the study resumes.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
import time
from pathlib import Path

import torch
import yaml

from dynmap.io.atomic import atomic_write_text
from dynmap.pipeline.evaluate import evaluate_datasets
from dynmap.pipeline.train import TrainRunConfig, train_run


def merged(base: dict, row: dict) -> dict:
    """``row`` over ``base``; the ``training`` section merges key by key."""
    out = copy.deepcopy(base)
    for key, value in row.items():
        if key == "training":
            out.setdefault("training", {}).update(value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def run_row(name: str, cfg: TrainRunConfig, evaluate: dict[str, str], out: Path,
            threads: int | None) -> dict:
    """Train (or resume) one row and evaluate its last model; returns its result record."""
    run = out / "runs" / name
    done = run / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    start = time.perf_counter()
    resume = (run / "last.pt").exists()
    if resume:
        state = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
        finished = state["training"]["epoch"] >= cfg.training.epochs
    else:
        finished = False
    if not finished:
        train_run(None if resume else cfg, run, resume=resume, threads=threads, progress=False)
    history = json.loads((run / "history.json").read_text())
    last = history[-1]
    ev = evaluate_datasets(run / "last.pt", evaluate, run / "eval", threads=threads,
                           figures=2, progress=False, overwrite=True)  # a rerun re-evaluates
    record = {
        "name": name, "config": cfg.model_dump(mode="json"), "epochs": last["epoch"],
        "train_minutes": (time.perf_counter() - start) / 60,
        "dev": {k: last.get(f"val_{k}") for k in ("iou_static", "iou_dynamic", "iou_mean")},
        "datasets": {k: {"iou_static": v.iou_static, "iou_dynamic": v.iou_dynamic,
                         "iou_mean": v.iou_mean, "ece": v.calibration.ece,
                         "recall": {c.name: c.recall for c in v.per_class}}
                     for k, v in ev.datasets.items()},
    }
    atomic_write_text(done, json.dumps(record, indent=1))
    return record


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def table(records: list[dict], datasets: list[str]) -> str:
    """Markdown: one row per recipe, static / dynamic / mean IoU per dataset, dev first."""
    head = "| recipe | dev (held-out training frames) | " + " | ".join(datasets) + " |"
    lines = [head, "|" + " --- |" * (2 + len(datasets))]
    for r in records:
        cells = [" / ".join(_fmt(r["dev"][k]) for k in ("iou_static", "iou_dynamic",
                                                       "iou_mean"))]
        for d in datasets:
            v = r["datasets"].get(d)
            cells.append("–" if v is None else " / ".join(
                _fmt(v[k]) for k in ("iou_static", "iou_dynamic", "iou_mean")))
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("IoU static / dynamic / mean on points; the last epoch's model of each row.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="study folder (resumable)")
    p.add_argument("--rows", type=Path, required=True, help="YAML of recipes (see above)")
    p.add_argument("--only", default=None, help="comma-separated row names to run")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M")
    spec = yaml.safe_load(args.rows.read_text()) or {}
    base = spec.pop("base", {})
    evaluate = spec.pop("evaluate", {})
    names = list(spec) if args.only is None else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in spec]
    if unknown:
        p.error(f"unknown rows {unknown}; the file has {list(spec)}")
    args.out.mkdir(parents=True, exist_ok=True)
    records = []
    for name in names:
        cfg = TrainRunConfig.model_validate(merged(base, spec[name] or {}))
        records.append(run_row(name, cfg, evaluate, args.out, args.threads))
        atomic_write_text(args.out / "results.json", json.dumps(records, indent=1))
        atomic_write_text(args.out / "table.md", table(records, list(evaluate)))
        print(table(records, list(evaluate)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
