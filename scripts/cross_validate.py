"""Cross-validate the shipped recipe on real labelled frames: every frame measured by a model
that was not trained on it.

    python scripts/cross_validate.py --out cv --kitti KITTI/training \
        [--fovcrop FOVCROP/training] [--folds 3] [--fold K] [--epochs 72] [--threads 1] \
        [--evaluate NAME=FOLDER] [--set KEY=VALUE]

With a handful of real validation frames a recipe's figure depends on a few objects; the
frames it is trained on are more. This splits the labelled frames of ``--kitti`` into
``--folds`` folds (sorted frame ids, dealt round robin: fold k holds ids k, k + K, …), trains
the recipe of ``train_shipped_model.py`` once per fold on the other folds' frames (plus
``--fovcrop`` and the synthetic world, both in every fold), and evaluates each fold's model on
its own held-out frames. The pooled counts over all folds are the cross-validated figure.

Layout of ``OUT`` (every step resumable; a rerun redoes nothing finished)::

    sim/                      the synthetic world, shared by the folds
    fold-K/train.txt          the frame ids fold K trains on
    fold-K/heldout.txt        the frame ids it is measured on
    fold-K/NAME/              its train_shipped_model.py run (NAME.pt, NAME.onnx, summary.json)
    heldout/                  dynmap evaluate of every fold on its held-out frames, pooled
                              (metrics.json, report.md, fold-K/ per fold)
    heldout-network/          the same with --no-segments: the network's p as it is
    summary.json, table.md    per fold and pooled: IoU, ECE, share of each class found

``--fold K`` trains fold K only (run several such calls side by side, then one without
``--fold`` to pool); ``--evaluate NAME=FOLDER`` also measures every fold's model on other
data (``fold-K/NAME/eval``), which shows the recipe's spread when one third of the real
frames is left out.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import train_shipped_model  # noqa: E402

from dynmap.io.atomic import atomic_write_text  # noqa: E402

log = logging.getLogger("cross_validate")


def fold_ids(frame_ids: list[str], folds: int) -> list[list[str]]:
    """The held-out frame ids of each fold: sorted ids dealt round robin."""
    ids = sorted(frame_ids)
    if not 2 <= folds <= len(ids):
        raise SystemExit(f"--folds must be between 2 and the number of labelled frames "
                         f"({len(ids)}), got {folds}")
    return [ids[k::folds] for k in range(folds)]


def _write_list(path: Path, ids: list[str]) -> None:
    """Write a frame list, refusing to change one that a run may already have used."""
    text = "".join(f"{i}\n" for i in ids)
    if path.exists() and path.read_text() != text:
        raise SystemExit(f"{path} lists other frames (another --folds or dataset?); "
                         "use another --out")
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text)


def shared_world(out: Path, sensor: str, scans: int | None, val_scans: int | None) -> None:
    """Simulate ``OUT/sim`` once: ``--fold`` calls side by side wait for the first one's
    world instead of writing into it at the same time."""
    with open(out / "sim.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        train_shipped_model.synthetic_world(out / "sim", sensor, scans, val_scans)


def labelled_frames(kitti: Path) -> list[str]:
    """Frame ids of the KITTI object folder that have a label file."""
    from dynmap.io.readers import KittiObjectReader
    from dynmap.pipeline.train import labelled_ids

    reader = KittiObjectReader(kitti)
    return [reader.frame_ids[i] for i in labelled_ids(reader, "kitti-object")]


def _record(scans: int, iou, b) -> dict:
    """The short record of one evaluation: ``iou`` (IoU counts), ``b`` (a Breakdown or an
    Evaluation: calibration and per class)."""
    return {"scans": scans, "iou_static": iou.iou_static, "iou_dynamic": iou.iou_dynamic,
            "iou_mean": iou.iou_mean, "ece": b.calibration.ece,
            "recall": {c.name: c.recall for c in b.per_class if c.points},
            "points": {c.name: c.points for c in b.per_class if c.points},
            "objects_found": {c.name: f"{c.objects_detected}/{c.objects}"
                              for c in b.per_class if c.points},
            "thresholds": _thresholds(b.thresholds),
            # 95 % bootstrap interval over the scans (dynmap.evaluation.bootstrap)
            "interval_dynamic": None if b.interval is None else b.interval.iou_dynamic}


#: thresholds on p whose pooled IoU the summary lists (the evaluation has every 0.01)
SUMMARY_THRESHOLDS = (0.2, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6)


def _thresholds(sweep) -> dict | None:
    """Dynamic IoU at a few thresholds and the best threshold of these frames."""
    if sweep is None:
        return None
    return {"iou_dynamic": {f"{t:g}": sweep.at(t)[1] for t in SUMMARY_THRESHOLDS},
            "best_threshold": sweep.best_threshold,
            "best_iou_dynamic": sweep.best_iou_dynamic,
            "best_iou_static": sweep.best_iou_static}


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def table(summary: dict) -> str:
    """Markdown: one row per fold and the pooled row."""
    classes = sorted({c for r in summary["folds"].values() for c in r["heldout"]["recall"]})
    lines = ["| fold | held-out frames | static IoU | dynamic IoU | ECE | "
             + " | ".join(f"{c} found" for c in classes) + " |",
             "|" + " --- |" * (5 + len(classes))]

    def row(name: str, frames: str, r: dict) -> str:
        found = [_fmt(r["recall"].get(c)) for c in classes]
        dynamic = _fmt(r["iou_dynamic"])
        lo, hi = r.get("interval_dynamic") or (None, None)
        if lo is not None and hi is not None:
            dynamic += f" ({lo:.3f}–{hi:.3f})"
        return (f"| {name} | {frames} | {_fmt(r['iou_static'])} | {dynamic} | "
                f"{_fmt(r['ece'])} | " + " | ".join(found) + " |")

    for name, r in summary["folds"].items():
        lines.append(row(name, " ".join(r["frames"]), r["heldout"]))
    lines.append(row("**pooled**", f"{summary['pooled']['scans']} frames", summary["pooled"]))
    lines.append(row("pooled, the network alone (`--no-segments`)",
                     f"{summary['pooled_network']['scans']} frames", summary["pooled_network"]))
    lines += ["", "IoU on points (dynamic where p > 0.5) of each fold's model on the frames it "
              "was not trained on, p averaged over each scan's segments as `dynmap evaluate` "
              "does (the last row: without that step); in brackets the 95 % bootstrap "
              "interval over the frames; 'found': share of the class's labelled points "
              "predicted dynamic.", ""]
    sweeps = [(k, summary[k].get("thresholds")) for k in ("pooled", "pooled_network")]
    if all(s for _, s in sweeps):
        lines += ["| pooled dynamic IoU, dynamic where p > | "
                  + " | ".join(sweeps[0][1]["iou_dynamic"]) + " | best threshold |",
                  "|" + " --- |" * (len(sweeps[0][1]["iou_dynamic"]) + 2)]
        for name, sw in sweeps:
            label = "segments" if name == "pooled" else "the network alone"
            lines.append(f"| {label} | " + " | ".join(_fmt(v) for v in sw["iou_dynamic"].values())
                         + f" | {sw['best_threshold']} ({_fmt(sw['best_iou_dynamic'])}) |")
        lines += ["", "(the best threshold is chosen on these same frames: optimistic for "
                  "them)", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Other options (--epochs, --seed, --channels, --set, "
                                "...) go to train_shipped_model.py for every fold.")
    p.add_argument("--out", type=Path, required=True, help="work folder (resumable)")
    p.add_argument("--kitti", type=Path, required=True,
                   help="KITTI object 'training' folder whose labelled frames are split")
    p.add_argument("--fovcrop", type=Path, default=None,
                   help="camera-cropped KITTI object frames, trained on in every fold")
    p.add_argument("--folds", type=int, default=3)
    p.add_argument("--fold", type=int, default=None, help="train this fold only, no pooling")
    p.add_argument("--name", default="light", help="model name of each fold's run")
    p.add_argument("--evaluate", action="append", default=[], metavar="NAME=FOLDER",
                   help="also evaluate every fold's model on this dataset")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--sensor", default="hdl64e", help="sensor of the scans (and simulation)")
    p.add_argument("--sim-scans", type=int, default=None,
                   help="scans per synthetic training sequence (default: the recipe's)")
    p.add_argument("--val-scans", type=int, default=None,
                   help="synthetic validation scans (default: the recipe's)")
    args, recipe_args = p.parse_known_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M")
    for flag in ("--out", "--kitti", "--sim", "--install"):
        if any(a == flag or a.startswith(flag + "=") for a in recipe_args):
            raise SystemExit(f"{flag} is set by the cross-validation, not passed on")
    if any(a.strip().startswith("train_list") for a in recipe_args):
        raise SystemExit("train_list is set by the cross-validation (each fold's train.txt)")

    from dynmap.pipeline.evaluate import evaluate_folds

    ids = labelled_frames(args.kitti)
    held = fold_ids(ids, args.folds)
    if args.fold is not None and not 0 <= args.fold < args.folds:
        raise SystemExit(f"--fold must be in 0..{args.folds - 1}, got {args.fold}")
    args.out.mkdir(parents=True, exist_ok=True)
    shared_world(args.out, args.sensor, args.sim_scans, args.val_scans)
    world = ["--sim", str(args.out / "sim"), "--sensor", args.sensor]
    for flag, value in (("--sim-scans", args.sim_scans), ("--val-scans", args.val_scans)):
        if value is not None:
            world += [flag, str(value)]
    folds = {}
    for k, heldout in enumerate(held):
        fold = args.out / f"fold-{k}"
        train = [i for i in ids if i not in set(heldout)]
        _write_list(fold / "heldout.txt", heldout)
        _write_list(fold / "train.txt", train)
        if args.fold is not None and k != args.fold:
            continue
        log.info("fold %d: trains on %d frames, held out %s", k, len(train), " ".join(heldout))
        argv_k = ["--out", str(fold), *world, "--kitti", str(args.kitti), "--name", args.name,
                  "--set", f"train_list={(fold / 'train.txt').resolve()}", *recipe_args]
        if args.fovcrop is not None:
            argv_k += ["--fovcrop", str(args.fovcrop)]
        if args.threads is not None:
            argv_k += ["--threads", str(args.threads)]
        for item in args.evaluate:
            argv_k += ["--evaluate", item]
        train_shipped_model.main(argv_k)
        folds[f"fold-{k}"] = (fold / args.name / f"{args.name}.pt", args.kitti,
                              fold / "heldout.txt")
    if args.fold is not None:
        return 0
    res = evaluate_folds(folds, args.out / "heldout", threads=args.threads, figures=1,
                         progress=False, overwrite=True)
    # the network alone as well: what a recipe change does to the network itself
    net = evaluate_folds(folds, args.out / "heldout-network", threads=args.threads,
                         figures=0, progress=False, overwrite=True, segments=False)
    summary = {"folds": {}, "pooled": _record(len(ids), res.pooled.pooled, res.pooled),
               "pooled_network": _record(len(ids), net.pooled.pooled, net.pooled)}
    for k, (name, ev) in enumerate(res.datasets.items()):
        run = json.loads((args.out / f"fold-{k}" / args.name / "summary.json").read_text())
        ev_net = net.datasets[name]
        summary["folds"][name] = {"frames": held[k], "model": ev.model,
                                  "heldout": _record(ev.scans, ev, ev),
                                  "heldout_network": _record(ev_net.scans, ev_net, ev_net),
                                  "synthetic_heldout": run["synthetic_heldout"],
                                  "datasets": run.get("datasets", {})}
    atomic_write_text(args.out / "summary.json", json.dumps(summary, indent=1))
    atomic_write_text(args.out / "table.md", table(summary))
    print(table(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
