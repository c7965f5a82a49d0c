"""``dynmap train``: a run folder around :class:`dynmap.model.training.Trainer`.

Run folder::

    RUN/config.yaml     the resolved configuration (data, split, sensor, hyper-parameters)
    RUN/last.pt         after every epoch: model + optimiser, scheduler, RNG, history (resume)
    RUN/best.pt         the model of the epoch with the best validation mean IoU (the lowest
                        training loss without validation); weights and meta only
    RUN/history.json    one record per epoch: loss, lr, images/s, validation IoUs
    RUN/curve.png       training loss and validation IoU per epoch

Every file is written atomically, so a run killed at any moment leaves the last finished
epoch's checkpoint intact; ``--resume`` continues from it (see
:mod:`dynmap.model.training` for what "continues" guarantees). Under ``torchrun`` only rank 0
writes.

Validation data: ``val_data`` (another folder), or ``val_list`` (frame ids), or the last
``val_split`` fraction of the scans — the *last* ones, so that neighbouring scans of a
sequence, which look almost alike, do not land on both sides of the split.
"""

from __future__ import annotations

import io
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field

from dynmap.config import Strict, load_yaml, save_config
from dynmap.errors import DataError
from dynmap.io.atomic import atomic_write_bytes, atomic_write_text
from dynmap.io.readers import DatasetReader, open_dataset
from dynmap.model.checkpoint import read_checkpoint_file
from dynmap.model.labels import KITTI_IMAGE_SIZE
from dynmap.model.samples import png_size, point_labels
from dynmap.model.training import (
    DistContext,
    EpochRecord,
    ScanSet,
    TrainConfig,
    Trainer,
    TrainingScans,
    init_distributed,
    shutdown_distributed,
)
from dynmap.pipeline.outdir import check_output_folder
from dynmap.pipeline.progress import progress_bar
from dynmap.sensors import SensorName, get_sensor

log = logging.getLogger(__name__)

#: dataset format -> label source
FORMAT_KINDS = {"kitti-object": "boxes", "semantickitti": "semantic"}


class MixSource(Strict):
    """Another labelled dataset mixed into the training scans (e.g. the synthetic world
    beside real KITTI labels, or more real frames in another folder)."""

    data: str = Field(description="Dataset folder.")
    format: Literal["kitti-object", "semantickitti"] = Field(
        description="kitti-object (boxes, camera view) or semantickitti (classes, 360°).")
    ratio: float | None = Field(
        None, gt=0, description="Scans of this source per epoch, as a multiple of the scans "
        "that every epoch sees in full (the main data and sources without a ratio), drawn in "
        "a seeded order that walks through the whole source over the epochs; None: every "
        "scan of this source in every epoch.")
    ordered: Literal["auto", "yes", "no"] = Field(
        "auto", description="As the run's ordered, for this source.")
    max_scans: int | None = Field(None, ge=1, description="Use at most this many of its "
                                  "labelled scans (evenly spread).")
    bank: bool = Field(True, description="Its labelled objects join the bank of real objects "
                       "that object insertion copies into other scans (false for simulated "
                       "data, whose objects the insertion ray-casts itself).")


class TrainRunConfig(Strict):
    """Everything a training run needs (saved as ``config.yaml``)."""

    data: str = Field(description="Training dataset folder.")
    format: Literal["kitti-object", "semantickitti"] = Field(
        description="kitti-object (boxes, camera view) or semantickitti (classes, 360°).")
    val_data: str | None = Field(None, description="Validation folder (same format).")
    val_split: float = Field(0.2, ge=0, lt=1, description="Share of the scans (the last ones) "
                             "kept for validation when there is no val_data / val_list.")
    train_list: str | None = Field(None, description="File of frame ids to train on.")
    val_list: str | None = Field(None, description="File of frame ids to validate on.")
    max_scans: int | None = Field(None, ge=1, description="Use at most this many training "
                                  "scans (evenly spread).")
    max_val_scans: int | None = Field(None, ge=1, description="At most this many validation "
                                      "scans (evenly spread).")
    sensor: SensorName = Field("hdl64e", description="Sensor model of the scans.")
    ordered: Literal["auto", "yes", "no"] = Field(
        "auto", description="Rows of the un-shifted image from the beam order (yes), from "
                            "elevation (no), or as the format allows (auto).")
    box_grow: float = Field(0.4, ge=0, description="Horizontal growth of KITTI boxes [m].")
    box_region: Literal["image", "columns"] = Field(
        "image", description="Points KITTI boxes label: those in the camera image (the "
        "paper), or in its columns at any height (also the ground below the image, which "
        "every box reaches down to; see dynmap.model.labels.kitti_point_labels).")
    box_uncertain: Literal["static", "ignore"] = Field(
        "static", description="Misc boxes and DontCare regions: static (the paper) or "
        "ignore (left out of the loss: they hold unlabelled objects).")
    mix: list[MixSource] = Field(default_factory=list, description="More training datasets "
                                 "mixed into every epoch (validation stays on the main data).")
    training: TrainConfig = Field(default_factory=TrainConfig)


# ----------------------------------------------------------------------------- data


def make_labeler(grow: float = 0.4, region: str = "image",
                 uncertain: str = "static") -> Callable:
    """``Frame -> (N,) uint8`` labels; KITTI frames use their camera image's real size
    (``region``, ``uncertain``: :func:`dynmap.model.labels.kitti_point_labels`)."""

    def labeler(frame):
        size = KITTI_IMAGE_SIZE
        if frame.objects is not None and frame.image_path is not None:
            size = png_size(frame.image_path)
        return point_labels(frame, size, grow, region, uncertain)

    return labeler


def labelled_ids(reader: DatasetReader, fmt: str) -> list[int]:
    """Indices of the frames that have a label file."""
    root = Path(reader.root)
    if fmt == "kitti-object":
        have = [(root / "label_2" / f"{fid}.txt").exists() for fid in reader.frame_ids]
    else:
        have = [(root / "labels" / f"{fid}.label").exists() for fid in reader.frame_ids]
    return [i for i, h in enumerate(have) if h]


def read_id_list(path: str) -> list[str]:
    p = Path(path)
    if not p.exists():
        raise DataError(p, "frame list does not exist")
    ids = [line.split()[0] for line in p.read_text().splitlines() if line.strip()]
    if not ids:
        raise DataError(p, "frame list is empty")
    return ids


def select_frames(reader: DatasetReader, indices: list[int], id_file: str | None) -> list[int]:
    """The ``indices`` whose frame ids are listed in ``id_file`` (one id per line; all of
    them when None), in frame-id order.

    Raises:
        DataError: the list is missing or empty, or names frames that ``reader`` lacks.
    """
    if id_file is None:
        return indices
    wanted = {i.zfill(6) if i.isdigit() else i for i in read_id_list(id_file)}
    pos = {fid: i for i, fid in enumerate(reader.frame_ids)}
    missing = sorted(w for w in wanted if w not in pos)
    if missing:
        raise DataError(Path(id_file), f"{len(missing)} listed frames are not in {reader.root}, "
                                       f"e.g. {missing[:3]}")
    keep = set(indices)
    return [pos[w] for w in sorted(wanted) if pos[w] in keep]


def _spread(indices: list[int], n: int | None) -> list[int]:
    if n is None or n >= len(indices):
        return indices
    pick = np.unique(np.linspace(0, len(indices) - 1, n).round().astype(int))
    return [indices[i] for i in pick]


def _mix_set(src: MixSource, sensor, labeler) -> ScanSet:
    reader = open_dataset(src.data, src.format, sensor=sensor)
    ids = labelled_ids(reader, src.format)
    if not ids:
        raise DataError(Path(src.data), "no labelled scans to mix into the training")
    ordered = reader.ordered if src.ordered == "auto" else src.ordered == "yes"
    return ScanSet(reader, labeler, sensor, FORMAT_KINDS[src.format], ordered,
                   _spread(ids, src.max_scans), verify_rings=src.ordered == "auto",
                   name=str(src.data), bank=src.bank)


def scan_sets(cfg: TrainRunConfig) -> tuple[TrainingScans, ScanSet | None]:
    """Open the training (and validation) scans a configuration describes: the main data
    (less its validation split) and the ``mix`` sources.

    Raises:
        DataError: missing folders, no labelled scans, lists naming unknown frames.
    """
    sensor = get_sensor(cfg.sensor)
    kind = FORMAT_KINDS[cfg.format]
    labeler = make_labeler(cfg.box_grow, cfg.box_region, cfg.box_uncertain)
    verify = cfg.ordered == "auto"

    def ordered(reader: DatasetReader) -> bool:
        return reader.ordered if cfg.ordered == "auto" else cfg.ordered == "yes"

    def scan_set(reader: DatasetReader, ids: list[int], name: str) -> ScanSet:
        return ScanSet(reader, labeler, sensor, kind, ordered(reader), ids,
                       verify_rings=verify, name=name)

    reader = open_dataset(cfg.data, cfg.format, sensor=sensor)
    ids = labelled_ids(reader, cfg.format)
    if not ids:
        where = "label_2/*.txt" if kind == "boxes" else "labels/*.label"
        raise DataError(Path(cfg.data), f"no labelled scans ({where} missing)")
    val = None
    if cfg.val_data is not None:
        vreader = open_dataset(cfg.val_data, cfg.format, sensor=sensor)
        vids = select_frames(vreader, labelled_ids(vreader, cfg.format), cfg.val_list)
        train_ids = select_frames(reader, ids, cfg.train_list)
        val = scan_set(vreader, _spread(vids, cfg.max_val_scans), str(cfg.val_data))
    elif cfg.val_list is not None:
        vids = select_frames(reader, ids, cfg.val_list)
        train_ids = select_frames(reader, ids, cfg.train_list) if cfg.train_list else \
            [i for i in ids if i not in set(vids)]
        val = scan_set(reader, _spread(vids, cfg.max_val_scans), str(cfg.data))
    else:
        ids = select_frames(reader, ids, cfg.train_list)
        n_val = int(math.floor(len(ids) * cfg.val_split))
        if cfg.val_split > 0 and n_val == 0 and len(ids) >= 2:
            n_val = 1
        train_ids, vids = ids[: len(ids) - n_val], ids[len(ids) - n_val:]
        if vids:
            val = scan_set(reader, _spread(vids, cfg.max_val_scans), str(cfg.data))
    if not train_ids:
        raise DataError(Path(cfg.data), "no training scans left after the validation split")
    train = scan_set(reader, _spread(train_ids, cfg.max_scans), str(cfg.data))
    mixed = [_mix_set(src, sensor, labeler) for src in cfg.mix]
    return TrainingScans([train, *mixed], [None, *(src.ratio for src in cfg.mix)]), val


# ----------------------------------------------------------------------------- files


def save_torch(path: Path, payload: dict) -> None:
    """``torch.save`` to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def save_training_curve(path: str | Path, history: list[dict], title: str = "") -> None:
    """Training loss (left axis) and validation IoU (right panel) per epoch, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
    ax1.plot(ep, [h["loss"] for h in history], "o-", color="tab:blue", label="training loss")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("cross entropy (labelled pixels)")
    ax1.set_title(f"{title} training loss".strip(), fontsize=10, loc="left")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="upper right", fontsize=8)
    keys = [("val_iou_static", "static", "tab:green"), ("val_iou_dynamic", "dynamic", "tab:red"),
            ("val_iou_mean", "mean", "black")]
    has_val = False
    for key, name, colour in keys:
        pts = [(h["epoch"], h[key]) for h in history if h.get(key) is not None
               and not (isinstance(h[key], float) and math.isnan(h[key]))]
        if pts:
            has_val = True
            x, y = zip(*pts, strict=True)
            ax2.plot(x, y, "o-", color=colour, label=f"IoU {name}")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("IoU on validation points")
    ax2.set_ylim(0, 1)
    ax2.grid(alpha=0.3)
    ax2.set_title("validation IoU" if has_val else "validation IoU (no validation set)",
                  fontsize=10, loc="left")
    if has_val:
        ax2.legend(loc="lower right", fontsize=8)
    for ax in (ax1, ax2):
        ax.set_xlim(0.5, max(ep) + 0.5 if ep else 1.5)
        ax.xaxis.get_major_locator().set_params(integer=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------- run


def _epoch_line(rec: EpochRecord, epochs: int, best: bool) -> str:
    s = (f"epoch {rec.epoch}/{epochs}  loss {rec.loss:.4f}  lr {rec.lr:.2e}  "
         f"{rec.images_per_s:.1f} img/s")
    if rec.val:
        v = rec.val
        s += (f"  val IoU static {v['iou_static']:.3f} dynamic {v['iou_dynamic']:.3f} "
              f"mean {v['iou_mean']:.3f}")
    return s + ("  [best]" if best else "")


def load_run_config(out: str | Path) -> TrainRunConfig:
    """The configuration saved in a run folder (or the ``config.yaml`` file itself)."""
    path = Path(out)
    path = path if path.suffix in (".yaml", ".yml") else path / "config.yaml"
    if not path.exists():
        raise DataError(path, "no config.yaml: not a training run folder")
    try:
        return TrainRunConfig.model_validate(load_yaml(path))
    except ValueError as e:
        raise DataError(path, f"invalid run configuration: {e}") from None


def init_from_architecture(name_or_path: str) -> dict:
    """What a fine-tuning run must share with the checkpoint it starts from: the
    :class:`~dynmap.model.training.TrainConfig` fields ``model``, ``model_kwargs`` (without
    the seed), ``channels`` and ``normalize`` of ``name_or_path`` (a shipped model's name, a
    run folder or a ``.pt`` file).

    Raises:
        DataError: no such model, or not a readable dynmap checkpoint.
    """
    from dynmap.model.checkpoint import load_checkpoint
    from dynmap.model.resolve import resolve_checkpoint

    net, meta = load_checkpoint(resolve_checkpoint(name_or_path))
    kwargs = {k: v for k, v in net.model_kwargs.items()
              if k not in ("seed", "in_channels", "num_classes")}
    return {"model": net.model_name, "model_kwargs": kwargs,
            "channels": list(meta["channels"]),
            "normalize": "mean" if meta.get("stds") is None else "mean-std"}


#: training settings a resumed run may change: where and how fast it runs, not what it learns
#: (the saved config.yaml holds the values the run started with)
RESUME_FREE = ("device", "workers", "threads")


def _same_run(cfg: TrainRunConfig, saved: TrainRunConfig) -> bool:
    """Whether ``cfg`` describes the saved run, up to the :data:`RESUME_FREE` settings."""
    free = {k: getattr(saved.training, k) for k in RESUME_FREE}
    return cfg.model_copy(update={"training": cfg.training.model_copy(update=free)}) == saved


def train_run(cfg: TrainRunConfig | None, out: str | Path, resume: bool = False,
              device: str | None = None, workers: int | None = None,
              threads: int | None = None, progress: bool = True,
              on_epoch_end: Callable[[Trainer, EpochRecord], None] | None = None) -> dict:
    """Train into the run folder ``out`` (module docstring), or continue it with ``resume``.

    Args:
        cfg: the configuration; with ``resume`` None (or equal to the saved one) means the
            saved one.
        device, workers, threads: override the configuration's (allowed on resume, e.g.
            another GPU; a different worker or thread count changes the numbers slightly).
        on_epoch_end: called after each epoch's files are written (rank 0 and others).

    Logs (``logging``, this module's logger) what is trained and one line per epoch (shown
    above the progress bar where there is one).

    Returns:
        summary dict: main (this process is rank 0), epochs, best_epoch, best (score), last
        (history record), files.
    """
    out = check_output_folder(out, ())  # a writable folder, before any work
    last = out / "last.pt"
    state = None
    if resume:
        if not last.exists():
            raise DataError(last, "nothing to resume: the run folder has no last.pt")
        saved = load_run_config(out)
        if cfg is not None and not _same_run(cfg, saved):
            raise ValueError("the configuration differs from the run's config.yaml; resume "
                             "with the saved one (only --device, --workers and --threads may "
                             "change)")
        cfg = saved
        state = read_checkpoint_file(last)
    else:
        if cfg is None:
            raise ValueError("a new run needs a configuration")
        if last.exists():
            raise ValueError(f"{out} already holds a training run; pass --resume to continue "
                             "it, or choose another --out")
    over = {k: v for k, v in (("device", device), ("workers", workers), ("threads", threads))
            if v is not None}
    if over:
        cfg = cfg.model_copy(update={"training": cfg.training.model_copy(update=over)})
    ctx: DistContext = init_distributed(cfg.training.device)
    try:
        train, val = scan_sets(cfg)
        trainer = Trainer(cfg.training, train, val, ctx, state)
        main = trainer.is_main
        if main:
            out.mkdir(parents=True, exist_ok=True)
            if not resume:
                save_config(out / "config.yaml", cfg)
        epochs = cfg.training.epochs
        if resume and trainer.epoch >= epochs:
            if main:
                log.info(f"{out} has finished all {epochs} epochs already: nothing to resume "
                         f"(best epoch {trainer.best_epoch})")
            return _summary(trainer, out)
        if main:
            n_val = len(val) if val is not None else 0
            what = "resuming at epoch" if resume else "starting at epoch"
            mixed = "".join(f" + {d['per_epoch']} of {d['name']}"
                            for d in train.describe()[1:])
            log.info(f"{len(train.main)}{mixed} training scans per epoch × "
                     f"{trainer.sample_config.images_per_scan} images, {n_val} validation "
                     f"scans; {trainer.batches_per_epoch} batches per epoch; {what} "
                     f"{trainer.epoch + 1}/{epochs} on {trainer.device}"
                     + (f" × {ctx.world} processes" if ctx.distributed else ""))
        with progress_bar(progress and main,
                          f"[bold]train[/] epoch {{task.fields[epoch]}}/{epochs}",
                          "loss {task.fields[loss]:.4f}", "{task.fields[rate]:.1f} img/s") as bar:
            task = bar.add_task("train", total=trainer.batches_per_epoch,
                                epoch=trainer.epoch + 1, loss=float("nan"), rate=0.0)

            def batch_cb(t: Trainer, b: int, n: int, loss: float, rate: float) -> None:
                bar.update(task, completed=b, epoch=t.epoch + 1, loss=loss, rate=rate)

            def epoch_cb(t: Trainer, rec: EpochRecord) -> None:
                if t.is_main:
                    save_torch(last, t.checkpoint())
                    is_best = t.best_epoch == rec.epoch
                    if is_best:
                        save_torch(out / "best.pt", t.checkpoint(training_state=False))
                    atomic_write_text(out / "history.json", json.dumps(t.history, indent=1))
                    save_training_curve(out / "curve.png", t.history, out.name)
                    line = _epoch_line(rec, epochs, is_best)
                    if progress:
                        bar.console.print(line)
                    else:
                        log.info(line)
                    if rec.epoch < epochs:  # the last epoch's bar stays full
                        bar.update(task, completed=0, epoch=rec.epoch + 1)
                    else:
                        bar.update(task, completed=trainer.batches_per_epoch)
                if on_epoch_end is not None:
                    on_epoch_end(t, rec)

            trainer.fit(epoch_cb, batch_cb)
    finally:
        shutdown_distributed()
    return _summary(trainer, out)


def _summary(trainer: Trainer, out: Path) -> dict:
    return {"main": trainer.is_main, "epochs": trainer.epoch, "best_epoch": trainer.best_epoch,
            "best": trainer.best,
            "last": trainer.history[-1] if trainer.history else None,
            "files": [str(out / n) for n in ("config.yaml", "last.pt", "best.pt",
                                             "history.json", "curve.png")]}
