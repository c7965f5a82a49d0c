"""Train a shipped model from scratch: simulate its synthetic world, train, export, check.

    python scripts/train_shipped_model.py --out runs/shipped --kitti KITTI/training \
        [--fovcrop FOVCROP/training] [--name light] [--channels rangediff,intensity,height] \
        [--epochs 72] [--threads 2] [--install]

The recipe (README, "How the shipped model was made"), every step seeded and resumable (a
killed run continues where it stopped when started again with the same arguments):

1. ``OUT/sim/street`` (street, 90 scans, seed 2) and ``OUT/sim/park`` (parking lot, 90
   scans, seed 0), every second scan of both linked into ``OUT/sim/train`` (90 scans); and
   ``OUT/sim/val`` (street, 24 scans, seed 1), never trained on (``--sim DIR``: there
   instead, so that several runs share one world).
2. ``OUT/NAME``: ``dynmap train`` on the real KITTI object frames (``--kitti``, all of them:
   no frame is held out, the model is measured on other data) plus ``--fovcrop``, with the
   synthetic world mixed in at 0.4 × as many scans per epoch, box labels over the image's
   columns, Misc/DontCare ignored, and real objects of the training frames inserted into
   the other training scans (the object bank).
3. ``OUT/NAME/NAME.pt`` (float16) and ``OUT/NAME/NAME.onnx`` from the last epoch.
4. ``OUT/NAME/synthetic``: ``dynmap evaluate`` on ``OUT/sim/val`` (the synthetic held-out
   IoU); with ``--evaluate NAME=FOLDER`` also on those datasets (e.g. real validation
   frames), all pooled in ``OUT/NAME/eval``.
5. ``--install`` copies the two files into ``src/dynmap/data/`` as the shipped model.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from merge_sequences import merge  # noqa: E402

from dynmap.io.atomic import atomic_write_text  # noqa: E402

log = logging.getLogger("train_shipped_model")

#: the synthetic world: (folder, scene, scans, seed)
SIM_TRAIN = (("street", "street", 90, 2), ("park", "parking-lot", 90, 0))
SIM_VAL = ("val", "street", 24, 1)
SIM_EVERY = 2


def _simulate(sim: Path, name: str, scene: str, scans: int, seed: int, sensor: str) -> Path:
    """Simulate one world into ``sim/name`` unless a finished one is there."""
    from dynmap.pipeline.simulate import simulate

    out = sim / name
    done = out / "DONE"
    if not done.exists():
        log.info("simulating %s (%d scans, seed %d) into %s", scene, scans, seed, out)
        simulate(scene, scans, seed, out, kitti_object=False, save_rays=False, sensor=sensor,
                 pictures=False, progress=False, overwrite=True)
        done.write_text(f"{scene} {scans} {seed} {sensor}\n")
    elif done.read_text().split() != [scene, str(scans), str(seed), sensor]:
        raise SystemExit(f"{out} holds another simulation ({done.read_text().strip()}); "
                         "use another --out")
    return out / "sequences" / "00"


def synthetic_world(sim: Path, sensor: str = "hdl64e", scans: int | None = None,
                    val_scans: int | None = None) -> tuple[Path, Path]:
    """Step 1: the synthetic training and validation folders (SemanticKITTI layout);
    ``scans``/``val_scans`` replace the recipe's scan counts (for quick checks)."""
    sequences = [_simulate(sim, name, scene, scans or n, seed, sensor)
                 for name, scene, n, seed in SIM_TRAIN]
    train = sim / "train"
    if not (train / "DONE").exists():
        if train.exists():
            shutil.rmtree(train)
        merge(train, sequences, every=SIM_EVERY)
        (train / "DONE").write_text("")
    name, scene, n, seed = SIM_VAL
    return train, _simulate(sim, name, scene, val_scans or n, seed, sensor)


def _set(tree: dict, item: str) -> None:
    """Apply one ``--set a.b.c=VALUE`` (VALUE in YAML) to the configuration dict."""
    import yaml

    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise SystemExit(f"--set must look like KEY=VALUE, got {item!r}")
    *path, leaf = key.strip().split(".")
    for part in path:
        tree = tree.setdefault(part, {})
    tree[leaf] = yaml.safe_load(raw)


def recipe(kitti: Path, fovcrop: Path | None, sim_train: Path, channels: list[str],
           epochs: int, loss: str, seed: int, model: str = "light", sensor: str = "hdl64e",
           overrides: tuple[str, ...] = ()):
    """Step 2's configuration (:class:`dynmap.pipeline.train.TrainRunConfig`);
    ``overrides``: ``a.b=VALUE`` items applied last."""
    from dynmap.pipeline.train import TrainRunConfig

    mix = [] if fovcrop is None else [{"data": str(fovcrop), "format": "kitti-object"}]
    mix.append({"data": str(sim_train), "format": "semantickitti", "ratio": 0.4,
                "bank": False})
    tree = {
        "data": str(kitti), "format": "kitti-object", "val_split": 0.0, "sensor": sensor,
        "box_region": "columns", "box_uncertain": "ignore", "mix": mix,
        "training": {"model": model, "channels": channels, "epochs": epochs,
                     "loss": loss, "seed": seed,
                     "insert": {"enabled": True, "synthetic_share": 0.0}},
    }
    for item in overrides:
        _set(tree, item)
    return TrainRunConfig.model_validate(tree)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="work folder (resumable)")
    p.add_argument("--kitti", type=Path, required=True,
                   help="KITTI object 'training' folder of real box-labelled frames")
    p.add_argument("--fovcrop", type=Path, default=None,
                   help="more real frames (e.g. a camera-cropped one), mixed in whole")
    p.add_argument("--name", default="light", help="model name: files NAME.pt, NAME.onnx")
    p.add_argument("--channels", default="rangediff,intensity,height",
                   help="input channels (light-noint: rangediff,height)")
    p.add_argument("--model", default="light", choices=["light", "adapnet"],
                   help="network (adapnet: the paper's, a documented result, not shipped)")
    p.add_argument("--epochs", type=int, default=72)
    p.add_argument("--loss", default="cross-entropy",
                   choices=["cross-entropy", "cross-entropy+lovasz"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--sensor", default="hdl64e", help="sensor of the scans (and simulation)")
    p.add_argument("--sim", type=Path, default=None,
                   help="folder of the synthetic world (default OUT/sim; several runs can "
                   "share one)")
    p.add_argument("--sim-scans", type=int, default=None,
                   help="scans per simulated training world (default: the recipe's 90)")
    p.add_argument("--val-scans", type=int, default=None,
                   help="scans of the synthetic validation drive (default: 24)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change the training configuration, e.g. --set training.batch_size=4 "
                   "(config.yaml's keys, VALUE in YAML; repeatable)")
    p.add_argument("--evaluate", action="append", default=[], metavar="NAME=FOLDER",
                   help="also evaluate the model on this labelled dataset (repeatable)")
    p.add_argument("--install", action="store_true",
                   help="copy NAME.pt and NAME.onnx into the package (src/dynmap/data/)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M")

    from dynmap.cli.export import export_checkpoint
    from dynmap.model.samples import parse_channels
    from dynmap.pipeline.evaluate import evaluate_dataset, evaluate_datasets
    from dynmap.pipeline.train import train_run

    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    sim_train, sim_val = synthetic_world(args.sim or args.out / "sim", args.sensor,
                                         args.sim_scans, args.val_scans)
    run = args.out / args.name
    cfg = recipe(args.kitti, args.fovcrop, sim_train, list(parse_channels(args.channels)),
                 args.epochs, args.loss, args.seed, args.model, args.sensor,
                 tuple(args.set))
    resume = (run / "last.pt").exists()
    history = run / "history.json"
    if not (history.exists() and json.loads(history.read_text())[-1]["epoch"] >= args.epochs):
        train_run(cfg, run, resume=resume, threads=args.threads, progress=False)
    pt, onnx = run / f"{args.name}.pt", run / f"{args.name}.onnx"
    if not onnx.exists():
        pt.unlink(missing_ok=True)
        export_checkpoint(run / "last.pt", onnx, half_checkpoint=pt)
    synthetic = evaluate_dataset(pt, sim_val, run / "synthetic", threads=args.threads,
                                 figures=2, progress=False, overwrite=True)
    summary = {"model": str(pt), "onnx": str(onnx), "pt_bytes": pt.stat().st_size,
               "onnx_bytes": onnx.stat().st_size,
               "synthetic_heldout": {"iou_static": synthetic.iou_static,
                                     "iou_dynamic": synthetic.iou_dynamic,
                                     "iou_mean": synthetic.iou_mean}}
    if args.evaluate:
        named = dict(item.split("=", 1) for item in args.evaluate)
        ev = evaluate_datasets(pt, named, run / "eval", threads=args.threads, figures=2,
                               progress=False, overwrite=True)
        summary["datasets"] = {k: {"iou_static": v.iou_static, "iou_dynamic": v.iou_dynamic,
                                   "iou_mean": v.iou_mean, "ece": v.calibration.ece}
                               for k, v in ev.datasets.items()}
    if args.install:
        data = Path(__file__).resolve().parents[1] / "src" / "dynmap" / "data"
        for f in (pt, onnx):
            shutil.copyfile(f, data / f.name)
        summary["installed"] = str(data)
    summary["minutes_this_call"] = (time.perf_counter() - start) / 60
    atomic_write_text(run / "summary.json", json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
